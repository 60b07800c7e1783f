//! The DYNAMIXEL drive: two X-series servos (XL430-W250, XM430, XC430: as on a TurtleBot3) on
//! one Protocol 2.0 bus, in PWM control mode (Operating Mode 16), the right and the left wheel.
//! Framing from `wmr-dynamixel` (the e-Manual's packets, checked against its examples); the
//! port from [`crate::bus`] (deadlines in nanoseconds: see `docs/hardware.md` for why not the
//! `dynamixel2` crate's bus, whose reads wait in whole milliseconds).
//!
//! - **Configure** ([`DynamixelDrive::open`]), for each servo: Ping (the model number);
//!   Status Return Level 2 (every instruction answered, so every write below is confirmed);
//!   **Torque Enable 0** first (a servo a crashed host left driving stops); Bus Watchdog 0
//!   (clears an earlier run's watchdog error); Hardware Error Status read (an error refuses:
//!   it needs a reboot and a look); Operating Mode set to 16 if it is not (EEPROM: only with
//!   the torque off; a mode change resets Goal PWM to PWM Limit, so the zero comes after);
//!   Return Delay Time set to `return_delay_s` if it differs; PWM Limit read; the indirect
//!   addresses of the state block set and read back; **Goal PWM 0**; Bus Watchdog set to
//!   `bus_watchdog_s`. Then the state is read once (the odometry's origin). Nothing moves.
//! - **Activate**: Goal PWM 0 again (confirmed), then Torque Enable 1 for both.
//! - **Write**: the voltage becomes Goal PWM (`u / supply x 885`, clamped to the servo's PWM
//!   Limit), both servos in one Sync Write (unanswered, as the manual says).
//! - **Read**: one Sync Read of the state block through Indirect Data 1-14: Hardware Error
//!   Status (70), Bus Watchdog (98), Present PWM (124), Present Velocity (128), Present
//!   Position (132), Present Input Voltage (144). The pose is the odometry of the positions
//!   (exact arcs, point C), the wheel speeds are the servos' Present Velocity.
//! - **Faults**: a status with the alert bit (a hardware error: overload, overheating,
//!   electrical shock, input voltage, ...), a Bus Watchdog error, an instruction error or a
//!   supply under `min_supply_v` is a device error (the loop stops the robot at once); a
//!   missing, late or corrupt status is a timeout or a corrupt reply.
//! - **Deactivate**: Goal PWM 0 (Sync Write), then Torque Enable 0 for both, confirmed.
//! - **Recover** (a re-arm after a device error): a hardware error cannot be cleared from here
//!   (the re-arm is refused); a Bus Watchdog error is (Bus Watchdog 0, Goal PWM 0, Bus Watchdog
//!   again, Torque Enable 1).
//!
//! No allocation after `open`.

use std::path::PathBuf;

use wmr_dynamixel::xseries::{self, address as addr, operating_mode};
use wmr_dynamixel::{self as dxl, Packet};
use wmr_model::RobotParams;
use wmr_model::odometry::{EncoderGeometry, EncoderUnwrap, Odometry};
use wmr_plant::AppliedVoltage;

use crate::bus::{BusError, BusPort, OpenError, now_ns};
use crate::{DeviceName, Drive, DriveError, DriveKind, DriveReading, device_code};

/// `[drive.dynamixel]`: the two servos, their bus and their mounting.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DynamixelConfig {
    /// The serial port (`/dev/ttyUSB0` for a U2D2, or a udev name).
    pub port: PathBuf,
    /// Baud rate, as set in both servos' Baud Rate item: 9600, 57600 (the factory value),
    /// 115200, 1000000 (a TurtleBot3's), 2000000, 3000000, 4000000 or 4500000. Default 57600.
    #[serde(default = "DynamixelConfig::default_baud")]
    pub baud: u32,
    /// `[right, left]` servo ids, 0 to 252, different. Default `[1, 2]`.
    #[serde(default = "DynamixelConfig::default_ids")]
    pub ids: [u8; 2],
    /// `[right, left]`: +1 when the servo's positive direction (counter-clockwise seen from the
    /// horn: Goal PWM > 0, Present Position growing) drives that wheel forward, -1 when it is
    /// mounted the other way (a TurtleBot3's right wheel). Default `[1, 1]`.
    #[serde(default = "DynamixelConfig::default_direction")]
    pub direction: [i8; 2],
    /// Present Position counts per wheel revolution, > 0: 4096 with the wheel on the horn (the
    /// default), times the ratio of any gearing after it.
    #[serde(default = "DynamixelConfig::default_counts_per_wheel_rev")]
    pub counts_per_wheel_rev: f64,
    /// Supply voltage the PWM is scaled with, V: absent, each servo's Present Input Voltage
    /// (read every tick, their mean); given, that value.
    #[serde(default)]
    pub supply_v: Option<f64>,
    /// Below this input voltage (measured) the drive stops the robot, V. Default 6 (the
    /// servos' own Min Voltage Limit at the factory).
    #[serde(default = "DynamixelConfig::default_min_supply_v")]
    pub min_supply_v: f64,
    /// The servos' Bus Watchdog, s: with the torque on, a servo that hears no instruction for
    /// this long stops on its own. 0.02 to 2.54 in 0.02 s steps (the device's unit). Default 0.1.
    #[serde(default = "DynamixelConfig::default_bus_watchdog_s")]
    pub bus_watchdog_s: f64,
    /// The servos' Return Delay Time, s (written at configure when it differs): 0 to 0.000508 in
    /// 2 us steps. Default 0 (the factory's 0.0005 costs half a millisecond per status).
    #[serde(default)]
    pub return_delay_s: f64,
}

/// A bad `[drive.dynamixel]` value: the key, the value, what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("drive.dynamixel.{key} = {value} is not allowed: expected {allowed}")]
pub struct DynamixelConfigError {
    /// The key.
    pub key: &'static str,
    /// The value.
    pub value: f64,
    /// What is allowed.
    pub allowed: &'static str,
}

/// The state block every tick reads, `(address, bytes)`, in the order of Indirect Data 1-14.
pub const STATE_BLOCK: [(u16, u16); 6] = [
    (addr::HARDWARE_ERROR_STATUS, 1),
    (addr::BUS_WATCHDOG, 1),
    (addr::PRESENT_PWM, 2),
    (addr::PRESENT_VELOCITY, 4),
    (addr::PRESENT_POSITION, 4),
    (addr::PRESENT_INPUT_VOLTAGE, 2),
];

/// Bytes of the state block.
pub const STATE_BLOCK_LEN: usize = 14;

/// The state block's Indirect Address values (one per byte).
fn indirect_map() -> [u16; STATE_BLOCK_LEN] {
    let mut map = [0u16; STATE_BLOCK_LEN];
    let mut i = 0;
    for (address, size) in STATE_BLOCK {
        for byte in 0..size {
            map[i] = address + byte;
            i += 1;
        }
    }
    map
}

impl DynamixelConfig {
    fn default_baud() -> u32 {
        57_600
    }
    fn default_ids() -> [u8; 2] {
        [1, 2]
    }
    fn default_direction() -> [i8; 2] {
        [1, 1]
    }
    fn default_counts_per_wheel_rev() -> f64 {
        xseries::PULSES_PER_REV
    }
    fn default_min_supply_v() -> f64 {
        6.0
    }
    fn default_bus_watchdog_s() -> f64 {
        0.1
    }

    /// Checks every key.
    pub fn validate(&self) -> Result<(), DynamixelConfigError> {
        let bad = |key, value: f64, allowed| {
            Err(DynamixelConfigError {
                key,
                value,
                allowed,
            })
        };
        if !xseries::BAUD_RATES.contains(&self.baud) {
            return bad(
                "baud",
                f64::from(self.baud),
                "9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000 or 4500000",
            );
        }
        for id in self.ids {
            if id > dxl::MAX_ID {
                return bad("ids", f64::from(id), "[right, left], each 0 to 252");
            }
        }
        if self.ids[0] == self.ids[1] {
            return bad(
                "ids",
                f64::from(self.ids[0]),
                "two different ids [right, left]",
            );
        }
        for sign in self.direction {
            if sign != 1 && sign != -1 {
                return bad("direction", f64::from(sign), "[right, left], each 1 or -1");
            }
        }
        if !(self.counts_per_wheel_rev.is_finite() && self.counts_per_wheel_rev > 0.0) {
            return bad(
                "counts_per_wheel_rev",
                self.counts_per_wheel_rev,
                "a number of counts > 0",
            );
        }
        if let Some(supply) = self.supply_v
            && !(supply.is_finite() && (1.0..=30.0).contains(&supply))
        {
            return bad("supply_v", supply, "1 V to 30 V (absent: measured)");
        }
        if !(self.min_supply_v.is_finite() && (0.0..=30.0).contains(&self.min_supply_v)) {
            return bad("min_supply_v", self.min_supply_v, "0 V to 30 V");
        }
        let units = self.bus_watchdog_s / xseries::BUS_WATCHDOG_UNIT_S;
        if !(units.is_finite() && (1.0..=127.0).contains(&units.round()))
            || (units - units.round()).abs() > 1e-6
        {
            return bad(
                "bus_watchdog_s",
                self.bus_watchdog_s,
                "0.02 s to 2.54 s in steps of 0.02 s",
            );
        }
        let units = self.return_delay_s / xseries::RETURN_DELAY_UNIT_S;
        if !(units.is_finite() && (0.0..=254.0).contains(&units.round()))
            || (units - units.round()).abs() > 1e-6
        {
            return bad(
                "return_delay_s",
                self.return_delay_s,
                "0 s to 0.000508 s in steps of 0.000002 s",
            );
        }
        Ok(())
    }

    /// The packets of one tick, `(instruction bytes, status bytes)`: the Sync Write of Goal PWM
    /// (unanswered) and the Sync Read of the state block (a status per servo).
    pub fn packets_per_tick(&self) -> [(usize, usize); 2] {
        let sync_write = dxl::instruction_len(4 + 2 * 3);
        let sync_read = dxl::instruction_len(4 + 2);
        [
            (sync_write, 0),
            (sync_read, 2 * dxl::status_len(STATE_BLOCK_LEN)),
        ]
    }

    /// Bytes on the wire per tick (both directions; without byte stuffing, which adds a byte
    /// per `FF FF FD` in the data).
    pub fn bytes_per_tick(&self) -> usize {
        self.packets_per_tick().iter().map(|(o, b)| o + b).sum()
    }

    /// Bus time of one tick at the configured baud, with each status's Return Delay Time, s.
    pub fn bus_time_per_tick_s(&self) -> f64 {
        let byte_s = BusPort::byte_time_ns(self.baud) as f64 * 1e-9;
        self.bytes_per_tick() as f64 * byte_s + 2.0 * self.return_delay_s
    }

    fn bus_watchdog_units(&self) -> u8 {
        (self.bus_watchdog_s / xseries::BUS_WATCHDOG_UNIT_S)
            .round()
            .clamp(1.0, 127.0) as u8
    }

    fn return_delay_units(&self) -> u8 {
        (self.return_delay_s / xseries::RETURN_DELAY_UNIT_S)
            .round()
            .clamp(0.0, 254.0) as u8
    }
}

/// Why the DYNAMIXEL drive could not be configured.
#[derive(Debug, thiserror::Error)]
pub enum DynamixelOpenError {
    /// The configuration is wrong.
    #[error(transparent)]
    Config(#[from] DynamixelConfigError),
    /// The geometry (from `[robot]` and the counts) is wrong.
    #[error("the odometry's geometry: {0}")]
    Geometry(wmr_model::ParameterError),
    /// The port could not be opened.
    #[error(transparent)]
    Port(#[from] OpenError),
    /// A servo did not take a configuration step.
    #[error("configuring DYNAMIXEL id {id} on {port}: {step}: {error}{hint}")]
    Step {
        /// The port.
        port: String,
        /// The servo's id.
        id: u8,
        /// What was being done.
        step: &'static str,
        /// What went wrong.
        error: DriveError,
        /// What to check.
        hint: &'static str,
    },
    /// A servo reports a hardware error: it needs a look and a reboot, not a drive.
    #[error(
        "DYNAMIXEL id {id} reports a {reason} (Hardware Error Status {bits:#04x}): find the cause, then reboot the servo (power cycle, or the Reboot instruction from DYNAMIXEL Wizard)"
    )]
    HardwareError {
        /// The servo's id.
        id: u8,
        /// The manual's name of the error.
        reason: &'static str,
        /// The bits.
        bits: u8,
    },
    /// A value read back is not the one written.
    #[error("DYNAMIXEL id {id}: {item} reads {read} after {written} was written")]
    NotTaken {
        /// The servo's id.
        id: u8,
        /// The item.
        item: &'static str,
        /// Written.
        written: i64,
        /// Read back.
        read: i64,
    },
}

/// The deadline of a configuration step's exchange (not in the loop), ns.
const CONFIGURE_BUDGET_NS: u64 = 100_000_000;

/// Bytes of the largest status this drive reads (the state block, room for stuffing).
const STATUS_BUFFER: usize = 64;

/// Two DYNAMIXEL servos as a drive.
#[derive(Debug)]
pub struct DynamixelDrive {
    config: DynamixelConfig,
    port: BusPort,
    period_s: f64,
    unwrap: [EncoderUnwrap; 2],
    odometry: Odometry,
    /// Each servo's PWM Limit `[right, left]`.
    pwm_limit: [u16; 2],
    /// Each servo's Model Number `[right, left]`.
    model: [u16; 2],
    supply_v: f64,
    applied: AppliedVoltage,
    reading: DriveReading,
    bus_ns: u64,
}

/// What a Sync Read of the state block says of one servo.
#[derive(Debug, Clone, Copy, Default)]
struct ServoState {
    hardware_error: u8,
    bus_watchdog: u8,
    velocity: i32,
    position: i32,
    input_voltage_v: f64,
}

impl DynamixelDrive {
    /// Configures both servos (see the module) on their port; `start_tick` and `start_pose` are
    /// where the odometry starts (tick 0 at the scenario's initial pose, or a resumed state).
    /// Nothing moves.
    pub fn open(
        config: &DynamixelConfig,
        robot: &RobotParams,
        period_s: f64,
        start_tick: u64,
        start_pose: [f64; 3],
    ) -> Result<Self, DynamixelOpenError> {
        config.validate()?;
        let geometry = EncoderGeometry::of(robot, config.counts_per_wheel_rev, config.direction);
        let odometry =
            Odometry::new(geometry, start_pose, 1).map_err(DynamixelOpenError::Geometry)?;
        let port = BusPort::open(&config.port, config.baud)?;
        let mut drive = Self {
            config: config.clone(),
            port,
            period_s,
            unwrap: [EncoderUnwrap::default(); 2],
            odometry,
            pwm_limit: [xseries::PWM_FULL_SCALE; 2],
            model: [0; 2],
            supply_v: config.supply_v.unwrap_or(0.0),
            applied: AppliedVoltage::default(),
            reading: DriveReading {
                tick: start_tick,
                pose: start_pose,
                pose_estimated: true,
                ..DriveReading::default()
            },
            bus_ns: 0,
        };
        for wheel in 0..2 {
            drive.configure_servo(wheel)?;
        }
        let id = config.ids[0];
        drive
            .read_state(start_tick, now_ns() + CONFIGURE_BUDGET_NS)
            .map_err(|error| drive.step_error(id, "reading the state block (Sync Read)", error))?;
        Ok(drive)
    }

    fn step_error(&self, id: u8, step: &'static str, error: DriveError) -> DynamixelOpenError {
        let hint = match error {
            DriveError::Timeout { .. } => {
                " (is the servo powered, and are its id and baud rate the configured ones? DYNAMIXEL Wizard 2.0 scans for them)"
            }
            _ => "",
        };
        DynamixelOpenError::Step {
            port: self.config.port.display().to_string(),
            id,
            step,
            error,
            hint,
        }
    }

    /// The configuration of servo `wheel` (0 right, 1 left), in the module's order.
    fn configure_servo(&mut self, wheel: usize) -> Result<(), DynamixelOpenError> {
        let id = self.config.ids[wheel];
        let deadline = || now_ns() + CONFIGURE_BUDGET_NS;
        let step = |drive: &Self, step, error| drive.step_error(id, step, error);
        let mut params = [0u8; STATUS_BUFFER];
        let n = self
            .transfer(id, &Packet::ping(id), &mut params, deadline())
            .map_err(|e| step(self, "Ping", e))?;
        if n >= 2 {
            self.model[wheel] = u16::from_le_bytes([params[0], params[1]]);
        }
        // Status Return Level 2 by Sync Write (unanswered whatever the level), read back.
        let level_2 = self.sync_write_one(id, addr::STATUS_RETURN_LEVEL, [2u8])?;
        self.send(&level_2, deadline())
            .map_err(|e| step(self, "setting Status Return Level (68) to 2", e))?;
        let level = self
            .read_item(id, addr::STATUS_RETURN_LEVEL, 1, deadline())
            .map_err(|e| step(self, "reading Status Return Level (68)", e))?;
        if level != 2 {
            return Err(DynamixelOpenError::NotTaken {
                id,
                item: "Status Return Level (68)",
                written: 2,
                read: level,
            });
        }
        self.write_item(id, addr::TORQUE_ENABLE, &[0], deadline())
            .map_err(|e| step(self, "turning the torque off (Torque Enable 64 = 0)", e))?;
        self.write_item(id, addr::BUS_WATCHDOG, &[0], deadline())
            .map_err(|e| step(self, "clearing Bus Watchdog (98 = 0)", e))?;
        let bits = self
            .read_item(id, addr::HARDWARE_ERROR_STATUS, 1, deadline())
            .map_err(|e| step(self, "reading Hardware Error Status (70)", e))?
            as u8;
        if bits != 0 {
            return Err(DynamixelOpenError::HardwareError {
                id,
                reason: xseries::hardware_error::reason(bits),
                bits,
            });
        }
        let mode = self
            .read_item(id, addr::OPERATING_MODE, 1, deadline())
            .map_err(|e| step(self, "reading Operating Mode (11)", e))?;
        if mode != i64::from(operating_mode::PWM) {
            self.write_item(id, addr::OPERATING_MODE, &[operating_mode::PWM], deadline())
                .map_err(|e| step(self, "setting Operating Mode (11) to PWM (16)", e))?;
        }
        let delay = self.config.return_delay_units();
        let current = self
            .read_item(id, addr::RETURN_DELAY_TIME, 1, deadline())
            .map_err(|e| step(self, "reading Return Delay Time (9)", e))?;
        if current != i64::from(delay) {
            self.write_item(id, addr::RETURN_DELAY_TIME, &[delay], deadline())
                .map_err(|e| step(self, "setting Return Delay Time (9)", e))?;
        }
        let limit = self
            .read_item(id, addr::PWM_LIMIT, 2, deadline())
            .map_err(|e| step(self, "reading PWM Limit (36)", e))?;
        self.pwm_limit[wheel] = u16::try_from(limit)
            .unwrap_or(0)
            .min(xseries::PWM_FULL_SCALE);
        let mut map = [0u8; 2 * STATE_BLOCK_LEN];
        for (i, address) in indirect_map().iter().enumerate() {
            map[2 * i..2 * i + 2].copy_from_slice(&address.to_le_bytes());
        }
        self.write_item(id, addr::INDIRECT_ADDRESS_1, &map, deadline())
            .map_err(|e| step(self, "mapping the state block (Indirect Address 1-14)", e))?;
        let mut back = [0u8; STATUS_BUFFER];
        let n = self
            .transfer(
                id,
                &Packet::read(id, addr::INDIRECT_ADDRESS_1, map.len() as u16),
                &mut back,
                deadline(),
            )
            .map_err(|e| step(self, "reading the indirect addresses back", e))?;
        if back[..n] != map {
            return Err(DynamixelOpenError::NotTaken {
                id,
                item: "Indirect Address 1 (168)",
                written: i64::from(indirect_map()[0]),
                read: i64::from(u16::from_le_bytes([back[0], back[1]])),
            });
        }
        // Zero after the mode change (which resets Goal PWM to PWM Limit).
        self.write_item(id, addr::GOAL_PWM, &0i16.to_le_bytes(), deadline())
            .map_err(|e| step(self, "zeroing Goal PWM (100)", e))?;
        let units = self.config.bus_watchdog_units();
        self.write_item(id, addr::BUS_WATCHDOG, &[units], deadline())
            .map_err(|e| step(self, "setting Bus Watchdog (98)", e))?;
        let read = self
            .read_item(id, addr::BUS_WATCHDOG, 1, deadline())
            .map_err(|e| step(self, "reading Bus Watchdog (98) back", e))?;
        if read != i64::from(units) {
            return Err(DynamixelOpenError::NotTaken {
                id,
                item: "Bus Watchdog (98)",
                written: i64::from(units),
                read,
            });
        }
        Ok(())
    }

    fn device(&self, id: u8) -> DeviceName {
        DeviceName {
            kind: DriveKind::Dynamixel,
            address: id,
        }
    }

    fn fault(&self, id: u8, error: BusError, budget_ns: u64) -> DriveError {
        error.for_device(self.device(id), budget_ns)
    }

    fn corrupt(&self, id: u8, what: &'static str) -> DriveError {
        DriveError::Corrupt {
            device: self.device(id),
            what,
        }
    }

    /// A Sync Write of one servo's item (what configure uses where no status may come).
    fn sync_write_one<const N: usize>(
        &self,
        id: u8,
        address: u16,
        data: [u8; N],
    ) -> Result<Packet, DynamixelOpenError> {
        Packet::sync_write(address, &[(id, data)]).map_err(|_| DynamixelOpenError::NotTaken {
            id,
            item: "a Sync Write too long to build",
            written: 0,
            read: 0,
        })
    }

    /// Sends `packet` (no status expected), the time added to the tick's bus time.
    fn send(&mut self, packet: &Packet, deadline_ns: u64) -> Result<(), DriveError> {
        let started = now_ns();
        let result = self
            .port
            .discard_input()
            .and_then(|()| self.port.send(packet.as_bytes(), deadline_ns));
        self.bus_ns += now_ns().saturating_sub(started);
        // A Sync Write or Sync Read goes to the broadcast id: a failed send is the bus's, not
        // one servo's.
        result.map_err(|e| self.fault(dxl::BROADCAST_ID, e, deadline_ns.saturating_sub(started)))
    }

    /// Receives one status from `id` with `expected` parameters into `params` (the exchange
    /// began at `started`, ns); returns how many parameters came. The status's error field is
    /// checked.
    fn receive(
        &mut self,
        id: u8,
        expected: usize,
        params: &mut [u8],
        deadline_ns: u64,
        started: u64,
    ) -> Result<usize, DriveError> {
        let mut buffer = [0u8; dxl::MAX_PACKET];
        let first = dxl::status_len(expected).min(buffer.len());
        let budget = deadline_ns.saturating_sub(started);
        let result = self.port.receive(&mut buffer[..first], deadline_ns);
        result.map_err(|e| self.fault(id, e, budget))?;
        // Byte stuffing makes a status longer than expected: its length field says how much.
        let total = match dxl::packet_len(&buffer[..first]) {
            Some(Ok(total)) => total,
            Some(Err(_)) | None => return Err(self.corrupt(id, "header")),
        };
        if total > first {
            let result = self.port.receive(&mut buffer[first..total], deadline_ns);
            result.map_err(|e| self.fault(id, e, budget))?;
        }
        let status = match dxl::parse_status(&mut buffer[..total]) {
            Ok(status) => status,
            Err(dxl::FrameError::Crc { .. }) => return Err(self.corrupt(id, "CRC")),
            Err(_) => return Err(self.corrupt(id, "length")),
        };
        if status.id != id {
            return Err(self.corrupt(id, "id"));
        }
        if status.error_number() != 0 {
            return Err(DriveError::Device {
                device: self.device(id),
                reason: dxl::error::name(status.error_number()),
                code: device_code::STATUS_ERROR | u32::from(status.error_number()),
            });
        }
        let n = status.params.len().min(params.len());
        params[..n].copy_from_slice(&status.params[..n]);
        Ok(n)
    }

    /// Sends `packet` to `id` and receives its status; returns the number of parameters.
    fn transfer(
        &mut self,
        id: u8,
        packet: &Packet,
        params: &mut [u8],
        deadline_ns: u64,
    ) -> Result<usize, DriveError> {
        let expected = match packet.as_bytes().get(7) {
            Some(&dxl::instruction::PING) => 3,
            Some(&dxl::instruction::READ) => packet
                .as_bytes()
                .get(10..12)
                .map_or(0, |l| usize::from(u16::from_le_bytes([l[0], l[1]]))),
            _ => 0,
        };
        let started = now_ns();
        self.port
            .discard_input()
            .and_then(|()| self.port.send(packet.as_bytes(), deadline_ns))
            .map_err(|e| self.fault(id, e, deadline_ns.saturating_sub(started)))?;
        self.receive(id, expected, params, deadline_ns, started)
    }

    /// Reads a `size`-byte item of `id` (unsigned).
    fn read_item(
        &mut self,
        id: u8,
        address: u16,
        size: u16,
        deadline_ns: u64,
    ) -> Result<i64, DriveError> {
        let mut params = [0u8; 8];
        let n = self.transfer(
            id,
            &Packet::read(id, address, size),
            &mut params,
            deadline_ns,
        )?;
        if n != usize::from(size) {
            return Err(self.corrupt(id, "length"));
        }
        let mut raw = [0u8; 8];
        raw[..n].copy_from_slice(&params[..n]);
        Ok(i64::from_le_bytes(raw))
    }

    /// Writes `data` at `address` of `id`, confirmed by its status.
    fn write_item(
        &mut self,
        id: u8,
        address: u16,
        data: &[u8],
        deadline_ns: u64,
    ) -> Result<(), DriveError> {
        let packet = Packet::write(id, address, data).map_err(|_| self.corrupt(id, "length"))?;
        let mut params = [0u8; 4];
        self.transfer(id, &packet, &mut params, deadline_ns)
            .map(|_| ())
    }

    /// Both Goal PWMs `[right, left]` in one Sync Write.
    fn send_pwm(&mut self, pwm: [i16; 2], deadline_ns: u64) -> Result<(), DriveError> {
        let [right, left] = self.config.ids;
        let packet = Packet::sync_write(
            addr::GOAL_PWM,
            &[(right, pwm[0].to_le_bytes()), (left, pwm[1].to_le_bytes())],
        )
        .map_err(|_| self.corrupt(right, "length"))?;
        self.send(&packet, deadline_ns)
    }

    /// Reads the state block of both servos and updates the reading for `tick`.
    fn read_state(&mut self, tick: u64, deadline_ns: u64) -> Result<(), DriveError> {
        let ids = self.config.ids;
        let packet = Packet::sync_read(addr::INDIRECT_DATA_1, STATE_BLOCK_LEN as u16, &ids)
            .map_err(|_| self.corrupt(ids[0], "length"))?;
        let started = now_ns();
        self.port
            .discard_input()
            .and_then(|()| self.port.send(packet.as_bytes(), deadline_ns))
            .map_err(|e| self.fault(dxl::BROADCAST_ID, e, deadline_ns.saturating_sub(started)))?;
        let mut states = [ServoState::default(); 2];
        for wheel in 0..2 {
            let mut block = [0u8; STATE_BLOCK_LEN];
            let now = now_ns();
            let n = self.receive(ids[wheel], STATE_BLOCK_LEN, &mut block, deadline_ns, now)?;
            if n != STATE_BLOCK_LEN {
                return Err(self.corrupt(ids[wheel], "length"));
            }
            states[wheel] = ServoState {
                hardware_error: block[0],
                bus_watchdog: block[1],
                velocity: i32::from_le_bytes([block[4], block[5], block[6], block[7]]),
                position: i32::from_le_bytes([block[8], block[9], block[10], block[11]]),
                input_voltage_v: f64::from(u16::from_le_bytes([block[12], block[13]]))
                    * xseries::VOLTAGE_UNIT_V,
            };
        }
        self.bus_ns += now_ns().saturating_sub(started);
        for (wheel, state) in states.iter().enumerate() {
            let device = self.device(ids[wheel]);
            if state.hardware_error != 0 {
                return Err(DriveError::Device {
                    device,
                    reason: xseries::hardware_error::reason(state.hardware_error),
                    code: u32::from(state.hardware_error),
                });
            }
            if state.bus_watchdog == 0xFF {
                return Err(DriveError::Device {
                    device,
                    reason: "bus watchdog error: the servo stopped itself (no instruction within drive.dynamixel.bus_watchdog_s)",
                    code: device_code::BUS_WATCHDOG,
                });
            }
        }
        if self.config.supply_v.is_none() {
            self.supply_v = 0.5 * (states[0].input_voltage_v + states[1].input_voltage_v);
            if self.supply_v < self.config.min_supply_v {
                return Err(DriveError::Device {
                    device: self.device(ids[0]),
                    reason: "input voltage below drive.dynamixel.min_supply_v",
                    code: device_code::LOW_SUPPLY | ((self.supply_v * 10.0) as u32).min(0x3FF),
                });
            }
        }
        let continuous = [
            self.unwrap[0].update(states[0].position as u32),
            self.unwrap[1].update(states[1].position as u32),
        ];
        let dt_s = tick.saturating_sub(self.reading.tick) as f64 * self.period_s;
        let estimate = self.odometry.update(continuous, dt_s);
        let wheel_speed_rad_s = [0, 1].map(|w| {
            xseries::velocity_rad_s(states[w].velocity)
                * f64::from(self.config.direction[w])
                * xseries::PULSES_PER_REV
                / self.config.counts_per_wheel_rev
        });
        let velocity = self.odometry.geometry().body_velocity(wheel_speed_rad_s);
        self.reading = DriveReading {
            tick,
            pose: estimate.pose,
            velocity,
            wheel_speed_rad_s,
            applied: self.applied,
            pose_estimated: true,
            bus_time_ns: self.bus_ns,
        };
        Ok(())
    }

    /// The configuration.
    pub fn config(&self) -> &DynamixelConfig {
        &self.config
    }

    /// The supply the PWM is scaled with now, V.
    pub fn supply_v(&self) -> f64 {
        self.supply_v
    }

    /// Each servo's Model Number `[right, left]` (1060: XL430-W250).
    pub fn models(&self) -> [u16; 2] {
        self.model
    }

    /// Each servo's PWM Limit `[right, left]`.
    pub fn pwm_limits(&self) -> [u16; 2] {
        self.pwm_limit
    }
}

impl Drive for DynamixelDrive {
    fn kind(&self) -> DriveKind {
        DriveKind::Dynamixel
    }

    fn last(&self) -> &DriveReading {
        &self.reading
    }

    fn activate(&mut self) -> Result<(), DriveError> {
        self.bus_ns = 0;
        self.applied = AppliedVoltage::default();
        let deadline = now_ns() + CONFIGURE_BUDGET_NS;
        for id in self.config.ids {
            self.write_item(id, addr::GOAL_PWM, &0i16.to_le_bytes(), deadline)?;
        }
        for id in self.config.ids {
            self.write_item(id, addr::TORQUE_ENABLE, &[1], deadline)?;
        }
        Ok(())
    }

    fn write(&mut self, request_v: [f64; 2], deadline_ns: u64) -> Result<(), DriveError> {
        self.bus_ns = 0;
        let supply = self.supply_v;
        let mut applied = AppliedVoltage::default();
        let mut pwm = [0i16; 2];
        for wheel in 0..2 {
            let request = request_v[wheel];
            let limit = self.pwm_limit[wheel];
            let limit_v = xseries::voltage_of_pwm(limit as i16, supply);
            if !request.is_finite() {
                applied.rejected_non_finite = true;
            } else if request.abs() > limit_v {
                applied.saturated = true;
            }
            let sign = f64::from(self.config.direction[wheel]);
            let wheel_pwm = xseries::goal_pwm_for(request, supply, limit);
            pwm[wheel] = (f64::from(wheel_pwm) * sign) as i16;
            applied.voltage_v[wheel] = xseries::voltage_of_pwm(wheel_pwm, supply);
        }
        self.send_pwm(pwm, deadline_ns)?;
        self.applied = applied;
        Ok(())
    }

    fn read(&mut self, tick: u64, deadline_ns: u64) -> Result<DriveReading, DriveError> {
        self.read_state(tick, deadline_ns)?;
        Ok(self.reading)
    }

    fn deactivate(&mut self) -> Result<(), DriveError> {
        self.applied = AppliedVoltage::default();
        let deadline = now_ns() + CONFIGURE_BUDGET_NS;
        self.send_pwm([0, 0], deadline)?;
        for id in self.config.ids {
            self.write_item(id, addr::TORQUE_ENABLE, &[0], deadline)?;
        }
        Ok(())
    }

    /// For each servo: a hardware error fails (only a reboot clears it); otherwise Bus Watchdog
    /// 0 (which clears its error and makes the goals writable again), Goal PWM 0, Bus Watchdog
    /// set again, Torque Enable 1. About ten exchanges: the tick of the re-arm overruns.
    fn recover(&mut self, deadline_ns: u64) -> Result<(), DriveError> {
        self.applied = AppliedVoltage::default();
        for id in self.config.ids {
            let bits = self.read_item(id, addr::HARDWARE_ERROR_STATUS, 1, deadline_ns)? as u8;
            if bits != 0 {
                return Err(DriveError::Device {
                    device: self.device(id),
                    reason: xseries::hardware_error::reason(bits),
                    code: u32::from(bits),
                });
            }
        }
        let units = self.config.bus_watchdog_units();
        for id in self.config.ids {
            self.write_item(id, addr::BUS_WATCHDOG, &[0], deadline_ns)?;
            self.write_item(id, addr::GOAL_PWM, &0i16.to_le_bytes(), deadline_ns)?;
            self.write_item(id, addr::BUS_WATCHDOG, &[units], deadline_ns)?;
        }
        for id in self.config.ids {
            self.write_item(id, addr::TORQUE_ENABLE, &[1], deadline_ns)?;
        }
        Ok(())
    }
}
