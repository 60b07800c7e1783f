//! The drive seam of wmr-rt: what the loop process that owns the robot's motors calls, whatever
//! drives them. Modelled on ros2_control's `SystemInterface`: a drive is *configured* when it is
//! built (ports opened, devices checked, their own watchdogs set; nothing moves), *activated*
//! (zero output first, then torque or drive enabled: activation never moves the robot), then,
//! every tick, *written* (the voltage to apply from now on) and *read* (the state at the tick),
//! and finally *deactivated* (zero output, then disabled) on every normal stop, before its port
//! closes. An error is a [`DriveError`]; what the loop does about it (count, event, safe stop) is
//! the loop's, the same for every drive.
//!
//! The loop's order each tick is `write` then `read`: the command computed from the previous
//! sample is applied from now on, and the state read after it is the robot at this tick (for the
//! emulator, integrated over the elapsed interval with that command held; for hardware, the
//! encoders read right after the write). In both, the sample published at tick k reflects the
//! command applied over `[k-1, k]`.
//!
//! Real-time: `write` and `read` are called in the loop: no allocation, no lock, no unbounded
//! blocking (a device's reply has a deadline; missing it is [`DriveError::Timeout`]).

pub mod bus;
pub mod dynamixel;
pub mod emulator;
pub mod roboclaw;

pub use dynamixel::{DynamixelConfig, DynamixelDrive};
pub use emulator::EmulatorDrive;
pub use roboclaw::{RoboClawConfig, RoboClawDrive};
pub use wmr_plant::AppliedVoltage;

/// Which drive a process runs (`[drive] kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DriveKind {
    /// The built-in robot model (`wmr-plant`): true pose, no bus.
    #[default]
    Emulator,
    /// A RoboClaw motor controller in packet serial mode.
    RoboClaw,
    /// Two DYNAMIXEL X-series servos on a Protocol 2.0 bus.
    Dynamixel,
}

impl DriveKind {
    /// The name of the kind in `[drive] kind`.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Emulator => "emulator",
            Self::RoboClaw => "roboclaw",
            Self::Dynamixel => "dynamixel",
        }
    }
}

/// What a drive knows of the robot at a tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DriveReading {
    /// The tick this reading is for.
    pub tick: u64,
    /// Pose of point C `[x_m, y_m, phi_rad]`: the true one (emulator) or the odometry's estimate.
    pub pose: [f64; 3],
    /// Body velocities `[v_m_s, w_rad_s]`.
    pub velocity: [f64; 2],
    /// Wheel speeds `[omega_r, omega_l]`, rad/s.
    pub wheel_speed_rad_s: [f64; 2],
    /// What the drive applied over the interval that ended at `tick`.
    pub applied: AppliedVoltage,
    /// The pose is an estimate (odometry), not the truth.
    pub pose_estimated: bool,
    /// Time spent on the bus for this tick (write and read, request to last reply byte), ns; 0
    /// for a drive with no bus.
    pub bus_time_ns: u64,
}

/// Why a drive's call failed. Every variant names the device; none allocates (they are built in
/// the loop).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum DriveError {
    /// A device did not answer (or not completely) within its budget.
    #[error("{device}: no complete reply within {budget_us} us")]
    Timeout {
        /// The device (e.g. `roboclaw 0x80`, `dynamixel 1`).
        device: DeviceName,
        /// The budget that ran out, us.
        budget_us: u64,
    },
    /// A reply arrived whole but its checksum or framing was wrong.
    #[error("{device}: corrupt reply ({what})")]
    Corrupt {
        /// The device.
        device: DeviceName,
        /// What was wrong (`CRC`, `length`, `header`, `id`).
        what: &'static str,
    },
    /// The device reported an error of its own (overload, overheating, input voltage, ...).
    #[error("{device}: device error: {reason}")]
    Device {
        /// The device.
        device: DeviceName,
        /// The device's reason, in its manual's words.
        reason: &'static str,
        /// The device's raw error code (bits as the manual defines them).
        code: u32,
    },
    /// The port is gone (cable pulled, adapter unplugged, the pseudo-terminal closed).
    #[error("{device}: the port is closed")]
    PortClosed {
        /// The device.
        device: DeviceName,
    },
    /// Any other OS error on the port.
    #[error("{device}: I/O error (OS error {errno})")]
    Io {
        /// The device.
        device: DeviceName,
        /// The OS error number.
        errno: i32,
    },
}

impl DriveError {
    /// The kind of the fault, as the `BusFault` event's `count` carries it.
    pub const fn code(&self) -> u64 {
        match self {
            Self::Timeout { .. } => 1,
            Self::Corrupt { .. } => 2,
            Self::Device { .. } => 3,
            Self::PortClosed { .. } => 4,
            Self::Io { .. } => 5,
        }
    }

    /// The device's raw error code (device errors: its error bits; I/O errors: the OS error
    /// number).
    pub const fn raw_code(&self) -> Option<u32> {
        match self {
            Self::Device { code, .. } => Some(*code),
            Self::Io { errno, .. } => Some(errno.unsigned_abs()),
            _ => None,
        }
    }

    /// The fault's name in `events.jsonl` for a [`Self::code`].
    pub fn code_name(code: u64) -> Option<&'static str> {
        Some(match code {
            1 => "timeout",
            2 => "corrupt",
            3 => "device_error",
            4 => "port_closed",
            5 => "io_error",
            _ => return None,
        })
    }

    /// The `BusFault` event's `value` for this fault: `[kind + 8 x raw code, device]` (see
    /// `EventKind::BusFault`). Exact in an f64.
    pub fn event_value(&self) -> [f64; 2] {
        let code = u64::from(self.raw_code().unwrap_or(0));
        [(self.code() + 8 * code) as f64, self.device().packed()]
    }

    /// A device error's reason, in its manual's words, from its device and raw code (what the
    /// `BusFault` event carries; see [`device_code`]).
    pub fn device_reason(device: DeviceName, code: u32) -> String {
        match device.kind {
            DriveKind::Dynamixel if code & device_code::LOW_SUPPLY != 0 => format!(
                "input voltage {:.1} V below drive.dynamixel.min_supply_v",
                f64::from(code & 0x3FF) / 10.0
            ),
            DriveKind::Dynamixel if code & device_code::STATUS_ERROR != 0 => {
                format!("status error: {}", wmr_dynamixel::error::name((code & 0x7F) as u8))
            }
            DriveKind::Dynamixel if code == device_code::BUS_WATCHDOG => {
                "bus watchdog error: the servo stopped itself (no instruction within drive.dynamixel.bus_watchdog_s)".to_owned()
            }
            DriveKind::Dynamixel => format!(
                "{} (Hardware Error Status {code:#04x})",
                wmr_dynamixel::xseries::hardware_error::reason((code & 0xFF) as u8)
            ),
            DriveKind::RoboClaw if code & device_code::ROBOCLAW_STATUS != 0 => {
                let bits = if code & device_code::ROBOCLAW_STATUS_32 != 0 {
                    32
                } else {
                    16
                };
                format!(
                    "{} (status {:#06x})",
                    wmr_roboclaw::status::reason(bits, code & 0xFFFF),
                    code & 0xFFFF
                )
            }
            DriveKind::RoboClaw => format!(
                "main battery {:.1} V below drive.roboclaw.min_supply_v",
                f64::from(code) / 10.0
            ),
            DriveKind::Emulator => format!("code {code}"),
        }
    }

    /// A `BusFault` event's `value` read back: the fault's name (`unknown(N)` for an unknown
    /// kind), the device's raw code, the device's name, and a device error's reason.
    pub fn describe_event_value(value: [f64; 2]) -> (String, Option<u32>, String, Option<String>) {
        let packed = if value[0].is_finite() && value[0] >= 0.0 {
            value[0] as u64
        } else {
            0
        };
        let (kind, code) = (packed % 8, packed / 8);
        let fault = Self::code_name(kind).map_or_else(|| format!("unknown({kind})"), Into::into);
        let code = matches!(kind, 3 | 5).then(|| u32::try_from(code).unwrap_or(u32::MAX));
        let name = DeviceName::unpacked(value[1]);
        let reason = match (kind, name, code) {
            (3, Some(device), Some(code)) => Some(Self::device_reason(device, code)),
            _ => None,
        };
        let device = name.map_or_else(|| format!("unknown({})", value[1]), |d| d.to_string());
        (fault, code, device, reason)
    }

    /// The device the fault is about.
    pub const fn device(&self) -> DeviceName {
        match self {
            Self::Timeout { device, .. }
            | Self::Corrupt { device, .. }
            | Self::Device { device, .. }
            | Self::PortClosed { device }
            | Self::Io { device, .. } => *device,
        }
    }

    /// Whether the loop must stop the robot at once (a device error or a lost port), rather
    /// than count the fault towards its consecutive-fault limit.
    pub const fn stops_at_once(&self) -> bool {
        matches!(self, Self::Device { .. } | Self::PortClosed { .. })
    }
}

/// The raw codes of device errors ([`DriveError::Device`]'s `code`), one numbering per drive
/// kind so that an event's code says the reason:
///
/// - RoboClaw: the main battery in tenths of a volt (below `min_supply_v`); command 90's error
///   bits | [`device_code::ROBOCLAW_STATUS`] (| [`device_code::ROBOCLAW_STATUS_32`] for the
///   32-bit table).
/// - DYNAMIXEL: the Hardware Error Status bits (1 to 0x3F: overload, overheating, electrical
///   shock, motor encoder, input voltage); [`device_code::BUS_WATCHDOG`]; an instruction's status
///   error number | [`device_code::STATUS_ERROR`]; the input voltage in tenths of a volt |
///   [`device_code::LOW_SUPPLY`].
pub mod device_code {
    /// DYNAMIXEL: the servo's Bus Watchdog stopped it (its item reads -1).
    pub const BUS_WATCHDOG: u32 = 0x100;
    /// DYNAMIXEL: a status packet's error number, in the low 7 bits.
    pub const STATUS_ERROR: u32 = 0x200;
    /// DYNAMIXEL: the input voltage below `min_supply_v`, tenths of a volt in the low 10 bits.
    pub const LOW_SUPPLY: u32 = 0x400;
    /// RoboClaw: a status error (command 90), its error bits in the low 16 bits.
    pub const ROBOCLAW_STATUS: u32 = 0x1_0000;
    /// RoboClaw: the status word was the 32-bit table's.
    pub const ROBOCLAW_STATUS_32: u32 = 0x2_0000;

    /// The code of RoboClaw status `errors` read as a `bits`-bit word.
    pub const fn roboclaw_status(bits: u8, errors: u32) -> u32 {
        let table = if bits == 32 { ROBOCLAW_STATUS_32 } else { 0 };
        ROBOCLAW_STATUS | table | (errors & 0xFFFF)
    }
}

/// A device on a drive's bus, named without allocating: its kind and its bus address.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceName {
    /// The kind of device.
    pub kind: DriveKind,
    /// Its address on the bus (RoboClaw packet serial address, DYNAMIXEL id); 0 for the
    /// emulator.
    pub address: u8,
}

impl DeviceName {
    /// As one event value: drive kind x 256 + address (drive kinds 0 emulator, 1 RoboClaw,
    /// 2 DYNAMIXEL).
    pub fn packed(self) -> f64 {
        let kind = match self.kind {
            DriveKind::Emulator => 0,
            DriveKind::RoboClaw => 1,
            DriveKind::Dynamixel => 2,
        };
        f64::from(kind * 256 + u32::from(self.address))
    }

    /// [`Self::packed`] read back; `None` for a value that is none.
    pub fn unpacked(value: f64) -> Option<Self> {
        if !(0.0..768.0).contains(&value) || value.fract() != 0.0 {
            return None;
        }
        let raw = value as u32;
        let kind = match raw / 256 {
            0 => DriveKind::Emulator,
            1 => DriveKind::RoboClaw,
            _ => DriveKind::Dynamixel,
        };
        Some(Self {
            kind,
            address: (raw % 256) as u8,
        })
    }
}

impl core::fmt::Display for DeviceName {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self.kind {
            DriveKind::Emulator => f.write_str("emulator"),
            DriveKind::RoboClaw => write!(f, "roboclaw {:#04x}", self.address),
            DriveKind::Dynamixel if self.address == wmr_dynamixel::BROADCAST_ID => {
                f.write_str("dynamixel bus (broadcast id 254)")
            }
            DriveKind::Dynamixel => write!(f, "dynamixel id {}", self.address),
        }
    }
}

/// What drives a robot: the seam every drive implements (see the crate's documentation for the
/// order of the calls and the real-time rules).
pub trait Drive {
    /// Which drive this is.
    fn kind(&self) -> DriveKind;

    /// Whether the drive talks to devices on a bus (its readings' `bus_time_ns` mean something).
    fn has_bus(&self) -> bool {
        true
    }

    /// The reading of the last `read` (or of the start, before any).
    fn last(&self) -> &DriveReading;

    /// Sets zero output, then enables the motors. Never moves the robot, whatever the devices
    /// held before.
    fn activate(&mut self) -> Result<(), DriveError>;

    /// Applies `request_v` (`[u_r, u_l]`, V) from now until the next write: the drive's own
    /// limits apply (what it applies is in the next reading). Its bus I/O ends by `deadline_ns`
    /// (CLOCK_MONOTONIC) or fails with [`DriveError::Timeout`].
    fn write(&mut self, request_v: [f64; 2], deadline_ns: u64) -> Result<(), DriveError>;

    /// The robot's state at `tick` (>= the last reading's tick); its bus I/O ends by
    /// `deadline_ns`.
    fn read(&mut self, tick: u64, deadline_ns: u64) -> Result<DriveReading, DriveError>;

    /// Sets zero output, then disables the motors: on every normal stop, before the port
    /// closes.
    fn deactivate(&mut self) -> Result<(), DriveError>;

    /// Clears what a device error left behind, zero output first, so that a re-arm can drive
    /// again: called by the loop on a re-arm after a device error. A device error that cannot
    /// be cleared from the computer (a DYNAMIXEL hardware error needs the servo rebooted) fails,
    /// and the re-arm is refused. Its bus I/O ends by `deadline_ns`. Default: nothing to clear.
    fn recover(&mut self, deadline_ns: u64) -> Result<(), DriveError> {
        let _ = deadline_ns;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bus_fault_reads_back_from_its_event_value() {
        let device = DeviceName {
            kind: DriveKind::Dynamixel,
            address: 2,
        };
        let cases = [
            (
                DriveError::Timeout {
                    device,
                    budget_us: 800,
                },
                ("timeout", None),
            ),
            (
                DriveError::Device {
                    device,
                    reason: "overload",
                    code: 0x20,
                },
                ("device_error", Some(0x20)),
            ),
            (DriveError::Io { device, errno: 5 }, ("io_error", Some(5))),
            (DriveError::PortClosed { device }, ("port_closed", None)),
        ];
        for (error, (fault, code)) in cases {
            let (name, raw, who, _) = DriveError::describe_event_value(error.event_value());
            assert_eq!(
                (name.as_str(), raw, who.as_str()),
                (fault, code, "dynamixel id 2")
            );
        }
        let roboclaw = DeviceName {
            kind: DriveKind::RoboClaw,
            address: 0x80,
        };
        assert_eq!(roboclaw.packed(), 384.0);
        assert_eq!(DeviceName::unpacked(384.0), Some(roboclaw));
        assert_eq!(DeviceName::unpacked(-1.0), None);
        // A DYNAMIXEL Sync Write or Sync Read that could not be sent is the bus's.
        let bus = DeviceName {
            kind: DriveKind::Dynamixel,
            address: wmr_dynamixel::BROADCAST_ID,
        };
        let (_, _, who, _) =
            DriveError::describe_event_value(DriveError::PortClosed { device: bus }.event_value());
        assert_eq!(who, "dynamixel bus (broadcast id 254)");
        let (fault, _, who, _) = DriveError::describe_event_value([6.0, 1e9]);
        assert_eq!(
            (fault.as_str(), who.as_str()),
            ("unknown(6)", "unknown(1000000000)")
        );
    }
}
