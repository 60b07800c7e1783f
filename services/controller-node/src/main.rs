//! `wmr-controller`: the 1 kHz loop around the control-law library. For every fresh sensor sample
//! it computes the voltages, publishes an [`ActuatorCommand`] carrying the sample's sequence number
//! and time stamp, and publishes [`ControllerTelemetry`] (errors, S, gamma_hat, mode, the state
//! snapshot for warm restarts, and the loop's timing) for the logger.
//!
//! Triggers (`runtime.controller_trigger`, realtime mode): `timer`, its own absolute-deadline loop
//! `controller_phase_offset_s` after the plant's tick (aligned on the plant's deadlines carried in
//! the samples); or `sensor`, woken by the plant's `sensor_ready` event through a WaitSet. In
//! lockstep mode it is woken by every sample and answers each one. The reference is evaluated at
//! the plant's tick carried in the sample, so a missed tick never shifts it.

use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use iceoryx2::prelude::*;
use wmr_config::{ControllerTrigger, StackMode};
use wmr_controller::TrackingController;
use wmr_runtime::stats::StatsRecorder;
use wmr_runtime::{
    PeriodicTimer, ProcessArgs, ProcessSetup, Shutdown, Topic, Wakeup, exit_on_error, monotonic_ns,
    open_topic, open_wakeup, rt,
};
use wmr_shared_types::{
    ActuatorCommand, ControllerTelemetry, Event, EventKind, Header, LoopTiming, ProcessId,
    SensorSample, histogram_ids as ids,
};

/// The 1 kHz controller of the wmr-rt stack.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: ProcessArgs,
}

#[global_allocator]
static ALLOCATOR: wmr_runtime::alloc_count::CountingAllocator =
    wmr_runtime::alloc_count::CountingAllocator;

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    args.common.init_logging("controller");
    exit_on_error("wmr-controller", || run(&args))
}

struct Ports {
    sensor: iceoryx2::port::subscriber::Subscriber<ipc::Service, SensorSample, ()>,
    command: iceoryx2::port::publisher::Publisher<ipc::Service, ActuatorCommand, ()>,
    telemetry: iceoryx2::port::publisher::Publisher<ipc::Service, ControllerTelemetry, ()>,
    events: iceoryx2::port::publisher::Publisher<ipc::Service, Event, ()>,
    sensor_ready: iceoryx2::port::listener::Listener<ipc::Service>,
    command_ready: iceoryx2::port::notifier::Notifier<ipc::Service>,
}

fn open_ports(setup: &ProcessSetup, node: &Node<ipc::Service>) -> anyhow::Result<Ports> {
    let instance = &setup.instance;
    let qos = setup.qos;
    let sensor = open_topic::<SensorSample>(node, instance, Topic::Sensor, qos)?;
    let command = open_topic::<ActuatorCommand>(node, instance, Topic::Command, qos)?;
    let telemetry = open_topic::<ControllerTelemetry>(node, instance, Topic::Telemetry, qos)?;
    let events = open_topic::<Event>(node, instance, Topic::Events, qos)?;
    let command = command
        .publisher_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("command publisher: {e:?}"))?;
    let telemetry = telemetry
        .publisher_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("telemetry publisher: {e:?}"))?;
    let events = events
        .publisher_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("events publisher: {e:?}"))?;
    let sensor_ready = open_wakeup(node, instance, Wakeup::SensorReady)?
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("sensor_ready listener: {e:?}"))?;
    let command_ready = open_wakeup(node, instance, Wakeup::CommandReady)?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("command_ready notifier: {e:?}"))?;
    // The sensor subscription comes last: the plant starts its clock once it sees it, so every
    // other port must already exist.
    let sensor = sensor
        .subscriber_builder()
        .buffer_size(2)
        .create()
        .map_err(|e| anyhow::anyhow!("sensor subscriber: {e:?}"))?;
    Ok(Ports {
        sensor,
        command,
        telemetry,
        events,
        sensor_ready,
        command_ready,
    })
}

/// Loop state around the control law.
struct Loop<'a> {
    ports: &'a Ports,
    stats: Option<StatsRecorder>,
    controller: TrackingController,
    telemetry: ControllerTelemetry,
    /// Steps published: the sequence number of both the command and the telemetry of a step.
    command_seq: u64,
    event_seq: u64,
    last_sensor_seq: u64,
    last_tick: Option<u64>,
    previous_wake_ns: u64,
    previous_compute_ns: u64,
    deadline_misses: u64,
    stale_wakeups: u64,
}

impl Loop<'_> {
    /// The newest fresh sample (new sequence number, current layout), if any.
    #[inline]
    fn newest_sample(&mut self) -> Option<(SensorSample, u64)> {
        let mut newest = None;
        while let Ok(Some(sample)) = self.ports.sensor.receive() {
            let received_ns = monotonic_ns();
            let sample = *sample;
            if sample.header.has_current_layout() && sample.header.seq > self.last_sensor_seq {
                self.last_sensor_seq = sample.header.seq;
                newest = Some((sample, received_ns));
            }
        }
        newest
    }

    /// Computes and publishes the command and telemetry for one sample. Allocation-free.
    #[inline]
    fn handle(&mut self, sample: &SensorSample, received_ns: u64, wake_ns: u64, deadline_ns: u64) {
        let out = self
            .controller
            .step(sample.tick, sample.pose, sample.velocity);
        self.command_seq += 1;
        let now = monotonic_ns();
        let command = ActuatorCommand {
            header: Header::new(ProcessId::Controller, self.command_seq, now),
            sensor_seq: sample.header.seq,
            sensor_stamp_ns: sample.header.stamp_ns,
            tick: sample.tick,
            voltage_v: out.voltage_v,
            mode: out.flags,
            reserved: 0,
        };
        let _ = self.ports.command.send_copy(command);
        let _ = self.ports.command_ready.notify();

        let t = &mut self.telemetry;
        out.fill_telemetry(sample.tick, sample.pose, sample.velocity, t);
        t.header = Header::new(ProcessId::Controller, self.command_seq, monotonic_ns());
        t.sensor_seq = sample.header.seq;
        t.ipc_hop_ns = received_ns.saturating_sub(sample.header.stamp_ns);
        t.sample_age_ns = now.saturating_sub(sample.header.stamp_ns);
        t.timing = LoopTiming {
            deadline_ns,
            wakeup_latency_ns: wake_ns.saturating_sub(deadline_ns),
            period_ns: wake_ns.saturating_sub(self.previous_wake_ns),
            previous_compute_ns: self.previous_compute_ns,
            deadline_misses_total: self.deadline_misses,
        };
        t.state = self.controller.snapshot();
        let _ = self.ports.telemetry.send_copy(*t);
        if let Some(stats) = &self.stats
            && deadline_ns != 0
        {
            let tick = sample.tick;
            stats.record(
                ids::CONTROLLER_WAKEUP_LATENCY,
                tick,
                t.timing.wakeup_latency_ns,
            );
            stats.record_corrected(
                ids::CONTROLLER_WAKEUP_LATENCY_CO,
                tick,
                t.timing.wakeup_latency_ns,
            );
            if self.previous_wake_ns != 0 {
                stats.record(ids::CONTROLLER_PERIOD, tick, t.timing.period_ns);
            }
            if self.previous_compute_ns != 0 {
                stats.record(ids::CONTROLLER_COMPUTE, tick, self.previous_compute_ns);
            }
            stats.record(ids::CONTROLLER_SAMPLE_AGE, tick, t.sample_age_ns);
            stats.record(ids::CONTROLLER_IPC_HOP, tick, t.ipc_hop_ns);
        }
        self.last_tick = Some(sample.tick);
        self.previous_wake_ns = wake_ns;
        self.previous_compute_ns = monotonic_ns().saturating_sub(wake_ns);
    }

    fn event(&mut self, kind: EventKind, tick: u64, count: u64) {
        self.event_with(kind, tick, count, [0.0; 2]);
    }

    fn event_with(&mut self, kind: EventKind, tick: u64, count: u64, value: [f64; 2]) {
        self.event_seq += 1;
        let event = Event::new(
            ProcessId::Controller,
            self.event_seq,
            monotonic_ns(),
            kind,
            tick,
            count,
            value,
        );
        let _ = self.ports.events.send_copy(event);
    }

    fn finished(&self, ticks: Option<u64>) -> bool {
        matches!((self.last_tick, ticks), (Some(last), Some(end)) if last + 1 >= end)
    }

    /// Waits up to `timeout` for a fresh sample, sleeping on the `sensor_ready` event.
    fn wait_for_sample(
        &mut self,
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
            let _ = self
                .ports
                .sensor_ready
                .timed_wait(|_| {}, Duration::from_millis(10));
        }
    }
}

fn run(args: &Args) -> anyhow::Result<()> {
    let setup = args.common.resolve()?;
    let shutdown = Shutdown::install()?;
    // Real-time set-up first (mlockall can take tens of ms): the plant starts its clock once we
    // subscribe, and by then we must be ready to answer tick 0.
    let rt = match setup.mode {
        StackMode::Realtime => rt::apply(
            &setup.scenario.runtime.controller,
            setup.scenario.runtime.lock_memory,
        ),
        StackMode::Lockstep => rt::RtReport::default(),
    };
    setup.write_json("rt-controller.json", &rt)?;
    let controller = setup
        .scenario
        .build_controller()
        .context("building the controller")?;
    let node = setup.instance.node("controller")?;
    let ports = open_ports(&setup, &node)?;
    let stats = match setup.mode {
        StackMode::Realtime => Some(wmr_runtime::stats::spawn(&setup, ProcessId::Controller)?),
        StackMode::Lockstep => None,
    };
    let mut lp = Loop {
        ports: &ports,
        stats: stats.as_ref().map(|(recorder, _)| recorder.clone()),
        controller,
        telemetry: ControllerTelemetry::default(),
        command_seq: 0,
        event_seq: 0,
        last_sensor_seq: 0,
        last_tick: None,
        previous_wake_ns: 0,
        previous_compute_ns: 0,
        deadline_misses: 0,
        stale_wakeups: 0,
    };
    lp.event(EventKind::ProcessStarted, 0, 0);
    let startup = Duration::from_secs_f64(setup.scenario.runtime.startup_timeout_s);
    let allocations_before = wmr_runtime::alloc_count::allocations();
    match setup.mode {
        StackMode::Lockstep => {
            while !lp.finished(setup.ticks) {
                let Some((sample, received)) = lp.wait_for_sample(startup, &shutdown) else {
                    break;
                };
                // No wall clock in lockstep: deadline 0 marks the timing as not measured.
                lp.handle(&sample, received, received, 0);
            }
        }
        StackMode::Realtime => match setup.scenario.runtime.controller_trigger {
            ControllerTrigger::Timer => timer_loop(&setup, &mut lp, &shutdown, startup),
            ControllerTrigger::Sensor => sensor_loop(&setup, &mut lp, &shutdown)?,
        },
    }
    if let Some((_, thread)) = stats {
        thread.finish()?;
    }
    let last = lp.last_tick.unwrap_or(0);
    let allocations_per_cycle = (wmr_runtime::alloc_count::allocations() - allocations_before)
        as f64
        / lp.command_seq.max(1) as f64;
    // value[0]: allocations per loop cycle; value[1]: wake-ups that found no fresh sample.
    lp.event_with(
        EventKind::ProcessStopping,
        last,
        lp.command_seq,
        [allocations_per_cycle, lp.stale_wakeups as f64],
    );
    tracing::info!(
        commands = lp.command_seq,
        last_tick = last,
        deadline_misses = lp.deadline_misses,
        stale_wakeups = lp.stale_wakeups,
        allocations_per_cycle,
        "controller stopped"
    );
    Ok(())
}

/// Own absolute-deadline loop, `controller_phase_offset_s` after the plant's deadlines.
fn timer_loop(setup: &ProcessSetup, lp: &mut Loop<'_>, shutdown: &Shutdown, startup: Duration) {
    let period_ns = setup.period_ns();
    let offset_ns = (setup.scenario.runtime.controller_phase_offset_s * 1e9).round() as u64;
    let Some((first, received)) = lp.wait_for_sample(startup, shutdown) else {
        tracing::warn!("no sensor sample within {startup:?}: stopping");
        return;
    };
    lp.handle(&first, received, received, received);
    // Align on the plant: our deadline k is the plant's deadline k + offset.
    let mut timer = PeriodicTimer::new(first.timing.deadline_ns + period_ns + offset_ns, period_ns);
    // --- real-time loop: no allocation, no lock, no logging, no blocking I/O below ---
    while !shutdown.requested() && !lp.finished(setup.ticks) {
        let wake = timer.wait();
        if wake.skipped > 0 {
            lp.deadline_misses += 1;
        }
        match lp.newest_sample() {
            Some((sample, received)) => {
                lp.handle(&sample, received, wake.woke_ns, wake.deadline_ns)
            }
            None => lp.stale_wakeups += 1,
        }
    }
}

/// Woken by the plant's `sensor_ready` event through a WaitSet.
fn sensor_loop(setup: &ProcessSetup, lp: &mut Loop<'_>, shutdown: &Shutdown) -> anyhow::Result<()> {
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("creating the WaitSet: {e:?}"))?;
    let _guard = waitset
        .attach_notification(&lp.ports.sensor_ready)
        .map_err(|e| anyhow::anyhow!("attaching sensor_ready to the WaitSet: {e:?}"))?;
    // --- real-time loop: no allocation, no lock, no logging, no blocking I/O below ---
    while !shutdown.requested() && !lp.finished(setup.ticks) {
        let _ = waitset.wait_and_process_once_with_timeout(
            |_| CallbackProgression::Stop,
            Duration::from_millis(100),
        );
        let woke = monotonic_ns();
        let _ = lp.ports.sensor_ready.try_wait(|_| {});
        if let Some((sample, received)) = lp.newest_sample() {
            // In this trigger the deadline is the sample's publication.
            lp.handle(&sample, received, woke, sample.header.stamp_ns);
        }
    }
    Ok(())
}
