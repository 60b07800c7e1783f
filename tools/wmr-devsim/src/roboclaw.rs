//! An emulated RoboClaw (Basicmicro RoboClaw user manual, packet serial): the packets a host
//! sends, parsed byte by byte as the device does (a packet whose bytes come more than 10 ms
//! apart is dropped; a write with a bad CRC, an unknown command or another address gets no
//! answer), executed against the robot model, and answered.
//!
//! Commands: 14 / 15 (serial timeout), 16 / 17 (quadrature counts, 32-bit, wrapping), 18 / 19
//! (speeds, counts per second), 20 (reset the encoders), 21 (firmware version), 24 (main
//! battery), 34 (both duties), 90 (status, in the 16- or 32-bit table: an injected error cuts
//! both outputs and keeps them off). The outputs are the duties `[M1, M2]` (-32767 to 32767 of the
//! battery); the serial timeout stops both when no valid packet came for its time (0: never).
//! Both motors hold their duty until told otherwise: a RoboClaw boots at 0, but one left by a
//! crashed driver with no timeout keeps driving, which `--boot-duty` reproduces.

use wmr_drive::roboclaw::Channel;
use wmr_plant::Plant;
use wmr_roboclaw::{self as rc, command};

pub use crate::Faults;
use crate::{DeviceEvent, EmulatedDevice, TruthRow};

/// A packet's bytes may be at most this far apart, s (the manual's 10 ms).
pub const BYTE_GAP_S: f64 = 0.010;

/// The device's physics step, s.
pub const STEP_S: f64 = 0.001;

/// The firmware string the device reports (command 21), as the manual shows the format.
pub const VERSION: &str = "USB Roboclaw 2x7a v4.2.8 (wmr-devsim)";

/// What the RoboClaw is wired to.
#[derive(Debug, Clone, PartialEq)]
pub struct RoboClawSpec {
    /// Packet serial address.
    pub address: u8,
    /// Quadrature counts per wheel revolution.
    pub counts_per_wheel_rev: f64,
    /// The channel of the right wheel.
    pub right_channel: Channel,
    /// `[right, left]` motor wiring, +-1.
    pub motor_direction: [i8; 2],
    /// `[right, left]` encoder wiring, +-1.
    pub encoder_direction: [i8; 2],
    /// Main battery, V.
    pub battery_v: f64,
    /// The count registers at boot.
    pub initial_count: u32,
    /// The duties at boot `[M1, M2]`.
    pub boot_duty: [i16; 2],
    /// The status word's size (command 90): 16 (older firmware) or 32 (newer).
    pub status_bits: u8,
    /// A status error to raise `(device time s, error bits of that table)`: the RoboClaw cuts
    /// both outputs, as it does on a driver fault, an E-Stop or an over-temperature.
    pub device_error: Option<(f64, u32)>,
}

/// The emulated RoboClaw.
#[derive(Debug)]
pub struct RoboClawDevice {
    spec: RoboClawSpec,
    faults: Faults,
    plant: Plant,
    duty: [i16; 2],
    serial_timeout_tenths: u8,
    last_valid_s: f64,
    timed_out: bool,
    wheel_angle_rad: [f64; 2],
    buffer: Vec<u8>,
    last_byte_s: f64,
    packets: u64,
    replies: u64,
    first_output_seen: bool,
    status: u32,
    events: Vec<DeviceEvent>,
}

impl RoboClawDevice {
    /// The device at time 0, driving `plant` (a model stepped every [`STEP_S`], no voltage
    /// limit of its own: the duty and the battery limit it).
    pub fn new(spec: RoboClawSpec, faults: Faults, plant: Plant) -> Self {
        Self {
            duty: spec.boot_duty,
            spec,
            faults,
            plant,
            serial_timeout_tenths: 0,
            last_valid_s: 0.0,
            timed_out: false,
            wheel_angle_rad: [0.0; 2],
            buffer: Vec::with_capacity(64),
            last_byte_s: f64::NEG_INFINITY,
            packets: 0,
            replies: 0,
            first_output_seen: false,
            status: 0,
            events: Vec::new(),
        }
    }

    /// The device driving a Table I robot (the paper's) from rest at the origin: for tests and
    /// benchmarks.
    pub fn on_table_i(
        spec: RoboClawSpec,
        faults: Faults,
    ) -> Result<Self, wmr_plant::ParameterError> {
        Ok(Self::new(spec, faults, crate::table_i_plant(STEP_S)?))
    }

    /// The duties now `[M1, M2]`.
    pub fn duty(&self) -> [i16; 2] {
        self.duty
    }

    /// The events so far, taken.
    pub fn take_events(&mut self) -> Vec<DeviceEvent> {
        std::mem::take(&mut self.events)
    }

    /// The channel index (0 M1, 1 M2) of `[right, left]`.
    fn channels(&self) -> [usize; 2] {
        match self.spec.right_channel {
            Channel::M1 => [0, 1],
            Channel::M2 => [1, 0],
        }
    }

    /// Voltage on the wheels `[right, left]` from the duties.
    pub fn wheel_voltage_v(&self) -> [f64; 2] {
        let channels = self.channels();
        [0, 1].map(|wheel| {
            f64::from(self.duty[channels[wheel]]) / 32767.0
                * self.spec.battery_v
                * f64::from(self.spec.motor_direction[wheel])
        })
    }

    /// The robot now.
    pub fn truth(&self) -> TruthRow {
        let state = self.plant.state();
        TruthRow {
            t_s: self.plant.time_s(),
            pose: state.pose,
            velocity: state.velocity,
            voltage_v: self.wheel_voltage_v(),
        }
    }

    /// Steps the robot to `now_s` (whole [`STEP_S`] steps), the serial timeout checked at each.
    pub fn advance_to(&mut self, now_s: f64) {
        while self.plant.time_s() + STEP_S <= now_s {
            let t = self.plant.time_s();
            if let Some((at_s, bits)) = self.spec.device_error
                && self.status == 0
                && t >= at_s
            {
                self.status = bits;
                self.duty = [0, 0];
                self.events.push(DeviceEvent::FaultInjected {
                    t_s: t,
                    fault: "device_error",
                });
            }
            let timeout_s = f64::from(self.serial_timeout_tenths) / 10.0;
            if timeout_s > 0.0 && !self.timed_out && t - self.last_valid_s > timeout_s {
                self.timed_out = true;
                self.events.push(DeviceEvent::SerialTimeout {
                    t_s: t,
                    last_packet_s: self.last_valid_s,
                    duty_before: self.duty,
                });
                self.duty = [0, 0];
            }
            let voltage_v = self.wheel_voltage_v();
            crate::step_robot(
                &mut self.plant,
                voltage_v,
                STEP_S,
                &self.faults,
                &mut self.wheel_angle_rad,
                &mut self.events,
            );
        }
    }

    /// The count register of `channel`.
    fn count(&self, channel: usize) -> u32 {
        let wheel = self
            .channels()
            .iter()
            .position(|c| *c == channel)
            .unwrap_or(0);
        let counts = (self.wheel_angle_rad[wheel] * self.spec.counts_per_wheel_rev
            / core::f64::consts::TAU
            * f64::from(self.spec.encoder_direction[wheel]))
        .round() as i64;
        (i64::from(self.spec.initial_count) + counts) as u32
    }

    /// The speed of `channel`, counts per second.
    fn speed(&self, channel: usize) -> i32 {
        let wheel = self
            .channels()
            .iter()
            .position(|c| *c == channel)
            .unwrap_or(0);
        (self.plant.wheel_speeds_rad_s()[wheel] * self.spec.counts_per_wheel_rev
            / core::f64::consts::TAU
            * f64::from(self.spec.encoder_direction[wheel]))
        .round() as i32
    }

    /// Bytes of a packet starting `[address, command]`; `None` for a command this device does
    /// not know (the packet is dropped).
    fn packet_len(command: u8) -> Option<usize> {
        Some(match command {
            command::SET_SERIAL_TIMEOUT => 5,
            command::DRIVE_DUTY_M1_M2 => 8,
            20 => 4,
            command::READ_SERIAL_TIMEOUT
            | command::READ_ENCODER_M1
            | command::READ_ENCODER_M2
            | command::READ_SPEED_M1
            | command::READ_SPEED_M2
            | 21
            | command::READ_STATUS
            | command::READ_MAIN_BATTERY => 2,
            _ => return None,
        })
    }

    /// Takes one byte received at `now_s`; a reply to send is appended to `out`.
    pub fn on_byte(&mut self, now_s: f64, byte: u8, out: &mut Vec<u8>) {
        if self
            .faults
            .silent_after_s
            .is_some_and(|after| now_s >= after)
        {
            if self.buffer.is_empty() && self.packets > 0 {
                self.events.push(DeviceEvent::FaultInjected {
                    t_s: now_s,
                    fault: "silent",
                });
                self.packets = 0;
            }
            return;
        }
        if now_s - self.last_byte_s > BYTE_GAP_S {
            self.buffer.clear();
        }
        self.last_byte_s = now_s;
        self.buffer.push(byte);
        if self.buffer.len() < 2 {
            return;
        }
        let Some(len) = Self::packet_len(self.buffer[1]) else {
            self.buffer.clear();
            return;
        };
        if self.buffer.len() < len {
            return;
        }
        let packet = std::mem::take(&mut self.buffer);
        self.buffer = Vec::with_capacity(64);
        if packet[0] != self.spec.address {
            return;
        }
        self.packets += 1;
        if self.faults.drop_every > 0 && self.packets.is_multiple_of(self.faults.drop_every) {
            self.events.push(DeviceEvent::FaultInjected {
                t_s: now_s,
                fault: "drop",
            });
            return;
        }
        if !self.execute(now_s, &packet, out) {
            return;
        }
        self.replies += 1;
        if self.faults.corrupt_every > 0
            && self.replies.is_multiple_of(self.faults.corrupt_every)
            && let Some(last) = out.last_mut()
        {
            // A CRC's low bit flipped, or an acknowledgement become 0xFE.
            *last ^= 0x01;
            self.events.push(DeviceEvent::FaultInjected {
                t_s: now_s,
                fault: "corrupt",
            });
        }
    }

    /// Executes a whole packet; false when it gets no answer (a bad CRC).
    fn execute(&mut self, now_s: f64, packet: &[u8], out: &mut Vec<u8>) -> bool {
        let (address, cmd) = (packet[0], packet[1]);
        let reply_with = |out: &mut Vec<u8>, data: &[u8]| {
            let crc = rc::crc16_update(rc::crc16(&[address, cmd]), data);
            out.extend_from_slice(data);
            out.extend_from_slice(&crc.to_be_bytes());
        };
        if packet.len() > 2 {
            let body = &packet[..packet.len() - 2];
            let crc = u16::from_be_bytes([packet[packet.len() - 2], packet[packet.len() - 1]]);
            if rc::crc16(body) != crc {
                return false;
            }
        }
        self.last_valid_s = now_s;
        self.timed_out = false;
        match cmd {
            command::SET_SERIAL_TIMEOUT => {
                self.serial_timeout_tenths = packet[2];
                out.push(rc::ACK);
            }
            command::DRIVE_DUTY_M1_M2 => {
                let m1 = i16::from_be_bytes([packet[2], packet[3]]);
                let m2 = i16::from_be_bytes([packet[4], packet[5]]);
                // -32768 is beyond the manual's -100 %: taken as -32767. In an error state the
                // outputs stay off.
                self.duty = if self.status == 0 {
                    [m1.max(-32767), m2.max(-32767)]
                } else {
                    [0, 0]
                };
                if !self.first_output_seen {
                    self.first_output_seen = true;
                    self.events.push(DeviceEvent::FirstOutput {
                        t_s: now_s,
                        command: cmd,
                        duty: self.duty,
                    });
                }
                out.push(rc::ACK);
            }
            20 => {
                self.wheel_angle_rad = [0.0; 2];
                self.spec.initial_count = 0;
                out.push(rc::ACK);
            }
            command::READ_SERIAL_TIMEOUT => reply_with(out, &[self.serial_timeout_tenths]),
            command::READ_ENCODER_M1 | command::READ_ENCODER_M2 => {
                let channel = usize::from(cmd - command::READ_ENCODER_M1);
                let count = self.count(channel);
                let backwards = u8::from(self.speed(channel) < 0) << 1;
                let mut data = [0u8; 5];
                data[..4].copy_from_slice(&count.to_be_bytes());
                data[4] = backwards;
                reply_with(out, &data);
            }
            command::READ_SPEED_M1 | command::READ_SPEED_M2 => {
                let speed = self.speed(usize::from(cmd - command::READ_SPEED_M1));
                let mut data = [0u8; 5];
                data[..4].copy_from_slice(&speed.to_be_bytes());
                data[4] = u8::from(speed < 0);
                reply_with(out, &data);
            }
            21 => {
                let mut data = VERSION.as_bytes().to_vec();
                data.extend_from_slice(&[10, 0]);
                reply_with(out, &data);
            }
            command::READ_STATUS if self.spec.status_bits == 16 => {
                reply_with(out, &(self.status as u16).to_be_bytes());
            }
            command::READ_STATUS => reply_with(out, &self.status.to_be_bytes()),
            command::READ_MAIN_BATTERY => {
                let tenths = (self.spec.battery_v * 10.0).round() as u16;
                reply_with(out, &tenths.to_be_bytes());
            }
            _ => return false,
        }
        true
    }
}

impl EmulatedDevice for RoboClawDevice {
    fn advance_to(&mut self, now_s: f64) {
        RoboClawDevice::advance_to(self, now_s);
    }
    fn on_byte(&mut self, now_s: f64, byte: u8, out: &mut Vec<u8>) {
        RoboClawDevice::on_byte(self, now_s, byte, out);
    }
    fn take_events(&mut self) -> Vec<DeviceEvent> {
        RoboClawDevice::take_events(self)
    }
    fn truth(&self) -> TruthRow {
        RoboClawDevice::truth(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn device(spec: RoboClawSpec, faults: Faults) -> RoboClawDevice {
        RoboClawDevice::on_table_i(spec, faults).expect("Table I")
    }

    fn spec() -> RoboClawSpec {
        RoboClawSpec {
            address: 0x80,
            counts_per_wheel_rev: 4096.0,
            right_channel: Channel::M1,
            motor_direction: [1, 1],
            encoder_direction: [1, 1],
            battery_v: 24.0,
            initial_count: u32::MAX - 10,
            boot_duty: [0, 0],
            status_bits: 32,
            device_error: None,
        }
    }

    fn send(device: &mut RoboClawDevice, now_s: f64, bytes: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        for byte in bytes {
            device.on_byte(now_s, *byte, &mut out);
        }
        out
    }

    #[test]
    fn it_answers_the_manuals_packets_and_drives_the_model() {
        let mut d = device(spec(), Faults::default());
        let timeout = rc::Request::set_serial_timeout(0x80, 2);
        assert_eq!(send(&mut d, 0.0, timeout.as_bytes()), [rc::ACK]);
        let reply = send(&mut d, 0.0, rc::Request::read(0x80, 15).as_bytes());
        assert_eq!(rc::read_reply::<1>(0x80, 15, &reply), Ok([2]));
        let duty = rc::Request::drive_duty(0x80, [16384, 16384]);
        assert_eq!(send(&mut d, 0.0, duty.as_bytes()), [rc::ACK]);
        assert_eq!(d.duty(), [16384, 16384]);
        d.advance_to(0.1);
        let m1 = send(&mut d, 0.1, rc::Request::read(0x80, 16).as_bytes());
        let count = rc::encoder(0x80, 16, &m1).expect("count").count;
        // The register started 10 below the wrap and the wheel went forward: it wrapped.
        assert!(count < 1000, "{count}");
        let speed = send(&mut d, 0.1, rc::Request::read(0x80, 18).as_bytes());
        assert!(rc::encoder_speed(0x80, 18, &speed).expect("speed") > 0);
        let battery = send(&mut d, 0.1, rc::Request::read(0x80, 24).as_bytes());
        assert_eq!(rc::main_battery_v(0x80, &battery), Ok(24.0));
        // Another address, a bad CRC, an unknown command: no answer.
        assert!(
            send(
                &mut d,
                0.2,
                rc::Request::drive_duty(0x81, [0, 0]).as_bytes()
            )
            .is_empty()
        );
        let mut bad = duty.as_bytes().to_vec();
        bad[7] ^= 1;
        assert!(send(&mut d, 0.3, &bad).is_empty());
        assert!(send(&mut d, 0.4, &[0x80, 99]).is_empty());
        assert_eq!(d.duty(), [16384, 16384], "nothing of them was executed");
    }

    #[test]
    fn the_serial_timeout_stops_both_motors_and_a_slow_packet_is_dropped() {
        let mut d = device(spec(), Faults::default());
        send(
            &mut d,
            0.0,
            rc::Request::set_serial_timeout(0x80, 1).as_bytes(),
        );
        send(
            &mut d,
            0.0,
            rc::Request::drive_duty(0x80, [8000, -8000]).as_bytes(),
        );
        d.advance_to(0.05);
        assert_eq!(d.duty(), [8000, -8000]);
        d.advance_to(0.2);
        assert_eq!(d.duty(), [0, 0], "stopped 100 ms after the last packet");
        let stop = d
            .take_events()
            .into_iter()
            .find_map(|e| match e {
                DeviceEvent::SerialTimeout { t_s, .. } => Some(t_s),
                _ => None,
            })
            .expect("the timeout's event");
        assert!((0.1..=0.102).contains(&stop), "{stop}");
        // Bytes 20 ms apart: the packet is dropped.
        let duty = rc::Request::drive_duty(0x80, [100, 100]);
        let mut out = Vec::new();
        for (i, byte) in duty.as_bytes().iter().enumerate() {
            d.on_byte(0.3 + i as f64 * 0.02, *byte, &mut out);
        }
        assert!(out.is_empty());
        assert_eq!(d.duty(), [0, 0]);
    }

    #[test]
    fn faults_drop_and_corrupt_replies() {
        let mut d = device(
            spec(),
            Faults {
                drop_every: 3,
                corrupt_every: 2,
                silent_after_s: Some(1.0),
                ..Faults::default()
            },
        );
        let read = rc::Request::read(0x80, 24);
        let replies: Vec<_> = (0..6)
            .map(|i| send(&mut d, f64::from(i) * 0.02, read.as_bytes()))
            .collect();
        assert!(
            replies[2].is_empty() && replies[5].is_empty(),
            "every third dropped"
        );
        assert!(rc::main_battery_v(0x80, &replies[0]).is_ok());
        assert!(
            rc::main_battery_v(0x80, &replies[1]).is_err(),
            "every second reply corrupt"
        );
        assert!(send(&mut d, 1.5, read.as_bytes()).is_empty(), "silent");
    }
}
