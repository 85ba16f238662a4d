//! What the world node tells whoever watches a run step by step (a recording). `()` is the
//! sink of a run that does not record.

use crate::msg::{Command, FrameHeader};
use crate::transport::WorldPort;
use murmur_world::StateView;

/// What the world node tells a recording, once per step.
pub trait StepSink {
    /// Frame `header` of state `view` has just been published.
    fn frame(&mut self, header: &FrameHeader, view: &StateView) -> Result<(), crate::Error>;
    /// The world took command `cmd` at `received_ns` (CLOCK_MONOTONIC).
    fn command(&mut self, cmd: &Command, received_ns: u64);
    /// The step is over (lock-step: its commands are in or timed out; real time: the tick's
    /// frame is out): write it, with the distributions read from `port`.
    fn end_step(&mut self, port: &mut dyn WorldPort) -> Result<(), crate::Error>;
    /// A restarted agent said hello (before its first frame): a recording asks the
    /// transport again to show it the agents' distributions.
    fn restarted(&mut self, _port: &mut dyn WorldPort) -> Result<(), crate::Error> {
        Ok(())
    }
}

/// The sink of a run that does not record.
impl StepSink for () {
    fn frame(&mut self, _: &FrameHeader, _: &StateView) -> Result<(), crate::Error> {
        Ok(())
    }
    fn command(&mut self, _: &Command, _: u64) {}
    fn end_step(&mut self, _: &mut dyn WorldPort) -> Result<(), crate::Error> {
        Ok(())
    }
}
