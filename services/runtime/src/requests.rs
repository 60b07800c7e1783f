//! The `requests` topic: operator requests (re-arm, black-box dump) and fault injection (delay,
//! sensor corruption) for the loop processes and the logger, and the tool side that sends them.
//!
//! A loop polls its [`RequestHandler`] once per tick (a non-blocking `receive`, no allocation).
//! Fault-injection requests are honoured only when the scenario sets `runtime.fault_injection`;
//! every request addressed to a process is answered by that process with an event, so a tool can
//! tell "done" from "refused" from "nobody listening".

use std::time::Duration;

use anyhow::Context;
use iceoryx2::prelude::*;
use wmr_shared_types::{Corruption, Event, EventKind, Header, ProcessId, Request, RequestKind};

use crate::{Instance, Topic, TopicQos, monotonic_ns, open_running_topic, open_topic};

/// Longest extra compute time one delay request may add per tick, ns (100 ms).
pub const MAX_DELAY_NS: u64 = 100_000_000;
/// Most ticks one fault request may last.
pub const MAX_FAULT_TICKS: u64 = 1_000_000;

/// Why a request was refused (`value[0]` of the `RequestRefused` event).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefusalReason {
    /// Fault injection is disabled by `runtime.fault_injection = false`.
    FaultInjectionDisabled = 1,
    /// Unknown kind, a kind this process does not serve, or values out of range.
    Malformed = 2,
    /// Nothing to do (a re-arm while not in safe stop).
    NothingToDo = 3,
    /// A re-arm onto a command outside the normal envelope
    /// (`plant.watchdog.rearm_max_command_v`): the plant stays in safe stop.
    CommandOutsideEnvelope = 4,
    /// A re-arm while no fresh command arrives (no controller is driving): the plant stays in
    /// safe stop.
    NoFreshCommand = 5,
    /// A black-box dump asked of a logger that records everything (`logger.mode = "full"`).
    NotBlackBox = 6,
    /// A re-arm while the robot moves outside the safety envelope (`[envelope]`): the plant
    /// stays in its latched stop.
    OutsideEnvelope = 7,
    /// A re-arm after a device error the drive could not clear (a DYNAMIXEL hardware error
    /// needs the servo rebooted): the plant stays in safe stop.
    DeviceFault = 8,
}

impl RefusalReason {
    /// Decodes `value[0]` of a `RequestRefused` event; `None` for an unknown value.
    pub fn from_raw(raw: u32) -> Option<Self> {
        Some(match raw {
            1 => Self::FaultInjectionDisabled,
            2 => Self::Malformed,
            3 => Self::NothingToDo,
            4 => Self::CommandOutsideEnvelope,
            5 => Self::NoFreshCommand,
            6 => Self::NotBlackBox,
            7 => Self::OutsideEnvelope,
            8 => Self::DeviceFault,
            _ => return None,
        })
    }

    /// What the refusal means, for an operator.
    pub fn describe(self) -> &'static str {
        match self {
            Self::FaultInjectionDisabled => {
                "fault injection is disabled (runtime.fault_injection = false)"
            }
            Self::Malformed => "the request is malformed or not served by this process",
            Self::NothingToDo => "nothing to do (the plant is not in safe stop)",
            Self::CommandOutsideEnvelope => {
                "the command the plant would re-arm onto is outside the normal envelope \
                 (plant.watchdog.rearm_max_command_v)"
            }
            Self::NoFreshCommand => "no fresh command arrives (no controller is driving)",
            Self::NotBlackBox => {
                "the logger records everything (logger.mode = \"full\"): there is no black box \
                 to dump; run.mcap holds the whole run"
            }
            Self::OutsideEnvelope => {
                "the robot still moves outside the safety envelope ([envelope]): the plant stays \
                 in its latched stop until it is inside"
            }
            Self::DeviceFault => {
                "the drive's device reports an error the drive could not clear (its BusFault \
                 event says which; a DYNAMIXEL hardware error needs the servo rebooted): the \
                 plant stays in safe stop"
            }
        }
    }
}

/// What the loop must do about a request it received.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RequestOutcome {
    /// Re-arm the plant's watchdog (the plant answers with `SafeStopCleared` or a refusal).
    Rearm(Request),
    /// Write the black box now (the logger answers with `DumpRequested` or a refusal).
    Dump(Request),
    /// A fault was accepted and is now active (answer: `FaultInjected`).
    FaultAccepted(Request),
    /// The request is refused (answer: `RequestRefused`).
    Refused(Request, RefusalReason),
}

/// The loop side: receives requests for one process and keeps the active faults.
pub struct RequestHandler {
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, Request, ()>,
    faults: FaultState,
}

/// The requests' logic without the port: which request is accepted, and the active faults.
#[derive(Debug, Clone)]
pub struct FaultState {
    me: ProcessId,
    fault_injection: bool,
    delay_ticks_left: u64,
    delay_ns: u64,
    corrupt_ticks_left: u64,
    corruption: Corruption,
}

impl RequestHandler {
    /// Subscribes `node` to the instance's requests for process `me`.
    pub fn new(
        node: &Node<ipc::Service>,
        instance: &Instance,
        qos: TopicQos,
        me: ProcessId,
        fault_injection: bool,
    ) -> anyhow::Result<Self> {
        let subscriber = open_topic::<Request>(node, instance, Topic::Requests, qos)?
            .subscriber_builder()
            .create()
            .context("requests subscriber")?;
        Ok(Self {
            subscriber,
            faults: FaultState::new(me, fault_injection),
        })
    }

    /// Takes every pending request for this process; `answer` is called once per request.
    /// Allocation-free and non-blocking.
    #[inline]
    pub fn poll(&mut self, mut answer: impl FnMut(RequestOutcome)) {
        while let Ok(Some(sample)) = self.subscriber.receive() {
            let request = *sample;
            if request.target != self.faults.me as u32 || !request.header.has_current_layout() {
                continue;
            }
            answer(self.faults.accept(request));
        }
    }

    /// See [`FaultState::inject_delay`].
    #[inline]
    pub fn inject_delay(&mut self) -> bool {
        self.faults.inject_delay()
    }

    /// See [`FaultState::take_corruption`].
    #[inline]
    pub fn take_corruption(&mut self) -> Option<Corruption> {
        self.faults.take_corruption()
    }
}

impl FaultState {
    /// No active fault; fault-injection requests honoured only when `fault_injection`.
    pub fn new(me: ProcessId, fault_injection: bool) -> Self {
        Self {
            me,
            fault_injection,
            delay_ticks_left: 0,
            delay_ns: 0,
            corrupt_ticks_left: 0,
            corruption: Corruption::NotANumber,
        }
    }

    /// Decides about one request addressed to this process, activating the fault it asks for.
    pub fn accept(&mut self, request: Request) -> RequestOutcome {
        let refuse = |reason| RequestOutcome::Refused(request, reason);
        let Some(kind) = RequestKind::from_raw(request.kind) else {
            return refuse(RefusalReason::Malformed);
        };
        // The operator's requests: always honoured by the one process that serves them.
        match (kind, self.me) {
            (RequestKind::Rearm, ProcessId::Plant) => return RequestOutcome::Rearm(request),
            (RequestKind::Dump, ProcessId::Logger) => return RequestOutcome::Dump(request),
            (RequestKind::Rearm | RequestKind::Dump, _) | (_, ProcessId::Logger) => {
                return refuse(RefusalReason::Malformed);
            }
            _ => {}
        }
        if !self.fault_injection {
            return refuse(RefusalReason::FaultInjectionDisabled);
        }
        if request.ticks == 0 || request.ticks > MAX_FAULT_TICKS {
            return refuse(RefusalReason::Malformed);
        }
        match kind {
            RequestKind::Delay if request.delay_ns > 0 && request.delay_ns <= MAX_DELAY_NS => {
                self.delay_ticks_left = request.ticks;
                self.delay_ns = request.delay_ns;
            }
            RequestKind::CorruptSensor | RequestKind::CorruptCommand
                if kind.corrupted_by() == Some(self.me) =>
            {
                let Some(corruption) = Corruption::from_raw(request.corruption) else {
                    return refuse(RefusalReason::Malformed);
                };
                self.corrupt_ticks_left = request.ticks;
                self.corruption = corruption;
            }
            _ => return refuse(RefusalReason::Malformed),
        }
        RequestOutcome::FaultAccepted(request)
    }

    /// Spends the injected extra compute time of this tick, if a delay fault is active: a busy
    /// wait (the loop is working, not sleeping). Returns whether it delayed.
    #[inline]
    pub fn inject_delay(&mut self) -> bool {
        if self.delay_ticks_left == 0 {
            return false;
        }
        self.delay_ticks_left -= 1;
        let until = monotonic_ns() + self.delay_ns;
        while monotonic_ns() < until {
            core::hint::spin_loop();
        }
        true
    }

    /// The corruption to apply to this tick's sensor sample, if a corruption fault is active.
    #[inline]
    pub fn take_corruption(&mut self) -> Option<Corruption> {
        if self.corrupt_ticks_left == 0 {
            return None;
        }
        self.corrupt_ticks_left -= 1;
        Some(self.corruption)
    }
}

impl RequestOutcome {
    /// The answering event `(kind, count, value)` of a fault request: `FaultInjected`
    /// (`count`: the request kind; `value`: ticks and the delay in ns or the corruption code) or
    /// `RequestRefused` (`value[0]`: the [`RefusalReason`]). `None` for a re-arm, which only the
    /// plant's watchdog can answer (see [`refusal_event`]), and a dump, which only the logger's
    /// mode can (`DumpRequested` or [`RefusalReason::NotBlackBox`]).
    pub fn answer_event(&self) -> Option<(EventKind, u64, [f64; 2])> {
        match self {
            Self::Rearm(_) | Self::Dump(_) => None,
            Self::FaultAccepted(request) => {
                let detail = match RequestKind::from_raw(request.kind) {
                    Some(RequestKind::Delay) => request.delay_ns as f64,
                    _ => f64::from(request.corruption),
                };
                Some((
                    EventKind::FaultInjected,
                    u64::from(request.kind),
                    [request.ticks as f64, detail],
                ))
            }
            Self::Refused(request, reason) => Some(refusal_event(request, *reason)),
        }
    }
}

/// The `RequestRefused` event `(kind, count, value)` for `request`.
pub fn refusal_event(request: &Request, reason: RefusalReason) -> (EventKind, u64, [f64; 2]) {
    (
        EventKind::RequestRefused,
        u64::from(request.kind),
        [f64::from(reason as u32), 0.0],
    )
}

/// How the target process answered a request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Answer {
    /// The fault is active (`FaultInjected`), the plant re-armed (`SafeStopCleared`) or the
    /// logger's black box is writing (`DumpRequested`).
    Done,
    /// Refused, and why.
    Refused(Option<RefusalReason>),
}

/// What a refusal means, for an operator (also for a reason code this build does not know).
pub fn describe_refusal(reason: Option<RefusalReason>) -> &'static str {
    reason.map_or(
        "for a reason this tool does not know",
        RefusalReason::describe,
    )
}

/// Sends one request to a running instance (tool side) and waits up to `timeout` for the target's
/// answer event. The topics are opened as the running stack made them, whatever its scenario's
/// buffer sizes ([`open_running_topic`]). Fails with a clear message when the instance does not
/// run, no process listens or none answers in time.
pub fn send_request(
    instance: &Instance,
    request: Request,
    timeout: Duration,
) -> anyhow::Result<Answer> {
    instance.require_running()?;
    let node = instance.node("tool")?;
    let answers = open_running_topic::<Event>(&node, instance, Topic::Events)?
        .subscriber_builder()
        .history_request(0)
        .create()
        .context("events subscriber")?;
    let topic = open_running_topic::<Request>(&node, instance, Topic::Requests)?;
    let publisher = topic
        .publisher_builder()
        .create()
        .context("requests publisher")?;
    let start = std::time::Instant::now();
    while topic.dynamic_config().number_of_subscribers() == 0 {
        anyhow::ensure!(
            start.elapsed() < timeout,
            "no process of instance {} listens to requests (is the stack running?)",
            instance.name()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    publisher
        .send_copy(request)
        .context("sending the request")
        .context("requests topic")?;
    // The publisher must live until the target took the request: wait for its answer.
    while start.elapsed() < timeout {
        while let Ok(Some(event)) = answers.receive() {
            if event.header.source != request.target {
                continue;
            }
            let about_this = event.count == u64::from(request.kind);
            match EventKind::from_raw(event.kind) {
                Some(EventKind::FaultInjected | EventKind::DumpRequested) if about_this => {
                    return Ok(Answer::Done);
                }
                Some(EventKind::SafeStopCleared) if request.kind == RequestKind::Rearm as u32 => {
                    return Ok(Answer::Done);
                }
                Some(EventKind::RequestRefused) if about_this => {
                    return Ok(Answer::Refused(RefusalReason::from_raw(
                        event.value[0] as u32,
                    )));
                }
                _ => {}
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    anyhow::bail!("no answer from the target within {timeout:?} (is it stopped or overloaded?)")
}

/// A request of `kind` for `target`, stamped now, from the tool `source`.
pub fn new_request(source: ProcessId, seq: u64, target: ProcessId, kind: RequestKind) -> Request {
    Request {
        header: Header::new(source, seq, monotonic_ns()),
        target: target as u32,
        kind: kind as u32,
        ..Request::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(target: ProcessId, kind: RequestKind, ticks: u64, delay_ns: u64) -> Request {
        Request {
            ticks,
            delay_ns,
            corruption: Corruption::OutOfRange as u32,
            ..new_request(ProcessId::Supervisor, 1, target, kind)
        }
    }

    #[test]
    fn fault_injection_is_refused_unless_enabled_but_rearm_always_works() {
        let mut off = FaultState::new(ProcessId::Plant, false);
        let delay = request(ProcessId::Plant, RequestKind::Delay, 10, 1_000_000);
        assert_eq!(
            off.accept(delay),
            RequestOutcome::Refused(delay, RefusalReason::FaultInjectionDisabled)
        );
        assert!(!off.inject_delay());
        let rearm = request(ProcessId::Plant, RequestKind::Rearm, 0, 0);
        assert_eq!(off.accept(rearm), RequestOutcome::Rearm(rearm));
        // Only the plant can be re-armed or have its samples corrupted.
        let mut controller = FaultState::new(ProcessId::Controller, true);
        let rearm = request(ProcessId::Controller, RequestKind::Rearm, 0, 0);
        assert!(matches!(
            controller.accept(rearm),
            RequestOutcome::Refused(_, RefusalReason::Malformed)
        ));
        let corrupt = request(ProcessId::Controller, RequestKind::CorruptSensor, 5, 0);
        assert!(matches!(
            controller.accept(corrupt),
            RequestOutcome::Refused(_, RefusalReason::Malformed)
        ));
    }

    #[test]
    fn only_the_logger_takes_a_dump_and_takes_nothing_else() {
        let mut logger = FaultState::new(ProcessId::Logger, false);
        let dump = request(ProcessId::Logger, RequestKind::Dump, 0, 0);
        assert_eq!(logger.accept(dump), RequestOutcome::Dump(dump));
        assert_eq!(RequestOutcome::Dump(dump).answer_event(), None);
        let mut on = FaultState::new(ProcessId::Logger, true);
        for other in [
            RequestKind::Rearm,
            RequestKind::Delay,
            RequestKind::CorruptSensor,
        ] {
            let request = request(ProcessId::Logger, other, 5, 1000);
            assert_eq!(
                on.accept(request),
                RequestOutcome::Refused(request, RefusalReason::Malformed),
                "{other:?}"
            );
        }
        let mut plant = FaultState::new(ProcessId::Plant, true);
        let dump = request(ProcessId::Plant, RequestKind::Dump, 0, 0);
        assert_eq!(
            plant.accept(dump),
            RequestOutcome::Refused(dump, RefusalReason::Malformed)
        );
        assert_eq!(RefusalReason::from_raw(6), Some(RefusalReason::NotBlackBox));
    }

    #[test]
    fn an_accepted_delay_lasts_exactly_its_ticks() {
        let mut on = FaultState::new(ProcessId::Controller, true);
        let delay = request(ProcessId::Controller, RequestKind::Delay, 3, 200_000);
        assert_eq!(on.accept(delay), RequestOutcome::FaultAccepted(delay));
        let start = monotonic_ns();
        assert!(on.inject_delay() && on.inject_delay() && on.inject_delay());
        assert!(monotonic_ns() - start >= 600_000, "busy-waits the delay");
        assert!(!on.inject_delay());
        assert_eq!(
            RequestOutcome::FaultAccepted(delay).answer_event(),
            Some((EventKind::FaultInjected, 2, [3.0, 200_000.0]))
        );
    }

    #[test]
    fn corruption_lasts_its_ticks_and_bad_values_are_refused() {
        let mut on = FaultState::new(ProcessId::Plant, true);
        let corrupt = request(ProcessId::Plant, RequestKind::CorruptSensor, 2, 0);
        assert_eq!(on.accept(corrupt), RequestOutcome::FaultAccepted(corrupt));
        assert_eq!(on.take_corruption(), Some(Corruption::OutOfRange));
        assert_eq!(on.take_corruption(), Some(Corruption::OutOfRange));
        assert_eq!(on.take_corruption(), None);
        for bad in [
            request(ProcessId::Plant, RequestKind::Delay, 0, 1000),
            request(ProcessId::Plant, RequestKind::Delay, 5, 0),
            request(ProcessId::Plant, RequestKind::Delay, 5, MAX_DELAY_NS + 1),
            request(
                ProcessId::Plant,
                RequestKind::Delay,
                MAX_FAULT_TICKS + 1,
                1000,
            ),
            Request {
                corruption: 9,
                ..request(ProcessId::Plant, RequestKind::CorruptSensor, 5, 0)
            },
            Request {
                kind: 77,
                ..request(ProcessId::Plant, RequestKind::Delay, 5, 1000)
            },
        ] {
            assert!(
                matches!(
                    on.accept(bad),
                    RequestOutcome::Refused(_, RefusalReason::Malformed)
                ),
                "{bad:?}"
            );
        }
    }
}
