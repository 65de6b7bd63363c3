"""Independent decoding of an MCAP log that sogm wrote, with the PyPI readers.

Decodes every message twice: with `mcap` + `mcap-ros2-support` (its own CDR decoder built from
the embedded ros2msg schemas) and with `rosbags` (typesys from the same schema text, its own CDR
deserializer). Prints one JSON object: per-topic counts, and per lidar message its stamp, width,
field names and the sums of x, y, z, so the Rust test can compare with what it wrote.
"""
import json
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_types_from_msg, get_typestore


def schema_types(name, text):
    """rosbags type definitions from a ros2msg schema with its dependencies."""
    types = {}
    parts = text.split("=" * 80 + "\n")
    types.update(get_types_from_msg(parts[0], name))
    for part in parts[1:]:
        head, _, body = part.partition("\n")
        dep = head.replace("MSG: ", "").strip()
        pkg, typ = dep.split("/")
        types.update(get_types_from_msg(body, f"{pkg}/msg/{typ}"))
    return types


def main(path):
    store = get_typestore(Stores.EMPTY)
    counts = {}
    clouds = []
    truth = []
    registered = set()
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if schema.name not in registered:
                store.register(schema_types(schema.name, schema.data.decode()))
                registered.add(schema.name)
            other = store.deserialize_cdr(message.data, schema.name)
            if channel.topic == "/velodyne_points":
                assert other.width == decoded.width and bytes(other.data) == bytes(decoded.data)
                step = decoded.point_step
                import struct
                n = decoded.width * decoded.height
                sx = sy = sz = 0.0
                for i in range(n):
                    x, y, z = struct.unpack_from("<fff", decoded.data, i * step)
                    sx += x
                    sy += y
                    sz += z
                clouds.append({
                    "stamp_ns": decoded.header.stamp.sec * 1_000_000_000 + decoded.header.stamp.nanosec,
                    "log_time": message.log_time,
                    "width": decoded.width,
                    "height": decoded.height,
                    "fields": [(fl.name, fl.offset, fl.datatype) for fl in decoded.fields],
                    "sum": [sx, sy, sz],
                })
            elif channel.topic == "/sogm/point_truth":
                assert list(other.object_id) == list(decoded.object_id)
                truth.append(len(decoded.object_id))
    print(json.dumps({"profile": header.profile, "counts": counts, "clouds": clouds, "truth": truth}))


if __name__ == "__main__":
    main(sys.argv[1])
