//! The safety envelope: the limits of voltage, wheel speed and robot speed that the loop driving
//! the motors enforces whatever the controller, its run-time parameters or a mission ask for,
//! like a drive's safely-limited speed. It is set only in the scenario file (`[envelope]`); no
//! request changes it while the robot runs. Leaving it is a latched safe stop: only an explicit
//! re-arm, with the robot back inside the envelope, clears it (automatic re-arm never does).
//! Pure logic, no clock, no allocation.

use serde::{Deserialize, Serialize};

use crate::{ParameterError, RobotParams};

/// How much faster than the reference's fastest wheel the default wheel-speed limit is.
pub const DEFAULT_SPEED_MARGIN: f64 = 2.0;

/// How much faster than the no-load wheel speed at the driver's limit the default wheel-speed
/// limit may be (the robot cannot drive itself faster; a slope or a push can).
pub const DRIVER_SPEED_MARGIN: f64 = 1.2;

/// The `[envelope]` section as written in a file: every key optional; an absent key takes the
/// default derived from the robot, the driver limit and the scenario's reference
/// ([`EnvelopeConfig::resolve`]). A loaded scenario holds every key resolved, so that its
/// `scenario.toml` records the envelope that ran.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvelopeConfig {
    /// Largest `|u_r|`, `|u_l|` the drive applies, V (> 0). Default: the driver's
    /// `actuator.voltage_limit_v`; without one, the back-EMF `k_e N omega_max` at the
    /// wheel-speed limit.
    pub max_voltage_v: Option<f64>,
    /// Largest `|omega_r|`, `|omega_l|`, rad/s (> 0). Default: 2 x the fastest wheel speed of the
    /// scenario's reference (`(|v_d| + b max|w_d|) / r`), and at most 1.2 x the no-load wheel
    /// speed at the driver's limit (`voltage_limit_v / (k_e N)`) when there is one.
    pub max_wheel_speed_rad_s: Option<f64>,
    /// Largest `|v|`, the robot's forward speed, m/s (> 0). Default: `r x max_wheel_speed_rad_s`
    /// (what the wheel limit allows).
    pub max_speed_m_s: Option<f64>,
}

/// The envelope in force: every limit resolved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyEnvelope {
    /// Largest `|u|` per motor, V.
    pub max_voltage_v: f64,
    /// Largest `|omega|` per wheel, rad/s.
    pub max_wheel_speed_rad_s: f64,
    /// Largest `|v|`, m/s.
    pub max_speed_m_s: f64,
}

/// Which limit of the envelope was left.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EnvelopeLimit {
    /// A commanded voltage beyond `max_voltage_v` (or not finite).
    Voltage = 1,
    /// A wheel faster than `max_wheel_speed_rad_s`.
    WheelSpeed = 2,
    /// The robot faster than `max_speed_m_s`.
    RobotSpeed = 3,
}

impl EnvelopeLimit {
    /// Decodes the raw value; `None` for an unknown one.
    pub fn from_raw(raw: u32) -> Option<Self> {
        Some(match raw {
            1 => Self::Voltage,
            2 => Self::WheelSpeed,
            3 => Self::RobotSpeed,
            _ => return None,
        })
    }

    /// The limit's key in `[envelope]`.
    pub fn key(self) -> &'static str {
        match self {
            Self::Voltage => "max_voltage_v",
            Self::WheelSpeed => "max_wheel_speed_rad_s",
            Self::RobotSpeed => "max_speed_m_s",
        }
    }
}

/// A value that left the envelope.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvelopeBreach {
    /// The limit left.
    pub limit: EnvelopeLimit,
    /// The value seen (V, rad/s or m/s; signed as measured).
    pub value: f64,
    /// The limit's value.
    pub bound: f64,
}

impl EnvelopeConfig {
    /// The envelope in force for `robot` driven through a driver limited to `driver_limit_v`
    /// (none: unlimited), following a reference whose fastest wheel turns at
    /// `reference_wheel_speed_rad_s`. Every key given is checked (> 0, finite) and kept.
    pub fn resolve(
        &self,
        robot: &RobotParams,
        driver_limit_v: Option<f64>,
        reference_wheel_speed_rad_s: f64,
    ) -> Result<SafetyEnvelope, ParameterError> {
        for (field, value) in [
            ("max_voltage_v", self.max_voltage_v),
            ("max_wheel_speed_rad_s", self.max_wheel_speed_rad_s),
            ("max_speed_m_s", self.max_speed_m_s),
        ] {
            if let Some(value) = value {
                ParameterError::check_positive(field, value)?;
            }
        }
        let back_emf_per_wheel_rad_s = robot.k_e_v_s_rad * robot.gear_ratio;
        let wheel = self.max_wheel_speed_rad_s.unwrap_or_else(|| {
            let from_reference = DEFAULT_SPEED_MARGIN * reference_wheel_speed_rad_s.abs();
            match driver_limit_v {
                Some(limit) => {
                    from_reference.min(DRIVER_SPEED_MARGIN * limit / back_emf_per_wheel_rad_s)
                }
                None => from_reference,
            }
        });
        ParameterError::check_positive("max_wheel_speed_rad_s", wheel)?;
        let voltage = self
            .max_voltage_v
            .or(driver_limit_v)
            .unwrap_or(back_emf_per_wheel_rad_s * wheel);
        let speed = self.max_speed_m_s.unwrap_or(robot.r_m * wheel);
        ParameterError::check_positive("max_voltage_v", voltage)?;
        ParameterError::check_positive("max_speed_m_s", speed)?;
        Ok(SafetyEnvelope {
            max_voltage_v: voltage,
            max_wheel_speed_rad_s: wheel,
            max_speed_m_s: speed,
        })
    }
}

impl From<SafetyEnvelope> for EnvelopeConfig {
    fn from(envelope: SafetyEnvelope) -> Self {
        Self {
            max_voltage_v: Some(envelope.max_voltage_v),
            max_wheel_speed_rad_s: Some(envelope.max_wheel_speed_rad_s),
            max_speed_m_s: Some(envelope.max_speed_m_s),
        }
    }
}

impl SafetyEnvelope {
    /// The first limit a command `voltage_v` leaves (a non-finite voltage leaves the voltage
    /// limit), if any.
    #[inline]
    pub fn check_command(&self, voltage_v: [f64; 2]) -> Option<EnvelopeBreach> {
        voltage_v
            .into_iter()
            .find(|u| !(u.is_finite() && u.abs() <= self.max_voltage_v))
            .map(|value| EnvelopeBreach {
                limit: EnvelopeLimit::Voltage,
                value,
                bound: self.max_voltage_v,
            })
    }

    /// The first limit the robot's motion leaves (`wheel_speed_rad_s` `[omega_r, omega_l]`,
    /// `velocity` `[v, w]`; a non-finite speed leaves it), if any.
    #[inline]
    pub fn check_motion(
        &self,
        wheel_speed_rad_s: [f64; 2],
        velocity: [f64; 2],
    ) -> Option<EnvelopeBreach> {
        let outside = |value: f64, bound: f64| !(value.is_finite() && value.abs() <= bound);
        if let Some(value) = wheel_speed_rad_s
            .into_iter()
            .find(|w| outside(*w, self.max_wheel_speed_rad_s))
        {
            return Some(EnvelopeBreach {
                limit: EnvelopeLimit::WheelSpeed,
                value,
                bound: self.max_wheel_speed_rad_s,
            });
        }
        outside(velocity[0], self.max_speed_m_s).then_some(EnvelopeBreach {
            limit: EnvelopeLimit::RobotSpeed,
            value: velocity[0],
            bound: self.max_speed_m_s,
        })
    }

    /// `voltage_v` clamped into the voltage limit (NaN stays NaN: the driver makes it 0 V).
    #[inline]
    pub fn clamp_voltage(&self, voltage_v: [f64; 2]) -> [f64; 2] {
        voltage_v.map(|u| u.clamp(-self.max_voltage_v, self.max_voltage_v))
    }
}

/// The envelope as the drive loop and the simulator apply it each tick: the command is checked
/// before it is applied and the motion after each tick; the first breach latches a stop (0 V)
/// that only [`EnvelopeGuard::clear`] lifts, and only with the robot back inside.
#[derive(Debug, Clone)]
pub struct EnvelopeGuard {
    envelope: SafetyEnvelope,
    tripped: Option<EnvelopeBreach>,
    breaches: u64,
}

impl EnvelopeGuard {
    /// A guard of `envelope`, not tripped.
    pub fn new(envelope: SafetyEnvelope) -> Self {
        Self {
            envelope,
            tripped: None,
            breaches: 0,
        }
    }

    /// The envelope in force.
    pub fn envelope(&self) -> &SafetyEnvelope {
        &self.envelope
    }

    /// The breach that tripped the guard, while it is tripped.
    pub fn tripped(&self) -> Option<EnvelopeBreach> {
        self.tripped
    }

    /// Breaches so far (each one a stop).
    pub fn breaches(&self) -> u64 {
        self.breaches
    }

    /// Checks a command about to be applied: the first breach trips the guard and is returned
    /// (once: a tripped guard reports nothing new).
    #[inline]
    pub fn on_command(&mut self, voltage_v: [f64; 2]) -> Option<EnvelopeBreach> {
        let breach = self.envelope.check_command(voltage_v)?;
        self.trip(breach)
    }

    /// Checks the robot's motion after a tick, as [`Self::on_command`].
    #[inline]
    pub fn on_motion(
        &mut self,
        wheel_speed_rad_s: [f64; 2],
        velocity: [f64; 2],
    ) -> Option<EnvelopeBreach> {
        let breach = self.envelope.check_motion(wheel_speed_rad_s, velocity)?;
        self.trip(breach)
    }

    fn trip(&mut self, breach: EnvelopeBreach) -> Option<EnvelopeBreach> {
        if self.tripped.is_some() {
            return None;
        }
        self.tripped = Some(breach);
        self.breaches += 1;
        Some(breach)
    }

    /// The voltage to apply for `request_v`: 0 V while tripped, else the request.
    #[inline]
    pub fn gate(&self, request_v: [f64; 2]) -> [f64; 2] {
        if self.tripped.is_some() {
            [0.0; 2]
        } else {
            request_v
        }
    }

    /// Lifts the latch on an explicit re-arm, when the robot's motion is inside the envelope.
    /// Returns the breach that keeps it tripped otherwise.
    pub fn clear(
        &mut self,
        wheel_speed_rad_s: [f64; 2],
        velocity: [f64; 2],
    ) -> Result<(), EnvelopeBreach> {
        if let Some(breach) = self.envelope.check_motion(wheel_speed_rad_s, velocity) {
            return Err(breach);
        }
        self.tripped = None;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's reference: v_d = 0.3 m/s, |w_d| <= 0.1 rad/s: (0.3 + 0.09 x 0.1) / 0.03.
    const PAPER_WHEEL_RAD_S: f64 = 10.3;

    #[test]
    fn defaults_follow_the_robot_the_driver_and_the_reference() {
        let robot = RobotParams::table_i();
        let paper = EnvelopeConfig::default()
            .resolve(&robot, None, PAPER_WHEEL_RAD_S)
            .unwrap();
        assert!((paper.max_wheel_speed_rad_s - 20.6).abs() < 1e-9);
        assert!((paper.max_speed_m_s - 0.618).abs() < 1e-9);
        // k_e N = 4.86 V per rad/s of wheel: about 100 V, not 1000.
        assert!((paper.max_voltage_v - 4.86 * 20.6).abs() < 1e-9);
        // A 24 V driver: its voltage, and at most 1.2 x its no-load speed (24 / 4.86 rad/s).
        let driver = EnvelopeConfig::default()
            .resolve(&robot, Some(24.0), PAPER_WHEEL_RAD_S)
            .unwrap();
        assert_eq!(driver.max_voltage_v, 24.0);
        assert!((driver.max_wheel_speed_rad_s - 1.2 * 24.0 / 4.86).abs() < 1e-9);
        // A key given is kept; a bad one names its field.
        let given = EnvelopeConfig {
            max_speed_m_s: Some(0.4),
            ..EnvelopeConfig::default()
        }
        .resolve(&robot, None, PAPER_WHEEL_RAD_S)
        .unwrap();
        assert_eq!(given.max_speed_m_s, 0.4);
        let bad = EnvelopeConfig {
            max_voltage_v: Some(-1.0),
            ..EnvelopeConfig::default()
        };
        assert_eq!(
            bad.resolve(&robot, None, PAPER_WHEEL_RAD_S)
                .unwrap_err()
                .field,
            "max_voltage_v"
        );
        let standing = EnvelopeConfig::default().resolve(&robot, None, 0.0);
        assert_eq!(standing.unwrap_err().field, "max_wheel_speed_rad_s");
    }

    fn guard() -> EnvelopeGuard {
        EnvelopeGuard::new(SafetyEnvelope {
            max_voltage_v: 60.0,
            max_wheel_speed_rad_s: 20.0,
            max_speed_m_s: 0.5,
        })
    }

    #[test]
    fn a_breach_latches_zero_volts_until_an_explicit_clear_inside() {
        let mut g = guard();
        assert_eq!(g.on_command([59.9, -60.0]), None);
        assert_eq!(g.on_motion([19.9, -19.9], [0.49, 0.0]), None);
        assert_eq!(g.gate([10.0, 10.0]), [10.0, 10.0]);
        let breach = g.on_command([4874.0, 0.0]).expect("a breach");
        assert_eq!(breach.limit, EnvelopeLimit::Voltage);
        assert_eq!((breach.value, breach.bound), (4874.0, 60.0));
        assert_eq!(g.gate([10.0, 10.0]), [0.0; 2]);
        assert_eq!(g.on_motion([25.0, 0.0], [0.1, 0.0]), None, "reported once");
        // Still too fast: the latch stays.
        let kept = g.clear([25.0, 0.0], [0.1, 0.0]).unwrap_err();
        assert_eq!(kept.limit, EnvelopeLimit::WheelSpeed);
        assert!(g.tripped().is_some());
        g.clear([1.0, 1.0], [0.03, 0.0]).unwrap();
        assert_eq!(g.gate([10.0, 10.0]), [10.0, 10.0]);
        assert_eq!(g.breaches(), 1);
    }

    #[test]
    fn every_limit_is_seen_and_non_finite_values_are_outside() {
        let g = guard();
        let e = g.envelope();
        assert_eq!(
            e.check_command([f64::NAN, 0.0]).unwrap().limit,
            EnvelopeLimit::Voltage
        );
        assert_eq!(
            e.check_motion([0.0, -20.5], [0.0, 0.0]).unwrap().value,
            -20.5
        );
        let fast = e.check_motion([15.0, 15.0], [-0.6, 0.0]).unwrap();
        assert_eq!(fast.limit, EnvelopeLimit::RobotSpeed);
        assert!(e.check_motion([f64::INFINITY, 0.0], [0.0, 0.0]).is_some());
        assert_eq!(e.clamp_voltage([100.0, -100.0]), [60.0, -60.0]);
        for limit in [
            EnvelopeLimit::Voltage,
            EnvelopeLimit::WheelSpeed,
            EnvelopeLimit::RobotSpeed,
        ] {
            assert_eq!(EnvelopeLimit::from_raw(limit as u32), Some(limit));
        }
        assert_eq!(EnvelopeLimit::from_raw(9), None);
    }
}
