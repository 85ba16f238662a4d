"""The world's side of a murmur run: lock-step and real time, as ``murmur world`` has them.

Lock-step (``murmur world --mode lockstep``): publish frame k, wait for every live robot's
command of step k, apply them, repeat. A robot whose agent died (iceoryx2 node monitor,
asked once a step has waited ``probe_after``) or stayed silent for ``step_timeout`` is
marked ``STATUS_FAILED`` and braked (a = -v) from then on; a restarted agent's hello makes
it drive again from the next step.

Real time (``murmur world --mode realtime``): the world ticks at ``rate_hz`` (motion
capture, 120 Hz) on its own clock, integrating ``dt = 1/rate_hz`` with a zero-order hold
of each robot's newest command; agents decide at ``control_hz`` on theirs. A command older
than ``max_command_age`` means braking, and the bridge marks that robot failed until its
commands come back.
"""

from __future__ import annotations

import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, TextIO

import numpy as np

from .backend import Backend
from .protocol import HELLO_STEP, STATUS_FAILED, FrameLayout, header, monotonic_ns
from .scenario import Run
from .transport import Received, WorldPort

f32 = np.float32


def percentiles(xs: list[float]) -> dict[str, float] | None:
    if not xs:
        return None
    a = np.asarray(xs, float)
    q = np.percentile(a, [50, 90, 99, 99.9])
    return {
        "p50": round(float(q[0]), 1),
        "p90": round(float(q[1]), 1),
        "p99": round(float(q[2]), 1),
        "p999": round(float(q[3]), 1),
        "max": round(float(a.max()), 1),
        "n": int(len(a)),
    }


class Interrupt:
    """SIGINT/SIGTERM end the run at the next step boundary (with its report)."""

    def __init__(self) -> None:
        self.hit = False

    def install(self) -> None:
        def on_signal(signum, frame):  # noqa: ARG001
            self.hit = True

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)


@dataclass
class Options:
    startup_timeout: float = 30.0
    # Lock-step
    step_timeout: float = 5.0
    probe_after: float = 0.05
    # Real time
    rate_hz: float = 120.0
    control_hz: float = 10.0
    max_command_age: float = 3.0  # control periods
    # After the shutdown frame: how long agents get to leave before the files are removed.
    linger: float = 3.0


@dataclass
class Failure:
    robot: int
    step: int
    detected_by: str  # "dead" (node monitor), "timeout", "restart", "stale" (real time)
    detected_ms: float
    rejoined_step: int | None = None

    def as_json(self) -> dict[str, Any]:
        return {
            "robot": self.robot,
            "step": self.step,
            "detected_by": self.detected_by,
            "detected_ms": round(self.detected_ms, 1),
            "rejoined_step": self.rejoined_step,
        }


@dataclass
class Bridge:
    run: Run
    port: WorldPort
    backend: Backend
    opts: Options = field(default_factory=Options)
    log: TextIO | None = None  # per-step CSV
    interrupt: Interrupt = field(default_factory=Interrupt)
    progress: Callable[[str], None] = lambda msg: print(msg, file=sys.stderr)

    def __post_init__(self) -> None:
        n = self.run.n_robots
        self.layout = FrameLayout(n, self.run.n_flocks)
        self.failed = np.zeros(n, bool)
        self.failures: list[Failure] = []
        self._open: dict[int, int] = {}  # robot -> index of its open failure
        self.incarnation = [0] * n

    # -- frames ------------------------------------------------------------------------

    def _publish(self, step: int, sim_time: np.float32, shutdown: bool = False):
        """Read the robots, write and send a frame; returns (stamp_ns, state)."""
        st = self.backend.read_state()
        status = st.status | np.where(self.failed, STATUS_FAILED, 0).astype(np.uint8)
        targets = self.run.targets_at(sim_time)
        h = header(
            self.run.n_robots,
            self.run.n_flocks,
            self.run.config_hash,
            step,
            float(sim_time),
            shutdown=shutdown,
        )

        def fill(words: np.ndarray) -> None:
            self.layout.write(words, st.p, st.v, st.lidar, targets, self.run.flock, status)

        return self.port.publish(h, fill), st, targets

    def tracking(self, p: np.ndarray, targets: np.ndarray) -> float:
        """Mean distance of the robots to their flock's target p_c (m)."""
        tp = targets[self.run.flock.astype(int), :2]
        return float(np.linalg.norm(p.astype(float) - tp, axis=1).mean())

    # -- start-up and failures -----------------------------------------------------------

    def wait_for_agents(self) -> float:
        """Wait until every robot's agent has said hello; returns the time it took (s)."""
        n = self.run.n_robots
        seen = [False] * n
        t0 = time.monotonic()
        while not all(seen):
            while (c := self.port.receive()) is not None:
                if c.step == HELLO_STEP and c.robot < n and not seen[c.robot]:
                    seen[c.robot] = True
                    self.incarnation[c.robot] = c.recv_ns
            if all(seen):
                break
            missing = [i for i in range(n) if not seen[i]]
            if self.interrupt.hit:
                raise RuntimeError(f"interrupted while waiting for robot(s) {missing}")
            left = self.opts.startup_timeout - (time.monotonic() - t0)
            if left <= 0:
                raise RuntimeError(
                    f"agents never came: no hello within {self.opts.startup_timeout:.1f} s "
                    f"from robot(s) {missing} (started with --run {self.port.run_id} and the "
                    "scenario flags of `murmur describe`?)"
                )
            self.port.wait(min(left, 0.05))
        return time.monotonic() - t0

    def _fail(self, i: int, step: int, by: str, published_ns: int) -> None:
        self.failed[i] = True
        self._open[i] = len(self.failures)
        self.failures.append(Failure(i, step, by, (monotonic_ns() - published_ns) / 1e6))
        self.progress(f"murmur_bridge: robot {i}: no command at step {step} ({by}): marked failed, braking")

    # -- lock-step -----------------------------------------------------------------------

    def lockstep(self, steps: int) -> dict[str, Any]:
        n = self.run.n_robots
        dt = f32(self.run.params.dt)
        startup = self.wait_for_agents()
        step = self.run.step
        rejoining = [False] * n
        lat_step, lat_to_agent, lat_decide, lat_to_world, lat_cmd = [], [], [], [], []
        lat_loop = []
        commands = 0
        short_steps = 0
        first_tracking = last_tracking = None
        if self.log:
            self.log.write("step,stamp_ns,commands,expected,failed,step_us,loop_us,tracking_m\n")
        interrupted = False
        t_start = time.monotonic()
        done = 0
        for _ in range(steps):
            if self.interrupt.hit:
                interrupted = True
                break
            for i in range(n):
                if rejoining[i]:
                    rejoining[i] = False
                    self.failed[i] = False
                    if i in self._open:
                        self.failures[self._open.pop(i)].rejoined_step = step
            sim_time = f32(f32(step) * dt)
            stamp, st, targets = self._publish(step, sim_time)
            tr = self.tracking(st.p, targets)
            first_tracking = tr if first_tracking is None else first_tracking
            last_tracking = tr
            got: list[Received | None] = [None] * n
            expected = int((~self.failed).sum())
            count = 0
            published = time.monotonic()
            deadline = published + self.opts.step_timeout
            next_probe = published + self.opts.probe_after
            last = stamp
            while count < expected:
                while (c := self.port.receive()) is not None:
                    i = c.robot
                    if i >= n:
                        continue
                    restarted = c.step == HELLO_STEP and c.recv_ns != self.incarnation[i]
                    if restarted:
                        self.incarnation[i] = c.recv_ns
                        if not self.failed[i] and got[i] is None:
                            # Restarted before anyone noticed its predecessor died.
                            self._fail(i, step, "restart", stamp)
                            expected = int((~self.failed).sum())
                    if self.failed[i] and (restarted or c.step != HELLO_STEP):
                        rejoining[i] = True  # alive again: drives from the next step
                        continue
                    if c.step != step or got[i] is not None:
                        continue  # a hello, or a stale or duplicate command
                    got[i] = c
                    count += 1
                    last = c.taken_ns
                    lat_to_agent.append((c.recv_ns - c.frame_stamp_ns) / 1e3)
                    lat_decide.append((c.decided_ns - c.recv_ns) / 1e3)
                    lat_to_world.append((c.taken_ns - c.sent_ns) / 1e3)
                    lat_cmd.append((c.taken_ns - stamp) / 1e3)
                if count >= expected:
                    break
                now = time.monotonic()
                if now >= next_probe:
                    next_probe = now + self.opts.probe_after
                    for i in sorted(set(self.port.dead_agents())):
                        if i < n and not self.failed[i] and got[i] is None:
                            self._fail(i, step, "dead", stamp)
                    expected = int((~self.failed).sum())
                    if count >= expected:
                        break
                if now >= deadline:
                    for i in range(n):
                        if not self.failed[i] and got[i] is None:
                            self._fail(i, step, "timeout", stamp)
                    break
                self.port.wait(min(deadline, next_probe) - now)
            commands += count
            if count < n:
                short_steps += 1
            if count:
                lat_step.append((last - stamp) / 1e3)
            accel = np.empty((n, 2), np.float32)
            for i in range(n):
                c = got[i]
                accel[i] = c.accel if c is not None else -st.v[i]  # failsafe: a = -v
            self.backend.send(accel, float(dt))
            loop_us = (monotonic_ns() - stamp) / 1e3
            lat_loop.append(loop_us)
            if self.log:
                self.log.write(
                    f"{step},{stamp},{count},{n},{int(self.failed.sum())},"
                    f"{(last - stamp) / 1e3:.1f},{loop_us:.1f},{tr:.4f}\n"
                )
            step += 1
            done += 1
        wall = time.monotonic() - t_start
        st = self.backend.read_state()
        final_t = f32(f32(step) * dt)
        final_tracking = self.tracking(st.p, self.run.targets_at(final_t))
        self.step = step
        return {
            "mode": "lockstep",
            "robots": n,
            "steps": done,
            "commands": commands,
            "steps_missing_commands": short_steps,
            "startup_s": round(startup, 3),
            "wall_s": round(wall, 3),
            "tracking_first_m": first_tracking,
            "tracking_last_frame_m": last_tracking,
            "tracking_final_m": final_tracking,
            "final_speed": [float(np.linalg.norm(x)) for x in st.v],
            "latency_us": {
                "step": percentiles(lat_step),
                "command": percentiles(lat_cmd),
                "to_agent": percentiles(lat_to_agent),
                "decide": percentiles(lat_decide),
                "to_world": percentiles(lat_to_world),
                "loop": percentiles(lat_loop),
            },
            "failed_robots": [f.as_json() for f in self.failures],
            "interrupted": interrupted,
            "trajectory_hash": self._trajectory_hash(),
        }

    def _trajectory_hash(self) -> str | None:
        h = getattr(self.backend, "trajectory_hash", None)
        return h() if callable(h) else None

    # -- real time -----------------------------------------------------------------------

    def realtime(self, ticks: int) -> dict[str, Any]:
        n = self.run.n_robots
        o = self.opts
        dt = f32(1.0 / o.rate_hz)
        period = 1.0 / o.rate_hz
        max_age_ns = int(o.max_command_age / o.control_hz * 1e9)
        startup = self.wait_for_agents()
        held: list[tuple[np.ndarray, int] | None] = [None] * n
        last_sent: list[int | None] = [None] * n
        per_robot = [0] * n
        jitter, work, age, to_world, interval, frame_to_cmd = [], [], [], [], [], []
        misses = 0
        failsafe = 0
        failsafe_after_start = 0
        step = self.run.step
        first_tracking = None
        tr = None
        if self.log:
            self.log.write("tick,stamp_ns,new_commands,braking,late_us,work_us,tracking_m\n")
        interrupted = False
        start = time.monotonic()
        done = 0
        for tick in range(ticks):
            if self.interrupt.hit:
                interrupted = True
                break
            scheduled = start + tick * period
            now = time.monotonic()
            if now < scheduled:
                time.sleep(scheduled - now)
            began = time.monotonic()
            late = began - scheduled
            jitter.append(late * 1e6)
            if late > period:
                misses += 1
            new = 0
            while (c := self.port.receive()) is not None:
                i = c.robot
                if i >= n or c.step == HELLO_STEP:
                    continue
                to_world.append((c.taken_ns - c.sent_ns) / 1e3)
                frame_to_cmd.append((c.taken_ns - c.frame_stamp_ns) / 1e3)
                if last_sent[i] is not None:
                    interval.append((c.sent_ns - last_sent[i]) / 1e3)
                last_sent[i] = c.sent_ns
                held[i] = (np.array(c.accel, np.float32), c.taken_ns)
                per_robot[i] += 1
                new += 1
                if self.failed[i]:
                    self.failed[i] = False
                    if i in self._open:
                        self.failures[self._open.pop(i)].rejoined_step = step
                    self.progress(f"murmur_bridge: robot {i}: commands are back")
            st = self.backend.read_state()
            t = monotonic_ns()
            accel = np.empty((n, 2), np.float32)
            braking = 0
            for i in range(n):
                h = held[i]
                if h is not None and t - h[1] <= max_age_ns:
                    age.append((t - h[1]) / 1e3)
                    accel[i] = h[0]
                else:
                    if h is not None and not self.failed[i]:
                        self.failed[i] = True
                        self._open[i] = len(self.failures)
                        self.failures.append(Failure(i, step, "stale", (t - h[1]) / 1e6))
                        self.progress(f"murmur_bridge: robot {i}: stale command, braking")
                    braking += 1
                    accel[i] = -st.v[i]
            failsafe += braking
            if all(h is not None for h in held):
                failsafe_after_start += braking
            self.backend.send(accel, float(dt))
            step += 1
            stamp, st, targets = self._publish(step, f32(f32(step) * dt))
            tr = self.tracking(st.p, targets)
            first_tracking = tr if first_tracking is None else first_tracking
            w = (time.monotonic() - began) * 1e6
            work.append(w)
            if self.log:
                self.log.write(f"{tick},{stamp},{new},{braking},{late * 1e6:.1f},{w:.1f},{tr:.4f}\n")
            done += 1
        wall = time.monotonic() - start
        self.step, self.dt = step, dt
        st = self.backend.read_state()
        return {
            "mode": "realtime",
            "robots": n,
            "ticks": done,
            "rate_hz": o.rate_hz,
            "control_hz": o.control_hz,
            "deadline_misses": misses,
            "commands": sum(per_robot),
            "commands_per_robot": per_robot,
            "failsafe_robot_ticks": failsafe,
            "failsafe_robot_ticks_after_start": failsafe_after_start,
            "startup_s": round(startup, 3),
            "wall_s": round(wall, 3),
            "tracking_first_m": first_tracking,
            "tracking_final_m": tr,
            "final_speed": [float(np.linalg.norm(x)) for x in st.v],
            "latency_us": {
                "tick_jitter": percentiles(jitter),
                "tick_work": percentiles(work),
                "command_age": percentiles(age),
                "to_world": percentiles(to_world),
                "frame_to_command": percentiles(frame_to_cmd),
                "command_interval": percentiles(interval),
            },
            "failed_robots": [f.as_json() for f in self.failures],
            "interrupted": interrupted,
        }

    # -- the end -------------------------------------------------------------------------

    def shutdown(self) -> list[int]:
        """Send the shutdown frame (agents exit on it) and wait up to ``linger`` s for the
        agents' nodes to go. Returns the robots whose agent is still there."""
        dt = getattr(self, "dt", f32(self.run.params.dt))
        step = getattr(self, "step", self.run.step)
        try:
            self._publish(step, f32(f32(step) * dt), shutdown=True)
        except Exception as e:  # best effort, as murmur's world
            self.progress(f"murmur_bridge: cannot send the shutdown frame: {e}")
        t0 = time.monotonic()
        alive = self.port.alive_agents()
        while alive and time.monotonic() - t0 < self.opts.linger:
            time.sleep(0.02)
            alive = self.port.alive_agents()
        return alive
