//! Adam (Kingma & Ba 2015) over a flat parameter vector:
//!   m ← β1 m + (1-β1) g,  v ← β2 v + (1-β2) g²,
//!   θ ← θ - lr · m̂ / (√v̂ + ε),  m̂ = m / (1-β1ᵗ),  v̂ = v / (1-β2ᵗ).
//! Defaults β1 0.9, β2 0.999, ε 1e-5 (the value common PPO implementations use; PyTorch's
//! 1e-8 lets nearly-constant parameters take full-size steps).

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-5,
        }
    }
}

/// Optimiser state: first and second moments and the step count.
#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    pub cfg: AdamConfig,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    pub t: u64,
}

impl Adam {
    pub fn new(n: usize, cfg: AdamConfig) -> Self {
        Self {
            cfg,
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }

    /// One update of `params` with gradient `grads` (to be minimised) and learning rate `lr`.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32], lr: f64) {
        assert_eq!(params.len(), self.m.len());
        assert_eq!(grads.len(), self.m.len());
        self.t += 1;
        let AdamConfig { beta1, beta2, eps } = self.cfg;
        let bc1 = 1.0 - beta1.powi(self.t.min(i32::MAX as u64) as i32);
        let bc2 = 1.0 - beta2.powi(self.t.min(i32::MAX as u64) as i32);
        let step = (lr / bc1) as f32;
        let inv_bc2 = (1.0 / bc2) as f32;
        let (b1, b2, eps) = (beta1 as f32, beta2 as f32, eps as f32);
        for (((p, &g), m), v) in params
            .iter_mut()
            .zip(grads)
            .zip(self.m.iter_mut())
            .zip(self.v.iter_mut())
        {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= step * *m / ((*v * inv_bc2).sqrt() + eps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_each_parameter_by_about_lr() {
        let mut a = Adam::new(3, AdamConfig::default());
        let mut p = vec![1.0f32, 1.0, 1.0];
        a.step(&mut p, &[0.5, -2.0, 0.0], 0.01);
        assert!((p[0] - 0.99).abs() < 1e-4, "{p:?}");
        assert!((p[1] - 1.01).abs() < 1e-4);
        assert_eq!(p[2], 1.0);
        assert_eq!(a.t, 1);
    }

    #[test]
    fn adam_minimises_a_quadratic() {
        // f(x) = Σ (x_k - k)², gradient 2 (x - k).
        let mut a = Adam::new(4, AdamConfig::default());
        let mut x = vec![0.0f32; 4];
        for _ in 0..3000 {
            let g: Vec<f32> = x
                .iter()
                .enumerate()
                .map(|(k, &v)| 2.0 * (v - k as f32))
                .collect();
            a.step(&mut x, &g, 0.05);
        }
        for (k, &v) in x.iter().enumerate() {
            assert!((v - k as f32).abs() < 1e-2, "{x:?}");
        }
    }
}
