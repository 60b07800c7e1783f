//! One-shot faults on a running instance: signals to its processes, requests to its loops, CPU
//! load, and the event that marks each fault in the run's log.

use std::time::Duration;

use anyhow::Context;
use iceoryx2::prelude::*;
use wmr_runtime::loop_kit::EventSink;
use wmr_runtime::requests::{Answer, RefusalReason, describe_refusal, new_request, send_request};
use wmr_runtime::{Instance, Topic, open_running_topic};
use wmr_shared_types::{Corruption, Event, EventKind, ProcessId as Pid, RequestKind, SensorSample};

/// A process of the stack, as named on the command line.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Deserialize, serde::Serialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum Target {
    /// The plant / sensor emulator.
    Plant,
    /// The controller.
    Controller,
    /// The logger.
    Logger,
}

impl Target {
    /// The process's name (`wmr-<name>` is its binary).
    pub fn name(self) -> &'static str {
        self.id().name()
    }

    /// Its process id in messages.
    pub fn id(self) -> Pid {
        match self {
            Self::Plant => Pid::Plant,
            Self::Controller => Pid::Controller,
            Self::Logger => Pid::Logger,
        }
    }
}

/// How `corrupt` corrupts the samples.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Deserialize, serde::Serialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum CorruptionMode {
    /// NaN pose and velocity.
    Nan,
    /// Finite values far out of range.
    OutOfRange,
    /// Right values, sequence number going backwards.
    SeqBackwards,
    /// Right values, stamp 1 s in the future.
    FutureStamp,
}

impl CorruptionMode {
    fn code(self) -> Corruption {
        match self {
            Self::Nan => Corruption::NotANumber,
            Self::OutOfRange => Corruption::OutOfRange,
            Self::SeqBackwards => Corruption::SequenceBackwards,
            Self::FutureStamp => Corruption::FutureStamp,
        }
    }
}

/// Parses `1.5ms`, `500us`, `2s`, `100ns` (a number and a unit).
pub fn parse_duration(text: &str) -> Result<Duration, String> {
    let text = text.trim();
    let split = text
        .find(|c: char| c.is_ascii_alphabetic())
        .ok_or_else(|| format!("`{text}`: expected a number and a unit (ns, us, ms, s)"))?;
    let (number, unit) = text.split_at(split);
    let value: f64 = number
        .trim()
        .parse()
        .map_err(|_| format!("`{text}`: `{number}` is not a number"))?;
    let scale = match unit {
        "ns" => 1e-9,
        "us" => 1e-6,
        "ms" => 1e-3,
        "s" => 1.0,
        other => {
            return Err(format!(
                "`{text}`: unit `{other}` is not one of ns, us, ms, s"
            ));
        }
    };
    let seconds = value * scale;
    if !(seconds.is_finite() && (0.0..=3600.0).contains(&seconds)) {
        return Err(format!("`{text}`: expected a duration from 0 to 1 h"));
    }
    Ok(Duration::from_secs_f64(seconds))
}

/// `--for-ticks` / `--ticks`: iterations one fault request lasts, 1 to
/// [`wmr_runtime::requests::MAX_FAULT_TICKS`] (what the loops accept).
pub fn parse_fault_ticks(text: &str) -> Result<u64, String> {
    let max = wmr_runtime::requests::MAX_FAULT_TICKS;
    text.trim()
        .parse::<u64>()
        .ok()
        .filter(|ticks| (1..=max).contains(ticks))
        .ok_or_else(|| format!("`{text}`: expected a whole number of ticks from 1 to {max}"))
}

/// `--by`: extra compute time per delayed iteration, above 0 and at most
/// [`wmr_runtime::requests::MAX_DELAY_NS`] (100 ms, what the loops accept).
pub fn parse_delay(text: &str) -> Result<Duration, String> {
    let delay = parse_duration(text)?;
    let max = Duration::from_nanos(wmr_runtime::requests::MAX_DELAY_NS);
    if delay.is_zero() || delay > max {
        return Err(format!(
            "`{text}`: expected a delay above 0 and at most {max:?} per iteration"
        ));
    }
    Ok(delay)
}

/// The pids of `wmr-<process>` processes started with `--instance <instance>` (from /proc).
pub fn find_pids(instance: &str, process: Target) -> anyhow::Result<Vec<libc::pid_t>> {
    let binary = format!("wmr-{}", process.name());
    wmr_runtime::processes::processes_on(instance, &[binary.as_str()]).context("listing /proc")
}

fn signal_all(instance: &str, process: Target, signal: libc::c_int) -> anyhow::Result<usize> {
    let pids = find_pids(instance, process)?;
    anyhow::ensure!(
        !pids.is_empty(),
        "no wmr-{} process runs on instance {instance}",
        process.name()
    );
    for pid in &pids {
        // SAFETY: kill(2) with a pid read from /proc; a vanished pid gives ESRCH, nothing else.
        if unsafe { libc::kill(*pid, signal) } != 0 {
            anyhow::bail!(
                "cannot signal wmr-{} (pid {pid}): {}",
                process.name(),
                std::io::Error::last_os_error()
            );
        }
    }
    Ok(pids.len())
}

/// `kill -9` of the process.
pub fn kill(instance: &str, process: Target) -> anyhow::Result<()> {
    signal_all(instance, process, libc::SIGKILL).map(|_| ())
}

/// SIGSTOP, `duration`, SIGCONT.
pub fn stop(instance: &str, process: Target, duration: Duration) -> anyhow::Result<()> {
    signal_all(instance, process, libc::SIGSTOP)?;
    std::thread::sleep(duration);
    signal_all(instance, process, libc::SIGCONT).map(|_| ())
}

/// How long a request waits for the loop's answer.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(2);

/// Sends `request` and turns a refusal into an error that says why.
fn request(instance: &Instance, request: wmr_shared_types::Request) -> anyhow::Result<()> {
    match send_request(instance, request, ANSWER_TIMEOUT)? {
        Answer::Done => Ok(()),
        Answer::Refused(Some(RefusalReason::FaultInjectionDisabled)) => anyhow::bail!(
            "refused: fault injection is disabled on instance {} (start the stack with \
             --fault-injection or runtime.fault_injection = true)",
            instance.name()
        ),
        Answer::Refused(reason) => {
            anyhow::bail!("refused by the target: {}", describe_refusal(reason))
        }
    }
}

/// Asks the plant to leave safe stop (what `wmr-stack rearm` does).
pub fn rearm(instance: &Instance) -> anyhow::Result<()> {
    let request = new_request(Pid::FaultInjector, 1, Pid::Plant, RequestKind::Rearm);
    self::request(instance, request)
}

/// Extra compute time in the loop of `process` for `ticks` iterations.
pub fn delay(instance: &Instance, process: Target, ticks: u64, by: Duration) -> anyhow::Result<()> {
    anyhow::ensure!(
        process != Target::Logger,
        "delay: only the loops (plant, controller) take delay requests"
    );
    let request = wmr_shared_types::Request {
        ticks,
        delay_ns: u64::try_from(by.as_nanos()).unwrap_or(u64::MAX),
        ..new_request(Pid::FaultInjector, 1, process.id(), RequestKind::Delay)
    };
    self::request(instance, request)
}

/// `ticks` corrupted sensor samples from the plant.
pub fn corrupt(
    instance: &Instance,
    target: Target,
    ticks: u64,
    mode: CorruptionMode,
) -> anyhow::Result<()> {
    let (process, kind) = match target {
        Target::Controller => (Pid::Controller, RequestKind::CorruptCommand),
        _ => (Pid::Plant, RequestKind::CorruptSensor),
    };
    let request = wmr_shared_types::Request {
        ticks,
        corruption: mode.code() as u32,
        ..new_request(Pid::FaultInjector, 1, process, kind)
    };
    self::request(instance, request)
}

/// The tool's view of a running instance: the plant's latest tick, and an events publisher
/// that marks each fault in the run's log.
pub struct Observer {
    _node: Node<ipc::Service>,
    sensor: iceoryx2::port::subscriber::Subscriber<ipc::Service, SensorSample, ()>,
    events: EventSink,
    latest_tick: Option<u64>,
}

impl Observer {
    /// Connects to the running `instance` (its topics as the stack made them).
    pub fn new(instance: &Instance) -> anyhow::Result<Self> {
        let node = instance.node("fault")?;
        let sensor = open_running_topic::<SensorSample>(&node, instance, Topic::Sensor)?
            .subscriber_builder()
            .buffer_size(4)
            .create()
            .context("sensor subscriber")?;
        let events_topic = open_running_topic::<Event>(&node, instance, Topic::Events)?;
        let events = EventSink::on(&events_topic, instance, Pid::FaultInjector)?;
        Ok(Self {
            _node: node,
            sensor,
            events,
            latest_tick: None,
        })
    }

    /// The plant's latest tick seen so far.
    pub fn latest_tick(&mut self) -> Option<u64> {
        while let Ok(Some(sample)) = self.sensor.receive() {
            self.latest_tick = Some(sample.tick);
        }
        self.latest_tick
    }

    /// Publishes the `FaultInjected` event of fault number `index` (`count`), about `subject`.
    /// Returns its time stamp (CLOCK_MONOTONIC, ns, the clock of every event) and tick.
    pub fn mark(&mut self, index: u64, subject: Option<Pid>, value: [f64; 2]) -> (u64, u64) {
        let tick = self.latest_tick().unwrap_or(0);
        let stamp_ns =
            self.events
                .emit_about(EventKind::FaultInjected, subject, tick, index, value);
        (stamp_ns, tick)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_parse_with_units_and_errors_say_why() {
        assert_eq!(
            parse_duration("1.5ms").unwrap(),
            Duration::from_micros(1500)
        );
        assert_eq!(parse_duration("500us").unwrap(), Duration::from_micros(500));
        assert_eq!(parse_duration("2s").unwrap(), Duration::from_secs(2));
        assert_eq!(parse_duration("100ns").unwrap(), Duration::from_nanos(100));
        assert!(parse_duration("5").unwrap_err().contains("unit"));
        assert!(parse_duration("5h").unwrap_err().contains("`h`"));
        assert!(parse_duration("x ms").unwrap_err().contains("not a number"));
        assert!(parse_duration("-1s").unwrap_err().contains("from 0"));
    }

    #[test]
    fn fault_lengths_and_delays_are_range_checked_before_sending() {
        assert_eq!(parse_fault_ticks("5"), Ok(5));
        assert_eq!(parse_fault_ticks("1000000"), Ok(1_000_000));
        for bad in ["0", "99999999999", "-3", "ten"] {
            let err = parse_fault_ticks(bad).unwrap_err();
            assert!(
                err.contains(bad) && err.contains("from 1 to 1000000"),
                "{err}"
            );
        }
        assert_eq!(parse_delay("1.5ms"), Ok(Duration::from_micros(1500)));
        for bad in ["10s", "0ms", "101ms"] {
            let err = parse_delay(bad).unwrap_err();
            assert!(err.contains(bad) && err.contains("at most 100ms"), "{err}");
        }
    }

    #[test]
    fn find_pids_sees_no_process_on_an_unused_instance() {
        assert!(
            find_pids("no-such-instance-xyz", Target::Controller)
                .unwrap()
                .is_empty()
        );
    }
}
