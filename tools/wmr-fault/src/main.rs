//! `wmr-fault`: injects faults into a running wmr-rt instance, or runs a whole campaign of them
//! and says, with measured figures, whether the stack behaved.
//!
//! - `kill PROCESS`, `stop PROCESS --for D`: signals (SIGKILL; SIGSTOP then SIGCONT).
//! - `delay PROCESS --for-ticks N --by D`, `corrupt sensor --ticks N`: requests on the instance's
//!   `requests` topic, honoured only when the stack runs with `runtime.fault_injection = true`
//!   (`--fault-injection`); the loop answers with a `FaultInjected` or `RequestRefused` event.
//! - `hog --cpus N --for D`: busy threads in this process.
//! - `campaign FILE`: runs the stack, injects the listed faults, prints the verdict table, writes
//!   `verdicts.json` to the run directory, and exits non-zero when a check failed.

mod campaign;
mod inject;

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use inject::{CorruptionMode, Target, parse_delay, parse_duration, parse_fault_ticks};
use wmr_runtime::{Instance, exit_on_error};

/// Fault injection for the wmr-rt stack.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// Stack instance to act on.
    #[arg(long, global = true, default_value = wmr_runtime::DEFAULT_INSTANCE)]
    instance: String,
    /// Log filter (tracing env-filter syntax); default from `WMR_LOG`, else `info`.
    #[arg(long, global = true)]
    log: Option<String>,
    #[command(subcommand)]
    command: Commands,
}

/// The streams that can be corrupted.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum Stream {
    /// The plant's sensor samples.
    Sensor,
    /// The controller's commands.
    Command,
}

#[derive(Debug, Subcommand)]
enum Commands {
    /// `kill -9` a process of the instance.
    Kill {
        /// plant, controller or logger.
        process: Target,
    },
    /// SIGSTOP a process, then SIGCONT it after `--for`.
    Stop {
        /// plant, controller or logger.
        process: Target,
        /// How long it stays stopped (e.g. 50ms, 0.5s).
        #[arg(long = "for", value_parser = parse_duration)]
        duration: Duration,
    },
    /// Extra compute time inside a loop for some iterations (needs fault injection enabled).
    Delay {
        /// plant or controller.
        process: Target,
        /// Iterations delayed (1 to 1000000).
        #[arg(long, value_parser = parse_fault_ticks)]
        for_ticks: u64,
        /// Extra time per iteration (e.g. 1.5ms; above 0, at most 100ms).
        #[arg(long, value_parser = parse_delay)]
        by: Duration,
    },
    /// Corrupted sensor samples or commands (needs fault injection enabled).
    Corrupt {
        /// The stream: sensor (published by the plant) or command (by the controller).
        stream: Stream,
        /// Samples corrupted (1 to 1000000).
        #[arg(long, value_parser = parse_fault_ticks)]
        ticks: u64,
        /// nan, out-of-range (the values), seq-backwards or future-stamp (the header).
        #[arg(long, value_enum, default_value = "nan")]
        mode: CorruptionMode,
    },
    /// Load CPUs with busy threads.
    Hog {
        /// Busy threads.
        #[arg(long, default_value_t = 2)]
        cpus: usize,
        /// How long (e.g. 2s).
        #[arg(long = "for", value_parser = parse_duration)]
        duration: Duration,
    },
    /// Run the stack with a campaign of faults and print the verdicts.
    Campaign {
        /// Campaign file (TOML; see config/campaigns/default.toml).
        file: PathBuf,
        /// Run directory (default: runs/<instance>-campaign).
        #[arg(long, visible_alias = "out")]
        run_dir: Option<PathBuf>,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    wmr_runtime::init_logging(cli.log.as_deref(), "fault");
    let mut failed_checks = false;
    let code = exit_on_error("wmr-fault", || {
        failed_checks = run(&cli)?;
        Ok(())
    });
    if failed_checks {
        return ExitCode::from(2);
    }
    code
}

/// Returns whether a campaign check failed.
fn run(cli: &Cli) -> anyhow::Result<bool> {
    let instance = Instance::new(&cli.instance).context("--instance")?;
    let name = instance.name();
    match &cli.command {
        Commands::Kill { process } => {
            inject::kill(name, *process)?;
            println!(
                "wmr-fault: killed wmr-{} of instance {name}",
                process.name()
            );
        }
        Commands::Stop { process, duration } => {
            inject::stop(name, *process, *duration)?;
            println!(
                "wmr-fault: stopped wmr-{} of instance {name} for {duration:?}, then continued it",
                process.name()
            );
        }
        Commands::Delay {
            process,
            for_ticks,
            by,
        } => {
            inject::delay(&instance, *process, *for_ticks, *by)?;
            println!(
                "wmr-fault: asked wmr-{} to add {by:?} to each of its next {for_ticks} iterations \
                 (accepted)",
                process.name()
            );
        }
        Commands::Corrupt {
            stream,
            ticks,
            mode,
        } => {
            let target = match stream {
                Stream::Sensor => Target::Plant,
                Stream::Command => Target::Controller,
            };
            inject::corrupt(&instance, target, *ticks, *mode)?;
            println!(
                "wmr-fault: asked the {target:?} to corrupt its next {ticks} samples ({mode:?}) \
                 (accepted)"
            );
        }
        Commands::Hog { cpus, duration } => {
            wmr_runtime::load::CpuHog::start(*cpus, *duration).join();
            println!("wmr-fault: loaded {cpus} CPUs for {duration:?}");
        }
        Commands::Campaign { file, run_dir } => {
            let campaign = campaign::Campaign::from_file(file)?;
            let run_dir = run_dir
                .clone()
                .unwrap_or_else(|| Path::new("runs").join(format!("{name}-campaign")));
            let verdicts = campaign::run(&campaign, &instance, &run_dir, cli.log.as_deref())?;
            campaign::print_table(&verdicts);
            let failed = verdicts.iter().filter(|v| !v.pass).count();
            println!(
                "wmr-fault: campaign {}: {} checks, {failed} failed; verdicts in {}",
                campaign.name,
                verdicts.len(),
                run_dir.join("verdicts.json").display()
            );
            return Ok(failed > 0);
        }
    }
    Ok(false)
}
