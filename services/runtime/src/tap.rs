//! A non-real-time tap on a running instance's topics, for the tools that watch a stack from
//! outside (`wmr-monitor`, `wmr-bridge`): one more subscriber per topic with safe overflow (a
//! slow or stopped tap loses its own oldest samples; it never slows or blocks a loop), and the
//! decimation of a 1 kHz stream to a tool's rate.

use anyhow::Context;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::{Instance, Topic, open_running_topic};

/// A subscriber of a tap.
pub type TapSubscriber<T> = Subscriber<ipc::Service, T, ()>;

/// Subscribes `topic` of a running instance as its stack made it, with a buffer of `buffer`
/// samples (what overflows is the tap's own loss).
pub fn subscribe<T: core::fmt::Debug + Copy + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    instance: &Instance,
    topic: Topic,
    buffer: usize,
) -> anyhow::Result<TapSubscriber<T>> {
    open_running_topic::<T>(node, instance, topic)?
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .with_context(|| format!("{} subscriber", topic.name()))
}

/// Lets one sample through every `step_ticks` ticks of a stream numbered by plant tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickDecimator {
    step_ticks: u64,
    next_tick: u64,
}

impl TickDecimator {
    /// One sample every `step_ticks` ticks (at least 1: every sample).
    pub fn new(step_ticks: u64) -> Self {
        Self {
            step_ticks: step_ticks.max(1),
            next_tick: 0,
        }
    }

    /// For a stream of period `period_s` relayed at `rate_hz`.
    pub fn for_rate(period_s: f64, rate_hz: f64) -> Self {
        Self::new(((1.0 / rate_hz) / period_s).round().max(1.0) as u64)
    }

    /// Whether the sample at `tick` is due (then the next one is `step_ticks` later). A tick
    /// behind the schedule (a restarted plant starts over) restarts it.
    pub fn due(&mut self, tick: u64) -> bool {
        if tick >= self.next_tick || tick + self.step_ticks < self.next_tick {
            self.next_tick = tick + self.step_ticks;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_sample_per_step_and_a_restarted_stream_starts_over() {
        let mut every_10 = TickDecimator::new(10);
        let due: Vec<u64> = (0..35).filter(|&t| every_10.due(t)).collect();
        assert_eq!(due, [0, 10, 20, 30]);
        // A late sample moves the schedule; a tick far behind (a restart) starts it over.
        assert!(every_10.due(47));
        assert!(!every_10.due(50));
        assert!(every_10.due(3));
        assert!(!every_10.due(5));
        assert_eq!(TickDecimator::for_rate(1e-3, 20.0), TickDecimator::new(50));
        assert_eq!(TickDecimator::for_rate(1e-3, 5000.0), TickDecimator::new(1));
    }
}
