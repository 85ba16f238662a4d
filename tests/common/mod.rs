//! Helpers shared by the CLI integration tests: run the `murmur` binary, parse its JSON,
//! check a failure is one clean line.
#![allow(dead_code)]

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
