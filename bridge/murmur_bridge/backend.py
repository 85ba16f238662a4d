"""The robots behind the bridge: a pluggable backend.

The bridge owns the protocol (frames, commands, failures, timing); a backend owns the
robots. It has two duties (see :class:`Backend`):

* ``read_state()``: every robot's position, velocity, 32 LiDAR sector distances and the
  world-side status bits (``STATUS_STOPPED``, ``STATUS_COLLIDED``; the bridge adds
  ``STATUS_FAILED`` itself);
* ``send(accel, dt)``: apply one acceleration per robot (m/s^2, world frame) for the next
  ``dt`` seconds.

:class:`DoubleIntegrator` is the default (and what the tests use): murmur's own robot
model in numpy. :class:`MocapDrones` is the stub a lab fills in with its motion-capture
reader and drone sender.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from . import lidar
from .protocol import STATUS_COLLIDED, STATUS_STOPPED
from .scenario import Run

f32 = np.float32
_FNV_OFFSET, _FNV_PRIME = 0xCBF29CE484222325, 0x100000001B3


@dataclass
class State:
    """What a backend reports, every control period or motion-capture tick."""

    p: np.ndarray  # (N, 2) m, world frame
    v: np.ndarray  # (N, 2) m/s
    lidar: np.ndarray  # (N, 32) m, sector k centred on azimuth k*pi/16, capped at d_o_max
    status: np.ndarray  # (N,) uint8: STATUS_STOPPED | STATUS_COLLIDED bits (world side)


class Backend(ABC):
    """The robots. The bridge calls ``read_state`` before every frame and ``send`` once per
    step (lock-step) or tick (real time), always with all N robots, in robot-id order.
    """

    @abstractmethod
    def read_state(self) -> State:
        """The robots' state now."""

    @abstractmethod
    def send(self, accel: np.ndarray, dt: float) -> None:
        """Apply ``accel`` (N, 2) m/s^2 for the next ``dt`` s. Rows the bridge brakes are
        ``-v`` (the protocol's failsafe). A real robot may integrate it into a velocity
        set-point ``v + a*dt``."""

    def close(self) -> None:
        """The run is over (land, disarm, close the radio). Default: nothing."""


def _clamp_length_max(x: np.ndarray, m: np.float32) -> np.ndarray:
    """glam's ``clamp_length_max`` row by row, in float32."""
    l2 = x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1]
    over = l2 > f32(m * m)
    if over.any():
        x = x.copy()
        x[over] = m * (x[over] / np.sqrt(l2[over])[:, None])
    return x


class DoubleIntegrator(Backend):
    """murmur's robot model in numpy: ``p' = v, v' = a``, semi-implicit Euler with
    ``|a| <= a_max``, ``|v| <= v_max`` (float32, in the order murmur's world computes it),
    exact LiDAR sectors (:mod:`.lidar`), and the contact rule: a robot whose disk touches an
    obstacle or a robot of another flock stops for ``stop_time`` (``STATUS_STOPPED``) and
    is marked ``STATUS_COLLIDED``, as are two robots closer than twice the radius.
    """

    def __init__(self, run: Run, dt: float | None = None):
        prm = run.params
        self.dt = f32(prm.dt if dt is None else dt)
        self.a_max, self.v_max = f32(prm.a_max), f32(prm.v_max)
        self.r, self.range = float(prm.radius), float(prm.d_o_max)
        self.stop_steps = int(round(prm.stop_time / float(self.dt)))
        self.flock = run.flock.copy()
        self.p = run.p.astype(np.float32).copy()
        self.v = run.v.astype(np.float32).copy()
        self.circles = np.array(
            [[c.center[0], c.center[1], c.radius] for c in run.circles], float
        ).reshape(-1, 3)
        edges = [lidar.polygon_edges(pg.points) for pg in run.polygons]
        self.segments = np.concatenate(edges + [run.walls.reshape(-1, 2, 2)], axis=0)
        self.polygons = [pg.points for pg in run.polygons]
        # The world's status bits of the described state (a contact at the start counts).
        self.status = (run.status & (STATUS_STOPPED | STATUS_COLLIDED)).astype(np.uint8)
        self.stop_left = np.where(self.status & STATUS_STOPPED, self.stop_steps, 0)
        self.touching = np.zeros(len(self.p), bool)
        self._hash = _FNV_OFFSET
        self._sense(initial=True)

    def _sense(self, initial: bool = False) -> None:
        self.lidar = lidar.scan(
            self.p, self.flock, self.r, self.range, self.circles, self.segments, self.polygons
        ).astype(np.float32)
        touching = self.lidar.min(axis=1) < self.r
        onset = touching & ~self.touching
        if not initial:
            self.status[onset] |= STATUS_COLLIDED
            self.stop_left[onset] = self.stop_steps
            self.v[onset] = 0
        self.touching = touching
        d = self.p[:, None, :].astype(float) - self.p[None, :, :]
        close = (d * d).sum(-1) < 4 * self.r * self.r
        np.fill_diagonal(close, False)
        self.status[close.any(axis=1)] |= STATUS_COLLIDED
        self.status = (self.status & ~np.uint8(STATUS_STOPPED)) | np.where(
            self.stop_left > 0, STATUS_STOPPED, 0
        ).astype(np.uint8)
        # murmur's trajectory hash: FNV-1a 64 over every state's p, v bits (robot order).
        h = self._hash
        for b in np.concatenate([self.p, self.v], axis=1).astype("<f4").tobytes():
            h = ((h ^ b) * _FNV_PRIME) & 0xFFFFFFFFFFFFFFFF
        self._hash = h

    def trajectory_hash(self) -> str:
        """murmur's ``trajectory_hash`` of the states so far (the initial one included):
        equal to ``murmur run``'s exactly when the trajectories are equal bit for bit."""
        return f"{self._hash:016x}"

    def read_state(self) -> State:
        return State(self.p.copy(), self.v.copy(), self.lidar.copy(), self.status.copy())

    def send(self, accel: np.ndarray, dt: float) -> None:
        dt = f32(dt)
        a = np.asarray(accel, dtype=np.float32).reshape(-1, 2)
        a = np.where(np.isfinite(a).all(axis=1)[:, None], a, f32(0)).astype(np.float32)
        a = _clamp_length_max(a, self.a_max)
        stopped = self.stop_left > 0
        self.stop_left[stopped] -= 1
        a[stopped] = 0
        v = _clamp_length_max((self.v + a * dt).astype(np.float32), self.v_max)
        v[stopped] = 0
        self.v = v
        self.p = (self.p + self.v * dt).astype(np.float32)
        self._sense()


class MocapDrones(Backend):
    """The stub a lab fills in: motion capture in, drone commands out.

    A minimal Crazyflie + Vicon/OptiTrack version looks like::

        class MyLab(MocapDrones):
            def __init__(self, run, uris, mocap):
                super().__init__(run)
                self.cfs = [connect(uri) for uri in uris]   # e.g. cflib SyncCrazyflie
                self.mocap = mocap                          # e.g. a motioncapture client

            def read_poses(self):
                # (N, 2) positions and (N, 2) velocities in the scenario's frame, metres,
                # robot i = the drone of agent i (same order as murmur describe's robots)
                return self.mocap.positions_xy(), self.mocap.velocities_xy()

            def send_velocity(self, v_set):
                for cf, (vx, vy) in zip(self.cfs, v_set):
                    cf.commander.send_hover_setpoint(vx, vy, 0.0, 0.5)

    LiDAR: drones without a range sensor get the 32 sectors computed from the scenario's
    obstacle map and the other flocks' mocap positions (what :meth:`read_state` does
    here); a drone with a real scanner replaces ``lidar`` by its own 32 wedge minima.
    Accelerations become velocity set-points ``v + a*dt`` clamped to ``v_max``, which is
    what small drones take; braking (``a = -v``) becomes a set-point of zero.
    """

    def __init__(self, run: Run):
        self.run = run
        prm = run.params
        self.r, self.range, self.v_max = prm.radius, prm.d_o_max, prm.v_max
        self.circles = np.array(
            [[c.center[0], c.center[1], c.radius] for c in run.circles], float
        ).reshape(-1, 3)
        edges = [lidar.polygon_edges(pg.points) for pg in run.polygons]
        self.segments = np.concatenate(edges + [run.walls.reshape(-1, 2, 2)], axis=0)
        self.polygons = [pg.points for pg in run.polygons]
        self._v = np.zeros((run.n_robots, 2))

    def read_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) positions (m) and (N, 2) velocities (m/s) from motion capture."""
        raise NotImplementedError("MocapDrones.read_poses: plug in your motion-capture reader")

    def send_velocity(self, v_set: np.ndarray) -> None:
        """Send each drone its (N, 2) velocity set-point (m/s)."""
        raise NotImplementedError("MocapDrones.send_velocity: plug in your drone sender")

    def read_state(self) -> State:
        p, v = self.read_poses()
        p, v = np.asarray(p, float), np.asarray(v, float)
        self._v = v
        sectors = lidar.scan(
            p, self.run.flock, self.r, self.range, self.circles, self.segments, self.polygons
        )
        # Contacts are the lab's safety layer's business; report none.
        status = np.zeros(len(p), np.uint8)
        return State(p.astype(np.float32), v.astype(np.float32), sectors.astype(np.float32), status)

    def send(self, accel: np.ndarray, dt: float) -> None:
        v_set = self._v + np.asarray(accel, float) * dt
        speed = np.linalg.norm(v_set, axis=1, keepdims=True)
        v_set = np.where(speed > self.v_max, v_set * self.v_max / np.maximum(speed, 1e-9), v_set)
        self.send_velocity(v_set)
