"""Loads an SFT export with pyarrow and with the Hugging Face `datasets`
library (through the dataset card's `configs`, as the Hub would), checks
every row against the TRL conversational prompt-completion shape, and
prints a summary as JSON.

Usage: check_sft.py EXPORT_DIR
"""
import glob
import json
import os
import sys

import datasets
import pyarrow.parquet as pq

out = sys.argv[1]
ROLES = {"system", "user", "assistant", "tool"}


def canonical(text):
    return json.dumps(json.loads(text), sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def check_message(m, where):
    assert m["role"] in ROLES, f"{where}: role {m['role']!r}"
    assert isinstance(m["content"], str), f"{where}: content"
    for c in m.get("tool_calls") or []:
        assert m["role"] == "assistant", f"{where}: tool_calls on a {m['role']} message"
        assert c["type"] == "function", where
        assert isinstance(c["function"]["name"], str) and c["function"]["name"], where
        args = c["function"]["arguments"]
        assert canonical(args) == args, f"{where}: arguments not canonical: {args}"
    if m["role"] == "tool":
        assert m.get("tool_call_id"), f"{where}: a tool message without tool_call_id"


def check_row(r, i):
    # TRL: a conversational prompt-completion example has `prompt` and
    # `completion`, both lists of {role, content} messages.
    assert isinstance(r["prompt"], list) and r["prompt"], f"row {i}: prompt"
    assert r["prompt"][0]["role"] == "system", f"row {i}: the prompt starts with the system message"
    assert r["prompt"][-1]["role"] in ("user", "tool"), f"row {i}: the prompt ends with an observation"
    calls = {}
    for j, m in enumerate(r["prompt"]):
        check_message(m, f"row {i} prompt[{j}]")
        for c in m.get("tool_calls") or []:
            calls[c["id"]] = True
        if m["role"] == "tool":
            assert m["tool_call_id"] in calls, f"row {i} prompt[{j}]: answers an unknown call"
    assert isinstance(r["completion"], list) and len(r["completion"]) == 1, f"row {i}: completion"
    assert r["completion"][0]["role"] == "assistant", f"row {i}: completion role"
    check_message(r["completion"][0], f"row {i} completion")
    tools = json.loads(r["tools"])
    assert isinstance(tools, list) and tools, f"row {i}: tools"
    for t in tools:
        assert t["type"] == "function" and t["function"]["parameters"]["type"] == "object", f"row {i}: tool {t}"
    assert r["source"] in ("validated", "label"), f"row {i}: source"
    if r["source"] == "validated":
        assert r["succ"] is not None and r["succ"] > 0, f"row {i}: a validated row with succ {r['succ']}"


summary = {}
parquet_files = sorted(glob.glob(os.path.join(out, "data", "train-*.parquet")))
jsonl_files = sorted(glob.glob(os.path.join(out, "data", "train-*.jsonl.zst")))
if parquet_files:
    table = pq.read_table(parquet_files)
    summary["pyarrow_rows"] = table.num_rows
# The card's `configs` name the files: load the directory as the Hub would.
ds = datasets.load_dataset(out, split="train")
summary["datasets_rows"] = len(ds)
summary["columns"] = ds.column_names
for i, r in enumerate(ds):
    check_row(r, i)
summary["origins"] = sorted(set(ds["origin"]))
summary["sources"] = sorted(set(ds["source"]))
summary["scenarios"] = sorted(set(ds["scenario"]))
summary["files"] = [os.path.basename(f) for f in parquet_files + jsonl_files]
json.dump(summary, sys.stdout)
