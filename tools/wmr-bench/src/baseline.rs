//! The built-in baseline: the loop cyclictest runs, written with the stack's own timer, for
//! machines without cyclictest. One thread, the controller's scheduling, absolute deadlines every
//! period; it measures only how late each wake-up is, doing no work.

use std::time::Duration;

use hdrhistogram::Histogram;
use wmr_config::ProcessRtConfig;
use wmr_runtime::clock::PeriodicTimer;
use wmr_runtime::histogram::LatencyHistogram;
use wmr_runtime::monotonic_ns;
use wmr_runtime::rt::{self, RtReport};

/// What the built-in loop measured.
#[derive(Debug, Clone)]
pub struct BuiltinResult {
    /// Wake-up minus deadline, ns, one value per wake-up.
    pub latency: Histogram<u64>,
    /// The same with the coordinated-omission correction (`record_correct` with the period).
    pub latency_co: Histogram<u64>,
    /// Deadlines passed over after late wake-ups.
    pub skipped: u64,
    /// What the thread got.
    pub rt: RtReport,
}

/// Runs the loop for `duration` on a new thread set up with `config` (and `mlockall` when
/// `lock_memory`).
pub fn run(
    config: ProcessRtConfig,
    lock_memory: bool,
    period: Duration,
    duration: Duration,
) -> std::io::Result<BuiltinResult> {
    std::thread::Builder::new()
        .name("baseline".into())
        .spawn(move || {
            let report = rt::apply(&config, lock_memory);
            let period_ns = period.as_nanos().max(1) as u64;
            let ticks = (duration.as_nanos() as u64 / period_ns).max(1);
            let mut raw = LatencyHistogram::new();
            let mut corrected = LatencyHistogram::new();
            let mut timer = PeriodicTimer::new(monotonic_ns() + period_ns, period_ns);
            let mut skipped = 0;
            while timer.next_tick() < ticks {
                let wake = timer.wait();
                raw.record(wake.latency_ns());
                corrected.record_corrected(wake.latency_ns(), period_ns);
                skipped += wake.skipped;
            }
            BuiltinResult {
                latency: raw.total().clone(),
                latency_co: corrected.total().clone(),
                skipped,
                rt: report,
            }
        })?
        .join()
        .map_err(|_| std::io::Error::other("the baseline thread panicked"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_value_per_wake_up_and_at_least_as_many_corrected() {
        let config = ProcessRtConfig::default();
        let r = run(
            config,
            false,
            Duration::from_millis(1),
            Duration::from_millis(200),
        )
        .unwrap();
        // 200 deadlines, fewer if a stall of this shared machine skipped some.
        assert!(
            r.latency.len() + r.skipped >= 195 && r.latency.len() <= 200,
            "{}",
            r.latency.len()
        );
        assert!(r.latency_co.len() >= r.latency.len());
        assert_eq!(r.rt.policy, "SCHED_OTHER");
    }
}
