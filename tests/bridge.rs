//! The Python bridge kit (`bridge/`, iceoryx2's official Python bindings + numpy) plays the
//! world's side for real `murmur agent` processes, and its frame encoder is checked against
//! murmur's bytes.
//!
//! Python: `MURMUR_BRIDGE_PYTHON` names an interpreter that has `bridge/requirements.txt`
//! installed; without it the test makes (or reuses) a virtual environment under
//! `target/tmp/bridge-venv` with those pinned packages. No Python, venv, pip or package
//! index: the tests fail, saying so.

mod common;

use common::{
    assert_left_nothing, fails_with, files_of, run_id, run_ok, venv_python, Guard, TempDir,
};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

const MURMUR: &str = env!("CARGO_BIN_EXE_murmur");

/// The runs share 2 cores: one at a time (real time measures timing).
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn bridge_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("bridge")
}

/// An interpreter with the bridge's pinned packages (see the module docs).
fn python() -> PathBuf {
    static PY: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    let r = PY.get_or_init(|| {
        let req = bridge_dir().join("requirements.txt");
        let py = venv_python(
            "MURMUR_BRIDGE_PYTHON",
            "bridge-venv",
            &req,
            "the bridge tests",
        )?;
        // The pinned versions, not whatever happens to be installed.
        let check = "import importlib.metadata as m, sys; \
                     v = (m.version('iceoryx2'), m.version('numpy')); print(*v)";
        let out = run_ok(Command::new(&py).args(["-c", check]), "the bridge's Python")?;
        let got = String::from_utf8_lossy(&out.stdout).trim().to_string();
        let want = std::fs::read_to_string(&req).map_err(|e| e.to_string())?;
        for (pkg, v) in got
            .split(' ')
            .zip(["iceoryx2", "numpy"])
            .map(|(v, p)| (p, v))
        {
            if !want.contains(&format!("{pkg}=={v}")) {
                return Err(format!(
                    "{}: {pkg} {v} is installed, bridge/requirements.txt pins another version",
                    py.display()
                ));
            }
        }
        Ok(py)
    });
    match r {
        Ok(p) => p.clone(),
        Err(e) => panic!("the Python bridge tests cannot run: {e} (set MURMUR_BRIDGE_PYTHON to an interpreter with bridge/requirements.txt installed)"),
    }
}

fn py_bridge(args: &[&str]) -> Command {
    let mut c = Command::new(python());
    c.env("PYTHONPATH", bridge_dir())
        .arg("-m")
        .arg("murmur_bridge")
        .args(args);
    c
}

/// `murmur describe FLAGS --json [extra]`, written to a file in `dir` (for the bridge to
/// read); returns its path and JSON.
fn describe(dir: &TempDir, tag: &str, flags: &[&str], extra: &[&str]) -> (PathBuf, Value) {
    let out = Command::new(MURMUR)
        .arg("describe")
        .args(flags)
        .args(extra)
        .arg("--json")
        .output()
        .expect("murmur runs");
    assert!(
        out.status.success(),
        "murmur describe {flags:?} {extra:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    let path = dir.join(format!("describe-{tag}.json"));
    std::fs::write(&path, &out.stdout).unwrap();
    (path, v)
}

fn write_scenario(dir: &TempDir, name: &str, text: &str) -> String {
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, text).unwrap();
    p.to_string_lossy().to_string()
}

/// Six robots at rest, their target 3 m away and creeping on: tracking must fall. (The
/// agents fly Vásárhelyi's controller: the shipped `ppo-aa`, trained with flocks that start
/// at their target, holds the formation but does not close a 3 m gap: tracking 3.09 m →
/// 3.16 m in 10 s, in `murmur run` as behind the bridge.)
fn tracking_scenario(dir: &TempDir) -> String {
    write_scenario(
        dir,
        "bridge-track",
        r#"name = "bridge-track"
description = "six robots at rest, their target 3 m away: the flock must close in"
steps = 100

[[flocks]]
robots = 6
spawn = { kind = "cluster", center = [0.0, 0.0], spacing = 1.0, jitter = 0.1, speed_max = 0.0 }
target = { kind = "line", start = [3.0, 0.0], velocity = [0.05, 0.0] }

[[obstacles.fixed]]
kind = "circle"
center = [1.5, 2.6]
radius = 0.4
"#,
    )
}

/// Two flocks that see each other, spawned moving, a closed path target and a non-convex
/// obstacle. With every control cycle lost (`--drop 0.99 --drop-burst 1000`) the robots
/// keep their first command and some hit each other or an obstacle: collided and stopped.
fn two_flock_scenario(dir: &TempDir) -> String {
    write_scenario(
        dir,
        "bridge-two-flocks",
        r#"name = "bridge-two-flocks"
description = "two flocks side by side that drift into each other and into obstacles"
steps = 50

[[flocks]]
robots = 5
spawn = { kind = "cluster", center = [0.0, 0.0], spacing = 1.0, jitter = 0.05, speed_max = 0.8 }
target = { kind = "line", start = [0.0, 0.0], velocity = [0.2, 0.1] }

[[flocks]]
robots = 4
spawn = { kind = "cluster", center = [1.6, 0.3], spacing = 0.9, jitter = 0.05, speed_max = 0.8 }
target = { kind = "path", waypoints = [[2.0, 0.3], [2.0, 3.0], [5.0, 3.0]], speed = 0.3, closed = true }

[[obstacles.fixed]]
kind = "circle"
center = [0.0, 1.6]
radius = 0.3

[[obstacles.fixed]]
kind = "circle"
center = [0.5, -1.4]
radius = 0.3

[[obstacles.fixed]]
kind = "polygon"
points = [[-3.0, -1.5], [-1.2, -1.5], [-1.2, 0.5], [-1.6, 0.5], [-1.6, -1.1], [-2.6, -1.1], [-2.6, 0.5], [-3.0, 0.5]]
"#,
    )
}

/// The bridge's encoder gives murmur's frame bytes for the described state.
fn check_frame(tag: &str, flags: &[&str], extra: &[&str]) -> Value {
    let dir = TempDir::new(&format!("bridge-frame-{tag}"));
    let (path, d) = describe(&dir, tag, flags, extra);
    let out = py_bridge(&["check-frame", "--describe", &path.to_string_lossy()])
        .output()
        .expect("python runs");
    let r: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|_| {
        panic!(
            "check-frame printed no JSON: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    });
    assert!(out.status.success(), "{tag}: frames differ: {r}");
    assert_eq!(r["payload_equal"], true, "{tag}: {r}");
    assert_eq!(r["header_equal"], true, "{tag}: {r}");
    assert_eq!(r["decoded_equals_described"], true, "{tag}: {r}");
    // The bridge evaluates the target motions as murmur does, bit for bit.
    assert_eq!(r["targets_from_motion_equal"], true, "{tag}: {r}");
    // Its own LiDAR (float64, exact wedges) is murmur's up to rounding.
    let lidar = r["lidar_max_abs_diff_m"].as_f64().unwrap();
    assert!(lidar < 1e-4, "{tag}: LiDAR differs by {lidar} m");
    d
}

/// The first frame a real `murmur world` publishes for `flags` (with `--steps 1`), as seen
/// by `bridge/tests/spy_world.py` standing in for all its agents: (header, payload) hex.
fn world_frame(tag: &str, flags: &[&str], n: usize) -> (String, String) {
    let run = run_id(tag);
    let _guard = Guard(run.clone());
    let world = Command::new(MURMUR)
        .args(["world", "--run", &run, "--json"])
        .args(flags)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("murmur world starts");
    let spy = Command::new(python())
        .arg(bridge_dir().join("tests/spy_world.py"))
        .args([&run, &n.to_string()])
        .output()
        .expect("python runs");
    let out = world.wait_with_output().unwrap();
    assert!(
        spy.status.success() && out.status.success(),
        "{tag}: spy {}: {}; world {}: {}",
        spy.status,
        String::from_utf8_lossy(&spy.stderr),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&spy.stdout).expect("the spy prints JSON");
    let mut header = v["header_hex"].as_str().unwrap().to_string();
    assert_ne!(v["stamp_ns"], 0, "the world stamps its frames");
    // Bytes 32..40 are stamp_ns, which `murmur describe` reports as 0.
    header.replace_range(64..80, &"0".repeat(16));
    (header, v["payload_hex"].as_str().unwrap().to_string())
}

#[test]
fn bridge_frames_are_murmurs_bytes() {
    let _s = serial();
    // One flock, the initial state.
    let d = check_frame(
        "grid",
        &["--robots", "6", "--obstacles", "8", "--seed", "2"],
        &[],
    );
    assert_eq!(d["frame"]["header"]["step"], 0);
    // Walls, non-convex obstacles, a closed path target, 4 s into the run.
    let d = check_frame("course", &["--scenario", "course"], &["--advance", "40"]);
    assert_eq!(d["frame"]["header"]["step"], 40);
    // Two flocks, status bits: collided and stopped, failed.
    let dir = TempDir::new("bridge-two-flocks");
    let s = two_flock_scenario(&dir);
    let flags = [
        "--scenario",
        &s,
        "--policy",
        "olfati-saber",
        "--drop",
        "0.99",
        "--drop-burst",
        "1000",
    ];
    let d = check_frame("two-flocks", &flags, &["--advance", "30", "--fail", "1,7"]);
    let status: Vec<u64> = d["state"]["status"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    assert_eq!(d["n_flocks"], 2);
    assert!(
        status.iter().any(|s| s & 3 == 3),
        "a robot collided and stopped: {status:?}"
    );
    assert!(status[1] & 4 != 0 && status[7] & 4 != 0, "{status:?}");

    // And what `murmur describe` reports is what a running `murmur world` publishes, byte
    // for byte (the stamp aside): for one flock, and for two with status bits set.
    let two = [
        "--scenario",
        s.as_str(),
        "--policy",
        "olfati-saber",
        "--steps",
        "1",
    ];
    let grid = [
        "--robots",
        "6",
        "--obstacles",
        "8",
        "--seed",
        "2",
        "--steps",
        "1",
    ];
    for (tag, flags, n) in [("spy-grid", &grid[..], 6), ("spy-two", &two[..], 9)] {
        let d = check_frame(tag, flags, &[]);
        let (header, payload) = world_frame(tag, flags, n);
        assert_eq!(
            header,
            d["frame"]["header_hex"].as_str().unwrap(),
            "{tag}: header"
        );
        assert_eq!(
            payload,
            d["frame"]["payload_hex"].as_str().unwrap(),
            "{tag}: payload"
        );
    }
}

#[test]
fn describe_refuses_bad_input_in_one_line() {
    fails_with(
        &["describe", "--robots", "3", "--fail", "1,9", "--json"],
        "--fail: robot 9 does not exist (the run has 3 robots)",
    );
    fails_with(&["describe", "--policy", "nope", "--json"], "--policy");
    fails_with(&["describe", "--scenario", "nowhere.toml"], "nowhere.toml");
    // Without --json: one summary line naming the hash and the agents' flags.
    let out = common::murmur(&["describe", "--robots", "4", "--seed", "9"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && text.contains("config hash") && text.contains("--seed 9"));
}

/// Kills and reaps the test's processes when dropped (also when the test fails), then
/// removes the run's files.
struct Procs {
    children: Vec<Child>,
    _guard: Guard,
}

impl Drop for Procs {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Start the bridge and one `murmur agent` per robot; wait for them; return the bridge's
/// report and the agents' exit statuses.
fn swarm(
    run: &str,
    scenario_flags: &[&str],
    agent_extra: &dyn Fn(usize) -> Vec<String>,
    bridge_extra: &[&str],
) -> (Value, Vec<std::process::ExitStatus>, Duration) {
    let dir = TempDir::of_run(run);
    let (path, d) = describe(&dir, run, scenario_flags, &[]);
    let n = d["n_robots"].as_u64().unwrap() as usize;
    let log = dir.join("bridge-log.csv");
    let mut procs = Procs {
        children: Vec::new(),
        _guard: Guard(run.to_string()),
    };
    let started = Instant::now();
    let mut b = py_bridge(&[
        "run",
        "--run",
        run,
        "--describe",
        &path.to_string_lossy(),
        "--json",
        "--log",
        &log.to_string_lossy(),
        "--startup-timeout",
        "60",
    ]);
    b.args(bridge_extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .stdin(Stdio::null());
    procs.children.push(b.spawn().expect("the bridge starts"));
    for i in 0..n {
        let mut a = Command::new(MURMUR);
        a.args(["agent", "--run", run, "--id", &i.to_string()])
            .args(scenario_flags)
            .args(agent_extra(i))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .stdin(Stdio::null());
        procs.children.push(a.spawn().expect("an agent starts"));
    }
    // The bridge first (it ends the run), with a time limit.
    let limit = Duration::from_secs(120);
    let bridge = loop {
        if let Some(_s) = procs.children[0].try_wait().unwrap() {
            break procs.children.remove(0);
        }
        assert!(
            started.elapsed() < limit,
            "{run}: the bridge did not finish in {limit:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let out = bridge.wait_with_output().unwrap();
    let took = started.elapsed();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        out.status.success(),
        "{run}: the bridge failed ({}): {stderr}",
        out.status
    );
    let report: Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|_| panic!("{run}: no JSON report: {stderr}"));
    let mut statuses = Vec::new();
    for c in &mut procs.children {
        let t = Instant::now();
        loop {
            if let Some(s) = c.try_wait().unwrap() {
                statuses.push(s);
                break;
            }
            assert!(
                t.elapsed() < Duration::from_secs(10),
                "{run}: an agent did not leave after the shutdown frame"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    procs.children.clear();
    eprintln!("{run}: {report}");
    // The bridge removed the run's files itself (before the guard would).
    let left = files_of(run);
    assert!(left.is_empty(), "{run}: the bridge left files {left:?}");
    drop(procs);
    assert_left_nothing(run, run);
    (report, statuses, took)
}

fn p(report: &Value, stage: &str, q: &str) -> f64 {
    report["latency_us"][stage][q].as_f64().unwrap_or(f64::NAN)
}

#[test]
fn lockstep_six_agents_follow_the_python_bridge() {
    let _s = serial();
    let run = run_id("bridge-ls");
    let dir = TempDir::new("bridge-ls-scenario");
    let s = tracking_scenario(&dir);
    let flags = [
        "--scenario",
        s.as_str(),
        "--steps",
        "100",
        "--policy",
        "vasarhelyi",
    ];
    let event = |_: usize| vec!["--wake".to_string(), "event".to_string()];
    let (r, statuses, took) = swarm(&run, &flags, &event, &["--no-doorbell"]);
    assert!(statuses.iter().all(|s| s.success()), "{statuses:?}");
    assert_eq!(r["steps"], 100, "{r}");
    // Every step has all 6 commands.
    assert_eq!(r["commands"], 600, "{r}");
    assert_eq!(r["steps_missing_commands"], 0, "{r}");
    assert_eq!(r["failed_robots"].as_array().unwrap().len(), 0, "{r}");
    // Every agent slept on frame_ready (--wake event).
    assert_eq!(r["frame_listeners"], 6, "{r}");
    let (t0, t1) = (
        r["tracking_first_m"].as_f64().unwrap(),
        r["tracking_final_m"].as_f64().unwrap(),
    );
    assert!(t1 < t0 - 1.0, "tracking must fall: {t0} m -> {t1} m");
    eprintln!(
        "lock-step, 6 agents, Python bridge: step p50 {} µs p99 {} µs; {:.1} s in all",
        p(&r, "step", "p50"),
        p(&r, "step", "p99"),
        took.as_secs_f64()
    );
}

/// The bridge's double integrator is murmur's world: with the default policy, whose sampled
/// discrete actions do not feel the last bits of a LiDAR sector, a lock-step run behind the
/// bridge is `murmur run`'s trajectory bit for bit (walls, polygons, a path target: course).
/// (A continuous controller such as Vásárhelyi's feels the LiDAR's rounding — murmur's is
/// float32, the bridge's float64 — and drifts apart by ulps.)
#[test]
fn lockstep_behind_the_bridge_is_murmur_runs_trajectory() {
    let _s = serial();
    for (tag, flags) in [
        (
            "bridge-hash-grid",
            &[
                "--robots",
                "6",
                "--obstacles",
                "6",
                "--seed",
                "1",
                "--steps",
                "300",
            ][..],
        ),
        (
            "bridge-hash-course",
            &["--scenario", "course", "--steps", "300"][..],
        ),
    ] {
        let run = run_id(tag);
        let (r, statuses, _) = swarm(&run, flags, &|_| Vec::new(), &[]);
        assert!(statuses.iter().all(|s| s.success()), "{statuses:?}");
        let expected = common::json(&[&["run", "--json"][..], flags].concat());
        assert_eq!(
            r["trajectory_hash"], expected["trajectory_hash"],
            "{tag}: the bridge's run is not murmur run's"
        );
    }
}

#[test]
fn realtime_six_agents_follow_the_python_bridge() {
    let _s = serial();
    let run = run_id("bridge-rt");
    let dir = TempDir::new("bridge-rt-scenario");
    let s = tracking_scenario(&dir);
    // 30 control periods at 10 Hz: 3 s of real time, 360 ticks at 120 Hz.
    let flags = [
        "--scenario",
        s.as_str(),
        "--steps",
        "30",
        "--policy",
        "vasarhelyi",
    ];
    let agent = |_: usize| {
        ["--mode", "realtime", "--wake", "event"]
            .map(String::from)
            .to_vec()
    };
    let (r, statuses, _) = swarm(&run, &flags, &agent, &["--mode", "realtime"]);
    assert!(statuses.iter().all(|s| s.success()), "{statuses:?}");
    assert_eq!(r["ticks"], 360, "{r}");
    let wall = r["wall_s"].as_f64().unwrap();
    assert!((2.9..4.0).contains(&wall), "3 s of real time took {wall} s");
    // Every control period has all 6 commands: each robot's ≈ 30, and none went stale
    // once all had started.
    for (i, c) in r["commands_per_robot"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        assert!(
            c.as_u64().unwrap() >= 27,
            "robot {i} sent {c} commands: {r}"
        );
    }
    assert_eq!(r["failsafe_robot_ticks_after_start"], 0, "{r}");
    assert_eq!(r["failed_robots"].as_array().unwrap().len(), 0, "{r}");
    let (t0, t1) = (
        r["tracking_first_m"].as_f64().unwrap(),
        r["tracking_final_m"].as_f64().unwrap(),
    );
    assert!(t1 < t0 - 0.3, "tracking must fall: {t0} m -> {t1} m");
    eprintln!(
        "real time, 6 agents, Python bridge: to_world p50 {} µs p99 {} µs, tick work p50 {} µs",
        p(&r, "to_world", "p50"),
        p(&r, "to_world", "p99"),
        p(&r, "tick_work", "p50")
    );
}

#[test]
fn the_python_bridge_brakes_a_killed_agents_robot_and_goes_on() {
    let _s = serial();
    let run = run_id("bridge-kill");
    let dir = TempDir::new("bridge-kill-scenario");
    let s = tracking_scenario(&dir);
    let flags = [
        "--scenario",
        s.as_str(),
        "--steps",
        "100",
        "--policy",
        "vasarhelyi",
    ];
    // Robot 2's agent aborts (no clean-up, like SIGKILL) at step 40. These agents sleep on
    // murmur's futex doorbell (the default), which the bridge rings too.
    let kill = |i: usize| {
        if i == 2 {
            vec!["--fault-exit-at-step".to_string(), "40".to_string()]
        } else {
            Vec::new()
        }
    };
    let (r, statuses, _) = swarm(&run, &flags, &kill, &[]);
    assert!(!statuses[2].success(), "robot 2's agent was to crash");
    assert!(statuses
        .iter()
        .enumerate()
        .all(|(i, s)| i == 2 || s.success()));
    assert_eq!(r["steps"], 100, "the run goes on: {r}");
    let failed = r["failed_robots"].as_array().unwrap();
    assert_eq!(failed.len(), 1, "{r}");
    assert_eq!(failed[0]["robot"], 2);
    assert_eq!(failed[0]["step"], 40);
    assert_eq!(failed[0]["detected_by"], "dead", "{r}");
    // 40 steps of 6 commands, then 60 of 5.
    assert_eq!(r["commands"], 40 * 6 + 60 * 5, "{r}");
    let v2 = r["final_speed"][2].as_f64().unwrap();
    assert!(v2 < 0.01, "robot 2 is braked to a stop: |v| = {v2}");
    assert!(r["tracking_final_m"].as_f64() < r["tracking_first_m"].as_f64());
}

#[test]
fn realtime_bridge_brakes_a_killed_agents_robot_and_goes_on() {
    let _s = serial();
    let run = run_id("bridge-rt-kill");
    let dir = TempDir::new("bridge-rt-kill-scenario");
    let s = tracking_scenario(&dir);
    let flags = [
        "--scenario",
        s.as_str(),
        "--steps",
        "30",
        "--policy",
        "vasarhelyi",
    ];
    // Robot 4's agent aborts on the first frame at or after tick 120 (1 s in).
    let agent = |i: usize| {
        let mut a = ["--mode", "realtime", "--wake", "event"]
            .map(String::from)
            .to_vec();
        if i == 4 {
            a.extend(["--fault-exit-at-step".to_string(), "120".to_string()]);
        }
        a
    };
    let (r, statuses, _) = swarm(&run, &flags, &agent, &["--mode", "realtime"]);
    assert!(!statuses[4].success());
    assert_eq!(r["ticks"], 360, "{r}");
    let failed = r["failed_robots"].as_array().unwrap();
    assert_eq!(failed.len(), 1, "{r}");
    assert_eq!(failed[0]["robot"], 4);
    assert_eq!(failed[0]["detected_by"], "stale");
    let v4 = r["final_speed"][4].as_f64().unwrap();
    // a = -v at 120 Hz: the speed decays as e^-t, to ≤ 0.8 · e^-2 in the 2 s left.
    assert!(v4 < 0.12, "robot 4 is braked: |v| = {v4}");
    for (i, c) in r["commands_per_robot"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        if i != 4 {
            assert!(
                c.as_u64().unwrap() >= 27,
                "robot {i} sent {c} commands: {r}"
            );
        }
    }
}
