"""The murmur swarm protocol's messages, layout version 1, in ctypes and numpy.

Everything here is specified in ``docs/protocol.md`` (the reference; this module and
``runtime/include/murmur_msgs.h`` follow it). Little-endian, IEEE-754, CLOCK_MONOTONIC
nanosecond stamps. The iceoryx2 type names (``type_name()``) are what the Rust side
declares with ``#[type_name(..)]``; iceoryx2 refuses to connect ports whose names,
sizes or alignments differ.
"""

from __future__ import annotations

import ctypes
import time
from dataclasses import dataclass

import numpy as np

MSG_VERSION = 1
N_SECTORS = 32
N_ACTIONS = 130

# Status bits of a robot in a frame.
STATUS_STOPPED = 1  # stopped after touching an obstacle (for stop_time seconds)
STATUS_COLLIDED = 2  # collided at least once this episode
STATUS_FAILED = 4  # its controller (agent) is gone: the world brakes it

# Command.step of an agent's hello ("my ports exist, I am ready").
HELLO_STEP = 2**64 - 1


class FrameHeader(ctypes.Structure):
    """User header of every frame sample (48 bytes, alignment 8)."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("n_robots", ctypes.c_uint32),
        ("n_flocks", ctypes.c_uint32),
        ("config_hash", ctypes.c_uint32),
        ("step", ctypes.c_uint64),
        ("sim_time", ctypes.c_double),
        ("stamp_ns", ctypes.c_uint64),
        ("shutdown", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "murmur.FrameHeader.v1"


class Command(ctypes.Structure):
    """Agent i -> world: its acceleration for one step, with latency stamps (56 bytes)."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("robot", ctypes.c_uint32),
        ("step", ctypes.c_uint64),
        ("accel", ctypes.c_float * 2),
        ("frame_stamp_ns", ctypes.c_uint64),
        ("recv_ns", ctypes.c_uint64),
        ("decided_ns", ctypes.c_uint64),
        ("sent_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "murmur.Command.v1"


class DistMsg(ctypes.Structure):
    """Agent i -> its neighbours: its action distribution of one step (544 bytes).

    The world never needs it (agents exchange it among themselves); it is here so that
    the layout is complete.
    """

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("robot", ctypes.c_uint32),
        ("step", ctypes.c_uint64),
        ("stamp_ns", ctypes.c_uint64),
        ("probs", ctypes.c_float * N_ACTIONS),
    ]

    @staticmethod
    def type_name() -> str:
        return "murmur.DistMsg.v1"


assert ctypes.sizeof(FrameHeader) == 48 and ctypes.alignment(FrameHeader) == 8
assert ctypes.sizeof(Command) == 56 and ctypes.alignment(Command) == 8
assert ctypes.sizeof(DistMsg) == 544


def monotonic_ns() -> int:
    """CLOCK_MONOTONIC in ns: the clock every stamp of the protocol uses."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


@dataclass(frozen=True)
class FrameLayout:
    """Word offsets of the arrays inside a frame payload (``u32`` words).

    Structure of arrays, for N robots and F flocks::

        p       f32[N][2]    at 0
        v       f32[N][2]    at 2N
        lidar   f32[N][32]   at 4N            (sector k centred on azimuth k*pi/16)
        targets f32[F][4]    at 36N           (p_c.x, p_c.y, v_c.x, v_c.y)
        flock   u16[N]       at 36N + 4F      (two per word, zero padded)
        status  u8[N]        at 36N + 4F + ceil(N/2)   (four per word, zero padded)
        total   36N + 4F + ceil(N/2) + ceil(N/4) words
    """

    n_robots: int
    n_flocks: int

    @property
    def v(self) -> int:
        return 2 * self.n_robots

    @property
    def lidar(self) -> int:
        return 4 * self.n_robots

    @property
    def targets(self) -> int:
        return self.lidar + N_SECTORS * self.n_robots

    @property
    def flock(self) -> int:
        return self.targets + 4 * self.n_flocks

    @property
    def status(self) -> int:
        return self.flock + (self.n_robots + 1) // 2

    @property
    def words(self) -> int:
        return self.status + (self.n_robots + 3) // 4

    @property
    def bytes(self) -> int:
        return 4 * self.words

    def write(
        self,
        out: np.ndarray,
        p: np.ndarray,
        v: np.ndarray,
        lidar: np.ndarray,
        targets: np.ndarray,
        flock: np.ndarray,
        status: np.ndarray,
    ) -> None:
        """Encode a swarm state into ``out``, a ``uint32`` array of exactly ``self.words``.

        ``p``, ``v``: (N, 2) m and m/s; ``lidar``: (N, 32) m; ``targets``: (F, 4)
        (p_c, v_c); ``flock``: (N,) flock ids; ``status``: (N,) STATUS_* bits. Floats are
        stored as float32. ``out`` may be the loaned shared-memory sample itself.
        """
        n, f = self.n_robots, self.n_flocks
        if out.dtype != np.uint32 or out.shape != (self.words,):
            raise ValueError(f"payload must be uint32[{self.words}], got {out.dtype}{out.shape}")
        f32 = out.view(np.float32)
        f32[0 : 2 * n] = np.asarray(p, dtype=np.float32).reshape(n * 2)
        f32[self.v : self.v + 2 * n] = np.asarray(v, dtype=np.float32).reshape(n * 2)
        f32[self.lidar : self.targets] = np.asarray(lidar, dtype=np.float32).reshape(
            n * N_SECTORS
        )
        f32[self.targets : self.flock] = np.asarray(targets, dtype=np.float32).reshape(f * 4)
        fl = out[self.flock : self.status].view(np.uint16)
        fl[:n] = np.asarray(flock, dtype=np.uint16)
        fl[n:] = 0
        st = out[self.status : self.words].view(np.uint8)
        st[:n] = np.asarray(status, dtype=np.uint8)
        st[n:] = 0

    def encode(self, **state: np.ndarray) -> np.ndarray:
        """``write`` into a new array; returns it."""
        out = np.zeros(self.words, dtype=np.uint32)
        self.write(out, **state)
        return out

    def read(self, words: np.ndarray) -> dict[str, np.ndarray]:
        """Decode a payload (copies): the inverse of ``write``."""
        n, f = self.n_robots, self.n_flocks
        words = np.asarray(words, dtype=np.uint32)
        if words.shape != (self.words,):
            raise ValueError(f"payload has {words.shape[0]} words, expected {self.words}")
        f32 = words.view(np.float32)
        return {
            "p": f32[0 : 2 * n].reshape(n, 2).copy(),
            "v": f32[self.v : self.v + 2 * n].reshape(n, 2).copy(),
            "lidar": f32[self.lidar : self.targets].reshape(n, N_SECTORS).copy(),
            "targets": f32[self.targets : self.flock].reshape(f, 4).copy(),
            "flock": words[self.flock : self.status].view(np.uint16)[:n].copy(),
            "status": words[self.status : self.words].view(np.uint8)[:n].copy(),
        }


def header(
    n_robots: int,
    n_flocks: int,
    config_hash: int,
    step: int,
    sim_time: float,
    shutdown: bool = False,
    stamp_ns: int = 0,
) -> FrameHeader:
    """A frame header of layout version ``MSG_VERSION``."""
    return FrameHeader(
        version=MSG_VERSION,
        n_robots=n_robots,
        n_flocks=n_flocks,
        config_hash=config_hash,
        step=step,
        sim_time=sim_time,
        stamp_ns=stamp_ns,
        shutdown=1 if shutdown else 0,
    )


def header_bytes(h: FrameHeader) -> bytes:
    return ctypes.string_at(ctypes.addressof(h), ctypes.sizeof(h))
