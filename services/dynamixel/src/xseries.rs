//! The DYNAMIXEL X-series control table (e-Manual, XL430-W250 "Control Table"; XM430 and XC430
//! share the addresses this stack uses) and its units.

/// Control table addresses.
pub mod address {
    /// Model Number (2, R).
    pub const MODEL_NUMBER: u16 = 0;
    /// Firmware Version (1, R).
    pub const FIRMWARE_VERSION: u16 = 6;
    /// ID (1, RW, EEPROM).
    pub const ID: u16 = 7;
    /// Baud Rate (1, RW, EEPROM): see [`super::baud_of`].
    pub const BAUD_RATE: u16 = 8;
    /// Return Delay Time (1, RW, EEPROM), 2 us units.
    pub const RETURN_DELAY_TIME: u16 = 9;
    /// Drive Mode (1, RW, EEPROM).
    pub const DRIVE_MODE: u16 = 10;
    /// Operating Mode (1, RW, EEPROM): see [`super::operating_mode`].
    pub const OPERATING_MODE: u16 = 11;
    /// Temperature Limit (1, RW, EEPROM), degC.
    pub const TEMPERATURE_LIMIT: u16 = 31;
    /// Max Voltage Limit (2, RW, EEPROM), 0.1 V.
    pub const MAX_VOLTAGE_LIMIT: u16 = 32;
    /// Min Voltage Limit (2, RW, EEPROM), 0.1 V.
    pub const MIN_VOLTAGE_LIMIT: u16 = 34;
    /// PWM Limit (2, RW, EEPROM), 0 to 885.
    pub const PWM_LIMIT: u16 = 36;
    /// Velocity Limit (4, RW, EEPROM), 0.229 rev/min.
    pub const VELOCITY_LIMIT: u16 = 44;
    /// Shutdown (1, RW, EEPROM): the hardware errors that turn the torque off.
    pub const SHUTDOWN: u16 = 63;
    /// Torque Enable (1, RW): 1 on. EEPROM items are writable only while it is 0.
    pub const TORQUE_ENABLE: u16 = 64;
    /// LED (1, RW).
    pub const LED: u16 = 65;
    /// Status Return Level (1, RW): 0 Ping only, 1 Ping and Read, 2 all.
    pub const STATUS_RETURN_LEVEL: u16 = 68;
    /// Hardware Error Status (1, R): see [`super::hardware_error`].
    pub const HARDWARE_ERROR_STATUS: u16 = 70;
    /// Bus Watchdog (1, RW): 0 off (and clears its error), 1 to 127 x 20 ms, -1 (0xFF) its error.
    pub const BUS_WATCHDOG: u16 = 98;
    /// Goal PWM (2, RW), -PWM Limit to PWM Limit.
    pub const GOAL_PWM: u16 = 100;
    /// Goal Velocity (4, RW).
    pub const GOAL_VELOCITY: u16 = 104;
    /// Profile Acceleration (4, RW).
    pub const PROFILE_ACCELERATION: u16 = 108;
    /// Profile Velocity (4, RW).
    pub const PROFILE_VELOCITY: u16 = 112;
    /// Goal Position (4, RW).
    pub const GOAL_POSITION: u16 = 116;
    /// Realtime Tick (2, R), ms.
    pub const REALTIME_TICK: u16 = 120;
    /// Present PWM (2, R).
    pub const PRESENT_PWM: u16 = 124;
    /// Present Load (2, R), 0.1 %.
    pub const PRESENT_LOAD: u16 = 126;
    /// Present Velocity (4, R), 0.229 rev/min.
    pub const PRESENT_VELOCITY: u16 = 128;
    /// Present Position (4, R), pulses (4096 per revolution).
    pub const PRESENT_POSITION: u16 = 132;
    /// Present Input Voltage (2, R), 0.1 V.
    pub const PRESENT_INPUT_VOLTAGE: u16 = 144;
    /// Present Temperature (1, R), degC.
    pub const PRESENT_TEMPERATURE: u16 = 146;
    /// Indirect Address 1 (2, RW; 28 of them, 2 bytes apart): the address Indirect Data 1 maps.
    pub const INDIRECT_ADDRESS_1: u16 = 168;
    /// Indirect Data 1 (1, RW; 28 of them): the byte at the address Indirect Address 1 holds.
    pub const INDIRECT_DATA_1: u16 = 224;
    /// Indirect Address 29 (2, RW; 29 to 56).
    pub const INDIRECT_ADDRESS_29: u16 = 578;
    /// Indirect Data 29 (1, RW; 29 to 56).
    pub const INDIRECT_DATA_29: u16 = 634;
    /// One past the last address.
    pub const END: u16 = 662;
}

/// Operating Mode values.
pub mod operating_mode {
    /// Velocity control.
    pub const VELOCITY: u8 = 1;
    /// Position control (the factory default).
    pub const POSITION: u8 = 3;
    /// Extended position control (multi-turn).
    pub const EXTENDED_POSITION: u8 = 4;
    /// PWM control (voltage control): Goal PWM drives the motor.
    pub const PWM: u8 = 16;
}

/// Hardware Error Status bits (and the Shutdown item's).
pub mod hardware_error {
    /// Input voltage out of the Min/Max Voltage Limits.
    pub const INPUT_VOLTAGE: u8 = 0x01;
    /// Internal temperature above the Temperature Limit.
    pub const OVERHEATING: u8 = 0x04;
    /// Motor encoder malfunction.
    pub const MOTOR_ENCODER: u8 = 0x08;
    /// Electrical shock, or not enough power to operate the motor.
    pub const ELECTRICAL_SHOCK: u8 = 0x10;
    /// Persistent load beyond the maximum output.
    pub const OVERLOAD: u8 = 0x20;

    /// The manual's name of the most serious error set in `bits`.
    pub const fn reason(bits: u8) -> &'static str {
        if bits & OVERLOAD != 0 {
            "overload error"
        } else if bits & ELECTRICAL_SHOCK != 0 {
            "electrical shock error"
        } else if bits & OVERHEATING != 0 {
            "overheating error"
        } else if bits & MOTOR_ENCODER != 0 {
            "motor encoder error"
        } else if bits & INPUT_VOLTAGE != 0 {
            "input voltage error"
        } else {
            "hardware error"
        }
    }
}

/// Goal PWM's full scale (PWM Limit's largest value): 885 is 100 % (0.113 % per unit).
pub const PWM_FULL_SCALE: u16 = 885;

/// Present Velocity's unit, rev/min.
pub const VELOCITY_UNIT_RPM: f64 = 0.229;

/// Present Position's pulses per output revolution.
pub const PULSES_PER_REV: f64 = 4096.0;

/// Present Input Voltage's unit, V.
pub const VOLTAGE_UNIT_V: f64 = 0.1;

/// Bus Watchdog's unit, s.
pub const BUS_WATCHDOG_UNIT_S: f64 = 0.020;

/// Return Delay Time's unit, s.
pub const RETURN_DELAY_UNIT_S: f64 = 2e-6;

/// The Model Number of the XL430-W250 (as on a TurtleBot3 Burger).
pub const MODEL_XL430_W250: u16 = 1060;

/// The Model Number of the XM430-W210 (the Protocol 2.0 page's examples).
pub const MODEL_XM430_W210: u16 = 1030;

/// The Baud Rate item's values, as bits per second (value 0 to 7).
pub const BAUD_RATES: [u32; 8] = [
    9_600, 57_600, 115_200, 1_000_000, 2_000_000, 3_000_000, 4_000_000, 4_500_000,
];

/// The bits per second of a Baud Rate value, `None` for a value the table lacks.
pub fn baud_of(value: u8) -> Option<u32> {
    BAUD_RATES.get(usize::from(value)).copied()
}

/// Present Velocity (0.229 rev/min units) as rad/s.
pub fn velocity_rad_s(raw: i32) -> f64 {
    f64::from(raw) * VELOCITY_UNIT_RPM * core::f64::consts::TAU / 60.0
}

/// The Goal PWM for `voltage_v` from a `supply_v` supply, clamped to `+-pwm_limit`; 0 for a
/// non-finite voltage or supply.
pub fn goal_pwm_for(voltage_v: f64, supply_v: f64, pwm_limit: u16) -> i16 {
    if !(voltage_v.is_finite() && supply_v.is_finite() && supply_v > 0.0) {
        return 0;
    }
    let limit = f64::from(pwm_limit.min(PWM_FULL_SCALE));
    (voltage_v / supply_v * f64::from(PWM_FULL_SCALE))
        .round()
        .clamp(-limit, limit) as i16
}

/// The voltage a Goal PWM applies from a `supply_v` supply, V.
pub fn voltage_of_pwm(pwm: i16, supply_v: f64) -> f64 {
    f64::from(pwm) / f64::from(PWM_FULL_SCALE) * supply_v
}
