//! Child processes of a launch: spawned so that they die with their parent, watched, and
//! always killed and reaped — on success, on failure, on Ctrl-C.

use std::os::unix::process::CommandExt;
use std::process::{Child, Command, ExitStatus};
use std::time::Duration;

/// Die quietly on a closed pipe (`murmur … | head`), as Unix tools do, instead of failing
/// the next write to stdout. Rust starts programs with SIGPIPE ignored.
pub fn default_sigpipe() {
    // SAFETY: restoring a signal's default disposition.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// Raise the soft open-file limit to the hard limit (every iceoryx2 connection is a file).
pub fn raise_fd_limit() {
    // SAFETY: plain getrlimit/setrlimit on a local struct.
    unsafe {
        let mut r = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        if libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) == 0 && r.rlim_cur < r.rlim_max {
            r.rlim_cur = r.rlim_max;
            libc::setrlimit(libc::RLIMIT_NOFILE, &r);
        }
    }
}

/// A set of children that never outlive the supervisor, each known by an id of type `K`.
pub struct Supervisor<K = String> {
    children: Vec<(K, Child)>,
}

impl<K> Default for Supervisor<K> {
    fn default() -> Self {
        Supervisor {
            children: Vec::new(),
        }
    }
}

impl<K: PartialEq + std::fmt::Display> Supervisor<K> {
    /// Spawn `cmd` as child `name`. The kernel kills it if this process dies (PDEATHSIG), so
    /// not even a SIGKILL of the launcher leaves orphans. The child gets its own process
    /// group, so a Ctrl-C in the terminal reaches only the supervisor, which decides how
    /// the children end.
    pub fn spawn(&mut self, name: K, mut cmd: Command) -> Result<&mut Child, crate::Error> {
        // SAFETY: prctl and setpgid are async-signal-safe and touch no memory of the parent.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                libc::setpgid(0, 0);
                Ok(())
            });
        }
        let child = cmd
            .spawn()
            .map_err(|e| crate::Error::io(format!("cannot start {name}"), e))?;
        self.children.push((name, child));
        Ok(&mut self.children.last_mut().expect("just pushed").1)
    }

    /// The first child (in spawn order) that has exited since the last call, if any.
    pub fn poll_exited(&mut self) -> Result<Option<(K, ExitStatus)>, crate::Error> {
        for k in 0..self.children.len() {
            let (name, child) = &mut self.children[k];
            if let Some(status) = child
                .try_wait()
                .map_err(|e| crate::Error::io(format!("wait for {name}"), e))?
            {
                let (name, _) = self.children.remove(k);
                return Ok(Some((name, status)));
            }
        }
        Ok(None)
    }

    /// Ask child `name` to stop (SIGTERM), if it is still there.
    pub fn terminate(&self, name: &K) {
        if let Some((_, c)) = self.children.iter().find(|(n, _)| n == name) {
            // SAFETY: kill on the pid of a child we have not reaped (so not reused).
            unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGTERM) };
        }
    }

    /// Wait up to `grace` for every child to exit by itself, then kill the rest; reap all.
    pub fn finish(&mut self, grace: Duration) {
        let until = std::time::Instant::now() + grace;
        while std::time::Instant::now() < until
            && self
                .children
                .iter_mut()
                .any(|(_, c)| matches!(c.try_wait(), Ok(None)))
        {
            std::thread::sleep(Duration::from_millis(5));
        }
        self.kill_all();
    }

    /// Kill and reap every child.
    pub fn kill_all(&mut self) {
        kill_all(&mut self.children);
    }

    pub fn len(&self) -> usize {
        self.children.len()
    }

    pub fn is_empty(&self) -> bool {
        self.children.is_empty()
    }
}

fn kill_all<K>(children: &mut Vec<(K, Child)>) {
    for (_, c) in children.iter_mut() {
        let _ = c.kill();
    }
    for (_, c) in children.iter_mut() {
        let _ = c.wait();
    }
    children.clear();
}

impl<K> Drop for Supervisor<K> {
    fn drop(&mut self) {
        kill_all(&mut self.children);
    }
}
