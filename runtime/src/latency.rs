//! Per-stage latency histograms (HDR, microsecond resolution) and their percentiles.

use hdrhistogram::Histogram;
use serde::Serialize;

/// p50/p90/p99/p99.9/max of one stage, in microseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Percentiles {
    pub count: u64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

/// One stage's histogram of nanosecond samples.
#[derive(Clone, Debug)]
pub struct Stage {
    hist: Histogram<u64>,
}

impl Default for Stage {
    fn default() -> Self {
        // 1 ns .. 100 s at 3 significant digits.
        Self {
            hist: Histogram::new_with_bounds(1, 100_000_000_000, 3).expect("static bounds"),
        }
    }
}

impl Stage {
    /// Record a duration in nanoseconds (saturating into the histogram's range).
    pub fn record_ns(&mut self, ns: u64) {
        self.hist.saturating_record(ns.max(1));
    }

    /// Record the difference of two CLOCK_MONOTONIC stamps (0 if they are out of order).
    pub fn record_span(&mut self, from_ns: u64, to_ns: u64) {
        self.record_ns(to_ns.saturating_sub(from_ns));
    }

    pub fn merge(&mut self, other: &Stage) {
        self.hist.add(&other.hist).expect("same bounds");
    }

    pub fn percentiles(&self) -> Percentiles {
        let us = |q: f64| self.hist.value_at_quantile(q) as f64 / 1000.0;
        Percentiles {
            count: self.hist.len(),
            p50: us(0.5),
            p90: us(0.9),
            p99: us(0.99),
            p999: us(0.999),
            max: self.hist.max() as f64 / 1000.0,
        }
    }
}

/// The stages of one lock-step control step.
#[derive(Clone, Debug, Default)]
pub struct StepLatency {
    /// Frame sent by the world → frame in the agent's hands.
    pub to_agent: Stage,
    /// Frame in hand → decision made (observation, neighbours' distributions, policy).
    pub decide: Stage,
    /// Command sent by the agent → command received by the world.
    pub to_world: Stage,
    /// Frame sent → the last of the N commands received: one whole control round trip.
    pub step: Stage,
}

/// The JSON form: `{"to_agent":{..},"decide":{..},"to_world":{..},"step":{..}}`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct LatencyReport {
    pub to_agent: Percentiles,
    pub decide: Percentiles,
    pub to_world: Percentiles,
    pub step: Percentiles,
}

impl StepLatency {
    pub fn report(&self) -> LatencyReport {
        LatencyReport {
            to_agent: self.to_agent.percentiles(),
            decide: self.decide.percentiles(),
            to_world: self.to_world.percentiles(),
            step: self.step.percentiles(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_in_microseconds() {
        let mut s = Stage::default();
        for k in 1..=1000u64 {
            s.record_ns(k * 1000);
        }
        let p = s.percentiles();
        assert_eq!(p.count, 1000);
        assert!((p.p50 - 500.0).abs() < 1.0, "{p:?}");
        assert!((p.p99 - 990.0).abs() < 1.5, "{p:?}");
        assert!((p.max - 1000.0).abs() < 1.0, "{p:?}");
        s.record_span(10, 5); // out of order → 0, recorded as the minimum
        assert_eq!(s.percentiles().count, 1001);
    }
}
