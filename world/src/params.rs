//! Every tunable number of the simulation in one place.
//!
//! Paper coefficients (§V-A of the GRF flocking paper) are the defaults of [`GrfParams`]. The
//! values the paper leaves open are documented defaults in [`OpenParams`]; they are the only
//! numbers here that are our choice rather than the paper's.

use crate::error::{invalid, Invalid};
use serde::{Deserialize, Serialize};

/// Robot dynamics and contact rules.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhysicsParams {
    /// Control period in seconds (semi-implicit Euler step).
    pub dt: f32,
    /// Acceleration bound |a| ≤ a_max (m/s²).
    pub a_max: f32,
    /// Speed bound |v| ≤ v_max (m/s).
    pub v_max: f32,
    /// Robot radius (m).
    pub radius: f32,
    /// A robot that touches an obstacle stops for this long (s), paper's t_c.
    pub stop_time: f32,
}

impl Default for PhysicsParams {
    fn default() -> Self {
        Self {
            dt: 0.1,
            a_max: 1.0,
            v_max: 0.8,
            radius: 0.15,
            stop_time: 5.0,
        }
    }
}

impl PhysicsParams {
    /// Number of control steps a collided robot stays stopped.
    pub fn stop_steps(&self) -> u32 {
        (self.stop_time / self.dt).round() as u32
    }
}

/// GRF energy coefficients, defaults exactly as the paper's training parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GrfParams {
    /// Morse depth c_p1 (position alignment).
    pub c_p1: f32,
    /// Morse width c_p2.
    pub c_p2: f32,
    /// Velocity alignment c_v.
    pub c_v: f32,
    /// Motion smoothness c_k.
    pub c_k: f32,
    /// Control energy c_c.
    pub c_c: f32,
    /// Tracking slope c_t1.
    pub c_t1: f32,
    /// Tracking offset c_t2 (m).
    pub c_t2: f32,
    /// Obstacle repulsion depth c_o1.
    pub c_o1: f32,
    /// Obstacle repulsion width c_o2.
    pub c_o2: f32,
}

impl GrfParams {
    /// The paper's training parameters (§V-A).
    pub const PAPER: GrfParams = GrfParams {
        c_p1: 0.03,
        c_p2: 1.5,
        c_v: 0.001,
        c_k: 0.02,
        c_c: 0.00001,
        c_t1: 0.005,
        c_t2: 3.0,
        c_o1: 0.03,
        c_o2: 2.0,
    };
}

impl Default for GrfParams {
    fn default() -> Self {
        Self::PAPER
    }
}

/// The values the paper leaves open. Each default is documented with its reason.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpenParams {
    /// Desired inter-robot distance d_r (m). 1 m: the spacing `reference/baselines.md` assumes
    /// for every baseline, about 6.7 robot radii.
    pub d_r: f32,
    /// Interaction (neighbour) range d_in (m). 1.2 d_r: inside the paper's α-lattice window
    /// d_r ≤ d_in < √2 d_r, and equal to Olfati-Saber's interaction range r = 1.2 d.
    pub d_in: f32,
    /// Obstacle reaction distance d_or (m), measured from the robot centre to the nearest
    /// obstacle point. 0.5 m: the robot radius plus 0.35 m, a stopping distance at 0.5 m/s
    /// under a_max = 1 m/s² is 0.125 m, so this leaves room to brake and to steer around.
    pub d_or: f32,
    /// LiDAR range d_o,max (m). 2 m: twice the flock spacing, enough to see an obstacle two
    /// control seconds ahead at 0.8 m/s.
    pub d_o_max: f32,
    /// Collision-aversion coefficient c_b. 0.01: the paper lists a c_o3 = 0.01 that it never
    /// defines elsewhere; it is the only unnamed obstacle coefficient, so we read it as c_b.
    pub c_b: f32,
}

impl Default for OpenParams {
    fn default() -> Self {
        Self {
            d_r: 1.0,
            d_in: 1.2,
            d_or: 0.5,
            d_o_max: 2.0,
            c_b: 0.01,
        }
    }
}

/// All world parameters together.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldParams {
    pub physics: PhysicsParams,
    pub grf: GrfParams,
    pub open: OpenParams,
}

impl WorldParams {
    /// These parameters with `patch` laid over them: a partial `[params]` table (the keys of a
    /// scenario's `[params]`, e.g. `{ grf = { c_t1 = 0.01 } }`) replaces the values it names and
    /// keeps the rest. An unknown key or a bad value is an error naming it.
    pub fn overlay(&self, patch: &toml::Table) -> Result<Self, Invalid> {
        fn merge(base: &mut toml::Table, patch: &toml::Table) {
            for (k, v) in patch {
                match (base.get_mut(k), v) {
                    (Some(toml::Value::Table(b)), toml::Value::Table(p)) => merge(b, p),
                    _ => {
                        base.insert(k.clone(), v.clone());
                    }
                }
            }
        }
        let mut table = toml::Table::try_from(self)
            .map_err(|e| invalid!("params: cannot represent the parameters as TOML: {e}"))?;
        merge(&mut table, patch);
        let out: Self = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| invalid!("params: {}", e.message().trim()))?;
        out.validate().map_err(|e| e.within("params."))?;
        Ok(out)
    }

    /// Check every number for NaN/inf and its sign; the message names the field.
    pub fn validate(&self) -> Result<(), Invalid> {
        let p = &self.physics;
        let g = &self.grf;
        let o = &self.open;
        let positive: [(&str, f32); 10] = [
            ("physics.dt", p.dt),
            ("physics.a_max", p.a_max),
            ("physics.v_max", p.v_max),
            ("physics.radius", p.radius),
            ("grf.c_p1", g.c_p1),
            ("grf.c_p2", g.c_p2),
            ("grf.c_o2", g.c_o2),
            ("open.d_r", o.d_r),
            ("open.d_in", o.d_in),
            ("open.d_o_max", o.d_o_max),
        ];
        for (name, v) in positive {
            if !v.is_finite() || v <= 0.0 {
                return Err(invalid!("{name} must be a finite number > 0, got {v}"));
            }
        }
        let non_negative: [(&str, f32); 9] = [
            ("physics.stop_time", p.stop_time),
            ("grf.c_v", g.c_v),
            ("grf.c_k", g.c_k),
            ("grf.c_c", g.c_c),
            ("grf.c_t1", g.c_t1),
            ("grf.c_t2", g.c_t2),
            ("grf.c_o1", g.c_o1),
            ("open.d_or", o.d_or),
            ("open.c_b", o.c_b),
        ];
        for (name, v) in non_negative {
            if !v.is_finite() || v < 0.0 {
                return Err(invalid!("{name} must be a finite number ≥ 0, got {v}"));
            }
        }
        if p.dt > 1.0 {
            return Err(invalid!("physics.dt must be ≤ 1 s, got {}", p.dt));
        }
        if o.d_o_max > 50.0 || o.d_in > 50.0 {
            return Err("open.d_in and open.d_o_max must be ≤ 50 m".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn patch(text: &str) -> toml::Table {
        text.parse().unwrap()
    }

    #[test]
    fn an_overlay_replaces_what_it_names_and_keeps_the_rest() {
        let base = WorldParams::default();
        let out = base.overlay(&patch("grf = { c_t1 = 0.01 }")).unwrap();
        assert_eq!(out.grf.c_t1, 0.01);
        let mut expect = base;
        expect.grf.c_t1 = 0.01;
        assert_eq!(out, expect, "nothing but grf.c_t1 changes");
        // The same number as a scenario file's `[params.grf] c_t1 = 0.01` gives, bit for bit.
        let file: WorldParams = toml::from_str("[grf]\nc_t1 = 0.01").unwrap();
        assert_eq!(out.grf.c_t1.to_bits(), file.grf.c_t1.to_bits());
        assert_eq!(base.overlay(&toml::Table::new()).unwrap(), base);
    }

    #[test]
    fn an_overlay_names_an_unknown_key_and_a_bad_value() {
        let base = WorldParams::default();
        let e = base.overlay(&patch("grf = { c_t9 = 1.0 }")).unwrap_err();
        assert!(e.0.contains("c_t9"), "{e}");
        let e = base.overlay(&patch("physics = { dt = -1.0 }")).unwrap_err();
        assert!(e.0.contains("params.physics.dt"), "{e}");
        let e = base.overlay(&patch("grf = 3")).unwrap_err();
        assert!(e.0.starts_with("params:"), "{e}");
    }
}
