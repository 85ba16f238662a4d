//! murmur-agents: the per-robot agent node (receive a frame, build the observation, call the
//! shared decision function of `murmur-policies`, publish distribution and command). Lands with
//! the runtime issue; until then this crate only fixes its place in the dependency graph.
