//! Two emulated DYNAMIXEL X-series servos (XL430-W250, as on a TurtleBot3) on one Protocol 2.0
//! bus (ROBOTIS e-Manual: "Protocol 2.0" and the XL430-W250 control table), the right and the
//! left wheel of the robot model: instruction packets found by their header (leading garbage
//! skipped), CRC checked, byte stuffing removed, executed against each servo's control table,
//! answered in the manual's status packets.
//!
//! - Instructions: Ping (unicast and broadcast), Read, Write (unicast and broadcast), Sync Read
//!   (answers in the order of the listed ids), Sync Write, Reboot; any other gets an
//!   Instruction Error status (unicast). A bad CRC to a servo's id gets a CRC Error status.
//! - The control table holds the manual's initial values (Model Number 1060, ID, Baud Rate 1,
//!   Return Delay Time 250, Operating Mode 3, PWM Limit 885, Velocity Limit 265, Shutdown 52,
//!   Status Return Level 2, the indirect addresses 224 onwards); writes are checked as the
//!   manual says: read-only and undefined addresses, EEPROM while the torque is on (Access
//!   Error), a write shorter than its item (Data Length Error), a value out of range (Data
//!   Range Error), Goal PWM beyond PWM Limit (Data Limit Error). Indirect Address / Data 1-56
//!   map as the manual's "Indirect Address" section says.
//! - **Operating Mode changed: Goal PWM reset to PWM Limit** (the manual's note), Profile
//!   Velocity and Acceleration to 0. `boot_goal_pwm` (default: PWM Limit) is the worst a servo
//!   may hold at power-up in PWM mode: a drive must zero it before it enables the torque.
//! - The motor: in PWM mode with the torque on, Goal PWM / 885 of the supply; otherwise 0.
//! - **Bus Watchdog**: with the torque on and Bus Watchdog 1 to 127, a servo that hears no
//!   instruction for it for longer than its value x 20 ms stops (Goal PWM 0, output 0), its Bus
//!   Watchdog becomes -1 (0xFF) and its Goal values read-only (Data Range Error) until Bus
//!   Watchdog is written 0.
//! - **Hardware errors** (injected): the Hardware Error Status bits are set, the alert bit is
//!   in every status the servo sends, and when the Shutdown item has the bit the torque goes off
//!   (and stays off until a Reboot).
//! - Present Position counts 4096 per wheel revolution (signed 32-bit, wrapping), Present
//!   Velocity 0.229 rev/min units, Present Input Voltage 0.1 V, Present PWM the output.
//!
//! Not emulated: the Return Delay Time and the wire's byte time (a pseudo-terminal has none),
//! Reg Write / Action, Bulk Read / Write, Fast Sync Read, Factory Reset, Clear, the position
//! and velocity control modes (their goals are stored, not driven).

use wmr_dynamixel::xseries::{self, address as addr, operating_mode};
use wmr_dynamixel::{self as dxl, BROADCAST_ID, Packet, error, instruction};
use wmr_plant::Plant;

use crate::{DeviceEvent, EmulatedDevice, Faults, TruthRow};

/// The device's physics step, s.
pub const STEP_S: f64 = 0.001;

/// The firmware version the servos report.
pub const FIRMWARE_VERSION: u8 = 46;

/// What the two servos are and what they drive.
#[derive(Debug, Clone, PartialEq)]
pub struct DynamixelSpec {
    /// `[right, left]` ids.
    pub ids: [u8; 2],
    /// `[right, left]`: +1 when the servo's positive direction (counter-clockwise, Present
    /// Position growing) drives that wheel forward, -1 when it is mounted the other way.
    pub direction: [i8; 2],
    /// Input voltage, V.
    pub supply_v: f64,
    /// Operating Mode at power-up.
    pub boot_operating_mode: u8,
    /// Goal PWM at power-up; `None`: PWM Limit (885), the value a mode change leaves.
    pub boot_goal_pwm: Option<i16>,
    /// A hardware error to raise `(device time s, servo index 0 right / 1 left, bits)`.
    pub hardware_error: Option<(f64, usize, u8)>,
}

impl Default for DynamixelSpec {
    fn default() -> Self {
        Self {
            ids: [1, 2],
            direction: [1, 1],
            supply_v: 12.0,
            boot_operating_mode: operating_mode::PWM,
            boot_goal_pwm: None,
            hardware_error: None,
        }
    }
}

/// A control table item: its address, size, whether it is writable, its range.
#[derive(Debug, Clone, Copy)]
struct Item {
    address: u16,
    size: u16,
    writable: bool,
    min: i64,
    max: i64,
}

const fn rw(address: u16, size: u16, min: i64, max: i64) -> Item {
    Item {
        address,
        size,
        writable: true,
        min,
        max,
    }
}

const fn ro(address: u16, size: u16) -> Item {
    Item {
        address,
        size,
        writable: false,
        min: i64::MIN,
        max: i64::MAX,
    }
}

/// The XL430-W250's items (the indirect ones are handled apart).
const ITEMS: &[Item] = &[
    ro(addr::MODEL_NUMBER, 2),
    ro(2, 4),
    ro(addr::FIRMWARE_VERSION, 1),
    rw(addr::ID, 1, 0, 252),
    rw(addr::BAUD_RATE, 1, 0, 7),
    rw(addr::RETURN_DELAY_TIME, 1, 0, 254),
    rw(addr::DRIVE_MODE, 1, 0, 13),
    rw(addr::OPERATING_MODE, 1, 0, 16),
    rw(12, 1, 0, 255),
    rw(13, 1, 1, 2),
    rw(20, 4, -1_044_479, 1_044_479),
    rw(24, 4, 0, 1023),
    rw(addr::TEMPERATURE_LIMIT, 1, 0, 100),
    rw(addr::MAX_VOLTAGE_LIMIT, 2, 60, 140),
    rw(addr::MIN_VOLTAGE_LIMIT, 2, 60, 140),
    rw(addr::PWM_LIMIT, 2, 0, 885),
    rw(addr::VELOCITY_LIMIT, 4, 0, 1023),
    rw(48, 4, 0, 4095),
    rw(52, 4, 0, 4095),
    rw(60, 1, 0, 3),
    rw(addr::SHUTDOWN, 1, 0, 255),
    rw(addr::TORQUE_ENABLE, 1, 0, 1),
    rw(addr::LED, 1, 0, 1),
    rw(addr::STATUS_RETURN_LEVEL, 1, 0, 2),
    ro(69, 1),
    ro(addr::HARDWARE_ERROR_STATUS, 1),
    rw(76, 2, 0, 16383),
    rw(78, 2, 0, 16383),
    rw(80, 2, 0, 16383),
    rw(82, 2, 0, 16383),
    rw(84, 2, 0, 16383),
    rw(88, 2, 0, 16383),
    rw(90, 2, 0, 16383),
    rw(addr::BUS_WATCHDOG, 1, 0, 127),
    rw(addr::GOAL_PWM, 2, -885, 885),
    rw(addr::GOAL_VELOCITY, 4, -1023, 1023),
    rw(addr::PROFILE_ACCELERATION, 4, 0, 32767),
    rw(addr::PROFILE_VELOCITY, 4, 0, 32767),
    rw(addr::GOAL_POSITION, 4, i32::MIN as i64, i32::MAX as i64),
    ro(addr::REALTIME_TICK, 2),
    ro(122, 1),
    ro(123, 1),
    ro(addr::PRESENT_PWM, 2),
    ro(addr::PRESENT_LOAD, 2),
    ro(addr::PRESENT_VELOCITY, 4),
    ro(addr::PRESENT_POSITION, 4),
    ro(136, 4),
    ro(140, 4),
    ro(addr::PRESENT_INPUT_VOLTAGE, 2),
    ro(addr::PRESENT_TEMPERATURE, 1),
    ro(147, 1),
];

/// The item that holds `address`, with the indirect items (addresses 2 bytes, data 1 byte).
fn item_at(address: u16) -> Option<Item> {
    let indirect_address = |first: u16, count: u16| {
        (first..first + 2 * count)
            .contains(&address)
            .then(|| rw(address - (address - first) % 2, 2, 64, 661))
    };
    let indirect_data = |first: u16, count: u16| {
        (first..first + count)
            .contains(&address)
            .then(|| rw(address, 1, 0, 255))
    };
    ITEMS
        .iter()
        .copied()
        .find(|item| (item.address..item.address + item.size).contains(&address))
        .or_else(|| indirect_address(addr::INDIRECT_ADDRESS_1, 28))
        .or_else(|| indirect_data(addr::INDIRECT_DATA_1, 28))
        .or_else(|| indirect_address(addr::INDIRECT_ADDRESS_29, 28))
        .or_else(|| indirect_data(addr::INDIRECT_DATA_29, 28))
}

/// For an Indirect Data address, the Indirect Address item that maps it.
fn indirect_slot(address: u16) -> Option<u16> {
    if (addr::INDIRECT_DATA_1..addr::INDIRECT_DATA_1 + 28).contains(&address) {
        Some(addr::INDIRECT_ADDRESS_1 + 2 * (address - addr::INDIRECT_DATA_1))
    } else if (addr::INDIRECT_DATA_29..addr::INDIRECT_DATA_29 + 28).contains(&address) {
        Some(addr::INDIRECT_ADDRESS_29 + 2 * (address - addr::INDIRECT_DATA_29))
    } else {
        None
    }
}

/// One servo: its control table.
#[derive(Debug, Clone)]
struct Servo {
    table: Vec<u8>,
    /// Device time of the last instruction this servo processed, s.
    last_instruction_s: f64,
}

impl Servo {
    fn new(id: u8, spec: &DynamixelSpec) -> Self {
        let mut servo = Self {
            table: vec![0; usize::from(addr::END)],
            last_instruction_s: 0.0,
        };
        servo.reset(id, spec);
        servo
    }

    /// The power-up control table.
    fn reset(&mut self, id: u8, spec: &DynamixelSpec) {
        let keep_eeprom: Vec<u8> = self.table[..64].to_vec();
        let fresh = self.table.iter().all(|b| *b == 0);
        self.table.fill(0);
        if fresh {
            self.put(addr::MODEL_NUMBER, 2, i64::from(xseries::MODEL_XL430_W250));
            self.put(addr::FIRMWARE_VERSION, 1, i64::from(FIRMWARE_VERSION));
            self.put(addr::ID, 1, i64::from(id));
            self.put(addr::BAUD_RATE, 1, 1);
            self.put(addr::RETURN_DELAY_TIME, 1, 250);
            self.put(addr::OPERATING_MODE, 1, i64::from(spec.boot_operating_mode));
            self.put(12, 1, 255);
            self.put(13, 1, 2);
            self.put(24, 4, 10);
            self.put(addr::TEMPERATURE_LIMIT, 1, 72);
            self.put(addr::MAX_VOLTAGE_LIMIT, 2, 140);
            self.put(addr::MIN_VOLTAGE_LIMIT, 2, 60);
            self.put(addr::PWM_LIMIT, 2, 885);
            self.put(addr::VELOCITY_LIMIT, 4, 265);
            self.put(48, 4, 4095);
            self.put(addr::SHUTDOWN, 1, 52);
        } else {
            // A reboot keeps the EEPROM area.
            self.table[..64].copy_from_slice(&keep_eeprom);
        }
        self.put(addr::STATUS_RETURN_LEVEL, 1, 2);
        self.put(76, 2, 1000);
        self.put(78, 2, 100);
        self.put(80, 2, 4000);
        self.put(84, 2, 640);
        for i in 0..28 {
            self.put(
                addr::INDIRECT_ADDRESS_1 + 2 * i,
                2,
                i64::from(addr::INDIRECT_DATA_1 + i),
            );
            self.put(
                addr::INDIRECT_ADDRESS_29 + 2 * i,
                2,
                i64::from(addr::INDIRECT_DATA_29 + i),
            );
        }
        let pwm_limit = self.get(addr::PWM_LIMIT, 2, false);
        let boot = spec.boot_goal_pwm.map_or(pwm_limit, i64::from);
        self.put(addr::GOAL_PWM, 2, boot);
        self.put(
            addr::PRESENT_INPUT_VOLTAGE,
            2,
            (spec.supply_v * 10.0).round() as i64,
        );
        self.put(addr::PRESENT_TEMPERATURE, 1, 35);
    }

    fn id(&self) -> u8 {
        self.table[usize::from(addr::ID)]
    }

    /// The little-endian value of `size` bytes at `address` (sign-extended when `signed`).
    fn get(&self, address: u16, size: u16, signed: bool) -> i64 {
        let at = usize::from(address);
        let mut value: u64 = 0;
        for i in (0..usize::from(size)).rev() {
            value = (value << 8) | u64::from(self.table[at + i]);
        }
        let bits = 8 * u32::from(size);
        if signed && bits < 64 && value & (1 << (bits - 1)) != 0 {
            (value | (!0u64 << bits)) as i64
        } else {
            value as i64
        }
    }

    fn put(&mut self, address: u16, size: u16, value: i64) {
        let bytes = value.to_le_bytes();
        let at = usize::from(address);
        self.table[at..at + usize::from(size)].copy_from_slice(&bytes[..usize::from(size)]);
    }

    fn torque_on(&self) -> bool {
        self.table[usize::from(addr::TORQUE_ENABLE)] == 1
    }

    fn watchdog_tripped(&self) -> bool {
        self.table[usize::from(addr::BUS_WATCHDOG)] == 0xFF
    }

    fn hardware_error(&self) -> u8 {
        self.table[usize::from(addr::HARDWARE_ERROR_STATUS)]
    }

    /// The PWM the motor gets.
    fn output_pwm(&self) -> i16 {
        if self.torque_on()
            && !self.watchdog_tripped()
            && self.table[usize::from(addr::OPERATING_MODE)] == operating_mode::PWM
        {
            self.get(addr::GOAL_PWM, 2, true) as i16
        } else {
            0
        }
    }

    /// The byte a Read sees at `address` (an Indirect Data address reads through its map).
    fn read_byte(&self, address: u16) -> u8 {
        match indirect_slot(address) {
            Some(slot) => {
                let target = self.get(slot, 2, false) as u16;
                if indirect_slot(target).is_some() {
                    self.table[usize::from(target)]
                } else {
                    self.table.get(usize::from(target)).copied().unwrap_or(0)
                }
            }
            None => self.table[usize::from(address)],
        }
    }

    /// Checks and applies a write of `data` at `address`: the error number (0: written).
    fn write(&mut self, address: u16, data: &[u8]) -> WriteOutcome {
        let end = usize::from(address) + data.len();
        if data.is_empty() || end > usize::from(addr::END) {
            return WriteOutcome::error(error::ACCESS);
        }
        // Indirect Data: the bytes go to the mapped addresses, one by one.
        if indirect_slot(address).is_some() {
            let mut targets = [0u16; 56];
            if data.len() > targets.len() {
                return WriteOutcome::error(error::ACCESS);
            }
            for (i, _) in data.iter().enumerate() {
                let Some(slot) = indirect_slot(address + i as u16) else {
                    return WriteOutcome::error(error::ACCESS);
                };
                targets[i] = self.get(slot, 2, false) as u16;
            }
            let mut outcome = WriteOutcome::default();
            for (i, byte) in data.iter().enumerate() {
                let target = targets[i];
                let Some(item) = item_at(target) else {
                    return WriteOutcome::error(error::ACCESS);
                };
                if !item.writable || (target < 64 && self.torque_on()) {
                    return WriteOutcome::error(error::ACCESS);
                }
                self.table[usize::from(target)] = *byte;
                outcome.changed |= target == addr::GOAL_PWM || target == addr::GOAL_PWM + 1;
            }
            return outcome;
        }
        // Whole items only, each checked before any is written.
        let mut at = address;
        while usize::from(at) < end {
            let Some(item) = item_at(at) else {
                return WriteOutcome::error(error::ACCESS);
            };
            if item.address != at || usize::from(at + item.size) > end {
                return WriteOutcome::error(error::DATA_LENGTH);
            }
            if !item.writable || (at < 64 && self.torque_on()) {
                return WriteOutcome::error(error::ACCESS);
            }
            let offset = usize::from(at - address);
            let bytes = &data[offset..offset + usize::from(item.size)];
            let mut raw = [0u8; 8];
            raw[..bytes.len()].copy_from_slice(bytes);
            let unsigned = i64::from_le_bytes(raw);
            let signed = {
                let bits = 8 * u32::from(item.size);
                if bits < 64 && unsigned & (1 << (bits - 1)) != 0 {
                    unsigned | (!0i64 << bits)
                } else {
                    unsigned
                }
            };
            let value = if item.min < 0 { signed } else { unsigned };
            if !(item.min..=item.max).contains(&value) {
                return WriteOutcome::error(error::DATA_RANGE);
            }
            if at == addr::OPERATING_MODE
                && ![
                    operating_mode::VELOCITY,
                    operating_mode::POSITION,
                    operating_mode::EXTENDED_POSITION,
                    operating_mode::PWM,
                ]
                .contains(&(value as u8))
            {
                return WriteOutcome::error(error::DATA_RANGE);
            }
            let goal = [addr::GOAL_PWM, addr::GOAL_VELOCITY, addr::GOAL_POSITION].contains(&at);
            if goal && self.watchdog_tripped() {
                return WriteOutcome::error(error::DATA_RANGE);
            }
            if at == addr::GOAL_PWM && value.abs() > self.get(addr::PWM_LIMIT, 2, false) {
                return WriteOutcome::error(error::DATA_LIMIT);
            }
            if at == addr::TORQUE_ENABLE && value == 1 && self.hardware_error() != 0 {
                // After a shutdown only a reboot turns the torque back on.
                return WriteOutcome::error(error::RESULT_FAIL);
            }
            at += item.size;
        }
        let mode_before = self.table[usize::from(addr::OPERATING_MODE)];
        let torque_before = self.torque_on();
        let at = usize::from(address);
        self.table[at..end].copy_from_slice(data);
        let mut outcome = WriteOutcome::default();
        if self.table[usize::from(addr::OPERATING_MODE)] != mode_before {
            // The manual: a new Operating Mode resets Goal PWM to PWM Limit and the profile.
            let limit = self.get(addr::PWM_LIMIT, 2, false);
            self.put(addr::GOAL_PWM, 2, limit);
            self.put(addr::PROFILE_ACCELERATION, 4, 0);
            self.put(addr::PROFILE_VELOCITY, 4, 0);
        }
        outcome.changed = (usize::from(addr::GOAL_PWM)..usize::from(addr::GOAL_PWM) + 2)
            .any(|a| (at..end).contains(&a))
            || (self.torque_on() && !torque_before);
        outcome
    }
}

/// What a write did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct WriteOutcome {
    /// The error number (0: written).
    error: u8,
    /// Whether it touched Goal PWM or turned the torque on.
    changed: bool,
}

impl WriteOutcome {
    fn error(number: u8) -> Self {
        Self {
            error: number,
            changed: false,
        }
    }
}

/// The two emulated servos and the robot they drive.
#[derive(Debug)]
pub struct DynamixelDevice {
    spec: DynamixelSpec,
    faults: Faults,
    plant: Plant,
    servos: [Servo; 2],
    wheel_angle_rad: [f64; 2],
    buffer: Vec<u8>,
    packets: u64,
    replies: u64,
    hardware_error_raised: bool,
    output_seen: bool,
    events: Vec<DeviceEvent>,
}

impl DynamixelDevice {
    /// The servos at time 0, driving `plant` (stepped every [`STEP_S`]).
    pub fn new(spec: DynamixelSpec, faults: Faults, plant: Plant) -> Self {
        let servos = [
            Servo::new(spec.ids[0], &spec),
            Servo::new(spec.ids[1], &spec),
        ];
        Self {
            spec,
            faults,
            plant,
            servos,
            wheel_angle_rad: [0.0; 2],
            buffer: Vec::with_capacity(256),
            packets: 0,
            replies: 0,
            hardware_error_raised: false,
            output_seen: false,
            events: Vec::new(),
        }
    }

    /// The servos driving a Table I robot (the paper's) from rest at the origin: for tests and
    /// benchmarks.
    pub fn on_table_i(
        spec: DynamixelSpec,
        faults: Faults,
    ) -> Result<Self, wmr_plant::ParameterError> {
        Ok(Self::new(spec, faults, crate::table_i_plant(STEP_S)?))
    }

    /// The PWM each motor gets now `[right, left]`.
    pub fn output_pwm(&self) -> [i16; 2] {
        [self.servos[0].output_pwm(), self.servos[1].output_pwm()]
    }

    /// The Goal PWM each servo holds `[right, left]`.
    pub fn goal_pwm(&self) -> [i16; 2] {
        self.servos
            .each_ref()
            .map(|s| s.get(addr::GOAL_PWM, 2, true) as i16)
    }

    /// Whether each servo's torque is on `[right, left]`.
    pub fn torque_on(&self) -> [bool; 2] {
        self.servos.each_ref().map(Servo::torque_on)
    }

    /// The `size`-byte value at `address` of servo `index` (0 right, 1 left), unsigned.
    pub fn register(&self, index: usize, address: u16, size: u16) -> i64 {
        self.servos[index].get(address, size, false)
    }

    /// Voltage on the wheels `[right, left]`.
    pub fn wheel_voltage_v(&self) -> [f64; 2] {
        let pwm = self.output_pwm();
        [0, 1].map(|w| {
            xseries::voltage_of_pwm(pwm[w], self.spec.supply_v) * f64::from(self.spec.direction[w])
        })
    }

    /// Writes the present values (position, velocity, PWM, tick) into both tables.
    fn refresh_present(&mut self) {
        let speeds = self.plant.wheel_speeds_rad_s();
        let t_ms = (self.plant.time_s() * 1000.0) as i64;
        for (w, speed) in speeds.into_iter().enumerate() {
            let sign = f64::from(self.spec.direction[w]);
            let position = (self.wheel_angle_rad[w] * sign * xseries::PULSES_PER_REV
                / core::f64::consts::TAU)
                .round() as i64;
            let velocity = (speed * sign * 60.0
                / (core::f64::consts::TAU * xseries::VELOCITY_UNIT_RPM))
                .round() as i64;
            let pwm = i64::from(self.servos[w].output_pwm());
            let servo = &mut self.servos[w];
            servo.put(addr::PRESENT_POSITION, 4, i64::from(position as i32));
            servo.put(addr::PRESENT_VELOCITY, 4, velocity);
            servo.put(addr::PRESENT_PWM, 2, pwm);
            servo.put(addr::REALTIME_TICK, 2, t_ms % 32768);
            servo.put(122, 1, i64::from(velocity != 0));
        }
    }

    /// The index of the servo with `id`.
    fn servo_of(&self, id: u8) -> Option<usize> {
        self.servos.iter().position(|s| s.id() == id)
    }

    /// Takes a valid instruction packet at `now_s`; the status packets go to `out`.
    fn execute(&mut self, now_s: f64, id: u8, inst: u8, params: &[u8], out: &mut Vec<u8>) {
        let broadcast = id == BROADCAST_ID;
        // Which servos this packet is for (their bus watchdogs hear it).
        let listed: [bool; 2] = [0, 1].map(|i| {
            let own = self.servos[i].id();
            broadcast && (inst != instruction::SYNC_READ && inst != instruction::SYNC_WRITE)
                || id == own
                || (inst == instruction::SYNC_READ
                    && params.get(4..).is_some_and(|ids| ids.contains(&own)))
                || (inst == instruction::SYNC_WRITE && sync_write_ids(params).any(|i| i == own))
        });
        for (servo, heard) in self.servos.iter_mut().zip(listed) {
            if heard {
                servo.last_instruction_s = now_s;
            }
        }
        self.refresh_present();
        let status = |out: &mut Vec<u8>, servo: &Servo, number: u8, data: &[u8]| {
            let alert = if servo.hardware_error() != 0 {
                error::ALERT
            } else {
                0
            };
            if let Ok(packet) = Packet::status(servo.id(), alert | number, data) {
                out.extend_from_slice(packet.as_bytes());
            }
        };
        let level = |servo: &Servo| servo.table[usize::from(addr::STATUS_RETURN_LEVEL)];
        match inst {
            instruction::PING => {
                for servo in &self.servos {
                    if broadcast || servo.id() == id {
                        let model = servo.get(addr::MODEL_NUMBER, 2, false) as u16;
                        let [m0, m1] = model.to_le_bytes();
                        status(out, servo, 0, &[m0, m1, FIRMWARE_VERSION]);
                    }
                }
            }
            instruction::READ if !broadcast => {
                let Some(index) = self.servo_of(id) else {
                    return;
                };
                let servo = &self.servos[index];
                if level(servo) < 1 {
                    return;
                }
                match read_params(params).and_then(|(a, l)| self.read(index, a, l)) {
                    Ok(data) => status(out, servo, 0, &data),
                    Err(number) => status(out, servo, number, &[]),
                }
            }
            instruction::WRITE => {
                let (Some(address), Some(data)) = (
                    params.get(..2).map(|a| u16::from_le_bytes([a[0], a[1]])),
                    params.get(2..),
                ) else {
                    if let Some(index) = self.servo_of(id) {
                        status(out, &self.servos[index], error::DATA_LENGTH, &[]);
                    }
                    return;
                };
                for index in 0..2 {
                    if !(broadcast || self.servos[index].id() == id) {
                        continue;
                    }
                    let outcome = self.servos[index].write(address, data);
                    self.note_output(now_s, inst, outcome);
                    if !broadcast && level(&self.servos[index]) >= 2 {
                        status(out, &self.servos[index], outcome.error, &[]);
                    }
                }
            }
            instruction::SYNC_READ if broadcast => {
                let Ok((address, length)) = read_params(params) else {
                    return;
                };
                for &wanted in &params[4..] {
                    let Some(index) = self.servo_of(wanted) else {
                        // A missing device: the ones after it answer anyway (no emulation of
                        // the real bus's wait).
                        continue;
                    };
                    if level(&self.servos[index]) < 1 {
                        continue;
                    }
                    match self.read(index, address, length) {
                        Ok(data) => status(out, &self.servos[index], 0, &data),
                        Err(number) => status(out, &self.servos[index], number, &[]),
                    }
                }
            }
            instruction::SYNC_WRITE if broadcast => {
                let Some(header) = params.get(..4) else {
                    return;
                };
                let address = u16::from_le_bytes([header[0], header[1]]);
                let length = usize::from(u16::from_le_bytes([header[2], header[3]]));
                if length == 0 {
                    return;
                }
                for entry in params[4..].chunks_exact(length + 1) {
                    if let Some(index) = self.servo_of(entry[0]) {
                        let outcome = self.servos[index].write(address, &entry[1..]);
                        self.note_output(now_s, inst, outcome);
                    }
                }
            }
            instruction::REBOOT => {
                for index in 0..2 {
                    if broadcast || self.servos[index].id() == id {
                        let own = self.servos[index].id();
                        self.servos[index].reset(own, &self.spec);
                        // A reboot clears the hardware error; the device starts at its boot goal.
                        if !broadcast {
                            status(out, &self.servos[index], 0, &[]);
                        }
                    }
                }
                self.refresh_present();
            }
            _ => {
                if let Some(index) = self.servo_of(id) {
                    status(out, &self.servos[index], error::INSTRUCTION, &[]);
                }
            }
        }
    }

    /// Records the first write that moved the outputs, or turned the torque on.
    fn note_output(&mut self, now_s: f64, inst: u8, outcome: WriteOutcome) {
        if outcome.error == 0
            && outcome.changed
            && !self.output_seen
            && self.torque_on().iter().any(|t| *t)
        {
            self.output_seen = true;
            self.events.push(DeviceEvent::FirstOutput {
                t_s: now_s,
                command: inst,
                duty: self.output_pwm(),
            });
        }
    }

    /// `length` bytes at `address` of servo `index`, or the error number.
    fn read(&self, index: usize, address: u16, length: u16) -> Result<Vec<u8>, u8> {
        let end = usize::from(address) + usize::from(length);
        if length == 0 || end > usize::from(addr::END) {
            return Err(error::ACCESS);
        }
        if item_at(address).is_none() {
            return Err(error::ACCESS);
        }
        Ok((address..address + length)
            .map(|a| self.servos[index].read_byte(a))
            .collect())
    }
}

/// `[address (2), length (2)]` of a Read or Sync Read.
fn read_params(params: &[u8]) -> Result<(u16, u16), u8> {
    match params.get(..4) {
        Some(p) => Ok((
            u16::from_le_bytes([p[0], p[1]]),
            u16::from_le_bytes([p[2], p[3]]),
        )),
        None => Err(error::DATA_LENGTH),
    }
}

/// The ids a Sync Write's parameters address.
fn sync_write_ids(params: &[u8]) -> impl Iterator<Item = u8> + '_ {
    let length = params
        .get(2..4)
        .map_or(0, |l| usize::from(u16::from_le_bytes([l[0], l[1]])));
    params
        .get(4..)
        .unwrap_or_default()
        .chunks_exact(length + 1)
        .map(|entry| entry[0])
}

impl EmulatedDevice for DynamixelDevice {
    fn advance_to(&mut self, now_s: f64) {
        while self.plant.time_s() + STEP_S <= now_s {
            let t = self.plant.time_s();
            if let Some((at_s, index, bits)) = self.spec.hardware_error
                && !self.hardware_error_raised
                && t >= at_s
            {
                self.hardware_error_raised = true;
                let servo = &mut self.servos[index.min(1)];
                servo.table[usize::from(addr::HARDWARE_ERROR_STATUS)] |= bits;
                if servo.table[usize::from(addr::SHUTDOWN)] & bits != 0 {
                    servo.table[usize::from(addr::TORQUE_ENABLE)] = 0;
                }
                self.events.push(DeviceEvent::FaultInjected {
                    t_s: t,
                    fault: "hardware_error",
                });
            }
            for servo in &mut self.servos {
                let watchdog = servo.table[usize::from(addr::BUS_WATCHDOG)];
                let limit_s = f64::from(watchdog) * xseries::BUS_WATCHDOG_UNIT_S;
                if servo.torque_on()
                    && (1..=127).contains(&watchdog)
                    && t - servo.last_instruction_s > limit_s
                {
                    let before = servo.output_pwm();
                    servo.table[usize::from(addr::BUS_WATCHDOG)] = 0xFF;
                    // Stopped: Goal PWM 0 (read-only until the error is cleared).
                    servo.put(addr::GOAL_PWM, 2, 0);
                    servo.put(addr::PROFILE_ACCELERATION, 4, 0);
                    servo.put(addr::PROFILE_VELOCITY, 4, 0);
                    self.events.push(DeviceEvent::WatchdogStop {
                        t_s: t,
                        id: servo.id(),
                        last_packet_s: servo.last_instruction_s,
                        output_before: before,
                    });
                }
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

    fn on_byte(&mut self, now_s: f64, byte: u8, out: &mut Vec<u8>) {
        if self
            .faults
            .silent_after_s
            .is_some_and(|after| now_s >= after)
        {
            if self.packets > 0 {
                self.events.push(DeviceEvent::FaultInjected {
                    t_s: now_s,
                    fault: "silent",
                });
                self.packets = 0;
            }
            return;
        }
        self.buffer.push(byte);
        loop {
            let start = dxl::find_header(&self.buffer);
            if start > 0 {
                self.buffer.drain(..start);
            }
            let total = match dxl::packet_len(&self.buffer) {
                None => return,
                Some(Ok(total)) => total,
                Some(Err(_)) => {
                    // Not a packet after all: hunt for the next header.
                    self.buffer.drain(..1);
                    continue;
                }
            };
            if self.buffer.len() < total {
                return;
            }
            let mut packet: Vec<u8> = self.buffer.drain(..total).collect();
            self.on_packet(now_s, &mut packet, out);
        }
    }

    fn take_events(&mut self) -> Vec<DeviceEvent> {
        std::mem::take(&mut self.events)
    }

    fn truth(&self) -> TruthRow {
        let state = self.plant.state();
        TruthRow {
            t_s: self.plant.time_s(),
            pose: state.pose,
            velocity: state.velocity,
            voltage_v: self.wheel_voltage_v(),
        }
    }
}

impl DynamixelDevice {
    /// One whole packet (header and length checked).
    fn on_packet(&mut self, now_s: f64, packet: &mut [u8], out: &mut Vec<u8>) {
        let id = packet[4];
        let frame = match dxl::parse(packet) {
            Ok(frame) => frame,
            Err(dxl::FrameError::Crc { .. }) => {
                if let Some(index) = self.servo_of(id)
                    && let Ok(status) = Packet::status(id, error::CRC, &[])
                {
                    let _ = index;
                    out.extend_from_slice(status.as_bytes());
                }
                return;
            }
            Err(_) => return,
        };
        if frame.instruction == instruction::STATUS {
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
        let (inst, fields) = (frame.instruction, frame.fields.to_vec());
        let before = out.len();
        self.execute(now_s, id, inst, &fields, out);
        if out.len() > before {
            self.replies += 1;
            if self.faults.corrupt_every > 0
                && self.replies.is_multiple_of(self.faults.corrupt_every)
                && let Some(last) = out.last_mut()
            {
                *last ^= 0x01;
                self.events.push(DeviceEvent::FaultInjected {
                    t_s: now_s,
                    fault: "corrupt",
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmr_dynamixel::xseries::hardware_error;

    fn device(spec: DynamixelSpec) -> DynamixelDevice {
        DynamixelDevice::on_table_i(spec, Faults::default()).expect("Table I")
    }

    fn send(device: &mut DynamixelDevice, now_s: f64, packet: &Packet) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        for byte in packet.as_bytes() {
            device.on_byte(now_s, *byte, &mut out);
        }
        // Split the answer into status packets.
        let mut statuses = Vec::new();
        let mut rest = out.as_slice();
        while let Some(Ok(len)) = dxl::packet_len(rest) {
            statuses.push(rest[..len].to_vec());
            rest = &rest[len..];
        }
        assert!(rest.is_empty(), "trailing bytes {rest:02X?}");
        statuses
    }

    fn one(device: &mut DynamixelDevice, now_s: f64, packet: &Packet) -> (u8, Vec<u8>) {
        let mut statuses = send(device, now_s, packet);
        assert_eq!(statuses.len(), 1, "{packet:?}");
        let status = dxl::parse_status(&mut statuses[0]).expect("status");
        (status.error, status.params.to_vec())
    }

    #[test]
    fn it_answers_ping_read_and_write_as_the_manual_says() {
        let mut d = device(DynamixelSpec::default());
        assert_eq!(
            one(&mut d, 0.0, &Packet::ping(1)),
            (0, vec![0x24, 0x04, FIRMWARE_VERSION])
        );
        assert_eq!(send(&mut d, 0.0, &Packet::ping(BROADCAST_ID)).len(), 2);
        assert!(send(&mut d, 0.0, &Packet::ping(7)).is_empty(), "no such id");
        let (e, pwm_limit) = one(&mut d, 0.0, &Packet::read(2, addr::PWM_LIMIT, 2));
        assert_eq!((e, pwm_limit), (0, 885u16.to_le_bytes().to_vec()));
        // Booted in PWM mode holding Goal PWM = PWM Limit: the worst the manual allows.
        assert_eq!(d.goal_pwm(), [885, 885]);
        let write = |id, address, data: &[u8]| Packet::write(id, address, data).expect("write");
        assert_eq!(
            one(&mut d, 0.0, &write(1, addr::GOAL_PWM, &0i16.to_le_bytes())).0,
            0
        );
        assert_eq!(
            one(
                &mut d,
                0.0,
                &write(1, addr::GOAL_PWM, &900i16.to_le_bytes())
            )
            .0,
            error::DATA_RANGE
        );
        assert_eq!(
            one(&mut d, 0.0, &write(1, addr::GOAL_PWM, &[1])).0,
            error::DATA_LENGTH
        );
        assert_eq!(
            one(&mut d, 0.0, &write(1, addr::PRESENT_POSITION, &[0; 4])).0,
            error::ACCESS
        );
        assert_eq!(
            one(&mut d, 0.0, &write(1, addr::OPERATING_MODE, &[2])).0,
            error::DATA_RANGE
        );
        assert_eq!(one(&mut d, 0.0, &write(1, addr::TORQUE_ENABLE, &[1])).0, 0);
        assert_eq!(d.torque_on(), [true, false]);
        assert_eq!(
            one(&mut d, 0.0, &write(1, addr::OPERATING_MODE, &[3])).0,
            error::ACCESS,
            "EEPROM while the torque is on"
        );
        assert_eq!(
            one(
                &mut d,
                0.0,
                &Packet::instruction(1, instruction::ACTION, &[]).expect("action")
            )
            .0,
            error::INSTRUCTION
        );
    }

    #[test]
    fn a_mode_change_resets_goal_pwm_to_the_limit() {
        let mut d = device(DynamixelSpec {
            boot_operating_mode: operating_mode::POSITION,
            boot_goal_pwm: Some(0),
            ..DynamixelSpec::default()
        });
        assert_eq!(d.goal_pwm(), [0, 0]);
        let mode = Packet::write(2, addr::OPERATING_MODE, &[operating_mode::PWM]).expect("write");
        assert_eq!(one(&mut d, 0.0, &mode).0, 0);
        assert_eq!(d.goal_pwm(), [0, 885]);
    }

    #[test]
    fn sync_write_drives_sync_read_reads_through_indirect_addresses() {
        let mut d = device(DynamixelSpec {
            boot_goal_pwm: Some(0),
            ..DynamixelSpec::default()
        });
        for id in [1, 2] {
            let torque = Packet::write(id, addr::TORQUE_ENABLE, &[1]).expect("write");
            assert_eq!(one(&mut d, 0.0, &torque).0, 0);
            // Indirect Data 1-2 map Present Velocity's first two bytes... and 3 Hardware Error.
            let map = [128u16, 129, 70]
                .iter()
                .flat_map(|a| a.to_le_bytes())
                .collect::<Vec<_>>();
            let write = Packet::write(id, addr::INDIRECT_ADDRESS_1, &map).expect("write");
            assert_eq!(one(&mut d, 0.0, &write).0, 0);
        }
        let pwm = Packet::sync_write(
            addr::GOAL_PWM,
            &[(1, 442i16.to_le_bytes()), (2, (-442i16).to_le_bytes())],
        )
        .expect("sync write");
        assert!(
            send(&mut d, 0.0, &pwm).is_empty(),
            "Sync Write is never answered"
        );
        assert_eq!(d.output_pwm(), [442, -442]);
        d.advance_to(0.2);
        let mut statuses = send(
            &mut d,
            0.2,
            &Packet::sync_read(addr::INDIRECT_DATA_1, 3, &[2, 1]).expect("sync read"),
        );
        assert_eq!(statuses.len(), 2);
        let first = dxl::parse_status(&mut statuses[0]).expect("status");
        assert_eq!(first.id, 2, "in the order listed");
        let left = i16::from_le_bytes([first.params[0], first.params[1]]);
        assert!(left < 0, "the left wheel turns backwards: {left}");
        let second = dxl::parse_status(&mut statuses[1]).expect("status");
        assert!(i16::from_le_bytes([second.params[0], second.params[1]]) > 0);
        assert_eq!(second.params[2], 0, "no hardware error");
        let turning = d.truth().velocity[1];
        assert!(turning > 0.0, "spinning in place: w = {turning}");
    }

    #[test]
    fn the_bus_watchdog_stops_a_servo_that_hears_nothing() {
        let mut d = device(DynamixelSpec {
            boot_goal_pwm: Some(300),
            ..DynamixelSpec::default()
        });
        for id in [1, 2] {
            one(
                &mut d,
                0.0,
                &Packet::write(id, addr::BUS_WATCHDOG, &[5]).expect("write"),
            );
            one(
                &mut d,
                0.0,
                &Packet::write(id, addr::TORQUE_ENABLE, &[1]).expect("write"),
            );
        }
        d.advance_to(0.09);
        assert_eq!(d.output_pwm(), [300, 300]);
        d.advance_to(0.2);
        assert_eq!(
            d.output_pwm(),
            [0, 0],
            "stopped 100 ms after the last packet"
        );
        let stops: Vec<_> = d
            .take_events()
            .into_iter()
            .filter_map(|e| match e {
                DeviceEvent::WatchdogStop { t_s, .. } => Some(t_s),
                _ => None,
            })
            .collect();
        assert_eq!(stops.len(), 2);
        assert!(stops.iter().all(|t| (0.1..=0.102).contains(t)), "{stops:?}");
        assert_eq!(d.register(0, addr::BUS_WATCHDOG, 1), 0xFF);
        let goal = Packet::write(1, addr::GOAL_PWM, &0i16.to_le_bytes()).expect("write");
        assert_eq!(
            one(&mut d, 0.2, &goal).0,
            error::DATA_RANGE,
            "goals read-only"
        );
        one(
            &mut d,
            0.2,
            &Packet::write(1, addr::BUS_WATCHDOG, &[0]).expect("write"),
        );
        assert_eq!(one(&mut d, 0.2, &goal).0, 0, "cleared by writing 0");
    }

    #[test]
    fn a_hardware_error_raises_the_alert_and_turns_the_torque_off() {
        let mut d = device(DynamixelSpec {
            boot_goal_pwm: Some(100),
            hardware_error: Some((0.05, 1, hardware_error::OVERLOAD)),
            ..DynamixelSpec::default()
        });
        one(
            &mut d,
            0.0,
            &Packet::write(2, addr::TORQUE_ENABLE, &[1]).expect("write"),
        );
        d.advance_to(0.1);
        assert_eq!(d.torque_on(), [false, false]);
        let mut statuses = send(
            &mut d,
            0.1,
            &Packet::read(2, addr::HARDWARE_ERROR_STATUS, 1),
        );
        let status = dxl::parse_status(&mut statuses[0]).expect("status");
        assert!(status.alert());
        assert_eq!(status.params, &[hardware_error::OVERLOAD]);
        let on = Packet::write(2, addr::TORQUE_ENABLE, &[1]).expect("write");
        assert_eq!(one(&mut d, 0.1, &on).0 & !error::ALERT, error::RESULT_FAIL);
        let reboot = Packet::instruction(2, instruction::REBOOT, &[]).expect("reboot");
        assert_eq!(one(&mut d, 0.1, &reboot).0, 0, "a reboot clears it");
    }

    #[test]
    fn a_slipping_wheel_counts_more_than_the_robot_moves() {
        let faults = Faults {
            slip: Some(crate::Slip {
                after_s: 0.1,
                for_s: 0.2,
                wheel: 0,
                ratio: 0.5,
            }),
            ..Faults::default()
        };
        let mut d = DynamixelDevice::on_table_i(
            DynamixelSpec {
                boot_goal_pwm: Some(400),
                ..DynamixelSpec::default()
            },
            faults,
        )
        .expect("Table I");
        for id in [1, 2] {
            one(
                &mut d,
                0.0,
                &Packet::write(id, addr::TORQUE_ENABLE, &[1]).expect("write"),
            );
        }
        d.advance_to(0.5);
        let truth = d.truth();
        assert!(
            truth.pose[2].abs() < 1e-9,
            "the robot drove straight: {truth:?}"
        );
        let mut statuses = send(
            &mut d,
            0.5,
            &Packet::sync_read(addr::PRESENT_POSITION, 4, &[1, 2]).expect("sync read"),
        );
        let right = i32::from_le_bytes(
            dxl::parse_status(&mut statuses[0])
                .expect("status")
                .params
                .try_into()
                .expect("4"),
        );
        let left = i32::from_le_bytes(
            dxl::parse_status(&mut statuses[1])
                .expect("status")
                .params
                .try_into()
                .expect("4"),
        );
        assert!(
            right > left + 10,
            "the right encoder counted the slip: {right} against {left}"
        );
        assert!(
            d.take_events()
                .iter()
                .any(|e| matches!(e, DeviceEvent::FaultInjected { fault: "slip", .. }))
        );
    }

    #[test]
    fn garbage_and_a_bad_crc_are_handled_as_a_servo_does() {
        let mut d = device(DynamixelSpec::default());
        let mut out = Vec::new();
        for byte in [0x00, 0xFF, 0x12] {
            d.on_byte(0.0, byte, &mut out);
        }
        let ping = Packet::ping(1);
        for byte in ping.as_bytes() {
            d.on_byte(0.0, *byte, &mut out);
        }
        assert!(dxl::parse_status(&mut out).is_ok(), "garbage skipped");
        let mut bad = ping.as_bytes().to_vec();
        bad[9] ^= 1;
        let mut out = Vec::new();
        for byte in bad {
            d.on_byte(0.0, byte, &mut out);
        }
        assert_eq!(
            dxl::parse_status(&mut out).expect("status").error,
            error::CRC
        );
    }
}
