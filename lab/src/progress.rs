//! How long work reports its progress ([`crate::eval::evaluate`], [`crate::bench`]); the CLI
//! draws a progress bar, an embedder what it likes, `()` nothing.

pub trait Progress: Sync {
    /// The work ahead: `what` names it, `total` counts its `unit`s, `plan` says it in one
    /// line (or is empty).
    fn start(&self, what: &str, unit: &str, plan: &str, total: u64);
    /// One unit done.
    fn tick(&self);
    /// What runs now.
    fn message(&self, _now: &str) {}
    fn finish(&self);
}

/// No progress reports.
impl Progress for () {
    fn start(&self, _: &str, _: &str, _: &str, _: u64) {}
    fn tick(&self) {}
    fn finish(&self) {}
}
