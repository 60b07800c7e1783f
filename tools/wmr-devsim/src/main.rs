//! `wmr-devsim`: an emulated motor controller on a pseudo-terminal (see the library).

use std::io::{Read, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, Subcommand};
use serialport::SerialPort;
use wmr_config::Scenario;
use wmr_devsim::dynamixel::{self, DynamixelDevice, DynamixelSpec};
use wmr_devsim::roboclaw::{RoboClawDevice, RoboClawSpec, STEP_S};
use wmr_devsim::{DeviceEvent, EmulatedDevice, Faults, Slip, TruthRow};

/// Emulated motor controllers for wmr-rt, on a pseudo-terminal.
#[derive(Debug, Parser)]
#[command(name = "wmr-devsim", version, about)]
struct Args {
    #[command(subcommand)]
    device: Device,
    /// Log filter (tracing env-filter syntax); default from `WMR_LOG`, else `info`.
    #[arg(long, global = true)]
    log: Option<String>,
}

#[derive(Debug, Subcommand)]
enum Device {
    /// A RoboClaw in packet serial mode, wired as the scenario's `[drive.roboclaw]` says, driving
    /// the scenario's robot.
    Roboclaw(RoboClawArgs),
    /// Two DYNAMIXEL X-series servos (XL430-W250) on a Protocol 2.0 bus, as the scenario's
    /// `[drive.dynamixel]` says, driving the scenario's robot.
    Dynamixel(DynamixelArgs),
}

/// What every emulated device takes: the scenario, the link, the records, the faults.
#[derive(Debug, clap::Args)]
struct CommonArgs {
    /// The scenario (its `[robot]`, `[plant]` and `[drive]`).
    #[arg(long)]
    config: PathBuf,
    /// Where to link the pseudo-terminal (default: the drive's port).
    #[arg(long)]
    link: Option<PathBuf>,
    /// Write the true trajectory here (CSV, every 10 ms).
    #[arg(long)]
    truth: Option<PathBuf>,
    /// Write the device's events here (one JSON object per line).
    #[arg(long)]
    events: Option<PathBuf>,
    /// Lose every Nth packet (0: none).
    #[arg(long, default_value_t = 0)]
    drop_every: u64,
    /// Corrupt every Nth reply (0: none).
    #[arg(long, default_value_t = 0)]
    corrupt_every: u64,
    /// Hear nothing from this many seconds after start (a cut line).
    #[arg(long)]
    silent_after: Option<f64>,
    /// Close the port this many seconds after start and exit (the cable pulled).
    #[arg(long)]
    close_after: Option<f64>,
    /// A wheel slips from this many seconds after start: its encoder counts more than the
    /// ground moves it (`--slip-for`, `--slip-wheel`, `--slip-ratio`).
    #[arg(long)]
    slip_after: Option<f64>,
    /// How long the wheel slips, s.
    #[arg(long, default_value_t = 1.0)]
    slip_for: f64,
    /// The slipping wheel: 0 right, 1 left.
    #[arg(long, default_value_t = 0)]
    slip_wheel: usize,
    /// Extra encoder travel while slipping, as a share of the true travel.
    #[arg(long, default_value_t = 0.5)]
    slip_ratio: f64,
    /// SCHED_FIFO priority (1 to 99; 0: none): a device answers whatever the computer does, so
    /// by default above the loops (80) and below the canaries (90).
    #[arg(long, default_value_t = 85)]
    priority: u8,
}

impl CommonArgs {
    fn faults(&self) -> anyhow::Result<Faults> {
        if self.slip_wheel > 1 || !(self.slip_for.is_finite() && self.slip_for >= 0.0) {
            anyhow::bail!(
                "--slip-wheel {} --slip-for {}: the wheel 0 (right) or 1 (left), a length >= 0 s",
                self.slip_wheel,
                self.slip_for
            );
        }
        if !(self.slip_ratio.is_finite() && self.slip_ratio > -1.0) {
            anyhow::bail!("--slip-ratio {}: more than -1", self.slip_ratio);
        }
        Ok(Faults {
            drop_every: self.drop_every,
            corrupt_every: self.corrupt_every,
            silent_after_s: self.silent_after,
            slip: self.slip_after.map(|after_s| Slip {
                after_s,
                for_s: self.slip_for,
                wheel: self.slip_wheel,
                ratio: self.slip_ratio,
            }),
        })
    }
}

#[derive(Debug, clap::Args)]
struct DynamixelArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// Input voltage, V (default: the scenario's `actuator.voltage_limit_v`, else 12).
    #[arg(long)]
    supply_v: Option<f64>,
    /// Operating Mode at power-up (3 position, the factory's; 16 PWM).
    #[arg(long, default_value_t = 16)]
    boot_operating_mode: u8,
    /// Goal PWM at power-up, -885 to 885 (default: PWM Limit, 885: what a mode change leaves).
    #[arg(long, allow_negative_numbers = true)]
    boot_goal_pwm: Option<i16>,
    /// Raise a hardware error this many seconds after start.
    #[arg(long)]
    hardware_error_after: Option<f64>,
    /// The Hardware Error Status bits it raises (0x20 overload, 0x04 overheating, 0x01 input
    /// voltage, 0x10 electrical shock).
    #[arg(long, default_value = "0x20", value_parser = parse_byte)]
    hardware_error_bits: u8,
    /// The servo that raises it (0 right, 1 left).
    #[arg(long, default_value_t = 0)]
    hardware_error_servo: usize,
}

/// A byte written in decimal or `0x` hexadecimal.
fn parse_byte(text: &str) -> Result<u8, String> {
    let parsed = match text.strip_prefix("0x").or_else(|| text.strip_prefix("0X")) {
        Some(hex) => u8::from_str_radix(hex, 16),
        None => text.parse(),
    };
    parsed.map_err(|e| format!("{text}: {e} (a byte, 0 to 255 or 0x00 to 0xFF)"))
}

#[derive(Debug, clap::Args)]
struct RoboClawArgs {
    #[command(flatten)]
    common: CommonArgs,
    /// Main battery, V (default: the scenario's `actuator.voltage_limit_v`, else 24).
    #[arg(long)]
    battery_v: Option<f64>,
    /// Both duties at boot, -32767 to 32767 (a RoboClaw left driving by a crashed host).
    #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
    boot_duty: i16,
    /// The encoder registers at boot.
    #[arg(long, default_value_t = 0)]
    initial_count: u32,
    /// The status word's size (command 90): 16 (older firmware) or 32 (newer).
    #[arg(long, default_value_t = 32)]
    status_bits: u8,
    /// Raise a status error this many seconds after start (both outputs cut).
    #[arg(long)]
    device_error_after: Option<f64>,
    /// Its bits, in the status table of --status-bits (32-bit: 0x40 M1 driver fault, 0x02
    /// temperature error, 0x01 E-Stop).
    #[arg(long, default_value = "0x40", value_parser = parse_word)]
    device_error_bits: u32,
}

/// A 32-bit word written in decimal or `0x` hexadecimal.
fn parse_word(text: &str) -> Result<u32, String> {
    let parsed = match text.strip_prefix("0x").or_else(|| text.strip_prefix("0X")) {
        Some(hex) => u32::from_str_radix(hex, 16),
        None => text.parse(),
    };
    parsed.map_err(|e| format!("{text}: {e} (a 32-bit word, decimal or 0x hexadecimal)"))
}

/// SCHED_FIFO at `priority`, or a warning saying why not.
fn set_priority(priority: u8) {
    use thread_priority::{
        RealtimeThreadSchedulePolicy, ScheduleParams, ThreadPriority, ThreadSchedulePolicy,
        set_thread_priority_and_policy, thread_native_id,
    };
    if priority == 0 {
        return;
    }
    let outcome = ThreadPriority::from_posix(ScheduleParams {
        sched_priority: i32::from(priority.min(99)),
    });
    if let Err(error) = set_thread_priority_and_policy(
        thread_native_id(),
        outcome,
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    ) {
        tracing::warn!(
            "cannot run at SCHED_FIFO {priority} ({error:?}): the emulated device may answer late"
        );
    }
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    wmr_rundir::init_logging(args.log.as_deref(), "wmr-devsim");
    match run(&args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(args: &Args) -> anyhow::Result<()> {
    match &args.device {
        Device::Roboclaw(roboclaw) => run_roboclaw(roboclaw),
        Device::Dynamixel(dynamixel) => run_dynamixel(dynamixel),
    }
}

fn run_roboclaw(args: &RoboClawArgs) -> anyhow::Result<()> {
    let common = &args.common;
    let scenario = Scenario::from_file(&common.config)
        .with_context(|| format!("loading {}", common.config.display()))?;
    let config = scenario
        .drive
        .roboclaw
        .as_ref()
        .context("the scenario has no [drive.roboclaw] section")?;
    let battery_v = args
        .battery_v
        .or(scenario.actuator.voltage_limit_v)
        .unwrap_or(24.0);
    let spec = RoboClawSpec {
        address: config.address,
        counts_per_wheel_rev: config.counts_per_wheel_rev,
        right_channel: config.right_channel,
        motor_direction: config.motor_direction,
        encoder_direction: config.encoder_direction,
        battery_v,
        initial_count: args.initial_count,
        boot_duty: [args.boot_duty.max(-32767); 2],
        status_bits: args.status_bits,
        device_error: args
            .device_error_after
            .map(|at| (at, args.device_error_bits)),
    };
    if args.status_bits != 16 && args.status_bits != 32 {
        anyhow::bail!("--status-bits {}: 16 or 32", args.status_bits);
    }
    let plant = wmr_plant::Plant::new(&scenario.robot, &scenario.plant, None, STEP_S)
        .context("building the robot model")?;
    let device = RoboClawDevice::new(spec, common.faults()?, plant);
    let what = format!("roboclaw {:#04x}, battery {battery_v} V", config.address);
    serve_on_pty(device, common, &config.port, &what)
}

fn run_dynamixel(args: &DynamixelArgs) -> anyhow::Result<()> {
    let common = &args.common;
    let scenario = Scenario::from_file(&common.config)
        .with_context(|| format!("loading {}", common.config.display()))?;
    let config = scenario
        .drive
        .dynamixel
        .as_ref()
        .context("the scenario has no [drive.dynamixel] section")?;
    let supply_v = args
        .supply_v
        .or(scenario.actuator.voltage_limit_v)
        .unwrap_or(12.0);
    if args.hardware_error_servo > 1 {
        anyhow::bail!(
            "--hardware-error-servo {}: 0 (right) or 1 (left)",
            args.hardware_error_servo
        );
    }
    if (config.counts_per_wheel_rev - wmr_dynamixel::xseries::PULSES_PER_REV).abs() > 1e-9 {
        anyhow::bail!(
            "drive.dynamixel.counts_per_wheel_rev = {}: the emulated servos drive their wheels directly (4096)",
            config.counts_per_wheel_rev
        );
    }
    let spec = DynamixelSpec {
        ids: config.ids,
        direction: config.direction,
        supply_v,
        boot_operating_mode: args.boot_operating_mode,
        boot_goal_pwm: args.boot_goal_pwm,
        hardware_error: args
            .hardware_error_after
            .map(|at| (at, args.hardware_error_servo, args.hardware_error_bits)),
    };
    let plant = wmr_plant::Plant::new(&scenario.robot, &scenario.plant, None, dynamixel::STEP_S)
        .context("building the robot model")?;
    let device = DynamixelDevice::new(spec, common.faults()?, plant);
    let what = format!(
        "dynamixel ids {} (right) and {} (left), {supply_v} V",
        config.ids[0], config.ids[1]
    );
    serve_on_pty(device, common, &config.port, &what)
}

/// Serves `device` on a new pseudo-terminal linked at `--link` (default `port`) until a signal,
/// `--close-after`, or an error.
fn serve_on_pty<D: EmulatedDevice>(
    mut device: D,
    args: &CommonArgs,
    port: &std::path::Path,
    what: &str,
) -> anyhow::Result<()> {
    let (mut master, slave) = serialport::TTYPort::pair().context("opening a pseudo-terminal")?;
    let name = slave.name().context("the pseudo-terminal has no name")?;
    // The host opens the other end by its name, exclusively (TIOCEXCL and flock): this end lets
    // go of it. While no host has it open, reading this end says EIO.
    drop(slave);
    let link = args.link.clone().unwrap_or_else(|| port.to_path_buf());
    if link.symlink_metadata().is_ok() {
        std::fs::remove_file(&link).with_context(|| format!("replacing {}", link.display()))?;
    }
    std::os::unix::fs::symlink(&name, &link)
        .with_context(|| format!("linking {} to {name}", link.display()))?;
    let _unlink = Unlink(link.clone());
    set_priority(args.priority);
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, Arc::clone(&stop)).context("signal handlers")?;
    }
    let mut truth = args
        .truth
        .as_ref()
        .map(|path| {
            std::fs::File::create(path)
                .map(std::io::BufWriter::new)
                .with_context(|| format!("creating {}", path.display()))
        })
        .transpose()?;
    if let Some(out) = truth.as_mut() {
        writeln!(out, "{}", TruthRow::HEADER)?;
    }
    let mut events = args
        .events
        .as_ref()
        .map(|path| {
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))
        })
        .transpose()?;
    // Ready: the line a launcher waits for.
    println!(
        "wmr-devsim: {what} on {name} (linked at {})",
        link.display()
    );
    std::io::stdout().flush()?;

    master
        .set_timeout(std::time::Duration::from_millis(1))
        .context("the pseudo-terminal's timeout")?;
    let started = Instant::now();
    // The events' times on CLOCK_MONOTONIC too (the stack's events' clock), for the checks that
    // line the two up (`wmr-fault`'s device expectations).
    let started_mono_ns = {
        let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
        t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
    };
    let mut input = [0u8; 256];
    let mut reply = Vec::with_capacity(256);
    let mut next_truth_s = 0.0;
    while !stop.load(Ordering::Relaxed) {
        let now_s = started.elapsed().as_secs_f64();
        if args.close_after.is_some_and(|after| now_s >= after) {
            tracing::info!("closing the port (--close-after)");
            break;
        }
        let got = match master.read(&mut input) {
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => 0,
            // No host has the other end open (the line hangs up: poll says so at once): wait
            // for one, a step at a time, the robot still moving.
            Err(e)
                if e.kind() == std::io::ErrorKind::BrokenPipe
                    || e.raw_os_error() == Some(libc_eio()) =>
            {
                std::thread::sleep(std::time::Duration::from_secs_f64(STEP_S));
                0
            }
            Err(e) => return Err(e).context("reading the pseudo-terminal"),
        };
        let now_s = started.elapsed().as_secs_f64();
        wmr_devsim::pty::serve(&mut device, now_s, &input[..got], &mut reply);
        if !reply.is_empty() {
            master.write_all(&reply).context("answering")?;
        }
        if let Some(out) = events.as_mut() {
            for event in device.take_events() {
                write_event(out, &event, started_mono_ns)?;
            }
        }
        while let Some(out) = truth.as_mut()
            && now_s >= next_truth_s
        {
            writeln!(out, "{}", device.truth().csv(started_mono_ns))?;
            next_truth_s += 0.01;
        }
    }
    if let Some(out) = truth.as_mut() {
        out.flush()?;
    }
    Ok(())
}

/// EIO: what reading a pseudo-terminal's master end gives while no one has the other end open.
fn libc_eio() -> i32 {
    rustix::io::Errno::IO.raw_os_error()
}

/// One event as a JSON line, with `mono_ns`: its device time on CLOCK_MONOTONIC.
fn write_event(
    out: &mut std::fs::File,
    event: &DeviceEvent,
    started_mono_ns: u64,
) -> anyhow::Result<()> {
    let mut value = serde_json::to_value(event).context("encoding an event")?;
    if let Some(object) = value.as_object_mut() {
        let t_s = object
            .get("t_s")
            .and_then(serde_json::Value::as_f64)
            .unwrap_or(0.0);
        let mono_ns = started_mono_ns + (t_s.max(0.0) * 1e9) as u64;
        object.insert("mono_ns".to_owned(), mono_ns.into());
    }
    writeln!(out, "{value}").context("writing an event")
}

/// Removes the link when the device goes.
struct Unlink(PathBuf);

impl Drop for Unlink {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}
