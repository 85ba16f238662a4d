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
    for (listen, needle) in [
        (
            "udp/10.0.0.1:5",
            "--peer-listen `udp/10.0.0.1:5`: expected tcp/ADDR:PORT",
        ),
        (
            "tcp/10.0.0.1:x",
            "--peer-listen `tcp/10.0.0.1:x`: bad port `x`",
        ),
        (
            "tcp/drone-3:0",
            "--peer-listen host `drone-3`: expected an IP address",
        ),
    ] {
        common::fails_with(
            &[
                "agent",
                "--transport",
                "zenoh",
                "--connect",
                &at,
                "--peer-listen",
                listen,
                "--run",
                &run,
                "--id",
                "0",
            ],
            needle,
        );
    }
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

/// Three network namespaces, A (the world), B and C (agents), joined pairwise by veth links
/// with no forwarding: A–B (10.231.1.1 / .2), A–C (10.231.2.1 / .3), B–C (10.231.3.2 /
/// .3). Traffic between B and C can only cross the B–C link. Deleted on drop together with
/// the processes started in them.
struct Netns {
    names: Vec<String>,
    /// B's end of the B–C link.
    b_to_c: String,
    children: Vec<Child>,
}

impl Netns {
    fn new() -> Result<Self, String> {
        let id = std::process::id();
        let mut ns = Netns {
            names: Vec::new(),
            b_to_c: format!("vbc{id}"),
            children: Vec::new(),
        };
        for x in ["a", "b", "c"] {
            let name = format!("mz{x}{id}");
            ip(&["netns", "add", &name])?;
            ns.names.push(name);
        }
        let n = |x: usize| ns.names[x].clone();
        // (namespace, device, address) at each end.
        let links = [
            ((0, "ab", "10.231.1.1"), (1, "ba", "10.231.1.2")),
            ((0, "ac", "10.231.2.1"), (2, "ca", "10.231.2.3")),
            ((1, "bc", "10.231.3.2"), (2, "cb", "10.231.3.3")),
        ];
        for ((x, dx, ax), (y, dy, ay)) in links {
            let (dx, dy) = (format!("v{dx}{id}"), format!("v{dy}{id}"));
            ip(&[
                "link",
                "add",
                &dx,
                "netns",
                &n(x),
                "type",
                "veth",
                "peer",
                "name",
                &dy,
                "netns",
                &n(y),
            ])?;
            for (ns_, dev, addr) in [(n(x), &dx, ax), (n(y), &dy, ay)] {
                ip(&["-n", &ns_, "addr", "add", &format!("{addr}/24"), "dev", dev])?;
                ip(&["-n", &ns_, "link", "set", dev, "up"])?;
            }
        }
        for x in 0..3 {
            ip(&["-n", &n(x), "link", "set", "lo", "up"])?;
        }
        Ok(ns)
    }

    /// `murmur ARGS` inside namespace `x` (0 = A, 1 = B, 2 = C).
    fn spawn(&mut self, x: usize, args: &[&str], out: Stdio, err: Stdio) -> usize {
        let child = Command::new("ip")
            .args([
                "netns",
                "exec",
                &self.names[x],
                env!("CARGO_BIN_EXE_murmur"),
            ])
            .args(args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .expect("ip netns exec runs");
        self.children.push(child);
        self.children.len() - 1
    }

    /// Bytes received on B's end of the B–C link.
    fn b_from_c_bytes(&self) -> u64 {
        let out = Command::new("ip")
            .args(["netns", "exec", &self.names[1], "cat"])
            .arg(format!(
                "/sys/class/net/{}/statistics/rx_bytes",
                self.b_to_c
            ))
            .output()
            .expect("ip netns exec cat runs");
        String::from_utf8_lossy(&out.stdout)
            .trim()
            .parse()
            .expect("a byte count")
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
        for n in &self.names {
            let _ = ip(&["netns", "del", n]);
        }
    }
}

/// The world in A, robots 0, 2, 4 in B and 1, 3, 5 in C, one flock (every robot is every
/// other's neighbour at some step). A does not forward between B and C and the agents' mesh
/// sessions never connect to the world, so a distribution from C reaches B only over the B–C
/// link: the equal hash says every distribution arrived in time, B–C's counter that they took
/// that link.
#[test]
fn lockstep_across_three_network_namespaces_is_bit_identical_and_peer_to_peer() {
    let steps = 40;
    let steps_s = steps.to_string();
    let scenario = [
        "--robots",
        "6",
        "--obstacles",
        "4",
        "--steps",
        &steps_s,
        "--seed",
        "5",
    ];
    let want = reference(&scenario);
    // Needs `ip netns` (root, or CAP_NET_ADMIN and CAP_SYS_ADMIN). Where namespaces cannot be
    // made this fails rather than passing untested; leave it out there with
    // `--skip lockstep_across_three_network_namespaces`.
    let mut ns = Netns::new().unwrap_or_else(|e| {
        panic!("cannot create network namespaces ({e}); this test needs them (or --skip it)")
    });
    let run = run_id("zenoh-netns");
    let common: Vec<&str> = ["--transport", "zenoh", "--run", &run]
        .into_iter()
        .chain(scenario)
        .collect();
    let mut world = vec!["world", "--json", "--listen", "tcp/0.0.0.0:7447"];
    world.extend(&common);
    let w = ns.spawn(0, &world, Stdio::piped(), Stdio::piped());
    let before = ns.b_from_c_bytes();
    let ids: Vec<String> = (0..6).map(|i| i.to_string()).collect();
    for (i, id) in ids.iter().enumerate() {
        let (x, world_at, mesh) = if i % 2 == 0 {
            (1, "tcp/10.231.1.1:7447", "tcp/10.231.3.2:0")
        } else {
            (2, "tcp/10.231.2.1:7447", "tcp/10.231.3.3:0")
        };
        let mut agent = vec![
            "agent",
            "--connect",
            world_at,
            "--peer-listen",
            mesh,
            "--id",
            id,
        ];
        agent.extend(&common);
        ns.spawn(x, &agent, Stdio::null(), Stdio::inherit());
    }
    let world = ns.children.remove(w);
    let out = world.wait_with_output().expect("world ends");
    assert!(
        out.status.success(),
        "world: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(hash_of(&out), want);
    // The agents leave on the world's shutdown frame.
    for c in &mut ns.children {
        let status = c.wait().expect("agent ends");
        assert!(status.success(), "agent: {status}");
    }
    // Three robots in C push to three in B every step: at least one 544-byte distribution
    // per step crossed B–C (far more in fact; handshakes alone are a few hundred bytes).
    let crossed = ns.b_from_c_bytes() - before;
    let dist = std::mem::size_of::<murmur_runtime::msg::DistMsg>() as u64;
    assert!(
        crossed >= steps * dist,
        "only {crossed} bytes from C to B over their link in {steps} steps"
    );
    drop(ns);
    assert!(processes_of(&run).is_empty(), "{:?}", processes_of(&run));
}
