//! The value function of the PPO family: one critic network shared by every robot (`ppo`, and
//! `mappo` whose network also reads the global state), or independent copies, one per robot
//! (`ippo`: robot i is valued by copy i mod `copies`, and only its own samples train it).
//!
//! With one copy this is exactly the network; with several, a batch is split by copy, each
//! part runs through its copy's parameters, and values and gradients land back in place.

use super::config::{Algorithm, TrainConfig};
use crate::nn::io::{load_params, save_params, FileLayout, Meta};
use crate::nn::param::ParamLayout;
use crate::nn::{
    load_critic, save_critic, Batch, CriticCache, CriticConfig, CriticNet, FeatureScales, MixerNet,
    Real,
};
use std::path::Path;

/// The second network of a run, trained next to the actor: the PPO family's value function
/// or QMIX's mixing network. Its parameters are `TrainState::critic_params`.
#[derive(Clone, Debug, PartialEq)]
pub enum Critic {
    Value(ValueFn),
    Mixer(MixerNet),
}

impl Critic {
    pub fn new(config: &TrainConfig) -> Result<Self, crate::Error> {
        Ok(match config.algorithm {
            Algorithm::Qmix => Critic::Mixer(MixerNet::new(&config.qmix.mixer)?),
            _ => Critic::Value(ValueFn::new(&config.critic, config.critic_copies())?),
        })
    }

    pub fn n_params(&self) -> usize {
        match self {
            Critic::Value(v) => v.n_params(),
            Critic::Mixer(m) => m.n_params(),
        }
    }

    pub fn layout(&self) -> ParamLayout {
        match self {
            Critic::Value(v) => v.layout(),
            Critic::Mixer(m) => m.layout.clone(),
        }
    }

    pub fn init(&self, seed: u64) -> Vec<f32> {
        match self {
            Critic::Value(v) => v.init(seed),
            Critic::Mixer(m) => m.init(seed),
        }
    }

    /// Its weights file in a run directory or checkpoint.
    pub fn file_name(&self) -> &'static str {
        match self {
            Critic::Value(_) => "critic.safetensors",
            Critic::Mixer(_) => "mixer.safetensors",
        }
    }

    pub fn save(
        &self,
        path: &Path,
        params: &[f32],
        scales: &FeatureScales,
        meta: &Meta,
    ) -> Result<(), crate::Error> {
        match self {
            Critic::Value(v) => save_critic(path, &v.net, v.copies, params, scales, meta),
            Critic::Mixer(m) => save_params(path, "mixer", &m.layout, params, scales, meta),
        }
        .map_err(crate::Error::from)
    }

    /// Load its parameters from `path`, which must hold a network of exactly this shape,
    /// with the feature scales `scales`; also the observation layout the file was written in.
    pub fn load(
        &self,
        path: &Path,
        scales: &FeatureScales,
    ) -> Result<(Vec<f32>, FileLayout), crate::Error> {
        let (params, got_scales, layout) = match self {
            Critic::Value(v) => {
                let k = load_critic(path)?;
                if k.net.cfg != v.net.cfg || k.copies != v.copies {
                    return Err(crate::error::invalid!(
                        "`{}`: critic shape {:?} × {} differs from the config's {:?} × {}",
                        path.display(),
                        k.net.cfg,
                        k.copies,
                        v.net.cfg,
                        v.copies
                    ));
                }
                (k.params, k.scales, k.file_layout)
            }
            Critic::Mixer(m) => {
                let (p, sc) = load_params(path, "mixer", &m.layout)?;
                (p, sc, FileLayout::V2)
            }
        };
        if got_scales.of_world() != scales.of_world() {
            return Err(crate::error::invalid!(
                "`{}`: feature scales {got_scales:?} differ from this scenario's {scales:?}",
                path.display()
            ));
        }
        Ok((params, layout))
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct ValueFn {
    pub net: CriticNet,
    /// Independent parameter sets (1: shared).
    pub copies: usize,
}

/// Buffers of [`ValueFn::forward`] / [`ValueFn::backward`].
#[derive(Clone, Debug, Default)]
pub struct ValueScratch<T> {
    cache: CriticCache<T>,
    /// Per copy: its samples' sub-batch, their indices in the batch, its cache.
    parts: Vec<(Batch<T>, Vec<usize>, CriticCache<T>)>,
    values: Vec<T>,
    dv: Vec<T>,
}

impl ValueFn {
    pub fn new(cfg: &CriticConfig, copies: usize) -> Result<Self, crate::Error> {
        if !(1..=crate::nn::io::MAX_COPIES).contains(&copies) {
            return Err(crate::error::invalid!(
                "critics must be in 1..={}, got {copies}",
                crate::nn::io::MAX_COPIES
            ));
        }
        if copies > 1 && cfg.state_embed.is_some() {
            return Err(
                "per-robot critics value local observations (no critic.state_embed)".into(),
            );
        }
        Ok(Self {
            net: CriticNet::new(cfg)?,
            copies,
        })
    }

    pub fn n_params(&self) -> usize {
        self.net.n_params() * self.copies
    }

    /// The named tensors of all copies.
    pub fn layout(&self) -> ParamLayout {
        self.net.layout.repeated(self.copies)
    }

    /// Initial parameters: the network's from `seed` for one copy, copy k's from
    /// `mix(seed, k)` for several.
    pub fn init(&self, seed: u64) -> Vec<f32> {
        if self.copies == 1 {
            return self.net.init(seed);
        }
        (0..self.copies as u64)
            .flat_map(|k| self.net.init(super::mix(seed, k)))
            .collect()
    }

    /// The parameter range of copy `k`.
    fn range(&self, k: usize) -> std::ops::Range<usize> {
        let n = self.net.n_params();
        k * n..(k + 1) * n
    }

    /// V of every sample of `batch`; sample b belongs to robot `robots[b]`.
    pub fn forward<'s, T: Real>(
        &self,
        p: &[T],
        batch: &Batch<T>,
        robots: &[u32],
        s: &'s mut ValueScratch<T>,
    ) -> &'s [T] {
        if self.copies == 1 {
            self.net.forward(p, batch, &mut s.cache);
            return s.cache.values();
        }
        debug_assert_eq!(robots.len(), batch.len());
        assert!(batch.states.is_empty(), "per-robot critics are local");
        s.parts.resize_with(self.copies, Default::default);
        for (sub, members, _) in &mut s.parts {
            sub.clear();
            members.clear();
        }
        for (b, &r) in robots.iter().enumerate() {
            let (sub, members, _) = &mut s.parts[r as usize % self.copies];
            for m in batch.offsets[b] as usize..batch.offsets[b + 1] as usize {
                sub.push_neighbor(
                    &batch.nbr[m * crate::nn::N_NBR..(m + 1) * crate::nn::N_NBR],
                    None,
                );
            }
            sub.end_sample(&batch.own[b * crate::nn::N_OWN..(b + 1) * crate::nn::N_OWN]);
            members.push(b);
        }
        s.values.clear();
        s.values.resize(batch.len(), T::ZERO);
        for (k, (sub, members, cache)) in s.parts.iter_mut().enumerate() {
            if members.is_empty() {
                continue;
            }
            self.net.forward(&p[self.range(k)], sub, cache);
            for (&b, &v) in members.iter().zip(cache.values()) {
                s.values[b] = v;
            }
        }
        &s.values
    }

    /// Accumulate dL/dθ into `g` given dL/dV (per sample) after [`Self::forward`].
    pub fn backward<T: Real>(
        &self,
        p: &[T],
        batch: &Batch<T>,
        s: &mut ValueScratch<T>,
        dv: &[T],
        g: &mut [T],
    ) {
        if self.copies == 1 {
            self.net.backward(p, batch, &mut s.cache, dv, g);
            return;
        }
        for (k, (sub, members, cache)) in s.parts.iter_mut().enumerate() {
            if members.is_empty() {
                continue;
            }
            s.dv.clear();
            s.dv.extend(members.iter().map(|&b| dv[b]));
            let r = self.range(k);
            self.net
                .backward(&p[r.clone()], sub, cache, &s.dv, &mut g[r]);
        }
    }

    /// Rescale every copy's output layer from normaliser `old` to `new` so that
    /// μ_new + σ_new V'_norm = μ_old + σ_old V_norm for every input (PopArt).
    pub fn popart_rescale(&self, params: &mut [f32], old: (f64, f64), new: (f64, f64)) {
        let l = self.net.out_layer();
        let r = old.1 / new.1;
        for k in 0..self.copies {
            let p = &mut params[self.range(k)];
            for w in &mut p[l.w.clone()] {
                *w = (*w as f64 * r) as f32;
            }
            for b in &mut p[l.b.clone()] {
                *b = ((old.1 * *b as f64 + old.0 - new.0) / new.1) as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testutil::{assert_grad_close, fd_grad, rand_vec};
    use crate::nn::{N_NBR, N_OWN};

    fn cfg() -> CriticConfig {
        CriticConfig {
            nbr_embed: 3,
            own_embed: 4,
            hidden: vec![5],
            state_embed: None,
        }
    }

    fn batch() -> Batch<f64> {
        let mut b = Batch::default();
        for (k, n) in [2usize, 0, 1, 3, 2].into_iter().enumerate() {
            for j in 0..n {
                b.push_neighbor(&rand_vec(N_NBR, 10 * k as u64 + j as u64), None);
            }
            b.end_sample(&rand_vec(N_OWN, 100 + k as u64));
        }
        b
    }

    #[test]
    fn each_robot_is_valued_by_its_own_copy_and_only_trains_it() {
        let v = ValueFn::new(&cfg(), 3).unwrap();
        let p: Vec<f64> = rand_vec(v.n_params(), 5);
        let b = batch();
        // Robots 4, 0, 2, 7 (copy 1), 3 (copy 0): copy 1 values samples 0 and 3.
        let robots = [4u32, 0, 2, 7, 3];
        let mut s = ValueScratch::default();
        let values = v.forward(&p, &b, &robots, &mut s).to_vec();
        for (bi, &r) in robots.iter().enumerate() {
            let mut one = Batch::default();
            for m in b.offsets[bi] as usize..b.offsets[bi + 1] as usize {
                one.push_neighbor(&b.nbr[m * N_NBR..(m + 1) * N_NBR], None);
            }
            one.end_sample(&b.own[bi * N_OWN..(bi + 1) * N_OWN]);
            let mut c = CriticCache::default();
            v.net.forward(&p[v.range(r as usize % 3)], &one, &mut c);
            assert!((c.values()[0] - values[bi]).abs() < 1e-12);
        }
        // Gradients: finite differences, and copy 2 (robot 2 only) gets robot 2's alone.
        let w = rand_vec(5, 6);
        let loss = |q: &[f64]| {
            let mut s = ValueScratch::default();
            let vals = v.forward(q, &b, &robots, &mut s);
            vals.iter().zip(&w).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut g = vec![0.0; v.n_params()];
        v.forward(&p, &b, &robots, &mut s);
        v.backward(&p, &b, &mut s, &w, &mut g);
        assert_grad_close("per-robot critics", &g, &fd_grad(&p, loss));
        let mut only2 = vec![0.0; v.n_params()];
        let w2: Vec<f64> = (0..5).map(|k| if k == 2 { w[2] } else { 0.0 }).collect();
        v.forward(&p, &b, &robots, &mut s);
        v.backward(&p, &b, &mut s, &w2, &mut only2);
        assert_eq!(&only2[v.range(2)], &g[v.range(2)]);
        // One copy is the network itself.
        let one = ValueFn::new(&cfg(), 1).unwrap();
        assert_eq!(one.init(9), one.net.init(9));
        assert!(ValueFn::new(&cfg(), 0).is_err());
    }

    #[test]
    fn popart_preserves_every_copys_outputs() {
        let v = ValueFn::new(&cfg(), 2).unwrap();
        let mut p = v.init(1);
        let b: Batch<f32> = batch().cast();
        let robots = [0u32, 1, 0, 1, 1];
        let mut s = ValueScratch::default();
        let (old, new) = ((100.0, 2.0), (97.0, 5.0));
        let before: Vec<f64> = v
            .forward(&p, &b, &robots, &mut s)
            .iter()
            .map(|&x| old.0 + old.1 * x as f64)
            .collect();
        v.popart_rescale(&mut p, old, new);
        for (k, &x) in v.forward(&p, &b, &robots, &mut s).iter().enumerate() {
            assert!((new.0 + new.1 * x as f64 - before[k]).abs() < 1e-4);
        }
    }
}
