//! The Zenoh transport (cargo feature `zenoh`): lock-step over zenoh equals the in-process
//! run, on loopback and across two network namespaces; an agent that cannot reach its world
//! gives up in one line. Every process a test starts is killed by its id (a guard, also on
//! failure); the namespaces are deleted the same way.
#![cfg(feature = "zenoh")]

mod common;
use common::{hash_of, murmur, processes_of, run_id, SCENARIO};

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn reference(scenario: &[&str]) -> String {
    let mut args = vec!["run", "--json"];
    args.extend(scenario);
    hash_of(&murmur(&args))
}

#[test]
fn lockstep_over_zenoh_is_bit_identical_to_the_in_process_run() {
    let want = reference(&SCENARIO);
    let run = run_id("zenoh-det");
    let mut args = vec!["launch", "--json", "--transport", "zenoh", "--run", &run];
    args.extend(SCENARIO);
    let out = murmur(&args);
    assert_eq!(hash_of(&out), want);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["transport"], "zenoh");
    assert_eq!(v["latency_us"]["step"]["count"], 100);
    assert_eq!(v["failed_robots"], serde_json::json!([]));
    assert!(processes_of(&run).is_empty(), "{:?}", processes_of(&run));
}

#[test]
fn an_agent_that_cannot_reach_its_world_gives_up_in_one_line() {
    // A port nobody listens on (bound, then released).
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let at = format!("tcp/127.0.0.1:{port}");
    let run = run_id("zenoh-closed");
    let start = Instant::now();
    common::fails_with(
        &[
            "agent",
            "--transport",
            "zenoh",
            "--connect",
            &at,
            "--run",
            &run,
            "--id",
            "0",
            "--robots",
            "4",
            "--frame-timeout",
            "1",
        ],
        &format!("cannot reach the world at {at}"),
    );
    // Bounded (generously: this is not a performance check).
    assert!(start.elapsed() < Duration::from_secs(60));
    common::fails_with(
        &[
            "agent",
            "--transport",
            "zenoh",
            "--connect",
            "udp/1.2.3.4",
            "--run",
            &run,
            "--id",
            "0",
        ],
        "--connect `udp/1.2.3.4`: expected tcp/ADDR:PORT",
    );
    common::fails_with(
        &["world", "--transport", "zenoh", "--run", &run],
        "--transport zenoh needs --listen",
    );
}

/// Runs `ip` with these arguments; Err with its stderr if it fails.
fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("cannot run ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// Two network namespaces joined by a veth pair (A 10.231.0.1, B 10.231.0.2); deleted on
/// drop together with the processes started in them.
struct Netns {
    a: String,
    b: String,
    children: Vec<Child>,
}

impl Netns {
    fn new() -> Result<Self, String> {
        let id = std::process::id();
        let (a, b) = (format!("mza{id}"), format!("mzb{id}"));
        ip(&["netns", "add", &a])?;
        let mut ns = Netns {
            a: a.clone(),
            b: String::new(),
            children: Vec::new(),
        };
        ip(&["netns", "add", &b])?;
        ns.b = b.clone();
        let (va, vb) = (format!("va{id}"), format!("vb{id}"));
        ip(&[
            "link", "add", &va, "netns", &a, "type", "veth", "peer", "name", &vb, "netns", &b,
        ])?;
        ip(&["-n", &a, "addr", "add", "10.231.0.1/24", "dev", &va])?;
        ip(&["-n", &b, "addr", "add", "10.231.0.2/24", "dev", &vb])?;
        for (n, v) in [(&a, &va), (&b, &vb)] {
            ip(&["-n", n, "link", "set", v, "up"])?;
            ip(&["-n", n, "link", "set", "lo", "up"])?;
        }
        Ok(ns)
    }

    /// `murmur ARGS` inside namespace `ns`.
    fn spawn(&mut self, ns: &str, args: &[&str], out: Stdio, err: Stdio) -> usize {
        let child = Command::new("ip")
            .args(["netns", "exec", ns, env!("CARGO_BIN_EXE_murmur")])
            .args(args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .expect("ip netns exec runs");
        self.children.push(child);
        self.children.len() - 1
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
        for n in [&self.a, &self.b] {
            if !n.is_empty() {
                let _ = ip(&["netns", "del", n]);
            }
        }
    }
}

#[test]
fn lockstep_across_two_network_namespaces_is_bit_identical_too() {
    let scenario = [
        "--robots",
        "4",
        "--obstacles",
        "4",
        "--steps",
        "40",
        "--seed",
        "5",
    ];
    let want = reference(&scenario);
    // Needs `ip netns` (root, or CAP_NET_ADMIN and CAP_SYS_ADMIN). Where namespaces cannot be
    // made this fails rather than passing untested; leave it out there with
    // `--skip lockstep_across_two_network_namespaces`.
    let mut ns = Netns::new().unwrap_or_else(|e| {
        panic!("cannot create network namespaces ({e}); this test needs them (or --skip it)")
    });
    let run = run_id("zenoh-netns");
    let common: Vec<&str> = ["--transport", "zenoh", "--run", &run]
        .into_iter()
        .chain(scenario)
        .collect();
    let (a, b) = (ns.a.clone(), ns.b.clone());
    let mut world = vec!["world", "--json", "--listen", "tcp/10.231.0.1:7447"];
    world.extend(&common);
    let w = ns.spawn(&a, &world, Stdio::piped(), Stdio::piped());
    let ids: Vec<String> = (0..4).map(|i| i.to_string()).collect();
    for id in &ids {
        let mut agent = vec!["agent", "--connect", "tcp/10.231.0.1:7447", "--id", id];
        agent.extend(&common);
        ns.spawn(&b, &agent, Stdio::null(), Stdio::inherit());
    }
    let world = ns.children.remove(w);
    let out = world.wait_with_output().expect("world ends");
    assert_eq!(hash_of(&out), want);
    // The agents leave on the world's shutdown frame.
    for c in &mut ns.children {
        let status = c.wait().expect("agent ends");
        assert!(status.success(), "agent: {status}");
    }
    drop(ns);
    assert!(processes_of(&run).is_empty(), "{:?}", processes_of(&run));
}
