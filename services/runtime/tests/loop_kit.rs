//! The loop kit's ports and clock on a test instance of their own: an `Outbox` numbers, stamps
//! and corrupts what it sends, an `Inbox` keeps the newest fresh sample and refuses bad headers
//! once per episode, a restarted publisher starts over, and the `IterationClock` counts misses
//! and reports overrun episodes.

use wmr_runtime::clock::Wake;
use wmr_runtime::header_check::refusal as refusal_bits;
use wmr_runtime::ipc::SensorTopic;
use wmr_runtime::loop_kit::{EventSink, Inbox, IterationClock, Outbox};
use wmr_runtime::{Topic, monotonic_ns, open_topic};
use wmr_shared_types::{
    Corruption, Event, EventKind, LATE_WAKEUP_EVENT_NS, ProcessId, SensorSample,
};
use wmr_test_support::{TestInstance, drain};

type EventSubscriber =
    iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, Event, ()>;

/// A test instance of its own with the sensor topic open.
struct Bench {
    sensor: SensorTopic,
    test: TestInstance,
}

impl Bench {
    fn new(label: &str) -> Self {
        let test = TestInstance::new(&format!("kit-{label}"));
        let sensor = open_topic::<SensorSample>(
            &test.node,
            &test.setup.instance,
            Topic::Sensor,
            test.setup.qos,
        )
        .expect("sensor topic");
        Self { sensor, test }
    }

    fn outbox(&self) -> Outbox<SensorSample> {
        Outbox::new(
            &self.sensor,
            &self.test.setup.instance,
            Topic::Sensor,
            ProcessId::Plant,
        )
        .expect("publisher")
    }

    /// The events topic: a subscriber, and an events sink of `source`.
    fn events(&self, source: ProcessId) -> (EventSubscriber, EventSink) {
        let (node, instance) = (&self.test.node, &self.test.setup.instance);
        let topic = open_topic::<Event>(node, instance, Topic::Events, self.test.setup.qos)
            .expect("events topic");
        let subscriber = topic
            .subscriber_builder()
            .buffer_size(16)
            .create()
            .expect("events subscriber");
        let sink = EventSink::on(&topic, instance, source).expect("events publisher");
        (subscriber, sink)
    }

    fn inbox(&self) -> Inbox<SensorSample> {
        Inbox::new(&self.sensor, &self.test.setup.instance, Topic::Sensor, 8).expect("subscriber")
    }
}

fn send_tick(outbox: &mut Outbox<SensorSample>, tick: u64, corruption: Option<Corruption>) {
    outbox.send(
        monotonic_ns(),
        corruption,
        |s| s.tick = tick,
        |s, bad| {
            s.flags = 1;
            if let Some(bad) = bad {
                s.pose = [bad; 3];
            }
        },
    );
}

#[test]
fn the_outbox_numbers_and_stamps_and_the_inbox_keeps_the_newest() {
    let bench = Bench::new("newest");
    let mut outbox = bench.outbox();
    let mut inbox = bench.inbox();
    for tick in 10..13 {
        send_tick(&mut outbox, tick, None);
    }
    assert_eq!(outbox.seq(), 3);
    let intake = inbox.take(|_| true);
    let newest = intake.newest.expect("a fresh sample");
    assert_eq!(newest.sample.tick, 12);
    assert_eq!(newest.sample.header.seq, 3);
    assert_eq!(newest.sample.header.source, ProcessId::Plant as u32);
    assert!(newest.sample.header.has_current_layout());
    assert!(newest.received_ns >= newest.sample.header.stamp_ns);
    assert!(intake.refused.is_none() && intake.refusal_to_report.is_none());
    assert!(!intake.new_publisher);
    // Nothing pending: nothing taken.
    assert!(inbox.take(|_| true).newest.is_none());
}

#[test]
fn corruption_spoils_values_or_headers_and_the_inbox_refuses_bad_headers() {
    let bench = Bench::new("corrupt");
    let mut outbox = bench.outbox();
    let mut inbox = bench.inbox();
    send_tick(&mut outbox, 1, None);
    assert!(inbox.take(|_| true).newest.is_some());

    send_tick(&mut outbox, 2, Some(Corruption::NotANumber));
    let intake = inbox.take(|_| true);
    let spoiled = intake
        .newest
        .expect("a value corruption keeps a good header");
    assert!(spoiled.sample.pose.iter().all(|v| v.is_nan()));
    assert_eq!(spoiled.sample.flags, 1);
    // The caller's plausibility verdict refuses it like a bad header.
    send_tick(&mut outbox, 3, Some(Corruption::OutOfRange));
    let intake = inbox.take(|s| s.pose[0].abs() < 1e6);
    assert!(intake.newest.is_none());
    assert_eq!(
        intake.refusal_to_report,
        Some(refusal_bits::IMPLAUSIBLE_VALUE)
    );

    send_tick(&mut outbox, 4, Some(Corruption::SequenceBackwards));
    let intake = inbox.take(|_| true);
    let refused = intake
        .refused
        .expect("a sequence going backwards is refused");
    assert_eq!(
        refused.sample.flags, 1,
        "spoil sees a header-corrupted sample too"
    );
    assert!(refused.sample.pose.iter().all(|v| v.is_finite()));
    assert!(intake.newest.is_none());
    // Same episode as the implausible one before: not reported again.
    assert_eq!(intake.refusal_to_report, None);
    // The next clean sample continues the sequence and is fresh again.
    send_tick(&mut outbox, 5, None);
    let intake = inbox.take(|_| true);
    assert_eq!(intake.newest.map(|r| r.sample.header.seq), Some(5));
    assert_eq!(inbox.refused_total(), 2);
    // A new episode is reported.
    send_tick(&mut outbox, 6, Some(Corruption::FutureStamp));
    let intake = inbox.take(|_| true);
    assert_eq!(
        intake.refusal_to_report,
        Some(refusal_bits::STAMP_FROM_THE_FUTURE)
    );
}

#[test]
fn a_restarted_publisher_is_new_and_starts_its_sequence_over() {
    let bench = Bench::new("restart");
    let mut inbox = bench.inbox();
    let mut first = bench.outbox();
    send_tick(&mut first, 1, None);
    send_tick(&mut first, 2, None);
    assert!(!inbox.take(|_| true).new_publisher);
    drop(first);
    let mut second = bench.outbox();
    send_tick(&mut second, 3, None);
    let intake = inbox.take(|_| true);
    assert!(intake.new_publisher);
    assert_eq!(intake.newest.map(|r| r.sample.header.seq), Some(1));
}

#[test]
fn the_iteration_clock_counts_misses_and_reports_overrun_episodes() {
    let bench = Bench::new("clock");
    let (events_in, mut events) = bench.events(ProcessId::Controller);
    let period_ns = 1_000_000;
    let mut clock = IterationClock::new(period_ns);
    // On time, then late by 3 periods and the late-wake-up threshold.
    clock.on_timer_wake(
        &Wake {
            tick: 0,
            deadline_ns: 1_000,
            woke_ns: 1_020,
            skipped: 0,
        },
        7,
        &mut events,
    );
    assert_eq!(clock.deadline_misses(), 0);
    let late = Wake {
        tick: 4,
        deadline_ns: 5_000_000,
        woke_ns: 5_000_000 + LATE_WAKEUP_EVENT_NS,
        skipped: 3,
    };
    clock.on_timer_wake(&late, 11, &mut events);
    assert_eq!(clock.deadline_misses(), 1);
    let timing = clock.timing(late.deadline_ns, late.woke_ns);
    assert_eq!(timing.wakeup_latency_ns, LATE_WAKEUP_EVENT_NS);
    assert_eq!(timing.deadline_misses_total, 1);
    // Two overrunning iterations, then one within the period: one episode.
    clock.record_work(20, 3 * period_ns, &mut events);
    clock.record_work(21, 2 * period_ns, &mut events);
    assert_eq!(clock.overruns(), 2);
    clock.record_work(22, period_ns / 2, &mut events);
    // One still open at the end is reported by `finish`.
    clock.record_work(30, 5 * period_ns, &mut events);
    clock.finish(&mut events);
    let received = drain(&events_in);
    let kinds: Vec<_> = received
        .iter()
        .map(|e| (EventKind::from_raw(e.kind), e.tick, e.count, e.value[0]))
        .collect();
    assert_eq!(
        kinds,
        vec![
            (Some(EventKind::LateWakeup), 11, LATE_WAKEUP_EVENT_NS, 0.0),
            (Some(EventKind::Overrun), 20, 2, (3 * period_ns) as f64),
            (Some(EventKind::Overrun), 30, 1, (5 * period_ns) as f64),
        ]
    );
    let seqs: Vec<_> = received.iter().map(|e| e.header.seq).collect();
    assert_eq!(seqs, vec![1, 2, 3]);
    assert_eq!(events.seq(), 3);
    // `end` carries the work into the next sample's timing.
    clock.end(31, monotonic_ns(), &mut events);
    let next = clock.timing(0, clock.previous_wake_ns() + period_ns);
    assert_eq!(next.period_ns, period_ns);
    assert_eq!(next.previous_compute_ns, clock.previous_compute_ns());
}

/// A publisher whose every loan fails for real (iceoryx2 allows it no loaned sample at all):
/// each sample is counted, its sequence number stays used (a gap the subscribers count as
/// lost), and the events report the failures once a second at most, the rest at the end.
#[test]
fn failed_loans_are_counted_and_reported_at_most_once_a_second() {
    let bench = Bench::new("loanfail");
    let (events_in, mut events) = bench.events(ProcessId::Plant);
    let starved = bench
        .sensor
        .publisher_builder()
        .max_loaned_samples(0)
        .create()
        .expect("a publisher with no loans");
    let mut outbox = Outbox::on(starved, Topic::Sensor, ProcessId::Plant);
    let mut inbox = bench.inbox();
    let second = 1_000_000_000;
    for tick in 1..=3 {
        assert!(!outbox.send(monotonic_ns(), None, |s| s.tick = tick, |_, _| {}));
        events.report_failed_publishes(&mut outbox, tick, 5 * second + tick, false);
    }
    assert_eq!(outbox.seq(), 3);
    assert_eq!(outbox.failures().total, 3);
    assert!(inbox.take(|_| true).newest.is_none(), "nothing was sent");
    // The first failure is reported at once, the next two wait for the second to pass.
    let reports = |received: &[Event]| -> Vec<(u64, u64, [f64; 2])> {
        received
            .iter()
            .filter(|e| e.kind == EventKind::PublishFailed as u32)
            .map(|e| (e.tick, e.count, e.value))
            .collect()
    };
    assert_eq!(reports(&drain(&events_in)), [(1, 1, [1.0, 1.0])]);
    assert!(!outbox.send(monotonic_ns(), None, |s| s.tick = 4, |_, _| {}));
    // A second after the first report (made at 5 s + 1 ns).
    events.report_failed_publishes(&mut outbox, 4, 6 * second + 1, false);
    assert_eq!(reports(&drain(&events_in)), [(4, 4, [1.0, 3.0])]);
    // Within the next second: nothing; at the end: the rest, whenever the last report was.
    assert!(!outbox.send(monotonic_ns(), None, |s| s.tick = 5, |_, _| {}));
    events.report_failed_publishes(&mut outbox, 5, 6 * second + 10, false);
    assert!(reports(&drain(&events_in)).is_empty());
    events.report_failed_publishes(&mut outbox, 5, 6 * second + 20, true);
    assert_eq!(reports(&drain(&events_in)), [(5, 5, [1.0, 1.0])]);
    // Nothing left: no more reports, final or not.
    events.report_failed_publishes(&mut outbox, 6, 9 * second, true);
    assert!(reports(&drain(&events_in)).is_empty());
    // The events themselves were published: the sink failed none.
    assert_eq!(events.failures().total, 0);
    events.report_own_failed_publishes(6, 9 * second, true);
    assert!(reports(&drain(&events_in)).is_empty());
}

/// The recorder handshake: the recorder announces a publisher only once its subscriber is
/// connected to it (here it never receives before it is told to), a loop's wait ends then, and
/// what that publisher sends from then on is received even when the publisher is gone at once
/// (a whole short run).
#[test]
fn the_recorder_announces_only_connected_publishers_and_then_receives_a_run_that_ends_at_once() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::time::{Duration, Instant};
    use wmr_runtime::recorder::{ConnectionAnnouncer, RecorderWait, wait_until_recorded};
    let bench = Bench::new("recorder");
    let (node, instance, qos) = (
        &bench.test.node,
        &bench.test.setup.instance,
        bench.test.setup.qos,
    );
    let shutdown = wmr_runtime::Shutdown::install().expect("signal handlers");
    let wait = |ids: &[u128], timeout| {
        wait_until_recorded(node, instance, qos, ids, timeout, &shutdown).expect("the wait")
    };
    assert_eq!(
        wait(&[12345], Duration::from_millis(50)),
        RecorderWait::TimedOut {
            missing: 1,
            announced: false
        },
        "no recorder yet"
    );
    // The recorder: announces every millisecond, receives only once told to.
    let (stop, drain_now, received) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicUsize::new(0)),
    );
    let recorder = {
        let (stop, drain_now, received) = (stop.clone(), drain_now.clone(), received.clone());
        let (instance, qos) = (instance.clone(), qos);
        std::thread::spawn(move || {
            let node = instance.node("recorder").expect("node");
            let topic = open_topic::<SensorSample>(&node, &instance, Topic::Sensor, qos)
                .expect("sensor topic");
            let subscriber = topic
                .subscriber_builder()
                .buffer_size(16)
                .create()
                .expect("the recorder's subscriber");
            let mut announcer = ConnectionAnnouncer::new(&node, &instance, qos).expect("announcer");
            while !stop.load(Ordering::Relaxed) {
                announcer.begin();
                announcer.connect(&topic, &subscriber);
                announcer.announce();
                if drain_now.load(Ordering::Relaxed) {
                    let ticks_7 = drain(&subscriber).iter().filter(|s| s.tick == 7).count();
                    received.fetch_add(ticks_7, Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };
    // The publisher comes after the recorder's subscriber, which connects to it only by
    // updating its connections (never by receiving, here).
    let mut announced = wmr_runtime::recorder::recorder_announced(node, instance, qos).unwrap();
    let start = Instant::now();
    while !announced.seen() && start.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut publisher = bench.outbox();
    let id = publisher.id();
    assert!(matches!(
        wait(&[id], Duration::from_secs(10)),
        RecorderWait::Connected { .. }
    ));
    // The announced publisher sends and goes away before the recorder receives: still received.
    for _ in 0..3 {
        publisher.send(monotonic_ns(), None, |s| s.tick = 7, |_, _| {});
    }
    drop(publisher);
    drain_now.store(true, Ordering::Relaxed);
    let start = Instant::now();
    while received.load(Ordering::Relaxed) < 3 && start.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(1));
    }
    stop.store(true, Ordering::Relaxed);
    recorder.join().expect("the recorder thread");
    assert_eq!(received.load(Ordering::Relaxed), 3);
}

/// Overshoots past a 2 ms deadline of `wait` with nothing notified (ns), sorted.
fn overshoots_of_a_2_ms_wait(mut wait: impl FnMut(u64) -> bool) -> Vec<u64> {
    let mut overshoots: Vec<u64> = (0..25)
        .map(|_| {
            let deadline = monotonic_ns() + 2_000_000;
            assert!(!wait(deadline), "nothing was notified");
            monotonic_ns().saturating_sub(deadline)
        })
        .collect();
    overshoots.sort_unstable();
    overshoots
}

#[test]
fn a_bounded_wait_for_a_notification_ends_at_its_deadline_not_a_scheduler_tick_later() {
    use std::time::Duration;
    use wmr_runtime::ipc::Wakeup;
    use wmr_runtime::loop_kit::{listener, notifier, wait_for_notification_until};
    // The loops' timer slack (1 ns), as the real-time set-up gives them.
    // SAFETY: prctl(PR_SET_TIMERSLACK) on this thread only.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1) };
    let test = TestInstance::new("kit-wait");
    let (node, instance) = (&test.node, &test.setup.instance);
    let listener = listener(node, instance, Wakeup::CommandReady).expect("listener");
    let pending = notifier(node, instance, Wakeup::CommandReady).expect("notifier");
    let ours =
        overshoots_of_a_2_ms_wait(|deadline| wait_for_notification_until(&listener, deadline));
    let theirs = overshoots_of_a_2_ms_wait(|deadline| {
        let left = deadline.saturating_sub(monotonic_ns());
        listener
            .timed_wait(|_| {}, Duration::from_nanos(left))
            .is_ok_and(|n| n > 0)
    });
    eprintln!(
        "overshoot of a 2 ms wait, p50 / max (us): wait_for_notification_until {} / {}, \
         Listener::timed_wait {} / {}",
        ours[12] / 1000,
        ours[24] / 1000,
        theirs[12] / 1000,
        theirs[24] / 1000
    );
    // The median, so that a host stall on one wait does not decide; a scheduler tick is 1 to
    // 10 ms (HZ 1000 to 100).
    assert!(ours[12] < 500_000, "overshoots {ours:?} ns");
    // A notification already pending is taken at once, and every pending one is drained.
    pending.notify().expect("notify");
    pending.notify().expect("notify");
    assert!(wait_for_notification_until(
        &listener,
        monotonic_ns() + 1_000_000_000
    ));
    assert!(!wait_for_notification_until(&listener, monotonic_ns()));
    // One sent while waiting ends the wait.
    let started = monotonic_ns();
    std::thread::scope(|scope| {
        scope.spawn(|| {
            let node = instance.node("notifier").expect("a node");
            let later = notifier(&node, instance, Wakeup::CommandReady).expect("notifier");
            std::thread::sleep(Duration::from_millis(5));
            later.notify().expect("notify");
        });
        assert!(wait_for_notification_until(
            &listener,
            started + 10_000_000_000
        ));
    });
    assert!(monotonic_ns() - started < 5_000_000_000);
}
