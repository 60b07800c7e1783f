//! Run-time parameter changes as an operator writes them: `KEY=VALUE` assignments (`wmr-stack
//! set`, the monitor's Foxglove parameters), checked by the rules of the configuration file
//! (the same TOML value syntax, the same types, the same ranges), all at once or none.
//!
//! Values are TOML values: `k_x=1.2`, `c=[40, 40]`, `law=smc` or `law="smc"` (a bare name is a
//! string), `gamma_max=none` (an optional key back to absent).

use wmr_controller::ControllerConfig;
use wmr_controller::parameters::SETTABLE;
use wmr_plant::ParameterError;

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
