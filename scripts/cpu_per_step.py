#!/usr/bin/env python3
"""CPU time per step of a lock-step launch's world and agent processes.

Starts `murmur launch --json ARGS...`, samples utime+stime of every `murmur world` /
`murmur agent` process (all threads, /proc/<pid>/task/*/stat) over a window in the steady
state, and divides by the steps run in that window (from the run's wall time per step).

    python3 scripts/cpu_per_step.py --robots 128 --steps 4000 --policy olfati-saber
    MURMUR=target/release/murmur SETTLE=6 WINDOW=4 python3 scripts/cpu_per_step.py ...

Pick --steps so that the run lasts longer than SETTLE + WINDOW seconds. With `--floor R`
(a hidden launch flag) it measures the bare fan-out/fan-in floor of R rounds instead: the
agents then only read the frame and reply.
"""
import json, os, subprocess, sys, time

murmur = os.environ.get("MURMUR", "target/release/murmur")
settle = float(os.environ.get("SETTLE", "6"))
window = float(os.environ.get("WINDOW", "4"))
hz = os.sysconf("SC_CLK_TCK")


def cpu_ticks():
    out = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmd = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0")
            # `murmur world|agent ...` by hand, `murmur murmur-node world|agent ...` by launch.
            if len(cmd) > 2 and cmd[1] == b"murmur-node":
                cmd = cmd[:1] + cmd[2:]
            if len(cmd) < 2 or not cmd[0].endswith(b"murmur") or cmd[1] not in (b"world", b"agent"):
                continue
            ticks = 0
            for tid in os.listdir(f"/proc/{pid}/task"):
                f = open(f"/proc/{pid}/task/{tid}/stat").read().rsplit(")", 1)[1].split()
                ticks += int(f[11]) + int(f[12])
            out[pid] = (cmd[1].decode(), ticks)
        except OSError:
            pass  # exited meanwhile
    return out


p = subprocess.Popen([murmur, "launch", "--json", *sys.argv[1:]], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
time.sleep(settle)
a, t0 = cpu_ticks(), time.time()
time.sleep(window)
b, t1 = cpu_ticks(), time.time()
out, _ = p.communicate()
if p.returncode != 0:
    sys.exit(f"murmur launch failed (exit {p.returncode})")
r = json.loads(out)
steps = (t1 - t0) / (r["wall_s"] / r["steps"])
if not all(any(kind == "world" for kind, _ in x.values()) for x in (a, b)):
    sys.exit("the run was not running over the whole sampling window: raise --steps (or --floor rounds), or SETTLE")
both = [k for k in a if k in b]
world = sum(b[k][1] - a[k][1] for k in both if a[k][0] == "world") / hz
agents = [(b[k][1] - a[k][1]) / hz for k in both if a[k][0] == "agent"]
print(json.dumps({
    "robots": len(agents),
    "wall_us_per_step": round(r["wall_s"] / r["steps"] * 1e6, 1),
    "step_p50_us": (r["floor_us"] if "floor_us" in r else r["latency_us"]["step"])["p50"],
    "world_cpu_us_per_step": round(world / steps * 1e6, 1),
    "agent_cpu_us_per_step": round(sum(agents) / len(agents) / steps * 1e6, 2),
}))
