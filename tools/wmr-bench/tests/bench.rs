//! `wmr-bench` end to end, short: bench.json parses, and every ratio in it is the one computed
//! again here from the histograms the cell's files hold.

use std::process::Command;

use wmr_bench::{Trigger, comparisons, merged};
use wmr_report::bench::BenchFile;
use wmr_runtime::hlog::read_totals;

#[test]
fn a_short_bench_writes_bench_json_whose_ratios_come_from_the_measured_histograms() {
    let dir = tempfile::tempdir().unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_wmr-bench"))
        .args([
            "--duration",
            "2",
            "--blocks",
            "2",
            "--pingpong-samples",
            "300",
            "--trigger",
            "timer,sensor",
        ])
        .args(["--instance", &format!("tb{}", std::process::id())])
        .arg("--out")
        .arg(dir.path())
        .arg("--report")
        .env("WMR_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(stdout.contains("wake-up latency"), "{stdout}");
    let bench: BenchFile =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("bench.json")).unwrap())
            .unwrap();
    assert_eq!(bench.cells.len(), 2);
    assert_eq!(bench.pingpong["event"].count, 300);
    assert_eq!(bench.pingpong["busy"].count, 300);
    for cell in &bench.cells {
        let run = dir.path().join(&cell.run_dir);
        assert_eq!(cell.blocks, 2);
        assert_eq!(cell.block_run_dirs.len(), 2);
        assert_eq!(cell.block_run_dirs[0], cell.run_dir);
        // Each block's stack run and the baseline measured just before it.
        let blocks: Vec<_> = cell
            .block_run_dirs
            .iter()
            .map(|b| {
                let run = dir.path().join(b);
                let stack = read_totals(&run.join("histograms.hlog")).unwrap();
                let baselines = read_totals(&run.join(wmr_report::BASELINE_FILE)).unwrap();
                (stack, baselines)
            })
            .collect();
        let cell_dir = run.parent().unwrap();
        let pingpong = read_totals(&cell_dir.join("pingpong-event.hlog")).unwrap();
        let trigger = if cell.trigger == "timer" {
            Trigger::Timer
        } else {
            Trigger::Sensor
        };
        let stack = merged(blocks.iter().map(|(s, _)| s));
        let baselines = merged(blocks.iter().map(|(_, b)| b));
        let again = comparisons(trigger, &stack, &baselines, &pingpong);
        // The per-block ratios are each block's own.
        for (i, (block_stack, block_baselines)) in blocks.iter().enumerate() {
            let of_block = comparisons(trigger, block_stack, block_baselines, &pingpong);
            for (row, block_row) in cell.comparisons.iter().zip(&of_block) {
                let (x, y) = (row.block_ratios[i].p50, block_row.ratio.p50);
                assert!(
                    match (x, y) {
                        (Some(x), Some(y)) => (x - y).abs() <= 1e-12 * x.abs().max(1.0),
                        (x, y) => x == y,
                    },
                    "{} block {i}: {x:?} != {y:?}",
                    cell.name
                );
            }
        }
        // Equal, up to the last bit of the ratios lost in the JSON text.
        assert_eq!(again.len(), cell.comparisons.len());
        for (a, b) in again.iter().zip(&cell.comparisons) {
            assert_eq!(
                (
                    &a.metric,
                    &a.stack_histogram,
                    &a.baseline_histogram,
                    a.stack,
                    a.baseline
                ),
                (
                    &b.metric,
                    &b.stack_histogram,
                    &b.baseline_histogram,
                    b.stack,
                    b.baseline
                ),
                "{}",
                cell.name
            );
            let close = |x: Option<f64>, y: Option<f64>| match (x, y) {
                (Some(x), Some(y)) => (x - y).abs() <= 1e-12 * x.abs().max(1.0),
                (x, y) => x == y,
            };
            for (x, y) in [
                (a.ratio.p50, b.ratio.p50),
                (a.ratio.p99, b.ratio.p99),
                (a.ratio.p999, b.ratio.p999),
                (a.ratio.max, b.ratio.max),
            ] {
                assert!(close(x, y), "{}: {x:?} != {y:?}", cell.name);
            }
            let met = |c: &wmr_report::bench::Comparison| {
                c.goals.iter().map(|g| g.met).collect::<Vec<_>>()
            };
            assert_eq!(met(a), met(b), "{}", cell.name);
        }
        let wake = &cell.comparisons[0];
        assert!(wake.stack.count > 300, "{}: {wake:?}", cell.name);
        assert!(wake.baseline.count > 300, "{}: {wake:?}", cell.name);
        let r = wake.ratio.p50.unwrap();
        assert!(
            (r - wake.stack.p50_ns as f64 / wake.baseline.p50_ns as f64).abs() < 1e-12,
            "{wake:?}"
        );
        assert_eq!(wake.goals.len(), 2);
        assert_eq!(
            cell.baseline_source,
            if bench.cyclictest.is_some() {
                "cyclictest"
            } else {
                "builtin"
            }
        );
        assert!(run.join("report.md").is_file());
    }
    let sensor = &bench.cells[1];
    assert!(sensor.comparisons.iter().any(|c| c.metric == "IPC hop"));
    let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(
        md.contains("## Key table") && md.contains("idle-fifo-sensor-unpinned"),
        "{md}"
    );
}

#[test]
fn bad_arguments_are_refused_with_the_flag_and_value() {
    let output = Command::new(env!("CARGO_BIN_EXE_wmr-bench"))
        .args(["--duration", "0.5"])
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("--duration = 0.5 is not allowed"),
        "{stderr}"
    );
}

#[test]
fn blocks_shorter_than_a_second_are_refused_naming_both_flags() {
    let output = Command::new(env!("CARGO_BIN_EXE_wmr-bench"))
        .args(["--duration", "3", "--blocks", "4"])
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("--blocks = 4 is not allowed with --duration = 3: expected 1 to 3"),
        "{stderr}"
    );
}
