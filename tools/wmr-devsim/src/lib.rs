//! Emulated motor controllers for wmr-rt, backed by the same robot model as the emulator drive:
//! what a developer and CI drive the whole stack against when there is no robot. Each device
//! speaks its manual's protocol on a pseudo-terminal (`wmr-devsim`'s binary), with the device's
//! quantisation, its own watchdog, its error replies and optional faults.
//!
//! - [`roboclaw`]: a Basicmicro RoboClaw in packet serial mode.
//! - [`dynamixel`]: two DYNAMIXEL X-series servos on a Protocol 2.0 bus.
//! - [`pty`]: a device served on a pseudo-terminal by a thread (for tests and benchmarks).

pub mod dynamixel;
pub mod pty;
pub mod roboclaw;

/// An emulated device: the robot it drives moved on in time, the bytes a host sends taken one
/// by one, answered as the device's manual says.
pub trait EmulatedDevice: Send + 'static {
    /// Steps the robot to device time `now_s` (its own timeouts checked on the way).
    fn advance_to(&mut self, now_s: f64);
    /// Takes one byte received at `now_s`; what the device answers is appended to `out`.
    fn on_byte(&mut self, now_s: f64, byte: u8, out: &mut Vec<u8>);
    /// The events so far, taken.
    fn take_events(&mut self) -> Vec<DeviceEvent>;
    /// The robot now.
    fn truth(&self) -> TruthRow;
}

/// Faults to inject on a device's bus.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Faults {
    /// Every Nth packet is lost (not executed, not answered); 0: none.
    pub drop_every: u64,
    /// Every Nth reply has its CRC (or acknowledgement) corrupted; 0: none.
    pub corrupt_every: u64,
    /// From this device time on, nothing arrives (a cut line), s.
    pub silent_after_s: Option<f64>,
    /// A wheel that slips for a while: its encoder turns more than the ground moves it.
    pub slip: Option<Slip>,
}

/// Wheel slip: from `after_s` for `for_s` (device time), the encoder of `wheel` (0 right, 1
/// left) counts `1 + ratio` times the travel the robot makes on it (a wheel spinning on a wet
/// floor): the odometry drifts from the truth, the robot does not.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slip {
    /// Start, device time, s.
    pub after_s: f64,
    /// Length, s.
    pub for_s: f64,
    /// The slipping wheel: 0 right, 1 left.
    pub wheel: usize,
    /// Extra encoder travel, as a share of the true travel (0.5: half as much again).
    pub ratio: f64,
}

impl Faults {
    /// What the encoder of `wheel` counts per unit of true travel at device time `t_s`.
    pub fn encoder_gain(&self, t_s: f64, wheel: usize) -> f64 {
        match self.slip {
            Some(slip)
                if slip.wheel == wheel
                    && (slip.after_s..slip.after_s + slip.for_s).contains(&t_s) =>
            {
                1.0 + slip.ratio
            }
            _ => 1.0,
        }
    }

    /// Whether a slip starts in the device step `[t_s, t_s + step_s)`.
    pub fn slip_starts(&self, t_s: f64, step_s: f64) -> bool {
        self.slip
            .is_some_and(|slip| (t_s..t_s + step_s).contains(&slip.after_s))
    }
}

/// The device's record of what happened, for the checks (`--events FILE`, one JSON per line).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum DeviceEvent {
    /// The first packet that changed the outputs (its time and the duties it set, `[M1, M2]`;
    /// for the DYNAMIXEL servos: the first that touched Goal PWM or the torque with a torque on,
    /// and the PWM then applied `[right, left]`).
    FirstOutput {
        /// Device time, s.
        t_s: f64,
        /// The command (RoboClaw) or instruction (DYNAMIXEL).
        command: u8,
        /// The duties (PWM) it set.
        duty: [i16; 2],
    },
    /// The serial timeout stopped both motors.
    SerialTimeout {
        /// Device time, s.
        t_s: f64,
        /// The last valid packet, s.
        last_packet_s: f64,
        /// The duties it stopped.
        duty_before: [i16; 2],
    },
    /// A DYNAMIXEL's Bus Watchdog stopped it.
    WatchdogStop {
        /// Device time, s.
        t_s: f64,
        /// The servo's id.
        id: u8,
        /// The last instruction it heard, s.
        last_packet_s: f64,
        /// The PWM it stopped.
        output_before: i16,
    },
    /// A fault was injected on a packet.
    FaultInjected {
        /// Device time, s.
        t_s: f64,
        /// `drop`, `corrupt`, `silent`.
        fault: &'static str,
    },
}

/// The robot model of Table I (the paper's) from rest at the origin, stepped every `step_s`:
/// what the devices drive in tests and benchmarks.
pub fn table_i_plant(step_s: f64) -> Result<wmr_plant::Plant, wmr_plant::ParameterError> {
    wmr_plant::Plant::new(
        &wmr_plant::RobotParams::table_i(),
        &wmr_plant::PlantConfig::default(),
        None,
        step_s,
    )
}

/// One physics step of `step_s` of an emulated device's robot with `voltage_v` on its wheels
/// `[right, left]`: the model advanced, each wheel's encoder angle (`angle_rad`) integrated
/// from its speeds (trapezoid), a slip of `faults` counted in (its start an event).
pub fn step_robot(
    plant: &mut wmr_plant::Plant,
    voltage_v: [f64; 2],
    step_s: f64,
    faults: &Faults,
    angle_rad: &mut [f64; 2],
    events: &mut Vec<DeviceEvent>,
) {
    let t = plant.time_s();
    if faults.slip_starts(t, step_s) {
        events.push(DeviceEvent::FaultInjected {
            t_s: t,
            fault: "slip",
        });
    }
    let before = plant.wheel_speeds_rad_s();
    plant.advance(voltage_v, 1);
    let after = plant.wheel_speeds_rad_s();
    for wheel in 0..2 {
        angle_rad[wheel] +=
            0.5 * (before[wheel] + after[wheel]) * step_s * faults.encoder_gain(t, wheel);
    }
}

/// One line of the true trajectory (`--truth FILE`, CSV): what the emulated robot really did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthRow {
    /// Device time, s.
    pub t_s: f64,
    /// Pose of point C `[x_m, y_m, phi_rad]`.
    pub pose: [f64; 3],
    /// `[v_m_s, w_rad_s]`.
    pub velocity: [f64; 2],
    /// Voltage applied to the wheels `[u_r, u_l]`, V.
    pub voltage_v: [f64; 2],
}

impl TruthRow {
    /// The CSV header: `mono_ns` is the row's device time on CLOCK_MONOTONIC (the stack's
    /// clock), for comparisons at equal times.
    pub const HEADER: &'static str = "t_s,x_m,y_m,phi_rad,v_m_s,w_rad_s,u_r_v,u_l_v,mono_ns";

    /// The CSV line (no newline) of a device that started at `started_mono_ns`.
    pub fn csv(&self, started_mono_ns: u64) -> String {
        format!(
            "{:.4},{},{},{},{},{},{},{},{}",
            self.t_s,
            self.pose[0],
            self.pose[1],
            self.pose[2],
            self.velocity[0],
            self.velocity[1],
            self.voltage_v[0],
            self.voltage_v[1],
            started_mono_ns + (self.t_s.max(0.0) * 1e9) as u64
        )
    }
}
