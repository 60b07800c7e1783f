//! The actuator side's command watchdog: when no fresh command (a new sequence number) has
//! arrived for `command_timeout_s`, the plant holds the last command for `grace_s`, then goes to
//! safe stop (zero voltage, or a braking law), and leaves it only by the re-arm rule. Pure logic on
//! plant ticks, no clock, no allocation.

use serde::{Deserialize, Serialize};

use crate::ParameterError;

/// What the driver applies in safe stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SafeStopLaw {
    /// 0 V on both motors (the default).
    #[default]
    Zero,
    /// `u_i = -brake_gain_v_per_rad_s * omega_i`: an active brake against the wheel speeds.
    Brake,
}

/// The `[plant.watchdog]` section. Field names are the TOML keys.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct WatchdogConfig {
    /// No fresh command for this long starts holding the last one, s (> 0). Default 0.02.
    pub command_timeout_s: f64,
    /// How long the last command is held before safe stop, s (>= 0). Default 0.02.
    pub grace_s: f64,
    /// Consecutive fresh commands (one per tick) that re-arm after a safe stop; 0: only an
    /// explicit re-arm leaves safe stop. Default 10.
    pub rearm_after_commands: u32,
    /// `zero` (default) or `brake`.
    pub safe_stop: SafeStopLaw,
    /// Gain of the `brake` law, V per rad/s of wheel speed (>= 0). Default 0.5.
    pub brake_gain_v_per_rad_s: f64,
    /// Largest plausible commanded voltage `|u_r|`, `|u_l|`, V (> 0). A command beyond it (or
    /// NaN, infinite) is refused like one with a bad header: not applied, flagged, reported.
    /// Default 1000.
    pub max_abs_command_v: f64,
}

impl Default for WatchdogConfig {
    fn default() -> Self {
        Self {
            command_timeout_s: 0.02,
            grace_s: 0.02,
            rearm_after_commands: 10,
            safe_stop: SafeStopLaw::Zero,
            brake_gain_v_per_rad_s: 0.5,
            max_abs_command_v: 1000.0,
        }
    }
}

impl WatchdogConfig {
    /// Checks every value; errors name the field.
    pub fn validate(&self) -> Result<(), ParameterError> {
        ParameterError::check_positive("command_timeout_s", self.command_timeout_s)?;
        ParameterError::check_non_negative("grace_s", self.grace_s)?;
        ParameterError::check_non_negative("brake_gain_v_per_rad_s", self.brake_gain_v_per_rad_s)?;
        ParameterError::check_positive("max_abs_command_v", self.max_abs_command_v)
    }

    /// Whether a commanded voltage pair may be applied: finite and within `max_abs_command_v`.
    pub fn command_is_plausible(&self, voltage_v: [f64; 2]) -> bool {
        voltage_v
            .iter()
            .all(|u| u.is_finite() && u.abs() <= self.max_abs_command_v)
    }
}

/// The watchdog's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchdogState {
    /// Commands are fresh; the last one is applied.
    Armed,
    /// No fresh command for `command_timeout`: the last one is still applied.
    Holding,
    /// Safe stop: the safe-stop law is applied; `fresh` consecutive fresh commands seen so far.
    SafeStop {
        /// Consecutive fresh commands since entering (or since the last gap).
        fresh: u32,
    },
}

/// A state change worth an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchdogTransition {
    /// Started holding the last command.
    Holding,
    /// Entered safe stop `ticks_since_last_command` ticks after the last fresh command.
    SafeStopEntered {
        /// Plant ticks from the last fresh command to the safe stop.
        ticks_since_last_command: u64,
    },
    /// Left safe stop (re-armed).
    SafeStopCleared,
}

/// The command watchdog, on plant ticks.
#[derive(Debug, Clone)]
pub struct CommandWatchdog {
    config: WatchdogConfig,
    timeout_ticks: u64,
    grace_ticks: u64,
    last_fresh_tick: u64,
    state: WatchdogState,
}

impl CommandWatchdog {
    /// A watchdog armed at `start_tick` (the first command is due within the timeout).
    pub fn new(
        config: &WatchdogConfig,
        period_s: f64,
        start_tick: u64,
    ) -> Result<Self, ParameterError> {
        config.validate()?;
        ParameterError::check_positive("period_s", period_s)?;
        let ticks = |s: f64| (s / period_s).round().max(0.0) as u64;
        Ok(Self {
            config: *config,
            timeout_ticks: ticks(config.command_timeout_s).max(1),
            grace_ticks: ticks(config.grace_s),
            last_fresh_tick: start_tick,
            state: WatchdogState::Armed,
        })
    }

    /// The current state.
    pub fn state(&self) -> WatchdogState {
        self.state
    }

    /// Whether the plant is in safe stop.
    pub fn in_safe_stop(&self) -> bool {
        matches!(self.state, WatchdogState::SafeStop { .. })
    }

    /// The timeout and grace in ticks.
    pub fn limits_ticks(&self) -> (u64, u64) {
        (self.timeout_ticks, self.grace_ticks)
    }

    /// Advances to plant tick `tick`; `fresh` says whether a fresh command arrived for it.
    #[inline]
    pub fn update(&mut self, tick: u64, fresh: bool) -> Option<WatchdogTransition> {
        let since = tick.saturating_sub(self.last_fresh_tick);
        if fresh {
            self.last_fresh_tick = tick;
        }
        match self.state {
            WatchdogState::Armed | WatchdogState::Holding if fresh => {
                self.state = WatchdogState::Armed;
                None
            }
            WatchdogState::Armed if since > self.timeout_ticks => {
                self.state = WatchdogState::Holding;
                self.check_safe_stop(since)
                    .or(Some(WatchdogTransition::Holding))
            }
            WatchdogState::Holding => self.check_safe_stop(since),
            WatchdogState::SafeStop { fresh: count } => {
                let count = if fresh { count + 1 } else { 0 };
                let rearm = self.config.rearm_after_commands;
                if rearm > 0 && count >= rearm {
                    self.state = WatchdogState::Armed;
                    Some(WatchdogTransition::SafeStopCleared)
                } else {
                    self.state = WatchdogState::SafeStop { fresh: count };
                    None
                }
            }
            WatchdogState::Armed => None,
        }
    }

    fn check_safe_stop(&mut self, since: u64) -> Option<WatchdogTransition> {
        if since > self.timeout_ticks + self.grace_ticks {
            self.state = WatchdogState::SafeStop { fresh: 0 };
            Some(WatchdogTransition::SafeStopEntered {
                ticks_since_last_command: since,
            })
        } else {
            None
        }
    }

    /// Leaves safe stop on an explicit request (the `rearm_after_commands = 0` rule).
    pub fn rearm(&mut self, tick: u64) -> Option<WatchdogTransition> {
        if self.in_safe_stop() {
            self.state = WatchdogState::Armed;
            self.last_fresh_tick = tick;
            Some(WatchdogTransition::SafeStopCleared)
        } else {
            None
        }
    }

    /// The voltage to request from the driver: the held command unless in safe stop.
    #[inline]
    pub fn output(&self, held_v: [f64; 2], wheel_speed_rad_s: [f64; 2]) -> [f64; 2] {
        match (self.state, self.config.safe_stop) {
            (WatchdogState::SafeStop { .. }, SafeStopLaw::Zero) => [0.0; 2],
            (WatchdogState::SafeStop { .. }, SafeStopLaw::Brake) => {
                let k = self.config.brake_gain_v_per_rad_s;
                [-k * wheel_speed_rad_s[0], -k * wheel_speed_rad_s[1]]
            }
            _ => held_v,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn implausible_commands_are_told_from_plausible_ones() {
        let config = WatchdogConfig::default();
        assert!(config.command_is_plausible([51.7, -1000.0]));
        assert!(!config.command_is_plausible([1000.5, 0.0]));
        assert!(!config.command_is_plausible([f64::NAN, 0.0]));
        assert!(!config.command_is_plausible([0.0, f64::NEG_INFINITY]));
        let bad = WatchdogConfig {
            max_abs_command_v: 0.0,
            ..config
        };
        assert_eq!(bad.validate().unwrap_err().field, "max_abs_command_v");
    }

    fn watchdog(rearm: u32) -> CommandWatchdog {
        let config = WatchdogConfig {
            command_timeout_s: 0.005,
            grace_s: 0.003,
            rearm_after_commands: rearm,
            ..WatchdogConfig::default()
        };
        CommandWatchdog::new(&config, 0.001, 0).unwrap()
    }

    #[test]
    fn holds_then_safe_stops_after_timeout_plus_grace() {
        let mut w = watchdog(3);
        assert_eq!(w.limits_ticks(), (5, 3));
        for tick in 0..=10 {
            assert_eq!(w.update(tick, true), None);
        }
        // Last fresh command at tick 10; ticks 11..=15 are within the timeout.
        for tick in 11..=15 {
            assert_eq!(w.update(tick, false), None, "tick {tick}");
        }
        assert_eq!(w.update(16, false), Some(WatchdogTransition::Holding));
        assert_eq!(w.output([3.0, 4.0], [0.0; 2]), [3.0, 4.0]);
        for tick in 17..=18 {
            assert_eq!(w.update(tick, false), None);
        }
        assert_eq!(
            w.update(19, false),
            Some(WatchdogTransition::SafeStopEntered {
                ticks_since_last_command: 9
            })
        );
        assert!(w.in_safe_stop());
        assert_eq!(w.output([3.0, 4.0], [10.0, -10.0]), [0.0, 0.0]);
    }

    #[test]
    fn holding_recovers_on_a_fresh_command_without_safe_stop() {
        let mut w = watchdog(3);
        for tick in 1..=6 {
            w.update(tick, false);
        }
        assert_eq!(w.state(), WatchdogState::Holding);
        assert_eq!(w.update(7, true), None);
        assert_eq!(w.state(), WatchdogState::Armed);
    }

    #[test]
    fn rearms_after_n_consecutive_fresh_commands_only() {
        let mut w = watchdog(3);
        for tick in 1..=9 {
            w.update(tick, false);
        }
        assert!(w.in_safe_stop());
        assert_eq!(w.update(10, true), None);
        assert_eq!(w.update(11, true), None);
        assert_eq!(w.update(12, false), None, "a gap restarts the count");
        assert_eq!(w.update(13, true), None);
        assert_eq!(w.update(14, true), None);
        assert_eq!(
            w.update(15, true),
            Some(WatchdogTransition::SafeStopCleared)
        );
        assert_eq!(w.state(), WatchdogState::Armed);
    }

    #[test]
    fn explicit_rearm_rule() {
        let mut w = watchdog(0);
        for tick in 1..=9 {
            w.update(tick, false);
        }
        for tick in 10..100 {
            assert_eq!(w.update(tick, true), None);
        }
        assert!(w.in_safe_stop());
        assert_eq!(w.rearm(100), Some(WatchdogTransition::SafeStopCleared));
        assert!(!w.in_safe_stop());
    }

    #[test]
    fn brake_law_opposes_the_wheels() {
        let config = WatchdogConfig {
            safe_stop: SafeStopLaw::Brake,
            brake_gain_v_per_rad_s: 0.5,
            ..WatchdogConfig::default()
        };
        let mut w = CommandWatchdog::new(&config, 0.001, 0).unwrap();
        for tick in 1..=50 {
            w.update(tick, false);
        }
        assert_eq!(w.output([9.0, 9.0], [4.0, -2.0]), [-2.0, 1.0]);
    }

    #[test]
    fn bad_values_name_their_field() {
        let bad = WatchdogConfig {
            command_timeout_s: 0.0,
            ..WatchdogConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "command_timeout_s");
        let bad = WatchdogConfig {
            grace_s: f64::NAN,
            ..WatchdogConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "grace_s");
    }
}
