//! The logger's black box (`[logger] mode = "blackbox"`): the last `blackbox_window_s` of sensor
//! samples, commands and telemetry in memory, and, when a fault event arrives, one MCAP file with
//! that window, `blackbox_after_s` more, and the events and histogram intervals of the same
//! seconds (`blackbox/dump-NNN-<kind>-t<tick>.mcap`, the channels of `run.mcap`). Nothing of the
//! loops changes: this is what the logger keeps of what it receives anyway.
//!
//! Triggers wait in a queue: one of a kind whose dump is already waiting for its seconds after
//! the fault (a burst of overruns) is covered by that dump; any other gets its own, in order, so
//! that an operator's request is never swallowed by a fault's dump. A restarted logger continues
//! the list and the numbering of its predecessor ([`BlackBox::resume`]). A loop's start-up
//! overrun (its cold start) is no fault and no trigger ([`EventDetail::is_fault`]).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use wmr_config::LoggerConfig;
use wmr_rundir::mcap_log::{HistogramInterval, RunMetadata, RunRecorder};
use wmr_rundir::records::{BlackboxDump, EventDetail, EventRecord};
use wmr_shared_types::{ActuatorCommand, ControllerTelemetry, SensorSample};

/// The folder of the dumps, in the run directory.
pub const BLACKBOX_DIR: &str = "blackbox";

/// A dump being collected: its trigger, and the tick up to which it waits.
#[derive(Debug, Clone)]
struct Pending {
    trigger: String,
    trigger_tick: u64,
    until_tick: u64,
}

/// The black box of one logger.
#[derive(Debug)]
pub struct BlackBox {
    window_ticks: u64,
    after_ticks: u64,
    max_dumps: u32,
    sensor: VecDeque<SensorSample>,
    commands: VecDeque<ActuatorCommand>,
    telemetry: VecDeque<ControllerTelemetry>,
    events: VecDeque<EventRecord>,
    histograms: VecDeque<HistogramInterval>,
    newest_tick: u64,
    period_s: f64,
    /// Dumps waiting for their seconds after the trigger, oldest first (written in order).
    queue: VecDeque<Pending>,
    /// The number of the next dump's file (continues a predecessor's).
    next_number: u32,
    /// The dumps written, for `summary.json`.
    pub dumps: Vec<BlackboxDump>,
    /// Triggers that arrived once `max_dumps` were written or queued (not dumped).
    pub faults_not_dumped: u64,
}

impl BlackBox {
    /// An empty black box for `config`, with the control period `period_s`.
    pub fn new(config: &LoggerConfig, period_s: f64) -> Self {
        let ticks = |s: f64| (s / period_s).round() as u64;
        Self {
            window_ticks: ticks(config.blackbox_window_s),
            after_ticks: ticks(config.blackbox_after_s),
            max_dumps: config.blackbox_max_dumps,
            sensor: VecDeque::new(),
            commands: VecDeque::new(),
            telemetry: VecDeque::new(),
            events: VecDeque::new(),
            histograms: VecDeque::new(),
            newest_tick: 0,
            period_s,
            queue: VecDeque::new(),
            next_number: 1,
            dumps: Vec::new(),
            faults_not_dumped: 0,
        }
    }

    /// Continues the black box of a logger of the same run directory `dir` that died: its dumps
    /// (`dumps`, `faults_not_dumped`, from its ledger) are kept, a dump it wrote after its last
    /// checkpoint is listed too (read back from its file), and the numbering goes on after the
    /// highest number on disk, so that no file is ever written over.
    pub fn resume(&mut self, dir: &Path, dumps: Vec<BlackboxDump>, faults_not_dumped: u64) {
        self.dumps = dumps;
        self.faults_not_dumped = faults_not_dumped;
        let folder = dir.join(BLACKBOX_DIR);
        let mut on_disk: Vec<(u32, String)> = std::fs::read_dir(&folder)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|entry| {
                let name = entry.file_name().to_str()?.to_owned();
                let number = name
                    .strip_prefix("dump-")?
                    .split('-')
                    .next()?
                    .parse()
                    .ok()?;
                Some((number, name))
            })
            .collect();
        on_disk.sort();
        for (_, name) in &on_disk {
            let file = format!("{BLACKBOX_DIR}/{name}");
            if self.dumps.iter().any(|d| d.file == file) {
                continue;
            }
            match listed(&dir.join(&file), file.clone()) {
                Some(dump) => self.dumps.push(dump),
                None => tracing::warn!("black box: {file} is not a whole dump: not listed"),
            }
        }
        let highest = on_disk.last().map_or(0, |(n, _)| *n);
        self.next_number = highest.max(self.dumps.len() as u32) + 1;
    }

    /// Drops what is older than the window (and the seconds after a fault) from `tick` on.
    fn trim(&mut self, tick: u64) {
        self.newest_tick = self.newest_tick.max(tick);
        let oldest = self
            .newest_tick
            .saturating_sub(self.window_ticks + self.after_ticks);
        while self.sensor.front().is_some_and(|s| s.tick < oldest) {
            self.sensor.pop_front();
        }
        while self.commands.front().is_some_and(|c| c.tick < oldest) {
            self.commands.pop_front();
        }
        while self.telemetry.front().is_some_and(|t| t.tick < oldest) {
            self.telemetry.pop_front();
        }
        while self.events.front().is_some_and(|e| e.tick < oldest) {
            self.events.pop_front();
        }
        let oldest_s = oldest as f64 * self.period_s;
        while self
            .histograms
            .front()
            .is_some_and(|h| h.start_s + h.duration_s < oldest_s)
        {
            self.histograms.pop_front();
        }
    }

    /// Keeps a sensor sample.
    pub fn sensor(&mut self, sample: &SensorSample) {
        self.sensor.push_back(*sample);
        self.trim(sample.tick);
    }

    /// Keeps a command.
    pub fn command(&mut self, command: &ActuatorCommand) {
        self.commands.push_back(*command);
        self.trim(command.tick);
    }

    /// Keeps a telemetry record.
    pub fn telemetry(&mut self, telemetry: &ControllerTelemetry) {
        self.telemetry.push_back(*telemetry);
        self.trim(telemetry.tick);
    }

    /// Keeps a histogram interval.
    pub fn histogram(&mut self, interval: &HistogramInterval) {
        self.histograms.push_back(interval.clone());
    }

    /// Keeps an event; a fault ([`wmr_rundir::records::EventDetail::is_fault`]) or an operator's
    /// request (`DumpRequested`, from `wmr-stack dump`) queues a dump, unless the run wrote or
    /// queued its `blackbox_max_dumps` (then it is counted in `faults_not_dumped`). A trigger of
    /// the same kind as a queued dump, within that dump's seconds, is covered by it; any other
    /// gets a dump of its own.
    pub fn event(&mut self, event: &EventRecord) {
        self.events.push_back(event.clone());
        let triggers = event.detail.is_fault() || event.detail == EventDetail::DumpRequested;
        if !triggers {
            return;
        }
        let kind = event.detail.kind_name();
        let candidate = self.pending_for(kind, event.tick);
        let covered = self.queue.iter().any(|queued| {
            queued.trigger == kind
                && (queued.trigger_tick..=queued.until_tick).contains(&candidate.trigger_tick)
        });
        if covered {
            return;
        }
        if self.dumps.len() + self.queue.len() >= self.max_dumps as usize {
            self.faults_not_dumped += 1;
            return;
        }
        self.queue.push_back(candidate);
    }

    /// A dump for a trigger of `kind` at the source's `tick`.
    fn pending_for(&self, kind: &str, tick: u64) -> Pending {
        // A source's view of the tick can lag: the fault is at least as late as the newest
        // sample received.
        let trigger_tick = self.newest_tick.max(tick);
        Pending {
            trigger: kind.to_owned(),
            trigger_tick,
            until_tick: trigger_tick + self.after_ticks,
        }
    }

    /// Whether the oldest queued dump has all its seconds after the fault.
    pub fn due(&self) -> bool {
        self.queue
            .front()
            .is_some_and(|p| self.newest_tick >= p.until_tick)
    }

    /// Dumps queued, not yet written.
    pub fn queued(&self) -> usize {
        self.queue.len()
    }

    /// Writes the oldest queued dump (if any) into `dir/blackbox/`, with `metadata` and the
    /// trigger; returns its file.
    pub fn write_dump(
        &mut self,
        dir: &Path,
        metadata: &RunMetadata,
    ) -> anyhow::Result<Option<PathBuf>> {
        let Some(pending) = self.queue.pop_front() else {
            return Ok(None);
        };
        let folder = dir.join(BLACKBOX_DIR);
        std::fs::create_dir_all(&folder)
            .map_err(|e| anyhow::anyhow!("creating {}: {e}", folder.display()))?;
        let name = format!(
            "dump-{:03}-{}-t{}.mcap",
            self.next_number, pending.trigger, pending.trigger_tick
        );
        self.next_number += 1;
        let path = folder.join(&name);
        let mut metadata = metadata.clone();
        metadata
            .extra
            .insert("blackbox_trigger".into(), pending.trigger.clone());
        metadata.extra.insert(
            "blackbox_trigger_tick".into(),
            pending.trigger_tick.to_string(),
        );
        let mut recorder = RunRecorder::create_file(&path, &metadata)?;
        let from_tick = pending.trigger_tick.saturating_sub(self.window_ticks);
        let in_dump = |tick: u64| (from_tick..=pending.until_tick).contains(&tick);
        // Tick by tick: the sample, then the command and telemetry computed from it.
        let sensor: Vec<&SensorSample> = self.sensor.iter().filter(|s| in_dump(s.tick)).collect();
        let mut commands = self.commands.iter().filter(|c| in_dump(c.tick)).peekable();
        let mut telemetry = self.telemetry.iter().filter(|t| in_dump(t.tick)).peekable();
        for s in &sensor {
            recorder.sensor(s);
            while let Some(c) = commands.next_if(|c| c.tick <= s.tick) {
                recorder.command(c);
            }
            while let Some(t) = telemetry.next_if(|t| t.tick <= s.tick) {
                recorder.telemetry(t);
            }
        }
        commands.for_each(|c| recorder.command(c));
        telemetry.for_each(|t| recorder.telemetry(t));
        let samples = sensor.len() as u64;
        let (first, last) = (
            sensor.first().map_or(0, |s| s.tick),
            sensor.last().map_or(0, |s| s.tick),
        );
        for event in self.events.iter().filter(|e| in_dump(e.tick)) {
            recorder.event(event);
        }
        let (from_s, until_s) = (
            from_tick as f64 * self.period_s,
            pending.until_tick as f64 * self.period_s,
        );
        for interval in self
            .histograms
            .iter()
            .filter(|h| h.start_s + h.duration_s >= from_s && h.start_s <= until_s)
        {
            recorder.histogram(interval);
        }
        recorder.finish()?;
        tracing::warn!(
            trigger = %pending.trigger,
            tick = pending.trigger_tick,
            "black box: {} written ({samples} sensor samples)",
            path.display()
        );
        self.dumps.push(BlackboxDump {
            file: format!("{BLACKBOX_DIR}/{name}"),
            trigger: pending.trigger,
            trigger_tick: pending.trigger_tick,
            first_tick: first,
            last_tick: last,
            sensor_samples: samples,
        });
        Ok(Some(path))
    }
}

/// The summary's entry of the dump `path` (`file`, relative to the run directory), read back from
/// it; `None` when it is not a whole dump.
fn listed(path: &Path, file: String) -> Option<BlackboxDump> {
    let run = wmr_rundir::mcap_log::McapRun::read(path).ok()?;
    if !run.cuts.is_empty() {
        return None;
    }
    let sensor = run.sensor().ok()?;
    Some(BlackboxDump {
        file,
        trigger: run.metadata.get("blackbox_trigger")?.clone(),
        trigger_tick: run.metadata.get("blackbox_trigger_tick")?.parse().ok()?,
        first_tick: sensor.first().map_or(0, |(_, s)| s.tick),
        last_tick: sensor.last().map_or(0, |(_, s)| s.tick),
        sensor_samples: sensor.len() as u64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmr_shared_types::{Event, EventKind, ProcessId};

    fn event(kind: EventKind, tick: u64) -> EventRecord {
        EventRecord::of(&Event::new(
            ProcessId::Plant,
            tick,
            0,
            kind,
            tick,
            1,
            [1e6, 0.0],
        ))
    }

    #[test]
    fn a_trigger_of_another_kind_during_a_dump_gets_its_own_dump_next() {
        let config = LoggerConfig::default();
        let mut black_box = BlackBox::new(&config, 1e-3);
        let dir = std::env::temp_dir().join(format!("wmr-blackbox-test-{}", std::process::id()));
        let metadata = RunMetadata::default();
        let mut written = Vec::new();
        for tick in 0..5000 {
            black_box.sensor(&SensorSample {
                tick,
                ..SensorSample::default()
            });
            match tick {
                // An overrun's dump, during which an operator asks for one and more overruns
                // come (covered by the first).
                100 | 160 => black_box.event(&event(EventKind::Overrun, tick)),
                150 => black_box.event(&event(EventKind::DumpRequested, tick)),
                _ => {}
            }
            if black_box.due() {
                written.push(black_box.write_dump(&dir, &metadata).unwrap().unwrap());
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
        let triggers: Vec<(&str, u64)> = black_box
            .dumps
            .iter()
            .map(|d| (d.trigger.as_str(), d.trigger_tick))
            .collect();
        assert_eq!(triggers, [("Overrun", 100), ("DumpRequested", 150)]);
        assert_eq!(written.len(), 2);
        // The second dump has its own window before its trigger.
        assert_eq!(black_box.dumps[1].first_tick, 0);
        assert!(black_box.dumps[1].last_tick >= 150 + black_box.after_ticks);
    }

    #[test]
    fn every_trigger_of_another_kind_is_queued_and_a_request_is_never_swallowed() {
        let config = LoggerConfig::default();
        let mut black_box = BlackBox::new(&config, 1e-3);
        let dir = tempfile::tempdir().unwrap();
        let metadata = RunMetadata::default();
        let start_up = EventRecord::of(&Event::new(
            ProcessId::Plant,
            0,
            0,
            EventKind::Overrun,
            0,
            1,
            [2e6, 1.0],
        ));
        for tick in 0..6000 {
            black_box.sensor(&SensorSample {
                tick,
                ..SensorSample::default()
            });
            match tick {
                1 => black_box.event(&start_up),
                // An overrun's dump, a safe stop during it and the operator's request during
                // both (the old single slot after the overrun's dump held the safe stop only).
                100 => black_box.event(&event(EventKind::Overrun, tick)),
                120 => black_box.event(&event(EventKind::SafeStopEntered, tick)),
                130 => black_box.event(&event(EventKind::DumpRequested, tick)),
                // Later overruns within the first one's seconds: covered; after them: their own.
                140 => black_box.event(&event(EventKind::Overrun, tick)),
                3000 => black_box.event(&event(EventKind::Overrun, tick)),
                _ => {}
            }
            while black_box.due() {
                black_box
                    .write_dump(dir.path(), &metadata)
                    .unwrap()
                    .unwrap();
            }
        }
        let triggers: Vec<(&str, u64)> = black_box
            .dumps
            .iter()
            .map(|d| (d.trigger.as_str(), d.trigger_tick))
            .collect();
        assert_eq!(
            triggers,
            [
                ("Overrun", 100),
                ("SafeStopEntered", 120),
                ("DumpRequested", 130),
                ("Overrun", 3000)
            ],
            "the start-up overrun is no trigger"
        );
        assert_eq!(black_box.faults_not_dumped, 0);
    }

    #[test]
    fn a_restarted_logger_continues_the_list_and_the_numbering() {
        let config = LoggerConfig::default();
        let dir = tempfile::tempdir().unwrap();
        let metadata = RunMetadata::default();
        let mut first = BlackBox::new(&config, 1e-3);
        for tick in 0..3000 {
            first.sensor(&SensorSample {
                tick,
                ..SensorSample::default()
            });
            if tick == 100 || tick == 1500 {
                first.event(&event(EventKind::SafeStopEntered, tick));
            }
            while first.due() {
                first.write_dump(dir.path(), &metadata).unwrap();
            }
        }
        assert_eq!(first.dumps.len(), 2);
        // The ledger knew of the first dump only (the logger died before its next checkpoint).
        let mut second = BlackBox::new(&config, 1e-3);
        second.resume(dir.path(), first.dumps[..1].to_vec(), 3);
        assert_eq!(
            second.dumps, first.dumps,
            "the dump after the checkpoint is read back"
        );
        assert_eq!(second.faults_not_dumped, 3);
        for tick in 5000..7000 {
            second.sensor(&SensorSample {
                tick,
                ..SensorSample::default()
            });
            if tick == 5100 {
                second.event(&event(EventKind::SafeStopEntered, tick));
            }
            while second.due() {
                second.write_dump(dir.path(), &metadata).unwrap();
            }
        }
        let files: Vec<&str> = second.dumps.iter().map(|d| d.file.as_str()).collect();
        assert_eq!(
            files,
            [
                "blackbox/dump-001-SafeStopEntered-t100.mcap",
                "blackbox/dump-002-SafeStopEntered-t1500.mcap",
                "blackbox/dump-003-SafeStopEntered-t5100.mcap"
            ]
        );
    }
}
