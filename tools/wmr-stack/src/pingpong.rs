//! `wmr-stack pingpong`: the raw iceoryx2 round trip between two processes, measured with the
//! same message type and QoS as the stack, as the baseline the stack's IPC hop is compared with.
//! The one-way hop is half the round trip. `busy`: both sides poll; `event`: both sides sleep on an
//! iceoryx2 event (the stack's `sensor` trigger), with the controller's real-time set-up.

use std::process::Command;
use std::time::Duration;

use anyhow::Context;
use iceoryx2::prelude::*;
use serde::Serialize;
use wmr_runtime::histogram::{HistogramSummary, LatencyHistogram};
use wmr_runtime::ipc::Instance;
use wmr_runtime::{monotonic_ns, rt};
use wmr_shared_types::{Header, ProcessId, SensorSample};

/// How each side waits for the other's sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum WakeupMode {
    /// Spin on `receive` (SCHED_OTHER, so two spinners cannot starve each other).
    Busy,
    /// Sleep on an iceoryx2 event listener (SCHED_FIFO as configured for the controller).
    Event,
}

/// Arguments of `wmr-stack pingpong`.
#[derive(Debug, Clone, clap::Args)]
pub struct PingPongArgs {
    /// Round trips to measure.
    #[arg(long, default_value_t = 10_000)]
    pub samples: u64,
    /// `busy` or `event`.
    #[arg(long, value_enum, default_value_t = WakeupMode::Event)]
    pub wakeup: WakeupMode,
    /// Instance name of the measurement's services (`wmr/<instance>/ping`, `.../pong`).
    #[arg(long, default_value = "pingpong")]
    pub instance: String,
    /// Write the result as JSON to this file.
    #[arg(long)]
    pub json: Option<std::path::PathBuf>,
    /// Write the one-way hop histogram to this HdrHistogram log, tagged `pingpong.<wakeup>`
    /// (what `wmr-bench` compares the stack's hop with).
    #[arg(long)]
    pub hlog: Option<std::path::PathBuf>,
    /// SCHED_FIFO priority of both sides with `--wakeup event` (0: SCHED_OTHER); default: the
    /// controller's (80). Busy polling always runs SCHED_OTHER.
    #[arg(long)]
    pub priority: Option<u8>,
    /// CPU to pin the measuring side to (the plant's, to measure as the stack's hop runs);
    /// default: not pinned.
    #[arg(long)]
    pub leader_cpu: Option<usize>,
    /// CPU to pin the echo side to (the controller's); default: not pinned.
    #[arg(long)]
    pub echo_cpu: Option<usize>,
    /// Internal: run as the echo side.
    #[arg(long, hide = true)]
    pub echo: bool,
}

/// The result.
#[derive(Debug, Serialize)]
pub struct PingPongResult {
    /// Wake-up mode measured.
    pub wakeup: WakeupMode,
    /// Round trips measured.
    pub samples: u64,
    /// One-way hop (round trip / 2), ns.
    pub one_way: HistogramSummary,
    /// What real-time set-up the measuring side got.
    pub rt: rt::RtReport,
}

struct Side {
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, SensorSample, ()>,
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, SensorSample, ()>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
    _node: Node<ipc::Service>,
}

fn side(instance: &Instance, send: &str, receive: &str) -> anyhow::Result<Side> {
    let node = instance.node(if send == "ping" { "ping" } else { "pong" })?;
    let open = |topic: &str| -> anyhow::Result<_> {
        node.service_builder(&instance.service_name(topic)?)
            .publish_subscribe::<SensorSample>()
            .enable_safe_overflow(true)
            .history_size(0)
            .subscriber_max_buffer_size(2)
            .open_or_create()
            .with_context(|| format!("opening {topic}"))
    };
    let event = |name: &str| -> anyhow::Result<_> {
        node.service_builder(&instance.service_name(name)?)
            .event()
            .open_or_create()
            .with_context(|| format!("opening {name}"))
    };
    let out = open(send)?;
    let inp = open(receive)?;
    Ok(Side {
        publisher: out
            .publisher_builder()
            .create()
            .context("creating the ping-pong publisher")?,
        subscriber: inp
            .subscriber_builder()
            .buffer_size(2)
            .create()
            .context("creating the ping-pong subscriber")?,
        notifier: event(&format!("{send}_event"))?
            .notifier_builder()
            .create()
            .context("creating the ping-pong notifier")?,
        listener: event(&format!("{receive}_event"))?
            .listener_builder()
            .create()
            .context("creating the ping-pong listener")?,
        _node: node,
    })
}

impl Side {
    /// Waits for the sample with sequence number `seq` (or any newer).
    fn wait_for(
        &self,
        seq: u64,
        mode: WakeupMode,
        deadline: std::time::Instant,
    ) -> anyhow::Result<SensorSample> {
        loop {
            while let Ok(Some(sample)) = self.subscriber.receive() {
                if sample.header.seq >= seq {
                    return Ok(*sample);
                }
            }
            anyhow::ensure!(
                std::time::Instant::now() < deadline,
                "no answer for sample {seq}"
            );
            if mode == WakeupMode::Event {
                let _ = self.listener.timed_wait(|_| {}, Duration::from_millis(100));
            } else {
                core::hint::spin_loop();
            }
        }
    }

    fn send(&self, seq: u64, mode: WakeupMode) {
        let sample = SensorSample {
            header: Header::new(ProcessId::Supervisor, seq, monotonic_ns()),
            ..SensorSample::default()
        };
        let _ = self.publisher.send_copy(sample);
        if mode == WakeupMode::Event {
            let _ = self.notifier.notify();
        }
    }
}

fn rt_for(mode: WakeupMode, priority: Option<u8>, cpu: Option<usize>) -> rt::RtReport {
    let mut config = match mode {
        WakeupMode::Busy => wmr_config::ProcessRtConfig::default(),
        WakeupMode::Event => {
            let mut config = wmr_config::RuntimeConfig::default().controller;
            if let Some(priority) = priority {
                config.priority = (priority > 0).then_some(priority);
            }
            config
        }
    };
    config.cpu = cpu;
    rt::apply(&config, true)
}

/// Runs the measurement (leader side): spawns the echo side as a child process.
pub fn run(args: &PingPongArgs) -> anyhow::Result<()> {
    let instance = Instance::new(&args.instance).context("--instance")?;
    if args.echo {
        return echo(&instance, args.wakeup, args.priority, args.echo_cpu);
    }
    anyhow::ensure!(
        args.samples > 0,
        "--samples = 0 is not allowed: expected at least 1"
    );
    if let Some(priority) = args.priority
        && priority > 99
    {
        anyhow::bail!("--priority = {priority} is not allowed: expected 0 (SCHED_OTHER) to 99");
    }
    let report = rt_for(args.wakeup, args.priority, args.leader_cpu);
    let leader = side(&instance, "ping", "pong")?;
    let exe = std::env::current_exe().context("locating wmr-stack")?;
    let mut child = Command::new(exe)
        .args([
            "pingpong",
            "--echo",
            "--instance",
            instance.name(),
            "--wakeup",
        ])
        .arg(match args.wakeup {
            WakeupMode::Busy => "busy",
            WakeupMode::Event => "event",
        })
        .args(args.priority.map(|p| format!("--priority={p}")))
        .args(args.echo_cpu.map(|cpu| format!("--echo-cpu={cpu}")))
        .spawn()
        .context("starting the echo process")?;
    let mut histogram = LatencyHistogram::new();
    let warm_up = 100;
    let timeout = std::time::Instant::now() + Duration::from_secs(60);
    let mut measure_start = 0;
    // Wait for the echo side: send seq 1 until it answers.
    let result = (|| -> anyhow::Result<()> {
        loop {
            leader.send(1, args.wakeup);
            std::thread::sleep(Duration::from_millis(5));
            if let Ok(Some(sample)) = leader.subscriber.receive()
                && sample.header.seq >= 1
            {
                break;
            }
            anyhow::ensure!(
                std::time::Instant::now() < timeout,
                "the echo process does not answer"
            );
        }
        measure_start = monotonic_ns();
        for seq in 2..(2 + warm_up + args.samples) {
            let start = monotonic_ns();
            leader.send(seq, args.wakeup);
            leader.wait_for(seq, args.wakeup, timeout)?;
            if seq >= 2 + warm_up {
                histogram.record((monotonic_ns() - start) / 2);
            }
        }
        Ok(())
    })();
    let elapsed_ns = monotonic_ns().saturating_sub(measure_start);
    // The largest sequence number tells the echo side to stop.
    leader.send(u64::MAX, args.wakeup);
    let _ = child.wait();
    drop(leader);
    instance.remove_segment_if_unused()?;
    result?;
    let out = PingPongResult {
        wakeup: args.wakeup,
        samples: args.samples,
        one_way: histogram.summary(),
        rt: report,
    };
    let s = &out.one_way;
    println!(
        "iceoryx2 one-way hop ({:?} wake-up, {} samples): p50 {:.2} us, p99 {:.2} us, p99.9 {:.2} us, max {:.2} us",
        args.wakeup,
        s.count,
        s.p50_ns as f64 / 1e3,
        s.p99_ns as f64 / 1e3,
        s.p999_ns as f64 / 1e3,
        s.max_ns as f64 / 1e3
    );
    if let Some(path) = &args.hlog {
        let tag = match args.wakeup {
            WakeupMode::Busy => "pingpong.busy",
            WakeupMode::Event => "pingpong.event",
        };
        wmr_runtime::hlog::write_hlog(
            path,
            "wmr-stack pingpong: raw iceoryx2 one-way hop, ns",
            Duration::from_nanos(elapsed_ns),
            &[(tag, histogram.total())],
        )?;
    }
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&out).context("encoding the result")?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn echo(
    instance: &Instance,
    mode: WakeupMode,
    priority: Option<u8>,
    cpu: Option<usize>,
) -> anyhow::Result<()> {
    let _ = rt_for(mode, priority, cpu);
    let side = side(instance, "pong", "ping")?;
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    let mut last = 0;
    loop {
        let sample = side.wait_for(last + 1, mode, deadline)?;
        if sample.header.seq == u64::MAX {
            return Ok(());
        }
        last = sample.header.seq;
        side.send(last, mode);
    }
}
