#!/usr/bin/env bash
# Lock-step step latency over Zenoh across two network namespaces joined by a veth pair, so
# that every message crosses a network stack: the world in namespace A listens on
# 10.232.0.1, the agents in namespace B connect to it. Same runs as `murmur bench latency`
# (paper-grid, seed 1, STEPS steps after WARMUP warm-up steps). Needs root (ip netns).
#
#   scripts/zenoh-netns-latency.sh [ROBOTS,..] [STEPS] [POLICY]
#   e.g. scripts/zenoh-netns-latency.sh 8,32 200 ppo-aa
#
# MURMUR: the binary (default target/release/murmur, built with --features zenoh).
set -euo pipefail
robots=${1:-8,32}
steps=${2:-200}
policy=${3:-ppo-aa}
warmup=10
murmur=${MURMUR:-target/release/murmur}
murmur=$(realpath "$murmur")
a=mzla$$ b=mzlb$$
pids=()
cleanup() {
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true
    ip netns del "$a" 2>/dev/null || true
    ip netns del "$b" 2>/dev/null || true
}
trap cleanup EXIT
ip netns add "$a"
ip netns add "$b"
ip link add "va$$" netns "$a" type veth peer name "vb$$" netns "$b"
ip -n "$a" addr add 10.232.0.1/24 dev "va$$"
ip -n "$b" addr add 10.232.0.2/24 dev "vb$$"
for ns in "$a" "$b"; do ip -n "$ns" link set lo up; done
ip -n "$a" link set "va$$" up
ip -n "$b" link set "vb$$" up
printf '%6s %-14s %9s %9s %9s\n' robots transport p50 p99 max
for n in ${robots//,/ }; do
    run="netns-$$-$n-x"
    flags=(--transport zenoh --run "$run" --scenario paper-grid --robots "$n" --seed 1
           --steps $((steps + warmup)) --latency-warmup "$warmup" --policy "$policy")
    out=$(mktemp)
    ip netns exec "$a" "$murmur" world --json --listen tcp/10.232.0.1:7447 "${flags[@]}" >"$out" &
    world=$!
    pids=("$world")
    for ((i = 0; i < n; i++)); do
        ip netns exec "$b" "$murmur" agent --connect tcp/10.232.0.1:7447 --id "$i" "${flags[@]}" >/dev/null &
        pids+=($!)
    done
    wait "$world"
    for p in "${pids[@]:1}"; do wait "$p" || true; done
    pids=()
    python3 -c '
import json, sys
v = json.load(open(sys.argv[1]))["latency_us"]["step"]
print("%6s %-14s %9.1f %9.1f %9.1f" % (sys.argv[2], "zenoh (netns)", v["p50"], v["p99"], v["max"]))
' "$out" "$n"
    rm -f "$out"
done
