//! Flat parameter storage.
//!
//! A network keeps all of its parameters in one flat vector; a [`ParamLayout`] names the
//! tensors in it (name, shape, offset). Layers hold ranges into that vector, gradients use
//! the same layout, and the Adam optimiser, gradient clipping, the safetensors file and the
//! finite-difference tests all work on the flat vector.

use super::real::Real;
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use std::ops::Range;

/// One named tensor inside a flat parameter vector.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParamSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub offset: usize,
}

impl ParamSpec {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn range(&self) -> Range<usize> {
        self.offset..self.offset + self.len()
    }
}

/// The named tensors of one network, in registration order.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ParamLayout {
    specs: Vec<ParamSpec>,
    len: usize,
}

impl ParamLayout {
    /// Register a tensor and return its range in the flat vector.
    pub fn add(&mut self, name: &str, shape: &[usize]) -> Range<usize> {
        assert!(
            self.specs.iter().all(|s| s.name != name),
            "parameter {name} registered twice"
        );
        let spec = ParamSpec {
            name: name.to_string(),
            shape: shape.to_vec(),
            offset: self.len,
        };
        self.len += spec.len();
        let r = spec.range();
        self.specs.push(spec);
        r
    }

    /// Total number of scalars.
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn specs(&self) -> &[ParamSpec] {
        &self.specs
    }
    pub fn get(&self, name: &str) -> Option<&ParamSpec> {
        self.specs.iter().find(|s| s.name == name)
    }
    /// A zero vector of this layout's size.
    pub fn zeros<T: Real>(&self) -> Vec<T> {
        vec![T::ZERO; self.len]
    }

    /// `copies` independent parameter sets of this layout back to back, tensors named
    /// `{k}.{name}` (this layout itself for one copy).
    pub fn repeated(&self, copies: usize) -> ParamLayout {
        if copies == 1 {
            return self.clone();
        }
        let mut out = ParamLayout::default();
        for k in 0..copies {
            for s in &self.specs {
                out.add(&format!("{k}.{}", s.name), &s.shape);
            }
        }
        out
    }
}

/// Fill `dst` with U(-bound, bound).
pub fn uniform_fill(dst: &mut [f32], bound: f32, rng: &mut ChaCha8Rng) {
    for v in dst {
        *v = rng.random_range(-bound..=bound);
    }
}

/// Euclidean norm of a gradient vector, accumulated in f64.
pub fn global_norm<T: Real>(g: &[T]) -> f64 {
    g.iter()
        .map(|&v| v.to_f64() * v.to_f64())
        .sum::<f64>()
        .sqrt()
}

/// Scale `g` so that its norm is at most `max_norm`; returns the norm before clipping.
pub fn clip_global_norm(g: &mut [f32], max_norm: f64) -> f64 {
    let n = global_norm(g);
    if n > max_norm && n.is_finite() {
        let s = (max_norm / n) as f32;
        for v in g {
            *v *= s;
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_offsets_are_contiguous() {
        let mut l = ParamLayout::default();
        let a = l.add("a.weight", &[3, 4]);
        let b = l.add("a.bias", &[3]);
        assert_eq!(a, 0..12);
        assert_eq!(b, 12..15);
        assert_eq!(l.len(), 15);
        assert_eq!(l.get("a.bias").unwrap().shape, vec![3]);
        let r = l.repeated(2);
        assert_eq!(r.len(), 30);
        assert_eq!(r.get("1.a.weight").unwrap().offset, 15);
        assert_eq!(l.repeated(1), l);
    }

    #[test]
    fn clipping_caps_the_norm() {
        let mut g = vec![3.0f32, 4.0];
        assert_eq!(clip_global_norm(&mut g, 1.0), 5.0);
        assert!((global_norm(&g) - 1.0).abs() < 1e-6);
        let mut g = vec![0.3f32, 0.4];
        clip_global_norm(&mut g, 1.0);
        assert_eq!(g, vec![0.3, 0.4]);
    }
}
