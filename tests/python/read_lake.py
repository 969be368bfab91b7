"""Reads a magma lake with the tools users have and prints what each saw.

Usage: python read_lake.py LAKE
Prints JSON: per MCAP file, messages per topic (official `mcap` reader);
per table, row counts and distinct runs from DuckDB, pyarrow and Polars,
each reading the Hive-partitioned Parquet directly, and from DuckDB and
Polars reading exactly the files the commit records name (what README
tells an outside reader to do to see the committed snapshot).
"""
import glob
import json
import os
import sys

import duckdb
import polars as pl
import pyarrow as pa
import pyarrow.dataset as ds
from mcap.reader import make_reader


def main(lake):
    out = {"mcap": {}, "tables": {}}
    for path in sorted(glob.glob(os.path.join(lake, "runs", "*", "log", "*.mcap"))):
        topics = {}
        with open(path, "rb") as f:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages():
                assert schema.encoding == "jsonschema", schema.encoding
                json.loads(schema.data)
                assert channel.message_encoding == "json", channel.message_encoding
                json.loads(message.data)
                topics[channel.topic] = topics.get(channel.topic, 0) + 1
        out["mcap"][os.path.relpath(path, lake)] = topics
    con = duckdb.connect()
    committed = {}
    for record in sorted(glob.glob(os.path.join(lake, "runs", "*", "commits", "*.json"))):
        with open(record) as f:
            for entry in json.load(f)["files"]:
                parts = entry["path"].split("/")
                if parts[0] == "tables":
                    committed.setdefault(parts[1], []).append(os.path.join(lake, entry["path"]))
    for tdir in sorted(glob.glob(os.path.join(lake, "tables", "*"))):
        table = os.path.basename(tdir)
        files = os.path.join(tdir, "*", "*.parquet")
        n, runs = con.execute(
            f"select count(*), count(distinct run) from read_parquet('{files}', hive_partitioning=true)"
        ).fetchone()
        dset = ds.dataset(tdir, format="parquet", partitioning="hive")
        assert "run" in dset.schema.names, dset.schema
        log_time = dset.schema.field("log_time").type
        assert log_time == pa.timestamp("us", tz="UTC"), log_time
        pa_rows = dset.count_rows()
        pl_df = pl.scan_parquet(os.path.join(tdir, "**", "*.parquet"), hive_partitioning=True).select(
            pl.len().alias("n"), pl.col("run").n_unique().alias("runs")
        ).collect()
        files = committed.get(table, [])
        (n_committed,) = con.execute(
            "select count(*) from read_parquet(?, hive_partitioning=true)", [files]
        ).fetchone()
        pl_committed = pl.scan_parquet(files, hive_partitioning=True).select(pl.len()).collect().item()
        out["tables"][table] = {
            "duckdb_committed": n_committed,
            "polars_committed": pl_committed,
            "duckdb": n,
            "duckdb_runs": runs,
            "pyarrow": pa_rows,
            "polars": pl_df["n"][0],
            "polars_runs": pl_df["runs"][0],
        }
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main(sys.argv[1])
