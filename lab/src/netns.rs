//! A three-host testbed on one Linux machine (zenoh across machines, measured and tested
//! without them): network namespaces A (the world), B and C (agents), joined pairwise by veth
//! links with no forwarding — A–B 10.231.1.1 / .2, A–C 10.231.2.1 / .3, B–C 10.231.3.2 / .3 —
//! so every message crosses a network stack and traffic between B and C can only take the
//! B–C link. Needs `ip netns` (root, or CAP_NET_ADMIN and CAP_SYS_ADMIN). The namespaces are
//! deleted on drop.

use crate::error::{Context, Error, Result};
use crate::launch::{AgentPlace, Placement};
use std::process::Command;

/// Runs `ip` with these arguments.
fn ip(args: &[&str]) -> Result<()> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .with_context(|| "cannot run `ip` (iproute2) for network namespaces")?;
    if out.status.success() {
        Ok(())
    } else {
        Err(Error::Other(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        )))
    }
}

/// Namespaces A, B, C (see the module).
pub struct Testbed {
    names: Vec<String>,
    /// B's end of the B–C link.
    b_to_c: String,
}

/// The world's address in A as seen from B and from C.
pub const WORLD_FROM: [&str; 2] = ["10.231.1.1", "10.231.2.1"];
/// The agents' addresses on the B–C link, in B and in C.
pub const MESH_AT: [&str; 2] = ["10.231.3.2", "10.231.3.3"];

impl Testbed {
    /// Make the namespaces (named with `tag` and this process's id) and their links.
    pub fn new(tag: &str) -> Result<Self> {
        let id = std::process::id();
        let mut tb = Testbed {
            names: Vec::new(),
            b_to_c: format!("v{tag}bc{id}"),
        };
        for x in ["a", "b", "c"] {
            let name = format!("m{tag}{x}{id}");
            ip(&["netns", "add", &name])?;
            tb.names.push(name);
        }
        // (namespace, device, address) at each end.
        let links = [
            ((0, "ab", "10.231.1.1"), (1, "ba", "10.231.1.2")),
            ((0, "ac", "10.231.2.1"), (2, "ca", "10.231.2.3")),
            ((1, "bc", "10.231.3.2"), (2, "cb", "10.231.3.3")),
        ];
        for ((x, dx, ax), (y, dy, ay)) in links {
            let (dx, dy) = (format!("v{tag}{dx}{id}"), format!("v{tag}{dy}{id}"));
            let (nx, ny) = (tb.names[x].clone(), tb.names[y].clone());
            ip(&[
                "link", "add", &dx, "netns", &nx, "type", "veth", "peer", "name", &dy, "netns", &ny,
            ])?;
            for (ns, dev, addr) in [(&nx, &dx, ax), (&ny, &dy, ay)] {
                ip(&["-n", ns, "addr", "add", &format!("{addr}/24"), "dev", dev])?;
                ip(&["-n", ns, "link", "set", dev, "up"])?;
            }
        }
        for n in &tb.names {
            ip(&["-n", n, "link", "set", "lo", "up"])?;
        }
        Ok(tb)
    }

    /// The command prefix that runs a program in namespace `x` (0 = A, 1 = B, 2 = C).
    pub fn wrap(&self, x: usize) -> Vec<String> {
        ["ip", "netns", "exec", &self.names[x]]
            .map(String::from)
            .to_vec()
    }

    /// The world in A listening on `port`; even robots in B, odd ones in C, meshing over the
    /// B–C link.
    pub fn placement(&self, port: u16) -> Placement {
        Placement {
            world_wrap: self.wrap(0),
            world_listen: format!("tcp/0.0.0.0:{port}"),
            agents: (0..2)
                .map(|k| AgentPlace {
                    wrap: self.wrap(1 + k),
                    connect: format!("tcp/{}:{port}", WORLD_FROM[k]),
                    peer_listen: Some(format!("tcp/{}:0", MESH_AT[k])),
                })
                .collect(),
        }
    }

    /// Bytes received so far on B's end of the B–C link.
    pub fn b_from_c_bytes(&self) -> Result<u64> {
        let out = Command::new("ip")
            .args(["netns", "exec", &self.names[1], "cat"])
            .arg(format!(
                "/sys/class/net/{}/statistics/rx_bytes",
                self.b_to_c
            ))
            .output()
            .context("cannot run `ip netns exec`")?;
        let s = String::from_utf8_lossy(&out.stdout);
        s.trim().parse().map_err(|_| {
            Error::Other(format!(
                "netns: unreadable byte count `{}` of {}",
                s.trim(),
                self.b_to_c
            ))
        })
    }
}

impl Drop for Testbed {
    fn drop(&mut self) {
        for n in &self.names {
            let _ = ip(&["netns", "del", n]);
        }
    }
}
