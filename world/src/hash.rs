//! A stable, bit-exact hash of a trajectory (FNV-1a, 64 bit) so two runs can be compared.
//! Stable across Rust versions and platforms, unlike `std`'s `DefaultHasher`.

use glam::Vec2;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrajectoryHash(u64);

impl Default for TrajectoryHash {
    fn default() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
}

impl TrajectoryHash {
    #[inline]
    fn bytes(&mut self, b: &[u8]) {
        for &x in b {
            self.0 ^= x as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    /// Mix in one robot's state bit for bit.
    #[inline]
    pub fn state(&mut self, p: Vec2, v: Vec2) {
        for x in [p.x, p.y, v.x, v.y] {
            self.bytes(&x.to_bits().to_le_bytes());
        }
    }

    pub fn value(&self) -> u64 {
        self.0
    }

    /// As 16 hex digits, the form the CLI prints.
    pub fn hex(&self) -> String {
        format!("{:016x}", self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distinguishes_single_bit_changes_and_is_stable() {
        let mut a = TrajectoryHash::default();
        a.state(Vec2::new(1.0, 2.0), Vec2::ZERO);
        let mut b = TrajectoryHash::default();
        b.state(
            Vec2::new(1.0, f32::from_bits(2.0f32.to_bits() + 1)),
            Vec2::ZERO,
        );
        assert_ne!(a, b);
        // Pinned value: changing the hash breaks comparisons with recorded runs.
        assert_eq!(a.hex(), "3ca572be2933acd8");
    }
}
