"""The world's end of the murmur protocol over iceoryx2's official Python bindings.

Services (``docs/protocol.md``, "Services"), all under the run's prefix ``murmur_<run>_``
and opened with exactly the settings murmur's agents use (``Shared::open`` in
``runtime/src/transport/ipc.rs``; iceoryx2 refuses an open whose settings or types do not
fit the service as created):

* ``frame``: publish-subscribe, payload ``[u32]`` (type ``u32``, dynamic), user header
  ``murmur.FrameHeader.v1``; 1 publisher, N+4 subscribers, N+5 nodes, history 0,
  subscriber buffer 1, safe overflow.
* ``frame_ready``: event; 2 notifiers, N+4 listeners, N+5 nodes.
* ``cmd``: publish-subscribe, payload ``murmur.Command.v1``, no user header; N+4
  publishers, 2 subscribers, N+5 nodes, history 0, subscriber buffer 4, safe overflow.
* ``cmd_ready``: event; N+4 notifiers, 2 listeners, N+5 nodes.

Wake-ups: after every frame the bridge notifies ``frame_ready`` (agents started with
``--wake event`` sleep on it) *and* rings murmur's futex doorbell
(``/dev/shm/murmur_<run>_doorbells``, what agents with the default ``--wake futex`` sleep
on), so agents of either kind work. It sleeps on ``cmd_ready``, which every agent
notifies after every command.
"""

from __future__ import annotations

import ctypes
import gc
import mmap
import os
import platform
import shutil
from dataclasses import dataclass

import iceoryx2 as iox2
import numpy as np

from .protocol import Command, FrameHeader, monotonic_ns

# Ports of every service beyond the robots' own (room for a recorder, a restarted agent).
SPARE_PORTS = 4


def prefix(run_id: str) -> str:
    """The iceoryx2 ``global.prefix`` of run ``run_id``."""
    return f"murmur_{run_id}_"


def config(run_id: str) -> "iox2.config.Config":
    """iceoryx2's defaults (never a config file: a run must not depend on the host's
    iceoryx2.toml) with the run's prefix and dead-node scans off, as murmur's processes
    (``iceoryx2_config`` in ``runtime/src/runs.rs``)."""
    cfg = iox2.config.default()
    cfg.global_cfg.prefix = iox2.FileName.new(prefix(run_id))
    cfg.global_cfg.service.cleanup_dead_nodes_on_open = False
    cfg.global_cfg.node.cleanup_dead_nodes_on_creation = False
    cfg.global_cfg.node.cleanup_dead_nodes_on_destruction = False
    return cfg


@dataclass
class Received:
    """One command as the world took it, with when it took it."""

    robot: int
    step: int
    accel: tuple[float, float]
    frame_stamp_ns: int
    recv_ns: int
    decided_ns: int
    sent_ns: int
    taken_ns: int


class Doorbell:
    """Rings murmur's futex doorbell (``runtime/src/transport/doorbell.rs``): one shared
    page per run; its first 32-bit word is the frame bell's sequence number. The world
    bumps it after every frame and wakes every sleeper with one ``FUTEX_WAKE``."""

    _FUTEX_WAKE = 1
    _SYS_FUTEX = {"x86_64": 202, "aarch64": 98, "arm64": 98}

    def __init__(self, run_id: str):
        nr = self._SYS_FUTEX.get(platform.machine())
        if nr is None:
            raise OSError(f"no futex syscall number for {platform.machine()}: use --no-doorbell")
        self._nr = nr
        self.path = f"/dev/shm/{prefix(run_id)}doorbells"
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            if os.fstat(fd).st_size < 4096:
                os.ftruncate(fd, 4096)
            self._mm = mmap.mmap(fd, 4096, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        finally:
            os.close(fd)
        self._seq = ctypes.c_uint32.from_buffer(self._mm, 0)
        self._libc = ctypes.CDLL(None, use_errno=True)
        self._libc.syscall.restype = ctypes.c_long

    def ring_frame(self) -> None:
        # Only the world writes this word, so a plain aligned store is enough; the wake-up
        # is made unconditionally (one syscall), which also orders the store before any
        # sleeper's re-check, so no wake-up can be lost.
        self._seq.value = (self._seq.value + 1) & 0xFFFFFFFF
        self._libc.syscall(
            ctypes.c_long(self._nr),
            ctypes.c_void_p(ctypes.addressof(self._seq)),
            ctypes.c_int(self._FUTEX_WAKE),
            ctypes.c_int(0x7FFFFFFF),
            None,
            None,
            ctypes.c_int(0),
        )

    def close(self) -> None:
        del self._seq
        self._mm.close()


class RunClaim:
    """Own run ``run_id`` while this object lives, as murmur's world and launcher do
    (``runs::claim`` in ``runtime/src/runs.rs``): an exclusive ``flock`` on
    ``/dev/shm/murmur-claim-<run>`` holding the owner's pid. The kernel drops the lock however
    the process dies; a second world of a live run's id fails at once, naming the owner."""

    def __init__(self, run_id: str):
        import fcntl

        self.path = f"/dev/shm/murmur-claim-{run_id}"
        for _ in range(100):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = os.read(fd, 32).decode(errors="replace").strip()
                os.close(fd)
                raise RuntimeError(
                    f"run id `{run_id}` is in use by a live run" + (f" (pid {owner})" if owner else "")
                ) from None
            # A previous owner unlinks the file as it lets go: if it did so between our open
            # and our lock, we hold a lock nobody else can see; open again.
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.write(fd, str(os.getpid()).encode())
                self._fd = fd
                return
            os.close(fd)
        raise RuntimeError(f"run id `{run_id}`: the claim file {self.path} keeps being replaced")

    def release(self) -> None:
        """Unlink while the lock is held; the lock goes with the descriptor."""
        fd, self._fd = getattr(self, "_fd", None), None
        if fd is not None:
            try:
                os.remove(self.path)
            except OSError:
                pass
            os.close(fd)


class RunMember:
    """Membership of run ``run_id`` while this object lives, as murmur's world and agents hold
    it (``runs::RunMember`` in ``runtime/src/runs.rs``): a shared ``flock`` on
    ``/dev/shm/murmur-members-<run>``, taken before any file of the run is created. murmur's
    processes remove a run's files on the way out only when they can lock that file alone, so
    agents that leave first never clean up under a live bridge world."""

    def __init__(self, run_id: str):
        import fcntl
        import time

        self.path = f"/dev/shm/murmur-members-{run_id}"
        deadline = time.monotonic() + 5.0
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                # The run's last process is cleaning up: wait for it.
                os.close(fd)
                if time.monotonic() > deadline:
                    raise RuntimeError(f"run id `{run_id}`: {self.path} stays locked") from None
                time.sleep(0.005)
                continue
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                self._fd = fd
                return
            os.close(fd)

    def release(self) -> None:
        """Let go; the last member out removes the membership file (the bridge removes the
        run's own files itself, see ``cleanup``)."""
        import fcntl

        fd, self._fd = getattr(self, "_fd", None), None
        if fd is None:
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            os.remove(self.path)
        except OSError:
            pass
        os.close(fd)


class WorldPort:
    """The world's ports of run ``run_id`` for ``n_robots`` robots and frames of
    ``frame_words`` payload words."""

    def __init__(self, run_id: str, n_robots: int, frame_words: int, doorbell: bool = True):
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self.run_id = run_id
        self.cfg = config(run_id)
        self.words = frame_words
        self.node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new("world"))
            .config(self.cfg)
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        ports = n_robots + SPARE_PORTS
        svc = lambda name: self.node.service_builder(iox2.ServiceName.new(name))  # noqa: E731
        self.frame = (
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
        self.frame_ready = (
            svc("frame_ready")
            .event()
            .max_notifiers(2)
            .max_listeners(ports)
            .max_nodes(ports + 1)
            .open_or_create()
        )
        self.cmd = (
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
        self.cmd_ready = (
            svc("cmd_ready")
            .event()
            .max_notifiers(ports)
            .max_listeners(2)
            .max_nodes(ports + 1)
            .open_or_create()
        )
        self.publisher = (
            self.frame.publisher_builder()
            .initial_max_slice_len(frame_words)
            .allocation_strategy(iox2.AllocationStrategy.Static)
            .max_loaned_samples(1)
            .backpressure_strategy(iox2.BackpressureStrategy.DiscardData)
            .create()
        )
        self.notifier = self.frame_ready.notifier_builder().create()
        self.subscriber = self.cmd.subscriber_builder().create()
        self.listener = self.cmd_ready.listener_builder().create()
        self.bell = Doorbell(run_id) if doorbell else None
        # How many listeners the last frame notification reached.
        self.listeners_reached = 0

    def publish(self, h: FrameHeader, fill) -> int:
        """Loan a frame sample, write the header and let ``fill(words)`` write the payload
        in place (``words``: a numpy uint32 view of the shared memory), stamp it, send it,
        wake the agents. Returns the stamp (CLOCK_MONOTONIC ns)."""
        sample = self.publisher.loan_slice_uninit(self.words)
        words = np.ctypeslib.as_array(
            (ctypes.c_uint32 * self.words).from_address(sample.payload_ptr)
        )
        fill(words)
        del words
        hdr = sample.user_header().contents
        ctypes.memmove(ctypes.addressof(hdr), ctypes.addressof(h), ctypes.sizeof(FrameHeader))
        stamp = monotonic_ns()
        hdr.stamp_ns = stamp
        sample.assume_init().send()
        if self.bell is not None:
            self.bell.ring_frame()
        self.listeners_reached = self.notifier.notify()
        return stamp

    def receive(self) -> Received | None:
        """A command that has arrived, if any (non-blocking)."""
        s = self.subscriber.receive()
        if s is None:
            return None
        c = s.payload().contents
        r = Received(
            robot=c.robot,
            step=c.step,
            accel=(c.accel[0], c.accel[1]),
            frame_stamp_ns=c.frame_stamp_ns,
            recv_ns=c.recv_ns,
            decided_ns=c.decided_ns,
            sent_ns=c.sent_ns,
            taken_ns=monotonic_ns(),
        )
        del c
        s.delete()
        return r

    def wait(self, timeout_s: float) -> None:
        """Sleep until an agent notifies ``cmd_ready`` or ``timeout_s`` passed."""
        if timeout_s <= 0:
            return
        try:
            self.listener.timed_wait(iox2.Duration.from_micros(max(1, int(timeout_s * 1e6))))
        except iox2.ListenerWaitError:
            pass  # a signal: a wake-up like any other

    def dead_agents(self) -> list[int]:
        """Robots whose agent's iceoryx2 node is dead (a file-lock check: a killed process
        shows as dead at once). Their stale resources are removed on the way."""
        dead = []
        for state in iox2.Node.list(iox2.ServiceType.Ipc, self.cfg):
            if not isinstance(state, iox2.NodeState.Dead):
                continue
            view = state[0]
            details = view.details
            name = details.name.as_str() if details is not None else ""
            try:
                view.try_remove_stale_resources()
            except iox2.NodeCleanupFailure:
                pass  # best effort: another process may be cleaning it already
            if name.startswith("agent-") and name[6:].isdigit():
                dead.append(int(name[6:]))
        return dead

    def alive_agents(self) -> list[int]:
        """Robots whose agent's node is alive."""
        alive = []
        for state in iox2.Node.list(iox2.ServiceType.Ipc, self.cfg):
            if isinstance(state, iox2.NodeState.Alive):
                details = state[0].details
                name = details.name.as_str() if details is not None else ""
                if name.startswith("agent-") and name[6:].isdigit():
                    alive.append(int(name[6:]))
        return alive

    def close(self) -> None:
        """Release every port, service and the node (then :func:`cleanup` may run)."""
        for port in ("publisher", "notifier", "subscriber", "listener"):
            obj = getattr(self, port, None)
            if obj is not None:
                obj.delete()
                setattr(self, port, None)
        if self.bell is not None:
            self.bell.close()
            self.bell = None
        for name in ("frame", "frame_ready", "cmd", "cmd_ready", "node"):
            setattr(self, name, None)
        gc.collect()


def cleanup(run_id: str) -> int:
    """Remove every shared-memory and iceoryx2 file of run ``run_id`` (when its processes
    are gone), as ``murmur_runtime::runs::cleanup`` does: ``/dev/shm/<prefix>*``
    (data segments, connections, dynamic configs, the doorbell page), ``/tmp/iceoryx2/
    <prefix>*`` (the per-prefix management file that iceoryx2 leaves even after a clean
    exit), ``/tmp/iceoryx2/*/<prefix>*`` (static service configs, node monitors, event
    sockets), ``/dev/shm/murmur-shared-<run>.*`` (segments the agents map) and the files of this run in ``/tmp/iceoryx2/nodes/<node id>/`` (a killed
    node's), removing such a node directory once empty. Returns how many entries it
    removed."""
    pre = prefix(run_id)

    def remove_matching(d: str) -> int:
        try:
            names = os.listdir(d)
        except OSError:
            return 0
        n = 0
        for name in names:
            if name.startswith(pre):
                path = os.path.join(d, name)
                try:
                    if os.path.isdir(path) and not os.path.islink(path):
                        shutil.rmtree(path)
                    else:
                        os.remove(path)
                    n += 1
                except OSError:
                    pass
        return n

    removed = remove_matching("/dev/shm")
    # The run's read-only segments that its agents map (a learned policy's weights):
    # ``/dev/shm/murmur-shared-<run>.<name>`` (run ids have no '.').
    shared = f"murmur-shared-{run_id}."
    try:
        for name in os.listdir("/dev/shm"):
            if name.startswith(shared):
                try:
                    os.remove(os.path.join("/dev/shm", name))
                    removed += 1
                except OSError:
                    pass
    except OSError:
        pass
    root = "/tmp/iceoryx2"
    removed += remove_matching(root)
    subdirs = []
    try:
        subdirs = [os.path.join(root, d) for d in os.listdir(root)]
    except OSError:
        pass
    for d in subdirs:
        if os.path.isdir(d):
            removed += remove_matching(d)
    nodes = os.path.join(root, "nodes")
    try:
        node_dirs = [os.path.join(nodes, d) for d in os.listdir(nodes)]
    except OSError:
        node_dirs = []
    for d in node_dirs:
        if os.path.isdir(d):
            k = remove_matching(d)
            removed += k
            if k:
                try:
                    os.rmdir(d)
                except OSError:
                    pass
    return removed
