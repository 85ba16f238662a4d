//! Helpers shared by the CLI integration tests: run the `murmur` binary, parse its JSON,
//! check a failure is one clean line; for multi-process runs, unique run ids, what a run
//! left behind, and a guard that kills and cleans up after it even when the test fails.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn murmur(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_murmur"))
        .args(args)
        .output()
        .expect("murmur runs")
}

pub fn json(args: &[&str]) -> serde_json::Value {
    let out = murmur(args);
    assert!(
        out.status.success(),
        "murmur {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("stdout is one JSON object")
}

/// A failing invocation: non-zero exit, exactly one line on stderr that contains `needle`,
/// and no panic.
pub fn fails_with(args: &[&str], needle: &str) {
    let out = murmur(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "murmur {args:?} should fail");
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "one line expected, got:\n{err}"
    );
    assert!(err.contains(needle), "`{needle}` not in: {err}");
    assert!(
        !err.contains("panicked") && !err.contains("internal error"),
        "{err}"
    );
}

// Multi-process runs: unique run ids, what a run left behind, clean-up on drop.

/// A run id unique to this test process and call site. The `-x` end keeps one id from being
/// a prefix of another (`…-rt-x` is not inside `…-rt-stale-x`), so a test's clean-up, which
/// matches command lines, never touches another test's run.
pub fn run_id(tag: &str) -> String {
    format!("t{}-{tag}-x", std::process::id())
}

/// Processes whose command line mentions `run`.
pub fn processes_of(run: &str) -> Vec<String> {
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        if let Ok(cmd) = std::fs::read(e.path().join("cmdline")) {
            let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
            if cmd.contains(run) && cmd.contains("murmur") {
                found.push(cmd);
            }
        }
    }
    found
}

/// Shared-memory and socket files of `run`.
pub fn files_of(run: &str) -> Vec<String> {
    let prefix = format!("murmur_{run}_");
    let mut found = Vec::new();
    let mut scan = |dir: &str| {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if name.starts_with(&prefix)
                || name == format!("murmur-uds-{run}")
                || name == format!("murmur-claim-{run}")
                || name == format!("murmur-members-{run}")
                || name.starts_with(&format!("murmur-shared-{run}."))
            {
                found.push(format!("{dir}/{name}"));
            }
        }
    };
    scan("/dev/shm");
    scan("/tmp/iceoryx2/services");
    scan("/tmp/iceoryx2/nodes");
    scan("/tmp/iceoryx2");
    // A killed process's iceoryx2 node keeps its files one level down.
    for e in std::fs::read_dir("/tmp/iceoryx2/nodes")
        .into_iter()
        .flatten()
        .flatten()
    {
        scan(&e.path().to_string_lossy());
    }
    scan(&std::env::temp_dir().to_string_lossy());
    found
}

/// The run left no process and no file behind.
pub fn assert_left_nothing(run: &str, what: &str) {
    let (procs, files) = (processes_of(run), files_of(run));
    assert!(procs.is_empty(), "{what}: left processes {procs:?}");
    assert!(files.is_empty(), "{what}: left files {files:?}");
}

/// Kills whatever a test's run left behind, even when the test fails.
pub struct Guard(pub String);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = Command::new("pkill").args(["-9", "-f", &self.0]).status();
        murmur_runtime::runs::cleanup(&self.0);
    }
}

/// The `trajectory_hash` of a successful run's JSON report.
pub fn hash_of(out: &Output) -> String {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    v["trajectory_hash"].as_str().expect("hash").to_string()
}

/// The lock-step determinism runs' scenario flags (8 robots × 100 steps).
pub const SCENARIO: [&str; 8] = [
    "--robots",
    "8",
    "--obstacles",
    "8",
    "--steps",
    "100",
    "--seed",
    "3",
];

/// Every kind of seeded fault at once: lost cycles in bursts, latency with jitter, position
/// and LiDAR noise.
pub const EVERY_FAULT: [&str; 12] = [
    "--drop",
    "0.2",
    "--drop-burst",
    "3",
    "--latency-ms",
    "150",
    "--jitter-ms",
    "100",
    "--position-noise",
    "0.05",
    "--lidar-noise",
    "0.05",
];

/// The five training variants of the credit-assignment study (issue #16).
pub const VARIANTS: [&str; 5] = ["ppo-local", "ppo-global", "mappo", "ippo", "qmix"];

/// A `murmur train` config of `variant` at test size: 4 robots, 20-step episodes, tiny
/// networks, a checkpoint after every batch of 2 episodes.
pub fn tiny_train_config(variant: &str) -> String {
    let (head, tables) = match variant {
        "ppo-local" => ("algorithm = \"ppo\"\nreward = \"local\"\n", ""),
        "ppo-global" => ("algorithm = \"ppo\"\nreward = \"global\"\n", ""),
        "mappo" => (
            "algorithm = \"mappo\"\nreward = \"global\"\n",
            "state_embed = 8\n",
        ),
        "ippo" => (
            "algorithm = \"ippo\"\nreward = \"global\"\n",
            "[ippo]\ncritics = 4\n",
        ),
        "qmix" => (
            "algorithm = \"qmix\"\nreward = \"global\"\n",
            "[qmix]\nbuffer_episodes = 3\nminibatch_steps = 4\ntarget_update = 5\n\
             epsilon_anneal_steps = 60\n[qmix.mixer]\nstate_embed = 8\nembed = 8\n",
        ),
        other => panic!("no variant {other}"),
    };
    // mappo's line belongs to [critic]; the others' tables come after it.
    let (critic_extra, after) = if variant == "mappo" {
        (tables, "")
    } else {
        ("", tables)
    };
    format!(
        "{head}robots = 4\nobstacles = 3\nsteps = 20\nepisodes_per_batch = 2\nminibatch = 32\n\
         checkpoint_every = 1\n[actor]\nnbr_embed = 8\nvalue_dim = 8\nown_embed = 8\n\
         hidden = [16]\n[critic]\nnbr_embed = 8\nown_embed = 8\nhidden = [16]\n\
         {critic_extra}{after}"
    )
}

/// Run `cmd`; its output, or an error naming `what` with the command's stdout and stderr.
pub fn run_ok(cmd: &mut Command, what: &str) -> Result<Output, String> {
    let out = cmd
        .output()
        .map_err(|e| format!("{what}: cannot start: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "{what} failed ({}): {}{}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    Ok(out)
}

/// A Python with the pinned packages of `requirements`: the interpreter `env_var` names, else
/// the virtual environment `target/tmp/<venv>` (made, or brought up to `requirements`, here).
/// `who` names the tests in the error messages.
pub fn venv_python(
    env_var: &str,
    venv: &str,
    requirements: &Path,
    who: &str,
) -> Result<PathBuf, String> {
    if let Some(p) = std::env::var_os(env_var) {
        return Ok(PathBuf::from(p));
    }
    let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join(venv);
    let py = venv.join("bin/python");
    let stamp = venv.join("requirements.installed");
    let want = std::fs::read_to_string(requirements)
        .map_err(|e| format!("{}: {e}", requirements.display()))?;
    if std::fs::read_to_string(&stamp).ok().as_deref() != Some(want.as_str()) {
        run_ok(
            Command::new("python3").args(["-m", "venv"]).arg(&venv),
            &format!("python3 -m venv ({who} need Python 3.10+ with venv)"),
        )?;
        let shown = requirements
            .strip_prefix(env!("CARGO_MANIFEST_DIR"))
            .unwrap_or(requirements)
            .display()
            .to_string();
        let shown = shown.trim_start_matches('/');
        run_ok(
            Command::new(&py)
                .args(["-m", "pip", "install", "--quiet", "-r"])
                .arg(requirements),
            &format!("pip install -r {shown} (needs the package index)"),
        )?;
        std::fs::write(&stamp, &want).map_err(|e| e.to_string())?;
    }
    Ok(py)
}

/// A fresh directory under the system's temp dir, named after a unique run id for `tag`,
/// removed with everything in it when dropped (also when the test fails).
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        Self::of_run(&run_id(tag))
    }

    /// The directory of a run whose id ([`run_id`]) the caller already has.
    pub fn of_run(run: &str) -> Self {
        let dir = std::env::temp_dir().join(run);
        std::fs::create_dir_all(&dir).expect("temp dir");
        TempDir(dir)
    }
}

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
