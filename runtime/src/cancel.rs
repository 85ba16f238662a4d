//! Cancellation: a token a run checks at its step boundaries, handed in with its options
//! (not a global). [`Cancel::on_signals`] makes SIGINT, SIGTERM, SIGQUIT and SIGHUP cancel a
//! token.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

/// A cancellation token: cheap to clone, every clone sees [`Cancel::cancel`].
#[derive(Clone, Debug, Default)]
pub struct Cancel(Arc<AtomicBool>);

/// The flag the signals set (see [`Cancel::on_signals`]).
static SIGNALLED: OnceLock<Arc<AtomicBool>> = OnceLock::new();

extern "C" fn on_signal(_: libc::c_int) {
    // An initialized OnceLock is a plain atomic load: async-signal-safe.
    if let Some(flag) = SIGNALLED.get() {
        flag.store(true, Ordering::SeqCst);
    }
}

impl Cancel {
    /// A token nobody has cancelled yet.
    pub fn new() -> Self {
        Self::default()
    }

    pub fn cancel(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }

    /// The process's signal token: SIGINT, SIGTERM, SIGQUIT and SIGHUP cancel it from now on
    /// (the run ends at its next step boundary and cleans up, instead of dying and leaving its
    /// shared memory behind). SIGHUP is left alone when it is ignored already, so `nohup` keeps
    /// its meaning. The same token on every call (one per process).
    pub fn on_signals() -> Self {
        let flag = SIGNALLED.get_or_init(Default::default).clone();
        let handler = on_signal as *const () as libc::sighandler_t;
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe; the
        // dispositions are read and set with the plain libc calls.
        unsafe {
            for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGQUIT] {
                libc::signal(sig, handler);
            }
            if libc::signal(libc::SIGHUP, handler) == libc::SIG_IGN {
                libc::signal(libc::SIGHUP, libc::SIG_IGN);
            }
        }
        Cancel(flag)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_clone_sees_a_cancel() {
        let a = Cancel::new();
        let b = a.clone();
        assert!(!b.is_cancelled());
        a.cancel();
        assert!(b.is_cancelled());
        assert!(!Cancel::new().is_cancelled());
    }
}
