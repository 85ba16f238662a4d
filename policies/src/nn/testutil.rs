//! Helpers of the tests: finite-difference gradients (f64 throughout), a small actor.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Central-difference step. In f64 the truncation error (~h² f''') and the round-off error
/// (~1e-16 |L| / h) are both far below the tolerance of [`assert_grad_close`], and the chance
/// that a ±h step crosses a ReLU kink or a clip boundary is ~h / (input scale).
pub const FD_STEP: f64 = 1e-6;

/// `n` numbers uniform in [-1, 1] from a seeded stream.
pub fn rand_vec(n: usize, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(-1.0..=1.0)).collect()
}

/// dL/dx by central differences.
pub fn fd_grad(x: &[f64], mut loss: impl FnMut(&[f64]) -> f64) -> Vec<f64> {
    let mut q = x.to_vec();
    (0..x.len())
        .map(|i| {
            q[i] = x[i] + FD_STEP;
            let up = loss(&q);
            q[i] = x[i] - FD_STEP;
            let down = loss(&q);
            q[i] = x[i];
            (up - down) / (2.0 * FD_STEP)
        })
        .collect()
}

/// Analytic vs numeric gradient: |a - n| ≤ 1e-7 + 1e-5 max(|a|, |n|) everywhere, and the
/// gradient is not trivially zero.
pub fn assert_grad_close(what: &str, analytic: &[f64], numeric: &[f64]) {
    assert_eq!(analytic.len(), numeric.len(), "{what}: lengths");
    let mut worst = (0.0f64, 0usize);
    for (i, (&a, &n)) in analytic.iter().zip(numeric).enumerate() {
        let err = (a - n).abs() / (1e-7 + 1e-5 * a.abs().max(n.abs()));
        if err > worst.0 {
            worst = (err, i);
        }
    }
    let i = worst.1;
    assert!(
        worst.0 <= 1.0,
        "{what}: element {i}: analytic {} vs finite difference {}",
        analytic[i],
        numeric[i]
    );
    assert!(
        analytic.iter().any(|v| v.abs() > 1e-9),
        "{what}: gradient is identically zero"
    );
}

/// A small actor's sizes, for tests that save, load or average one.
pub fn small_actor_cfg() -> super::net::ActorConfig {
    super::net::ActorConfig {
        nbr_embed: 8,
        value_dim: 6,
        own_embed: 7,
        hidden: vec![9],
        ..Default::default()
    }
}
