//! The fingerprint of a run: what a world and its agents compare (`FrameHeader::config_hash`)
//! and what a recording is checked against when it is replayed.

use murmur_world::Scenario;
use serde::Serialize;

/// FNV-1a 32 over the canonical form of everything that determines the trajectory: the
/// resolved scenario's JSON (field order fixed by the types, floats in shortest round-trip
/// form, the file name left out), the seed and the policy.
pub fn config_hash(scenario: &Scenario, seed: u64, policy: &str) -> u32 {
    #[derive(Serialize)]
    struct Canonical<'a> {
        scenario: &'a Scenario,
        seed: u64,
        policy: &'a str,
    }
    let text = serde_json::to_string(&Canonical {
        scenario,
        seed,
        policy,
    })
    .expect("a scenario serializes");
    text.bytes().fold(0x811c_9dc5u32, |h, b| {
        (h ^ b as u32).wrapping_mul(0x0100_0193)
    })
}
