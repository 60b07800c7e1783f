//! `wmr-stack`: runs the three processes of the wmr-rt stack as one stack.
//!
//! `wmr-stack run` starts the logger, the controller and the plant (in that order: the plant starts
//! its clock once the others listen), waits for the run to end, stops them in order (plant and
//! controller first, the logger last so that it records everything), and prints the summary
//! table of `summary.json`. It finishes on its own after the scenario's duration (or
//! `--duration`); `--duration 0` runs until SIGINT/SIGTERM, for deployment.

use std::path::Path;
use std::process::ExitCode;
use wmr_rundir::records::{MissCounts, RunSummary, SUMMARY_FILE};

use anyhow::Context;
use clap::{Parser, Subcommand};
use wmr_config::shown_value;
use wmr_runtime::{ProcessArgs, Shutdown, exit_on_error};
use wmr_shared_types::{ProcessId, RequestKind};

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
    Run(RunArgs),
    /// Measure the raw iceoryx2 one-way hop between two processes (the stack's IPC baseline).
    Pingpong(pingpong::PingPongArgs),
    /// Ask the plant of a running instance to leave safe stop (explicit re-arm).
    Rearm(InstanceArgs),
    /// Ask the black-box logger of a running instance (`logger.mode = "blackbox"`) to write the
    /// last `logger.blackbox_window_s` seconds now, as a fault would (into `blackbox/`).
    Dump(InstanceArgs),
    /// Print a running instance's figures so far (the live status line; `--json` for scripts).
    Status(StatusArgs),
    /// Print the run-time parameters of a running instance's controller (all, or the KEYs given).
    Get(GetArgs),
    /// Change run-time parameters of a running controller (KEY=VALUE...): validated as the
    /// scenario file is, applied together on one tick (printed), or refused whole.
    Set(SetArgs),
    /// Validate a scenario without running it (errors name the key, the value and the range).
    Check(CheckArgs),
    /// Check what stands between this machine and a good 1 kHz loop (reads only; changes nothing).
    Doctor(DoctorArgs),
}

/// Arguments of `doctor`.
#[derive(Debug, clap::Args)]
struct DoctorArgs {
    /// Print the checks as JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Also check this scenario's drive (its serial port: there, a character device, this
    /// user's to open, open in no other process).
    #[arg(long)]
    config: Option<std::path::PathBuf>,
}

/// Arguments of `run`: the processes' own, and what to do at the end.
#[derive(Debug, clap::Args)]
struct RunArgs {
    #[command(flatten)]
    process: ProcessArgs,
    /// Render the run directory into report.md and figures/ (wmr-report) at the end.
    #[arg(long)]
    report: bool,
    /// Write into `--out`/`--run-dir` even when it is not empty (its files are replaced).
    #[arg(long)]
    force: bool,
    /// Also start `wmr-monitor` (Foxglove WebSocket) on ADDR (default 127.0.0.1:8765) for the
    /// run: not real-time, never restarted, its death costs the stack nothing.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    monitor: Option<String>,
    /// Who may change the robot's parameters through the monitor: `none` (read-only, the
    /// default: every set is refused and recorded) or `owner` (Foxglove clients on loopback
    /// running as this stack's user).
    #[arg(long, value_name = "WHO", default_value = "none", requires = "monitor")]
    monitor_writes: String,
}

/// Arguments of `check`.
#[derive(Debug, clap::Args)]
struct CheckArgs {
    /// Scenario file (TOML); default: the embedded default scenario.
    #[arg(long, conflicts_with = "scenario")]
    config: Option<std::path::PathBuf>,
    /// Built-in scenario name.
    #[arg(long)]
    scenario: Option<String>,
}

/// Arguments of `status`.
#[derive(Debug, clap::Args)]
struct StatusArgs {
    #[command(flatten)]
    instance: InstanceArgs,
    /// Print the status as JSON.
    #[arg(long)]
    json: bool,
}

/// Arguments of `get`.
#[derive(Debug, clap::Args)]
struct GetArgs {
    #[command(flatten)]
    instance: InstanceArgs,
    /// Keys to print (default: every run-time parameter).
    keys: Vec<String>,
}

/// Arguments of `set`.
#[derive(Debug, clap::Args)]
struct SetArgs {
    #[command(flatten)]
    instance: InstanceArgs,
    /// `KEY=VALUE` assignments, TOML values as in the scenario file (`k_x=1.2`, `c=[40,40]`,
    /// `law=smc`, `gamma_max=none`).
    #[arg(required = true)]
    assignments: Vec<String>,
}

/// Arguments of the commands that talk to a running instance.
#[derive(Debug, clap::Args)]
struct InstanceArgs {
    /// Stack instance.
    #[arg(long, default_value = wmr_runtime::DEFAULT_INSTANCE)]
    instance: String,
}

mod device;
mod doctor;
mod pingpong;
mod supervisor;

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Commands::Run(args) => {
            args.process.init_logging("stack");
            exit_on_error("wmr-stack", || run(&args))
        }
        Commands::Pingpong(args) => exit_on_error("wmr-stack pingpong", || pingpong::run(&args)),
        Commands::Rearm(args) => exit_on_error("wmr-stack rearm", || {
            ask(
                &args,
                ProcessId::Plant,
                RequestKind::Rearm,
                "re-arm",
                "re-armed",
            )
        }),
        Commands::Dump(args) => exit_on_error("wmr-stack dump", || {
            ask(
                &args,
                ProcessId::Logger,
                RequestKind::Dump,
                "dump its black box",
                "is writing its black box (blackbox/ in the run directory)",
            )
        }),
        Commands::Status(args) => exit_on_error("wmr-stack status", || status(&args)),
        Commands::Get(args) => exit_on_error("wmr-stack get", || get(&args)),
        Commands::Set(args) => exit_on_error("wmr-stack set", || set(&args)),
        Commands::Check(args) => exit_on_error("wmr-stack check", || check(&args)),
        Commands::Doctor(args) => exit_on_error("wmr-stack doctor", || doctor(&args)),
    }
}

/// The arguments every child gets: the scenario as this stack resolved it.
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
    // Every child, and every restart, runs the scenario as the stack resolved it at the start
    // (the run directory's `scenario.toml`), never the original file again (it may have been
    // edited since).
    out.extend([
        "--config".to_owned(),
        setup
            .run_dir
            .join(wmr_report::SCENARIO_FILE)
            .display()
            .to_string(),
    ]);
    if setup.scenario.runtime.fault_injection {
        out.push("--fault-injection".to_owned());
    }
    if let Some(log) = &args.log {
        out.extend(["--log".to_owned(), log.clone()]);
    }
    out
}

fn run(run_args: &RunArgs) -> anyhow::Result<()> {
    let mut setup = run_args.process.resolve()?;
    // Nothing is touched before the instance is ours: a second stack on a running instance is
    // refused here, in one line.
    let instance_lock = setup.instance.lock()?;
    let ran = run_holding(run_args, &mut setup, &instance_lock);
    // However the run ended (stopped, failed, refused before it started), once no process of
    // the instance is left the lock file goes too: nothing of the run is left behind. (A child
    // still alive keeps it: it holds the lock it inherited.)
    if setup
        .instance
        .node_counts()
        .is_ok_and(|nodes| nodes.alive == 0)
    {
        instance_lock.release();
    }
    ran
}

/// The run directory's copy of a reference file (`[reference] kind = "trajectory"` or `"path"`).
const REFERENCE_FILE: &str = "reference.csv";

/// The run directory's record of the check before motion.
const FEASIBILITY_FILE: &str = "feasibility.json";

/// The check before motion of a reference from a file (`wmr_sim::feasibility`): said in one
/// line; a refusal is an error unless `reference.accept_infeasible` (then a warning). `None` for
/// the paper's formula.
fn check_before_motion(
    scenario: &wmr_config::Scenario,
) -> anyhow::Result<Option<wmr_sim::feasibility::Feasibility>> {
    let Some(found) = wmr_sim::feasibility::check(scenario)
        .context("the check before motion (the offline closed loop)")?
    else {
        return Ok(None);
    };
    match &found.refusal {
        None => println!(
            "wmr-stack: the reference is feasible (checked offline in {:.2} s: {:.1} s of the closed loop, at most {:.2} V of the {:.2} V allowed, point C within {:.4} m of its reference, bound {} m)",
            found.wall_time_s,
            found.checked_s,
            found.peak_voltage_v,
            found.voltage_limit_v,
            found.max_tracking_error_m,
            found.tracking_bound_m
        ),
        Some(refusal) if found.accepted_anyway => tracing::warn!(
            "driving a reference the check before motion refuses, as reference.accept_infeasible = true asks: {refusal}"
        ),
        Some(refusal) => anyhow::bail!(
            "the reference is refused before motion: {refusal} (checked offline: the scenario's law and robot, {:.1} s of the closed loop; reference.accept_infeasible = true drives it anyway)",
            found.checked_s
        ),
    }
    Ok(Some(found))
}

/// The run of [`run`], the instance locked.
fn run_holding(
    run_args: &RunArgs,
    setup: &mut wmr_runtime::ProcessSetup,
    instance_lock: &wmr_runtime::ipc::InstanceLock,
) -> anyhow::Result<()> {
    let args = &run_args.process;
    let shutdown = Shutdown::install()?;
    let feasibility = check_before_motion(&setup.scenario)?;
    setup.run_dir = run_directory(&setup.run_dir, args.run_dir.is_some(), run_args.force)?;
    let _run_dir_lock = lock_run_directory(&setup.run_dir)?;
    let mut ran = setup.scenario.clone();
    ran.runtime.mode = setup.mode;
    // A reference file runs from the run directory's copy, as the scenario does: a restarted
    // process never reads the original again (it may have been edited since), and the run
    // records the whole trajectory it followed. The copy is the text the scenario loaded and the
    // check before motion ran, never the file read again.
    if ran.reference.trajectory.is_some()
        && let Some(text) = ran.reference.source_text.clone()
    {
        let copy = setup.run_dir.join(REFERENCE_FILE);
        wmr_rundir::private_dir::replace_file(&copy, text.as_bytes())
            .with_context(|| format!("copying the reference file into {}", copy.display()))?;
        // Relative to the run directory's scenario.toml, which the children load.
        ran.reference.file = Some(REFERENCE_FILE.to_owned());
    }
    // What ran, loadable as it is (the children start from it): a run without a planned end
    // keeps the scenario's own duration, and says so.
    let mut text = String::new();
    match setup.ticks {
        Some(ticks) => ran.timing.duration_s = ticks as f64 * setup.scenario.timing.period_s,
        None => text.push_str(
            "# This run had no planned end (--duration 0): timing.duration_s is the scenario's own.\n",
        ),
    }
    text.push_str(&ran.to_toml_string()?);
    // A previous stack of this instance killed with -9 leaves dead nodes, and one whose files
    // were deleted under it leaves the rest: clean them first (a file another user squats is
    // refused here, before anything is written into the run directory).
    setup.instance.remove_stale_files(instance_lock)?;
    wmr_report::record_run_context(&setup.run_dir, &text)?;
    if let Some(found) = &feasibility {
        let path = setup.run_dir.join(FEASIBILITY_FILE);
        let json = serde_json::to_vec_pretty(found).context("encoding the feasibility check")?;
        wmr_rundir::private_dir::replace_file(&path, &json)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let child = child_args(args, setup);
    let mut monitor = run_args
        .monitor
        .as_deref()
        .map(|listen| start_monitor(setup, listen, &run_args.monitor_writes))
        .transpose()?;
    // The emulated device first (the drive opens its port when it starts), stopped last.
    let mut device = device::EmulatedDevice::start(setup)?;
    let outcome = supervisor::supervise(setup, &shutdown, &child);
    if let Some(device) = &mut device {
        device.stop();
    }
    if let Some(monitor) = &mut monitor {
        // It would stop by itself once the instance is gone; the run is over now.
        let _ = monitor.kill();
        let _ = monitor.wait();
    }
    let outcome = outcome?;
    setup.instance.remove_dead_nodes()?;
    setup.instance.remove_segment_if_unused()?;
    let odometry = if device.is_some() {
        device::record_odometry_check(&setup.run_dir)?
    } else {
        None
    };
    let summary = print_summary(&setup.run_dir)?;
    if let Some(check) = odometry {
        println!(
            "  odometry          {:.5} m from the device's true path at most, {:.5} m at the end ({} positions); velocity rms error {:.5} m/s, {:.5} rad/s",
            check.max_path_error_m,
            check.final_path_error_m,
            check.samples,
            check.velocity_rms_error[0],
            check.velocity_rms_error[1]
        );
    }
    if run_args.report {
        let rendered = wmr_report::render(&setup.run_dir, None)
            .with_context(|| format!("reporting {}", setup.run_dir.display()))?;
        println!("  report            {}", rendered.report.display());
    }
    if let Some(failure) = outcome.failure {
        anyhow::bail!("the stack did not run cleanly: {failure}");
    }
    // A run stopped (by a signal) before its first step tracked nothing and lost nothing; a run
    // that ended by itself with no step recorded lost its whole record.
    if let Some(s) = &summary
        && s.steps == 0
        && !shutdown.requested()
    {
        anyhow::bail!(
            "the run ended with none of its steps recorded: the logger received nothing from the loops (see events.jsonl)"
        );
    }
    if let Some(s) = summary
        && !wmr_shared_types::record::verdict_has_figures(&s.tracking)
        && s.steps > 0
    {
        anyhow::bail!(
            "the controller {} tracking: {} of {} steps were the control law's, the run ended on its safe output (see events.jsonl)",
            if s.tracking == "never" {
                "never started"
            } else {
                "lost"
            },
            s.tracked_steps,
            s.steps
        );
    }
    Ok(())
}

/// Starts `wmr-monitor` for the instance of `setup` on `listen` (it waits for the topics).
fn start_monitor(
    setup: &wmr_runtime::ProcessSetup,
    listen: &str,
    writes: &str,
) -> anyhow::Result<std::process::Child> {
    let exe = std::env::current_exe().context("finding wmr-stack's own path")?;
    let monitor = exe.with_file_name("wmr-monitor");
    let child = std::process::Command::new(&monitor)
        .args(["--instance", setup.instance.name(), "--listen", listen])
        .args(["--writes", writes])
        .arg("--run-dir")
        .arg(&setup.run_dir)
        .spawn()
        .with_context(|| format!("starting {}", monitor.display()))?;
    let who = if writes == "owner" {
        "parameter changes from this user only"
    } else {
        "read-only"
    };
    println!("wmr-stack: Foxglove monitor on ws://{listen} ({who})");
    Ok(child)
}

/// The run directory to write: `dir` if it is empty or new; a non-empty one given with `--out`
/// is refused unless `--force`; the default one (`runs/<instance>`) moves on to the first
/// `runs/<instance>-N` (N = 2, 3, ...) that is empty or new, so that no run is overwritten.
fn run_directory(dir: &Path, explicit: bool, force: bool) -> anyhow::Result<std::path::PathBuf> {
    let empty =
        |d: &Path| std::fs::read_dir(d).map_or(true, |mut entries| entries.next().is_none());
    if empty(dir) || force {
        return Ok(dir.to_owned());
    }
    if explicit {
        anyhow::bail!(
            "run directory {} is not empty: give another --out, or --force to replace its files",
            dir.display()
        );
    }
    let name = dir
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    (2..10_000)
        .map(|n| dir.with_file_name(format!("{name}-{n}")))
        .find(|candidate| empty(candidate))
        .context("no free numbered run directory next to the default one")
}

/// Creates the run directory and locks it (`flock` on the directory) for the run: two stacks
/// given the same `--out` never write into one directory.
fn lock_run_directory(dir: &Path) -> anyhow::Result<std::fs::File> {
    // Ours and writable by nobody else (or refused by name), like the IPC directory: nobody can
    // plant a link or swap a file in it while the run writes there.
    wmr_rundir::private_dir::prepare_private_dir(dir)?;
    let handle = std::fs::File::open(dir)
        .with_context(|| format!("opening run directory {}", dir.display()))?;
    match handle.try_lock() {
        Ok(()) => Ok(handle),
        Err(std::fs::TryLockError::WouldBlock) => {
            anyhow::bail!("run directory {} is in use by another run", dir.display())
        }
        Err(std::fs::TryLockError::Error(e)) => {
            Err(e).with_context(|| format!("locking run directory {}", dir.display()))
        }
    }
}

/// Runs the doctor's checks and prints them (a table, or JSON).
fn doctor(args: &DoctorArgs) -> anyhow::Result<()> {
    use crate::doctor::{DoctorSources, checks};
    let sources = DoctorSources::read(|name| {
        wmr_runtime::Instance::new(name)
            .ok()
            .and_then(|instance| instance.node_counts().ok())
    });
    let mut checks = checks(&sources);
    if let Some(config) = &args.config {
        let scenario = wmr_config::Scenario::from_file(config)
            .with_context(|| format!("loading {}", config.display()))?;
        if let Some(port) = scenario.drive.port() {
            let facts = crate::doctor::PortFacts::read(
                port,
                scenario.drive.kind.name(),
                scenario.drive.emulated_device,
            );
            checks.push(crate::doctor::port_check(&facts));
        }
    }
    if args.json {
        let machine = wmr_runtime::machine::MachineInfo::from_sources(&sources.machine);
        let text = serde_json::to_string_pretty(&serde_json::json!({
            "machine": machine,
            "checks": checks,
        }))
        .context("encoding the checks")?;
        println!("{text}");
        return Ok(());
    }
    println!("{:<20} {:<5} {:<44} advice", "check", "", "found");
    for c in &checks {
        println!(
            "{:<20} {:<5} {:<44} {}",
            c.name,
            c.status.name(),
            c.found,
            c.advice
        );
    }
    let count = |s| checks.iter().filter(|c| c.status == s).count();
    println!(
        "wmr-stack doctor: {} ok, {} info, {} warnings, {} failures (nothing was changed)",
        count(crate::doctor::Status::Ok),
        count(crate::doctor::Status::Info),
        count(crate::doctor::Status::Warn),
        count(crate::doctor::Status::Fail)
    );
    Ok(())
}

/// Loads and validates a scenario, and says in one line what it runs.
fn check(args: &CheckArgs) -> anyhow::Result<()> {
    let (scenario, origin) =
        wmr_config::Scenario::load(args.config.as_deref(), args.scenario.as_deref())?;
    let r = &scenario.runtime;
    if r.mode == wmr_config::StackMode::Realtime {
        scenario
            .timing
            .check_realtime_period()
            .with_context(|| format!("{origin} cannot run in realtime mode"))?;
    }
    let envelope = scenario.safety_envelope()?;
    println!(
        "wmr-stack check: {origin} is valid: scenario {}, period {} s, {} s, {} mode, {} trigger, \
         law {}, restart plant/controller/logger {}/{}/{}, fault injection {}, envelope {} V, \
         {} rad/s per wheel, {} m/s",
        scenario.name,
        scenario.timing.period_s,
        scenario.timing.duration_s,
        r.mode.name(),
        format!("{:?}", r.controller_trigger).to_lowercase(),
        scenario.controller.law.name(),
        r.plant.restart.name(),
        r.controller.restart.name(),
        r.logger.restart.name(),
        if r.fault_injection { "on" } else { "off" },
        shown_value(envelope.max_voltage_v),
        shown_value(envelope.max_wheel_speed_rad_s),
        shown_value(envelope.max_speed_m_s),
    );
    check_before_motion(&scenario)?;
    let drive = &scenario.drive;
    match (drive.bus_time_per_tick(), drive.port()) {
        (Some((bus_s, bytes)), Some(port)) => println!(
            "  drive {} on {}: {bytes} bytes a tick, bus time {:.3} ms of the {} ms period (at most {} allowed){}",
            drive.kind.name(),
            port.display(),
            bus_s * 1e3,
            shown_value(scenario.timing.period_s * 1e3),
            wmr_config::MAX_BUS_SHARE_OF_PERIOD,
            if drive.emulated_device {
                ", emulated device (wmr-devsim)"
            } else {
                ""
            }
        ),
        _ => println!("  drive {}", drive.kind.name()),
    }
    Ok(())
}

/// Sends an operator's request (`rearm`: the explicit re-arm rule; `dump`: the black box) to the
/// one process of a running instance that serves it, and says what it answered.
/// `verb` names the request in a refusal, `done` says what the target did.
fn ask(
    args: &InstanceArgs,
    target: ProcessId,
    kind: RequestKind,
    verb: &str,
    done: &str,
) -> anyhow::Result<()> {
    let instance = wmr_runtime::Instance::new(&args.instance).context("--instance")?;
    let request = wmr_runtime::requests::new_request(ProcessId::Supervisor, 1, target, kind);
    let answer =
        wmr_runtime::requests::send_request(&instance, request, std::time::Duration::from_secs(2))?;
    let who = format!("the {} of instance {}", target.name(), instance.name());
    match answer {
        wmr_runtime::requests::Answer::Done => {
            println!("wmr-stack: {who} {done}");
            Ok(())
        }
        wmr_runtime::requests::Answer::Refused(reason) => anyhow::bail!(
            "{who} refused to {verb}: {}",
            wmr_runtime::requests::describe_refusal(reason)
        ),
    }
}

/// How long `get` and `set` wait for the controller's parameter service to appear.
const PARAMETER_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// Prints a running instance's status (the logger's newest `status` sample).
fn status(args: &StatusArgs) -> anyhow::Result<()> {
    let instance = wmr_runtime::Instance::new(&args.instance.instance).context("--instance")?;
    let status: wmr_shared_types::RunStatus = wmr_runtime::ipc::newest_sample(
        &instance,
        wmr_runtime::Topic::Status,
        std::time::Duration::from_secs(3),
    )?;
    let report = wmr_rundir::records::StatusReport::of(&status);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("{}", report.line());
    }
    Ok(())
}

/// Prints the run-time parameters of a running controller.
fn get(args: &GetArgs) -> anyhow::Result<()> {
    let instance = wmr_runtime::Instance::new(&args.instance.instance).context("--instance")?;
    let listing = wmr_runtime::parameters::get(&instance, &args.keys.join(" "), PARAMETER_TIMEOUT)?;
    print!("{listing}");
    Ok(())
}

/// Changes run-time parameters of a running controller and says from which tick.
fn set(args: &SetArgs) -> anyhow::Result<()> {
    let instance = wmr_runtime::Instance::new(&args.instance.instance).context("--instance")?;
    let applied = wmr_runtime::parameters::set(&instance, &args.assignments, PARAMETER_TIMEOUT)?;
    println!("wmr-stack: {applied}");
    Ok(())
}

/// Prints the table of the run's `summary.json` and returns it (None if it is missing).
fn print_summary(run_dir: &Path) -> anyhow::Result<Option<RunSummary>> {
    let path = run_dir.join(SUMMARY_FILE);
    let Ok(text) = std::fs::read_to_string(&path) else {
        println!("wmr-stack: no summary ({} missing)", path.display());
        return Ok(None);
    };
    let s: RunSummary =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let figures = |values: &[f64]| {
        let shown: Vec<String> = values
            .iter()
            .map(|v| {
                if v.is_nan() {
                    "null".to_owned()
                } else {
                    v.to_string()
                }
            })
            .collect();
        format!("[{}]", shown.join(", "))
    };
    let misses = |map: &std::collections::BTreeMap<String, MissCounts>, key: &str| {
        let c = map.get(key).copied().unwrap_or_default();
        format!(
            "{} ({} own, {} outside, {} unattributed)",
            c.total(),
            c.own,
            c.outside,
            c.unattributed
        )
    };
    println!(
        "wmr-stack: {} run of scenario {} (instance {}), {} s, {} steps",
        s.mode, s.scenario, s.instance, s.duration_s, s.steps
    );
    println!(
        "  tracking          {} ({} of {} steps the control law's)",
        s.tracking, s.tracked_steps, s.steps
    );
    println!("  IAE               {}", figures(&s.iae));
    println!("  final pose error  {}", figures(&s.final_pose_error));
    println!(
        "  deadline misses   plant {}; controller {}; missed plant ticks {}",
        misses(&s.deadline_misses, "plant"),
        misses(&s.deadline_misses, "controller"),
        s.missed_ticks
    );
    if let Some(canary) = &s.canary {
        for (cpu, c) in &canary.cpus {
            println!(
                "  canary CPU {cpu:<6} {} wake-ups, {} late (>= 100 us), max {:.1} us, cost {:.3}% of the CPU",
                c.wakes,
                c.late_wakes,
                c.max_wakeup_latency_ns as f64 / 1e3,
                c.cpu_share * 100.0
            );
        }
    }
    println!(
        "  {:<12} {:>10} {:>10} {:>10}",
        "topic", "published", "logged", "lost"
    );
    for (topic, c) in &s.samples {
        println!(
            "  {:<12} {:>10} {:>10} {:>10}",
            topic, c.published, c.logged, c.lost
        );
    }
    println!(
        "  {:<30} {:>8} {:>10} {:>10} {:>10} {:>10}",
        "histogram (us)", "count", "p50", "p99", "p99.9", "max"
    );
    for (name, h) in &s.histograms {
        let us = |ns: u64| ns as f64 / 1e3;
        println!(
            "  {:<30} {:>8} {:>10.1} {:>10.1} {:>10.1} {:>10.1}",
            name,
            h.count,
            us(h.p50_ns),
            us(h.p99_ns),
            us(h.p999_ns),
            us(h.max_ns)
        );
    }
    println!("  files in          {}", run_dir.display());
    Ok(Some(s))
}
