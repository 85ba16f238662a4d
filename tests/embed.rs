//! `examples/embed.rs` as a test: its code, compiled into this test binary, runs a spec
//! in-process and as a lock-step launch through the library only, with this binary serving
//! as the launch's world and agents (hence no libtest harness: `main` is ours, and serves a
//! node first, as the example's does). Both hashes must equal `murmur run`'s.

#[path = "../examples/embed.rs"]
#[allow(dead_code)]
mod embed;

mod common;

fn main() {
    murmur::node::serve_if_node();
    let (run, launch) = embed::hashes().expect("the example runs");
    assert_eq!(run, launch, "in-process and lock-step launch");
    let cli = common::hash_of(&common::murmur(&[
        "run",
        "--json",
        "--scenario",
        "paper-grid",
        "--robots",
        "8",
        "--steps",
        "100",
    ]));
    assert_eq!(run, cli, "the library and `murmur run`");
    assert!(std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
        .all(|e| !e
            .file_name()
            .to_string_lossy()
            .contains(&format!("{:x}-", std::process::id()))));
    println!("test embed_runs_in_process_and_launched_with_equal_hashes ... ok");
}
