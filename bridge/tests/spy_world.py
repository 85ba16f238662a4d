"""Stand in for all N agents of a real ``murmur world`` and print its first frame's bytes.

    python bridge/tests/spy_world.py RUN N

Opens the agents' side of the run's services with murmur's settings (``docs/protocol.md``),
says hello for robots 0..N-1 every 50 ms until the first frame comes, prints that frame's
header and payload as hex (one JSON object), answers it with a zero command for every
robot so the world (started with ``--steps 1``) can finish, and waits for the shutdown
frame. ``tests/bridge.rs`` compares the bytes with ``murmur describe`` and the bridge's
encoder: what murmur's world puts on the wire is what the bridge would.
"""

import ctypes
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import iceoryx2 as iox2  # noqa: E402

from murmur_bridge.protocol import HELLO_STEP, MSG_VERSION, Command, FrameHeader, monotonic_ns  # noqa: E402
from murmur_bridge.transport import SPARE_PORTS, config  # noqa: E402


def main() -> int:
    run, n = sys.argv[1], int(sys.argv[2])
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    cfg = config(run)
    node = (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new("spy"))
        .config(cfg)
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )
    ports = n + SPARE_PORTS
    svc = lambda name: node.service_builder(iox2.ServiceName.new(name))  # noqa: E731
    frame = (
        svc("frame")
        .publish_subscribe(iox2.Slice[ctypes.c_uint32])
        .user_header(FrameHeader)
        .max_publishers(1)
        .max_subscribers(ports)
        .max_nodes(ports + 1)
        .history_size(0)
        .subscriber_max_buffer_size(1)
        .enable_safe_overflow(True)
        .open_or_create()
    )
    cmd = (
        svc("cmd")
        .publish_subscribe(Command)
        .max_publishers(ports)
        .max_subscribers(2)
        .max_nodes(ports + 1)
        .history_size(0)
        .subscriber_max_buffer_size(4)
        .enable_safe_overflow(True)
        .open_or_create()
    )
    cmd_ready = (
        svc("cmd_ready").event().max_notifiers(ports).max_listeners(2).max_nodes(ports + 1).open_or_create()
    )
    sub = frame.subscriber_builder().buffer_size(1).create()
    # One publisher per robot, as every agent has its own: the world's subscriber keeps only
    # the newest 4 samples of each publisher (buffer 4, safe overflow), so one publisher
    # sending 6 hellos in a burst would lose 2.
    pubs = [
        cmd.publisher_builder().max_loaned_samples(1).backpressure_strategy(iox2.BackpressureStrategy.DiscardData).create()
        for _ in range(n)
    ]
    notifier = cmd_ready.notifier_builder().create()
    incarnation = monotonic_ns()

    def send(robot: int, step: int, recv_ns: int = 0) -> None:
        c = Command(version=MSG_VERSION, robot=robot, step=step, recv_ns=recv_ns, sent_ns=monotonic_ns())
        pubs[robot].send_copy(c)
        notifier.notify()

    def next_frame(timeout: float):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            s = sub.receive()
            if s is not None:
                h = FrameHeader.from_buffer_copy(ctypes.string_at(s.user_header_ptr, ctypes.sizeof(FrameHeader)))
                words = s.header.number_of_elements
                payload = ctypes.string_at(s.payload_ptr, 4 * words)
                s.delete()
                return h, payload
            time.sleep(0.001)
        return None

    got = None
    t0 = time.monotonic()
    while got is None and time.monotonic() - t0 < 30:
        for i in range(n):
            send(i, HELLO_STEP, incarnation + i)
        got = next_frame(0.05)
    if got is None:
        print("spy: no frame from the world within 30 s", file=sys.stderr)
        return 2
    h, payload = got
    print(
        json.dumps(
            {
                "header_hex": ctypes.string_at(ctypes.addressof(h), 48).hex(),
                "stamp_ns": h.stamp_ns,
                "step": h.step,
                "payload_hex": payload.hex(),
            }
        ),
        flush=True,
    )
    for i in range(n):
        send(i, h.step)
    # Wait for the shutdown frame, then leave.
    t0 = time.monotonic()
    while time.monotonic() - t0 < 10:
        f = next_frame(0.5)
        if f is not None and f[0].shutdown:
            break
    for p in (*pubs, notifier, sub):
        p.delete()
    return 0


if __name__ == "__main__":
    sys.exit(main())
