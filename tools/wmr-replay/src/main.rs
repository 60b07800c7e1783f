//! `wmr-replay RUN_DIR`: replays a recorded run's controller inputs through the control law and
//! compares every command bit for bit (exit 1 on a divergence); with `--law` or `--config`,
//! writes the counterfactual commands of another law or gains on the same inputs.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use wmr_config::Scenario;
use wmr_controller::DynamicLaw;
use wmr_replay::{Recorded, replay, this_version};

/// Replays a wmr-rt run (its run.mcap, or a black-box dump) through the controller library.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// The run directory, or an MCAP recording (a black-box dump).
    run: PathBuf,
    /// Replay through another dynamic law, asmc, smc, tanh or asmc-robust (a counterfactual:
    /// nothing is compared).
    #[arg(long, value_parser = DynamicLaw::parse)]
    law: Option<DynamicLaw>,
    /// Replay through another scenario's controller (its gains, limits and law; a
    /// counterfactual).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where a counterfactual's commands go (CSV; default: replay.csv beside the recording).
    #[arg(long)]
    out: Option<PathBuf>,
}

fn main() -> ExitCode {
    match run() {
        Ok(code) => code,
        Err(error) => {
            eprintln!("wmr-replay: error: {error:#}");
            ExitCode::from(2)
        }
    }
}

fn run() -> anyhow::Result<ExitCode> {
    let args = Args::parse();
    let recorded = Recorded::open(&args.run)?;
    let path = recorded.run.path().to_owned();
    if recorded.program_version() != this_version() {
        println!(
            "wmr-replay: note: {} was recorded by {}; this is {}: a divergence may be the program's",
            path.display(),
            recorded.program_version(),
            this_version()
        );
    }
    for cut in &recorded.run.cuts {
        println!("wmr-replay: note: {cut}: replaying what it holds");
    }
    if !recorded.run.missing.is_empty() {
        println!(
            "wmr-replay: note: recording files gone (removed for the disk budget): {}",
            recorded.run.missing.join(", ")
        );
    }
    if let Some(dir) = args.run.is_dir().then_some(&args.run)
        && let Ok(on_disk) = std::fs::read_to_string(dir.join("scenario.toml"))
        && Some(&on_disk) != recorded.run.metadata.get("scenario_toml")
    {
        println!(
            "wmr-replay: note: {} differs from the scenario recorded in {}: replaying the recorded one",
            dir.join("scenario.toml").display(),
            path.display()
        );
    }
    let counterfactual = args.law.is_some() || args.config.is_some();
    if !counterfactual {
        let report = replay(&recorded, &recorded.scenario, true, |_, _| {})?;
        println!(
            "wmr-replay: {}: {} records compared ({} controller process(es), {} warm start(s), {} parameter change(s), {} without a call, {} gap(s) resumed after{})",
            path.display(),
            report.compared,
            report.controllers,
            report.warm_starts,
            report.parameter_changes,
            report.skipped,
            report.gaps,
            if report.resumed_mid_run {
                "; it begins mid-run: resumed from its first record's state"
            } else {
                ""
            }
        );
        return Ok(match report.divergence {
            None => {
                println!("  every command and state bit-identical to the recording");
                ExitCode::SUCCESS
            }
            Some(d) => {
                println!(
                    "  first divergence at tick {} (record {}): {} recorded {:e}, replayed {:e}",
                    d.tick, d.record, d.field, d.recorded, d.replayed
                );
                ExitCode::FAILURE
            }
        });
    }
    let mut scenario = match &args.config {
        Some(config) => Scenario::from_file(config)?,
        None => recorded.scenario.clone(),
    };
    if let Some(law) = args.law {
        scenario.controller.law = law;
    }
    if scenario.controller != recorded.scenario.controller
        || scenario.nominal_model() != recorded.scenario.nominal_model()
    {
        println!(
            "wmr-replay: the controller differs from the recorded one ({} law against {}): writing the counterfactual commands",
            scenario.controller.law.name(),
            recorded.scenario.controller.law.name()
        );
    }
    let out = args
        .out
        .unwrap_or_else(|| path.with_file_name("replay.csv"));
    let mut csv =
        csv::Writer::from_path(&out).with_context(|| format!("creating {}", out.display()))?;
    csv.write_record([
        "tick",
        "recorded_u_r",
        "recorded_u_l",
        "replayed_u_r",
        "replayed_u_l",
        "recorded_mode",
        "replayed_mode",
    ])?;
    let mut failed = None;
    let report = replay(&recorded, &scenario, false, |recorded, replayed| {
        if failed.is_some() {
            return;
        }
        let row = [
            recorded.tick.to_string(),
            format!("{}", recorded.voltage_v[0]),
            format!("{}", recorded.voltage_v[1]),
            format!("{}", replayed.voltage_v[0]),
            format!("{}", replayed.voltage_v[1]),
            recorded.mode.to_string(),
            replayed.mode.to_string(),
        ];
        if let Err(e) = csv.write_record(&row) {
            failed = Some(e);
        }
    })?;
    if let Some(e) = failed {
        return Err(e).with_context(|| format!("writing {}", out.display()));
    }
    csv.flush()
        .with_context(|| format!("writing {}", out.display()))?;
    println!(
        "wmr-replay: {} records replayed through the {} law; written to {}",
        report.compared,
        scenario.controller.law.name(),
        out.display()
    );
    Ok(ExitCode::SUCCESS)
}
