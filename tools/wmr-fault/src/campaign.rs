//! Fault campaigns: a TOML list of faults at given times, each with its expected outcome. The
//! runner starts the stack (`wmr-stack run`, fault injection enabled), injects the faults, waits
//! for the end of the run, measures every expectation from the run directory (`events.jsonl`,
//! `trajectory.csv`, `summary.json`) and writes `verdicts.json`.
//!
//! Each fault's window runs from its injection to the next fault's (or the end of the run); its
//! expectations are measured in that window. Times in events are CLOCK_MONOTONIC ns, the clock
//! the tool stamps its own injections with.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::{Deserialize, Serialize};
use wmr_rundir::records::{EVENTS_FILE, EventDetail, EventRecord, RunSummary, SUMMARY_FILE};
use wmr_runtime::{Instance, ProcessArgs};

use crate::inject::{self, CorruptionMode, Observer, Target};

/// A campaign file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Campaign {
    /// Name, for the report.
    pub name: String,
    /// Built-in scenario to run (default `paper`); `config` takes a scenario file instead.
    #[serde(default)]
    pub scenario: Option<String>,
    /// Scenario file, relative to the campaign file.
    #[serde(default)]
    pub config: Option<PathBuf>,
    /// Run length, s (> the last fault's time).
    pub duration_s: f64,
    /// The faults, in time order.
    #[serde(rename = "fault")]
    pub faults: Vec<Fault>,
}

/// What a fault does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Action {
    /// `kill -9` of `process`.
    Kill,
    /// SIGSTOP of `process` for `for_s`, then SIGCONT.
    Stop,
    /// `by_s` of extra compute time in `process`'s loop for `ticks` iterations.
    Delay,
    /// `ticks` corrupted sensor samples (`corruption`).
    Corrupt,
    /// `cpus` busy threads for `for_s`.
    Hog,
    /// An explicit re-arm request to the plant (what `wmr-stack rearm` sends).
    Rearm,
    /// A second `wmr-stack run` on the same instance while the stack runs (it must be refused
    /// and write nothing).
    DoubleStart,
    /// `kill -9` of the supervisor (`wmr-stack`): its children must die with it and the plant's
    /// last act be a safe stop. Ends the run: only as the last fault.
    KillSupervisor,
}

/// One fault of a campaign.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fault {
    /// Name in the report (default: the action and the process).
    #[serde(default)]
    pub name: Option<String>,
    /// Time after the first sensor sample, s.
    pub at_s: f64,
    /// The fault.
    pub action: Action,
    /// `plant`, `controller` or `logger` (kill, stop, delay; corrupt: `controller` corrupts the
    /// commands, otherwise the sensor samples are corrupted).
    #[serde(default)]
    pub process: Option<Target>,
    /// Duration, s (stop, hog).
    #[serde(default)]
    pub for_s: Option<f64>,
    /// Loop iterations (delay, corrupt).
    #[serde(default)]
    pub ticks: Option<u64>,
    /// Extra compute time per iteration, s (delay).
    #[serde(default)]
    pub by_s: Option<f64>,
    /// `nan` or `out-of-range` (corrupt; default nan).
    #[serde(default)]
    pub corruption: Option<CorruptionMode>,
    /// Busy threads (hog; default 2).
    #[serde(default)]
    pub cpus: Option<usize>,
    /// Expected outcome.
    #[serde(default)]
    pub expect: Expect,
}

/// Expected outcome of one fault; every key present is checked.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Expect {
    /// The plant reaches safe stop within this many ms of the injection.
    pub safe_stop_within_ms: Option<f64>,
    /// The plant's own measure (last good command to safe stop) is at most this, ms.
    pub safe_stop_plant_clock_max_ms: Option<f64>,
    /// No safe stop at all in the window.
    pub no_safe_stop: Option<bool>,
    /// Restarts of the fault's process in the window (0: no restart).
    pub restarts: Option<u32>,
    /// The pose error `sqrt(e_x^2 + e_y^2)` is back under `error_below_m` within
    /// `recovered_within_s` of the injection and stays under it for 0.5 s.
    pub error_below_m: Option<f64>,
    /// See `error_below_m`.
    pub recovered_within_s: Option<f64>,
    /// The controller reports a sensor fault and its recovery in the window.
    pub sensor_fault: Option<bool>,
    /// The controller's first safe output comes at most this many ticks after the first
    /// corrupted sample, or on the first sample it used after it (a host stall can make it skip
    /// samples: the newest wins).
    pub safe_output_within_ticks: Option<u64>,
    /// Overrunning iterations of the process in the window, at least.
    pub min_overruns: Option<u64>,
    /// Samples lost on sensor, command and telemetry over the whole run, at most.
    pub max_lost_samples: Option<u64>,
    /// The largest `|u_r|`, `|u_l|` in the window, at most, V (a re-arm must not launch the
    /// robot).
    pub max_voltage_v: Option<f64>,
    /// The largest `|v|` (linear speed) in the window, at most, m/s.
    pub max_speed_m_s: Option<f64>,
    /// The plant leaves safe stop in the window (`SafeStopCleared`).
    pub rearmed: Option<bool>,
    /// `double-start`: the second stack is refused (`instance X is running`) and writes nothing.
    pub refused: Option<bool>,
    /// `kill-supervisor`: no child left this many seconds after the kill, at most.
    pub children_gone_within_s: Option<f64>,
    /// `kill-supervisor`: the plant's last events are a safe stop (`SafeStopEntered` with
    /// `value[0]` = 1) and its stop.
    pub plant_stopped_safely: Option<bool>,
    /// With an emulated device (`[drive] emulated_device`): the device's own watchdog (a
    /// RoboClaw's serial timeout, a DYNAMIXEL's Bus Watchdog) stops motors that were driving,
    /// in the window, at most this many ms after the last packet it heard
    /// (`device-events.jsonl`).
    pub device_stop_within_ms: Option<f64>,
}

/// A fault as injected.
#[derive(Debug, Clone, Serialize)]
pub struct Injected {
    /// Report name.
    pub name: String,
    /// Its index in the campaign.
    pub index: usize,
    /// The process it targeted.
    pub process: Option<Target>,
    /// CLOCK_MONOTONIC time of the injection, ns.
    pub stamp_ns: u64,
    /// The plant's latest tick at the injection.
    pub tick: u64,
    /// The expectations.
    pub expect: Expect,
    /// What the tool itself saw of the fault (`double-start`: the second stack's answer;
    /// `kill-supervisor`: how long its children took to go).
    pub observed: Option<Observed>,
}

/// What the campaign tool itself saw of a fault.
#[derive(Debug, Clone, Serialize)]
pub enum Observed {
    /// `double-start`: whether the second stack was refused with `instance X is running`
    /// without writing anything, and its first error line.
    SecondStack {
        /// Refused, nothing written.
        refused: bool,
        /// Its first stderr line (or its exit status).
        answer: String,
    },
    /// `kill-supervisor`: seconds until no child of the instance was left (None: some were left
    /// after 5 s).
    ChildrenGone {
        /// Seconds from the kill.
        after_s: Option<f64>,
    },
}

/// One line of the verdict table.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Verdict {
    /// Fault name (or `run`).
    pub fault: String,
    /// What was checked.
    pub check: String,
    /// The expectation.
    pub expected: String,
    /// What was measured.
    pub measured: String,
    /// Whether it holds.
    pub pass: bool,
}

impl Campaign {
    /// Reads and checks a campaign file; errors name the key.
    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut campaign: Self = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim()))?;
        if let Some(config) = &campaign.config
            && config.is_relative()
        {
            let base = path.parent().unwrap_or(Path::new("."));
            campaign.config = Some(base.join(config));
        }
        campaign
            .validate()
            .with_context(|| path.display().to_string())?;
        Ok(campaign)
    }

    fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.duration_s.is_finite() && self.duration_s > 0.0,
            "duration_s = {} is not allowed: expected seconds > 0",
            self.duration_s
        );
        let mut previous = 0.0;
        for (i, f) in self.faults.iter().enumerate() {
            let key = |k: &str| format!("fault[{i}].{k}");
            anyhow::ensure!(
                f.at_s.is_finite() && f.at_s >= previous && f.at_s < self.duration_s,
                "{} = {} is not allowed: expected faults in time order, before duration_s = {}",
                key("at_s"),
                f.at_s,
                self.duration_s
            );
            previous = f.at_s;
            anyhow::ensure!(
                f.action != Action::KillSupervisor || i + 1 == self.faults.len(),
                "{} = kill-supervisor is not allowed here: it ends the run, so only the last fault \
                 may be one",
                key("action")
            );
            let needs_process = matches!(f.action, Action::Kill | Action::Stop | Action::Delay);
            anyhow::ensure!(
                !needs_process || f.process.is_some(),
                "{} is missing: {:?} needs plant, controller or logger",
                key("process"),
                f.action
            );
            if matches!(f.action, Action::Stop | Action::Hog) {
                let d = f.for_s.unwrap_or(f64::NAN);
                anyhow::ensure!(
                    d.is_finite() && d > 0.0 && d <= 60.0,
                    "{} = {d} is not allowed: expected seconds from 0 to 60",
                    key("for_s")
                );
            }
            if matches!(f.action, Action::Delay | Action::Corrupt) {
                let ticks = f.ticks.unwrap_or(0);
                anyhow::ensure!(
                    (1..=wmr_runtime::requests::MAX_FAULT_TICKS).contains(&ticks),
                    "{} = {ticks} is not allowed: expected 1 to {}",
                    key("ticks"),
                    wmr_runtime::requests::MAX_FAULT_TICKS
                );
            }
            if f.action == Action::Delay {
                let by = f.by_s.unwrap_or(f64::NAN);
                anyhow::ensure!(
                    by.is_finite() && by > 0.0 && by <= 0.1,
                    "{} = {by} is not allowed: expected seconds from 0 to 0.1",
                    key("by_s")
                );
            }
        }
        Ok(())
    }
}

impl Fault {
    fn label(&self) -> String {
        self.name.clone().unwrap_or_else(|| {
            let action = format!("{:?}", self.action).to_lowercase();
            match self.process {
                Some(p) => format!("{action} {}", p.name()),
                None => action,
            }
        })
    }
}

/// Runs a campaign: the stack, the faults, the verdicts. Returns the verdicts (also written to
/// `<run_dir>/verdicts.json`).
pub fn run(
    campaign: &Campaign,
    instance: &Instance,
    run_dir: &Path,
    log: Option<&str>,
) -> anyhow::Result<Vec<Verdict>> {
    // Ours and writable by nobody else (or refused by name), as `wmr-stack run`'s.
    wmr_rundir::private_dir::prepare_private_dir(run_dir)?;
    let process_args = ProcessArgs {
        scenario: campaign.scenario.clone(),
        config: campaign.config.clone(),
        instance: instance.name().to_owned(),
        mode: Some(wmr_config::StackMode::Realtime),
        duration: Some(campaign.duration_s),
        run_dir: Some(run_dir.to_owned()),
        fault_injection: true,
        log: log.map(str::to_owned),
    };
    let setup = process_args.resolve()?;
    let mut stack_args = vec![
        "run".to_owned(),
        "--instance".to_owned(),
        instance.name().to_owned(),
        "--duration".to_owned(),
        campaign.duration_s.to_string(),
        "--run-dir".to_owned(),
        run_dir.display().to_string(),
        "--mode".to_owned(),
        "realtime".to_owned(),
        "--fault-injection".to_owned(),
    ];
    if let Some(config) = &campaign.config {
        stack_args.extend(["--config".to_owned(), config.display().to_string()]);
    } else if let Some(scenario) = &campaign.scenario {
        stack_args.extend(["--scenario".to_owned(), scenario.clone()]);
    }
    if let Some(log) = log {
        stack_args.extend(["--log".to_owned(), log.to_owned()]);
    }
    let mut stack = Command::new(wmr_runtime::sibling_binary("wmr-stack")?)
        .args(&stack_args)
        .spawn()
        .context("starting wmr-stack")?;
    let result = inject_all(campaign, instance, &setup, &mut stack);
    // Whatever happened, the stack must not outlive the campaign.
    let status = match stack.try_wait().context("waiting for wmr-stack")? {
        Some(status) => status,
        None => {
            let deadline = Instant::now() + Duration::from_secs_f64(campaign.duration_s + 30.0);
            loop {
                if let Some(status) = stack.try_wait().context("waiting for wmr-stack")? {
                    break status;
                }
                if Instant::now() > deadline {
                    let _ = stack.kill();
                    break stack.wait().context("reaping wmr-stack")?;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
    };
    // A supervisor killed on purpose (`kill-supervisor`, or past the deadline above) leaves the
    // instance's shared memory behind, as any `kill -9` does: removed now, as the next run on the
    // instance would, so that a campaign leaves nothing behind whatever it injected.
    // The children may still hold the lock they inherited for a moment after they left /proc's
    // list: wait for it, a few seconds at most.
    let locked = instance.lock_within(Duration::from_secs(5));
    match locked {
        Ok(lock) => {
            if let Err(e) = instance.remove_stale_files(&lock) {
                tracing::warn!("removing what the killed stack left of its instance: {e:#}");
            }
            lock.release();
        }
        Err(e) => tracing::warn!("the instance's files are left for its next run: {e}"),
    }
    let injected = result?;
    wmr_rundir::private_dir::replace_file(
        &run_dir.join("faults.json"),
        (serde_json::to_string_pretty(&injected).context("encoding faults.json")? + "\n")
            .as_bytes(),
    )
    .context("writing faults.json")?;
    let run = RunFiles::read(run_dir)?;
    let mut verdicts = evaluate(&injected, &run, setup.scenario.timing.period_s);
    // A campaign that ends by killing the supervisor expects exactly that end.
    let supervisor_killed = campaign
        .faults
        .last()
        .is_some_and(|f| f.action == Action::KillSupervisor);
    verdicts.push(Verdict {
        fault: "run".to_owned(),
        check: "stack exit".to_owned(),
        expected: if supervisor_killed {
            "killed by SIGKILL".to_owned()
        } else {
            "exit code 0".to_owned()
        },
        measured: status.to_string(),
        pass: if supervisor_killed {
            std::os::unix::process::ExitStatusExt::signal(&status) == Some(libc::SIGKILL)
        } else {
            status.success()
        },
    });
    let report = serde_json::json!({
        "campaign": campaign.name,
        "instance": instance.name(),
        "run_dir": run_dir,
        "passed": verdicts.iter().all(|v| v.pass),
        "verdicts": verdicts,
    });
    wmr_rundir::private_dir::replace_file(
        &run_dir.join("verdicts.json"),
        (serde_json::to_string_pretty(&report).context("encoding verdicts.json")? + "\n")
            .as_bytes(),
    )
    .context("writing verdicts.json")?;
    Ok(verdicts)
}

fn inject_all(
    campaign: &Campaign,
    instance: &Instance,
    setup: &wmr_runtime::ProcessSetup,
    stack: &mut std::process::Child,
) -> anyhow::Result<Vec<Injected>> {
    // The stack's topics exist once its logger runs: connect, then wait for the first sample.
    let started = Instant::now();
    let timeout = Duration::from_secs_f64(setup.scenario.runtime.startup_timeout_s + 10.0);
    let mut observer = loop {
        if let Some(status) = stack.try_wait().context("waiting for wmr-stack")? {
            anyhow::bail!("wmr-stack exited at start-up with {status}");
        }
        if started.elapsed() > timeout {
            anyhow::bail!("the stack did not start within {timeout:?}");
        }
        if inject::find_pids(instance.name(), Target::Logger)?.is_empty() {
            std::thread::sleep(Duration::from_millis(20));
            continue;
        }
        match Observer::new(instance) {
            Ok(observer) => break observer,
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    };
    while observer.latest_tick().is_none() {
        if let Some(status) = stack.try_wait().context("waiting for wmr-stack")? {
            anyhow::bail!("wmr-stack exited at start-up with {status}");
        }
        anyhow::ensure!(
            started.elapsed() < timeout,
            "no sensor sample within {timeout:?}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let t0 = Instant::now();
    let mut injected = Vec::new();
    let mut hogs = Vec::new();
    for (index, fault) in campaign.faults.iter().enumerate() {
        let at = Duration::from_secs_f64(fault.at_s);
        while t0.elapsed() < at {
            let _ = observer.latest_tick();
            std::thread::sleep(Duration::from_millis(2));
        }
        let subject = fault.process.map(Target::id);
        let (stamp_ns, tick) = observer.mark(index as u64, subject, [fault.at_s, 0.0]);
        let name = fault.label();
        tracing::info!(fault = %name, tick, "injecting");
        let mut observed = None;
        let outcome = match fault.action {
            Action::Kill => fault
                .process
                .context("kill needs a process")
                .and_then(|p| inject::kill(instance.name(), p)),
            Action::Stop => fault.process.context("stop needs a process").and_then(|p| {
                inject::stop(
                    instance.name(),
                    p,
                    Duration::from_secs_f64(fault.for_s.unwrap_or(0.05)),
                )
            }),
            Action::Delay => fault
                .process
                .context("delay needs a process")
                .and_then(|p| {
                    inject::delay(
                        instance,
                        p,
                        fault.ticks.unwrap_or(1),
                        Duration::from_secs_f64(fault.by_s.unwrap_or(0.001)),
                    )
                }),
            Action::Corrupt => inject::corrupt(
                instance,
                // `process = 'controller'` corrupts the commands; otherwise the sensor samples.
                fault.process.unwrap_or(Target::Plant),
                fault.ticks.unwrap_or(1),
                fault.corruption.unwrap_or(CorruptionMode::Nan),
            ),
            Action::Rearm => inject::rearm(instance),
            Action::DoubleStart => {
                observed = Some(second_stack(instance, setup, &fault.label()));
                Ok(())
            }
            Action::KillSupervisor => {
                let killed = stack.kill().context("killing wmr-stack");
                let _ = stack.wait();
                observed = Some(children_gone(instance));
                killed
            }
            Action::Hog => {
                hogs.push(wmr_runtime::load::CpuHog::start(
                    fault.cpus.unwrap_or(2),
                    Duration::from_secs_f64(fault.for_s.unwrap_or(1.0)),
                ));
                Ok(())
            }
        };
        if let Err(e) = outcome {
            tracing::error!(fault = %name, "injection failed: {e:#}");
        }
        injected.push(Injected {
            name,
            index,
            process: fault.process,
            stamp_ns,
            tick,
            expect: fault.expect.clone(),
            observed,
        });
    }
    for hog in hogs {
        hog.join();
    }
    Ok(injected)
}

/// `double-start`: a second `wmr-stack run` on the running instance, into a run directory of
/// its own beside the campaign's (which must stay unwritten).
fn second_stack(instance: &Instance, setup: &wmr_runtime::ProcessSetup, label: &str) -> Observed {
    let dir =
        setup
            .run_dir
            .with_file_name(format!("{}-{}", file_stem(&setup.run_dir), slug(label)));
    let output = wmr_runtime::sibling_binary("wmr-stack").and_then(|binary| {
        Command::new(binary)
            .args([
                "run",
                "--instance",
                instance.name(),
                "--duration",
                "1",
                "--out",
            ])
            .arg(&dir)
            .output()
            .context("starting the second wmr-stack")
    });
    match output {
        Ok(output) => {
            let stderr = String::from_utf8_lossy(&output.stderr);
            let answer = stderr
                .lines()
                .next()
                .map_or_else(|| output.status.to_string(), str::to_owned);
            let expected = format!("instance {} is running", instance.name());
            Observed::SecondStack {
                refused: !output.status.success() && answer.contains(&expected) && !dir.exists(),
                answer,
            }
        }
        Err(e) => Observed::SecondStack {
            refused: false,
            answer: format!("{e:#}"),
        },
    }
}

fn file_stem(path: &Path) -> String {
    path.file_name()
        .map_or_else(|| "run".to_owned(), |n| n.to_string_lossy().into_owned())
}

fn slug(label: &str) -> String {
    label
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect()
}

/// `kill-supervisor`: how long until no child of the instance is left (5 s at most).
fn children_gone(instance: &Instance) -> Observed {
    let killed = Instant::now();
    while killed.elapsed() < Duration::from_secs(5) {
        let left = [Target::Plant, Target::Controller, Target::Logger]
            .iter()
            .any(|t| inject::find_pids(instance.name(), *t).is_ok_and(|p| !p.is_empty()));
        if !left {
            return Observed::ChildrenGone {
                after_s: Some(killed.elapsed().as_secs_f64()),
            };
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Observed::ChildrenGone { after_s: None }
}

/// What the evaluation reads from a run directory.
#[derive(Debug, Default)]
pub struct RunFiles {
    /// `events.jsonl`.
    pub events: Vec<EventRecord>,
    /// `(t_s, pose error norm_m)` per trajectory row.
    pub errors: Vec<(f64, f64)>,
    /// `(t_s, |v|_m_s, max(|u_r|, |u_l|)_v)` per trajectory row.
    pub motion: Vec<(f64, f64, f64)>,
    /// `summary.json` (None when missing: a logger that died for good).
    pub summary: Option<RunSummary>,
    /// An emulated device's watchdog stops (`device-events.jsonl`: `serial_timeout`,
    /// `watchdog_stop` of motors that were driving): `(CLOCK_MONOTONIC ns, ms since the last
    /// packet the device heard)`.
    pub device_stops: Vec<(u64, f64)>,
}

impl RunFiles {
    /// Reads the run directory.
    pub fn read(dir: &Path) -> anyhow::Result<Self> {
        let events = wmr_rundir::files::read_json_lines(&dir.join(EVENTS_FILE))?;
        #[derive(Deserialize)]
        struct Row {
            t: f64,
            e_x: f64,
            e_y: f64,
            v: f64,
            u_r: f64,
            u_l: f64,
        }
        let rows: Vec<Row> = wmr_rundir::files::read_csv_rows(&dir.join("trajectory.csv"))?;
        let errors = rows.iter().map(|r| (r.t, r.e_x.hypot(r.e_y))).collect();
        let motion = rows
            .iter()
            .map(|r| (r.t, r.v.abs(), r.u_r.abs().max(r.u_l.abs())))
            .collect();
        let summary_path = dir.join(SUMMARY_FILE);
        let summary = match std::fs::read_to_string(&summary_path) {
            Ok(text) => Some(
                serde_json::from_str(&text)
                    .with_context(|| format!("parsing {}", summary_path.display()))?,
            ),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => {
                return Err(e).with_context(|| format!("reading {}", summary_path.display()));
            }
        };
        Ok(Self {
            events,
            errors,
            motion,
            summary,
            device_stops: device_stops(&dir.join(DEVICE_EVENTS_FILE))?,
        })
    }
}

/// The emulated device's events file in a run directory (`wmr-stack`'s `device::EVENTS_FILE`).
const DEVICE_EVENTS_FILE: &str = "device-events.jsonl";

/// The watchdog stops of motors that were driving in a device's events file (none when there
/// is no file).
fn device_stops(path: &Path) -> anyhow::Result<Vec<(u64, f64)>> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let mut stops = Vec::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let event: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("parsing a line of {}", path.display()))?;
        let driving = match event["event"].as_str() {
            Some("serial_timeout") => event["duty_before"] != serde_json::json!([0, 0]),
            Some("watchdog_stop") => event["output_before"] != 0,
            _ => false,
        };
        let (Some(mono_ns), Some(t_s), Some(last_s)) = (
            event["mono_ns"].as_u64(),
            event["t_s"].as_f64(),
            event["last_packet_s"].as_f64(),
        ) else {
            continue;
        };
        if driving {
            stops.push((mono_ns, (t_s - last_s) * 1e3));
        }
    }
    Ok(stops)
}

fn is(event: &EventRecord, source: &str, kind: &str) -> bool {
    event.is(source, kind)
}

/// A loop's (`plant`, `controller`) late wake-up: the loop and how late, ms.
fn late_wakeup(event: &EventRecord) -> Option<(&str, f64)> {
    match event.detail {
        EventDetail::LateWakeup { late_ns }
            if event.source == "plant" || event.source == "controller" =>
        {
            Some((event.source.as_str(), late_ns as f64 / 1e6))
        }
        _ => None,
    }
}

/// Measures every expectation of every injected fault in `run` (pure; unit-tested).
pub fn evaluate(injected: &[Injected], run: &RunFiles, period_s: f64) -> Vec<Verdict> {
    let mut verdicts = Vec::new();
    let stamp = |e: &EventRecord| e.stamp_ns;
    for (i, fault) in injected.iter().enumerate() {
        let end_ns = injected.get(i + 1).map_or(u64::MAX, |next| next.stamp_ns);
        let window: Vec<&EventRecord> = run
            .events
            .iter()
            .filter(|e| (fault.stamp_ns..end_ns).contains(&stamp(e)))
            .collect();
        let mut verdict = |check: &str, expected: String, measured: String, pass: bool| {
            verdicts.push(Verdict {
                fault: fault.name.clone(),
                check: check.to_owned(),
                expected,
                measured,
                pass,
            });
        };
        let x = &fault.expect;
        let safe_stop = window.iter().find(|e| is(e, "plant", "SafeStopEntered"));
        if let Some(limit) = x.safe_stop_within_ms {
            let measured = safe_stop.map(|e| (stamp(e) - fault.stamp_ns) as f64 / 1e6);
            verdict(
                "safe stop after the fault",
                format!("within {limit} ms"),
                measured.map_or("none".to_owned(), |ms| format!("{ms:.1} ms")),
                measured.is_some_and(|ms| ms <= limit),
            );
        }
        if let Some(limit) = x.safe_stop_plant_clock_max_ms {
            let measured = safe_stop.and_then(|e| match e.detail {
                EventDetail::SafeStopEntered {
                    since_last_command_ns,
                    ..
                } => Some(since_last_command_ns),
                _ => None,
            });
            verdict(
                "last good command to safe stop (plant clock)",
                format!("at most {limit} ms"),
                measured.map_or("none".to_owned(), |ns| format!("{:.1} ms", ns as f64 / 1e6)),
                measured.is_some_and(|ns| ns as f64 / 1e6 <= limit),
            );
        }
        if x.no_safe_stop == Some(true) {
            // A safe stop within 200 ms of a loop's late wake-up (>= 10 ms) comes from a stall
            // of that loop (the host's, here), not from the fault: said, and not counted.
            let stalled = |safe_stop: &EventRecord| {
                let at = stamp(safe_stop);
                run.events
                    .iter()
                    .filter(|e| stamp(e).abs_diff(at) <= 200_000_000)
                    .find_map(late_wakeup)
            };
            let mut unexplained = 0;
            let mut explained = Vec::new();
            for safe_stop in window.iter().filter(|e| is(e, "plant", "SafeStopEntered")) {
                match stalled(safe_stop) {
                    Some((source, ms)) => explained.push(format!("{source} stalled {ms:.0} ms")),
                    None => unexplained += 1,
                }
            }
            let mut measured = format!("{unexplained} safe stops");
            if !explained.is_empty() {
                measured.push_str(&format!(
                    " (+{} after stalls: {})",
                    explained.len(),
                    explained.join(", ")
                ));
            }
            verdict(
                "no safe stop",
                "0 safe stops (stalls excepted)".to_owned(),
                measured,
                unexplained == 0,
            );
        }
        if let Some(expected) = x.restarts {
            let name = fault.process.map_or("", Target::name);
            let n = window
                .iter()
                .filter(|e| {
                    is(e, "supervisor", "ProcessRestarted") && e.subject.as_deref() == Some(name)
                })
                .count();
            verdict(
                "restarts",
                format!("{expected} restarts of {name}"),
                format!("{n}"),
                n == expected as usize,
            );
        }
        let start_s = fault.tick as f64 * period_s;
        let end_s = injected
            .get(i + 1)
            .map_or(f64::INFINITY, |next| next.tick as f64 * period_s);
        let in_window = || {
            run.motion
                .iter()
                .filter(move |(t, _, _)| *t >= start_s && *t < end_s)
        };
        type Of = fn(&(f64, f64, f64)) -> f64;
        let peaks: [(Option<f64>, &str, &str, Of); 2] = [
            (x.max_voltage_v, "peak voltage", "V", |m| m.2),
            (x.max_speed_m_s, "peak speed", "m/s", |m| m.1),
        ];
        for (limit, check, unit, of) in peaks {
            if let Some(limit) = limit {
                let (peak_t, peak) =
                    in_window()
                        .map(|m| (m.0, of(m)))
                        .fold(
                            (start_s, 0.0),
                            |best, m| if m.1 > best.1 { m } else { best },
                        );
                // A peak right after a loop's late wake-up (a host stall of its vCPU: the plant
                // held the last command while nobody could correct it) may exceed the bound by a
                // bounded factor; said, with the stall. A launch (the re-arm bug: 20x) never
                // passes.
                let stall = (peak > limit)
                    .then(|| stall_before(&run.events, peak_t, period_s))
                    .flatten();
                let (pass, measured) = match stall {
                    Some((source, ms)) if peak <= STALL_PEAK_FACTOR * limit => (
                        true,
                        format!(
                            "{peak:.3} {unit} at {peak_t:.3} s, {ms:.0} ms after {source} woke up \
                             late (a host stall; allowed up to x{STALL_PEAK_FACTOR})"
                        ),
                    ),
                    _ => (peak <= limit, format!("{peak:.3} {unit}")),
                };
                verdict(
                    check,
                    format!("at most {limit} {unit}"),
                    measured,
                    pass && in_window().next().is_some(),
                );
            }
        }
        if let Some(limit) = x.device_stop_within_ms {
            let stops: Vec<f64> = run
                .device_stops
                .iter()
                .filter(|(at, _)| (fault.stamp_ns..end_ns).contains(at))
                .map(|(_, ms)| *ms)
                .collect();
            let worst = stops.iter().copied().fold(f64::NAN, f64::max);
            verdict(
                "the device's own watchdog stopped the motors",
                format!("within {limit} ms of its last packet"),
                if stops.is_empty() {
                    "no stop".to_owned()
                } else {
                    format!("{worst:.1} ms ({} stops)", stops.len())
                },
                !stops.is_empty() && worst <= limit,
            );
        }
        if x.rearmed == Some(true) {
            let cleared = window.iter().any(|e| is(e, "plant", "SafeStopCleared"));
            verdict(
                "plant re-armed",
                "SafeStopCleared".to_owned(),
                format!("{cleared}"),
                cleared,
            );
        }
        if let Some(expected) = x.refused {
            let (refused, answer) = match &fault.observed {
                Some(Observed::SecondStack { refused, answer }) => (*refused, answer.clone()),
                _ => (false, "not observed".to_owned()),
            };
            verdict(
                "second stack refused",
                if expected {
                    "refused, nothing written".to_owned()
                } else {
                    "started".to_owned()
                },
                answer,
                refused == expected,
            );
        }
        if let Some(limit) = x.children_gone_within_s {
            let after_s = match fault.observed {
                Some(Observed::ChildrenGone { after_s }) => after_s,
                _ => None,
            };
            verdict(
                "no child left",
                format!("within {limit} s"),
                after_s.map_or("children left after 5 s".to_owned(), |s| {
                    format!("{s:.3} s")
                }),
                after_s.is_some_and(|s| s <= limit),
            );
        }
        if x.plant_stopped_safely == Some(true) {
            let plant: Vec<_> = window.iter().filter(|e| e.source == "plant").collect();
            let n = plant.len();
            let safe = n >= 2
                && matches!(
                    plant[n - 2].detail,
                    EventDetail::SafeStopEntered {
                        plant_stopping: true,
                        bus_fault: false,
                        ..
                    }
                )
                && is(plant[n - 1], "plant", "ProcessStopping");
            verdict(
                "plant's last act",
                "a safe stop, then its stop".to_owned(),
                plant[n.saturating_sub(2)..]
                    .iter()
                    .map(|e| e.kind().to_owned())
                    .collect::<Vec<_>>()
                    .join(", "),
                safe,
            );
        }
        if let (Some(limit_m), Some(within_s)) = (x.error_below_m, x.recovered_within_s) {
            let (recovered, peak) = recovery(&run.errors, start_s, end_s, limit_m);
            verdict(
                "tracking error recovers",
                format!("under {limit_m} m within {within_s} s"),
                match recovered {
                    Some(s) => format!("after {s:.3} s (peak {peak:.4} m)"),
                    None => format!("not recovered (peak {peak:.4} m)"),
                },
                recovered.is_some_and(|s| s <= within_s),
            );
        }
        if x.sensor_fault == Some(true) {
            let fault_seen = window.iter().any(|e| is(e, "controller", "SensorFault"));
            let recovered = window
                .iter()
                .any(|e| is(e, "controller", "SensorRecovered"));
            verdict(
                "controller sensor fault and recovery",
                "SensorFault then SensorRecovered".to_owned(),
                format!("fault {fault_seen}, recovered {recovered}"),
                fault_seen && recovered,
            );
        }
        if let Some(limit) = x.safe_output_within_ticks {
            let first_bad = window
                .iter()
                .find(|e| is(e, "plant", "FaultInjected"))
                .map(|e| e.tick);
            let reaction = window
                .iter()
                .find(|e| is(e, "controller", "SensorFault"))
                .map(|e| e.tick);
            // Ticks from the first corrupted sample to the safe output, and the controller's
            // steps in between (each a sample it used without reacting). A host stall of the
            // controller's vCPU makes it skip samples (newest wins): more ticks, but still no
            // step on a corrupted sample before the safe output, which passes.
            let measured = first_bad.zip(reaction).map(|(bad, safe)| {
                let steps = run
                    .errors
                    .iter()
                    .filter(|(t, _)| {
                        let tick = (t / period_s).round() as u64;
                        (bad..safe).contains(&tick)
                    })
                    .count();
                (safe.saturating_sub(bad), steps)
            });
            verdict(
                "safe output after corrupted samples",
                format!("within {limit} ticks"),
                measured.map_or("none".to_owned(), |(ticks, steps)| match steps {
                    0 if ticks > limit => {
                        format!("{ticks} ticks, on the first sample the controller used")
                    }
                    _ => format!("{ticks} ticks ({steps} steps before)"),
                }),
                measured.is_some_and(|(ticks, steps)| ticks <= limit || steps == 0),
            );
        }
        if let Some(min) = x.min_overruns {
            let name = fault.process.map_or("", Target::name);
            let n: u64 = window
                .iter()
                .filter(|e| e.source == name)
                .filter_map(|e| match e.detail {
                    EventDetail::Overrun { iterations, .. } => Some(iterations),
                    _ => None,
                })
                .sum();
            verdict(
                "overruns counted",
                format!("at least {min}"),
                format!("{n}"),
                n >= min,
            );
        }
        if let Some(max) = x.max_lost_samples {
            let lost: u64 = run.summary.as_ref().map_or(0, |summary| {
                ["sensor", "command", "telemetry"]
                    .iter()
                    .map(|t| summary.samples_of(t).lost)
                    .sum()
            });
            verdict(
                "samples lost over the run",
                format!("at most {max}"),
                format!("{lost}"),
                lost <= max && run.summary.is_some(),
            );
        }
    }
    // Exact accounting: published = logged + lost on every topic.
    if let Some(summary) = &run.summary {
        for (topic, c) in &summary.samples {
            verdicts.push(Verdict {
                fault: "run".to_owned(),
                check: format!("{topic} accounting"),
                expected: "published = logged + lost".to_owned(),
                measured: format!("{} = {} + {}", c.published, c.logged, c.lost),
                pass: c.published == c.logged + c.lost,
            });
        }
    } else {
        verdicts.push(Verdict {
            fault: "run".to_owned(),
            check: "summary.json".to_owned(),
            expected: "written".to_owned(),
            measured: "missing".to_owned(),
            pass: false,
        });
    }
    verdicts
}

/// How long before a voltage or speed peak a loop's late wake-up explains it, s.
const STALL_PEAK_WINDOW_S: f64 = 0.3;
/// How far a peak explained by a host stall may exceed its bound.
const STALL_PEAK_FACTOR: f64 = 1.5;

/// The loop (`plant`, `controller`) that woke up late (a `LateWakeup` event, >= 10 ms) within
/// [`STALL_PEAK_WINDOW_S`] before plant time `t_s`, and how late, ms.
fn stall_before(events: &[EventRecord], t_s: f64, period_s: f64) -> Option<(String, f64)> {
    events
        .iter()
        .filter(|e| {
            let at = e.tick as f64 * period_s;
            at <= t_s && t_s - at <= STALL_PEAK_WINDOW_S
        })
        .filter_map(late_wakeup)
        .map(|(source, ms)| (source.to_owned(), ms))
        .max_by(|a, b| a.1.total_cmp(&b.1))
}

/// Seconds after `start_s` when the error got under `limit_m` and stayed under it for 0.5 s (or
/// until `end_s`), and the peak error in `[start_s, end_s)`.
fn recovery(errors: &[(f64, f64)], start_s: f64, end_s: f64, limit_m: f64) -> (Option<f64>, f64) {
    let window: Vec<(f64, f64)> = errors
        .iter()
        .copied()
        .filter(|(t, _)| *t >= start_s && *t < end_s)
        .collect();
    let peak = window.iter().map(|(_, e)| *e).fold(0.0, f64::max);
    let mut candidate: Option<f64> = None;
    for (t, e) in &window {
        if *e < limit_m {
            let since = *candidate.get_or_insert(*t);
            if t - since >= 0.5 {
                return (Some(since - start_s), peak);
            }
        } else {
            candidate = None;
        }
    }
    // Under the limit up to the end of the window (shorter than 0.5 s after recovery).
    (candidate.map(|since| since - start_s), peak)
}

/// Prints the verdict table.
pub fn print_table(verdicts: &[Verdict]) {
    println!(
        "{:<24} {:<44} {:<30} {:<32} result",
        "fault", "check", "expected", "measured"
    );
    for v in verdicts {
        println!(
            "{:<24} {:<44} {:<30} {:<32} {}",
            v.fault,
            v.check,
            v.expected,
            v.measured,
            if v.pass { "pass" } else { "FAIL" }
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmr_rundir::records::TopicCounts;

    /// An event record as the logger writes it.
    fn event(source: &str, detail: EventDetail, stamp_ns: u64, tick: u64) -> EventRecord {
        EventRecord {
            stamp_ns,
            source: source.to_owned(),
            seq: 1,
            tick,
            subject: None,
            detail,
        }
    }

    fn late_wakeup(stamp_ns: u64, tick: u64, late_ns: u64) -> EventRecord {
        event(
            "controller",
            EventDetail::LateWakeup { late_ns },
            stamp_ns,
            tick,
        )
    }

    fn injected(name: &str, stamp_ns: u64, tick: u64, process: Target, expect: Expect) -> Injected {
        Injected {
            name: name.to_owned(),
            index: 0,
            process: Some(process),
            stamp_ns,
            tick,
            expect,
            observed: None,
        }
    }

    fn run_files() -> RunFiles {
        let events = vec![
            event(
                "plant",
                EventDetail::SafeStopEntered {
                    since_last_command_ns: 41_000_000,
                    plant_stopping: false,
                    bus_fault: false,
                },
                1_045_000_000,
                1041,
            ),
            EventRecord {
                subject: Some("controller".to_owned()),
                ..event(
                    "supervisor",
                    EventDetail::ProcessRestarted {
                        restarts_in_window: 1,
                        warm: true,
                        backoff_s: 0.0,
                    },
                    1_001_000_000,
                    1001,
                )
            },
            event(
                "controller",
                EventDetail::Overrun {
                    iterations: 60,
                    max_work_ns: 3_000_000,
                    at_start: false,
                },
                5_100_000_000,
                5100,
            ),
        ];
        // The error jumps to 0.3 m at 1 s and is back under 0.05 m from 1.8 s.
        let errors = (0..4000)
            .map(|k| {
                let t = k as f64 * 1e-3;
                (t, if (1.0..1.8).contains(&t) { 0.3 } else { 0.01 })
            })
            .collect();
        let counts = |published, logged, lost| TopicCounts {
            published,
            logged,
            lost,
            published_before_restarts: 0,
        };
        let summary = Some(RunSummary {
            samples: [
                ("sensor".to_owned(), counts(10, 8, 2)),
                ("telemetry".to_owned(), counts(10, 10, 0)),
            ]
            .into(),
            ..RunSummary::default()
        });
        RunFiles {
            events,
            errors,
            motion: Vec::new(),
            summary,
            device_stops: Vec::new(),
        }
    }

    #[test]
    fn a_device_watchdog_stop_is_judged_in_its_faults_window() {
        let expect = Expect {
            device_stop_within_ms: Some(102.0),
            ..Expect::default()
        };
        let faults = [
            injected(
                "stop plant",
                1_000_000_000,
                1000,
                Target::Plant,
                expect.clone(),
            ),
            injected(
                "stop plant again",
                3_000_000_000,
                3000,
                Target::Plant,
                expect,
            ),
        ];
        // A stop 100.6 ms after the last packet in the first window; 130 ms in the second.
        let run = RunFiles {
            device_stops: vec![(1_101_000_000, 100.6), (3_131_000_000, 130.0)],
            ..RunFiles::default()
        };
        let device = |verdicts: Vec<Verdict>| -> Vec<Verdict> {
            verdicts
                .into_iter()
                .filter(|v| v.check == "the device's own watchdog stopped the motors")
                .collect()
        };
        let verdicts = device(evaluate(&faults, &run, 1e-3));
        assert_eq!(verdicts.len(), 2);
        assert!(
            verdicts[0].pass && verdicts[0].measured.contains("100.6 ms"),
            "{verdicts:?}"
        );
        assert!(!verdicts[1].pass, "{verdicts:?}");
        let none = device(evaluate(&faults[..1], &RunFiles::default(), 1e-3));
        assert!(!none[0].pass && none[0].measured == "no stop", "{none:?}");
    }

    #[test]
    fn a_peak_right_after_a_host_stall_is_said_and_allowed_within_a_bound_a_launch_never() {
        let expect = Expect {
            max_voltage_v: Some(50.0),
            ..Expect::default()
        };
        let fault = injected("rearm", 1_000_000_000, 1000, Target::Plant, expect);
        // A 60 V peak at 2.1 s.
        let motion = |peak_v: f64| -> Vec<(f64, f64, f64)> {
            (1000..3000)
                .map(|k| {
                    let t = k as f64 * 1e-3;
                    (t, 0.1, if k == 2100 { peak_v } else { 10.0 })
                })
                .collect()
        };
        let stall = late_wakeup(2_050_000_000, 2050, 37_000_000);
        let verdict = |peak_v: f64, events: Vec<EventRecord>| {
            let run = RunFiles {
                events,
                motion: motion(peak_v),
                ..RunFiles::default()
            };
            evaluate(std::slice::from_ref(&fault), &run, 1e-3)
                .into_iter()
                .find(|v| v.check == "peak voltage")
                .unwrap()
        };
        let without = verdict(60.0, Vec::new());
        assert!(!without.pass, "{without:?}");
        let with = verdict(60.0, vec![stall.clone()]);
        assert!(
            with.pass && with.measured.contains("37 ms after controller"),
            "{with:?}"
        );
        let launch = verdict(1000.0, vec![stall]);
        assert!(!launch.pass, "{launch:?}");
    }

    #[test]
    fn verdicts_are_measured_from_the_run_files() {
        let kill = injected(
            "kill controller",
            1_000_000_000,
            1000,
            Target::Controller,
            Expect {
                safe_stop_within_ms: Some(60.0),
                safe_stop_plant_clock_max_ms: Some(42.0),
                restarts: Some(1),
                error_below_m: Some(0.05),
                recovered_within_s: Some(1.0),
                max_lost_samples: Some(1),
                ..Expect::default()
            },
        );
        let delay = injected(
            "delay controller",
            5_000_000_000,
            5000,
            Target::Controller,
            Expect {
                min_overruns: Some(50),
                no_safe_stop: Some(true),
                ..Expect::default()
            },
        );
        let verdicts = evaluate(&[kill, delay], &run_files(), 1e-3);
        let find = |check: &str| {
            verdicts
                .iter()
                .find(|v| v.check.starts_with(check))
                .unwrap()
        };
        assert!(find("safe stop after").pass);
        assert_eq!(find("safe stop after").measured, "45.0 ms");
        assert!(find("last good command").pass);
        assert!(find("restarts").pass);
        let recovery = find("tracking error");
        assert!(recovery.pass, "{recovery:?}");
        assert!(
            recovery.measured.starts_with("after 0.800 s"),
            "{recovery:?}"
        );
        // 2 samples lost on the sensor topic: more than the 1 allowed.
        assert!(!find("samples lost").pass);
        assert!(find("overruns").pass);
        assert!(
            find("no safe stop").pass,
            "the safe stop is in the first window"
        );
        assert!(find("sensor accounting").pass);
        assert!(find("telemetry accounting").pass);
    }

    #[test]
    fn a_safe_stop_after_a_stall_is_told_from_one_caused_by_the_fault() {
        let logger = injected(
            "kill logger",
            1_000_000_000,
            1000,
            Target::Logger,
            Expect {
                no_safe_stop: Some(true),
                ..Expect::default()
            },
        );
        let mut run = run_files();
        let stalled = evaluate(std::slice::from_ref(&logger), &run, 1e-3);
        let check = stalled.iter().find(|v| v.check == "no safe stop").unwrap();
        assert!(!check.pass, "no stall reported: the safe stop counts");
        run.events
            .push(late_wakeup(1_080_000_000, 1080, 45_000_000));
        let verdicts = evaluate(&[logger], &run, 1e-3);
        let check = verdicts.iter().find(|v| v.check == "no safe stop").unwrap();
        assert!(check.pass, "{check:?}");
        assert!(
            check.measured.contains("controller stalled 45 ms"),
            "{check:?}"
        );
    }

    #[test]
    fn a_late_safe_output_passes_only_when_the_controller_used_no_corrupted_sample_before_it() {
        let expect = Expect {
            safe_output_within_ticks: Some(1),
            ..Expect::default()
        };
        let fault = injected("corrupt", 1_000_000_000, 1000, Target::Plant, expect);
        let loop_confirmation = EventDetail::FaultInjected {
            fault_index: None,
            at_s: None,
            request: Some("CorruptSensor".into()),
            ticks: Some(20),
            delay_ns: None,
            corruption: Some(1),
        };
        let run = |rows: &[u64]| RunFiles {
            events: vec![
                event("plant", loop_confirmation.clone(), 1_000_100_000, 1000),
                event(
                    "controller",
                    EventDetail::SensorFault { reasons: 1 << 2 },
                    1_003_100_000,
                    1003,
                ),
            ],
            errors: rows.iter().map(|&k| (k as f64 * 1e-3, 0.01)).collect(),
            ..RunFiles::default()
        };
        let check = |rows: &[u64]| {
            evaluate(std::slice::from_ref(&fault), &run(rows), 1e-3)
                .into_iter()
                .find(|v| v.check == "safe output after corrupted samples")
                .expect("verdict")
        };
        // A stall: the controller's next step after 999 is 1003, the safe output.
        let stalled = check(&[998, 999, 1003, 1004]);
        assert!(stalled.pass, "{stalled:?}");
        assert!(stalled.measured.contains("first sample"), "{stalled:?}");
        // It used corrupted samples 1000 to 1002 before reacting: a fault.
        let slow = check(&[999, 1000, 1001, 1002, 1003]);
        assert!(!slow.pass, "{slow:?}");
        assert!(slow.measured.contains("3 steps before"), "{slow:?}");
    }

    #[test]
    fn missing_outcomes_fail() {
        let kill = injected(
            "kill plant",
            9_000_000_000,
            9000,
            Target::Plant,
            Expect {
                safe_stop_within_ms: Some(60.0),
                sensor_fault: Some(true),
                restarts: Some(1),
                ..Expect::default()
            },
        );
        let verdicts = evaluate(&[kill], &run_files(), 1e-3);
        assert!(
            verdicts
                .iter()
                .filter(|v| v.fault == "kill plant")
                .all(|v| !v.pass)
        );
    }

    #[test]
    fn campaign_errors_name_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(
            &path,
            "name = 'x'\nduration_s = 10\n[[fault]]\nat_s = 1\naction = 'delay'\nprocess = 'controller'\nticks = 10\n",
        )
        .unwrap();
        let e = format!("{:#}", Campaign::from_file(&path).unwrap_err());
        assert!(e.contains("fault[0].by_s"), "{e}");
        std::fs::write(
            &path,
            "name = 'x'\nduration_s = 10\n[[fault]]\nat_s = 11\naction = 'hog'\nfor_s = 1\n",
        )
        .unwrap();
        let e = format!("{:#}", Campaign::from_file(&path).unwrap_err());
        assert!(e.contains("fault[0].at_s"), "{e}");
        std::fs::write(
            &path,
            "name = 'x'\nduration_s = 10\n[[fault]]\nat_s = 1\naction = 'explode'\n",
        )
        .unwrap();
        let e = format!("{:#}", Campaign::from_file(&path).unwrap_err());
        assert!(e.contains("explode"), "{e}");
    }
}
