"""Reads an MCAP that `sogm export SESSION` wrote, with `mcap` + `mcap-ros2-support`, and the
session's rows of the warehouse's `labels` table with `deltalake` + DuckDB.

Usage: read_export.py EXPORT.mcap WAREHOUSE SESSION_ID [TOPIC]

With TOPIC (a prediction or risk grid topic), every message of it is printed too, cell by
cell, under "grids_of": stamp -> origin, resolution, width and the int8 values.

Prints one JSON object: per topic its message count, schema name and frame ids, the channel
metadata, the histogram of the clouds' `label` field, the labelled points' x, y, z sums, the
histogram of the session's labels in the table, and per cache grid topic whether its occupied
cells are the cells of the `frames_2d` rows of that class, rasterised here with each message's
origin and resolution.
"""
import json
import sys

import duckdb
import numpy as np
from deltalake import DeltaTable
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def main(path, warehouse, session, dump=None):
    topics = {}
    labels = {}
    sums = [0.0, 0.0, 0.0]
    tf_children = set()
    grids = {}  # topic -> {stamp_ns: (origin x, origin y, resolution, width, occupied cells)}
    predicted = {}  # topic -> {stamp_ns: (origin x, origin y, resolution, width, values)}
    dynamic_at = {}  # stamp_ns -> the labelled dynamic points (x, y)
    markers = {}  # stamp_ns -> (people (x, y), arrows, starts with delete-all, frame id)
    movable_voxels = set()  # 10 cm voxels of the labelled clouds' movable points
    movable = {}  # the latched movable cloud: points, labels
    static_pairs = []  # (parent, child) of /tf_static
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        profile = reader.get_header().profile
        for schema, channel, message, msg in reader.iter_decoded_messages():
            t = topics.setdefault(channel.topic, {
                "count": 0, "schema": schema.name, "frame_ids": [], "metadata": dict(channel.metadata),
            })
            t["count"] += 1
            if schema.name == "sensor_msgs/msg/PointCloud2":
                if msg.header.frame_id not in t["frame_ids"]:
                    t["frame_ids"].append(msg.header.frame_id)
                names = [fl.name for fl in msg.fields]
                assert names == ["x", "y", "z", "label"], names
                pts = np.frombuffer(bytes(msg.data), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")])
                assert len(pts) == msg.width * msg.height
                if channel.topic == "/sogm/movable_points":
                    movable = {"points": int(len(pts)), "labels": sorted({int(v) for v in pts["label"]})}
                if channel.topic == "/sogm/labelled_points":
                    mv = pts[pts["label"] == 3]
                    xyz = np.stack([mv["x"], mv["y"], mv["z"]], axis=1).astype(np.float32)
                    for key in np.floor(xyz / np.float32(0.1)).astype(np.int64):
                        movable_voxels.add(tuple(key.tolist()))
                    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                    dyn = pts[pts["label"] == 4]
                    dynamic_at[stamp] = np.stack([dyn["x"], dyn["y"]], axis=1).astype(np.float64)
                    for value, n in zip(*np.unique(pts["label"], return_counts=True)):
                        labels[str(int(value))] = labels.get(str(int(value)), 0) + int(n)
                    for i, k in enumerate("xyz"):
                        sums[i] += float(pts[k].astype(np.float64).sum())
            elif schema.name == "nav_msgs/msg/OccupancyGrid":
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                data = np.frombuffer(bytes(msg.data), dtype=np.int8)
                assert len(data) == msg.info.width * msg.info.height
                o = msg.info.origin.position
                if channel.topic.startswith("/sogm/prediction/") or channel.topic == "/sogm/risk":
                    predicted.setdefault(channel.topic, {})[stamp] = (
                        o.x, o.y, msg.info.resolution, msg.info.width, data.astype(np.float64)
                    )
                else:
                    grids.setdefault(channel.topic, {})[stamp] = (
                        o.x, o.y, msg.info.resolution, msg.info.width, set(np.nonzero(data == 100)[0].tolist())
                    )
            elif schema.name == "visualization_msgs/msg/MarkerArray":
                people = [(m.pose.position.x, m.pose.position.y) for m in msg.markers if m.type == 3 and m.action == 0]
                arrows = sum(1 for m in msg.markers if m.type == 0 and m.action == 0 and len(m.points) == 2)
                first = msg.markers[0] if msg.markers else None
                stamp = first.header.stamp.sec * 1_000_000_000 + first.header.stamp.nanosec if first else message.log_time
                markers[stamp] = (people, arrows, first is not None and first.action == 3, first.header.frame_id if first else None)
            elif schema.name == "tf2_msgs/msg/TFMessage":
                if channel.topic == "/tf_static":
                    static_pairs.extend((tf.header.frame_id, tf.child_frame_id) for tf in msg.transforms)
                for tf in msg.transforms:
                    if tf.header.frame_id not in t["frame_ids"]:
                        t["frame_ids"].append(tf.header.frame_id)
                    tf_children.add(tf.child_frame_id)
    table = DeltaTable(f"{warehouse}/labels").to_pyarrow_table()
    con = duckdb.connect()
    con.register("t", table)
    rows = con.execute(
        "SELECT label, count(*) FROM t WHERE session_id = ? GROUP BY label ORDER BY label", [session]
    ).fetchall()
    cache = DeltaTable(f"{warehouse}/frames_2d").to_pyarrow_table()
    con.register("c", cache)
    classes = {"/sogm/cache/permanent": 2, "/sogm/cache/movable": 3, "/sogm/cache/dynamic": 4}
    grid_check = {}
    for topic, frames in grids.items():
        label = classes[topic]
        cache_rows = con.execute(
            "SELECT stamp_ns, x, y FROM c WHERE session_id = ? AND label = ? AND isfinite(x)",
            [session, label],
        ).fetchall()
        want = {}
        for stamp, x, y in cache_rows:
            if stamp not in frames:
                continue
            ox, oy, res, width, _ = frames[stamp]
            cx, cy = int(np.floor((x - ox) / res)), int(np.floor((y - oy) / res))
            if 0 <= cx < width and 0 <= cy < width:
                want.setdefault(stamp, set()).add(cy * width + cx)
        got = {st: f[4] for st, f in frames.items() if f[4]}
        grid_check[topic] = {
            "messages": len(frames),
            "cells": sum(len(v) for v in got.values()),
            "table_cells": sum(len(v) for v in want.values()),
            "match": got == want,
        }
    # Predictions: where the people are 1 s after each grid's stamp (their labelled points),
    # the 1 s grid should be higher than elsewhere; read with the axes swapped (a transposed
    # grid) it should not be as high.
    prediction_check = {}
    for topic, frames in predicted.items():
        prediction_check[topic] = {
            "messages": len(frames),
            "min": min(float(f[4].min()) for f in frames.values()),
            "max": max(float(f[4].max()) for f in frames.values()),
        }
    merged, one = predicted.get("/sogm/prediction/merged", {}), predicted.get("/sogm/prediction/1s", {})
    prediction_check["merged_at_least_1s"] = all(
        bool(np.all(merged[st][4] >= one[st][4])) for st in one if st in merged
    )
    def at_people_1s_later(frames):
        hit, hit_t, mean = [], [], []
        for st, (ox, oy, res, width, values) in frames.items():
            later = min(dynamic_at, key=lambda t: abs(t - (st + 1_000_000_000)), default=None)
            if later is None or abs(later - (st + 1_000_000_000)) > 60_000_000 or len(dynamic_at[later]) == 0:
                continue
            xy = dynamic_at[later]
            cx = np.floor((xy[:, 0] - ox) / res).astype(int)
            cy = np.floor((xy[:, 1] - oy) / res).astype(int)
            ok = (cx >= 0) & (cy >= 0) & (cx < width) & (cy < width)
            if not ok.any():
                continue
            grid = values.reshape(width, width)  # [row = y][col = x]
            hit.append(float(grid[cy[ok], cx[ok]].mean()))
            hit_t.append(float(grid[cx[ok], cy[ok]].mean()))
            mean.append(float(grid.mean()))
        return {
            "frames": len(hit),
            "mean_at_people": float(np.mean(hit)) if hit else None,
            "mean_at_people_transposed": float(np.mean(hit_t)) if hit_t else None,
            "mean_everywhere": float(np.mean(mean)) if mean else None,
        }

    prediction_check["people_1s_later"] = at_people_1s_later(one)
    prediction_check["risk_at_people_1s_later"] = at_people_1s_later(predicted.get("/sogm/risk", {}))
    # Tracked people: each cylinder within 1 m of a point the annotation calls dynamic at the
    # same stamp (the tracker never read those labels).
    near, total = 0, 0
    for st, (people, _, _, _) in markers.items():
        xy = dynamic_at.get(st)
        for p in people:
            total += 1
            if xy is not None and len(xy) and float(np.min(np.hypot(xy[:, 0] - p[0], xy[:, 1] - p[1]))) < 1.0:
                near += 1
    tfs = DeltaTable(f"{warehouse}/transforms").to_pyarrow_table()
    con.register("tfs", tfs)
    table_static = con.execute(
        "SELECT count(*) FROM (SELECT DISTINCT parent, child FROM tfs WHERE session_id = ? AND is_static)",
        [session],
    ).fetchone()[0]
    latched = {
        "movable": movable,
        "movable_voxels": len(movable_voxels),
        "static_pairs": sorted(set(static_pairs)),
        "static_messages": topics.get("/tf_static", {}).get("count", 0),
        "table_static_pairs": int(table_static),
    }
    people_check = {
        "messages": len(markers),
        "people": total,
        "near_dynamic": near,
        "arrow_per_person": all(len(p) == a for p, a, _, _ in markers.values()),
        "delete_all_first": all(d for _, _, d, _ in markers.values()),
        "frame_ids": sorted({f for _, _, _, f in markers.values() if f}),
    }
    grids_of = {}
    if dump is not None:
        for stamp, (ox, oy, res, width, data) in predicted.get(dump, {}).items():
            grids_of[str(stamp)] = {
                "origin": [ox, oy], "resolution": res, "width": width,
                "data": [int(v) for v in data],
            }
    print(json.dumps({
        "grids_of": grids_of,
        "predictions": prediction_check,
        "people": people_check,
        "latched": latched,
        "grids": grid_check,
        "profile": profile,
        "topics": topics,
        "labels": labels,
        "sums": sums,
        "tf_children": sorted(tf_children),
        "table_labels": {str(int(l)): int(n) for l, n in rows},
    }))


if __name__ == "__main__":
    main(*sys.argv[1:5])
