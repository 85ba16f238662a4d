#!/usr/bin/env python3
"""Regenerate the hostile-input corpus under tests/corpus/ (run from the repository root:
`python3 tests/corpus/make.py target/release/murmur`). Every file is an input murmur must
refuse with one line and exit status 2; tests/hostile.rs runs each through `run`, `replay`
and `render`. A scenario's first line may say `# expect: <text>` — the error must contain it.
"""
import json, os, struct, subprocess, sys

root = os.path.dirname(os.path.abspath(__file__))
repo = os.path.dirname(os.path.dirname(root))
murmur = sys.argv[1] if len(sys.argv) > 1 else os.path.join(repo, "target/release/murmur")
PG = open(os.path.join(repo, "scenarios/paper-grid.toml")).read()
COURSE = open(os.path.join(repo, "scenarios/course.toml")).read()
ENC = open(os.path.join(repo, "scenarios/encounter.toml")).read()


def write(sub, name, data):
    d = os.path.join(root, sub)
    os.makedirs(d, exist_ok=True)
    mode = "wb" if isinstance(data, bytes) else "w"
    with open(os.path.join(d, name), mode) as f:
        f.write(data)


def edit(text, old, new, expect):
    assert old in text, old
    return f"# expect: {expect}\n" + text.replace(old, new, 1)


S = "scenarios"
cases = {
    # Finite but absurd: refused by validation, never reaching a geometry unwrap (#13.1).
    "huge-random-box.toml": edit(PG, "min = [-3.5, -5.5]\nmax = [6.0, 5.5]", "min = [-3e38, -3e38]\nmax = [3e38, 3e38]", "obstacles.random.min"),
    "huge-spacing.toml": edit(PG, "spacing = 1.0", "spacing = 3e38", "flocks[0].spawn.spacing"),
    "tiny-period.toml": edit(COURSE, "period = 60.0", "period = 1e-38", "period"),
    "nan-jitter.toml": edit(PG, "jitter = 0.1", "jitter = nan", "flocks[0].spawn.jitter"),
    "inf-speed.toml": edit(PG, "speed_max = 0.0", "speed_max = inf", "speed_max"),
    "huge-velocity.toml": edit(PG, "velocity = [0.3, 0.0]", "velocity = [1e30, 0.0]", "velocity"),
    "negative-count.toml": edit(PG, "count = 30", "count = -3", "line "),
    "huge-count.toml": edit(PG, "count = 30", "count = 1000000000", "count"),
    "huge-robots.toml": edit(PG, "robots = 30", "robots = 4000000000", "robots"),
    "zero-robots.toml": edit(PG, "robots = 30", "robots = 0", "robots"),
    "zero-steps.toml": edit(PG, "steps = 500", "steps = 0", "steps"),
    "reversed-radius.toml": edit(PG, "radius = [0.2, 0.5]", "radius = [0.5, 0.2]", "obstacles.random.radius"),
    "negative-radius.toml": edit(PG, "radius = [0.2, 0.5]", "radius = [-0.5, 0.2]", "obstacles.random.radius"),
    "fraction.toml": edit(PG, "polygon_fraction = 0.3", "polygon_fraction = 7.0", "polygon_fraction"),
    "syntax.toml": edit(PG, "steps = 500", "steps = = 500", "line "),
    "type.toml": edit(PG, "steps = 500", 'steps = "long"', "steps"),
    "unknown-field.toml": edit(PG, "steps = 500", "steps = 500\nspeed = 2", "unknown field `speed`"),
    "unknown-spawn.toml": edit(PG, 'kind = "cluster"', 'kind = "teleport"', "teleport"),
    "duplicate-key.toml": edit(PG, "steps = 500", "steps = 500\nsteps = 600", "steps"),
    "no-flocks.toml": "# expect: flocks\n" + PG.split("[[flocks]]")[0] + "[obstacles.random]" + PG.split("[obstacles.random]")[1],
    "spawn-in-obstacle.toml": edit(COURSE, 'center = [-3.9, 0.4]\nradius = 0.3', 'center = [-3.0, -2.0]\nradius = 1.0', "obstacle"),
    "flocks-on-one-spot.toml": "# expect: contact\n" + PG + '\n[[flocks]]\nrobots = 30\nspawn = { kind = "cluster", center = [-8.0, 0.0], spacing = 1.0, jitter = 0.1, speed_max = 0.0 }\ntarget = { kind = "line", start = [8.0, 0.0], velocity = [-0.3, 0.0] }\n',
    "polygon-two-points.toml": edit(COURSE, "points = [[-0.3, 2.5], [0.3, 2.5], [0.3, 3.6], [-0.3, 3.6]]", "points = [[-0.3, 2.5], [0.3, 2.5]]", "points"),
    "polygon-nan.toml": edit(COURSE, "points = [[-0.3, 2.5], [0.3, 2.5], [0.3, 3.6], [-0.3, 3.6]]", "points = [[-0.3, 2.5], [nan, 2.5], [0.3, 3.6], [-0.3, 3.6]]", "obstacles.fixed[4]"),
    "polygon-bowtie.toml": edit(COURSE, "points = [[-0.3, 2.5], [0.3, 2.5], [0.3, 3.6], [-0.3, 3.6]]", "points = [[-0.3, 2.5], [0.3, 3.6], [0.3, 2.5], [-0.3, 3.6]]", "obstacles.fixed[4]"),
    "polygon-huge.toml": edit(COURSE, "points = [[-0.3, 2.5], [0.3, 2.5], [0.3, 3.6], [-0.3, 3.6]]", "points = [[-3e38, 2.5], [3e38, 2.5], [0.3, 3e38], [-0.3, 3.6]]", "obstacles.fixed[4]"),
    "circle-zero.toml": edit(COURSE, "center = [-3.9, 0.4]\nradius = 0.3", "center = [-3.9, 0.4]\nradius = 0.0", "radius"),
    "arena-inverted.toml": edit(COURSE, "min = [-5.0, -4.5]\nmax = [5.5, 4.5]", "min = [5.5, 4.5]\nmax = [-5.0, -4.5]", "arena"),
    "path-one-waypoint.toml": edit(COURSE, "waypoints = [[-3.0, -2.0], [-3.0, 2.0], [3.0, 2.0], [3.0, -2.0]]", "waypoints = [[-3.0, -2.0]]", "waypoints"),
    "encounter-flocks.toml": edit(ENC, "flocks = [2, 4]", "flocks = [9, 99]", "encounter.flocks"),
    "faults-drop.toml": "# expect: faults.drop\n" + PG + "\n[faults]\ndrop = 2.0\n",
    "faults-kill.toml": "# expect: faults.kill[0].robot\n" + PG + "\n[[faults.kill]]\nrobot = 99\nat_s = 1.0\n",
    "faults-latency.toml": "# expect: unknown field `latency_ms`\n" + PG + "\n[faults]\nlatency_ms = -5.0\n",
    "empty.toml": "",
    "only-comment.toml": "# nothing here\n",
    "garbage.toml": "\x00\x01\x02 not toml \xff",
    "deep.toml": "# expect: line \n" + "a = " + "[" * 5000 + "]" * 5000 + "\n",
    "long-line.toml": "# expect: line \nx = \"" + "a" * 200000 + "\n",
}
for name, text in cases.items():
    write(S, name, text)
write(S, "latin1.toml", b"# \xe9t\xe9\nname = \"x\xff\"\n")
write(S, "utf16.toml", "name = \"x\"\n".encode("utf-16"))
# More fixed obstacles than the limit of 10 000, one per line.
write(S, "too-many-obstacles.toml", "# expect: 10000\n" + PG.split("[obstacles.random]")[0]
      + "".join(f"[[obstacles.fixed]]\nkind = \"circle\"\ncenter = [{i % 100 * 3.0}, {i // 100 * 3.0 + 20.0}]\nradius = 0.1\n" for i in range(10001)))

# Weights: small crafted or cut safetensors files.
W = "weights"
real = open(os.path.join(repo, "policies/weights/ppo-aa.safetensors"), "rb").read()
n = struct.unpack("<Q", real[:8])[0]
header = json.loads(real[8:8 + n])


def st(h, data=b""):
    j = json.dumps(h).encode()
    return struct.pack("<Q", len(j)) + j + data


write(W, "empty.safetensors", b"")
write(W, "short.safetensors", b"\x01\x02\x03")
write(W, "huge-header-len.safetensors", struct.pack("<Q", 1 << 60) + b"{}")
write(W, "header-past-end.safetensors", struct.pack("<Q", 4096) + b"{}")
write(W, "header-not-json.safetensors", struct.pack("<Q", 8) + b"not json")
write(W, "no-metadata.safetensors", st({"w": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}}, b"\0\0\0\0"))
write(W, "wrong-format.safetensors", st({"__metadata__": {**header["__metadata__"], "format": "someone-elses-v9"}}))
write(W, "wrong-layout.safetensors", st({"__metadata__": {**header["__metadata__"], "obs_layout": "murmur-v0 own=[x]"}}))
write(W, "header-only.safetensors", real[:8 + n])
write(W, "cut-in-header.safetensors", real[: 8 + n // 2])
bad_offsets = dict(header)
bad_offsets["head.0.bias"] = {**header["head.0.bias"], "data_offsets": [0, 1 << 40]}
write(W, "offsets-past-end.safetensors", st(bad_offsets))
write(W, "not-weights.safetensors", b"PK\x03\x04 a zip file, not weights")

# Recordings: damaged copies of a small real one.
R = "recordings"
tmp = os.path.join(root, "base.mcap")
subprocess.run([murmur, "run", "--robots", "3", "--obstacles", "2", "--steps", "4", "--record", tmp],
               check=True, capture_output=True)
base = open(tmp, "rb").read()
os.remove(tmp)
write(R, "empty.mcap", b"")
write(R, "magic-only.mcap", base[:8])
write(R, "not-mcap.mcap", b"this is not an MCAP file at all\n" * 4)
write(R, "cut-in-first-chunk.mcap", base[:200])
write(R, "wrong-magic.mcap", b"\x89NOTMCAP" + base[8:])
# Bytes the chunk CRCs or the record framing cover (a flip in the header's library string,
# which nothing covers, is a harmless change and not in the corpus).
for name, at in (("flip-9", 9), ("flip-120", 120), ("flip-middle", len(base) // 2)):
    b = bytearray(base)
    b[at] ^= 0xFF
    write(R, f"{name}.mcap", bytes(b))
# A record whose length field claims more than the file holds.
b = bytearray(base)
b[9:17] = struct.pack("<Q", 1 << 62)
write(R, "huge-record-len.mcap", bytes(b))
print("corpus written under", root)
