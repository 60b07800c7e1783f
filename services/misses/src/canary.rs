//! The canaries: one thread per CPU, pinned, SCHED_FIFO above the loops, sleeping on absolute
//! deadlines [`CANARY_PERIOD_NS`] apart and recording how late each wake-up came, like
//! cyclictest. They tell a loop's deadline miss caused by the machine (the canary of that CPU was
//! late over the same wait: `outside`) from one the stack caused (the canary was on time: `own`);
//! [`crate::attribution`] judges, the logger applies it.
//!
//! A canary thread does nothing but sleep, read the clock and push `(deadline, latency)` into a
//! lock-free queue (no allocation, no lock, no I/O). A forwarder thread (non-real-time) gathers
//! each CPU's wake-ups into [`CanaryBatch`]es on the `canary` topic and records every latency in
//! the `canary.wakeup_latency` histogram (through the supervisor's stats thread). A canary never
//! skips a deadline: after a stall its one wake-up records every deadline passed, each with its
//! own latency (what cyclictest's catch-up wake-ups would record), so that each batch holds
//! consecutive deadlines.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::Context;
use crossbeam_queue::ArrayQueue;
use wmr_config::ProcessRtConfig;
use wmr_shared_types::{
    CANARY_BATCH_WAKES, CANARY_PERIOD_NS, CanaryBatch, ProcessId, histogram_ids,
};

use wmr_runtime::clock::{monotonic_ns, sleep_until_ns, thread_cpu_time_ns};
use wmr_runtime::loop_kit::Outbox;
use wmr_runtime::rt::{self, RtReport};
use wmr_runtime::stats::{self, StatsRecorder, StatsThread};
use wmr_runtime::{ProcessSetup, Topic, open_topic};

/// Wake-ups in flight between the canaries and the forwarder (seconds of two CPUs' wake-ups).
const QUEUE_CAPACITY: usize = 1 << 14;

/// How often the forwarder drains the queue.
const FORWARD_PERIOD: Duration = Duration::from_millis(5);

/// How long the start waits for every canary to report its real-time set-up.
const SETUP_TIMEOUT: Duration = Duration::from_secs(2);

/// One wake-up of one canary.
#[derive(Debug, Clone, Copy)]
struct CanaryWake {
    cpu: u32,
    deadline_ns: u64,
    latency_ns: u64,
    /// The thread's CPU time at this wake-up, ns (read every [`CANARY_BATCH_WAKES`] wake-ups;
    /// 0 in between).
    cpu_time_ns: u64,
}

/// What the canaries got at start: per CPU, the real-time set-up, and whether the canary runs
/// (one without its SCHED_FIFO priority or its CPU would judge nothing: it is stopped).
#[derive(Debug, Clone, serde::Serialize)]
pub struct CanaryReport {
    /// The SCHED_FIFO priority asked for.
    pub priority: u8,
    /// Deadline of every canary's first wake-up, CLOCK_MONOTONIC ns.
    pub started_ns: u64,
    /// One entry per CPU the stack may use.
    pub cpus: Vec<CanaryCpu>,
}

/// One canary's set-up.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CanaryCpu {
    /// The CPU.
    pub cpu: usize,
    /// Whether it runs (pinned to `cpu` at the priority asked for).
    pub running: bool,
    /// What the kernel gave it.
    pub rt: RtReport,
}

/// The running canaries; [`Canaries::finish`] stops them and flushes the last batches.
pub struct Canaries {
    stop: Arc<AtomicBool>,
    stop_forwarder: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
    forwarder: std::thread::JoinHandle<anyhow::Result<()>>,
    stats: StatsThread,
    /// What they got.
    pub report: CanaryReport,
}

/// Starts a canary on every CPU the caller may use, at SCHED_FIFO `priority`, with the
/// forwarder publishing their batches on `setup`'s instance. A canary that does not get its
/// priority or its CPU is stopped with a warning (its misses would be judged by a canary the
/// loops can delay); the others go on.
pub fn start(setup: &ProcessSetup, priority: u8, lock_memory: bool) -> anyhow::Result<Canaries> {
    let cpus = rt::allowed_cpus();
    let queue = Arc::new(ArrayQueue::<CanaryWake>::new(QUEUE_CAPACITY));
    let stop = Arc::new(AtomicBool::new(false));
    // Every canary starts on the same deadline, on a whole millisecond, 20 ms from now.
    let started_ns = (monotonic_ns() / CANARY_PERIOD_NS + 20) * CANARY_PERIOD_NS;
    let (set_up_tx, set_up_rx) = std::sync::mpsc::sync_channel(cpus.len().max(1));
    let mut threads = Vec::with_capacity(cpus.len());
    for &cpu in &cpus {
        let queue = Arc::clone(&queue);
        let stop = Arc::clone(&stop);
        let set_up_tx = set_up_tx.clone();
        let config = ProcessRtConfig {
            priority: Some(priority),
            cpu: Some(cpu),
            ..ProcessRtConfig::default()
        };
        let handle = std::thread::Builder::new()
            .name(format!("wmr-canary-{cpu}"))
            .spawn(move || {
                let rt = rt::apply(&config, lock_memory);
                let running = rt.policy == "SCHED_FIFO"
                    && rt.priority == i32::from(priority)
                    && rt.affinity == [cpu];
                let _ = set_up_tx.send(CanaryCpu { cpu, running, rt });
                if running {
                    canary_loop(cpu as u32, started_ns, &queue, &stop);
                }
            })
            .with_context(|| format!("starting the canary of CPU {cpu}"))?;
        threads.push(handle);
    }
    drop(set_up_tx);
    let mut report = CanaryReport {
        priority,
        started_ns,
        cpus: Vec::with_capacity(cpus.len()),
    };
    while report.cpus.len() < cpus.len() {
        match set_up_rx.recv_timeout(SETUP_TIMEOUT) {
            Ok(cpu) => report.cpus.push(cpu),
            Err(_) => break,
        }
    }
    report.cpus.sort_by_key(|c| c.cpu);
    for cpu in report.cpus.iter().filter(|c| !c.running) {
        tracing::warn!(
            cpu = cpu.cpu,
            "the canary of CPU {} did not get SCHED_FIFO {priority} pinned to its CPU (got {} {}, \
             CPUs {:?}): it is stopped, and misses on that CPU are unattributed",
            cpu.cpu,
            cpu.rt.policy,
            cpu.rt.priority,
            cpu.rt.affinity
        );
    }
    let (recorder, stats) = stats::spawn(setup, ProcessId::Supervisor)?;
    let forwarder_setup = setup.clone();
    let stop_forwarder = Arc::new(AtomicBool::new(false));
    let forwarder_stop = Arc::clone(&stop_forwarder);
    let forwarder = std::thread::Builder::new()
        .name("wmr-canary-forwarder".into())
        .spawn(move || {
            forward(
                &forwarder_setup,
                &queue,
                &recorder,
                started_ns,
                &forwarder_stop,
            )
        })
        .context("starting the canaries' forwarder")?;
    Ok(Canaries {
        stop,
        stop_forwarder,
        threads,
        forwarder,
        stats,
        report,
    })
}

impl Canaries {
    /// Whether any canary runs.
    pub fn any_running(&self) -> bool {
        self.report.cpus.iter().any(|c| c.running)
    }

    /// Stops the canaries, publishes their last batches and the last histogram interval.
    pub fn finish(self) -> anyhow::Result<()> {
        self.stop.store(true, Ordering::Relaxed);
        for thread in self.threads {
            if thread.join().is_err() {
                tracing::error!("a canary thread panicked");
            }
        }
        // Only now: the forwarder drains the canaries' last wake-ups before it stops.
        self.stop_forwarder.store(true, Ordering::Relaxed);
        let forwarded = match self.forwarder.join() {
            Ok(result) => result,
            Err(_) => Err(anyhow::anyhow!("the canaries' forwarder panicked")),
        };
        self.stats.finish()?;
        forwarded
    }
}

/// The canary's loop: sleep to the deadline, read the clock, hand the wake-up over for that
/// deadline and for every later one the wake-up came after (each with its own latency, as
/// cyclictest's catch-up would record them, but without one wake-up per passed deadline: a burst
/// of them after a stall would itself delay the loops below), then sleep to the next deadline
/// still ahead. Allocation-free, lock-free.
fn canary_loop(cpu: u32, started_ns: u64, queue: &ArrayQueue<CanaryWake>, stop: &AtomicBool) {
    let mut deadline_ns = started_ns;
    let mut wakes = 0u64;
    while !stop.load(Ordering::Relaxed) {
        sleep_until_ns(deadline_ns);
        let woke_ns = monotonic_ns();
        loop {
            wakes += 1;
            let cpu_time_ns = if wakes.is_multiple_of(CANARY_BATCH_WAKES as u64) {
                thread_cpu_time_ns()
            } else {
                0
            };
            // A full queue loses the wake-up; the forwarder sees the gap and starts a new batch.
            let _ = queue.push(CanaryWake {
                cpu,
                deadline_ns,
                latency_ns: woke_ns.saturating_sub(deadline_ns),
                cpu_time_ns,
            });
            deadline_ns += CANARY_PERIOD_NS;
            if deadline_ns > woke_ns {
                break;
            }
        }
    }
}

/// One CPU's batch being filled.
#[derive(Debug, Clone, Copy, Default)]
struct PendingBatch {
    batch: CanaryBatch,
    cpu_time_ns: u64,
}

fn forward(
    setup: &ProcessSetup,
    queue: &ArrayQueue<CanaryWake>,
    recorder: &StatsRecorder,
    started_ns: u64,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    let node = setup.instance.node("canary")?;
    let topic = open_topic::<CanaryBatch>(&node, &setup.instance, Topic::Canary, setup.qos)?;
    let mut outbox = Outbox::new(
        &topic,
        &setup.instance,
        Topic::Canary,
        ProcessId::Supervisor,
    )?;
    let period_ns = setup.period_ns().max(1);
    let mut pending: Vec<PendingBatch> = Vec::new();
    let publish = |outbox: &mut Outbox<CanaryBatch>, p: &mut PendingBatch| {
        if p.batch.wakes == 0 {
            return;
        }
        let batch = p.batch;
        let cpu_time_ns = p.cpu_time_ns;
        outbox.send(
            monotonic_ns(),
            None,
            |b| {
                b.cpu = batch.cpu;
                b.wakes = batch.wakes;
                b.period_ns = batch.period_ns;
                b.first_deadline_ns = batch.first_deadline_ns;
                b.cpu_time_ns = cpu_time_ns;
                b.started_ns = started_ns;
                b.wakeup_latency_ns = batch.wakeup_latency_ns;
            },
            |_, _| {},
        );
        p.batch.wakes = 0;
    };
    loop {
        let stopping = stop.load(Ordering::Relaxed);
        while let Some(wake) = queue.pop() {
            // The histogram's intervals count from the canaries' start, in the scenario's period.
            let tick = wake.deadline_ns.saturating_sub(started_ns) / period_ns;
            recorder.record(histogram_ids::CANARY_WAKEUP_LATENCY, tick, wake.latency_ns);
            let slot = wake.cpu as usize;
            if pending.len() <= slot {
                pending.resize(slot + 1, PendingBatch::default());
            }
            let p = &mut pending[slot];
            let next_ns = p.batch.first_deadline_ns + u64::from(p.batch.wakes) * CANARY_PERIOD_NS;
            if p.batch.wakes > 0 && wake.deadline_ns != next_ns {
                publish(&mut outbox, p);
            }
            if p.batch.wakes == 0 {
                p.batch.cpu = wake.cpu;
                p.batch.period_ns = CANARY_PERIOD_NS;
                p.batch.first_deadline_ns = wake.deadline_ns;
            }
            p.batch.wakeup_latency_ns[p.batch.wakes as usize] = wake.latency_ns;
            p.batch.wakes += 1;
            if wake.cpu_time_ns != 0 {
                p.cpu_time_ns = wake.cpu_time_ns;
            }
            if p.batch.wakes as usize == CANARY_BATCH_WAKES {
                publish(&mut outbox, p);
            }
        }
        if stopping {
            for p in &mut pending {
                publish(&mut outbox, p);
            }
            outbox.log_failed_publishes(monotonic_ns(), true);
            return Ok(());
        }
        outbox.log_failed_publishes(monotonic_ns(), false);
        std::thread::sleep(FORWARD_PERIOD);
    }
}
