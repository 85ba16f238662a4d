//! The Zenoh transport (cargo feature `zenoh`): lock-step over zenoh equals the in-process
//! run, on loopback and across two network namespaces; an agent that cannot reach its world
//! gives up in one line. Every process a test starts is killed by its id (a guard, also on
//! failure); the namespaces are deleted the same way.
#![cfg(feature = "zenoh")]

mod common;
use common::{hash_of, murmur, processes_of, run_id, SCENARIO};

use murmur::netns::{Testbed, MESH_AT, WORLD_FROM};
use std::process::{Child, Stdio};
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

/// Real time over zenoh: killed agents come back and drive again, and the end of the run is
/// quiet — no error from zenoh (it used to log `Received Data for unknown expr_id` when a
/// command reached the world's session while it undeclared its subscriber).
#[test]
fn realtime_over_zenoh_restarts_killed_agents_and_ends_without_errors() {
    let run = run_id("zenoh-rt");
    let _guard = common::Guard(run.clone());
    let out = murmur(&[
        "launch",
        "--json",
        "--transport",
        "zenoh",
        "--mode",
        "realtime",
        "--run",
        &run,
        "--robots",
        "8",
        "--obstacles",
        "4",
        "--steps",
        "15",
        "--kill-agents",
        "1,4",
        "--kill-at-step",
        "60",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut robots: Vec<u64> = v["restarts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["robot"].as_u64().unwrap())
        .collect();
    robots.sort_unstable();
    assert_eq!(robots, [1, 4], "{v}");
    // 8 agents at 10 Hz for 1.5 s, minus the restart gap.
    assert!(v["realtime"]["commands"].as_u64().unwrap() > 80, "{v}");
    for o in v["realtime"]["outages"].as_array().unwrap() {
        assert!(o["to_s"].as_f64().is_some(), "an outage never ended: {v}");
    }
    assert!(!err.contains("ERROR"), "{err}");
    common::assert_left_nothing(&run, "zenoh realtime");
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
    // `murmur agent --transport zenoh --run RUN --id 0 EXTRA…` fails in one line with `needle`.
    let agent_fails = |extra: &[&str], needle: &str| {
        let mut args = vec!["agent", "--transport", "zenoh", "--run", &run, "--id", "0"];
        args.extend(extra);
        common::fails_with(&args, needle);
    };
    let start = Instant::now();
    agent_fails(
        &["--connect", &at, "--robots", "4", "--frame-timeout", "1"],
        &format!("cannot reach the world at {at}"),
    );
    // Bounded (generously: this is not a performance check).
    assert!(start.elapsed() < Duration::from_secs(60));
    agent_fails(
        &["--connect", "udp/1.2.3.4"],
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
        agent_fails(&["--connect", &at, "--peer-listen", listen], needle);
    }
    common::fails_with(
        &["world", "--transport", "zenoh", "--run", &run],
        "--transport zenoh needs --listen",
    );
}

/// Processes started in the testbed, killed on drop (also when the test fails).
#[derive(Default)]
struct Children(Vec<Child>);

impl Children {
    /// `murmur ARGS` under `wrap`.
    fn spawn(&mut self, wrap: &[String], args: &[&str], out: Stdio, err: Stdio) -> usize {
        let exe = std::path::Path::new(env!("CARGO_BIN_EXE_murmur"));
        let child = murmur::launch::wrapped(wrap, exe)
            .args(args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .expect("ip netns exec runs");
        self.0.push(child);
        self.0.len() - 1
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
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
    let tb = Testbed::new("t").unwrap_or_else(|e| {
        panic!("cannot create network namespaces ({e}); this test needs them (or --skip it)")
    });
    let mut children = Children::default();
    let run = run_id("zenoh-netns");
    let common: Vec<&str> = ["--transport", "zenoh", "--run", &run]
        .into_iter()
        .chain(scenario)
        .collect();
    let mut world = vec!["world", "--json", "--listen", "tcp/0.0.0.0:7447"];
    world.extend(&common);
    let w = children.spawn(&tb.wrap(0), &world, Stdio::piped(), Stdio::piped());
    let before = tb.b_from_c_bytes().unwrap();
    let ids: Vec<String> = (0..6).map(|i| i.to_string()).collect();
    let at: Vec<(String, String)> = (0..2)
        .map(|k| {
            (
                format!("tcp/{}:7447", WORLD_FROM[k]),
                format!("tcp/{}:0", MESH_AT[k]),
            )
        })
        .collect();
    for (i, id) in ids.iter().enumerate() {
        let (world_at, mesh) = &at[i % 2];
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
        children.spawn(&tb.wrap(1 + i % 2), &agent, Stdio::null(), Stdio::inherit());
    }
    let world = children.0.remove(w);
    let out = world.wait_with_output().expect("world ends");
    assert!(
        out.status.success(),
        "world: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(hash_of(&out), want);
    // The agents leave on the world's shutdown frame.
    for c in &mut children.0 {
        let status = c.wait().expect("agent ends");
        assert!(status.success(), "agent: {status}");
    }
    // Three robots in C push to three in B every step: at least one 544-byte distribution
    // per step crossed B–C (far more in fact; handshakes alone are a few hundred bytes).
    let crossed = tb.b_from_c_bytes().unwrap() - before;
    let dist = std::mem::size_of::<murmur_runtime::msg::DistMsg>() as u64;
    assert!(
        crossed >= steps * dist,
        "only {crossed} bytes from C to B over their link in {steps} steps"
    );
    drop(children);
    drop(tb);
    assert!(processes_of(&run).is_empty(), "{:?}", processes_of(&run));
}

/// The same testbed through the library: `Launcher::placement` puts the world in A and the
/// agents in B and C, and the launch gives the in-process trajectory.
#[test]
fn a_placed_launch_across_namespaces_gives_the_in_process_trajectory() {
    let spec = murmur::RunSpec::new("paper-grid")
        .robots(4)
        .obstacles(4)
        .steps(30)
        .seed(9);
    let want = murmur::run_in_process(&spec, &murmur::RunOptions::default())
        .unwrap()
        .trajectory_hash;
    let tb = Testbed::new("l").unwrap_or_else(|e| {
        panic!("cannot create network namespaces ({e}); this test needs them (or --skip it)")
    });
    let run = run_id("zenoh-placed");
    let _guard = common::Guard(run.clone());
    let swarm = murmur::SwarmSpec::lockstep(murmur::TransportKind::Zenoh);
    let before = tb.b_from_c_bytes().unwrap();
    let r = murmur::Launcher::new(spec, swarm)
        .exe(env!("CARGO_BIN_EXE_murmur"))
        .run_id(run.clone())
        .placement(tb.placement(7447))
        .run()
        .unwrap_or_else(|e| panic!("{}", murmur::error::one_line(&e)));
    assert_eq!(r.trajectory_hash, want);
    assert!(tb.b_from_c_bytes().unwrap() > before, "nothing crossed B–C");
    common::assert_left_nothing(&run, "placed zenoh launch");
}
