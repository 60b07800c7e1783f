//! Robustness sweeps: many closed-loop runs of one base scenario with the controller's model (or
//! the robot) changed, on every core, from a spec (`config/sweeps/*.toml`):
//!
//! ```toml
//! scenario = "paper"            # or config = "file.toml" (relative to the spec)
//! laws = ["asmc", "asmc-robust"]
//! duration_s = 100.0            # default: the scenario's
//! [grid]                        # one or two parameters over ranges
//! parameters = [{ name = "controller_model.k_e_v_s_rad", from = 0.9, to = 1.1, steps = 21 }]
//! # or
//! [monte_carlo]                 # every listed parameter times 1 + U(-bound, bound)
//! samples = 1000
//! seed = 1
//! bounds = { "controller_model.k_e_v_s_rad" = 0.1, "robot.mass_kg" = 0.1 }
//! ```
//!
//! A parameter is either a factor on the base scenario's value: `robot.<key>` (the plant's
//! robot), `controller_model.<key>` (the nominal model the law inverts, the robot's where the
//! scenario has none), `<key>` one of [`PARAMETER_KEYS`], or `disturbance.amplitude` (every
//! disturbance term's amplitude); or an absolute value of what the loop adds
//! ([`crate::Perturbations`], zero in the base): one of [`PERTURBATION_KEYS`]. A Monte-Carlo draws
//! a factor as `1 + U(-bound, bound)` and an absolute value as `U(0, bound)` (an integer for the
//! latency). Each run is one row of `sweep.csv`; `summary.json` gives per law the fraction that
//! tracked and the IAE percentiles. Same spec, same files, whatever `--jobs`: the runs are
//! numbered and written in order, and each sample's noise has its own seeded stream.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::Context;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use wmr_config::Scenario;
use wmr_controller::DynamicLaw;
use wmr_plant::{DisturbanceSpec, LANES, RobotParams};

use crate::Summary;

/// The robot and model keys a sweep can change.
pub const PARAMETER_KEYS: [&str; 9] = RobotParams::FIELD_NAMES;

/// The factor on every disturbance term's amplitude (a sine's or step's amplitude, a noise's
/// standard deviation).
pub const DISTURBANCE_AMPLITUDE: &str = "disturbance.amplitude";

/// The absolute parameters of what the loop adds ([`crate::Perturbations`]), each zero in the
/// base scenario: the standard deviation of the measurement noise on x and y, on the heading, on
/// `v` and on `w`; the probability that the controller misses a tick; the command latency, ticks.
pub const PERTURBATION_KEYS: [&str; 6] = [
    "sensor.position_noise_m",
    "sensor.heading_noise_rad",
    "sensor.speed_noise_m_s",
    "sensor.turn_rate_noise_rad_s",
    "timing.missed_tick_probability",
    "timing.command_latency_ticks",
];

/// Largest command latency a sweep may set, ticks.
pub const MAX_COMMAND_LATENCY_TICKS: f64 = 1000.0;

/// The most runs one sweep may ask for (points x laws): about five hours at the 55 runs/s
/// measured on 2 jobs, and some 300 MB of samples and rows held until `sweep.csv` is written.
/// A larger study is several sweeps (`--shard I/N` splits one).
pub const MAX_SWEEP_RUNS: u64 = 1_000_000;

/// Bytes a run of a sweep holds until the end (its sample and its row), for the estimate a
/// refusal states.
const BYTES_PER_RUN: u64 = 320;

/// A sweep spec (the TOML file).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepSpec {
    /// Built-in base scenario (default `paper`).
    #[serde(default)]
    pub scenario: Option<String>,
    /// Base scenario file, relative to the spec.
    #[serde(default)]
    pub config: Option<PathBuf>,
    /// The laws to run each sample with.
    pub laws: Vec<DynamicLaw>,
    /// Simulated time of each run, s (default: the scenario's).
    #[serde(default)]
    pub duration_s: Option<f64>,
    /// A grid over one or two parameters.
    #[serde(default)]
    pub grid: Option<Grid>,
    /// A seeded Monte-Carlo.
    #[serde(default)]
    pub monte_carlo: Option<MonteCarlo>,
}

/// One or two parameters over ranges.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    /// The axes.
    pub parameters: Vec<Axis>,
    /// Seed of the perturbations' noise and missed ticks (ChaCha8; default 0).
    #[serde(default)]
    pub seed: u64,
}

/// One axis of a grid: `steps` values from `from` to `to` (factors, or absolute values for the
/// [`PERTURBATION_KEYS`]; the latency's are rounded to whole ticks).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Axis {
    /// A parameter name (module docs).
    pub name: String,
    /// First value.
    pub from: f64,
    /// Last value.
    pub to: f64,
    /// Values (>= 1; 1 gives `from` alone).
    pub steps: u32,
}

/// Every listed factor times `1 + U(-bound, bound)` and every absolute parameter `U(0, bound)`,
/// independently, `samples` times.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MonteCarlo {
    /// Samples (>= 1).
    pub samples: u32,
    /// Seed of the generator (ChaCha8), of the draws and of the perturbations' noise.
    pub seed: u64,
    /// Bound per parameter: relative for a factor (0 <= bound < 1; up to 1 for
    /// `disturbance.amplitude`), the largest value for an absolute parameter.
    pub bounds: BTreeMap<String, f64>,
}

/// A spec that cannot run, naming the key.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SweepError {
    /// A parameter name that is not `robot.<key>` or `controller_model.<key>`.
    #[error(
        "{key}: unknown parameter {name:?}: expected robot.<key> or controller_model.<key> (<key> one of {keys}), disturbance.amplitude, or one of {perturbations}"
    )]
    UnknownParameter {
        /// Where it was found.
        key: String,
        /// The name.
        name: String,
        /// The robot keys allowed.
        keys: String,
        /// The perturbation keys allowed.
        perturbations: String,
    },
    /// A value out of its range.
    #[error("{key} = {value} is not allowed: expected {allowed}")]
    Invalid {
        /// The key.
        key: String,
        /// The value.
        value: f64,
        /// The allowed range.
        allowed: &'static str,
    },
    /// A sweep of more runs than [`MAX_SWEEP_RUNS`].
    #[error(
        "the sweep asks for {runs} runs (points x laws): at most {MAX_SWEEP_RUNS} are allowed \
         (this one would take about {hours:.0} h at 55 runs/s and hold about {megabytes:.0} MB); \
         split it into several sweeps"
    )]
    TooLarge {
        /// Runs asked for.
        runs: u64,
        /// The time estimate, h.
        hours: f64,
        /// The memory estimate, MB.
        megabytes: f64,
    },
    /// A `--shard` that is not `I/N` with `0 <= I < N`.
    #[error("--shard {text} is not allowed: expected I/N with 0 <= I < N (slice I of N, from 0)")]
    Shard {
        /// What was given.
        text: String,
    },
    /// Neither or both of `[grid]` and `[monte_carlo]`.
    #[error("a sweep spec has exactly one of [grid] and [monte_carlo] ({found})")]
    Design {
        /// What was found.
        found: &'static str,
    },
}

/// The parameter `name` (validated): what it changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Parameter {
    /// A factor on a robot parameter of the plant (`model: false`) or of the controller's model.
    Robot { model: bool, key: usize },
    /// A factor on every disturbance term's amplitude.
    DisturbanceAmplitude,
    /// An absolute value of [`PERTURBATION_KEYS`]`[key]`.
    Perturbation { key: usize },
}

/// The latency, the one integer parameter.
const LATENCY: Parameter = Parameter::Perturbation { key: 5 };
/// The missed-tick probability.
const MISSED_TICKS: Parameter = Parameter::Perturbation { key: 4 };

fn parameter(key: &str, name: &str) -> Result<Parameter, SweepError> {
    let unknown = || SweepError::UnknownParameter {
        key: key.to_owned(),
        name: name.to_owned(),
        keys: PARAMETER_KEYS.join(", "),
        perturbations: PERTURBATION_KEYS.join(", "),
    };
    if name == DISTURBANCE_AMPLITUDE {
        return Ok(Parameter::DisturbanceAmplitude);
    }
    if let Some(key) = PERTURBATION_KEYS.iter().position(|k| *k == name) {
        return Ok(Parameter::Perturbation { key });
    }
    let (robot, field) = name.split_once('.').ok_or_else(unknown)?;
    let model = match robot {
        "robot" => false,
        "controller_model" => true,
        _ => return Err(unknown()),
    };
    let key = PARAMETER_KEYS
        .iter()
        .position(|k| *k == field)
        .ok_or_else(unknown)?;
    Ok(Parameter::Robot { model, key })
}

impl Parameter {
    /// Checks one value of a grid axis (`key` names it).
    fn check_value(self, key: &str, value: f64) -> Result<(), SweepError> {
        let (ok, allowed) = match self {
            Self::Robot { .. } => (
                value > 0.0,
                "a factor > 0 (the parameter must stay physical)",
            ),
            Self::DisturbanceAmplitude => (value >= 0.0, "a factor >= 0"),
            LATENCY => (
                (0.0..=MAX_COMMAND_LATENCY_TICKS).contains(&value) && value.fract() == 0.0,
                "a whole number of ticks from 0 to 1000",
            ),
            MISSED_TICKS => ((0.0..=1.0).contains(&value), "a probability from 0 to 1"),
            Self::Perturbation { .. } => (value >= 0.0, "a standard deviation >= 0"),
        };
        if value.is_finite() && ok {
            Ok(())
        } else {
            Err(SweepError::Invalid {
                key: key.to_owned(),
                value,
                allowed,
            })
        }
    }

    /// Checks a Monte-Carlo bound (`key` names it).
    fn check_bound(self, key: &str, bound: f64) -> Result<(), SweepError> {
        let (ok, allowed) = match self {
            Self::Robot { .. } => (
                (0.0..1.0).contains(&bound),
                "a relative bound 0 <= bound < 1 (beyond, a parameter can reach 0 or less)",
            ),
            Self::DisturbanceAmplitude => (
                (0.0..=1.0).contains(&bound),
                "a relative bound 0 <= bound <= 1 (an amplitude from 0 to twice the scenario's)",
            ),
            LATENCY => (
                (0.0..=MAX_COMMAND_LATENCY_TICKS).contains(&bound) && bound.fract() == 0.0,
                "the largest latency, a whole number of ticks from 0 to 1000",
            ),
            MISSED_TICKS => (
                (0.0..=1.0).contains(&bound),
                "the largest probability, from 0 to 1",
            ),
            Self::Perturbation { .. } => (bound >= 0.0, "the largest standard deviation, >= 0"),
        };
        if bound.is_finite() && ok {
            Ok(())
        } else {
            Err(SweepError::Invalid {
                key: key.to_owned(),
                value: bound,
                allowed,
            })
        }
    }

    /// A Monte-Carlo draw within `bound`.
    fn draw(self, bound: f64, rng: &mut impl Rng) -> f64 {
        match self {
            _ if bound == 0.0 => self.base(),
            Self::Robot { .. } | Self::DisturbanceAmplitude => 1.0 + rng.gen_range(-bound..=bound),
            LATENCY => rng.gen_range(0..=bound as u32).into(),
            Self::Perturbation { .. } => rng.gen_range(0.0..=bound),
        }
    }

    /// The value that changes nothing: a factor of 1, an absolute 0.
    fn base(self) -> f64 {
        match self {
            Self::Robot { .. } | Self::DisturbanceAmplitude => 1.0,
            Self::Perturbation { .. } => 0.0,
        }
    }
}

fn field(params: &mut RobotParams, key: usize) -> &mut f64 {
    match key {
        0 => &mut params.d_m,
        1 => &mut params.b_m,
        2 => &mut params.r_m,
        3 => &mut params.mass_kg,
        4 => &mut params.inertia_kg_m2,
        5 => &mut params.gear_ratio,
        6 => &mut params.resistance_ohm,
        7 => &mut params.k_e_v_s_rad,
        _ => &mut params.k_tau_n_m_a,
    }
}

/// Scales every disturbance term of `specs` by `factor`.
fn scale_disturbance(specs: &mut [DisturbanceSpec], factor: f64) {
    for spec in specs {
        let amplitude = match spec {
            DisturbanceSpec::Sine { amplitude, .. } | DisturbanceSpec::Step { amplitude, .. } => {
                amplitude
            }
            DisturbanceSpec::Noise { std_dev, .. } => std_dev,
        };
        for a in amplitude {
            *a *= factor;
        }
    }
}

/// One run of a sweep: its number, the values applied, the law.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Run number (0, 1, ...), the row order.
    pub index: usize,
    /// The design point (grid point or Monte-Carlo draw) it runs: the laws of one point share
    /// its values and its noise.
    pub point: usize,
    /// The law.
    pub law: DynamicLaw,
    /// Value per parameter (a factor, or an absolute value), in the spec's parameter order.
    pub values: Vec<f64>,
}

/// A validated sweep: the base scenario, the parameters and every run.
#[derive(Debug, Clone)]
pub struct Sweep {
    /// The base scenario.
    pub base: Scenario,
    /// Simulated time of each run, s.
    pub duration_s: f64,
    /// Parameter names, the columns of `sweep.csv`.
    pub parameters: Vec<String>,
    parsed: Vec<Parameter>,
    /// Every run.
    pub samples: Vec<Sample>,
    /// Seed of the perturbations' noise (each design point has its own stream).
    seed: u64,
    /// A grid (else a Monte-Carlo).
    pub is_grid: bool,
}

impl Sweep {
    /// Reads and validates a spec file.
    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let spec: SweepSpec = toml::from_str(&text)
            .with_context(|| format!("{}: not a sweep spec", path.display()))?;
        let dir = path.parent().unwrap_or(Path::new("."));
        Self::new(&spec, dir).with_context(|| format!("{}", path.display()))
    }

    /// Validates `spec` (its `config` relative to `dir`).
    pub fn new(spec: &SweepSpec, dir: &Path) -> anyhow::Result<Self> {
        let config = spec.config.as_ref().map(|c| dir.join(c));
        let (base, _) = Scenario::load(config.as_deref(), spec.scenario.as_deref())?;
        let duration_s = spec.duration_s.unwrap_or(base.timing.duration_s);
        wmr_config::TimingConfig::check_duration("duration_s", duration_s)?;
        if spec.laws.is_empty() {
            return Err(SweepError::Invalid {
                key: "laws".into(),
                value: 0.0,
                allowed: "at least one law",
            }
            .into());
        }
        // The size first, before anything is allocated: a grid of 4e9 x 4e9 once aborted on a
        // 32 GB allocation.
        let points: u64 = match (&spec.grid, &spec.monte_carlo) {
            (Some(grid), None) => grid
                .parameters
                .iter()
                .map(|axis| u64::from(axis.steps))
                .try_fold(1u64, u64::checked_mul)
                .unwrap_or(u64::MAX),
            (None, Some(mc)) => u64::from(mc.samples),
            _ => 0,
        };
        let runs = points.saturating_mul(spec.laws.len() as u64);
        if runs > MAX_SWEEP_RUNS {
            return Err(SweepError::TooLarge {
                runs,
                hours: runs as f64 / 55.0 / 3600.0,
                megabytes: runs.saturating_mul(BYTES_PER_RUN) as f64 / 1e6,
            }
            .into());
        }
        let (design, seed): (Vec<Vec<f64>>, u64) = match (&spec.grid, &spec.monte_carlo) {
            (Some(grid), None) => (grid_design(grid)?, grid.seed),
            (None, Some(mc)) => (monte_carlo_design(mc)?, mc.seed),
            (None, None) => return Err(SweepError::Design { found: "neither" }.into()),
            (Some(_), Some(_)) => return Err(SweepError::Design { found: "both" }.into()),
        };
        let parameters: Vec<String> = match (&spec.grid, &spec.monte_carlo) {
            (Some(grid), _) => grid.parameters.iter().map(|a| a.name.clone()).collect(),
            (_, Some(mc)) => mc.bounds.keys().cloned().collect(),
            _ => Vec::new(),
        };
        let parsed = parameters
            .iter()
            .map(|name| parameter("parameters", name))
            .collect::<Result<Vec<_>, _>>()?;
        let mut samples = Vec::with_capacity(design.len() * spec.laws.len());
        for (point, values) in design.iter().enumerate() {
            for &law in &spec.laws {
                samples.push(Sample {
                    index: samples.len(),
                    point,
                    law,
                    values: values.clone(),
                });
            }
        }
        Ok(Self {
            base,
            duration_s,
            parameters,
            parsed,
            samples,
            seed,
            is_grid: spec.grid.is_some(),
        })
    }

    /// The scenario of `sample`.
    pub fn scenario(&self, sample: &Sample) -> Scenario {
        let mut s = self.base.clone();
        s.controller.law = sample.law;
        let mut model = *s.nominal_model();
        for (p, value) in self.parsed.iter().zip(&sample.values) {
            match *p {
                Parameter::Robot { model: true, key } => *field(&mut model, key) *= value,
                Parameter::Robot { model: false, key } => *field(&mut s.robot, key) *= value,
                Parameter::DisturbanceAmplitude => {
                    scale_disturbance(&mut s.plant.disturbance, *value);
                }
                Parameter::Perturbation { .. } => {}
            }
        }
        s.controller_model = Some(model);
        s
    }

    /// What the loop of `sample` adds between plant and controller.
    pub fn perturbations(&self, sample: &Sample) -> crate::Perturbations {
        let mut p = crate::Perturbations {
            seed: self.seed,
            // Stream 0 is the Monte-Carlo's draws.
            stream: sample.point as u64 + 1,
            ..crate::Perturbations::default()
        };
        for (parameter, value) in self.parsed.iter().zip(&sample.values) {
            let value = *value;
            match *parameter {
                Parameter::Perturbation { key: 0 } => p.pose_noise_std[..2].fill(value),
                Parameter::Perturbation { key: 1 } => p.pose_noise_std[2] = value,
                Parameter::Perturbation { key: 2 } => p.velocity_noise_std[0] = value,
                Parameter::Perturbation { key: 3 } => p.velocity_noise_std[1] = value,
                MISSED_TICKS => p.missed_tick_probability = value,
                LATENCY => p.command_latency_ticks = value as u32,
                _ => {}
            }
        }
        p
    }
}

fn grid_design(grid: &Grid) -> Result<Vec<Vec<f64>>, SweepError> {
    if !(1..=2).contains(&grid.parameters.len()) {
        return Err(SweepError::Invalid {
            key: "grid.parameters".into(),
            value: grid.parameters.len() as f64,
            allowed: "one or two parameters",
        });
    }
    let mut axes = Vec::new();
    for (i, axis) in grid.parameters.iter().enumerate() {
        let p = parameter(&format!("grid.parameters[{i}].name"), &axis.name)?;
        for (name, value) in [("from", axis.from), ("to", axis.to)] {
            p.check_value(&format!("grid.parameters[{i}].{name}"), value)?;
        }
        if axis.steps == 0 {
            return Err(SweepError::Invalid {
                key: format!("grid.parameters[{i}].steps"),
                value: 0.0,
                allowed: "at least 1 step (an empty range runs nothing)",
            });
        }
        let n = axis.steps;
        axes.push(
            (0..n)
                .map(|k| {
                    let value = if n == 1 {
                        axis.from
                    } else {
                        axis.from + (axis.to - axis.from) * f64::from(k) / f64::from(n - 1)
                    };
                    if p == LATENCY { value.round() } else { value }
                })
                .collect::<Vec<f64>>(),
        );
    }
    let mut out = Vec::new();
    match axes.as_slice() {
        [a] => out.extend(a.iter().map(|x| vec![*x])),
        [a, b] => {
            for x in a {
                for y in b {
                    out.push(vec![*x, *y]);
                }
            }
        }
        _ => {}
    }
    Ok(out)
}

fn monte_carlo_design(mc: &MonteCarlo) -> Result<Vec<Vec<f64>>, SweepError> {
    if mc.samples == 0 {
        return Err(SweepError::Invalid {
            key: "monte_carlo.samples".into(),
            value: 0.0,
            allowed: "at least 1 sample",
        });
    }
    if mc.bounds.is_empty() {
        return Err(SweepError::Invalid {
            key: "monte_carlo.bounds".into(),
            value: 0.0,
            allowed: "at least one parameter",
        });
    }
    let mut parsed = Vec::with_capacity(mc.bounds.len());
    for (name, bound) in &mc.bounds {
        let key = format!("monte_carlo.bounds.{name:?}");
        let p = parameter(&key, name)?;
        p.check_bound(&key, *bound)?;
        parsed.push((p, *bound));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(mc.seed);
    Ok((0..mc.samples)
        .map(|_| parsed.iter().map(|(p, b)| p.draw(*b, &mut rng)).collect())
        .collect())
}

/// One row of `sweep.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepRow {
    /// Run number.
    pub index: usize,
    /// Law.
    pub law: String,
    /// Values (factors or absolute), in the columns' order.
    pub values: Vec<f64>,
    /// IAE of `e_v`, both channels.
    pub iae_1: f64,
    /// IAE, second channel.
    pub iae_2: f64,
    /// ISE, first channel.
    pub ise_1: f64,
    /// ISE, second channel.
    pub ise_2: f64,
    /// Largest abs(u), V.
    pub max_abs_voltage_v: f64,
    /// Time the controller clamped its voltage at the actuator limit, s.
    pub saturated_s: f64,
    /// Time the safe output was in force, s.
    pub safe_output_s: f64,
    /// Final pose error norm, m (NaN when it did not track).
    pub final_position_error_m: f64,
    /// The run diverged ([`diverged`]).
    pub diverged: bool,
}

/// One slice of a sweep: the runs whose number is `index` modulo `of` (`0 <= index < of`), so
/// that a batch scheduler (a Slurm job array, a Kubernetes indexed Job) runs a large sweep as
/// `of` independent jobs; `merge` joins their directories.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// This slice, from 0.
    pub index: usize,
    /// Slices in all (>= 1).
    pub of: usize,
}

impl Shard {
    /// The whole sweep.
    pub const WHOLE: Self = Self { index: 0, of: 1 };

    /// Parses `I/N` (`--shard`).
    pub fn parse(text: &str) -> Result<Self, SweepError> {
        let invalid = || SweepError::Shard {
            text: text.to_owned(),
        };
        let (i, n) = text.split_once('/').ok_or_else(invalid)?;
        let (index, of) = (
            i.trim().parse().map_err(|_| invalid())?,
            n.trim().parse().map_err(|_| invalid())?,
        );
        if of == 0 || index >= of {
            return Err(invalid());
        }
        Ok(Self { index, of })
    }

    fn has(&self, run: usize) -> bool {
        run % self.of == self.index
    }
}

/// Runs every sample of `sweep` on `jobs` threads; rows in sample order.
pub fn run(sweep: &Sweep, jobs: usize) -> anyhow::Result<Vec<SweepRow>> {
    run_shard(sweep, jobs, Shard::WHOLE, &|| {})
}

/// Runs in the slice `shard` of `sweep`.
pub fn runs_in(sweep: &Sweep, shard: Shard) -> usize {
    sweep.samples.iter().filter(|s| shard.has(s.index)).count()
}

/// Runs the samples of one slice of `sweep` on `jobs` threads, calling `done` after each run (a
/// progress bar); rows in sample order.
pub fn run_shard(
    sweep: &Sweep,
    jobs: usize,
    shard: Shard,
    done: &(dyn Fn() + Sync),
) -> anyhow::Result<Vec<SweepRow>> {
    let mine: Vec<&Sample> = sweep
        .samples
        .iter()
        .filter(|s| shard.has(s.index))
        .collect();
    let next = AtomicUsize::new(0);
    let block_runs = block_runs(mine.len(), jobs);
    let references = References::default();
    let results: Mutex<Vec<Option<anyhow::Result<SweepRow>>>> =
        Mutex::new((0..mine.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..jobs.max(1) {
            scope.spawn(|| {
                loop {
                    let block = next.fetch_add(1, Ordering::Relaxed);
                    let first = block * block_runs;
                    let Some(samples) = mine.get(first..mine.len().min(first + block_runs)) else {
                        return;
                    };
                    let rows = run_block(sweep, samples, &references);
                    if let Ok(mut results) = results.lock() {
                        for (i, row) in rows.into_iter().enumerate() {
                            results[first + i] = Some(row);
                        }
                    }
                    samples.iter().for_each(|_| done());
                }
            });
        }
    });
    let results = results
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a sweep worker panicked"))?;
    results
        .into_iter()
        .enumerate()
        .map(|(i, r)| r.unwrap_or_else(|| Err(anyhow::anyhow!("run {i} did not run"))))
        .collect()
}

/// Runs a worker takes at a time: groups of [`LANES`] runs side by side, whose references are
/// integrated together (a Monte-Carlo over `d_m` needs one per sample). Up to four groups, fewer
/// when that leaves each worker at least four blocks (the last blocks then balance the load).
fn block_runs(runs: usize, jobs: usize) -> usize {
    (runs / (4 * jobs.max(1))).clamp(LANES, 4 * LANES) / LANES * LANES
}

/// The reference tables of a sweep, one per point-C offset of the controller's model (the only
/// thing of the reference a sweep changes), each integrated once; the last
/// [`KEPT_REFERENCES`] only (a Monte-Carlo over `d_m` makes one per sample, used by its laws).
type References =
    Mutex<std::collections::VecDeque<(u64, std::sync::Arc<wmr_controller::ReferenceTable>)>>;

/// Reference tables a sweep keeps (2.4 MB each for 100 s at 1 kHz).
const KEPT_REFERENCES: usize = 16;

/// The reference table of each scenario (same base, so same reference, period and sub-steps;
/// they differ in the model's `d_m` only): from `references` where kept, the others integrated
/// together ([`wmr_controller::ReferenceTable::for_offsets`]) and kept.
fn references_for(
    sweep: &Sweep,
    scenarios: &[Scenario],
    references: &References,
) -> anyhow::Result<Vec<std::sync::Arc<wmr_controller::ReferenceTable>>> {
    let offset = |scenario: &Scenario| scenario.nominal_model().d_m;
    let kept = |d_m: f64| {
        references.lock().ok().and_then(|kept| {
            kept.iter()
                .find(|(key, _)| *key == d_m.to_bits())
                .map(|(_, table)| table.clone())
        })
    };
    let mut missing: Vec<f64> = Vec::new();
    for scenario in scenarios {
        let d_m = offset(scenario);
        if kept(d_m).is_none() && !missing.iter().any(|m| m.to_bits() == d_m.to_bits()) {
            missing.push(d_m);
        }
    }
    let mut made = Vec::new();
    if let Some(base) = scenarios.first().filter(|_| !missing.is_empty()) {
        let ticks = (sweep.duration_s / base.timing.period_s).ceil() as u64 + 1;
        let tables = wmr_controller::ReferenceTable::for_offsets(
            &base.reference,
            &missing,
            base.timing.period_s,
            base.plant.substeps,
            ticks,
        )?;
        for (d_m, table) in missing.iter().zip(tables) {
            let table = std::sync::Arc::new(table);
            if let Ok(mut kept) = references.lock() {
                if kept.len() >= KEPT_REFERENCES {
                    kept.pop_front();
                }
                kept.push_back((d_m.to_bits(), table.clone()));
            }
            made.push((d_m.to_bits(), table));
        }
    }
    scenarios
        .iter()
        .map(|scenario| {
            let key = offset(scenario).to_bits();
            made.iter()
                .find(|(k, _)| *k == key)
                .map(|(_, table)| table.clone())
                .or_else(|| kept(offset(scenario)))
                .context("a reference table of the sweep went missing")
        })
        .collect()
}

/// Runs a block of samples: their references integrated together, then [`LANES`] runs at a
/// time side by side ([`crate::simulate_lanes`]). Where runs cannot share lanes, or one fails,
/// each runs alone (so that an error names its run).
fn run_block(
    sweep: &Sweep,
    samples: &[&Sample],
    references: &References,
) -> Vec<anyhow::Result<SweepRow>> {
    let alone = |samples: &[&Sample]| -> Vec<anyhow::Result<SweepRow>> {
        samples
            .iter()
            .map(|sample| run_one(sweep, sample, references))
            .collect()
    };
    let scenarios: Vec<Scenario> = samples.iter().map(|s| sweep.scenario(s)).collect();
    let Ok(tables) = references_for(sweep, &scenarios, references) else {
        return alone(samples);
    };
    let mut rows = Vec::with_capacity(samples.len());
    for (group, first) in samples.chunks(LANES).zip((0..).step_by(LANES)) {
        let scenarios = &scenarios[first..first + group.len()];
        let runs: Vec<(&Scenario, crate::RunOptions<'_>)> = group
            .iter()
            .zip(scenarios)
            .zip(&tables[first..])
            .map(|((sample, scenario), table)| {
                let options = crate::RunOptions {
                    reference: Some(table),
                    perturbations: sweep.perturbations(sample),
                    ..crate::RunOptions::default()
                };
                (scenario, options)
            })
            .collect();
        // simulate_lanes refuses runs whose plants cannot share lanes.
        match crate::simulate_lanes(&runs, sweep.duration_s) {
            Ok(summaries) => rows.extend(
                group
                    .iter()
                    .zip(&summaries)
                    .map(|(sample, s)| Ok(row_of(sample, s))),
            ),
            Err(_) => rows.extend(alone(group)),
        }
    }
    rows
}

fn run_one(sweep: &Sweep, sample: &Sample, references: &References) -> anyhow::Result<SweepRow> {
    let scenario = sweep.scenario(sample);
    let reference = references_for(sweep, std::slice::from_ref(&scenario), references)?
        .pop()
        .context("no reference table")?;
    // Rows are not kept: a sweep writes one line per run.
    let options = crate::RunOptions {
        reference: Some(&reference),
        perturbations: sweep.perturbations(sample),
        ..crate::RunOptions::default()
    };
    let s: Summary = crate::simulate_with(&scenario, sweep.duration_s, &options, |_| Ok(()))
        .with_context(|| format!("run {}", sample.index))?;
    Ok(row_of(sample, &s))
}

/// The row of `sweep.csv` of a run.
fn row_of(sample: &Sample, s: &Summary) -> SweepRow {
    SweepRow {
        index: sample.index,
        law: sample.law.name().to_owned(),
        values: sample.values.clone(),
        iae_1: s.iae[0],
        iae_2: s.iae[1],
        ise_1: s.ise[0],
        ise_2: s.ise[1],
        max_abs_voltage_v: s.max_abs_voltage_v,
        saturated_s: s.saturated_ticks as f64 * s.period_s,
        safe_output_s: s.safe_output_ticks as f64 * s.period_s,
        final_position_error_m: s.final_pose_error[0].hypot(s.final_pose_error[1]),
        diverged: diverged(s),
    }
}

/// Runs run `index` of `sweep` in full into `dir` (`trajectory.csv`, `summary.json`, as
/// `wmr-sim` writes them), to look at one run of a sweep (its worst, say) closely: the same
/// figures as its row of `sweep.csv`. Returns the run's scenario (its perturbations are not part
/// of it) and summary.
pub fn write_one(sweep: &Sweep, index: usize, dir: &Path) -> anyhow::Result<(Scenario, Summary)> {
    let sample = sweep.samples.get(index).with_context(|| {
        format!(
            "--run {index} is not allowed: expected a run number below {}",
            sweep.samples.len()
        )
    })?;
    let scenario = sweep.scenario(sample);
    let options = crate::RunOptions {
        perturbations: sweep.perturbations(sample),
        ..crate::RunOptions::default()
    };
    let summary = crate::simulate_to_dir_with(&scenario, sweep.duration_s, &options, dir)?;
    Ok((scenario, summary))
}

/// A pose error in the second half of a run this large (0.5 m, or 0.5 rad) is a lost robot.
pub const DIVERGED_POSE_ERROR: f64 = 0.5;

/// Whether a run diverged: it did not track to the end (`tracking` not `tracked`: a non-finite
/// output or input made the controller send the safe output), or its pose error in the second
/// half reached [`DIVERGED_POSE_ERROR`].
pub fn diverged(s: &Summary) -> bool {
    s.tracking != "tracked"
        || !s
            .max_abs_pose_error_second_half
            .iter()
            .all(|e| e.abs() < DIVERGED_POSE_ERROR)
}

/// Per law: how many tracked, and the IAE percentiles of those that did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LawSummary {
    /// Runs.
    pub runs: usize,
    /// Fraction that tracked.
    pub fraction_stable: f64,
    /// IAE (first channel) p50, p90, max over the runs that tracked (NaN: none did).
    pub iae_1_p50_p90_max: [f64; 3],
    /// The first run that diverged, else the one with the largest IAE (first channel).
    pub worst: Option<WorstRun>,
}

/// A sweep's worst run of one law.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WorstRun {
    /// Its number (the row of `sweep.csv`).
    pub index: usize,
    /// Whether it diverged.
    pub diverged: bool,
    /// Its value per parameter.
    pub values: BTreeMap<String, f64>,
}

/// Reads the rows of a `sweep.csv` written for `sweep` (a shard's), checking its columns.
pub fn read_rows(sweep: &Sweep, path: &Path) -> anyhow::Result<Vec<SweepRow>> {
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    let header = reader
        .headers()
        .with_context(|| format!("reading {}", path.display()))?
        .clone();
    let expected = columns(sweep);
    anyhow::ensure!(
        header.iter().eq(expected.iter().map(String::as_str)),
        "{}: its columns ({}) are not this spec's ({}): a shard of another sweep",
        path.display(),
        header.iter().collect::<Vec<_>>().join(","),
        expected.join(",")
    );
    let p = sweep.parameters.len();
    let mut rows = Vec::new();
    for (line, record) in reader.records().enumerate() {
        let record = record.with_context(|| format!("{}: row {}", path.display(), line + 1))?;
        let field = |i: usize| -> anyhow::Result<&str> {
            record.get(i).with_context(|| {
                format!("{}: row {}: column {i} missing", path.display(), line + 1)
            })
        };
        let number = |i: usize| -> anyhow::Result<f64> {
            field(i)?.parse::<f64>().with_context(|| {
                format!(
                    "{}: row {}: column {}",
                    path.display(),
                    line + 1,
                    expected[i]
                )
            })
        };
        rows.push(SweepRow {
            index: field(0)?
                .parse()
                .with_context(|| format!("{}: row {}: index", path.display(), line + 1))?,
            law: field(1)?.to_owned(),
            values: (0..p)
                .map(|i| number(2 + i))
                .collect::<anyhow::Result<_>>()?,
            iae_1: number(2 + p)?,
            iae_2: number(3 + p)?,
            ise_1: number(4 + p)?,
            ise_2: number(5 + p)?,
            max_abs_voltage_v: number(6 + p)?,
            saturated_s: number(7 + p)?,
            safe_output_s: number(8 + p)?,
            final_position_error_m: number(9 + p)?,
            diverged: field(10 + p)? == "true",
        });
    }
    Ok(rows)
}

/// Joins the `sweep.csv` of every shard directory: each run of `sweep` exactly once.
pub fn merge(sweep: &Sweep, shards: &[PathBuf]) -> anyhow::Result<Vec<SweepRow>> {
    let mut rows: Vec<Option<SweepRow>> = vec![None; sweep.samples.len()];
    for dir in shards {
        let path = dir.join("sweep.csv");
        for row in read_rows(sweep, &path)? {
            let index = row.index;
            let slot = rows.get_mut(index).with_context(|| {
                format!(
                    "{}: run {index} is not in this sweep ({} runs)",
                    path.display(),
                    sweep.samples.len()
                )
            })?;
            anyhow::ensure!(
                slot.is_none(),
                "{}: run {index} is in two shards",
                path.display()
            );
            *slot = Some(row);
        }
    }
    rows.into_iter()
        .enumerate()
        .map(|(i, r)| r.with_context(|| format!("run {i} is in no shard: a slice is missing")))
        .collect()
}

fn columns(sweep: &Sweep) -> Vec<String> {
    let mut header = vec!["index".to_owned(), "law".to_owned()];
    header.extend(sweep.parameters.iter().cloned());
    header.extend(
        [
            "iae_1",
            "iae_2",
            "ise_1",
            "ise_2",
            "max_abs_voltage_v",
            "saturated_s",
            "safe_output_s",
            "final_position_error_m",
            "diverged",
        ]
        .map(String::from),
    );
    header
}

/// Writes `sweep.csv` and `summary.json` into `out`.
pub fn write(sweep: &Sweep, rows: &[SweepRow], out: &Path) -> anyhow::Result<()> {
    wmr_rundir::private_dir::prepare_private_dir(out)?;
    let path = out.join("sweep.csv");
    let mut csv = csv::Writer::from_writer(
        wmr_rundir::private_dir::create_new(&path)
            .with_context(|| format!("creating {}", path.display()))?,
    );
    csv.write_record(columns(sweep))?;
    for r in rows {
        let mut record = vec![r.index.to_string(), r.law.clone()];
        record.extend(r.values.iter().map(|f| format!("{f}")));
        record.extend([
            format!("{}", r.iae_1),
            format!("{}", r.iae_2),
            format!("{}", r.ise_1),
            format!("{}", r.ise_2),
            format!("{}", r.max_abs_voltage_v),
            format!("{}", r.saturated_s),
            format!("{}", r.safe_output_s),
            format!("{}", r.final_position_error_m),
            r.diverged.to_string(),
        ]);
        csv.write_record(&record)?;
    }
    csv.flush()
        .with_context(|| format!("writing {}", path.display()))?;
    let mut laws: BTreeMap<String, LawSummary> = BTreeMap::new();
    for law in rows.iter().map(|r| r.law.clone()) {
        if laws.contains_key(&law) {
            continue;
        }
        let mine: Vec<&SweepRow> = rows.iter().filter(|r| r.law == law).collect();
        let mut iae: Vec<(f64, &SweepRow)> = mine
            .iter()
            .filter(|r| !r.diverged)
            .map(|r| (r.iae_1, *r))
            .collect();
        iae.sort_by(|a, b| a.0.total_cmp(&b.0));
        let pick = |q: f64| {
            iae.get(((iae.len() as f64 - 1.0) * q).round() as usize)
                .map_or(f64::NAN, |(v, _)| *v)
        };
        let worst = mine
            .iter()
            .find(|r| r.diverged)
            .copied()
            .or_else(|| iae.last().map(|(_, r)| *r))
            .map(|r| WorstRun {
                index: r.index,
                diverged: r.diverged,
                values: sweep
                    .parameters
                    .iter()
                    .cloned()
                    .zip(r.values.iter().copied())
                    .collect(),
            });
        laws.insert(
            law,
            LawSummary {
                runs: mine.len(),
                fraction_stable: iae.len() as f64 / mine.len().max(1) as f64,
                iae_1_p50_p90_max: [pick(0.5), pick(0.9), pick(1.0)],
                worst,
            },
        );
    }
    let summary = serde_json::json!({
        "scenario": sweep.base.name,
        "design": if sweep.is_grid { "grid" } else { "monte_carlo" },
        "duration_s": sweep.duration_s,
        "parameters": sweep.parameters,
        "runs": rows.len(),
        "laws": laws,
    });
    let path = out.join("summary.json");
    // serde_json writes a NaN (no run of a law tracked) as null.
    let text = serde_json::to_string_pretty(&summary).context("encoding summary.json")?;
    wmr_rundir::private_dir::replace_file(&path, (text + "\n").as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}
