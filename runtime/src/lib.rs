//! murmur-runtime: messages, transports, the world node, clocks and latency measurement.
//!
//! It knows nothing of policies. The iceoryx2 transport, the message layouts and the world
//! node land with the runtime issue; until then this crate only fixes its place in the
//! dependency graph (`world <- runtime <- agents`).
