//! The arithmetic of the key table: a stack histogram against a baseline histogram, percentile by
//! percentile, and the goals held against the ratios. Pure, so that a test can feed it known
//! histograms and check every number.

use hdrhistogram::Histogram;
use wmr_report::bench::{Comparison, Goal, Ratios};
use wmr_runtime::histogram::{HistogramSummary, summarise};

/// `stack / baseline`, or `None` when the baseline is 0 (or either side recorded nothing).
pub fn ratio(stack_ns: u64, baseline_ns: u64, counts: (u64, u64)) -> Option<f64> {
    (baseline_ns > 0 && counts.0 > 0 && counts.1 > 0).then(|| stack_ns as f64 / baseline_ns as f64)
}

/// Per-percentile ratios of two sets of figures.
pub fn ratios(stack: &HistogramSummary, baseline: &HistogramSummary) -> Ratios {
    let counts = (stack.count, baseline.count);
    Ratios {
        p50: ratio(stack.p50_ns, baseline.p50_ns, counts),
        p99: ratio(stack.p99_ns, baseline.p99_ns, counts),
        p999: ratio(stack.p999_ns, baseline.p999_ns, counts),
        max: ratio(stack.max_ns, baseline.max_ns, counts),
    }
}

/// A goal to hold a comparison against: the ratio at `percentile` (`p50`, `p99`, `p999`, `max`)
/// at most `limit`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GoalSpec {
    /// Which percentile.
    pub percentile: &'static str,
    /// Largest ratio that meets it.
    pub limit: f64,
}

/// The controller's wake-up latency p50 and p99 within 1.1x of the baseline (issue 5's goal).
pub const WAKEUP_GOALS: [GoalSpec; 2] = [
    GoalSpec {
        percentile: "p50",
        limit: 1.1,
    },
    GoalSpec {
        percentile: "p99",
        limit: 1.1,
    },
];

/// The stack's IPC hop p50 within 1.5x of raw iceoryx2's.
pub const IPC_GOALS: [GoalSpec; 1] = [GoalSpec {
    percentile: "p50",
    limit: 1.5,
}];

fn pick(r: &Ratios, percentile: &str) -> Option<f64> {
    match percentile {
        "p50" => r.p50,
        "p99" => r.p99,
        "p999" => r.p999,
        "max" => r.max,
        _ => None,
    }
}

/// Compares two histograms and holds the ratios against `goals`.
pub fn compare(
    metric: &str,
    stack_name: &str,
    stack: &Histogram<u64>,
    baseline_name: &str,
    baseline: &Histogram<u64>,
    goals: &[GoalSpec],
) -> Comparison {
    let stack_p = summarise(stack, 0);
    let baseline_p = summarise(baseline, 0);
    let ratio = ratios(&stack_p, &baseline_p);
    let goals = goals
        .iter()
        .map(|g| {
            let measured = pick(&ratio, g.percentile);
            Goal {
                description: format!(
                    "{metric} {} within {}x of the baseline",
                    g.percentile, g.limit
                ),
                percentile: g.percentile.to_owned(),
                limit: g.limit,
                ratio: measured,
                met: measured.is_some_and(|r| r <= g.limit),
            }
        })
        .collect();
    Comparison {
        metric: metric.to_owned(),
        stack_histogram: stack_name.to_owned(),
        baseline_histogram: baseline_name.to_owned(),
        stack: stack_p,
        baseline: baseline_p,
        ratio,
        block_ratios: Vec::new(),
        goals,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmr_runtime::hlog::empty_total;

    /// `n` values of `v` ns each.
    fn filled(values: &[(u64, u64)]) -> Histogram<u64> {
        let mut h = empty_total();
        for &(v, n) in values {
            h.record_n(v, n).unwrap();
        }
        h
    }

    #[test]
    fn ratios_come_from_the_percentiles_of_both_histograms() {
        // Stack: 900 values at 22 us, 95 at 60 us, 4 at 300 us, 1 at 2 ms.
        let stack = filled(&[(22_000, 900), (60_000, 95), (300_000, 4), (2_000_000, 1)]);
        // Baseline: 900 at 20 us, 95 at 50 us, 4 at 100 us, 1 at 1 ms.
        let baseline = filled(&[(20_000, 900), (50_000, 95), (100_000, 4), (1_000_000, 1)]);
        let c = compare(
            "wake-up latency",
            "controller.wakeup_latency",
            &stack,
            "baseline.cyclictest",
            &baseline,
            &WAKEUP_GOALS,
        );
        // 3 significant figures: every value here is exactly representable within 0.1%.
        let near = |a: Option<f64>, b: f64| (a.unwrap() - b).abs() < 0.003 * b;
        assert_eq!(c.stack.count, 1000);
        assert!(near(c.ratio.p50, 22.0 / 20.0), "{:?}", c.ratio);
        assert!(near(c.ratio.p99, 60.0 / 50.0), "{:?}", c.ratio);
        assert!(near(c.ratio.p999, 300.0 / 100.0), "{:?}", c.ratio);
        assert!(near(c.ratio.max, 2.0), "{:?}", c.ratio);
        // p50 ratio 1.10 (within 1.1 up to the histogram's resolution), p99 1.2: not met.
        assert_eq!(c.goals.len(), 2);
        assert_eq!(c.goals[1].percentile, "p99");
        assert!(!c.goals[1].met);
        assert!(near(c.goals[1].ratio, 1.2));
    }

    #[test]
    fn a_goal_is_met_at_or_below_its_limit_and_never_without_a_baseline() {
        let stack = filled(&[(10_000, 100)]);
        let baseline = filled(&[(10_000, 100)]);
        let c = compare("ipc hop", "a", &stack, "b", &baseline, &IPC_GOALS);
        assert_eq!(c.ratio.p50, Some(1.0));
        assert!(c.goals[0].met);
        let empty = empty_total();
        let none = compare("ipc hop", "a", &stack, "b", &empty, &IPC_GOALS);
        assert_eq!(none.ratio, Ratios::default());
        assert!(!none.goals[0].met);
        assert_eq!(ratio(5, 0, (1, 1)), None);
        assert_eq!(ratio(5, 10, (1, 1)), Some(0.5));
    }
}
