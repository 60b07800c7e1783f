//! The logger's writer thread: every file of the run directory, written off the draining loop.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use hdrhistogram::serialization::{Deserializer, V2DeflateSerializer};
use serde::Serialize;
use wmr_runtime::ProcessSetup;
use wmr_runtime::histogram::{HistogramSummary, LatencyHistogram};
use wmr_shared_types::record::TrajectoryRow;
use wmr_shared_types::{
    ControllerTelemetry, Event, EventKind, HISTOGRAM_NAMES, HistogramSnapshot, ProcessId,
    SensorSample,
};

/// Sample accounting of one topic, as `summary.json` reports it.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct TopicCounts {
    /// Samples the publishers sent (over every restart of the publisher).
    pub published: u64,
    /// Samples the logger received.
    pub logged: u64,
    /// Samples missed (sequence gaps, and samples after the last one received).
    pub lost: u64,
    /// Bookkeeping for restarts.
    #[serde(skip)]
    pub published_before_restarts: u64,
}

/// What the drain loop hands to the writer.
#[derive(Debug)]
pub enum Record {
    /// A sensor sample.
    Sensor(SensorSample),
    /// A telemetry sample.
    Telemetry(ControllerTelemetry),
    /// An event.
    Event(Event),
    /// One interval of one histogram, from a loop process's stats thread.
    Histogram(Box<HistogramSnapshot>),
    /// The run is over: final counts.
    Finish {
        /// Per topic.
        counts: [(&'static str, TopicCounts); 5],
        /// Records the channel could not take (the writer fell behind).
        dropped_by_channel: u64,
    },
}

/// `summary.json` of a stack run.
#[derive(Debug, Serialize)]
struct Summary {
    mode: &'static str,
    scenario: String,
    instance: String,
    duration_s: f64,
    steps: u64,
    iae: [f64; 2],
    final_pose_error: [f64; 3],
    max_abs_voltage_v: f64,
    histograms: BTreeMap<&'static str, HistogramSummary>,
    deadline_misses: BTreeMap<&'static str, u64>,
    missed_ticks: u64,
    safe_output_ticks: u64,
    samples: BTreeMap<&'static str, TopicCounts>,
    dropped_by_logger_channel: u64,
    dropped_by_recorders: BTreeMap<&'static str, u64>,
    allocations_per_cycle: BTreeMap<&'static str, f64>,
    controller_stale_wakeups: u64,
    rt: BTreeMap<&'static str, serde_json::Value>,
}

/// Owns the files; consumes records until the channel closes.
pub struct Writer {
    dir: PathBuf,
    period_s: f64,
    mode: &'static str,
    scenario: String,
    instance: String,
    csv: csv::Writer<BufWriter<File>>,
    events: BufWriter<File>,
}

struct Accumulated {
    /// Running totals per histogram, from the loop processes' interval snapshots.
    histograms: Vec<LatencyHistogram>,
    /// Values clamped, per histogram, as the processes reported them.
    clamped: Vec<u64>,
    /// Values the processes could not queue for recording, per process.
    dropped_by_recorders: BTreeMap<&'static str, u64>,
    iae: [f64; 2],
    steps: u64,
    last_telemetry: Option<ControllerTelemetry>,
    max_abs_voltage_v: f64,
    safe_output_ticks: u64,
    plant_deadline_misses: u64,
    controller_deadline_misses: u64,
    missed_ticks: u64,
    allocations_per_cycle: BTreeMap<&'static str, f64>,
    controller_stale_wakeups: u64,
}

fn create(dir: &std::path::Path, name: &str) -> anyhow::Result<BufWriter<File>> {
    let path = dir.join(name);
    let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    Ok(BufWriter::new(file))
}

impl Writer {
    /// Creates the run directory and its files.
    pub fn create(setup: &ProcessSetup) -> anyhow::Result<Self> {
        let dir = setup.run_dir.clone();
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("creating run directory {}", dir.display()))?;
        Ok(Self {
            csv: csv::Writer::from_writer(create(&dir, "trajectory.csv")?),
            events: create(&dir, "events.jsonl")?,
            dir,
            period_s: setup.scenario.timing.period_s,
            mode: setup.mode.name(),
            scenario: setup.scenario.name.clone(),
            instance: setup.instance.name().to_owned(),
        })
    }

    /// Consumes records until the channel closes, then writes `summary.json`.
    pub fn run(mut self, rx: crossbeam_channel::Receiver<Record>) -> anyhow::Result<()> {
        let mut acc = Accumulated {
            histograms: HISTOGRAM_NAMES
                .iter()
                .map(|_| LatencyHistogram::new())
                .collect(),
            clamped: vec![0; HISTOGRAM_NAMES.len()],
            dropped_by_recorders: BTreeMap::new(),
            iae: [0.0; 2],
            steps: 0,
            last_telemetry: None,
            max_abs_voltage_v: 0.0,
            safe_output_ticks: 0,
            plant_deadline_misses: 0,
            controller_deadline_misses: 0,
            missed_ticks: 0,
            allocations_per_cycle: BTreeMap::new(),
            controller_stale_wakeups: 0,
        };
        let mut hlog_out = create(&self.dir, "histograms.hlog")?;
        let mut serializer = V2DeflateSerializer::new();
        let mut hlog = IntervalLogWriterBuilder::new()
            .add_comment(
                "wmr-rt latency histograms, values in ns, one interval per second of plant time",
            )
            .begin_log_with(&mut hlog_out, &mut serializer)
            .context("starting histograms.hlog")?;
        let mut deserializer = Deserializer::new();
        let mut finish = None;
        for record in rx {
            match record {
                Record::Sensor(sample) => {
                    acc.plant_deadline_misses = sample.timing.deadline_misses_total;
                    acc.missed_ticks = sample.missed_ticks_total;
                }
                Record::Telemetry(t) => {
                    self.csv
                        .serialize(TrajectoryRow::from_telemetry(&t, self.period_s))
                        .context("writing trajectory.csv")?;
                    record_controller(&mut acc, &t, self.period_s);
                }
                Record::Histogram(snapshot) => {
                    let index = snapshot.histogram as usize;
                    let len = (snapshot.encoded_len as usize).min(snapshot.encoded.len());
                    let (Some(name), Ok(interval)) = (
                        HISTOGRAM_NAMES.get(index),
                        deserializer.deserialize::<u64, _>(&mut &snapshot.encoded[..len]),
                    ) else {
                        tracing::warn!(index, "unreadable histogram snapshot skipped");
                        continue;
                    };
                    acc.histograms[index].add_interval(&interval);
                    acc.clamped[index] = acc.clamped[index].max(snapshot.clamped_total);
                    let source = match ProcessId::from_raw(snapshot.header.source) {
                        Some(ProcessId::Plant) => "plant",
                        Some(ProcessId::Controller) => "controller",
                        _ => "other",
                    };
                    let dropped = acc.dropped_by_recorders.entry(source).or_insert(0);
                    *dropped = (*dropped).max(snapshot.dropped_total);
                    hlog.write_histogram(
                        &interval,
                        Duration::from_nanos(snapshot.interval_start_ns),
                        Duration::from_nanos(snapshot.interval_length_ns),
                        Tag::new(name),
                    )
                    .map_err(|e| anyhow::anyhow!("writing histograms.hlog: {e:?}"))?;
                }
                Record::Event(event) => {
                    if event.kind == EventKind::ProcessStopping as u32 {
                        match ProcessId::from_raw(event.header.source) {
                            Some(ProcessId::Plant) => {
                                acc.allocations_per_cycle.insert("plant", event.value[0]);
                            }
                            Some(ProcessId::Controller) => {
                                acc.allocations_per_cycle
                                    .insert("controller", event.value[0]);
                                acc.controller_stale_wakeups = event.value[1] as u64;
                            }
                            _ => {}
                        }
                    }
                    self.write_event(&event)?;
                }
                Record::Finish {
                    counts,
                    dropped_by_channel,
                } => finish = Some((counts, dropped_by_channel)),
            }
        }
        drop(hlog);
        hlog_out.flush().context("writing histograms.hlog")?;
        self.csv.flush().context("writing trajectory.csv")?;
        self.events.flush().context("writing events.jsonl")?;
        // Without the drain loop's final counts (it died), report every topic as unknown zeros.
        let (counts, dropped) = finish.unwrap_or((
            ["sensor", "command", "telemetry", "events", "histograms"]
                .map(|topic| (topic, TopicCounts::default())),
            0,
        ));
        self.write_summary(&acc, counts, dropped)
    }

    fn write_event(&mut self, event: &Event) -> anyhow::Result<()> {
        let source = match ProcessId::from_raw(event.header.source) {
            Some(ProcessId::Plant) => "plant",
            Some(ProcessId::Controller) => "controller",
            Some(ProcessId::Logger) => "logger",
            Some(ProcessId::Supervisor) => "supervisor",
            Some(ProcessId::Simulator) => "simulator",
            None => "unknown",
        };
        let kind = EventKind::from_raw(event.kind)
            .map_or_else(|| format!("unknown({})", event.kind), |k| format!("{k:?}"));
        let line = serde_json::json!({
            "stamp_ns": event.header.stamp_ns,
            "source": source,
            "kind": kind,
            "tick": event.tick,
            "count": event.count,
            "value": event.value,
        });
        writeln!(self.events, "{line}").context("writing events.jsonl")
    }

    fn write_summary(
        &self,
        acc: &Accumulated,
        counts: [(&'static str, TopicCounts); 5],
        dropped_by_channel: u64,
    ) -> anyhow::Result<()> {
        let mut rt = BTreeMap::new();
        for process in ["plant", "controller", "logger"] {
            let path = self.dir.join(format!("rt-{process}.json"));
            let value = std::fs::read_to_string(&path)
                .ok()
                .and_then(|text| serde_json::from_str(&text).ok())
                .unwrap_or(serde_json::Value::Null);
            rt.insert(process, value);
        }
        let last = acc.last_telemetry.unwrap_or_default();
        let summary = Summary {
            mode: self.mode,
            scenario: self.scenario.clone(),
            instance: self.instance.clone(),
            duration_s: acc.steps as f64 * self.period_s,
            steps: acc.steps,
            iae: acc.iae,
            final_pose_error: last.pose_error,
            max_abs_voltage_v: acc.max_abs_voltage_v,
            histograms: HISTOGRAM_NAMES
                .iter()
                .zip(&acc.histograms)
                .zip(&acc.clamped)
                .map(|((name, h), clamped)| {
                    (
                        *name,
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
            .collect(),
            missed_ticks: acc.missed_ticks,
            safe_output_ticks: acc.safe_output_ticks,
            samples: counts.into_iter().collect(),
            dropped_by_logger_channel: dropped_by_channel,
            allocations_per_cycle: acc.allocations_per_cycle.clone(),
            controller_stale_wakeups: acc.controller_stale_wakeups,
            rt,
        };
        let path = self.dir.join("summary.json");
        let text = serde_json::to_string_pretty(&summary).context("encoding summary.json")?;
        std::fs::write(&path, text + "\n").with_context(|| format!("writing {}", path.display()))
    }
}

fn record_controller(acc: &mut Accumulated, t: &ControllerTelemetry, period_s: f64) {
    acc.steps += 1;
    for i in 0..2 {
        acc.iae[i] += period_s * t.velocity_error[i].abs();
        acc.max_abs_voltage_v = acc.max_abs_voltage_v.max(t.voltage_v[i].abs());
    }
    if t.mode & wmr_shared_types::controller_flags::SAFE_OUTPUT != 0 {
        acc.safe_output_ticks += 1;
    }
    acc.last_telemetry = Some(*t);
    acc.controller_deadline_misses = t.timing.deadline_misses_total;
}
