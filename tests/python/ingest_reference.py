"""Reference ingest in Python for `sogm bench ingest`: the same job with mcap, mcap-ros2-support
and pyarrow. Decodes every PointCloud2 of /velodyne_points (numpy views of the point buffer, the
fast way), writes the points as one zstd Parquet file and prints {"seconds", "points"}.

Usage: ingest_reference.py LOG.mcap OUT.parquet
"""
import json
import sys
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

DTYPES = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}


def main(src, dst):
    t0 = time.perf_counter()
    writer = None
    points = 0
    with open(src, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for frame, (_, _, _, msg) in enumerate(reader.iter_decoded_messages(topics=["/velodyne_points"])):
            dt = np.dtype({
                "names": [fl.name for fl in msg.fields],
                "formats": [DTYPES[fl.datatype] for fl in msg.fields],
                "offsets": [fl.offset for fl in msg.fields],
                "itemsize": msg.point_step,
            })
            arr = np.frombuffer(bytes(msg.data), dtype=dt, count=msg.width * msg.height)
            ok = np.isfinite(arr["x"]) & np.isfinite(arr["y"]) & np.isfinite(arr["z"])
            arr = arr[ok]
            table = pa.table({
                "frame": pa.array(np.full(len(arr), frame, dtype=np.int32)),
                "x": arr["x"], "y": arr["y"], "z": arr["z"],
                "intensity": arr["intensity"], "ring": arr["ring"].astype(np.int16), "time_offset_s": arr["time"],
            })
            if writer is None:
                writer = pq.ParquetWriter(dst, table.schema, compression="zstd", compression_level=1)
            writer.write_table(table)
            points += len(arr)
    if writer is not None:
        writer.close()
    print(json.dumps({"seconds": time.perf_counter() - t0, "points": points}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
