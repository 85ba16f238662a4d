//! Policies by name: the built-in controllers, the shipped learned weights, and weights
//! files; [`make`] builds one robot's instance.

use crate::learned::{ActionSelection, LearnedPolicy, SELECTION_SEPARATOR};
use crate::nn::{load_actor, load_actor_bytes, ActorInference, LoadedActor, PackedStore};
use crate::policy::Policy;
use crate::shield::{self, Shielded, SHIELD_SUFFIX};
use murmur_world::WorldParams;
use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex, OnceLock};

/// Names accepted by [`make`] (besides a path to a `.safetensors` weights file).
pub const POLICY_NAMES: [&str; 7] = [
    "olfati-saber",
    "vasarhelyi",
    "cfdc",
    "hpfc",
    "dmpc",
    "ppo-aa",
    "ppo",
];

/// The policy `run` and `launch` use without `--policy`.
pub const DEFAULT_POLICY: &str = "ppo-aa";

/// Learned weights shipped in the repository (`policies/weights/`), embedded in the binary.
const SHIPPED: [(&str, &[u8]); 2] = [
    ("ppo-aa", include_bytes!("../weights/ppo-aa.safetensors")),
    // The ablation: the same network without the action-attention keys.
    ("ppo", include_bytes!("../weights/ppo.safetensors")),
];

/// Weights are parsed once per process and shared by every robot's policy.
fn shared_weights(
    key: &str,
    load: impl FnOnce() -> Result<Arc<ActorInference>, crate::Error>,
) -> Result<Arc<ActorInference>, crate::Error> {
    static CACHE: OnceLock<Mutex<HashMap<String, Arc<ActorInference>>>> = OnceLock::new();
    let mut cache = CACHE
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|p| p.into_inner());
    if let Some(w) = cache.get(key) {
        return Ok(w.clone());
    }
    let w = load()?;
    cache.insert(key.to_string(), w.clone());
    Ok(w)
}

/// Where a process keeps the prepared weights of the learned policies it builds: given the
/// packed floats ([`ActorInference::packed`]), memory holding the same floats that other
/// processes share (an agent process: a read-only segment every agent of its run maps).
pub type WeightsHome<'a> =
    &'a dyn Fn(&[f32]) -> Result<PackedStore, Box<dyn std::error::Error + Send + Sync>>;

/// Build one robot's policy by name. A learned policy (`ppo-aa`, `ppo`, or a path to a weights
/// file) picks its most probable action (deterministic evaluation), or, after
/// [`SELECTION_SEPARATOR`], the [`ActionSelection`] its suffix names (`ppo-aa@sample`,
/// `ppo-aa@mean:0.15`; see [`ActionSelection::split_name`]). Any name followed by
/// [`SHIELD_SUFFIX`] (`ppo-aa+shield`, `hpfc+shield`) is that policy under the safety filter
/// of [`crate::shield`].
pub fn make(name: &str, params: &WorldParams) -> Result<Box<dyn Policy>, crate::Error> {
    make_with(name, params, None)
}

/// [`make`], a learned policy's weights kept in `home` (same decisions, bit for bit).
pub fn make_with(
    name: &str,
    params: &WorldParams,
    home: Option<WeightsHome>,
) -> Result<Box<dyn Policy>, crate::Error> {
    if let Some(inner) = shield::inner_name(name) {
        if shield::inner_name(inner).is_some() {
            return Err(crate::Error::UnknownPolicy {
                name: name.to_string(),
                known: known_names(),
            });
        }
        return Ok(Box::new(Shielded::new(
            make_with(inner, params, home)?,
            params,
        )));
    }
    let full = name;
    let (name, selection) = ActionSelection::split_name(name)?;
    if selection.is_some() && is_controller(name) {
        return Err(crate::Error::Invalid(format!(
            "policy `{}`: {name} decides a command, not a distribution to choose an action \
from; only learned policies (ppo-aa, ppo, a .safetensors file) take `{SELECTION_SEPARATOR}…`",
            crate::error::short(full)
        )));
    }
    let learned = |w: Arc<ActorInference>| -> Result<Box<dyn Policy>, crate::Error> {
        let w = match home {
            Some(home) => {
                Arc::new(w.on_store(home(w.packed()).map_err(crate::Error::WeightsHome)?)?)
            }
            None => w,
        };
        Ok(Box::new(LearnedPolicy::new(
            w,
            selection.unwrap_or(ActionSelection::Greedy),
        )))
    };
    match name {
        "olfati-saber" => Ok(Box::new(crate::OlfatiSaber::new(params))),
        "vasarhelyi" => Ok(Box::new(crate::Vasarhelyi::new(params))),
        "cfdc" => Ok(Box::new(crate::Cfdc::new(params))),
        "hpfc" => Ok(Box::new(crate::Hpfc::new(params))),
        "dmpc" => Ok(Box::new(crate::Dmpc::new(params))),
        path if path.ends_with(".safetensors") => learned(shared_weights(path, || {
            LearnedPolicy::load_shared(Path::new(path))
        })?),
        other => learned(
            shared_weights(other, || {
                let l = learned_actor(other)?;
                Ok(Arc::new(ActorInference::new(&l.net, &l.params, l.scales)))
            })
            .map_err(|e| match e {
                // Here, unlike where a teacher is named, any policy may take the shield.
                crate::Error::UnknownPolicy { .. } => crate::Error::UnknownPolicy {
                    name: full.to_string(),
                    known: known_names(),
                },
                e => e,
            })?,
        ),
    }
}

/// A learned actor by name: a shipped policy's (`ppo-aa`, `ppo`; embedded) or a
/// `.safetensors` actor file's (what training's `teacher` names).
pub fn learned_actor(name: &str) -> Result<LoadedActor, crate::Error> {
    if name.ends_with(".safetensors") {
        return Ok(load_actor(Path::new(name))?);
    }
    match SHIPPED.iter().find(|(n, _)| *n == name) {
        Some((n, bytes)) => Ok(load_actor_bytes(
            Path::new(&format!("policies/weights/{n}.safetensors")),
            bytes,
        )?),
        None => Err(crate::Error::UnknownPolicy {
            name: name.to_string(),
            known: POLICY_NAMES.join(", "),
        }),
    }
}

/// A built-in controller (it decides a command, no distribution to choose from).
fn is_controller(name: &str) -> bool {
    POLICY_NAMES.contains(&name) && !SHIPPED.iter().any(|(n, _)| *n == name)
}

/// What an unknown policy name is told it could have been.
fn known_names() -> String {
    format!(
        "{}, any of them followed by `{SHIELD_SUFFIX}`, a learned one's action selection before \
that (`ppo-aa{SELECTION_SEPARATOR}mean:0.15`)",
        POLICY_NAMES.join(", ")
    )
}
