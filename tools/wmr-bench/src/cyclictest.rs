//! cyclictest (Debian's `rt-tests`): finding it, running it with the controller's scheduling, and
//! reading its histogram output into an HdrHistogram.

use std::path::{Path, PathBuf};
use std::process::Command;

use hdrhistogram::Histogram;
use wmr_runtime::hlog::empty_total;

/// Largest latency cyclictest's histogram resolves, us; longer ones are overflows.
pub const HISTOGRAM_MAX_US: u64 = 10_000;

/// Why cyclictest's output could not be read.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ParseCyclictestError {
    /// A histogram line is not `BUCKET COUNT`.
    #[error("cyclictest output line {line}: `{text}` is not `<latency us> <count>`")]
    BadLine {
        /// 1-based line number.
        line: usize,
        /// The line.
        text: String,
    },
    /// The output has no `# Histogram` section (cyclictest ran without `-h`, or failed).
    #[error("cyclictest output has no histogram (no `# Total:` line)")]
    NoHistogram,
    /// The buckets do not add up to the total cyclictest printed (which leaves out overflows).
    #[error("cyclictest histogram buckets hold {counted} values but its total says {total}")]
    CountMismatch {
        /// Sum of the buckets.
        counted: u64,
        /// `# Total:`.
        total: u64,
    },
}

/// What one cyclictest run measured.
#[derive(Debug, Clone)]
pub struct CyclictestResult {
    /// Wake-up latency, ns: each bucket recorded at its latency (us, the resolution cyclictest
    /// prints) and each overflow at the maximum latency cyclictest reports.
    pub latency: Histogram<u64>,
    /// Values beyond [`HISTOGRAM_MAX_US`].
    pub overflows: u64,
    /// `# Max Latencies:`, us.
    pub max_us: u64,
}

fn header_value(line: &str, key: &str) -> Option<u64> {
    line.strip_prefix(key)?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// Reads the output of `cyclictest -q -h N -t 1`.
pub fn parse(output: &str) -> Result<CyclictestResult, ParseCyclictestError> {
    let mut latency = empty_total();
    let mut total = None;
    let mut overflows = 0;
    let mut max_us = 0;
    for (index, line) in output.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        if let Some(rest) = line.strip_prefix('#') {
            let rest = rest.trim();
            if let Some(v) = header_value(rest, "Total:") {
                total = Some(v);
            } else if let Some(v) = header_value(rest, "Max Latencies:") {
                max_us = v;
            } else if let Some(v) = header_value(rest, "Histogram Overflows:") {
                overflows = v;
            }
            continue;
        }
        let mut words = line.split_whitespace();
        let (Some(bucket), Some(count), None) = (words.next(), words.next(), words.next()) else {
            return Err(ParseCyclictestError::BadLine {
                line: index + 1,
                text: line.to_owned(),
            });
        };
        let (Ok(bucket_us), Ok(count)) = (bucket.parse::<u64>(), count.parse::<u64>()) else {
            return Err(ParseCyclictestError::BadLine {
                line: index + 1,
                text: line.to_owned(),
            });
        };
        if count > 0 {
            // Auto-resizing histogram: recording cannot fail.
            let _ = latency.record_n((bucket_us * 1000).max(1), count);
        }
    }
    let total = total.ok_or(ParseCyclictestError::NoHistogram)?;
    // cyclictest's total counts the buckets only; the overflows come on top of it.
    if latency.len() != total {
        return Err(ParseCyclictestError::CountMismatch {
            counted: latency.len(),
            total,
        });
    }
    if overflows > 0 {
        let _ = latency.record_n((max_us * 1000).max(1), overflows);
    }
    Ok(CyclictestResult {
        latency,
        overflows,
        max_us,
    })
}

/// cyclictest on `PATH`, if any.
pub fn find() -> Option<PathBuf> {
    crate::find_on_path("cyclictest")
}

/// The first line of `cyclictest --help` (its version), if it runs.
pub fn version(binary: &Path) -> Option<String> {
    let out = Command::new(binary).arg("--help").output().ok()?;
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    text.lines().next().map(|l| l.trim().to_owned())
}

/// The arguments that run cyclictest like the controller's loop: one thread, the same policy and
/// priority (`priority` `None`: SCHED_OTHER), the same CPU, the same period, memory locked, for
/// `duration_s`. `--laptop` keeps it from holding `/dev/cpu_dma_latency` at 0, which the stack
/// does not do either (it would flatter the baseline).
pub fn arguments(
    priority: Option<u8>,
    cpu: Option<usize>,
    period_us: u64,
    duration_s: f64,
) -> Vec<String> {
    let mut args = vec![
        "-q".to_owned(),
        "-m".to_owned(),
        "--laptop".to_owned(),
        "-t".to_owned(),
        "1".to_owned(),
        format!("-i{period_us}"),
        format!("-D{}s", duration_s.ceil().max(1.0) as u64),
        format!("-h{HISTOGRAM_MAX_US}"),
    ];
    match priority {
        Some(p) => args.extend(["--policy=fifo".to_owned(), format!("-p{p}")]),
        None => args.extend(["--policy=other".to_owned(), "-p0".to_owned()]),
    }
    if let Some(cpu) = cpu {
        args.push(format!("-a{cpu}"));
    }
    args
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Shape of cyclictest 2.40's `-q -h 2000 -t 1` output (buckets shortened): the total is the
    /// sum of the buckets, the overflow (one wake-up 2639 us late) comes on top.
    const OUTPUT: &str = "# /dev/cpu_dma_latency set to 0us
000000 000000
000009 000001
000011 000003
000012 000102
000013 000890
000100 000002
001999 000000
# Histogram
# Total: 000000998
# Min Latencies: 00009
# Avg Latencies: 00021
# Max Latencies: 02639
# Histogram Overflows: 00001
# Histogram Overflow at cycle number:
# Thread 0: 00431
";

    #[test]
    fn buckets_and_overflows_become_a_histogram_of_the_same_total() {
        let r = parse(OUTPUT).unwrap();
        assert_eq!(r.latency.len(), 999);
        assert_eq!(r.overflows, 1);
        assert_eq!(r.max_us, 2639);
        assert_eq!(r.latency.min(), 9000);
        // 890 of 999 at 13 us: the median.
        assert!(
            r.latency
                .equivalent(r.latency.value_at_quantile(0.5), 13_000)
        );
        // The overflow is recorded at the maximum.
        assert!(r.latency.equivalent(r.latency.max(), 2_639_000));
    }

    #[test]
    fn bad_output_is_refused_with_the_line() {
        assert_eq!(
            parse("000001 000002\nnot a line\n# Total: 2\n").unwrap_err(),
            ParseCyclictestError::BadLine {
                line: 2,
                text: "not a line".into()
            }
        );
        assert_eq!(
            parse("000001 000002\n").unwrap_err(),
            ParseCyclictestError::NoHistogram
        );
        assert!(matches!(
            parse("000001 000002\n# Total: 5\n").unwrap_err(),
            ParseCyclictestError::CountMismatch {
                counted: 2,
                total: 5
            }
        ));
    }

    #[test]
    fn arguments_follow_the_controller() {
        let a = arguments(Some(80), Some(1), 1000, 10.0);
        for expected in [
            "--policy=fifo",
            "-p80",
            "-a1",
            "-i1000",
            "-D10s",
            "-t",
            "-m",
            "--laptop",
        ] {
            assert!(
                a.iter().any(|x| x == expected),
                "{expected} missing from {a:?}"
            );
        }
        let b = arguments(None, None, 1000, 2.5);
        assert!(b.iter().any(|x| x == "--policy=other") && b.iter().any(|x| x == "-p0"));
        assert!(b.iter().any(|x| x == "-D3s"));
        assert!(!b.iter().any(|x| x.starts_with("-a")));
    }
}
