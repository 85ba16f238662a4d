//! The run specification: everything that determines a run's trajectory, without a
//! command line. [`RunSpec::resolve`] turns it into the scenario the run is built from, and
//! [`RunSpec::config_hash`] fingerprints that resolved scenario (its canonical JSON form), so
//! a world and its agents agree exactly when they would compute the same trajectory — whatever
//! file or working directory the scenario came from.

use crate::error::{Error, Setting};
use murmur_policies::DEFAULT_POLICY;
use murmur_world::limits::same_file;
use murmur_world::{FaultSpec, Overrides, Scenario};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Values that override the scenario's `[faults]` table (None: the scenario's).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FaultOverrides {
    /// Probability that a robot's control cycle is lost (`faults.drop`).
    pub drop: Option<f32>,
    /// Mean length of a burst of lost cycles (`faults.drop_burst`).
    pub drop_burst: Option<f32>,
    /// Added command latency, ms (`faults.command_latency_ms`).
    pub latency_ms: Option<f32>,
    /// Uniform command jitter, ms (`faults.command_jitter_ms`).
    pub jitter_ms: Option<f32>,
    /// σ of the position noise, m (`faults.position_noise`).
    pub position_noise: Option<f32>,
    /// σ of the LiDAR noise, m (`faults.lidar_noise`).
    pub lidar_noise: Option<f32>,
}

/// One fault override: its setting's name, its slot, and the `[faults]` field it sets.
pub struct FaultField {
    /// The setting (the CLI flag without dashes): `drop`, `drop-burst`, `latency-ms`, …
    pub name: &'static str,
    /// The `[faults]` field, as [`murmur_world::FaultError::field`] names it.
    pub field: &'static str,
    pub get: fn(&FaultOverrides) -> Option<f32>,
    pub set: fn(&mut FaultOverrides) -> &mut Option<f32>,
    target: fn(&mut FaultSpec) -> &mut f32,
}

/// Every fault override: the one list that forwarding, overriding and error messages go by.
pub const FAULT_FIELDS: [FaultField; 6] = [
    FaultField {
        name: "drop",
        field: "drop",
        get: |o| o.drop,
        set: |o| &mut o.drop,
        target: |f| &mut f.drop,
    },
    FaultField {
        name: "drop-burst",
        field: "drop_burst",
        get: |o| o.drop_burst,
        set: |o| &mut o.drop_burst,
        target: |f| &mut f.drop_burst,
    },
    FaultField {
        name: "latency-ms",
        field: "command_latency_ms",
        get: |o| o.latency_ms,
        set: |o| &mut o.latency_ms,
        target: |f| &mut f.command_latency_ms,
    },
    FaultField {
        name: "jitter-ms",
        field: "command_jitter_ms",
        get: |o| o.jitter_ms,
        set: |o| &mut o.jitter_ms,
        target: |f| &mut f.command_jitter_ms,
    },
    FaultField {
        name: "position-noise",
        field: "position_noise",
        get: |o| o.position_noise,
        set: |o| &mut o.position_noise,
        target: |f| &mut f.position_noise,
    },
    FaultField {
        name: "lidar-noise",
        field: "lidar_noise",
        get: |o| o.lidar_noise,
        set: |o| &mut o.lidar_noise,
        target: |f| &mut f.lidar_noise,
    },
];

impl FaultOverrides {
    /// The overrides that are set, by setting name (`drop`, `drop-burst`, …).
    pub fn values(&self) -> BTreeMap<String, f32> {
        FAULT_FIELDS
            .iter()
            .filter_map(|f| (f.get)(self).map(|v| (f.name.to_string(), v)))
            .collect()
    }

    /// Set overrides from [`Self::values`]'s map; an unknown name is an error.
    pub fn set_values(&mut self, m: &BTreeMap<String, f32>) -> Result<(), Error> {
        for (k, &v) in m {
            let f = FAULT_FIELDS
                .iter()
                .find(|f| f.name == k)
                .ok_or_else(|| Error::UnknownFault(k.clone()))?;
            *(f.set)(self) = Some(v);
        }
        Ok(())
    }
}

/// What to run: a scenario (built-in name or TOML path) with overrides, a seed, a policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    /// Built-in scenario (`train`, `paper-grid`, `crossing`, `course`) or a TOML path.
    pub scenario: String,
    /// Robots per flock (None: the scenario's).
    pub robots: Option<usize>,
    /// Random obstacles (None: the scenario's).
    pub obstacles: Option<usize>,
    /// Seed of every random draw (obstacles, spawns, target, policies, faults).
    pub seed: u64,
    /// Episode length in control steps (None: the scenario's).
    pub steps: Option<u64>,
    /// Policy of every robot: a built-in name or a `.safetensors` path, with an action
    /// selection (`@sample`, `@mean:R`) and `+shield` as [`murmur_policies::make`] takes them.
    pub policy: String,
    #[serde(default)]
    pub faults: FaultOverrides,
}

impl Default for RunSpec {
    /// paper-grid as the scenario file has it, seed 1, the default policy.
    fn default() -> Self {
        RunSpec {
            scenario: "paper-grid".into(),
            robots: None,
            obstacles: None,
            seed: 1,
            steps: None,
            policy: DEFAULT_POLICY.into(),
            faults: FaultOverrides::default(),
        }
    }
}

/// A run specification resolved: the scenario with every override applied and checked.
#[derive(Clone, Debug)]
pub struct Resolved {
    /// What was asked for.
    pub spec: RunSpec,
    pub scenario: Scenario,
    pub seed: u64,
    pub policy: String,
}

impl RunSpec {
    /// `scenario` with every other setting at its default.
    pub fn new(scenario: &str) -> Self {
        RunSpec {
            scenario: scenario.into(),
            ..Default::default()
        }
    }

    pub fn robots(mut self, n: usize) -> Self {
        self.robots = Some(n);
        self
    }
    pub fn obstacles(mut self, m: usize) -> Self {
        self.obstacles = Some(m);
        self
    }
    pub fn steps(mut self, t: u64) -> Self {
        self.steps = Some(t);
        self
    }
    pub fn seed(mut self, k: u64) -> Self {
        self.seed = k;
        self
    }
    pub fn policy(mut self, p: &str) -> Self {
        self.policy = p.into();
        self
    }
    /// Robots per flock, random obstacles and steps, each overriding the scenario's where it
    /// is `Some` (an eval cell or a benchmark's size).
    pub fn sized(
        mut self,
        robots: Option<usize>,
        obstacles: Option<usize>,
        steps: Option<u64>,
    ) -> Self {
        self.robots = robots;
        self.obstacles = obstacles;
        self.steps = steps;
        self
    }

    /// The scenario with the overrides applied; errors name the file and field, or the
    /// setting that set it.
    pub fn resolve(&self) -> Result<Resolved, Error> {
        let mut s = Scenario::load(&self.scenario)?;
        s.apply(&Overrides {
            robots: self.robots,
            obstacles: self.obstacles,
            steps: self.steps,
        })?;
        // An [encounter] draws its flocks for the seed.
        s.resolve(self.seed)
            .map_err(|source| Error::ScenarioFaults {
                scenario: self.scenario.clone(),
                source,
            })?;
        for f in &FAULT_FIELDS {
            if let Some(v) = (f.get)(&self.faults) {
                *(f.target)(&mut s.faults) = v;
            }
        }
        let robots = s.robots();
        s.faults.validate(robots).map_err(|e| {
            let field = e.field();
            match FAULT_FIELDS
                .iter()
                .find(|f| f.field == field && (f.get)(&self.faults).is_some())
            {
                Some(f) => Error::Setting {
                    setting: Setting::Fault(f.name),
                    source: Box::new(e),
                },
                None => Error::ScenarioFaults {
                    scenario: self.scenario.clone(),
                    source: e,
                },
            }
        })?;
        Ok(Resolved {
            spec: self.clone(),
            scenario: s,
            seed: self.seed,
            policy: self.policy.clone(),
        })
    }

    /// The fingerprint of the resolved run (see [`Resolved::config_hash`]).
    pub fn config_hash(&self) -> Result<u32, Error> {
        Ok(self.resolve()?.config_hash())
    }
}

impl Resolved {
    /// FNV-1a 32 over the canonical form of everything that determines the trajectory: the
    /// resolved scenario's JSON (field order fixed by the types, floats in shortest
    /// round-trip form, the file name left out), the seed and the policy
    /// ([`murmur_runtime::fingerprint::config_hash`]).
    pub fn config_hash(&self) -> u32 {
        config_hash(&self.scenario, self.seed, &self.policy)
    }

    pub fn robots(&self) -> usize {
        self.scenario.robots()
    }

    /// Refuse to write `out` (given as `setting`) when it is one of the run's input files,
    /// the scenario TOML or the policy's weights: a run never overwrites its own input.
    pub fn check_output(&self, setting: Setting, out: &Path) -> Result<(), Error> {
        for (what, input) in [("scenario", &self.spec.scenario), ("policy", &self.policy)] {
            if same_file(out, Path::new(input)) {
                return Err(Error::setting(
                    setting,
                    format!(
                        "{} is the run's {what} file ({input}); it would be overwritten",
                        out.display()
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// [`Resolved::config_hash`] of a scenario, seed and policy (the runtime's: the fingerprint
/// that worlds, agents and recordings compare).
pub use murmur_runtime::fingerprint::config_hash;

/// How the world steps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// The world waits for every command of a step before it integrates (deterministic).
    #[default]
    Lockstep,
    /// Hardware-in-the-loop stand-in: the world runs at `rate_hz` on its own clock, agents
    /// decide at `control_hz` on theirs, the world holds the last command and brakes a robot
    /// whose command is older than `max_command_age` control periods.
    Realtime,
}

impl From<Mode> for murmur_runtime::kind::RunMode {
    fn from(m: Mode) -> Self {
        match m {
            Mode::Lockstep => murmur_runtime::kind::RunMode::Lockstep,
            Mode::Realtime => murmur_runtime::kind::RunMode::Realtime,
        }
    }
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Lockstep => "lockstep",
            Mode::Realtime => "realtime",
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_config_hash_is_of_the_resolved_scenario_not_of_how_it_was_given() {
        let spec = RunSpec::new("paper-grid").robots(8).steps(100).seed(3);
        let h = spec.config_hash().unwrap();
        // The same scenario from a file elsewhere: the same hash.
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../scenarios/paper-grid.toml"
        ))
        .unwrap();
        let path = tempfile::Builder::new()
            .suffix(".toml")
            .tempfile()
            .unwrap()
            .into_temp_path();
        std::fs::write(&path, &text).unwrap();
        let mut from_file = spec.clone();
        from_file.scenario = path.to_string_lossy().into_owned();
        assert_eq!(from_file.config_hash().unwrap(), h);
        // An edited file, another seed, a fault: another hash.
        std::fs::write(&path, text.replace("speed_max = 0.0", "speed_max = 0.1")).unwrap();
        assert_ne!(from_file.config_hash().unwrap(), h);
        assert_ne!(spec.clone().seed(4).config_hash().unwrap(), h);
        let mut faulty = spec.clone();
        faulty.faults.drop = Some(0.1);
        assert_ne!(faulty.config_hash().unwrap(), h);
    }

    #[test]
    fn a_bad_fault_override_names_its_setting() {
        let mut spec = RunSpec::new("paper-grid");
        spec.faults.latency_ms = Some(-1.0);
        let e = spec.resolve().unwrap_err();
        assert!(
            matches!(
                e,
                Error::Setting {
                    setting: Setting::Fault("latency-ms"),
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().starts_with("--latency-ms"), "{e}");
    }
}
