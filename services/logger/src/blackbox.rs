//! The logger's black box (`[logger] mode = "blackbox"`): the last `blackbox_window_s` of sensor
//! samples, commands and telemetry in memory, and, when a fault event arrives, one MCAP file with
//! that window, `blackbox_after_s` more, and the events and histogram intervals of the same
//! seconds (`blackbox/dump-NNN-<kind>-t<tick>.mcap`, the channels of `run.mcap`). Nothing of the
//! loops changes: this is what the logger keeps of what it receives anyway.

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
    pending: Option<Pending>,
    /// A trigger of another kind that came while `pending` was being collected (an operator's
    /// request or a safe stop during an overrun's dump): its own dump follows.
    next: Option<Pending>,
    /// The dumps written, for `summary.json`.
    pub dumps: Vec<BlackboxDump>,
    /// Faults that arrived once `max_dumps` were written (not dumped).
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
            pending: None,
            next: None,
            dumps: Vec::new(),
            faults_not_dumped: 0,
        }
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
    /// request (`DumpRequested`, from `wmr-stack dump`) starts a dump, unless the run wrote its
    /// `blackbox_max_dumps`. While one is being collected, a trigger of the same kind is covered
    /// by it; the first of another kind gets its own dump right after (an operator's request or
    /// a safe stop is never swallowed by an overrun's dump).
    pub fn event(&mut self, event: &EventRecord) {
        self.events.push_back(event.clone());
        let triggers = event.detail.is_fault() || event.detail == EventDetail::DumpRequested;
        if !triggers {
            return;
        }
        let kind = event.detail.kind_name();
        if let Some(pending) = &self.pending {
            if pending.trigger != kind && self.next.is_none() {
                self.next = Some(self.pending_for(kind, event.tick));
            }
            return;
        }
        if self.dumps.len() >= self.max_dumps as usize {
            self.faults_not_dumped += 1;
            return;
        }
        self.pending = Some(self.pending_for(kind, event.tick));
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

    /// Whether the dump being collected has all its seconds after the fault.
    pub fn due(&self) -> bool {
        self.pending
            .as_ref()
            .is_some_and(|p| self.newest_tick >= p.until_tick)
    }

    /// Writes the dump being collected (if any) into `dir/blackbox/`, with `metadata` and the
    /// trigger; returns its file.
    pub fn write_dump(
        &mut self,
        dir: &Path,
        metadata: &RunMetadata,
    ) -> anyhow::Result<Option<PathBuf>> {
        let Some(pending) = self.pending.take() else {
            return Ok(None);
        };
        let folder = dir.join(BLACKBOX_DIR);
        std::fs::create_dir_all(&folder)
            .map_err(|e| anyhow::anyhow!("creating {}: {e}", folder.display()))?;
        let name = format!(
            "dump-{:03}-{}-t{}.mcap",
            self.dumps.len() + 1,
            pending.trigger,
            pending.trigger_tick
        );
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
        // The trigger that came during this dump is collected next.
        if let Some(next) = self.next.take() {
            if self.dumps.len() < self.max_dumps as usize {
                self.pending = Some(next);
            } else {
                self.faults_not_dumped += 1;
            }
        }
        Ok(Some(path))
    }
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
}
