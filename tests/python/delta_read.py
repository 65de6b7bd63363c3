"""Reads a sogm Delta table with engines that never saw sogm: the `deltalake` package (Delta log
and time travel) feeding DuckDB. Prints {"version", "rows", "frames", "sessions"}.

Usage: delta_read.py TABLE_DIR [VERSION]
"""
import json
import sys

import duckdb
from deltalake import DeltaTable

path = sys.argv[1]
version = int(sys.argv[2]) if len(sys.argv) > 2 else None
dt = DeltaTable(path, version=version)
arrow_table = dt.to_pyarrow_table()
con = duckdb.connect()
con.register("t", arrow_table)
names = arrow_table.column_names
frames = con.execute("SELECT count(DISTINCT (session_id, frame)) FROM t").fetchone()[0] if "frame" in names else None
rows, sessions = con.execute("SELECT count(*), count(DISTINCT session_id) FROM t").fetchone()
print(json.dumps({"version": dt.version(), "rows": rows, "frames": frames, "sessions": sessions}))
