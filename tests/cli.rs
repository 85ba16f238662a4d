//! The `murmur` binary as a user runs it: output, determinism, behaviour, bad input.

mod common;
use common::{fails_with, json, murmur};

#[test]
fn run_json_has_the_promised_fields_and_is_deterministic() {
    let args = [
        "run",
        "--scenario",
        "paper-grid",
        "--robots",
        "30",
        "--obstacles",
        "30",
        "--seed",
        "1",
        "--steps",
        "120",
        "--json",
    ];
    let a = json(&args);
    for key in [
        "robots",
        "steps",
        "seed",
        "policy",
        "success_rate",
        "order",
        "tracking",
        "collisions",
        "min_distance",
        "trajectory_hash",
    ] {
        assert!(a.get(key).is_some(), "missing `{key}` in {a}");
    }
    assert_eq!(a["robots"], 30);
    assert_eq!(a["steps"], 120);
    assert_eq!(a["obstacles"], 30);
    let b = json(&args);
    assert_eq!(a["trajectory_hash"], b["trajectory_hash"]);
    // Another seed is another trajectory.
    let mut other = args;
    other[8] = "2";
    assert_ne!(a["trajectory_hash"], json(&other)["trajectory_hash"]);
}

#[test]
fn olfati_saber_flocks_on_the_small_paper_grid() {
    // Behaviour, not timing: with 10 robots and 10 obstacles the flock is ordered, safe and
    // stays near its moving target.
    for seed in ["1", "2"] {
        let r = json(&[
            "run",
            "--policy",
            "olfati-saber",
            "--robots",
            "10",
            "--obstacles",
            "10",
            "--seed",
            seed,
            "--json",
        ]);
        let order = r["order"].as_f64().unwrap();
        let tracking = r["final_tracking"].as_f64().unwrap();
        assert!(order > 0.8, "seed {seed}: order {order}");
        assert!(tracking < 3.0, "seed {seed}: final tracking {tracking}");
        assert_eq!(r["success_rate"], 1.0, "seed {seed}: {r}");
    }
}

#[test]
fn the_shipped_ppo_aa_policy_is_the_default_and_flocks_safely_through_the_paper_grid() {
    // Behaviour of the shipped weights on episodes training never saw (seeds 1000..).
    for (robots, seed) in [("10", "1000"), ("30", "1001")] {
        let r = json(&[
            "run",
            "--robots",
            robots,
            "--obstacles",
            robots,
            "--seed",
            seed,
            "--json",
        ]);
        assert_eq!(r["policy"], "ppo-aa");
        let (success, order) = (
            r["success_rate"].as_f64().unwrap(),
            r["order"].as_f64().unwrap(),
        );
        assert!(success >= 0.9, "{robots} robots, seed {seed}: {r}");
        assert!(order > 0.8, "{robots} robots, seed {seed}: {r}");
        assert!(r["final_tracking"].as_f64().unwrap() < 4.0, "{r}");
    }
}

#[test]
fn every_builtin_scenario_runs() {
    for s in ["train", "paper-grid", "course"] {
        let r = json(&["run", "--scenario", s, "--steps", "20", "--json"]);
        assert_eq!(r["scenario"], s);
    }
    let r = json(&[
        "run",
        "--scenario",
        "crossing",
        "--robots",
        "12",
        "--steps",
        "20",
        "--json",
    ]);
    assert_eq!(r["robots"], 24);
}

#[test]
fn human_summary_is_readable() {
    let out = murmur(&["run", "--robots", "5", "--obstacles", "3", "--steps", "10"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("success rate") && text.contains("trajectory hash"),
        "{text}"
    );
}

#[test]
fn bad_input_is_one_line_and_non_zero() {
    fails_with(&["run", "--scenario", "nowhere"], "unknown scenario");
    fails_with(
        &["run", "--policy", "telepathy"],
        "unknown policy `telepathy`",
    );
    fails_with(
        &["run", "--policy", "telepathy+shield"],
        "unknown policy `telepathy`",
    );
    fails_with(
        &["run", "--policy", "hpfc+shield+shield"],
        "unknown policy `hpfc+shield+shield`",
    );
    fails_with(&["run", "--robots", "0"], "--robots must be in 1..=");
    fails_with(
        &["run", "--robots", "100000000"],
        "--robots must be in 1..=",
    );
    fails_with(
        &["run", "--obstacles", "100000000"],
        "--obstacles must be in 0..=",
    );
    fails_with(&["run", "--steps", "0"], "--steps must be in 1..=");
    fails_with(&["run", "--drop", "1.5"], "--drop: faults.drop must be in");
    fails_with(&["run", "--latency-ms", "nan"], "--latency-ms");
    fails_with(
        &["run", "--scenario", "course", "--obstacles", "3"],
        "no random obstacles",
    );
    // Too many obstacles to place: a clear message, not a hang.
    fails_with(
        &["run", "--robots", "10", "--obstacles", "5000"],
        "could not place",
    );
    fails_with(
        &["run", "--scenario", "/nonexistent/x.toml"],
        "/nonexistent/x.toml: cannot read",
    );
}

#[test]
fn real_time_rates_that_would_never_end_are_refused_up_front() {
    fails_with(
        &["launch", "--mode", "realtime", "--control-hz", "1e-9"],
        "--control-hz must be in [0.1,",
    );
    fails_with(
        &[
            "launch",
            "--mode",
            "realtime",
            "--control-hz",
            "0.1",
            "--steps",
            "100000",
        ],
        "more than the 86400 s a real-time run may take",
    );
    fails_with(
        &["launch", "--mode", "realtime", "--tick-spin-us", "9000"],
        "--tick-spin-us must be less than the tick period (8333 µs",
    );
    // A CPU the process may not use: refused before anything starts.
    fails_with(
        &["launch", "--mode", "realtime", "--rt", "--cpu", "4096"],
        "--cpu 4096: murmur may use",
    );
    fails_with(
        &["bench", "realtime", "--rt", "maybe"],
        "`maybe`: say on or off",
    );
}

#[test]
fn no_command_writes_over_its_own_input() {
    let dir = std::env::temp_dir().join(format!("murmur-cli-inputs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let scenario = dir.join("my.toml");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/scenarios/paper-grid.toml"
    ))
    .unwrap();
    std::fs::write(&scenario, &text).unwrap();
    let s = scenario.to_str().unwrap();
    // The same file under another spelling, and through a hard link.
    let other = format!(
        "{}/../{}/my.toml",
        dir.display(),
        dir.file_name().unwrap().to_str().unwrap()
    );
    let link = dir.join("link.toml");
    std::fs::hard_link(&scenario, &link).unwrap();
    for (cmd, out) in [
        ("run", s),
        ("run", other.as_str()),
        ("launch", link.to_str().unwrap()),
    ] {
        fails_with(
            &[cmd, "--scenario", s, "--steps", "5", "--record", out],
            "is the run's scenario file",
        );
        assert_eq!(
            std::fs::read_to_string(&scenario).unwrap(),
            text,
            "{cmd} {out}"
        );
    }
    let weights = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/policies/weights/ppo-aa.safetensors"
    );
    let before = std::fs::read(weights).unwrap();
    fails_with(
        &[
            "run", "--policy", weights, "--steps", "5", "--record", weights,
        ],
        "is the run's policy file",
    );
    assert_eq!(std::fs::read(weights).unwrap(), before);
    // A picture over the recording it draws; a picture where nothing can be written.
    let rec = dir.join("r.svg");
    let r = rec.to_str().unwrap();
    let out = murmur(&["run", "--robots", "3", "--steps", "3", "--record", r]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    fails_with(&["render", r, "--out", r], "is the recording being drawn");
    fails_with(
        &["render", r, "--out", "/proc/murmur-x.png"],
        "--out /proc/murmur-x.png: cannot write",
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn average_writes_an_actor_that_runs_and_refuses_what_does_not_average() {
    let dir = std::env::temp_dir().join(format!("murmur-cli-average-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let soup = dir.join("soup.safetensors");
    let s = soup.to_str().unwrap();
    let out = murmur(&["average", "--out", s, "ppo-aa", "ppo-aa"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The mean of one actor with itself is that actor: the same trajectory bit for bit.
    let run = |policy: &str| {
        let args = [
            "run", "--policy", policy, "--robots", "6", "--steps", "40", "--seed", "3", "--json",
        ];
        json(&args)["trajectory_hash"].clone()
    };
    assert_eq!(run(s), run("ppo-aa"));
    fails_with(&["average", "--out", s, "ppo-aa", s], "--out");
    fails_with(
        &["average", "--out", s, s, "ppo-aa"],
        "is one of the inputs",
    );
    let other = dir.join("other.safetensors");
    let o = other.to_str().unwrap();
    fails_with(
        &["average", "--out", o, "ppo-aa", "ppo"],
        "`ppo` is another network than `ppo-aa`",
    );
    fails_with(
        &["average", "--out", "soup.bin", "ppo-aa", "ppo-aa"],
        "ends in .safetensors",
    );
    assert!(!other.exists());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_scenario_files_name_file_line_and_field() {
    let dir = std::env::temp_dir().join(format!("murmur-cli-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let good = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/scenarios/paper-grid.toml"
    ))
    .unwrap();
    let cases = [
        (
            "syntax.toml",
            good.replacen("steps = 500", "steps = = 500", 1),
            "line ",
        ),
        (
            "type.toml",
            good.replacen("steps = 500", "steps = \"long\"", 1),
            "steps",
        ),
        (
            "unknown.toml",
            good.replacen("steps = 500", "steps = 500\nspeed = 2", 1),
            "unknown field `speed`",
        ),
        (
            "nan.toml",
            good.replacen("jitter = 0.1", "jitter = nan", 1),
            "flocks[0].spawn.jitter",
        ),
        (
            "negative.toml",
            good.replacen("count = 30", "count = -3", 1),
            "line ",
        ),
        (
            "radius.toml",
            good.replacen("radius = [0.2, 0.5]", "radius = [0.5, 0.2]", 1),
            "obstacles.random.radius",
        ),
        (
            "faults.toml",
            format!("{good}\n[faults]\ndrop = 2.0\n"),
            "faults.drop",
        ),
        (
            "kill.toml",
            format!("{good}\n[[faults.kill]]\nrobot = 99\nat_s = 1.0\n"),
            "faults.kill[0].robot",
        ),
    ];
    for (name, text, needle) in cases {
        assert_ne!(text, good, "{name}: the edit did not apply");
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        let p = path.to_str().unwrap();
        fails_with(&["run", "--scenario", p], needle);
        fails_with(&["run", "--scenario", p], p);
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn train_writes_a_curve_and_weights_that_run_and_resume() {
    let dir = std::env::temp_dir().join(format!("murmur-train-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("tiny.toml");
    std::fs::write(
        &cfg,
        "robots = 4\nsteps = 20\nepisodes = 4\nepisodes_per_batch = 2\ncheckpoint_every = 1\n",
    )
    .unwrap();
    let out = dir.join("out");
    let (c, o) = (cfg.to_str().unwrap(), out.to_str().unwrap());
    let r = murmur(&["train", "--config", c, "--out", o]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let curve = std::fs::read_to_string(out.join("curve.csv")).unwrap();
    assert_eq!(curve.lines().count(), 1 + 4, "{curve}");
    let png = std::fs::read(out.join("curve.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n") && png.len() > 10_000);
    // The trained weights are a policy `run` accepts.
    let w = out.join("policy.safetensors");
    let run = json(&[
        "run",
        "--policy",
        w.to_str().unwrap(),
        "--robots",
        "4",
        "--obstacles",
        "2",
        "--steps",
        "10",
        "--json",
    ]);
    assert_eq!(run["policy"], w.to_str().unwrap());
    // Resume from the first checkpoint and train two more episodes.
    let ckpt = out.join("checkpoints").join("batch-000002");
    assert!(
        ckpt.exists(),
        "checkpoints: {:?}",
        std::fs::read_dir(out.join("checkpoints")).map(|d| d.count())
    );
    let r = murmur(&[
        "train",
        "--config",
        c,
        "--out",
        o,
        "--resume",
        ckpt.to_str().unwrap(),
        "--episodes",
        "6",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let curve = std::fs::read_to_string(out.join("curve.csv")).unwrap();
    assert_eq!(curve.lines().count(), 1 + 6, "{curve}");
    // Without --config a resumed run continues with the config its checkpoint carries (4
    // robots × 20 steps per episode, not the default 30 × 500).
    let ckpt = out.join("checkpoints").join("batch-000003");
    let toml = std::fs::read_to_string(ckpt.join("config.toml")).unwrap();
    assert!(toml.contains("steps = 20"), "{toml}");
    let r = murmur(&[
        "train",
        "--out",
        o,
        "--resume",
        ckpt.to_str().unwrap(),
        "--episodes",
        "8",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let curve = std::fs::read_to_string(out.join("curve.csv")).unwrap();
    let last = curve.lines().last().unwrap();
    assert_eq!(curve.lines().count(), 1 + 8, "{curve}");
    assert!(
        last.starts_with("8,4,160,"),
        "8 episodes of 20 steps: {last}"
    );
    // A new run over an existing one is refused; nothing of it is touched.
    fails_with(
        &["train", "--config", c, "--out", o],
        "already holds a training run",
    );
    assert_eq!(
        std::fs::read_to_string(out.join("curve.csv")).unwrap(),
        curve
    );
    fails_with(
        &["train", "--config", "/nonexistent/t.toml", "--out", o],
        "/nonexistent/t.toml",
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A build without the `zenoh` feature names the feature instead of failing obscurely.
#[cfg(not(feature = "zenoh"))]
#[test]
fn zenoh_without_the_feature_is_a_one_line_error() {
    let msg = "this murmur was built without the `zenoh` feature; rebuild with `--features zenoh`";
    for cmd in ["launch", "world", "agent"] {
        let mut args = vec![cmd, "--transport", "zenoh", "--robots", "2", "--steps", "2"];
        if cmd != "launch" {
            args.extend(["--run", "t-nozenoh-x"]);
        }
        if cmd == "agent" {
            args.extend(["--id", "0"]);
        }
        fails_with(&args, msg);
    }
}

#[test]
fn top_without_a_terminal_and_bad_view_lidar_robots_are_one_line_errors() {
    // stdout is a pipe here: no dashboard, and no run either.
    let flags = ["--robots", "4", "--obstacles", "2", "--steps", "5"];
    fails_with(&[&["launch", "--top"][..], &flags].concat(), "--top");
    let dir = std::env::temp_dir().join(format!("murmur-cli-lidar-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("lidar.mcap");
    let f = f.to_str().unwrap();
    for cmd in ["run", "launch"] {
        fails_with(
            &[&[cmd, "--record", f, "--view-lidar", "4"][..], &flags].concat(),
            "--view-lidar: robot 4 does not exist (the run has 4 robots, ids 0..3)",
        );
        // Rays with nothing that draws them.
        for view in [&[][..], &["--record", f, "--record-view", "none"]] {
            fails_with(
                &[&[cmd, "--view-lidar", "1"][..], view, &flags].concat(),
                "--view-lidar: robot 1's rays are drawn in the view channels",
            );
        }
    }
    fails_with(
        &[
            "agent",
            "--run",
            "t-lidar-x",
            "--id",
            "0",
            "--view-lidar",
            "1",
        ],
        "--view-lidar belongs to `murmur world` or `murmur launch`",
    );
    assert!(
        !std::path::Path::new(f).exists(),
        "no recording was started"
    );
    std::fs::remove_dir_all(&dir).ok();
}
