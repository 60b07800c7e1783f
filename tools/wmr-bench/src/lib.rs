//! `wmr-bench`: how well a 1 kHz loop holds on this machine, and how close the stack comes to
//! what the machine itself allows, measured side by side in one session.
//!
//! For each cell of the matrix (load x policy x trigger x pinning) it measures the machine's limit
//! (cyclictest with the controller's scheduling, or the built-in equivalent loop) and a real-time
//! run of the stack (`wmr-stack run`), either one after the other (`interleaved`, the default) or
//! at the same time (`concurrent`); once per session it measures raw iceoryx2 (`wmr-stack
//! pingpong`, busy poll and event wake-up). It writes `BENCH_DIR/bench.json`, one stack run
//! directory per cell (with the baselines beside it in `baseline.hlog`), and prints the key table.

pub mod baseline;
pub mod compare;
pub mod cyclictest;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use wmr_rundir::records::{MissCounts, RunSummary, SUMMARY_FILE};

use anyhow::Context;
use hdrhistogram::Histogram;
use wmr_config::{ControllerTrigger, Scenario};
use wmr_report::bench::{BenchFile, Cell, Comparison};
use wmr_runtime::histogram::summarise;
use wmr_runtime::hlog;
use wmr_runtime::machine::MachineInfo;

/// CPU load during a cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Load {
    /// Nothing else runs.
    Idle,
    /// Every CPU busy: `stress-ng --cpu N` (N = logical CPUs), or the built-in hog without it.
    Stress,
}

/// Scheduling policy of the loops (and of the baseline).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Policy {
    /// SCHED_FIFO at the scenario's priority (80 by default).
    Fifo,
    /// SCHED_OTHER.
    Other,
}

/// Controller trigger (`runtime.controller_trigger`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Trigger {
    /// Own absolute deadlines, 200 us after the plant's.
    Timer,
    /// Woken by the plant's `sensor_ready` event.
    Sensor,
}

/// CPU affinity of the loops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Pinning {
    /// Not pinned.
    Unpinned,
    /// Controller (and the baseline) on CPU 0, plant on CPU 1 (CPU 0 on a one-CPU machine).
    Pinned,
    /// Plant and controller (and the baseline) on one CPU, the last, the logger on CPU 0 (the
    /// same CPU on a one-CPU machine).
    Shared,
}

/// Which baseline to measure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BaselineChoice {
    /// cyclictest where installed, else the built-in loop.
    Auto,
    /// cyclictest (an error where it is not installed).
    Cyclictest,
    /// The built-in loop only.
    Builtin,
    /// Both; the ratios use cyclictest.
    Both,
}

/// When the baseline runs relative to the stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Schedule {
    /// Baseline, then the stack, under the same load (neither disturbs the other).
    Interleaved,
    /// Baseline and stack at the same time (same conditions, but they compete for the CPUs).
    Concurrent,
}

/// Arguments of `wmr-bench`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    version,
    about = "Jitter benchmark of the wmr-rt stack against the machine's own limit"
)]
pub struct BenchArgs {
    /// Bench directory: bench.json, report.md, cells/<cell>/run/.
    #[arg(long, default_value = "runs/bench")]
    pub out: PathBuf,
    /// Length of each measurement (baseline, stack), s.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// Loads to measure under (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "idle")]
    pub load: Vec<Load>,
    /// Scheduling policies (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "fifo")]
    pub policy: Vec<Policy>,
    /// Controller triggers (comma-separated).
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "timer,sensor"
    )]
    pub trigger: Vec<Trigger>,
    /// Affinities (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "unpinned")]
    pub pinning: Vec<Pinning>,
    /// Every combination: idle,stress x fifo,other x timer,sensor x unpinned,pinned (16 cells).
    #[arg(long)]
    pub full_matrix: bool,
    /// Baseline to measure.
    #[arg(long, value_enum, default_value = "auto")]
    pub baseline: BaselineChoice,
    /// Baseline and stack one after the other, or at the same time.
    #[arg(long, value_enum, default_value = "interleaved")]
    pub schedule: Schedule,
    /// Interleaved: blocks each cell's `--duration` is cut into, baseline and stack alternating
    /// (A B A B ...) so that the host's drift falls on both; each ratio gets its spread over the
    /// blocks. Each block is at least 1 s.
    #[arg(long, default_value_t = 4)]
    pub blocks: u32,
    /// Round trips of each raw iceoryx2 ping-pong.
    #[arg(long, default_value_t = 20_000)]
    pub pingpong_samples: u64,
    /// Built-in scenario of the stack runs (default: the embedded default, paper).
    #[arg(long, conflicts_with = "config")]
    pub scenario: Option<String>,
    /// Scenario file of the stack runs.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Prefix of the iceoryx2 instances used (one per cell and one per ping-pong).
    #[arg(long, default_value = "bench")]
    pub instance: String,
    /// Render report.md and the figures of every cell at the end (wmr-report).
    #[arg(long)]
    pub report: bool,
}

/// One cell's settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CellSpec {
    /// Load.
    pub load: Load,
    /// Policy.
    pub policy: Policy,
    /// Trigger.
    pub trigger: Trigger,
    /// Pinning.
    pub pinning: Pinning,
}

fn value_name<T: clap::ValueEnum>(v: T) -> String {
    v.to_possible_value()
        .map(|p| p.get_name().to_owned())
        .unwrap_or_default()
}

impl CellSpec {
    /// `idle-fifo-timer-unpinned`.
    pub fn name(&self) -> String {
        format!(
            "{}-{}-{}-{}",
            value_name(self.load),
            value_name(self.policy),
            value_name(self.trigger),
            value_name(self.pinning)
        )
    }
}

/// The cells the flags ask for, in a fixed order (load, policy, trigger, pinning), each once.
pub fn cells(args: &BenchArgs) -> Vec<CellSpec> {
    let (loads, policies, triggers, pinnings) = if args.full_matrix {
        (
            vec![Load::Idle, Load::Stress],
            vec![Policy::Fifo, Policy::Other],
            vec![Trigger::Timer, Trigger::Sensor],
            vec![Pinning::Unpinned, Pinning::Pinned],
        )
    } else {
        (
            args.load.clone(),
            args.policy.clone(),
            args.trigger.clone(),
            args.pinning.clone(),
        )
    };
    let mut out = Vec::new();
    for &load in &loads {
        for &policy in &policies {
            for &trigger in &triggers {
                for &pinning in &pinnings {
                    let cell = CellSpec {
                        load,
                        policy,
                        trigger,
                        pinning,
                    };
                    if !out.contains(&cell) {
                        out.push(cell);
                    }
                }
            }
        }
    }
    out
}

/// The CPUs of the pinned cells: (controller and baseline, plant).
pub fn pinned_cpus(logical_cpus: usize) -> (usize, usize) {
    (0, if logical_cpus > 1 { 1 } else { 0 })
}

/// The scenario a cell runs: the base scenario with the cell's trigger, policy and pinning.
pub fn cell_scenario(base: &Scenario, cell: &CellSpec, logical_cpus: usize) -> Scenario {
    let mut s = base.clone();
    s.runtime.controller_trigger = match cell.trigger {
        Trigger::Timer => ControllerTrigger::Timer,
        Trigger::Sensor => ControllerTrigger::Sensor,
    };
    for process in [&mut s.runtime.plant, &mut s.runtime.controller] {
        process.priority = match cell.policy {
            Policy::Fifo => process.priority.or(Some(80)),
            Policy::Other => None,
        };
        process.cpu = None;
    }
    s.runtime.logger.cpu = None;
    match cell.pinning {
        Pinning::Unpinned => {}
        Pinning::Pinned => {
            let (controller, plant) = pinned_cpus(logical_cpus);
            s.runtime.controller.cpu = Some(controller);
            s.runtime.plant.cpu = Some(plant);
        }
        Pinning::Shared => {
            let loops = logical_cpus.saturating_sub(1);
            s.runtime.controller.cpu = Some(loops);
            s.runtime.plant.cpu = Some(loops);
            s.runtime.logger.cpu = Some(0);
        }
    }
    s
}

/// Starts the cell's load; `None` for idle. Returns what generates it.
enum LoadGuard {
    None,
    StressNg(Child),
    Hog(wmr_runtime::load::CpuHog),
}

impl LoadGuard {
    fn start(
        load: Load,
        cpus: usize,
        stress_ng: Option<&Path>,
        seconds: f64,
    ) -> anyhow::Result<(Self, String)> {
        match (load, stress_ng) {
            (Load::Idle, _) => Ok((Self::None, "none".into())),
            (Load::Stress, Some(binary)) => {
                let child = Command::new(binary)
                    .args(["--cpu", &cpus.to_string(), "--timeout"])
                    .arg(format!("{}s", seconds.ceil() as u64 + 5))
                    .stdout(Stdio::null())
                    .stderr(Stdio::null())
                    .spawn()
                    .with_context(|| format!("starting {}", binary.display()))?;
                // Let the workers start before measuring.
                std::thread::sleep(Duration::from_millis(300));
                Ok((Self::StressNg(child), format!("stress-ng --cpu {cpus}")))
            }
            (Load::Stress, None) => Ok((
                Self::Hog(wmr_runtime::load::CpuHog::start(
                    cpus,
                    Duration::from_secs_f64(seconds + 5.0),
                )),
                format!("built-in hog, {cpus} threads"),
            )),
        }
    }

    fn stop(self) {
        match self {
            Self::None => {}
            Self::StressNg(mut child) => {
                // SIGTERM lets stress-ng stop its workers.
                // SAFETY: kill(2) on our own child's pid.
                unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
                let _ = child.wait();
            }
            Self::Hog(hog) => hog.stop(),
        }
    }
}

/// A program on `PATH`, if any.
pub fn find_on_path(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|dir| dir.join(name))
        .find(|p| p.is_file())
}

fn stress_ng_version(binary: &Path) -> Option<String> {
    let out = Command::new(binary).arg("--version").output().ok()?;
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .next()
        .map(|l| l.trim().to_owned())
}

/// The baselines measured for one cell, by tag (`baseline.cyclictest`, `baseline.cyclictest_co`,
/// `baseline.builtin`, `baseline.builtin_co`).
type Baselines = BTreeMap<String, Histogram<u64>>;

struct Tools {
    wmr_stack: PathBuf,
    cyclictest: Option<PathBuf>,
    stress_ng: Option<PathBuf>,
}

fn measure_baselines(
    tools: &Tools,
    choice: BaselineChoice,
    scenario: &Scenario,
    duration_s: f64,
    cell_dir: &Path,
) -> anyhow::Result<Baselines> {
    let period_ns = scenario.timing.period_ns();
    let controller = scenario.runtime.controller;
    let mut out = Baselines::new();
    let use_cyclictest = match choice {
        BaselineChoice::Builtin => false,
        BaselineChoice::Auto => tools.cyclictest.is_some(),
        BaselineChoice::Cyclictest | BaselineChoice::Both => true,
    };
    let use_builtin = match choice {
        BaselineChoice::Builtin | BaselineChoice::Both => true,
        BaselineChoice::Auto => tools.cyclictest.is_none(),
        BaselineChoice::Cyclictest => false,
    };
    if use_cyclictest {
        let binary = tools.cyclictest.as_ref().context(
            "--baseline cyclictest: cyclictest is not installed (Debian: apt-get install rt-tests)",
        )?;
        let args = cyclictest::arguments(
            controller.priority,
            controller.cpu,
            period_ns / 1000,
            duration_s,
        );
        let output = Command::new(binary)
            .args(&args)
            .output()
            .with_context(|| format!("running {}", binary.display()))?;
        let text = String::from_utf8_lossy(&output.stdout).into_owned();
        wmr_rundir::private_dir::replace_file(&cell_dir.join("cyclictest.txt"), text.as_bytes())
            .with_context(|| format!("writing {}", cell_dir.join("cyclictest.txt").display()))?;
        anyhow::ensure!(
            output.status.success(),
            "cyclictest {} failed ({}): {}",
            args.join(" "),
            output.status,
            String::from_utf8_lossy(&output.stderr).trim()
        );
        let result = cyclictest::parse(&text).context("reading cyclictest's histogram")?;
        let corrected = result.latency.clone_correct(period_ns);
        out.insert("baseline.cyclictest".into(), result.latency);
        out.insert("baseline.cyclictest_co".into(), corrected);
    }
    if use_builtin {
        let result = baseline::run(
            controller,
            scenario.runtime.lock_memory,
            Duration::from_nanos(period_ns),
            Duration::from_secs_f64(duration_s),
        )
        .context("running the built-in baseline loop")?;
        out.insert("baseline.builtin".into(), result.latency);
        out.insert("baseline.builtin_co".into(), result.latency_co);
    }
    Ok(out)
}

fn run_stack(
    tools: &Tools,
    config: &Path,
    instance: &str,
    duration_s: f64,
    run_dir: &Path,
) -> anyhow::Result<Child> {
    Command::new(&tools.wmr_stack)
        .arg("run")
        .arg("--config")
        .arg(config)
        .args(["--instance", instance, "--duration"])
        .arg(duration_s.to_string())
        .arg("--out")
        .arg(run_dir)
        .args(["--log", "warn"])
        .stdout(Stdio::null())
        .spawn()
        .with_context(|| format!("starting {}", tools.wmr_stack.display()))
}

/// Raw iceoryx2 ping-pong in the given wake-up modes, the event mode's sides at `priority`
/// (0: SCHED_OTHER), the measuring side on `cpus.0` and the echo on `cpus.1` where given (the
/// plant's and the controller's CPUs: the stack's hop); the histograms by tag (`pingpong.busy`,
/// `pingpong.event`).
fn run_pingpong(
    tools: &Tools,
    args: &BenchArgs,
    modes: &[&str],
    priority: u8,
    cpus: (Option<usize>, Option<usize>),
    dir: &Path,
) -> anyhow::Result<Baselines> {
    let mut out = Baselines::new();
    for mode in modes {
        let file = dir.join(format!("pingpong-{mode}.hlog"));
        let status = Command::new(&tools.wmr_stack)
            .args(["pingpong", "--wakeup", mode, "--samples"])
            .arg(args.pingpong_samples.to_string())
            .arg(format!("--priority={priority}"))
            .args(cpus.0.map(|cpu| format!("--leader-cpu={cpu}")))
            .args(cpus.1.map(|cpu| format!("--echo-cpu={cpu}")))
            .args([
                "--instance",
                &format!("{}{}pp", args.instance, std::process::id()),
            ])
            .arg("--hlog")
            .arg(&file)
            .stdout(Stdio::null())
            .status()
            .context("running wmr-stack pingpong")?;
        anyhow::ensure!(
            status.success(),
            "wmr-stack pingpong --wakeup {mode} failed ({status})"
        );
        out.extend(
            hlog::read_totals(&file).with_context(|| format!("reading {}", file.display()))?,
        );
    }
    Ok(out)
}

/// The key table's rows of one cell: the timed loop's wake-up latency against the baseline
/// (raw, with the 1.1x goals, and coordinated-omission corrected), the plant's wake-up latency,
/// and with the `sensor` trigger the IPC hop against raw iceoryx2's event wake-up (1.5x goal).
pub fn comparisons(
    trigger: Trigger,
    stack: &BTreeMap<String, Histogram<u64>>,
    baselines: &Baselines,
    pingpong: &Baselines,
) -> Vec<Comparison> {
    let empty = hlog::empty_total();
    let get =
        |map: &'_ Baselines, key: &str| map.get(key).cloned().unwrap_or_else(|| empty.clone());
    let source = if baselines.contains_key("baseline.cyclictest") {
        "baseline.cyclictest"
    } else {
        "baseline.builtin"
    };
    let source_co = format!("{source}_co");
    let mut out = Vec::new();
    // The controller has its own deadlines only with the timer trigger; with the sensor trigger
    // the timed loop is the plant's.
    let (timed, timed_co) = match trigger {
        Trigger::Timer => ("controller.wakeup_latency", "controller.wakeup_latency_co"),
        Trigger::Sensor => ("plant.wakeup_latency", "plant.wakeup_latency_co"),
    };
    out.push(compare::compare(
        "wake-up latency",
        timed,
        &get(stack, timed),
        source,
        &get(baselines, source),
        &compare::WAKEUP_GOALS,
    ));
    out.push(compare::compare(
        "wake-up latency (CO)",
        timed_co,
        &get(stack, timed_co),
        &source_co,
        &get(baselines, &source_co),
        &[],
    ));
    // The canaries ran in the same run, on the same CPUs, over the same seconds: the loop's
    // latency against theirs is a baseline no host drift can separate from the stack's.
    if stack
        .get("canary.wakeup_latency")
        .is_some_and(|h| !h.is_empty())
    {
        out.push(compare::compare(
            "wake-up latency vs the canaries (same run)",
            timed,
            &get(stack, timed),
            "canary.wakeup_latency",
            &get(stack, "canary.wakeup_latency"),
            &[],
        ));
    }
    if trigger == Trigger::Timer {
        out.push(compare::compare(
            "plant wake-up latency",
            "plant.wakeup_latency",
            &get(stack, "plant.wakeup_latency"),
            source,
            &get(baselines, source),
            &[],
        ));
    } else {
        out.push(compare::compare(
            "IPC hop",
            "controller.ipc_hop",
            &get(stack, "controller.ipc_hop"),
            "pingpong.event",
            &get(pingpong, "pingpong.event"),
            &compare::IPC_GOALS,
        ));
    }
    out
}

/// One block of a cell: a baseline measurement and a stack run.
struct Block {
    baselines: Baselines,
    stack: BTreeMap<String, Histogram<u64>>,
    summary: RunSummary,
}

impl Block {
    /// Reads the stack run of `run_dir` and stores `baselines` beside it (`baseline.hlog`).
    fn read(run_dir: &Path, baselines: Baselines, block_s: f64) -> anyhow::Result<Self> {
        let stack = hlog::read_totals(&run_dir.join("histograms.hlog"))
            .with_context(|| format!("reading {}", run_dir.join("histograms.hlog").display()))?;
        let stored: Vec<(&str, &Histogram<u64>)> =
            baselines.iter().map(|(k, h)| (k.as_str(), h)).collect();
        hlog::write_hlog(
            &run_dir.join(wmr_report::BASELINE_FILE),
            "wmr-bench baselines measured with this run, ns",
            Duration::from_secs_f64(block_s),
            &stored,
        )?;
        let summary_path = run_dir.join(SUMMARY_FILE);
        let summary: RunSummary = serde_json::from_str(
            &std::fs::read_to_string(&summary_path)
                .with_context(|| format!("reading {}", summary_path.display()))?,
        )
        .with_context(|| format!("parsing {}", summary_path.display()))?;
        Ok(Self {
            baselines,
            stack,
            summary,
        })
    }
}

/// The run directory of block `block` (from 0) of `blocks`: `run` for a single one, else
/// `run-1`, `run-2`, ...
pub fn block_run_dir(block: u32, blocks: u32) -> String {
    if blocks == 1 {
        "run".into()
    } else {
        format!("run-{}", block + 1)
    }
}

/// The histograms of several blocks added up, name by name.
pub fn merged<'a>(
    blocks: impl Iterator<Item = &'a BTreeMap<String, Histogram<u64>>>,
) -> BTreeMap<String, Histogram<u64>> {
    let mut out: BTreeMap<String, Histogram<u64>> = BTreeMap::new();
    for block in blocks {
        for (name, h) in block {
            let total = out.entry(name.clone()).or_insert_with(hlog::empty_total);
            // Both have the same auto-resizing bounds: adding cannot fail.
            let _ = total.add(h);
        }
    }
    out
}

/// The blocks' deadline misses added up, per loop and cause.
fn summed_misses(summaries: &[&RunSummary]) -> BTreeMap<String, MissCounts> {
    let mut out: BTreeMap<String, MissCounts> = BTreeMap::new();
    for (process, c) in summaries.iter().flat_map(|s| s.deadline_misses.iter()) {
        let total = out.entry(process.clone()).or_default();
        total.own += c.own;
        total.outside += c.outside;
        total.unattributed += c.unattributed;
    }
    out
}

/// Runs the benchmark and writes `bench.json` (and the report with `--report`).
pub fn run(args: &BenchArgs) -> anyhow::Result<BenchFile> {
    anyhow::ensure!(
        args.duration.is_finite() && args.duration >= 1.0,
        "--duration = {} is not allowed: expected at least 1 s per measurement",
        args.duration
    );
    anyhow::ensure!(
        args.blocks >= 1 && args.duration / f64::from(args.blocks) >= 1.0,
        "--blocks = {} is not allowed with --duration = {}: expected 1 to {} (blocks of at least \
         1 s)",
        args.blocks,
        args.duration,
        args.duration.floor()
    );
    anyhow::ensure!(
        args.pingpong_samples > 0,
        "--pingpong-samples = 0 is not allowed: expected at least 1"
    );
    let (base, _) = Scenario::load(args.config.as_deref(), args.scenario.as_deref())?;
    let tools = Tools {
        wmr_stack: wmr_runtime::sibling_binary("wmr-stack")?,
        cyclictest: cyclictest::find(),
        stress_ng: find_on_path("stress-ng"),
    };
    if tools.cyclictest.is_none() {
        tracing::warn!(
            "cyclictest not found: the built-in loop is the baseline (Debian: apt-get install rt-tests)"
        );
    }
    let machine = MachineInfo::probe();
    let cpus = machine.logical_cpus.max(1);
    // Ours and writable by nobody else (or refused by name), every file created anew.
    wmr_rundir::private_dir::prepare_private_dir(&args.out)?;
    let specs = cells(args);
    eprintln!(
        "wmr-bench: {} cell(s) of {} s per measurement; raw iceoryx2 ping-pong first",
        specs.len(),
        args.duration
    );
    // The session's raw iceoryx2 figures: idle, the controller's default scheduling.
    let pingpong = run_pingpong(
        &tools,
        args,
        &["busy", "event"],
        80,
        (None, None),
        &args.out,
    )?;
    let mut bench = BenchFile {
        machine,
        command: std::env::args().collect::<Vec<_>>().join(" "),
        cyclictest: tools.cyclictest.as_deref().and_then(cyclictest::version),
        stress_ng: tools.stress_ng.as_deref().and_then(stress_ng_version),
        pingpong: pingpong
            .iter()
            .map(|(k, h)| {
                (
                    k.trim_start_matches("pingpong.").to_owned(),
                    summarise(h, 0),
                )
            })
            .collect(),
        cells: Vec::new(),
    };
    for (index, spec) in specs.iter().enumerate() {
        let name = spec.name();
        eprintln!("wmr-bench: cell {}/{}: {name}", index + 1, specs.len());
        let cell_dir = args.out.join("cells").join(&name);
        let run_dir = cell_dir.join("run");
        if run_dir.exists() {
            std::fs::remove_dir_all(&run_dir)
                .with_context(|| format!("clearing {}", run_dir.display()))?;
        }
        wmr_rundir::private_dir::prepare_private_dir(&cell_dir)?;
        let scenario = cell_scenario(&base, spec, cpus);
        let config = cell_dir.join("cell.toml");
        wmr_rundir::private_dir::replace_file(&config, scenario.to_toml_string()?.as_bytes())
            .with_context(|| format!("writing {}", config.display()))?;
        let instance = format!("{}{}c{index}", args.instance, std::process::id());
        let blocks = match args.schedule {
            Schedule::Interleaved => args.blocks,
            Schedule::Concurrent => 1,
        };
        let block_s = args.duration / f64::from(blocks);
        let measurements = match args.schedule {
            Schedule::Interleaved => 2.0,
            Schedule::Concurrent => 1.0,
        };
        let (load, load_source) = LoadGuard::start(
            spec.load,
            cpus,
            tools.stress_ng.as_deref(),
            measurements * (args.duration + 5.0 * f64::from(blocks)),
        )?;
        let measured = (|| -> anyhow::Result<(Vec<Block>, Baselines)> {
            // The cell's own raw hop: under its load, with its policy, from the plant's CPU to
            // the controller's (as the stack's sensor-to-controller hop runs).
            let priority = scenario.runtime.controller.priority.unwrap_or(0);
            let cpus = (scenario.runtime.plant.cpu, scenario.runtime.controller.cpu);
            let cell_pingpong = run_pingpong(&tools, args, &["event"], priority, cpus, &cell_dir)?;
            let mut measured = Vec::with_capacity(blocks as usize);
            for block in 0..blocks {
                let run_dir = cell_dir.join(block_run_dir(block, blocks));
                if run_dir.exists() {
                    std::fs::remove_dir_all(&run_dir)
                        .with_context(|| format!("clearing {}", run_dir.display()))?;
                }
                let instance = format!("{instance}b{block}");
                let baselines =
                    || measure_baselines(&tools, args.baseline, &scenario, block_s, &cell_dir);
                let stack = || run_stack(&tools, &config, &instance, block_s, &run_dir);
                // Interleaved: A (baseline) then B (stack), block after block, so that the
                // host's drift over the cell falls on both alike.
                let (baselines, mut stack) = match args.schedule {
                    Schedule::Interleaved => {
                        let baselines = baselines()?;
                        (Ok(baselines), stack()?)
                    }
                    Schedule::Concurrent => {
                        let stack = stack()?;
                        // The stack's start-up (logger, controller, plant) takes a moment.
                        std::thread::sleep(Duration::from_millis(500));
                        (baselines(), stack)
                    }
                };
                let status = stack.wait().context("waiting for wmr-stack")?;
                anyhow::ensure!(status.success(), "wmr-stack run failed ({status})");
                measured.push(Block::read(&run_dir, baselines?, block_s)?);
            }
            Ok((measured, cell_pingpong))
        })();
        load.stop();
        let (measured, cell_pingpong) = measured.with_context(|| format!("cell {name}"))?;
        let stack = merged(measured.iter().map(|b| &b.stack));
        let baselines = merged(measured.iter().map(|b| &b.baselines));
        let mut rows = comparisons(spec.trigger, &stack, &baselines, &cell_pingpong);
        for block in &measured {
            let of_block =
                comparisons(spec.trigger, &block.stack, &block.baselines, &cell_pingpong);
            for (row, block_row) in rows.iter_mut().zip(of_block) {
                row.block_ratios.push(block_row.ratio);
            }
        }
        let summaries: Vec<&RunSummary> = measured.iter().map(|b| &b.summary).collect();
        bench.cells.push(Cell {
            name: name.clone(),
            load: value_name(spec.load),
            load_source,
            policy: value_name(spec.policy),
            trigger: value_name(spec.trigger),
            pinned: spec.pinning != Pinning::Unpinned,
            pinning: value_name(spec.pinning),
            duration_s: args.duration,
            blocks,
            block_run_dirs: (0..blocks)
                .map(|b| format!("cells/{name}/{}", block_run_dir(b, blocks)))
                .collect(),
            baseline_source: if baselines.contains_key("baseline.cyclictest") {
                "cyclictest".into()
            } else {
                "builtin".into()
            },
            run_dir: format!("cells/{name}/{}", block_run_dir(0, blocks)),
            stack_histograms: stack
                .iter()
                .map(|(k, h)| (k.clone(), summarise(h, 0)))
                .collect(),
            baselines: baselines
                .iter()
                .chain(&cell_pingpong)
                .map(|(k, h)| (k.clone(), summarise(h, 0)))
                .collect(),
            comparisons: rows,
            deadline_misses: summed_misses(&summaries),
            allocations_per_cycle: summaries
                .iter()
                .flat_map(|s| s.allocations_per_cycle.iter())
                .fold(BTreeMap::new(), |mut most, (k, v)| {
                    let entry = most.entry(k.clone()).or_insert(*v);
                    *entry = entry.max(*v);
                    most
                }),
            missed_ticks: summaries.iter().map(|s| s.missed_ticks).sum(),
            rt: summaries.first().map(|s| s.rt.clone()).unwrap_or_default(),
        });
        // Written after every cell: an interrupted benchmark keeps what it measured.
        write_bench(&args.out, &bench)?;
    }
    if args.report {
        let rendered = wmr_report::render(&args.out, None)
            .with_context(|| format!("reporting {}", args.out.display()))?;
        eprintln!("wmr-bench: report {}", rendered.report.display());
    }
    Ok(bench)
}

/// Writes `bench.json`.
pub fn write_bench(dir: &Path, bench: &BenchFile) -> anyhow::Result<()> {
    let path = dir.join("bench.json");
    let text = serde_json::to_string_pretty(bench).context("encoding bench.json")?;
    wmr_rundir::private_dir::replace_file(&path, (text + "\n").as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[test]
    fn the_matrix_is_the_product_of_the_flags_without_repeats() {
        let args = BenchArgs::parse_from([
            "wmr-bench",
            "--load",
            "idle,stress",
            "--policy",
            "fifo",
            "--trigger",
            "timer,timer,sensor",
        ]);
        let names: Vec<String> = cells(&args).iter().map(CellSpec::name).collect();
        assert_eq!(
            names,
            [
                "idle-fifo-timer-unpinned",
                "idle-fifo-sensor-unpinned",
                "stress-fifo-timer-unpinned",
                "stress-fifo-sensor-unpinned"
            ]
        );
        let full = BenchArgs::parse_from(["wmr-bench", "--full-matrix"]);
        assert_eq!(cells(&full).len(), 16);
    }

    #[test]
    fn a_cell_scenario_carries_its_policy_trigger_and_cpus() {
        let base = Scenario::default_scenario().unwrap();
        let cell = CellSpec {
            load: Load::Idle,
            policy: Policy::Other,
            trigger: Trigger::Sensor,
            pinning: Pinning::Pinned,
        };
        let s = cell_scenario(&base, &cell, 2);
        assert_eq!(s.runtime.controller.priority, None);
        assert_eq!(s.runtime.controller_trigger, ControllerTrigger::Sensor);
        assert_eq!(
            (s.runtime.controller.cpu, s.runtime.plant.cpu),
            (Some(0), Some(1))
        );
        // It survives the trip through the cell's file.
        let back = Scenario::from_toml_str(&s.to_toml_string().unwrap(), "cell").unwrap();
        assert_eq!(back.runtime, s.runtime);
        let fifo = cell_scenario(
            &base,
            &CellSpec {
                policy: Policy::Fifo,
                pinning: Pinning::Unpinned,
                ..cell
            },
            1,
        );
        assert_eq!(fifo.runtime.plant.priority, Some(80));
        assert_eq!(fifo.runtime.plant.cpu, None);
        let shared = cell_scenario(
            &base,
            &CellSpec {
                pinning: Pinning::Shared,
                ..cell
            },
            2,
        );
        assert_eq!(
            (
                shared.runtime.controller.cpu,
                shared.runtime.plant.cpu,
                shared.runtime.logger.cpu
            ),
            (Some(1), Some(1), Some(0))
        );
    }

    #[test]
    fn the_timer_cell_compares_the_controller_and_the_sensor_cell_the_hop() {
        let mut h = hlog::empty_total();
        h.record_n(20_000, 100).unwrap();
        let stack: BTreeMap<String, Histogram<u64>> = [
            "controller.wakeup_latency",
            "controller.wakeup_latency_co",
            "plant.wakeup_latency",
            "plant.wakeup_latency_co",
            "controller.ipc_hop",
        ]
        .iter()
        .map(|k| ((*k).to_owned(), h.clone()))
        .collect();
        let baselines: Baselines = [
            ("baseline.builtin".to_owned(), h.clone()),
            ("baseline.builtin_co".to_owned(), h.clone()),
        ]
        .into();
        let pingpong: Baselines = [("pingpong.event".to_owned(), h.clone())].into();
        let timer = comparisons(Trigger::Timer, &stack, &baselines, &pingpong);
        assert_eq!(timer[0].stack_histogram, "controller.wakeup_latency");
        assert_eq!(timer[0].baseline_histogram, "baseline.builtin");
        assert!(timer[0].goals.iter().all(|g| g.met));
        assert!(timer.iter().all(|c| c.metric != "IPC hop"));
        let sensor = comparisons(Trigger::Sensor, &stack, &baselines, &pingpong);
        assert_eq!(sensor[0].stack_histogram, "plant.wakeup_latency");
        let hop = sensor.iter().find(|c| c.metric == "IPC hop").unwrap();
        assert_eq!(hop.ratio.p50, Some(1.0));
        assert_eq!(hop.goals[0].limit, 1.5);
    }
}
