//! The actor (action-attention policy, §IV-C) and the critic (§IV-D), batched forward and
//! backward.
//!
//! Actor, for a robot i with own features x_i ([`N_OWN`]) and neighbours j with features
//! o_ij ([`N_NBR`]) and last distributions A_j:
//!
//! ```text
//!   e_j  = ReLU(W_n o_ij + b_n)                      nbr_embed      (default 64)
//!   c_i  = Attention(e_j, A_j)                       value_dim      (default 64; see attention.rs)
//!   e_i  = ReLU(W_s x_i + b_s)                       own_embed      (default 64)
//!   z_i  = MLP([e_i, c_i])  (ReLU hidden layers)     hidden         (default 128, 128) → 130
//!   π_i  = softmax(z_i)                              (log-softmax is computed)
//! ```
//!
//! The `ppo` variant is the same network with mean pooling (no query layer, keys unused).
//!
//! Critic (value of the local observation only; no global state, DTDE): its own encoders,
//! neighbours mean-pooled:
//!
//! ```text
//!   m_i = mean_j ReLU(W_cn o_ij + b_cn)  (0 without neighbours)   nbr_embed (default 32)
//!   h_i = ReLU(W_cs x_i + b_cs)                                   own_embed (default 64)
//!   V_i = MLP([h_i, m_i]) → 1                                     hidden    (default 128, 128)
//! ```
//!
//! The centralized critic (`mappo`, `state_embed` set) values the global state as well, seen
//! from robot i (the agent-specific global state of Yu et al. 2022): the own features x_j of
//! every robot j of the step — its offset from the flock target, velocity, the target's
//! velocity, `stopped`, its 32 LiDAR sectors (together a sampling of the obstacle field
//! around the flock) and its other-flock slots — through a permutation-invariant set encoder
//! ([`SetPool`]), so that one network serves 10 robots and 50:
//!
//! ```text
//!   G   = [mean_j ReLU(W_g x_j + b_g), max_j ReLU(W_g x_j + b_g)]  2 · state_embed
//!   V_i = MLP([h_i, m_i, G]) → 1
//! ```
//!
//! Samples are packed: a [`Batch`] holds each sample's own features, and only the real
//! neighbours of all samples back to back, with an offset per sample (no padding).

use super::attention::{Attention, AttentionCache, Pooling};
use super::features::{N_NBR, N_OWN};
use super::linear::Linear;
use super::mlp::{Mlp, MlpCache};
use super::param::ParamLayout;
use super::real::{resize, Real};
use super::relu;
use super::set::{SetPool, SetPoolCache};
use super::softmax::{log_softmax_rows, log_softmax_rows_backward};
use murmur_world::N_ACTIONS;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Which policy network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Variant {
    /// PPO with action attention (the paper's PPO-AA).
    #[serde(rename = "ppo-aa")]
    PpoAa,
    /// PPO without action keys (the ablation): mean-pooled neighbour values.
    #[serde(rename = "ppo")]
    Ppo,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::PpoAa => "ppo-aa",
            Variant::Ppo => "ppo",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "ppo-aa" => Some(Variant::PpoAa),
            "ppo" => Some(Variant::Ppo),
            _ => None,
        }
    }
    pub fn pooling(self) -> Pooling {
        match self {
            Variant::PpoAa => Pooling::Action,
            Variant::Ppo => Pooling::Mean,
        }
    }
}

/// Actor sizes. The paper gives none; these defaults are ours.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActorConfig {
    pub variant: Variant,
    /// Width of e_j.
    pub nbr_embed: usize,
    /// Width of l_j and c_i.
    pub value_dim: usize,
    /// Width of e_i.
    pub own_embed: usize,
    /// Hidden layers of the head MLP.
    pub hidden: Vec<usize>,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            variant: Variant::PpoAa,
            nbr_embed: 64,
            value_dim: 64,
            own_embed: 64,
            hidden: vec![128, 128],
        }
    }
}

/// Critic sizes (ours; the paper gives none).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CriticConfig {
    pub nbr_embed: usize,
    pub own_embed: usize,
    pub hidden: Vec<usize>,
    /// Width of the global-state set encoder (`mappo`'s centralized critic); None: the
    /// critic values the local observation only (DTDE).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub state_embed: Option<usize>,
}

impl Default for CriticConfig {
    fn default() -> Self {
        Self {
            nbr_embed: 32,
            own_embed: 64,
            hidden: vec![128, 128],
            state_embed: None,
        }
    }
}

/// Largest width any layer may have (guards configs and weights files).
pub const MAX_WIDTH: usize = 4096;
/// Most hidden layers a head may have.
pub const MAX_DEPTH: usize = 8;

fn check_width(name: &str, v: usize) -> Result<(), crate::Error> {
    if v == 0 || v > MAX_WIDTH {
        Err(crate::error::invalid!(
            "{name} must be in 1..={MAX_WIDTH}, got {v}"
        ))
    } else {
        Ok(())
    }
}

fn check_hidden(name: &str, h: &[usize]) -> Result<(), crate::Error> {
    if h.len() > MAX_DEPTH {
        return Err(crate::error::invalid!(
            "{name} has {} layers, at most {MAX_DEPTH} allowed",
            h.len()
        ));
    }
    for &w in h {
        check_width(name, w)?;
    }
    Ok(())
}

impl ActorConfig {
    pub fn validate(&self) -> Result<(), crate::Error> {
        check_width("actor.nbr_embed", self.nbr_embed)?;
        check_width("actor.value_dim", self.value_dim)?;
        check_width("actor.own_embed", self.own_embed)?;
        check_hidden("actor.hidden", &self.hidden)
    }
}

impl CriticConfig {
    pub fn validate(&self) -> Result<(), crate::Error> {
        check_width("critic.nbr_embed", self.nbr_embed)?;
        check_width("critic.own_embed", self.own_embed)?;
        if let Some(w) = self.state_embed {
            check_width("critic.state_embed", w)?;
        }
        check_hidden("critic.hidden", &self.hidden)
    }
}

/// A packed batch of observations.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch<T> {
    /// B × [`N_OWN`].
    pub own: Vec<T>,
    /// M × [`N_NBR`], the neighbours of all samples back to back.
    pub nbr: Vec<T>,
    /// M × 130, neighbour j's previous distribution A_j (empty where unused: critic, ppo).
    pub keys: Vec<T>,
    /// B + 1 offsets into the neighbour rows; sample b has rows offsets[b]..offsets[b+1].
    pub offsets: Vec<u32>,
    /// Global states (the centralized critic's input only; empty otherwise): every robot's
    /// own features at one step, rows × [`N_OWN`], one group per distinct state.
    pub states: Vec<T>,
    /// Groups + 1 offsets into the state rows.
    pub state_offsets: Vec<u32>,
    /// Per sample: its state group (empty when there are no states).
    pub state_of: Vec<u32>,
}

impl<T: Real> Default for Batch<T> {
    fn default() -> Self {
        Self {
            own: Vec::new(),
            nbr: Vec::new(),
            keys: Vec::new(),
            offsets: vec![0],
            states: Vec::new(),
            state_offsets: vec![0],
            state_of: Vec::new(),
        }
    }
}

impl<T: Real> Batch<T> {
    pub fn len(&self) -> usize {
        self.offsets.len() - 1
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Total neighbour rows.
    pub fn neighbors(&self) -> usize {
        *self.offsets.last().expect("offsets never empty") as usize
    }
    pub fn clear(&mut self) {
        self.own.clear();
        self.nbr.clear();
        self.keys.clear();
        self.offsets.clear();
        self.offsets.push(0);
        self.states.clear();
        self.state_offsets.clear();
        self.state_offsets.push(0);
        self.state_of.clear();
    }
    /// Number of state groups.
    pub fn state_groups(&self) -> usize {
        self.state_offsets.len() - 1
    }
    /// Add a global state (rows × [`N_OWN`]) and return its group index.
    pub fn push_state(&mut self, rows: &[T]) -> u32 {
        debug_assert_eq!(rows.len() % N_OWN, 0);
        self.states.extend_from_slice(rows);
        self.state_offsets.push((self.states.len() / N_OWN) as u32);
        (self.state_offsets.len() - 2) as u32
    }
    /// Append the neighbour rows of the sample being built (call before [`Self::end_sample`]).
    pub fn push_neighbor(&mut self, feat: &[T], key: Option<&[T]>) {
        debug_assert_eq!(feat.len(), N_NBR);
        self.nbr.extend_from_slice(feat);
        if let Some(k) = key {
            debug_assert_eq!(k.len(), N_ACTIONS);
            self.keys.extend_from_slice(k);
        }
    }
    /// Close the sample with its own features.
    pub fn end_sample(&mut self, own: &[T]) {
        debug_assert_eq!(own.len(), N_OWN);
        self.own.extend_from_slice(own);
        self.offsets.push((self.nbr.len() / N_NBR) as u32);
    }
    /// Append every sample of `other` (its keys only if `keys`; it must hold no states).
    pub fn append(&mut self, other: &Batch<T>, keys: bool) {
        debug_assert!(other.states.is_empty());
        let base = self.neighbors() as u32;
        self.own.extend_from_slice(&other.own);
        self.nbr.extend_from_slice(&other.nbr);
        if keys {
            self.keys.extend_from_slice(&other.keys);
        }
        self.offsets
            .extend(other.offsets[1..].iter().map(|&o| base + o));
    }

    /// The same batch in another scalar type.
    pub fn cast<U: Real>(&self) -> Batch<U> {
        Batch {
            own: super::real::cast(&self.own),
            nbr: super::real::cast(&self.nbr),
            keys: super::real::cast(&self.keys),
            offsets: self.offsets.clone(),
            states: super::real::cast(&self.states),
            state_offsets: self.state_offsets.clone(),
            state_of: self.state_of.clone(),
        }
    }
}

/// The policy network's architecture (parameters live in a separate flat vector).
#[derive(Clone, Debug, PartialEq)]
pub struct ActorNet {
    pub cfg: ActorConfig,
    pub layout: ParamLayout,
    pub nbr_embed: Linear,
    pub attn: Attention,
    pub own_embed: Linear,
    pub head: Mlp,
}

/// Forward intermediates and backward scratch of the actor.
#[derive(Clone, Debug, Default)]
pub struct ActorCache<T> {
    /// e_j, M × nbr_embed (post-ReLU).
    pub en: Vec<T>,
    pub attn: AttentionCache<T>,
    /// e_i, B × own_embed (post-ReLU).
    pub es: Vec<T>,
    /// [e_i, c_i], B × (own_embed + value_dim).
    pub z: Vec<T>,
    pub head: MlpCache<T>,
    /// log π, B × 130.
    pub logp: Vec<T>,
    dlogits: Vec<T>,
    dz: Vec<T>,
    des: Vec<T>,
    dc: Vec<T>,
    den: Vec<T>,
}

/// Concatenate, row by row, matrices `parts` of (values, width) into `out`.
pub(crate) fn concat_cols<T: Real>(parts: &[(&[T], usize)], rows: usize, out: &mut Vec<T>) {
    out.clear();
    out.reserve(rows * parts.iter().map(|p| p.1).sum::<usize>());
    for r in 0..rows {
        for &(m, w) in parts {
            out.extend_from_slice(&m[r * w..(r + 1) * w]);
        }
    }
}

/// Split the rows of `z` into column blocks, one per (output, width) of `parts`.
pub(crate) fn split_cols<T: Real>(z: &[T], parts: &mut [(&mut Vec<T>, usize)], rows: usize) {
    let total: usize = parts.iter().map(|p| p.1).sum();
    debug_assert_eq!(z.len(), rows * total);
    for (out, _) in parts.iter_mut() {
        out.clear();
    }
    for row in z.chunks_exact(total).take(rows) {
        let mut at = 0;
        for (out, w) in parts.iter_mut() {
            out.extend_from_slice(&row[at..at + *w]);
            at += *w;
        }
    }
}

impl ActorNet {
    pub fn new(cfg: &ActorConfig) -> Result<Self, crate::Error> {
        cfg.validate()?;
        let mut layout = ParamLayout::default();
        let nbr_embed = Linear::new(&mut layout, "nbr_embed", N_NBR, cfg.nbr_embed);
        let attn = Attention::new(
            &mut layout,
            "attn",
            cfg.variant.pooling(),
            cfg.nbr_embed,
            cfg.value_dim,
        );
        let own_embed = Linear::new(&mut layout, "own_embed", N_OWN, cfg.own_embed);
        let head = Mlp::new(
            &mut layout,
            "head",
            cfg.own_embed + cfg.value_dim,
            &cfg.hidden,
            N_ACTIONS,
        );
        Ok(Self {
            cfg: cfg.clone(),
            layout,
            nbr_embed,
            attn,
            own_embed,
            head,
        })
    }

    pub fn n_params(&self) -> usize {
        self.layout.len()
    }

    pub fn uses_keys(&self) -> bool {
        self.attn.pooling == Pooling::Action
    }

    /// Initial parameters from `seed` (PyTorch-default uniform; the output layer's weights
    /// × 0.01 and its bias 0, so the initial policy is nearly uniform).
    pub fn init(&self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut p = self.layout.zeros();
        self.nbr_embed.init(&mut p, 1.0, &mut rng);
        if let Some(q) = &self.attn.query {
            q.init(&mut p, 1.0, &mut rng);
        }
        self.attn.value.init(&mut p, 1.0, &mut rng);
        self.own_embed.init(&mut p, 1.0, &mut rng);
        self.head.init(&mut p, 0.01, &mut rng);
        p
    }

    /// log π for every sample of `batch` into `cache.logp` (B × 130).
    pub fn forward<T: Real>(&self, p: &[T], batch: &Batch<T>, cache: &mut ActorCache<T>) {
        let b = batch.len();
        let m = batch.neighbors();
        let keys: &[T] = if self.uses_keys() { &batch.keys } else { &[] };
        self.nbr_embed.forward(p, &batch.nbr, m, &mut cache.en);
        relu::forward(&mut cache.en);
        self.attn
            .forward(p, &cache.en, keys, &batch.offsets, &mut cache.attn);
        self.own_embed.forward(p, &batch.own, b, &mut cache.es);
        relu::forward(&mut cache.es);
        let (ws, wl) = (self.cfg.own_embed, self.cfg.value_dim);
        concat_cols(&[(&cache.es, ws), (&cache.attn.c, wl)], b, &mut cache.z);
        self.head.forward(p, &cache.z, b, &mut cache.head);
        resize(&mut cache.logp, b * N_ACTIONS);
        log_softmax_rows(cache.head.output(), N_ACTIONS, &mut cache.logp);
    }

    /// Accumulate dL/dθ into `g` given dL/dlogπ (B × 130) after [`Self::forward`].
    pub fn backward<T: Real>(
        &self,
        p: &[T],
        batch: &Batch<T>,
        cache: &mut ActorCache<T>,
        dlogp: &[T],
        g: &mut [T],
    ) {
        let mut dlogits = std::mem::take(&mut cache.dlogits);
        dlogits.clear();
        dlogits.extend_from_slice(dlogp);
        log_softmax_rows_backward(&cache.logp, N_ACTIONS, &mut dlogits);
        self.backward_logits(p, batch, cache, &dlogits, g);
        cache.dlogits = dlogits;
    }

    /// Accumulate dL/dθ into `g` given dL/dz for the logits z (B × 130, `cache.head`'s
    /// output) after [`Self::forward`]: QMIX reads the logits as Q-values.
    pub fn backward_logits<T: Real>(
        &self,
        p: &[T],
        batch: &Batch<T>,
        cache: &mut ActorCache<T>,
        dlogits: &[T],
        g: &mut [T],
    ) {
        let b = batch.len();
        let m = batch.neighbors();
        let keys: &[T] = if self.uses_keys() { &batch.keys } else { &[] };
        let ActorCache {
            en,
            attn,
            es,
            z,
            head,
            dz,
            des,
            dc,
            den,
            ..
        } = cache;
        self.head.backward(p, z, b, head, dlogits, g, Some(dz));
        let (ws, wl) = (self.cfg.own_embed, self.cfg.value_dim);
        split_cols(dz, &mut [(des, ws), (dc, wl)], b);
        relu::backward(es, des);
        self.own_embed.backward(p, &batch.own, des, b, g, None);
        self.attn
            .backward(p, en, keys, &batch.offsets, attn, dc, g, den);
        relu::backward(en, den);
        self.nbr_embed.backward(p, &batch.nbr, den, m, g, None);
    }
}

/// The value network's architecture.
#[derive(Clone, Debug, PartialEq)]
pub struct CriticNet {
    pub cfg: CriticConfig,
    pub layout: ParamLayout,
    pub nbr_embed: Linear,
    pub own_embed: Linear,
    /// The global-state encoder (`mappo`), if the config has `state_embed`.
    pub state: Option<SetPool>,
    pub head: Mlp,
}

/// Forward intermediates and backward scratch of the critic.
#[derive(Clone, Debug, Default)]
pub struct CriticCache<T> {
    pub en: Vec<T>,
    /// Mean-pooled neighbour embedding, B × nbr_embed.
    pub pooled: Vec<T>,
    pub es: Vec<T>,
    /// The global-state encoding per state group, and gathered per sample (B × 2 state_embed).
    pub set: SetPoolCache<T>,
    pub gs: Vec<T>,
    pub z: Vec<T>,
    pub head: MlpCache<T>,
    dz: Vec<T>,
    des: Vec<T>,
    dpool: Vec<T>,
    den: Vec<T>,
    dgs: Vec<T>,
    dset: Vec<T>,
}

impl<T: Real> CriticCache<T> {
    /// V for every sample (B).
    pub fn values(&self) -> &[T] {
        self.head.output()
    }
}

impl CriticNet {
    pub fn new(cfg: &CriticConfig) -> Result<Self, crate::Error> {
        cfg.validate()?;
        let mut layout = ParamLayout::default();
        let nbr_embed = Linear::new(&mut layout, "nbr_embed", N_NBR, cfg.nbr_embed);
        let own_embed = Linear::new(&mut layout, "own_embed", N_OWN, cfg.own_embed);
        let state = cfg
            .state_embed
            .map(|w| SetPool::new(&mut layout, "state_embed", N_OWN, w));
        let head = Mlp::new(
            &mut layout,
            "head",
            cfg.own_embed + cfg.nbr_embed + state.as_ref().map_or(0, |s| s.out_width()),
            &cfg.hidden,
            1,
        );
        Ok(Self {
            cfg: cfg.clone(),
            layout,
            nbr_embed,
            own_embed,
            state,
            head,
        })
    }

    pub fn n_params(&self) -> usize {
        self.layout.len()
    }

    /// Whether the critic reads the batch's global states (`mappo`).
    pub fn is_central(&self) -> bool {
        self.state.is_some()
    }

    /// Initial parameters from `seed` (PyTorch-default uniform).
    pub fn init(&self, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut p = self.layout.zeros();
        self.nbr_embed.init(&mut p, 1.0, &mut rng);
        self.own_embed.init(&mut p, 1.0, &mut rng);
        self.head.init(&mut p, 1.0, &mut rng);
        // Last, so a local critic draws exactly what it always drew.
        if let Some(s) = &self.state {
            s.init(&mut p, &mut rng);
        }
        p
    }

    /// The output layer (its weights and bias are rescaled when the value normaliser moves).
    pub fn out_layer(&self) -> &Linear {
        self.head.layers.last().expect("at least one layer")
    }

    fn widths(&self) -> (usize, usize, usize) {
        let ws = self.state.as_ref().map_or(0, |s| s.out_width());
        (self.cfg.own_embed, self.cfg.nbr_embed, ws)
    }

    /// V for every sample into `cache.values()`. Keys are not used; a central critic reads
    /// the batch's states (one group per sample, `batch.state_of`).
    pub fn forward<T: Real>(&self, p: &[T], batch: &Batch<T>, cache: &mut CriticCache<T>) {
        let b = batch.len();
        let m = batch.neighbors();
        let (wo, wn, wg) = self.widths();
        self.nbr_embed.forward(p, &batch.nbr, m, &mut cache.en);
        relu::forward(&mut cache.en);
        cache.pooled.clear();
        resize(&mut cache.pooled, b * wn);
        for (bi, w) in batch.offsets.windows(2).enumerate() {
            let (a, z) = (w[0] as usize, w[1] as usize);
            if a == z {
                continue;
            }
            let out = &mut cache.pooled[bi * wn..(bi + 1) * wn];
            for j in a..z {
                for (o, &e) in out.iter_mut().zip(&cache.en[j * wn..(j + 1) * wn]) {
                    *o += e;
                }
            }
            let inv = T::ONE / T::from_f64((z - a) as f64);
            out.iter_mut().for_each(|o| *o *= inv);
        }
        self.own_embed.forward(p, &batch.own, b, &mut cache.es);
        relu::forward(&mut cache.es);
        match &self.state {
            None => concat_cols(&[(&cache.es, wo), (&cache.pooled, wn)], b, &mut cache.z),
            Some(set) => {
                assert_eq!(
                    batch.state_of.len(),
                    b,
                    "a central critic needs one state group per sample"
                );
                set.forward(p, &batch.states, &batch.state_offsets, &mut cache.set);
                cache.gs.clear();
                for &k in &batch.state_of {
                    let k = k as usize;
                    cache
                        .gs
                        .extend_from_slice(&cache.set.pooled[k * wg..(k + 1) * wg]);
                }
                concat_cols(
                    &[(&cache.es, wo), (&cache.pooled, wn), (&cache.gs, wg)],
                    b,
                    &mut cache.z,
                );
            }
        }
        self.head.forward(p, &cache.z, b, &mut cache.head);
    }

    /// Accumulate dL/dθ into `g` given dL/dV (B) after [`Self::forward`].
    pub fn backward<T: Real>(
        &self,
        p: &[T],
        batch: &Batch<T>,
        cache: &mut CriticCache<T>,
        dv: &[T],
        g: &mut [T],
    ) {
        let b = batch.len();
        let m = batch.neighbors();
        let (wo, wn, wg) = self.widths();
        let CriticCache {
            en,
            es,
            set: set_cache,
            z,
            head,
            dz,
            des,
            dpool,
            den,
            dgs,
            dset,
            ..
        } = cache;
        self.head.backward(p, z, b, head, dv, g, Some(dz));
        split_cols(dz, &mut [(des, wo), (dpool, wn), (dgs, wg)], b);
        if let Some(set) = &self.state {
            dset.clear();
            resize(dset, batch.state_groups() * wg);
            for (bi, &k) in batch.state_of.iter().enumerate() {
                let k = k as usize;
                for (d, &x) in dset[k * wg..(k + 1) * wg]
                    .iter_mut()
                    .zip(&dgs[bi * wg..(bi + 1) * wg])
                {
                    *d += x;
                }
            }
            set.backward(
                p,
                &batch.states,
                &batch.state_offsets,
                set_cache,
                dset,
                None,
                g,
            );
        }
        relu::backward(es, des);
        self.own_embed.backward(p, &batch.own, des, b, g, None);
        den.clear();
        resize(den, m * wn);
        for (bi, w) in batch.offsets.windows(2).enumerate() {
            let (a, zz) = (w[0] as usize, w[1] as usize);
            if a == zz {
                continue;
            }
            let inv = T::ONE / T::from_f64((zz - a) as f64);
            let dp = &dpool[bi * wn..(bi + 1) * wn];
            for j in a..zz {
                for (d, &x) in den[j * wn..(j + 1) * wn].iter_mut().zip(dp) {
                    *d = x * inv;
                }
            }
        }
        relu::backward(en, den);
        self.nbr_embed.backward(p, &batch.nbr, den, m, g, None);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testutil::{assert_grad_close, fd_grad, rand_vec};
    use crate::ppo::loss::{policy_loss, value_loss, PolicyTarget};

    /// Neighbour counts per sample, 0 included.
    const COUNTS: [usize; 5] = [2, 0, 1, 4, 3];

    fn batch(keys: bool) -> Batch<f64> {
        let mut b = Batch::default();
        let mut seed = 100;
        for &n in &COUNTS {
            for _ in 0..n {
                seed += 1;
                let f = rand_vec(N_NBR, seed);
                let k: Vec<f64> = rand_vec(N_ACTIONS, seed + 1000)
                    .iter()
                    .map(|v| (2.0 * v).exp())
                    .collect();
                let s: f64 = k.iter().sum();
                let k: Vec<f64> = k.iter().map(|v| v / s).collect();
                b.push_neighbor(&f, keys.then_some(&k[..]));
            }
            seed += 1;
            b.end_sample(&rand_vec(N_OWN, seed));
        }
        b
    }

    fn small_actor(variant: Variant) -> ActorNet {
        ActorNet::new(&ActorConfig {
            variant,
            nbr_embed: 6,
            value_dim: 5,
            own_embed: 7,
            hidden: vec![8, 6],
        })
        .unwrap()
    }

    /// Parameters away from the near-uniform initial policy.
    fn params(layout: &ParamLayout, seed: u64) -> Vec<f64> {
        rand_vec(layout.len(), seed)
            .iter()
            .map(|v| 0.6 * v)
            .collect()
    }

    fn targets(logp: &[f64]) -> Vec<PolicyTarget<f64>> {
        let noise = rand_vec(COUNTS.len(), 77);
        (0..COUNTS.len())
            .map(|b| {
                let a = (b * 41 + 3) % N_ACTIONS;
                PolicyTarget {
                    action: a,
                    old_logp: logp[b * N_ACTIONS + a] - 0.35 * noise[b],
                    advantage: [1.1, -0.4, 0.8, -1.5, 0.3][b],
                    // One stopped robot.
                    weight: if b == 2 { 0.0 } else { 1.0 },
                }
            })
            .collect()
    }

    fn check_actor(variant: Variant) {
        let net = small_actor(variant);
        let b = batch(net.uses_keys());
        let p = params(&net.layout, 5);
        let mut cache = ActorCache::default();
        net.forward(&p, &b, &mut cache);
        let t = targets(&cache.logp);
        let loss = |q: &[f64]| {
            let mut c = ActorCache::default();
            net.forward(q, &b, &mut c);
            let mut d = Vec::new();
            policy_loss(&c.logp, &t, 0.2, 0.01, 4.0, &mut d).loss
        };
        let mut d = Vec::new();
        policy_loss(&cache.logp, &t, 0.2, 0.01, 4.0, &mut d);
        let mut g = net.layout.zeros::<f64>();
        net.backward(&p, &b, &mut cache, &d, &mut g);
        let fd = fd_grad(&p, loss);
        for spec in net.layout.specs() {
            let r = spec.range();
            assert_grad_close(
                &format!("{} policy loss wrt {}", variant.name(), spec.name),
                &g[r.clone()],
                &fd[r],
            );
        }
    }

    #[test]
    fn ppo_aa_policy_loss_gradient_matches_finite_differences() {
        check_actor(Variant::PpoAa);
    }

    #[test]
    fn ppo_policy_loss_gradient_matches_finite_differences() {
        check_actor(Variant::Ppo);
    }

    #[test]
    fn critic_value_loss_gradient_matches_finite_differences() {
        check_critic(None);
    }

    #[test]
    fn central_critic_value_loss_gradient_matches_finite_differences() {
        check_critic(Some(4));
    }

    /// A central critic's batch: the samples of [`batch`] split over two states of 3 and 4
    /// robots (the sample order mixes them).
    fn with_states(mut b: Batch<f64>) -> Batch<f64> {
        let s0 = b.push_state(&rand_vec(3 * N_OWN, 71));
        let s1 = b.push_state(&rand_vec(4 * N_OWN, 72));
        b.state_of = vec![s0, s1, s1, s0, s1];
        b
    }

    fn check_critic(state_embed: Option<usize>) {
        let net = CriticNet::new(&CriticConfig {
            nbr_embed: 5,
            own_embed: 6,
            hidden: vec![7, 4],
            state_embed,
        })
        .unwrap();
        let b = if state_embed.is_some() {
            with_states(batch(false))
        } else {
            batch(false)
        };
        let p = params(&net.layout, 6);
        let returns = rand_vec(COUNTS.len(), 88);
        let loss = |q: &[f64]| {
            let mut c = CriticCache::default();
            net.forward(q, &b, &mut c);
            let mut d = Vec::new();
            value_loss(c.values(), &returns, 5.0, &mut d)
        };
        let mut cache = CriticCache::default();
        net.forward(&p, &b, &mut cache);
        let mut dv = Vec::new();
        value_loss(cache.values(), &returns, 5.0, &mut dv);
        let mut g = net.layout.zeros::<f64>();
        net.backward(&p, &b, &mut cache, &dv, &mut g);
        let fd = fd_grad(&p, loss);
        for spec in net.layout.specs() {
            let r = spec.range();
            assert_grad_close(
                &format!("value loss ({state_embed:?}) wrt {}", spec.name),
                &g[r.clone()],
                &fd[r],
            );
        }
    }

    #[test]
    fn a_robot_without_neighbours_is_finite_and_ignores_keys() {
        let net = ActorNet::new(&ActorConfig::default()).unwrap();
        let p = net.init(3);
        let mut b = Batch::<f32>::default();
        b.end_sample(&[0.1; N_OWN]);
        let mut c = ActorCache::default();
        net.forward(&p, &b, &mut c);
        assert!(c.logp.iter().all(|v| v.is_finite()));
        assert!(c.attn.c.iter().all(|&v| v == 0.0));
        let s: f32 = c.logp.iter().map(|v| v.exp()).sum();
        assert!((s - 1.0).abs() < 1e-5);
        // Fresh weights: close to uniform (output layer × 0.01).
        assert!(c.logp.iter().all(|&l| (l.exp() - 1.0 / 130.0).abs() < 2e-3));
    }

    #[test]
    fn f32_and_f64_forward_agree() {
        let net = small_actor(Variant::PpoAa);
        let b64 = batch(true);
        let p64 = params(&net.layout, 9);
        let (b32, p32): (Batch<f32>, Vec<f32>) = (b64.cast(), crate::nn::real::cast(&p64));
        let mut c64 = ActorCache::default();
        let mut c32 = ActorCache::default();
        net.forward(&p64, &b64, &mut c64);
        net.forward(&p32, &b32, &mut c32);
        for (a, b) in c64.logp.iter().zip(&c32.logp) {
            assert!((a - *b as f64).abs() < 1e-4);
        }
    }
}
