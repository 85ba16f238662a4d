//! Multi-process runs: the world and one agent process per robot. Every test uses its own
//! run id (its own shared-memory namespace), checks that nothing is left behind, and never
//! leaves a process running.

mod common;
use common::{
    assert_left_nothing, files_of, hash_of, json, murmur, run_id, tiny_train_config, Guard,
    TempDir, EVERY_FAULT, SCENARIO, VARIANTS,
};
use std::process::Command;
use std::time::{Duration, Instant};

#[test]
fn seeded_faults_give_the_in_process_trajectory_in_lockstep_too() {
    // Lost cycles in bursts, latency with jitter, sensor noise: the same seeded streams in
    // the simulator and in every agent process.
    let faults = EVERY_FAULT;
    let mut args = vec!["run", "--json"];
    args.extend(SCENARIO);
    let clean = hash_of(&murmur(&args));
    args.extend(faults);
    let reference = hash_of(&murmur(&args));
    assert_ne!(clean, reference, "the faults must change the run");
    for transport in ["iceoryx2", "threads"] {
        let run = run_id(&format!("faults-{transport}"));
        let _guard = Guard(run.clone());
        let mut args = vec!["launch", "--json", "--transport", transport, "--run", &run];
        args.extend(SCENARIO);
        args.extend(faults);
        assert_eq!(hash_of(&murmur(&args)), reference, "transport {transport}");
        assert_left_nothing(&run, &run);
    }
}

#[test]
fn lockstep_is_bit_identical_to_the_in_process_run_on_every_transport() {
    let mut args = vec!["run", "--json"];
    args.extend(SCENARIO);
    let reference = hash_of(&murmur(&args));
    // iceoryx2 twice: sleeping on the futex doorbell (default) and on iceoryx2's events;
    // a raised (`--rt`) and pinned world changes timing only.
    for (transport, wake, world) in [
        ("iceoryx2", "futex", &[][..]),
        ("iceoryx2", "event", &["--rt"][..]),
        ("uds", "futex", &[][..]),
        ("threads", "futex", &["--rt", "--cpu", "0"][..]),
    ] {
        let run = run_id(&format!("det-{transport}-{wake}"));
        let _guard = Guard(run.clone());
        let mut args = vec!["launch", "--json", "--transport", transport, "--run", &run];
        args.extend(["--wake", wake]);
        args.extend(world);
        args.extend(SCENARIO);
        let out = murmur(&args);
        assert_eq!(
            hash_of(&out),
            reference,
            "transport {transport}, wake {wake}, {world:?}"
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["transport"], transport);
        assert_eq!(v["mode"], "lockstep");
        // What --rt got (SCHED_FIFO or a nice level) is in the report, and only with --rt.
        assert_eq!(
            v["world_priority"]["kind"].is_string(),
            world.contains(&"--rt"),
            "{v}"
        );
        for stage in ["to_agent", "decide", "to_world", "step"] {
            for q in ["p50", "p90", "p99", "p999", "max"] {
                assert!(
                    v["latency_us"][stage][q].as_f64().is_some_and(|x| x >= 0.0),
                    "{transport} {stage} {q}: {v}"
                );
            }
        }
        assert_eq!(v["latency_us"]["step"]["count"], 100, "{transport}");
        assert_eq!(v["latency_us"]["decide"]["count"], 800, "{transport}");
        assert_left_nothing(&run, transport);
    }
}

/// A scenario file, removed when dropped (also when the test fails).
struct TempFile(std::path::PathBuf);

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// The transports whose agents are processes that can be killed: iceoryx2, uds, and zenoh
/// when built with it.
fn process_transports() -> Vec<&'static str> {
    let mut t = vec!["iceoryx2", "uds"];
    if cfg!(feature = "zenoh") {
        t.push("zenoh");
    }
    t
}

/// paper-grid with robot 2's agent killed at t = 3.96 s (step 40) for good.
fn kill_scenario(tag: &str) -> TempFile {
    let good = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/scenarios/paper-grid.toml"
    ))
    .unwrap();
    let path = std::env::temp_dir().join(format!("murmur-{}-{tag}.toml", std::process::id()));
    std::fs::write(
        &path,
        format!("{good}\n[[faults.kill]]\nrobot = 2\nat_s = 3.96\n"),
    )
    .unwrap();
    TempFile(path)
}

#[test]
fn a_killed_agent_in_lockstep_gives_the_in_process_trajectory() {
    // A killed robot publishes no distribution; its neighbours take uniform in the
    // simulator and in the agent processes alike (the one rule of `Decider`).
    let path = kill_scenario("kill-det");
    let p = path.0.to_str().unwrap();
    let mut args = vec!["run", "--json", "--scenario", p];
    args.extend(SCENARIO);
    let reference = hash_of(&murmur(&args));
    args[2..4].copy_from_slice(&["--scenario", "paper-grid"]);
    assert_ne!(
        hash_of(&murmur(&args)),
        reference,
        "the kill must change the run"
    );
    for transport in process_transports() {
        let run = run_id(&format!("killdet-{transport}"));
        let _guard = Guard(run.clone());
        let mut args = vec!["launch", "--json", "--transport", transport, "--run", &run];
        args.extend(["--scenario", p]);
        args.extend(SCENARIO);
        let out = murmur(&args);
        assert_eq!(hash_of(&out), reference, "transport {transport}");
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let failed = &v["failed_robots"][0];
        assert_eq!(
            (&failed["robot"], &failed["step"]),
            (&2.into(), &40.into()),
            "{v}"
        );
        assert_left_nothing(&run, transport);
    }
}

#[test]
fn threads_refuse_agent_kills_they_cannot_carry_out() {
    let path = kill_scenario("kill-threads");
    let p = path.0.to_str().unwrap();
    let needle = "--transport threads cannot kill agents";
    let small = ["--robots", "4", "--steps", "10"];
    let mut flags = vec!["launch", "--transport", "threads", "--kill-agents", "1"];
    flags.extend(small);
    common::fails_with(&flags, needle);
    let mut scenario = vec!["launch", "--transport", "threads", "--scenario", p];
    scenario.extend(small);
    common::fails_with(&scenario, needle);
}

#[test]
fn two_concurrent_launches_do_not_interfere() {
    let (ra, rb) = (run_id("conc-a"), run_id("conc-b"));
    let _guards = (Guard(ra.clone()), Guard(rb.clone()));
    let spawn = |run: &str, seed: &str| {
        Command::new(env!("CARGO_BIN_EXE_murmur"))
            .args([
                "launch",
                "--json",
                "--run",
                run,
                "--robots",
                "6",
                "--obstacles",
                "4",
                "--steps",
                "60",
                "--seed",
                seed,
            ])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (spawn(&ra, "1"), spawn(&rb, "2"));
    let (a, b) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
    let want = |seed: &str| {
        hash_of(&murmur(&[
            "run",
            "--json",
            "--robots",
            "6",
            "--obstacles",
            "4",
            "--steps",
            "60",
            "--seed",
            seed,
        ]))
    };
    assert_eq!(hash_of(&a), want("1"));
    assert_eq!(hash_of(&b), want("2"));
}

#[test]
fn an_agent_without_a_world_gives_up_with_a_clear_message_and_leaves_nothing() {
    for transport in ["iceoryx2", "uds"] {
        let run = run_id(&format!("no-world-{transport}"));
        let _guard = Guard(run.clone());
        let start = Instant::now();
        let out = murmur(&[
            "agent",
            "--run",
            &run,
            "--transport",
            transport,
            "--id",
            "0",
            "--robots",
            "4",
            "--frame-timeout",
            "0.5",
        ]);
        assert!(!out.status.success());
        assert!(start.elapsed() < Duration::from_secs(20));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("no frame from the world"), "{err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert_left_nothing(&run, transport);
    }
}

#[test]
fn a_world_and_agents_started_by_hand_give_the_in_process_run_and_leave_nothing() {
    for transport in ["iceoryx2", "uds"] {
        let run = run_id(&format!("by-hand-{transport}"));
        let _guard = Guard(run.clone());
        let flags = ["--robots", "3", "--obstacles", "2", "--steps", "20"];
        let spawn = |args: &[&str]| {
            Command::new(env!("CARGO_BIN_EXE_murmur"))
                .args(args)
                .args(["--run", &run, "--transport", transport])
                .args(flags)
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        };
        let world = spawn(&["world", "--json"]);
        let agents: Vec<_> = (0..3)
            .map(|i| spawn(&["agent", "--id", &i.to_string()]))
            .collect();
        let out = world.wait_with_output().unwrap();
        for a in agents {
            let o = a.wait_with_output().unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        }
        assert!(
            out.status.success(),
            "{transport}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let mut args = vec!["run", "--json"];
        args.extend(flags);
        assert_eq!(hash_of(&out), hash_of(&murmur(&args)), "{transport}");
        assert_left_nothing(&run, transport);
    }
}

#[test]
fn a_world_without_agents_names_the_missing_ones() {
    let run = run_id("no-agents");
    let _guard = Guard(run.clone());
    let out = murmur(&[
        "world",
        "--run",
        &run,
        "--robots",
        "3",
        "--obstacles",
        "2",
        "--startup-timeout",
        "0.5",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("agents never came") && err.contains("0, 1, 2"),
        "{err}"
    );
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert_left_nothing(&run, "world");
}

#[test]
fn launch_rejects_what_the_runtime_cannot_hold() {
    let out = murmur(&["launch", "--robots", "5000"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("exceed the iceoryx2 transport's limit"),
        "{err}"
    );
    let out = murmur(&["launch", "--transport", "pigeons"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown transport `pigeons`"));
    let out = murmur(&["launch", "--run", "bad/id"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--run `bad/id`"));
    // A leading '-' would read as a flag in the children's arguments.
    for id in ["--run=-x", "--run=-"] {
        let out = murmur(&["launch", id]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{id}");
        assert!(
            err.contains("starting with a letter or digit"),
            "{id}: {err}"
        );
        assert_eq!(err.trim_end().lines().count(), 1, "{id}: {err}");
    }
}

fn realtime(run: &str, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "launch",
        "--json",
        "--mode",
        "realtime",
        "--run",
        run,
        "--robots",
        "6",
        "--obstacles",
        "4",
    ];
    args.extend(extra);
    let out = murmur(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("one JSON object")
}

#[test]
fn realtime_mode_holds_commands_and_brakes_robots_whose_commands_are_stale() {
    // 15 control periods at 10 Hz: 1.5 s of wall time at 120 Hz.
    let run = run_id("rt");
    let _guard = Guard(run.clone());
    let v = realtime(&run, &["--steps", "15"]);
    assert_eq!(v["mode"], "realtime");
    // `steps` counts control periods, as --steps does; the world's ticks are their own field.
    assert_eq!(v["steps"], 15);
    let rt = &v["realtime"];
    assert_eq!(rt["ticks"], 180);
    let commands = rt["commands"].as_u64().unwrap();
    assert!(
        (60..=120).contains(&commands),
        "6 agents at 10 Hz for 1.5 s sent {commands}: {rt}"
    );
    // The clock starts once every robot has its first command: no robot ever brakes in a
    // healthy run, not even at the start.
    assert_eq!(rt["failsafe_robot_ticks"], 0, "{rt}");
    assert!(
        rt["first_commands_s"].as_f64().is_some_and(|s| s > 0.0),
        "{rt}"
    );
    // Spread clocks (the default): 6 agents over 12 ticks per control period never all
    // land in one tick.
    assert!(rt["max_commands_per_tick"].as_u64().unwrap() < 6, "{rt}");
    for k in [
        "tick_jitter_us",
        "command_age_us",
        "to_world_us",
        "command_interval_us",
    ] {
        assert!(rt[k]["p50"].as_f64().is_some(), "{k}: {rt}");
    }
    assert_left_nothing(&run, &run);

    // Agents at 2 Hz with commands valid for a tenth of a period: the world brakes most of
    // the time.
    let run = run_id("rt-stale");
    let _guard = Guard(run.clone());
    let v = realtime(
        &run,
        &[
            "--steps",
            "3",
            "--control-hz",
            "2",
            "--max-command-age",
            "0.1",
        ],
    );
    let rt = &v["realtime"];
    let ticks = rt["ticks"].as_u64().unwrap();
    assert_eq!(ticks, 180);
    assert!(
        rt["failsafe_robot_ticks"].as_u64().unwrap() > 6 * ticks / 2,
        "{rt}"
    );
}

#[test]
fn dead_agents_in_lockstep_are_marked_failed_and_the_run_completes() {
    for transport in process_transports() {
        let run = run_id(&format!("dead-{transport}"));
        let _guard = Guard(run.clone());
        let out = murmur(&[
            "launch",
            "--json",
            "--run",
            &run,
            "--transport",
            transport,
            "--robots",
            "8",
            "--obstacles",
            "8",
            "--steps",
            "120",
            "--kill-agents",
            "2,5",
            "--kill-at-step",
            "40",
            "--agent-timeout",
            "5",
            "--restarts",
            "0",
        ]);
        assert!(
            out.status.success(),
            "{transport}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["steps"], 120, "{transport}: {v}");
        let failed = v["failed_robots"].as_array().unwrap();
        let robots: Vec<(u64, u64)> = failed
            .iter()
            .map(|f| (f["robot"].as_u64().unwrap(), f["step"].as_u64().unwrap()))
            .collect();
        assert_eq!(robots, [(2, 40), (5, 40)], "{transport}: {v}");
        for f in failed {
            // Noticed through the transport (dead process), far sooner than the 5 s timeout.
            assert_eq!(f["detected_by"], "dead", "{transport}: {f}");
            assert!(
                f["detected_ms"].as_f64().unwrap() < 4000.0,
                "{transport}: {f}"
            );
            assert!(f["rejoined_step"].is_null(), "{transport}: {f}");
        }
        assert_eq!(v["restarts"], serde_json::json!([]), "{transport}");
        assert_left_nothing(&run, transport);
    }
}

#[test]
fn stale_files_of_a_killed_run_are_cleaned_at_the_next_start_but_a_live_run_is_left_alone() {
    let (stale, live) = (run_id("stale"), run_id("live"));
    let _guards = (Guard(stale.clone()), Guard(live.clone()));
    let agent = |run: &str| {
        Command::new(env!("CARGO_BIN_EXE_murmur"))
            .args([
                "agent",
                "--run",
                run,
                "--id",
                "0",
                "--robots",
                "2",
                "--frame-timeout",
                "60",
            ])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap()
    };
    // An agent waiting for a world that never comes, killed with SIGKILL: its files stay.
    let mut killed = agent(&stale);
    let mut alive = agent(&live);
    let until = Instant::now() + Duration::from_secs(10);
    while (files_of(&stale).is_empty() || files_of(&live).is_empty()) && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(20));
    }
    killed.kill().unwrap();
    killed.wait().unwrap();
    assert!(
        !files_of(&stale).is_empty(),
        "the killed agent left nothing to clean"
    );
    // Any launch cleans dead runs first.
    let out = murmur(&[
        "launch",
        "--robots",
        "2",
        "--obstacles",
        "1",
        "--steps",
        "5",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        files_of(&stale).is_empty(),
        "stale files left: {:?}",
        files_of(&stale)
    );
    assert!(
        !files_of(&live).is_empty(),
        "a live run's files were removed"
    );
    alive.kill().unwrap();
    alive.wait().unwrap();
}

/// Start `murmur` with `args` (and RUST_LOG=info), wait until its stderr has shown `needle`
/// `times` times (panics after `limit`), then SIGINT it. Returns its stdout and whole stderr. The child is
/// killed if the test panics.
fn interrupt_when(args: &[&str], needle: &str, times: usize, limit: Duration) -> (String, String) {
    let (out, err, _) = signal_when(args, needle, times, limit, libc::SIGINT);
    (out, err)
}

/// [`interrupt_when`] with signal `sig`; also returns the exit status.
fn signal_when(
    args: &[&str],
    needle: &str,
    times: usize,
    limit: Duration,
    sig: i32,
) -> (String, String, std::process::ExitStatus) {
    let mut seen = 0;
    drive(args, limit, sig, &mut |line| {
        seen += line.contains(needle) as usize;
        seen >= times
    })
}

/// Start `murmur` with `args` (and RUST_LOG=info), hand each line of its stderr to `script`
/// until it says done (panics after `limit`), then send it `sig`. Returns its stdout, whole
/// stderr and exit status. The child is killed if the test panics.
fn drive(
    args: &[&str],
    limit: Duration,
    sig: i32,
    script: &mut dyn FnMut(&str) -> bool,
) -> (String, String, std::process::ExitStatus) {
    use std::io::{BufRead, BufReader, Read};
    use std::os::unix::process::CommandExt;
    use std::process::Stdio;
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_murmur"));
    cmd.args(args)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    // SAFETY: only async-signal-safe calls between fork and exec. The test runs under
    // whatever signal dispositions it was started with (`nohup` ignores SIGHUP, a background
    // job SIGINT and SIGQUIT); the child must start from the defaults, as in a terminal.
    unsafe {
        cmd.pre_exec(|| {
            for sig in [libc::SIGHUP, libc::SIGINT, libc::SIGQUIT, libc::SIGTERM] {
                libc::signal(sig, libc::SIG_DFL);
            }
            Ok(())
        });
    }
    let mut child = cmd.spawn().expect("murmur starts");
    struct Kill(i32);
    impl Drop for Kill {
        fn drop(&mut self) {
            // SAFETY: plain kill(2); harmless if the process is gone.
            unsafe { libc::kill(self.0, libc::SIGKILL) };
        }
    }
    let pid = child.id() as i32;
    let _kill = Kill(pid);
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut err = String::new();
    let until = Instant::now() + limit;
    loop {
        let left = until.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) => {
                err.push_str(&line);
                err.push('\n');
                if script(&line) {
                    break;
                }
            }
            Err(_) => panic!("not done within {limit:?}; stderr so far:\n{err}"),
        }
    }
    // SAFETY: plain kill(2) on our child.
    unsafe { libc::kill(pid, sig) };
    let mut out = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    let status = child.wait().unwrap();
    for line in rx.iter() {
        err.push_str(&line);
        err.push('\n');
    }
    (out, err, status)
}

/// Pids of run `run`'s agent processes.
fn agent_pids(run: &str) -> Vec<i32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse().ok()) else {
            continue;
        };
        if let Ok(cmd) = std::fs::read(e.path().join("cmdline")) {
            let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
            if cmd.contains(run) && cmd.contains(" agent ") {
                pids.push(pid);
            }
        }
    }
    pids
}

#[test]
fn agents_killed_at_the_same_instant_are_all_found_by_the_dead_check_not_the_timeout() {
    let run = run_id("kill-all");
    let _guard = Guard(run.clone());
    let n = 6;
    let mut killed = false;
    let mut failed = 0;
    let (out, err, _) = drive(
        &[
            "launch",
            "--json",
            "--run",
            &run,
            "--robots",
            "6",
            "--restarts",
            "0",
            "--steps",
            "1000000",
        ],
        Duration::from_secs(60),
        libc::SIGINT,
        &mut |line| {
            if line.contains("every agent said hello") && !killed {
                std::thread::sleep(Duration::from_millis(300));
                let pids = agent_pids(&run);
                assert_eq!(pids.len(), n, "agents of {run}: {pids:?}");
                for pid in pids {
                    // SAFETY: plain kill(2) on this test's own agents.
                    unsafe { libc::kill(pid, libc::SIGKILL) };
                }
                killed = true;
            }
            failed += line.contains("robot marked failed") as usize;
            failed >= n
        },
    );
    let v: serde_json::Value =
        serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: `{out}`\n{err}"));
    let failed = v["failed_robots"].as_array().unwrap();
    assert_eq!(failed.len(), n, "{v}");
    for f in failed {
        assert_eq!(f["detected_by"], "dead", "{f}");
        // The dead check runs every ~60 ms; the step timeout is 5 s.
        assert!(f["detected_ms"].as_f64().unwrap() < 2000.0, "{f}");
    }
}

#[test]
fn term_hup_and_quit_end_a_launch_with_its_report_status_1_and_nothing_left() {
    for (sig, name) in [
        (libc::SIGTERM, "term"),
        (libc::SIGHUP, "hup"),
        (libc::SIGQUIT, "quit"),
    ] {
        let run = run_id(&format!("sig-{name}"));
        let _guard = Guard(run.clone());
        let (out, err, status) = signal_when(
            &[
                "launch", "--json", "--run", &run, "--robots", "3", "--steps", "10000000",
            ],
            "every agent said hello",
            1,
            Duration::from_secs(60),
            sig,
        );
        assert_eq!(status.code(), Some(1), "{name}: {status}\n{err}");
        let v: serde_json::Value = serde_json::from_str(out.trim())
            .unwrap_or_else(|e| panic!("{name}: {e}: `{out}`\n{err}"));
        assert_eq!(v["interrupted"], true, "{name}: {v}");
        assert!(err.contains("interrupted"), "{name}: {err}");
        assert_left_nothing(&run, name);
    }
}

#[test]
fn a_launch_stopped_while_it_starts_exits_1_in_one_line_and_leaves_nothing() {
    for tag in ["a", "b", "c"] {
        let run = run_id(&format!("sig-start-{tag}"));
        let _guard = Guard(run.clone());
        // At "launched" the world is opening its ports or waiting for the agents' hellos.
        let (_, err, status) = signal_when(
            &[
                "launch", "--run", &run, "--robots", "6", "--steps", "10000000",
            ],
            "launched",
            1,
            Duration::from_secs(60),
            libc::SIGTERM,
        );
        assert_eq!(status.code(), Some(1), "{status}\n{err}");
        let errors: Vec<&str> = err.lines().filter(|l| l.contains("error")).collect();
        assert_eq!(errors.len(), 1, "{err}");
        assert!(errors[0].contains("interrupted"), "{err}");
        assert_left_nothing(&run, tag);
    }
}

#[test]
fn killed_agents_are_restarted_and_rejoin_and_sigint_ends_the_run_with_its_report() {
    for transport in process_transports() {
        let run = run_id(&format!("rejoin-{transport}"));
        let _guard = Guard(run.clone());
        let rec = std::env::temp_dir().join(format!("{run}.mcap"));
        struct Rm(std::path::PathBuf);
        impl Drop for Rm {
            fn drop(&mut self) {
                let _ = std::fs::remove_file(&self.0);
            }
        }
        let _rm = Rm(rec.clone());
        // A run far longer than the test: it ends by SIGINT once both robots rejoined.
        let (out, err) = interrupt_when(
            &[
                "launch",
                "--record",
                rec.to_str().unwrap(),
                "--json",
                "--run",
                &run,
                "--transport",
                transport,
                "--robots",
                "8",
                "--obstacles",
                "8",
                "--steps",
                "1000000",
                "--kill-agents",
                "2,5",
                "--kill-at-step",
                "30",
            ],
            "agent rejoined",
            2,
            Duration::from_secs(60),
        );
        let v: serde_json::Value = serde_json::from_str(out.trim())
            .unwrap_or_else(|e| panic!("{transport}: {e}: `{out}`\n{err}"));
        assert_eq!(v["interrupted"], true, "{transport}: {v}");
        let steps = v["steps"].as_u64().unwrap();
        assert!(steps > 30 && steps < 1_000_000, "{transport}: {v}");
        let failed = v["failed_robots"].as_array().unwrap();
        let restarts = v["restarts"].as_array().unwrap();
        assert_eq!(restarts.len(), 2, "{transport}: {v}");
        assert!(failed.len() >= 2, "{transport}: {v}");
        for f in failed {
            assert_eq!(f["step"].as_u64().unwrap(), 30, "{transport}: {f}");
            assert!(
                f["detected_ms"].as_f64().unwrap() < 4000.0,
                "{transport}: {f}"
            );
        }
        // At least one has rejoined (the needle); by the end of the run both usually have.
        assert!(
            failed
                .iter()
                .any(|f| f["rejoined_step"].as_u64().is_some_and(|k| k > 30)),
            "{transport}: {v}"
        );
        assert!(err.contains("interrupted"), "{transport}: {err}");
        // The recording holds every step up to the interruption, and every decision in it —
        // before the crash, and of the neighbours of the restarted agents after it — is
        // reproduced by re-running the policy.
        let out = murmur(&["replay", rec.to_str().unwrap(), "--verify", "--json"]);
        assert!(
            out.status.success(),
            "{transport}: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(r["steps_checked"], steps, "{transport}: {r}");
        assert_left_nothing(&run, transport);
    }
}

#[test]
fn realtime_agents_that_die_are_restarted_and_drive_again() {
    let run = run_id("restart-realtime");
    let _guard = Guard(run.clone());
    // 2 s of real time; robots 1 and 4 die 0.5 s in (tick 60 of 120 Hz).
    let v = realtime(
        &run,
        &[
            "--steps",
            "20",
            "--kill-agents",
            "1,4",
            "--kill-at-step",
            "60",
        ],
    );
    let restarts = v["restarts"].as_array().unwrap();
    let mut robots: Vec<u64> = restarts
        .iter()
        .map(|r| r["robot"].as_u64().unwrap())
        .collect();
    robots.sort_unstable();
    assert_eq!(robots, [1, 4], "{v}");
    // Commands keep coming after the restart: 6 agents at 10 Hz for 2 s, minus the gap.
    let commands = v["realtime"]["commands"].as_u64().unwrap();
    assert!(commands > 80, "{v}");
    for o in v["realtime"]["outages"].as_array().unwrap() {
        assert!(o["to_s"].as_f64().is_some(), "an outage never ended: {v}");
    }
    assert_left_nothing(&run, &run);

    // The same with a recording: complete, readable by --stats; --verify says why not.
    let run = run_id("restart-realtime-rec");
    let _guard = Guard(run.clone());
    let rec = std::env::temp_dir().join(format!("{run}.mcap"));
    let path = rec.to_str().unwrap();
    let v = realtime(
        &run,
        &[
            "--steps",
            "10",
            "--kill-agents",
            "1",
            "--kill-at-step",
            "30",
            "--record",
            path,
        ],
    );
    assert_eq!(v["restarts"].as_array().unwrap().len(), 1, "{v}");
    let stats = murmur(&["replay", path, "--stats", "--json"]);
    let verify = murmur(&["replay", path, "--verify"]);
    let _ = std::fs::remove_file(&rec);
    assert!(
        stats.status.success(),
        "{}",
        String::from_utf8_lossy(&stats.stderr)
    );
    let st: serde_json::Value = serde_json::from_slice(&stats.stdout).unwrap();
    assert_eq!(st["ending"], "complete", "{st}");
    assert!(!verify.status.success());
    assert!(String::from_utf8_lossy(&verify.stderr).contains("real-time"));
}

#[test]
fn bench_latency_measures_both_wake_ups_with_their_floors_and_one_trajectory() {
    let v = json(&[
        "bench",
        "latency",
        "--robots",
        "3",
        "--steps",
        "20",
        "--warmup",
        "2",
        "--transport",
        "iceoryx2,uds,threads",
        "--policy",
        "olfati-saber",
        "--json",
    ]);
    let r = v["results"].as_array().expect("results");
    let kinds: Vec<(String, String)> = r
        .iter()
        .map(|e| {
            (
                e["transport"].as_str().unwrap().to_string(),
                e["wake"].as_str().unwrap_or("-").to_string(),
            )
        })
        .collect();
    let want = [
        ("iceoryx2", "futex"),
        ("iceoryx2", "event"),
        ("uds", "-"),
        ("threads", "-"),
    ];
    assert_eq!(
        kinds,
        want.map(|(t, w)| (t.to_string(), w.to_string())),
        "{v}"
    );
    // Every process transport against its own floor and against what the machine allows
    // (its floor plus the threads step of this run); the threads transport has neither.
    let threads = r[3]["step_us"]["p50"].as_f64().unwrap();
    for e in r {
        assert!(e["step_us"]["p50"].as_f64().is_some_and(|x| x > 0.0), "{e}");
        assert_eq!(e["trajectory_hash"], r[0]["trajectory_hash"], "{v}");
        if e["transport"] == "threads" {
            assert!(e.get("floor_us").is_none(), "{e}");
            continue;
        }
        let step = e["step_us"]["p50"].as_f64().unwrap();
        let floor = e["floor_us"]["p50"].as_f64().expect("floor");
        let ratio = e["step_over_floor"].as_f64().expect("ratio");
        assert!((ratio - step / floor).abs() < 1e-9, "{e}");
        let got = e["over_machine"].as_f64().expect("over_machine");
        assert!((got - step / (floor + threads)).abs() < 1e-9, "{e}");
        assert_eq!(
            e["step_over_event_floor"].as_f64().is_some(),
            e["transport"] == "iceoryx2",
            "{e}"
        );
    }
    assert!(r[3].get("over_machine").is_none(), "{v}");
}

#[test]
fn bench_realtime_measures_each_world_priority_and_agent_clock_against_lockstep() {
    let v = json(&[
        "bench",
        "realtime",
        "--robots",
        "4",
        "--steps",
        "4",
        "--obstacles",
        "3",
        "--rt",
        "on,off",
        "--agent-clock",
        "spread,aligned",
        "--json",
    ]);
    let r = v["results"].as_array().expect("results");
    let kinds: Vec<(bool, &str)> = r
        .iter()
        .map(|e| {
            (
                e["rt"].as_bool().unwrap(),
                e["agent_clock"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        kinds,
        [
            (true, "spread"),
            (true, "aligned"),
            (false, "spread"),
            (false, "aligned")
        ],
        "{v}"
    );
    // The in-process run of the same seed, once per robot count.
    let lockstep = &r[0]["lockstep_success_rate"];
    assert!(lockstep.as_f64().is_some(), "{v}");
    for e in r {
        assert_eq!(e["robots"], 4, "{e}");
        // 4 control periods at 10 Hz of a 120 Hz world.
        assert_eq!(e["ticks"], 48, "{e}");
        assert_eq!(&e["lockstep_success_rate"], lockstep, "{e}");
        assert_eq!(e["world_priority"].is_string(), e["rt"] == true, "{e}");
        for k in ["tick_jitter_us", "tick_work_us", "command_age_us"] {
            assert!(e[k]["p99"].as_f64().is_some_and(|x| x >= 0.0), "{k}: {e}");
        }
        let periods = e["command_age_p99_periods"].as_f64().unwrap();
        let age = e["command_age_us"]["p99"].as_f64().unwrap();
        assert!((periods - age * 1e-5).abs() < 1e-9, "{e}");
        assert!(e["startup_s"].as_f64().is_some_and(|s| s > 0.0), "{e}");
        assert!(
            e["first_commands_s"].as_f64().is_some_and(|s| s > 0.0),
            "{e}"
        );
    }
}

#[test]
fn launch_floor_prints_the_bare_round_trip() {
    let run = run_id("floor");
    let _guard = Guard(run.clone());
    let out = murmur(&[
        "launch", "--robots", "3", "--floor", "30", "--run", &run, "--wake", "futex",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    assert_eq!(v["floor_us"]["count"], 30, "{v}");
    assert!(v["wall_s"].as_f64().is_some_and(|w| w > 0.0), "{v}");
    assert_left_nothing(&run, &run);
}

#[test]
fn flocks_that_meet_give_the_in_process_trajectory_in_lockstep() {
    // Two flocks of 4 head-on, in sight of each other from the first step, so every robot's
    // observation holds robots of the other flock; a freshly initialised policy has non-zero
    // weights on those inputs, so an agent that saw other flocks differently from the
    // simulator would diverge.
    let dir = TempDir::new("meet");
    let scenario = dir.join("meet.toml");
    std::fs::write(
        &scenario,
        r#"name = "meet"
steps = 60
[[flocks]]
robots = 4
spawn = { kind = "cluster", center = [-1.2, 0.0], spacing = 0.8, jitter = 0.05 }
target = { kind = "line", start = [-1.2, 0.0], velocity = [0.3, 0.0] }
[[flocks]]
robots = 4
spawn = { kind = "cluster", center = [1.2, 0.1], spacing = 0.8, jitter = 0.05 }
target = { kind = "line", start = [1.2, 0.1], velocity = [-0.3, 0.0] }
"#,
    )
    .unwrap();
    let config = dir.join("tiny.toml");
    std::fs::write(
        &config,
        format!(
            "scenario = {:?}\nepisodes = 1\nepisodes_per_batch = 1\nsteps = 10\nminibatch = 16\n\
             [actor]\nnbr_embed = 8\nvalue_dim = 8\nown_embed = 8\nhidden = [16]\n\
             [critic]\nnbr_embed = 8\nown_embed = 8\nhidden = [16]\n",
            scenario.display().to_string()
        ),
    )
    .unwrap();
    let out = dir.join("trained");
    let t = murmur(&[
        "train",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(t.status.success(), "{}", String::from_utf8_lossy(&t.stderr));
    // A barely trained network is near uniform and its greedy action hardly depends on the
    // observation: make the other-flock inputs dominate, so the test fails where they differ.
    let mut a = murmur_policies::nn::load_actor(&out.join("policy.safetensors")).unwrap();
    let own = a.net.layout.get("own_embed.weight").unwrap().range();
    use murmur_policies::nn::features::{N_OWN, N_OWN_V1};
    for row in a.params[own].chunks_exact_mut(N_OWN) {
        row[N_OWN_V1..].iter_mut().for_each(|w| *w *= 100.0);
    }
    let policy = dir.join("sensitive.safetensors");
    let meta = Default::default();
    murmur_policies::nn::save_actor(&policy, &a.net, &a.params, &a.scales, &meta).unwrap();
    let (sc, pol) = (scenario.to_str().unwrap(), policy.to_str().unwrap());
    let reference = hash_of(&murmur(&[
        "run",
        "--json",
        "--scenario",
        sc,
        "--policy",
        pol,
    ]));
    for transport in ["iceoryx2", "uds"] {
        let flags = ["--scenario", sc, "--policy", pol, "--transport", transport];
        let hash = lockstep_hash(&format!("meet-{transport}"), &flags);
        assert_eq!(hash, reference, "{transport}");
    }
}

/// The trajectory hash of a lock-step launch of `flags` under a fresh run id for `tag`,
/// which is checked to leave nothing behind.
fn lockstep_hash(tag: &str, flags: &[&str]) -> String {
    let run = run_id(tag);
    let _guard = Guard(run.clone());
    let hash = hash_of(&murmur(
        &[&["launch", "--json", "--run", &run], flags].concat(),
    ));
    assert_left_nothing(&run, tag);
    hash
}

#[test]
fn the_shield_stops_contacts_and_runs_alike_in_lockstep() {
    // Six robots sent at 0.5 m/s straight at a block, a cylinder beside their way: Vásárhelyi's
    // controller (no obstacle term strong enough at this speed) touches the block; under the
    // shield no robot touches anything, and the shielded run is the same in lock-step.
    let dir = TempDir::new("shield");
    let scenario = dir.join("block.toml");
    std::fs::write(
        &scenario,
        r#"name = "block"
steps = 100
[[flocks]]
robots = 6
spawn = { kind = "cluster", center = [-1.5, 0.0], spacing = 0.6, jitter = 0.05 }
target = { kind = "line", start = [-1.5, 0.0], velocity = [0.5, 0.0] }
[[obstacles.fixed]]
kind = "polygon"
points = [[0.0, -0.4], [0.4, -0.4], [0.4, 0.4], [0.0, 0.4]]
[[obstacles.fixed]]
kind = "circle"
center = [1.2, 1.0]
radius = 0.3
"#,
    )
    .unwrap();
    let sc = scenario.to_str().unwrap();
    let run = |policy: &str| json(&["run", "--json", "--scenario", sc, "--policy", policy]);
    let raw = run("vasarhelyi");
    assert!(raw["collisions"].as_u64().unwrap() > 0, "{raw}");
    assert!(raw.get("shield_interventions").is_none(), "{raw}");
    for policy in ["vasarhelyi+shield", "ppo+shield"] {
        let shielded = run(policy);
        assert_eq!(shielded["collisions"], 0, "{policy}: {shielded}");
        // Vásárhelyi needs the shield here; whether the shipped `ppo` does depends on its
        // weights, so only the count's presence is checked for it.
        let replaced = shielded["shield_interventions"].as_u64().unwrap();
        assert!(policy != "vasarhelyi+shield" || replaced > 0, "{shielded}");
        assert!(
            shielded["min_distance"].as_f64().unwrap() > 0.3,
            "{policy}: {shielded}"
        );
        if policy == "vasarhelyi+shield" {
            assert_ne!(
                shielded["trajectory_hash"], raw["trajectory_hash"],
                "the shield intervened"
            );
        }
        let hash = lockstep_hash("shield-launch", &["--scenario", sc, "--policy", policy]);
        assert_eq!(
            hash,
            shielded["trajectory_hash"].as_str().unwrap(),
            "{policy}"
        );
    }
    // A recording of a shielded run replays as shielded, bit for bit.
    let rec = dir.join("shielded.mcap");
    let rec = rec.to_str().unwrap();
    json(&[
        "run",
        "--json",
        "--scenario",
        sc,
        "--policy",
        "vasarhelyi+shield",
        "--record",
        rec,
    ]);
    let verify = murmur(&["replay", "--verify", rec]);
    assert!(
        verify.status.success(),
        "{}",
        String::from_utf8_lossy(&verify.stderr)
    );
}

#[test]
fn every_action_selection_runs_in_process_in_lockstep_and_in_replay_alike() {
    // A learned policy's action selection is part of its name; each is a different trajectory
    // (`@greedy` is the plain name's), and each is the same in lock-step and in replay.
    let dir = TempDir::new("selection");
    let flags = [
        "--robots",
        "6",
        "--obstacles",
        "10",
        "--steps",
        "40",
        "--seed",
        "3",
    ];
    let run = |policy: &str| {
        let out = json(&[&["run", "--json", "--policy", policy], &flags[..]].concat());
        out["trajectory_hash"].as_str().unwrap().to_string()
    };
    let greedy = run("ppo-aa");
    assert_eq!(run("ppo-aa@greedy"), greedy);
    let mut seen = vec![greedy];
    for policy in ["ppo-aa@sample", "ppo-aa@mean:0.15", "ppo@mean+shield"] {
        // One recorded run gives both the trajectory and the file replay checks.
        let rec = dir.join("sel.mcap");
        let rec = rec.to_str().unwrap();
        let out = json(
            &[
                &["run", "--json", "--policy", policy, "--record", rec],
                &flags[..],
            ]
            .concat(),
        );
        let hash = out["trajectory_hash"].as_str().unwrap().to_string();
        assert!(!seen.contains(&hash), "{policy} is another trajectory");
        let launched = lockstep_hash("selection", &[&["--policy", policy], &flags[..]].concat());
        assert_eq!(launched, hash, "{policy}");
        let verify = murmur(&["replay", "--verify", rec]);
        assert!(
            verify.status.success(),
            "{policy}: {}",
            String::from_utf8_lossy(&verify.stderr)
        );
        seen.push(hash);
    }
    let bad = murmur(&[&["run", "--policy", "hpfc@mean"], &flags[..]].concat());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("hpfc@mean"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}

/// A launch of `flags` under `run` in the background, its output captured.
fn spawn_launch(run: &str, flags: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_murmur"))
        .args(["launch", "--json", "--run", run])
        .args(flags)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("murmur starts")
}

/// Wait until `run` has shared-memory files (its world and agents are up).
fn wait_for_files(run: &str) {
    let start = Instant::now();
    while files_of(run).iter().all(|f| f.contains("murmur-claim-")) {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "{run} never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_live_runs_id_is_refused_at_once_and_the_live_run_is_untouched() {
    let run = run_id("claim");
    let _guard = Guard(run.clone());
    let flags = [
        "--robots",
        "8",
        "--obstacles",
        "8",
        "--steps",
        "40000",
        "--seed",
        "4",
        "--policy",
        "olfati-saber",
    ];
    let mut args = vec!["run", "--json"];
    args.extend(flags);
    let reference = hash_of(&murmur(&args));
    let first = spawn_launch(&run, &flags);
    wait_for_files(&run);
    let t = Instant::now();
    let second = murmur(&[
        "launch", "--json", "--run", &run, "--robots", "8", "--steps", "300",
    ]);
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success(), "the second launch ran: {err}");
    assert!(err.contains("is in use by a live run (pid"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(
        t.elapsed() < Duration::from_secs(5),
        "refused after {:?}",
        t.elapsed()
    );
    // The first run went on untouched: the in-process trajectory, every robot alive.
    let out = first.wait_with_output().unwrap();
    assert_eq!(hash_of(&out), reference);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["success_rate"], 1.0, "{v}");
    assert_left_nothing(&run, "claim");
}

#[test]
fn an_id_whose_launch_was_killed_can_be_launched_again_at_once() {
    let run = run_id("relaunch");
    let _guard = Guard(run.clone());
    let mut args = vec!["run", "--json"];
    args.extend(SCENARIO);
    let reference = hash_of(&murmur(&args));
    for round in 0..2 {
        let mut killed = spawn_launch(&run, &["--robots", "8", "--steps", "1000000"]);
        wait_for_files(&run);
        // Well into the run: every agent has its ports open.
        std::thread::sleep(Duration::from_millis(800));
        killed.kill().unwrap();
        killed.wait().unwrap();
        let mut args = vec!["launch", "--json", "--run", &run];
        args.extend(SCENARIO);
        assert_eq!(hash_of(&murmur(&args)), reference, "round {round}");
    }
    assert_left_nothing(&run, "relaunch");
}

#[test]
fn every_training_variant_writes_a_policy_that_runs_in_process_and_in_lockstep_alike() {
    let dir = std::env::temp_dir().join(format!("murmur-variants-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mut weights = Vec::new();
    for variant in VARIANTS {
        let cfg = dir.join(format!("{variant}.toml"));
        std::fs::write(&cfg, tiny_train_config(variant)).unwrap();
        let out = dir.join(variant);
        let (c, o) = (cfg.to_str().unwrap(), out.to_str().unwrap());
        let r = murmur(&["train", "--config", c, "--episodes", "5", "--out", o]);
        assert!(
            r.status.success(),
            "{variant}: {}",
            String::from_utf8_lossy(&r.stderr)
        );
        let updates = std::fs::read_to_string(out.join("updates.csv")).unwrap();
        // Batches of 2, 2 and 1 episodes, each with a finite loss.
        assert_eq!(updates.lines().count(), 4, "{variant}: {updates}");
        let header: Vec<&str> = updates.lines().next().unwrap().split(',').collect();
        let loss = header
            .iter()
            .position(|h| *h == "value_loss" || *h == "td_loss")
            .unwrap();
        for row in updates.lines().skip(1) {
            let v: f64 = row.split(',').nth(loss).unwrap().parse().unwrap();
            assert!(v.is_finite(), "{variant}: {row}");
        }
        let policy = out.join("policy.safetensors");
        let p = policy.to_str().unwrap();
        let mut args = vec!["run", "--json", "--policy", p];
        args.extend(SCENARIO);
        let reference = hash_of(&murmur(&args));
        let run = run_id(&format!("variant-{variant}"));
        let _guard = Guard(run.clone());
        let mut args = vec!["launch", "--json", "--run", &run, "--policy", p];
        args.extend(SCENARIO);
        assert_eq!(hash_of(&murmur(&args)), reference, "{variant}");
        assert_left_nothing(&run, variant);
        weights.push(murmur_policies::nn::load_actor(&policy).unwrap().params);
    }
    // Five algorithms, five different policies (same seed, same first episodes).
    for (k, w) in weights.iter().enumerate() {
        assert!(
            !weights[..k].contains(w),
            "{} learned like an earlier one",
            VARIANTS[k]
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
