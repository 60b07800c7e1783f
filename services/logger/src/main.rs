//! `wmr-logger`: records a whole run. It subscribes to every topic of an instance, counts every
//! lost sample from the sequence numbers, and hands the samples to a writer thread through a
//! bounded crossbeam channel, so that draining the iceoryx2 subscribers never waits on the disk.
//!
//! Files in the run directory: `trajectory.csv` (one row per controller step, the same columns as
//! `wmr-sim`), `events.jsonl`, `histograms.hlog` (HdrHistogram interval log, one tag per
//! histogram, one interval per second of plant time) and `summary.json`. On SIGINT/SIGTERM, or
//! once plant and controller have both announced their stop, it drains, flushes and closes.

mod writer;

use std::time::Duration;

use clap::Parser;
use wmr_runtime::{ProcessArgs, Shutdown, Topic, exit_on_error, open_topic, rt};
use wmr_shared_types::{
    ActuatorCommand, ControllerTelemetry, Event, EventKind, HistogramSnapshot, ProcessId,
    SensorSample,
};

use writer::{Record, TopicCounts, Writer};

/// The logger of the wmr-rt stack.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: ProcessArgs,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    args.common.init_logging("logger");
    exit_on_error("wmr-logger", || run(&args))
}

/// Records in flight between the drain loop and the writer thread.
const CHANNEL_CAPACITY: usize = 1 << 16;

/// Sequence-gap accounting of one topic (and one publisher: a restarted publisher starts over at
/// 1, which is seen as a new publisher).
#[derive(Debug, Default, Clone, Copy)]
struct SeqTracker {
    last_seq: u64,
    counts: TopicCounts,
}

impl SeqTracker {
    fn see(&mut self, seq: u64) {
        if seq <= self.last_seq {
            // A new publisher (restart): everything before it was already accounted for.
            self.counts.published_before_restarts += self.last_seq;
            self.last_seq = 0;
        }
        // A garbage sample with sequence 0 must not underflow the count.
        self.counts.lost += seq.saturating_sub(self.last_seq + 1);
        self.counts.logged += 1;
        self.last_seq = seq;
    }

    fn finish(&mut self, announced: Option<u64>) -> TopicCounts {
        let mut counts = self.counts;
        // Samples published after the last one we saw are lost too.
        if let Some(announced) = announced
            && announced > self.last_seq
        {
            counts.lost += announced - self.last_seq;
            self.last_seq = announced;
        }
        counts.published = counts.published_before_restarts + self.last_seq;
        counts
    }
}

fn run(args: &Args) -> anyhow::Result<()> {
    let setup = args.common.resolve()?;
    let shutdown = Shutdown::install()?;
    let node = setup.instance.node("logger")?;
    let instance = &setup.instance;
    let qos = setup.qos;
    let buffer = qos.logger_buffer_samples;
    let sensor = open_topic::<SensorSample>(&node, instance, Topic::Sensor, qos)?;
    let command = open_topic::<ActuatorCommand>(&node, instance, Topic::Command, qos)?;
    let telemetry = open_topic::<ControllerTelemetry>(&node, instance, Topic::Telemetry, qos)?;
    let histograms = open_topic::<HistogramSnapshot>(&node, instance, Topic::Histograms, qos)?;
    let events = open_topic::<Event>(&node, instance, Topic::Events, qos)?;
    let sub_err =
        |topic: &str, e: &dyn core::fmt::Debug| anyhow::anyhow!("{topic} subscriber: {e:?}");
    let sensor_sub = sensor
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| sub_err("sensor", &e))?;
    let command_sub = command
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| sub_err("command", &e))?;
    let telemetry_sub = telemetry
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| sub_err("telemetry", &e))?;
    let histograms_sub = histograms
        .subscriber_builder()
        .buffer_size(wmr_runtime::ipc::HISTOGRAM_BUFFER_SAMPLES)
        .create()
        .map_err(|e| sub_err("histograms", &e))?;
    // The events subscription comes last: wmr-stack waits for it before starting the others.
    let events_sub = events
        .subscriber_builder()
        .buffer_size(buffer)
        .create()
        .map_err(|e| sub_err("events", &e))?;

    let report = rt::apply(&setup.scenario.runtime.logger, false);
    setup.write_json("rt-logger.json", &report)?;
    let (tx, rx) = crossbeam_channel::bounded::<Record>(CHANNEL_CAPACITY);
    let writer = Writer::create(&setup)?;
    let writer_thread = std::thread::Builder::new()
        .name("wmr-logger-writer".into())
        .spawn(move || writer.run(rx))?;

    // Sensor, command, telemetry: one publisher each. Events: one sequence per source process.
    let mut trackers = [SeqTracker::default(); 3];
    let mut event_trackers = [SeqTracker::default(); 6];
    let mut histogram_trackers = [SeqTracker::default(); 6];
    let mut dropped_by_channel = 0u64;
    let mut stopped = [false; 2]; // plant, controller announced their stop
    let mut announced = [None::<u64>; 2];
    let send = |record: Record, dropped: &mut u64| {
        if tx.try_send(record).is_err() {
            *dropped += 1;
        }
    };
    loop {
        let stop_requested = shutdown.requested() || (stopped[0] && stopped[1]);
        let mut received = 0usize;
        while let Ok(Some(s)) = sensor_sub.receive() {
            trackers[0].see(s.header.seq);
            send(Record::Sensor(*s), &mut dropped_by_channel);
            received += 1;
        }
        while let Ok(Some(c)) = command_sub.receive() {
            // Commands are only counted: the telemetry carries what they carried and more.
            trackers[1].see(c.header.seq);
            received += 1;
        }
        while let Ok(Some(t)) = telemetry_sub.receive() {
            trackers[2].see(t.header.seq);
            send(Record::Telemetry(*t), &mut dropped_by_channel);
            received += 1;
        }
        while let Ok(Some(h)) = histograms_sub.receive() {
            let source = (h.header.source as usize).min(histogram_trackers.len() - 1);
            histogram_trackers[source].see(h.header.seq);
            send(Record::Histogram(Box::new(*h)), &mut dropped_by_channel);
            received += 1;
        }
        while let Ok(Some(e)) = events_sub.receive() {
            let event = *e;
            let source = (event.header.source as usize).min(event_trackers.len() - 1);
            event_trackers[source].see(event.header.seq);
            if event.kind == EventKind::ProcessStopping as u32 {
                match ProcessId::from_raw(event.header.source) {
                    Some(ProcessId::Plant) => {
                        stopped[0] = true;
                        announced[0] = Some(event.count);
                    }
                    Some(ProcessId::Controller) => {
                        stopped[1] = true;
                        announced[1] = Some(event.count);
                    }
                    _ => {}
                }
            }
            send(Record::Event(event), &mut dropped_by_channel);
            received += 1;
        }
        if stop_requested && received == 0 {
            break;
        }
        if received == 0 {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    let sum = |trackers: &mut [SeqTracker; 6]| {
        let mut total = TopicCounts::default();
        for tracker in trackers {
            let c = tracker.finish(None);
            total.published += c.published;
            total.logged += c.logged;
            total.lost += c.lost;
        }
        total
    };
    let counts = [
        ("sensor", trackers[0].finish(announced[0])),
        ("command", trackers[1].finish(announced[1])),
        ("telemetry", trackers[2].finish(announced[1])),
        ("events", sum(&mut event_trackers)),
        ("histograms", sum(&mut histogram_trackers)),
    ];
    // The last record may wait: the loops are done.
    let finish = Record::Finish {
        counts,
        dropped_by_channel,
    };
    if tx.send(finish).is_err() {
        tracing::error!("the writer thread is gone: summary.json not written");
    }
    drop(tx);
    match writer_thread.join() {
        Ok(result) => result?,
        Err(_) => anyhow::bail!("the writer thread panicked"),
    }
    tracing::info!("logger stopped");
    Ok(())
}
