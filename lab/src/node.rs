//! The processes a [`crate::Launcher`] starts. It re-executes a binary — `murmur` itself, or
//! an embedder's own — with [`NODE_ARG`] and the node's specification as arguments; that
//! binary calls [`serve_if_node`] first thing in `main`, which runs the node and exits when
//! the arguments say it is one, and returns at once otherwise:
//!
//! ```no_run
//! // First thing in `main`:
//! murmur_lab::node::serve_if_node(); // (or murmur::node::…, its re-export)
//! // … then the program's own work, which may launch swarms with `murmur::Launcher` …
//! ```

use crate::error::{Context, Error, Result};
use crate::spec::RunSpec;
use crate::swarm::{run_agent_node, run_world, AgentNode, SwarmSpec, WorldNode, WorldOutcome};
use murmur_runtime::Cancel;
use serde::{Deserialize, Serialize};

/// The first argument of a node process.
pub const NODE_ARG: &str = "murmur-node";

/// What a node process is.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub enum Role {
    World(WorldNode),
    Agent(AgentNode),
}

/// Everything a node process needs: the run, how the swarm runs, and its role.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NodeSpec {
    pub spec: RunSpec,
    pub swarm: SwarmSpec,
    pub role: Role,
}

impl NodeSpec {
    /// The node's arguments: `murmur-node world|agent --run RUN SPEC-JSON`. The run id is
    /// there in the clear: a run counts as alive while a process has `--run RUN` on its
    /// command line (see `murmur_runtime::runs`), so another launch never cleans its files.
    pub fn args(&self) -> Vec<String> {
        let (role, run) = match &self.role {
            Role::World(w) => ("world", &w.run),
            Role::Agent(a) => ("agent", &a.run),
        };
        vec![
            NODE_ARG.into(),
            role.into(),
            "--run".into(),
            run.clone(),
            serde_json::to_string(self).expect("a node spec serializes"),
        ]
    }

    /// The node these arguments (without the program name) describe, if they are a node's.
    pub fn from_args(args: &[String]) -> Option<Result<NodeSpec>> {
        if args.first().map(String::as_str) != Some(NODE_ARG) {
            return None;
        }
        let json = args.get(4).map(String::as_str).unwrap_or_default();
        Some(
            serde_json::from_str(json)
                .with_context(|| format!("{NODE_ARG}: unreadable node specification")),
        )
    }

    /// Run the node to its end. A world prints its report as one JSON line on stdout (what
    /// the launcher reads); `progress` sees (steps done, steps planned).
    pub fn serve(&self, progress: &mut dyn FnMut(u64, u64)) -> Result<()> {
        match &self.role {
            Role::World(w) => {
                // SIGINT, SIGTERM, SIGQUIT and SIGHUP end the run at the next step boundary, with its report.
                let cancel = Cancel::on_signals();
                let out = run_world(&self.spec, &self.swarm, w, &cancel, progress);
                if out.is_err() && cancel.is_cancelled() {
                    // Stopped while it opened the transport or waited for the agents (the
                    // transport's calls see the signal too): the launcher reports that.
                    return Err(Error::Interrupted("stopped before the first step".into()));
                }
                match out? {
                    WorldOutcome::Run(r) => println!(
                        "{}",
                        serde_json::to_string(&r).expect("a report serializes")
                    ),
                    WorldOutcome::Floor(v) => println!("{v}"),
                }
                Ok(())
            }
            Role::Agent(a) => run_agent_node(&self.spec, &self.swarm, a),
        }
    }
}

/// If this process was started as a node, run it and exit (status 0, or 2 after one line
/// on stderr); otherwise return at once.
pub fn serve_if_node() {
    serve_if_node_with(&mut |_, _| {});
}

/// [`serve_if_node`], with a world's progress reported to `progress`.
pub fn serve_if_node_with(progress: &mut dyn FnMut(u64, u64)) {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(node) = NodeSpec::from_args(&args) else {
        return;
    };
    let code = match node.and_then(|n| n.serve(progress)) {
        Ok(()) => 0,
        // The launcher that asked it to stop says so; the child stays quiet.
        Err(Error::Interrupted(_)) => 1,
        Err(e) => {
            eprintln!("murmur: error: {}", crate::error::one_line(&e));
            2
        }
    };
    std::process::exit(code);
}
