"""A run as ``murmur describe --json`` reports it: config hash, parameters, initial state,
each flock's target motion, obstacles.

Only murmur can compute the ``config_hash`` (an FNV-1a fingerprint of the resolved scenario
the agents are started with) and draw a scenario's random obstacles and spawns for a seed,
so the bridge takes them from ``murmur describe`` (see ``docs/protocol.md``, "What the
world must know"). A lab with real robots needs only ``config_hash``, ``n_robots``,
``n_flocks``, the flock of each robot and the targets; the rest is for the simulated
backend.
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

f32 = np.float32


def _glam_len(d: np.ndarray) -> np.float32:
    # glam: sqrt(x*x + y*y) in f32, each operation rounded.
    return np.sqrt(f32(d[0] * d[0]) + f32(d[1] * d[1]), dtype=np.float32)


@dataclass
class Target:
    """How one flock's target (p_c, v_c) moves with time, evaluated in float32 the way
    murmur's world does (so a frame's targets match murmur's bit for bit)."""

    kind: str  # "line" or "path"
    start: np.ndarray = field(default_factory=lambda: np.zeros(2, np.float32))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2, np.float32))
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    speed: np.float32 = f32(0)
    closed: bool = False
    cumulative: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    @staticmethod
    def from_json(d: dict[str, Any]) -> "Target":
        if d["kind"] == "line":
            return Target(
                "line",
                start=np.array(d["start"], np.float32),
                velocity=np.array(d["velocity"], np.float32),
            )
        if d["kind"] == "path":
            # A closed path's points already end with its first point (murmur describe
            # reports the loop explicitly).
            pts = np.array(d["points"], np.float32)
            cum = [f32(0)]
            for a, b in zip(pts[:-1], pts[1:]):
                cum.append(f32(cum[-1] + _glam_len(a - b)))
            return Target(
                "path",
                points=pts,
                speed=f32(d["speed"]),
                closed=bool(d["closed"]),
                cumulative=np.array(cum, np.float32),
            )
        raise ValueError(f"unknown target kind {d['kind']!r}")

    def at(self, t: np.float32) -> np.ndarray:
        """(p_c.x, p_c.y, v_c.x, v_c.y) at time ``t`` seconds (float32)."""
        t = f32(t)
        if self.kind == "line":
            p = self.start + self.velocity * t
            return np.array([p[0], p[1], self.velocity[0], self.velocity[1]], np.float32)
        length = self.cumulative[-1]
        s = f32(self.speed * t)
        if self.closed:
            s = f32(np.fmod(s, length))
            if s < 0:
                s = f32(s + length)
        elif s >= length:
            p = self.points[-1]
            return np.array([p[0], p[1], 0, 0], np.float32)
        seg = int(np.searchsorted(self.cumulative, s, side="right"))
        seg = min(max(seg, 1), len(self.points) - 1) - 1
        d = self.points[seg + 1] - self.points[seg]
        direction = d * f32(f32(1) / _glam_len(d))
        p = self.points[seg] + direction * f32(s - self.cumulative[seg])
        v = direction * self.speed
        return np.array([p[0], p[1], v[0], v[1]], np.float32)


@dataclass
class Circle:
    center: np.ndarray
    radius: float


@dataclass
class Polygon:
    points: np.ndarray  # (K, 2), counter-clockwise

    def contains(self, q: np.ndarray) -> bool:
        """Even-odd rule point-in-polygon test."""
        x, y = float(q[0]), float(q[1])
        inside = False
        pts = self.points
        for k in range(len(pts)):
            (x1, y1), (x2, y2) = pts[k], pts[(k + 1) % len(pts)]
            if (y1 > y) != (y2 > y):
                xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
                if x < xc:
                    inside = not inside
        return inside


@dataclass
class Params:
    dt: float
    a_max: float
    v_max: float
    radius: float
    stop_time: float
    d_in: float
    d_o_max: float

    @staticmethod
    def from_json(d: dict[str, Any]) -> "Params":
        ph, op = d["physics"], d["open"]
        return Params(
            dt=ph["dt"],
            a_max=ph["a_max"],
            v_max=ph["v_max"],
            radius=ph["radius"],
            stop_time=ph["stop_time"],
            d_in=op["d_in"],
            d_o_max=op["d_o_max"],
        )


@dataclass
class Run:
    """Everything ``murmur describe --json`` says about a run."""

    raw: dict[str, Any]
    config_hash: int
    n_robots: int
    n_flocks: int
    steps: int | None
    params: Params
    targets: list[Target]
    circles: list[Circle]
    polygons: list[Polygon]
    walls: np.ndarray  # (W, 2, 2)
    p: np.ndarray  # (N, 2) float32, initial
    v: np.ndarray
    flock: np.ndarray  # (N,) uint16
    status: np.ndarray  # (N,) uint8
    lidar: np.ndarray  # (N, 32) float32, as murmur's world sensed the initial state
    state_targets: np.ndarray  # (F, 4) float32
    step: int
    time: float
    agent_flags: list[str]

    @staticmethod
    def from_json(d: dict[str, Any]) -> "Run":
        if d.get("describe_version") != 1 or d.get("msg_version") != 1:
            raise ValueError(
                "this bridge speaks describe_version 1 / msg_version 1, got "
                f"{d.get('describe_version')} / {d.get('msg_version')}"
            )
        s = d["state"]
        circles, polygons = [], []
        for o in d["obstacles"]:
            if o["kind"] == "circle":
                circles.append(Circle(np.array(o["center"], float), float(o["radius"])))
            else:
                polygons.append(Polygon(np.array(o["points"], float)))
        walls = np.array(d["walls"], float).reshape(-1, 2, 2)
        n = d["n_robots"]
        return Run(
            raw=d,
            config_hash=int(d["config_hash"]),
            n_robots=n,
            n_flocks=d["n_flocks"],
            steps=None,
            params=Params.from_json(d["params"]),
            targets=[Target.from_json(t) for t in d["targets"]],
            circles=circles,
            polygons=polygons,
            walls=walls,
            p=np.array(s["p"], np.float32).reshape(n, 2),
            v=np.array(s["v"], np.float32).reshape(n, 2),
            flock=np.array(s["flock"], np.uint16),
            status=np.array(s["status"], np.uint8),
            lidar=np.array(s["lidar"], np.float32).reshape(n, 32),
            state_targets=np.array(s["targets"], np.float32).reshape(-1, 4),
            step=int(s["step"]),
            time=float(s["time"]),
            agent_flags=list(d.get("agent_flags", [])),
        )

    def targets_at(self, t: float) -> np.ndarray:
        """Every flock's (p_c, v_c) at time ``t``, shape (F, 4)."""
        return np.stack([tg.at(f32(t)) for tg in self.targets]).astype(np.float32)


def load(path: str) -> Run:
    """Read a ``murmur describe --json`` output file (``-``: standard input)."""
    if path == "-":
        import sys

        return Run.from_json(json.load(sys.stdin))
    with open(path) as f:
        return Run.from_json(json.load(f))


def describe(murmur: str, flags: Sequence[str]) -> Run:
    """Run ``murmur describe <flags> --json`` and read its answer."""
    out = subprocess.run(
        [murmur, "describe", *flags, "--json"], check=False, capture_output=True, text=True
    )
    if out.returncode != 0:
        raise RuntimeError(f"murmur describe {' '.join(flags)} failed: {out.stderr.strip()}")
    return Run.from_json(json.loads(out.stdout))
