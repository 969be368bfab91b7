//! DataFusion over the lake: table registration, the views (subtree success,
//! selection, coverage, budget, proposals), metrics and SFT export. This
//! crate exists and builds against DataFusion 56; the only crate that knows
//! DataFusion. Its contents arrive with the query issue.
