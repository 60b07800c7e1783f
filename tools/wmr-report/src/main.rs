//! `wmr-report RUN_DIR`: renders a run directory into `report.md` and `figures/` (PNG and SVG).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;

/// Renders a wmr-rt run directory (wmr-sim, wmr-stack, wmr-fault campaign, wmr-bench) into a
/// self-contained report.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// The run directory (or a wmr-bench directory with bench.json).
    run_dir: PathBuf,
    /// Where to write report.md and figures/ (default: the run directory).
    #[arg(long)]
    out: Option<PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    wmr_rundir::init_logging(None, "report");
    match wmr_report::render(&args.run_dir, args.out.as_deref())
        .with_context(|| format!("reporting {}", args.run_dir.display()))
    {
        Ok(rendered) => {
            println!(
                "wmr-report: {} ({} figure files)",
                rendered.report.display(),
                rendered.figures.len()
            );
            ExitCode::SUCCESS
        }
        Err(error) => {
            eprintln!("wmr-report: error: {error:#}");
            ExitCode::FAILURE
        }
    }
}
