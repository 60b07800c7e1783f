//! `wmr-controller`: the 1 kHz loop around the control-law library. For every fresh sensor sample
//! it computes the voltages, publishes an [`ActuatorCommand`] carrying the sample's sequence number
//! and time stamp, and publishes [`ControllerTelemetry`] (errors, S, gamma_hat, mode, the state
//! snapshot for warm restarts, and the loop's timing) for the logger.
//!
//! Triggers (`runtime.controller_trigger`, realtime mode): `timer`, its own absolute-deadline loop
//! `controller_phase_offset_s` after the plant's tick (aligned on the plant's deadlines carried in
//! the samples); or `sensor`, woken by the plant's `sensor_ready` event (its listener's timed
//! wait). In
//! lockstep mode it is woken by every sample and answers each one. The reference is evaluated at
//! the plant's tick carried in the sample, so a missed tick never shifts it.
//!
//! Faults: the sensor watchdog (`[controller.sensor_watchdog]`) refuses non-finite and
//! out-of-range samples and notices stale input; the controller then publishes its safe output
//! (zero voltage, `SAFE_OUTPUT` and the reason in `mode`) every period, with a `SensorFault`
//! event, until valid fresh samples return (`SensorRecovered`). After a gap (a restarted plant,
//! which is a new publisher, a plant back from a stall, or its own restart) it re-synchronises
//! its reference on the plant's tick (`ControllerResynced`). A restarted controller resumes from
//! `--resume-from FILE` (warm restart: the supervisor writes the last published state).
//!
//! The process is this library's [`run`]; the plumbing (intake, publishing, events, timing) is
//! the runtime's loop toolkit ([`wmr_runtime::loop_kit`]).

pub mod parameter_service;

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use iceoryx2::prelude::*;
use parameter_service::ParameterInbox;
use wmr_config::{ControllerTrigger, StackMode};
use wmr_controller::{
    ControlOutput, Resync, SensorTransition, SensorWatchdog, TrackingController, parameters,
};
use wmr_runtime::lifecycle::LoopProcess;
use wmr_runtime::loop_kit::{
    EventSink, Inbox, IterationClock, Outbox, PhaseMarks, TimingHistograms,
};
use wmr_runtime::requests::{RefusalReason, RequestHandler, RequestOutcome, refusal_event};
use wmr_runtime::stats::StatsRecorder;
use wmr_runtime::{
    PeriodicTimer, ProcessArgs, ProcessSetup, Shutdown, Topic, Wakeup, loop_kit, monotonic_ns,
    open_topic,
};
use wmr_shared_types::{
    ActuatorCommand, ControllerInput, ControllerState, ControllerTelemetry, EventKind, LoopTiming,
    ProcessId, SensorSample, controller_call, controller_flags, controller_resync,
    histogram_ids as ids, sensor_flags,
};

/// The 1 kHz controller of the wmr-rt stack.
#[derive(Debug, Parser)]
#[command(name = "wmr-controller", version, about)]
pub struct Args {
    /// The arguments every process of the stack takes.
    #[command(flatten)]
    pub common: ProcessArgs,
    /// Warm restart: resume from this state (JSON, the last `ControllerState` a previous
    /// controller published) instead of a cold start.
    #[arg(long)]
    pub resume_from: Option<PathBuf>,
}

/// The histograms the controller's loop records its timing in.
const TIMING_HISTOGRAMS: TimingHistograms = TimingHistograms {
    wakeup_latency: ids::CONTROLLER_WAKEUP_LATENCY,
    wakeup_latency_corrected: ids::CONTROLLER_WAKEUP_LATENCY_CO,
    period: ids::CONTROLLER_PERIOD,
    compute: ids::CONTROLLER_COMPUTE,
    phases: [
        ids::CONTROLLER_COMPUTE_RECEIVE,
        ids::CONTROLLER_COMPUTE_LAW,
        ids::CONTROLLER_COMPUTE_PUBLISH,
        ids::CONTROLLER_COMPUTE_BOOKKEEPING,
    ],
};

/// The ports of the controller process.
struct Ports {
    sensor: Inbox<SensorSample>,
    command: Outbox<ActuatorCommand>,
    telemetry: Outbox<ControllerTelemetry>,
    events: EventSink,
    command_ready: iceoryx2::port::notifier::Notifier<ipc::Service>,
}

/// The `sensor_ready` listener the loop sleeps on (the `sensor` trigger, the first sample, lockstep).
type SensorReady = iceoryx2::port::listener::Listener<ipc::Service>;

fn open_ports(
    setup: &ProcessSetup,
    node: &Node<ipc::Service>,
) -> anyhow::Result<(Ports, SensorReady)> {
    let instance = &setup.instance;
    let qos = setup.qos;
    let sensor = open_topic::<SensorSample>(node, instance, Topic::Sensor, qos)?;
    let command = open_topic::<ActuatorCommand>(node, instance, Topic::Command, qos)?;
    let telemetry = open_topic::<ControllerTelemetry>(node, instance, Topic::Telemetry, qos)?;
    let me = ProcessId::Controller;
    let telemetry = Outbox::new(&telemetry, instance, Topic::Telemetry, me)?;
    let events = EventSink::new(node, instance, qos, me)?;
    let sensor_ready = loop_kit::listener(node, instance, Wakeup::SensorReady)?;
    let command_ready = loop_kit::notifier(node, instance, Wakeup::CommandReady)?;
    let sensor = Inbox::new(&sensor, instance, Topic::Sensor, 2)?;
    // The command publisher comes last: the plant starts its clock once it sees it, so every
    // other port (the sensor subscription above all) must already exist.
    let command = Outbox::new(&command, instance, Topic::Command, me)?;
    let ports = Ports {
        sensor,
        command,
        telemetry,
        events,
        command_ready,
    };
    Ok((ports, sensor_ready))
}

/// What the last published step measured and how it was timed.
#[derive(Debug, Clone, Copy, Default)]
struct LastStep {
    pose: [f64; 3],
    velocity: [f64; 2],
    timing: LoopTiming,
    sample_age_ns: u64,
    ipc_hop_ns: u64,
}

/// What operators and tools send the loop: requests (re-arm, fault injection) and run-time
/// parameter changes.
struct OperatorInputs {
    requests: RequestHandler,
    parameters: ParameterInbox,
}

/// Loop state around the control law.
struct Loop {
    ports: Ports,
    requests: RequestHandler,
    /// Run-time parameter changes from the parameter thread (lock-free).
    parameters: ParameterInbox,
    stats: Option<StatsRecorder>,
    controller: TrackingController,
    sensor_watchdog: SensorWatchdog,
    /// Stale detection needs a wall clock: off in lockstep mode.
    detect_stale: bool,
    /// Notify `command_ready` after each command: the lockstep plant sleeps on it, and so does
    /// a hardware drive's loop when the controller is woken by the sensor (it writes the command
    /// as soon as it comes); a notify costs a syscall per tick, so not otherwise.
    notify_command_ready: bool,
    /// What the last published step measured and timed (the stats record it; a stale output
    /// repeats its measurement).
    last_step: LastStep,
    /// The sample [`Self::newest_sample`] returned was refused for its header: it gets the safe
    /// output, and neither its tick nor its values are used.
    header_refused: bool,
    /// The next usable sample re-synchronises the reference unless it is the next tick (start,
    /// warm start, a new plant, the end of a sensor fault).
    resync_pending: bool,
    /// Flags added to the first step's output (`WARM_STARTED`).
    first_step_flags: u32,
    /// The call that made the current output (recorded in its telemetry for replay).
    input: ControllerInput,
    last_tick: Option<u64>,
    clock: IterationClock,
    stale_wakeups: u64,
    /// A new sensor publisher appeared: the timer trigger re-aligns on its deadlines.
    realign: bool,
}

impl Loop {
    /// The loop of a process set up as `setup`, before its first sample (`warm`: the controller
    /// was restored from its predecessor's state).
    fn new(
        setup: &ProcessSetup,
        ports: Ports,
        operator: OperatorInputs,
        stats: Option<StatsRecorder>,
        controller: TrackingController,
        sensor_watchdog: SensorWatchdog,
        warm: bool,
    ) -> Self {
        Self {
            ports,
            requests: operator.requests,
            parameters: operator.parameters,
            stats,
            controller,
            sensor_watchdog,
            detect_stale: setup.mode == StackMode::Realtime,
            notify_command_ready: setup.mode == StackMode::Lockstep
                || setup.scenario.runtime.controller_trigger
                    == wmr_config::ControllerTrigger::Sensor,
            last_step: LastStep::default(),
            header_refused: false,
            resync_pending: true,
            first_step_flags: if warm {
                controller_flags::WARM_STARTED
            } else {
                0
            },
            input: ControllerInput::default(),
            last_tick: None,
            clock: IterationClock::new(setup.period_ns()),
            stale_wakeups: 0,
            realign: false,
        }
    }

    /// The newest fresh sample (increasing sequence number of the current publisher, stamp not in
    /// the future, current layout); or, if any sample of the batch was refused for its header,
    /// that sample with [`Self::header_refused`] set (garbage gets the safe output, at once).
    #[inline]
    fn newest_sample(&mut self) -> Option<(SensorSample, u64)> {
        // The values are the sensor watchdog's to judge (in `control`).
        let intake = self.ports.sensor.take(|_| true);
        if intake.new_publisher {
            self.resync_pending = true;
            self.realign = true;
        }
        self.header_refused = intake.refused.is_some();
        intake
            .refused
            .or(intake.newest)
            .map(|r| (r.sample, r.received_ns))
    }

    /// Start of every iteration: answer requests, spend an injected delay. Allocation-free.
    #[inline]
    fn begin_iteration(&mut self) {
        let tick = self.last_tick.unwrap_or(0);
        let events = &mut self.ports.events;
        self.requests.poll(|outcome| {
            // Only the plant can be re-armed: the request handler refuses it here already.
            let answer = match outcome {
                RequestOutcome::Rearm(request) => {
                    Some(refusal_event(&request, RefusalReason::Malformed))
                }
                other => other.answer_event(),
            };
            if let Some((kind, count, value)) = answer {
                events.emit(kind, tick, count, value);
            }
        });
        self.requests.inject_delay();
    }

    /// The control output for one fresh sample, through the sensor watchdog and, after a gap,
    /// a re-synchronisation. Allocation-free.
    #[inline]
    fn control(&mut self, sample: &SensorSample, received_ns: u64) -> ControlOutput {
        // A run-time parameter change takes effect at this tick, before the call (not on a
        // sample whose header, and so its tick, cannot be trusted).
        if !self.header_refused {
            self.parameters.apply(&mut self.controller, sample.tick);
        }
        self.input = ControllerInput {
            parameters: self.controller.parameters(),
            ..ControllerInput::default()
        };
        let out = self.call_controller(sample, received_ns);
        if let Some(fallback) = out.fallback {
            self.event_with(
                EventKind::FallbackEngaged,
                sample.tick,
                parameters::law_code(fallback.from) as u64,
                [f64::from(fallback.bound as u8), fallback.value],
            );
            self.parameters
                .changed_by_controller(self.controller.parameters());
        }
        if out.state_reset != 0 {
            // value[0] = 0: found while running (1: a warm restart's state, at start-up).
            self.event_with(
                EventKind::ControllerStateReset,
                sample.tick,
                u64::from(out.state_reset),
                [0.0, 0.0],
            );
        }
        out
    }

    /// The control law's call for one sample (see [`Self::control`]). Allocation-free.
    #[inline]
    fn call_controller(&mut self, sample: &SensorSample, received_ns: u64) -> ControlOutput {
        let verdict = if self.header_refused {
            self.sensor_watchdog
                .on_refused(received_ns, controller_flags::SENSOR_BAD_HEADER)
        } else {
            self.sensor_watchdog
                .on_sample(received_ns, sample.pose, sample.velocity)
        };
        match verdict.transition {
            Some(SensorTransition::Fault(bits)) => {
                self.event(EventKind::SensorFault, sample.tick, u64::from(bits));
            }
            Some(SensorTransition::Recovered) => {
                self.event(EventKind::SensorRecovered, sample.tick, 0);
                self.resync_pending = true;
            }
            None => {}
        }
        if self.header_refused {
            // Not even its tick can be trusted: nothing of the controller's state moves.
            self.input.call = controller_call::SAFE_OUTPUT;
            self.input.call_flags = verdict.flags;
            return self.controller.safe_output(verdict.flags);
        }
        if !verdict.usable {
            self.input.call = controller_call::REFUSE;
            self.input.call_flags = verdict.flags;
            return self.controller.refuse(sample.tick, verdict.flags);
        }
        let mut flags = core::mem::take(&mut self.first_step_flags);
        // In safe stop the plant does not apply our voltage: hold (0 V, state frozen, reference
        // paused) until it re-arms, then re-engage bumplessly.
        let plant_stopped = sample.flags & sensor_flags::SAFE_STOP != 0;
        if self.resync_pending {
            self.resync_pending = false;
            // A first step within the catch-up window needs no re-sync: the step itself
            // integrates the reference up to its tick.
            let contiguous = match self.controller.last_tick() {
                Some(last) => sample.tick == last + 1,
                None => sample
                    .tick
                    .checked_sub(self.controller.reference_tick())
                    .is_some_and(|ahead| ahead <= self.controller.config().max_catch_up_ticks),
            };
            if !contiguous {
                let kind = if plant_stopped {
                    self.input.resync = controller_resync::PAUSED;
                    self.input.driven_until_tick = sample.last_command_tick;
                    self.controller
                        .resync_paused(sample.tick, sample.last_command_tick)
                } else {
                    self.input.resync = controller_resync::RESYNC;
                    self.controller.resync(sample.tick)
                };
                // value[0] = 1: reset to tick 0; value[1] = 1: reference paused (safe stop).
                let flag = |k: Resync| if kind == k { 1.0 } else { 0.0 };
                self.event_with(
                    EventKind::ControllerResynced,
                    sample.tick,
                    sample.tick,
                    [flag(Resync::Reset), flag(Resync::Paused)],
                );
                flags |= controller_flags::RESYNCED;
            }
        }
        let mut out = if plant_stopped {
            self.input.call = controller_call::HOLD;
            self.controller.hold(sample.tick)
        } else {
            self.input.call = controller_call::STEP;
            self.controller
                .step(sample.tick, sample.pose, sample.velocity)
        };
        out.flags |= flags;
        self.input.added_flags = flags;
        out
    }

    /// Computes and publishes the command and telemetry for one sample. Allocation-free.
    #[inline]
    fn handle(&mut self, sample: &SensorSample, received_ns: u64, wake_ns: u64, deadline_ns: u64) {
        let out = self.control(sample, received_ns);
        let worked_ns = monotonic_ns();
        self.publish(&out, sample, received_ns, wake_ns, deadline_ns);
        let published_ns = monotonic_ns();
        if let Some(stats) = &self.stats
            && deadline_ns != 0
            && !self.header_refused
        {
            let t = &self.last_step;
            let marks = PhaseMarks {
                woke_ns: wake_ns,
                received_ns,
                worked_ns,
                published_ns,
            };
            let extra = [
                (ids::CONTROLLER_SAMPLE_AGE, t.sample_age_ns),
                (ids::CONTROLLER_IPC_HOP, t.ipc_hop_ns),
            ];
            self.clock.record_iteration(
                stats,
                TIMING_HISTOGRAMS,
                sample.tick,
                &t.timing,
                &extra,
                marks,
            );
        }
        if !self.header_refused {
            self.last_tick = Some(sample.tick);
        }
        self.end_iteration(sample.tick, wake_ns);
    }

    /// A wake-up without a fresh sample: once the input is stale, the safe output is published
    /// every period (the measurement fields repeat the last sample). Allocation-free.
    #[inline]
    fn idle(&mut self, wake_ns: u64, deadline_ns: u64) {
        self.stale_wakeups += 1;
        if !self.detect_stale {
            return;
        }
        let tick = self.last_tick.unwrap_or(0);
        if let Some(SensorTransition::Fault(bits)) = self.sensor_watchdog.on_no_sample(wake_ns) {
            self.event(EventKind::SensorFault, tick, u64::from(bits));
        }
        if self.sensor_watchdog.is_stale() {
            self.input = ControllerInput {
                call: controller_call::SAFE_OUTPUT,
                call_flags: controller_flags::SENSOR_STALE,
                parameters: self.controller.parameters(),
                ..ControllerInput::default()
            };
            let out = self.controller.safe_output(controller_flags::SENSOR_STALE);
            let last = SensorSample {
                tick,
                pose: self.last_step.pose,
                velocity: self.last_step.velocity,
                ..SensorSample::default()
            };
            self.publish(&out, &last, wake_ns, wake_ns, deadline_ns);
            self.end_iteration(tick, wake_ns);
        } else {
            // Nothing published, but the iteration's work (an injected delay) still counts.
            let work_ns = monotonic_ns().saturating_sub(wake_ns);
            self.clock
                .record_work(tick, work_ns, &mut self.ports.events);
        }
    }

    #[inline]
    fn publish(
        &mut self,
        out: &ControlOutput,
        sample: &SensorSample,
        received_ns: u64,
        wake_ns: u64,
        deadline_ns: u64,
    ) {
        let now = monotonic_ns();
        let corruption = self.requests.take_corruption();
        self.ports.command.send(
            now,
            corruption,
            |command| {
                command.sensor_seq = sample.header.seq;
                command.sensor_stamp_ns = sample.header.stamp_ns;
                command.tick = sample.tick;
                command.voltage_v = out.voltage_v;
                command.mode = out.flags;
            },
            // Fault injection: a corrupted command (the telemetry still says what was computed).
            |command, bad| {
                if let Some(bad) = bad {
                    command.voltage_v = [bad; 2];
                }
            },
        );
        if self.notify_command_ready {
            let _ = self.ports.command_ready.notify();
        }

        let step = LastStep {
            pose: sample.pose,
            velocity: sample.velocity,
            timing: self.clock.timing(deadline_ns, wake_ns),
            sample_age_ns: now.saturating_sub(sample.header.stamp_ns),
            ipc_hop_ns: received_ns.saturating_sub(sample.header.stamp_ns),
        };
        let controller = &self.controller;
        let input = self.input;
        // Same sequence number as the command: both outboxes publish once per step.
        self.ports.telemetry.send(
            monotonic_ns(),
            None,
            |t| {
                out.fill_telemetry(sample.tick, sample.pose, sample.velocity, t);
                t.sensor_seq = sample.header.seq;
                t.ipc_hop_ns = step.ipc_hop_ns;
                t.sample_age_ns = step.sample_age_ns;
                t.timing = step.timing;
                t.state = controller.snapshot();
                t.input = input;
            },
            |_, _| {},
        );
        self.last_step = step;
    }

    /// End of every iteration: the timing bookkeeping, and the samples that could not be
    /// published reported (`wake_ns` 0: lockstep, no wall clock read yet). Allocation-free.
    #[inline]
    fn end_iteration(&mut self, tick: u64, wake_ns: u64) {
        self.clock.end(tick, wake_ns, &mut self.ports.events);
        let now_ns = if wake_ns == 0 {
            monotonic_ns()
        } else {
            wake_ns
        };
        self.report_failed_publishes(tick, now_ns, false);
    }

    /// Reports the commands, telemetry and events that could not be published
    /// (`PublishFailed`, [`EventSink::report_failed_publishes`]); `final_report` at the end.
    #[inline]
    fn report_failed_publishes(&mut self, tick: u64, now_ns: u64, final_report: bool) {
        let ports = &mut self.ports;
        ports
            .events
            .report_failed_publishes(&mut ports.command, tick, now_ns, final_report);
        ports
            .events
            .report_failed_publishes(&mut ports.telemetry, tick, now_ns, final_report);
        ports
            .events
            .report_own_failed_publishes(tick, now_ns, final_report);
    }

    fn event(&mut self, kind: EventKind, tick: u64, count: u64) {
        self.event_with(kind, tick, count, [0.0; 2]);
    }

    fn event_with(&mut self, kind: EventKind, tick: u64, count: u64, value: [f64; 2]) {
        self.ports.events.emit(kind, tick, count, value);
    }

    fn finished(&self, ticks: Option<u64>) -> bool {
        matches!((self.last_tick, ticks), (Some(last), Some(end)) if last + 1 >= end)
    }

    /// Waits up to `timeout` for a fresh sample, sleeping on the `sensor_ready` event (at most 1
    /// ms at a time: a plant under the `timer` trigger does not notify it).
    fn wait_for_sample(
        &mut self,
        sensor_ready: &SensorReady,
        timeout: Duration,
        shutdown: &Shutdown,
    ) -> Option<(SensorSample, u64)> {
        let start = std::time::Instant::now();
        loop {
            if let Some(found) = self.newest_sample() {
                return Some(found);
            }
            if shutdown.requested() || start.elapsed() > timeout {
                return None;
            }
            let _ = sensor_ready.timed_wait(|_| {}, Duration::from_millis(1));
        }
    }
}

/// The controller process: set-up, the loop of its mode and trigger, and the stop.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let resume = wmr_runtime::restart::read_resume::<ControllerState>(args.resume_from.as_deref());
    // The real-time set-up comes first (mlockall can take tens of ms): the plant starts its
    // clock once we subscribe, and by then we must be ready to answer tick 0.
    let mut process = LoopProcess::start(&args.common, ProcessId::Controller, resume.is_some())?;
    let setup = &process.setup;
    let mut controller = setup
        .scenario
        .build_controller()
        .context("building the controller")?;
    let sensor_watchdog = SensorWatchdog::new(&setup.scenario.controller.sensor_watchdog)
        .context("controller.sensor_watchdog")?;
    // A warm-restart state whose integral, gain or transfer term is poisoned is refused: cold
    // start, and an event once the events publisher exists.
    let poisoned_resume = resume
        .as_ref()
        .map_or(0, |state| controller.restored_state_fault(state));
    let warm = match resume {
        Some(state) if controller.restore(&state) => {
            tracing::info!(
                last_tick = state.last_tick,
                "warm restart from the previous controller's state"
            );
            true
        }
        Some(_) => {
            tracing::warn!("the warm-restart state is not valid: cold start");
            false
        }
        None => false,
    };
    let node = &process.node;
    let requests = RequestHandler::new(
        node,
        &setup.instance,
        setup.qos,
        ProcessId::Controller,
        setup.scenario.runtime.fault_injection,
    )?;
    let stats = match setup.mode {
        StackMode::Realtime => Some(wmr_runtime::stats::spawn(setup, ProcessId::Controller)?),
        StackMode::Lockstep => None,
    };
    // The parameter service starts from what the controller runs with (a warm restart keeps
    // what was set while running). Its events publisher exists before the loop's: the recorder,
    // connecting to the loop's events publisher, lists every publisher the topic had, its too.
    let (parameter_inbox, parameter_thread) =
        parameter_service::spawn(setup, controller.parameters())?;
    // The ports last: the plant starts its clock once it sees our command publisher.
    let (ports, sensor_ready) = open_ports(setup, node)?;
    let mut recorded = vec![ports.command.id(), ports.telemetry.id(), ports.events.id()];
    recorded.extend(stats.as_ref().and_then(|(s, _)| s.publisher_id()));
    process.wait_for_recorder(&recorded)?;
    let setup = &process.setup;
    let recorder = stats.as_ref().map(|(recorder, _)| recorder.clone());
    let mut lp = Loop::new(
        setup,
        ports,
        OperatorInputs {
            requests,
            parameters: parameter_inbox,
        },
        recorder,
        controller,
        sensor_watchdog,
        warm,
    );
    // value[0] = 1: a warm start.
    lp.event_with(
        EventKind::ProcessStarted,
        0,
        0,
        [if warm { 1.0 } else { 0.0 }, 0.0],
    );
    if poisoned_resume != 0 {
        tracing::warn!(
            parts = poisoned_resume,
            "the warm-restart state is poisoned (beyond what the drive can deliver): cold start"
        );
        lp.event_with(
            EventKind::ControllerStateReset,
            0,
            u64::from(poisoned_resume),
            [1.0, 0.0],
        );
    }
    let startup = process.startup_timeout();
    process.begin_run();
    let (setup, shutdown) = (&process.setup, &process.shutdown);
    match setup.mode {
        StackMode::Lockstep => {
            while !lp.finished(setup.ticks) {
                let Some((sample, received)) = lp.wait_for_sample(&sensor_ready, startup, shutdown)
                else {
                    break;
                };
                // No wall clock in lockstep: deadline 0 marks the timing as not measured.
                lp.begin_iteration();
                lp.handle(&sample, received, received, 0);
            }
        }
        StackMode::Realtime => match setup.scenario.runtime.controller_trigger {
            ControllerTrigger::Timer => {
                timer_loop(setup, &mut lp, &sensor_ready, shutdown, startup);
            }
            ControllerTrigger::Sensor => sensor_loop(setup, &mut lp, &sensor_ready, shutdown),
        },
    }
    lp.clock.finish(&mut lp.ports.events);
    if let Some((_, thread)) = stats {
        thread.finish()?;
    }
    parameter_thread.finish()?;
    let last = lp.last_tick.unwrap_or(0);
    lp.report_failed_publishes(last, monotonic_ns(), true);
    let commands = lp.ports.command.seq();
    // value[1]: wake-ups that found no fresh sample.
    let stale = lp.stale_wakeups as f64;
    let allocations_per_cycle =
        process.stopping(&mut lp.ports.events, last, commands, commands, stale);
    tracing::info!(
        commands = lp.ports.command.seq(),
        last_tick = last,
        deadline_misses = lp.clock.deadline_misses(),
        stale_wakeups = lp.stale_wakeups,
        allocations_per_cycle,
        "controller stopped"
    );
    Ok(())
}

/// Own absolute-deadline loop, `controller_phase_offset_s` after the plant's deadlines.
fn timer_loop(
    setup: &ProcessSetup,
    lp: &mut Loop,
    sensor_ready: &SensorReady,
    shutdown: &Shutdown,
    startup: Duration,
) {
    let period_ns = setup.period_ns();
    let offset_ns = (setup.scenario.runtime.controller_phase_offset_s * 1e9).round() as u64;
    let Some((first, received)) = lp.wait_for_sample(sensor_ready, startup, shutdown) else {
        tracing::warn!("no sensor sample within {startup:?}: stopping");
        return;
    };
    lp.handle(&first, received, received, received);
    // Align on the plant: our deadline k is the plant's deadline k + offset.
    let mut timer = PeriodicTimer::new(first.timing.deadline_ns + period_ns + offset_ns, period_ns);
    // --- real-time loop: no allocation, no lock, no logging, no blocking I/O below ---
    while !shutdown.requested() && !lp.finished(setup.ticks) {
        let wake = timer.wait();
        let tick = lp.last_tick.unwrap_or(0);
        lp.clock.on_timer_wake(&wake, tick, &mut lp.ports.events);
        lp.begin_iteration();
        match lp.newest_sample() {
            Some((sample, received)) => {
                lp.handle(&sample, received, wake.woke_ns, wake.deadline_ns);
                if core::mem::take(&mut lp.realign) {
                    // A restarted plant keeps other deadlines: follow them.
                    timer = PeriodicTimer::new(
                        sample.timing.deadline_ns + period_ns + offset_ns,
                        period_ns,
                    );
                }
            }
            None => lp.idle(wake.woke_ns, wake.deadline_ns),
        }
    }
}

/// Woken by the plant's `sensor_ready` event.
fn sensor_loop(
    setup: &ProcessSetup,
    lp: &mut Loop,
    sensor_ready: &SensorReady,
    shutdown: &Shutdown,
) {
    // --- real-time loop: no allocation, no lock, no logging, no blocking I/O below ---
    // Sleeps on the listener's descriptor (no allocation, unlike a WaitSet's wait, which collects
    // the triggered descriptors in a Vec), woken at least once per period without samples, so
    // that stale input is noticed; every pending notification is drained.
    let period_ns = setup.period_ns();
    while !shutdown.requested() && !lp.finished(setup.ticks) {
        loop_kit::wait_for_notification_until(sensor_ready, monotonic_ns() + period_ns);
        let woke = monotonic_ns();
        lp.begin_iteration();
        match lp.newest_sample() {
            // In this trigger the deadline is the sample's publication.
            Some((sample, received)) => lp.handle(&sample, received, woke, sample.header.stamp_ns),
            None => lp.idle(woke, 0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmr_shared_types::{Corruption, Event};
    use wmr_test_support::{TestInstance, drain};

    type Subscriber<T> = iceoryx2::port::subscriber::Subscriber<ipc::Service, T, ()>;

    /// The controller's loop on a test instance of its own, with a plant's sensor outbox and
    /// subscribers to what the controller publishes.
    struct Rig {
        lp: Loop,
        sensor_topic: wmr_runtime::ipc::SensorTopic,
        commands_in: Subscriber<ActuatorCommand>,
        telemetry_in: Subscriber<ControllerTelemetry>,
        events_in: Subscriber<Event>,
        _sensor_ready: SensorReady,
        _parameter_thread: parameter_service::ParameterThread,
        test: TestInstance,
    }

    fn subscriber<T: core::fmt::Debug + Copy + ZeroCopySend + 'static>(
        test: &TestInstance,
        topic: Topic,
    ) -> Subscriber<T> {
        open_topic(&test.node, &test.setup.instance, topic, test.setup.qos)
            .expect("topic")
            .subscriber_builder()
            .buffer_size(16)
            .create()
            .expect("subscriber")
    }

    impl Rig {
        fn new(label: &str) -> Self {
            let test = TestInstance::new(label);
            let (setup, node) = (&test.setup, &test.node);
            let (instance, qos) = (&setup.instance, setup.qos);
            let sensor_topic = open_topic(node, instance, Topic::Sensor, qos).expect("sensor");
            let commands_in = subscriber(&test, Topic::Command);
            let telemetry_in = subscriber(&test, Topic::Telemetry);
            let events_in = subscriber(&test, Topic::Events);
            let requests = RequestHandler::new(node, instance, qos, ProcessId::Controller, false)
                .expect("requests");
            let (ports, sensor_ready) = open_ports(setup, node).expect("ports");
            let controller = setup.scenario.build_controller().expect("controller");
            let sensor_watchdog =
                SensorWatchdog::new(&setup.scenario.controller.sensor_watchdog).expect("watchdog");
            let (parameters, parameter_thread) =
                parameter_service::spawn(setup, controller.parameters()).expect("parameters");
            let lp = Loop::new(
                setup,
                ports,
                OperatorInputs {
                    requests,
                    parameters,
                },
                None,
                controller,
                sensor_watchdog,
                false,
            );
            Self {
                lp,
                sensor_topic,
                commands_in,
                telemetry_in,
                events_in,
                _sensor_ready: sensor_ready,
                _parameter_thread: parameter_thread,
                test,
            }
        }

        fn plant(&self) -> Outbox<SensorSample> {
            Outbox::new(
                &self.sensor_topic,
                &self.test.setup.instance,
                Topic::Sensor,
                ProcessId::Plant,
            )
            .expect("sensor publisher")
        }

        /// Publishes a sample of `tick` and lets the loop handle what it takes.
        fn step(&mut self, plant: &mut Outbox<SensorSample>, tick: u64, c: Option<Corruption>) {
            plant.send(monotonic_ns(), c, |s| s.tick = tick, |_, _| {});
            let (sample, received) = self.lp.newest_sample().expect("a sample");
            self.lp.handle(&sample, received, received, 0);
        }
    }

    #[test]
    fn each_sample_gets_one_command_and_one_telemetry_record_with_the_same_sequence() {
        let mut rig = Rig::new("ctl-step");
        let mut plant = rig.plant();
        for tick in 0..3 {
            rig.step(&mut plant, tick, None);
        }
        let commands = drain(&rig.commands_in);
        assert_eq!(
            commands.iter().map(|c| c.tick).collect::<Vec<_>>(),
            [0, 1, 2]
        );
        assert_eq!(
            commands.iter().map(|c| c.header.seq).collect::<Vec<_>>(),
            [1, 2, 3]
        );
        assert_eq!(commands[2].sensor_seq, 3, "answers the sample it used");
        assert!(
            commands
                .iter()
                .all(|c| c.mode & controller_flags::SAFE_OUTPUT == 0)
        );
        let telemetry: Vec<_> =
            std::iter::from_fn(|| rig.telemetry_in.receive().ok().flatten().map(|t| *t)).collect();
        assert_eq!(
            telemetry.iter().map(|t| t.header.seq).collect::<Vec<_>>(),
            [1, 2, 3]
        );
        assert_eq!(rig.lp.last_tick, Some(2));
    }

    #[test]
    fn a_sample_with_a_garbage_header_gets_the_safe_output_and_moves_nothing() {
        let mut rig = Rig::new("ctl-garbage");
        let mut plant = rig.plant();
        rig.step(&mut plant, 0, None);
        rig.step(&mut plant, 1, None);
        rig.step(&mut plant, 500, Some(Corruption::SequenceBackwards));
        let commands = drain(&rig.commands_in);
        let last = commands.last().expect("commands");
        assert_ne!(last.mode & controller_flags::SAFE_OUTPUT, 0);
        assert_ne!(last.mode & controller_flags::SENSOR_BAD_HEADER, 0);
        assert_eq!(last.voltage_v, [0.0; 2]);
        assert_eq!(rig.lp.last_tick, Some(1), "not even its tick is used");
        let faults: Vec<_> = drain(&rig.events_in)
            .into_iter()
            .filter(|e| e.kind == EventKind::SensorFault as u32)
            .collect();
        assert_eq!(faults.len(), 1);
        assert_eq!(
            faults[0].count,
            u64::from(controller_flags::SENSOR_BAD_HEADER)
        );
    }

    #[test]
    fn a_new_plant_at_another_tick_re_synchronises_the_reference() {
        let mut rig = Rig::new("ctl-resync");
        let mut first = rig.plant();
        rig.step(&mut first, 0, None);
        rig.step(&mut first, 1, None);
        drop(first);
        let mut restarted = rig.plant();
        rig.step(&mut restarted, 4000, None);
        let resynced: Vec<_> = drain(&rig.events_in)
            .into_iter()
            .filter(|e| e.kind == EventKind::ControllerResynced as u32)
            .collect();
        assert_eq!(resynced.len(), 1, "{resynced:?}");
        assert_eq!(resynced[0].count, 4000);
        let last = *drain(&rig.commands_in).last().expect("commands");
        assert_eq!(last.tick, 4000);
        assert_ne!(last.mode & controller_flags::RESYNCED, 0);
        assert_eq!(rig.lp.last_tick, Some(4000));
    }
}
