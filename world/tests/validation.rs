//! Property: validation accepts only scenarios that run with finite metrics. Random values
//! (ordinary, extreme, zero, negative, NaN, ±inf, f32 overflow) go into every number of a
//! paper-grid-like scenario with a path-target flock beside it; whatever `Scenario::parse`
//! and `build` accept must then run with finite positions, velocities and metrics.

use murmur_world::Scenario;
use proptest::prelude::*;

/// A float as TOML writes it (TOML spells the specials `nan`, `inf`, `-inf`).
fn toml_f(x: f64) -> String {
    if x.is_nan() {
        "nan".into()
    } else if x.is_infinite() {
        if x > 0.0 { "inf" } else { "-inf" }.into()
    } else {
        format!("{x:?}")
    }
}

/// Numbers from everywhere a hostile file might take them.
fn number() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -20.0..20.0f64,
        1 => -1e5..1e5f64,
        1 => prop::sample::select(vec![
            0.0, -0.0, 1e-38, -1e-38, 1e-300, 1e4, 1.0001e4, 1e6, 3e38, 1e39, -3e38, f64::MAX,
            f64::MIN_POSITIVE, f64::NAN, f64::INFINITY, f64::NEG_INFINITY,
        ]),
    ]
}

fn scenario(v: &[f64], robots: (u32, u32), obstacles: u32) -> String {
    let f = |i: usize| toml_f(v[i]);
    format!(
        r#"name = "prop"
steps = 25

[[flocks]]
robots = {r0}
spawn = {{ kind = "cluster", center = [{c0}, {c1}], spacing = {sp}, jitter = {ji}, speed_max = {sm} }}
target = {{ kind = "line", start = [{s0}, {s1}], velocity = [{v0}, {v1}] }}

[[flocks]]
robots = {r1}
spawn = {{ kind = "uniform", min = [{u0}, {u1}], max = [{u2}, {u3}], speed_max = {sm2}, min_separation = {ms} }}
target = {{ kind = "path", waypoints = [[{w0}, {w1}], [{w2}, {w3}], [{w4}, {w5}]], period = {pe}, closed = true }}

[obstacles.random]
count = {obstacles}
min = [{o0}, {o1}]
max = [{o2}, {o3}]
radius = [{ra}, {rb}]
polygon_fraction = {pf}
clearance = {cl}
"#,
        r0 = robots.0,
        r1 = robots.1,
        c0 = f(0),
        c1 = f(1),
        sp = f(2),
        ji = f(3),
        sm = f(4),
        s0 = f(5),
        s1 = f(6),
        v0 = f(7),
        v1 = f(8),
        u0 = f(9),
        u1 = f(10),
        u2 = f(11),
        u3 = f(12),
        sm2 = f(13),
        w0 = f(14),
        w1 = f(15),
        w2 = f(16),
        w3 = f(17),
        w4 = f(18),
        w5 = f(19),
        pe = f(20),
        o0 = f(21),
        o1 = f(22),
        o2 = f(23),
        o3 = f(24),
        ra = f(25),
        rb = f(26),
        pf = f(27),
        cl = f(28),
        ms = f(29),
    )
}

/// Ordinary values for each of the 30 numbers of [`scenario`], in order.
const SANE: [(f64, f64); 30] = [
    (-10.0, -4.0),
    (-3.0, 3.0),
    (0.35, 2.0),
    (0.0, 0.2),
    (0.0, 0.5), // flock 0 spawn
    (-10.0, 10.0),
    (-3.0, 3.0),
    (-0.5, 0.5),
    (-0.5, 0.5), // its line target
    (5.0, 6.0),
    (-6.0, -5.0),
    (9.0, 10.0),
    (5.0, 6.0),
    (0.0, 0.5), // flock 1's uniform box
    (-8.0, -2.0),
    (-8.0, -2.0),
    (2.0, 8.0),
    (-8.0, -2.0),
    (2.0, 8.0),
    (2.0, 8.0),
    (5.0, 120.0), // its path
    (-5.0, -2.0),
    (-5.0, -2.0),
    (2.0, 5.0),
    (2.0, 5.0),
    (0.1, 0.3),
    (0.3, 0.6),
    (0.0, 1.0),
    (0.2, 1.0),  // obstacles
    (0.35, 0.6), // flock 1 min_separation
];

/// Ordinary values everywhere, and up to three of them replaced by [`number`]s.
fn values() -> impl Strategy<Value = Vec<f64>> {
    let sane: Vec<_> = SANE.iter().map(|&(lo, hi)| lo..=hi).collect();
    (sane, prop::collection::vec((0usize..30, number()), 0..=3)).prop_map(|(mut v, bad)| {
        for (i, x) in bad {
            v[i] = x;
        }
        v
    })
}

#[test]
fn what_validation_accepts_runs_with_finite_metrics() {
    use proptest::test_runner::{Config, TestRunner};
    let mut runner = TestRunner::new(Config {
        cases: 300,
        ..Config::default()
    });
    let accepted = std::cell::Cell::new(0u32);
    let hostile_accepted = std::cell::Cell::new(0u32);
    let strategy = (values(), (1u32..12, 1u32..12), 0u32..12, 0u64..1000);
    runner
        .run(&strategy, |(v, robots, obstacles, seed)| {
            let text = scenario(&v, robots, obstacles);
            let Ok(s) = Scenario::parse("prop.toml", &text) else {
                return Ok(());
            };
            let Ok(mut w) = s.build(seed) else {
                return Ok(());
            };
            for _ in 0..s.steps {
                // Brake toward rest: any policy's accelerations are clamped the same way.
                let a: Vec<_> = w.velocities().iter().map(|v| -*v).collect();
                w.step(&a);
            }
            prop_assert!(
                w.positions()
                    .iter()
                    .chain(w.velocities())
                    .all(|p| p.is_finite()),
                "{text}"
            );
            let m = w.metrics();
            let finite = |x: f64| x.is_finite();
            prop_assert!(
                finite(m.success_rate)
                    && finite(m.order)
                    && finite(m.tracking)
                    && finite(m.final_order)
                    && finite(m.final_tracking)
                    && finite(m.control_effort)
                    && m.min_distance.is_none_or(finite),
                "{m:?}\n{text}"
            );
            accepted.set(accepted.get() + 1);
            let sane = v
                .iter()
                .zip(SANE)
                .all(|(x, (lo, hi))| (lo..=hi).contains(x));
            hostile_accepted.set(hostile_accepted.get() + !sane as u32);
            Ok(())
        })
        .unwrap();
    // The property was exercised: many cases ran, some of them with out-of-range values.
    assert!(
        accepted.get() >= 60,
        "only {} of 300 accepted",
        accepted.get()
    );
    assert!(
        hostile_accepted.get() >= 5,
        "{} hostile accepted",
        hostile_accepted.get()
    );
}
