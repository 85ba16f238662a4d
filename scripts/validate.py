#!/usr/bin/env python3
"""Score training checkpoints on validation seeds, to choose the weights to ship.

    python3 scripts/validate.py runs/enc-aa/checkpoints [--every 5] [--last 10] [--out FILE]
        [--paper-seeds 3] [--encounter-seeds 12] [--crossing-seeds 6] [--dense-seeds 10]

For every checkpoint directory `batch-NNNNNN` (its `actor.safetensors`) not yet in the output
CSV (default `<checkpoints>/../validation-v2.csv`; `validation.csv` holds the rows scored
with 2 crossing seeds, not comparable), runs `murmur eval` (`murmur run` for the dense
meetings) on validation seeds only —
never the test seeds (1000..) that docs/results and the acceptance numbers use:

- paper grid, 9 cells x 3 seeds (2000-2002),
- encounter, 12 seeds (2000-2011): 2-4 flocks that meet, a new layout per seed,
- crossing, 6 seeds (2000-2005): two flocks of 100 head-on (other obstacles than the test
  seeds'; 2 seeds until phase 8 swung by +-0.3 in success between neighbouring checkpoints),
- dense, 10 seeds (2000-2009): `docs/results/shield/dense-encounter.toml`, 2-4 flocks of 40-80
  robots at 0.2-0.4 m/s among 40 obstacles, a family no training recipe holds (added when
  stage 6's 950, better than 720 on all three suites above, turned out worse here: success
  0.925 with 14.5 contact onsets per episode against 0.956 / 9.3),

by default; `--paper-seeds` etc. set the counts (seeds from 2000 on). A file holds one
protocol (its `seeds` column). Confirm a checkpoint that passes with more seeds into another
file (`--paper-seeds 9 --crossing-seeds 12`): with 3 seeds, one contact in a 10-robot episode
moves a cell by 0.033, and stage 4's 3-seed grid scores of 0.998-0.999 came out at
0.986-0.993 over 9 seeds. It appends one row per checkpoint: per suite the mean success rate,
the worst paper cell's success, robot and obstacle contact onsets per episode, order and
tracking. `score` ranks
checkpoints: the mean of the four suites' success rates minus 0.01 per contact onset per
episode of encounter and crossing (a collision-free crossing is the goal); `grid_ok` says
whether the paper grid stays within GRID_BOUNDS (choose the best score among those).

Uses `target/release/murmur` (build it first; `MURMUR_BIN=path` for another); runs at whatever priority it is started with
(start it with `nice -n 19` beside a training run).
"""

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# `MURMUR_BIN` names another binary (a copy beside a training run, so that rebuilding
# target/release mid-validation cannot change what is measured).
MURMUR = os.environ.get("MURMUR_BIN") or os.path.join(ROOT, "target", "release", "murmur")
DEFAULT_SEEDS = {"paper": 3, "encounter": 12, "crossing": 6, "dense": 10}
# The dense meetings not in the training (2-4 flocks of 40-80 robots, 40 obstacles; the family
# docs/results/shield/ measures on seeds 5000-5009 and 6000-6009), one `murmur run` per seed.
DENSE_SCENARIO = os.path.join(ROOT, "docs", "results", "shield", "dense-encounter.toml")
SUITES = list(DEFAULT_SEEDS)
FIRST_SEED = 2000
# The paper-grid bounds a shipped policy must keep (the acceptance, and the shipped
# single-flock policy's tracking on the grid): a checkpoint outside them is not shipped, however
# it scores.
GRID_BOUNDS = {"paper_success": (">=", 0.995), "paper_worst_cell": (">=", 0.98),
               "paper_order": (">=", 0.92), "paper_tracking": ("<=", 2.14)}
COLUMNS = ["checkpoint", "batch", "world_steps", "score", "grid_ok"] + [
    f"{s}_{m}"
    for s in SUITES
    for m in ["success", "worst_cell", "robot_collisions", "obstacle_collisions", "order", "tracking"]
] + ["seeds"]


def world_steps(ckpt):
    with open(os.path.join(ckpt, "state.json")) as f:
        return json.load(f)["world_steps"]


def run_dense(policy, seeds):
    """The dense meetings' episodes, one `murmur run --json` object per seed."""
    rows = []
    for seed in range(FIRST_SEED, FIRST_SEED + seeds):
        cmd = [MURMUR, "run", "--scenario", DENSE_SCENARIO, "--seed", str(seed), "--policy", policy, "--json"]
        rows.append(json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout))
    return rows


def run_eval(policy, suite, seeds):
    """A `murmur eval` suite's episodes, the rows of its episodes.csv."""
    with tempfile.TemporaryDirectory() as out:
        cmd = [MURMUR, "eval", "--suite", suite, "--seeds", str(seeds), "--first-seed",
               str(FIRST_SEED), "--policies", f"ckpt={policy}", "--out", out]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with open(os.path.join(out, "episodes.csv")) as f:
            return list(csv.DictReader(f))


def run_suite(policy, suite, seeds):
    rows = run_dense(policy, seeds) if suite == "dense" else run_eval(policy, suite, seeds)
    mean = lambda k: sum(float(r[k]) for r in rows) / len(rows)
    worst = mean("success_rate")
    if suite == "paper":
        cells = {}
        for r in rows:
            cells.setdefault((r["robots"], r["obstacles"]), []).append(float(r["success_rate"]))
        worst = min(sum(v) / len(v) for v in cells.values())
    return {
        "success": mean("success_rate"),
        "worst_cell": worst,
        "robot_collisions": mean("robot_collisions"),
        "obstacle_collisions": mean("obstacle_collisions"),
        "order": mean("order"),
        "tracking": mean("tracking"),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints")
    ap.add_argument("--every", type=int, default=1, help="only every k-th checkpoint")
    ap.add_argument("--last", type=int, default=0, help="only the last k checkpoints")
    ap.add_argument("--out")
    for suite in SUITES:
        ap.add_argument(f"--{suite}-seeds", type=int, default=DEFAULT_SEEDS[suite],
                        help=f"{suite} seeds from {FIRST_SEED} (default {DEFAULT_SEEDS[suite]})")
    a = ap.parse_args()
    seeds = {suite: getattr(a, f"{suite}_seeds") for suite in SUITES}
    if any(n < 1 for n in seeds.values()):
        sys.exit(f"validate.py: seed counts must be >= 1, got {seeds}")
    protocol = "/".join(str(seeds[s]) for s in SUITES)
    out = a.out or os.path.join(os.path.dirname(os.path.abspath(a.checkpoints)), "validation-v2.csv")
    done = set()
    if os.path.exists(out):
        with open(out) as f:
            r = csv.DictReader(f)
            rows = list(r)
        # Rows scored on other seeds are not comparable: one file, one protocol.
        if r.fieldnames != COLUMNS or any(row["seeds"] != protocol for row in rows):
            sys.exit(f"validate.py: {out} holds rows of another format or other seed counts "
                     f"than {'/'.join(SUITES)} {protocol}; write to another --out")
        done = {row["checkpoint"] for row in rows}
    names = sorted(n for n in os.listdir(a.checkpoints) if n.startswith("batch-") and not n.endswith(".tmp"))
    names = names[:: a.every]
    if a.last:
        names = names[-a.last:]
    new = not os.path.exists(out)
    with open(out, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        if new:
            w.writeheader()
        for name in names:
            if name in done:
                continue
            ckpt = os.path.join(a.checkpoints, name)
            row = {"checkpoint": name, "batch": int(name.split("-")[1]), "world_steps": world_steps(ckpt)}
            policy = os.path.join(ckpt, "actor.safetensors")
            row["seeds"] = protocol
            for suite in SUITES:
                for k, v in run_suite(policy, suite, seeds[suite]).items():
                    row[f"{suite}_{k}"] = round(v, 4)
            contacts = sum(row[f"{s}_{k}"] for s in ("encounter", "crossing")
                           for k in ("robot_collisions", "obstacle_collisions"))
            row["grid_ok"] = all(row[k] >= v if op == ">=" else row[k] <= v
                                 for k, (op, v) in GRID_BOUNDS.items())
            row["score"] = round(sum(row[f"{s}_success"] for s in SUITES) / len(SUITES) - 0.01 * contacts, 4)
            w.writerow(row)
            f.flush()
            print(", ".join(f"{k} {row[k]}" for k in ["checkpoint", "score", "grid_ok", "paper_success", "paper_worst_cell",
                                                       "paper_tracking", "encounter_success", "crossing_success",
                                                       "crossing_robot_collisions", "dense_success"]), file=sys.stderr)


if __name__ == "__main__":
    main()
