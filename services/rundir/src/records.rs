//! The run directory's records as types, for its writers and every reader: `events.jsonl`
//! ([`EventRecord`]: one event per line, each kind with named fields) and a stack run's
//! `summary.json` ([`RunSummary`]). `trajectory.csv`'s row is
//! [`wmr_shared_types::record::TrajectoryRow`]. Read them with [`crate::files`]: a line that does
//! not parse is an error naming the file and the line.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use wmr_controller::parameters::{self, KEYS};
use wmr_shared_types::{
    AccountedTopic, Event, EventKind, MissCause, NetworkRefusal, NetworkRequest, NetworkWrite,
    ProcessId, RequestKind, RunStatus, UNKNOWN_CPU, controller_flags, sensor_flags, service_flags,
};

use crate::histogram::HistogramSummary;

/// `events.jsonl`.
pub const EVENTS_FILE: &str = "events.jsonl";
/// A stack run's (and a simulation's) `summary.json`.
pub const SUMMARY_FILE: &str = "summary.json";

/// Deadline misses of one loop by cause ([`MissCause`]).
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
pub struct MissCounts {
    /// The canary of the loop's CPU ran on time while the loop waited: the stack's doing.
    pub own: u64,
    /// The canary was held off the CPU too: the machine's doing.
    pub outside: u64,
    /// Neither could be shown (no canary deadline inside the wait, no canary, a miss the
    /// logger did not see).
    pub unattributed: u64,
}

impl MissCounts {
    /// Every miss.
    pub fn total(&self) -> u64 {
        self.own + self.outside + self.unattributed
    }

    /// Counts one verdict.
    pub fn count(&mut self, cause: MissCause) {
        match cause {
            MissCause::Own => self.own += 1,
            MissCause::Outside => self.outside += 1,
            MissCause::Unattributed => self.unattributed += 1,
        }
    }
}

/// What the canaries measured, per CPU (key: the CPU index).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CanarySummary {
    /// One entry per CPU a canary ran on.
    pub cpus: BTreeMap<String, CanaryCpuSummary>,
}

/// One canary's figures.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CanaryCpuSummary {
    /// Wake-ups recorded.
    pub wakes: u64,
    /// Wake-ups [`wmr_shared_types::CANARY_LATE_NS`] or more late.
    pub late_wakes: u64,
    /// The latest wake-up, ns.
    pub max_wakeup_latency_ns: u64,
    /// Its cost: CPU time used over the time it ran (0.001 = 0.1% of that CPU).
    pub cpu_share: f64,
}

/// One line of `events.jsonl`: an [`Event`] as the logger received it, its kind-specific
/// figures under their own names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct EventRecord {
    /// CLOCK_MONOTONIC time at which the event was published, ns (the clock of every process).
    pub stamp_ns: u64,
    /// The publishing process ([`ProcessId::name`]).
    pub source: String,
    /// Its sequence number among the source's events (1, 2, ...).
    pub seq: u64,
    /// Plant tick at which it happened, as far as the source knew it.
    pub tick: u64,
    /// The process a supervisor's or fault injector's event is about.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subject: Option<String>,
    /// The kind (`"kind"` in the line) and its figures.
    #[serde(flatten)]
    pub detail: EventDetail,
}

/// What an event reports, by kind (the line's `"kind"`), with named figures (SI units in the
/// names). See [`EventKind`] for when each is published.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "kind")]
pub enum EventDetail {
    /// A process started.
    ProcessStarted {
        /// A warm start (resumed from its predecessor's state), not a cold one.
        warm: bool,
    },
    /// A loop process is stopping cleanly.
    ProcessStopping {
        /// Samples it published on its main topic (plant: sensor, controller: command).
        published: u64,
        /// Heap allocations per loop cycle while it ran.
        allocations_per_cycle: f64,
        /// Controller: wake-ups that found no fresh sample (0 for the plant).
        stale_wakeups: u64,
    },
    /// The plant entered safe stop.
    SafeStopEntered {
        /// From the last good command to the safe stop, ns.
        since_last_command_ns: u64,
        /// Entered because the plant itself is stopping (a stop signal), not by its watchdog.
        plant_stopping: bool,
        /// Entered for faults on the drive's bus (`drive.max_consecutive_faults` in a row, a
        /// device error, the port lost).
        #[serde(default)]
        bus_fault: bool,
    },
    /// The plant left safe stop.
    SafeStopCleared {
        /// Cleared by an explicit re-arm request (not by the automatic re-arm).
        by_request: bool,
    },
    /// The controller's sensor input became stale, non-finite, out of range or refused.
    SensorFault {
        /// `controller_flags` bits saying why.
        reasons: u32,
    },
    /// The controller's sensor input is valid again.
    SensorRecovered,
    /// Consecutive loop iterations overran their period.
    Overrun {
        /// Iterations that overran.
        iterations: u64,
        /// The longest iteration's work, ns.
        max_work_ns: u64,
        /// It began within the loop's first iterations (its cold start: the first touches of
        /// its code, data and IPC pages): expected, not a fault, and no black-box trigger.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        at_start: bool,
    },
    /// A fault was injected: marked by the fault injector (`fault_index`, `at_s`) or confirmed
    /// by the loop that honours it (`request`, `ticks`, and `delay_ns` or `corruption`).
    FaultInjected {
        /// The campaign's fault number (fault injector's mark).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        fault_index: Option<u64>,
        /// When the campaign scheduled it, s from the start (fault injector's mark).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        at_s: Option<f64>,
        /// The request honoured ([`RequestKind`] name; the loop's confirmation).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        request: Option<String>,
        /// Iterations it lasts (the loop's confirmation).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        ticks: Option<u64>,
        /// Compute time added per iteration, ns (a delay).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        delay_ns: Option<u64>,
        /// The [`wmr_shared_types::Corruption`] code (a corruption).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        corruption: Option<u32>,
    },
    /// The supervisor started a child.
    ProcessSpawned {
        /// Its pid.
        pid: u64,
    },
    /// A child exited.
    ProcessExited {
        /// Its exit code, when it exited.
        #[serde(default)]
        exit_code: Option<u64>,
        /// The signal that killed it, when one did.
        #[serde(default)]
        signal: Option<u64>,
        /// How long it ran, s.
        ran_s: f64,
    },
    /// The supervisor restarts a child.
    ProcessRestarted {
        /// Restarts within the policy's window so far.
        restarts_in_window: u64,
        /// A warm restart (from the last published state).
        warm: bool,
        /// Back-off before the restart, s.
        backoff_s: f64,
    },
    /// A child failed more often than its restart policy allows: the stack stops.
    RestartLimitReached {
        /// Restarts within the window.
        restarts_in_window: u64,
    },
    /// The controller re-synchronised its reference on the plant's tick.
    ControllerResynced {
        /// The plant tick it re-synchronised on.
        to_tick: u64,
        /// The adaptive state was reset (not kept).
        reset: bool,
        /// The reference is paused (the plant is in safe stop).
        paused: bool,
    },
    /// A request was refused.
    RequestRefused {
        /// The request ([`RequestKind`] name, or its code when unknown).
        request: String,
        /// The refusal reason code (`wmr_runtime::requests::RefusalReason`).
        reason: u32,
    },
    /// A loop woke up at least [`wmr_shared_types::LATE_WAKEUP_EVENT_NS`] after its deadline.
    LateWakeup {
        /// How late, ns.
        late_ns: u64,
    },
    /// Samples were refused for their header or values (once per episode).
    InputRefused {
        /// `wmr_runtime::header_check::refusal` bits.
        reasons: u32,
        /// Samples this process refused so far.
        refused_total: u64,
    },
    /// The supervisor found a child stalled and kills it.
    ProcessStalled {
        /// Time without progress, ms.
        without_progress_ms: u64,
        /// It was stopped (state T), not only silent.
        stopped: bool,
        /// Its `stall_timeout_s`.
        stall_timeout_s: f64,
    },
    /// The instance's shared memory or IPC files were removed during the run.
    IpcLost {
        /// Files missing.
        files_missing: u64,
        /// Files expected.
        files_expected: u64,
    },
    /// The logger cannot write its files any more.
    LogWriteFailed {
        /// The OS error number (0: not an OS error; 28: no space left on device).
        os_error: i32,
        /// Plant time of the failure, s.
        since_plant_time_s: f64,
    },
    /// The supervisor's account of what a dead child published last on one topic.
    LastPublished {
        /// The publisher ([`wmr_shared_types::publisher_key`]).
        publisher: u64,
        /// Its last sequence number.
        last_seq: u64,
        /// The topic (`sensor`, `command`, `telemetry`, `events`, `histograms`, `canary`).
        topic: String,
    },
    /// The logger's verdict on a loop's deadline miss (the record's `subject`), judged against
    /// the canary of the CPU the loop woke on.
    DeadlineMiss {
        /// How late the loop woke, ns.
        late_ns: u64,
        /// The CPU it woke on (null when not known).
        cpu: Option<u32>,
        /// `own`, `outside` or `unattributed` ([`MissCause::name`]).
        cause: String,
    },
    /// The logger took an operator's request for a black-box dump (`wmr-stack dump`): the
    /// record's `tick` is the last plant tick it had received.
    DumpRequested,
    /// A run-time parameter changed on request (`wmr-stack set`, the monitor); the record's
    /// `tick` is the first tick computed with the new value.
    ParameterChanged {
        /// The value's name (`wmr_controller::parameters::KEYS`: `k_x`, `c[0]`, `law`, ...).
        key: String,
        /// Its value before (a law's index in `DynamicLaw::ALL`; for an optional bound 0 is
        /// none).
        old: f64,
        /// Its value from `tick` on.
        new: f64,
        /// For `law` and `fallback_law`: the names (`asmc` to `smc`); otherwise null.
        laws: Option<[String; 2]>,
    },
    /// The controller switched to `controller.fallback_law` by itself at the record's `tick`;
    /// back only on request.
    FallbackEngaged {
        /// The law it left.
        from: String,
        /// The bound crossed: `sliding` (`fallback_max_abs_sliding`) or `voltage`
        /// (`fallback_max_abs_voltage_v`).
        bound: String,
        /// The value that crossed it (`max |S_i|`, or `max |u_i|` in V).
        value: f64,
    },
    /// The fleet bridge refused a request from the network; nothing reached the stack.
    NetworkRequestRefused {
        /// The request (`rearm`, `set`, `fault`, or its code when unknown).
        request: String,
        /// Why: `unauthenticated` (a peer without credentials, on an open bridge),
        /// `not_an_operator`, `reading_session` (an authenticated reader asked on the reading
        /// endpoint), `unknown_request`.
        reason: String,
        /// The asking user's line in the bridge's users file (null: no user known).
        user_line: Option<u32>,
    },
    /// The fleet bridge's Zenoh refused a peer's login (Zenoh never says which user tried).
    NetworkLoginRefused {
        /// `wrong_password` or `unknown_user`.
        reason: String,
        /// The peer's address and port (`127.0.0.1:40522`; null when unknown or not IPv4).
        peer: Option<String>,
    },
    /// The fleet bridge's Zenoh access control denied a peer a write on the fleet's keys (a
    /// put, a delete, a reply, a queryable or a liveliness token: what a spoofer declares).
    NetworkWriteDenied {
        /// `put`, `delete`, `reply`, `queryable`, `liveliness_token`.
        write: String,
        /// The peer's user's line in the bridge's reading users file (null: it logged in as
        /// none).
        user_line: Option<u32>,
        /// Whether the key was the bridge's own robot's (false: another robot's, or none).
        own_robot: bool,
    },
    /// A process could not publish samples on one of its topics (an iceoryx2 loan or send
    /// failed): they are lost, the loop kept its period. At most one a second per topic while
    /// they fail, and one for the rest at the process's end.
    PublishFailed {
        /// The topic (`sensor`, `command`, `telemetry`, `events`).
        topic: String,
        /// Samples that failed on the topic so far.
        total: u64,
        /// Of them, since the previous `PublishFailed` of the topic.
        since_previous: u64,
    },
    /// The fleet bridge handed an operator's request to the stack: who asked, and whether the
    /// stack did it (what it did has its own events: `ParameterChanged`, `SafeStopCleared`, ...).
    NetworkRequestTaken {
        /// The request (`rearm`, `set`, `fault`, or its code when unknown).
        request: String,
        /// Whether the stack did it (false: the stack refused it, as it would `wmr-stack`'s).
        done: bool,
        /// The operator's line in the bridge's users file.
        user_line: Option<u32>,
    },
    /// The drive's bus failed a tick (first fault of an episode, the episode reaching
    /// `drive.max_consecutive_faults`, a device error, a lost port).
    BusFault {
        /// The device (`roboclaw 0x80`, `dynamixel id 1`, `dynamixel bus (broadcast id 254)` for a
        /// Sync Write or Sync Read that could not be sent, `unknown(N)`).
        device: String,
        /// What failed: `timeout`, `corrupt`, `device_error`, `port_closed`, `io_error`.
        fault: String,
        /// The device's raw error code (device errors: `wmr_drive::device_code`; I/O errors: the
        /// OS error number); null for the others.
        code: Option<u32>,
        /// A device error's reason, in the device manual's words (absent for the others).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        reason: Option<String>,
        /// Bus faults of the run so far.
        total: u64,
    },
    /// The drive left the safety envelope: a latched safe stop at the record's `tick`.
    EnvelopeExceeded {
        /// The `[envelope]` key of the limit left (`max_voltage_v`, `max_wheel_speed_rad_s`,
        /// `max_speed_m_s`).
        limit: String,
        /// The value seen (V, rad/s or m/s; null when it was not finite).
        #[serde(with = "nan_as_null::scalar")]
        #[schemars(with = "Option<f64>")]
        value: f64,
        /// The limit's value.
        bound: f64,
    },
    /// The monitor refused a client's request to change the robot.
    MonitorRequestRefused {
        /// The run-time key asked for (`k_x`, `c`, ...; `unknown` for a name that is none).
        key: String,
        /// The client's uid (null when unknown).
        uid: Option<u32>,
        /// The client's address and port (`127.0.0.1:40522`; null for another address family).
        client: Option<String>,
    },
    /// The controller found its internal state poisoned and reset it (cold for that part).
    ControllerStateReset {
        /// The parts reset: `integral`, `gamma_hat`, `transfer_v`.
        parts: Vec<String>,
        /// Whether it was the state a warm restart offered (refused: a cold start).
        at_restart: bool,
    },
    /// The logger closed the recording file and started the next.
    RecordingSplit {
        /// The new file (`run.N.mcap`).
        file: String,
        /// The closed file's size, bytes.
        closed_bytes: u64,
        /// The closed file's plant time, s.
        closed_s: f64,
    },
    /// The logger removed a whole recording file to keep the disk budget.
    RecordingRemoved {
        /// The file removed (`run.mcap`, `run.N.mcap`).
        file: String,
        /// Its size, bytes.
        bytes: u64,
        /// `[logger] disk_budget_bytes` in effect, bytes.
        budget_bytes: u64,
    },
    /// The monitor took a client's request to change the robot and handed it to the controller
    /// (whose `ParameterChanged` events say what it applied).
    MonitorRequestTaken {
        /// The run-time key asked for (`k_x`, `c`, ...; `unknown` for a name that is none).
        key: String,
        /// The client's uid (null when unknown).
        uid: Option<u32>,
        /// The client's address and port (`127.0.0.1:40522`; null for another address family).
        client: Option<String>,
    },
    /// The monitor could not serve on its address: no Foxglove view of this run.
    MonitorUnavailable {
        /// The port it tried.
        port: u64,
        /// The OS error number (98: the address is in use by another process).
        os_error: i64,
    },
    /// A kind this build does not know (a newer peer): its raw figures.
    Unknown {
        /// The raw kind.
        raw_kind: u32,
        /// The raw count.
        count: u64,
        /// The raw values.
        value: [f64; 2],
    },
}

fn flag(value: f64) -> bool {
    value == 1.0
}

/// An IPv4 endpoint carried in an event's value ([`wmr_shared_types::pack_ipv4_endpoint`]) as
/// `address:port`; `None` for -1.
fn endpoint(value: f64) -> Option<String> {
    wmr_shared_types::unpack_ipv4_endpoint(value).map(|e| e.to_string())
}

/// A run-time key carried as its index in `SETTABLE` (`unknown` for one that is none).
fn settable_key(index: u64) -> String {
    usize::try_from(index)
        .ok()
        .and_then(|i| parameters::SETTABLE.get(i))
        .map_or_else(|| "unknown".to_owned(), |k| (*k).to_owned())
}

/// A users-file line carried in an event's value (0: no user known).
fn user_line(value: f64) -> Option<u32> {
    (value >= 1.0 && value <= f64::from(u32::MAX)).then_some(value as u32)
}

fn accounted_topic_name(raw: u32) -> String {
    AccountedTopic::from_raw(raw).map_or_else(|| format!("unknown({raw})"), |t| t.name().into())
}

/// A law's name from its code (`none` for -1, no fallback law).
fn law_name(code: f64) -> String {
    if code == -1.0 {
        return "none".into();
    }
    parameters::law_of_code(code).map_or_else(|| format!("unknown({code})"), |l| l.name().into())
}

fn request_name(raw: u64) -> String {
    u32::try_from(raw)
        .ok()
        .and_then(RequestKind::from_raw)
        .map_or_else(|| format!("unknown({raw})"), |k| format!("{k:?}"))
}

impl EventDetail {
    /// Whether the event is a fault or the stack's reaction to one: a safe stop (not the one a
    /// stopping plant enters), a sensor fault, a process that died (a signal or a non-zero exit),
    /// stalled or overran, the restart limit, the IPC lost, a write failure. A black box dumps on
    /// these ([`LogWriteFailure`] aside, nothing can be written then).
    pub fn is_fault(&self) -> bool {
        match self {
            Self::SafeStopEntered { plant_stopping, .. } => !plant_stopping,
            Self::ProcessExited {
                exit_code, signal, ..
            } => signal.is_some() || exit_code.is_some_and(|code| code != 0),
            Self::Overrun { at_start, .. } => !at_start,
            Self::SensorFault { .. }
            | Self::ProcessStalled { .. }
            | Self::RestartLimitReached { .. }
            | Self::IpcLost { .. }
            | Self::PublishFailed { .. }
            | Self::BusFault { .. }
            | Self::LogWriteFailed { .. } => true,
            _ => false,
        }
    }

    /// The kind's name, as in the line's `"kind"`.
    pub fn kind_name(&self) -> &'static str {
        match self {
            Self::ProcessStarted { .. } => "ProcessStarted",
            Self::ProcessStopping { .. } => "ProcessStopping",
            Self::SafeStopEntered { .. } => "SafeStopEntered",
            Self::SafeStopCleared { .. } => "SafeStopCleared",
            Self::SensorFault { .. } => "SensorFault",
            Self::SensorRecovered => "SensorRecovered",
            Self::Overrun { .. } => "Overrun",
            Self::FaultInjected { .. } => "FaultInjected",
            Self::ProcessSpawned { .. } => "ProcessSpawned",
            Self::ProcessExited { .. } => "ProcessExited",
            Self::ProcessRestarted { .. } => "ProcessRestarted",
            Self::RestartLimitReached { .. } => "RestartLimitReached",
            Self::ControllerResynced { .. } => "ControllerResynced",
            Self::RequestRefused { .. } => "RequestRefused",
            Self::LateWakeup { .. } => "LateWakeup",
            Self::InputRefused { .. } => "InputRefused",
            Self::ProcessStalled { .. } => "ProcessStalled",
            Self::IpcLost { .. } => "IpcLost",
            Self::LogWriteFailed { .. } => "LogWriteFailed",
            Self::LastPublished { .. } => "LastPublished",
            Self::DeadlineMiss { .. } => "DeadlineMiss",
            Self::DumpRequested => "DumpRequested",
            Self::ParameterChanged { .. } => "ParameterChanged",
            Self::FallbackEngaged { .. } => "FallbackEngaged",
            Self::NetworkRequestRefused { .. } => "NetworkRequestRefused",
            Self::NetworkRequestTaken { .. } => "NetworkRequestTaken",
            Self::NetworkLoginRefused { .. } => "NetworkLoginRefused",
            Self::NetworkWriteDenied { .. } => "NetworkWriteDenied",
            Self::MonitorRequestTaken { .. } => "MonitorRequestTaken",
            Self::PublishFailed { .. } => "PublishFailed",
            Self::EnvelopeExceeded { .. } => "EnvelopeExceeded",
            Self::BusFault { .. } => "BusFault",
            Self::MonitorRequestRefused { .. } => "MonitorRequestRefused",
            Self::MonitorUnavailable { .. } => "MonitorUnavailable",
            Self::ControllerStateReset { .. } => "ControllerStateReset",
            Self::RecordingSplit { .. } => "RecordingSplit",
            Self::RecordingRemoved { .. } => "RecordingRemoved",
            Self::Unknown { .. } => "Unknown",
        }
    }

    /// Decodes the kind-specific `count` and `value` of `event` (what they mean depends on the
    /// kind and, for `FaultInjected`, on the source).
    pub fn of(event: &Event) -> Self {
        let (count, value) = (event.count, event.value);
        let Some(kind) = EventKind::from_raw(event.kind) else {
            return Self::Unknown {
                raw_kind: event.kind,
                count,
                value,
            };
        };
        match kind {
            EventKind::ProcessStarted => Self::ProcessStarted {
                warm: flag(value[0]),
            },
            EventKind::ProcessStopping => Self::ProcessStopping {
                published: count,
                allocations_per_cycle: value[0],
                stale_wakeups: value[1] as u64,
            },
            EventKind::SafeStopEntered => Self::SafeStopEntered {
                since_last_command_ns: count,
                plant_stopping: flag(value[0]),
                bus_fault: value[0] == 2.0,
            },
            EventKind::SafeStopCleared => Self::SafeStopCleared {
                by_request: flag(value[0]),
            },
            EventKind::SensorFault => Self::SensorFault {
                reasons: count as u32,
            },
            EventKind::SensorRecovered => Self::SensorRecovered,
            EventKind::Overrun => Self::Overrun {
                iterations: count,
                max_work_ns: value[0] as u64,
                at_start: flag(value[1]),
            },
            EventKind::FaultInjected if event.header.source == ProcessId::FaultInjector as u32 => {
                Self::FaultInjected {
                    fault_index: Some(count),
                    at_s: Some(value[0]),
                    request: None,
                    ticks: None,
                    delay_ns: None,
                    corruption: None,
                }
            }
            EventKind::FaultInjected => {
                let request = u32::try_from(count).ok().and_then(RequestKind::from_raw);
                let is_delay = request == Some(RequestKind::Delay);
                Self::FaultInjected {
                    fault_index: None,
                    at_s: None,
                    request: Some(request_name(count)),
                    ticks: Some(value[0] as u64),
                    delay_ns: is_delay.then_some(value[1] as u64),
                    corruption: (!is_delay).then_some(value[1] as u32),
                }
            }
            EventKind::ProcessSpawned => Self::ProcessSpawned { pid: count },
            EventKind::ProcessExited => {
                let by_signal = flag(value[0]);
                Self::ProcessExited {
                    exit_code: (!by_signal).then_some(count),
                    signal: by_signal.then_some(count),
                    ran_s: value[1],
                }
            }
            EventKind::ProcessRestarted => Self::ProcessRestarted {
                restarts_in_window: count,
                warm: flag(value[0]),
                backoff_s: value[1],
            },
            EventKind::RestartLimitReached => Self::RestartLimitReached {
                restarts_in_window: count,
            },
            EventKind::ControllerResynced => Self::ControllerResynced {
                to_tick: count,
                reset: flag(value[0]),
                paused: flag(value[1]),
            },
            EventKind::RequestRefused => Self::RequestRefused {
                request: request_name(count),
                reason: value[0] as u32,
            },
            EventKind::LateWakeup => Self::LateWakeup { late_ns: count },
            EventKind::InputRefused => Self::InputRefused {
                reasons: value[0] as u32,
                refused_total: count,
            },
            EventKind::ProcessStalled => Self::ProcessStalled {
                without_progress_ms: count,
                stopped: flag(value[0]),
                stall_timeout_s: value[1],
            },
            EventKind::IpcLost => Self::IpcLost {
                files_missing: count,
                files_expected: value[0] as u64,
            },
            EventKind::LogWriteFailed => Self::LogWriteFailed {
                os_error: value[0] as i32,
                since_plant_time_s: value[1],
            },
            EventKind::LastPublished => Self::LastPublished {
                publisher: count,
                last_seq: value[0] as u64,
                topic: accounted_topic_name(value[1] as u32),
            },
            EventKind::DeadlineMiss => Self::DeadlineMiss {
                late_ns: count,
                cpu: (value[0] >= 0.0 && value[0] < f64::from(UNKNOWN_CPU))
                    .then_some(value[0] as u32),
                cause: MissCause::from_raw(value[1] as u32)
                    .map_or_else(|| format!("unknown({})", value[1]), |c| c.name().into()),
            },
            EventKind::DumpRequested => Self::DumpRequested,
            EventKind::ParameterChanged => {
                let index = count as usize;
                let key = KEYS
                    .get(index)
                    .map_or_else(|| format!("unknown({count})"), |k| (*k).to_owned());
                let laws = (index == parameters::LAW || index == parameters::FALLBACK_LAW)
                    .then(|| value.map(law_name));
                Self::ParameterChanged {
                    key,
                    old: value[0],
                    new: value[1],
                    laws,
                }
            }
            EventKind::FallbackEngaged => Self::FallbackEngaged {
                from: law_name(count as f64),
                bound: match value[0] as u32 {
                    1 => "sliding".into(),
                    2 => "voltage".into(),
                    other => format!("unknown({other})"),
                },
                value: value[1],
            },
            EventKind::NetworkRequestRefused => Self::NetworkRequestRefused {
                request: NetworkRequest::from_raw(count)
                    .map_or_else(|| format!("unknown({count})"), |r| r.name().to_owned()),
                reason: NetworkRefusal::from_raw(value[0] as u32)
                    .map_or_else(|| format!("unknown({})", value[0]), |r| r.name().to_owned()),
                user_line: user_line(value[1]),
            },
            EventKind::NetworkLoginRefused => Self::NetworkLoginRefused {
                reason: match count {
                    1 => "wrong_password".into(),
                    2 => "unknown_user".into(),
                    other => format!("unknown({other})"),
                },
                // 0 (0.0.0.0:0) is no peer: what bridges before the address wrote.
                peer: (value[0] != 0.0).then(|| endpoint(value[0])).flatten(),
            },
            EventKind::NetworkWriteDenied => Self::NetworkWriteDenied {
                write: NetworkWrite::from_raw(count)
                    .map_or_else(|| format!("unknown({count})"), |w| w.name().to_owned()),
                user_line: user_line(value[0]),
                own_robot: flag(value[1]),
            },
            EventKind::PublishFailed => Self::PublishFailed {
                topic: accounted_topic_name(value[0] as u32),
                total: count,
                since_previous: value[1] as u64,
            },
            EventKind::NetworkRequestTaken => Self::NetworkRequestTaken {
                request: NetworkRequest::from_raw(count)
                    .map_or_else(|| format!("unknown({count})"), |r| r.name().to_owned()),
                done: value[0] == 1.0,
                user_line: user_line(value[1]),
            },
            EventKind::BusFault => {
                let (fault, code, device, reason) =
                    wmr_drive::DriveError::describe_event_value(value);
                Self::BusFault {
                    device,
                    fault,
                    code,
                    reason,
                    total: count,
                }
            }
            EventKind::EnvelopeExceeded => Self::EnvelopeExceeded {
                limit: wmr_plant::EnvelopeLimit::from_raw(count as u32)
                    .map_or_else(|| format!("unknown({count})"), |l| l.key().to_owned()),
                value: value[0],
                bound: value[1],
            },
            EventKind::MonitorRequestRefused => Self::MonitorRequestRefused {
                key: settable_key(count),
                uid: (value[0] >= 0.0).then_some(value[0] as u32),
                client: endpoint(value[1]),
            },
            EventKind::MonitorRequestTaken => Self::MonitorRequestTaken {
                key: settable_key(count),
                uid: (value[0] >= 0.0).then_some(value[0] as u32),
                client: endpoint(value[1]),
            },
            EventKind::RecordingSplit => Self::RecordingSplit {
                file: crate::mcap_log::segment_file_name(count.min(u64::from(u32::MAX)) as u32),
                closed_bytes: value[0] as u64,
                closed_s: value[1],
            },
            EventKind::RecordingRemoved => Self::RecordingRemoved {
                file: crate::mcap_log::segment_file_name(count.min(u64::from(u32::MAX)) as u32),
                bytes: value[0] as u64,
                budget_bytes: value[1] as u64,
            },
            EventKind::ControllerStateReset => Self::ControllerStateReset {
                parts: [
                    (wmr_controller::state_fault::INTEGRAL, "integral"),
                    (wmr_controller::state_fault::GAMMA, "gamma_hat"),
                    (wmr_controller::state_fault::TRANSFER, "transfer_v"),
                ]
                .into_iter()
                .filter(|(bit, _)| count & u64::from(*bit) != 0)
                .map(|(_, name)| name.to_owned())
                .collect(),
                at_restart: value[0] == 1.0,
            },
            EventKind::MonitorUnavailable => Self::MonitorUnavailable {
                port: count,
                os_error: value[0] as i64,
            },
        }
    }
}

impl EventRecord {
    /// The record of a received event.
    pub fn of(event: &Event) -> Self {
        Self {
            stamp_ns: event.header.stamp_ns,
            source: ProcessId::name_of_raw(event.header.source).to_owned(),
            seq: event.header.seq,
            tick: event.tick,
            subject: (event.subject != 0).then(|| ProcessId::name_of_raw(event.subject).to_owned()),
            detail: EventDetail::of(event),
        }
    }

    /// The kind's name.
    pub fn kind(&self) -> &'static str {
        self.detail.kind_name()
    }

    /// Whether it is an event of `kind` published by `source`.
    pub fn is(&self, source: &str, kind: &str) -> bool {
        self.source == source && self.kind() == kind
    }
}

/// Sample accounting of one topic, as `summary.json` reports it.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TopicCounts {
    /// Samples the publishers sent (over every restart of the publisher).
    pub published: u64,
    /// Samples the logger received (over every restart of the logger).
    pub logged: u64,
    /// Samples missed (sequence gaps, and samples after the last one received).
    pub lost: u64,
    /// Samples of earlier publishers (before a publisher restart).
    #[serde(default)]
    pub published_before_restarts: u64,
}

/// One black-box dump of a run (`[logger] mode = "blackbox"`), as `summary.json` lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlackboxDump {
    /// The file, relative to the run directory (`blackbox/dump-NNN-<kind>-t<tick>.mcap`).
    pub file: String,
    /// The kind of the event that started it.
    pub trigger: String,
    /// The plant tick of the fault (at least the newest sample's when the event arrived).
    pub trigger_tick: u64,
    /// The first and last sensor sample's tick in the dump.
    pub first_tick: u64,
    /// See `first_tick`.
    pub last_tick: u64,
    /// Sensor samples in the dump.
    pub sensor_samples: u64,
}

/// The first error writing a run's files (a full disk, an I/O error).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogWriteFailure {
    /// What failed, with its cause.
    pub error: String,
    /// The OS error number, if the cause was an OS error (28: no space left on device).
    pub os_error: Option<i32>,
    /// Plant time of the last sample received before the failure, s: from then on nothing of
    /// the run is in the files.
    pub since_plant_time_s: f64,
    /// Records received after the failure, per topic, that are not in the files (counted lost).
    pub unwritten: BTreeMap<String, u64>,
}

/// The odometry against an emulated device's true path: the distance from each estimated
/// position of point C to the nearest point of the true path (the two clocks are not the same,
/// so positions are compared, not times: this is the cross-track error; an error along the
/// path does not show), and the measured velocities against the true ones at that point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct OdometryCheck {
    /// The largest distance, m.
    pub max_path_error_m: f64,
    /// The last estimated position's distance, m.
    pub final_path_error_m: f64,
    /// Root mean square of the measured `[v, w]` less the true ones at the nearest point of
    /// the true path (interpolated along its segment): the velocity measurement's noise (and
    /// any lag of its filter), m/s and rad/s.
    #[serde(default)]
    pub velocity_rms_error: [f64; 2],
    /// Estimated positions compared.
    pub samples: u64,
    /// At equal times (each sample's publish time against the device's truth at that instant,
    /// both on CLOCK_MONOTONIC): the last sample's pose error, estimate less truth `[x_m, y_m,
    /// phi_rad]`; absent when the truth carries no times.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_pose_error: Option<[f64; 3]>,
    /// At equal times: the largest position error, m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_position_error_m: Option<f64>,
    /// The IAE of the velocity errors computed on the true velocities (the controller's
    /// virtual velocities `[v_c, w_c]` less the device's true `[v, w]` at each tick): the
    /// robot's own tracking, where `iae` is computed on the measured, quantised velocities.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub true_velocity_iae: Option<[f64; 2]>,
}

impl OdometryCheck {
    /// Adds the equal-time errors of `pairs` (`(estimate, truth)` poses `[x_m, y_m, phi_rad]`
    /// at the same instants, in time order); unchanged when there are none.
    pub fn with_equal_time(mut self, pairs: &[([f64; 3], [f64; 3])]) -> Self {
        let error = |(estimate, truth): &([f64; 3], [f64; 3])| {
            let dphi = (estimate[2] - truth[2] + core::f64::consts::PI)
                .rem_euclid(core::f64::consts::TAU)
                - core::f64::consts::PI;
            [estimate[0] - truth[0], estimate[1] - truth[1], dphi]
        };
        if let Some(last) = pairs.last() {
            self.final_pose_error = Some(error(last));
            self.max_position_error_m = Some(
                pairs
                    .iter()
                    .map(|pair| {
                        let [dx, dy, _] = error(pair);
                        dx.hypot(dy)
                    })
                    .fold(0.0, f64::max),
            );
        }
        self
    }

    /// Compares `estimate` (rows `[x, y, v, w]`: m, m, m/s, rad/s) with the polyline `truth`
    /// (rows of the same); `None` when one is empty.
    pub fn of(estimate: &[[f64; 4]], truth: &[[f64; 4]]) -> Option<Self> {
        if truth.is_empty() || estimate.is_empty() {
            return None;
        }
        // The nearest point of the true path: its distance and the true velocities there.
        let nearest = |[x, y, _, _]: [f64; 4]| {
            let at = |row: [f64; 4], next: [f64; 4]| {
                let (dx, dy) = (next[0] - row[0], next[1] - row[1]);
                let length2 = dx * dx + dy * dy;
                let t = if length2 == 0.0 {
                    0.0
                } else {
                    (((x - row[0]) * dx + (y - row[1]) * dy) / length2).clamp(0.0, 1.0)
                };
                let lerp = |i: usize| row[i] + t * (next[i] - row[i]);
                ((x - lerp(0)).hypot(y - lerp(1)), [lerp(2), lerp(3)])
            };
            let first = at(truth[0], truth[0]);
            truth
                .windows(2)
                .map(|w| at(w[0], w[1]))
                .fold(first, |best, candidate| {
                    if candidate.0 < best.0 {
                        candidate
                    } else {
                        best
                    }
                })
        };
        let matched: Vec<(f64, [f64; 2], [f64; 2])> = estimate
            .iter()
            .map(|row| {
                let (distance, velocity) = nearest(*row);
                (distance, [row[2], row[3]], velocity)
            })
            .collect();
        let n = matched.len() as f64;
        let rms = |i: usize| {
            (matched
                .iter()
                .map(|(_, measured, true_velocity)| (measured[i] - true_velocity[i]).powi(2))
                .sum::<f64>()
                / n)
                .sqrt()
        };
        Some(Self {
            max_path_error_m: matched.iter().map(|m| m.0).fold(0.0, f64::max),
            final_path_error_m: matched.last().map_or(0.0, |m| m.0),
            velocity_rms_error: [rms(0), rms(1)],
            samples: matched.len() as u64,
            final_pose_error: None,
            max_position_error_m: None,
            true_velocity_iae: None,
        })
    }
}

/// One stop of the safety envelope (`EnvelopeExceeded`), as the summaries list it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvelopeStop {
    /// The `[envelope]` key of the limit left.
    pub limit: String,
    /// The value seen (V, rad/s or m/s; null when it was not finite).
    #[serde(with = "nan_as_null::scalar")]
    pub value: f64,
    /// The limit's value.
    pub bound: f64,
    /// Plant time of the stop, s.
    pub plant_time_s: f64,
}

/// `summary.json` of a stack run (written by the logger; read by `wmr-stack`, `wmr-fault`,
/// `wmr-bench` and `wmr-report`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// `realtime` or `lockstep`.
    pub mode: String,
    /// The scenario's name.
    pub scenario: String,
    /// The stack instance.
    pub instance: String,
    /// Plant time the controller's steps cover, s.
    pub duration_s: f64,
    /// Controller steps logged.
    pub steps: u64,
    /// Steps whose output was the control law's, not the safe output.
    #[serde(default)]
    pub tracked_steps: u64,
    /// `tracked`, `partly`, `lost` or `never` ([`wmr_shared_types::record::tracking_verdict`];
    /// for `lost` and `never`, `iae` and `final_pose_error` are NaN, null in the file).
    #[serde(default)]
    pub tracking: String,
    /// IAE of the two tracking errors over the tracked steps (NaN unless the run tracked).
    #[serde(with = "nan_as_null")]
    pub iae: [f64; 2],
    /// Pose error of the last tracked step, m, m, rad (NaN unless the run tracked).
    #[serde(with = "nan_as_null")]
    pub final_pose_error: [f64; 3],
    /// Largest |u| the controller commanded, V.
    pub max_abs_voltage_v: f64,
    /// The position error of point C at the last step the law computed, m (`hypot(e_x, e_y)`;
    /// judged against `wmr_shared_types::record::TRACKING_BOUND_M` for `tracking`).
    #[serde(default, with = "nan_as_null::scalar")]
    pub final_position_error_m: f64,
    /// The stops of the safety envelope, in order (at most 100).
    #[serde(default)]
    pub envelope_stops: Vec<EnvelopeStop>,
    /// With an emulated device: how far the odometry the controller ran on strayed from the
    /// device's true path (`wmr-stack` adds it after the run; absent otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub odometry: Option<OdometryCheck>,
    /// Every latency histogram (names: `wmr_shared_types::histogram_ids::HISTOGRAM_NAMES`).
    pub histograms: BTreeMap<String, HistogramSummary>,
    /// Timer wake-ups that skipped periods, per loop (`plant`, `controller`), by cause (the
    /// logger's `DeadlineMiss` verdicts against the canaries).
    pub deadline_misses: BTreeMap<String, MissCounts>,
    /// The deadline misses that woke [`wmr_shared_types::LATE_WAKEUP_EVENT_NS`] or more late
    /// (the `LateWakeup` events), per loop, by cause.
    #[serde(default)]
    pub late_wakeups: BTreeMap<String, MissCounts>,
    /// The canaries, per CPU (absent: none ran).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub canary: Option<CanarySummary>,
    /// Iterations whose work exceeded the period, per loop.
    pub overruns: BTreeMap<String, u64>,
    /// Plant ticks integrated but not published (late wake-ups).
    pub missed_ticks: u64,
    /// Controller steps that were the safe output.
    pub safe_output_ticks: u64,
    /// Safe outputs for stale input.
    pub stale_output_steps: u64,
    /// Safe outputs for samples refused for their header.
    #[serde(default)]
    pub refused_input_steps: u64,
    /// `published = logged + lost` per topic.
    pub samples: BTreeMap<String, TopicCounts>,
    /// Records the logger's channel to its writer could not take.
    pub dropped_by_logger_channel: u64,
    /// Values the loops' recorders could not queue, per process.
    pub dropped_by_recorders: BTreeMap<String, u64>,
    /// Samples that could not be published (a failed iceoryx2 loan or send: `PublishFailed`
    /// events), per process and topic (`{"plant": {"sensor": 3}}`; empty: none failed). They
    /// are lost samples too, in `samples`.
    #[serde(default)]
    pub publish_failures: BTreeMap<String, BTreeMap<String, u64>>,
    /// Heap allocations per loop cycle, per loop.
    pub allocations_per_cycle: BTreeMap<String, f64>,
    /// Controller wake-ups that found no fresh sample.
    pub controller_stale_wakeups: u64,
    /// Times a restarted logger resumed the run directory.
    #[serde(default)]
    pub logger_resumes: u32,
    /// CPU time the (last) logger process used, all its threads, s: what receiving, accounting
    /// and writing the files (`run.mcap` included) cost.
    #[serde(default)]
    pub logger_cpu_s: f64,
    /// `full` or `blackbox` (`[logger] mode`).
    #[serde(default)]
    pub logger_mode: String,
    /// Black box: the dumps written, in order.
    #[serde(default)]
    pub blackbox_dumps: Vec<BlackboxDump>,
    /// Black box: faults that arrived after `blackbox_max_dumps` dumps (not dumped).
    #[serde(default)]
    pub blackbox_faults_not_dumped: u64,
    /// The run's recording files at its end, oldest first (`run.mcap`, `run.1.mcap`, ...: split
    /// by `[logger] split_after_s` / `split_after_bytes`, or started by a resumed logger).
    #[serde(default)]
    pub recording_files: Vec<String>,
    /// Recording files removed to keep `[logger] disk_budget_bytes`, oldest first.
    #[serde(default)]
    pub recording_files_removed: Vec<String>,
    /// The real-time set-up each process got (`rt-<process>.json`; null if missing).
    #[serde(default)]
    pub rt: BTreeMap<String, serde_json::Value>,
    /// The first error writing the run's files, if any.
    #[serde(default)]
    pub log_write_failure: Option<LogWriteFailure>,
}

impl RunSummary {
    /// The accounting of `topic` (zero if absent).
    pub fn samples_of(&self, topic: &str) -> TopicCounts {
        self.samples.get(topic).copied().unwrap_or_default()
    }
}

/// `summary.json` of an offline simulation (`wmr-sim`): the figures of one closed-loop run.
/// Undefined figures (a run that lost tracking) are NaN, null in the file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SimulationSummary {
    /// Scenario name.
    pub scenario: String,
    /// Dynamic law (`asmc`, `smc`, `tanh`).
    pub law: String,
    /// Simulated time, s (`steps * period_s`).
    pub duration_s: f64,
    /// Control period, s.
    pub period_s: f64,
    /// Controller steps taken (one per tick, rows of `trajectory.csv`).
    pub steps: u64,
    /// Steps whose output was the control law's, not the safe output.
    pub tracked_steps: u64,
    /// `tracked`, `partly`, `lost` or `never` ([`wmr_shared_types::record::tracking_verdict`]); for `lost` and `never`,
    /// the IAE, ISE and final errors are NaN (null in `summary.json`), never a perfect zero.
    pub tracking: String,
    /// `IAE_i = h sum_k |e_v,i,k|` (paper eq. 25), `[m, rad]`.
    #[serde(with = "nan_as_null")]
    pub iae: [f64; 2],
    /// `ISE_i = h sum_k e_v,i,k^2`.
    #[serde(with = "nan_as_null")]
    pub ise: [f64; 2],
    /// Largest `|u_r|` or `|u_l|` over the run, V.
    #[serde(with = "nan_as_null::scalar")]
    pub max_abs_voltage_v: f64,
    /// Pose error `[e_x_m, e_y_m, e_phi_rad]` at the last tracked tick.
    #[serde(with = "nan_as_null")]
    pub final_pose_error: [f64; 3],
    /// The position error of point C at the last tick the law computed, m (`hypot(e_x, e_y)`;
    /// judged against `wmr_shared_types::record::TRACKING_BOUND_M` for `tracking`).
    #[serde(default, with = "nan_as_null::scalar")]
    pub final_position_error_m: f64,
    /// The stop of the safety envelope, if the run ended in one.
    #[serde(default)]
    pub envelope_stops: Vec<EnvelopeStop>,
    /// Velocity error `e_v` at the last tracked tick `[m/s, rad/s]`.
    #[serde(with = "nan_as_null")]
    pub final_velocity_error: [f64; 2],
    /// Eq. 11's `V0` at the last tracked tick.
    #[serde(with = "nan_as_null::scalar")]
    pub final_v0: f64,
    /// Largest `|e_x|, |e_y|, |e_phi|` over the second half of the run.
    #[serde(with = "nan_as_null")]
    pub max_abs_pose_error_second_half: [f64; 3],
    /// Total variation of each voltage per second, `sum_k |u_k - u_(k-1)| / duration`, V/s.
    #[serde(with = "nan_as_null")]
    pub chattering_v_per_s: [f64; 2],
    /// Chattering index, `mean_k |u_k - u_(k-1)|`, V.
    #[serde(with = "nan_as_null")]
    pub chattering_index_v: [f64; 2],
    /// Ticks at which the controller gave its safe output (non-finite or invalid input).
    pub safe_output_ticks: u64,
    /// Ticks at which the voltage was saturated (anti-windup active).
    pub saturated_ticks: u64,
    /// Wall time of the closed-loop simulation alone (no file output), s.
    #[serde(with = "nan_as_null::scalar")]
    pub wall_time_s: f64,
    /// Simulated time / wall time.
    #[serde(with = "nan_as_null::scalar")]
    pub real_time_factor: f64,
}

/// Arrays of figures that are NaN when not defined: JSON has no NaN, so they are written as
/// null (as serde_json does) and read back as NaN.
pub mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    /// Writes NaN as null.
    pub fn serialize<S: Serializer, const N: usize>(
        values: &[f64; N],
        serializer: S,
    ) -> Result<S::Ok, S::Error> {
        let options: [Option<f64>; N] = values.map(|v| (!v.is_nan()).then_some(v));
        options.serialize(serializer)
    }

    /// Reads null as NaN.
    pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(
        deserializer: D,
    ) -> Result<[f64; N], D::Error> {
        let options = <Vec<Option<f64>>>::deserialize(deserializer)?;
        let n = options.len();
        let values: Vec<f64> = options.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect();
        values
            .try_into()
            .map_err(|_| serde::de::Error::invalid_length(n, &"an array of the expected length"))
    }

    /// The same for one figure.
    pub mod scalar {
        use serde::{Deserialize, Deserializer, Serialize, Serializer};

        /// Writes NaN (and an infinity, which JSON has not either) as null.
        pub fn serialize<S: Serializer>(value: &f64, serializer: S) -> Result<S::Ok, S::Error> {
            value.is_finite().then_some(*value).serialize(serializer)
        }

        /// Reads null as NaN.
        pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<f64, D::Error> {
            Ok(Option::<f64>::deserialize(deserializer)?.unwrap_or(f64::NAN))
        }
    }
}

/// A running stack's [`RunStatus`] with names and units: what `wmr-stack status --json` prints,
/// what the live status line and the monitor's `/status` channel show.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct StatusReport {
    /// Plant time of the newest sample, s.
    pub plant_time_s: f64,
    /// The run's length, s (null: until stopped).
    pub duration_s: Option<f64>,
    /// Integral of `|e_v|` so far, `[m, rad]`.
    pub iae: [f64; 2],
    /// The plant's state: `running`, `holding` (the last command held, none fresh), `safe_stop`.
    pub plant: String,
    /// Whether the controller's newest output was the control law's (`tracking`) or the safe
    /// output (`safe_output`).
    pub controller: String,
    /// The law in effect.
    pub law: String,
    /// Run-time parameter changes applied so far.
    pub parameters_generation: u64,
    /// Deadline misses judged so far, per loop.
    pub deadline_misses: BTreeMap<String, MissCounts>,
    /// Samples lost so far, per topic.
    pub lost: BTreeMap<String, u64>,
    /// Child restarts so far.
    pub restarts: u64,
    /// The newest event's kind (null: none yet).
    pub last_event: Option<String>,
    /// Its tick.
    pub last_event_tick: u64,
    /// The run's services that are down while its loops run (`monitor`: it could not serve on
    /// its address), empty when none.
    #[serde(default)]
    pub services_down: Vec<String>,
}

impl StatusReport {
    /// The report of `status`.
    pub fn of(status: &RunStatus) -> Self {
        let misses = |m: [u64; 3]| MissCounts {
            own: m[0],
            outside: m[1],
            unattributed: m[2],
        };
        let topics = [
            AccountedTopic::Sensor,
            AccountedTopic::Command,
            AccountedTopic::Telemetry,
            AccountedTopic::Events,
            AccountedTopic::Histograms,
            AccountedTopic::Canary,
        ];
        let plant = if status.plant_flags & sensor_flags::SAFE_STOP != 0 {
            "safe_stop"
        } else if status.plant_flags & sensor_flags::HOLDING_COMMAND != 0 {
            "holding"
        } else {
            "running"
        };
        Self {
            plant_time_s: status.plant_time_s,
            duration_s: (status.duration_s > 0.0).then_some(status.duration_s),
            iae: status.iae,
            plant: plant.into(),
            controller: if status.controller_mode & controller_flags::SAFE_OUTPUT != 0 {
                "safe_output".into()
            } else {
                "tracking".into()
            },
            law: law_name(f64::from(status.law)),
            parameters_generation: status.parameters_generation,
            deadline_misses: BTreeMap::from([
                ("plant".to_owned(), misses(status.deadline_misses[0])),
                ("controller".to_owned(), misses(status.deadline_misses[1])),
            ]),
            lost: topics
                .iter()
                .zip(status.lost)
                .map(|(t, n)| (t.name().to_owned(), n))
                .collect(),
            restarts: status.restarts,
            last_event: EventKind::from_raw(status.last_event_kind).map(|k| {
                EventDetail::of(&Event {
                    kind: k as u32,
                    ..Event::default()
                })
                .kind_name()
                .to_owned()
            }),
            last_event_tick: status.last_event_tick,
            services_down: [(service_flags::MONITOR, "monitor")]
                .into_iter()
                .filter(|(flag, _)| status.services_down & flag != 0)
                .map(|(_, name)| name.to_owned())
                .collect(),
        }
    }

    /// One line for a terminal: elapsed and total time, IAE so far, states, law, misses (own /
    /// outside / unattributed), lost samples, the newest event.
    pub fn line(&self) -> String {
        let total = self
            .duration_s
            .map_or_else(|| "-".to_owned(), |d| format!("{d:.0}"));
        let misses = |loop_name: &str| {
            self.deadline_misses
                .get(loop_name)
                .map_or_else(String::new, |m| {
                    format!("{}/{}/{}", m.own, m.outside, m.unattributed)
                })
        };
        let lost: u64 = self.lost.values().sum();
        let event = self.last_event.as_ref().map_or_else(String::new, |e| {
            format!(" | last {e} @ {}", self.last_event_tick)
        });
        let down = if self.services_down.is_empty() {
            String::new()
        } else {
            format!(" | DOWN: {}", self.services_down.join(", "))
        };
        format!(
            "t {:.1}/{total} s | IAE {:.4} m {:.4} rad | plant {} | {} {} | misses own/outside/? plant {} controller {} | lost {lost}{event}{down}",
            self.plant_time_s,
            self.iae[0],
            self.iae[1],
            self.plant,
            self.law,
            self.controller,
            misses("plant"),
            misses("controller"),
        )
    }
}

#[cfg(test)]
mod odometry_tests {
    use super::OdometryCheck;

    #[test]
    fn the_odometry_is_measured_across_the_true_path() {
        // Along x at 0.1 m/s, then up y at 0.2 m/s; the measured speeds 0.01 m/s high.
        let truth = [
            [0.0, 0.0, 0.1, 0.0],
            [1.0, 0.0, 0.1, 0.0],
            [1.0, 1.0, 0.2, 0.0],
        ];
        let estimate = [
            [0.5, 0.01, 0.11, 0.0],
            [1.02, 0.5, 0.16, 0.0],
            [1.0, 1.003, 0.21, 0.0],
        ];
        let check = OdometryCheck::of(&estimate, &truth).unwrap();
        assert!((check.max_path_error_m - 0.02).abs() < 1e-12, "{check:?}");
        assert!(
            (check.final_path_error_m - 0.003).abs() < 1e-12,
            "{check:?}"
        );
        // Halfway up the second segment the true speed is 0.15 m/s.
        assert!(
            (check.velocity_rms_error[0] - 0.01).abs() < 1e-9,
            "{check:?}"
        );
        assert_eq!(check.velocity_rms_error[1], 0.0);
        assert_eq!(check.samples, 3);
        assert_eq!(OdometryCheck::of(&[], &truth), None);
        // At equal times: 3 mm and 4 mm off, then 0.01 rad across the wrap of the heading.
        let half_turn = std::f64::consts::PI;
        let pairs = [
            ([1.003, 0.004, 0.0], [1.0, 0.0, 0.0]),
            (
                [2.0, 0.0, -half_turn + 0.005],
                [2.0, 0.0, half_turn - 0.005],
            ),
        ];
        let check = check.with_equal_time(&pairs);
        assert!(
            (check.max_position_error_m.unwrap() - 0.005).abs() < 1e-12,
            "{check:?}"
        );
        let [dx, dy, dphi] = check.final_pose_error.unwrap();
        assert_eq!((dx, dy), (0.0, 0.0));
        assert!((dphi - 0.01).abs() < 1e-9, "{dphi}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(source: ProcessId, kind: EventKind, count: u64, value: [f64; 2]) -> Event {
        Event::new(source, 7, 1_000, kind, 42, count, value)
    }

    fn round_trip(record: &EventRecord) -> EventRecord {
        let line = serde_json::to_string(record).unwrap();
        serde_json::from_str(&line).unwrap_or_else(|e| panic!("{line}: {e}"))
    }

    #[test]
    fn every_kind_gets_named_fields_and_round_trips() {
        let cases = [
            (
                event(
                    ProcessId::Supervisor,
                    EventKind::ProcessExited,
                    9,
                    [1.0, 2.5],
                ),
                EventDetail::ProcessExited {
                    exit_code: None,
                    signal: Some(9),
                    ran_s: 2.5,
                },
            ),
            (
                event(
                    ProcessId::Supervisor,
                    EventKind::ProcessExited,
                    143,
                    [0.0, 1.0],
                ),
                EventDetail::ProcessExited {
                    exit_code: Some(143),
                    signal: None,
                    ran_s: 1.0,
                },
            ),
            (
                event(
                    ProcessId::Plant,
                    EventKind::SafeStopEntered,
                    41_000_000,
                    [0.0; 2],
                ),
                EventDetail::SafeStopEntered {
                    since_last_command_ns: 41_000_000,
                    plant_stopping: false,
                    bus_fault: false,
                },
            ),
            (
                event(ProcessId::Plant, EventKind::FaultInjected, 2, [50.0, 2e6]),
                EventDetail::FaultInjected {
                    fault_index: None,
                    at_s: None,
                    request: Some("Delay".into()),
                    ticks: Some(50),
                    delay_ns: Some(2_000_000),
                    corruption: None,
                },
            ),
            (
                event(
                    ProcessId::FaultInjector,
                    EventKind::FaultInjected,
                    3,
                    [1.5, 0.0],
                ),
                EventDetail::FaultInjected {
                    fault_index: Some(3),
                    at_s: Some(1.5),
                    request: None,
                    ticks: None,
                    delay_ns: None,
                    corruption: None,
                },
            ),
            (
                event(
                    ProcessId::Supervisor,
                    EventKind::LastPublished,
                    77,
                    [12.0, 1.0],
                ),
                EventDetail::LastPublished {
                    publisher: 77,
                    last_seq: 12,
                    topic: "sensor".into(),
                },
            ),
            (
                event(
                    ProcessId::Controller,
                    EventKind::SensorRecovered,
                    0,
                    [0.0; 2],
                ),
                EventDetail::SensorRecovered,
            ),
            (
                event(ProcessId::Logger, EventKind::DumpRequested, 5, [0.0; 2]),
                EventDetail::DumpRequested,
            ),
            (
                event(
                    ProcessId::Controller,
                    EventKind::ParameterChanged,
                    1,
                    [1.0, 1.5],
                ),
                EventDetail::ParameterChanged {
                    key: "k_x".into(),
                    old: 1.0,
                    new: 1.5,
                    laws: None,
                },
            ),
            (
                event(
                    ProcessId::Controller,
                    EventKind::ParameterChanged,
                    0,
                    [0.0, 1.0],
                ),
                EventDetail::ParameterChanged {
                    key: "law".into(),
                    old: 0.0,
                    new: 1.0,
                    laws: Some(["asmc".into(), "smc".into()]),
                },
            ),
            (
                event(
                    ProcessId::Controller,
                    EventKind::FallbackEngaged,
                    0,
                    [2.0, 400.0],
                ),
                EventDetail::FallbackEngaged {
                    from: "asmc".into(),
                    bound: "voltage".into(),
                    value: 400.0,
                },
            ),
            (
                event(
                    ProcessId::Bridge,
                    EventKind::NetworkRequestRefused,
                    2,
                    [1.0, 0.0],
                ),
                EventDetail::NetworkRequestRefused {
                    request: "set".into(),
                    reason: "unauthenticated".into(),
                    user_line: None,
                },
            ),
            (
                event(
                    ProcessId::Bridge,
                    EventKind::NetworkRequestRefused,
                    1,
                    [3.0, 2.0],
                ),
                EventDetail::NetworkRequestRefused {
                    request: "rearm".into(),
                    reason: "not_an_operator".into(),
                    user_line: Some(2),
                },
            ),
            (
                event(
                    ProcessId::Bridge,
                    EventKind::NetworkRequestTaken,
                    2,
                    [1.0, 1.0],
                ),
                EventDetail::NetworkRequestTaken {
                    request: "set".into(),
                    done: true,
                    user_line: Some(1),
                },
            ),
            (
                event(
                    ProcessId::Bridge,
                    EventKind::NetworkLoginRefused,
                    1,
                    [0.0, 0.0],
                ),
                EventDetail::NetworkLoginRefused {
                    reason: "wrong_password".into(),
                    peer: None,
                },
            ),
            (
                event(
                    ProcessId::Bridge,
                    EventKind::NetworkLoginRefused,
                    2,
                    [
                        wmr_shared_types::pack_ipv4_endpoint("127.0.0.1:40522".parse().unwrap()),
                        0.0,
                    ],
                ),
                EventDetail::NetworkLoginRefused {
                    reason: "unknown_user".into(),
                    peer: Some("127.0.0.1:40522".into()),
                },
            ),
            (
                event(
                    ProcessId::Bridge,
                    EventKind::NetworkWriteDenied,
                    5,
                    [3.0, 1.0],
                ),
                EventDetail::NetworkWriteDenied {
                    write: "liveliness_token".into(),
                    user_line: Some(3),
                    own_robot: true,
                },
            ),
            (
                event(ProcessId::Plant, EventKind::PublishFailed, 7, [1.0, 3.0]),
                EventDetail::PublishFailed {
                    topic: "sensor".into(),
                    total: 7,
                    since_previous: 3,
                },
            ),
            (
                event(
                    ProcessId::Monitor,
                    EventKind::MonitorRequestTaken,
                    0,
                    [
                        1000.0,
                        wmr_shared_types::pack_ipv4_endpoint("127.0.0.1:5000".parse().unwrap()),
                    ],
                ),
                EventDetail::MonitorRequestTaken {
                    key: wmr_controller::parameters::SETTABLE[0].into(),
                    uid: Some(1000),
                    client: Some("127.0.0.1:5000".into()),
                },
            ),
            (
                event(
                    ProcessId::Plant,
                    EventKind::BusFault,
                    4,
                    [1.0, 256.0 + 128.0],
                ),
                EventDetail::BusFault {
                    device: "roboclaw 0x80".into(),
                    fault: "timeout".into(),
                    code: None,
                    reason: None,
                    total: 4,
                },
            ),
            (
                event(
                    ProcessId::Plant,
                    EventKind::BusFault,
                    5,
                    [3.0 + 8.0 * 32.0, 513.0],
                ),
                EventDetail::BusFault {
                    device: "dynamixel id 1".into(),
                    fault: "device_error".into(),
                    code: Some(32),
                    reason: Some("overload error (Hardware Error Status 0x20)".into()),
                    total: 5,
                },
            ),
            (
                event(
                    ProcessId::Plant,
                    EventKind::EnvelopeExceeded,
                    2,
                    [25.0, 20.6],
                ),
                EventDetail::EnvelopeExceeded {
                    limit: "max_wheel_speed_rad_s".into(),
                    value: 25.0,
                    bound: 20.6,
                },
            ),
            (
                event(
                    ProcessId::Logger,
                    EventKind::RecordingSplit,
                    3,
                    [2.5e8, 600.0],
                ),
                EventDetail::RecordingSplit {
                    file: "run.3.mcap".into(),
                    closed_bytes: 250_000_000,
                    closed_s: 600.0,
                },
            ),
            (
                event(
                    ProcessId::Logger,
                    EventKind::RecordingRemoved,
                    0,
                    [2.5e8, 4e9],
                ),
                EventDetail::RecordingRemoved {
                    file: "run.mcap".into(),
                    bytes: 250_000_000,
                    budget_bytes: 4_000_000_000,
                },
            ),
            (
                event(ProcessId::Plant, EventKind::Overrun, 2, [3e6, 1.0]),
                EventDetail::Overrun {
                    iterations: 2,
                    max_work_ns: 3_000_000,
                    at_start: true,
                },
            ),
        ];
        for (event, detail) in cases {
            let record = EventRecord::of(&event.about(ProcessId::Controller));
            assert_eq!(record.detail, detail);
            assert_eq!(record.subject.as_deref(), Some("controller"));
            assert_eq!(round_trip(&record), record);
        }
        let unknown = Event {
            kind: 999,
            ..event(ProcessId::Plant, EventKind::Overrun, 1, [2.0, 3.0])
        };
        let record = EventRecord::of(&unknown);
        assert_eq!(record.kind(), "Unknown");
        assert_eq!(round_trip(&record), record);
    }

    #[test]
    fn a_start_up_overrun_is_no_fault_and_a_later_one_is() {
        let overrun = |at_start| EventDetail::Overrun {
            iterations: 1,
            max_work_ns: 2_000_000,
            at_start,
        };
        assert!(!overrun(true).is_fault());
        assert!(overrun(false).is_fault());
    }

    #[test]
    fn a_line_names_its_kind_and_fields() {
        let record = EventRecord::of(&event(
            ProcessId::Controller,
            EventKind::LateWakeup,
            37_000_000,
            [0.0; 2],
        ));
        let line = serde_json::to_value(&record).unwrap();
        assert_eq!(line["kind"], "LateWakeup");
        assert_eq!(line["late_ns"], 37_000_000);
        assert_eq!(line["source"], "controller");
        assert!(line.get("subject").is_none());
        assert!(record.is("controller", "LateWakeup"));
    }

    #[test]
    fn undefined_figures_are_null_in_the_file_and_nan_in_memory() {
        #[derive(Serialize, Deserialize)]
        struct Figures {
            #[serde(with = "nan_as_null")]
            iae: [f64; 2],
        }
        let text = serde_json::to_string(&Figures {
            iae: [f64::NAN, 1.5],
        })
        .unwrap();
        assert_eq!(text, r#"{"iae":[null,1.5]}"#);
        let back: Figures = serde_json::from_str(&text).unwrap();
        assert!(back.iae[0].is_nan() && back.iae[1] == 1.5);
        assert!(serde_json::from_str::<Figures>(r#"{"iae":[1.0]}"#).is_err());
    }
}
