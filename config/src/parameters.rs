//! Run-time parameter changes as an operator writes them: `KEY=VALUE` assignments (`wmr-stack
//! set`, the monitor's Foxglove parameters), checked by the rules of the configuration file
//! (the same TOML value syntax, the same types, the same ranges), all at once or none.
//!
//! Values are TOML values: `k_x=1.2`, `c=[40, 40]`, `law=smc` or `law="smc"` (a bare name is a
//! string), `gamma_max=none` (an optional key back to absent).

use wmr_controller::ControllerConfig;
use wmr_controller::parameters::SETTABLE;
use wmr_plant::{ParameterError, shown_value};

/// Why a change was refused (nothing of it is applied).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParameterChangeError {
    /// No assignment at all.
    #[error("no change given: expected KEY=VALUE (keys: {})", settable())]
    Empty,
    /// Not `KEY=VALUE`.
    #[error("`{text}` is not KEY=VALUE")]
    NotAnAssignment {
        /// The text.
        text: String,
    },
    /// A key `[controller]` does not have.
    #[error(
        "unknown key `{key}`: the keys that can change while running are {}",
        settable()
    )]
    UnknownKey {
        /// The key.
        key: String,
    },
    /// A `[controller]` key that cannot change while the controller runs.
    #[error(
        "controller.{key} cannot change while running (it shapes the loop, not the law's gains); \
         the keys that can are {}",
        settable()
    )]
    NotSettable {
        /// The key.
        key: String,
    },
    /// The same key twice in one change.
    #[error("`{key}` is given twice")]
    Duplicate {
        /// The key.
        key: String,
    },
    /// Not a value of the key's type (or not a TOML value at all).
    #[error("{key} = {value}: {message}")]
    BadValue {
        /// The key.
        key: String,
        /// The value as given.
        value: String,
        /// What was expected.
        message: String,
    },
    /// A value out of its range, or a combination the file would refuse.
    #[error("controller.{0}")]
    OutOfRange(ParameterError),
    /// A value outside the range a running controller may take ([`RuntimeRanges`]).
    #[error(
        "controller.{key} = {} is not allowed while running: expected {} to {} ({why})",
        shown_value(*.value), shown_value(*.low), shown_value(*.high)
    )]
    OutsideRuntimeRange {
        /// The key (`k_x`, `c[1]`, ...).
        key: String,
        /// The rejected value.
        value: f64,
        /// The smallest value allowed.
        low: f64,
        /// The largest value allowed.
        high: f64,
        /// Where the range comes from.
        why: &'static str,
    },
    /// A change that would take away the fallback the file sets.
    #[error(
        "controller.{key} = none is not allowed while running: the file sets the fallback and does \
         not allow disabling it (controller.fallback_may_be_disabled_at_runtime = false)"
    )]
    FallbackLocked {
        /// The key.
        key: String,
    },
}

/// The factor a run-time change may move a gain by from the file's value, either way: the file
/// holds the commissioned design, the run-time tuning stays within a decade of it.
pub const TUNING_DECADE: f64 = 10.0;

/// The largest `k h` of a kinematic gain and `c h` of the sliding surface (each error mode at
/// least ten samples per time constant).
pub const MAX_SLOW_GAIN_TIMES_PERIOD: f64 = 0.1;

/// The largest `beta h`: with the command applied one period after its sample, the proportional
/// velocity loop `e_(k+1) = e_k - beta h e_(k-1)` is stable only for `beta h < 1`; half of that.
pub const MAX_BETA_TIMES_PERIOD: f64 = 0.5;

/// The largest ratio of a kinematic gain to the smallest `beta`: the velocity loop at least
/// five times faster than the pose loop, the time-scale separation the backstepping design
/// (eq. 10 feeding eq. 14-18) assumes.
pub const MAX_KINEMATIC_TO_BETA: f64 = 0.2;

/// The ranges a running controller's parameters may take, from the file's `[controller]` (the
/// commissioned values) and the control period `h` (docs/parameters.md derives them):
///
/// - every gain within [`TUNING_DECADE`] of the file's value either way (a gain the file sets to
///   0 stays 0);
/// - `k_x`, `k_y`, `k_phi`, `c`: at most [`MAX_SLOW_GAIN_TIMES_PERIOD`] / h;
/// - `beta`: at most [`MAX_BETA_TIMES_PERIOD`] / h; each kinematic gain at most
///   [`MAX_KINEMATIC_TO_BETA`] x the smaller `beta` (or within the file's own ratio, if wider);
/// - `alpha1` at least h (the adaptation step `h / alpha1` at most 1);
/// - `gamma_max`, `integral_limit`, the fallback bounds: within the decade of the file's value,
///   never removed when the file sets them; `fallback_law` never `none` when the file sets one,
///   unless `fallback_may_be_disabled_at_runtime`.
#[derive(Debug, Clone, Copy)]
pub struct RuntimeRanges<'a> {
    file: &'a ControllerConfig,
    period_s: f64,
}

impl<'a> RuntimeRanges<'a> {
    /// The ranges for a controller started from `file` at the control period `period_s`.
    pub fn new(file: &'a ControllerConfig, period_s: f64) -> Self {
        Self { file, period_s }
    }

    /// The range of a gain the file sets to `file_value`, capped at `cap`.
    fn band(file_value: f64, cap: f64) -> (f64, f64) {
        let low = file_value / TUNING_DECADE;
        let high = (file_value * TUNING_DECADE).min(cap).max(low);
        (low, high)
    }

    /// Checks `changed` against the ranges; the error names the key, the value and the range.
    pub fn check(&self, changed: &ControllerConfig) -> Result<(), ParameterChangeError> {
        let h = self.period_s;
        let file = self.file;
        let outside = |key: &str, value: f64, (low, high): (f64, f64), why: &'static str| {
            if value.is_finite() && (low..=high).contains(&value) {
                Ok(())
            } else {
                Err(ParameterChangeError::OutsideRuntimeRange {
                    key: key.to_owned(),
                    value,
                    low,
                    high,
                    why,
                })
            }
        };
        const DECADE: &str = "within a decade of the file's value";
        const SAMPLED: &str = "within a decade of the file's value and the sampled loop's limit";
        let slow_cap = MAX_SLOW_GAIN_TIMES_PERIOD / h;
        let beta_cap = MAX_BETA_TIMES_PERIOD / h;
        for i in 0..2 {
            outside(
                &format!("beta[{i}]"),
                changed.beta[i],
                Self::band(file.beta[i], beta_cap),
                SAMPLED,
            )?;
            outside(
                &format!("c[{i}]"),
                changed.c[i],
                Self::band(file.c[i], slow_cap),
                SAMPLED,
            )?;
            outside(
                &format!("smc_gamma[{i}]"),
                changed.smc_gamma[i],
                Self::band(file.smc_gamma[i], f64::INFINITY),
                DECADE,
            )?;
        }
        // The pose loop slower than the velocity loop, by the design's margin or the file's own.
        let ratio = |config: &ControllerConfig| {
            let beta = config.beta[0].min(config.beta[1]);
            config.k_x.max(config.k_y).max(config.k_phi) / beta
        };
        let max_ratio = MAX_KINEMATIC_TO_BETA.max(ratio(file));
        let min_beta = changed.beta[0].min(changed.beta[1]);
        for (key, value, file_value) in [
            ("k_x", changed.k_x, file.k_x),
            ("k_y", changed.k_y, file.k_y),
            ("k_phi", changed.k_phi, file.k_phi),
        ] {
            outside(key, value, Self::band(file_value, slow_cap), SAMPLED)?;
            outside(
                key,
                value,
                (0.0, max_ratio * min_beta),
                "the pose loop at least five times slower than the velocity loop (beta)",
            )?;
        }
        outside(
            "alpha1",
            changed.alpha1,
            {
                let (low, high) = Self::band(file.alpha1, f64::INFINITY);
                (low.max(h), high.max(h))
            },
            "within a decade of the file's value and at least one period",
        )?;
        outside(
            "alpha2",
            changed.alpha2,
            Self::band(file.alpha2, f64::INFINITY),
            DECADE,
        )?;
        outside(
            "boundary_layer",
            changed.boundary_layer,
            Self::band(file.boundary_layer, f64::INFINITY),
            DECADE,
        )?;
        for (key, now, was) in [
            ("gamma_max", changed.gamma_max, file.gamma_max),
            (
                "integral_limit",
                changed.integral_limit,
                file.integral_limit,
            ),
        ] {
            match (now, was) {
                (None, Some(_)) => {
                    return Err(ParameterChangeError::OutsideRuntimeRange {
                        key: key.to_owned(),
                        value: f64::INFINITY,
                        low: was.map_or(0.0, |w| w[0].min(w[1]) / TUNING_DECADE),
                        high: was.map_or(0.0, |w| w[0].max(w[1]) * TUNING_DECADE),
                        why: "a bound the file sets is never removed while running",
                    });
                }
                (Some(now), Some(was)) => {
                    for i in 0..2 {
                        if was[i].is_finite() {
                            outside(
                                &format!("{key}[{i}]"),
                                now[i],
                                Self::band(was[i], f64::INFINITY),
                                DECADE,
                            )?;
                        }
                    }
                }
                _ => {}
            }
        }
        if file.fallback_law.is_some() && !file.fallback_may_be_disabled_at_runtime {
            if changed.fallback_law.is_none() {
                return Err(ParameterChangeError::FallbackLocked {
                    key: "fallback_law".into(),
                });
            }
            for (key, now, was) in [
                (
                    "fallback_max_abs_sliding",
                    changed.fallback_max_abs_sliding,
                    file.fallback_max_abs_sliding,
                ),
                (
                    "fallback_max_abs_voltage_v",
                    changed.fallback_max_abs_voltage_v,
                    file.fallback_max_abs_voltage_v,
                ),
            ] {
                match (now, was) {
                    (None, Some(_)) => {
                        return Err(ParameterChangeError::FallbackLocked { key: key.into() });
                    }
                    (Some(now), Some(was)) => {
                        outside(key, now, Self::band(was, f64::INFINITY), DECADE)?;
                    }
                    _ => {}
                }
            }
        }
        Ok(())
    }
}

/// `current` with `assignments` applied, checked by the file's rules ([`apply_assignments`])
/// and by the ranges of a running controller started from `file` at period `period_s`
/// ([`RuntimeRanges`]). What `wmr-stack set`, the monitor and the fleet go through.
pub fn apply_runtime_change<S: AsRef<str>>(
    file: &ControllerConfig,
    current: &ControllerConfig,
    assignments: &[S],
    period_s: f64,
) -> Result<ControllerConfig, ParameterChangeError> {
    let changed = apply_assignments(current, assignments)?;
    RuntimeRanges::new(file, period_s).check(&changed)?;
    Ok(changed)
}

fn settable() -> String {
    SETTABLE.join(", ")
}

/// `config` with `assignments` applied (all at once), validated as a scenario's `[controller]`
/// section is. Not for a real-time thread (it allocates).
pub fn apply_assignments<S: AsRef<str>>(
    config: &ControllerConfig,
    assignments: &[S],
) -> Result<ControllerConfig, ParameterChangeError> {
    if assignments.is_empty() {
        return Err(ParameterChangeError::Empty);
    }
    let mut table = toml::Table::try_from(config).map_err(|e| ParameterChangeError::BadValue {
        key: "controller".into(),
        value: String::new(),
        message: e.to_string(),
    })?;
    let mut seen = Vec::new();
    for assignment in assignments {
        let text = assignment.as_ref().trim();
        let Some((key, value)) = text.split_once('=') else {
            return Err(ParameterChangeError::NotAnAssignment { text: text.into() });
        };
        let (key, value) = (key.trim(), value.trim());
        // The key as the scenario file spells it (`controller.k_x`) or bare (`k_x`).
        let key = key.strip_prefix("controller.").unwrap_or(key);
        if !SETTABLE.contains(&key) {
            return Err(if known_key(key) {
                ParameterChangeError::NotSettable { key: key.into() }
            } else {
                ParameterChangeError::UnknownKey { key: key.into() }
            });
        }
        if seen.contains(&key) {
            return Err(ParameterChangeError::Duplicate { key: key.into() });
        }
        seen.push(key);
        if value == "none" {
            table.remove(key);
        } else {
            table.insert(key.to_owned(), parse_value(key, value)?);
        }
    }
    let changed: ControllerConfig = serde_path_to_error::deserialize(toml::Value::Table(table))
        .map_err(|e| {
            let key = e.path().to_string();
            let value = seen
                .iter()
                .zip(assignments)
                .find(|(k, _)| key.starts_with(**k))
                .and_then(|(_, a)| a.as_ref().split_once('=').map(|(_, v)| v.trim().to_owned()))
                .unwrap_or_default();
            ParameterChangeError::BadValue {
                key,
                value,
                message: e.into_inner().message().to_owned(),
            }
        })?;
    changed
        .validate()
        .map_err(ParameterChangeError::OutOfRange)?;
    Ok(changed)
}

/// Whether `key` is a key of `[controller]` at all.
fn known_key(key: &str) -> bool {
    toml::Table::try_from(ControllerConfig::default())
        .map(|t| t.contains_key(key))
        .unwrap_or(false)
        || matches!(
            key,
            "gamma_max"
                | "integral_limit"
                | "fallback_law"
                | "fallback_max_abs_sliding"
                | "fallback_max_abs_voltage_v"
        )
}

/// A TOML value; a bare word for a law key is its name.
fn parse_value(key: &str, value: &str) -> Result<toml::Value, ParameterChangeError> {
    let parsed = format!("v = {value}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"));
    match parsed {
        Some(v) => Ok(v),
        None if key.ends_with("law") && !value.is_empty() => Ok(toml::Value::String(value.into())),
        None => Err(ParameterChangeError::BadValue {
            key: key.into(),
            value: value.into(),
            message: "not a TOML value (a number, an array like [40, 40], a name)".into(),
        }),
    }
}

/// The run-time parameters of `config`, one `key = value` line each (`none` for an absent
/// optional key), in [`SETTABLE`] order; only `keys` when given.
pub fn describe(config: &ControllerConfig, keys: &[&str]) -> Result<String, ParameterChangeError> {
    // The keys as the scenario file spells them (`controller.k_x`) or bare (`k_x`).
    let keys: Vec<&str> = keys
        .iter()
        .map(|key| key.strip_prefix("controller.").unwrap_or(key))
        .collect();
    let keys = keys.as_slice();
    for key in keys {
        if !SETTABLE.contains(key) {
            return Err(if known_key(key) {
                ParameterChangeError::NotSettable { key: (*key).into() }
            } else {
                ParameterChangeError::UnknownKey { key: (*key).into() }
            });
        }
    }
    let table = toml::Table::try_from(config).map_err(|e| ParameterChangeError::BadValue {
        key: "controller".into(),
        value: String::new(),
        message: e.to_string(),
    })?;
    let mut out = String::new();
    for key in SETTABLE {
        if !keys.is_empty() && !keys.contains(&key) {
            continue;
        }
        let value = table
            .get(key)
            .map_or_else(|| "none".to_owned(), |v| v.to_string());
        out.push_str(&format!("{key} = {value}\n"));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmr_controller::DynamicLaw;

    fn apply(assignments: &[&str]) -> Result<ControllerConfig, ParameterChangeError> {
        apply_assignments(&ControllerConfig::default(), assignments)
    }

    #[test]
    fn several_keys_change_at_once_in_the_file_syntax() {
        let changed = apply(&["k_x=1.5", "c = [40, 45]", "law=smc", "gamma_max=[7, 8]"]).unwrap();
        assert_eq!(changed.k_x, 1.5);
        assert_eq!(changed.c, [40.0, 45.0]);
        assert_eq!(changed.law, DynamicLaw::Smc);
        assert_eq!(changed.gamma_max, Some([7.0, 8.0]));
        let back = apply_assignments(&changed, &["gamma_max=none", "law=\"asmc-robust\""]).unwrap();
        assert_eq!(back.gamma_max, None);
        assert_eq!(back.law, DynamicLaw::AsmcRobust);
        let text = describe(&changed, &[]).unwrap();
        assert!(
            text.contains("k_x = 1.5\n") && text.contains("law = \"smc\"\n"),
            "{text}"
        );
        assert!(text.contains("integral_limit = none\n"), "{text}");
        assert_eq!(describe(&changed, &["k_x"]).unwrap(), "k_x = 1.5\n");
    }

    #[test]
    fn a_running_controller_stays_within_its_runtime_ranges() {
        let file = ControllerConfig::default();
        let change = |assignments: &[&str]| {
            apply_runtime_change(&file, &file, assignments, 0.001).map_err(|e| e.to_string())
        };
        // The paper's tuning moves freely within its decade.
        change(&["k_x=2", "c=[20, 80]", "beta=[60, 60]", "law=smc"]).unwrap();
        assert_eq!(change(&["controller.k_x=1.2"]).unwrap().k_x, 1.2);
        // And read back the same way.
        assert_eq!(
            describe(&ControllerConfig::default(), &["controller.k_x"]).unwrap(),
            describe(&ControllerConfig::default(), &["k_x"]).unwrap()
        );
        assert!(matches!(
            describe(
                &ControllerConfig::default(),
                &["controller.max_catch_up_ticks"]
            ),
            Err(ParameterChangeError::NotSettable { .. })
        ));
        // The hostile trial's values: each refused, naming the key, the value and the range.
        for (assignments, expected) in [
            (
                &["c=[0, 0]"][..],
                "controller.c[0] = 0 is not allowed while running: expected 5 to 100",
            ),
            (
                &["beta=[0, 0]"][..],
                "controller.beta[0] = 0 is not allowed while running: expected 3 to 300",
            ),
            (
                &["k_x=30"][..],
                "controller.k_x = 30 is not allowed while running: expected 0.1 to 10",
            ),
            (&["k_x=1e300"][..], "controller.k_x = 1e300"),
            (&["k_x=8"][..], "five times slower"),
            (&["alpha1=1e-5"][..], "controller.alpha1 = 1e-5"),
        ] {
            let err = change(assignments).unwrap_err();
            assert!(err.contains(expected), "{assignments:?}: {err}");
        }
        // A faster velocity loop makes room for a faster pose loop.
        change(&["k_x=8", "beta=[45, 45]"]).unwrap();
        // The fallback the file sets stays armed.
        let armed = ControllerConfig {
            fallback_law: Some(DynamicLaw::AsmcRobust),
            fallback_max_abs_voltage_v: Some(40.0),
            ..file
        };
        let set = |config: &ControllerConfig, a: &[&str]| {
            apply_runtime_change(config, config, a, 0.001).map_err(|e| e.to_string())
        };
        let err = set(
            &armed,
            &["fallback_law=none", "fallback_max_abs_voltage_v=none"],
        )
        .unwrap_err();
        assert!(
            err.contains("controller.fallback_law = none is not allowed while running"),
            "{err}"
        );
        let err = set(&armed, &["fallback_max_abs_voltage_v=1e9"]).unwrap_err();
        assert!(err.contains("expected 4 to 400"), "{err}");
        let allowed = ControllerConfig {
            fallback_may_be_disabled_at_runtime: true,
            ..armed
        };
        set(
            &allowed,
            &["fallback_law=none", "fallback_max_abs_voltage_v=none"],
        )
        .unwrap();
        // A bound the file sets is never removed.
        let bounded = ControllerConfig {
            gamma_max: Some([10.0, 10.0]),
            ..file
        };
        assert!(set(&bounded, &["gamma_max=none"]).is_err());
        set(&bounded, &["gamma_max=[20, 20]"]).unwrap();
    }

    #[test]
    fn a_bad_change_is_refused_whole_naming_the_key_the_value_and_the_range() {
        let cases: [(&[&str], &str); 9] = [
            (&["k_x=-1"], "controller.k_x = -1 is not allowed: expected"),
            (&["k_x=nan"], "controller.k_x = NaN is not allowed"),
            (&["k_x=1.2", "alpha1=0"], "controller.alpha1 = 0"),
            (&["k_x=fast"], "k_x = fast: "),
            (&["c=[1]"], "c = [1]"),
            (&["law=pid"], "law = pid"),
            (
                &["speed=3"],
                "unknown key `speed`: the keys that can change while running are law",
            ),
            (
                &["max_catch_up_ticks=5"],
                "controller.max_catch_up_ticks cannot change while running",
            ),
            (&["k_x=1", "k_x=2"], "`k_x` is given twice"),
        ];
        for (assignments, expected) in cases {
            let err = apply(assignments).unwrap_err().to_string();
            assert!(err.contains(expected), "{assignments:?}: {err}");
        }
        assert!(
            apply(&["k_x"])
                .unwrap_err()
                .to_string()
                .contains("is not KEY=VALUE")
        );
        assert_eq!(apply(&[]), Err(ParameterChangeError::Empty));
        assert!(describe(&ControllerConfig::default(), &["speed"]).is_err());
    }
}
