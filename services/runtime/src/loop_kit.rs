//! The loop toolkit: the plumbing every loop of the stack shares, written once.
//!
//! - [`Inbox`]: a subscriber with the header check ([`HeaderCheck`]): takes the newest fresh
//!   sample of the current publisher and says what it refused.
//! - [`Outbox`]: a publisher that numbers its samples, writes each one in place into the loaned
//!   shared-memory sample, keeps the last clean sequence number and applies an injected
//!   [`Corruption`].
//! - [`EventSink`]: the events publisher of one process (its own sequence); it also reports
//!   the samples an [`Outbox`] could not publish (`PublishFailed`).
//! - [`IterationClock`]: a loop's timing bookkeeping (the [`LoopTiming`] every sample carries,
//!   deadline misses, overruns and their events, the timing histograms).
//!
//! Everything called per tick is allocation-free, lock-free and non-blocking (the real-time loops
//! call it; `tests/no_alloc.rs` runs it under a counting allocator).

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use wmr_shared_types::{
    Corruption, Event, EventKind, Header, LATE_WAKEUP_EVENT_NS, LoopTiming, Message, ProcessId,
};

use crate::clock::{OverrunEpisode, OverrunMonitor, Wake, current_cpu, monotonic_ns};
use crate::header_check::{HeaderCheck, HeaderVerdict};
use crate::ipc::{Instance, Topic, TopicError, TopicQos, Wakeup, open_topic, open_wakeup};
use crate::stats::StatsRecorder;

/// A sample taken from an [`Inbox`], with its reception time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Received<T> {
    /// The sample.
    pub sample: T,
    /// CLOCK_MONOTONIC time at which it was taken from the subscriber, ns.
    pub received_ns: u64,
}

/// What one [`Inbox::take`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intake<T> {
    /// The newest fresh sample (increasing sequence number of the current publisher, stamp not
    /// in the future, current layout, values the caller found plausible).
    pub newest: Option<Received<T>>,
    /// The last refused sample of the batch, if any.
    pub refused: Option<Received<T>>,
    /// [`crate::header_check::refusal`] bits of the last refusal that started an episode (report
    /// it once per episode).
    pub refusal_to_report: Option<u32>,
    /// A fresh sample came from a publisher other than the previous one (a restarted peer).
    pub new_publisher: bool,
}

impl<T> Default for Intake<T> {
    fn default() -> Self {
        Self {
            newest: None,
            refused: None,
            refusal_to_report: None,
            new_publisher: false,
        }
    }
}

/// A subscriber with the per-publisher header check.
pub struct Inbox<T: Message + ZeroCopySend> {
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, T, ()>,
    header: HeaderCheck,
}

impl<T: Message + ZeroCopySend> Inbox<T> {
    /// Subscribes to `topic` of `factory` with a buffer of `buffer_samples`.
    pub fn new(
        factory: &PubSubFactory<ipc::Service, T, ()>,
        instance: &Instance,
        topic: Topic,
        buffer_samples: usize,
    ) -> Result<Self, TopicError> {
        let subscriber = factory
            .subscriber_builder()
            .buffer_size(buffer_samples)
            .create()
            .map_err(|e| TopicError::port("subscriber", topic.name(), instance, e))?;
        Ok(Self {
            subscriber,
            header: HeaderCheck::default(),
        })
    }

    /// Takes every pending sample. Samples of another layout are skipped; the others go through
    /// the header check, with `plausible` as the caller's verdict on their values (return `true`
    /// where the values are judged elsewhere). Allocation-free, non-blocking.
    #[inline]
    pub fn take(&mut self, plausible: impl Fn(&T) -> bool) -> Intake<T> {
        let mut intake = Intake::default();
        while let Ok(Some(sample)) = self.subscriber.receive() {
            let received_ns = monotonic_ns();
            let publisher = sample.header().publisher_id().value();
            let sample = *sample;
            if !sample.header().has_current_layout() {
                continue;
            }
            let received = Received {
                sample,
                received_ns,
            };
            let verdict =
                self.header
                    .check(publisher, sample.header(), received_ns, plausible(&sample));
            match verdict {
                HeaderVerdict::Fresh { new_publisher } => {
                    intake.new_publisher |= new_publisher;
                    intake.newest = Some(received);
                }
                HeaderVerdict::Refused {
                    reasons,
                    first_in_episode,
                } => {
                    intake.refused = Some(received);
                    if first_in_episode {
                        intake.refusal_to_report = Some(reasons);
                    }
                }
            }
        }
        intake
    }

    /// Samples refused so far.
    pub fn refused_total(&self) -> u64 {
        self.header.refused_total()
    }
}

/// How far apart an [`Outbox`]'s `PublishFailed` events are while its samples keep failing, ns
/// (1 s): a broken segment fails every sample, the events topic must not drown in the reports.
pub const PUBLISH_FAILED_EVERY_NS: u64 = 1_000_000_000;

/// The samples an [`Outbox`] could not publish, and how many of them were reported.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PublishFailures {
    /// Samples whose loan or send failed so far.
    pub total: u64,
    /// Of them, reported in `PublishFailed` events.
    pub reported: u64,
    /// When the last report was made (CLOCK_MONOTONIC, ns; 0: none yet).
    pub reported_ns: u64,
}

impl PublishFailures {
    /// The failures to report now (`Some((total, since the last report))`): some are
    /// unreported and the last report is [`PUBLISH_FAILED_EVERY_NS`] old, or `final_report`
    /// (the process ends: the rest, whenever the last was). Marks them reported.
    #[inline]
    pub fn due(&mut self, now_ns: u64, final_report: bool) -> Option<(u64, u64)> {
        let unreported = self.total - self.reported;
        let spaced = self.reported_ns == 0
            || now_ns.saturating_sub(self.reported_ns) >= PUBLISH_FAILED_EVERY_NS;
        if unreported == 0 || !(spaced || final_report) {
            return None;
        }
        self.reported = self.total;
        self.reported_ns = now_ns.max(1);
        Some((self.total, unreported))
    }
}

/// A publisher that numbers its samples (1, 2, ...), writes them in place and applies injected
/// corruption. A sample whose loan or send fails is counted ([`Outbox::failures`]) and reported
/// through [`EventSink::report_failed_publishes`].
pub struct Outbox<T: Message + ZeroCopySend> {
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, T, ()>,
    topic: Topic,
    source: ProcessId,
    seq: u64,
    last_clean_seq: u64,
    failures: PublishFailures,
}

impl<T: Message + ZeroCopySend> Outbox<T> {
    /// A publisher on `topic` of `factory` for process `source`.
    pub fn new(
        factory: &PubSubFactory<ipc::Service, T, ()>,
        instance: &Instance,
        topic: Topic,
        source: ProcessId,
    ) -> Result<Self, TopicError> {
        let publisher = factory
            .publisher_builder()
            .create()
            .map_err(|e| TopicError::port("publisher", topic.name(), instance, e))?;
        Ok(Self::on(publisher, topic, source))
    }

    /// An outbox on a publisher built elsewhere (with other port settings: the tests build one
    /// whose every loan fails).
    pub fn on(
        publisher: iceoryx2::port::publisher::Publisher<ipc::Service, T, ()>,
        topic: Topic,
        source: ProcessId,
    ) -> Self {
        Self {
            publisher,
            topic,
            source,
            seq: 0,
            last_clean_seq: 0,
            failures: PublishFailures::default(),
        }
    }

    /// Sequence number of the last sample published (0: none yet).
    pub fn seq(&self) -> u64 {
        self.seq
    }

    /// The publisher's iceoryx2 unique id (`UniquePublisherId::value`): what the recorder
    /// handshake waits for ([`crate::recorder`]).
    pub fn id(&self) -> u128 {
        self.publisher.id().value()
    }

    /// The samples that could not be published, and their reporting.
    pub fn failures(&self) -> PublishFailures {
        self.failures
    }

    /// For the threads that may log (the stats and canary threads, never a loop): logs the
    /// samples that could not be published since the last time, as often as
    /// [`EventSink::report_failed_publishes`] would report them.
    pub fn log_failed_publishes(&mut self, now_ns: u64, final_report: bool) {
        if let Some((total, since)) = self.failures.due(now_ns, final_report) {
            tracing::warn!(
                topic = self.topic.name(),
                total,
                since,
                "samples could not be published (an iceoryx2 loan or send failed): they are lost"
            );
        }
    }

    /// Connects subscribers that arrived since the last publish and delivers them the history.
    pub fn update_connections(&self) {
        use iceoryx2::port::update_connections::UpdateConnections;
        let _ = self.publisher.update_connections();
    }

    /// Publishes the next sample: loans it (initialised to `T::default()`), lets `fill` write its
    /// fields in place, stamps its header (the next sequence number, `stamp_ns`) and sends it.
    ///
    /// With an injected `corruption`, the header is corrupted (a sequence number below the last
    /// clean one, a stamp from the future) or `spoil` is called with the bad value to write into
    /// the sample's measurements; either way `spoil` sees the sample, so that it can flag it
    /// (`spoil(sample, None)` after a header corruption). A failed loan or send (a broken
    /// shared-memory segment) loses the sample, never the period: it is counted
    /// ([`Self::failures`]) and its sequence number stays used, a gap the subscribers count as
    /// lost. Returns whether the sample was sent. Allocation-free.
    #[inline]
    pub fn send(
        &mut self,
        stamp_ns: u64,
        corruption: Option<Corruption>,
        fill: impl FnOnce(&mut T),
        spoil: impl FnOnce(&mut T, Option<f64>),
    ) -> bool {
        self.seq += 1;
        let Ok(mut loaned) = self.publisher.loan() else {
            self.failures.total += 1;
            return false;
        };
        let sample = loaned.payload_mut();
        fill(sample);
        let mut header = Header::new(self.source, self.seq, stamp_ns);
        match corruption {
            None => self.last_clean_seq = self.seq,
            Some(c) => {
                let bad = if c.corrupt_header(&mut header, self.last_clean_seq) {
                    None
                } else {
                    c.bad_value()
                };
                spoil(sample, bad);
            }
        }
        *sample.header_mut() = header;
        let sent = loaned.send().is_ok();
        if !sent {
            self.failures.total += 1;
        }
        sent
    }
}

/// The events publisher of one process (an [`Outbox`] of events: numbered, written in place).
pub struct EventSink {
    outbox: Outbox<Event>,
}

impl EventSink {
    /// An events publisher for process `source` on the instance's `events` topic.
    pub fn new(
        node: &Node<ipc::Service>,
        instance: &Instance,
        qos: TopicQos,
        source: ProcessId,
    ) -> Result<Self, TopicError> {
        let factory = open_topic::<Event>(node, instance, Topic::Events, qos)?;
        Self::on(&factory, instance, source)
    }

    /// An events publisher for process `source` on an events topic already open.
    pub fn on(
        factory: &PubSubFactory<ipc::Service, Event, ()>,
        instance: &Instance,
        source: ProcessId,
    ) -> Result<Self, TopicError> {
        Ok(Self {
            outbox: Outbox::new(factory, instance, Topic::Events, source)?,
        })
    }

    /// Events published so far.
    pub fn seq(&self) -> u64 {
        self.outbox.seq()
    }

    /// The events publisher's id ([`Outbox::id`]).
    pub fn id(&self) -> u128 {
        self.outbox.id()
    }

    /// Publishes an event of `kind` at plant tick `tick` (see [`EventKind`] for what `count`
    /// and `value` mean). Returns its stamp (CLOCK_MONOTONIC, ns). Allocation-free.
    #[inline]
    pub fn emit(&mut self, kind: EventKind, tick: u64, count: u64, value: [f64; 2]) -> u64 {
        self.emit_about(kind, None, tick, count, value)
    }

    /// [`Self::emit`] for an event about another process (`subject`: a supervisor's event about
    /// its child, a fault injector's about its target).
    #[inline]
    pub fn emit_about(
        &mut self,
        kind: EventKind,
        subject: Option<ProcessId>,
        tick: u64,
        count: u64,
        value: [f64; 2],
    ) -> u64 {
        let stamp_ns = monotonic_ns();
        self.outbox.send(
            stamp_ns,
            None,
            |event| {
                event.kind = kind as u32;
                event.subject = subject.map_or(0, |s| s as u32);
                event.tick = tick;
                event.count = count;
                event.value = value;
            },
            |_, _| {},
        );
        stamp_ns
    }

    /// Connects subscribers that arrived since the last publish and delivers them the events
    /// history (a restarted logger receives the events about the crash it missed).
    pub fn update_connections(&self) {
        self.outbox.update_connections();
    }

    /// Reports the samples `outbox` could not publish since its last report, as a
    /// `PublishFailed` event: at most one per [`PUBLISH_FAILED_EVERY_NS`] while they fail
    /// (`now_ns`: CLOCK_MONOTONIC, a time the loop already read), or the rest at once with
    /// `final_report` (the process ends). Call it once per loop iteration. Allocation-free.
    #[inline]
    pub fn report_failed_publishes<T: Message + ZeroCopySend>(
        &mut self,
        outbox: &mut Outbox<T>,
        tick: u64,
        now_ns: u64,
        final_report: bool,
    ) {
        if let Some(due) = outbox.failures.due(now_ns, final_report) {
            self.emit_publish_failed(outbox.topic, due, tick);
        }
    }

    /// [`Self::report_failed_publishes`] for the events this sink could not publish (reported
    /// once an event gets through again).
    #[inline]
    pub fn report_own_failed_publishes(&mut self, tick: u64, now_ns: u64, final_report: bool) {
        if let Some(due) = self.outbox.failures.due(now_ns, final_report) {
            self.emit_publish_failed(Topic::Events, due, tick);
        }
    }

    fn emit_publish_failed(&mut self, topic: Topic, (total, since): (u64, u64), tick: u64) {
        let code = topic.accounted().map_or(0, |t| t as u32);
        self.emit(
            EventKind::PublishFailed,
            tick,
            total,
            [f64::from(code), since as f64],
        );
    }

    /// The events this sink could not publish, and their reporting.
    pub fn failures(&self) -> PublishFailures {
        self.outbox.failures()
    }

    /// Reports a closed overrun episode: `count` = iterations, `value` = [longest work, ns; 1
    /// when it began at the loop's start-up ([`OverrunEpisode::at_start`]), else 0].
    #[inline]
    pub fn overrun(&mut self, episode: OverrunEpisode) {
        self.emit(
            EventKind::Overrun,
            episode.first_tick,
            episode.iterations,
            [
                episode.max_work_ns as f64,
                if episode.at_start { 1.0 } else { 0.0 },
            ],
        );
    }
}

/// The histograms a loop records its timing in (indices into
/// [`wmr_shared_types::histogram_ids`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TimingHistograms {
    /// Wake-up latency (deadline to wake-up).
    pub wakeup_latency: usize,
    /// The same, corrected for coordinated omission.
    pub wakeup_latency_corrected: usize,
    /// Wake-up to wake-up.
    pub period: usize,
    /// Wake-up to the end of the iteration's work (the previous iteration's).
    pub compute: usize,
    /// `compute`'s parts: receive (wake-up to the input taken), work (the model or the law),
    /// publish, bookkeeping (the histograms themselves).
    pub phases: [usize; 4],
}

/// When an iteration's phases ended (CLOCK_MONOTONIC, ns), for [`IterationClock::record_phases`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PhaseMarks {
    /// The loop woke.
    pub woke_ns: u64,
    /// Its input was taken.
    pub received_ns: u64,
    /// The model or the law was done.
    pub worked_ns: u64,
    /// Its samples were sent.
    pub published_ns: u64,
}

/// A loop's timing bookkeeping across iterations.
#[derive(Debug, Clone)]
pub struct IterationClock {
    period_ns: u64,
    previous_wake_ns: u64,
    previous_compute_ns: u64,
    deadline_misses: u64,
    overruns: OverrunMonitor,
    /// The CPU the previous iteration ended on (where the loop went to sleep).
    sleep_cpu: u32,
}

impl IterationClock {
    /// A clock for a loop of period `period_ns`.
    pub fn new(period_ns: u64) -> Self {
        Self {
            period_ns,
            previous_wake_ns: 0,
            previous_compute_ns: 0,
            deadline_misses: 0,
            overruns: OverrunMonitor::default(),
            sleep_cpu: wmr_shared_types::UNKNOWN_CPU,
        }
    }

    /// Counts a timer wake-up: a deadline miss when it skipped periods, a `LateWakeup` event
    /// (at `tick`) when it came [`LATE_WAKEUP_EVENT_NS`] or more after its deadline.
    #[inline]
    pub fn on_timer_wake(&mut self, wake: &Wake, tick: u64, events: &mut EventSink) {
        if wake.skipped > 0 {
            self.deadline_misses += 1;
        }
        if wake.latency_ns() >= LATE_WAKEUP_EVENT_NS {
            events.emit(EventKind::LateWakeup, tick, wake.latency_ns(), [0.0; 2]);
        }
    }

    /// The timing a sample of this iteration carries: woken at `wake_ns` for `deadline_ns`, on
    /// the CPU the caller runs on now (call it right after the wake-up).
    #[inline]
    pub fn timing(&self, deadline_ns: u64, wake_ns: u64) -> LoopTiming {
        LoopTiming {
            wake_cpu: current_cpu(),
            sleep_cpu: self.sleep_cpu,
            deadline_ns,
            wakeup_latency_ns: wake_ns.saturating_sub(deadline_ns),
            period_ns: wake_ns.saturating_sub(self.previous_wake_ns),
            previous_compute_ns: self.previous_compute_ns,
            deadline_misses_total: self.deadline_misses,
            overruns_total: self.overruns.total(),
        }
    }

    /// Records `timing` (from [`Self::timing`]) of the iteration at `tick` in the loop's
    /// histograms: period and compute only once there is a previous iteration.
    #[inline]
    fn record(&self, stats: &StatsRecorder, ids: TimingHistograms, tick: u64, timing: &LoopTiming) {
        stats.record(ids.wakeup_latency, tick, timing.wakeup_latency_ns);
        stats.record_corrected(ids.wakeup_latency_corrected, tick, timing.wakeup_latency_ns);
        if self.previous_wake_ns != 0 {
            stats.record(ids.period, tick, timing.period_ns);
        }
        if self.previous_compute_ns != 0 {
            stats.record(ids.compute, tick, self.previous_compute_ns);
        }
    }

    /// Records a published iteration in the loop's histograms, in the order every loop keeps:
    /// its timing (wake-up latency, period, compute), the loop's own `extra` values
    /// (`(histogram, value_ns)`), then its phases (receive, work, publish, and bookkeeping, which
    /// covers the recording before it). Allocation-free.
    #[inline]
    pub fn record_iteration(
        &self,
        stats: &StatsRecorder,
        ids: TimingHistograms,
        tick: u64,
        timing: &LoopTiming,
        extra: &[(usize, u64)],
        marks: PhaseMarks,
    ) {
        self.record(stats, ids, tick, timing);
        for &(histogram, value_ns) in extra {
            stats.record(histogram, tick, value_ns);
        }
        self.record_phases(stats, ids, tick, marks);
    }

    /// Records where the iteration at `tick` spent its time: receive, work and publish from
    /// `marks`, then bookkeeping (from the publish to now: the histograms recorded so far).
    #[inline]
    fn record_phases(
        &self,
        stats: &StatsRecorder,
        ids: TimingHistograms,
        tick: u64,
        marks: PhaseMarks,
    ) {
        let [receive, work, publish, bookkeeping] = ids.phases;
        stats.record(
            receive,
            tick,
            marks.received_ns.saturating_sub(marks.woke_ns),
        );
        stats.record(
            work,
            tick,
            marks.worked_ns.saturating_sub(marks.received_ns),
        );
        stats.record(
            publish,
            tick,
            marks.published_ns.saturating_sub(marks.worked_ns),
        );
        let now = monotonic_ns();
        stats.record(bookkeeping, tick, now.saturating_sub(marks.published_ns));
    }

    /// Ends the iteration at `tick` woken at `wake_ns`: its work (wake-up to now) becomes the
    /// next sample's `previous_compute_ns`, and an overrun episode it closes is reported.
    #[inline]
    pub fn end(&mut self, tick: u64, wake_ns: u64, events: &mut EventSink) {
        self.previous_wake_ns = wake_ns;
        self.previous_compute_ns = monotonic_ns().saturating_sub(wake_ns);
        self.sleep_cpu = current_cpu();
        self.record_work(tick, self.previous_compute_ns, events);
    }

    /// Counts an iteration's work without ending it as a published one (a wake-up that published
    /// nothing): an overrun when it exceeded the period.
    #[inline]
    pub fn record_work(&mut self, tick: u64, work_ns: u64, events: &mut EventSink) {
        if let Some(episode) = self.overruns.record(tick, work_ns, self.period_ns) {
            events.overrun(episode);
        }
    }

    /// Reports the overrun episode still open at the end of the run.
    pub fn finish(&mut self, events: &mut EventSink) {
        if let Some(episode) = self.overruns.finish() {
            events.overrun(episode);
        }
    }

    /// Timer wake-ups that skipped periods so far.
    pub fn deadline_misses(&self) -> u64 {
        self.deadline_misses
    }

    /// Iterations whose work exceeded the period so far.
    pub fn overruns(&self) -> u64 {
        self.overruns.total()
    }

    /// The previous iteration's work, ns (0 before the first).
    pub fn previous_compute_ns(&self) -> u64 {
        self.previous_compute_ns
    }

    /// The previous iteration's wake-up, ns (0 before the first).
    pub fn previous_wake_ns(&self) -> u64 {
        self.previous_wake_ns
    }
}

/// A notifier on a wake-up event.
pub fn notifier(
    node: &Node<ipc::Service>,
    instance: &Instance,
    wakeup: Wakeup,
) -> Result<iceoryx2::port::notifier::Notifier<ipc::Service>, TopicError> {
    open_wakeup(node, instance, wakeup)?
        .notifier_builder()
        .create()
        .map_err(|e| TopicError::port("notifier", wakeup.name(), instance, e))
}

/// A listener on a wake-up event.
pub fn listener(
    node: &Node<ipc::Service>,
    instance: &Instance,
    wakeup: Wakeup,
) -> Result<iceoryx2::port::listener::Listener<ipc::Service>, TopicError> {
    open_wakeup(node, instance, wakeup)?
        .listener_builder()
        .create()
        .map_err(|e| TopicError::port("listener", wakeup.name(), instance, e))
}

/// Waits for a notification on `listener` until `deadline_ns` (CLOCK_MONOTONIC), draining every
/// pending one: `true` when one came (or was already pending), `false` at the deadline or when
/// the listener fails. For a loop's bounded waits: iceoryx2's `Listener::timed_wait` is a socket
/// receive with `SO_RCVTIMEO`, which the kernel rounds up to whole scheduler ticks (4 ms at
/// `HZ=250`: a 2 ms wait was measured to last 4 to 8 ms), whereas this waits in `ppoll` on the
/// listener's descriptor with a nanosecond timeout (a high-resolution timer, to the thread's
/// timer slack). Allocation-free; no lock.
pub fn wait_for_notification_until(
    listener: &iceoryx2::port::listener::Listener<ipc::Service>,
    deadline_ns: u64,
) -> bool {
    use iceoryx2::prelude::FileDescriptorBased;
    use rustix::event::{PollFd, PollFlags, Timespec, poll};
    // SAFETY: the descriptor is the listener's, open for as long as `listener` is borrowed.
    let fd =
        unsafe { std::os::fd::BorrowedFd::borrow_raw(listener.file_descriptor().native_handle()) };
    loop {
        match listener.try_wait(|_| {}) {
            Ok(0) => {}
            Ok(_) => return true,
            Err(_) => return false,
        }
        let now = crate::clock::monotonic_ns();
        if now >= deadline_ns {
            return false;
        }
        let left = deadline_ns - now;
        let timeout = Timespec {
            tv_sec: (left / 1_000_000_000) as i64,
            tv_nsec: (left % 1_000_000_000) as i64,
        };
        let mut fds = [PollFd::from_borrowed_fd(fd, PollFlags::IN)];
        match poll(&mut fds, Some(&timeout)) {
            Ok(_) | Err(rustix::io::Errno::INTR) => {}
            Err(_) => return false,
        }
    }
}
