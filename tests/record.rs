//! Recording, replay and render as a user runs them: `--record` on run and launch,
//! `murmur replay --verify | --stats`, `murmur render`, and recordings that were cut short or
//! damaged. Small swarms, a few dozen steps; every test removes its files and its processes
//! (by pid) even when it fails.

mod common;
use common::{fails_with, json, murmur, EVERY_FAULT};
use murmur::recording::{Ending, Recorder, RecordingReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A test's own directory and run id; removes both (files, shared memory, sockets) and
/// kills the processes it started, by pid, when dropped.
struct Scratch {
    dir: PathBuf,
    run: String,
    children: Vec<Child>,
}

impl Scratch {
    fn new(tag: &str) -> Self {
        let run = format!("r{}-{tag}", std::process::id());
        let dir = std::env::temp_dir().join(format!("murmur-record-{run}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Scratch {
            dir,
            run,
            children: Vec::new(),
        }
    }
    fn file(&self, name: &str) -> String {
        self.dir.join(name).to_string_lossy().into_owned()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
        murmur_runtime::runs::cleanup(&self.run);
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

const SMALL: [&str; 8] = [
    "--robots",
    "8",
    "--obstacles",
    "6",
    "--steps",
    "40",
    "--seed",
    "4",
];

fn with<'a>(head: &[&'a str], tail: &[&'a str]) -> Vec<&'a str> {
    head.iter().chain(tail).copied().collect()
}

/// `replay --verify --json` of a recording that must verify.
fn verified(file: &str) -> serde_json::Value {
    let v = json(&["replay", file, "--verify", "--json"]);
    assert_eq!(v["ok"], true, "{v}");
    assert_eq!(v["mismatches"], 0, "{v}");
    v
}

/// Wait (up to 60 s) until the recording `f`, still being written, holds `steps` complete
/// steps; `who` names the writer in the failure message.
fn wait_for_steps(f: &str, steps: usize, who: &str) {
    let until = Instant::now() + Duration::from_secs(60);
    let steps_in = || {
        RecordingReader::open(Path::new(f)).map_or(0, |mut r| {
            let mut n = 0;
            while n < steps && r.next_step().is_some() {
                n += 1;
            }
            n
        })
    };
    while steps_in() < steps {
        assert!(Instant::now() < until, "{who} never recorded {steps} steps");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn run_record_replays_bit_for_bit_and_has_no_transport_stamps() {
    let s = Scratch::new("run");
    let f = s.file("run.mcap");
    let run = json(&with(&["run", "--json", "--record", &f], &SMALL));
    let v = verified(&f);
    assert_eq!(v["steps_checked"], 40);
    assert_eq!(v["decisions_checked"], 320);
    assert_eq!(v["ending"], "complete");
    assert_eq!(v["mode"], "run");
    assert_eq!(v["skipped"], serde_json::json!([]));
    // The text form says so too.
    let out = murmur(&["replay", &f, "--verify"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("reproduced bit for bit"), "{text}");
    // Recording changes nothing: the same trajectory as without.
    let plain = json(&with(&["run", "--json"], &SMALL));
    assert_eq!(run["trajectory_hash"], plain["trajectory_hash"]);
    let st = json(&["replay", &f, "--stats", "--json"]);
    assert_eq!(st["steps"], 40);
    assert_eq!(st["commands"], 320);
    assert!(st["latency_us"].is_null(), "{st}");
    assert!(
        st["note"].as_str().unwrap().contains("no transport"),
        "{st}"
    );
    assert!(st["bytes_per_step"].as_f64().unwrap() > 1000.0, "{st}");
}

#[test]
fn faulty_runs_replay_bit_for_bit_with_their_seeded_faults() {
    let faults = EVERY_FAULT;
    let s = Scratch::new("faulty");
    let run = s.file("run.mcap");
    let mut args = vec!["run", "--json", "--record", &run];
    args.extend(faults);
    json(&with(&args, &SMALL));
    assert_eq!(verified(&run)["steps_checked"], 40);
    let launch = s.file("launch.mcap");
    let mut args = vec!["launch", "--json", "--run", &s.run, "--record", &launch];
    args.extend(faults);
    json(&with(&args, &SMALL));
    let v = verified(&launch);
    assert_eq!(v["decisions_checked"], 320, "{v}");
}

#[test]
fn launch_record_replays_bit_for_bit_on_every_transport() {
    let reference = json(&with(&["run", "--json"], &SMALL))["trajectory_hash"].clone();
    for transport in ["iceoryx2", "uds", "threads"] {
        let s = Scratch::new(&format!("launch-{transport}"));
        let f = s.file("launch.mcap");
        let mut args = vec![
            "launch",
            "--json",
            "--transport",
            transport,
            "--run",
            &s.run,
            "--record",
            &f,
        ];
        // A raised world (the recording's writer thread stays at normal priority).
        if transport == "iceoryx2" {
            args.push("--rt");
        }
        let r = json(&with(&args, &SMALL));
        assert_eq!(r["trajectory_hash"], reference, "{transport}");
        let v = verified(&f);
        assert_eq!(v["steps_checked"], 40, "{transport}");
        assert_eq!(v["decisions_checked"], 320, "{transport}");
        assert_eq!(v["transport"], transport);
        let st = json(&["replay", &f, "--stats", "--json"]);
        let lat = &st["latency_us"];
        for stage in ["to_agent", "decide", "to_world", "step"] {
            assert!(
                lat[stage]["p50"].as_f64().is_some_and(|x| x > 0.0),
                "{transport} {stage}: {st}"
            );
        }
        assert_eq!(lat["step"]["count"], 40, "{transport}");
        assert_eq!(lat["decide"]["count"], 320, "{transport}");
        // The text form prints the stage table.
        let out = murmur(&["replay", &f, "--stats"]);
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains("to_world") && text.contains("p99"), "{text}");
    }
}

#[test]
fn killed_agents_are_recorded_and_skipped_from_their_failure_on() {
    let s = Scratch::new("kill");
    let f = s.file("kill.mcap");
    let args = [
        "launch",
        "--json",
        "--run",
        &s.run,
        "--record",
        &f,
        "--kill-agents",
        "2,5",
        "--kill-at-step",
        "20",
        // Long enough that a live agent of a loaded machine (CI, a training beside it) is
        // never taken for dead: this test failed 2 in 11 at 0.5 s under load.
        "--agent-timeout",
        "2",
        "--restarts",
        "0",
    ];
    let r = json(&with(&args, &SMALL));
    assert_eq!(r["steps"], 40);
    let v = verified(&f);
    assert_eq!(v["steps_checked"], 40, "{v}");
    assert_eq!(v["ending"], "complete");
    assert_eq!(
        v["skipped"],
        serde_json::json!([
            {"robot": 2, "step": 20, "reason": "no command"},
            {"robot": 5, "step": 20, "reason": "no command"}
        ]),
        "{v}"
    );
    // 6 robots for all 40 steps, 2 more for the first 20.
    assert_eq!(v["decisions_checked"], 6 * 40 + 2 * 20, "{v}");
    let out = murmur(&["replay", &f, "--verify"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("robot 2 from step 20 (no command)"), "{text}");
}

#[test]
fn cut_or_damaged_recordings_name_their_last_good_step() {
    let s = Scratch::new("damage");
    let f = s.file("good.mcap");
    json(&with(&["run", "--json", "--record", &f], &SMALL));
    let bytes = std::fs::read(&f).unwrap();
    // Where step 10's chunk starts: read the good file.
    let mut r = RecordingReader::open(Path::new(&f)).unwrap();
    let mut n = 0;
    while r.next_step().is_some() {
        n += 1;
    }
    assert_eq!((n, r.ending()), (40, Some(&Ending::Complete)));

    // Cut in the middle of the file: verify what is there, warn where it ends.
    let cut = s.file("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out = murmur(&["replay", &cut, "--verify", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let last = v["last_step"].as_u64().unwrap();
    assert!((10..39).contains(&last), "{v}");
    assert_eq!(v["steps_checked"], last + 1);
    assert_eq!(v["ok"], true);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(
        err.contains("warning")
            && err.contains("cut.mcap")
            && err.contains(&format!("step {last} is the last complete step")),
        "{err}"
    );

    // A flipped byte in the middle of the file: an error naming the last good step.
    let bad = s.file("bad.mcap");
    let mut b = bytes.clone();
    let mid = b.len() / 2;
    b[mid] ^= 0x55;
    std::fs::write(&bad, &b).unwrap();
    let out = murmur(&["replay", &bad, "--verify"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(
        err.contains("bad.mcap")
            && err.contains("corrupt")
            && err.contains("is the last complete step"),
        "{err}"
    );
    fails_with(&["replay", &bad, "--stats"], "is the last complete step");

    // Not a recording at all.
    fails_with(
        &["replay", &s.file("missing.mcap"), "--verify"],
        "missing.mcap: cannot open",
    );
    let text = s.file("text.mcap");
    std::fs::write(&text, "hello").unwrap();
    fails_with(&["replay", &text, "--stats"], "not an MCAP file");
    fails_with(
        &["render", &text, "--out", &s.file("x.png")],
        "not an MCAP file",
    );
    let nowhere = s.file("no/such/dir/x.mcap");
    for cmd in ["run", "launch"] {
        fails_with(
            &[cmd, "--robots", "4", "--steps", "5", "--record", &nowhere],
            "cannot create",
        );
    }
    let out = murmur(&["replay", &f]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("<--verify|--stats>"));
}

#[test]
fn a_decision_that_differs_from_the_re_run_fails_verify_naming_robot_and_step() {
    let s = Scratch::new("tamper");
    let good = s.file("good.mcap");
    json(&with(&["run", "--json", "--record", &good], &SMALL));
    // Copy it through the runtime's own writer, with robot 3's command at step 7 nudged by
    // one bit: the file is sound (CRCs and all), the decision is not the policy's.
    let bad = s.file("tampered.mcap");
    let mut r = RecordingReader::open(Path::new(&good)).unwrap();
    let mut w = Recorder::create(Path::new(&bad), r.meta(), None).unwrap();
    while let Some(step) = r.next_step() {
        let view = step.view();
        w.frame(&step.header, &view);
        for c in &step.commands {
            let mut m = c.msg;
            if m.step == 7 && m.robot == 3 {
                m.accel[0] = f32::from_bits(m.accel[0].to_bits() ^ 1);
            }
            w.command(&m, c.log_time);
        }
        for d in &step.dists {
            w.dist(&d.msg, d.log_time);
        }
        w.end_step().unwrap();
    }
    w.finish().unwrap();
    let out = murmur(&["replay", &bad, "--verify", "--json"]);
    assert!(!out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ok"], false);
    assert_eq!(v["first_mismatch"]["robot"], 3, "{v}");
    assert_eq!(v["first_mismatch"]["step"], 7, "{v}");
    assert_eq!(v["steps_checked"], 40, "{v}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(
        err.contains("tampered.mcap")
            && err.contains("robot 3 at step 7")
            && err.contains("acceleration"),
        "{err}"
    );
}

#[test]
fn a_sound_recording_with_an_out_of_range_flock_id_is_refused_in_one_line() {
    let s = Scratch::new("flock");
    let good = s.file("good.mcap");
    json(&with(&["run", "--json", "--record", &good], &SMALL));
    // Copied through the runtime's own writer with robot 1 in flock 7 at step 5: every CRC
    // is right, the frame is not.
    let bad = s.file("flock.mcap");
    let mut r = RecordingReader::open(Path::new(&good)).unwrap();
    let mut w = Recorder::create(Path::new(&bad), r.meta(), None).unwrap();
    while let Some(step) = r.next_step() {
        let view = step.view();
        let mut flock = view.flock.to_vec();
        if step.header.step == 5 {
            flock[1] = 7;
        }
        w.frame(
            &step.header,
            &murmur_world::StateView {
                flock: &flock,
                ..view
            },
        );
        for c in &step.commands {
            w.command(&c.msg, c.log_time);
        }
        for d in &step.dists {
            w.dist(&d.msg, d.log_time);
        }
        w.end_step().unwrap();
    }
    w.finish().unwrap();
    fails_with(&["replay", &bad, "--verify"], "robot 1 has flock id 7");
}

#[test]
fn a_recording_replays_after_its_scenario_file_changed_from_another_directory() {
    let s = Scratch::new("moved");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/scenarios/paper-grid.toml"
    ))
    .unwrap();
    std::fs::write(s.dir.join("mine.toml"), &text).unwrap();
    let f = s.file("mine.mcap");
    // Recorded with a scenario path relative to the scratch directory …
    let out = Command::new(env!("CARGO_BIN_EXE_murmur"))
        .args(with(
            &["run", "--json", "--record", &f, "--scenario", "mine.toml"],
            &SMALL,
        ))
        .current_dir(&s.dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // … then the file is edited, and the recording is verified from elsewhere.
    let edited = text.replacen("speed_max = 0.0", "speed_max = 0.3", 1);
    assert_ne!(edited, text);
    std::fs::write(s.dir.join("mine.toml"), edited).unwrap();
    let v = verified(&f);
    assert_eq!(v["steps_checked"], 40, "{v}");
    std::fs::remove_file(s.dir.join("mine.toml")).unwrap();
    verified(&f);
}

#[test]
fn render_draws_a_recording_as_png_and_svg() {
    let s = Scratch::new("render");
    let f = s.file("r.mcap");
    json(&[
        "run",
        "--json",
        "--record",
        &f,
        "--robots",
        "6",
        "--obstacles",
        "5",
        "--steps",
        "30",
    ]);
    let png_path = s.file("r.png");
    let out = murmur(&["render", &f, "--out", &png_path]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let decoder = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(&png_path).unwrap(),
    ));
    let mut reader = decoder.read_info().expect("a PNG");
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("PNG pixels");
    assert_eq!(info.width, 1400);
    assert!(info.height >= 300);
    // Not a blank page: trajectories and obstacles are drawn.
    assert!(buf.iter().filter(|&&b| b != 255).count() > 10_000);
    let svg_path = s.file("sub/r.svg");
    let out = murmur(&["render", &f, "--out", &svg_path, "--width", "800"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let svg = std::fs::read_to_string(&svg_path).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.len() > 5000,
        "{}",
        &svg[..100.min(svg.len())]
    );
    assert!(svg.contains("target path") && svg.contains("collision"));
    fails_with(&["render", &f, "--out", &s.file("r.jpg")], ".png or .svg");
}

/// `murmur world` and its agents started by hand, so the test holds every pid.
fn spawn(s: &mut Scratch, args: &[&str]) {
    let c = Command::new(env!("CARGO_BIN_EXE_murmur"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .stdin(Stdio::null())
        .spawn()
        .expect("murmur starts");
    s.children.push(c);
}

#[test]
fn a_world_killed_with_sigkill_leaves_a_recording_readable_to_its_last_complete_step() {
    let mut s = Scratch::new("sigkill");
    let f = s.file("killed.mcap");
    let run = s.run.clone();
    let flags = [
        "--run",
        &run,
        "--robots",
        "6",
        "--obstacles",
        "4",
        "--steps",
        "100000",
        "--seed",
        "2",
    ];
    spawn(
        &mut s,
        &with(&["world", "--agent-timeout", "60", "--record", &f], &flags),
    );
    for i in 0..6 {
        let id = i.to_string();
        spawn(
            &mut s,
            &with(&["agent", "--id", &id, "--frame-timeout", "10"], &flags),
        );
    }
    // Let it record 30 steps or more, then freeze agent 0 so the world waits inside a step,
    // and kill the world there.
    wait_for_steps(&f, 30, "the world");
    let agent0 = s.children[1].id().to_string();
    assert!(Command::new("kill")
        .args(["-STOP", &agent0])
        .status()
        .unwrap()
        .success());
    std::thread::sleep(Duration::from_millis(300));
    s.children[0].kill().unwrap(); // SIGKILL
    s.children[0].wait().unwrap();
    let _ = Command::new("kill").args(["-CONT", &agent0]).status();

    let mut r = RecordingReader::open(Path::new(&f)).unwrap();
    let mut n = 0u64;
    while let Some(step) = r.next_step() {
        assert_eq!(step.header.step, n);
        n += 1;
    }
    assert!(n >= 30, "{}", r.ending_message());
    assert_eq!(r.last_step(), Some(n - 1));
    assert!(
        matches!(
            r.ending(),
            Some(Ending::Unfinished { .. } | Ending::Truncated { .. })
        ),
        "{}",
        r.ending_message()
    );
    // Every complete step verifies; the end is a warning that names the last one.
    let out = murmur(&["replay", &f, "--verify", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ok"], true, "{v}");
    assert_eq!(v["steps_checked"], n, "{v}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("step {} is the last complete step", n - 1)),
        "{err}"
    );
}

#[test]
fn sigint_ends_an_in_process_run_at_a_step_boundary_with_its_report_and_a_readable_recording() {
    use std::io::Read;
    use std::os::unix::process::CommandExt;
    let s = Scratch::new("run-sigint");
    let f = s.file("interrupted.mcap");
    // A run far longer than the test, ended by SIGINT once it has recorded 30 steps.
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_murmur"));
    cmd.args(with(
        &["run", "--json", "--record", &f, "--steps", "1000000"],
        &["--robots", "4", "--obstacles", "3", "--seed", "6"],
    ))
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .stdin(Stdio::null());
    // SAFETY: only async-signal-safe calls between fork and exec: the child starts from the
    // default dispositions whatever the test runner ignores.
    unsafe {
        cmd.pre_exec(|| {
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            Ok(())
        });
    }
    let mut child = cmd.spawn().expect("murmur starts");
    struct Kill<'a>(&'a mut Child);
    impl Drop for Kill<'_> {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let child = Kill(&mut child);
    wait_for_steps(&f, 30, "the run");
    // SAFETY: plain kill(2) on our child.
    unsafe { libc::kill(child.0.id() as i32, libc::SIGINT) };
    let (mut out, mut err) = (String::new(), String::new());
    child
        .0
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    child
        .0
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    let status = child.0.wait().unwrap();
    assert_eq!(status.code(), Some(1), "{err}");
    let v: serde_json::Value =
        serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"));
    assert_eq!(v["interrupted"], true, "{v}");
    let steps = v["steps"].as_u64().unwrap();
    assert!((30..1_000_000).contains(&steps), "{v}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("ended early"), "{err}");
    // A finished recording of exactly those steps, every decision reproduced.
    let mut r = RecordingReader::open(Path::new(&f)).unwrap();
    let mut n = 0;
    while r.next_step().is_some() {
        n += 1;
    }
    assert_eq!(n, steps);
    assert!(
        matches!(r.ending(), Some(Ending::Complete)),
        "{}",
        r.ending_message()
    );
    assert_eq!(verified(&f)["steps_checked"], steps);
}
