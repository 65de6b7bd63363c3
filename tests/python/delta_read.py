"""Reads a sogm Delta table with engines that never saw sogm: the `deltalake` package (Delta log
and time travel) feeding DuckDB. Prints {"version", "rows", "frames", "sessions", "digest"}: the
digest is SHA-256 over every row in sorted order, so two tables with the same rows agree on it.
TABLE may be a folder or an s3:// URL (credentials and endpoint from the AWS_* environment).
With --many, every TABLE[@VERSION] given is read in this one process, and the results are
printed as one object keyed by the argument.

Usage: delta_read.py TABLE [VERSION]
       delta_read.py --many TABLE[@VERSION] ...
"""
import hashlib
import json
import sys

import duckdb
from deltalake import DeltaTable


def read(path, version):
    dt = DeltaTable(path, version=version)
    arrow_table = dt.to_pyarrow_table()
    con = duckdb.connect()
    con.register("t", arrow_table)
    names = arrow_table.column_names
    frames = con.execute("SELECT count(DISTINCT (session_id, frame)) FROM t").fetchone()[0] if "frame" in names else None
    if "session_id" in names:
        rows, sessions = con.execute("SELECT count(*), count(DISTINCT session_id) FROM t").fetchone()
    else:  # the stage runs span sessions
        rows, sessions = con.execute("SELECT count(*) FROM t").fetchone()[0], None
    digest = hashlib.sha256()
    for row in con.execute("SELECT * FROM t ORDER BY ALL").fetchall():
        digest.update(repr(row).encode())
    return {"version": dt.version(), "rows": rows, "frames": frames, "sessions": sessions, "digest": digest.hexdigest()}


if sys.argv[1] == "--many":
    out = {}
    for arg in sys.argv[2:]:
        path, _, v = arg.partition("@")
        out[arg] = read(path, int(v) if v else None)
    print(json.dumps(out))
else:
    print(json.dumps(read(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else None)))
