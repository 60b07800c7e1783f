//! The RoboClaw drive: one Basicmicro RoboClaw in packet serial mode, its two channels driving
//! the right and the left wheel's brushed DC motor (the paper's motor model), each with a
//! quadrature encoder. Framing from `wmr-roboclaw`; the port from [`crate::bus`].
//!
//! - **Configure** ([`RoboClawDrive::open`]): the port opened and locked; both duties set to 0
//!   (command 34) before anything else, whatever the RoboClaw was doing; the serial timeout set
//!   (command 14) and read back (15), so that the RoboClaw stops both motors on its own when
//!   commands stop coming; the battery read (24) when the supply is measured; the encoders read
//!   once (their counts at the start are the odometry's origin).
//! - **Activate**: duties 0 again (nothing to enable: a RoboClaw drives whatever duty it holds).
//! - **Write**: the voltage becomes signed duty (`u / supply x 32767`, clamped to +-100 %),
//!   command 34 for both channels at once, acknowledged.
//! - **Read**: encoder counts (16, 17: unwrapped across the 32-bit register's wrap) and speeds
//!   (18, 19), the battery (24) when measured, the status (90) when `status_bits` says its
//!   size (its error bits are a device error). The pose is the odometry of the counts (exact
//!   arc integration, point C `d` ahead of the axle); the wheel speeds are the RoboClaw's own
//!   speed readings (counts per second), the body velocities follow from them.
//! - **Deactivate**: duties 0.
//!
//! Every reply's CRC is checked; a reply missing or incomplete at the tick's deadline is a
//! timeout, a closed port is [`DriveError::PortClosed`]. No allocation after `open`.

use std::path::PathBuf;

use wmr_model::RobotParams;
use wmr_model::odometry::{EncoderGeometry, EncoderUnwrap, Odometry};
use wmr_plant::AppliedVoltage;
use wmr_roboclaw as rc;

use crate::bus::{BusError, BusPort, OpenError, now_ns};
use crate::{DeviceName, Drive, DriveError, DriveKind, DriveReading};

/// A RoboClaw channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Channel {
    /// Motor 1 (M1) and encoder 1.
    #[default]
    M1,
    /// Motor 2 (M2) and encoder 2.
    M2,
}

/// `[drive.roboclaw]`: the RoboClaw, its port and its wiring.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoboClawConfig {
    /// The serial port (`/dev/ttyACM0` for USB, `/dev/ttyS0` or a udev name for TTL serial).
    pub port: PathBuf,
    /// Baud rate, as set on the RoboClaw (packet serial: 2400 to 460800). Default 115200. Over
    /// USB the RoboClaw ignores it, but the bus time check uses it.
    #[serde(default = "RoboClawConfig::default_baud")]
    pub baud: u32,
    /// Packet serial address, 128 (0x80) to 135 (0x87). Default 128.
    #[serde(default = "RoboClawConfig::default_address")]
    pub address: u8,
    /// Encoder counts per wheel revolution (quadrature counts, after the gearbox), > 0.
    pub counts_per_wheel_rev: f64,
    /// The channel of the right wheel (`m1` or `m2`; the left is the other). Default `m1`.
    #[serde(default)]
    pub right_channel: Channel,
    /// `[right, left]`: +1 when a positive duty drives that wheel forward, -1 when the motor is
    /// wired the other way. Default `[1, 1]`.
    #[serde(default = "RoboClawConfig::default_direction")]
    pub motor_direction: [i8; 2],
    /// `[right, left]`: +1 when that wheel's count grows as it drives forward, -1 when it falls.
    /// Default `[1, 1]`.
    #[serde(default = "RoboClawConfig::default_direction")]
    pub encoder_direction: [i8; 2],
    /// Supply voltage the duty is scaled with, V: absent, the main battery is read every tick
    /// (command 24); given, that value (no read: less bus time).
    #[serde(default)]
    pub supply_v: Option<f64>,
    /// Below this main battery voltage (measured) the drive stops the robot, V. Default 6.
    #[serde(default = "RoboClawConfig::default_min_supply_v")]
    pub min_supply_v: f64,
    /// The RoboClaw's serial timeout, s: both motors stop when no valid packet came for this
    /// long. 0.1 to 25.5 in 0.1 s steps (the device's unit). Default 0.1.
    #[serde(default = "RoboClawConfig::default_serial_timeout_s")]
    pub serial_timeout_s: f64,
    /// The RoboClaw's turnaround per request (last request byte to first reply byte), s, for the
    /// bus time check: 0 to 0.01. Default 0.0002 (measure it: `docs/hardware.md`).
    #[serde(default = "RoboClawConfig::default_response_time_s")]
    pub response_time_s: f64,
    /// Read Status (command 90) every tick, and stop the robot on its error bits: 0 (the
    /// default: not read), 16 (the older firmware's 16-bit word) or 32 (the newer firmware's
    /// 32-bit word): the manual has the two tables; see `docs/hardware.md`.
    #[serde(default)]
    pub status_bits: u8,
}

/// A bad `[drive.roboclaw]` value: the key, the value, what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("drive.roboclaw.{key} = {value} is not allowed: expected {allowed}")]
pub struct RoboClawConfigError {
    /// The key.
    pub key: &'static str,
    /// The value.
    pub value: f64,
    /// What is allowed.
    pub allowed: &'static str,
}

impl RoboClawConfig {
    fn default_baud() -> u32 {
        115_200
    }
    fn default_address() -> u8 {
        0x80
    }
    fn default_direction() -> [i8; 2] {
        [1, 1]
    }
    fn default_min_supply_v() -> f64 {
        6.0
    }
    fn default_serial_timeout_s() -> f64 {
        0.1
    }
    fn default_response_time_s() -> f64 {
        0.0002
    }

    /// Checks every key.
    pub fn validate(&self) -> Result<(), RoboClawConfigError> {
        let bad = |key, value: f64, allowed| {
            Err(RoboClawConfigError {
                key,
                value,
                allowed,
            })
        };
        if !(2400..=460_800).contains(&self.baud) {
            return bad("baud", f64::from(self.baud), "2400 to 460800");
        }
        if !rc::ADDRESSES.contains(&self.address) {
            return bad(
                "address",
                f64::from(self.address),
                "128 (0x80) to 135 (0x87)",
            );
        }
        if !(self.counts_per_wheel_rev.is_finite() && self.counts_per_wheel_rev > 0.0) {
            return bad(
                "counts_per_wheel_rev",
                self.counts_per_wheel_rev,
                "a number of counts > 0",
            );
        }
        for (key, [right, left]) in [
            ("motor_direction", self.motor_direction),
            ("encoder_direction", self.encoder_direction),
        ] {
            for sign in [right, left] {
                if sign != 1 && sign != -1 {
                    return bad(key, f64::from(sign), "[right, left], each 1 or -1");
                }
            }
        }
        if let Some(supply) = self.supply_v
            && !(supply.is_finite() && (1.0..=60.0).contains(&supply))
        {
            return bad("supply_v", supply, "1 V to 60 V (absent: measured)");
        }
        if !(self.min_supply_v.is_finite() && (0.0..=60.0).contains(&self.min_supply_v)) {
            return bad("min_supply_v", self.min_supply_v, "0 V to 60 V");
        }
        let tenths = self.serial_timeout_s * 10.0;
        if !(tenths.is_finite() && (1.0..=255.0).contains(&tenths))
            || (tenths - tenths.round()).abs() > 1e-9
        {
            return bad(
                "serial_timeout_s",
                self.serial_timeout_s,
                "0.1 s to 25.5 s in steps of 0.1 s",
            );
        }
        if !(self.response_time_s.is_finite() && (0.0..=0.01).contains(&self.response_time_s)) {
            return bad("response_time_s", self.response_time_s, "0 s to 0.01 s");
        }
        if ![0, 16, 32].contains(&self.status_bits) {
            return bad(
                "status_bits",
                f64::from(self.status_bits),
                "0 (not read), 16 or 32",
            );
        }
        Ok(())
    }

    /// The requests of one tick, `(request bytes, reply bytes)`: the duty write, the four encoder
    /// reads, and the battery read when the supply is measured.
    pub fn requests_per_tick(&self) -> impl Iterator<Item = (usize, usize)> {
        let reply = |command| rc::reply_len(command).unwrap_or(0);
        let duty = rc::Request::drive_duty(self.address, [0, 0])
            .as_bytes()
            .len();
        let reads = [
            rc::command::READ_ENCODER_M1,
            rc::command::READ_ENCODER_M2,
            rc::command::READ_SPEED_M1,
            rc::command::READ_SPEED_M2,
        ];
        let battery = self
            .supply_v
            .is_none()
            .then_some(rc::command::READ_MAIN_BATTERY);
        let status = (self.status_bits != 0).then_some((2, usize::from(self.status_bits) / 8 + 2));
        core::iter::once((duty, reply(rc::command::DRIVE_DUTY_M1_M2)))
            .chain(
                reads
                    .into_iter()
                    .chain(battery)
                    .map(move |command| (2, reply(command))),
            )
            .chain(status)
    }

    /// Bus time of one tick at the configured baud, with the device's turnaround per request, s.
    pub fn bus_time_per_tick_s(&self) -> f64 {
        let byte_s = BusPort::byte_time_ns(self.baud) as f64 * 1e-9;
        self.requests_per_tick()
            .map(|(out, back)| (out + back) as f64 * byte_s + self.response_time_s)
            .sum()
    }

    /// Bytes on the wire per tick (both directions).
    pub fn bytes_per_tick(&self) -> usize {
        self.requests_per_tick().map(|(out, back)| out + back).sum()
    }

    /// The serial timeout in the device's unit (100 ms).
    fn serial_timeout_tenths(&self) -> u8 {
        (self.serial_timeout_s * 10.0).round().clamp(1.0, 255.0) as u8
    }
}

/// Why the RoboClaw drive could not be configured.
#[derive(Debug, thiserror::Error)]
pub enum RoboClawOpenError {
    /// The configuration is wrong.
    #[error(transparent)]
    Config(#[from] RoboClawConfigError),
    /// The geometry (from `[robot]` and the encoder counts) is wrong.
    #[error("the odometry's geometry: {0}")]
    Geometry(wmr_model::ParameterError),
    /// The port could not be opened.
    #[error(transparent)]
    Port(#[from] OpenError),
    /// The RoboClaw did not take a configuration step.
    #[error("configuring the RoboClaw at {address:#04x} on {port}: {step}: {error}")]
    Step {
        /// The port.
        port: String,
        /// Its address.
        address: u8,
        /// What was being done.
        step: &'static str,
        /// What went wrong.
        error: DriveError,
    },
    /// The serial timeout read back is not the one written.
    #[error(
        "the RoboClaw at {address:#04x} reports a serial timeout of {read} x 100 ms after {written} x 100 ms was set"
    )]
    TimeoutNotTaken {
        /// Its address.
        address: u8,
        /// Written.
        written: u8,
        /// Read back.
        read: u8,
    },
}

/// The deadline of a configuration step's exchange (not in the loop), ns.
const CONFIGURE_BUDGET_NS: u64 = 100_000_000;

/// A RoboClaw as a drive.
#[derive(Debug)]
pub struct RoboClawDrive {
    config: RoboClawConfig,
    port: BusPort,
    device: DeviceName,
    period_s: f64,
    unwrap: [EncoderUnwrap; 2],
    odometry: Odometry,
    supply_v: f64,
    /// The duty of the last write `[right, left]` and what it applies.
    applied: AppliedVoltage,
    reading: DriveReading,
    /// Bus time of this tick so far, ns.
    bus_ns: u64,
}

impl RoboClawDrive {
    /// Configures the RoboClaw (see the module): opens the port, zeroes both duties, sets the
    /// serial timeout and checks it, reads the battery and the encoders. `start` is the tick and
    /// the pose of point C the odometry starts from (tick 0 at the scenario's initial pose, or a
    /// resumed state). Nothing moves.
    pub fn open(
        config: &RoboClawConfig,
        robot: &RobotParams,
        period_s: f64,
        start_tick: u64,
        start_pose: [f64; 3],
    ) -> Result<Self, RoboClawOpenError> {
        config.validate()?;
        let geometry =
            EncoderGeometry::of(robot, config.counts_per_wheel_rev, config.encoder_direction);
        let odometry =
            Odometry::new(geometry, start_pose, 1).map_err(RoboClawOpenError::Geometry)?;
        let port = BusPort::open(&config.port, config.baud)?;
        let device = DeviceName {
            kind: DriveKind::RoboClaw,
            address: config.address,
        };
        let mut drive = Self {
            config: config.clone(),
            port,
            device,
            period_s,
            unwrap: [EncoderUnwrap::default(); 2],
            odometry,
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
        let step = |drive: &Self, step, error| RoboClawOpenError::Step {
            port: drive.config.port.display().to_string(),
            address: drive.config.address,
            step,
            error,
        };
        let deadline = || now_ns() + CONFIGURE_BUDGET_NS;
        // Zero first: a RoboClaw keeps the duty it was last given (a crashed driver's).
        drive
            .send_duty([0, 0], deadline())
            .map_err(|e| step(&drive, "zeroing both duties (command 34)", e))?;
        let tenths = config.serial_timeout_tenths();
        let request = rc::Request::set_serial_timeout(config.address, tenths);
        drive
            .write_command(rc::command::SET_SERIAL_TIMEOUT, &request, deadline())
            .map_err(|e| step(&drive, "setting the serial timeout (command 14)", e))?;
        let [read] = drive
            .read_command::<1>(rc::command::READ_SERIAL_TIMEOUT, deadline())
            .map_err(|e| step(&drive, "reading the serial timeout back (command 15)", e))?;
        if read != tenths {
            return Err(RoboClawOpenError::TimeoutNotTaken {
                address: config.address,
                written: tenths,
                read,
            });
        }
        drive
            .read_state(start_tick, deadline())
            .map_err(|e| step(&drive, "reading the encoders and the battery", e))?;
        Ok(drive)
    }

    /// The channel index (`0` M1, `1` M2) of `[right, left]`.
    fn channels(&self) -> [usize; 2] {
        match self.config.right_channel {
            Channel::M1 => [0, 1],
            Channel::M2 => [1, 0],
        }
    }

    /// The drive's error for a failed exchange that had `budget_ns` to complete.
    fn fault(&self, error: BusError, budget_ns: u64) -> DriveError {
        error.for_device(self.device, budget_ns)
    }

    fn corrupt(&self, error: rc::ReplyError) -> DriveError {
        DriveError::Corrupt {
            device: self.device,
            what: match error {
                rc::ReplyError::Short { .. } => "length",
                rc::ReplyError::Crc { .. } => "CRC",
                rc::ReplyError::NotAcknowledged { .. } => "acknowledgement",
            },
        }
    }

    /// One exchange, its time added to the tick's bus time.
    fn exchange(
        &mut self,
        request: &[u8],
        reply: &mut [u8],
        deadline_ns: u64,
    ) -> Result<(), DriveError> {
        let started = now_ns();
        let result = self.port.exchange(request, reply, deadline_ns);
        self.bus_ns += now_ns().saturating_sub(started);
        result.map_err(|e| self.fault(e, deadline_ns.saturating_sub(started)))
    }

    /// A write command, acknowledged.
    fn write_command(
        &mut self,
        command: u8,
        request: &rc::Request,
        deadline_ns: u64,
    ) -> Result<(), DriveError> {
        let mut ack = [0u8; 1];
        self.exchange(request.as_bytes(), &mut ack, deadline_ns)?;
        rc::check_ack(command, &ack).map_err(|e| self.corrupt(e))
    }

    /// A read command's `N` data bytes, CRC checked.
    fn read_command<const N: usize>(
        &mut self,
        command: u8,
        deadline_ns: u64,
    ) -> Result<[u8; N], DriveError> {
        let mut reply = [0u8; 16];
        let len = N + 2;
        let request = rc::Request::read(self.config.address, command);
        self.exchange(request.as_bytes(), &mut reply[..len], deadline_ns)?;
        rc::read_reply::<N>(self.config.address, command, &reply[..len])
            .map_err(|e| self.corrupt(e))
    }

    /// Both duties, `[M1, M2]`.
    fn send_duty(&mut self, duty: [i16; 2], deadline_ns: u64) -> Result<(), DriveError> {
        let request = rc::Request::drive_duty(self.config.address, duty);
        self.write_command(rc::command::DRIVE_DUTY_M1_M2, &request, deadline_ns)
    }

    /// Reads the encoders (and the battery) and updates the reading for `tick`.
    fn read_state(&mut self, tick: u64, deadline_ns: u64) -> Result<(), DriveError> {
        let mut counts = [0u32; 2];
        let mut speeds = [0i32; 2];
        for (i, (count_cmd, speed_cmd)) in [
            (rc::command::READ_ENCODER_M1, rc::command::READ_SPEED_M1),
            (rc::command::READ_ENCODER_M2, rc::command::READ_SPEED_M2),
        ]
        .into_iter()
        .enumerate()
        {
            let data = self.read_command::<5>(count_cmd, deadline_ns)?;
            counts[i] = u32::from_be_bytes([data[0], data[1], data[2], data[3]]);
            let data = self.read_command::<5>(speed_cmd, deadline_ns)?;
            speeds[i] = i32::from_be_bytes([data[0], data[1], data[2], data[3]]);
        }
        if self.config.supply_v.is_none() {
            let data = self.read_command::<2>(rc::command::READ_MAIN_BATTERY, deadline_ns)?;
            self.supply_v = f64::from(u16::from_be_bytes(data)) / 10.0;
            if self.supply_v < self.config.min_supply_v {
                return Err(DriveError::Device {
                    device: self.device,
                    reason: "main battery below drive.roboclaw.min_supply_v",
                    code: (self.supply_v * 10.0) as u32,
                });
            }
        }
        let status_word = match self.config.status_bits {
            16 => u32::from(u16::from_be_bytes(
                self.read_command::<2>(rc::command::READ_STATUS, deadline_ns)?,
            )),
            32 => {
                u32::from_be_bytes(self.read_command::<4>(rc::command::READ_STATUS, deadline_ns)?)
            }
            _ => 0,
        };
        let errors = rc::status::errors(self.config.status_bits, status_word);
        if errors != 0 {
            return Err(DriveError::Device {
                device: self.device,
                reason: rc::status::reason(self.config.status_bits, errors),
                code: crate::device_code::roboclaw_status(self.config.status_bits, errors),
            });
        }
        let [right, left] = self.channels();
        let wheel_counts = [right, left].map(|channel| counts[channel]);
        let continuous = [
            self.unwrap[0].update(wheel_counts[0]),
            self.unwrap[1].update(wheel_counts[1]),
        ];
        let dt_s = tick.saturating_sub(self.reading.tick) as f64 * self.period_s;
        let estimate = self.odometry.update(continuous, dt_s);
        let rad_per_count = core::f64::consts::TAU / self.config.counts_per_wheel_rev;
        let wheel_speed_rad_s = [0, 1].map(|i| {
            let channel = [right, left][i];
            f64::from(speeds[channel]) * rad_per_count * f64::from(self.config.encoder_direction[i])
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
    pub fn config(&self) -> &RoboClawConfig {
        &self.config
    }

    /// The supply the duty is scaled with now, V.
    pub fn supply_v(&self) -> f64 {
        self.supply_v
    }
}

impl Drive for RoboClawDrive {
    fn kind(&self) -> DriveKind {
        DriveKind::RoboClaw
    }

    fn last(&self) -> &DriveReading {
        &self.reading
    }

    fn activate(&mut self) -> Result<(), DriveError> {
        self.bus_ns = 0;
        self.applied = AppliedVoltage::default();
        self.send_duty([0, 0], now_ns() + CONFIGURE_BUDGET_NS)
    }

    fn write(&mut self, request_v: [f64; 2], deadline_ns: u64) -> Result<(), DriveError> {
        self.bus_ns = 0;
        let supply = self.supply_v;
        let mut applied = AppliedVoltage::default();
        let mut duty = [0i16; 2];
        let channels = self.channels();
        for wheel in 0..2 {
            let request = request_v[wheel];
            if !request.is_finite() {
                applied.rejected_non_finite = true;
            } else if request.abs() > supply {
                applied.saturated = true;
            }
            let sign = f64::from(self.config.motor_direction[wheel]);
            let wheel_duty = rc::duty_for(request, supply);
            duty[channels[wheel]] = (f64::from(wheel_duty) * sign) as i16;
            applied.voltage_v[wheel] = f64::from(wheel_duty) / 32767.0 * supply;
        }
        self.send_duty(duty, deadline_ns)?;
        self.applied = applied;
        Ok(())
    }

    fn read(&mut self, tick: u64, deadline_ns: u64) -> Result<DriveReading, DriveError> {
        self.read_state(tick, deadline_ns)?;
        Ok(self.reading)
    }

    fn deactivate(&mut self) -> Result<(), DriveError> {
        self.applied = AppliedVoltage::default();
        self.send_duty([0, 0], now_ns() + CONFIGURE_BUDGET_NS)
    }
}
