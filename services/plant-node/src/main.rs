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

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use iceoryx2::prelude::*;
use wmr_config::StackMode;
use wmr_plant::{
    AppliedVoltage, CommandWatchdog, Plant, PlantState, RearmRefusal, WatchdogState,
    WatchdogTransition,
};
use wmr_runtime::header_check::{HeaderCheck, HeaderVerdict};
use wmr_runtime::requests::{RefusalReason, RequestHandler, RequestOutcome, refusal_event};
use wmr_runtime::restart::PlantResume;
use wmr_runtime::stats::StatsRecorder;
use wmr_runtime::{
    OverrunEpisode, OverrunMonitor, PeriodicTimer, ProcessArgs, ProcessSetup, Shutdown, Topic,
    Wakeup, monotonic_ns, open_topic, open_wakeup, rt,
};
use wmr_shared_types::{
    ActuatorCommand, Corruption, Event, EventKind, Header, LATE_WAKEUP_EVENT_NS, LoopTiming,
    ProcessId, SensorSample, histogram_ids as ids, sensor_flags,
};

/// The plant / sensor emulator of the wmr-rt stack.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: ProcessArgs,
    /// Resume from this state (JSON: tick, pose, velocity) instead of the scenario's tick 0.
    #[arg(long)]
    resume_from: Option<PathBuf>,
}

#[global_allocator]
static ALLOCATOR: wmr_runtime::alloc_count::CountingAllocator =
    wmr_runtime::alloc_count::CountingAllocator;

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    args.common.init_logging("plant");
    wmr_runtime::exit_on_error_or_stop_signal("wmr-plant", || run(&args))
}

/// The ports of the plant process.
struct Ports {
    sensor: iceoryx2::port::publisher::Publisher<ipc::Service, SensorSample, ()>,
    command: iceoryx2::port::subscriber::Subscriber<ipc::Service, ActuatorCommand, ()>,
    events: iceoryx2::port::publisher::Publisher<ipc::Service, Event, ()>,
    sensor_ready: iceoryx2::port::notifier::Notifier<ipc::Service>,
    command_ready: iceoryx2::port::listener::Listener<ipc::Service>,
}

/// The state of the loop that is not the model.
#[derive(Debug, Default)]
struct LoopState {
    seq: u64,
    event_seq: u64,
    held_voltage: [f64; 2],
    held_seq: u64,
    /// Plant tick at which the held command arrived.
    held_tick: u64,
    /// Sequence and stamp check of the commands, per publisher (a restarted controller is a new
    /// publisher whose sequence starts over).
    command_header: HeaderCheck,
    /// Reasons of a refusal that starts an episode, to report as an `InputRefused` event.
    refusal_to_report: Option<u32>,
    /// Commands were refused since the previous published sample (`COMMAND_REFUSED`).
    refused_since_previous: bool,
    /// Sequence number of the last sample published uncorrupted (a `SequenceBackwards`
    /// corruption goes below it).
    last_clean_seq: u64,
    applied: AppliedVoltage,
    missed_ticks_total: u64,
    loop_latency_ns: u64,
    previous_wake_ns: u64,
    previous_compute_ns: u64,
    /// Watchdog bits of [`sensor_flags`] (`SAFE_STOP`, `HOLDING_COMMAND`).
    watchdog_flags: u32,
    /// Ticks were integrated but not published since the previous sample.
    missed_since_previous: bool,
    /// Corruption to apply to the next published sample (fault injection).
    corruption: Option<Corruption>,
    overruns: OverrunMonitor,
}

impl LoopState {
    /// Takes the newest fresh command (increasing sequence number of the current publisher,
    /// stamp not in the future, the current layout). Returns it. Refused commands are not
    /// applied (the command watchdog sees no fresh command), flagged in the next sample, and
    /// reported once per episode.
    #[inline]
    fn take_newest_command(
        &mut self,
        ports: &Ports,
        watchdog_config: &wmr_plant::WatchdogConfig,
    ) -> Option<ActuatorCommand> {
        let mut newest = None;
        while let Ok(Some(sample)) = ports.command.receive() {
            let received_ns = monotonic_ns();
            let publisher = sample.header().publisher_id().value();
            let command = *sample;
            if !command.header.has_current_layout() {
                continue;
            }
            match self.command_header.check(
                publisher,
                &command.header,
                received_ns,
                watchdog_config.command_is_plausible(command.voltage_v),
            ) {
                HeaderVerdict::Fresh { .. } => {
                    self.held_seq = command.header.seq;
                    newest = Some(command);
                }
                HeaderVerdict::Refused {
                    reasons,
                    first_in_episode,
                } => {
                    self.refused_since_previous = true;
                    if first_in_episode {
                        self.refusal_to_report = Some(reasons);
                    }
                }
            }
        }
        if let Some(command) = newest {
            self.held_voltage = command.voltage_v;
            self.loop_latency_ns = command
                .header
                .stamp_ns
                .saturating_sub(command.sensor_stamp_ns);
        }
        newest
    }

    #[inline]
    fn publish(&mut self, ports: &Ports, plant: &Plant, period_ns: u64, timing: LoopTiming) {
        let state = plant.state();
        self.seq += 1;
        let mut flags = self.watchdog_flags;
        if self.applied.saturated {
            flags |= sensor_flags::VOLTAGE_SATURATED;
        }
        if self.missed_since_previous {
            flags |= sensor_flags::MISSED_TICKS;
        }
        if core::mem::take(&mut self.refused_since_previous) {
            flags |= sensor_flags::COMMAND_REFUSED;
        }
        let now = monotonic_ns();
        let mut header = Header::new(ProcessId::Plant, self.seq, now);
        let corruption = self.corruption.take();
        if corruption.is_some() {
            flags |= sensor_flags::FAULT_INJECTED;
        }
        let (mut pose, mut velocity) = (state.pose, state.velocity);
        match corruption {
            None => self.last_clean_seq = self.seq,
            Some(c) => {
                if !c.corrupt_header(&mut header, self.last_clean_seq)
                    && let Some(bad) = c.bad_value()
                {
                    (pose, velocity) = ([bad; 3], [bad; 2]);
                }
            }
        }
        let sample = SensorSample {
            header,
            tick: plant.tick(),
            plant_time_ns: plant.tick() * period_ns,
            pose,
            velocity,
            wheel_speed_rad_s: plant.wheel_speeds_rad_s(),
            applied_voltage_v: self.applied.voltage_v,
            command_seq: self.held_seq,
            last_command_tick: self.held_tick,
            missed_ticks_total: self.missed_ticks_total,
            loop_latency_ns: self.loop_latency_ns,
            timing,
            flags,
            reserved: 0,
        };
        // Errors here mean a broken shared-memory segment; the loop keeps its period regardless.
        let _ = ports.sensor.send_copy(sample);
        let _ = ports.sensor_ready.notify();
    }

    fn event(&mut self, ports: &Ports, kind: EventKind, tick: u64, count: u64) {
        self.event_with(ports, kind, tick, count, [0.0; 2]);
    }

    fn event_with(
        &mut self,
        ports: &Ports,
        kind: EventKind,
        tick: u64,
        count: u64,
        value: [f64; 2],
    ) {
        self.event_seq += 1;
        let event = Event::new(
            ProcessId::Plant,
            self.event_seq,
            monotonic_ns(),
            kind,
            tick,
            count,
            value,
        );
        let _ = ports.events.send_copy(event);
    }

    /// Reports a closed overrun episode: `count` = iterations, `value` = [longest work ns, 0].
    fn overrun_event(&mut self, ports: &Ports, episode: OverrunEpisode) {
        self.event_with(
            ports,
            EventKind::Overrun,
            episode.first_tick,
            episode.iterations,
            [episode.max_work_ns as f64, 0.0],
        );
    }

    /// Answers one request (see [`RequestOutcome`]).
    fn answer(
        &mut self,
        ports: &Ports,
        outcome: RequestOutcome,
        tick: u64,
        watchdog: &mut CommandWatchdog,
    ) {
        let (kind, count, value) = match outcome {
            RequestOutcome::Rearm(request) => match watchdog.rearm(tick, self.held_voltage) {
                // value[0] = 1: cleared by an explicit request.
                Ok(_) => (EventKind::SafeStopCleared, 0, [1.0, 0.0]),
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
        self.event_with(ports, kind, tick, count, value);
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
        events: open_topic::<Event>(node, instance, Topic::Events, setup.qos)?,
    };
    let ports = Ports {
        sensor: factories
            .sensor
            .publisher_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("sensor publisher: {e:?}"))?,
        command: factories
            .command
            .subscriber_builder()
            .buffer_size(2)
            .create()
            .map_err(|e| anyhow::anyhow!("command subscriber: {e:?}"))?,
        events: factories
            .events
            .publisher_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("events publisher: {e:?}"))?,
        sensor_ready: open_wakeup(node, instance, Wakeup::SensorReady)?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("sensor_ready notifier: {e:?}"))?,
        command_ready: open_wakeup(node, instance, Wakeup::CommandReady)?
            .listener_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("command_ready listener: {e:?}"))?,
    };
    Ok((ports, factories))
}

/// Topic factories kept alive for the run (and used to wait for the peers).
struct Factories {
    sensor: wmr_runtime::ipc::SensorTopic,
    command: wmr_runtime::ipc::CommandTopic,
    events: wmr_runtime::ipc::EventTopic,
}

fn run(args: &Args) -> anyhow::Result<()> {
    let setup = args.common.resolve()?;
    let shutdown = Shutdown::install()?;
    // Real-time set-up before anything else (mlockall can take tens of ms).
    let rt = match setup.mode {
        StackMode::Realtime => rt::apply(
            &setup.scenario.runtime.plant,
            setup.scenario.runtime.lock_memory,
        ),
        StackMode::Lockstep => rt::RtReport::default(),
    };
    setup.write_json("rt-plant.json", &rt)?;
    let node = setup.instance.node("plant")?;
    let (ports, factories) = open_ports(&setup, &node)?;
    let mut plant = setup
        .scenario
        .build_plant()
        .context("building the plant model")?;

    let resume = match &args.resume_from {
        None => None,
        Some(path) => match wmr_runtime::restart::read::<PlantResume>(path) {
            Ok(resume) if resume.is_finite() => Some(resume),
            Ok(_) => {
                tracing::warn!(path = %path.display(), "resume state is not finite: cold start");
                None
            }
            Err(e) => {
                tracing::warn!("cannot resume ({e:#}): cold start at tick 0");
                None
            }
        },
    };
    if let Some(resume) = resume {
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
    let requests = RequestHandler::new(
        &node,
        &setup.instance,
        setup.qos,
        ProcessId::Plant,
        setup.scenario.runtime.fault_injection,
    )?;

    // Start only when the controller and the logger are ready, so that nothing is lost at start:
    // the controller creates its command publisher last (after its sensor subscription), the
    // logger subscribes to the events last. A restarted plant finds them already there.
    let timeout = Duration::from_secs_f64(setup.scenario.runtime.startup_timeout_s);
    let start = std::time::Instant::now();
    let ready = || {
        factories.command.dynamic_config().number_of_publishers() >= 1
            && factories.events.dynamic_config().number_of_subscribers() >= 1
    };
    while !ready() && !shutdown.requested() {
        if start.elapsed() > timeout {
            tracing::warn!(
                "controller or logger not ready after {timeout:?}: starting anyway \
                 (their first samples may be lost)"
            );
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }

    let mut state = LoopState {
        held_tick: plant.tick(),
        ..LoopState::default()
    };
    // value[0] = 1: a warm start (resumed from the previous plant's state).
    let warm = if resume.is_some() { 1.0 } else { 0.0 };
    state.event_with(
        &ports,
        EventKind::ProcessStarted,
        plant.tick(),
        0,
        [warm, 0.0],
    );
    let allocations_before = wmr_runtime::alloc_count::allocations();
    let published_before = state.seq;
    let report = match setup.mode {
        StackMode::Realtime => {
            let (stats, stats_thread) = wmr_runtime::stats::spawn(&setup, ProcessId::Plant)?;
            let mut watchdog = CommandWatchdog::new(
                &setup.scenario.plant.watchdog,
                setup.scenario.timing.period_s,
                plant.tick(),
            )
            .context("building the command watchdog")?;
            let mut requests = requests;
            let misses = realtime_loop(
                &setup,
                &ports,
                &mut plant,
                &mut state,
                &shutdown,
                &stats,
                &mut watchdog,
                &mut requests,
            );
            if shutdown.requested() {
                // Stopped by a signal (the supervisor's stop, or its death through the parent-
                // death signal): the plant's last act is a safe stop, announced and published.
                stop_safely(&setup, &ports, &plant, &mut state, &mut watchdog, misses);
            }
            stats_thread.finish()?;
            misses
        }
        StackMode::Lockstep => lockstep_loop(&setup, &ports, &mut plant, &mut state, &shutdown)?,
    };
    let cycles = (state.seq - published_before).max(1);
    let allocations_per_cycle =
        (wmr_runtime::alloc_count::allocations() - allocations_before) as f64 / cycles as f64;
    // value[0]: allocations per loop cycle (iceoryx2's own; the project's code makes none).
    state.event_with(
        &ports,
        EventKind::ProcessStopping,
        plant.tick(),
        state.seq,
        [allocations_per_cycle, 0.0],
    );
    tracing::info!(
        ticks = plant.tick(),
        published = state.seq,
        missed_ticks = state.missed_ticks_total,
        deadline_misses = report,
        allocations_per_cycle,
        "plant stopped"
    );
    Ok(())
}

/// Enters safe stop at once (if not in it yet: event `SafeStopEntered` with `value[0] = 1`, the
/// plant stopping) and publishes a last sample flagged `SAFE_STOP` with 0 V applied.
fn stop_safely(
    setup: &ProcessSetup,
    ports: &Ports,
    plant: &Plant,
    state: &mut LoopState,
    watchdog: &mut CommandWatchdog,
    deadline_misses: u64,
) {
    let tick = plant.tick();
    let period_ns = setup.period_ns();
    if let Some(WatchdogTransition::SafeStopEntered {
        ticks_since_last_command,
    }) = watchdog.stop_now(tick)
    {
        state.event_with(
            ports,
            EventKind::SafeStopEntered,
            tick,
            ticks_since_last_command * period_ns,
            [1.0, 0.0],
        );
    }
    state.watchdog_flags = sensor_flags::SAFE_STOP;
    state.applied.voltage_v = [0.0; 2];
    let timing = LoopTiming {
        previous_compute_ns: state.previous_compute_ns,
        deadline_misses_total: deadline_misses,
        overruns_total: state.overruns.total(),
        ..LoopTiming::default()
    };
    state.publish(ports, plant, period_ns, timing);
}

/// The 1 kHz loop. Returns the number of deadline misses (late wake-ups that skipped periods).
#[allow(clippy::too_many_arguments)]
fn realtime_loop(
    setup: &ProcessSetup,
    ports: &Ports,
    plant: &mut Plant,
    state: &mut LoopState,
    shutdown: &Shutdown,
    stats: &StatsRecorder,
    watchdog: &mut CommandWatchdog,
    requests: &mut RequestHandler,
) -> u64 {
    let period_ns = setup.period_ns();
    // The first tick (0, or the resumed one) a few periods from now, so that the first wake-up is
    // not already late; the timer counts ticks from there.
    let first_tick = plant.tick();
    let mut timer = PeriodicTimer::new(monotonic_ns() + 5 * period_ns, period_ns);
    let mut deadline_misses = 0u64;
    // --- real-time loop: no allocation, no lock, no logging, no blocking I/O below ---
    let last_tick = setup.ticks.map_or(u64::MAX, |end| end - 1);
    loop {
        let wake = timer.wait();
        // A wake-up past the end still brings the physics to the last tick and publishes it, so
        // that every tick is either published or counted as missed, and the controller sees the
        // last one.
        let tick = (first_tick + wake.tick).min(last_tick);
        if shutdown.requested() || (tick == plant.tick() && wake.tick > 0) || tick < plant.tick() {
            break;
        }
        if wake.skipped > 0 {
            deadline_misses += 1;
        }
        if wake.latency_ns() >= LATE_WAKEUP_EVENT_NS {
            state.event(ports, EventKind::LateWakeup, tick, wake.latency_ns());
        }
        requests.poll(|outcome| state.answer(ports, outcome, tick, watchdog));
        requests.inject_delay();
        state.corruption = requests.take_corruption();
        let fresh = state
            .take_newest_command(ports, &setup.scenario.plant.watchdog)
            .map(|command| command.voltage_v);
        if fresh.is_some() {
            state.held_tick = tick;
            stats.record(ids::PLANT_LOOP_LATENCY, tick, state.loop_latency_ns);
        }
        if let Some(reasons) = state.refusal_to_report.take() {
            let total = state.command_header.refused_total();
            state.event_with(
                ports,
                EventKind::InputRefused,
                tick,
                total,
                [f64::from(reasons), 0.0],
            );
        }
        match watchdog.update(tick, fresh) {
            Some(WatchdogTransition::SafeStopEntered {
                ticks_since_last_command,
            }) => state.event(
                ports,
                EventKind::SafeStopEntered,
                tick,
                ticks_since_last_command * period_ns,
            ),
            Some(WatchdogTransition::SafeStopCleared) => {
                state.event(ports, EventKind::SafeStopCleared, tick, 0);
            }
            Some(WatchdogTransition::Holding) | None => {}
        }
        state.watchdog_flags = match watchdog.state() {
            WatchdogState::Armed if watchdog.ramping(tick) => sensor_flags::REARM_RAMP,
            WatchdogState::Armed => 0,
            WatchdogState::Holding => sensor_flags::HOLDING_COMMAND,
            WatchdogState::SafeStop { .. } => sensor_flags::SAFE_STOP,
        };
        let elapsed = tick - plant.tick();
        state.missed_since_previous = elapsed > 1;
        if elapsed > 0 {
            state.missed_ticks_total += elapsed - 1;
            let request = watchdog.output(
                tick,
                elapsed,
                state.held_voltage,
                plant.wheel_speeds_rad_s(),
            );
            state.applied = plant.advance(request, elapsed);
        }
        let timing = LoopTiming {
            deadline_ns: wake.deadline_ns,
            wakeup_latency_ns: wake.latency_ns(),
            period_ns: wake.woke_ns.saturating_sub(state.previous_wake_ns),
            previous_compute_ns: state.previous_compute_ns,
            deadline_misses_total: deadline_misses,
            overruns_total: state.overruns.total(),
        };
        state.publish(ports, plant, period_ns, timing);
        stats.record(ids::PLANT_WAKEUP_LATENCY, tick, timing.wakeup_latency_ns);
        stats.record_corrected(ids::PLANT_WAKEUP_LATENCY_CO, tick, timing.wakeup_latency_ns);
        if state.previous_wake_ns != 0 {
            stats.record(ids::PLANT_PERIOD, tick, timing.period_ns);
        }
        if state.previous_compute_ns != 0 {
            stats.record(ids::PLANT_COMPUTE, tick, state.previous_compute_ns);
        }
        state.previous_wake_ns = wake.woke_ns;
        state.previous_compute_ns = monotonic_ns().saturating_sub(wake.woke_ns);
        if let Some(episode) = state
            .overruns
            .record(tick, state.previous_compute_ns, period_ns)
        {
            state.overrun_event(ports, episode);
        }
        if tick == last_tick {
            break;
        }
    }
    if let Some(episode) = state.overruns.finish() {
        state.overrun_event(ports, episode);
    }
    deadline_misses
}

/// Deterministic loop: publish tick k, wait for the command of tick k, integrate one period.
fn lockstep_loop(
    setup: &ProcessSetup,
    ports: &Ports,
    plant: &mut Plant,
    state: &mut LoopState,
    shutdown: &Shutdown,
) -> anyhow::Result<u64> {
    let period_ns = setup.period_ns();
    let timeout = Duration::from_secs_f64(setup.scenario.runtime.startup_timeout_s);
    let ticks = setup.ticks.unwrap_or(0);
    while plant.tick() < ticks && !shutdown.requested() {
        state.publish(ports, plant, period_ns, LoopTiming::default());
        let tick = plant.tick();
        let waited = std::time::Instant::now();
        loop {
            if let Some(command) = state.take_newest_command(ports, &setup.scenario.plant.watchdog)
                && command.tick == tick
            {
                break;
            }
            if shutdown.requested() {
                return Ok(0);
            }
            if waited.elapsed() > timeout {
                anyhow::bail!(
                    "lockstep: no command for tick {tick} within {timeout:?} (is wmr-controller running on instance {}?)",
                    setup.instance.name()
                );
            }
            let _ = ports
                .command_ready
                .timed_wait(|_| {}, Duration::from_millis(10));
        }
        state.applied = plant.advance(state.held_voltage, 1);
    }
    Ok(0)
}
