"""Independent read of `manidext view` files with the MCAP project's own Python packages.

    python scripts/check_mcap.py FILE.mcap [FILE.mcap ...]

`mcap` reads the container (summary, chunks, metadata); `mcap-protobuf-support` decodes
every message from the protobuf descriptors embedded in the file's schemas, so nothing
of manidext's code or of foxglove's Rust crate is involved. Checks, per file: every
message decodes; one message per frame per channel; log time = publish time = the
message's own timestamp, increasing; hands have 778 vertices and the same triangles every
frame; point
clouds hold whole points; the metadata names the sequence. Prints a line per file and
exits non-zero on the first failure. scripts/check_mcap.sh sets up the packages.
"""

import sys
from collections import defaultdict

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def stamp_ns(t):
    return t.seconds * 1_000_000_000 + t.nanos


def check(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None, "no summary section (not an indexed file)"
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        assert "manidext" in meta, f"metadata records: {list(meta)}"
        m = meta["manidext"]
        for key in ("dataset", "sequence_id", "schema_version", "data_config_hash", "data_manifest_sha256"):
            assert m.get(key), f"metadata lacks {key}"
        start, end = (int(x) for x in m["frames"].split(".."))
        frames = end - start
        times = defaultdict(list)
        kinds = {}
        faces = {}
        count = 0
        for schema, channel, message, proto in reader.iter_decoded_messages():
            count += 1
            assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
            kinds[channel.topic] = schema.name
            assert message.log_time == message.publish_time, f"{channel.topic}: log != publish time"
            if schema.name == "foxglove.FrameTransforms":
                assert len(proto.transforms) == 1
                ts = proto.transforms[0].timestamp
            elif schema.name == "foxglove.SceneUpdate":
                assert proto.entities, f"{channel.topic}: no entity"
                ts = proto.entities[0].timestamp
                for e in proto.entities:
                    assert e.frame_id == "object" and len(e.triangles) == 1
                    tri = e.triangles[0]
                    n = len(tri.points)
                    assert len(tri.indices) % 3 == 0 and max(tri.indices) < n
                    assert len(tri.colors) == n
                    if e.id.endswith("_hand"):
                        assert n == 778, f"{e.id}: {n} vertices"
                        # the same triangles every frame (the hand model's faces)
                        key = (channel.topic, e.id)
                        assert faces.setdefault(key, list(tri.indices)) == list(tri.indices), f"{key}: faces change"
            elif schema.name == "foxglove.PointCloud":
                assert len(proto.data) % proto.point_stride == 0
                names = [f.name for f in proto.fields]
                assert names[:3] == ["x", "y", "z"], names
                if channel.topic.endswith("object/points"):
                    assert len(proto.data) == 512 * proto.point_stride
                    assert "contact" in names and "distance_left" in names
                ts = proto.timestamp
            else:
                raise AssertionError(f"unexpected schema {schema.name}")
            assert stamp_ns(ts) == message.log_time, f"{channel.topic}: timestamp != log time"
            times[channel.topic].append(message.log_time)
        for topic, t in times.items():
            assert len(t) == frames, f"{topic}: {len(t)} messages for {frames} frames"
            assert all(a < b for a, b in zip(t, t[1:])), f"{topic}: log times do not increase"
        chunks = summary.chunk_indexes
        assert chunks and all(c.compression == "zstd" and c.uncompressed_size <= 4 << 20 for c in chunks)
        print(f"{path}: {count} messages decoded on {len(times)} channels "
              f"({', '.join(f'{t} {kinds[t]}' for t in sorted(times))}), {frames} frames, "
              f"{len(chunks)} zstd chunks, sequence {m['sequence_id']}")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for p in sys.argv[1:]:
        check(p)
