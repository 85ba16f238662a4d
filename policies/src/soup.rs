//! Weight averaging of actors: [`average_actors`] (`murmur average`).
//!
//! Measured, on validation seeds, as a way to damp the swings between neighbouring
//! checkpoints: the means of phase 10's batches 1960+1980, 1940-2000 (4) and 1900-2040 (8)
//! scored crossing success 0.80, 0.78 and 0.71 against 1980's own 0.85; soups of fine-tunes of
//! stage 18's 960 lay between their ingredients on the paper grid (README, *Stages 25–31*).

use crate::nn::features::FeatureScales;
use crate::nn::io::{LoadedActor, Meta};
use crate::nn::net::ActorNet;

/// The uniform average of actors of one network and one observation scaling, parameter by
/// parameter (a "model soup", Wortsman et al. 2022: checkpoints fine-tuned from one parent
/// average into one network that is often better than each). `names` label the actors in
/// errors. The result's metadata is that of the actor with the most `trained_world_steps`
/// (its training counters), plus `averaged_from`: the names, `;`-separated.
pub fn average_actors(
    actors: &[(String, LoadedActor)],
) -> Result<(ActorNet, Vec<f32>, FeatureScales, Meta), crate::Error> {
    let ((first_name, first), rest) = actors
        .split_first()
        .ok_or_else(|| crate::Error::from("nothing to average"))?;
    for (name, a) in rest {
        if a.net.cfg != first.net.cfg {
            return Err(crate::error::invalid!(
                "`{name}` is another network than `{first_name}` ({:?} vs {:?})",
                a.net.cfg,
                first.net.cfg
            ));
        }
        if a.scales != first.scales {
            return Err(crate::error::invalid!(
                "`{name}` scales its observations otherwise than `{first_name}` ({:?} vs {:?})",
                a.scales,
                first.scales
            ));
        }
    }
    let mut sum = vec![0.0f64; first.params.len()];
    for (_, a) in actors {
        for (s, &p) in sum.iter_mut().zip(&a.params) {
            *s += p as f64;
        }
    }
    let n = actors.len() as f64;
    let params = sum.iter().map(|&s| (s / n) as f32).collect();
    let steps = |a: &LoadedActor| {
        a.metadata
            .get("trained_world_steps")
            .and_then(|s| s.parse::<u64>().ok())
            .unwrap_or(0)
    };
    let longest = actors
        .iter()
        .map(|(_, a)| a)
        .max_by_key(|a| steps(a))
        .expect("not empty");
    let mut meta = longest.metadata.clone();
    meta.remove("checksum");
    let names: Vec<&str> = actors.iter().map(|(n, _)| n.as_str()).collect();
    meta.insert("averaged_from".into(), names.join(";"));
    Ok((first.net.clone(), params, first.scales, meta))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::io::FileLayout;
    use crate::nn::net::ActorConfig;
    use murmur_world::WorldParams;

    use crate::nn::testutil::small_actor_cfg as small_cfg;

    #[test]
    fn an_average_is_the_mean_of_each_parameter_and_refuses_another_network() {
        let scales = FeatureScales::from_params(&WorldParams::default());
        let net = ActorNet::new(&small_cfg()).unwrap();
        let actor = |seed: u64, steps: &str| {
            let mut metadata = Meta::new();
            metadata.insert("trained_world_steps".into(), steps.into());
            LoadedActor {
                net: net.clone(),
                params: net.init(seed),
                scales,
                file_layout: FileLayout::V2,
                metadata,
            }
        };
        let (a, b) = (actor(1, "10"), actor(2, "30"));
        let (n, p, s, meta) =
            average_actors(&[("a".into(), a.clone()), ("b".into(), b.clone())]).unwrap();
        assert_eq!((n, s), (net.clone(), scales));
        for ((&m, &x), &y) in p.iter().zip(&a.params).zip(&b.params) {
            assert_eq!(m, ((x as f64 + y as f64) / 2.0) as f32);
        }
        assert_ne!(p, a.params);
        assert_eq!(meta["averaged_from"], "a;b");
        assert_eq!(
            meta["trained_world_steps"], "30",
            "the longest-trained one's counters"
        );
        // One actor averages to itself; an actor with other sizes or scales is refused by name.
        let (_, same, _, _) = average_actors(&[("a".into(), a.clone())]).unwrap();
        assert_eq!(same, a.params);
        let wide = ActorNet::new(&ActorConfig {
            hidden: vec![10],
            ..small_cfg()
        })
        .unwrap();
        let mut other = actor(3, "1");
        other.params = wide.init(3);
        other.net = wide;
        let e = average_actors(&[("a".into(), a.clone()), ("w".into(), other)])
            .unwrap_err()
            .to_string();
        assert!(e.contains("`w` is another network than `a`"), "{e}");
        let mut rescaled = actor(4, "1");
        rescaled.scales.pos *= 2.0;
        let e = average_actors(&[("a".into(), a), ("r".into(), rescaled)])
            .unwrap_err()
            .to_string();
        assert!(e.contains("`r` scales its observations"), "{e}");
        assert!(average_actors(&[]).is_err());
    }
}
