//! The controller's sensor watchdog: decides whether a sensor sample may be used, and notices when
//! samples stop coming. Pure (the caller passes the time), allocation-free, unit-tested.
//!
//! A sample is refused when it is non-finite ([`controller_flags::NON_FINITE_INPUT`]) or out of
//! the configured physical range ([`controller_flags::SENSOR_OUT_OF_RANGE`]); the input is stale
//! ([`controller_flags::SENSOR_STALE`]) when no fresh sample arrived for `sensor_timeout_s` on the
//! controller's clock. While faulted the controller outputs its safe command; it resumes after
//! `resume_after_samples` consecutive valid fresh samples.

use serde::{Deserialize, Serialize};
use wmr_model::ParameterError;
use wmr_shared_types::controller_flags;

/// The `[controller.sensor_watchdog]` section. Field names are the TOML keys.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorWatchdogConfig {
    /// No fresh sample for this long makes the input stale, s (> 0). Default 0.01 (10 ticks at
    /// 1 kHz; the host of a VM can stall a vCPU for tens of ms, so lower values raise false alarms).
    pub sensor_timeout_s: f64,
    /// Largest plausible `|x|`, `|y|` of point C, m (> 0). Default 1000.
    pub max_abs_position_m: f64,
    /// Largest plausible `|phi|` (unwrapped heading), rad (> 0). Default 1e6.
    pub max_abs_heading_rad: f64,
    /// Largest plausible `|v|`, m/s (> 0). Default 10.
    pub max_abs_linear_velocity_m_s: f64,
    /// Largest plausible `|w|`, rad/s (> 0). Default 100.
    pub max_abs_angular_velocity_rad_s: f64,
    /// Consecutive valid fresh samples that end a fault (>= 1). Default 1.
    pub resume_after_samples: u32,
}

impl Default for SensorWatchdogConfig {
    fn default() -> Self {
        Self {
            sensor_timeout_s: 0.01,
            max_abs_position_m: 1000.0,
            max_abs_heading_rad: 1e6,
            max_abs_linear_velocity_m_s: 10.0,
            max_abs_angular_velocity_rad_s: 100.0,
            resume_after_samples: 1,
        }
    }
}

impl SensorWatchdogConfig {
    /// Checks every value; errors name the field.
    pub fn validate(&self) -> Result<(), ParameterError> {
        for (field, value) in [
            ("sensor_timeout_s", self.sensor_timeout_s),
            ("max_abs_position_m", self.max_abs_position_m),
            ("max_abs_heading_rad", self.max_abs_heading_rad),
            (
                "max_abs_linear_velocity_m_s",
                self.max_abs_linear_velocity_m_s,
            ),
            (
                "max_abs_angular_velocity_rad_s",
                self.max_abs_angular_velocity_rad_s,
            ),
        ] {
            ParameterError::check_positive(field, value)?;
        }
        if self.resume_after_samples == 0 {
            return Err(ParameterError {
                field: "resume_after_samples",
                value: 0.0,
                allowed: "an integer >= 1",
            });
        }
        Ok(())
    }

    /// The stale timeout, ns.
    pub fn sensor_timeout_ns(&self) -> u64 {
        (self.sensor_timeout_s * 1e9).round() as u64
    }
}

/// A change of the watchdog's state worth an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SensorTransition {
    /// The input became unusable; the reason bits of [`controller_flags`].
    Fault(u32),
    /// Valid fresh samples are back.
    Recovered,
}

/// What the watchdog says about one fresh sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleVerdict {
    /// The sample may be fed to the control law.
    pub usable: bool,
    /// Reason bits (0 when usable) to put in the output's flags.
    pub flags: u32,
    /// A state change, if any.
    pub transition: Option<SensorTransition>,
}

/// The sensor watchdog.
#[derive(Debug, Clone)]
pub struct SensorWatchdog {
    config: SensorWatchdogConfig,
    timeout_ns: u64,
    /// Time the last fresh sample arrived, ns; `None` before the first.
    last_fresh_ns: Option<u64>,
    /// Current fault bits; 0 when healthy.
    fault: u32,
    /// Consecutive valid samples since the fault.
    valid_run: u32,
}

impl SensorWatchdog {
    /// A healthy watchdog that has seen no sample yet (it is never stale before the first one).
    pub fn new(config: &SensorWatchdogConfig) -> Result<Self, ParameterError> {
        config.validate()?;
        Ok(Self {
            config: *config,
            timeout_ns: config.sensor_timeout_ns(),
            last_fresh_ns: None,
            fault: 0,
            valid_run: 0,
        })
    }

    /// Current fault bits (0: healthy).
    pub fn fault(&self) -> u32 {
        self.fault
    }

    /// Range and finiteness check of one measurement: the reason bits, 0 when plausible.
    pub fn check(&self, pose: [f64; 3], velocity: [f64; 2]) -> u32 {
        if !pose.iter().chain(&velocity).all(|x| x.is_finite()) {
            return controller_flags::NON_FINITE_INPUT;
        }
        let c = &self.config;
        let in_range = pose[0].abs() <= c.max_abs_position_m
            && pose[1].abs() <= c.max_abs_position_m
            && pose[2].abs() <= c.max_abs_heading_rad
            && velocity[0].abs() <= c.max_abs_linear_velocity_m_s
            && velocity[1].abs() <= c.max_abs_angular_velocity_rad_s;
        if in_range {
            0
        } else {
            controller_flags::SENSOR_OUT_OF_RANGE
        }
    }

    /// A fresh sample arrived at `now_ns`.
    pub fn on_sample(&mut self, now_ns: u64, pose: [f64; 3], velocity: [f64; 2]) -> SampleVerdict {
        let bad = self.check(pose, velocity);
        self.judge(now_ns, bad)
    }

    /// A sample arrived at `now_ns` that the caller refused before looking at its values, for
    /// `flags` (e.g. [`controller_flags::SENSOR_BAD_HEADER`]): a fault like a bad value.
    pub fn on_refused(&mut self, now_ns: u64, flags: u32) -> SampleVerdict {
        self.judge(now_ns, flags)
    }

    fn judge(&mut self, now_ns: u64, bad: u32) -> SampleVerdict {
        self.last_fresh_ns = Some(now_ns);
        if bad != 0 {
            let entering = self.fault == 0;
            // A stale fault ends with any fresh sample; a bad one replaces it.
            self.fault = bad;
            self.valid_run = 0;
            return SampleVerdict {
                usable: false,
                flags: bad,
                transition: entering.then_some(SensorTransition::Fault(bad)),
            };
        }
        if self.fault == 0 {
            return SampleVerdict {
                usable: true,
                flags: 0,
                transition: None,
            };
        }
        self.valid_run += 1;
        if self.valid_run >= self.config.resume_after_samples {
            self.fault = 0;
            self.valid_run = 0;
            return SampleVerdict {
                usable: true,
                flags: 0,
                transition: Some(SensorTransition::Recovered),
            };
        }
        SampleVerdict {
            usable: false,
            flags: self.fault,
            transition: None,
        }
    }

    /// A wake-up at `now_ns` found no fresh sample: the input turns stale once the timeout passed.
    pub fn on_no_sample(&mut self, now_ns: u64) -> Option<SensorTransition> {
        let last = self.last_fresh_ns?;
        if self.fault & controller_flags::SENSOR_STALE != 0
            || now_ns.saturating_sub(last) <= self.timeout_ns
        {
            return None;
        }
        let entering = self.fault == 0;
        self.fault |= controller_flags::SENSOR_STALE;
        self.valid_run = 0;
        entering.then_some(SensorTransition::Fault(controller_flags::SENSOR_STALE))
    }

    /// Whether the input is stale (no fresh sample for the timeout).
    pub fn is_stale(&self) -> bool {
        self.fault & controller_flags::SENSOR_STALE != 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_refused_header_is_a_fault_that_valid_samples_end() {
        let mut w = SensorWatchdog::new(&SensorWatchdogConfig::default()).unwrap();
        let refused = w.on_refused(1, controller_flags::SENSOR_BAD_HEADER);
        assert!(!refused.usable);
        assert_eq!(refused.flags, controller_flags::SENSOR_BAD_HEADER);
        assert_eq!(
            refused.transition,
            Some(SensorTransition::Fault(controller_flags::SENSOR_BAD_HEADER))
        );
        let ok = w.on_sample(2, [0.0; 3], [0.0; 2]);
        assert!(ok.usable);
        assert_eq!(ok.transition, Some(SensorTransition::Recovered));
    }
    use controller_flags::{NON_FINITE_INPUT, SENSOR_OUT_OF_RANGE, SENSOR_STALE};

    const MS: u64 = 1_000_000;
    const GOOD_POSE: [f64; 3] = [1.0, 2.0, 0.5];
    const GOOD_VEL: [f64; 2] = [0.3, -0.2];

    fn watchdog(resume: u32) -> SensorWatchdog {
        SensorWatchdog::new(&SensorWatchdogConfig {
            resume_after_samples: resume,
            ..SensorWatchdogConfig::default()
        })
        .unwrap()
    }

    #[test]
    fn valid_samples_pass() {
        let mut w = watchdog(1);
        let v = w.on_sample(0, GOOD_POSE, GOOD_VEL);
        assert!(v.usable);
        assert_eq!(v.transition, None);
        assert_eq!(w.fault(), 0);
    }

    #[test]
    fn nan_and_out_of_range_samples_are_refused_at_once_and_recover() {
        let mut w = watchdog(1);
        let v = w.on_sample(0, [f64::NAN, 0.0, 0.0], GOOD_VEL);
        assert!(!v.usable);
        assert_eq!(v.flags, NON_FINITE_INPUT);
        assert_eq!(
            v.transition,
            Some(SensorTransition::Fault(NON_FINITE_INPUT))
        );
        // A second bad sample is no new transition.
        let v = w.on_sample(MS, [1e9, 0.0, 0.0], GOOD_VEL);
        assert_eq!(v.flags, SENSOR_OUT_OF_RANGE);
        assert_eq!(v.transition, None);
        let v = w.on_sample(2 * MS, GOOD_POSE, GOOD_VEL);
        assert!(v.usable);
        assert_eq!(v.transition, Some(SensorTransition::Recovered));
        for (pose, vel) in [
            ([0.0, 1001.0, 0.0], GOOD_VEL),
            ([0.0, 0.0, 2e6], GOOD_VEL),
            (GOOD_POSE, [11.0, 0.0]),
            (GOOD_POSE, [0.0, -101.0]),
            (GOOD_POSE, [f64::INFINITY, 0.0]),
        ] {
            assert_ne!(w.check(pose, vel), 0, "{pose:?} {vel:?}");
        }
    }

    #[test]
    fn resume_needs_the_configured_run_of_valid_samples() {
        let mut w = watchdog(3);
        w.on_sample(0, [f64::NAN; 3], GOOD_VEL);
        assert!(!w.on_sample(MS, GOOD_POSE, GOOD_VEL).usable);
        assert!(!w.on_sample(2 * MS, GOOD_POSE, GOOD_VEL).usable);
        // A bad sample in the run starts it over.
        w.on_sample(3 * MS, [f64::NAN; 3], GOOD_VEL);
        assert!(!w.on_sample(4 * MS, GOOD_POSE, GOOD_VEL).usable);
        assert!(!w.on_sample(5 * MS, GOOD_POSE, GOOD_VEL).usable);
        let v = w.on_sample(6 * MS, GOOD_POSE, GOOD_VEL);
        assert!(v.usable);
        assert_eq!(v.transition, Some(SensorTransition::Recovered));
    }

    #[test]
    fn stale_after_the_timeout_only_and_never_before_the_first_sample() {
        let mut w = watchdog(1);
        assert_eq!(w.on_no_sample(100 * MS), None, "no sample yet: not stale");
        w.on_sample(100 * MS, GOOD_POSE, GOOD_VEL);
        assert_eq!(w.on_no_sample(110 * MS), None, "exactly the timeout");
        assert_eq!(
            w.on_no_sample(110 * MS + 1),
            Some(SensorTransition::Fault(SENSOR_STALE))
        );
        assert!(w.is_stale());
        assert_eq!(w.on_no_sample(200 * MS), None, "one event per fault");
        let v = w.on_sample(201 * MS, GOOD_POSE, GOOD_VEL);
        assert!(v.usable);
        assert_eq!(v.transition, Some(SensorTransition::Recovered));
        assert!(!w.is_stale());
    }

    #[test]
    fn bad_configuration_names_the_field() {
        let e = SensorWatchdog::new(&SensorWatchdogConfig {
            sensor_timeout_s: 0.0,
            ..SensorWatchdogConfig::default()
        })
        .unwrap_err();
        assert_eq!(e.field, "sensor_timeout_s");
        let e = SensorWatchdog::new(&SensorWatchdogConfig {
            resume_after_samples: 0,
            ..SensorWatchdogConfig::default()
        })
        .unwrap_err();
        assert_eq!(e.field, "resume_after_samples");
    }
}
