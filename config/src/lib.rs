//! Scenario configuration of wmr-rt: one TOML file per scenario, parsed with serde and validated
//! on load. The built-in scenarios (`paper`, the default, `nodist`, `sin`, `driver24v`) are embedded in every
//! binary, so no file is needed to run them. Every key is documented in `config/README.md`.
//!
//! Every error names the key (`robot.mass_kg`, `plant.disturbance[1].end_s`, ...), the rejected
//! value and what is allowed.

pub mod parameters;

/// How every error and line of the stack writes a number (shortest round-trip form).
pub use wmr_plant::shown_value;

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use wmr_controller::{ControllerConfig, ReferenceConfig, TrackingController};
use wmr_drive::{DriveKind, DynamixelConfig, RoboClawConfig};
use wmr_plant::{
    Disturbance, EnvelopeConfig, ParameterError, Plant, PlantConfig, RobotParams, SafetyEnvelope,
};

/// The built-in scenarios, embedded at compile time: `(name, TOML text)`.
pub const BUILTIN_SCENARIOS: [(&str, &str); 4] = [
    ("paper", include_str!("../paper.toml")),
    ("nodist", include_str!("../nodist.toml")),
    ("sin", include_str!("../sin.toml")),
    ("driver24v", include_str!("../driver24v.toml")),
];

/// The shortest loop timeout (the controller's `sensor_timeout_s`, the plant's
/// `command_timeout_s`), in control periods.
pub const MIN_TIMEOUT_PERIODS: f64 = 2.0;

/// The longest run a scenario or `--duration` may ask for, s (11.6 days; 1e9 ticks at 1 kHz).
/// A deployment that must run longer runs until it is stopped (`wmr-stack run --duration 0`).
pub const MAX_DURATION_S: f64 = 1e6;

/// The shortest control period a real-time run may ask for, s (2 kHz). On the 2-vCPU machines
/// this stack is measured on, a loop's wake-up latency alone reaches 60 us to 1.7 ms at p99
/// (cyclictest at 1 kHz), and a 5 s default run here measured `plant.compute` p99 370 us and
/// `controller.ipc_hop` p50 193 us: a shorter period is mostly missed ticks (a 1e-5 s run missed
/// 176166 ticks and lost 298122 of 323332 sensor samples).
/// Offline (`wmr-sim`, lockstep) the model's own bound, 1e-5 s, applies.
pub const MIN_REALTIME_PERIOD_S: f64 = 5e-4;

/// The most samples a subscriber of the logger may buffer per topic (`logger_buffer_samples`;
/// a lockstep run buffers its whole length, so this also bounds a lockstep run's ticks).
pub const MAX_LOGGER_BUFFER_SAMPLES: usize = 1 << 20;

/// The scenario used when none is named.
pub const DEFAULT_SCENARIO: &str = "paper";

/// Why a configuration was rejected.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read configuration file {path}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The text is not valid TOML (a syntax error), at `line`:`column` (from 1).
    #[error("{origin}:{line}:{column}: not valid TOML: {message}")]
    Syntax {
        /// Where the text came from (a path or `builtin:NAME`).
        origin: String,
        /// Line of the error, from 1.
        line: usize,
        /// Column of the error (in characters), from 1.
        column: usize,
        /// The parser's explanation, one line.
        message: String,
    },
    /// The text has an unknown key, a missing key or a value of the wrong type.
    #[error("{origin}: key `{key}`: {message}")]
    Parse {
        /// Where the text came from (a path or `builtin:NAME`).
        origin: String,
        /// Dotted path of the offending key (`(top level)` for the file itself).
        key: String,
        /// The parser's explanation.
        message: String,
    },
    /// A value is out of its allowed range.
    #[error("{origin}: key `{key}` = {} is not allowed: expected {allowed}", shown_value(*.value))]
    Invalid {
        /// Where the text came from.
        origin: String,
        /// Dotted path of the key.
        key: String,
        /// The rejected value.
        value: f64,
        /// What would be accepted (for a rule between keys, with the other key's value).
        allowed: String,
    },
    /// `[reference] kind = "trajectory"` or `"path"`: its file was refused (the file, the line,
    /// the reason).
    #[error("{origin}: key `reference.file`: {refusal}")]
    Trajectory {
        /// Where the scenario came from.
        origin: String,
        /// What is wrong with the trajectory file (in the message, not a source: said once).
        refusal: wmr_controller::trajectory::TrajectoryError,
    },
    /// `--scenario NAME` named no built-in scenario.
    #[error("unknown scenario `{name}`; built-in scenarios: {available}")]
    UnknownScenario {
        /// The name asked for.
        name: String,
        /// The names that exist, comma-separated.
        available: String,
    },
    /// A scenario could not be written as TOML (a value TOML cannot hold, such as NaN).
    #[error("cannot write the scenario as TOML: {message}")]
    Encode {
        /// The encoder's explanation.
        message: String,
    },
}

/// A parser's message on one line: its lines joined with `; `.
fn one_line(message: &str) -> String {
    message
        .lines()
        .map(str::trim)
        .filter(|line| !line.is_empty())
        .collect::<Vec<_>>()
        .join("; ")
}

/// Line and column (from 1, the column in characters) of byte `offset` in `text`.
fn line_and_column(text: &str, offset: usize) -> (usize, usize) {
    let before = text.get(..offset.min(text.len())).unwrap_or(text);
    let line = before.matches('\n').count() + 1;
    let column = before
        .rsplit('\n')
        .next()
        .map_or(0, |last| last.chars().count())
        + 1;
    (line, column)
}

/// The `[timing]` section.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TimingConfig {
    /// Control period h, s: 1e-5 to 1. Default 0.001 (1 kHz).
    #[serde(default = "default_period_s")]
    pub period_s: f64,
    /// Run length, s: > 0 and at most [`MAX_DURATION_S`]. Default 100 (the paper's t_f).
    #[serde(default = "default_duration_s")]
    pub duration_s: f64,
}

fn default_period_s() -> f64 {
    0.001
}
fn default_duration_s() -> f64 {
    100.0
}

impl Default for TimingConfig {
    fn default() -> Self {
        Self {
            period_s: default_period_s(),
            duration_s: default_duration_s(),
        }
    }
}

impl TimingConfig {
    /// The control period in whole nanoseconds.
    pub fn period_ns(&self) -> u64 {
        (self.period_s * 1e9).round() as u64
    }

    /// Checks a run length, s: finite, > 0 and at most [`MAX_DURATION_S`]; the error names
    /// `field`.
    pub fn check_duration(field: &'static str, duration_s: f64) -> Result<(), ParameterError> {
        if duration_s.is_finite() && duration_s > 0.0 && duration_s <= MAX_DURATION_S {
            Ok(())
        } else {
            Err(ParameterError {
                field,
                value: duration_s,
                allowed: "seconds > 0 and at most 1e6 (11.6 days; a longer deployment runs until stopped: --duration 0)",
            })
        }
    }

    /// A real-time run's period: at least [`MIN_REALTIME_PERIOD_S`].
    pub fn check_realtime_period(&self) -> Result<(), ConfigError> {
        if self.period_s >= MIN_REALTIME_PERIOD_S {
            return Ok(());
        }
        Err(ConfigError::Invalid {
            origin: "real-time run".to_owned(),
            key: "timing.period_s".to_owned(),
            value: self.period_s,
            allowed: format!(
                "a period of at least {MIN_REALTIME_PERIOD_S} s in realtime mode (the loops' wake-up \
                 latency and work on this class of machine; lockstep and wmr-sim allow 1e-5 s)"
            ),
        })
    }

    /// A run length of at least one period (a shorter one would run one tick and call it done);
    /// the error names `field`.
    pub fn check_at_least_one_period(
        &self,
        field: &str,
        duration_s: f64,
    ) -> Result<(), ConfigError> {
        if duration_s >= self.period_s {
            return Ok(());
        }
        Err(ConfigError::Invalid {
            origin: "run".to_owned(),
            key: field.to_owned(),
            value: duration_s,
            allowed: format!(
                "a run of at least one period, timing.period_s = {} s",
                shown_value(self.period_s)
            ),
        })
    }

    /// Number of control ticks in `duration_s` (rounded to the nearest tick).
    pub fn ticks(&self, duration_s: f64) -> u64 {
        (duration_s / self.period_s).round() as u64
    }
}

/// The `[actuator]` section: the motor driver.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ActuatorConfig {
    /// Symmetric voltage limit of the driver, V (> 0). The plant clips to it and the controller
    /// uses it for anti-windup. Default: none (unlimited, as in the paper).
    #[serde(default)]
    pub voltage_limit_v: Option<f64>,
}

/// How the controller's loop is triggered in real-time mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerTrigger {
    /// Its own absolute-deadline loop, `controller_phase_offset_s` after the plant's tick.
    #[default]
    Timer,
    /// Woken by the plant's "sensor published" event through a WaitSet.
    Sensor,
}

/// How the processes advance time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StackMode {
    /// Wall-clock 1 kHz loops on CLOCK_MONOTONIC absolute deadlines.
    #[default]
    Realtime,
    /// No wall clock: the plant advances one tick only when that tick's command has arrived.
    Lockstep,
}

impl StackMode {
    /// The name used in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Realtime => "realtime",
            Self::Lockstep => "lockstep",
        }
    }
}

/// When `wmr-stack` restarts a process that exited during a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// Never: an exit stops the whole stack.
    Never,
    /// When it exits with a non-zero code or is killed by a signal (default).
    #[default]
    OnFailure,
    /// On any exit before the end of the run.
    Always,
}

impl RestartPolicy {
    /// The name used in configuration files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Never => "never",
            Self::OnFailure => "on-failure",
            Self::Always => "always",
        }
    }
}

/// Real-time set-up and supervision of one process (`[runtime.plant]`, `[runtime.controller]`,
/// `[runtime.logger]`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProcessRtConfig {
    /// SCHED_FIFO priority 1-99 of the loop thread; 0: SCHED_OTHER; absent: 80 for the plant and
    /// the controller, SCHED_OTHER for the logger.
    #[serde(serialize_with = "serialize_priority")]
    pub priority: Option<u8>,
    /// CPU the loop thread is pinned to; absent: not pinned.
    pub cpu: Option<usize>,
    /// `never`, `on-failure` (default) or `always`.
    pub restart: RestartPolicy,
    /// Most restarts within `restart_window_s` before the stack gives up (0-100). Default 5.
    pub max_restarts: u32,
    /// Window over which restarts are counted, s (> 0). Default 60.
    pub restart_window_s: f64,
    /// Back-off before the first restart in a window, s (>= 0); doubled for each further one.
    /// Default 0.05.
    pub restart_backoff_s: f64,
    /// Largest back-off, s (>= restart_backoff_s). Default 2.
    pub restart_backoff_max_s: f64,
    /// A child that makes no progress for this long is stalled (stopped, hung): the supervisor
    /// reports `ProcessStalled`, kills it and restarts it by `restart`, s (0: never judged;
    /// else 0.05 to 3600). Progress is a loop's samples (the plant's sensor samples in realtime
    /// mode, the controller's telemetry while the plant publishes), and for every child not being
    /// stopped (state T) in /proc. Default 2 (longer than the stalls the fault campaign injects
    /// on purpose: those must be ridden out, not restarted).
    pub stall_timeout_s: f64,
}

/// Writes a resolved priority so that it reads back the same: SCHED_OTHER (`None` once
/// [`RuntimeConfig::resolve_priorities`] ran) is written as `0`.
fn serialize_priority<S: serde::Serializer>(
    priority: &Option<u8>,
    serializer: S,
) -> Result<S::Ok, S::Error> {
    serializer.serialize_u8(priority.unwrap_or(0))
}

impl Default for ProcessRtConfig {
    fn default() -> Self {
        Self {
            priority: None,
            cpu: None,
            restart: RestartPolicy::default(),
            max_restarts: 5,
            restart_window_s: 60.0,
            restart_backoff_s: 0.05,
            restart_backoff_max_s: 2.0,
            stall_timeout_s: 2.0,
        }
    }
}

impl ProcessRtConfig {
    /// Checks every value; errors name the field.
    pub fn validate(&self) -> Result<(), ParameterError> {
        if let Some(priority) = self.priority
            && !(1..=99).contains(&priority)
        {
            return Err(ParameterError {
                field: "priority",
                value: f64::from(priority),
                allowed: "a SCHED_FIFO priority from 1 to 99",
            });
        }
        if self.max_restarts > 100 {
            return Err(ParameterError {
                field: "max_restarts",
                value: f64::from(self.max_restarts),
                allowed: "an integer from 0 to 100",
            });
        }
        ParameterError::check_positive("restart_window_s", self.restart_window_s)?;
        ParameterError::check_non_negative("restart_backoff_s", self.restart_backoff_s)?;
        if !(self.restart_backoff_max_s.is_finite()
            && self.restart_backoff_max_s >= self.restart_backoff_s)
        {
            return Err(ParameterError {
                field: "restart_backoff_max_s",
                value: self.restart_backoff_max_s,
                allowed: "a finite number of seconds >= restart_backoff_s",
            });
        }
        let stall = self.stall_timeout_s;
        if !(stall == 0.0 || (0.05..=3600.0).contains(&stall)) {
            return Err(ParameterError {
                field: "stall_timeout_s",
                value: stall,
                allowed: "0 (never judged) or 0.05 to 3600 s",
            });
        }
        Ok(())
    }
}

/// The `[runtime]` section: how the real-time stack runs this scenario.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeConfig {
    /// `realtime` (default) or `lockstep`; `--mode` overrides it.
    #[serde(default)]
    pub mode: StackMode,
    /// `timer` (default) or `sensor`.
    #[serde(default)]
    pub controller_trigger: ControllerTrigger,
    /// Delay of the controller's deadlines after the plant's, s: 0 <= offset < period.
    /// Default 0.0002 (200 us).
    #[serde(default = "default_phase_offset_s")]
    pub controller_phase_offset_s: f64,
    /// `mlockall` the loop processes. Default true.
    #[serde(default = "default_true")]
    pub lock_memory: bool,
    /// Samples the logger's subscribers buffer per topic (safe overflow beyond). Default 8192.
    #[serde(default = "default_logger_buffer")]
    pub logger_buffer_samples: usize,
    /// How long a process waits for its peers at start-up, s. Default 10.
    #[serde(default = "default_startup_timeout_s")]
    pub startup_timeout_s: f64,
    /// Plant loop thread. Default: SCHED_FIFO 80, not pinned.
    #[serde(default = "default_loop_rt")]
    pub plant: ProcessRtConfig,
    /// Controller loop thread. Default: SCHED_FIFO 80, not pinned.
    #[serde(default = "default_loop_rt")]
    pub controller: ProcessRtConfig,
    /// Logger's draining thread. Default: SCHED_OTHER, not pinned.
    #[serde(default)]
    pub logger: ProcessRtConfig,
    /// Honour fault-injection requests (`wmr-fault delay`, `corrupt`) on the `requests` topic.
    /// Default false: off in deployment; the re-arm request is always honoured.
    #[serde(default)]
    pub fault_injection: bool,
    /// A controller restarted by `wmr-stack` resumes from the last state it published (warm
    /// restart); false: cold restart. Default true.
    #[serde(default = "default_true")]
    pub warm_restart: bool,
    /// The canaries that attribute deadline misses (realtime mode).
    #[serde(default)]
    pub canary: CanaryConfig,
}

/// `[runtime.canary]`: one canary thread per CPU, run by `wmr-stack` in realtime mode, pinned,
/// at a SCHED_FIFO priority above the loops', sleeping on absolute 1 ms deadlines and recording
/// how late it woke. A loop's deadline miss is `outside` when the canary of its CPU was late over
/// the same wait, `own` when it ran on time (`docs/stack.md`, "Miss attribution").
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct CanaryConfig {
    /// Run the canaries. Default true (their cost, measured in every run's summary, is well
    /// under 1% of a CPU).
    pub enabled: bool,
    /// Their SCHED_FIFO priority, 2-98 and above both loops' (so that the loops never delay
    /// them, and a load at 99 can still take the CPU from them). Default 90.
    pub priority: u8,
}

impl Default for CanaryConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            priority: 90,
        }
    }
}

fn default_phase_offset_s() -> f64 {
    0.0002
}
fn default_true() -> bool {
    true
}
fn default_logger_buffer() -> usize {
    8192
}
fn default_startup_timeout_s() -> f64 {
    10.0
}
fn default_loop_rt() -> ProcessRtConfig {
    ProcessRtConfig {
        priority: Some(80),
        ..ProcessRtConfig::default()
    }
}

impl RuntimeConfig {
    /// Applies the per-process priority defaults: a `[runtime.plant]` or `[runtime.controller]`
    /// table without `priority` keeps SCHED_FIFO 80 (a table may be there for its restart keys
    /// only); `priority = 0` asks for SCHED_OTHER.
    pub fn resolve_priorities(&mut self) {
        for (process, default) in [
            (&mut self.plant, Some(80)),
            (&mut self.controller, Some(80)),
            (&mut self.logger, None),
        ] {
            process.priority = match process.priority {
                None => default,
                Some(0) => None,
                explicit => explicit,
            };
        }
    }
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self {
            mode: StackMode::default(),
            controller_trigger: ControllerTrigger::default(),
            controller_phase_offset_s: default_phase_offset_s(),
            lock_memory: true,
            logger_buffer_samples: default_logger_buffer(),
            startup_timeout_s: default_startup_timeout_s(),
            plant: default_loop_rt(),
            controller: default_loop_rt(),
            logger: ProcessRtConfig::default(),
            fault_injection: false,
            warm_restart: true,
            canary: CanaryConfig::default(),
        }
    }
}

/// What the logger keeps of a run (`[logger] mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LoggerMode {
    /// Every sample, in `trajectory.csv` and `run.mcap` (default).
    #[default]
    Full,
    /// The last `blackbox_window_s` of samples in memory, written (one MCAP file per fault) when
    /// a fault event arrives; events, histograms and the summary always. For deployments that
    /// cannot keep 1 kHz logs for weeks.
    Blackbox,
}

impl LoggerMode {
    /// The name used in configuration files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Full => "full",
            Self::Blackbox => "blackbox",
        }
    }
}

/// The `[drive]` section: what drives the robot, and what the drive's loop does about faults on
/// its bus. Only the drive process reads it; the controller, the logger and the tools know the
/// drive only from what the samples say.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DriveConfig {
    /// Which drive: `emulator` (the built-in robot model, the default), `roboclaw`
    /// (`[drive.roboclaw]`) or `dynamixel` (`[drive.dynamixel]`).
    #[serde(default)]
    pub kind: DriveKind,
    /// Consecutive bus faults (a missing, late or corrupt reply) after which the drive stops the
    /// robot (safe stop at 0 V): 1 to 1000. Default 3.
    #[serde(default = "DriveConfig::default_max_consecutive_faults")]
    pub max_consecutive_faults: u32,
    /// `wmr-stack run` starts an emulated device (`wmr-devsim KIND`) on a pseudo-terminal at the
    /// drive's port before the drive process: the whole stack against an emulated robot, for
    /// development and CI. Default false (the real device).
    #[serde(default)]
    pub emulated_device: bool,
    /// `[drive.roboclaw]`: the RoboClaw (with `kind = "roboclaw"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub roboclaw: Option<RoboClawConfig>,
    /// `[drive.dynamixel]`: the two servos (with `kind = "dynamixel"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dynamixel: Option<DynamixelConfig>,
}

impl DriveConfig {
    fn default_max_consecutive_faults() -> u32 {
        3
    }

    /// Checks every key.
    pub fn validate(&self) -> Result<(), ParameterError> {
        if !(1..=1000).contains(&self.max_consecutive_faults) {
            return Err(ParameterError {
                field: "max_consecutive_faults",
                value: f64::from(self.max_consecutive_faults),
                allowed: "an integer from 1 to 1000",
            });
        }
        Ok(())
    }

    /// Bus time of one tick of the configured drive at its baud, with the devices' turnaround,
    /// s, and the bytes on the wire; `None` for a drive with no bus.
    pub fn bus_time_per_tick(&self) -> Option<(f64, usize)> {
        match self.kind {
            DriveKind::RoboClaw => self
                .roboclaw
                .as_ref()
                .map(|r| (r.bus_time_per_tick_s(), r.bytes_per_tick())),
            DriveKind::Dynamixel => self
                .dynamixel
                .as_ref()
                .map(|d| (d.bus_time_per_tick_s(), d.bytes_per_tick())),
            DriveKind::Emulator => None,
        }
    }

    /// The drive's baud rate, `None` for the emulator.
    pub fn baud(&self) -> Option<u32> {
        match self.kind {
            DriveKind::RoboClaw => self.roboclaw.as_ref().map(|r| r.baud),
            DriveKind::Dynamixel => self.dynamixel.as_ref().map(|d| d.baud),
            DriveKind::Emulator => None,
        }
    }

    /// The drive's port, `None` for the emulator.
    pub fn port(&self) -> Option<&Path> {
        match self.kind {
            DriveKind::RoboClaw => self.roboclaw.as_ref().map(|r| r.port.as_path()),
            DriveKind::Dynamixel => self.dynamixel.as_ref().map(|d| d.port.as_path()),
            DriveKind::Emulator => None,
        }
    }
}

impl Default for DriveConfig {
    fn default() -> Self {
        Self {
            kind: DriveKind::default(),
            max_consecutive_faults: Self::default_max_consecutive_faults(),
            emulated_device: false,
            roboclaw: None,
            dynamixel: None,
        }
    }
}

/// The share of `timing.period_s` a drive's bus may take per tick: the rest is the devices'
/// jitter, the loop's own work and the controller's.
pub const MAX_BUS_SHARE_OF_PERIOD: f64 = 0.5;

/// The `[logger]` section: what the logger writes. Nothing of the loops depends on it.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LoggerConfig {
    /// `full` (default) or `blackbox`.
    #[serde(default)]
    pub mode: LoggerMode,
    /// Black box: seconds of samples kept before a fault, 1 to 600. Default 10.
    #[serde(default = "default_blackbox_window_s")]
    pub blackbox_window_s: f64,
    /// Black box: seconds of samples after the fault included in its dump, 0 to 60. Default 1.
    #[serde(default = "default_blackbox_after_s")]
    pub blackbox_after_s: f64,
    /// Black box: the most dumps one run writes (the disk of a robot in a fault loop), 1 to
    /// 10000. Default 100.
    #[serde(default = "default_blackbox_max_dumps")]
    pub blackbox_max_dumps: u32,
    /// The logger closes the recording file and starts the next (`run.1.mcap`, `run.2.mcap`,
    /// ...) after this much plant time in it, s (as `ros2 bag record --max-bag-duration`), 1 s
    /// to 1e6 s. Default 600 (ten minutes, about 265 MB at the default rate).
    #[serde(default = "default_split_after_s")]
    pub split_after_s: f64,
    /// The same once the file holds this many bytes (as `--max-bag-size`), 1 MiB to 1 TiB;
    /// absent: by time only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub split_after_bytes: Option<u64>,
    /// The most bytes the run's recording files may take together: once over it, the oldest
    /// whole files are removed (never the one being written), each an event; 16 MiB at least.
    /// Absent: a tenth of the file system the run directory is on, at most 4 GiB (journald's
    /// `SystemMaxUse=` rule).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub disk_budget_bytes: Option<u64>,
    /// Whether the logger writes `trajectory.csv` (every controller step as a row; about 0.4 MB
    /// per second at 1 kHz, and it is never split). Absent: on for a run with an end (a
    /// duration), off for one without (`--duration 0`: a deployment under systemd):
    /// `run.mcap` has every row's figures (`wmr-report` reads them from it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trajectory_csv: Option<bool>,
}

/// Bounds of `[logger] split_after_bytes`, bytes.
pub const SPLIT_AFTER_BYTES_RANGE: std::ops::RangeInclusive<u64> = (1 << 20)..=(1 << 40);

/// The least `[logger] disk_budget_bytes`, bytes (a few seconds of the default run's recording).
pub const MIN_DISK_BUDGET_BYTES: u64 = 16 << 20;

/// The most a run's recording files take when the scenario sets no budget, bytes: 4 GiB.
pub const DEFAULT_DISK_BUDGET_CAP_BYTES: u64 = 4 << 30;

fn default_split_after_s() -> f64 {
    600.0
}

fn default_blackbox_window_s() -> f64 {
    10.0
}

fn default_blackbox_after_s() -> f64 {
    1.0
}

fn default_blackbox_max_dumps() -> u32 {
    100
}

impl Default for LoggerConfig {
    fn default() -> Self {
        Self {
            mode: LoggerMode::default(),
            blackbox_window_s: default_blackbox_window_s(),
            blackbox_after_s: default_blackbox_after_s(),
            blackbox_max_dumps: default_blackbox_max_dumps(),
            split_after_s: default_split_after_s(),
            split_after_bytes: None,
            disk_budget_bytes: None,
            trajectory_csv: None,
        }
    }
}

impl LoggerConfig {
    /// The recording budget, bytes: `disk_budget_bytes`, or, absent, a tenth of the file system
    /// of `filesystem_bytes` the run directory is on, within [`MIN_DISK_BUDGET_BYTES`] and
    /// [`DEFAULT_DISK_BUDGET_CAP_BYTES`] (systemd-journald's `SystemMaxUse=` rule, for the same
    /// reason: a robot left running must not fill its disk); the cap when the size is unknown.
    pub fn disk_budget(&self, filesystem_bytes: Option<u64>) -> u64 {
        self.disk_budget_bytes.unwrap_or_else(|| {
            filesystem_bytes.map_or(DEFAULT_DISK_BUDGET_CAP_BYTES, |total| {
                (total / 10).clamp(MIN_DISK_BUDGET_BYTES, DEFAULT_DISK_BUDGET_CAP_BYTES)
            })
        })
    }

    /// Whether the logger writes `trajectory.csv` for a run with an end (`has_end`) or without.
    pub fn writes_trajectory_csv(&self, has_end: bool) -> bool {
        self.trajectory_csv.unwrap_or(has_end)
    }

    /// Checks every key's range.
    pub fn validate(&self) -> Result<(), ParameterError> {
        let checks = [
            (
                "blackbox_window_s",
                self.blackbox_window_s,
                (1.0..=600.0).contains(&self.blackbox_window_s),
                "1 s to 600 s",
            ),
            (
                "blackbox_after_s",
                self.blackbox_after_s,
                (0.0..=60.0).contains(&self.blackbox_after_s),
                "0 s to 60 s",
            ),
            (
                "blackbox_max_dumps",
                f64::from(self.blackbox_max_dumps),
                (1..=10_000).contains(&self.blackbox_max_dumps),
                "an integer from 1 to 10000",
            ),
            (
                "split_after_s",
                self.split_after_s,
                (1.0..=1e6).contains(&self.split_after_s),
                "1 s to 1e6 s",
            ),
            (
                "split_after_bytes",
                self.split_after_bytes.unwrap_or(1 << 20) as f64,
                self.split_after_bytes
                    .is_none_or(|b| SPLIT_AFTER_BYTES_RANGE.contains(&b)),
                "1048576 (1 MiB) to 1099511627776 (1 TiB) bytes",
            ),
            (
                "disk_budget_bytes",
                self.disk_budget_bytes.unwrap_or(MIN_DISK_BUDGET_BYTES) as f64,
                self.disk_budget_bytes
                    .is_none_or(|b| b >= MIN_DISK_BUDGET_BYTES),
                "at least 16777216 bytes (16 MiB)",
            ),
        ];
        for (field, value, ok, allowed) in checks {
            if !ok {
                return Err(ParameterError {
                    field,
                    value,
                    allowed,
                });
            }
        }
        Ok(())
    }
}

/// A complete scenario: the robot, its disturbance, the reference and the controller.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Scenario name (used in summaries and run directories).
    pub name: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
    /// `[timing]`.
    #[serde(default)]
    pub timing: TimingConfig,
    /// `[robot]`: the simulated robot. Default: Table I.
    #[serde(default)]
    pub robot: RobotParams,
    /// `[controller_model]`: the nominal robot the control law inverts. Default: same as `robot`.
    #[serde(default)]
    pub controller_model: Option<RobotParams>,
    /// `[actuator]`.
    #[serde(default)]
    pub actuator: ActuatorConfig,
    /// `[plant]`.
    #[serde(default)]
    pub plant: PlantConfig,
    /// `[reference]`.
    #[serde(default)]
    pub reference: ReferenceConfig,
    /// `[controller]`.
    #[serde(default)]
    pub controller: ControllerConfig,
    /// `[runtime]`: how the real-time stack runs it.
    #[serde(default)]
    pub runtime: RuntimeConfig,
    /// `[logger]`: what the logger keeps.
    #[serde(default)]
    pub logger: LoggerConfig,
    /// `[envelope]`: the safety envelope the drive enforces (voltage, wheel and robot speed);
    /// set only here, never at run time. Absent keys are derived on load
    /// ([`EnvelopeConfig::resolve`]) and written out resolved.
    #[serde(default)]
    pub envelope: EnvelopeConfig,
    /// `[drive]`: what drives the robot (default: the built-in emulator).
    #[serde(default)]
    pub drive: DriveConfig,
}

impl fmt::Display for Scenario {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.name)?;
        if !self.description.is_empty() {
            write!(f, " ({})", self.description)?;
        }
        Ok(())
    }
}

/// The TOML text of a built-in scenario.
fn builtin_text(name: &str) -> Result<&'static str, ConfigError> {
    BUILTIN_SCENARIOS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, text)| *text)
        .ok_or_else(|| ConfigError::UnknownScenario {
            name: name.to_owned(),
            available: BUILTIN_SCENARIOS
                .iter()
                .map(|(n, _)| *n)
                .collect::<Vec<_>>()
                .join(", "),
        })
}

/// Where a reference file's text comes from when a scenario is loaded.
#[derive(Debug, Clone, Copy)]
enum ReferenceSource<'a> {
    /// The file the scenario names, relative to this directory.
    Dir(&'a Path),
    /// This text (a recording's copy).
    Text(&'a str),
}

impl Scenario {
    /// A built-in scenario by name.
    pub fn builtin(name: &str) -> Result<Self, ConfigError> {
        Self::from_toml_str(builtin_text(name)?, &format!("builtin:{name}"))
    }

    /// [`Self::load`] with the reference replaced by the file `trajectory` (relative to the
    /// working directory), as `[reference] kind = "trajectory"` with `file` would, or `kind =
    /// "path"` when its header names no time column (planned under the scenario's `max_*`
    /// keys): the file is checked, and the envelope's absent keys are derived from it.
    pub fn load_with_trajectory(
        config: Option<&Path>,
        name: Option<&str>,
        trajectory: &Path,
    ) -> Result<(Self, String), ConfigError> {
        let (text, origin, base) = match (config, name) {
            (Some(path), _) => (
                std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
                    path: path.to_owned(),
                    source,
                })?,
                path.display().to_string(),
                path.parent().unwrap_or(Path::new(".")).to_owned(),
            ),
            (None, name) => {
                let name = name.unwrap_or(DEFAULT_SCENARIO);
                (
                    builtin_text(name)?.to_owned(),
                    format!("builtin:{name}"),
                    PathBuf::from("."),
                )
            }
        };
        let absolute = std::path::absolute(trajectory).unwrap_or_else(|_| trajectory.to_owned());
        // A file whose header names no time column is a path of waypoints.
        let kind = match std::fs::read_to_string(&absolute) {
            Ok(file) if !wmr_controller::trajectory::names_times(&file) => {
                wmr_controller::ReferenceKind::Path
            }
            _ => wmr_controller::ReferenceKind::Trajectory,
        };
        let replace = |scenario: &mut Self| {
            scenario.reference.kind = kind;
            scenario.reference.file = Some(absolute.display().to_string());
        };
        let scenario = Self::parse(&text, &origin, ReferenceSource::Dir(&base), replace)?;
        Ok((scenario, origin))
    }

    /// The default scenario (`paper`).
    pub fn default_scenario() -> Result<Self, ConfigError> {
        Self::builtin(DEFAULT_SCENARIO)
    }

    /// The one way every program picks its scenario (`--config FILE`, else `--scenario NAME`,
    /// else the default): the scenario, and where it came from (the path, `builtin:NAME`).
    pub fn load(config: Option<&Path>, name: Option<&str>) -> Result<(Self, String), ConfigError> {
        match (config, name) {
            (Some(path), _) => Ok((Self::from_file(path)?, path.display().to_string())),
            (None, Some(name)) => Ok((Self::builtin(name)?, format!("builtin:{name}"))),
            (None, None) => Ok((
                Self::default_scenario()?,
                format!("builtin:{DEFAULT_SCENARIO}"),
            )),
        }
    }

    /// Loads and validates a scenario file (a trajectory file it names is read relative to its
    /// directory).
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml_str_in(&text, &path.display().to_string(), base)
    }

    /// The scenario as TOML, every key written out (defaults included), so that a run directory
    /// records exactly what ran; it loads back to an equal scenario.
    pub fn to_toml_string(&self) -> Result<String, ConfigError> {
        toml::to_string(self).map_err(|e| ConfigError::Encode {
            message: e.to_string(),
        })
    }

    /// Parses and validates TOML text; `origin` names the source in errors; a trajectory file it
    /// names is read relative to the working directory.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        Self::from_toml_str_in(text, origin, Path::new("."))
    }

    /// [`Self::from_toml_str`] with a trajectory file read relative to `base`.
    pub fn from_toml_str_in(text: &str, origin: &str, base: &Path) -> Result<Self, ConfigError> {
        Self::parse(text, origin, ReferenceSource::Dir(base), |_| {})
    }

    /// [`Self::from_toml_str`] with the reference file's text given (`reference_text`: what a
    /// recording holds, `run.mcap`'s `reference.csv` attachment) instead of read from the file
    /// the scenario names.
    pub fn from_toml_str_with_reference(
        text: &str,
        origin: &str,
        reference_text: &str,
    ) -> Result<Self, ConfigError> {
        Self::parse(text, origin, ReferenceSource::Text(reference_text), |_| {})
    }

    /// Parses TOML text, lets `amend` change what was parsed, then loads the trajectory (relative
    /// to `base`), validates and resolves the envelope.
    fn parse(
        text: &str,
        origin: &str,
        reference: ReferenceSource<'_>,
        amend: impl FnOnce(&mut Self),
    ) -> Result<Self, ConfigError> {
        let deserializer = toml::de::Deserializer::parse(text).map_err(|e| {
            let (line, column) = e
                .span()
                .map_or((1, 1), |span| line_and_column(text, span.start));
            ConfigError::Syntax {
                origin: origin.to_owned(),
                line,
                column,
                message: one_line(e.message()),
            }
        })?;
        let scenario: Self = serde_path_to_error::deserialize(deserializer).map_err(|e| {
            let path = e.path().to_string();
            let key = if path == "." {
                "(top level)".to_owned()
            } else {
                path
            };
            ConfigError::Parse {
                origin: origin.to_owned(),
                key,
                message: one_line(e.into_inner().message()),
            }
        })?;
        let mut scenario = scenario;
        amend(&mut scenario);
        scenario.runtime.resolve_priorities();
        scenario.load_trajectory(origin, reference)?;
        scenario.validate(origin)?;
        // The envelope's absent keys take their derived values now, so that the scenario
        // records the envelope it runs with (and a later change of the robot or the reference
        // does not move it).
        scenario.envelope = scenario
            .safety_envelope()
            .map_err(|e| ConfigError::Invalid {
                origin: origin.to_owned(),
                key: format!("envelope.{}", e.field),
                value: e.value,
                allowed: e.allowed.to_owned(),
            })?
            .into();
        Ok(scenario)
    }

    /// `[reference] kind = "trajectory"` or `"path"`: reads its file (relative to `base`), checks
    /// it (and plans a path) into `reference.trajectory`, and records the file's absolute path in
    /// `reference.file` (so that the run directory's `scenario.toml` loads it from anywhere).
    /// `kind = "paper"`: nothing.
    fn load_trajectory(
        &mut self,
        origin: &str,
        source: ReferenceSource<'_>,
    ) -> Result<(), ConfigError> {
        use wmr_controller::ReferenceKind;
        let kind = self.reference.kind;
        if !kind.from_file() {
            return Ok(());
        }
        let Some(file) = self.reference.file.clone() else {
            let what = match kind {
                ReferenceKind::Path => {
                    "kind = \"path\" needs `file`, the CSV of waypoints x, y[, phi]"
                }
                _ => "kind = \"trajectory\" needs `file`, the CSV of t, x, y[, phi]",
            };
            return Err(ConfigError::Parse {
                origin: origin.to_owned(),
                key: "reference.file".to_owned(),
                message: what.to_owned(),
            });
        };
        // The limits first: a path is planned under them.
        self.reference
            .validate_limits()
            .map_err(|e| ConfigError::Invalid {
                origin: origin.to_owned(),
                key: format!("reference.{}", e.field),
                value: e.value,
                allowed: e.allowed.to_owned(),
            })?;
        let (path, text) = match source {
            ReferenceSource::Dir(base) => {
                let path = base.join(&file);
                let text = std::fs::read_to_string(&path).map_err(|source| ConfigError::Read {
                    path: path.clone(),
                    source,
                })?;
                (path, text)
            }
            ReferenceSource::Text(text) => (PathBuf::from(&file), text.to_owned()),
        };
        let check = wmr_controller::trajectory::TrajectoryCheck {
            d_m: self.nominal_model().d_m,
            heading_tolerance_rad: self.reference.heading_tolerance_rad,
            step_s: self.timing.period_s,
            limits: self.reference.motion_limits(),
        };
        let name = path.display().to_string();
        let trajectory = match kind {
            ReferenceKind::Path => {
                let limits = self
                    .reference
                    .path_limits()
                    .map_err(|key| ConfigError::Parse {
                        origin: origin.to_owned(),
                        key: format!("reference.{key}"),
                        message: "kind = \"path\" plans under max_speed_m_s, max_accel_m_s2, \
                              max_angular_speed_rad_s and max_curvature_1_m: each is needed"
                            .to_owned(),
                    })?;
                wmr_controller::path::plan_csv(&name, &text, &limits, &check)
            }
            _ => wmr_controller::trajectory::Trajectory::parse_csv(&name, &text, &check),
        }
        .map_err(|refusal| ConfigError::Trajectory {
            origin: origin.to_owned(),
            refusal,
        })?;
        self.reference.trajectory = Some(std::sync::Arc::new(trajectory));
        self.reference.source_text = Some(text.into());
        if matches!(source, ReferenceSource::Dir(_)) {
            let absolute = std::fs::canonicalize(&path).unwrap_or(path);
            self.reference.file = Some(absolute.display().to_string());
        }
        Ok(())
    }

    /// The fastest wheel speed the scenario's reference asks for, rad/s: `(|v_d| + b max|w_d|)
    /// / r`, with `max|w_d| = |amplitude| + |offset|` for the paper's reference and the largest
    /// `|v|` and `|w|` along a trajectory's path.
    pub fn reference_wheel_speed_rad_s(&self) -> f64 {
        let r = &self.reference;
        let (v_max, w_max) = match &r.trajectory {
            Some(trajectory) if r.kind.from_file() => trajectory.speed_bounds(),
            _ => (
                r.v_d_m_s.abs(),
                r.w_d_amplitude_rad_s.abs() + r.w_d_offset_rad_s.abs(),
            ),
        };
        (v_max + self.robot.b_m * w_max) / self.robot.r_m
    }

    /// The safety envelope in force: the `[envelope]` keys given, the others derived from the
    /// robot, the driver limit and the reference ([`EnvelopeConfig::resolve`]).
    pub fn safety_envelope(&self) -> Result<SafetyEnvelope, ParameterError> {
        self.envelope.resolve(
            &self.robot,
            self.actuator.voltage_limit_v,
            self.reference_wheel_speed_rad_s(),
        )
    }

    /// Checks every value; errors name the dotted key.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let invalid = |section: &str, e: ParameterError| ConfigError::Invalid {
            origin: origin.to_owned(),
            key: format!("{section}.{}", e.field),
            value: e.value,
            allowed: e.allowed.to_owned(),
        };
        let t = &self.timing;
        if !(t.period_s.is_finite() && (1e-5..=1.0).contains(&t.period_s)) {
            return Err(invalid(
                "timing",
                ParameterError {
                    field: "period_s",
                    value: t.period_s,
                    allowed: "a period from 1e-5 s to 1 s",
                },
            ));
        }
        TimingConfig::check_duration("duration_s", t.duration_s)
            .map_err(|e| invalid("timing", e))?;
        self.robot.validate().map_err(|e| invalid("robot", e))?;
        if let Some(model) = &self.controller_model {
            model
                .validate()
                .map_err(|e| invalid("controller_model", e))?;
        }
        if let Some(limit) = self.actuator.voltage_limit_v {
            ParameterError::check_positive("voltage_limit_v", limit)
                .map_err(|e| invalid("actuator", e))?;
        }
        for (i, term) in self.plant.disturbance.iter().enumerate() {
            Disturbance::new(std::slice::from_ref(term))
                .map_err(|e| invalid(&format!("plant.disturbance[{i}]"), e))?;
        }
        self.build_plant().map_err(|e| invalid("plant", e))?;
        self.plant
            .watchdog
            .validate()
            .map_err(|e| invalid("plant.watchdog", e))?;
        self.reference
            .validate()
            .map_err(|e| invalid("reference", e))?;
        self.controller
            .validate()
            .map_err(|e| invalid("controller", e))?;
        self.controller
            .sensor_watchdog
            .validate()
            .map_err(|e| invalid("controller.sensor_watchdog", e))?;
        self.controller
            .model_uncertainty
            .validate()
            .map_err(|e| invalid("controller.model_uncertainty", e))?;
        self.validate_runtime().map_err(|e| invalid("runtime", e))?;
        self.logger.validate().map_err(|e| invalid("logger", e))?;
        self.validate_drive(origin)?;
        let envelope = self.safety_envelope().map_err(|e| invalid("envelope", e))?;
        let rearm_v = self.plant.watchdog.rearm_max_command_v;
        if rearm_v > envelope.max_voltage_v {
            return Err(ConfigError::Invalid {
                origin: origin.to_owned(),
                key: "plant.watchdog.rearm_max_command_v".to_owned(),
                value: rearm_v,
                allowed: format!(
                    "at most envelope.max_voltage_v = {} V (a re-arm never lands outside the envelope)",
                    shown_value(envelope.max_voltage_v)
                ),
            });
        }
        self.validate_across_sections(origin)?;
        for (section, process) in [
            ("runtime.plant", &self.runtime.plant),
            ("runtime.controller", &self.runtime.controller),
            ("runtime.logger", &self.runtime.logger),
        ] {
            process.validate().map_err(|e| invalid(section, e))?;
        }
        Ok(())
    }

    /// `[drive]`: its keys, the section of its kind, its bus time against the period.
    fn validate_drive(&self, origin: &str) -> Result<(), ConfigError> {
        let drive = &self.drive;
        drive.validate().map_err(|e| ConfigError::Invalid {
            origin: origin.to_owned(),
            key: format!("drive.{}", e.field),
            value: e.value,
            allowed: e.allowed.to_owned(),
        })?;
        let missing = |section: &str| ConfigError::Parse {
            origin: origin.to_owned(),
            key: format!("drive.{section}"),
            message: format!("kind = \"{section}\" needs a [drive.{section}] section"),
        };
        match drive.kind {
            DriveKind::RoboClaw => {
                let roboclaw = drive.roboclaw.as_ref().ok_or_else(|| missing("roboclaw"))?;
                roboclaw.validate().map_err(|e| ConfigError::Invalid {
                    origin: origin.to_owned(),
                    key: format!("drive.roboclaw.{}", e.key),
                    value: e.value,
                    allowed: e.allowed.to_owned(),
                })?;
            }
            DriveKind::Dynamixel => {
                let dynamixel = drive
                    .dynamixel
                    .as_ref()
                    .ok_or_else(|| missing("dynamixel"))?;
                dynamixel.validate().map_err(|e| ConfigError::Invalid {
                    origin: origin.to_owned(),
                    key: format!("drive.dynamixel.{}", e.key),
                    value: e.value,
                    allowed: e.allowed.to_owned(),
                })?;
            }
            DriveKind::Emulator => {}
        }
        if drive.kind != DriveKind::Emulator && self.runtime.mode == StackMode::Lockstep {
            return Err(ConfigError::Parse {
                origin: origin.to_owned(),
                key: "drive.kind".to_owned(),
                message: format!(
                    "`{}` drives real time: runtime.mode = \"lockstep\" runs only the emulator",
                    drive.kind.name()
                ),
            });
        }
        if drive.emulated_device && drive.kind == DriveKind::Emulator {
            return Err(ConfigError::Parse {
                origin: origin.to_owned(),
                key: "drive.emulated_device".to_owned(),
                message: "the emulator drive has no device to emulate (set kind)".to_owned(),
            });
        }
        if let Some((needed_s, bytes)) = drive.bus_time_per_tick() {
            let period_s = self.timing.period_s;
            if needed_s > MAX_BUS_SHARE_OF_PERIOD * period_s {
                let baud = drive.baud().unwrap_or(0);
                return Err(ConfigError::Invalid {
                    origin: origin.to_owned(),
                    key: "timing.period_s".to_owned(),
                    value: period_s,
                    allowed: format!(
                        "a period the bus can serve: the {} drive moves {bytes} bytes per tick at {baud} baud, {:.3} ms with the devices' turnaround, and may take at most {} of the period: timing.period_s >= {:.4} s (or a higher baud)",
                        drive.kind.name(),
                        needed_s * 1e3,
                        MAX_BUS_SHARE_OF_PERIOD,
                        needed_s / MAX_BUS_SHARE_OF_PERIOD
                    ),
                });
            }
        }
        Ok(())
    }

    /// The rules between keys of different sections: the loops' timeouts against the period (a
    /// timeout shorter than two periods fires between two healthy samples), and the catch-up
    /// bound against the sensor timeout (a gap the watchdog still calls fresh must not be refused
    /// as a jump of the tick).
    fn validate_across_sections(&self, origin: &str) -> Result<(), ConfigError> {
        let period_s = self.timing.period_s;
        let min_timeout_s = MIN_TIMEOUT_PERIODS * period_s;
        let too_short = |key: &str, value: f64| ConfigError::Invalid {
            origin: origin.to_owned(),
            key: key.to_owned(),
            value,
            allowed: format!(
                "a timeout >= {MIN_TIMEOUT_PERIODS} x timing.period_s = {} s",
                shown_value(min_timeout_s)
            ),
        };
        let sensor_timeout_s = self.controller.sensor_watchdog.sensor_timeout_s;
        if sensor_timeout_s < min_timeout_s {
            return Err(too_short(
                "controller.sensor_watchdog.sensor_timeout_s",
                sensor_timeout_s,
            ));
        }
        let command_timeout_s = self.plant.watchdog.command_timeout_s;
        if command_timeout_s < min_timeout_s {
            return Err(too_short(
                "plant.watchdog.command_timeout_s",
                command_timeout_s,
            ));
        }
        let catch_up_s = self.controller.max_catch_up_ticks as f64 * period_s;
        if catch_up_s < sensor_timeout_s {
            let min_ticks = (sensor_timeout_s / period_s).ceil();
            return Err(ConfigError::Invalid {
                origin: origin.to_owned(),
                key: "controller.max_catch_up_ticks".to_owned(),
                value: self.controller.max_catch_up_ticks as f64,
                allowed: format!(
                    "at least controller.sensor_watchdog.sensor_timeout_s / timing.period_s = {} ticks",
                    shown_value(min_ticks)
                ),
            });
        }
        Ok(())
    }

    fn validate_runtime(&self) -> Result<(), ParameterError> {
        let r = &self.runtime;
        let offset = r.controller_phase_offset_s;
        if !(offset.is_finite() && offset >= 0.0 && offset < self.timing.period_s) {
            return Err(ParameterError {
                field: "controller_phase_offset_s",
                value: offset,
                allowed: "0 <= offset < timing.period_s",
            });
        }
        ParameterError::check_positive("startup_timeout_s", r.startup_timeout_s)?;
        if !(16..=MAX_LOGGER_BUFFER_SAMPLES).contains(&r.logger_buffer_samples) {
            return Err(ParameterError {
                field: "logger_buffer_samples",
                value: r.logger_buffer_samples as f64,
                allowed: "an integer from 16 to 1048576",
            });
        }
        let canary = r.canary.priority;
        let loops = [r.plant.priority, r.controller.priority]
            .into_iter()
            .flatten()
            .max()
            .unwrap_or(0);
        if r.canary.enabled && !(canary > loops && (2..=98).contains(&canary)) {
            return Err(ParameterError {
                field: "canary.priority",
                value: f64::from(canary),
                allowed: "a SCHED_FIFO priority from 2 to 98, above runtime.plant.priority and \
                          runtime.controller.priority (or runtime.canary.enabled = false)",
            });
        }
        Ok(())
    }

    /// The nominal model the controller inverts.
    pub fn nominal_model(&self) -> &RobotParams {
        self.controller_model.as_ref().unwrap_or(&self.robot)
    }

    /// The plant of this scenario at tick 0.
    pub fn build_plant(&self) -> Result<Plant, ParameterError> {
        Plant::new(
            &self.robot,
            &self.plant,
            self.actuator.voltage_limit_v,
            self.timing.period_s,
        )
    }

    /// The controller of this scenario at tick 0 (the reference uses the plant's sub-steps), its
    /// internal state bounded by what the envelope's voltage can deliver.
    pub fn build_controller(&self) -> Result<TrackingController, ParameterError> {
        let mut controller = TrackingController::new(
            &self.controller,
            self.nominal_model(),
            &self.reference,
            self.timing.period_s,
            self.plant.substeps,
            self.actuator.voltage_limit_v,
        )?;
        controller.set_state_bound_v(self.safety_envelope()?.max_voltage_v);
        Ok(controller)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_recording_keys_have_bounds_and_defaults_for_runs_with_and_without_an_end() {
        let logger = LoggerConfig::default();
        assert_eq!(logger.split_after_s, 600.0);
        assert!(logger.writes_trajectory_csv(true));
        assert!(
            !logger.writes_trajectory_csv(false),
            "no CSV for an endless run"
        );
        let forced = LoggerConfig {
            trajectory_csv: Some(true),
            ..logger
        };
        assert!(forced.writes_trajectory_csv(false));
        assert_eq!(logger.disk_budget(Some(32 << 30)), (32u64 << 30) / 10);
        assert_eq!(
            logger.disk_budget(Some(1 << 40)),
            DEFAULT_DISK_BUDGET_CAP_BYTES
        );
        assert_eq!(logger.disk_budget(Some(1 << 20)), MIN_DISK_BUDGET_BYTES);
        assert_eq!(logger.disk_budget(None), DEFAULT_DISK_BUDGET_CAP_BYTES);
        for (text, field) in [
            ("split_after_s = 0.5", "split_after_s"),
            ("split_after_bytes = 1000", "split_after_bytes"),
            ("disk_budget_bytes = 1000", "disk_budget_bytes"),
        ] {
            let toml = format!("name = \"t\"\n[logger]\n{text}\n");
            let err = Scenario::from_toml_str(&toml, "t.toml")
                .unwrap_err()
                .to_string();
            assert!(err.contains(field), "{text}: {err}");
        }
        let toml = "name = \"t\"\n[logger]\nsplit_after_bytes = 1048576\ndisk_budget_bytes = 16777216\ntrajectory_csv = false\n";
        let s = Scenario::from_toml_str(toml, "t.toml").unwrap();
        assert_eq!(s.logger.split_after_bytes, Some(1 << 20));
        assert_eq!(s.logger.disk_budget(Some(1 << 40)), 16 << 20);
        let back = Scenario::from_toml_str(&s.to_toml_string().unwrap(), "back").unwrap();
        assert_eq!(back, s);
    }

    #[test]
    fn every_builtin_scenario_loads() {
        for (name, _) in BUILTIN_SCENARIOS {
            let scenario = Scenario::builtin(name).unwrap();
            assert_eq!(scenario.name, name);
            scenario.build_plant().unwrap();
            scenario.build_controller().unwrap();
        }
    }

    #[test]
    fn every_builtin_scenario_round_trips_through_its_toml() {
        for (name, _) in BUILTIN_SCENARIOS {
            let scenario = Scenario::builtin(name).unwrap();
            let text = scenario.to_toml_string().unwrap();
            let back = Scenario::from_toml_str(&text, "round trip").unwrap();
            assert_eq!(back, scenario, "{name}:\n{text}");
        }
        // SCHED_OTHER and an explicit priority survive the trip.
        let mut s = Scenario::default_scenario().unwrap();
        s.runtime.controller.priority = None;
        s.runtime.plant.priority = Some(42);
        let back = Scenario::from_toml_str(&s.to_toml_string().unwrap(), "t").unwrap();
        assert_eq!(back.runtime, s.runtime);
    }

    #[test]
    fn paper_is_table_i_with_the_calibrated_disturbance() {
        let s = Scenario::default_scenario().unwrap();
        assert_eq!(s.robot, RobotParams::table_i());
        assert_eq!(s.controller, ControllerConfig::default());
        assert_eq!(s.reference, ReferenceConfig::default());
        assert_eq!(s.plant.initial_pose, [0.3, 0.4, 0.0]);
        assert_eq!(s.plant.substeps, 10);
        assert_eq!(s.timing.period_ns(), 1_000_000);
        assert_eq!(s.timing.ticks(s.timing.duration_s), 100_000);
        let plant = s.build_plant().unwrap();
        assert_eq!(plant.disturbance().bound(), [2.64, 2.68]);
    }

    #[test]
    fn every_example_file_loads() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
        let mut loaded = 0;
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                Scenario::from_file(&path).unwrap();
                loaded += 1;
            }
        }
        assert!(loaded >= 1);
    }

    #[test]
    fn a_canary_not_above_the_loops_is_refused_naming_the_field() {
        let mut s = Scenario::default_scenario().unwrap();
        s.validate("t").unwrap();
        s.runtime.controller.priority = Some(95);
        let err = s.validate("t").unwrap_err().to_string();
        assert!(
            err.contains("runtime.canary.priority") && err.contains("90"),
            "{err}"
        );
        s.runtime.canary.enabled = false;
        s.validate("t").unwrap();
        s.runtime.canary = CanaryConfig {
            enabled: true,
            priority: 99,
        };
        assert!(
            s.validate("t").is_err(),
            "99 leaves no room for a load above"
        );
        s.runtime.canary.priority = 96;
        s.validate("t").unwrap();
    }

    #[test]
    fn the_drive_section_defaults_to_the_emulator_and_refuses_an_unknown_kind() {
        let s = Scenario::default_scenario().unwrap();
        assert_eq!(s.drive, DriveConfig::default());
        assert_eq!(s.drive.kind, DriveKind::Emulator);
        let explicit = "name = \"e\"\n[drive]\nkind = \"emulator\"\nmax_consecutive_faults = 5\n";
        assert_eq!(
            Scenario::from_toml_str(explicit, "t")
                .unwrap()
                .drive
                .max_consecutive_faults,
            5
        );
        let err = Scenario::from_toml_str("name = \"e\"\n[drive]\nkind = \"dynamixel\"\n", "t")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("drive.dynamixel") && err.contains("needs a [drive.dynamixel] section"),
            "{err}"
        );
        let err =
            Scenario::from_toml_str("name = \"e\"\n[drive]\nmax_consecutive_faults = 0\n", "t")
                .unwrap_err()
                .to_string();
        assert!(
            err.contains("drive.max_consecutive_faults") && err.contains("1 to 1000"),
            "{err}"
        );
        let err = Scenario::from_toml_str("name = \"e\"\n[drive]\nkind = \"stepper\"\n", "t")
            .unwrap_err()
            .to_string();
        assert!(err.contains("drive") && err.contains("stepper"), "{err}");
    }

    #[test]
    fn a_dynamixel_drive_is_checked_key_by_key_and_against_the_bus_time() {
        let base = "name = \"d\"\n[timing]\nperiod_s = 0.001\n[drive]\nkind = \"dynamixel\"\n";
        let servos = "[drive.dynamixel]\nport = \"/dev/ttyUSB0\"\nbaud = 4000000\n";
        let ok = Scenario::from_toml_str(&format!("{base}{servos}"), "t").unwrap();
        let (bus_s, bytes) = ok.drive.bus_time_per_tick().unwrap();
        // Sync Write of Goal PWM (20), Sync Read of the state block (16) and two statuses of 14
        // parameters (2 x 25), 10 bits a byte, no return delay.
        assert_eq!(bytes, 86);
        assert!((bus_s - 860.0 / 4e6).abs() < 1e-6, "{bus_s}");
        let config = ok.drive.dynamixel.as_ref().unwrap();
        assert_eq!((config.ids, config.direction), ([1, 2], [1, 1]));
        let err = |text: String| Scenario::from_toml_str(&text, "t").unwrap_err().to_string();
        // A TurtleBot3's 1 Mbaud cannot serve 1 kHz: 0.86 ms is more than half the period.
        let slow = err(format!("{base}{}", servos.replace("4000000", "1000000")));
        assert!(
            slow.contains("timing.period_s")
                && slow.contains("86 bytes")
                && slow.contains("1000000 baud")
                && slow.contains(">= 0.0017 s"),
            "{slow}"
        );
        // The factory's Return Delay Time (0.5 ms a status) costs a millisecond a tick.
        let delayed = err(format!("{base}{servos}return_delay_s = 0.0005\n"));
        assert!(delayed.contains(">= 0.0024 s"), "{delayed}");
        let missing = err(base.to_owned());
        assert!(missing.contains("[drive.dynamixel]"), "{missing}");
        for (line, key) in [
            ("baud = 250000", "drive.dynamixel.baud"),
            ("ids = [1, 1]", "drive.dynamixel.ids"),
            ("ids = [1, 253]", "drive.dynamixel.ids"),
            ("direction = [1, 0]", "drive.dynamixel.direction"),
            ("bus_watchdog_s = 0.03", "drive.dynamixel.bus_watchdog_s"),
            ("bus_watchdog_s = 3.0", "drive.dynamixel.bus_watchdog_s"),
            ("return_delay_s = 0.001", "drive.dynamixel.return_delay_s"),
        ] {
            let text = servos.replace("baud = 4000000\n", &format!("{line}\n"));
            let text = if line.starts_with("baud") {
                text
            } else {
                format!("{text}baud = 4000000\n")
            };
            let error = err(format!("{base}{text}"));
            assert!(error.contains(key), "{line}: {error}");
        }
    }

    #[test]
    fn a_roboclaw_drive_is_checked_key_by_key_and_against_the_bus_time() {
        let base = "name = \"r\"\n[timing]\nperiod_s = 0.004\n[drive]\nkind = \"roboclaw\"\n";
        let roboclaw = "[drive.roboclaw]\nport = \"/dev/ttyACM0\"\nbaud = 460800\ncounts_per_wheel_rev = 2000.0\nresponse_time_s = 0.0001\n";
        let ok = Scenario::from_toml_str(&format!("{base}{roboclaw}"), "t").unwrap();
        let (bus_s, bytes) = ok.drive.bus_time_per_tick().unwrap();
        // 51 bytes of 10 bits at 460800 baud, and 6 turnarounds of 0.1 ms.
        assert_eq!(bytes, 51);
        assert!((bus_s - (510.0 / 460_800.0 + 6e-4)).abs() < 1e-6, "{bus_s}");
        let err = |text: String| Scenario::from_toml_str(&text, "t").unwrap_err().to_string();
        let slow = err(format!("{base}{}", roboclaw.replace("460800", "115200")));
        assert!(
            slow.contains("timing.period_s")
                && slow.contains("51 bytes")
                && slow.contains("115200 baud")
                && slow.contains(">= 0.0101 s"),
            "{slow}"
        );
        let missing = err(base.to_owned());
        assert!(missing.contains("[drive.roboclaw]"), "{missing}");
        let address = err(format!("{base}{roboclaw}address = 5\n"));
        assert!(
            address.contains("drive.roboclaw.address") && address.contains("0x80"),
            "{address}"
        );
        let status = err(format!("{base}{roboclaw}status_bits = 24\n"));
        assert!(
            status.contains("drive.roboclaw.status_bits") && status.contains("16 or 32"),
            "{status}"
        );
        // The status read costs its bytes: 59 a tick with the 32-bit word.
        let with_status =
            Scenario::from_toml_str(&format!("{base}{roboclaw}status_bits = 32\n"), "t").unwrap();
        assert_eq!(with_status.drive.bus_time_per_tick().unwrap().1, 59);
        let timeout = err(format!("{base}{roboclaw}serial_timeout_s = 0.25\n"));
        assert!(
            timeout.contains("drive.roboclaw.serial_timeout_s"),
            "{timeout}"
        );
        let lockstep = err(format!("{base}{roboclaw}[runtime]\nmode = \"lockstep\"\n"));
        assert!(lockstep.contains("lockstep"), "{lockstep}");
    }

    #[test]
    fn unknown_scenario_lists_the_builtins() {
        let err = Scenario::builtin("nope").unwrap_err().to_string();
        assert!(
            err.contains("nope") && err.contains("paper, nodist, sin, driver24v"),
            "{err}"
        );
    }
}
