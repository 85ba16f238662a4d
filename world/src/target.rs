//! The desired flock position p_c and velocity v_c, per flock.

use crate::error::{invalid, Invalid};
use glam::Vec2;
use serde::{Deserialize, Serialize};

/// How a flock's target moves, as written in a scenario file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TargetSpec {
    /// p_c(t) = start + velocity·t.
    Line { start: [f32; 2], velocity: [f32; 2] },
    /// Constant speed along a polyline of waypoints; `closed` joins the last to the first
    /// and loops. The speed is given directly or as the time of one pass (`period`).
    Path {
        waypoints: Vec<[f32; 2]>,
        #[serde(default)]
        speed: Option<f32>,
        #[serde(default)]
        period: Option<f32>,
        #[serde(default)]
        closed: bool,
    },
}

/// A target ready to be evaluated at any time.
#[derive(Clone, Debug, PartialEq)]
pub enum Target {
    Line {
        start: Vec2,
        velocity: Vec2,
    },
    Path {
        points: Vec<Vec2>,
        cumulative: Vec<f32>,
        speed: f32,
        closed: bool,
    },
}

impl Target {
    pub fn new(spec: &TargetSpec) -> Result<Self, Invalid> {
        match spec {
            TargetSpec::Line { start, velocity } => {
                let s = crate::limits::point("target.start", *start)?;
                let v = Vec2::from(*velocity);
                crate::limits::speed("target.velocity's length", v.length())?;
                Ok(Target::Line {
                    start: s,
                    velocity: v,
                })
            }
            TargetSpec::Path {
                waypoints,
                speed,
                period,
                closed,
            } => {
                let mut points = waypoints
                    .iter()
                    .map(|&p| crate::limits::point("target.waypoints", p))
                    .collect::<Result<Vec<Vec2>, Invalid>>()?;
                if points.len() < 2 {
                    return Err("target.waypoints needs at least 2 points".into());
                }
                if *closed {
                    points.push(points[0]);
                }
                let mut cumulative = vec![0.0];
                for w in points.windows(2) {
                    let l = w[0].distance(w[1]);
                    if l <= 0.0 {
                        return Err("target.waypoints has two equal consecutive points".into());
                    }
                    cumulative.push(cumulative.last().unwrap() + l);
                }
                let length = *cumulative.last().unwrap();
                let speed = match (speed, period) {
                    (Some(s), None) => *s,
                    (None, Some(p)) if p.is_finite() && *p > 0.0 => length / p,
                    (None, Some(p)) => return Err(invalid!("target.period must be > 0, got {p}")),
                    _ => return Err("target needs exactly one of `speed` or `period`".into()),
                };
                let max = crate::limits::MAX_SPEED;
                if !speed.is_finite() || !(0.0..=max).contains(&speed) {
                    return Err(match period {
                        Some(p) => invalid!(
                            "target.period {p:?} s gives a speed of {speed} m/s on this {length} m \
                             path; the speed must be in [0, {max}] m/s"
                        ),
                        None => invalid!("target.speed must be in [0, {max}] m/s, got {speed}"),
                    });
                }
                Ok(Target::Path {
                    points,
                    cumulative,
                    speed,
                    closed: *closed,
                })
            }
        }
    }

    /// (p_c, v_c) at time `t` seconds.
    pub fn at(&self, t: f32) -> (Vec2, Vec2) {
        match self {
            Target::Line { start, velocity } => (*start + *velocity * t, *velocity),
            Target::Path {
                points,
                cumulative,
                speed,
                closed,
            } => {
                let length = *cumulative.last().unwrap();
                let mut s = speed * t;
                if *closed {
                    s = s.rem_euclid(length);
                } else if s >= length {
                    return (*points.last().unwrap(), Vec2::ZERO);
                }
                let seg = cumulative
                    .partition_point(|&c| c <= s)
                    .clamp(1, points.len() - 1)
                    - 1;
                let dir = (points[seg + 1] - points[seg]).normalize();
                (points[seg] + dir * (s - cumulative[seg]), dir * *speed)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_moves_at_constant_velocity() {
        let t = Target::new(&TargetSpec::Line {
            start: [1.0, 2.0],
            velocity: [0.5, 0.0],
        })
        .unwrap();
        assert_eq!(t.at(2.0), (Vec2::new(2.0, 2.0), Vec2::new(0.5, 0.0)));
    }

    #[test]
    fn closed_rectangle_loops_clockwise() {
        // 4 × 2 rectangle traversed clockwise in 12 s: speed 1 m/s.
        let t = Target::new(&TargetSpec::Path {
            waypoints: vec![[0.0, 0.0], [0.0, 2.0], [4.0, 2.0], [4.0, 0.0]],
            speed: None,
            period: Some(12.0),
            closed: true,
        })
        .unwrap();
        let (p, v) = t.at(1.0);
        assert!((p - Vec2::new(0.0, 1.0)).length() < 1e-5 && (v - Vec2::Y).length() < 1e-5);
        let (p, v) = t.at(4.0);
        assert!((p - Vec2::new(2.0, 2.0)).length() < 1e-5 && (v - Vec2::X).length() < 1e-5);
        let (p, _) = t.at(11.0);
        assert!((p - Vec2::new(1.0, 0.0)).length() < 1e-5);
        let (p, _) = t.at(13.0); // looped
        assert!((p - Vec2::new(0.0, 1.0)).length() < 1e-4);
    }

    #[test]
    fn open_path_stops_at_the_end() {
        let t = Target::new(&TargetSpec::Path {
            waypoints: vec![[0.0, 0.0], [1.0, 0.0]],
            speed: Some(0.5),
            period: None,
            closed: false,
        })
        .unwrap();
        assert_eq!(t.at(10.0), (Vec2::new(1.0, 0.0), Vec2::ZERO));
    }
}
