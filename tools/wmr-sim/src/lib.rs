//! The deterministic offline closed-loop simulator: the plant and controller libraries stepped at
//! the control period in one thread, with no wall clock. The same scenario always gives the same
//! numbers, bit for bit; the real-time stack's lockstep mode must reproduce them.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use serde::Serialize;
use wmr_config::Scenario;
use wmr_controller::ControlOutput;
use wmr_plant::PlantState;
use wmr_shared_types::record::TrajectoryRow;
use wmr_shared_types::{ControllerTelemetry, controller_flags};

/// Figures of one closed-loop run, written as `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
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
    /// `IAE_i = h sum_k |e_v,i,k|` (paper eq. 25), `[m, rad]`.
    pub iae: [f64; 2],
    /// `ISE_i = h sum_k e_v,i,k^2`.
    pub ise: [f64; 2],
    /// Largest `|u_r|` or `|u_l|` over the run, V.
    pub max_abs_voltage_v: f64,
    /// Pose error `[e_x_m, e_y_m, e_phi_rad]` at the last tick.
    pub final_pose_error: [f64; 3],
    /// Velocity error `e_v` at the last tick `[m/s, rad/s]`.
    pub final_velocity_error: [f64; 2],
    /// Eq. 11's `V0` at the last tick.
    pub final_v0: f64,
    /// Largest `|e_x|, |e_y|, |e_phi|` over the second half of the run.
    pub max_abs_pose_error_second_half: [f64; 3],
    /// Total variation of each voltage per second, `sum_k |u_k - u_(k-1)| / duration`, V/s.
    pub chattering_v_per_s: [f64; 2],
    /// Chattering index, `mean_k |u_k - u_(k-1)|`, V.
    pub chattering_index_v: [f64; 2],
    /// Ticks at which the controller gave its safe output (non-finite or invalid input).
    pub safe_output_ticks: u64,
    /// Ticks at which the voltage was saturated (anti-windup active).
    pub saturated_ticks: u64,
    /// Wall time of the closed-loop simulation alone (no file output), s.
    pub wall_time_s: f64,
    /// Simulated time / wall time.
    pub real_time_factor: f64,
}

/// A finished run: every row and the figures.
#[derive(Debug, Clone)]
pub struct SimRun {
    /// One row per tick.
    pub rows: Vec<TrajectoryRow>,
    /// The figures.
    pub summary: Summary,
}

/// The row for tick `tick`: the state before `u_k` and the controller's output from it, built
/// through the same telemetry record the real-time controller publishes (so that a lockstep run
/// of the processes and this simulator write identical rows).
pub fn trajectory_row(
    tick: u64,
    period_s: f64,
    state: &PlantState,
    out: &ControlOutput,
) -> TrajectoryRow {
    let mut telemetry = ControllerTelemetry::default();
    out.fill_telemetry(tick, state.pose, state.velocity, &mut telemetry);
    TrajectoryRow::from_telemetry(&telemetry, period_s)
}

/// Runs the closed loop of `scenario` for `duration_s` (rounded to whole ticks).
pub fn simulate(scenario: &Scenario, duration_s: f64) -> anyhow::Result<SimRun> {
    anyhow::ensure!(
        duration_s.is_finite() && duration_s > 0.0,
        "duration = {duration_s} s is not allowed: expected a finite number of seconds > 0"
    );
    let mut plant = scenario
        .build_plant()
        .with_context(|| format!("building the plant of scenario {}", scenario.name))?;
    let mut controller = scenario
        .build_controller()
        .with_context(|| format!("building the controller of scenario {}", scenario.name))?;
    let h = scenario.timing.period_s;
    let steps = scenario.timing.ticks(duration_s);
    anyhow::ensure!(
        steps > 0,
        "duration = {duration_s} s is shorter than one period"
    );
    let capacity = usize::try_from(steps).context("duration too long for this machine")?;
    let mut rows = Vec::with_capacity(capacity);
    let mut last_output = ControlOutput::default();
    let mut counts = FlagCounts::default();

    let start = Instant::now();
    for k in 0..steps {
        let state = plant.state();
        last_output = controller.step(k, state.pose, state.velocity);
        counts.add(last_output.flags);
        rows.push(trajectory_row(k, h, &state, &last_output));
        plant.advance(last_output.voltage_v, 1);
    }
    let wall_time_s = start.elapsed().as_secs_f64();
    let summary = summarise(scenario, &rows, &last_output, counts, wall_time_s);
    Ok(SimRun { rows, summary })
}

/// How many ticks carried each flag of interest.
#[derive(Debug, Clone, Copy, Default)]
struct FlagCounts {
    safe_output: u64,
    saturated: u64,
}

impl FlagCounts {
    fn add(&mut self, flags: u32) {
        self.safe_output += u64::from(flags & controller_flags::SAFE_OUTPUT != 0);
        self.saturated += u64::from(flags & controller_flags::SATURATED != 0);
    }
}

fn summarise(
    scenario: &Scenario,
    rows: &[TrajectoryRow],
    last: &ControlOutput,
    counts: FlagCounts,
    wall_time_s: f64,
) -> Summary {
    let h = scenario.timing.period_s;
    let steps = rows.len() as u64;
    let duration_s = steps as f64 * h;
    let mut iae = [0.0; 2];
    let mut ise = [0.0; 2];
    let mut variation = [0.0; 2];
    let mut max_abs_voltage_v: f64 = 0.0;
    let mut max_second_half = [0.0f64; 3];
    for (k, row) in rows.iter().enumerate() {
        let e_v = [row.v_c - row.v, row.w_c - row.w];
        for i in 0..2 {
            iae[i] += h * e_v[i].abs();
            ise[i] += h * e_v[i] * e_v[i];
        }
        max_abs_voltage_v = max_abs_voltage_v.max(row.u_r.abs()).max(row.u_l.abs());
        if k > 0 {
            let previous = &rows[k - 1];
            variation[0] += (row.u_r - previous.u_r).abs();
            variation[1] += (row.u_l - previous.u_l).abs();
        }
        if 2 * k >= rows.len() {
            for (m, e) in max_second_half
                .iter_mut()
                .zip([row.e_x, row.e_y, row.e_phi])
            {
                *m = m.max(e.abs());
            }
        }
    }
    let transitions = (steps.saturating_sub(1)).max(1) as f64;
    Summary {
        scenario: scenario.name.clone(),
        law: scenario.controller.law.name().to_owned(),
        duration_s,
        period_s: h,
        steps,
        iae,
        ise,
        max_abs_voltage_v,
        final_pose_error: last.kinematic.pose_error,
        final_velocity_error: last.velocity_error,
        final_v0: scenario
            .controller
            .kinematic_gains()
            .lyapunov_v0(&last.kinematic.pose_error),
        max_abs_pose_error_second_half: max_second_half,
        chattering_v_per_s: [variation[0] / duration_s, variation[1] / duration_s],
        chattering_index_v: [variation[0] / transitions, variation[1] / transitions],
        safe_output_ticks: counts.safe_output,
        saturated_ticks: counts.saturated,
        wall_time_s,
        real_time_factor: duration_s / wall_time_s.max(1e-12),
    }
}

/// Writes `trajectory.csv` and `summary.json` into `dir` (created if needed).
pub fn write_run(run: &SimRun, dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("creating run directory {}", dir.display()))?;
    let csv_path = dir.join("trajectory.csv");
    let mut writer = csv::Writer::from_path(&csv_path)
        .with_context(|| format!("creating {}", csv_path.display()))?;
    for row in &run.rows {
        writer
            .serialize(row)
            .with_context(|| format!("writing {}", csv_path.display()))?;
    }
    writer
        .flush()
        .with_context(|| format!("writing {}", csv_path.display()))?;
    let json_path = dir.join("summary.json");
    let json = serde_json::to_string_pretty(&run.summary).context("encoding summary.json")?;
    std::fs::write(&json_path, json + "\n")
        .with_context(|| format!("writing {}", json_path.display()))?;
    Ok(())
}
