//! The deterministic offline closed-loop simulator: the plant and controller libraries stepped at
//! the control period in one thread, with no wall clock. The same scenario always gives the same
//! numbers, bit for bit; the real-time stack's lockstep mode must reproduce them.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use wmr_config::{Scenario, TimingConfig};
use wmr_controller::ControlOutput;
use wmr_plant::{EnvelopeGuard, PlantState};
use wmr_rundir::mcap_log::{RunMetadata, RunRecorder};
use wmr_rundir::records::EnvelopeStop;
use wmr_shared_types::record::{
    TrajectoryRow, step_lost_tracking, tracking_verdict, verdict_has_figures, within_tracking_bound,
};
use wmr_shared_types::{
    ActuatorCommand, ControllerInput, ControllerTelemetry, Header, ProcessId, SensorSample,
    controller_call, controller_flags,
};

/// Figures of one closed-loop run, written as `summary.json` (the type lives with the other
/// run-directory records).
pub mod feasibility;
pub mod sweep;
pub use wmr_rundir::records::SimulationSummary as Summary;

/// A finished run: every row and the figures.
#[derive(Debug, Clone)]
pub struct SimRun {
    /// One row per tick.
    pub rows: Vec<TrajectoryRow>,
    /// The figures.
    pub summary: Summary,
}

/// Rows the streaming simulator computes before handing them on (and the most it keeps in
/// memory): 65536 rows, about 10 MB.
pub const CHUNK_ROWS: usize = 1 << 16;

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

/// Runs the closed loop of `scenario` for `duration_s` (rounded to whole ticks) and keeps every
/// row in memory (for tests and analysis; [`simulate_to_dir`] streams a run of any allowed length
/// to disk). Refused when the rows would not fit in memory.
pub fn simulate(scenario: &Scenario, duration_s: f64) -> anyhow::Result<SimRun> {
    let steps = checked_steps(scenario, duration_s)?;
    let mut rows = Vec::new();
    let bytes = steps as f64 * std::mem::size_of::<TrajectoryRow>() as f64;
    usize::try_from(steps)
        .ok()
        .and_then(|n| rows.try_reserve_exact(n).ok())
        .with_context(|| {
            format!(
                "duration = {duration_s} s: keeping {steps} rows in memory needs {:.1} GB; stream it to disk instead (wmr-sim --out DIR)",
                bytes / 1e9
            )
        })?;
    let summary = simulate_streaming(scenario, duration_s, |chunk| {
        rows.extend_from_slice(chunk);
        Ok(())
    })?;
    Ok(SimRun { rows, summary })
}

/// Runs the closed loop and hands the rows on in order, [`CHUNK_ROWS`] at a time, to `on_rows`
/// (which may write them out): memory stays bounded whatever the duration. `wall_time_s` counts
/// the simulation alone, not `on_rows`. The duration must be allowed by
/// [`TimingConfig::check_duration`] (at most [`wmr_config::MAX_DURATION_S`]).
pub fn simulate_streaming(
    scenario: &Scenario,
    duration_s: f64,
    on_rows: impl FnMut(&[TrajectoryRow]) -> anyhow::Result<()>,
) -> anyhow::Result<Summary> {
    simulate_with(scenario, duration_s, &RunOptions::default(), on_rows)
}

/// What a sweep can add between the plant and the controller beyond the scenario: the
/// imperfections of a real robot's loop (measurement noise, missed controller ticks, a command
/// latency), offline and seeded. The default adds nothing, and a run with it is bit-identical to
/// a plain one.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Perturbations {
    /// Standard deviation of the zero-mean Gaussian noise on the measured pose of point C
    /// `[x_m, y_m, phi_rad]` the controller receives (the plant's own state is exact).
    pub pose_noise_std: [f64; 3],
    /// Standard deviation of the noise on the measured body velocities `[v_m_s, w_rad_s]`.
    pub velocity_noise_std: [f64; 2],
    /// Probability that the controller misses a tick (0 to 1): it computes nothing, and the
    /// plant holds the command in force, as the real plant does.
    pub missed_tick_probability: f64,
    /// Ticks from a command's computation to the plant applying it (0: the next integration
    /// interval, as in the lockstep stack); the plant applies 0 V until the first one arrives.
    pub command_latency_ticks: u32,
    /// Seed of the noise and the missed ticks (ChaCha8).
    pub seed: u64,
    /// Stream of that generator (a sweep gives each sample its own; the laws of one sample see
    /// the same noise).
    pub stream: u64,
}

impl Perturbations {
    /// Whether these perturbations change anything.
    pub fn is_none(&self) -> bool {
        self.pose_noise_std.iter().all(|s| *s == 0.0)
            && self.velocity_noise_std.iter().all(|s| *s == 0.0)
            && self.missed_tick_probability == 0.0
            && self.command_latency_ticks == 0
    }
}

/// How [`simulate_with`] runs, beyond the scenario.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunOptions<'a> {
    /// Records every tick's sensor sample, command and telemetry (`run.mcap`), as the logger of
    /// the real-time stack does.
    pub recorder: Option<&'a RunRecorder>,
    /// The reference's poses, read from this table where it fits the scenario's controller (a
    /// sweep integrates each reference once): the same results, bit for bit.
    pub reference: Option<&'a wmr_controller::ReferenceTable>,
    /// What is added between the plant and the controller.
    pub perturbations: Perturbations,
    /// Live missions to start, each before the controller's step of its tick (in tick order).
    pub missions: &'a [ScheduledMission],
}

/// A live mission started at a tick of an offline run, as `wmr-stack mission` starts one on the
/// stack ([`wmr_controller::TrackingController::start_mission`]).
#[derive(Debug, Clone)]
pub struct ScheduledMission {
    /// The plant tick whose step first uses it.
    pub tick: u64,
    /// Its number.
    pub id: u32,
    /// Its trajectory.
    pub trajectory: std::sync::Arc<wmr_controller::trajectory::Trajectory>,
    /// Its blend, s.
    pub blend_s: f64,
}

/// The measurement, command and tick imperfections of [`Perturbations`], applied in the loop.
struct Imperfect {
    perturbations: Perturbations,
    rng: Option<rand_chacha::ChaCha8Rng>,
    /// Commands computed but not yet applied, oldest first (`command_latency_ticks` of them).
    in_flight: std::collections::VecDeque<[f64; 2]>,
}

impl Imperfect {
    fn new(perturbations: Perturbations) -> anyhow::Result<Self> {
        use rand::SeedableRng;
        let p = perturbations;
        for (key, values) in [
            ("pose_noise_std", &p.pose_noise_std[..]),
            ("velocity_noise_std", &p.velocity_noise_std[..]),
        ] {
            for value in values {
                anyhow::ensure!(
                    value.is_finite() && *value >= 0.0,
                    "{key} = {value} is not allowed: expected a standard deviation >= 0"
                );
            }
        }
        anyhow::ensure!(
            (0.0..=1.0).contains(&p.missed_tick_probability),
            "missed_tick_probability = {} is not allowed: expected 0 to 1",
            p.missed_tick_probability
        );
        let rng = (!p.is_none()).then(|| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(p.seed);
            rng.set_stream(p.stream);
            rng
        });
        Ok(Self {
            perturbations: p,
            rng,
            in_flight: std::iter::repeat_n([0.0; 2], p.command_latency_ticks as usize).collect(),
        })
    }

    /// Whether the controller misses this tick.
    fn misses_tick(&mut self) -> bool {
        use rand::Rng;
        let p = self.perturbations.missed_tick_probability;
        p > 0.0 && self.rng.as_mut().is_some_and(|rng| rng.gen_bool(p))
    }

    /// What the controller measures of `state`.
    fn measure(&mut self, state: &PlantState) -> PlantState {
        use rand_distr::Distribution;
        let mut measured = *state;
        let Some(rng) = self.rng.as_mut() else {
            return measured;
        };
        let p = &self.perturbations;
        let channels = measured.pose.iter_mut().chain(measured.velocity.iter_mut());
        for (value, std) in channels.zip(p.pose_noise_std.iter().chain(&p.velocity_noise_std)) {
            if *std > 0.0 {
                let z: f64 = rand_distr::StandardNormal.sample(rng);
                *value += std * z;
            }
        }
        measured
    }

    /// The command the plant applies this tick, given the one the controller has in force.
    fn applied(&mut self, command_v: [f64; 2]) -> [f64; 2] {
        if self.in_flight.is_empty() {
            return command_v;
        }
        self.in_flight.push_back(command_v);
        self.in_flight.pop_front().unwrap_or(command_v)
    }
}

/// One tick of a simulation as [`record_tick`] records it.
struct RecordedStep<'a> {
    tick: u64,
    period_s: f64,
    /// What the controller measured (the plant's state, with a sweep's sensor noise).
    measured: &'a PlantState,
    /// The controller stepped (not a missed tick, whose output is the one held).
    stepped: bool,
    out: &'a ControlOutput,
    applied_v: [f64; 2],
}

/// Records a tick as the real-time stack's logger receives it: the sensor sample the controller
/// measured (published at the tick's plant time), the command the plant applies and the
/// controller's telemetry (with its state after the step and the call that made it; none on a
/// missed tick). Sequence numbers are `tick + 1`.
fn record_tick(
    recorder: &RunRecorder,
    plant: &wmr_plant::Plant,
    controller: &wmr_controller::TrackingController,
    step: &RecordedStep<'_>,
) {
    let RecordedStep {
        tick,
        period_s,
        measured,
        stepped,
        out,
        applied_v,
    } = *step;
    let stamp_ns = (tick as f64 * period_s * 1e9).round() as u64;
    let seq = tick + 1;
    let sensor = SensorSample {
        header: Header::new(ProcessId::Plant, seq, stamp_ns),
        tick,
        plant_time_ns: stamp_ns,
        pose: measured.pose,
        velocity: measured.velocity,
        wheel_speed_rad_s: plant.wheel_speeds_rad_s(),
        last_command_tick: tick.saturating_sub(1),
        ..SensorSample::default()
    };
    recorder.sensor(&sensor);
    recorder.command(&ActuatorCommand {
        header: Header::new(ProcessId::Controller, seq, stamp_ns),
        sensor_seq: seq,
        sensor_stamp_ns: stamp_ns,
        tick,
        voltage_v: applied_v,
        mode: out.flags,
        reserved: 0,
    });
    let mut telemetry = ControllerTelemetry {
        header: Header::new(ProcessId::Controller, seq, stamp_ns),
        sensor_seq: seq,
        state: controller.snapshot(),
        input: ControllerInput {
            call: if stepped {
                controller_call::STEP
            } else {
                controller_call::NONE
            },
            ..ControllerInput::default()
        },
        ..ControllerTelemetry::default()
    };
    out.fill_telemetry(tick, measured.pose, measured.velocity, &mut telemetry);
    recorder.telemetry(&telemetry);
}

/// The controller's side of one run, tick by tick: what the controller measures, steps and
/// sends, and the run's figures. The same for a lone run ([`simulate_with`]) and for a lane of
/// [`simulate_lanes`].
struct ClosedLoop<'a> {
    controller: wmr_controller::TrackingController,
    imperfect: Imperfect,
    figures: Figures,
    recorder: Option<&'a RunRecorder>,
    period_s: f64,
    last_output: ControlOutput,
    /// Whether `last_output` is a step's (not the initial default).
    stepped_once: bool,
    /// The last step's output that was not the safe output, once a later one was.
    last_tracked: Option<ControlOutput>,
    /// The safety envelope, applied as the plant process applies it in lockstep: a breach
    /// latches 0 V and the controller holds, as it does on the plant's `SAFE_STOP`.
    envelope: EnvelopeGuard,
    /// The envelope's stop, if it tripped.
    envelope_stop: Option<EnvelopeStop>,
    /// Live missions still to start, in tick order.
    missions: std::slice::Iter<'a, ScheduledMission>,
}

fn is_safe(output: &ControlOutput) -> bool {
    output.flags & controller_flags::SAFE_OUTPUT != 0
}

impl<'a> ClosedLoop<'a> {
    fn new(scenario: &Scenario, steps: u64, options: &RunOptions<'a>) -> anyhow::Result<Self> {
        let mut controller = scenario
            .build_controller()
            .with_context(|| format!("building the controller of scenario {}", scenario.name))?;
        if let Some(table) = options.reference {
            controller.share_reference(table);
        }
        Ok(Self {
            controller,
            imperfect: Imperfect::new(options.perturbations)?,
            figures: Figures::new(steps),
            recorder: options.recorder,
            period_s: scenario.timing.period_s,
            last_output: ControlOutput::default(),
            stepped_once: false,
            last_tracked: None,
            envelope: EnvelopeGuard::new(
                scenario
                    .safety_envelope()
                    .context("the safety envelope ([envelope])")?,
            ),
            envelope_stop: None,
            missions: options.missions.iter(),
        })
    }

    /// Notes a breach of the envelope at `tick`.
    fn envelope_left(&mut self, breach: Option<wmr_plant::EnvelopeBreach>, tick: u64) {
        if let Some(breach) = breach {
            self.envelope_stop = Some(EnvelopeStop {
                limit: breach.limit.key().to_owned(),
                value: breach.value,
                bound: breach.bound,
                plant_time_s: tick as f64 * self.period_s,
            });
        }
    }

    /// After the plant advanced to `plant`'s tick: its motion checked against the envelope.
    fn after_advance(&mut self, plant: &wmr_plant::Plant) {
        let breach = self
            .envelope
            .on_motion(plant.wheel_speeds_rad_s(), plant.state().velocity);
        self.envelope_left(breach, plant.tick());
    }

    /// Tick `tick` with the plant in `state`, its state before `u_k`: the controller steps (or
    /// misses the tick), the tick's figures are added, and the voltage the plant applies over the
    /// tick is returned. [`Self::row`] is the tick's row.
    fn tick(&mut self, tick: u64, plant: &wmr_plant::Plant, state: &PlantState) -> [f64; 2] {
        while let Some(mission) = self.missions.as_slice().first()
            && mission.tick <= tick
        {
            // Refused (an earlier one still blending in): the run goes on with the one it has,
            // as the stack's would.
            let _ = self.controller.start_mission(
                mission.id,
                mission.trajectory.clone(),
                mission.blend_s,
            );
            self.missions.next();
        }
        let stepped = !self.imperfect.misses_tick();
        let mut measured = *state;
        if stepped {
            measured = self.imperfect.measure(state);
            let output = if self.envelope.tripped().is_some() {
                // The plant is in the envelope's stop: the controller holds, as on `SAFE_STOP`.
                self.controller.hold(tick)
            } else {
                self.controller.step(tick, measured.pose, measured.velocity)
            };
            // Kept only where tracking ends: a copy per tick is a sweep's measurable cost.
            if is_safe(&output) && self.stepped_once && !is_safe(&self.last_output) {
                self.last_tracked = Some(self.last_output);
            }
            self.last_output = output;
            self.stepped_once = true;
        }
        let out = &self.last_output;
        self.figures.counts.add(out.flags);
        self.figures.add(
            &FigureInputs {
                virtual_velocity: out.kinematic.eta_c,
                velocity: state.velocity,
                voltage_v: out.voltage_v,
                pose_error: out.kinematic.pose_error,
                computed: !is_safe(out),
            },
            self.period_s,
        );
        let commanded_v = self.imperfect.applied(out.voltage_v);
        let breach = self.envelope.on_command(commanded_v);
        let applied_v = self.envelope.gate(commanded_v);
        if let Some(recorder) = self.recorder {
            let step = RecordedStep {
                tick,
                period_s: self.period_s,
                measured: &measured,
                stepped,
                out,
                applied_v,
            };
            record_tick(recorder, plant, &self.controller, &step);
        }
        self.envelope_left(breach, tick);
        applied_v
    }

    /// The row of the tick just stepped, `state` the plant's state before `u_k`.
    fn row(&self, tick: u64, state: &PlantState) -> TrajectoryRow {
        trajectory_row(tick, self.period_s, state, &self.last_output)
    }

    fn summary(&self, scenario: &Scenario, wall_time_s: f64) -> Summary {
        let last_tracked = if self.stepped_once && !is_safe(&self.last_output) {
            Some(&self.last_output)
        } else {
            self.last_tracked.as_ref()
        };
        let mut summary = self.figures.summary(
            scenario,
            last_tracked,
            step_lost_tracking(self.last_output.flags) || self.envelope.tripped().is_some(),
            wall_time_s,
        );
        summary.envelope_stops = self.envelope_stop.iter().cloned().collect();
        summary
    }
}

/// [`simulate_streaming`] with [`RunOptions`]: a shared reference table, perturbations.
pub fn simulate_with(
    scenario: &Scenario,
    duration_s: f64,
    options: &RunOptions<'_>,
    mut on_rows: impl FnMut(&[TrajectoryRow]) -> anyhow::Result<()>,
) -> anyhow::Result<Summary> {
    let steps = checked_steps(scenario, duration_s)?;
    let mut plant = scenario
        .build_plant()
        .with_context(|| format!("building the plant of scenario {}", scenario.name))?;
    let mut closed_loop = ClosedLoop::new(scenario, steps, options)?;
    let chunk_len = usize::try_from(steps).map_or(CHUNK_ROWS, |n| n.min(CHUNK_ROWS));
    let mut chunk = Vec::with_capacity(chunk_len);
    let mut wall_time = Duration::ZERO;
    let mut k = 0;
    while k < steps {
        let end = steps.min(k + CHUNK_ROWS as u64);
        let start = Instant::now();
        for tick in k..end {
            let state = plant.state();
            let applied_v = closed_loop.tick(tick, &plant, &state);
            chunk.push(closed_loop.row(tick, &state));
            plant.advance(applied_v, 1);
            closed_loop.after_advance(&plant);
        }
        wall_time += start.elapsed();
        on_rows(&chunk)?;
        chunk.clear();
        k = end;
    }
    Ok(closed_loop.summary(scenario, wall_time.as_secs_f64()))
}

/// Runs up to [`wmr_plant::LANES`] scenarios side by side for `duration_s`, their plants as the
/// lanes of one [`wmr_plant::PlantLanes`] (a sweep's fast path): each summary equals the one
/// [`simulate_with`] gives for its run alone, bit for bit, but no rows are kept and
/// `wall_time_s` is the batch's. The scenarios must share the period and the sub-steps (else
/// use [`simulate_with`]); fewer than [`wmr_plant::LANES`] runs fill the spare lanes with copies
/// of the first, whose results are dropped.
pub fn simulate_lanes(
    runs: &[(&Scenario, RunOptions<'_>)],
    duration_s: f64,
) -> anyhow::Result<Vec<Summary>> {
    use wmr_plant::{LANES, PlantLanes};
    let (first, _) = runs
        .first()
        .context("simulate_lanes needs at least one run")?;
    anyhow::ensure!(
        runs.len() <= LANES,
        "simulate_lanes runs at most {LANES} runs, not {}",
        runs.len()
    );
    let steps = checked_steps(first, duration_s)?;
    let lane_run = |l: usize| runs.get(l).unwrap_or(&runs[0]);
    let mut plants = Vec::with_capacity(LANES);
    let mut loops = Vec::with_capacity(LANES);
    for l in 0..LANES {
        let (scenario, options) = lane_run(l);
        anyhow::ensure!(
            checked_steps(scenario, duration_s)? == steps,
            "simulate_lanes: scenario {} runs {} ticks, not {steps}",
            scenario.name,
            scenario.timing.ticks(duration_s)
        );
        plants.push(
            scenario
                .build_plant()
                .with_context(|| format!("building the plant of scenario {}", scenario.name))?,
        );
        loops.push(ClosedLoop::new(scenario, steps, options)?);
    }
    let plants: [wmr_plant::Plant; LANES] = plants
        .try_into()
        .map_err(|_| anyhow::anyhow!("simulate_lanes built the wrong number of plants"))?;
    let mut lanes = PlantLanes::new(plants).context("the runs cannot share plant lanes")?;
    let start = Instant::now();
    let mut applied_v = [[0.0; 2]; LANES];
    for tick in 0..steps {
        for (l, closed_loop) in loops.iter_mut().enumerate() {
            let plant = &lanes.plants()[l];
            applied_v[l] = closed_loop.tick(tick, plant, &plant.state());
        }
        lanes.advance(applied_v);
        for (l, closed_loop) in loops.iter_mut().enumerate() {
            closed_loop.after_advance(&lanes.plants()[l]);
        }
    }
    let wall_time_s = start.elapsed().as_secs_f64();
    Ok(runs
        .iter()
        .zip(&loops)
        .map(|((scenario, _), closed_loop)| closed_loop.summary(scenario, wall_time_s))
        .collect())
}

/// Ticks of a run of `duration_s`: refused beyond [`wmr_config::MAX_DURATION_S`] or below one
/// period.
fn checked_steps(scenario: &Scenario, duration_s: f64) -> anyhow::Result<u64> {
    TimingConfig::check_duration("duration", duration_s)?;
    let steps = scenario.timing.ticks(duration_s);
    anyhow::ensure!(
        steps > 0,
        "duration = {duration_s} s is shorter than one period"
    );
    Ok(steps)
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

/// What the figures of a run take from one tick: the values of its trajectory row that they use.
struct FigureInputs {
    /// `[v_c_m_s, w_c_rad_s]`, the kinematic law's virtual velocities.
    virtual_velocity: [f64; 2],
    /// `[v_m_s, w_rad_s]`, the robot's body velocities before `u_k`.
    velocity: [f64; 2],
    /// `[u_r_v, u_l_v]`, the controller's output.
    voltage_v: [f64; 2],
    /// `[e_x_m, e_y_m, e_phi_rad]`.
    pose_error: [f64; 3],
    /// The law computed the output (not the safe output): the errors are the tick's own.
    computed: bool,
}

/// The running figures of a run, tick by tick, in tick order.
struct Figures {
    steps: u64,
    seen: u64,
    counts: FlagCounts,
    iae: [f64; 2],
    ise: [f64; 2],
    variation: [f64; 2],
    max_abs_voltage_v: f64,
    max_second_half: [f64; 3],
    previous_voltage_v: Option<[f64; 2]>,
    /// The position error of point C at the first and the latest tick, m.
    position_error_m: Option<[f64; 2]>,
}

impl Figures {
    fn new(steps: u64) -> Self {
        Self {
            steps,
            seen: 0,
            counts: FlagCounts::default(),
            iae: [0.0; 2],
            ise: [0.0; 2],
            variation: [0.0; 2],
            max_abs_voltage_v: 0.0,
            max_second_half: [0.0; 3],
            previous_voltage_v: None,
            position_error_m: None,
        }
    }

    fn add(&mut self, tick: &FigureInputs, h: f64) {
        let e_v = [
            tick.virtual_velocity[0] - tick.velocity[0],
            tick.virtual_velocity[1] - tick.velocity[1],
        ];
        for (i, e) in e_v.into_iter().enumerate() {
            self.iae[i] += h * e.abs();
            self.ise[i] += h * e * e;
        }
        let [u_r, u_l] = tick.voltage_v;
        self.max_abs_voltage_v = self.max_abs_voltage_v.max(u_r.abs()).max(u_l.abs());
        if let Some([previous_r, previous_l]) = self.previous_voltage_v {
            self.variation[0] += (u_r - previous_r).abs();
            self.variation[1] += (u_l - previous_l).abs();
        }
        self.previous_voltage_v = Some(tick.voltage_v);
        if tick.computed {
            let position_error_m = tick.pose_error[0].hypot(tick.pose_error[1]);
            let [first, _] = self.position_error_m.unwrap_or([position_error_m; 2]);
            self.position_error_m = Some([first, position_error_m]);
        }
        if 2 * self.seen >= self.steps {
            for (m, e) in self.max_second_half.iter_mut().zip(tick.pose_error) {
                *m = m.max(e.abs());
            }
        }
        self.seen += 1;
    }

    /// The figures; `last_tracked` is the output of the last step that was not the safe output,
    /// `ended_lost` whether the last step lost tracking ([`step_lost_tracking`]).
    fn summary(
        &self,
        scenario: &Scenario,
        last_tracked: Option<&ControlOutput>,
        ended_lost: bool,
        wall_time_s: f64,
    ) -> Summary {
        let h = scenario.timing.period_s;
        let steps = self.seen;
        let duration_s = steps as f64 * h;
        let transitions = (steps.saturating_sub(1)).max(1) as f64;
        let tracked_steps = steps - self.counts.safe_output;
        let [initial_error_m, final_position_error_m] =
            self.position_error_m.unwrap_or([f64::NAN; 2]);
        let tracking = tracking_verdict(
            steps,
            tracked_steps,
            ended_lost,
            within_tracking_bound(initial_error_m, final_position_error_m),
        );
        let figures = last_tracked.filter(|_| verdict_has_figures(tracking));
        let if_tracked = |values: [f64; 2]| {
            if figures.is_some() {
                values
            } else {
                [f64::NAN; 2]
            }
        };
        let pose_error = figures.map_or([f64::NAN; 3], |out| out.kinematic.pose_error);
        Summary {
            scenario: scenario.name.clone(),
            law: scenario.controller.law.name().to_owned(),
            duration_s,
            period_s: h,
            steps,
            tracked_steps,
            tracking: tracking.to_owned(),
            iae: if_tracked(self.iae),
            ise: if_tracked(self.ise),
            max_abs_voltage_v: self.max_abs_voltage_v,
            final_pose_error: pose_error,
            final_position_error_m,
            envelope_stops: Vec::new(),
            final_velocity_error: figures.map_or([f64::NAN; 2], |out| out.velocity_error),
            final_v0: scenario
                .controller
                .kinematic_gains()
                .lyapunov_v0(&pose_error),
            max_abs_pose_error_second_half: self.max_second_half,
            chattering_v_per_s: [
                self.variation[0] / duration_s,
                self.variation[1] / duration_s,
            ],
            chattering_index_v: [
                self.variation[0] / transitions,
                self.variation[1] / transitions,
            ],
            safe_output_ticks: self.counts.safe_output,
            saturated_ticks: self.counts.saturated,
            wall_time_s,
            real_time_factor: duration_s / wall_time_s.max(1e-12),
        }
    }
}

/// Simulates `scenario` for `duration_s` and streams `trajectory.csv` into `dir` (created if
/// needed) as it goes, then writes `summary.json`; memory stays bounded whatever the duration.
pub fn simulate_to_dir(
    scenario: &Scenario,
    duration_s: f64,
    dir: &Path,
) -> anyhow::Result<Summary> {
    simulate_to_dir_with(scenario, duration_s, &RunOptions::default(), dir)
}

/// [`simulate_to_dir`] with [`RunOptions`] (a sweep writes one of its runs in full this way).
pub fn simulate_to_dir_with(
    scenario: &Scenario,
    duration_s: f64,
    options: &RunOptions<'_>,
    dir: &Path,
) -> anyhow::Result<Summary> {
    // Ours and writable by nobody else (or refused by name), as `wmr-stack run`'s, and every
    // file created anew, never through a link.
    wmr_rundir::private_dir::prepare_private_dir(dir)?;
    let csv_path = dir.join("trajectory.csv");
    let mut writer = csv::Writer::from_writer(
        wmr_rundir::private_dir::create_new(&csv_path)
            .with_context(|| format!("creating {}", csv_path.display()))?,
    );
    let mcap_path = dir.join(wmr_rundir::mcap_log::MCAP_FILE);
    // A rerun into the same directory replaces its recording.
    if mcap_path.exists() {
        std::fs::remove_file(&mcap_path)
            .with_context(|| format!("replacing {}", mcap_path.display()))?;
    }
    let mut ran = scenario.clone();
    ran.timing.duration_s = duration_s;
    let metadata = RunMetadata {
        scenario_toml: ran.to_toml_string()?,
        program_version: format!("wmr-rt {}", env!("CARGO_PKG_VERSION")),
        mode: "simulation".to_owned(),
        machine_json: serde_json::to_string(&wmr_rundir::machine::MachineInfo::probe())
            .unwrap_or_default(),
        period_s: scenario.timing.period_s,
        extra: Default::default(),
        reference: wmr_rundir::mcap_log::RecordedReference::of(&scenario.reference),
    };
    let mut recorder = RunRecorder::create(dir, &metadata)?;
    let options = RunOptions {
        recorder: Some(&recorder),
        ..*options
    };
    let summary = simulate_with(scenario, duration_s, &options, |rows| {
        for row in rows {
            writer
                .serialize(row)
                .with_context(|| format!("writing {}", csv_path.display()))?;
        }
        Ok(())
    })
    .with_context(|| format!("simulating scenario {}", scenario.name))?;
    writer
        .flush()
        .with_context(|| format!("writing {}", csv_path.display()))?;
    recorder.finish()?;
    write_summary(&summary, dir)?;
    Ok(summary)
}

fn write_summary(summary: &Summary, dir: &Path) -> anyhow::Result<()> {
    let json_path = dir.join("summary.json");
    let json = serde_json::to_string_pretty(summary).context("encoding summary.json")?;
    wmr_rundir::private_dir::replace_file(&json_path, (json + "\n").as_bytes())
        .with_context(|| format!("writing {}", json_path.display()))
}

/// Writes `trajectory.csv` and `summary.json` into `dir` (created if needed).
pub fn write_run(run: &SimRun, dir: &Path) -> anyhow::Result<()> {
    // Ours and writable by nobody else (or refused by name), as `wmr-stack run`'s, and every
    // file created anew, never through a link.
    wmr_rundir::private_dir::prepare_private_dir(dir)?;
    let csv_path = dir.join("trajectory.csv");
    let mut writer = csv::Writer::from_writer(
        wmr_rundir::private_dir::create_new(&csv_path)
            .with_context(|| format!("creating {}", csv_path.display()))?,
    );
    for row in &run.rows {
        writer
            .serialize(row)
            .with_context(|| format!("writing {}", csv_path.display()))?;
    }
    writer
        .flush()
        .with_context(|| format!("writing {}", csv_path.display()))?;
    write_summary(&run.summary, dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streaming_to_disk_gives_the_rows_and_figures_of_the_run_in_memory() {
        // Longer than one chunk, so that rows cross a chunk boundary.
        let scenario = Scenario::default_scenario().unwrap();
        let duration_s = 1.5 * CHUNK_ROWS as f64 * scenario.timing.period_s;
        let run = simulate(&scenario, duration_s).unwrap();
        assert!(run.rows.len() > CHUNK_ROWS);
        let in_memory = tempfile::tempdir().unwrap();
        write_run(&run, in_memory.path()).unwrap();
        let streamed = tempfile::tempdir().unwrap();
        let summary = simulate_to_dir(&scenario, duration_s, streamed.path()).unwrap();
        let csv = |dir: &Path| std::fs::read(dir.join("trajectory.csv")).unwrap();
        assert!(
            csv(in_memory.path()) == csv(streamed.path()),
            "trajectory.csv differs"
        );
        let timeless = |s: &Summary| Summary {
            wall_time_s: 0.0,
            real_time_factor: 0.0,
            ..s.clone()
        };
        assert_eq!(timeless(&summary), timeless(&run.summary));
    }

    #[test]
    fn durations_beyond_the_maximum_are_refused_before_anything_runs() {
        let scenario = Scenario::default_scenario().unwrap();
        for duration_s in [1e300, 2.0 * wmr_config::MAX_DURATION_S, f64::INFINITY, 0.0] {
            let err = simulate_streaming(&scenario, duration_s, |_| Ok(())).unwrap_err();
            assert!(err.to_string().contains("at most 1e6"), "{err}");
        }
    }

    fn rows_with(scenario: &Scenario, perturbations: Perturbations) -> Vec<TrajectoryRow> {
        let mut rows = Vec::new();
        let options = RunOptions {
            perturbations,
            ..RunOptions::default()
        };
        simulate_with(scenario, 0.5, &options, |chunk| {
            rows.extend_from_slice(chunk);
            Ok(())
        })
        .unwrap();
        rows
    }

    #[test]
    fn runs_side_by_side_give_each_its_lone_summary() {
        use wmr_controller::DynamicLaw;
        let paper = Scenario::builtin("paper").unwrap();
        let with_law = |law| {
            let mut scenario = paper.clone();
            scenario.controller.law = law;
            scenario
        };
        // k_e 3% high in the model: the paper's law diverges, its safe output takes over.
        let mut diverging = paper.clone();
        let mut model = paper.robot;
        model.k_e_v_s_rad *= 1.03;
        diverging.controller_model = Some(model);
        let mut driver = Scenario::builtin("driver24v").unwrap();
        driver.controller.law = DynamicLaw::AsmcRobust;
        let noisy = Perturbations {
            pose_noise_std: [1e-3, 1e-3, 2e-3],
            missed_tick_probability: 0.02,
            command_latency_ticks: 1,
            seed: 3,
            ..Perturbations::default()
        };
        let scenarios = [
            with_law(DynamicLaw::Asmc),
            with_law(DynamicLaw::AsmcRobust),
            diverging,
            driver,
            with_law(DynamicLaw::Tanh),
        ];
        let options = |i: usize| RunOptions {
            perturbations: if i == 4 {
                noisy
            } else {
                Perturbations::default()
            },
            ..RunOptions::default()
        };
        let duration_s = 20.0;
        // Fewer runs than lanes: the spare lanes are filled and dropped.
        assert!(scenarios.len() < wmr_plant::LANES);
        let runs: Vec<_> = scenarios
            .iter()
            .enumerate()
            .map(|(i, s)| (s, options(i)))
            .collect();
        let side_by_side = simulate_lanes(&runs, duration_s).unwrap();
        assert_eq!(side_by_side.len(), scenarios.len());
        // Debug text: NaN figures compare equal, every value round-trips.
        let timeless = |s: &Summary| {
            format!(
                "{:?}",
                Summary {
                    wall_time_s: 0.0,
                    real_time_factor: 0.0,
                    ..s.clone()
                }
            )
        };
        for (i, (scenario, lanes)) in scenarios.iter().zip(&side_by_side).enumerate() {
            let alone = simulate_with(scenario, duration_s, &options(i), |_| Ok(())).unwrap();
            assert_eq!(timeless(lanes), timeless(&alone), "run {i}");
        }
        // The k_e +3% run diverges until the safety envelope stops it (it once reached
        // thousands of volts); the robust law's does not.
        let stopped = &side_by_side[2];
        assert_eq!(stopped.tracking, "lost", "{stopped:?}");
        assert_eq!(stopped.envelope_stops.len(), 1, "{stopped:?}");
        let envelope = scenarios[2].safety_envelope().unwrap();
        assert!(
            stopped.max_abs_voltage_v <= envelope.max_voltage_v,
            "{stopped:?}"
        );
        assert!(side_by_side[1].max_abs_voltage_v < 100.0);
        assert!(side_by_side[1].envelope_stops.is_empty());
    }

    #[test]
    fn no_perturbation_is_the_plain_run_bit_for_bit() {
        let scenario = Scenario::builtin("paper").unwrap();
        let plain = simulate(&scenario, 0.5).unwrap().rows;
        let seeded = Perturbations {
            seed: 9,
            stream: 4,
            ..Perturbations::default()
        };
        assert_eq!(rows_with(&scenario, seeded), plain);
    }

    #[test]
    fn a_command_latency_holds_the_robot_until_the_first_command_arrives() {
        let scenario = Scenario::builtin("nodist").unwrap();
        let late = rows_with(
            &scenario,
            Perturbations {
                command_latency_ticks: 5,
                ..Perturbations::default()
            },
        );
        let plain = rows_with(&scenario, Perturbations::default());
        // Tick k's row holds the state after the commands of ticks < k: with 5 ticks of latency
        // the plant applied 0 V up to tick 5, so the robot has not moved at ticks 1..=5.
        assert!(plain[1].v != 0.0 && plain[0].u_r != 0.0);
        assert!(
            late[1..=5].iter().all(|r| r.v == 0.0 && r.w == 0.0),
            "{:?}",
            &late[..7]
        );
        assert!(late[6].v != 0.0);
        // And the sixth state is the plain run's second, delayed by five ticks.
        assert_eq!(late[6].v.to_bits(), plain[1].v.to_bits());
    }

    #[test]
    fn missed_ticks_hold_the_last_command_and_are_seeded() {
        let scenario = Scenario::builtin("paper").unwrap();
        let missing = |stream: u64| Perturbations {
            missed_tick_probability: 0.3,
            seed: 1,
            stream,
            ..Perturbations::default()
        };
        let rows = rows_with(&scenario, missing(1));
        let held = rows.windows(2).filter(|w| w[1].u_r == w[0].u_r).count();
        let fraction = held as f64 / (rows.len() - 1) as f64;
        assert!((0.2..0.4).contains(&fraction), "held {fraction}");
        assert_eq!(rows, rows_with(&scenario, missing(1)));
        assert_ne!(rows, rows_with(&scenario, missing(2)));
        let plain = rows_with(&scenario, Perturbations::default());
        assert!(plain.windows(2).all(|w| w[1].u_r != w[0].u_r));
    }

    #[test]
    fn sensor_noise_reaches_the_controller_not_the_robot_and_bad_values_are_refused() {
        let scenario = Scenario::builtin("paper").unwrap();
        let noisy = Perturbations {
            pose_noise_std: [0.01, 0.01, 0.0],
            seed: 3,
            stream: 1,
            ..Perturbations::default()
        };
        let rows = rows_with(&scenario, noisy);
        let plain = rows_with(&scenario, Perturbations::default());
        // The first state is the scenario's; the command computed from it is not the same.
        assert_eq!(rows[0].x, plain[0].x);
        assert_ne!(rows[0].u_r, plain[0].u_r);
        let options = RunOptions {
            perturbations: Perturbations {
                velocity_noise_std: [f64::NAN, 0.0],
                ..Perturbations::default()
            },
            ..RunOptions::default()
        };
        let err = simulate_with(&scenario, 0.1, &options, |_| Ok(())).unwrap_err();
        assert!(
            err.to_string().contains("velocity_noise_std = NaN"),
            "{err}"
        );
    }
}
