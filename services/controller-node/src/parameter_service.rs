//! Run-time parameters of the running controller, its side: the thread that serves the
//! instance's parameter service ([`wmr_runtime::parameters`], where the tools ask) and the
//! lock-free handoff to the loop.
//!
//! A change (`wmr-stack set`, the monitor) is parsed and validated by the thread with the rules
//! of the configuration file ([`wmr_config::parameters`]), turned into the values that differ,
//! and handed to the loop through a one-slot lock-free queue; the loop applies it before the
//! next call of the control law (all the values on the same tick, [`ParameterInbox::apply`],
//! allocation-free) and answers with that tick. The thread then answers the client and records
//! one `ParameterChanged` event per value (old, new, the tick), so the run's files and a replay
//! have it. A refused change changes nothing and says why.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use crossbeam_queue::ArrayQueue;
use wmr_config::parameters::{apply_runtime_change, describe};
use wmr_controller::{ControllerConfig, TrackingController, parameters};
use wmr_runtime::loop_kit::EventSink;
use wmr_runtime::parameters::open_service;
use wmr_runtime::{ProcessSetup, Topic, monotonic_ns, open_topic};
use wmr_shared_types::{
    ControllerParameters, EventKind, Header, PARAMETER_COUNT, ParameterRequest, ParameterResponse,
    ProcessId, parameter_request, parameter_status,
};

/// How long the thread waits for the loop to apply a change before taking it back.
const APPLY_TIMEOUT: Duration = Duration::from_secs(2);

/// A change for the loop: `values` where `mask` has the value's bit; the others stay as the
/// loop has them (the fallback may have changed the law meanwhile).
#[derive(Debug, Clone, Copy)]
struct ParameterChange {
    generation: u64,
    mask: u32,
    values: [f64; PARAMETER_COUNT],
}

/// The loop's answer to a change.
#[derive(Debug, Clone, Copy)]
struct ChangeAnswer {
    generation: u64,
    /// The tick of the call that first used it.
    tick: u64,
    old: ControllerParameters,
    /// The parameters after it (the old ones when refused).
    new: ControllerParameters,
    refused: Option<wmr_controller::ParameterError>,
}

/// The loop's side of the handoff: lock-free, allocation-free.
#[derive(Clone)]
pub struct ParameterInbox {
    changes: Arc<ArrayQueue<ParameterChange>>,
    answers: Arc<ArrayQueue<ChangeAnswer>>,
    /// The loop's parameters whenever the controller changed them itself (the fallback law).
    changed_by_loop: Arc<ArrayQueue<ControllerParameters>>,
}

impl ParameterInbox {
    /// Applies a pending change to `controller` before its call for `tick` (all values at
    /// once); returns whether one was applied. Allocation-free, lock-free.
    #[inline]
    pub fn apply(&self, controller: &mut TrackingController, tick: u64) -> bool {
        let Some(change) = self.changes.pop() else {
            return false;
        };
        let old = controller.parameters();
        let requested = parameters::merged(&old, &change.values, change.mask, change.generation);
        let refused = controller.set_parameters(&requested).err();
        // The thread waits for exactly this answer; its slot is free.
        let _ = self.answers.push(ChangeAnswer {
            generation: change.generation,
            tick,
            old,
            new: controller.parameters(),
            refused,
        });
        refused.is_none()
    }

    /// Tells the service that the controller changed its parameters itself (the fallback law
    /// engaged), so that `get` and the next change start from them. Allocation-free.
    #[inline]
    pub fn changed_by_controller(&self, parameters: ControllerParameters) {
        if self.changed_by_loop.push(parameters).is_err() {
            let _ = self.changed_by_loop.pop();
            let _ = self.changed_by_loop.push(parameters);
        }
    }
}

/// The thread serving the parameter service; its `finish` stops it.
pub type ParameterThread = wmr_runtime::helper_thread::HelperThread;

/// Starts the parameter service of the controller that starts with `initial` (its scenario's
/// parameters, or those a warm restart restored); returns the loop's inbox. The thread owns its
/// iceoryx2 node and leaves the loop's CPU and priority.
pub fn spawn(
    setup: &ProcessSetup,
    initial: ControllerParameters,
) -> anyhow::Result<(ParameterInbox, ParameterThread)> {
    let inbox = ParameterInbox {
        changes: Arc::new(ArrayQueue::new(1)),
        answers: Arc::new(ArrayQueue::new(1)),
        changed_by_loop: Arc::new(ArrayQueue::new(4)),
    };
    let thread_inbox = inbox.clone();
    let setup = setup.clone();
    let thread = ParameterThread::spawn("parameters", move |stop, ready| {
        serve(&setup, initial, &thread_inbox, stop, ready)
    })?;
    Ok((inbox, thread))
}

/// The thread: answers requests until `stop`.
fn serve(
    setup: &ProcessSetup,
    initial: ControllerParameters,
    inbox: &ParameterInbox,
    stop: &AtomicBool,
    ready: wmr_runtime::helper_thread::Ready,
) -> anyhow::Result<()> {
    let node = setup.instance.node("controller-parameters")?;
    let service = open_service(&node, &setup.instance)?;
    let server = service
        .server_builder()
        .create()
        .context("parameter service: server")?;
    let events_topic = open_topic(&node, &setup.instance, Topic::Events, setup.qos)?;
    // Its own source: the loop publishes events too, each publisher with its own sequence.
    let mut events = EventSink::on(
        &events_topic,
        &setup.instance,
        ProcessId::ControllerParameters,
    )?;
    let mut state = ServiceState {
        base: setup.scenario.controller,
        period_s: setup.scenario.timing.period_s,
        current: initial,
        last_tick: 0,
    };
    ready.signal();
    let mut seq = 0u64;
    while !stop.load(Ordering::Relaxed) {
        while let Some(parameters) = inbox.changed_by_loop.pop() {
            state.current = parameters;
        }
        let request = match server.receive() {
            Ok(Some(request)) => request,
            Ok(None) => {
                std::thread::sleep(Duration::from_millis(2));
                continue;
            }
            Err(e) => {
                tracing::warn!("parameter service: receiving a request: {e:?}");
                std::thread::sleep(Duration::from_millis(50));
                continue;
            }
        };
        let (status, tick, text) = state.answer(&request, inbox, &mut events);
        seq += 1;
        let header = Header::new(ProcessId::Controller, seq, monotonic_ns());
        let response = ParameterResponse::new(header, status, tick, state.current, &text);
        if let Err(e) = request.send_copy(response) {
            tracing::warn!("parameter service: answering: {e:?}");
        }
    }
    Ok(())
}

/// What the thread knows of the loop's parameters.
struct ServiceState {
    /// The scenario's `[controller]` (the keys that cannot change come from it, and the
    /// run-time ranges are drawn around its values).
    base: ControllerConfig,
    /// The control period, s (the sampled loop's limits).
    period_s: f64,
    current: ControllerParameters,
    last_tick: u64,
}

impl ServiceState {
    /// The configuration in effect.
    fn config(&self) -> ControllerConfig {
        parameters::apply(&self.base, &self.current.values).unwrap_or(self.base)
    }

    fn answer(
        &mut self,
        request: &ParameterRequest,
        inbox: &ParameterInbox,
        events: &mut EventSink,
    ) -> (u32, u64, String) {
        let text = request.text();
        let refused = |message: String| (parameter_status::REFUSED, self.last_tick, message);
        match request.kind {
            parameter_request::GET => {
                let keys: Vec<&str> = text.split_whitespace().collect();
                match describe(&self.config(), &keys) {
                    Ok(listing) => (parameter_status::CURRENT, self.last_tick, listing),
                    Err(e) => refused(e.to_string()),
                }
            }
            parameter_request::SET => {
                let assignments: Vec<&str> =
                    text.lines().filter(|l| !l.trim().is_empty()).collect();
                match apply_runtime_change(&self.base, &self.config(), &assignments, self.period_s)
                {
                    Ok(changed) => self.hand_over(&changed, inbox, events),
                    Err(e) => refused(e.to_string()),
                }
            }
            other => refused(format!("unknown request kind {other}")),
        }
    }

    /// Hands `changed` to the loop and waits for the tick it took effect on.
    fn hand_over(
        &mut self,
        changed: &ControllerConfig,
        inbox: &ParameterInbox,
        events: &mut EventSink,
    ) -> (u32, u64, String) {
        let wanted = parameters::of_config(changed, self.current.generation + 1);
        let mask = parameters::differing(&wanted.values, &self.current.values);
        if mask == 0 {
            return (
                parameter_status::APPLIED,
                self.last_tick,
                "no value changed".into(),
            );
        }
        let change = ParameterChange {
            generation: wanted.generation,
            mask,
            values: wanted.values,
        };
        while inbox.answers.pop().is_some() {}
        if inbox.changes.push(change).is_err() {
            return (
                parameter_status::REFUSED,
                self.last_tick,
                "another change is still waiting for the loop: nothing applied".into(),
            );
        }
        let start = Instant::now();
        let answer = loop {
            if let Some(answer) = inbox.answers.pop()
                && answer.generation == change.generation
            {
                break answer;
            }
            if start.elapsed() > APPLY_TIMEOUT && inbox.changes.pop().is_some() {
                return (
                    parameter_status::REFUSED,
                    self.last_tick,
                    format!(
                        "the controller computed no step for {APPLY_TIMEOUT:?} (no fresh sensor \
                         samples?): nothing applied"
                    ),
                );
            }
            std::thread::sleep(Duration::from_micros(500));
        };
        self.last_tick = answer.tick;
        self.current = answer.new;
        if let Some(error) = answer.refused {
            return (
                parameter_status::REFUSED,
                answer.tick,
                format!("controller.{error}: nothing applied"),
            );
        }
        let mut lines = Vec::new();
        let changed = parameters::differing(&answer.old.values, &answer.new.values);
        for i in (0..PARAMETER_COUNT).filter(|i| changed & (1 << i) != 0) {
            let (old, new) = (answer.old.values[i], answer.new.values[i]);
            events.emit(
                EventKind::ParameterChanged,
                answer.tick,
                i as u64,
                [old, new],
            );
            let shown = |v: f64| match i {
                parameters::LAW | parameters::FALLBACK_LAW => parameters::law_of_code(v)
                    .map_or_else(|| "none".to_owned(), |l| l.name().to_owned()),
                _ => v.to_string(),
            };
            lines.push(format!(
                "{}: {} -> {}",
                parameters::KEYS[i],
                shown(old),
                shown(new)
            ));
        }
        let text = format!(
            "applied from tick {} (generation {}): {}",
            answer.tick,
            answer.new.generation,
            lines.join(", ")
        );
        (parameter_status::APPLIED, answer.tick, text)
    }
}
