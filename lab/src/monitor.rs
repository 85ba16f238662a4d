//! A launch watched while it runs (what `murmur launch --top` draws): [`Monitor`] is handed to
//! a [`crate::Launcher`] and read by a dashboard on another thread.
//!
//! The launcher makes the run's status board (`murmur_runtime::status`) before the world
//! starts, and the world writes it as it steps: the world never waits for the monitor and
//! does not know whether anyone reads. The launcher also tells the monitor every restart,
//! and sends its children's stderr to the monitor's log instead of this process's stderr
//! (the dashboard owns the terminal; [`Monitor::take_logs`] gives the lines back after it).

use murmur_runtime::status::StatusBoard;
pub use murmur_runtime::status::{AgentLatency, Phase, Snapshot, Stage};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

/// An agent the launcher restarted.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Restart {
    pub robot: u32,
    /// When it was started again (s since launch).
    pub after_s: f64,
    /// How its predecessor ended.
    pub status: String,
}

/// Log lines a monitor keeps (the oldest go first).
pub const LOG_LINES: usize = 1000;

/// A launch as a dashboard sees it: cheap to clone, every clone sees the same run.
#[derive(Clone, Debug, Default)]
pub struct Monitor(Arc<Inner>);

#[derive(Debug, Default)]
struct Inner {
    board: Mutex<Option<Arc<StatusBoard>>>,
    restarts: Mutex<Vec<Restart>>,
    logs: Mutex<Logs>,
}

#[derive(Debug, Default)]
struct Logs {
    lines: VecDeque<String>,
    /// Lines that were dropped to keep [`LOG_LINES`].
    dropped: u64,
}

/// A poisoned lock still holds usable data (a monitor only ever appends).
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Monitor {
    pub fn new() -> Self {
        Self::default()
    }

    /// What the world's status board shows now, with the `slowest` agents (None until the
    /// launcher has made the board).
    pub fn snapshot(&self, slowest: usize) -> Option<Snapshot> {
        let board = lock(&self.0.board).clone();
        board.map(|b| b.snapshot(slowest))
    }

    /// The agents restarted so far.
    pub fn restarts(&self) -> Vec<Restart> {
        lock(&self.0.restarts).clone()
    }

    /// Keep `line` in the log (the children's stderr; a front end adds its own).
    pub fn log(&self, line: impl Into<String>) {
        let mut l = lock(&self.0.logs);
        if l.lines.len() == LOG_LINES {
            l.lines.pop_front();
            l.dropped += 1;
        }
        l.lines.push_back(line.into());
    }

    /// The latest `n` log lines, oldest first.
    pub fn recent_logs(&self, n: usize) -> Vec<String> {
        let l = lock(&self.0.logs);
        l.lines
            .iter()
            .skip(l.lines.len().saturating_sub(n))
            .cloned()
            .collect()
    }

    /// Every line kept so far (oldest first) and how many older ones were dropped; the log
    /// is empty afterwards.
    pub fn take_logs(&self) -> (Vec<String>, u64) {
        let mut l = lock(&self.0.logs);
        let dropped = std::mem::take(&mut l.dropped);
        (std::mem::take(&mut l.lines).into(), dropped)
    }

    pub(crate) fn set_board(&self, board: Arc<StatusBoard>) {
        *lock(&self.0.board) = Some(board);
    }

    pub(crate) fn restarted(&self, r: Restart) {
        lock(&self.0.restarts).push(r);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_log_keeps_the_latest_lines() {
        let m = Monitor::new();
        assert!(m.snapshot(3).is_none());
        for k in 0..LOG_LINES + 5 {
            m.clone().log(format!("line {k}"));
        }
        assert_eq!(
            m.recent_logs(2),
            vec![
                format!("line {}", LOG_LINES + 3),
                format!("line {}", LOG_LINES + 4)
            ]
        );
        let (lines, dropped) = m.take_logs();
        assert_eq!((lines.len(), dropped), (LOG_LINES, 5));
        assert_eq!(lines[0], "line 5");
        assert_eq!(m.take_logs(), (vec![], 0));
    }
}
