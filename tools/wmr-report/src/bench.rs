//! The format of `wmr-bench`'s `bench.json` (this crate reads it; `wmr-bench` writes it), and its
//! part of the report: the key table and one report per cell.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use serde::{Deserialize, Serialize};
use wmr_rundir::histogram::HistogramSummary;
use wmr_rundir::machine::MachineInfo;

use crate::{Rendered, ReportError, us};

/// Stack over baseline, per percentile; `None` where the baseline is 0 or either side is empty.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Ratios {
    /// p50 ratio.
    pub p50: Option<f64>,
    /// p99 ratio.
    pub p99: Option<f64>,
    /// p99.9 ratio.
    pub p999: Option<f64>,
    /// max ratio.
    pub max: Option<f64>,
}

/// A goal a comparison is held against: `ratio <= limit` at one percentile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    /// What it says (`wake-up p50 within 1.1x of the baseline`).
    pub description: String,
    /// Which percentile (`p50`, `p99`).
    pub percentile: String,
    /// Largest ratio that meets it.
    pub limit: f64,
    /// The measured ratio (`None`: could not be computed).
    pub ratio: Option<f64>,
    /// Met.
    pub met: bool,
}

/// One row of the key table: a stack histogram against a baseline histogram.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    /// What is compared (`wake-up latency`, `wake-up latency (CO-corrected)`, `IPC hop`).
    pub metric: String,
    /// The stack's histogram (`controller.wakeup_latency`).
    pub stack_histogram: String,
    /// The baseline's histogram (`baseline.cyclictest`).
    pub baseline_histogram: String,
    /// The stack's figures.
    pub stack: HistogramSummary,
    /// The baseline's figures.
    pub baseline: HistogramSummary,
    /// Stack / baseline.
    pub ratio: Ratios,
    /// The same ratio in each block of an interleaved cell (A B A B ...), in order: its spread.
    #[serde(default)]
    pub block_ratios: Vec<Ratios>,
    /// The goals this row is held against.
    pub goals: Vec<Goal>,
}

/// One cell of the matrix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// `idle-fifo-timer-unpinned`, ...
    pub name: String,
    /// `idle` or `stress` (stress-ng, or the built-in hog where stress-ng is missing).
    pub load: String,
    /// What generated the load (`none`, `stress-ng --cpu N`, `built-in hog`).
    pub load_source: String,
    /// `fifo` or `other`.
    pub policy: String,
    /// `timer` or `sensor`.
    pub trigger: String,
    /// Loops pinned (`pinning` says how).
    pub pinned: bool,
    /// `unpinned`, `pinned` (controller and baseline on CPU 0, plant on CPU 1) or `shared`
    /// (plant, controller and baseline on the last CPU, the logger on CPU 0).
    #[serde(default)]
    pub pinning: String,
    /// Length of each measurement of the cell, s (all its blocks).
    pub duration_s: f64,
    /// Blocks the cell was measured in (interleaved: baseline and stack alternating; 1:
    /// concurrent).
    #[serde(default = "one_block")]
    pub blocks: u32,
    /// The stack's run directory of each block, relative to the bench directory.
    #[serde(default)]
    pub block_run_dirs: Vec<String>,
    /// The baseline the ratios use: `cyclictest` or `builtin`.
    pub baseline_source: String,
    /// The stack's run directory (of the first block), relative to the bench directory.
    pub run_dir: String,
    /// Every histogram of the stack's run.
    pub stack_histograms: BTreeMap<String, HistogramSummary>,
    /// Every baseline measured for this cell: cyclictest and/or the built-in loop, and the raw
    /// iceoryx2 event hop (`pingpong.event`) under the cell's load and policy.
    pub baselines: BTreeMap<String, HistogramSummary>,
    /// The key table's rows.
    pub comparisons: Vec<Comparison>,
    /// `summary.json`'s `deadline_misses` of the run, per loop, by cause (`own`, `outside`,
    /// `unattributed`: judged against the canaries).
    pub deadline_misses: BTreeMap<String, wmr_rundir::records::MissCounts>,
    /// `summary.json`'s `allocations_per_cycle` of the run, per loop.
    pub allocations_per_cycle: BTreeMap<String, f64>,
    /// `summary.json`'s `missed_ticks`.
    pub missed_ticks: u64,
    /// What the stack's loops actually got (`summary.json`'s `rt`).
    pub rt: BTreeMap<String, serde_json::Value>,
}

fn one_block() -> u32 {
    1
}

/// `bench.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchFile {
    /// The machine.
    pub machine: MachineInfo,
    /// The command line that produced it.
    pub command: String,
    /// `cyclictest --help`'s first line, or `None` where it is not installed.
    pub cyclictest: Option<String>,
    /// `stress-ng --version`, or `None`.
    pub stress_ng: Option<String>,
    /// Raw iceoryx2 one-way hop (`busy`, `event`), idle, SCHED_FIFO 80 for the event mode: the
    /// session's best case (each cell also measures its own event hop, under its conditions).
    pub pingpong: BTreeMap<String, HistogramSummary>,
    /// The cells, in the order measured.
    pub cells: Vec<Cell>,
}

fn ratio(r: Option<f64>) -> String {
    r.map_or_else(|| "n/a".into(), |r| format!("{r:.2}x"))
}

impl Comparison {
    /// The spread of the p50 and p99 ratios over the blocks (`0.91-1.20x`), `-` for one block.
    pub fn spread(&self) -> String {
        if self.block_ratios.len() < 2 {
            return "-".into();
        }
        let range = |pick: fn(&Ratios) -> Option<f64>| {
            let values: Vec<f64> = self.block_ratios.iter().filter_map(pick).collect();
            let min = values.iter().copied().fold(f64::INFINITY, f64::min);
            let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            if values.is_empty() {
                "n/a".to_owned()
            } else {
                format!("{min:.2}-{max:.2}x")
            }
        };
        format!(
            "p50 {}, p99 {} ({} blocks)",
            range(|r| r.p50),
            range(|r| r.p99),
            self.block_ratios.len()
        )
    }
}

impl BenchFile {
    /// The key table: for each cell, the stack's p50/p99/p99.9/max next to the baseline's and
    /// their ratio, as Markdown.
    pub fn key_table_markdown(&self) -> String {
        let mut out = String::from(
            "| cell | metric | stack p50 / p99 / p99.9 / max (us) | baseline | baseline p50 / p99 / p99.9 / max (us) | ratio p50 / p99 / p99.9 / max | spread over the blocks | goals |\n|---|---|---|---|---|---|---|---|\n",
        );
        for cell in &self.cells {
            for c in &cell.comparisons {
                let (s, b, r) = (&c.stack, &c.baseline, &c.ratio);
                let goals = c
                    .goals
                    .iter()
                    .map(|g| {
                        format!(
                            "{} <= {}x: {}",
                            g.percentile,
                            g.limit,
                            if g.met { "met" } else { "**not met**" }
                        )
                    })
                    .collect::<Vec<_>>()
                    .join("; ");
                let _ = writeln!(
                    out,
                    "| {} | {} | {} / {} / {} / {} | `{}` | {} / {} / {} / {} | {} / {} / {} / {} | {} | {} |",
                    cell.name,
                    c.metric,
                    us(s.p50_ns),
                    us(s.p99_ns),
                    us(s.p999_ns),
                    us(s.max_ns),
                    c.baseline_histogram,
                    us(b.p50_ns),
                    us(b.p99_ns),
                    us(b.p999_ns),
                    us(b.max_ns),
                    ratio(r.p50),
                    ratio(r.p99),
                    ratio(r.p999),
                    ratio(r.max),
                    c.spread(),
                    goals
                );
            }
        }
        out
    }

    /// The key table as fixed-width text, for the terminal.
    pub fn key_table_text(&self) -> String {
        let mut out = format!(
            "{:<30} {:<22} {:>34} {:>34} {:>30}\n",
            "cell",
            "metric",
            "stack p50/p99/p99.9/max us",
            "baseline p50/p99/p99.9/max us",
            "ratio p50/p99/p99.9/max"
        );
        for cell in &self.cells {
            for c in &cell.comparisons {
                let (s, b, r) = (&c.stack, &c.baseline, &c.ratio);
                let _ = writeln!(
                    out,
                    "{:<30} {:<22} {:>34} {:>34} {:>30}",
                    cell.name,
                    c.metric,
                    format!(
                        "{}/{}/{}/{}",
                        us(s.p50_ns),
                        us(s.p99_ns),
                        us(s.p999_ns),
                        us(s.max_ns)
                    ),
                    format!(
                        "{}/{}/{}/{}",
                        us(b.p50_ns),
                        us(b.p99_ns),
                        us(b.p999_ns),
                        us(b.max_ns)
                    ),
                    format!(
                        "{}/{}/{}/{}",
                        ratio(r.p50),
                        ratio(r.p99),
                        ratio(r.p999),
                        ratio(r.max)
                    ),
                );
                if c.block_ratios.len() > 1 {
                    let _ = writeln!(out, "{:<30}   spread: {}", "", c.spread());
                }
                for g in &c.goals {
                    let _ = writeln!(
                        out,
                        "{:<30}   goal: {} -> {} ({})",
                        "",
                        g.description,
                        if g.met { "met" } else { "NOT met" },
                        ratio(g.ratio)
                    );
                }
            }
        }
        out
    }
}

/// Reads `bench.json`.
pub fn read_bench(dir: &Path) -> Result<BenchFile, ReportError> {
    let path = dir.join("bench.json");
    let bytes = std::fs::read(&path).map_err(|source| ReportError::Read {
        path: path.clone(),
        source,
    })?;
    serde_json::from_slice(&bytes).map_err(|e| ReportError::Format {
        path,
        message: e.to_string(),
    })
}

/// Renders a bench directory: one report per cell (in the cell's run directory), and
/// `report.md` at the top with the machine, the key table and links to the cells.
pub fn render_bench(dir: &Path, out: Option<&Path>) -> Result<Rendered, ReportError> {
    let bench = read_bench(dir)?;
    let out_dir = out.unwrap_or(dir).to_owned();
    let mut figures = Vec::new();
    let mut md = format!("# wmr-bench report: `{}`\n\n", dir.display());
    let _ = writeln!(md, "Command: `{}`\n", bench.command);
    md.push_str("## Machine\n\n");
    md.push_str(&crate::machine_block(&bench.machine, true));
    let _ = writeln!(
        md,
        "\ncyclictest: {}; stress-ng: {}.\n",
        bench
            .cyclictest
            .as_deref()
            .unwrap_or("not installed (the built-in loop is the baseline)"),
        bench
            .stress_ng
            .as_deref()
            .unwrap_or("not installed (the built-in hog loads the CPUs)")
    );
    md.push_str("## Key table\n\n");
    md.push_str(&bench.key_table_markdown());
    md.push_str("\n## Raw iceoryx2 one-way hop\n\n| wake-up | count | p50 | p99 | p99.9 | max (us) |\n|---|---|---|---|---|---|\n");
    for (mode, p) in &bench.pingpong {
        let _ = writeln!(
            md,
            "| {mode} | {} | {} | {} | {} | {} |",
            p.count,
            us(p.p50_ns),
            us(p.p99_ns),
            us(p.p999_ns),
            us(p.max_ns)
        );
    }
    md.push_str("\n## Cells\n\n");
    for cell in &bench.cells {
        let run_dir = dir.join(&cell.run_dir);
        let cell_out = out.map(|o| o.join(&cell.run_dir));
        if let Some(cell_out) = &cell_out {
            wmr_rundir::private_dir::prepare_private_dir(cell_out)?;
        }
        let rendered = crate::render_run(&run_dir, cell_out.as_deref())?;
        figures.extend(rendered.figures);
        let _ = writeln!(
            md,
            "- [{}]({}/report.md): load {} ({}), {}, trigger {}, {}, {} s; deadline misses `{}`, allocations per cycle `{}`",
            cell.name,
            cell.run_dir,
            cell.load,
            cell.load_source,
            cell.policy,
            cell.trigger,
            if cell.pinning.is_empty() {
                if cell.pinned { "pinned" } else { "not pinned" }
            } else {
                cell.pinning.as_str()
            },
            cell.duration_s,
            serde_json::to_string(&cell.deadline_misses).unwrap_or_default(),
            serde_json::to_string(&cell.allocations_per_cycle).unwrap_or_default()
        );
    }
    Rendered::write(&out_dir, md, figures)
}
