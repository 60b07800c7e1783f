//! Latency histograms (HdrHistogram, values in ns): fixed bounds chosen up-front so that
//! recording never allocates; values outside the bounds are clamped and counted.

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

/// Smallest value resolved, ns.
pub const LOWEST_NS: u64 = 1;
/// Largest value recorded, ns (10 s); larger values are clamped to it and counted.
pub const HIGHEST_NS: u64 = 10_000_000_000;
/// Significant figures kept.
pub const SIGNIFICANT_FIGURES: u8 = 3;

/// The figures of a histogram that `summary.json` reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct HistogramSummary {
    /// Values recorded.
    pub count: u64,
    /// Smallest value, ns.
    pub min_ns: u64,
    /// Median, ns.
    pub p50_ns: u64,
    /// 90th percentile, ns.
    pub p90_ns: u64,
    /// 99th percentile, ns.
    pub p99_ns: u64,
    /// 99.9th percentile, ns.
    pub p999_ns: u64,
    /// Largest value, ns.
    pub max_ns: u64,
    /// Mean, ns.
    pub mean_ns: f64,
    /// Values that were out of range and clamped.
    pub clamped: u64,
}

/// One named latency histogram, with a running total and the current interval (for `.hlog`).
#[derive(Debug, Clone)]
pub struct LatencyHistogram {
    total: Histogram<u64>,
    interval: Histogram<u64>,
    clamped: u64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

fn empty() -> Histogram<u64> {
    let mut h = Histogram::new_with_bounds(LOWEST_NS, HIGHEST_NS, SIGNIFICANT_FIGURES)
        .unwrap_or_else(|_| unreachable!("constant bounds are valid"));
    h.auto(false);
    h
}

impl LatencyHistogram {
    /// Allocates both histograms once; recording never allocates afterwards.
    pub fn new() -> Self {
        Self {
            total: empty(),
            interval: empty(),
            clamped: 0,
        }
    }

    /// Records one value (clamped into `[LOWEST_NS, HIGHEST_NS]`).
    #[inline]
    pub fn record(&mut self, value_ns: u64) {
        let clamped = value_ns.clamp(LOWEST_NS, HIGHEST_NS);
        if clamped != value_ns && value_ns != 0 {
            self.clamped += 1;
        }
        self.total.saturating_record(clamped);
        self.interval.saturating_record(clamped);
    }

    /// Records one value with HdrHistogram's coordinated-omission correction for a loop that
    /// expects a value every `expected_interval_ns` (a stall is counted as the waits it hid).
    pub fn record_corrected(&mut self, value_ns: u64, expected_interval_ns: u64) {
        let clamped = value_ns.clamp(LOWEST_NS, HIGHEST_NS);
        if clamped != value_ns && value_ns != 0 {
            self.clamped += 1;
        }
        // In range by construction, so neither call can fail.
        let _ = self.total.record_correct(clamped, expected_interval_ns);
        let _ = self.interval.record_correct(clamped, expected_interval_ns);
    }

    /// The running total.
    pub fn total(&self) -> &Histogram<u64> {
        &self.total
    }

    /// The current interval; [`Self::reset_interval`] starts the next.
    pub fn interval(&self) -> &Histogram<u64> {
        &self.interval
    }

    /// Starts a new interval.
    pub fn reset_interval(&mut self) {
        self.interval.reset();
    }

    /// Adds a recorded interval (e.g. decoded from a snapshot) to the running total.
    pub fn add_interval(&mut self, interval: &Histogram<u64>) {
        // Same bounds on both sides, so addition cannot fail; a foreign histogram is ignored.
        let _ = self.total.add(interval);
    }

    /// Values clamped so far.
    pub fn clamped(&self) -> u64 {
        self.clamped
    }

    /// Figures of the running total.
    pub fn summary(&self) -> HistogramSummary {
        summarise(&self.total, self.clamped)
    }
}

/// Figures of any histogram.
pub fn summarise(h: &Histogram<u64>, clamped: u64) -> HistogramSummary {
    if h.is_empty() {
        return HistogramSummary {
            clamped,
            ..HistogramSummary::default()
        };
    }
    HistogramSummary {
        count: h.len(),
        min_ns: h.min(),
        p50_ns: h.value_at_quantile(0.5),
        p90_ns: h.value_at_quantile(0.9),
        p99_ns: h.value_at_quantile(0.99),
        p999_ns: h.value_at_quantile(0.999),
        max_ns: h.max(),
        mean_ns: h.mean(),
        clamped,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_clamps_and_summarises() {
        let mut h = LatencyHistogram::new();
        for v in 1..=1000u64 {
            h.record(v * 1000);
        }
        h.record(HIGHEST_NS * 10);
        let s = h.summary();
        assert_eq!(s.count, 1001);
        assert_eq!(s.clamped, 1);
        // The 501st of 1001 values is 501 us; 3 significant figures resolve it within 0.1%.
        assert!(
            (s.p50_ns as f64 - 501_000.0).abs() / 501_000.0 < 0.002,
            "{s:?}"
        );
        assert!(s.max_ns >= HIGHEST_NS && s.max_ns <= HIGHEST_NS + HIGHEST_NS / 500);
        h.reset_interval();
        assert!(h.interval().is_empty());
        assert_eq!(h.total().len(), 1001);
    }

    #[test]
    fn coordinated_omission_view_adds_the_hidden_waits() {
        let mut raw = LatencyHistogram::new();
        let mut corrected = LatencyHistogram::new();
        for _ in 0..99 {
            raw.record(10_000);
            corrected.record_corrected(10_000, 1_000_000);
        }
        // One 10 ms stall of a 1 ms loop hid 9 wake-ups.
        raw.record(10_000_000);
        corrected.record_corrected(10_000_000, 1_000_000);
        assert_eq!(raw.summary().count, 100);
        assert_eq!(corrected.summary().count, 109);
        assert!(corrected.summary().p99_ns > raw.summary().p99_ns);
    }
}
