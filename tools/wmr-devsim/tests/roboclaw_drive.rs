//! The RoboClaw drive (`wmr_drive::RoboClawDrive`) against the emulated RoboClaw on a real
//! pseudo-terminal: configuration zeroes the outputs first, sets and checks the serial timeout;
//! writes and reads move the emulated robot and come back as odometry; a missing reply ends at
//! its deadline, a corrupt one is refused, a closed port is reported.

mod common;

use std::time::Duration;

use common::{Bench, drive_for, drive_until_error, now_ns};
use wmr_devsim::DeviceEvent;
use wmr_devsim::roboclaw::{Faults, RoboClawDevice, RoboClawSpec};
use wmr_drive::roboclaw::{Channel, RoboClawConfig, RoboClawOpenError};
use wmr_drive::{Drive, DriveError, RoboClawDrive};
use wmr_plant::RobotParams;

const PERIOD_S: f64 = 0.004;

/// An emulated RoboClaw on a pseudo-terminal, wired as a base with M2 on the right wheel.
trait RoboClaw {
    fn roboclaw(boot_duty: i16, faults: Faults) -> Bench;
    fn with_error(boot_duty: i16, faults: Faults, device_error: Option<(f64, u32)>) -> Bench;
    fn config(&self) -> RoboClawConfig;
    fn open(&self) -> Result<RoboClawDrive, RoboClawOpenError>;
}

impl RoboClaw for Bench {
    fn roboclaw(boot_duty: i16, faults: Faults) -> Bench {
        Bench::with_error(boot_duty, faults, None)
    }

    /// A device that raises a status error `(device time s, bits of the 32-bit table)`.
    fn with_error(boot_duty: i16, faults: Faults, device_error: Option<(f64, u32)>) -> Bench {
        let spec = RoboClawSpec {
            address: 0x80,
            counts_per_wheel_rev: 2000.0,
            right_channel: Channel::M2,
            motor_direction: [1, -1],
            encoder_direction: [-1, 1],
            battery_v: 24.0,
            initial_count: u32::MAX - 500,
            boot_duty: [boot_duty; 2],
            status_bits: 32,
            device_error,
        };
        Bench::serve(RoboClawDevice::on_table_i(spec, faults).expect("Table I"))
    }

    fn config(&self) -> RoboClawConfig {
        RoboClawConfig {
            port: self.port.clone().into(),
            baud: 460_800,
            address: 0x80,
            counts_per_wheel_rev: 2000.0,
            right_channel: Channel::M2,
            motor_direction: [1, -1],
            encoder_direction: [-1, 1],
            supply_v: None,
            min_supply_v: 6.0,
            serial_timeout_s: 0.2,
            response_time_s: 0.0001,
            status_bits: 32,
        }
    }

    fn open(&self) -> Result<RoboClawDrive, RoboClawOpenError> {
        RoboClawDrive::open(
            &self.config(),
            &RobotParams::table_i(),
            PERIOD_S,
            0,
            [0.0; 3],
        )
    }
}

/// The tick period of these tests.
const PERIOD: Duration = Duration::from_millis(4);

#[test]
fn configuration_zeroes_first_and_the_robot_moves_as_written_and_read_back_as_odometry() {
    // The RoboClaw holds full duty from a crashed host: the drive's first packet stops it.
    let bench = Bench::roboclaw(32767, Faults::default());
    let mut drive = bench.open().expect("configured");
    assert!(drive.supply_v() == 24.0, "the battery is read");
    drive.activate().expect("activated");
    // 6 V forward on both wheels for 0.4 s, a tick at a time.
    let start = drive.last().pose;
    let reading = drive_for(&mut drive, [6.0, 6.0], PERIOD, Duration::from_millis(400));
    assert!(
        reading.pose_estimated,
        "a hardware drive's pose is odometry"
    );
    assert!(reading.bus_time_ns > 0, "the bus time is measured");
    let travelled = reading.pose[0] - start[0];
    assert!(
        travelled > 0.005 && reading.pose[1].abs() < 0.2 * travelled,
        "forward along x: {:?}",
        reading.pose
    );
    assert!(reading.velocity[0] > 0.0, "{:?}", reading.velocity);
    let quantum = 24.0 / 32767.0;
    assert!(
        (reading.applied.voltage_v[0] - 6.0).abs() <= quantum,
        "{:?}",
        reading.applied
    );
    drive.deactivate().expect("deactivated");
    let events = bench.finish();
    let first = events
        .iter()
        .find_map(|e| match e {
            DeviceEvent::FirstOutput { duty, command, .. } => Some((*command, *duty)),
            _ => None,
        })
        .expect("the device saw an output command");
    assert_eq!(
        first,
        (34, [0, 0]),
        "the first output set was zero: {events:?}"
    );
}

#[test]
fn a_missing_reply_ends_at_its_deadline_and_a_closed_port_is_reported() {
    let bench = Bench::roboclaw(
        0,
        Faults {
            silent_after_s: Some(0.5),
            ..Faults::default()
        },
    );
    let mut drive = bench.open().expect("configured");
    std::thread::sleep(Duration::from_millis(600));
    let budget_ns = 3_000_000;
    let asked = now_ns();
    let error = drive
        .write([1.0, 1.0], asked + budget_ns)
        .expect_err("the device is silent");
    let took_ns = now_ns() - asked;
    assert!(matches!(error, DriveError::Timeout { .. }), "{error}");
    assert!(
        (budget_ns..budget_ns + 5_000_000).contains(&took_ns),
        "returned {took_ns} ns after a {budget_ns} ns budget"
    );
    let events = bench.finish();
    assert!(
        events.iter().any(|e| matches!(
            e,
            DeviceEvent::FaultInjected {
                fault: "silent",
                ..
            }
        )),
        "{events:?}"
    );
    // The device is gone with its pseudo-terminal: the port is closed.
    let error = drive
        .read(1, now_ns() + budget_ns)
        .expect_err("no device any more");
    assert!(matches!(error, DriveError::PortClosed { .. }), "{error}");
}

#[test]
fn a_corrupt_reply_is_refused_and_configuration_says_which_step_failed() {
    let bench = Bench::roboclaw(
        0,
        Faults {
            corrupt_every: 1,
            ..Faults::default()
        },
    );
    let error = bench.open().expect_err("every reply is corrupt");
    let text = error.to_string();
    assert!(
        text.contains("zeroing both duties") && text.contains("corrupt"),
        "{text}"
    );
    bench.finish();
}

#[test]
fn a_port_that_is_missing_or_taken_is_refused_with_what_to_do() {
    let missing = RoboClawConfig {
        port: "/dev/wmr-no-such-port".into(),
        ..Bench::roboclaw(0, Faults::default()).config()
    };
    let error = RoboClawDrive::open(&missing, &RobotParams::table_i(), PERIOD_S, 0, [0.0; 3])
        .expect_err("no such port");
    assert!(error.to_string().contains("no such device"), "{error}");
    let bench = Bench::roboclaw(0, Faults::default());
    let first = bench.open().expect("the first opener");
    let error = bench.open().expect_err("taken");
    assert!(error.to_string().contains("busy"), "{error}");
    drop(first);
    bench.finish();
}

#[test]
fn a_status_error_is_a_device_error_with_the_manuals_name() {
    // The RoboClaw reports an M2 driver fault 0.3 s in (and cuts its outputs).
    let bench = Bench::with_error(0, Faults::default(), Some((0.3, 0x0080)));
    let mut drive = bench.open().expect("configured");
    drive.activate().expect("activated");
    let error = drive_until_error(&mut drive, [2.0, 2.0], PERIOD);
    assert!(
        matches!(error, DriveError::Device { .. })
            && error.to_string().contains("M2 Driver Fault Error"),
        "{error}"
    );
    let (fault, code, device, reason) = DriveError::describe_event_value(error.event_value());
    assert_eq!(
        (fault.as_str(), device.as_str()),
        ("device_error", "roboclaw 0x80")
    );
    assert_eq!(code, Some(0x3_0080), "32-bit table, bit 0x80");
    assert_eq!(
        reason.as_deref(),
        Some("M2 Driver Fault Error (status 0x0080)")
    );
    bench.finish();
}
