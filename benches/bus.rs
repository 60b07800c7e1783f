//! The hardware drives' tick on a pseudo-terminal, against emulated devices served by a thread
//! (`wmr_devsim::pty`): `roboclaw_tick` is one write (the duty, acknowledged) and one read (both
//! encoders' counts and speeds, the battery: 51 bytes in all), the bus time a tick of the drive
//! loop spends; `roboclaw_write` the write alone (what follows the command's arrival in the
//! read / publish / await / write order: the command's last hop to the device, the loop's
//! wake-up-to-write time on the pty once the command is there). `dynamixel_tick` and
//! `dynamixel_write` the same for two DYNAMIXEL servos (one Sync Write of Goal PWM, unanswered;
//! one Sync Read of the 14-byte state block, two statuses: 86 bytes).
//!
//! Run: `cargo bench --bench bus`. A pseudo-terminal has no baud rate: this is the software's
//! part (syscalls, the device's wake-up and parsing); a real line adds 10 bits a byte at its baud.
//! Figures and the machine in `docs/hardware.md`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use wmr_devsim::dynamixel::{DynamixelDevice, DynamixelSpec};
use wmr_devsim::pty::PtyDevice;
use wmr_devsim::roboclaw::{Faults, RoboClawDevice, RoboClawSpec};
use wmr_drive::dynamixel::DynamixelConfig;
use wmr_drive::roboclaw::{Channel, RoboClawConfig};
use wmr_drive::{Drive, DynamixelDrive, RoboClawDrive};
use wmr_plant::RobotParams;

fn device() -> PtyDevice {
    let spec = RoboClawSpec {
        address: 0x80,
        counts_per_wheel_rev: 2000.0,
        right_channel: Channel::M1,
        motor_direction: [1, 1],
        encoder_direction: [1, 1],
        battery_v: 24.0,
        initial_count: 0,
        boot_duty: [0, 0],
        status_bits: 32,
        device_error: None,
    };
    PtyDevice::start(RoboClawDevice::on_table_i(spec, Faults::default()).expect("Table I"))
        .expect("a pty")
}

fn roboclaw(c: &mut Criterion) {
    let device = device();
    let config = RoboClawConfig {
        port: device.port().into(),
        baud: 460_800,
        address: 0x80,
        counts_per_wheel_rev: 2000.0,
        right_channel: Channel::M1,
        motor_direction: [1, 1],
        encoder_direction: [1, 1],
        supply_v: None,
        min_supply_v: 6.0,
        serial_timeout_s: 0.5,
        response_time_s: 0.0001,
        status_bits: 0,
    };
    let mut drive = RoboClawDrive::open(&config, &RobotParams::table_i(), 0.004, 0, [0.0; 3])
        .expect("the drive");
    drive.activate().expect("activated");
    let mut tick = 0u64;
    let budget_ns = 100_000_000;
    c.bench_function("roboclaw_tick", |b| {
        b.iter(|| {
            tick += 1;
            let deadline = wmr_drive::bus::now_ns() + budget_ns;
            drive
                .write(black_box([1.0, 1.0]), deadline)
                .expect("written");
            drive.read(tick, deadline).expect("read").bus_time_ns
        })
    });
    c.bench_function("roboclaw_write", |b| {
        b.iter(|| {
            let deadline = wmr_drive::bus::now_ns() + budget_ns;
            drive
                .write(black_box([1.0, 1.0]), deadline)
                .expect("written")
        })
    });
    drive.deactivate().expect("deactivated");
    device.finish();
}

fn dynamixel(c: &mut Criterion) {
    let device = PtyDevice::start(
        DynamixelDevice::on_table_i(DynamixelSpec::default(), Faults::default()).expect("Table I"),
    )
    .expect("a pty");
    let config = DynamixelConfig {
        port: device.port().into(),
        baud: 1_000_000,
        ids: [1, 2],
        direction: [1, 1],
        counts_per_wheel_rev: 4096.0,
        supply_v: None,
        min_supply_v: 6.0,
        // Long enough for criterion's pauses between its sample groups.
        bus_watchdog_s: 2.54,
        return_delay_s: 0.0,
    };
    let mut drive = DynamixelDrive::open(&config, &RobotParams::table_i(), 0.002, 0, [0.0; 3])
        .expect("the drive");
    drive.activate().expect("activated");
    let mut tick = 0u64;
    let budget_ns = 100_000_000;
    c.bench_function("dynamixel_tick", |b| {
        b.iter(|| {
            tick += 1;
            let deadline = wmr_drive::bus::now_ns() + budget_ns;
            drive
                .write(black_box([0.5, 0.5]), deadline)
                .expect("written");
            drive.read(tick, deadline).expect("read").bus_time_ns
        })
    });
    c.bench_function("dynamixel_write", |b| {
        b.iter(|| {
            let deadline = wmr_drive::bus::now_ns() + budget_ns;
            drive
                .write(black_box([0.5, 0.5]), deadline)
                .expect("written")
        })
    });
    drive.deactivate().expect("deactivated");
    device.finish();
}

criterion_group!(benches, roboclaw, dynamixel);
criterion_main!(benches);
