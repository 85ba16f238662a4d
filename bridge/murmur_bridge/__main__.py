"""``python -m murmur_bridge``: play the world's side of a murmur run.

    python -m murmur_bridge run --run demo --describe run.json [--mode lockstep|realtime] [--json]
    python -m murmur_bridge check-frame --describe run.json

``run.json`` is ``murmur describe <scenario flags> --json``; the agents are started with
``murmur agent --run demo --id I <the same scenario flags>`` (add ``--mode realtime`` for
real time). See ``bridge/README.md`` and ``docs/protocol.md``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import shlex
import sys

import numpy as np

from . import scenario
from .backend import Backend, DoubleIntegrator
from .bridge import Bridge, Options
from .protocol import MSG_VERSION, FrameLayout, header, header_bytes
from .transport import RunClaim, RunMember, WorldPort, cleanup


def _load_run(args: argparse.Namespace) -> scenario.Run:
    if args.describe:
        return scenario.load(args.describe)
    if args.murmur:
        return scenario.describe(args.murmur, shlex.split(args.flags or ""))
    raise SystemExit("murmur_bridge: give --describe FILE (murmur describe --json) or --murmur BIN")


def _backend(spec: str, run: scenario.Run, dt: float) -> Backend:
    if spec == "double-integrator":
        return DoubleIntegrator(run, dt=dt)
    mod, _, cls = spec.partition(":")
    if not cls:
        raise SystemExit(f"murmur_bridge: --backend {spec!r}: use double-integrator or module:Class")
    return getattr(importlib.import_module(mod), cls)(run)


def check_frame(run: scenario.Run) -> dict:
    """Encode the described state with this package's encoder and compare it with the frame
    murmur wrote for the same state (``frame.header_hex``/``payload_hex``)."""
    d = run.raw
    layout = FrameLayout(run.n_robots, run.n_flocks)
    words = layout.encode(
        p=run.p,
        v=run.v,
        lidar=run.lidar,
        targets=run.state_targets,
        flock=run.flock,
        status=run.status,
    )
    ours = words.tobytes()
    theirs = bytes.fromhex(d["frame"]["payload_hex"])
    fh = d["frame"]["header"]
    h = header(
        run.n_robots,
        run.n_flocks,
        run.config_hash,
        fh["step"],
        float(np.float32(np.float32(fh["step"]) * np.float32(run.params.dt))),
    )
    hours, htheirs = header_bytes(h), bytes.fromhex(d["frame"]["header_hex"])
    # The bridge's own targets at the described time, from the target motions.
    targets_own = run.targets_at(np.float32(run.time))
    first = next((k for k in range(min(len(ours), len(theirs))) if ours[k] != theirs[k]), None)
    decoded = layout.read(np.frombuffer(theirs, dtype=np.uint32)) if len(theirs) == 4 * layout.words else None
    return {
        "msg_version": MSG_VERSION,
        "words": layout.words,
        "murmur_words": d["frame"]["words"],
        "payload_equal": ours == theirs,
        "first_difference_byte": first,
        "header_equal": hours == htheirs,
        "header_ours": hours.hex(),
        "header_murmur": htheirs.hex(),
        "targets_from_motion_equal": bool(np.array_equal(targets_own.view(np.uint32), run.state_targets.view(np.uint32))),
        "decoded_equals_described": decoded is not None
        and all(
            np.array_equal(decoded[k], getattr(run, a))
            for k, a in [("p", "p"), ("v", "v"), ("lidar", "lidar"), ("targets", "state_targets"), ("flock", "flock"), ("status", "status")]
        ),
        "lidar_max_abs_diff_m": _lidar_diff(run),
    }


def _lidar_diff(run: scenario.Run) -> float:
    """How far the bridge's own LiDAR (the double integrator's) is from murmur's."""
    be = DoubleIntegrator(run)
    return float(np.abs(be.read_state().lidar.astype(float) - run.lidar).max())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m murmur_bridge", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    def source(p: argparse.ArgumentParser) -> None:
        p.add_argument("--describe", metavar="FILE", help="output of `murmur describe ... --json` (- = stdin)")
        p.add_argument("--murmur", metavar="BIN", help="run `BIN describe FLAGS --json` instead")
        p.add_argument("--flags", default="", help="the scenario flags for --murmur (one string)")

    r = sub.add_parser("run", help="play the world's side of a run")
    source(r)
    r.add_argument("--run", required=True, help="run id: the agents' --run")
    r.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    r.add_argument("--steps", type=int, help="control steps (default: the scenario's)")
    r.add_argument("--rate-hz", type=float, default=120.0, help="real time: world tick rate")
    r.add_argument("--control-hz", type=float, default=10.0, help="real time: the agents' rate")
    r.add_argument("--max-command-age", type=float, default=3.0,
                   help="real time: brake on a command older than this many control periods")
    r.add_argument("--agent-timeout", type=float, default=5.0,
                   help="lock-step: a robot silent this long in one step is marked failed (s)")
    r.add_argument("--probe-ms", type=float, default=50.0,
                   help="lock-step: ask iceoryx2 for dead agents once a step waited this long")
    r.add_argument("--startup-timeout", type=float, default=30.0, help="wait this long for hellos (s)")
    r.add_argument("--linger", type=float, default=3.0,
                   help="after the run, wait this long for the agents to leave before cleaning up (s)")
    r.add_argument("--backend", default="double-integrator",
                   help="double-integrator (default) or module:Class of a murmur_bridge.backend.Backend")
    r.add_argument("--log", metavar="CSV", help="write one line per step (lock-step) or tick (real time)")
    r.add_argument("--no-doorbell", action="store_true",
                   help="do not ring murmur's futex doorbell (then start agents with --wake event)")
    r.add_argument("--keep-files", action="store_true", help="do not remove the run's files at the end")
    r.add_argument("--json", action="store_true", help="print the report as one JSON object")

    c = sub.add_parser("check-frame", help="compare this encoder with murmur's frame bytes")
    source(c)

    args = ap.parse_args(argv)
    run = _load_run(args)
    if args.cmd == "check-frame":
        res = check_frame(run)
        print(json.dumps(res))
        ok = res["payload_equal"] and res["header_equal"] and res["decoded_equals_described"]
        return 0 if ok else 1

    steps = args.steps if args.steps is not None else run.raw.get("steps") or _steps_of(run)
    opts = Options(
        startup_timeout=args.startup_timeout,
        step_timeout=args.agent_timeout,
        probe_after=args.probe_ms / 1e3,
        rate_hz=args.rate_hz,
        control_hz=args.control_hz,
        max_command_age=args.max_command_age,
        linger=args.linger,
    )
    dt = run.params.dt if args.mode == "lockstep" else 1.0 / args.rate_hz
    backend = _backend(args.backend, run, dt)
    layout = FrameLayout(run.n_robots, run.n_flocks)
    try:
        claim = RunClaim(args.run)
        member = RunMember(args.run)
    except RuntimeError as e:
        print(f"murmur_bridge: error: {e}", file=sys.stderr)
        return 2
    try:
        port = WorldPort(args.run, run.n_robots, layout.words, doorbell=not args.no_doorbell)
    except Exception:
        member.release()
        claim.release()
        raise
    log = open(args.log, "w") if args.log else None
    b = Bridge(run, port, backend, opts, log=log)
    b.interrupt.install()
    report: dict = {}
    error = None
    try:
        if args.mode == "lockstep":
            report = b.lockstep(steps)
        else:
            report = b.realtime(round(steps * args.rate_hz / args.control_hz))
    except RuntimeError as e:
        error = str(e)
    finally:
        still = b.shutdown()
        backend.close()
        if log:
            log.close()
        reached = port.listeners_reached
        port.close()
        removed = None
        if not args.keep_files and not still:
            removed = cleanup(args.run)
        member.release()
        claim.release()
    report.update(
        {
            "run": args.run,
            "config_hash": run.config_hash,
            "frame_listeners": reached,
            "agents_left_running": still,
            "files_removed": removed,
        }
    )
    if error:
        print(f"murmur_bridge: error: {error}", file=sys.stderr)
        return 2
    if still:
        print(f"murmur_bridge: agents {still} did not leave; the run's files are kept", file=sys.stderr)
    print(json.dumps(report) if args.json else _summary(report))
    return 1 if report.get("interrupted") else 0


def _steps_of(run: scenario.Run) -> int:
    for i, f in enumerate(run.agent_flags):
        if f == "--steps" and i + 1 < len(run.agent_flags):
            return int(run.agent_flags[i + 1])
    raise SystemExit("murmur_bridge: the description names no step count: give --steps")


def _summary(r: dict) -> str:
    lines = [f"murmur_bridge ({r['mode']}): {r['robots']} robots, "
             + (f"{r['steps']} steps" if r["mode"] == "lockstep" else f"{r['ticks']} ticks")
             + f", {r['commands']} commands, wall {r['wall_s']} s"]
    lines.append(f"  tracking {r['tracking_first_m']:.3f} m -> {r['tracking_final_m']:.3f} m")
    for k, v in r["latency_us"].items():
        if v:
            lines.append(f"  {k:<17} p50 {v['p50']:>9.1f}  p99 {v['p99']:>9.1f}  max {v['max']:>9.1f} us")
    for f in r["failed_robots"]:
        lines.append(f"  failed: robot {f['robot']} at step {f['step']} ({f['detected_by']})")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
