"""Message counts of logs by independent readers: `mcap` (.mcap), `rosbags` (.bag), SQLite (.db3).

Prints {path: {"count": N}} or {path: {"error": "..."}} when the reader refuses the file.
"""
import json
import sys
from pathlib import Path


def count(path):
    p = Path(path)
    if p.suffix == ".mcap":
        from mcap.reader import make_reader

        with open(p, "rb") as f:
            return sum(1 for _ in make_reader(f).iter_messages())
    if p.suffix == ".bag":
        from rosbags.rosbag1 import Reader

        with Reader(p) as r:
            return sum(1 for _ in r.messages())
    if p.suffix == ".db3":
        # rosbags reads bag folders through metadata.yaml, which several test bags lack or
        # contradict; SQLite itself is the independent reader of the file.
        import sqlite3

        con = sqlite3.connect(f"file:{p}?immutable=1", uri=True)
        return con.execute("SELECT count(*) FROM messages").fetchone()[0]
    raise ValueError("unknown format")


out = {}
for path in sys.argv[1:]:
    try:
        out[path] = {"count": count(path)}
    except Exception as e:  # the reference refuses the file: record why
        out[path] = {"error": f"{type(e).__name__}: {e}"}
print(json.dumps(out))
