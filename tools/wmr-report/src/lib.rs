//! `wmr-report`: renders a run directory, from `wmr-sim`, `wmr-stack`, `wmr-fault campaign` or
//! `wmr-bench`, into a self-contained report: `report.md` beside a `figures/` folder of PNG and
//! SVG images.
//!
//! What it shows, from what the run directory holds:
//! - `trajectory.csv`: the path in the plane (desired and actual, start pose), the pose errors,
//!   the velocity errors `e_v = eta_c - eta`, the voltages, `S` and `gamma_hat` (the paper's
//!   figures 3-7);
//! - `histograms.hlog` (real-time runs): percentile distributions (x: percentile on a log scale,
//!   y: latency on a log scale), log-count histograms, and wake-up latency per second of plant
//!   time; each against the baselines of `baseline.hlog` where `wmr-bench` measured them;
//! - `events.jsonl`: a timeline of faults, safe stops and restarts over the tracking error;
//! - `machine.json` (written by the tool that ran; else read now, and said so), `scenario.toml`,
//!   `summary.json`, `verdicts.json`.
//!
//! The figures need no system font: the DejaVu font is embedded.

pub mod bench;
pub mod figures;
pub mod sweep;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use wmr_rundir::records::{EventDetail, EventRecord, RunSummary, SUMMARY_FILE, SimulationSummary};

use figures::{Axis, Figure, Panel, PointMark, Series, VerticalLine};
use hdrhistogram::Histogram;
use plotters::style::RGBColor;
use wmr_rundir::files;
use wmr_rundir::hlog::{self, TaggedInterval};
use wmr_rundir::machine::MachineInfo;
use wmr_rundir::mcap_log::{
    HistogramInterval, McapReadError, McapRun, read_metadata, segments_in, topics,
};
use wmr_shared_types::record::TrajectoryRow;

/// File a tool writes beside its run to say which machine it ran on.
pub const MACHINE_FILE: &str = "machine.json";

/// The scenario exactly as a run ran it, every key written out (a stack's children start from it).
pub const SCENARIO_FILE: &str = "scenario.toml";
/// Baseline histograms measured by `wmr-bench` beside a stack run (tags `baseline.*`,
/// `pingpong.*`).
pub const BASELINE_FILE: &str = "baseline.hlog";
/// Folder of the figures, inside the report's directory.
pub const FIGURES_DIR: &str = "figures";

/// Why a report could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The run directory lacks the file every run has.
    #[error("{dir} is not a run directory: it has neither trajectory.csv nor run.mcap")]
    NotARunDirectory {
        /// The directory.
        dir: PathBuf,
    },
    /// A file of the run could not be read.
    #[error("reading {path}")]
    Read {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// A line of `trajectory.csv` or `events.jsonl` could not be read or parsed.
    #[error(transparent)]
    RunFile(#[from] files::RunFileError),
    /// `run.mcap` could not be read.
    #[error(transparent)]
    Recording(#[from] McapReadError),
    /// A file of the run is not in its format.
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, where.
        message: String,
    },
    /// A figure could not be drawn.
    #[error("drawing figure `{figure}`: {message}")]
    Draw {
        /// The figure.
        figure: String,
        /// The backend's message.
        message: String,
    },
    /// The report could not be written.
    #[error("writing {path}")]
    Write {
        /// The file or folder.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The output directory is not ours alone (another user's, writable by others, a link).
    #[error(transparent)]
    OutputDirectory(#[from] wmr_rundir::private_dir::PrivateDirError),
}

/// A run's `summary.json`, by what wrote it.
#[derive(Debug, Clone, PartialEq)]
#[allow(clippy::large_enum_variant)] // one value per report, read once: no gain in boxing
pub enum SummaryFile {
    /// A stack run's (the logger's).
    Stack(RunSummary),
    /// An offline simulation's (`wmr-sim`).
    Simulation(SimulationSummary),
}

impl SummaryFile {
    /// The figures as JSON keys and values (for the report's table).
    fn to_json(&self) -> serde_json::Value {
        match self {
            Self::Stack(s) => serde_json::to_value(s),
            Self::Simulation(s) => serde_json::to_value(s),
        }
        .unwrap_or_default()
    }

    /// Reads `path`: a stack run's summary has a `mode`, a simulation's has not.
    fn read(path: &Path) -> Result<Option<Self>, ReportError> {
        let Some(value) = read_json(path)? else {
            return Ok(None);
        };
        let format = |e: serde_json::Error| ReportError::Format {
            path: path.to_owned(),
            message: e.to_string(),
        };
        Ok(Some(if value.get("mode").is_some() {
            Self::Stack(serde_json::from_value(value).map_err(format)?)
        } else {
            Self::Simulation(serde_json::from_value(value).map_err(format)?)
        }))
    }
}

/// An event's named figures as `name = value` pairs (its kind left out).
fn event_figures(detail: &EventDetail) -> String {
    let value = serde_json::to_value(detail).unwrap_or_default();
    value
        .as_object()
        .map(|fields| {
            fields
                .iter()
                .filter(|(name, _)| name.as_str() != "kind")
                .map(|(name, value)| format!("{name} = {value}"))
                .collect::<Vec<_>>()
                .join(", ")
        })
        .unwrap_or_default()
}

/// What produced a run directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunKind {
    /// `wmr-sim`: no clock, no events.
    Simulation,
    /// `wmr-stack run` (or its processes).
    Stack,
    /// `wmr-fault campaign`.
    Campaign,
    /// A cell of `wmr-bench`: a stack run with measured baselines.
    BenchCell,
}

impl RunKind {
    /// How the report names it.
    pub fn describe(self) -> &'static str {
        match self {
            Self::Simulation => "offline simulation (`wmr-sim`)",
            Self::Stack => "real-time stack run (`wmr-stack run`)",
            Self::Campaign => "fault campaign (`wmr-fault campaign`)",
            Self::BenchCell => "benchmark cell (`wmr-bench`)",
        }
    }
}

/// Everything a report is drawn from.
#[derive(Debug, Clone)]
pub struct RunData {
    /// The run directory.
    pub dir: PathBuf,
    /// What produced it.
    pub kind: RunKind,
    /// `trajectory.csv`.
    pub rows: Vec<TrajectoryRow>,
    /// `events.jsonl` (empty if absent).
    pub events: Vec<EventRecord>,
    /// `histograms.hlog`'s intervals (empty if absent).
    pub intervals: Vec<TaggedInterval>,
    /// The sum of the intervals of each histogram.
    pub totals: BTreeMap<String, Histogram<u64>>,
    /// `baseline.hlog`'s histograms (empty if absent).
    pub baselines: BTreeMap<String, Histogram<u64>>,
    /// `summary.json`.
    pub summary: Option<SummaryFile>,
    /// `verdicts.json` (campaigns).
    pub verdicts: Option<serde_json::Value>,
    /// The machine block, and whether it was recorded by the run (`true`) or read now.
    pub machine: (MachineInfo, bool),
    /// `scenario.toml`: the configuration that ran.
    pub scenario_toml: Option<String>,
    /// The whole planned path of point C (m), when the run followed a reference from a file.
    pub planned_path: Option<Vec<[f64; 2]>>,
    /// What the recording lacks: each unfinished file's cut (its writer died) and the files
    /// removed for the disk budget, one line each (empty: whole).
    pub recording_notes: Vec<String>,
}

fn read_optional(path: &Path) -> Result<Option<Vec<u8>>, ReportError> {
    match std::fs::read(path) {
        Ok(bytes) => Ok(Some(bytes)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(ReportError::Read {
            path: path.to_owned(),
            source,
        }),
    }
}

fn read_json(path: &Path) -> Result<Option<serde_json::Value>, ReportError> {
    read_optional(path)?
        .map(|bytes| {
            serde_json::from_slice(&bytes).map_err(|e| ReportError::Format {
                path: path.to_owned(),
                message: e.to_string(),
            })
        })
        .transpose()
}

/// Reads a run from its recording alone (`run.mcap`, or any file `wmr-stack`, the logger or
/// `wmr-sim` recorded): the rows from `/telemetry` (every controller step, as the logger writes
/// `trajectory.csv`), the events from `/events`, the histogram intervals from `/histograms`, the
/// scenario and the machine from its metadata. It has no `summary.json`.
pub fn load_mcap(path: &Path) -> Result<RunData, ReportError> {
    let dir = path.parent().unwrap_or(Path::new(".")).to_owned();
    from_recording(dir, &McapRun::read(path)?)
}

/// What a run's kind is when it left no `summary.json` (killed): the recording's `mode`.
fn kind_of_mode(mode: Option<&str>) -> RunKind {
    if mode == Some("simulation") {
        RunKind::Simulation
    } else {
        RunKind::Stack
    }
}

/// One line per cut and per missing file of `run`.
fn recording_notes(run: &McapRun) -> Vec<String> {
    let mut notes: Vec<String> = run.cuts.iter().map(ToString::to_string).collect();
    if !run.missing.is_empty() {
        notes.push(format!(
            "recording files gone (removed for the disk budget, oldest first): {}",
            run.missing.join(", ")
        ));
    }
    notes
}

/// How much of the run a cut recording lacks, from the rows that went on (`trajectory.csv`,
/// flushed every 200 ms, to `rows_until_s`): the plant time after the last message recorded and
/// the controller steps in it.
fn cut_extent(run: &McapRun, rows_until_s: Option<f64>) -> Option<String> {
    let recorded_until_s = run.cuts.last()?.last_log_time_ns? as f64 * 1e-9;
    let rows_until_s = rows_until_s?;
    let period_s: f64 = run.metadata.get("period_s")?.parse().ok()?;
    (rows_until_s > recorded_until_s).then(|| {
        let cut_s = rows_until_s - recorded_until_s;
        format!(
            "cut: `trajectory.csv` goes on to plant time {rows_until_s:.3} s, so the recording \
             lacks the last {cut_s:.3} s (about {} controller steps and their sensor samples)",
            (cut_s / period_s).round()
        )
    })
}

/// A run read from a recording (one file or a run directory's, split or not).
fn from_recording(dir: PathBuf, run: &McapRun) -> Result<RunData, ReportError> {
    let path = run.path().to_owned();
    let format = |message: String| ReportError::Format {
        path: path.clone(),
        message,
    };
    let period_s: f64 = run
        .metadata
        .get("period_s")
        .and_then(|p| p.parse().ok())
        .ok_or_else(|| format("its metadata has no period_s".into()))?;
    let rows = run
        .telemetry()?
        .iter()
        .filter(|(_, t)| TrajectoryRow::is_step(t))
        .map(|(_, t)| TrajectoryRow::from_telemetry(t, period_s))
        .collect();
    let events = run
        .decode::<EventRecord>(topics::EVENTS)?
        .into_iter()
        .map(|(_, e)| e)
        .collect();
    let mut deserializer = hdrhistogram::serialization::Deserializer::new();
    let mut intervals = Vec::new();
    for (_, interval) in run.decode::<HistogramInterval>(topics::HISTOGRAMS)? {
        let histogram =
            hlog::decode_interval(&mut deserializer, &interval.encoded).ok_or_else(|| {
                format(format!(
                    "histogram interval of {} does not decode",
                    interval.name
                ))
            })?;
        intervals.push(TaggedInterval {
            tag: interval.name,
            start_s: interval.start_s,
            duration_s: interval.duration_s,
            histogram,
        });
    }
    let totals = hlog::totals(&intervals);
    let machine = run
        .metadata
        .get("machine_json")
        .and_then(|m| serde_json::from_str(m).ok())
        .map_or_else(|| (MachineInfo::probe(), false), |m| (m, true));
    Ok(RunData {
        dir,
        kind: kind_of_mode(run.metadata.get("mode").map(String::as_str)),
        rows,
        events,
        intervals,
        totals,
        baselines: BTreeMap::new(),
        summary: None,
        verdicts: None,
        machine,
        scenario_toml: run.metadata.get("scenario_toml").cloned(),
        planned_path: run.metadata.get("scenario_toml").and_then(|text| {
            let reference = run.reference_text.as_deref()?;
            planned_path(wmr_config::Scenario::from_toml_str_with_reference(
                text,
                "the recorded scenario.toml",
                reference,
            ))
        }),
        recording_notes: recording_notes(run),
    })
}

/// Reads a run directory. One with no `trajectory.csv` (a run with no end, whose logger writes
/// none; a recording copied on its own) is read from its recording files, split or not
/// ([`McapRun::read_run`]), with its `summary.json` and other files where they are.
pub fn load(dir: &Path) -> Result<RunData, ReportError> {
    let csv_path = dir.join("trajectory.csv");
    let has_recording = segments_in(dir).is_ok_and(|found| !found.is_empty());
    if !csv_path.is_file() {
        if !has_recording {
            return Err(ReportError::NotARunDirectory {
                dir: dir.to_owned(),
            });
        }
        let mut data = from_recording(dir.to_owned(), &McapRun::read_run(dir)?)?;
        data.summary = SummaryFile::read(&dir.join(SUMMARY_FILE))?;
        data.verdicts = read_json(&dir.join("verdicts.json"))?;
        if let Some(SummaryFile::Stack(_)) = data.summary {
            data.kind = RunKind::Stack;
        } else if let Some(SummaryFile::Simulation(_)) = data.summary {
            data.kind = RunKind::Simulation;
        }
        return Ok(data);
    }
    let rows = files::read_csv_rows::<TrajectoryRow>(&csv_path)?;
    let events_path = dir.join("events.jsonl");
    let events = if events_path.is_file() {
        files::read_json_lines::<EventRecord>(&events_path)?
    } else {
        Vec::new()
    };
    let intervals = read_optional(&dir.join("histograms.hlog"))?
        .map(|b| hlog::read_intervals(&b))
        .unwrap_or_default();
    let totals = hlog::totals(&intervals);
    let baselines = read_optional(&dir.join(BASELINE_FILE))?
        .map(|b| hlog::totals(&hlog::read_intervals(&b)))
        .unwrap_or_default();
    let summary = SummaryFile::read(&dir.join(SUMMARY_FILE))?;
    let verdicts = read_json(&dir.join("verdicts.json"))?;
    let machine = match read_json(&dir.join(MACHINE_FILE))? {
        Some(value) => (
            serde_json::from_value(value).map_err(|e| ReportError::Format {
                path: dir.join(MACHINE_FILE),
                message: e.to_string(),
            })?,
            true,
        ),
        None => (MachineInfo::probe(), false),
    };
    let scenario_toml =
        read_optional(&dir.join(SCENARIO_FILE))?.map(|b| String::from_utf8_lossy(&b).into_owned());
    // A run killed before its logger wrote the summary: its kind is its recording's mode.
    let recorded_mode = (summary.is_none() && has_recording)
        .then(|| read_metadata(&segments_in(dir).ok()?.first()?.1).ok())
        .flatten()
        .and_then(|metadata| metadata.get("mode").cloned());
    let kind = if !baselines.is_empty() {
        RunKind::BenchCell
    } else if verdicts.is_some() {
        RunKind::Campaign
    } else if matches!(summary, Some(SummaryFile::Stack(_))) {
        RunKind::Stack
    } else if summary.is_none() && recorded_mode.is_some() {
        kind_of_mode(recorded_mode.as_deref())
    } else {
        RunKind::Simulation
    };
    // What the recording lacks, when it is not whole (a killed run): cut or files gone.
    let incomplete = match &summary {
        None => true,
        Some(SummaryFile::Stack(s)) => !s.recording_files_removed.is_empty(),
        Some(SummaryFile::Simulation(_)) => false,
    };
    let recording_notes = if has_recording && incomplete {
        McapRun::read_run(dir)
            .map(|run| {
                let mut notes = recording_notes(&run);
                notes.extend(cut_extent(&run, rows.last().map(|row| row.t)));
                notes
            })
            .unwrap_or_else(|e| vec![format!("the recording does not read: {e}")])
    } else {
        Vec::new()
    };
    Ok(RunData {
        dir: dir.to_owned(),
        kind,
        rows,
        events,
        intervals,
        totals,
        baselines,
        summary,
        verdicts,
        machine,
        planned_path: scenario_toml
            .is_some()
            .then(|| planned_path(wmr_config::Scenario::from_file(&dir.join(SCENARIO_FILE))))
            .flatten(),
        scenario_toml,
        recording_notes,
    })
}

/// The whole planned path of a scenario's reference from a file (`None` for the paper's formula,
/// or when the scenario or its reference no longer loads: the report then draws what the run's
/// rows hold).
fn planned_path(
    scenario: Result<wmr_config::Scenario, wmr_config::ConfigError>,
) -> Option<Vec<[f64; 2]>> {
    let scenario = scenario
        .map_err(|e| tracing::debug!("report: no planned path: {e}"))
        .ok()?;
    wmr_rundir::mcap_log::RecordedReference::of(&scenario.reference).map(|r| r.path)
}

/// What was written.
#[derive(Debug, Clone)]
pub struct Rendered {
    /// `report.md`.
    pub report: PathBuf,
    /// The figures' file names, relative to the report's `figures/` folder (PNG and SVG).
    pub figures: Vec<String>,
}

impl Rendered {
    /// Writes `markdown` as `<out_dir>/report.md`, beside the `figures` already rendered.
    fn write(out_dir: &Path, markdown: String, figures: Vec<String>) -> Result<Self, ReportError> {
        let report = out_dir.join("report.md");
        // Never through a link planted beside the run.
        wmr_rundir::private_dir::replace_file(&report, markdown.as_bytes()).map_err(|source| {
            ReportError::Write {
                path: report.clone(),
                source,
            }
        })?;
        Ok(Self { report, figures })
    }
}

/// Latency in ns to the plotted `log10(us)`.
fn log_us(ns: u64) -> f64 {
    (ns.max(1) as f64 / 1e3).log10()
}

/// The percentile distribution of a histogram from the median on: x = `-log10(1 - p)` up to the
/// resolution its count allows (and at most 99.999%), y = `log10(latency in us)`.
pub fn percentile_curve(h: &Histogram<u64>) -> Vec<(f64, f64)> {
    if h.is_empty() {
        return Vec::new();
    }
    let x_min = 2f64.log10();
    let x_max = (h.len() as f64).log10().clamp(1.0, 5.0);
    let steps = 250;
    (0..=steps)
        .map(|i| {
            let x = x_min + (x_max - x_min) * f64::from(i) / f64::from(steps);
            let q = 1.0 - 10f64.powf(-x);
            (x, log_us(h.value_at_quantile(q)))
        })
        .collect()
}

/// A log-count histogram: 20 bins per decade of latency from 100 ns; x = `log10(bin upper edge,
/// us)`, y = `log10(count)`; empty bins are left out.
pub fn log_count_curve(h: &Histogram<u64>) -> Vec<(f64, f64)> {
    if h.is_empty() {
        return Vec::new();
    }
    let mut out = Vec::new();
    for step in h.iter_log(100, 10f64.powf(0.05)) {
        let count = step.count_since_last_iteration();
        if count > 0 {
            out.push((log_us(step.value_iterated_to()), (count as f64).log10()));
        }
    }
    out
}

const TIMELINE_COLOURS: [(&str, RGBColor); 7] = [
    ("fault injected", RGBColor(214, 39, 40)),
    ("safe stop entered / cleared", RGBColor(255, 127, 14)),
    ("process exited / restarted", RGBColor(31, 119, 180)),
    ("sensor fault / recovered, re-sync", RGBColor(148, 103, 189)),
    (
        "deadline miss, own (the stack's) / overrun",
        RGBColor(140, 86, 75),
    ),
    (
        "deadline miss, outside (the machine's)",
        RGBColor(127, 127, 127),
    ),
    ("deadline miss, unattributed", RGBColor(199, 199, 199)),
];

/// The timeline category of an event (index into the colours), or `None` for start-up and
/// shut-down events. A deadline miss is shown by its verdict (`DeadlineMiss`, which every
/// `LateWakeup` also has).
fn timeline_category(event: &EventRecord) -> Option<usize> {
    match &event.detail {
        EventDetail::DeadlineMiss { cause, .. } => Some(match cause.as_str() {
            "own" => 4,
            "outside" => 5,
            _ => 6,
        }),
        _ => match event.kind() {
            "FaultInjected" | "RequestRefused" | "DumpRequested" => Some(0),
            "SafeStopEntered" | "SafeStopCleared" => Some(1),
            "ProcessExited" | "ProcessRestarted" | "RestartLimitReached" => Some(2),
            "SensorFault" | "SensorRecovered" | "ControllerResynced" => Some(3),
            "Overrun" => Some(4),
            _ => None,
        },
    }
}

impl RunData {
    /// The control period: the smallest step between consecutive rows (a real-time controller
    /// may skip ticks, so rows are multiples of it); 1 ms for fewer than two rows.
    fn period_s(&self) -> f64 {
        let smallest = self
            .rows
            .windows(2)
            .map(|w| w[1].t - w[0].t)
            .filter(|dt| *dt > 0.0)
            .fold(f64::INFINITY, f64::min);
        if smallest.is_finite() { smallest } else { 1e-3 }
    }

    fn series(&self, name: &str, index: usize, f: impl Fn(&TrajectoryRow) -> f64) -> Series {
        Series::new(name, self.rows.iter().map(|r| (r.t, f(r))).collect(), index)
    }

    /// The tracking figures (paper figures 3-7).
    pub fn tracking_figures(&self) -> Vec<Figure> {
        let mut path = Panel::new("Path of point C in the plane", "x (m)", "y (m)");
        path.equal_aspect = true;
        if let Some(planned) = &self.planned_path {
            let mut whole = Series::new(
                "planned (the whole reference)",
                planned.iter().map(|[x, y]| (*x, *y)).collect(),
                4,
            );
            whole.width = 1;
            path.series.push(whole);
        }
        path.series.push(Series::new(
            "actual",
            self.rows.iter().map(|r| (r.x, r.y)).collect(),
            0,
        ));
        let mut desired = Series::new(
            "desired",
            self.rows.iter().map(|r| (r.x_d, r.y_d)).collect(),
            1,
        );
        desired.width = 1;
        path.series.push(desired);
        if let Some(first) = self.rows.first() {
            path.points.push(PointMark {
                at: (first.x, first.y),
                name: format!(
                    "start ({:.2} m, {:.2} m, {:.2} rad)",
                    first.x, first.y, first.phi
                ),
                color: figures::PALETTE[2],
            });
            path.points.push(PointMark {
                at: (first.x_d, first.y_d),
                name: "desired start".into(),
                color: figures::PALETTE[3],
            });
        }
        let mut pose = Panel::new("Pose errors (robot frame)", "t (s)", "error (m, rad)");
        pose.series = vec![
            self.series("e_x (m)", 0, |r| r.e_x),
            self.series("e_y (m)", 1, |r| r.e_y),
            self.series("e_phi (rad)", 2, |r| r.e_phi),
        ];
        let mut velocity = Panel::new(
            "Velocity errors e_v = eta_c - eta",
            "t (s)",
            "error (m/s, rad/s)",
        );
        velocity.series = vec![
            self.series("v_c - v (m/s)", 0, |r| r.v_c - r.v),
            self.series("w_c - w (rad/s)", 1, |r| r.w_c - r.w),
        ];
        let mut voltages = Panel::new("Motor voltages", "t (s)", "u (V)");
        voltages.series = vec![
            self.series("u_r", 0, |r| r.u_r),
            self.series("u_l", 1, |r| r.u_l),
        ];
        let mut sliding = Panel::new("Sliding variable S (eq. 14)", "t (s)", "S");
        sliding.series = vec![
            self.series("S_1 (m/s)", 0, |r| r.s1),
            self.series("S_2 (rad/s)", 1, |r| r.s2),
        ];
        let mut gamma = Panel::new("Switching gain gamma_hat (eq. 17)", "t (s)", "gamma");
        gamma.series = vec![
            self.series("gamma_1", 0, |r| r.gamma1),
            self.series("gamma_2", 1, |r| r.gamma2),
        ];
        vec![
            Figure {
                name: "path".into(),
                panels: vec![path],
            },
            Figure {
                name: "pose_errors".into(),
                panels: vec![pose],
            },
            Figure {
                name: "velocity_errors".into(),
                panels: vec![velocity],
            },
            Figure {
                name: "voltages".into(),
                panels: vec![voltages],
            },
            Figure {
                name: "sliding_gamma".into(),
                panels: vec![sliding, gamma],
            },
        ]
    }

    /// Histograms of the run and baselines whose tags match, for the latency figures.
    fn histograms_for<'a>(
        &'a self,
        run: &[&'a str],
        baselines: &[&'a str],
    ) -> Vec<(String, &'a Histogram<u64>)> {
        let mut out = Vec::new();
        for name in run {
            if let Some(h) = self.totals.get(*name).filter(|h| !h.is_empty()) {
                out.push(((*name).to_owned(), h));
            }
        }
        for name in baselines {
            if let Some(h) = self.baselines.get(*name).filter(|h| !h.is_empty()) {
                out.push(((*name).to_owned(), h));
            }
        }
        out
    }

    /// The latency figures; empty for a run without histograms.
    pub fn latency_figures(&self) -> Vec<Figure> {
        if self.totals.is_empty() {
            return Vec::new();
        }
        let wakeup = self.histograms_for(
            &[
                "controller.wakeup_latency",
                "controller.wakeup_latency_co",
                "plant.wakeup_latency",
            ],
            &[
                "baseline.cyclictest",
                "baseline.cyclictest_co",
                "baseline.builtin",
                "baseline.builtin_co",
            ],
        );
        let hop = self.histograms_for(
            &[
                "controller.ipc_hop",
                "controller.sample_age",
                "plant.compute",
                "controller.compute",
            ],
            &["pingpong.event", "pingpong.busy"],
        );
        let percentile_panel = |title: &str, hs: &[(String, &Histogram<u64>)]| {
            let mut panel = Panel::new(
                title,
                "percentile (from the median)",
                "latency (us, log scale)",
            );
            panel.x_axis = Axis::Percentile;
            panel.y_axis = Axis::Log10;
            panel.legend_upper_left = true;
            panel.series = hs
                .iter()
                .enumerate()
                .map(|(i, (name, h))| {
                    let mut s = Series::new(name.as_str(), percentile_curve(h), i);
                    // The corrected view often equals the raw one: drawn thinner, on top of it.
                    if name.contains("_co") {
                        s.width = 1;
                    }
                    s
                })
                .collect();
            panel
        };
        let mut counts = Panel::new(
            "Wake-up latency histogram (20 bins per decade)",
            "latency (us, log scale)",
            "count (log scale)",
        );
        counts.x_axis = Axis::Log10;
        counts.y_axis = Axis::Log10;
        counts.series = wakeup
            .iter()
            .filter(|(name, _)| !name.contains("_co"))
            .enumerate()
            .map(|(i, (name, h))| Series::new(name.as_str(), log_count_curve(h), i))
            .collect();
        let mut over_time = Panel::new(
            "Wake-up latency per second of plant time",
            "plant time (s)",
            "latency (us, log scale)",
        );
        over_time.y_axis = Axis::Log10;
        let mut index = 0;
        let mut t_end: f64 = 0.0;
        for (name, short) in [
            ("controller.wakeup_latency", "controller"),
            ("plant.wakeup_latency", "plant"),
        ] {
            let intervals: Vec<&TaggedInterval> = self
                .intervals
                .iter()
                .filter(|i| i.tag == name && !i.histogram.is_empty())
                .collect();
            if intervals.is_empty() {
                continue;
            }
            for (label, q) in [("p50", 0.5), ("p99", 0.99), ("max", 1.0)] {
                over_time.series.push(Series::new(
                    format!("{short} {label}"),
                    intervals
                        .iter()
                        .map(|i| {
                            t_end = t_end.max(i.start_s + i.duration_s);
                            (i.start_s, log_us(i.histogram.value_at_quantile(q)))
                        })
                        .collect(),
                    index,
                ));
                index += 1;
            }
        }
        for name in ["baseline.cyclictest", "baseline.builtin"] {
            if let Some(h) = self.baselines.get(name).filter(|h| !h.is_empty()) {
                for (label, q) in [("p99", 0.99), ("max", 1.0)] {
                    let y = log_us(h.value_at_quantile(q));
                    let mut s = Series::new(
                        format!("{name} {label} (whole run)"),
                        vec![(0.0, y), (t_end, y)],
                        index,
                    );
                    s.width = 1;
                    over_time.series.push(s);
                    index += 1;
                }
            }
        }
        let mut out = vec![Figure {
            name: "latency_percentiles".into(),
            panels: vec![percentile_panel("Wake-up latency by percentile", &wakeup)],
        }];
        if !hop.is_empty() {
            out.push(Figure {
                name: "ipc_percentiles".into(),
                panels: vec![percentile_panel(
                    "IPC hop, sample age and compute by percentile",
                    &hop,
                )],
            });
        }
        out.push(Figure {
            name: "latency_histogram".into(),
            panels: vec![counts],
        });
        if !over_time.series.is_empty() {
            out.push(Figure {
                name: "wakeup_over_time".into(),
                panels: vec![over_time],
            });
        }
        out
    }

    /// The events drawn on the timeline: `(plant time s, category, event)`.
    pub fn timeline(&self) -> Vec<(f64, usize, &EventRecord)> {
        let h = self.period_s();
        self.events
            .iter()
            .filter_map(|e| timeline_category(e).map(|c| (e.tick as f64 * h, c, e)))
            .collect()
    }

    /// The fault timeline over the tracking error; `None` when nothing happened.
    pub fn fault_figure(&self) -> Option<Figure> {
        let timeline = self.timeline();
        if timeline.is_empty() {
            return None;
        }
        let mut panel = Panel::new(
            "Events over the tracking error",
            "plant time (s)",
            "|(e_x, e_y)| (m)",
        );
        let mut error = self.series("tracking error", 0, |r| r.e_x.hypot(r.e_y));
        error.color = RGBColor(0, 0, 0);
        panel.series.push(error);
        panel.vertical_lines = timeline
            .iter()
            .map(|(t, c, _)| VerticalLine {
                x: *t,
                color: TIMELINE_COLOURS[*c].1,
            })
            .collect();
        // Legend entries for the categories present (a zero-length series each).
        let mut seen = [false; TIMELINE_COLOURS.len()];
        for (_, c, _) in &timeline {
            seen[*c] = true;
        }
        let t0 = self.rows.first().map_or(0.0, |r| r.t);
        let e0 = self.rows.first().map_or(0.0, |r| r.e_x.hypot(r.e_y));
        for (c, (name, color)) in TIMELINE_COLOURS.iter().enumerate() {
            if seen[c] {
                panel.series.push(Series {
                    name: (*name).into(),
                    points: vec![(t0, e0)],
                    color: *color,
                    width: 2,
                    dots: false,
                });
            }
        }
        Some(Figure {
            name: "fault_timeline".into(),
            panels: vec![panel],
        })
    }
}

/// Nanoseconds as microseconds with one decimal, as the report's tables print them.
pub(crate) fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1e3)
}

/// One row of a percentile table: name, count, p50, p90, p99, p99.9, max (us).
fn percentile_row(name: &str, h: &Histogram<u64>) -> String {
    format!(
        "| `{name}` | {} | {} | {} | {} | {} | {} |\n",
        h.len(),
        us(h.value_at_quantile(0.5)),
        us(h.value_at_quantile(0.9)),
        us(h.value_at_quantile(0.99)),
        us(h.value_at_quantile(0.999)),
        us(h.max())
    )
}

/// Markdown of the machine block.
pub fn machine_block(machine: &MachineInfo, recorded: bool) -> String {
    let mut out = String::new();
    if !recorded {
        out.push_str(
            "_The run did not record its machine; this is the machine the report was made on._\n\n",
        );
    }
    out.push_str("| | |\n|---|---|\n");
    for (k, v) in machine.rows() {
        let _ = writeln!(out, "| {k} | {v} |");
    }
    out
}

pub(crate) fn figure_links(out: &mut String, names: &[String], captions: &BTreeMap<&str, &str>) {
    for name in names {
        let caption = captions.get(name.as_str()).copied().unwrap_or("");
        let _ = writeln!(
            out,
            "![{name}]({FIGURES_DIR}/{name}.png)\n\n{caption} ([SVG]({FIGURES_DIR}/{name}.svg))\n"
        );
    }
}

/// Renders the report of a run directory into `out` (default: the run directory itself).
pub fn render_run(dir: &Path, out: Option<&Path>) -> Result<Rendered, ReportError> {
    render_data(load(dir)?, out)
}

/// Renders the report of a run already read into `out` (default: the run's directory).
pub fn render_data(data: RunData, out: Option<&Path>) -> Result<Rendered, ReportError> {
    let dir = data.dir.clone();
    let dir = dir.as_path();
    let out_dir = out.unwrap_or(dir).to_owned();
    let figures_dir = out_dir.join(FIGURES_DIR);
    let mut written = Vec::new();
    let mut render = |figures: Vec<Figure>| -> Result<Vec<String>, ReportError> {
        let mut names = Vec::new();
        for figure in figures {
            written.extend(figures::render(&figure, &figures_dir)?);
            names.push(figure.name.clone());
        }
        Ok(names)
    };
    let tracking = render(data.tracking_figures())?;
    let latency = render(data.latency_figures())?;
    let faults = render(data.fault_figure().into_iter().collect())?;
    let captions: BTreeMap<&str, &str> = [
        ("path", "Desired and actual path of point C; the dots mark the start poses (paper Fig. 3); with a reference from a file, its whole planned path too."),
        ("pose_errors", "Pose errors e_x, e_y, e_phi in the robot frame (paper Fig. 4)."),
        ("velocity_errors", "Velocity errors v_c - v and w_c - w (paper Fig. 5)."),
        ("voltages", "Motor voltages u_r, u_l (paper Fig. 6)."),
        ("sliding_gamma", "Sliding variable S and adaptive gain gamma_hat (paper Fig. 7)."),
        ("latency_percentiles", "Wake-up latency against percentile (HdrHistogram style: x = percentile on a log scale); `_co` is the coordinated-omission view (`record_correct` with the period); baselines measured in the same session where present."),
        ("ipc_percentiles", "IPC hop, sample age and compute time against percentile; `pingpong.*` is the raw iceoryx2 one-way hop measured by `wmr-bench`."),
        ("latency_histogram", "Wake-up latency histogram, log count, 20 bins per decade."),
        ("wakeup_over_time", "Wake-up latency p50, p99 and max of each one-second interval of plant time; flat lines: the baseline's p99 and max over its whole run."),
        ("fault_timeline", "Tracking error with the events: red fault injected, orange safe stop entered/cleared, blue process exited/restarted, purple sensor fault/recovered or re-sync, grey late wake-up (a stall of 10 ms or more) or overrun."),
    ]
    .into_iter()
    .collect();

    let mut md = String::new();
    let _ = writeln!(md, "# wmr-rt report: `{}`\n", dir.display());
    let _ = writeln!(md, "Run: {}.\n", data.kind.describe());
    if !data.recording_notes.is_empty() {
        md.push_str("**The recording is not whole:**\n\n");
        for note in &data.recording_notes {
            let _ = writeln!(md, "- {note}");
        }
        md.push('\n');
    }
    md.push_str("## Machine\n\n");
    md.push_str(&machine_block(&data.machine.0, data.machine.1));
    md.push_str("\n## Run\n\n");
    if let Some(file) = &data.summary {
        let summary = file.to_json();
        md.push_str("| key | value |\n|---|---|\n");
        for key in [
            "scenario",
            "law",
            "mode",
            "instance",
            "duration_s",
            "steps",
            "tracking",
            "iae",
            "final_pose_error",
            "final_position_error_m",
            "odometry",
            "envelope_stops",
            "max_abs_voltage_v",
            "deadline_misses",
            "late_wakeups",
            "canary",
            "missed_ticks",
            "overruns",
            "safe_output_ticks",
            "stale_output_steps",
            "allocations_per_cycle",
            "logger_resumes",
            "recording_files",
            "recording_files_removed",
        ] {
            if let Some(value) = summary.get(key) {
                let _ = writeln!(md, "| `{key}` | `{value}` |");
            }
        }
        if let SummaryFile::Stack(stack) = file {
            md.push_str("\n| topic | published | logged | lost |\n|---|---|---|---|\n");
            for (topic, c) in &stack.samples {
                let _ = writeln!(
                    md,
                    "| {topic} | {} | {} | {} |",
                    c.published, c.logged, c.lost
                );
            }
        }
    } else {
        md.push_str("_No summary.json._\n");
    }
    let _ = writeln!(
        md,
        "\n{} controller steps (`trajectory.csv`, or the recording's `/telemetry` where the run wrote no CSV).\n",
        data.rows.len()
    );
    md.push_str("## Tracking\n\n");
    figure_links(&mut md, &tracking, &captions);
    md.push_str("## Latency\n\n");
    if data.totals.is_empty() {
        md.push_str(
            "_No latency recorded: an offline simulation or a lockstep run reads no clock._\n\n",
        );
    } else {
        md.push_str("| histogram (us) | count | p50 | p90 | p99 | p99.9 | max |\n|---|---|---|---|---|---|---|\n");
        for (name, h) in data.totals.iter().filter(|(_, h)| !h.is_empty()) {
            md.push_str(&percentile_row(name, h));
        }
        for (name, h) in data.baselines.iter().filter(|(_, h)| !h.is_empty()) {
            md.push_str(&percentile_row(
                &format!("{name} (measured by wmr-bench)"),
                h,
            ));
        }
        md.push('\n');
        figure_links(&mut md, &latency, &captions);
    }
    md.push_str("## Faults and events\n\n");
    if faults.is_empty() {
        md.push_str("_No fault, safe stop, restart, sensor fault or stall in this run._\n\n");
    } else {
        figure_links(&mut md, &faults, &captions);
        md.push_str(
            "| plant time (s) | source | event | subject | figures |\n|---|---|---|---|---|\n",
        );
        for (t, _, e) in data.timeline() {
            let _ = writeln!(
                md,
                "| {t:.3} | {} | {} | {} | {} |",
                e.source,
                e.kind(),
                e.subject.as_deref().unwrap_or(""),
                event_figures(&e.detail)
            );
        }
        md.push('\n');
    }
    if let Some(verdicts) = &data.verdicts {
        md.push_str("## Verdicts\n\n```json\n");
        md.push_str(&serde_json::to_string_pretty(verdicts).unwrap_or_default());
        md.push_str("\n```\n\n");
    }
    md.push_str("## Configuration\n\n");
    match &data.scenario_toml {
        Some(text) => {
            md.push_str("`scenario.toml`, as it ran:\n\n```toml\n");
            md.push_str(text.trim_end());
            md.push_str("\n```\n");
        }
        None => md.push_str("_The run directory has no scenario.toml._\n"),
    }
    Rendered::write(&out_dir, md, written)
}

/// Records beside a run what the report later shows about it: `machine.json` (this machine, read
/// now) and `scenario.toml` (the configuration as it runs). Tools call it when the run starts.
pub fn record_run_context(dir: &Path, scenario_toml: &str) -> Result<(), ReportError> {
    let write = |name: &str, text: String| {
        let path = dir.join(name);
        // Never through a link planted in the run directory.
        wmr_rundir::private_dir::replace_file(&path, text.as_bytes())
            .map_err(|source| ReportError::Write { path, source })
    };
    std::fs::create_dir_all(dir).map_err(|source| ReportError::Write {
        path: dir.to_owned(),
        source,
    })?;
    let machine = serde_json::to_string_pretty(&MachineInfo::probe()).unwrap_or_default();
    write(MACHINE_FILE, machine + "\n")?;
    write(SCENARIO_FILE, scenario_toml.to_owned())
}

/// Renders any run directory: a `wmr-bench` directory (it has `bench.json`), a `wmr-sim sweep`
/// directory (it has `sweep.csv`) or a single run.
pub fn render(dir: &Path, out: Option<&Path>) -> Result<Rendered, ReportError> {
    // Where the report goes must be ours alone (as a run directory is), before anything is
    // written into it: else refused by name.
    let is_recording = dir.is_file() && dir.extension().is_some_and(|e| e == "mcap");
    let out_dir = match out {
        Some(out) => out.to_owned(),
        None if is_recording => dir.parent().unwrap_or(Path::new(".")).to_owned(),
        None => dir.to_owned(),
    };
    if out.is_some() || dir.is_dir() || is_recording {
        wmr_rundir::private_dir::prepare_private_dir(&out_dir)?;
    }
    if is_recording {
        return render_data(load_mcap(dir)?, out);
    }
    if dir.join("bench.json").is_file() {
        bench::render_bench(dir, out)
    } else if dir.join(sweep::SWEEP_FILE).is_file() {
        sweep::render_sweep(dir, out)
    } else {
        render_run(dir, out)
    }
}
