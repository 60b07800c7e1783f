//! `wmr-plant`: the plant / sensor emulator process. Every control tick it integrates the robot
//! model over the elapsed interval with the last command held, publishes a [`SensorSample`] and
//! notifies the `sensor_ready` event.
//!
//! - `realtime`: an absolute-deadline loop on CLOCK_MONOTONIC. Physics follows the clock: after a
//!   late wake-up the whole elapsed interval is integrated (in sub-steps), the missed ticks are
//!   counted, and nothing is replayed.
//! - `lockstep`: no wall clock; tick k+1 is integrated only once the command for tick k arrived.
//!
//! Faults: the command watchdog holds the last command, then goes to safe stop (flagged in every
//! sample, with events); requests on the `requests` topic re-arm it, and, when the scenario
//! enables `runtime.fault_injection`, add compute time (`delay`) or corrupt samples (`corrupt`).
//! An iteration whose work exceeds the period is an overrun: counted, one `Overrun` event per
//! episode, and the ticks it made the loop miss are skipped (integrated, never replayed in a
//! burst). A restarted plant resumes from `--resume-from FILE` (the supervisor writes it from the
//! last sample the previous plant published); without it, it starts at tick 0.
//!
//! The process is this library's [`run`]; the plumbing (intake, publishing, events, timing) is
//! the runtime's loop toolkit ([`wmr_runtime::loop_kit`]).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use iceoryx2::prelude::*;
use wmr_config::{Scenario, StackMode};
use wmr_drive::{
    Drive, DriveError, DriveKind, DriveReading, DynamixelDrive, EmulatorDrive, RoboClawDrive,
};
use wmr_plant::{
    AppliedVoltage, CommandWatchdog, EnvelopeBreach, EnvelopeGuard, PlantState, RearmRefusal,
    SafetyEnvelope, WatchdogConfig, WatchdogState, WatchdogTransition,
};
use wmr_runtime::lifecycle::{LoopProcess, Peer};
use wmr_runtime::loop_kit::{
    EventSink, Inbox, IterationClock, Outbox, PhaseMarks, TimingHistograms,
};
use wmr_runtime::requests::{RefusalReason, RequestHandler, RequestOutcome, refusal_event};
use wmr_runtime::restart::PlantResume;
use wmr_runtime::stats::StatsRecorder;
use wmr_runtime::{
    PeriodicTimer, ProcessArgs, ProcessSetup, Shutdown, Topic, Wakeup, loop_kit, monotonic_ns,
    open_topic,
};
use wmr_shared_types::{
    ActuatorCommand, EventKind, LoopTiming, ProcessId, SensorSample, histogram_ids as ids,
    sensor_flags,
};

/// The plant / sensor emulator of the wmr-rt stack.
#[derive(Debug, Parser)]
#[command(name = "wmr-plant", version, about)]
pub struct Args {
    /// The arguments every process of the stack takes.
    #[command(flatten)]
    pub common: ProcessArgs,
    /// Resume from this state (JSON: tick, pose, velocity) instead of the scenario's tick 0.
    #[arg(long)]
    pub resume_from: Option<PathBuf>,
}

/// The histograms the plant's loop records its timing in.
const TIMING_HISTOGRAMS: TimingHistograms = TimingHistograms {
    wakeup_latency: ids::PLANT_WAKEUP_LATENCY,
    wakeup_latency_corrected: ids::PLANT_WAKEUP_LATENCY_CO,
    period: ids::PLANT_PERIOD,
    compute: ids::PLANT_COMPUTE,
    phases: [
        ids::PLANT_COMPUTE_RECEIVE,
        ids::PLANT_COMPUTE_MODEL,
        ids::PLANT_COMPUTE_PUBLISH,
        ids::PLANT_COMPUTE_BOOKKEEPING,
    ],
};

/// The ports of the plant process.
struct Ports {
    sensor: Outbox<SensorSample>,
    command: Inbox<ActuatorCommand>,
    events: EventSink,
    sensor_ready: iceoryx2::port::notifier::Notifier<ipc::Service>,
    command_ready: iceoryx2::port::listener::Listener<ipc::Service>,
}

/// The plant's loop around the model: its ports and the state that is not the model.
struct PlantLoop {
    ports: Ports,
    clock: IterationClock,
    held_voltage: [f64; 2],
    held_seq: u64,
    /// Plant tick at which the held command arrived.
    held_tick: u64,
    /// Commands were refused since the previous published sample (`COMMAND_REFUSED`).
    refused_since_previous: bool,
    applied: AppliedVoltage,
    missed_ticks_total: u64,
    loop_latency_ns: u64,
    /// Watchdog bits of [`sensor_flags`] (`SAFE_STOP`, `HOLDING_COMMAND`).
    watchdog_flags: u32,
    /// Ticks were integrated but not published since the previous sample.
    missed_since_previous: bool,
    period_ns: u64,
    /// Notify `sensor_ready` after each sample: only when a controller sleeps on it (the `sensor`
    /// trigger, lockstep); a timer-triggered controller polls at its own deadlines, and a notify
    /// costs a syscall per tick.
    notify_sensor_ready: bool,
    /// The safety envelope (`[envelope]`): checked on every command and after every tick.
    envelope: EnvelopeGuard,
    /// The drive's bus faults.
    bus: BusFaults,
}

impl PlantLoop {
    fn new(
        ports: Ports,
        period_ns: u64,
        held_tick: u64,
        notify_sensor_ready: bool,
        envelope: SafetyEnvelope,
    ) -> Self {
        Self {
            ports,
            clock: IterationClock::new(period_ns),
            held_voltage: [0.0; 2],
            held_seq: 0,
            held_tick,
            refused_since_previous: false,
            applied: AppliedVoltage::default(),
            missed_ticks_total: 0,
            loop_latency_ns: 0,
            watchdog_flags: 0,
            missed_since_previous: false,
            period_ns,
            notify_sensor_ready,
            envelope: EnvelopeGuard::new(envelope),
            bus: BusFaults::default(),
        }
    }

    /// Reports a breach of the safety envelope (`EnvelopeExceeded`: `count` the limit, `value`
    /// `[value seen, limit]`) and latches the safe stop (`SafeStopEntered` unless it was in safe
    /// stop already). Allocation-free.
    #[inline]
    fn envelope_left(
        &mut self,
        breach: EnvelopeBreach,
        tick: u64,
        watchdog: Option<&mut CommandWatchdog>,
    ) {
        self.ports.events.emit(
            EventKind::EnvelopeExceeded,
            tick,
            breach.limit as u64,
            [breach.value, breach.bound],
        );
        if let Some(WatchdogTransition::SafeStopEntered {
            ticks_since_last_command,
        }) = watchdog.and_then(|w| w.stop_latched(tick))
        {
            self.ports.events.emit(
                EventKind::SafeStopEntered,
                tick,
                ticks_since_last_command * self.period_ns,
                [0.0; 2],
            );
        }
        self.watchdog_flags = sensor_flags::SAFE_STOP | sensor_flags::ENVELOPE_STOP;
    }

    /// Checks the motion of a drive's `reading` against the envelope after a tick.
    #[inline]
    fn check_motion(&mut self, reading: &DriveReading, watchdog: Option<&mut CommandWatchdog>) {
        if let Some(breach) = self
            .envelope
            .on_motion(reading.wheel_speed_rad_s, reading.velocity)
        {
            self.envelope_left(breach, reading.tick, watchdog);
        }
    }

    /// Takes the newest fresh command (see [`Inbox::take`]; a command's voltage must also be
    /// plausible to the watchdog) at `tick`. Returns it. Refused commands are not applied (the
    /// command watchdog sees no fresh command), flagged in the next sample, and reported once
    /// per episode (`InputRefused`: `count` = refused so far, `value[0]` = reason bits).
    #[inline]
    fn take_newest_command(
        &mut self,
        watchdog: &WatchdogConfig,
        tick: u64,
    ) -> Option<ActuatorCommand> {
        let bound_v = watchdog.plausible_command_v(self.envelope.envelope().max_voltage_v);
        let intake = self
            .ports
            .command
            .take(|command| WatchdogConfig::command_is_plausible(command.voltage_v, bound_v));
        if intake.refused.is_some() {
            self.refused_since_previous = true;
        }
        if let Some(reasons) = intake.refusal_to_report {
            let total = self.ports.command.refused_total();
            self.ports.events.emit(
                EventKind::InputRefused,
                tick,
                total,
                [f64::from(reasons), 0.0],
            );
        }
        let command = intake.newest?.sample;
        self.held_seq = command.header.seq;
        self.held_voltage = command.voltage_v;
        self.loop_latency_ns = command
            .header
            .stamp_ns
            .saturating_sub(command.sensor_stamp_ns);
        Some(command)
    }

    /// Publishes the drive's `reading` as the next sensor sample (with `corruption` when a
    /// fault is injected) and notifies `sensor_ready`.
    #[inline]
    fn publish(
        &mut self,
        reading: &DriveReading,
        timing: LoopTiming,
        corruption: Option<wmr_shared_types::Corruption>,
    ) {
        let mut flags = self.watchdog_flags;
        if reading.pose_estimated {
            flags |= sensor_flags::POSE_ESTIMATED;
        }
        if self.applied.saturated {
            flags |= sensor_flags::VOLTAGE_SATURATED;
        }
        if self.missed_since_previous {
            flags |= sensor_flags::MISSED_TICKS;
        }
        if self.bus.this_tick {
            flags |= sensor_flags::BUS_FAULT;
        }
        if core::mem::take(&mut self.refused_since_previous) {
            flags |= sensor_flags::COMMAND_REFUSED;
        }
        let period_ns = self.period_ns;
        let (applied_v, held_seq, held_tick) =
            (self.applied.voltage_v, self.held_seq, self.held_tick);
        let (missed, latency) = (self.missed_ticks_total, self.loop_latency_ns);
        self.ports.sensor.send(
            monotonic_ns(),
            corruption,
            |sample| {
                sample.tick = reading.tick;
                sample.plant_time_ns = reading.tick * period_ns;
                sample.pose = reading.pose;
                sample.velocity = reading.velocity;
                sample.wheel_speed_rad_s = reading.wheel_speed_rad_s;
                sample.applied_voltage_v = applied_v;
                sample.command_seq = held_seq;
                sample.last_command_tick = held_tick;
                sample.missed_ticks_total = missed;
                sample.loop_latency_ns = latency;
                sample.timing = timing;
                sample.flags = flags;
            },
            |sample, bad| {
                sample.flags |= sensor_flags::FAULT_INJECTED;
                if let Some(bad) = bad {
                    (sample.pose, sample.velocity) = ([bad; 3], [bad; 2]);
                }
            },
        );
        if self.notify_sensor_ready {
            // An error means a broken event service; the loop keeps its period regardless.
            let _ = self.ports.sensor_ready.notify();
        }
    }

    /// Answers one request (see [`RequestOutcome`]). A re-arm after a device error first has
    /// the drive clear it ([`Drive::recover`], its bus I/O before `deadline_ns`): refused
    /// (`DeviceFault`) when it cannot.
    fn answer<D: Drive>(
        &mut self,
        outcome: RequestOutcome,
        reading: &DriveReading,
        tick: u64,
        watchdog: &mut CommandWatchdog,
        drive: &mut D,
        deadline_ns: u64,
    ) {
        let (wheels, velocity) = (reading.wheel_speed_rad_s, reading.velocity);
        let (kind, count, value) = match outcome {
            RequestOutcome::Rearm(request)
                if self.bus.device_error
                    && matches!(watchdog.state(), WatchdogState::SafeStop { .. }) =>
            {
                match drive.recover(deadline_ns) {
                    Ok(()) => {
                        self.bus.device_error = false;
                        return self.answer(
                            RequestOutcome::Rearm(request),
                            reading,
                            tick,
                            watchdog,
                            drive,
                            deadline_ns,
                        );
                    }
                    Err(error) => {
                        self.bus.total += 1;
                        self.ports.events.emit(
                            EventKind::BusFault,
                            tick,
                            self.bus.total,
                            error.event_value(),
                        );
                        refusal_event(&request, RefusalReason::DeviceFault)
                    }
                }
            }
            // A latched stop (the envelope was left) re-arms only with the robot inside it.
            RequestOutcome::Rearm(request)
                if self.envelope.tripped().is_some()
                    && self
                        .envelope
                        .envelope()
                        .check_motion(wheels, velocity)
                        .is_some() =>
            {
                refusal_event(&request, RefusalReason::OutsideEnvelope)
            }
            RequestOutcome::Rearm(request) => match watchdog.rearm(tick, self.held_voltage) {
                // value[0] = 1: cleared by an explicit request.
                Ok(_) => {
                    // Inside the envelope (checked above): the latch lifts with the re-arm.
                    let _ = self.envelope.clear(wheels, velocity);
                    (EventKind::SafeStopCleared, 0, [1.0, 0.0])
                }
                Err(refusal) => refusal_event(
                    &request,
                    match refusal {
                        RearmRefusal::NotInSafeStop => RefusalReason::NothingToDo,
                        RearmRefusal::NoFreshCommand => RefusalReason::NoFreshCommand,
                        RearmRefusal::CommandOutsideEnvelope => {
                            RefusalReason::CommandOutsideEnvelope
                        }
                    },
                ),
            },
            other => match other.answer_event() {
                Some(answer) => answer,
                None => return,
            },
        };
        self.ports.events.emit(kind, tick, count, value);
    }

    /// Reports the sensor samples and events that could not be published (`PublishFailed`,
    /// [`EventSink::report_failed_publishes`]): once per iteration, and with `final_report` at
    /// the end. Allocation-free.
    #[inline]
    fn report_failed_publishes(&mut self, tick: u64, now_ns: u64, final_report: bool) {
        let ports = &mut self.ports;
        ports
            .events
            .report_failed_publishes(&mut ports.sensor, tick, now_ns, final_report);
        ports
            .events
            .report_own_failed_publishes(tick, now_ns, final_report);
    }

    /// Takes the newest fresh command at `tick` (see [`Self::take_newest_command`]), checks it
    /// against the envelope, and updates the command watchdog with it (its transitions are
    /// events). Returns the fresh command's voltage, if one came. Allocation-free.
    #[inline]
    fn intake(
        &mut self,
        config: &WatchdogConfig,
        tick: u64,
        stats: &StatsRecorder,
        watchdog: &mut CommandWatchdog,
    ) -> Option<[f64; 2]> {
        let fresh = self
            .take_newest_command(config, tick)
            .map(|command| command.voltage_v);
        if let Some(voltage_v) = fresh {
            self.held_tick = tick;
            stats.record(ids::PLANT_LOOP_LATENCY, tick, self.loop_latency_ns);
            if let Some(breach) = self.envelope.on_command(voltage_v) {
                self.envelope_left(breach, tick, Some(watchdog));
            }
        }
        match watchdog.update(tick, fresh) {
            Some(WatchdogTransition::SafeStopEntered {
                ticks_since_last_command,
            }) => {
                self.ports.events.emit(
                    EventKind::SafeStopEntered,
                    tick,
                    ticks_since_last_command * self.period_ns,
                    [0.0; 2],
                );
            }
            Some(WatchdogTransition::SafeStopCleared) => {
                self.ports
                    .events
                    .emit(EventKind::SafeStopCleared, tick, 0, [0.0; 2]);
            }
            Some(WatchdogTransition::Holding) | None => {}
        }
        fresh
    }

    /// Takes the drive's answer for `tick`: a reading becomes the state (checked against the
    /// envelope); a fault is counted and handled ([`Self::on_bus_fault`]) and the state stays
    /// the last one read, its tick moved on so that the controller sees the time pass. Returns
    /// the error when the port is gone.
    #[inline]
    fn take_reading(
        &mut self,
        answer: Result<DriveReading, DriveError>,
        reading: &mut DriveReading,
        tick: u64,
        fault_limit: u32,
        watchdog: &mut CommandWatchdog,
    ) -> Option<DriveError> {
        match answer {
            Ok(read) => {
                *reading = read;
                self.applied = read.applied;
                self.check_motion(reading, Some(watchdog));
                None
            }
            Err(error) => {
                reading.tick = tick;
                self.on_bus_fault(&error, tick, fault_limit, watchdog)
            }
        }
    }

    /// Counts and reports a bus fault and enters the safe stop it calls for. Returns the error
    /// when the port is gone (the loop ends).
    #[inline]
    fn on_bus_fault(
        &mut self,
        error: &DriveError,
        tick: u64,
        fault_limit: u32,
        watchdog: &mut CommandWatchdog,
    ) -> Option<DriveError> {
        match self
            .bus
            .on_fault(error, tick, fault_limit, &mut self.ports.events)
        {
            BusVerdict::Continue => None,
            BusVerdict::SafeStop => {
                self.bus_stop(tick, watchdog);
                None
            }
            BusVerdict::PortLost => {
                self.bus_stop(tick, watchdog);
                Some(*error)
            }
        }
    }

    /// The watchdog's bits of the next sample.
    #[inline]
    fn set_watchdog_flags(&mut self, watchdog: &CommandWatchdog, tick: u64) {
        self.watchdog_flags = match watchdog.state() {
            WatchdogState::Armed if watchdog.ramping(tick) => sensor_flags::REARM_RAMP,
            WatchdogState::Armed => 0,
            WatchdogState::Holding => sensor_flags::HOLDING_COMMAND,
            WatchdogState::SafeStop { .. } if watchdog.latched() => {
                sensor_flags::SAFE_STOP | sensor_flags::ENVELOPE_STOP
            }
            WatchdogState::SafeStop { .. } => sensor_flags::SAFE_STOP,
        };
    }

    /// Enters safe stop at once at `tick` (event `SafeStopEntered` with `value[0] = cause`: 1 the
    /// plant stopping, 2 a bus fault; nothing if in safe stop already). Allocation-free.
    #[inline]
    fn stop_now(&mut self, tick: u64, watchdog: &mut CommandWatchdog, cause: f64) {
        if let Some(WatchdogTransition::SafeStopEntered {
            ticks_since_last_command,
        }) = watchdog.stop_now(tick)
        {
            self.ports.events.emit(
                EventKind::SafeStopEntered,
                tick,
                ticks_since_last_command * self.period_ns,
                [cause, 0.0],
            );
        }
    }

    /// Enters safe stop for a bus fault. The drive's own limits and the devices' watchdogs are
    /// the rest of the defence.
    #[inline]
    fn bus_stop(&mut self, tick: u64, watchdog: &mut CommandWatchdog) {
        self.stop_now(tick, watchdog, 2.0);
    }

    /// Enters safe stop at once (if not in it yet: event `SafeStopEntered` with `value[0] = 1`,
    /// the plant stopping) and publishes a last sample of `reading` flagged `SAFE_STOP` with 0 V
    /// applied.
    fn stop_safely(&mut self, reading: &DriveReading, watchdog: &mut CommandWatchdog) {
        self.stop_now(reading.tick, watchdog, 1.0);
        self.watchdog_flags = sensor_flags::SAFE_STOP;
        self.applied.voltage_v = [0.0; 2];
        let timing = LoopTiming {
            previous_compute_ns: self.clock.previous_compute_ns(),
            deadline_misses_total: self.clock.deadline_misses(),
            overruns_total: self.clock.overruns(),
            wake_cpu: wmr_shared_types::UNKNOWN_CPU,
            sleep_cpu: wmr_shared_types::UNKNOWN_CPU,
            ..LoopTiming::default()
        };
        self.publish(reading, timing, None);
    }
}

fn open_ports(
    setup: &ProcessSetup,
    node: &Node<ipc::Service>,
) -> anyhow::Result<(Ports, Factories)> {
    let instance = &setup.instance;
    let factories = Factories {
        sensor: open_topic::<SensorSample>(node, instance, Topic::Sensor, setup.qos)?,
        command: open_topic::<ActuatorCommand>(node, instance, Topic::Command, setup.qos)?,
        events: open_topic(node, instance, Topic::Events, setup.qos)?,
    };
    let ports = Ports {
        sensor: Outbox::new(&factories.sensor, instance, Topic::Sensor, ProcessId::Plant)?,
        command: Inbox::new(&factories.command, instance, Topic::Command, 2)?,
        events: EventSink::on(&factories.events, instance, ProcessId::Plant)?,
        sensor_ready: loop_kit::notifier(node, instance, Wakeup::SensorReady)?,
        command_ready: loop_kit::listener(node, instance, Wakeup::CommandReady)?,
    };
    Ok((ports, factories))
}

/// Topic factories kept alive for the run (and used to wait for the peers).
struct Factories {
    sensor: wmr_runtime::ipc::SensorTopic,
    command: wmr_runtime::ipc::CommandTopic,
    events: wmr_runtime::ipc::EventTopic,
}

/// The resume state, if `--resume-from` names a usable one.
fn resume_state(args: &Args) -> Option<PlantResume> {
    let resume = wmr_runtime::restart::read_resume::<PlantResume>(args.resume_from.as_deref())?;
    if !resume.is_finite() {
        tracing::warn!("the resume state is not finite: cold start at tick 0");
        return None;
    }
    Some(resume)
}

/// Where a hardware drive's odometry starts: the tick and pose of point C where the previous
/// drive process left the robot, or tick 0 at the scenario's initial pose.
fn odometry_start(scenario: &Scenario, resume: Option<&PlantResume>) -> (u64, [f64; 3]) {
    resume.map_or((0, scenario.plant.initial_pose), |r| (r.tick, r.pose))
}

/// The drive process: its life ([`LoopProcess`]: start, ready, run, stop) around the loop of
/// its mode, with the drive the scenario's `[drive]` names.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let resume = resume_state(args);
    let process = LoopProcess::start(&args.common, ProcessId::Plant, resume.is_some())?;
    let setup = &process.setup;
    match setup.scenario.drive.kind {
        DriveKind::Emulator => {
            let mut plant = setup
                .scenario
                .build_plant()
                .context("building the plant model")?;
            if let Some(resume) = &resume {
                plant.resume_at(
                    resume.tick,
                    PlantState {
                        pose: resume.pose,
                        velocity: resume.velocity,
                    },
                );
                tracing::info!(
                    tick = resume.tick,
                    "resuming from the previous plant's last state"
                );
            }
            run_drive(process, EmulatorDrive::new(plant), resume.is_some())
        }
        _ if setup.mode == StackMode::Lockstep => anyhow::bail!(
            "drive.kind = {}: lockstep runs only the emulator drive",
            setup.scenario.drive.kind.name()
        ),
        DriveKind::RoboClaw => {
            let scenario = &setup.scenario;
            let config = scenario
                .drive
                .roboclaw
                .as_ref()
                .context("drive.kind = roboclaw needs [drive.roboclaw]")?;
            let (tick, pose) = odometry_start(scenario, resume.as_ref());
            let drive = RoboClawDrive::open(
                config,
                &scenario.robot,
                scenario.timing.period_s,
                tick,
                pose,
            )
            .context("configuring the RoboClaw drive")?;
            tracing::info!(
                port = %config.port.display(),
                address = config.address,
                supply_v = drive.supply_v(),
                "RoboClaw configured: both duties 0, serial timeout set"
            );
            run_drive(process, drive, resume.is_some())
        }
        DriveKind::Dynamixel => {
            let scenario = &setup.scenario;
            let config = scenario
                .drive
                .dynamixel
                .as_ref()
                .context("drive.kind = dynamixel needs [drive.dynamixel]")?;
            let (tick, pose) = odometry_start(scenario, resume.as_ref());
            let drive = DynamixelDrive::open(
                config,
                &scenario.robot,
                scenario.timing.period_s,
                tick,
                pose,
            )
            .context("configuring the DYNAMIXEL drive")?;
            tracing::info!(
                port = %config.port.display(),
                ids = ?config.ids,
                models = ?drive.models(),
                pwm_limits = ?drive.pwm_limits(),
                supply_v = drive.supply_v(),
                "DYNAMIXEL configured: PWM mode, torque off, Goal PWM 0, bus watchdog set"
            );
            run_drive(process, drive, resume.is_some())
        }
    }
}

/// The run of one drive: ports, peers and recorder, activation, the loop, the stop.
fn run_drive<D: Drive>(mut process: LoopProcess, mut drive: D, warm: bool) -> anyhow::Result<()> {
    let (setup, node) = (&process.setup, &process.node);
    let (ports, factories) = open_ports(setup, node)?;
    let requests = RequestHandler::new(
        node,
        &setup.instance,
        setup.qos,
        ProcessId::Plant,
        setup.scenario.runtime.fault_injection,
    )?;
    let stats = match setup.mode {
        StackMode::Realtime => Some(wmr_runtime::stats::spawn(setup, ProcessId::Plant)?),
        StackMode::Lockstep => None,
    };

    // Start only when the controller is there and the recorder is connected to our publishers
    // and to the controller's commands, so that nothing is lost at start: the controller
    // creates its command publisher last (after its sensor subscription). A restarted plant
    // finds them already there.
    let mut recorded = vec![ports.sensor.id(), ports.events.id()];
    recorded.extend(stats.as_ref().and_then(|(s, _)| s.publisher_id()));
    let controller_ready = || factories.command.dynamic_config().number_of_publishers() >= 1;
    process.wait_for_peers(&[Peer {
        name: "the controller",
        ready: &controller_ready,
    }]);
    recorded.extend(wmr_runtime::recorder::publishers_of(&factories.command));
    process.wait_for_recorder(&recorded)?;
    let setup = &process.setup;

    let notify = setup.mode == StackMode::Lockstep
        || setup.scenario.runtime.controller_trigger == wmr_config::ControllerTrigger::Sensor;
    let envelope = setup
        .scenario
        .safety_envelope()
        .context("the safety envelope ([envelope])")?;
    let first_tick = drive.last().tick;
    let mut lp = PlantLoop::new(ports, setup.period_ns(), first_tick, notify, envelope);
    drive
        .activate()
        .with_context(|| format!("activating the {} drive", drive.kind().name()))?;
    // value[0] = 1: a warm start (resumed from the previous plant's state).
    lp.ports.events.emit(
        EventKind::ProcessStarted,
        first_tick,
        0,
        [if warm { 1.0 } else { 0.0 }, 0.0],
    );
    let published_before = lp.ports.sensor.seq();
    process.begin_run();
    let (setup, shutdown) = (&process.setup, &process.shutdown);
    // The stats thread runs in realtime mode only.
    let ended = match stats {
        Some((stats, stats_thread)) => {
            let mut watchdog = CommandWatchdog::new(
                &setup.scenario.plant.watchdog,
                setup.scenario.timing.period_s,
                first_tick,
            )
            .context("building the command watchdog")?;
            let mut requests = requests;
            let ended = realtime_loop(
                setup,
                &mut lp,
                &mut drive,
                shutdown,
                &stats,
                &mut watchdog,
                &mut requests,
            );
            if shutdown.requested() || ended.is_err() {
                // Stopped by a signal (the supervisor's stop, or its death through the parent-
                // death signal) or by the loss of the drive: the plant's last act is a safe
                // stop, announced and published.
                let reading = *drive.last();
                lp.stop_safely(&reading, &mut watchdog);
            }
            stats_thread.finish()?;
            ended
        }
        None => lockstep_loop(setup, &mut lp, &mut drive, shutdown),
    };
    // Zero output, then the motors disabled, before the port closes (on every stop).
    let stopped = drive
        .write([0.0; 2], monotonic_ns() + 100_000_000)
        .and_then(|()| drive.deactivate());
    let tick = drive.last().tick;
    lp.report_failed_publishes(tick, monotonic_ns(), true);
    let published = lp.ports.sensor.seq();
    let allocations_per_cycle = process.stopping(
        &mut lp.ports.events,
        tick,
        published,
        published - published_before,
        0.0,
    );
    tracing::info!(
        ticks = tick,
        published,
        missed_ticks = lp.missed_ticks_total,
        deadline_misses = lp.clock.deadline_misses(),
        bus_faults = lp.bus.total,
        allocations_per_cycle,
        "plant stopped"
    );
    ended?;
    stopped.with_context(|| format!("stopping the {} drive", drive.kind().name()))
}

/// The bus budget of a drive's recovery from a device error on a re-arm, ns (an operator's
/// request at a stopped robot: not a tick's budget).
const RECOVERY_BUDGET_NS: u64 = 100_000_000;

/// The drive's bus faults: counted, reported (`BusFault`), and the robot stopped after
/// `drive.max_consecutive_faults` in a row, or at once for a device error or a lost port.
#[derive(Debug, Default)]
struct BusFaults {
    /// Faults in a row up to this tick.
    consecutive: u32,
    /// Faults of the run.
    total: u64,
    /// This tick had a fault (`BUS_FAULT` in its sample).
    this_tick: bool,
    /// A device error was reported and not yet cleared by a re-arm ([`Drive::recover`]).
    device_error: bool,
}

/// What the loop does after a bus fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BusVerdict {
    /// Keep going with the last good reading (within the consecutive-fault limit).
    Continue,
    /// Stop the robot: safe stop at 0 V (the limit reached, or a device error).
    SafeStop,
    /// The port is gone: safe stop, then the process ends (the supervisor's restart policy
    /// reopens it).
    PortLost,
}

impl BusFaults {
    /// A new tick: no fault in it yet.
    #[inline]
    fn begin_tick(&mut self) {
        self.this_tick = false;
    }

    /// Counts `error` at `tick` (a tick with several faults counts once towards the limit),
    /// reports it and says what to do. Allocation-free.
    #[inline]
    fn on_fault(
        &mut self,
        error: &DriveError,
        tick: u64,
        limit: u32,
        events: &mut EventSink,
    ) -> BusVerdict {
        self.total += 1;
        let first_of_tick = !core::mem::replace(&mut self.this_tick, true);
        if first_of_tick {
            self.consecutive = self.consecutive.saturating_add(1);
        }
        let verdict = match error {
            DriveError::PortClosed { .. } => BusVerdict::PortLost,
            _ if error.stops_at_once() || self.consecutive >= limit => BusVerdict::SafeStop,
            _ => BusVerdict::Continue,
        };
        // Reported: the first fault of an episode, the one at the limit, the first device error
        // (until a re-arm clears it), a lost port; not every tick of a fault that lasts.
        let new_device_error = matches!(error, DriveError::Device { .. })
            && !core::mem::replace(&mut self.device_error, true);
        let reported = first_of_tick && (self.consecutive == 1 || self.consecutive == limit);
        if reported || new_device_error || verdict == BusVerdict::PortLost {
            events.emit(EventKind::BusFault, tick, self.total, error.event_value());
        }
        verdict
    }

    /// The tick is over: one with no fault ends the episode.
    #[inline]
    fn end_tick(&mut self) {
        if !self.this_tick {
            self.consecutive = 0;
        }
    }
}

/// The 1 kHz loop, until the run's last tick, a stop signal or the loss of the drive's port.
///
/// Two orders of one tick, the same steps:
/// - **write, read, publish** (the emulator; a bus drive with a timer-triggered controller): at
///   the wake-up the newest command is taken and written, then the state at the tick read (for
///   the emulator: the model integrated over the interval with it held) and published.
/// - **read, publish, await, write** (a bus drive whose controller is woken by the sensor): the
///   state read and published at the wake-up, then the command computed from it awaited (until
///   half a period after the tick) and written at once, as ros2_control's read / update / write
///   in one cycle: the device applies it about a bus round trip after the tick, not a period
///   later.
#[allow(clippy::too_many_arguments)]
fn realtime_loop<D: Drive>(
    setup: &ProcessSetup,
    lp: &mut PlantLoop,
    drive: &mut D,
    shutdown: &Shutdown,
    stats: &StatsRecorder,
    watchdog: &mut CommandWatchdog,
    requests: &mut RequestHandler,
) -> anyhow::Result<()> {
    let period_ns = setup.period_ns();
    let fault_limit = setup.scenario.drive.max_consecutive_faults;
    let has_bus = drive.has_bus();
    let await_command = has_bus
        && setup.scenario.runtime.controller_trigger == wmr_config::ControllerTrigger::Sensor;
    let watchdog_config = setup.scenario.plant.watchdog;
    // The first tick (0, or the resumed one) a few periods from now, so that the first wake-up is
    // not already late; the timer counts ticks from there.
    let first_tick = drive.last().tick;
    let mut reading = *drive.last();
    let mut timer = PeriodicTimer::new(monotonic_ns() + 5 * period_ns, period_ns);
    let mut lost_port = None;
    // --- real-time loop: no allocation, no lock, no logging, no blocking I/O below ---
    let last_tick = setup.ticks.map_or(u64::MAX, |end| end - 1);
    loop {
        let wake = timer.wait();
        // A wake-up past the end still brings the physics to the last tick and publishes it, so
        // that every tick is either published or counted as missed, and the controller sees the
        // last one.
        let tick = (first_tick + wake.tick).min(last_tick);
        if shutdown.requested() || (tick == reading.tick && wake.tick > 0) || tick < reading.tick {
            break;
        }
        lp.clock.on_timer_wake(&wake, tick, &mut lp.ports.events);
        // The tick's bus I/O ends a tenth of a period before the next tick's deadline (a
        // re-arm's recovery of a device error has a whole configuration budget: that tick
        // overruns).
        let bus_deadline_ns = wake.deadline_ns + period_ns - period_ns / 10;
        requests.poll(|outcome| {
            let recovery_deadline_ns = monotonic_ns() + RECOVERY_BUDGET_NS;
            lp.answer(
                outcome,
                &reading,
                tick,
                watchdog,
                drive,
                recovery_deadline_ns,
            )
        });
        requests.inject_delay();
        let corruption = requests.take_corruption();
        let elapsed = tick - reading.tick;
        lp.missed_since_previous = elapsed > 1;
        lp.bus.begin_tick();
        if elapsed > 0 {
            lp.missed_ticks_total += elapsed - 1;
        }
        let received_ns;
        if await_command {
            received_ns = monotonic_ns();
            if elapsed > 0 {
                let read = drive.read(tick, bus_deadline_ns);
                lost_port = lp.take_reading(read, &mut reading, tick, fault_limit, watchdog);
            }
        } else {
            lp.intake(&watchdog_config, tick, stats, watchdog);
            received_ns = monotonic_ns();
            if elapsed > 0 {
                // The brake law's voltage too stays inside the envelope.
                let request = lp.envelope.envelope().clamp_voltage(watchdog.output(
                    tick,
                    elapsed,
                    lp.held_voltage,
                    reading.wheel_speed_rad_s,
                ));
                let exchanged = drive
                    .write(request, bus_deadline_ns)
                    .and_then(|()| drive.read(tick, bus_deadline_ns));
                lost_port = lp.take_reading(exchanged, &mut reading, tick, fault_limit, watchdog);
            }
        }
        lp.set_watchdog_flags(watchdog, tick);
        let worked_ns = monotonic_ns();
        let timing = lp.clock.timing(wake.deadline_ns, wake.woke_ns);
        lp.publish(&reading, timing, corruption);
        let published_ns = monotonic_ns();
        if await_command && lost_port.is_none() {
            // The command computed from this sample, written as soon as it comes.
            let await_until_ns = wake.deadline_ns + period_ns / 2;
            loop_kit::wait_for_notification_until(&lp.ports.command_ready, await_until_ns);
            lp.intake(&watchdog_config, tick, stats, watchdog);
            let request = lp.envelope.envelope().clamp_voltage(watchdog.output(
                tick,
                1,
                lp.held_voltage,
                reading.wheel_speed_rad_s,
            ));
            if let Err(error) = drive.write(request, bus_deadline_ns) {
                lost_port = lp.on_bus_fault(&error, tick, fault_limit, watchdog);
            }
        }
        lp.bus.end_tick();
        if has_bus {
            stats.record(ids::PLANT_BUS_TIME, tick, drive.last().bus_time_ns);
        }
        let marks = PhaseMarks {
            woke_ns: wake.woke_ns,
            received_ns,
            worked_ns,
            published_ns,
        };
        lp.clock
            .record_iteration(stats, TIMING_HISTOGRAMS, tick, &timing, &[], marks);
        lp.clock.end(tick, wake.woke_ns, &mut lp.ports.events);
        lp.report_failed_publishes(tick, wake.woke_ns, false);
        if tick == last_tick || lost_port.is_some() {
            break;
        }
    }
    lp.clock.finish(&mut lp.ports.events);
    match lost_port {
        Some(error) => Err(anyhow::Error::new(error).context("the drive's port is gone")),
        None => Ok(()),
    }
}

/// Deterministic loop: publish tick k, wait for the command of tick k, integrate one period.
fn lockstep_loop<D: Drive>(
    setup: &ProcessSetup,
    lp: &mut PlantLoop,
    drive: &mut D,
    shutdown: &Shutdown,
) -> anyhow::Result<()> {
    let timeout = Duration::from_secs_f64(setup.scenario.runtime.startup_timeout_s);
    let ticks = setup.ticks.unwrap_or(0);
    let mut reading = *drive.last();
    while reading.tick < ticks && !shutdown.requested() {
        lp.publish(&reading, LoopTiming::default(), None);
        let tick = reading.tick;
        lp.report_failed_publishes(tick, monotonic_ns(), false);
        let waited = std::time::Instant::now();
        loop {
            if let Some(command) = lp.take_newest_command(&setup.scenario.plant.watchdog, tick)
                && command.tick == tick
            {
                break;
            }
            if shutdown.requested() {
                return Ok(());
            }
            if waited.elapsed() > timeout {
                anyhow::bail!(
                    "lockstep: no command for tick {tick} within {timeout:?} (is wmr-controller running on instance {}?)",
                    setup.instance.name()
                );
            }
            let _ = lp
                .ports
                .command_ready
                .timed_wait(|_| {}, Duration::from_millis(10));
        }
        // The envelope as in wmr-sim: the command checked before it is applied, the motion
        // after the tick; a breach latches 0 V for the rest of the run (no re-arm here).
        if let Some(breach) = lp.envelope.on_command(lp.held_voltage) {
            lp.envelope_left(breach, tick, None);
        }
        drive.write(lp.envelope.gate(lp.held_voltage), u64::MAX)?;
        reading = drive.read(tick + 1, u64::MAX)?;
        lp.applied = reading.applied;
        lp.check_motion(&reading, None);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmr_runtime::header_check::refusal;
    use wmr_shared_types::{Corruption, Event};
    use wmr_test_support::{TestInstance, drain};

    type Subscriber<T> = iceoryx2::port::subscriber::Subscriber<ipc::Service, T, ()>;

    /// The plant's loop on a test instance of its own, with a controller's command outbox and
    /// subscribers to what the plant publishes.
    struct Rig {
        lp: PlantLoop,
        commands: Outbox<ActuatorCommand>,
        sensor_in: Subscriber<SensorSample>,
        events_in: Subscriber<Event>,
        _factories: Factories,
        test: TestInstance,
    }

    impl Rig {
        fn new(label: &str) -> Self {
            let test = TestInstance::new(label);
            let (setup, node) = (&test.setup, &test.node);
            let (ports, factories) = open_ports(setup, node).expect("ports");
            let commands = Outbox::new(
                &factories.command,
                &setup.instance,
                Topic::Command,
                ProcessId::Controller,
            )
            .expect("command publisher");
            let sensor_in = factories
                .sensor
                .subscriber_builder()
                .buffer_size(16)
                .create()
                .expect("sensor subscriber");
            let events_in = factories
                .events
                .subscriber_builder()
                .buffer_size(16)
                .create()
                .expect("events subscriber");
            let envelope = setup.scenario.safety_envelope().expect("envelope");
            let lp = PlantLoop::new(ports, setup.period_ns(), 0, true, envelope);
            Self {
                lp,
                commands,
                sensor_in,
                events_in,
                _factories: factories,
                test,
            }
        }

        fn scenario(&self) -> &wmr_config::Scenario {
            &self.test.setup.scenario
        }

        fn command(&mut self, tick: u64, voltage_v: [f64; 2]) {
            self.commands.send(
                monotonic_ns(),
                None,
                |c| {
                    c.tick = tick;
                    c.voltage_v = voltage_v;
                },
                |_, _| {},
            );
        }
    }

    #[test]
    fn a_refused_command_is_not_applied_flagged_once_and_reported_once_per_episode() {
        let mut rig = Rig::new("plant-refused");
        let watchdog = rig.scenario().plant.watchdog;
        let reading = *EmulatorDrive::new(rig.scenario().build_plant().expect("plant")).last();
        rig.command(0, [1.0, -1.0]);
        let taken = rig
            .lp
            .take_newest_command(&watchdog, 0)
            .expect("a good command");
        assert_eq!(taken.voltage_v, [1.0, -1.0]);
        assert_eq!(rig.lp.held_voltage, [1.0, -1.0]);
        // Two absurd commands: refused, the held voltage stays, one report for the episode.
        rig.command(1, [f64::NAN, 0.0]);
        assert!(rig.lp.take_newest_command(&watchdog, 1).is_none());
        rig.command(2, [1e6, 0.0]);
        assert!(rig.lp.take_newest_command(&watchdog, 2).is_none());
        assert_eq!(rig.lp.held_voltage, [1.0, -1.0]);
        let refused: Vec<_> = drain(&rig.events_in)
            .into_iter()
            .filter(|e| e.kind == EventKind::InputRefused as u32)
            .collect();
        assert_eq!(refused.len(), 1, "{refused:?}");
        assert_eq!(refused[0].value[0], f64::from(refusal::IMPLAUSIBLE_VALUE));
        assert_eq!(refused[0].tick, 1);
        // The next sample says so, the one after does not.
        rig.lp.publish(&reading, LoopTiming::default(), None);
        rig.lp.publish(&reading, LoopTiming::default(), None);
        let samples = drain(&rig.sensor_in);
        assert_eq!(samples.len(), 2);
        assert_ne!(samples[0].flags & sensor_flags::COMMAND_REFUSED, 0);
        assert_eq!(samples[1].flags & sensor_flags::COMMAND_REFUSED, 0);
        assert_eq!(
            samples[0].command_seq, 1,
            "the last fresh command's sequence"
        );
        assert_eq!(samples[1].header.seq, samples[0].header.seq + 1);
    }

    #[test]
    fn an_injected_corruption_is_flagged_and_a_stop_is_a_safe_stop_with_zero_volts() {
        let mut rig = Rig::new("plant-stop");
        let reading = *EmulatorDrive::new(rig.scenario().build_plant().expect("plant")).last();
        let mut watchdog = CommandWatchdog::new(
            &rig.scenario().plant.watchdog,
            rig.scenario().timing.period_s,
            0,
        )
        .expect("watchdog");
        rig.lp.applied.voltage_v = [3.0, 3.0];
        rig.lp.publish(
            &reading,
            LoopTiming::default(),
            Some(Corruption::NotANumber),
        );
        rig.lp.stop_safely(&reading, &mut watchdog);
        let samples = drain(&rig.sensor_in);
        assert_eq!(samples.len(), 2);
        assert_ne!(samples[0].flags & sensor_flags::FAULT_INJECTED, 0);
        assert!(samples[0].pose.iter().all(|v| v.is_nan()));
        let last = samples[1];
        assert_ne!(last.flags & sensor_flags::SAFE_STOP, 0);
        assert_eq!(last.flags & sensor_flags::FAULT_INJECTED, 0);
        assert_eq!(last.applied_voltage_v, [0.0; 2]);
        assert!(last.pose.iter().all(|v| v.is_finite()));
        let events = drain(&rig.events_in);
        let entered = events
            .iter()
            .find(|e| e.kind == EventKind::SafeStopEntered as u32)
            .expect("SafeStopEntered");
        assert_eq!(entered.value[0], 1.0, "entered because the plant stops");
    }

    #[test]
    fn bus_faults_stop_the_robot_after_the_limit_or_at_once_and_are_reported_per_episode() {
        use wmr_drive::DeviceName;
        let mut rig = Rig::new("plant-bus");
        let device = DeviceName {
            kind: DriveKind::RoboClaw,
            address: 0x80,
        };
        let late = DriveError::Timeout {
            device,
            budget_us: 500,
        };
        let events = &mut rig.lp.ports.events;
        let mut bus = BusFaults::default();
        let mut tick_with = |bus: &mut BusFaults, faults: &[&DriveError], tick| {
            bus.begin_tick();
            let verdicts: Vec<_> = faults
                .iter()
                .map(|error| bus.on_fault(error, tick, 3, &mut *events))
                .collect();
            bus.end_tick();
            verdicts
        };
        assert_eq!(tick_with(&mut bus, &[&late], 10), [BusVerdict::Continue]);
        assert_eq!(tick_with(&mut bus, &[&late], 11), [BusVerdict::Continue]);
        assert!(
            tick_with(&mut bus, &[], 12).is_empty(),
            "a good tick ends the episode"
        );
        // A tick whose read and write both fail counts once.
        assert_eq!(
            tick_with(&mut bus, &[&late, &late], 13),
            [BusVerdict::Continue, BusVerdict::Continue]
        );
        assert_eq!(tick_with(&mut bus, &[&late], 14), [BusVerdict::Continue]);
        assert_eq!(tick_with(&mut bus, &[&late], 15), [BusVerdict::SafeStop]);
        let overheated = DriveError::Device {
            device,
            reason: "temperature",
            code: 0x0004,
        };
        assert!(tick_with(&mut bus, &[], 16).is_empty());
        assert_eq!(
            tick_with(&mut bus, &[&overheated], 20),
            [BusVerdict::SafeStop]
        );
        assert_eq!(
            tick_with(&mut bus, &[&DriveError::PortClosed { device }], 21),
            [BusVerdict::PortLost]
        );
        assert_eq!(bus.total, 8);
        let reported: Vec<_> = drain(&rig.events_in)
            .into_iter()
            .filter(|e| e.kind == EventKind::BusFault as u32)
            .map(|e| (e.tick, e.count, e.value))
            .collect();
        assert_eq!(
            reported,
            [
                (10, 1, late.event_value()),
                (13, 3, late.event_value()),
                (15, 6, late.event_value()),
                (20, 7, overheated.event_value()),
                (21, 8, DriveError::PortClosed { device }.event_value()),
            ],
            "the first of each episode, the one at the limit, a device error, a lost port"
        );
        // A fault that lasts is reported once: the silent device's timeouts past the limit, the
        // device error of every tick until a re-arm clears it.
        assert!(tick_with(&mut bus, &[], 29).is_empty());
        for tick in 30..40 {
            let expected = if tick < 32 {
                BusVerdict::Continue
            } else {
                BusVerdict::SafeStop
            };
            assert_eq!(tick_with(&mut bus, &[&late], tick), [expected]);
        }
        for tick in 40..50 {
            assert_eq!(
                tick_with(&mut bus, &[&overheated], tick),
                [BusVerdict::SafeStop]
            );
        }
        let reported: Vec<_> = drain(&rig.events_in)
            .into_iter()
            .filter(|e| e.kind == EventKind::BusFault as u32)
            .map(|e| e.tick)
            .collect();
        assert_eq!(
            reported,
            [30, 32],
            "the device error was reported at tick 20 already"
        );
        // A sample of a faulty tick says so.
        let reading = *EmulatorDrive::new(rig.scenario().build_plant().expect("plant")).last();
        rig.lp.bus.this_tick = true;
        rig.lp.publish(&reading, LoopTiming::default(), None);
        let samples = drain(&rig.sensor_in);
        assert_ne!(samples[0].flags & sensor_flags::BUS_FAULT, 0);
        assert_eq!(
            samples[0].flags & sensor_flags::POSE_ESTIMATED,
            0,
            "the emulator's is true"
        );
    }
}
