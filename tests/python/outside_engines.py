"""Reads a magma lake the way README's "Outside engines" recipe says, and
prints what the engine saw.

Usage: python outside_engines.py ENGINE FILES_JSON [VIEWS_JSON [FILES_JSON VIEWS_JSON ...]]
ENGINE is duckdb, polars or spark; FILES_JSON is `magma lake files --json`;
VIEWS_JSON is `magma lake views --lake LAKE --dialect ENGINE --json` (not
for polars). Without VIEWS_JSON, prints JSON: per table, [run, rows] of each run
with `run` pinned to text ("pinned", JSON keeps the run's type), and the runs and type the engine's own
partition inference gives ("inferred"); with it, every row of every view
("views"), the tables registered the same way, for each (FILES_JSON,
VIEWS_JSON) pair in turn (one Spark session for all).
"""
import json
import os
import sys
from decimal import Decimal


def table_files(listing):
    """Table -> (its folder under the lake, the committed files' locations)."""
    out = {}
    for f in listing:
        if f["table"] == "log":
            continue
        base = f["location"][: -len(f["path"])] + "tables/" + f["table"]
        out.setdefault(f["table"], (base, []))[1].append(f["location"])
    return out


def plain(v):
    """A value as JSON has it (Spark gives Decimal for wide integers)."""
    if isinstance(v, Decimal):
        return float(v)
    if isinstance(v, (bytes, bytearray)):
        return v.hex()
    return v


def duckdb_engine(tables, views):
    import duckdb

    con = duckdb.connect()
    out = {"pinned": {}, "inferred": {}, "views": {}}
    for t, (_, files) in sorted(tables.items()):
        # hive_types pins `run` to text: a run named 7 or 007 stays '7' or '007'.
        paths = "[" + ", ".join("'" + p.replace("'", "''") + "'" for p in files) + "]"
        con.execute(
            f"CREATE VIEW {t} AS SELECT * FROM read_parquet({paths}, hive_partitioning = true, hive_types = {{'run': VARCHAR}})"
        )
        if views:
            continue
        out["pinned"][t] = sorted(list(r) for r in con.execute(f"SELECT run, count(*) FROM {t} GROUP BY run").fetchall())
        rel = con.execute("SELECT DISTINCT run FROM read_parquet(?, hive_partitioning = true)", [files])
        out["inferred"][t] = {"type": str(rel.description[0][1]), "runs": sorted(str(r) for (r,) in rel.fetchall())}
    for v in views:
        con.execute(v["sql"])
    for v in views:
        rel = con.execute(f"SELECT * FROM {v['name']}")
        cols = [d[0] for d in rel.description]
        out["views"][v["name"]] = [{c: plain(x) for c, x in zip(cols, row)} for row in rel.fetchall()]
    return out


def polars_engine(tables):
    import polars as pl

    out = {"pinned": {}, "inferred": {}}
    for t, (_, files) in sorted(tables.items()):
        df = pl.scan_parquet(files, hive_partitioning=True, hive_schema={"run": pl.String})
        rows = df.group_by("run").agg(pl.len()).collect()
        out["pinned"][t] = sorted([r, n] for r, n in zip(rows["run"].to_list(), rows["len"].to_list()))
        inferred = pl.scan_parquet(files, hive_partitioning=True).select(pl.col("run").unique()).collect()
        out["inferred"][t] = {"type": str(inferred.schema["run"]), "runs": sorted(str(r) for r in inferred["run"])}
    return out


SPARK = None


def spark_session():
    global SPARK
    if SPARK is not None:
        return SPARK
    from pyspark.sql import SparkSession

    SPARK = (
        SparkSession.builder.master("local[2]")
        .config("spark.ui.enabled", "false")
        .config("spark.ui.showConsoleProgress", "false")
        # Small data: whole-stage code generation, adaptive planning, more
        # than one shuffle partition and the JIT's second tier cost more
        # than they save (the views test's two lakes: 82 s to 38 s, under load).
        .config("spark.sql.shuffle.partitions", "1")
        .config("spark.sql.adaptive.enabled", "false")
        .config("spark.sql.codegen.wholeStage", "false")
        .config("spark.driver.extraJavaOptions", "-XX:TieredStopAtLevel=1 -XX:+UseSerialGC")
        .config("spark.sql.session.timeZone", "UTC")
        .getOrCreate()
    )
    SPARK.sparkContext.setLogLevel("ERROR")
    return SPARK


def spark_engine(tables, views):
    spark = spark_session()
    out = {"pinned": {}, "inferred": {}, "views": {}}
    for t, (base, files) in sorted(tables.items()):
        # basePath makes `run=...` of each file's folder the partition column;
        # inference off keeps it text.
        spark.conf.set("spark.sql.sources.partitionColumnTypeInference.enabled", "false")
        df = spark.read.option("basePath", base).parquet(*files)
        df.createOrReplaceTempView(t)
        if views:
            continue
        out["pinned"][t] = sorted([r["run"], r["count"]] for r in df.groupBy("run").count().collect())
        spark.conf.set("spark.sql.sources.partitionColumnTypeInference.enabled", "true")
        inferred = spark.read.option("basePath", base).parquet(*files).select("run").distinct()
        out["inferred"][t] = {
            "type": inferred.schema["run"].dataType.simpleString(),
            "runs": sorted(str(r["run"]) for r in inferred.collect()),
        }
    for v in views:
        spark.sql(v["sql"])
    for v in views:
        df = spark.sql(f"SELECT * FROM {v['name']}")
        out["views"][v["name"]] = [{c: plain(x) for c, x in r.asDict().items()} for r in df.collect()]
    return out


def main(engine, *args):
    run = {"duckdb": duckdb_engine, "spark": spark_engine, "polars": lambda t, v: polars_engine(t)}.get(engine)
    if run is None:
        sys.exit(f"unknown engine {engine!r}")
    outs = []
    for i in range(0, len(args), 2):
        with open(args[i]) as f:
            tables = table_files(json.load(f))
        views = []
        if i + 1 < len(args):
            with open(args[i + 1]) as f:
                views = json.load(f)
        outs.append(run(tables, views))
    if SPARK is not None:
        SPARK.stop()
    # One object for a listing alone, a list of them for (listing, views) pairs.
    print(json.dumps(outs if len(args) > 1 else outs[0], sort_keys=True))


if __name__ == "__main__":
    main(*sys.argv[1:])
