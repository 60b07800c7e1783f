//! The logger's writer thread: every file of the run directory, written off the draining loop,
//! and the sample accounting, kept where the files are written so that the two always agree.
//!
//! **Checkpoints.** Every [`CHECKPOINT_INTERVAL`] (and at the end) the writer flushes its files and
//! then replaces `logger-ledger.json` (write to a temporary file, rename): the byte length of each
//! file, the per-topic sequence accounting and the running totals of the summary. A logger started
//! with `--resume` (the supervisor restarts a dead logger so) truncates each file to the length the
//! ledger recorded (dropping a half-written last line), appends to them, and continues the
//! accounting: the samples the dead logger received after its last checkpoint, and the ones
//! published while no logger ran, appear as sequence gaps, so `published = logged + lost` holds
//! exactly over the whole run.

use std::cell::{Cell, RefCell};
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::{Duration, Instant};

use anyhow::Context;
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use hdrhistogram::serialization::{Deserializer, V2DeflateSerializer};
use serde::{Deserialize, Serialize};
use wmr_config::LoggerMode;
use wmr_rundir::mcap_log::{
    HistogramInterval, RunMetadata, RunRecorder, segment_file_name, segments_in,
};

use crate::blackbox::BlackBox;
use wmr_rundir::records::{
    BlackboxDump, CanaryCpuSummary, CanarySummary, EVENTS_FILE, EnvelopeStop, EventDetail,
    EventRecord, MissCounts, RunSummary, SUMMARY_FILE,
};
pub use wmr_rundir::records::{LogWriteFailure, TopicCounts};
use wmr_runtime::ProcessSetup;
use wmr_runtime::histogram::{HistogramSummary, LatencyHistogram};
use wmr_shared_types::record::{
    TRAJECTORY_HEADER, TrajectoryRow, step_lost_tracking, tracking_verdict, verdict_has_figures,
    within_tracking_bound,
};
use wmr_shared_types::{
    AccountedTopic, ActuatorCommand, CANARY_LATE_NS, CanaryBatch, ControllerTelemetry, Event,
    EventKind, HISTOGRAM_NAMES, HistogramSnapshot, LATE_WAKEUP_EVENT_NS, MissCause, ProcessId,
    RunStatus, SensorSample, controller_flags, publisher_key, sensor_flags,
};

/// How often the writer flushes and checkpoints.
pub const CHECKPOINT_INTERVAL: Duration = Duration::from_millis(200);

const TRAJECTORY: &str = "trajectory.csv";
const EVENTS: &str = EVENTS_FILE;
const HISTOGRAMS: &str = "histograms.hlog";
const LEDGER: &str = "logger-ledger.json";

/// Sequence accounting of one topic from one source. A restarted publisher is a new publisher
/// (another iceoryx2 publisher id) whose sequence starts over; a sample of the current publisher
/// that does not advance its sequence is a duplicate (history delivered again to a restarted
/// logger) and is not logged twice. The supervisor's account of a dead publisher's last sequence
/// number ([`SeqTracker::announce_end`]) makes what this logger never received (because it was
/// down too) count as lost, so that `published = logged + lost` holds whatever was killed.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SeqTracker {
    /// The current publisher's iceoryx2 id.
    publisher: Option<u128>,
    last_seq: u64,
    /// The last sequence number the supervisor says the current publisher sent.
    #[serde(default)]
    announced: u64,
    counts: TopicCounts,
    /// Replaced publishers, `(publisher_key, last sequence accounted)`, newest first.
    #[serde(default)]
    ended: [Option<(u64, u64)>; ENDED_PUBLISHERS],
}

/// Replaced publishers a tracker remembers (for late announcements and late samples).
const ENDED_PUBLISHERS: usize = 8;

impl SeqTracker {
    /// Accounts for one sample; `false` for a duplicate, which must not be recorded (or a late
    /// sample of a publisher already replaced and accounted for).
    pub fn see(&mut self, publisher: u128, seq: u64) -> bool {
        if self.publisher != Some(publisher) {
            if self.ended_slot(publisher_key(publisher)).is_some() {
                return false;
            }
            if let Some(old) = self.publisher {
                let last = self.last_seq.max(self.announced);
                self.counts.lost += last - self.last_seq;
                self.counts.published_before_restarts += last;
                self.remember_ended(publisher_key(old), last);
            }
            self.last_seq = 0;
            self.announced = 0;
            self.publisher = Some(publisher);
        }
        if seq <= self.last_seq {
            return false;
        }
        self.counts.lost += seq - self.last_seq - 1;
        self.counts.logged += 1;
        self.last_seq = seq;
        true
    }

    /// The sample just accepted by [`SeqTracker::see`] could not be recorded: count it lost.
    pub fn unlog_last(&mut self) {
        self.counts.logged -= 1;
        self.counts.lost += 1;
    }

    /// The supervisor's account: the publisher with key `key` (see [`publisher_key`]) is dead
    /// and its last sample had sequence number `last`. Idempotent.
    pub fn announce_end(&mut self, key: u64, last: u64) {
        if self.publisher.map(publisher_key) == Some(key) {
            self.announced = self.announced.max(last);
            return;
        }
        let accounted = match self.ended_slot(key) {
            Some(index) => self.ended[index].map_or(0, |(_, seen)| seen),
            None => {
                // A publisher this logger never received a sample of.
                self.remember_ended(key, 0);
                0
            }
        };
        if last > accounted {
            self.counts.lost += last - accounted;
            self.counts.published_before_restarts += last - accounted;
            if let Some(index) = self.ended_slot(key) {
                self.ended[index] = Some((key, last));
            }
        }
    }

    fn ended_slot(&self, key: u64) -> Option<usize> {
        self.ended
            .iter()
            .position(|slot| slot.is_some_and(|(k, _)| k == key))
    }

    fn remember_ended(&mut self, key: u64, last: u64) {
        self.ended.rotate_right(1);
        self.ended[0] = Some((key, last));
    }

    /// The final counts; `announced` is the last sequence number the publisher said it sent.
    pub fn finish(&self, announced: Option<u64>) -> TopicCounts {
        let mut counts = self.counts;
        let last = self
            .last_seq
            .max(self.announced)
            .max(announced.unwrap_or(0));
        counts.lost += last - self.last_seq;
        counts.published = counts.published_before_restarts + last;
        counts
    }
}

/// What the drain loop hands to the writer (with the iceoryx2 publisher id of each sample).
/// Samples travel by value: boxing the telemetry would cost an allocation per sample.
#[derive(Debug)]
#[allow(clippy::large_enum_variant)]
pub enum Record {
    /// A sensor sample.
    Sensor(u128, SensorSample),
    /// A command.
    Command(u128, ActuatorCommand),
    /// A telemetry sample.
    Telemetry(u128, ControllerTelemetry),
    /// An event.
    Event(u128, Event),
    /// One interval of one histogram, from a loop process's stats thread.
    Histogram(u128, Box<HistogramSnapshot>),
    /// A batch of one canary's wake-ups.
    Canary(u128, CanaryBatch),
    /// The run is over.
    Finish {
        /// Last sequence numbers announced by the plant and the controller when they stopped.
        announced: [Option<u64>; 2],
        /// Records the channel could not take (the writer fell behind).
        dropped_by_channel: u64,
    },
}

/// Every sequence tracker.
#[derive(Debug, Default, Clone, Serialize, Deserialize)]
struct Trackers {
    sensor: SeqTracker,
    command: SeqTracker,
    telemetry: SeqTracker,
    /// Per source process (index: `ProcessId` raw value, 0 for unknown).
    events: [SeqTracker; SOURCES],
    /// Per source process.
    histograms: [SeqTracker; SOURCES],
    #[serde(default)]
    canary: SeqTracker,
}

/// Sources a topic's samples are tracked by: every `ProcessId` raw value, 0 for unknown ones
/// (one tracker per publisher: the controller's loop and its parameter thread are two sources).
const SOURCES: usize = 10;

fn source_index(raw: u32) -> usize {
    let index = raw as usize;
    if index < SOURCES { index } else { 0 }
}

/// Running totals behind `summary.json` (the histograms are rebuilt from `histograms.hlog`).
#[derive(Debug, Default, Clone, Serialize, Deserialize)]
struct Accumulated {
    /// Values clamped, per histogram, as the processes reported them.
    clamped: Vec<u64>,
    /// Values the processes could not queue for recording, per process.
    dropped_by_recorders: BTreeMap<String, u64>,
    iae: [f64; 2],
    steps: u64,
    /// Steps whose output was the control law's (not the safe output).
    #[serde(default)]
    tracked_steps: u64,
    /// The pose error of the last tracked step.
    final_pose_error: [f64; 3],
    /// The last step was the safe output for want of a usable measurement.
    #[serde(default)]
    ended_lost: bool,
    /// The position error of point C at the first step the law computed, m (`hypot(e_x, e_y)`).
    #[serde(default)]
    initial_position_error_m: Option<f64>,
    /// The position error of point C at the last step the law computed, m.
    #[serde(default)]
    last_position_error_m: f64,
    /// The last sensor sample said the plant is in the envelope's latched stop.
    #[serde(default)]
    ended_in_envelope_stop: bool,
    /// The envelope stops of the run (`EnvelopeExceeded`), the first [`MAX_ENVELOPE_STOPS`].
    #[serde(default)]
    envelope_stops: Vec<EnvelopeStop>,
    max_abs_voltage_v: f64,
    safe_output_ticks: u64,
    stale_output_steps: u64,
    /// Safe outputs for sensor samples refused for their header (no row: nothing in them is
    /// trustworthy, not even the tick).
    #[serde(default)]
    refused_input_steps: u64,
    plant_deadline_misses: u64,
    controller_deadline_misses: u64,
    plant_overruns: u64,
    controller_overruns: u64,
    missed_ticks: u64,
    allocations_per_cycle: BTreeMap<String, f64>,
    /// Samples that could not be published, per process and topic (`PublishFailed` events).
    #[serde(default)]
    publish_failures: BTreeMap<String, BTreeMap<String, u64>>,
    controller_stale_wakeups: u64,
    /// Plant tick of the last sensor sample recorded.
    #[serde(default)]
    last_tick: u64,
    /// The logger's verdicts on the loops' deadline misses (`DeadlineMiss` events), per loop.
    #[serde(default)]
    misses: BTreeMap<String, MissCounts>,
    /// The same for the misses that were `LateWakeup`s too.
    #[serde(default)]
    late_wakeups: BTreeMap<String, MissCounts>,
    /// The canaries' figures, per CPU.
    #[serde(default)]
    canaries: BTreeMap<u32, CanaryAccount>,
}

/// One canary's running figures.
#[derive(Debug, Default, Clone, Copy, Serialize, Deserialize)]
struct CanaryAccount {
    wakes: u64,
    late_wakes: u64,
    max_wakeup_latency_ns: u64,
    cpu_time_ns: u64,
    started_ns: u64,
    last_deadline_ns: u64,
}

impl CanaryAccount {
    fn add(&mut self, batch: &CanaryBatch) {
        for (deadline_ns, latency_ns) in batch.wakes() {
            self.wakes += 1;
            self.late_wakes += u64::from(latency_ns >= CANARY_LATE_NS);
            self.max_wakeup_latency_ns = self.max_wakeup_latency_ns.max(latency_ns);
            self.last_deadline_ns = self.last_deadline_ns.max(deadline_ns);
        }
        self.cpu_time_ns = self.cpu_time_ns.max(batch.cpu_time_ns);
        self.started_ns = batch.started_ns;
    }

    fn summary(&self) -> CanaryCpuSummary {
        let ran_ns = self.last_deadline_ns.saturating_sub(self.started_ns);
        CanaryCpuSummary {
            wakes: self.wakes,
            late_wakes: self.late_wakes,
            max_wakeup_latency_ns: self.max_wakeup_latency_ns,
            cpu_share: if ran_ns > 0 {
                self.cpu_time_ns as f64 / ran_ns as f64
            } else {
                0.0
            },
        }
    }
}

/// Byte lengths of the files at a checkpoint.
#[derive(Debug, Default, Clone, Copy, Serialize, Deserialize)]
struct FileLengths {
    trajectory: u64,
    events: u64,
    histograms: u64,
}

/// `logger-ledger.json`: the state a restarted logger continues from.
#[derive(Debug, Default, Clone, Serialize, Deserialize)]
struct Ledger {
    files: FileLengths,
    trackers: Trackers,
    acc: Accumulated,
    /// Times a logger resumed this run directory.
    resumes: u32,
    /// The recording file being written (its number, [`segment_file_name`]).
    #[serde(default)]
    segment: u32,
    /// Recording files removed for the disk budget (their numbers).
    #[serde(default)]
    removed_segments: Vec<u32>,
    /// The black box's dumps written so far.
    #[serde(default)]
    blackbox_dumps: Vec<BlackboxDump>,
    /// The black box's triggers not dumped so far.
    #[serde(default)]
    blackbox_faults_not_dumped: u64,
}

/// What the writer itself reports, for the drain loop to publish as an event (it comes back on
/// the events topic to every file).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WriterEvent {
    /// Its kind.
    pub kind: EventKind,
    /// Plant tick.
    pub tick: u64,
    /// As [`EventKind`] says.
    pub count: u64,
    /// As [`EventKind`] says.
    pub value: [f64; 2],
}

/// The hlog's sink: shared between the interval-log writer (which borrows it for its lifetime)
/// and the checkpoints (which flush it); it can swallow the header a resumed log must not repeat.
#[derive(Clone)]
struct HlogSink {
    file: Rc<RefCell<BufWriter<File>>>,
    discard: Rc<Cell<bool>>,
}

impl Write for HlogSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.discard.get() {
            return Ok(buf.len());
        }
        self.file.borrow_mut().write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.borrow_mut().flush()
    }
}

/// Owns the files; consumes records until the channel closes.
pub struct Writer {
    dir: PathBuf,
    period_s: f64,
    mode: &'static str,
    scenario: String,
    instance: String,
    /// `trajectory.csv` (`None`: off, `[logger] trajectory_csv`).
    csv: Option<csv::Writer<BufWriter<File>>>,
    events: BufWriter<File>,
    /// Moved into an [`HlogSink`] when the writer runs (on its own thread).
    hlog_file: Option<BufWriter<File>>,
    /// The hlog already has its header (a resumed run directory).
    hlog_has_header: bool,
    ledger: Ledger,
    histograms: Vec<LatencyHistogram>,
    /// The first write error: from then on nothing is written, and every record is counted lost.
    failure: Option<LogWriteFailure>,
    /// The recording file being written: `run.mcap`, then `run.N.mcap` after each split
    /// ([`Writer::split_if_due`]) or resume (an MCAP file cannot be appended to); in black-box
    /// mode it holds the events and histograms only.
    recorder: RunRecorder,
    /// Plant tick of the first sample in the recording file being written.
    segment_first_tick: Option<u64>,
    /// The newest plant tick recorded.
    newest_tick: u64,
    /// Plant ticks after which the recording file is split (`[logger] split_after_s`).
    split_after_ticks: u64,
    /// Bytes after which it is split (`[logger] split_after_bytes`).
    split_after_bytes: Option<u64>,
    /// The most bytes the recording files take (`[logger] disk_budget_bytes`).
    disk_budget_bytes: u64,
    /// The writer's own events, to the drain loop.
    announce: crossbeam_channel::Sender<WriterEvent>,
    /// A checkpoint is due now (a black-box dump was written: the ledger lists it at once).
    checkpoint_now: bool,
    /// The recording's metadata (a black-box dump's too).
    metadata: RunMetadata,
    /// `[logger] mode = "blackbox"`: the samples go here, not into the files.
    blackbox: Option<BlackBox>,
    /// Checkpoints since the recording was last flushed.
    checkpoints_since_flush: u32,
    /// The live figures of the `status` topic that the ledger does not keep (the newest flags,
    /// law, event), and the run's length.
    status: RunStatus,
}

/// A status is sent to the drain loop (for the `status` topic) about this often.
const STATUS_INTERVAL: Duration = Duration::from_secs(1);

/// The recording is flushed (its chunk closed) every this many checkpoints (1 s): chunks of about
/// a second compress well, and a logger killed loses at most that much of `run.mcap`.
const CHECKPOINTS_PER_MCAP_FLUSH: u32 = 5;

/// Space kept aside for `summary.json`: a file of this size, `summary.reserve`, deleted to make
/// room when the summary cannot be written otherwise (a full disk).
const SUMMARY_RESERVE_BYTES: usize = 64 << 10;
const SUMMARY_RESERVE: &str = "summary.reserve";

/// Opens `name` for appending after truncating it to `length` (a resumed file), or creates it.
fn open(dir: &Path, name: &str, resume_length: Option<u64>) -> anyhow::Result<BufWriter<File>> {
    let path = dir.join(name);
    let file = match resume_length {
        Some(length) => {
            let file = OpenOptions::new()
                .append(true)
                .open(&path)
                .with_context(|| format!("opening {} to resume", path.display()))?;
            file.set_len(length)
                .with_context(|| format!("truncating {} to its checkpoint", path.display()))?;
            file
        }
        // Never through a link planted in the run directory, never onto a file left there.
        None => wmr_rundir::private_dir::create_new(&path)
            .with_context(|| format!("creating {}", path.display()))?,
    };
    Ok(BufWriter::new(file))
}

/// Whether `event` is the echo of one the writer recorded itself ([`Writer::say`]).
fn is_own_event(event: &Event) -> bool {
    event.header.source == ProcessId::Logger as u32
        && (event.kind == EventKind::RecordingSplit as u32
            || event.kind == EventKind::RecordingRemoved as u32)
}

/// The metadata of the recording file number `segment`: the run's, with its number.
fn segment_metadata(metadata: &RunMetadata, segment: u32) -> RunMetadata {
    let mut metadata = metadata.clone();
    metadata
        .extra
        .insert("segment".to_owned(), segment.to_string());
    metadata
}

/// Re-reads the intervals of a resumed `histograms.hlog` into running totals.
fn read_histograms(path: &Path) -> anyhow::Result<Vec<LatencyHistogram>> {
    let mut totals: Vec<LatencyHistogram> = HISTOGRAM_NAMES
        .iter()
        .map(|_| LatencyHistogram::new())
        .collect();
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    for interval in wmr_runtime::hlog::read_intervals(&bytes) {
        if let Some(index) = HISTOGRAM_NAMES.iter().position(|n| *n == interval.tag) {
            totals[index].add_interval(&interval.histogram);
        }
    }
    Ok(totals)
}

impl Writer {
    /// Creates the run directory and its files; with `resume`, continues the files and the
    /// accounting of a previous logger of this run directory (from its ledger).
    pub fn create(
        setup: &ProcessSetup,
        resume: bool,
        announce: crossbeam_channel::Sender<WriterEvent>,
    ) -> anyhow::Result<Self> {
        let dir = setup.run_dir.clone();
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("creating run directory {}", dir.display()))?;
        let ledger = if resume {
            match std::fs::read_to_string(dir.join(LEDGER)) {
                Ok(text) => Some(
                    serde_json::from_str::<Ledger>(&text)
                        .with_context(|| format!("parsing {}", dir.join(LEDGER).display()))?,
                ),
                Err(e) => {
                    tracing::warn!(
                        "--resume: no ledger in {} ({e}): starting the files afresh",
                        dir.display()
                    );
                    None
                }
            }
        } else {
            None
        };
        let resumed = ledger.is_some();
        let mut ledger = ledger.unwrap_or_default();
        let lengths = resumed.then_some(ledger.files);
        let logger = &setup.scenario.logger;
        let csv = if logger.writes_trajectory_csv(setup.ticks.is_some()) {
            Some(
                csv::WriterBuilder::new()
                    .has_headers(!resumed)
                    .from_writer(open(&dir, TRAJECTORY, lengths.map(|l| l.trajectory))?),
            )
        } else {
            None
        };
        let events = open(&dir, EVENTS, lengths.map(|l| l.events))?;
        let hlog_file = open(&dir, HISTOGRAMS, lengths.map(|l| l.histograms))?;
        let histograms = if resumed {
            ledger.resumes += 1;
            tracing::info!(
                resumes = ledger.resumes,
                "resuming the run directory {}",
                dir.display()
            );
            read_histograms(&dir.join(HISTOGRAMS))?
        } else {
            HISTOGRAM_NAMES
                .iter()
                .map(|_| LatencyHistogram::new())
                .collect()
        };
        if ledger.acc.clamped.len() != HISTOGRAM_NAMES.len() {
            ledger.acc.clamped = vec![0; HISTOGRAM_NAMES.len()];
        }
        // Room for summary.json should the disk fill up during the run.
        let reserve = dir.join(SUMMARY_RESERVE);
        if !reserve.exists() {
            wmr_rundir::private_dir::replace_file(&reserve, &vec![b' '; SUMMARY_RESERVE_BYTES])
                .with_context(|| format!("creating {}", reserve.display()))?;
        }
        if resumed {
            // After every file on disk: the dead logger may have split after its last
            // checkpoint, and nothing recorded is ever written over.
            let newest = segments_in(&dir)?.last().map_or(0, |(n, _)| *n);
            ledger.segment = ledger.segment.max(newest) + 1;
        }
        let metadata = RunMetadata {
            scenario_toml: setup.scenario.to_toml_string()?,
            program_version: format!("wmr-rt {}", env!("CARGO_PKG_VERSION")),
            mode: setup.mode.name().to_owned(),
            machine_json: serde_json::to_string(&wmr_rundir::machine::MachineInfo::probe())
                .unwrap_or_default(),
            period_s: setup.scenario.timing.period_s,
            extra: BTreeMap::from([(
                "logger_mode".to_owned(),
                setup.scenario.logger.mode.name().to_owned(),
            )]),
            reference: wmr_rundir::mcap_log::RecordedReference::of(&setup.scenario.reference),
        };
        let recorder = RunRecorder::create_file(
            &dir.join(segment_file_name(ledger.segment)),
            &segment_metadata(&metadata, ledger.segment),
        )?;
        let mut blackbox = (logger.mode == LoggerMode::Blackbox)
            .then(|| BlackBox::new(logger, setup.scenario.timing.period_s));
        if let Some(blackbox) = &mut blackbox
            && resumed
        {
            blackbox.resume(
                &dir,
                std::mem::take(&mut ledger.blackbox_dumps),
                ledger.blackbox_faults_not_dumped,
            );
        }
        let mut csv = csv;
        if let Some(csv) = &mut csv
            && blackbox.is_some()
            && !resumed
        {
            // No rows in black-box mode: the header alone, so that readers see the columns.
            csv.write_record(TRAJECTORY_HEADER)
                .context("writing trajectory.csv")?;
        }
        let period_s = setup.scenario.timing.period_s;
        Ok(Self {
            recorder,
            metadata,
            blackbox,
            segment_first_tick: None,
            newest_tick: 0,
            split_after_ticks: ((logger.split_after_s / period_s).round() as u64).max(1),
            split_after_bytes: logger.split_after_bytes,
            disk_budget_bytes: logger
                .disk_budget(wmr_rundir::disk::space_of(&dir).map(|space| space.total)),
            announce,
            checkpoint_now: false,
            checkpoints_since_flush: 0,
            status: RunStatus {
                duration_s: setup
                    .ticks
                    .map_or(0.0, |t| t as f64 * setup.scenario.timing.period_s),
                ..RunStatus::default()
            },
            csv,
            events,
            hlog_file: Some(hlog_file),
            hlog_has_header: resumed,
            dir,
            period_s: setup.scenario.timing.period_s,
            mode: setup.mode.name(),
            scenario: setup.scenario.name.clone(),
            instance: setup.instance.name().to_owned(),
            ledger,
            histograms,
            failure: None,
        })
    }

    /// Enters the failed mode on the first write error: says so at once (a log line here, the
    /// `LogWriteFailed` event through `notify`), and writes nothing more.
    fn fail(&mut self, error: anyhow::Error, notify: &crossbeam_channel::Sender<LogWriteFailure>) {
        if self.failure.is_some() {
            return;
        }
        let os_error = error.chain().find_map(|cause| {
            if let Some(io) = cause.downcast_ref::<std::io::Error>() {
                return io.raw_os_error();
            }
            match cause.downcast_ref::<csv::Error>().map(csv::Error::kind) {
                Some(csv::ErrorKind::Io(io)) => io.raw_os_error(),
                _ => None,
            }
        });
        let failure = LogWriteFailure {
            error: format!("{error:#}"),
            os_error,
            since_plant_time_s: self.ledger.acc.last_tick as f64 * self.period_s,
            unwritten: BTreeMap::new(),
        };
        tracing::error!(
            "cannot write the run's files in {} ({}); from plant time {:.3} s on nothing more is \
             recorded, every sample is counted lost, and summary.json says so",
            self.dir.display(),
            failure.error,
            failure.since_plant_time_s
        );
        let _ = notify.try_send(failure.clone());
        self.failure = Some(failure);
    }

    /// Consumes records until the channel closes, then writes `summary.json`.
    /// Consumes records until the channel closes, then writes `summary.json`. A write error does
    /// not stop it: it is reported through `notify` at once and in the summary, and the records
    /// after it are counted lost. Returns the failure, if there was one.
    pub fn run(
        mut self,
        rx: crossbeam_channel::Receiver<Record>,
        notify: crossbeam_channel::Sender<LogWriteFailure>,
        status: crossbeam_channel::Sender<RunStatus>,
    ) -> anyhow::Result<Option<LogWriteFailure>> {
        let hlog_file = self.hlog_file.take().context("the writer runs only once")?;
        let hlog_sink = HlogSink {
            file: Rc::new(RefCell::new(hlog_file)),
            discard: Rc::new(Cell::new(self.hlog_has_header)),
        };
        let mut sink = hlog_sink.clone();
        let mut serializer = V2DeflateSerializer::new();
        // A resumed log already has its header: the builder's header goes nowhere.
        let mut hlog = IntervalLogWriterBuilder::new()
            .add_comment(
                "wmr-rt latency histograms, values in ns, one interval per second of plant time",
            )
            .begin_log_with(&mut sink, &mut serializer)
            .context("starting histograms.hlog")?;
        hlog_sink.discard.set(false);
        let mut deserializer = Deserializer::new();
        let mut finish = None;
        let mut last_checkpoint = Instant::now();
        let mut last_status = Instant::now();
        loop {
            let record = match rx.recv_timeout(CHECKPOINT_INTERVAL) {
                Ok(record) => Some(record),
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => None,
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
            };
            match record {
                None => {}
                Some(Record::Histogram(publisher, snapshot)) => {
                    let source = source_index(snapshot.header.source);
                    if !self.ledger.trackers.histograms[source].see(publisher, snapshot.header.seq)
                    {
                        continue;
                    }
                    if lost_after_failure(
                        &mut self.failure,
                        &mut self.ledger.trackers.histograms[source],
                        "histograms",
                    ) {
                        continue;
                    }
                    let index = snapshot.histogram as usize;
                    let Some((recorded, interval)) =
                        HistogramInterval::of_snapshot(&snapshot, &mut deserializer)
                    else {
                        tracing::warn!(index, "unreadable histogram snapshot skipped");
                        continue;
                    };
                    self.histograms[index].add_interval(&interval);
                    let acc = &mut self.ledger.acc;
                    acc.clamped[index] = acc.clamped[index].max(snapshot.clamped_total);
                    let source = match ProcessId::from_raw(snapshot.header.source) {
                        Some(ProcessId::Plant) => "plant",
                        Some(ProcessId::Controller) => "controller",
                        _ => "other",
                    };
                    let dropped = acc
                        .dropped_by_recorders
                        .entry(source.to_owned())
                        .or_insert(0);
                    *dropped = (*dropped).max(snapshot.dropped_total);
                    self.recorder.histogram(&recorded);
                    if let Some(blackbox) = &mut self.blackbox {
                        blackbox.histogram(&recorded);
                    }
                    if let Err(e) = hlog.write_histogram(
                        &interval,
                        Duration::from_nanos(snapshot.interval_start_ns),
                        Duration::from_nanos(snapshot.interval_length_ns),
                        Tag::new(&recorded.name),
                    ) {
                        self.fail(anyhow::anyhow!("writing histograms.hlog: {e:?}"), &notify);
                    }
                }
                Some(Record::Finish {
                    announced,
                    dropped_by_channel,
                }) => finish = Some((announced, dropped_by_channel)),
                Some(other) => {
                    if let Err(e) = self.record(other) {
                        self.fail(e, &notify);
                    }
                }
            }
            if self.failure.is_none()
                && (self.checkpoint_now || last_checkpoint.elapsed() >= CHECKPOINT_INTERVAL)
            {
                self.checkpoint_now = false;
                if let Err(e) = self
                    .split_if_due()
                    .and_then(|()| self.checkpoint(&hlog_sink))
                {
                    self.fail(e, &notify);
                }
                last_checkpoint = Instant::now();
            }
            if last_status.elapsed() >= STATUS_INTERVAL {
                // The drain loop publishes it; a full slot drops this one (the next follows).
                let _ = status.try_send(self.status());
                last_status = Instant::now();
            }
        }
        drop(hlog);
        if self.failure.is_none()
            && let Err(e) = self.checkpoint(&hlog_sink)
        {
            self.fail(e, &notify);
        }
        if self.failure.is_none()
            && let Err(e) = self.recorder.finish()
        {
            self.fail(e.into(), &notify);
        }
        // Dumps still collecting their seconds after the fault when the run ended: what there
        // is.
        while self.failure.is_none()
            && let Some(blackbox) = &mut self.blackbox
            && blackbox.queued() > 0
        {
            if let Err(e) = blackbox.write_dump(&self.dir, &self.metadata) {
                self.fail(e, &notify);
            }
        }
        let (announced, dropped) = finish.unwrap_or(([None; 2], 0));
        self.write_summary(announced, dropped)?;
        Ok(self.failure)
    }

    /// One sensor, command, telemetry or event record.
    fn record(&mut self, record: Record) -> anyhow::Result<()> {
        let trackers = &mut self.ledger.trackers;
        let acc = &mut self.ledger.acc;
        match record {
            Record::Sensor(publisher, sample) => {
                if trackers.sensor.see(publisher, sample.header.seq) {
                    if lost_after_failure(&mut self.failure, &mut trackers.sensor, "sensor") {
                        return Ok(());
                    }
                    acc.last_tick = sample.tick;
                    self.newest_tick = self.newest_tick.max(sample.tick);
                    self.segment_first_tick.get_or_insert(sample.tick);
                    acc.ended_in_envelope_stop = sample.flags & sensor_flags::ENVELOPE_STOP != 0;
                    self.status.plant_time_s = sample.tick as f64 * self.period_s;
                    self.status.plant_flags = sample.flags;
                    acc.plant_deadline_misses = sample.timing.deadline_misses_total;
                    acc.plant_overruns = sample.timing.overruns_total;
                    acc.missed_ticks = sample.missed_ticks_total;
                    match &mut self.blackbox {
                        Some(blackbox) => {
                            blackbox.sensor(&sample);
                            while blackbox.due() {
                                blackbox.write_dump(&self.dir, &self.metadata)?;
                                self.checkpoint_now = true;
                            }
                        }
                        None => self.recorder.sensor(&sample),
                    }
                }
            }
            Record::Command(publisher, command) => {
                if trackers.command.see(publisher, command.header.seq)
                    && !lost_after_failure(&mut self.failure, &mut trackers.command, "command")
                {
                    match &mut self.blackbox {
                        Some(blackbox) => blackbox.command(&command),
                        None => self.recorder.command(&command),
                    }
                }
            }
            Record::Telemetry(publisher, t) => {
                if !trackers.telemetry.see(publisher, t.header.seq) {
                    return Ok(());
                }
                if lost_after_failure(&mut self.failure, &mut trackers.telemetry, "telemetry") {
                    return Ok(());
                }
                self.status.controller_mode = t.mode;
                self.status.law = t.state.parameters.values[0] as u32;
                self.status.parameters_generation = t.state.parameters.generation;
                // Every record as received, the safe outputs below included.
                match &mut self.blackbox {
                    Some(blackbox) => blackbox.telemetry(&t),
                    None => self.recorder.telemetry(&t),
                }
                if !TrajectoryRow::is_step(&t) {
                    // A safe output sent for want of any sample (no measurement), or for a
                    // garbage sample (its tick and values mean nothing): no row.
                    if t.mode & controller_flags::SENSOR_STALE != 0 {
                        acc.stale_output_steps += 1;
                    } else {
                        acc.refused_input_steps += 1;
                    }
                    acc.safe_output_ticks += 1;
                    return Ok(());
                }
                record_controller(acc, &t, self.period_s);
                if self.blackbox.is_none()
                    && let Some(csv) = &mut self.csv
                {
                    csv.serialize(TrajectoryRow::from_telemetry(&t, self.period_s))
                        .context("writing trajectory.csv")?;
                }
            }
            Record::Event(publisher, event) => {
                let source = source_index(event.header.source);
                if !trackers.events[source].see(publisher, event.header.seq) || is_own_event(&event)
                {
                    return Ok(());
                }
                if event.kind == EventKind::LastPublished as u32 {
                    let (key, last) = (event.count, event.value[0] as u64);
                    let of = source_index(event.subject);
                    match AccountedTopic::from_raw(event.value[1] as u32) {
                        Some(AccountedTopic::Sensor) => trackers.sensor.announce_end(key, last),
                        Some(AccountedTopic::Command) => trackers.command.announce_end(key, last),
                        Some(AccountedTopic::Telemetry) => {
                            trackers.telemetry.announce_end(key, last);
                        }
                        Some(AccountedTopic::Events) => trackers.events[of].announce_end(key, last),
                        Some(AccountedTopic::Histograms) => {
                            trackers.histograms[of].announce_end(key, last);
                        }
                        Some(AccountedTopic::Canary) => trackers.canary.announce_end(key, last),
                        None => {}
                    }
                }
                if event.kind == EventKind::EnvelopeExceeded as u32
                    && acc.envelope_stops.len() < MAX_ENVELOPE_STOPS
                    && let EventDetail::EnvelopeExceeded {
                        limit,
                        value,
                        bound,
                    } = EventRecord::of(&event).detail
                {
                    acc.envelope_stops.push(EnvelopeStop {
                        limit,
                        value,
                        bound,
                        plant_time_s: event.tick as f64 * self.period_s,
                    });
                }
                if event.kind == EventKind::PublishFailed as u32 {
                    acc.publish_failed(&event);
                }
                if event.kind == EventKind::DeadlineMiss as u32
                    && let Some(cause) = MissCause::from_raw(event.value[1] as u32)
                {
                    let of = ProcessId::name_of_raw(event.subject).to_owned();
                    if event.count >= LATE_WAKEUP_EVENT_NS {
                        acc.late_wakeups.entry(of.clone()).or_default().count(cause);
                    }
                    acc.misses.entry(of).or_default().count(cause);
                }
                self.status.last_event_kind = event.kind;
                self.status.last_event_tick = event.tick;
                if event.kind == EventKind::MonitorUnavailable as u32 {
                    self.status.services_down |= wmr_shared_types::service_flags::MONITOR;
                }
                if event.kind == EventKind::ProcessRestarted as u32 {
                    self.status.restarts += 1;
                }
                if event.kind == EventKind::ProcessStopping as u32 {
                    match ProcessId::from_raw(event.header.source) {
                        Some(ProcessId::Plant) => {
                            acc.allocations_per_cycle
                                .insert("plant".to_owned(), event.value[0]);
                        }
                        Some(ProcessId::Controller) => {
                            acc.allocations_per_cycle
                                .insert("controller".to_owned(), event.value[0]);
                            acc.controller_stale_wakeups = event.value[1] as u64;
                        }
                        _ => {}
                    }
                }
                if lost_after_failure(&mut self.failure, &mut trackers.events[source], "events") {
                    return Ok(());
                }
                self.write_event(&event)?;
            }
            Record::Canary(publisher, batch) => {
                if trackers.canary.see(publisher, batch.header.seq)
                    && !lost_after_failure(&mut self.failure, &mut trackers.canary, "canary")
                {
                    acc.canaries.entry(batch.cpu).or_default().add(&batch);
                }
            }
            Record::Histogram(..) | Record::Finish { .. } => {}
        }
        Ok(())
    }

    /// The run's figures so far, for the `status` topic.
    fn status(&self) -> RunStatus {
        let (acc, trackers) = (&self.ledger.acc, &self.ledger.trackers);
        let misses = |process: &str| {
            acc.misses
                .get(process)
                .map_or([0; 3], |m| [m.own, m.outside, m.unattributed])
        };
        let lost = |trackers: &[SeqTracker]| trackers.iter().map(|t| t.counts.lost).sum();
        RunStatus {
            iae: acc.iae,
            deadline_misses: [misses("plant"), misses("controller")],
            lost: [
                trackers.sensor.counts.lost,
                trackers.command.counts.lost,
                trackers.telemetry.counts.lost,
                lost(&trackers.events),
                lost(&trackers.histograms),
                trackers.canary.counts.lost,
            ],
            ..self.status
        }
    }

    fn write_event(&mut self, event: &Event) -> anyhow::Result<()> {
        let record = EventRecord::of(event);
        let line = serde_json::to_string(&record).context("encoding an event")?;
        self.recorder.event(&record);
        if let Some(blackbox) = &mut self.blackbox {
            blackbox.event(&record);
        }
        writeln!(self.events, "{line}").context("writing events.jsonl")
    }

    /// Flushes every file, then records their lengths and the accounting in the ledger.
    fn checkpoint(&mut self, hlog: &HlogSink) -> anyhow::Result<()> {
        self.checkpoints_since_flush += 1;
        if self.checkpoints_since_flush >= CHECKPOINTS_PER_MCAP_FLUSH {
            self.checkpoints_since_flush = 0;
            self.recorder.flush()?;
        }
        if let Some(csv) = &mut self.csv {
            csv.flush().context("writing trajectory.csv")?;
        }
        self.events.flush().context("writing events.jsonl")?;
        hlog.file
            .borrow_mut()
            .flush()
            .context("writing histograms.hlog")?;
        let length = |name: &str| -> anyhow::Result<u64> {
            let path = self.dir.join(name);
            Ok(std::fs::metadata(&path)
                .with_context(|| format!("reading the length of {}", path.display()))?
                .len())
        };
        if let Some(blackbox) = &self.blackbox {
            self.ledger.blackbox_dumps.clone_from(&blackbox.dumps);
            self.ledger.blackbox_faults_not_dumped = blackbox.faults_not_dumped;
        }
        self.ledger.files = FileLengths {
            trajectory: if self.csv.is_some() {
                length(TRAJECTORY)?
            } else {
                0
            },
            events: length(EVENTS)?,
            histograms: length(HISTOGRAMS)?,
        };
        let text = serde_json::to_string(&self.ledger).context("encoding the ledger")?;
        wmr_rundir::private_dir::replace_file(&self.dir.join(LEDGER), text.as_bytes())
            .with_context(|| format!("replacing {LEDGER}"))
    }

    /// Closes the recording file and starts the next when it holds `split_after_s` of plant time
    /// or `split_after_bytes` (as flushed: within a checkpoint's records of the bound), then keeps
    /// the disk budget. Each split is a `RecordingSplit` event.
    fn split_if_due(&mut self) -> anyhow::Result<()> {
        let Some(first_tick) = self.segment_first_tick else {
            return Ok(());
        };
        let path = self.recorder.path().to_owned();
        let bytes = std::fs::metadata(&path)
            .with_context(|| format!("reading the length of {}", path.display()))?
            .len();
        let ticks = self.newest_tick.saturating_sub(first_tick);
        let by_time = ticks >= self.split_after_ticks;
        let by_size = self.split_after_bytes.is_some_and(|limit| bytes >= limit);
        if !(by_time || by_size) {
            return Ok(());
        }
        let next = self.ledger.segment + 1;
        let recorder = RunRecorder::create_file(
            &self.dir.join(segment_file_name(next)),
            &segment_metadata(&self.metadata, next),
        )?;
        let mut closed = std::mem::replace(&mut self.recorder, recorder);
        closed.finish()?;
        let closed_bytes = std::fs::metadata(&path).map_or(bytes, |m| m.len());
        self.ledger.segment = next;
        self.segment_first_tick = None;
        tracing::info!(
            "recording split: {} closed ({closed_bytes} bytes, {:.1} s), {} started",
            path.display(),
            ticks as f64 * self.period_s,
            segment_file_name(next)
        );
        self.say(
            EventKind::RecordingSplit,
            u64::from(next),
            [closed_bytes as f64, ticks as f64 * self.period_s],
        )?;
        self.keep_disk_budget()
    }

    /// Removes the oldest whole recording files (never the one being written) while they take
    /// more than the budget together. Each removal is a `RecordingRemoved` event.
    fn keep_disk_budget(&mut self) -> anyhow::Result<()> {
        let mut files: Vec<(u32, PathBuf, u64)> = segments_in(&self.dir)?
            .into_iter()
            .filter_map(|(n, path)| Some((n, path.clone(), std::fs::metadata(&path).ok()?.len())))
            .collect();
        let mut total: u64 = files.iter().map(|(_, _, bytes)| bytes).sum();
        files.retain(|(n, _, _)| *n != self.ledger.segment);
        for (n, path, bytes) in files {
            if total <= self.disk_budget_bytes {
                break;
            }
            std::fs::remove_file(&path)
                .with_context(|| format!("removing {} for the disk budget", path.display()))?;
            total -= bytes;
            self.ledger.removed_segments.push(n);
            tracing::warn!(
                "recording budget of {} bytes: {} removed ({bytes} bytes)",
                self.disk_budget_bytes,
                path.display()
            );
            self.say(
                EventKind::RecordingRemoved,
                u64::from(n),
                [bytes as f64, self.disk_budget_bytes as f64],
            )?;
        }
        Ok(())
    }

    /// Records an event of the writer's own in the files at once (a split at the very end of a
    /// run is recorded too), and hands it to the drain loop to publish for the other subscribers
    /// (the monitor, the fleet bridge; a full channel drops it there only). Its echo on the
    /// events topic is not written again ([`is_own_event`]).
    fn say(&mut self, kind: EventKind, count: u64, value: [f64; 2]) -> anyhow::Result<()> {
        let tick = self.newest_tick;
        let event = Event::new(
            ProcessId::Logger,
            0,
            wmr_runtime::monotonic_ns(),
            kind,
            tick,
            count,
            value,
        );
        self.write_event(&event)?;
        let _ = self.announce.try_send(WriterEvent {
            kind,
            tick,
            count,
            value,
        });
        Ok(())
    }

    fn write_summary(&self, announced: [Option<u64>; 2], dropped: u64) -> anyhow::Result<()> {
        let mut rt = BTreeMap::new();
        for process in ["plant", "controller", "logger", "canary"] {
            let path = self.dir.join(format!("rt-{process}.json"));
            let value = std::fs::read_to_string(&path)
                .ok()
                .and_then(|text| serde_json::from_str(&text).ok())
                .unwrap_or(serde_json::Value::Null);
            rt.insert(process.to_owned(), value);
        }
        let t = &self.ledger.trackers;
        let acc = &self.ledger.acc;
        let sum = |trackers: &[SeqTracker; SOURCES]| {
            trackers
                .iter()
                .fold(TopicCounts::default(), |mut total, tracker| {
                    let c = tracker.finish(None);
                    total.published += c.published;
                    total.logged += c.logged;
                    total.lost += c.lost;
                    total
                })
        };
        let samples = [
            ("sensor", t.sensor.finish(announced[0])),
            ("command", t.command.finish(announced[1])),
            ("telemetry", t.telemetry.finish(announced[1])),
            ("events", sum(&t.events)),
            ("histograms", sum(&t.histograms)),
            ("canary", t.canary.finish(None)),
        ];
        let within_bound = within_tracking_bound(
            acc.initial_position_error_m.unwrap_or(f64::NAN),
            acc.last_position_error_m,
        );
        let tracking = tracking_verdict(
            acc.steps,
            acc.tracked_steps,
            acc.ended_lost || acc.ended_in_envelope_stop,
            within_bound,
        );
        let has_figures = verdict_has_figures(tracking);
        // The plant time that ran (tick k covers [k h, (k + 1) h)), not the steps' share of it:
        // a run whose controller missed ticks still ran its whole plant time.
        let plant_time_s = if acc.last_tick > 0 || acc.steps > 0 {
            (acc.last_tick + 1).max(acc.steps) as f64 * self.period_s
        } else {
            0.0
        };
        let summary = RunSummary {
            mode: self.mode.to_owned(),
            scenario: self.scenario.clone(),
            instance: self.instance.clone(),
            duration_s: plant_time_s,
            steps: acc.steps,
            tracked_steps: acc.tracked_steps,
            tracking: tracking.to_owned(),
            iae: if has_figures { acc.iae } else { [f64::NAN; 2] },
            final_pose_error: if has_figures {
                acc.final_pose_error
            } else {
                [f64::NAN; 3]
            },
            max_abs_voltage_v: acc.max_abs_voltage_v,
            final_position_error_m: acc.last_position_error_m,
            envelope_stops: acc.envelope_stops.clone(),
            odometry: None,
            histograms: HISTOGRAM_NAMES
                .iter()
                .zip(&self.histograms)
                .zip(&acc.clamped)
                .map(|((name, h), clamped)| {
                    (
                        (*name).to_owned(),
                        HistogramSummary {
                            clamped: *clamped,
                            ..h.summary()
                        },
                    )
                })
                .collect(),
            dropped_by_recorders: acc.dropped_by_recorders.clone(),
            deadline_misses: [
                ("plant", acc.plant_deadline_misses),
                ("controller", acc.controller_deadline_misses),
            ]
            .into_iter()
            .map(|(process, total)| {
                let mut counts = acc.misses.get(process).copied().unwrap_or_default();
                // Misses no verdict came for (the logger was down, or the last ones).
                counts.unattributed += total.saturating_sub(counts.total());
                (process.to_owned(), counts)
            })
            .collect(),
            late_wakeups: ["plant", "controller"]
                .into_iter()
                .map(|p| {
                    (
                        p.to_owned(),
                        acc.late_wakeups.get(p).copied().unwrap_or_default(),
                    )
                })
                .collect(),
            canary: (!acc.canaries.is_empty()).then(|| CanarySummary {
                cpus: acc
                    .canaries
                    .iter()
                    .map(|(cpu, account)| (cpu.to_string(), account.summary()))
                    .collect(),
            }),
            overruns: [
                ("plant", acc.plant_overruns),
                ("controller", acc.controller_overruns),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_owned(), v))
            .collect(),
            missed_ticks: acc.missed_ticks,
            safe_output_ticks: acc.safe_output_ticks,
            stale_output_steps: acc.stale_output_steps,
            refused_input_steps: acc.refused_input_steps,
            samples: samples
                .into_iter()
                .map(|(k, v)| (k.to_owned(), v))
                .collect(),
            dropped_by_logger_channel: dropped,
            allocations_per_cycle: acc.allocations_per_cycle.clone(),
            publish_failures: acc.publish_failures.clone(),
            controller_stale_wakeups: acc.controller_stale_wakeups,
            logger_resumes: self.ledger.resumes,
            logger_cpu_s: wmr_runtime::clock::process_cpu_time_ns() as f64 * 1e-9,
            logger_mode: if self.blackbox.is_some() {
                LoggerMode::Blackbox
            } else {
                LoggerMode::Full
            }
            .name()
            .to_owned(),
            blackbox_dumps: self
                .blackbox
                .as_ref()
                .map(|b| b.dumps.clone())
                .unwrap_or_default(),
            blackbox_faults_not_dumped: self.blackbox.as_ref().map_or(0, |b| b.faults_not_dumped),
            recording_files: segments_in(&self.dir)
                .unwrap_or_default()
                .into_iter()
                .map(|(n, _)| segment_file_name(n))
                .collect(),
            recording_files_removed: self
                .ledger
                .removed_segments
                .iter()
                .map(|n| segment_file_name(*n))
                .collect(),
            rt,
            log_write_failure: self.failure.clone(),
        };
        let path = self.dir.join(SUMMARY_FILE);
        let text = serde_json::to_string_pretty(&summary).context("encoding summary.json")? + "\n";
        let reserve = self.dir.join(SUMMARY_RESERVE);
        let replace = || wmr_rundir::private_dir::replace_file(&path, text.as_bytes());
        let written = replace().or_else(|first| {
            // A full disk: the space kept aside makes room for the summary.
            if std::fs::remove_file(&reserve).is_ok() {
                replace()
            } else {
                Err(first)
            }
        });
        let _ = std::fs::remove_file(&reserve);
        written.with_context(|| format!("writing {}", path.display()))
    }
}

/// After a write failure, the record `tracker` just accepted is not in the files: it is counted
/// lost (and as unwritten for `topic`). Returns whether the writer is in the failed mode.
fn lost_after_failure(
    failure: &mut Option<LogWriteFailure>,
    tracker: &mut SeqTracker,
    topic: &'static str,
) -> bool {
    let Some(failure) = failure.as_mut() else {
        return false;
    };
    tracker.unlog_last();
    *failure.unwritten.entry(topic.to_owned()).or_insert(0) += 1;
    true
}

/// The most envelope stops `summary.json` lists (a robot in a loop of re-arms and stops).
const MAX_ENVELOPE_STOPS: usize = 100;

impl Accumulated {
    /// Counts a `PublishFailed` event's samples (those since the process's previous report:
    /// every failure is in one report, and a restarted process's count from 0 adds up).
    fn publish_failed(&mut self, event: &Event) {
        let process = ProcessId::name_of_raw(event.header.source).to_owned();
        let topic = AccountedTopic::from_raw(event.value[0] as u32).map_or_else(
            || format!("unknown({})", event.value[0]),
            |t| t.name().to_owned(),
        );
        *self
            .publish_failures
            .entry(process)
            .or_default()
            .entry(topic)
            .or_default() += event.value[1] as u64;
    }
}

fn record_controller(acc: &mut Accumulated, t: &ControllerTelemetry, period_s: f64) {
    acc.steps += 1;
    if t.mode & controller_flags::SAFE_OUTPUT == 0 {
        // The errors of a step the law computed (a safe output computes none).
        let position_error_m = t.pose_error[0].hypot(t.pose_error[1]);
        acc.initial_position_error_m.get_or_insert(position_error_m);
        acc.last_position_error_m = position_error_m;
    }
    for i in 0..2 {
        acc.iae[i] += period_s * t.velocity_error[i].abs();
        acc.max_abs_voltage_v = acc.max_abs_voltage_v.max(t.voltage_v[i].abs());
    }
    if t.mode & controller_flags::SAFE_OUTPUT != 0 {
        acc.safe_output_ticks += 1;
    } else {
        acc.tracked_steps += 1;
        acc.final_pose_error = t.pose_error;
    }
    acc.ended_lost = step_lost_tracking(t.mode);
    acc.controller_deadline_misses = t.timing.deadline_misses_total;
    acc.controller_overruns = t.timing.overruns_total;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_duplicates_and_publisher_restarts_are_counted_exactly() {
        let mut t = SeqTracker::default();
        for seq in [1, 2, 3, 5, 6] {
            assert!(t.see(7, seq));
        }
        // History delivered again to a restarted logger: not logged twice.
        assert!(!t.see(7, 6));
        assert!(!t.see(7, 2));
        // The publisher restarts: a new id, its sequence starts over.
        assert!(t.see(8, 1));
        assert!(t.see(8, 3));
        let c = t.finish(Some(5));
        assert_eq!(c.logged, 7);
        assert_eq!(c.lost, 1 + 1 + 2);
        assert_eq!(c.published, 6 + 5);
        assert_eq!(c.published, c.logged + c.lost);
    }

    /// Issue 11, case 9: the logger and a publisher killed together. The restarted logger
    /// resumes from a checkpoint that saw the old publisher up to 3; the old one had sent 10; a
    /// new one starts over. The supervisor's account of the dead one, whenever it arrives (before
    /// or after the new publisher's first sample, once or twice), makes the 7 never received lost.
    #[test]
    fn a_dead_publishers_last_sequence_counts_what_nobody_received_as_lost() {
        let old = 0xAAAA_u128 << 64 | 0x1;
        let new = 0xBBBB_u128 << 64 | 0x2;
        for announce_first in [true, false] {
            let mut t = SeqTracker::default();
            for seq in 1..=3 {
                assert!(t.see(old, seq));
            }
            if announce_first {
                t.announce_end(publisher_key(old), 10);
            }
            assert!(t.see(new, 1));
            assert!(t.see(new, 2));
            t.announce_end(publisher_key(old), 10);
            // A late sample of the old publisher (history) is not counted again.
            assert!(!t.see(old, 4));
            let c = t.finish(Some(2));
            assert_eq!(
                (c.published, c.logged, c.lost),
                (12, 5, 7),
                "{announce_first}"
            );
        }
        // A whole publisher this logger never saw, and the current one killed too.
        let mut t = SeqTracker::default();
        assert!(t.see(new, 1));
        t.announce_end(publisher_key(old), 4);
        t.announce_end(publisher_key(new), 3);
        let c = t.finish(None);
        assert_eq!((c.published, c.logged, c.lost), (7, 1, 6));
    }

    /// Every `PublishFailed` report counts its samples since the previous one, per process
    /// and topic, a restarted process's too (its totals start over), and a resumed logger
    /// keeps them.
    #[test]
    fn publish_failures_add_up_per_process_and_topic_across_restarts() {
        let failed = |source: ProcessId, total: u64, topic: AccountedTopic, since: u64| {
            Event::new(
                source,
                1,
                0,
                EventKind::PublishFailed,
                0,
                total,
                [f64::from(topic as u32), since as f64],
            )
        };
        let mut ledger = Ledger::default();
        let acc = &mut ledger.acc;
        acc.publish_failed(&failed(ProcessId::Plant, 1, AccountedTopic::Sensor, 1));
        acc.publish_failed(&failed(ProcessId::Plant, 4, AccountedTopic::Sensor, 3));
        // The plant restarted: its count starts over.
        acc.publish_failed(&failed(ProcessId::Plant, 2, AccountedTopic::Sensor, 2));
        acc.publish_failed(&failed(
            ProcessId::Controller,
            1,
            AccountedTopic::Command,
            1,
        ));
        acc.publish_failed(&failed(
            ProcessId::Controller,
            5,
            AccountedTopic::Telemetry,
            5,
        ));
        let text = serde_json::to_string(&ledger).unwrap();
        let back: Ledger = serde_json::from_str(&text).unwrap();
        let expected: BTreeMap<String, BTreeMap<String, u64>> = serde_json::from_str(
            r#"{"plant": {"sensor": 6}, "controller": {"command": 1, "telemetry": 5}}"#,
        )
        .unwrap();
        assert_eq!(back.acc.publish_failures, expected);
    }

    #[test]
    fn the_ledger_round_trips_through_json() {
        let mut ledger = Ledger::default();
        ledger.trackers.sensor.see(u128::MAX - 3, 41);
        ledger.trackers.sensor.see(u128::MAX - 4, 1);
        ledger.trackers.sensor.announce_end(7, 9);
        ledger.acc.iae = [0.1, 0.2];
        ledger.files.events = 77;
        let text = serde_json::to_string(&ledger).unwrap();
        let back: Ledger = serde_json::from_str(&text).unwrap();
        assert_eq!(back.trackers.sensor, ledger.trackers.sensor);
        assert_eq!(back.acc.iae, ledger.acc.iae);
        assert_eq!(back.files.events, 77);
    }
}
