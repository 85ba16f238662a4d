//! Cancellation: a token a run checks at its step boundaries, handed in with its options
//! (not a global). [`Cancel::on_signals`] makes SIGINT and SIGTERM cancel a token.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

/// A cancellation token: cheap to clone, every clone sees [`Cancel::cancel`].
#[derive(Clone, Debug, Default)]
pub struct Cancel(Arc<AtomicBool>);

/// The flag SIGINT/SIGTERM set (see [`Cancel::on_signals`]).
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

    /// The process's signal token: SIGINT and SIGTERM cancel it from now on. The same token
    /// on every call (one per process).
    pub fn on_signals() -> Self {
        let flag = SIGNALLED.get_or_init(Default::default).clone();
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        unsafe {
            libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
            libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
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
