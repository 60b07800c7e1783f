//! `wmr-sim`: runs a scenario's closed loop offline, deterministically, and writes
//! `trajectory.csv` and `summary.json`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use wmr_config::{Scenario, TimingConfig};
use wmr_controller::DynamicLaw;

/// Deterministic offline closed-loop simulator of the wmr-rt robot and controller.
#[derive(Debug, Parser)]
#[command(version, about, args_conflicts_with_subcommands = true)]
struct Args {
    /// `sweep SPEC.toml --out DIR`: many runs with the model changed (docs/simulator.md).
    #[command(subcommand)]
    command: Option<Command>,
    /// Built-in scenario: paper (default), nodist, sin, driver24v.
    #[arg(long, conflicts_with = "config")]
    scenario: Option<String>,
    /// Scenario file (TOML; keys documented in config/README.md).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Simulated time, s (default: the scenario's timing.duration_s; at most 1e6: rows are streamed
    /// to trajectory.csv, never kept in memory).
    #[arg(long, allow_negative_numbers = true)]
    duration: Option<f64>,
    /// Run directory (default: runs/sim/<scenario>-<law>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Dynamic law, overriding the scenario's controller.law: asmc, smc, tanh or asmc-robust.
    #[arg(long, value_parser = DynamicLaw::parse)]
    law: Option<DynamicLaw>,
    /// Follow this trajectory (CSV of `t, x, y[, phi]` of point C, docs/missions.md) instead of
    /// the scenario's reference, as `[reference] kind = "trajectory"` would; a CSV of waypoints
    /// (`x, y[, phi]`, no time column) is planned as `kind = "path"` under the scenario's
    /// `max_*` keys. The robot starts on the file's first pose (point C's first position, the
    /// initial heading).
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Print nothing but errors.
    #[arg(long, global = true)]
    quiet: bool,
    /// Render the run directory into report.md and figures/ (wmr-report) at the end.
    #[arg(long)]
    report: bool,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Runs a robustness sweep: a grid or a seeded Monte-Carlo of model (or robot) parameters,
    /// each sample with every law of the spec, on `--jobs` threads; writes sweep.csv and
    /// summary.json (same spec, same files, whatever --jobs).
    Sweep {
        /// The spec (config/sweeps/*.toml).
        spec: PathBuf,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Threads (default: every CPU).
        #[arg(long)]
        jobs: Option<usize>,
        /// Run only slice I of N (`I/N`, from 0: the runs whose number is I modulo N), for a
        /// batch scheduler's array of jobs; `--merge` joins the slices.
        #[arg(long, conflicts_with = "merge")]
        shard: Option<String>,
        /// Join the `sweep.csv` of these shard directories (each run exactly once) into `--out`
        /// instead of running anything.
        #[arg(long, num_args = 1..)]
        merge: Vec<PathBuf>,
        /// Write run N of the sweep in full (trajectory.csv, summary.json) into `--out` instead
        /// of running the sweep: to look at one run (the worst, say) with wmr-report.
        #[arg(long, conflicts_with_all = ["merge", "shard"])]
        run: Option<usize>,
    },
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("wmr-sim: error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

fn run() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("WMR_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    if let Some(Command::Sweep {
        spec,
        out,
        jobs,
        shard,
        merge,
        run,
    }) = &args.command
    {
        if let Some(index) = run {
            return sweep_run(spec, *index, out, args.quiet);
        }
        return sweep(spec, out, *jobs, shard.as_deref(), merge, args.quiet);
    }
    let (mut scenario, _) = match &args.reference {
        None => Scenario::load(args.config.as_deref(), args.scenario.as_deref())?,
        Some(file) => {
            let (mut scenario, origin) = Scenario::load_with_trajectory(
                args.config.as_deref(),
                args.scenario.as_deref(),
                file,
            )?;
            // The scenario's start was made for its own reference: the robot starts on the file's.
            if let Some(trajectory) = &scenario.reference.trajectory {
                let [x, y] = trajectory.motion(0.0, &mut 0).position;
                scenario.plant.initial_pose = [x, y, trajectory.initial_heading_rad()];
            }
            (scenario, origin)
        }
    };
    if let Some(law) = args.law {
        scenario.controller.law = law;
    }
    let duration_s = args.duration.unwrap_or(scenario.timing.duration_s);
    TimingConfig::check_duration("--duration", duration_s)?;
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs/sim").join(format!(
            "{}-{}",
            scenario.name,
            scenario.controller.law.name()
        ))
    });
    tracing::info!(scenario = %scenario, duration_s, "simulating");
    let summary = wmr_sim::simulate_to_dir(&scenario, duration_s, &out)?;
    let mut ran = scenario.clone();
    ran.timing.duration_s = duration_s;
    wmr_report::record_run_context(&out, &ran.to_toml_string()?)?;
    if !args.quiet {
        let s = &summary;
        println!(
            "wmr-sim: scenario {} ({} law), {} s, {} steps",
            s.scenario, s.law, s.duration_s, s.steps
        );
        if let Some(trajectory) = &scenario.reference.trajectory {
            let (v, w) = trajectory.speed_bounds();
            println!(
                "  reference        {:?} from {}: {:.2} s, |v| up to {v:.3} m/s, |w| up to {w:.3} rad/s",
                scenario.reference.kind,
                scenario.reference.file.as_deref().unwrap_or("?"),
                trajectory.duration_s()
            );
        }
        println!("  IAE              [{:.4}, {:.4}]", s.iae[0], s.iae[1]);
        println!(
            "  final pose error [{:.3e} m, {:.3e} m, {:.3e} rad]",
            s.final_pose_error[0], s.final_pose_error[1], s.final_pose_error[2]
        );
        println!("  max |u|          {:.3} V", s.max_abs_voltage_v);
        println!(
            "  chattering       [{:.3}, {:.3}] V/s (total variation of u per second)",
            s.chattering_v_per_s[0], s.chattering_v_per_s[1]
        );
        println!(
            "  wall time        {:.2} ms ({:.0}x real time)",
            s.wall_time_s * 1e3,
            s.real_time_factor
        );
        println!("  written to       {}", out.display());
    }
    if args.report {
        let rendered = wmr_report::render(&out, None)
            .with_context(|| format!("reporting {}", out.display()))?;
        if !args.quiet {
            println!("  report           {}", rendered.report.display());
        }
    }
    Ok(())
}

/// `wmr-sim sweep SPEC --run N --out DIR`: one run of a sweep, in full.
fn sweep_run(
    spec: &std::path::Path,
    index: usize,
    out: &std::path::Path,
    quiet: bool,
) -> anyhow::Result<()> {
    let sweep = wmr_sim::sweep::Sweep::from_file(spec)?;
    let (scenario, summary) = wmr_sim::sweep::write_one(&sweep, index, out)?;
    let mut ran = scenario;
    ran.timing.duration_s = sweep.duration_s;
    wmr_report::record_run_context(out, &ran.to_toml_string()?)?;
    if !quiet {
        println!(
            "wmr-sim sweep: run {index} ({} law), IAE [{:.4}, {:.4}], {}; written to {}",
            summary.law,
            summary.iae[0],
            summary.iae[1],
            summary.tracking,
            out.display()
        );
    }
    Ok(())
}

/// Writes the sweep's report and figures (wmr-report) beside its files.
fn sweep_report(out: &std::path::Path, quiet: bool) -> anyhow::Result<()> {
    let rendered =
        wmr_report::render(out, None).with_context(|| format!("reporting {}", out.display()))?;
    if !quiet {
        println!("  report: {}", rendered.report.display());
    }
    Ok(())
}

fn sweep(
    spec: &std::path::Path,
    out: &std::path::Path,
    jobs: Option<usize>,
    shard: Option<&str>,
    merge: &[PathBuf],
    quiet: bool,
) -> anyhow::Result<()> {
    use wmr_sim::sweep::{self as sw, Shard};
    let sweep = sw::Sweep::from_file(spec)?;
    if !merge.is_empty() {
        let rows = sw::merge(&sweep, merge)?;
        sw::write(&sweep, &rows, out)?;
        if !quiet {
            println!(
                "wmr-sim sweep: {} runs merged from {} shards into {}",
                rows.len(),
                merge.len(),
                out.display()
            );
        }
        return sweep_report(out, quiet);
    }
    let shard = shard.map(Shard::parse).transpose()?.unwrap_or(Shard::WHOLE);
    let jobs = match jobs {
        Some(0) => anyhow::bail!("--jobs = 0 is not allowed: expected at least 1"),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let start = std::time::Instant::now();
    // A progress bar on a terminal only (a batch job's log gets the closing line alone).
    let bar = (!quiet && std::io::IsTerminal::is_terminal(&std::io::stderr())).then(|| {
        let bar = indicatif::ProgressBar::new(sw::runs_in(&sweep, shard) as u64);
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} runs, {per_sec}, {eta} left",
        ) {
            bar.set_style(style);
        }
        bar
    });
    let rows = sw::run_shard(&sweep, jobs, shard, &|| {
        if let Some(bar) = &bar {
            bar.inc(1);
        }
    })?;
    if let Some(bar) = &bar {
        bar.finish_and_clear();
    }
    sw::write(&sweep, &rows, out)?;
    if !quiet {
        let wall = start.elapsed().as_secs_f64();
        let diverged = rows.iter().filter(|r| r.diverged).count();
        println!(
            "wmr-sim sweep: {} runs of {} s on {jobs} thread(s) in {wall:.1} s ({:.1} runs/s), {diverged} diverged; written to {}",
            rows.len(),
            sweep.duration_s,
            rows.len() as f64 / wall.max(1e-9),
            out.display()
        );
    }
    sweep_report(out, quiet)
}
