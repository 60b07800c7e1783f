//! `wmr-stack`: runs the three processes of the wmr-rt stack as one stack.
//!
//! `wmr-stack run` starts the logger, the controller and the plant (in that order: the plant starts
//! its clock once the others listen), waits for the run to end, stops them in order (plant and
//! controller first, the logger last so that it records everything), and prints the summary
//! table of `summary.json`. It finishes on its own after the scenario's duration (or
//! `--duration`); `--duration 0` runs until SIGINT/SIGTERM, for deployment.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, ExitStatus};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Parser, Subcommand};
use iceoryx2::prelude::*;
use wmr_runtime::{ProcessArgs, Shutdown, exit_on_error};

/// Launcher of the wmr-rt real-time stack.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Commands,
}

#[derive(Debug, Subcommand)]
enum Commands {
    /// Start plant, controller and logger; wait; stop them in order; print the summary.
    Run(ProcessArgs),
    /// Measure the raw iceoryx2 one-way hop between two processes (the stack's IPC baseline).
    Pingpong(pingpong::PingPongArgs),
}

mod pingpong;

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Commands::Run(args) => {
            args.init_logging("stack");
            exit_on_error("wmr-stack", || run(&args))
        }
        Commands::Pingpong(args) => exit_on_error("wmr-stack pingpong", || pingpong::run(&args)),
    }
}

/// The process binaries, found next to this executable (or in `$WMR_BIN_DIR`).
fn binary(name: &str) -> anyhow::Result<PathBuf> {
    let dir = match std::env::var_os("WMR_BIN_DIR") {
        Some(dir) => PathBuf::from(dir),
        None => std::env::current_exe()
            .context("locating wmr-stack's own executable")?
            .parent()
            .map(Path::to_path_buf)
            .context("wmr-stack's executable has no directory")?,
    };
    let path = dir.join(name);
    anyhow::ensure!(
        path.is_file(),
        "{} not found (build the workspace: cargo build --release; or set WMR_BIN_DIR)",
        path.display()
    );
    Ok(path)
}

/// One supervised child.
struct Process {
    name: &'static str,
    child: Child,
    status: Option<ExitStatus>,
}

impl Process {
    fn poll(&mut self) -> anyhow::Result<Option<ExitStatus>> {
        if self.status.is_none() {
            self.status = self
                .child
                .try_wait()
                .with_context(|| format!("waiting for {}", self.name))?;
        }
        Ok(self.status)
    }

    fn signal(&self, signal: libc::c_int) {
        if self.status.is_none()
            && let Ok(pid) = libc::pid_t::try_from(self.child.id())
        {
            // SAFETY: sending a signal to our own child process.
            unsafe { libc::kill(pid, signal) };
        }
    }

    /// Waits up to `own` for the exit on its own, then SIGTERM and up to `grace`, then SIGKILL.
    fn stop(&mut self, own: Duration, grace: Duration) -> anyhow::Result<ExitStatus> {
        for (signal, wait) in [
            (None, own),
            (Some(libc::SIGTERM), grace),
            (Some(libc::SIGKILL), grace),
        ] {
            if let Some(signal) = signal {
                self.signal(signal);
            }
            let start = Instant::now();
            while start.elapsed() < wait {
                if let Some(status) = self.poll()? {
                    return Ok(status);
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        let status = self
            .child
            .wait()
            .with_context(|| format!("reaping {}", self.name))?;
        self.status = Some(status);
        Ok(status)
    }
}

fn spawn(name: &'static str, binary_name: &str, args: &[String]) -> anyhow::Result<Process> {
    let child = Command::new(binary(binary_name)?)
        .args(args)
        .spawn()
        .with_context(|| format!("starting {binary_name}"))?;
    tracing::info!(process = name, pid = child.id(), "started");
    Ok(Process {
        name,
        child,
        status: None,
    })
}

/// The arguments every child gets: the same configuration as ours.
fn child_args(args: &ProcessArgs, setup: &wmr_runtime::ProcessSetup) -> Vec<String> {
    let mut out = vec![
        "--instance".to_owned(),
        setup.instance.name().to_owned(),
        "--mode".to_owned(),
        setup.mode.name().to_owned(),
        "--duration".to_owned(),
        setup
            .ticks
            .map_or(0.0, |t| t as f64 * setup.scenario.timing.period_s)
            .to_string(),
        "--run-dir".to_owned(),
        setup.run_dir.display().to_string(),
    ];
    if let Some(path) = &args.config {
        out.extend(["--config".to_owned(), path.display().to_string()]);
    } else if let Some(name) = &args.scenario {
        out.extend(["--scenario".to_owned(), name.clone()]);
    }
    if let Some(log) = &args.log {
        out.extend(["--log".to_owned(), log.clone()]);
    }
    out
}

fn run(args: &ProcessArgs) -> anyhow::Result<()> {
    let setup = args.resolve()?;
    let shutdown = Shutdown::install()?;
    std::fs::create_dir_all(&setup.run_dir)
        .with_context(|| format!("creating run directory {}", setup.run_dir.display()))?;
    // A previous stack of this instance killed with -9 leaves dead nodes: clean them first.
    remove_dead_nodes(&setup.instance)?;
    let child = child_args(args, &setup);
    let mut logger = spawn("logger", "wmr-logger", &child)?;
    wait_for_logger(&setup, &shutdown, &mut logger)?;
    let mut controller = spawn("controller", "wmr-controller", &child)?;
    let mut plant = spawn("plant", "wmr-plant", &child)?;

    // Wait for the end of the run, a signal, or a process that dies.
    let mut failure = None;
    loop {
        if shutdown.requested() {
            tracing::info!("termination requested: stopping the stack");
            break;
        }
        let plant_done = plant.poll()?;
        let controller_done = controller.poll()?;
        let logger_done = logger.poll()?;
        for (process, status) in [
            (&plant, plant_done),
            (&controller, controller_done),
            (&logger, logger_done),
        ] {
            if let Some(status) = status
                && !status.success()
            {
                failure.get_or_insert(format!("{} exited with {status}", process.name));
            }
        }
        // The plant owns the clock: once it has finished, the run is over.
        if failure.is_some() || plant_done.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    // Stop in order: the plant, then the controller (it has answered the last sample within a
    // period; it may miss the last one, so it gets SIGTERM after a short wait), the logger last
    // (it stops by itself once both loops announced their stop, and drains and flushes).
    let grace = Duration::from_secs(5);
    if shutdown.requested() || failure.is_some() {
        plant.signal(libc::SIGTERM);
        controller.signal(libc::SIGTERM);
    }
    let statuses = [
        (plant.name, plant.stop(Duration::ZERO, grace)?),
        (
            controller.name,
            controller.stop(Duration::from_millis(200), grace)?,
        ),
        (logger.name, logger.stop(grace, grace)?),
    ];
    for (name, status) in &statuses {
        if !status.success() && !shutdown.requested() {
            failure.get_or_insert(format!("{name} exited with {status}"));
        }
    }
    remove_dead_nodes(&setup.instance)?;
    remove_instance_segment(&setup.instance)?;
    print_summary(&setup.run_dir)?;
    if let Some(failure) = failure {
        anyhow::bail!("the stack did not run cleanly: {failure}");
    }
    Ok(())
}

/// Waits until the logger subscribes to the events topic (its last subscription), so that the
/// other processes' first samples and events are recorded.
fn wait_for_logger(
    setup: &wmr_runtime::ProcessSetup,
    shutdown: &Shutdown,
    logger: &mut Process,
) -> anyhow::Result<()> {
    let node = setup.instance.node("stack")?;
    let events = wmr_runtime::open_topic::<wmr_shared_types::Event>(
        &node,
        &setup.instance,
        wmr_runtime::Topic::Events,
        setup.qos,
    )?;
    let timeout = Duration::from_secs_f64(setup.scenario.runtime.startup_timeout_s);
    let start = Instant::now();
    while events.dynamic_config().number_of_subscribers() < 1 {
        if let Some(status) = logger.poll()? {
            anyhow::bail!("the logger exited at start-up with {status}");
        }
        if shutdown.requested() || start.elapsed() > timeout {
            tracing::warn!("the logger is not subscribed after {timeout:?}: starting anyway");
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    Ok(())
}

/// Removes the resources of dead nodes of this instance (`Node::list` allocates: never in a loop).
fn remove_dead_nodes(instance: &wmr_runtime::Instance) -> anyhow::Result<()> {
    let config = instance.iceoryx_config()?;
    let mut dead = 0;
    let _ = Node::<ipc::Service>::list(&config, |state| {
        if let NodeState::Dead(view) = state {
            dead += 1;
            let _ = view.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
    if dead > 0 {
        tracing::warn!(
            dead,
            instance = instance.name(),
            "removed the resources of dead iceoryx2 nodes"
        );
    }
    Ok(())
}

/// iceoryx2 keeps one small node-counter segment per file prefix (`wmr_<instance>_..._global_mgmt`);
/// once no node of the instance is alive, remove it so that a clean stop leaves no file behind.
pub(crate) fn remove_instance_segment(instance: &wmr_runtime::Instance) -> anyhow::Result<()> {
    let config = instance.iceoryx_config()?;
    let mut alive = 0;
    let _ = Node::<ipc::Service>::list(&config, |state| {
        if !matches!(state, NodeState::Dead(_)) {
            alive += 1;
        }
        CallbackProgression::Continue
    });
    if alive == 0 {
        // SAFETY: no process of this instance is running (checked just above); the segment is
        // re-created by the next node of the instance.
        let _ = unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&config) };
    }
    Ok(())
}

fn print_summary(run_dir: &Path) -> anyhow::Result<()> {
    let path = run_dir.join("summary.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        println!("wmr-stack: no summary ({} missing)", path.display());
        return Ok(());
    };
    let s: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    println!(
        "wmr-stack: {} run of scenario {} (instance {}), {} s, {} steps",
        s["mode"].as_str().unwrap_or("?"),
        s["scenario"].as_str().unwrap_or("?"),
        s["instance"].as_str().unwrap_or("?"),
        s["duration_s"],
        s["steps"]
    );
    println!("  IAE               {}", s["iae"]);
    println!("  final pose error  {}", s["final_pose_error"]);
    println!(
        "  deadline misses   plant {}, controller {}; missed plant ticks {}",
        s["deadline_misses"]["plant"], s["deadline_misses"]["controller"], s["missed_ticks"]
    );
    println!(
        "  {:<12} {:>10} {:>10} {:>10}",
        "topic", "published", "logged", "lost"
    );
    if let Some(samples) = s["samples"].as_object() {
        for (topic, c) in samples {
            let n = |key: &str| c[key].as_u64().unwrap_or(0);
            println!(
                "  {:<12} {:>10} {:>10} {:>10}",
                topic,
                n("published"),
                n("logged"),
                n("lost")
            );
        }
    }
    println!(
        "  {:<30} {:>8} {:>10} {:>10} {:>10} {:>10}",
        "histogram (us)", "count", "p50", "p99", "p99.9", "max"
    );
    if let Some(histograms) = s["histograms"].as_object() {
        for (name, h) in histograms {
            let us = |key: &str| h[key].as_f64().unwrap_or(0.0) / 1e3;
            println!(
                "  {:<30} {:>8} {:>10.1} {:>10.1} {:>10.1} {:>10.1}",
                name,
                h["count"].as_u64().unwrap_or(0),
                us("p50_ns"),
                us("p99_ns"),
                us("p999_ns"),
                us("max_ns")
            );
        }
    }
    println!("  files in          {}", run_dir.display());
    Ok(())
}
