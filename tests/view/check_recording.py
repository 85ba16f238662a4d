"""Check a murmur recording's view channels with readers that are not murmur's.

    python check_recording.py FILE.mcap ROBOTS OBSTACLES

The reference `mcap` reader walks the file; `foxglove-schemas-protobuf` (Foxglove's compiled
schemas) and `mcap-protobuf-support` (the schema embedded in the file) decode the view
messages. Per step: one foxglove.SceneUpdate on /murmur/view/scene with ROBOTS robot entities
whose positions are the recorded frame's, PosesInFrame with ROBOTS poses in all (same
positions), one FrameTransforms; the obstacles' SceneUpdate holds OBSTACLES obstacles. Prints
one JSON line of counts; exits non-zero (an AssertionError) on the first difference.
"""

import json
import struct
import sys

from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

HEADER = struct.Struct("<IIIIQdQQ")  # murmur.FrameHeader.v1, 48 bytes
UNIX_2020_NS = 1_577_836_800 * 10**9


def frame_positions(data):
    version, n, flocks, _hash, step, _t, stamp, _shutdown = HEADER.unpack_from(data)
    p = struct.unpack_from(f"<{2 * n}f", data, HEADER.size)
    return step, stamp, [(p[2 * i], p[2 * i + 1]) for i in range(n)]


def main(path, robots, obstacles):
    steps = {}  # log time of the step's frame -> step record
    order = []
    by_time = {}
    obstacle_updates = []
    factory = DecoderFactory()
    decoders = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, "a summary"
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            if topic == "/murmur/frame":
                step, stamp, p = frame_positions(message.data)
                rec = {"step": step, "stamp": stamp, "p": p, "scene": [], "poses": [], "tf": 0}
                by_time[message.log_time] = rec
                order.append(rec)
                continue
            if not topic.startswith("/murmur/view/"):
                continue
            assert channel.message_encoding == "protobuf", channel
            assert schema.encoding == "protobuf", schema
            assert message.log_time > UNIX_2020_NS, f"{topic}: log time {message.log_time} is no Unix time"
            if channel.id not in decoders:
                decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
            embedded = decoders[channel.id](message.data)
            rec = by_time.get(message.log_time)
            assert rec is not None, f"{topic} at {message.log_time}: no frame at that time"
            if topic == "/murmur/view/obstacles":
                assert schema.name == "foxglove.SceneUpdate"
                u = SceneUpdate.FromString(message.data)
                obstacle_updates.append(u)
            elif topic == "/murmur/view/scene":
                assert schema.name == "foxglove.SceneUpdate"
                u = SceneUpdate.FromString(message.data)
                assert embedded.SerializeToString() == u.SerializeToString()
                rec["scene"].append(u)
            elif topic.startswith("/murmur/view/poses/"):
                assert schema.name == "foxglove.PosesInFrame"
                rec["poses"].append(PosesInFrame.FromString(message.data))
            elif topic == "/murmur/view/tf":
                assert schema.name == "foxglove.FrameTransforms"
                t = FrameTransforms.FromString(message.data)
                assert all(x.parent_frame_id == "world" for x in t.transforms), t
                rec["tf"] += 1
            else:
                raise AssertionError(f"unexpected view topic {topic}")
    assert order, "no frames"
    for rec in order:
        k = rec["step"]
        assert len(rec["scene"]) == 1, f"step {k}: {len(rec['scene'])} scene updates"
        ents = [e for e in rec["scene"][0].entities if e.id.startswith("robot/")]
        assert len(ents) == robots, f"step {k}: {len(ents)} robot entities, want {robots}"
        for i, e in enumerate(ents):
            assert e.id == f"robot/{i}", e.id
            assert e.frame_id == "world"
            c = e.cylinders[0].pose.position
            assert (c.x, c.y) == rec["p"][i], f"step {k} robot {i}: {(c.x, c.y)} != {rec['p'][i]}"
            ts = e.timestamp.seconds * 10**9 + e.timestamp.nanos
            assert ts == rec["stamp"], f"step {k}: entity stamp {ts} != frame stamp {rec['stamp']}"
        poses = [(q.position.x, q.position.y) for m in rec["poses"] for q in m.poses]
        assert len(poses) == robots, f"step {k}: {len(poses)} poses"
        assert sorted(poses) == sorted(rec["p"]), f"step {k}: poses are not the frame's"
        assert rec["tf"] == 1, f"step {k}: {rec['tf']} FrameTransforms"
    assert obstacle_updates, "no obstacles update"
    got = [e for e in obstacle_updates[0].entities if e.id.startswith("obstacle/")]
    assert len(got) == obstacles, f"{len(got)} obstacles, want {obstacles}"
    chunks = summary.statistics.chunk_count
    assert chunks == len(order) + 1, f"{chunks} chunks for {len(order)} steps"
    print(json.dumps({"steps": len(order), "robots": robots, "obstacles": len(got), "chunks": chunks}))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
