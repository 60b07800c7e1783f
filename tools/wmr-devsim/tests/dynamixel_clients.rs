//! The emulated DYNAMIXEL servos against clients that are not this project's: ROBOTIS's own
//! DYNAMIXEL SDK (Python, from PyPI: `pip install dynamixel-sdk`, which `.ci/run` installs) and
//! the `dynamixel2` crate. Each finds the servos, reads their control table, changes the mode
//! (and sees Goal PWM reset to PWM Limit, as the manual says), drives them with Sync Write and
//! reads them back with Sync Read.

use std::time::Duration;

use dynamixel2::instructions::SyncWriteData;
use wmr_devsim::Faults;
use wmr_devsim::dynamixel::{DynamixelDevice, DynamixelSpec};
use wmr_devsim::pty::PtyDevice;
use wmr_dynamixel::xseries::{address as addr, operating_mode};

/// Servos as they leave the factory: position mode, ids 1 and 2.
fn factory_servos() -> PtyDevice {
    let spec = DynamixelSpec {
        boot_operating_mode: operating_mode::POSITION,
        ..DynamixelSpec::default()
    };
    PtyDevice::start(DynamixelDevice::on_table_i(spec, Faults::default()).expect("Table I"))
        .expect("a pty")
}

#[test]
fn robotis_dynamixel_sdk_drives_the_emulated_servos() {
    let device = factory_servos();
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/clients/dynamixel_sdk_client.py"
    );
    let output = std::process::Command::new("python3")
        .arg(script)
        .arg(device.port())
        .args(["1", "2"])
        .output()
        .expect("python3 runs");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.success(),
        "the SDK client failed ({}): {stderr}",
        output.status
    );
    let seen: serde_json::Value =
        serde_json::from_slice(&output.stdout).expect("the client's JSON");
    for id in [1, 2] {
        assert_eq!(seen[format!("model_{id}")], 1060, "XL430-W250: {seen}");
        assert_eq!(seen[format!("pwm_limit_{id}")], 885, "{seen}");
        assert_eq!(seen[format!("goal_after_mode_change_{id}")], 885, "{seen}");
        assert!(
            seen[format!("velocity_{id}")].as_i64().expect("velocity") > 0,
            "{seen}"
        );
        assert!(
            seen[format!("position_{id}")].as_i64().expect("position") > 0,
            "{seen}"
        );
    }
    assert_eq!(seen["input_voltage"], 120, "12.0 V in 0.1 V: {seen}");
    let refused = seen["out_of_range"].as_str().expect("the SDK's words");
    assert!(
        refused.contains("RxPacketError"),
        "Goal PWM 1000 > PWM Limit: {refused}"
    );
    device.finish();
}

#[test]
fn the_dynamixel2_crate_drives_the_emulated_servos() {
    let device = factory_servos();
    let mut bus = dynamixel2::Bus::open(device.port(), 57_600).expect("the bus");
    let ping = bus.ping(2).expect("ping");
    assert_eq!((ping.motor_id, ping.data.model), (2, 1060));
    let found = bus.scan().expect("broadcast ping");
    assert_eq!(found.iter().filter(|r| r.is_ok()).count(), 2, "{found:?}");
    for id in [1, 2] {
        bus.write_u8(id, addr::OPERATING_MODE, operating_mode::PWM)
            .expect("PWM mode");
        let goal = bus.read_u16(id, addr::GOAL_PWM).expect("Goal PWM");
        assert_eq!(goal.data, 885, "reset to PWM Limit by the mode change");
        bus.write_u16(id, addr::GOAL_PWM, 0).expect("zero");
        bus.write_u8(id, addr::TORQUE_ENABLE, 1).expect("torque on");
    }
    let error = bus
        .write_u8(1, addr::OPERATING_MODE, operating_mode::POSITION)
        .expect_err("EEPROM while the torque is on");
    assert!(
        format!("{error:?}").contains("error_number: 7"),
        "access error: {error:?}"
    );
    bus.sync_write_u16(
        addr::GOAL_PWM,
        [
            SyncWriteData {
                motor_id: 1,
                data: 400u16,
            },
            SyncWriteData {
                motor_id: 2,
                data: 400u16,
            },
        ],
    )
    .expect("sync write");
    std::thread::sleep(Duration::from_millis(300));
    let positions = bus
        .sync_read_u32(&[1, 2], addr::PRESENT_POSITION)
        .expect("sync read");
    assert_eq!(positions.len(), 2);
    for (response, id) in positions.iter().zip([1, 2]) {
        assert_eq!(response.motor_id, id);
        assert!((response.data as i32) > 0, "turned forward: {response:?}");
    }
    device.finish();
}
