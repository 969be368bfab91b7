SELECT run, kind, proposed, executed, validated, share_validated FROM proposals ORDER BY run, kind
