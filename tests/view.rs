//! The view channels (#17): recordings and live runs that Foxglove and Rerun draw, checked with
//! readers that are not murmur's (tests/view/: the reference `mcap` reader with
//! `mcap-protobuf-support` and `foxglove-schemas-protobuf`, and a `websockets` client of the
//! Foxglove WebSocket protocol), and the trajectory unchanged by every view option.
//!
//! Python: `MURMUR_VIEW_PYTHON` names an interpreter with `tests/view/requirements.txt`
//! installed (.ci/run sets it); without it the test makes (or reuses) a virtual environment
//! under `target/tmp/view-venv` with those pinned packages.

mod common;

use common::{hash_of, murmur, run_ok, venv_python, TempDir};
use murmur_record::RecordingReader;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

const MURMUR: &str = env!("CARGO_BIN_EXE_murmur");
const SMALL: [&str; 8] = [
    "--robots",
    "3",
    "--obstacles",
    "2",
    "--seed",
    "4",
    "--steps",
    "15",
];

/// One run at a time (2 cores).
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn view_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/view")
}

/// An interpreter with the pinned readers (see the module docs).
fn python() -> PathBuf {
    static PY: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    let r = PY.get_or_init(|| {
        venv_python(
            "MURMUR_VIEW_PYTHON",
            "view-venv",
            &view_dir().join("requirements.txt"),
            "the view tests",
        )
    });
    match r {
        Ok(p) => p.clone(),
        Err(e) => panic!("the view tests cannot run: {e} (set MURMUR_VIEW_PYTHON to an interpreter with tests/view/requirements.txt installed)"),
    }
}

fn check_recording(file: &Path, robots: usize, obstacles: usize) -> serde_json::Value {
    let out = run_ok(
        Command::new(python())
            .arg(view_dir().join("check_recording.py"))
            .arg(file)
            .arg(robots.to_string())
            .arg(obstacles.to_string()),
        "check_recording.py",
    )
    .unwrap_or_else(|e| panic!("{}: {e}", file.display()));
    serde_json::from_slice(&out.stdout).expect("one JSON line")
}

fn ok(args: &[&str]) -> Output {
    let out = murmur(args);
    assert!(
        out.status.success(),
        "murmur {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn recordings_and_exports_decode_with_the_reference_mcap_reader_to_the_recorded_frames() {
    let dir = TempDir::new("view-export");
    let _s = serial();
    let a = dir.join("run.mcap");
    let a = a.to_str().unwrap();
    ok(&[&["run", "--json", "--record", a][..], &SMALL].concat());
    let v = check_recording(Path::new(a), 3, 2);
    assert_eq!(
        (v["steps"].as_u64(), v["chunks"].as_u64()),
        (Some(15), Some(16))
    );
    ok(&["replay", a, "--verify"]);
    // A swarm run's recording without view channels, given them by `murmur export`.
    let b = dir.join("launch-none.mcap");
    let b = b.to_str().unwrap();
    let c = dir.join("launch-exported.mcap");
    let c = c.to_str().unwrap();
    let launch = [
        &["launch", "--transport", "threads", "--json"][..],
        &["--record", b, "--record-view", "none"],
        &SMALL,
    ]
    .concat();
    ok(&launch);
    let topics = |f: &str| {
        let bytes = std::fs::read(f).unwrap();
        let s = mcap::Summary::read(&bytes).unwrap().unwrap();
        let mut t: Vec<String> = s.channels.values().map(|c| c.topic.clone()).collect();
        t.sort();
        t
    };
    assert!(topics(b).iter().all(|t| !t.starts_with("/murmur/view")));
    ok(&["export", b, "--out", c]);
    assert!(topics(c).iter().any(|t| t == "/murmur/view/scene"));
    check_recording(Path::new(c), 3, 2);
    ok(&["replay", c, "--verify"]);
    // The same steps, message for message, in murmur's own reader.
    let steps = |f: &str| {
        let mut r = RecordingReader::open(Path::new(f)).unwrap();
        std::iter::from_fn(move || r.next_step()).collect::<Vec<_>>()
    };
    assert_eq!(steps(b), steps(c));
    // One robot's LiDAR rays, drawn by export as by a run.
    assert_eq!(lidar_rays(c), (15, 0));
    let d = dir.join("launch-exported-lidar.mcap");
    let d = d.to_str().unwrap();
    ok(&["export", b, "--out", d, "--view-lidar", "2"]);
    assert_eq!(lidar_rays(d), (15, 15));
    assert_eq!(steps(b), steps(d));
    common::fails_with(
        &["export", b, "--out", d, "--view-lidar", "3"],
        "--view-lidar: robot 3 does not exist (the recording has 3 robots, ids 0..2)",
    );
    // Export refuses to overwrite its input, and a missing input is one line.
    common::fails_with(&["export", c, "--out", c], "would be overwritten");
    common::fails_with(&["export", "no-such.mcap", "--out", c], "no-such.mcap");
}

#[test]
fn the_trajectory_is_the_same_with_every_view_option() {
    let dir = TempDir::new("view-hash");
    let _s = serial();
    let plain = hash_of(&murmur(&[&["run", "--json"][..], &SMALL].concat()));
    let f = dir.join("hash-run.mcap");
    let f = f.to_str().unwrap();
    let g = dir.join("hash-launch.mcap");
    let g = g.to_str().unwrap();
    let mut runs: Vec<Vec<&str>> = vec![
        vec!["run", "--json", "--record", f, "--record-view", "scene"],
        vec!["run", "--json", "--record", f, "--record-view", "none"],
        vec!["run", "--json", "--record", f, "--view-lidar", "1"],
        vec!["launch", "--json", "--record", g, "--record-view", "scene"],
        vec!["launch", "--json", "--record", g, "--view-lidar", "0"],
        vec![
            "launch",
            "--json",
            "--transport",
            "uds",
            "--record",
            g,
            "--record-view",
            "none",
        ],
    ];
    if cfg!(feature = "live") {
        runs.push(vec!["run", "--json", "--live", "127.0.0.1:0"]);
        runs.push(vec![
            "launch",
            "--json",
            "--transport",
            "threads",
            "--record",
            g,
            "--live",
            "127.0.0.1:0",
        ]);
    }
    for args in runs {
        assert_eq!(
            hash_of(&murmur(&[&args[..], &SMALL].concat())),
            plain,
            "{args:?}"
        );
    }
}

/// The scene messages of recording `file`, and how many of them draw a robot's LiDAR rays
/// (an entity `lidar/I`; protobuf keeps the id's bytes as they are).
fn lidar_rays(file: &str) -> (usize, usize) {
    let bytes = std::fs::read(file).unwrap();
    let (mut scenes, mut rays) = (0, 0);
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == "/murmur/view/scene" {
            scenes += 1;
            rays += m.data.windows(6).any(|w| w == b"lidar/") as usize;
        }
    }
    (scenes, rays)
}

#[test]
fn view_lidar_draws_the_chosen_robots_rays_in_every_step_of_a_recording() {
    let dir = TempDir::new("view-lidar");
    let _s = serial();
    for cmd in ["run", "launch"] {
        let f = dir.join(format!("lidar-{cmd}.mcap"));
        let f = f.to_str().unwrap();
        ok(&[&[cmd, "--record", f, "--view-lidar", "1"][..], &SMALL].concat());
        assert_eq!(lidar_rays(f), (15, 15), "{cmd}");
        let bytes = std::fs::read(f).unwrap();
        assert!(bytes.windows(7).any(|w| w == b"lidar/1"), "{cmd}");
        ok(&[&[cmd, "--record", f][..], &SMALL].concat());
        assert_eq!(lidar_rays(f), (15, 0), "{cmd}");
    }
}

/// Kills the live run if the test fails.
struct Kill(Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
#[cfg_attr(not(feature = "live"), ignore = "needs the live feature")]
fn a_live_run_serves_the_scene_to_a_foxglove_websocket_client_that_is_not_murmur() {
    let dir = TempDir::new("view-live");
    let _s = serial();
    let py = python();
    let rec = dir.join("live.mcap");
    // Long enough to outlast the client; ended by SIGINT at a step boundary, which finishes
    // the recording.
    let mut child = Command::new(MURMUR)
        .args(["launch", "--transport", "threads"])
        // SMALL's robots, obstacles and seed.
        .args(&SMALL[..6])
        // Port 0: the system chooses (a port probed beforehand could be taken meanwhile).
        .args([
            "--steps",
            "1000000",
            "--json",
            "--live",
            "127.0.0.1:0",
            "--record",
        ])
        .arg(&rec)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("murmur starts");
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut child = Kill(child);
    // The port it bound, from its log line; the rest of its log is read meanwhile.
    let mut err = Vec::new();
    let addr = loop {
        let mut line = String::new();
        if stderr.read_line(&mut line).unwrap() == 0 {
            panic!("murmur ended before serving the live view: {err:?}");
        }
        let bound = line.split("live view on ws://").nth(1).map(|a| {
            a.chars()
                .take_while(|c| c.is_ascii_digit() || *c == '.' || *c == ':')
                .collect::<String>()
        });
        err.push(line.trim_end().to_string());
        if let Some(a) = bound {
            break a;
        }
    };
    assert!(
        addr.rsplit_once(':')
            .and_then(|(_, p)| p.parse::<u16>().ok())
            .is_some_and(|p| p != 0),
        "{err:?}"
    );
    let rest = std::thread::spawn(move || stderr.lines().map_while(Result::ok).collect::<Vec<_>>());
    let client = Command::new(&py)
        .arg(view_dir().join("live_client.py"))
        .args([&addr, "3"])
        .output()
        .expect("python runs");
    let pid = child.0.id() as i32;
    unsafe { libc::kill(pid, libc::SIGINT) };
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.0.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the run did not end on SIGINT"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    err.extend(rest.join().unwrap());
    assert!(
        client.status.success(),
        "live_client.py: {}{}\nmurmur: {err:?}",
        String::from_utf8_lossy(&client.stdout),
        String::from_utf8_lossy(&client.stderr)
    );
    assert_eq!(status.code(), Some(1), "interrupted: {err:?}");
    // Every message decodes to the robots' positions: those the recording holds at its step.
    let mut r = RecordingReader::open(&rec).unwrap();
    let mut frames = std::collections::HashMap::new();
    while let Some(s) = r.next_step() {
        let p: Vec<(f64, f64)> = s
            .view()
            .p
            .iter()
            .map(|p| (p.x as f64, p.y as f64))
            .collect();
        frames.insert(s.header.step, p);
    }
    let lines = String::from_utf8_lossy(&client.stdout).to_string();
    assert_eq!(lines.lines().count(), 3, "{lines}");
    for line in lines.lines() {
        let m: serde_json::Value = serde_json::from_str(line).unwrap();
        let step = m["step"].as_u64().unwrap();
        let want = frames
            .get(&step)
            .unwrap_or_else(|| panic!("step {step} is not in the recording"));
        let got: Vec<(f64, f64)> = m["p"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| (p[0].as_f64().unwrap(), p[1].as_f64().unwrap()))
            .collect();
        assert_eq!(&got, want, "step {step}");
        assert!(m["log_time"].as_u64().unwrap() > 1_577_836_800_000_000_000);
    }
}
