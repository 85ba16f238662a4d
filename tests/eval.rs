//! `murmur eval` as a user runs it: files, their contents, determinism, bad input.

mod common;
use common::{fails_with, json, murmur, tiny_train_config, TempDir};
use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

/// A fresh temporary directory for one test, removed when dropped (also when it fails).
fn tmp(tag: &str) -> TempDir {
    TempDir::new(&format!("eval-{tag}"))
}

/// `episodes.csv` as (header, rows of fields).
fn csv(dir: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(dir.join("episodes.csv")).expect("episodes.csv");
    let mut lines = text.lines();
    let header = lines.next().unwrap().split(',').map(String::from).collect();
    let rows = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    (header, rows)
}

fn assert_png(path: &Path) {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(
        b.starts_with(b"\x89PNG\r\n\x1a\n"),
        "{} is not a PNG",
        path.display()
    );
    assert!(
        b.len() > 10_000,
        "{} is only {} bytes",
        path.display(),
        b.len()
    );
    // IHDR: width and height big-endian at bytes 16..24.
    let w = u32::from_be_bytes(b[16..20].try_into().unwrap());
    let h = u32::from_be_bytes(b[20..24].try_into().unwrap());
    assert!(w >= 500 && h >= 300, "{}: {w}×{h}", path.display());
}

const COLUMNS: [&str; 18] = [
    "policy",
    "robots",
    "obstacles",
    "seed",
    "steps",
    "success_rate",
    "order",
    "tracking",
    "final_order",
    "final_tracking",
    "collisions",
    "obstacle_collisions",
    "robot_collisions",
    "min_distance",
    "clusters",
    "control_effort",
    "decide_us_per_robot",
    "trajectory_hash",
];

#[test]
fn quick_paper_suite_writes_csv_summary_plots_and_json() {
    let dir = tmp("quick");
    let out = dir.to_str().unwrap();
    let s = json(&[
        "eval",
        "--suite",
        "paper",
        "--quick",
        "--seeds",
        "2",
        "--policies",
        "olfati-saber,cfdc,ppo-aa",
        "--out",
        out,
        "--json",
    ]);
    let (header, rows) = csv(&dir);
    assert_eq!(header, COLUMNS);
    assert_eq!(rows.len(), 3 * 9 * 2);
    assert_eq!(s["episodes"], 54);
    assert_eq!(s["steps"], 60);
    assert_eq!(s["cells"].as_array().unwrap().len(), 27);
    assert_eq!(s["policies"].as_array().unwrap().len(), 3);
    // Every (policy, robots, obstacles) cell has seeds 1000 and 1001, every row 60 steps.
    let mut seen: HashMap<(String, String, String), Vec<String>> = HashMap::new();
    for r in &rows {
        assert_eq!(r[4], "60");
        seen.entry((r[0].clone(), r[1].clone(), r[2].clone()))
            .or_default()
            .push(r[3].clone());
    }
    assert_eq!(seen.len(), 27);
    for (cell, seeds) in &seen {
        assert_eq!(seeds, &["1000", "1001"], "{cell:?}");
    }
    // The JSON summary is the mean of the CSV rows.
    let cell = s["cells"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["policy"] == "cfdc" && c["robots"] == 30 && c["obstacles"] == 50)
        .expect("cfdc 30×50 in the summary");
    let orders: Vec<f64> = rows
        .iter()
        .filter(|r| r[0] == "cfdc" && r[1] == "30" && r[2] == "50")
        .map(|r| r[6].parse().unwrap())
        .collect();
    let mean = orders.iter().sum::<f64>() / orders.len() as f64;
    assert!((cell["order"]["mean"].as_f64().unwrap() - mean).abs() < 1e-12);
    let md = std::fs::read_to_string(dir.join("summary.md")).unwrap();
    assert!(
        md.contains("| robots | obstacles | policy | Φo | Φt (m) | Φs |"),
        "{md}"
    );
    for p in ["olfati-saber", "cfdc", "ppo-aa"] {
        assert!(
            md.contains(&format!("| 50 | 50 | {p} | ")),
            "{p} missing in:\n{md}"
        );
    }
    assert_png(&dir.join("metrics.png"));
    assert_png(&dir.join("computation.png"));
    let again: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(again["cells"], s["cells"]);
    std::fs::remove_dir_all(&dir).ok();
}

/// `episodes.csv` of a run with `threads` rayon threads, without its timing column.
fn csv_with_threads(dir: &Path, threads: &str) -> Vec<Vec<String>> {
    let out = Command::new(env!("CARGO_BIN_EXE_murmur"))
        .args(["eval", "--quick", "--seeds", "2", "--policies"])
        .args(["olfati-saber,hpfc,ppo-aa", "--out", dir.to_str().unwrap()])
        .env("RAYON_NUM_THREADS", threads)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (header, mut rows) = csv(dir);
    let t = header
        .iter()
        .position(|h| h == "decide_us_per_robot")
        .unwrap();
    for r in &mut rows {
        r.remove(t);
    }
    rows
}

#[test]
fn eval_is_deterministic_and_independent_of_the_thread_count() {
    let (a, b, c) = (tmp("det-a"), tmp("det-b"), tmp("det-c"));
    let one = csv_with_threads(&a, "1");
    let two = csv_with_threads(&b, "2");
    let two_again = csv_with_threads(&c, "2");
    assert_eq!(one.len(), 3 * 9 * 2);
    assert_eq!(one, two);
    assert_eq!(two, two_again);
    // Seeds matter: within a (policy, robots, obstacles) cell the two seeds differ. (Across
    // obstacle counts they may not: in 60 steps the flock does not reach the obstacle field.)
    for pair in one.chunks(2) {
        assert_eq!(pair[0][..3], pair[1][..3]);
        assert_ne!(pair[0].last(), pair[1].last(), "{pair:?}");
    }
    for d in [a, b, c] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn all_seven_shipped_policies_run_through_the_quick_paper_suite() {
    let dir = tmp("seven");
    let s = json(&[
        "eval",
        "--quick",
        "--seeds",
        "2",
        "--steps",
        "20",
        "--out",
        dir.to_str().unwrap(),
        "--json",
    ]);
    let (_, rows) = csv(&dir);
    assert_eq!(rows.len(), 7 * 9 * 2);
    assert_eq!(murmur_policies::POLICY_NAMES.len(), 7);
    for p in murmur_policies::POLICY_NAMES {
        let mine: Vec<_> = rows.iter().filter(|r| r[0] == p).collect();
        assert_eq!(mine.len(), 18, "{p}");
        for r in mine {
            let success: f64 = r[5].parse().unwrap();
            let order: f64 = r[6].parse().unwrap();
            let tracking: f64 = r[7].parse().unwrap();
            assert!((0.0..=1.0).contains(&success), "{r:?}");
            assert!((-1.0..=1.0).contains(&order), "{r:?}");
            assert!(tracking.is_finite() && tracking >= 0.0, "{r:?}");
            let decide: f64 = r[16].parse().unwrap();
            assert!(decide > 0.0, "{r:?}");
        }
    }
    assert_eq!(s["policies"].as_array().unwrap().len(), 7);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_weights_path_runs_under_its_label() {
    let dir = tmp("ppo");
    let w = format!(
        "mine={}/policies/weights/ppo-aa.safetensors,ppo-aa",
        env!("CARGO_MANIFEST_DIR")
    );
    json(&[
        "eval",
        "--quick",
        "--seeds",
        "1",
        "--policies",
        &w,
        "--out",
        dir.to_str().unwrap(),
        "--json",
    ]);
    let (_, rows) = csv(&dir);
    let hashes = |p: &str| -> Vec<String> {
        rows.iter()
            .filter(|r| r[0] == p)
            .map(|r| r[15].clone())
            .collect()
    };
    // The same weights under another label: the same trajectories.
    assert_eq!(hashes("mine").len(), 9);
    assert_eq!(hashes("mine"), hashes("ppo-aa"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn ablation_plots_learning_curves_and_course_and_crossing_run() {
    let dir = tmp("ablation");
    let curve = dir.join("curve.csv");
    let mut text = format!("{}\n", murmur_policies::ppo::CURVE_HEADER);
    for e in 0..200 {
        let x = e as f64 / 200.0;
        text.push_str(&format!(
            "{e},{},{},{},{},{},{},{},{},0,{}\n",
            e / 5,
            e * 500,
            0.1 + 0.5 * x,
            0.1 + 0.5 * x,
            0.05 * x,
            0.5 + 0.5 * x,
            0.6 + 0.3 * x,
            3.0 - 2.0 * x,
            e as f64 * 0.1
        ));
    }
    std::fs::write(&curve, text).unwrap();
    // One seed of `suite`, CI-sized, in dir/suite.
    let quick = |suite: &str, extra: &[&str]| {
        let out = dir.join(suite);
        let mut a = vec![
            "eval", "--suite", suite, "--quick", "--seeds", "1", "--json",
        ];
        a.extend(["--out", out.to_str().unwrap()]);
        a.extend(extra);
        (json(&a), out)
    };
    let (s, out) = quick("ablation", &["--curves", curve.to_str().unwrap()]);
    // PPO-AA and its ablation PPO, 9 cells, one seed.
    assert_eq!(s["episodes"], 18);
    assert_eq!(s["policies"][0]["policy"], "ppo-aa");
    assert_eq!(s["policies"][1]["policy"], "ppo");
    assert_png(&out.join("curves.png"));
    assert_png(&out.join("metrics.png"));

    let (s, course) = quick("course", &[]);
    // Every shipped policy, one seed.
    assert_eq!(s["episodes"], murmur_policies::POLICY_NAMES.len());
    assert_eq!(s["cells"][0]["robots"], 7);
    assert_png(&course.join("metrics.png"));
    assert!(!course.join("computation.png").exists());

    let (s, _) = quick("crossing", &["--steps", "10", "--policies", "olfati-saber"]);
    assert_eq!(s["cells"][0]["robots"], 200);
    assert_eq!(s["cells"][0]["obstacles"], 22);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_eval_input_is_one_line_and_non_zero() {
    let dir = tmp("bad");
    let out = dir.to_str().unwrap();
    let q = ["eval", "--quick", "--out", out];
    let with = |extra: &[&'static str]| -> Vec<&str> {
        q.iter().copied().chain(extra.iter().copied()).collect()
    };
    for (extra, needle) in [
        (&["--suite", "nope"][..], "--suite: unknown suite `nope`"),
        (
            &["--policies", "olfati-saber,nope"],
            "unknown policy `nope`",
        ),
        (&["--seeds", "0"], "--seeds must be at least 1, got 0"),
        (&["--steps", "0"], "--steps"),
        (&["--policies", "ppo-ab"], "unknown policy `ppo-ab`"),
        (&["--policies", "cfdc,cfdc"], "`cfdc` is listed twice"),
        (
            &["--policies", "/nonexistent/w.safetensors"],
            "/nonexistent/w.safetensors",
        ),
        (
            &["--curves", "c.csv"],
            "--curves is only for --suite ablation",
        ),
    ] {
        fails_with(&with(extra), needle);
    }
    let bad_curve = dir.join("bad.csv");
    std::fs::write(&bad_curve, "episode,mean_reward\n1,0.5\n").unwrap();
    let bc = bad_curve.to_str().unwrap().to_string();
    let bc: &'static str = Box::leak(bc.into_boxed_str());
    fails_with(
        &with(&["--suite", "ablation", "--curves", bc]),
        "no column `world_steps`",
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn quick_faults_suite_writes_curves_per_policy_and_level() {
    let dir = tmp("faults");
    let out = dir.to_str().unwrap();
    let s = json(&[
        "eval",
        "--suite",
        "faults",
        "--quick",
        "--seeds",
        "1",
        "--policies",
        "olfati-saber,hpfc",
        "--out",
        out,
        "--json",
    ]);
    assert_eq!(s["suite"], "faults");
    let points = s["points"].as_array().unwrap();
    // 2 policies × (2 drop levels + 2 latency levels) with --quick.
    assert_eq!(points.len(), 8, "{s}");
    for p in points {
        assert!(
            p["success_rate"]
                .as_f64()
                .is_some_and(|x| (0.0..=1.0).contains(&x)),
            "{p}"
        );
        assert!(p["min_distance"].as_f64().is_some(), "{p}");
    }
    // A lost cycle or a late command changes what olfati-saber does.
    let at = |fault: &str, level: f64| {
        points
            .iter()
            .find(|p| p["policy"] == "olfati-saber" && p["fault"] == fault && p["level"] == level)
            .unwrap_or_else(|| panic!("no {fault} {level}: {s}"))["order"]
            .as_f64()
            .unwrap()
    };
    assert_ne!(at("latency", 0.0), at("latency", 100.0), "{s}");
    assert_ne!(at("drop", 0.0), at("drop", 0.1), "{s}");
    let csv = std::fs::read_to_string(dir.join("faults.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 8, "{csv}");
    assert_png(&dir.join("faults-drop.png"));
    assert_png(&dir.join("faults-latency.png"));
}

#[test]
fn the_credit_assignment_study_plots_bands_runs_every_seed_and_states_the_claims() {
    let dir = tmp("study");
    // Two variants × two seeds, tiny: 6 episodes of 20 steps each.
    let mut spec = Vec::new();
    for variant in ["ppo-local", "qmix"] {
        let cfg = dir.join(format!("{variant}.toml"));
        std::fs::write(&cfg, tiny_train_config(variant)).unwrap();
        let mut dirs = Vec::new();
        for seed in ["1", "2"] {
            let out = dir.join(variant).join(format!("seed-{seed}"));
            let (c, o) = (cfg.to_str().unwrap(), out.to_str().unwrap());
            let r = murmur(&[
                "train",
                "--config",
                c,
                "--seed",
                seed,
                "--episodes",
                "6",
                "--out",
                o,
            ]);
            assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
            dirs.push(o.to_string());
        }
        spec.push(format!("{variant}={}", dirs.join(",")));
    }
    let spec = spec.join(";");
    let out = dir.join("study");
    let o = out.to_str().unwrap();
    let s = json(&[
        "eval", "--suite", "ablation", "--quick", "--seeds", "1", "--steps", "20", "--runs", &spec,
        "--out", o, "--json",
    ]);
    // 4 policies × 9 cells × 1 seed, labelled VARIANT/RUN.
    assert_eq!(s["episodes"], 36);
    let labels: Vec<&str> = s["policies"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["policy"].as_str().unwrap())
        .collect();
    assert_eq!(
        labels,
        [
            "ppo-local/seed-1",
            "ppo-local/seed-2",
            "qmix/seed-1",
            "qmix/seed-2"
        ]
    );
    assert_png(&out.join("curves.png"));
    let curves = std::fs::read_to_string(out.join("curves.csv")).unwrap();
    assert_eq!(
        curves.lines().next(),
        Some("variant,metric,world_steps,seeds,mean,std")
    );
    // 2 variants × 5 metrics × 100 grid points.
    assert_eq!(curves.lines().count(), 1 + 2 * 5 * 100);
    assert!(curves
        .lines()
        .skip(1)
        .all(|l| l.split(',').nth(3) == Some("2")));
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    for want in [
        "Credit-assignment study: training",
        "DTDE, local rewards r_i",
        "CTDE: QMIX-AA",
        "Against the paper's claims",
        "CTDE frameworks (MAPPO, IPPO, QMIX) struggle",
        "data efficiency",
    ] {
        assert!(md.contains(want), "`{want}` not in summary.md:\n{md}");
    }
    // Equal budgets: no warning.
    assert!(!md.contains("not equal"), "{md}");
    // Bad study input is one clean line.
    fails_with(
        &["eval", "--suite", "paper", "--quick", "--runs", &spec],
        "--runs is only for --suite ablation",
    );
    fails_with(
        &[
            "eval",
            "--suite",
            "ablation",
            "--quick",
            "--runs",
            "x=/nonexistent/run",
        ],
        "/nonexistent/run",
    );
    fails_with(
        &["eval", "--suite", "ablation", "--quick", "--runs", "oops"],
        "LABEL=DIR",
    );
}
