//! The sweep's speed against plain runs, side by side on this machine (issue 15, item 2):
//!
//! ```text
//! cargo build --release && cargo bench --bench sweep_speed -- [SPEC] [PLAIN_RUNS]
//! ```
//!
//! `SPEC` defaults to `config/sweeps/k_e-grid.toml`, `PLAIN_RUNS` (how many of its runs the plain
//! baselines run) to 20. Measures, in runs per second:
//! - the sweep (`wmr_sim::sweep::run`) on 1 thread and on every CPU, and checks both give the
//!   same rows;
//! - **plain runs in process**, as many at a time as there are CPUs: each run of the sweep as
//!   `wmr_sim::simulate` runs it (its own reference, every row built and kept in memory, no file:
//!   the criterion benchmark `wmr_sim/paper_100s` the issue's figures come from);
//! - **plain `wmr-sim` processes**, as many at a time as there are CPUs (`wmr-sim sweep SPEC --run
//!   N`: what a user running one `wmr-sim` per case gets, `trajectory.csv` and `run.mcap`
//!   written), when `target/release/wmr-sim` is built.
//!
//! Prints the table, the sweep's ratio to each baseline and its scaling from 1 thread to all,
//! with the machine. It asserts nothing but the equal rows (it measures; not in CI).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use wmr_rt::sim::sweep::{self, Sweep};

fn main() -> anyhow::Result<()> {
    // `cargo bench` passes `--bench`; everything else is ours.
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let spec = args
        .first()
        .map_or_else(|| root.join("config/sweeps/k_e-grid.toml"), PathBuf::from);
    let plain_runs: usize = match args.get(1) {
        Some(n) => n.parse()?,
        None => 20,
    };
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let sweep = Sweep::from_file(&spec)?;
    let runs = sweep.samples.len();
    let plain_runs = plain_runs.clamp(1, runs);

    let timed = |f: &dyn Fn() -> anyhow::Result<()>| -> anyhow::Result<f64> {
        let start = Instant::now();
        f()?;
        Ok(start.elapsed().as_secs_f64())
    };
    let start = Instant::now();
    let one_rows = sweep::run(&sweep, 1)?;
    let one_s = start.elapsed().as_secs_f64();
    let all_s = timed(&|| {
        let rows = sweep::run(&sweep, cpus)?;
        anyhow::ensure!(
            // Debug text: NaN figures (diverged runs) compare equal, every value round-trips.
            format!("{rows:?}") == format!("{one_rows:?}"),
            "the sweep on 1 and on {cpus} threads gave different rows"
        );
        Ok(())
    })?;
    let in_process_s = timed(&|| parallel(plain_runs, cpus, |i| plain_in_process(&sweep, i)))?;
    let binary = root.join("target/release/wmr-sim");
    let processes_s = if binary.is_file() {
        let out = tempfile::tempdir()?;
        Some(timed(&|| {
            parallel(plain_runs, cpus, |i| {
                plain_process(&binary, &spec, i, out.path())
            })
        })?)
    } else {
        None
    };

    let rate = |n: usize, s: f64| n as f64 / s;
    let (one, all) = (rate(runs, one_s), rate(runs, all_s));
    let in_process = rate(plain_runs, in_process_s);
    let machine = machine();
    println!("machine: {machine}");
    println!("spec: {} ({runs} runs)", spec.display());
    println!("| | runs/s |");
    println!("|---|---|");
    println!("| sweep, 1 thread | {one:.1} |");
    println!("| sweep, {cpus} threads | {all:.1} |");
    println!(
        "| plain runs in process (`wmr_sim::simulate`), {cpus} at a time ({plain_runs} runs) | {in_process:.1} |"
    );
    if let Some(s) = processes_s {
        println!(
            "| plain `wmr-sim` processes, {cpus} at a time ({plain_runs} runs) | {:.1} |",
            rate(plain_runs, s)
        );
    }
    println!(
        "sweep / plain in process: {:.2}x; {cpus} threads / 1 thread: {:.2}x",
        all / in_process,
        all / one
    );
    if let Some(s) = processes_s {
        println!(
            "sweep / plain wmr-sim processes: {:.2}x",
            all / rate(plain_runs, s)
        );
    }
    println!(
        "{runs} runs: {all_s:.1} s on {cpus} threads; as plain runs in process about {:.0} s",
        runs as f64 / in_process
    );
    Ok(())
}

/// Runs `f(0..n)` on `threads` threads, each taking the next index.
fn parallel(
    n: usize,
    threads: usize,
    f: impl Fn(usize) -> anyhow::Result<()> + Sync,
) -> anyhow::Result<()> {
    let next = AtomicUsize::new(0);
    std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| {
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        if i >= n {
                            return Ok(());
                        }
                        f(i)?;
                    }
                })
            })
            .collect();
        workers
            .into_iter()
            .try_for_each(|w| w.join().map_err(|_| anyhow::anyhow!("a worker panicked"))?)
    })
}

/// Run `index` of the sweep as a plain simulation: its own reference, every row kept.
fn plain_in_process(sweep: &Sweep, index: usize) -> anyhow::Result<()> {
    let sample = &sweep.samples[index];
    let scenario = sweep.scenario(sample);
    let options = wmr_rt::sim::RunOptions {
        perturbations: sweep.perturbations(sample),
        ..wmr_rt::sim::RunOptions::default()
    };
    let mut rows = Vec::new();
    wmr_rt::sim::simulate_with(&scenario, sweep.duration_s, &options, |chunk| {
        rows.extend_from_slice(chunk);
        Ok(())
    })?;
    std::hint::black_box(rows);
    Ok(())
}

/// Run `index` of the sweep as one `wmr-sim` process writing its run directory.
fn plain_process(binary: &Path, spec: &Path, index: usize, out: &Path) -> anyhow::Result<()> {
    let status = std::process::Command::new(binary)
        .arg("sweep")
        .arg(spec)
        .args(["--run", &index.to_string(), "--quiet", "--out"])
        .arg(out.join(index.to_string()))
        .status()?;
    anyhow::ensure!(status.success(), "wmr-sim --run {index} failed: {status}");
    std::fs::remove_dir_all(out.join(index.to_string()))?;
    Ok(())
}

/// The CPU model, CPU count, kernel and virtualisation, from the project's machine probe.
fn machine() -> String {
    let m = wmr_rundir::machine::MachineInfo::probe();
    format!(
        "{}, {} CPUs, {}, {}",
        m.cpu_model,
        m.logical_cpus,
        m.kernel_release,
        m.virtualization_text()
    )
}
