"""A Foxglove WebSocket client that is not murmur: subscribe to a live run's scene.

    python live_client.py HOST:PORT MESSAGES

Connects (retrying while the server starts) offering the Foxglove WebSocket protocol under both
its names, the classic `foxglove.websocket.v1` and the SDK's `foxglove.sdk.v1` (the same
protocol, renamed; the foxglove SDK's server, which murmur uses, accepts only the latter), waits for
the advertisement of /murmur/view/scene, subscribes to it and decodes MESSAGES binary message
frames as foxglove.SceneUpdate (Foxglove's compiled schema). Prints one JSON line per message:
the step (from the `clock` entity's metadata) and the robots' positions.
"""

import json
import struct
import sys
import time

from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from websockets.sync.client import connect

TOPIC = "/murmur/view/scene"
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


def open_connection(addr, deadline):
    while True:
        try:
            return connect(f"ws://{addr}", subprotocols=SUBPROTOCOLS, open_timeout=5)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def main(addr, want):
    deadline = time.monotonic() + 60
    with open_connection(addr, deadline) as ws:
        receive(ws, want, deadline)


def receive(ws, want, deadline):
    assert ws.subprotocol in SUBPROTOCOLS, ws.subprotocol
    channel = None
    got = 0
    while got < want:
        assert time.monotonic() < deadline, "timed out"
        msg = ws.recv(timeout=30)
        if isinstance(msg, str):
            m = json.loads(msg)
            if m.get("op") == "advertise" and channel is None:
                for c in m["channels"]:
                    if c["topic"] == TOPIC:
                        assert c["encoding"] == "protobuf", c
                        assert c["schemaName"] == "foxglove.SceneUpdate", c
                        channel = c["id"]
                        sub = {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel}]}
                        ws.send(json.dumps(sub))
            continue
        # Binary: opcode 1 (message data), subscription id, log time, payload.
        op, sub_id, log_time = struct.unpack_from("<BIQ", msg)
        if op != 1:
            continue
        assert sub_id == 7, sub_id
        u = SceneUpdate.FromString(msg[13:])
        robots = [e for e in u.entities if e.id.startswith("robot/")]
        clock = [e for e in u.entities if e.id == "clock"][0]
        meta = {kv.key: kv.value for kv in clock.metadata}
        p = [[e.cylinders[0].pose.position.x, e.cylinders[0].pose.position.y] for e in robots]
        print(json.dumps({"step": int(meta["step"]), "log_time": log_time, "p": p}), flush=True)
        got += 1


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
