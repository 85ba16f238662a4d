//! A run's names and files: the prefix of its shared memory and iceoryx2 services, the
//! directory of its sockets, its id, and their clean-up — at the end of a run, and at the
//! start of the next for runs killed before they could clean up (never a live run's).

use iceoryx2::prelude::*;
use std::path::{Path, PathBuf};

type Svc = ipc::Service;

/// Is `run` a usable run id (1 to 64 letters, digits or '-', starting with a letter or a
/// digit)? Its files are named after it, and it is handed to child processes as an argument,
/// where a leading '-' would read as a flag.
pub fn valid_run_id(run: &str) -> bool {
    run.len() <= 64
        && run
            .bytes()
            .next()
            .is_some_and(|b| b.is_ascii_alphanumeric())
        && run.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
}

/// A run id unique to this process and moment.
pub fn fresh_run_id() -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    format!("{:x}-{:x}", std::process::id(), (t as u64) & 0xff_ffff_ffff)
}

/// A run id owned by this process while the claim lives: an exclusive `flock(2)` on
/// `/dev/shm/murmur-claim-<run>` (outside the run's prefix, so cleaning the run's files never
/// removes it). The kernel drops the lock when the process dies, however it dies, so a
/// SIGKILLed run never blocks its id, and a second claim of a live run's id fails at once —
/// before it has touched anything of that run. Dropping the claim removes the file.
#[derive(Debug)]
pub struct RunClaim {
    _file: std::fs::File,
    path: PathBuf,
}

pub use crate::error::ClaimError;

/// The claim file of run `run_id`.
pub fn claim_path(run_id: &str) -> PathBuf {
    PathBuf::from("/dev/shm").join(format!("murmur-claim-{run_id}"))
}

/// Open (creating it) and `flock(2)` `path` with `op` (`LOCK_EX` or `LOCK_SH`, always
/// non-blocking). None: another process holds a conflicting lock. A holder that lets go
/// unlinks the file under its lock; if that happened between our open and our lock, we
/// would hold a lock on a file nobody else can see, so the lock is taken on the file the
/// path names afterwards, opened again if need be.
fn lock_file(path: &Path, op: libc::c_int) -> std::io::Result<Option<std::fs::File>> {
    use std::os::fd::AsRawFd;
    for _ in 0..100 {
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)?;
        // SAFETY: flock on a descriptor this function owns.
        if unsafe { libc::flock(file.as_raw_fd(), op | libc::LOCK_NB) } != 0 {
            let e = std::io::Error::last_os_error();
            if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
                return Ok(None);
            }
            return Err(e);
        }
        if same_open_file(&file, path) {
            return Ok(Some(file));
        }
    }
    Err(std::io::Error::other("the lock file keeps being replaced"))
}

/// Is the open `file` the one `path` names now?
fn same_open_file(file: &std::fs::File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), std::fs::metadata(path)) {
        (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
        _ => false,
    }
}

/// Claim run `run_id` for this process (see [`RunClaim`]).
pub fn claim(run_id: &str) -> Result<RunClaim, ClaimError> {
    use std::io::{Read, Seek, Write};
    let path = claim_path(run_id);
    let io = |source| ClaimError::Io {
        run: run_id.to_string(),
        path: path.clone(),
        source,
    };
    match lock_file(&path, libc::LOCK_EX).map_err(io)? {
        Some(mut file) => {
            file.set_len(0).map_err(io)?;
            file.rewind().map_err(io)?;
            write!(file, "{}", std::process::id()).map_err(io)?;
            Ok(RunClaim { _file: file, path })
        }
        None => {
            let mut text = String::new();
            if let Ok(mut f) = std::fs::File::open(&path) {
                let _ = f.read_to_string(&mut text);
            }
            Err(ClaimError::InUse {
                run: run_id.to_string(),
                owner: text.trim().parse().ok(),
            })
        }
    }
}

/// This process's membership of run `run_id`: a shared `flock(2)` on
/// `/dev/shm/murmur-members-<run>`, taken before the process creates any file of the run.
/// Dropping it (after the process's ports are closed) lets go of it and tries for the lock
/// alone: whoever gets it is the run's last process and removes every file of the run. So
/// a world and agents started by hand leave nothing behind, however they end, except by
/// SIGKILL of the last one (whose files the next launch on the host removes). The kernel
/// drops a killed member's lock, so a crashed process never keeps the others from cleaning.
pub struct RunMember {
    file: Option<std::fs::File>,
    run: String,
    path: PathBuf,
}

/// The membership file of run `run_id`.
pub fn members_path(run_id: &str) -> PathBuf {
    PathBuf::from("/dev/shm").join(format!("murmur-members-{run_id}"))
}

/// Join run `run_id` (see [`RunMember`]). Waits while the run's last process is cleaning up.
pub fn join(run_id: &str) -> std::io::Result<RunMember> {
    let path = members_path(run_id);
    let until = std::time::Instant::now() + std::time::Duration::from_secs(5);
    loop {
        if let Some(file) = lock_file(&path, libc::LOCK_SH)? {
            return Ok(RunMember {
                file: Some(file),
                run: run_id.to_string(),
                path,
            });
        }
        if std::time::Instant::now() > until {
            return Err(std::io::Error::other(format!(
                "{}: locked for more than 5 s by a process cleaning up run {run_id}",
                path.display()
            )));
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

impl Drop for RunMember {
    fn drop(&mut self) {
        use std::os::fd::AsRawFd;
        let Some(file) = self.file.take() else { return };
        // Converting a shared lock to an exclusive one is not atomic (flock(2)): another
        // member letting go at the same moment may then find the lock free too, and both
        // clean — which is harmless. A member still there keeps its shared lock, so no one
        // cleans while it runs.
        // SAFETY: flock on the descriptor this value owns.
        let last = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0;
        if last && same_open_file(&file, &self.path) {
            cleanup(&self.run);
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

impl Drop for RunClaim {
    fn drop(&mut self) {
        // Unlink while the lock is held; the lock goes with the descriptor.
        let _ = std::fs::remove_file(&self.path);
    }
}

/// A freshly claimed run id may still have processes of its previous, dead owner (a launcher
/// killed with SIGKILL takes its children with it, but not at once) and their files: wait
/// for those processes to end (at most `patience`), then remove every file of the run. Only
/// the holder of the run's claim may call this.
pub fn take_over(run_id: &str, _claim: &RunClaim, patience: std::time::Duration) {
    let start = std::time::Instant::now();
    while process_with_run(run_id) && start.elapsed() < patience {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    cleanup(run_id);
}

/// Removes a run's shared memory and sockets when dropped (also on error paths).
pub struct RunFiles(pub String);

impl Drop for RunFiles {
    fn drop(&mut self) {
        cleanup(&self.0);
    }
}

/// The iceoryx2 file prefix of run `run_id`.
pub fn prefix(run_id: &str) -> String {
    format!("murmur_{run_id}_")
}

/// The iceoryx2 configuration of run `run_id`: the defaults (never the host's
/// iceoryx2.toml) under the run's own prefix.
pub fn iceoryx2_config(run_id: &str) -> Result<Config, crate::Error> {
    // iceoryx2's console logger writes to stderr; keep it to errors unless IOX2_LOG_LEVEL says otherwise.
    set_log_level_from_env_or(LogLevel::Error);
    // The defaults, not a config file: a run must not depend on the host's iceoryx2.toml.
    let mut cfg = Config::default();
    cfg.global.prefix =
        FileName::new(prefix(run_id).as_bytes()).map_err(crate::error::ipc("run id"))?;
    // Each run has its own prefix and is cleaned as a whole at its end; scanning for dead
    // nodes at every port creation makes 200 agents start in seconds instead of < 1 s.
    cfg.global.service.cleanup_dead_nodes_on_open = false;
    cfg.global.node.cleanup_dead_nodes_on_creation = false;
    cfg.global.node.cleanup_dead_nodes_on_destruction = false;
    Ok(cfg)
}

/// The socket directory of run `run_id`.
pub fn uds_dir(run_id: &str) -> PathBuf {
    std::env::temp_dir().join(format!("murmur-uds-{run_id}"))
}

/// Remove every shared-memory and service file and every socket of run `run_id` (call when
/// the run is over).
pub fn cleanup(run_id: &str) {
    let _ = std::fs::remove_dir_all(uds_dir(run_id));
    crate::shared::remove_all(run_id);
    // The membership file, when no member holds it any more (a member SIGKILLed before it
    // could clean up leaves it; a live member keeps it, and a member cleaning up removes it
    // itself).
    let members = members_path(run_id);
    if members.exists() {
        if let Ok(Some(_alone)) = lock_file(&members, libc::LOCK_EX) {
            let _ = std::fs::remove_file(&members);
        }
    }
    let prefix = prefix(run_id);
    // How many entries of the run it removed from `dir`.
    let remove_matching = |dir: &std::path::Path| -> usize {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return 0;
        };
        let mut removed = 0;
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let p = e.path();
                let _ = if p.is_dir() {
                    std::fs::remove_dir_all(&p)
                } else {
                    std::fs::remove_file(&p)
                };
                removed += 1;
            }
        }
        removed
    };
    remove_matching(std::path::Path::new("/dev/shm"));
    let root = std::path::Path::new("/tmp/iceoryx2");
    remove_matching(root);
    if let Ok(entries) = std::fs::read_dir(root) {
        for e in entries.flatten() {
            if e.path().is_dir() {
                remove_matching(&e.path());
            }
        }
    }
    // A killed process's node keeps its files in nodes/<node id>/. A node directory holds one
    // node, so one that held this run's files is this run's: remove it once empty (never an
    // empty one of another run, which may be a node being created).
    for node_dir in node_dirs() {
        if remove_matching(&node_dir) > 0 {
            let _ = std::fs::remove_dir(&node_dir);
        }
    }
}

/// iceoryx2's per-node directories (`/tmp/iceoryx2/nodes/<node id>/`).
fn node_dirs() -> Vec<std::path::PathBuf> {
    std::fs::read_dir("/tmp/iceoryx2/nodes")
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect()
}

/// Is any process of run `run_id` alive? A run is alive while any of its iceoryx2 nodes is
/// (checked through iceoryx2's node monitoring), or while any process has `--run <run_id>`
/// on its command line (covers the uds transport and a run that is just starting).
pub fn run_is_alive(run_id: &str) -> bool {
    let mut alive = false;
    if let Ok(cfg) = iceoryx2_config(run_id) {
        let _ = Node::<Svc>::list(&cfg, |state| {
            if matches!(state, NodeState::Alive(_)) {
                alive = true;
                CallbackProgression::Stop
            } else {
                CallbackProgression::Continue
            }
        });
    }
    alive || process_with_run(run_id)
}

/// This process and its ancestors: a wrapper that started it (`timeout 60 murmur launch
/// --run X`, a shell's `-c`) has the run id on its command line too and is not a previous
/// owner's process (waiting for it cost every wrapped launch the full 3 s of patience).
fn me_and_ancestors() -> std::collections::HashSet<String> {
    let mut seen = std::collections::HashSet::new();
    let mut pid = std::process::id();
    while pid > 1 && seen.insert(pid.to_string()) {
        // `pid (comm) state ppid …`; comm may hold spaces and parentheses.
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            break;
        };
        let ppid = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().nth(1))
            .and_then(|p| p.parse().ok());
        match ppid {
            Some(p) => pid = p,
            None => break,
        }
    }
    seen
}

fn process_with_run(run_id: &str) -> bool {
    let needle = format!("--run\0{run_id}\0");
    let mine = me_and_ancestors();
    std::fs::read_dir("/proc")
        .into_iter()
        .flatten()
        .flatten()
        .any(|e| {
            let name = e.file_name();
            let name = name.to_string_lossy();
            name.bytes().all(|b| b.is_ascii_digit())
                && !mine.contains(name.as_ref())
                && std::fs::read(e.path().join("cmdline"))
                    .map(|c| String::from_utf8_lossy(&c).contains(&needle))
                    .unwrap_or(false)
        })
}

/// Run ids that left files behind (shared memory, iceoryx2 service/node files, uds sockets).
pub fn runs_with_files() -> Vec<String> {
    let mut runs = std::collections::BTreeSet::new();
    let mut scan = |dir: &std::path::Path, lead: &str| {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if let Some(rest) = name.strip_prefix(lead) {
                // Run ids are letters, digits and '-', so the id ends at the first '_'.
                let id: String = rest
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
                    .collect();
                if !id.is_empty() {
                    runs.insert(id);
                }
            }
        }
    };
    scan(std::path::Path::new("/dev/shm"), "murmur_");
    scan(std::path::Path::new("/dev/shm"), "murmur-shared-");
    for sub in ["", "services", "nodes"] {
        scan(&std::path::Path::new("/tmp/iceoryx2").join(sub), "murmur_");
    }
    for d in node_dirs() {
        scan(&d, "murmur_");
    }
    scan(&std::env::temp_dir(), "murmur-uds-");
    runs.into_iter().collect()
}

/// Remove the files of every run none of whose processes is alive (a run killed with
/// SIGKILL leaves them); never touches a live run. Returns the runs cleaned.
pub fn cleanup_stale_runs() -> Vec<String> {
    let stale: Vec<String> = runs_with_files()
        .into_iter()
        .filter(|r| !run_is_alive(r))
        .collect();
    for r in &stale {
        cleanup(r);
    }
    remove_stale_claims();
    stale
}

/// Remove the claim and membership files that no live process holds (left by processes
/// killed with SIGKILL).
fn remove_stale_claims() {
    let entries = std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten();
    for e in entries {
        let name = e.file_name().to_string_lossy().to_string();
        if let Some(run) = name.strip_prefix("murmur-claim-") {
            // Claiming it proves nobody holds it; the claim's drop removes the file.
            if valid_run_id(run) {
                let _ = claim(run);
            }
        }
        if let Some(run) = name.strip_prefix("murmur-members-") {
            // Locked alone: no member is left (they were SIGKILLed).
            if let Ok(Some(_alone)) = lock_file(&e.path(), libc::LOCK_EX) {
                if valid_run_id(run) && !run_is_alive(run) {
                    cleanup(run);
                }
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_launch_does_not_wait_for_the_wrapper_that_started_it() {
        let mine = me_and_ancestors();
        assert!(mine.contains(&std::process::id().to_string()));
        assert!(mine.contains(&std::os::unix::process::parent_id().to_string()));
        // A wrapper of this test process (its parent, `cargo test`'s harness or a shell)
        // carrying a run id would be an ancestor: not a previous owner's process.
        let run = format!("t{}-self-x", std::process::id());
        assert!(!process_with_run(&run));
    }
}
