//! The actuator side's command watchdog: when no fresh command (a new sequence number) has
//! arrived for `command_timeout_s`, the plant holds the last command for `grace_s`, then goes to
//! safe stop (zero voltage, or a braking law), and leaves it only by the re-arm rule. A re-arm
//! needs fresh commands inside the normal envelope (`rearm_max_command_v`), and for
//! `rearm_ramp_s` after it the applied voltage ramps (its rate of change is limited to
//! `rearm_slew_v_per_s`). Pure logic on plant ticks, no clock, no allocation.

use serde::{Deserialize, Serialize};

use crate::ParameterError;

/// How far beyond the envelope's voltage limit a command is taken for a corrupted sample rather
/// than a controller asking too much (the default `max_abs_command_v`): no law means ten times
/// what the drive may ever apply.
pub const PLAUSIBLE_TO_ENVELOPE: f64 = 10.0;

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
    /// NaN, infinite) is a corrupted sample, refused like one with a bad header: not applied,
    /// flagged, reported. Default: [`PLAUSIBLE_TO_ENVELOPE`] x the `[envelope]`'s
    /// `max_voltage_v`; a finite command between the envelope's limit and this one is an
    /// envelope stop, not a refusal.
    pub max_abs_command_v: Option<f64>,
    /// Largest `|u_r|`, `|u_l|` of a command the plant re-arms onto, V (> 0): in safe stop, only
    /// fresh commands within it count towards `rearm_after_commands`, and an explicit re-arm
    /// onto a larger one is refused. Default 12 (a controller that follows the plant's safe stop
    /// sends 0 V while it lasts).
    pub rearm_max_command_v: f64,
    /// How long after a re-arm the applied voltage ramps, s (>= 0; 0: no ramp). Default 0.5.
    pub rearm_ramp_s: f64,
    /// The ramp: during `rearm_ramp_s` after a re-arm, the applied voltage changes by at most
    /// this much per second from the safe-stop output, V/s (> 0). Default 1000 (1 V per 1 ms
    /// tick: 0 to 50 V in 50 ms; a command that jumps to 1000 V would take a whole second).
    pub rearm_slew_v_per_s: f64,
}

impl Default for WatchdogConfig {
    fn default() -> Self {
        Self {
            command_timeout_s: 0.02,
            grace_s: 0.02,
            rearm_after_commands: 10,
            safe_stop: SafeStopLaw::Zero,
            brake_gain_v_per_rad_s: 0.5,
            max_abs_command_v: None,
            rearm_max_command_v: 12.0,
            rearm_ramp_s: 0.5,
            rearm_slew_v_per_s: 1000.0,
        }
    }
}

impl WatchdogConfig {
    /// Checks every value; errors name the field.
    pub fn validate(&self) -> Result<(), ParameterError> {
        ParameterError::check_positive("command_timeout_s", self.command_timeout_s)?;
        ParameterError::check_non_negative("grace_s", self.grace_s)?;
        ParameterError::check_non_negative("brake_gain_v_per_rad_s", self.brake_gain_v_per_rad_s)?;
        if let Some(limit) = self.max_abs_command_v {
            ParameterError::check_positive("max_abs_command_v", limit)?;
        }
        ParameterError::check_positive("rearm_max_command_v", self.rearm_max_command_v)?;
        ParameterError::check_non_negative("rearm_ramp_s", self.rearm_ramp_s)?;
        ParameterError::check_positive("rearm_slew_v_per_s", self.rearm_slew_v_per_s)
    }

    /// Whether a command is inside the envelope the plant re-arms onto.
    pub fn command_allows_rearm(&self, voltage_v: [f64; 2]) -> bool {
        voltage_v
            .iter()
            .all(|u| u.is_finite() && u.abs() <= self.rearm_max_command_v)
    }

    /// The plausibility bound for a drive whose envelope allows `envelope_max_voltage_v`:
    /// `max_abs_command_v`, or [`PLAUSIBLE_TO_ENVELOPE`] times the envelope's limit.
    pub fn plausible_command_v(&self, envelope_max_voltage_v: f64) -> f64 {
        self.max_abs_command_v
            .unwrap_or(PLAUSIBLE_TO_ENVELOPE * envelope_max_voltage_v)
    }

    /// Whether a commanded voltage pair is plausible (not a corrupted sample): finite and
    /// within `bound_v` ([`Self::plausible_command_v`]).
    pub fn command_is_plausible(voltage_v: [f64; 2], bound_v: f64) -> bool {
        voltage_v
            .iter()
            .all(|u| u.is_finite() && u.abs() <= bound_v)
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

/// Why an explicit re-arm was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RearmRefusal {
    /// The plant is not in safe stop.
    NotInSafeStop,
    /// No fresh command arrived within `command_timeout_s`: nobody is driving.
    NoFreshCommand,
    /// The newest command is outside `rearm_max_command_v`.
    CommandOutsideEnvelope,
}

/// The command watchdog, on plant ticks.
#[derive(Debug, Clone)]
pub struct CommandWatchdog {
    config: WatchdogConfig,
    timeout_ticks: u64,
    grace_ticks: u64,
    ramp_ticks: u64,
    /// Largest change of the applied voltage per tick during the ramp, V.
    ramp_step_v: f64,
    last_fresh_tick: u64,
    state: WatchdogState,
    /// Tick of the last re-arm while its ramp lasts.
    ramp_start_tick: Option<u64>,
    /// The last output, V (the ramp starts from it).
    last_output_v: [f64; 2],
    /// The safe stop is latched (the safety envelope was left): no automatic re-arm, only an
    /// explicit one.
    latched: bool,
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
            ramp_ticks: ticks(config.rearm_ramp_s),
            ramp_step_v: config.rearm_slew_v_per_s * period_s,
            last_fresh_tick: start_tick,
            state: WatchdogState::Armed,
            ramp_start_tick: None,
            last_output_v: [0.0; 2],
            latched: false,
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

    /// Advances to plant tick `tick`; `fresh_command_v` is the fresh command that arrived for it,
    /// if one did.
    #[inline]
    pub fn update(
        &mut self,
        tick: u64,
        fresh_command_v: Option<[f64; 2]>,
    ) -> Option<WatchdogTransition> {
        let fresh = fresh_command_v.is_some();
        let since = tick.saturating_sub(self.last_fresh_tick);
        if fresh {
            self.last_fresh_tick = tick;
        }
        if self
            .ramp_start_tick
            .is_some_and(|start| tick.saturating_sub(start) >= self.ramp_ticks)
        {
            self.ramp_start_tick = None;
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
                // Only commands inside the envelope count: never re-arm onto a wild one. A
                // latched stop (the safety envelope was left) never re-arms by itself.
                let count = match fresh_command_v {
                    Some(v) if self.config.command_allows_rearm(v) && !self.latched => count + 1,
                    _ => 0,
                };
                let rearm = self.config.rearm_after_commands;
                if rearm > 0 && count >= rearm {
                    self.arm(tick);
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

    /// Leaves safe stop on an explicit request (the `rearm_after_commands = 0` rule), onto
    /// `newest_command_v`, the newest fresh command. Refused when the plant is not in safe stop,
    /// when no fresh command came within `command_timeout_s` (nobody drives), or when the command
    /// is outside the envelope (`rearm_max_command_v`).
    pub fn rearm(
        &mut self,
        tick: u64,
        newest_command_v: [f64; 2],
    ) -> Result<WatchdogTransition, RearmRefusal> {
        if !self.in_safe_stop() {
            return Err(RearmRefusal::NotInSafeStop);
        }
        if tick.saturating_sub(self.last_fresh_tick) > self.timeout_ticks {
            return Err(RearmRefusal::NoFreshCommand);
        }
        if !self.config.command_allows_rearm(newest_command_v) {
            return Err(RearmRefusal::CommandOutsideEnvelope);
        }
        self.arm(tick);
        Ok(WatchdogTransition::SafeStopCleared)
    }

    /// Enters safe stop at once (the plant is stopping). Returns the transition unless it was in
    /// safe stop already.
    pub fn stop_now(&mut self, tick: u64) -> Option<WatchdogTransition> {
        if self.in_safe_stop() {
            return None;
        }
        self.state = WatchdogState::SafeStop { fresh: 0 };
        Some(WatchdogTransition::SafeStopEntered {
            ticks_since_last_command: tick.saturating_sub(self.last_fresh_tick),
        })
    }

    /// Enters a latched safe stop at once (the safety envelope was left): only an explicit
    /// [`Self::rearm`] leaves it. Returns the transition unless it was in safe stop already.
    pub fn stop_latched(&mut self, tick: u64) -> Option<WatchdogTransition> {
        self.latched = true;
        self.stop_now(tick)
    }

    /// Whether the safe stop is latched (only an explicit re-arm leaves it).
    pub fn latched(&self) -> bool {
        self.latched
    }

    /// Armed at `tick`, with the re-arm ramp starting there.
    fn arm(&mut self, tick: u64) {
        self.latched = false;
        self.state = WatchdogState::Armed;
        self.last_fresh_tick = tick;
        self.ramp_start_tick = (self.ramp_ticks > 0).then_some(tick);
    }

    /// Whether the re-arm ramp is on at `tick`.
    #[inline]
    pub fn ramping(&self, tick: u64) -> bool {
        self.ramp_start_tick
            .is_some_and(|start| tick.saturating_sub(start) < self.ramp_ticks)
    }

    /// The voltage to request from the driver at `tick` (called once per integrated interval):
    /// the held command unless in safe stop; during the re-arm ramp, the held command with the
    /// growth of its magnitude over the previous output limited to `rearm_slew_v_per_s` per tick
    /// elapsed.
    #[inline]
    pub fn output(
        &mut self,
        tick: u64,
        elapsed_ticks: u64,
        held_v: [f64; 2],
        wheel_speed_rad_s: [f64; 2],
    ) -> [f64; 2] {
        let out = match (self.state, self.config.safe_stop) {
            (WatchdogState::SafeStop { .. }, SafeStopLaw::Zero) => [0.0; 2],
            (WatchdogState::SafeStop { .. }, SafeStopLaw::Brake) => {
                let k = self.config.brake_gain_v_per_rad_s;
                [-k * wheel_speed_rad_s[0], -k * wheel_speed_rad_s[1]]
            }
            _ if self.ramping(tick) => {
                let step = self.ramp_step_v * elapsed_ticks.max(1) as f64;
                let mut out = held_v;
                // The magnitude grows by at most `step` (it may drop at once; a reversal starts
                // from 0 V). A NaN command stays NaN: the driver turns it into 0 V.
                for (u, last) in out.iter_mut().zip(self.last_output_v) {
                    let bound = if *u * last > 0.0 {
                        last.abs() + step
                    } else {
                        step
                    };
                    *u = u.clamp(-bound, bound);
                }
                out
            }
            _ => held_v,
        };
        self.last_output_v = out;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh command inside the re-arm envelope.
    const OK: Option<[f64; 2]> = Some([1.0, -1.0]);

    #[test]
    fn implausible_commands_are_told_from_plausible_ones() {
        let config = WatchdogConfig::default();
        let bound = config.plausible_command_v(100.0);
        assert_eq!(bound, 1000.0, "ten times the envelope by default");
        assert!(WatchdogConfig::command_is_plausible([51.7, -1000.0], bound));
        assert!(!WatchdogConfig::command_is_plausible([1000.5, 0.0], bound));
        assert!(!WatchdogConfig::command_is_plausible(
            [f64::NAN, 0.0],
            bound
        ));
        assert!(!WatchdogConfig::command_is_plausible(
            [0.0, f64::NEG_INFINITY],
            bound
        ));
        let bounded = WatchdogConfig {
            max_abs_command_v: Some(60.0),
            ..config
        };
        assert_eq!(bounded.plausible_command_v(100.0), 60.0);
        let bad = WatchdogConfig {
            max_abs_command_v: Some(0.0),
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
            assert_eq!(w.update(tick, OK), None);
        }
        // Last fresh command at tick 10; ticks 11..=15 are within the timeout.
        for tick in 11..=15 {
            assert_eq!(w.update(tick, None), None, "tick {tick}");
        }
        assert_eq!(w.update(16, None), Some(WatchdogTransition::Holding));
        assert_eq!(w.output(16, 1, [3.0, 4.0], [0.0; 2]), [3.0, 4.0]);
        for tick in 17..=18 {
            assert_eq!(w.update(tick, None), None);
        }
        assert_eq!(
            w.update(19, None),
            Some(WatchdogTransition::SafeStopEntered {
                ticks_since_last_command: 9
            })
        );
        assert!(w.in_safe_stop());
        assert_eq!(w.output(19, 1, [3.0, 4.0], [10.0, -10.0]), [0.0, 0.0]);
    }

    #[test]
    fn holding_recovers_on_a_fresh_command_without_safe_stop() {
        let mut w = watchdog(3);
        for tick in 1..=6 {
            w.update(tick, None);
        }
        assert_eq!(w.state(), WatchdogState::Holding);
        assert_eq!(w.update(7, OK), None);
        assert_eq!(w.state(), WatchdogState::Armed);
    }

    #[test]
    fn rearms_after_n_consecutive_fresh_commands_only() {
        let mut w = watchdog(3);
        for tick in 1..=9 {
            w.update(tick, None);
        }
        assert!(w.in_safe_stop());
        assert_eq!(w.update(10, OK), None);
        assert_eq!(w.update(11, OK), None);
        assert_eq!(w.update(12, None), None, "a gap restarts the count");
        assert_eq!(w.update(13, OK), None);
        assert_eq!(w.update(14, OK), None);
        assert_eq!(w.update(15, OK), Some(WatchdogTransition::SafeStopCleared));
        assert_eq!(w.state(), WatchdogState::Armed);
    }

    #[test]
    fn explicit_rearm_rule() {
        let mut w = watchdog(0);
        for tick in 1..=9 {
            w.update(tick, None);
        }
        for tick in 10..100 {
            assert_eq!(w.update(tick, OK), None);
        }
        assert!(w.in_safe_stop());
        assert_eq!(
            w.rearm(100, [0.0; 2]),
            Ok(WatchdogTransition::SafeStopCleared)
        );
        assert!(!w.in_safe_stop());
        assert_eq!(w.rearm(101, [0.0; 2]), Err(RearmRefusal::NotInSafeStop));
    }

    #[test]
    fn a_latched_stop_never_rearms_by_itself_only_on_request() {
        let mut w = watchdog(3);
        for tick in 0..=10 {
            w.update(tick, OK);
        }
        assert!(matches!(
            w.stop_latched(11),
            Some(WatchdogTransition::SafeStopEntered { .. })
        ));
        assert!(w.latched());
        for tick in 12..200 {
            assert_eq!(w.update(tick, OK), None, "tick {tick}");
        }
        assert!(w.in_safe_stop());
        assert_eq!(
            w.rearm(200, [0.0; 2]),
            Ok(WatchdogTransition::SafeStopCleared)
        );
        assert!(!w.latched() && !w.in_safe_stop());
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
            w.update(tick, None);
        }
        assert_eq!(w.output(50, 1, [9.0, 9.0], [4.0, -2.0]), [-2.0, 1.0]);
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

    fn stopped(rearm: u32) -> CommandWatchdog {
        let mut w = watchdog(rearm);
        for tick in 1..=9 {
            w.update(tick, None);
        }
        assert!(w.in_safe_stop());
        w
    }

    #[test]
    fn commands_outside_the_envelope_never_rearm() {
        let mut w = stopped(3);
        // A wound-up controller's command: fresh, plausible for the driver, but not to re-arm on.
        for tick in 10..100 {
            assert_eq!(w.update(tick, Some([900.0, 0.0])), None);
        }
        assert!(w.in_safe_stop());
        assert_eq!(w.update(100, OK), None);
        assert_eq!(
            w.update(101, Some([0.0, 12.5])),
            None,
            "one outside restarts the count"
        );
        assert_eq!(w.update(102, OK), None);
        assert_eq!(w.update(103, OK), None);
        assert_eq!(w.update(104, OK), Some(WatchdogTransition::SafeStopCleared));
    }

    #[test]
    fn an_explicit_rearm_needs_fresh_commands_inside_the_envelope() {
        let mut w = stopped(0);
        // Nobody drives: nothing fresh since tick 0.
        assert_eq!(w.rearm(20, [0.0; 2]), Err(RearmRefusal::NoFreshCommand));
        w.update(21, Some([1000.0, 0.0]));
        assert_eq!(
            w.rearm(22, [1000.0, 0.0]),
            Err(RearmRefusal::CommandOutsideEnvelope)
        );
        assert_eq!(
            w.rearm(22, [f64::NAN, 0.0]),
            Err(RearmRefusal::CommandOutsideEnvelope)
        );
        assert!(w.in_safe_stop());
        assert_eq!(
            w.rearm(22, [3.0, -3.0]),
            Ok(WatchdogTransition::SafeStopCleared)
        );
    }

    #[test]
    fn the_voltage_ramps_up_after_a_rearm() {
        let config = WatchdogConfig {
            command_timeout_s: 0.005,
            grace_s: 0.003,
            rearm_after_commands: 1,
            rearm_ramp_s: 0.006,
            rearm_slew_v_per_s: 2000.0,
            ..WatchdogConfig::default()
        };
        let mut w = CommandWatchdog::new(&config, 0.001, 0).unwrap();
        assert!(!w.ramping(0), "no ramp at the first start");
        assert_eq!(w.output(0, 1, [8.0, -8.0], [0.0; 2]), [8.0, -8.0]);
        for tick in 1..=9 {
            w.update(tick, None);
            w.output(tick, 1, [8.0, -8.0], [0.0; 2]);
        }
        assert!(w.in_safe_stop());
        assert_eq!(w.output(9, 1, [8.0, -8.0], [0.0; 2]), [0.0; 2]);
        assert_eq!(w.update(10, OK), Some(WatchdogTransition::SafeStopCleared));
        assert!(w.ramping(10));
        // 2 V per tick from the safe stop's 0 V; a tick missed counts double; small commands
        // pass unchanged; after 6 ticks the ramp is over.
        let mut applied = vec![w.output(10, 1, [8.0, -8.0], [0.0; 2])];
        for (tick, elapsed, command) in [
            (11, 1, [8.0, -8.0]),
            (13, 2, [8.0, -8.0]),
            (14, 1, [1.0, -1.0]),
            (15, 1, [9.0, -9.0]),
            (16, 1, [9.0, -9.0]),
        ] {
            w.update(tick, OK);
            applied.push(w.output(tick, elapsed, command, [0.0; 2]));
        }
        assert_eq!(
            applied,
            [
                [2.0, -2.0],
                [4.0, -4.0],
                [8.0, -8.0],
                [1.0, -1.0],
                [3.0, -3.0],
                [9.0, -9.0]
            ]
        );
        assert!(!w.ramping(16));
        let no_ramp = WatchdogConfig {
            rearm_ramp_s: 0.0,
            ..config
        };
        let mut w = CommandWatchdog::new(&no_ramp, 0.001, 0).unwrap();
        for tick in 1..=9 {
            w.update(tick, None);
        }
        w.update(10, OK);
        assert_eq!(w.output(10, 1, [8.0, -8.0], [0.0; 2]), [8.0, -8.0]);
    }
}
