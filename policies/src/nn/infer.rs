//! The single-robot forward path for agents: one observation in, 130 probabilities out, no
//! heap allocation.
//!
//! It computes exactly the function of [`ActorNet::forward`] (tested to agree to ~1e-6)
//! with a different schedule:
//! - weights are kept transposed (`[in, out]`), so each layer is a sequence of axpy updates
//!   y += x_i W[:, i] over contiguous memory, which the compiler vectorises without
//!   reassociating sums (so results are identical with and without AVX2); inputs that are 0
//!   after a ReLU are skipped;
//! - neighbours are streamed through an online softmax (running maximum, rescaled partial
//!   sums), so no per-neighbour buffer is needed whatever the neighbour count.

use super::attention::{key_scale, Pooling};
use super::features::{FeatureScales, N_NBR, N_OWN};
use super::linear::Linear;
use super::net::{ActorConfig, ActorNet};
use super::real::dot;
use murmur_world::action::ActionDist;
use murmur_world::{Observation, N_ACTIONS};
use std::ops::Range;
use std::sync::Arc;

/// A linear layer with its weights transposed to `[in, out]`: where they are in the
/// network's packed parameters.
#[derive(Clone, Debug)]
struct Dense {
    n_out: usize,
    wt: Range<usize>,
    b: Range<usize>,
}

impl Dense {
    /// Appends the layer's transposed weights and its bias to `packed`.
    fn pack(l: &Linear, p: &[f32], packed: &mut Vec<f32>) -> Self {
        let w = &p[l.w.clone()];
        let start = packed.len();
        packed.resize(start + l.n_in * l.n_out, 0.0);
        let wt = &mut packed[start..];
        for o in 0..l.n_out {
            for i in 0..l.n_in {
                wt[i * l.n_out + o] = w[o * l.n_in + i];
            }
        }
        let mid = packed.len();
        packed.extend_from_slice(&p[l.b.clone()]);
        Self {
            n_out: l.n_out,
            wt: start..mid,
            b: mid..packed.len(),
        }
    }

    /// y = W x + b, with the weights in `packed`.
    #[inline]
    fn apply(&self, packed: &[f32], x: &[f32], y: &mut [f32]) {
        debug_assert_eq!(y.len(), self.n_out);
        let (wt, b) = (&packed[self.wt.clone()], &packed[self.b.clone()]);
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { affine_avx2(wt, b, x, y) };
            return;
        }
        affine(wt, b, x, y);
    }
}

/// Where a prepared network's packed parameters live: its own memory, or memory shared with
/// other processes (a read-only segment every agent of a run maps).
pub type PackedStore = Arc<dyn AsRef<[f32]> + Send + Sync>;

#[inline(always)]
fn affine(wt: &[f32], b: &[f32], x: &[f32], y: &mut [f32]) {
    y.copy_from_slice(b);
    let n = y.len();
    for (row, &xi) in wt.chunks_exact(n).zip(x) {
        if xi == 0.0 {
            continue;
        }
        for (yo, &w) in y.iter_mut().zip(row) {
            *yo += xi * w;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn affine_avx2(wt: &[f32], b: &[f32], x: &[f32], y: &mut [f32]) {
    affine(wt, b, x, y)
}

#[inline]
fn relu(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// Buffers of one robot's decisions, sized once from the network's widths.
#[derive(Clone, Debug)]
pub struct InferScratch {
    own: [f32; N_OWN],
    nbr: [f32; N_NBR],
    e: Vec<f32>,
    q: Vec<f32>,
    l: Vec<f32>,
    z: Vec<f32>,
    hidden: Vec<Vec<f32>>,
    logits: Vec<f32>,
}

/// The actor prepared for single-robot inference: every layer's weights transposed and
/// packed, in layer order, into one contiguous array of floats ([`Self::packed`]).
#[derive(Clone)]
pub struct ActorInference {
    cfg: ActorConfig,
    scales: FeatureScales,
    nbr_embed: Dense,
    query: Option<Dense>,
    value: Dense,
    own_embed: Dense,
    head: Vec<Dense>,
    store: PackedStore,
}

impl std::fmt::Debug for ActorInference {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ActorInference")
            .field("cfg", &self.cfg)
            .field("packed_floats", &self.packed().len())
            .finish()
    }
}

impl ActorInference {
    pub fn new(net: &ActorNet, params: &[f32], scales: FeatureScales) -> Self {
        assert_eq!(params.len(), net.n_params(), "parameter count");
        let mut packed = Vec::with_capacity(params.len());
        let nbr_embed = Dense::pack(&net.nbr_embed, params, &mut packed);
        let query = net
            .attn
            .query
            .as_ref()
            .map(|q| Dense::pack(q, params, &mut packed));
        let value = Dense::pack(&net.attn.value, params, &mut packed);
        let own_embed = Dense::pack(&net.own_embed, params, &mut packed);
        let head = net
            .head
            .layers
            .iter()
            .map(|l| Dense::pack(l, params, &mut packed))
            .collect();
        Self {
            cfg: net.cfg.clone(),
            scales,
            nbr_embed,
            query,
            value,
            own_embed,
            head,
            store: Arc::new(packed),
        }
    }

    /// The packed parameters the forward pass reads.
    pub fn packed(&self) -> &[f32] {
        (*self.store).as_ref()
    }

    /// The same network reading its parameters from `store` (memory other processes share),
    /// which must hold exactly [`Self::packed`]'s floats, bit for bit.
    pub fn on_store(&self, store: PackedStore) -> Result<Self, crate::Error> {
        let (mine, theirs) = (self.packed(), (*store).as_ref());
        if mine.len() != theirs.len()
            || mine
                .iter()
                .zip(theirs)
                .any(|(a, b)| a.to_bits() != b.to_bits())
        {
            return Err(crate::error::invalid!(
                "the shared weights differ from the policy's ({} floats against {})",
                theirs.len(),
                mine.len()
            ));
        }
        Ok(Self {
            store,
            ..self.clone()
        })
    }

    pub fn config(&self) -> &ActorConfig {
        &self.cfg
    }
    pub fn scales(&self) -> &FeatureScales {
        &self.scales
    }
    pub fn pooling(&self) -> Pooling {
        self.cfg.variant.pooling()
    }

    /// Buffers for [`Self::forward`].
    pub fn scratch(&self) -> InferScratch {
        InferScratch {
            own: [0.0; N_OWN],
            nbr: [0.0; N_NBR],
            e: vec![0.0; self.cfg.nbr_embed],
            q: vec![0.0; N_ACTIONS],
            l: vec![0.0; self.cfg.value_dim],
            z: vec![0.0; self.cfg.own_embed + self.cfg.value_dim],
            hidden: self.cfg.hidden.iter().map(|&h| vec![0.0; h]).collect(),
            logits: vec![0.0; N_ACTIONS],
        }
    }

    /// π(·|o_i) into `out`, from the observation and the neighbours' last distributions
    /// (`keys[k]` belongs to `obs.neighbors[k]`; unused by the `ppo` variant).
    pub fn forward(
        &self,
        obs: &Observation,
        keys: &[ActionDist],
        s: &mut InferScratch,
        out: &mut ActionDist,
    ) {
        let p = self.packed();
        let (ws, wl) = (self.cfg.own_embed, self.cfg.value_dim);
        let attention = self.query.as_ref();
        assert!(
            attention.is_none() || keys.len() == obs.neighbors.len(),
            "one action distribution per neighbour (the Policy::act contract)"
        );
        // c_i, streamed over the neighbours: c = Σ exp(s_j - m) l_j / Σ exp(s_j - m).
        let (own_part, c) = s.z.split_at_mut(ws);
        c.fill(0.0);
        let mut max = f32::NEG_INFINITY;
        let mut denom = 0.0f32;
        let scale = key_scale::<f32>();
        for (k, n) in obs.neighbors.iter().enumerate() {
            self.scales.neighbor(n, &mut s.nbr);
            self.nbr_embed.apply(p, &s.nbr, &mut s.e);
            relu(&mut s.e);
            self.value.apply(p, &s.e, &mut s.l);
            let weight = match attention {
                Some(query) => {
                    query.apply(p, &s.e, &mut s.q);
                    let score = dot(&s.q, &keys[k][..]) * scale;
                    if score > max {
                        let r = (max - score).exp(); // 0 for the first neighbour
                        c.iter_mut().for_each(|v| *v *= r);
                        denom *= r;
                        max = score;
                    }
                    (score - max).exp()
                }
                None => 1.0,
            };
            denom += weight;
            for (cv, &lv) in c.iter_mut().zip(&s.l) {
                *cv += weight * lv;
            }
        }
        if denom > 0.0 {
            let inv = 1.0 / denom;
            c.iter_mut().for_each(|v| *v *= inv);
        }
        debug_assert_eq!(c.len(), wl);
        // e_i.
        self.scales.own(obs, &mut s.own);
        self.own_embed.apply(p, &s.own, own_part);
        relu(own_part);
        // Head.
        let n_hidden = self.head.len() - 1;
        for k in 0..n_hidden {
            let (prev, cur) = s.hidden.split_at_mut(k);
            let input: &[f32] = if k == 0 { &s.z } else { &prev[k - 1] };
            self.head[k].apply(p, input, &mut cur[0]);
            relu(&mut cur[0]);
        }
        let input: &[f32] = if n_hidden == 0 {
            &s.z
        } else {
            &s.hidden[n_hidden - 1]
        };
        self.head[n_hidden].apply(p, input, &mut s.logits);
        let m = s.logits.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
        let mut sum = 0.0;
        for (o, &z) in out.iter_mut().zip(&s.logits) {
            *o = (z - m).exp();
            sum += *o;
        }
        let inv = 1.0 / sum;
        out.iter_mut().for_each(|v| *v *= inv);
    }
}
