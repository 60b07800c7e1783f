//! The DYNAMIXEL drive (`wmr_drive::DynamixelDrive`) against two emulated XL430-W250 servos on a
//! real pseudo-terminal: configuration turns the torque off, sets PWM mode and zeroes Goal PWM
//! before the torque is ever enabled (from servos that boot holding Goal PWM = PWM Limit, and
//! from servos in position mode whose mode change resets it so); writes and reads move the
//! emulated robot and come back as odometry; the servos' Bus Watchdog stops them when the drive
//! falls silent; a hardware error, a silent bus, a corrupt status are reported as such.

mod common;

use std::time::Duration;

use common::{Bench, drive_for, drive_until_error, now_ns};
use wmr_devsim::dynamixel::{DynamixelDevice, DynamixelSpec};
use wmr_devsim::{DeviceEvent, Faults};
use wmr_drive::dynamixel::{DynamixelConfig, DynamixelOpenError};
use wmr_drive::{Drive, DriveError, DynamixelDrive};
use wmr_dynamixel::xseries::{hardware_error, operating_mode};
use wmr_plant::RobotParams;

const PERIOD_S: f64 = 0.002;

/// Two emulated servos on a pseudo-terminal, as a TurtleBot3-like base mounts them.
trait Servos {
    fn servos(spec: DynamixelSpec, faults: Faults) -> Bench;
    fn config(&self) -> DynamixelConfig;
    fn open(&self) -> Result<DynamixelDrive, DynamixelOpenError>;
}

/// Servos mounted as on a differential base: the left one turned round.
fn spec() -> DynamixelSpec {
    DynamixelSpec {
        ids: [3, 7],
        direction: [1, -1],
        supply_v: 12.0,
        ..DynamixelSpec::default()
    }
}

impl Servos for Bench {
    fn servos(spec: DynamixelSpec, faults: Faults) -> Bench {
        Bench::serve(DynamixelDevice::on_table_i(spec, faults).expect("Table I"))
    }

    fn config(&self) -> DynamixelConfig {
        DynamixelConfig {
            port: self.port.clone().into(),
            baud: 1_000_000,
            ids: [3, 7],
            direction: [1, -1],
            counts_per_wheel_rev: 4096.0,
            supply_v: None,
            min_supply_v: 6.0,
            bus_watchdog_s: 0.1,
            return_delay_s: 0.0,
        }
    }

    fn open(&self) -> Result<DynamixelDrive, DynamixelOpenError> {
        DynamixelDrive::open(
            &self.config(),
            &RobotParams::table_i(),
            PERIOD_S,
            0,
            [0.0; 3],
        )
    }
}

/// The tick period of these tests.
const PERIOD: Duration = Duration::from_millis(2);

/// The PWM the servos applied when the first of them had its torque turned on.
fn first_output(events: &[DeviceEvent]) -> [i16; 2] {
    events
        .iter()
        .find_map(|e| match e {
            DeviceEvent::FirstOutput { duty, .. } => Some(*duty),
            _ => None,
        })
        .expect("the torque was enabled")
}

#[test]
fn activation_never_moves_servos_that_boot_holding_the_worst_goal_pwm() {
    for boot_mode in [operating_mode::PWM, operating_mode::POSITION] {
        // PWM mode holding Goal PWM = PWM Limit (885, full forward), or position mode (whose
        // change to PWM mode resets Goal PWM to PWM Limit).
        let bench = Bench::servos(
            DynamixelSpec {
                boot_operating_mode: boot_mode,
                boot_goal_pwm: Some(885),
                ..spec()
            },
            Faults::default(),
        );
        let mut drive = bench.open().expect("configured");
        assert_eq!(drive.models(), [1060, 1060], "XL430-W250");
        assert_eq!(drive.pwm_limits(), [885, 885]);
        assert!((drive.supply_v() - 12.0).abs() < 1e-9, "measured");
        drive.activate().expect("activated");
        drive.deactivate().expect("deactivated");
        let events = bench.finish();
        assert_eq!(
            first_output(&events),
            [0, 0],
            "boot mode {boot_mode}: torque on with Goal PWM 0: {events:?}"
        );
    }
}

#[test]
fn the_robot_moves_as_written_and_comes_back_as_odometry() {
    let bench = Bench::servos(spec(), Faults::default());
    let mut drive = bench.open().expect("configured");
    drive.activate().expect("activated");
    let start = drive.last().pose;
    let reading = drive_for(&mut drive, [6.0, 6.0], PERIOD, Duration::from_millis(400));
    assert!(reading.pose_estimated);
    assert!(reading.bus_time_ns > 0, "the bus time is measured");
    let travelled = reading.pose[0] - start[0];
    assert!(
        travelled > 0.002 && reading.pose[1].abs() < 0.2 * travelled,
        "forward along x with the left servo mounted the other way: {:?}",
        reading.pose
    );
    assert!(reading.velocity[0] > 0.0, "{:?}", reading.velocity);
    let quantum = 12.0 / 885.0;
    assert!(
        (reading.applied.voltage_v[0] - 6.0).abs() <= quantum,
        "{:?}",
        reading.applied
    );
    // Beyond the supply: clamped at PWM Limit, marked saturated.
    drive
        .write([30.0, -30.0], now_ns() + 50_000_000)
        .expect("written");
    let reading = drive
        .read(reading.tick + 1, now_ns() + 50_000_000)
        .expect("read");
    assert!(reading.applied.saturated);
    assert!((reading.applied.voltage_v[0] - 12.0).abs() < 1e-9);
    drive.deactivate().expect("deactivated");
    bench.finish();
}

#[test]
fn the_bus_watchdog_stops_the_servos_when_the_drive_falls_silent() {
    let bench = Bench::servos(spec(), Faults::default());
    let mut drive = bench.open().expect("configured");
    drive.activate().expect("activated");
    let tick = drive_for(&mut drive, [4.0, 4.0], PERIOD, Duration::from_millis(100)).tick;
    // The host stops talking (a crashed or stalled process): the servos stop on their own.
    std::thread::sleep(Duration::from_millis(250));
    let error = drive
        .read(tick + 1, now_ns() + 50_000_000)
        .expect_err("the servos stopped themselves");
    assert!(
        matches!(
            error,
            DriveError::Device {
                code: wmr_drive::device_code::BUS_WATCHDOG,
                ..
            }
        ) && error.to_string().contains("bus watchdog"),
        "{error}"
    );
    // A re-arm's recovery clears the watchdog's error: the servos drive again.
    drive
        .recover(now_ns() + 100_000_000)
        .expect("the watchdog's error cleared");
    let before = drive.last().pose;
    drive_for(&mut drive, [4.0, 4.0], PERIOD, Duration::from_millis(150));
    assert!(
        drive.last().pose[0] > before[0] + 0.0005,
        "moving again: {:?} from {before:?}",
        drive.last().pose
    );
    drive.deactivate().expect("deactivated");
    let events = bench.finish();
    let stops: Vec<(f64, f64, i16)> = events
        .iter()
        .filter_map(|e| match e {
            DeviceEvent::WatchdogStop {
                t_s,
                last_packet_s,
                output_before,
                ..
            } => Some((*t_s, *last_packet_s, *output_before)),
            _ => None,
        })
        .collect();
    assert_eq!(stops.len(), 2, "{events:?}");
    for (t_s, last_s, before) in stops {
        let after = t_s - last_s;
        // Its time (0.1 s), plus one device step.
        assert!(
            (0.1..=0.102).contains(&after),
            "stopped {after} s after the last packet"
        );
        assert_ne!(before, 0, "it was driving");
    }
}

#[test]
fn a_hardware_error_is_a_device_error_with_the_manuals_reason() {
    let bench = Bench::servos(
        DynamixelSpec {
            hardware_error: Some((0.3, 1, hardware_error::OVERHEATING)),
            ..spec()
        },
        Faults::default(),
    );
    let mut drive = bench.open().expect("configured");
    drive.activate().expect("activated");
    // Ticks until the error shows (at 0.3 s of device time).
    let error = drive_until_error(&mut drive, [1.0, 1.0], PERIOD);
    assert!(
        matches!(error, DriveError::Device { code: 0x04, .. }),
        "{error}"
    );
    assert!(
        error.to_string().contains("dynamixel id 7") && error.to_string().contains("overheating"),
        "{error}"
    );
    // Not from the computer: a re-arm's recovery fails with the same reason.
    let error = drive
        .recover(now_ns() + 100_000_000)
        .expect_err("only a reboot clears a hardware error");
    assert!(error.to_string().contains("overheating"), "{error}");
    bench.finish();
    // A servo that already has one is refused at configuration, with what to do.
    let bench = Bench::servos(
        DynamixelSpec {
            hardware_error: Some((0.0, 0, hardware_error::OVERLOAD)),
            ..spec()
        },
        Faults::default(),
    );
    std::thread::sleep(Duration::from_millis(20));
    let error = bench.open().expect_err("a servo in shutdown");
    let text = error.to_string();
    assert!(
        text.contains("id 3") && text.contains("overload") && text.contains("reboot"),
        "{text}"
    );
    bench.finish();
}

#[test]
fn a_silent_bus_ends_at_its_deadline_and_a_corrupt_status_is_refused() {
    let bench = Bench::servos(
        spec(),
        Faults {
            silent_after_s: Some(0.5),
            ..Faults::default()
        },
    );
    let mut drive = bench.open().expect("configured");
    std::thread::sleep(Duration::from_millis(600));
    let budget_ns = 2_000_000;
    let asked = now_ns();
    let error = drive.read(1, asked + budget_ns).expect_err("silent");
    let took_ns = now_ns() - asked;
    assert!(matches!(error, DriveError::Timeout { .. }), "{error}");
    assert!(
        (budget_ns..budget_ns + 5_000_000).contains(&took_ns),
        "returned {took_ns} ns after a {budget_ns} ns budget"
    );
    bench.finish();
    // The Sync Read cannot even be sent: the bus's fault, not a servo's.
    let error = drive.read(2, now_ns() + budget_ns).expect_err("gone");
    assert!(matches!(error, DriveError::PortClosed { .. }), "{error}");
    assert!(
        error
            .to_string()
            .contains("dynamixel bus (broadcast id 254)"),
        "{error}"
    );

    let bench = Bench::servos(
        spec(),
        Faults {
            corrupt_every: 1,
            ..Faults::default()
        },
    );
    let text = bench.open().expect_err("every status corrupt").to_string();
    assert!(text.contains("Ping") && text.contains("corrupt"), "{text}");
    bench.finish();
}
