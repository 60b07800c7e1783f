//! Run-time parameters: the `[controller]` keys that may change while a controller runs (gains,
//! limits, the law and its fallback), as the flat array of numbers that the telemetry, the warm
//! restart state and the replay carry ([`ControllerParameters`]).
//!
//! Not run-time parameters (they shape the loop, not the law's gains): `kinematic_law`,
//! `error_rotation`, `etadot_c`, `max_catch_up_ticks`, `[controller.sensor_watchdog]`.
//! Allocation-free both ways, so the loop can apply a change.

use wmr_model::ParameterError;
use wmr_shared_types::{ControllerParameters, PARAMETER_COUNT};

use crate::{ControllerConfig, DynamicLaw};

/// The name of each value of [`ControllerParameters::values`], in order (an array key's elements
/// as `key[i]`). Units: `k_*`, `c`, `beta` 1/s; `alpha1` s; `alpha2` none; `smc_gamma`,
/// `gamma_max` `[m/s^2, rad/s^2]`; `boundary_layer` and `fallback_max_abs_sliding` those of S;
/// `integral_limit` `[m, rad]`; `switch_blend_s` s; `fallback_max_abs_voltage_v` V. An optional
/// bound's 0 is "no bound" (0 is never a valid bound, and infinity has no JSON), a fallback law's
/// -1 "none".
pub const KEYS: [&str; PARAMETER_COUNT] = [
    "law",
    "k_x",
    "k_y",
    "k_phi",
    "c[0]",
    "c[1]",
    "beta[0]",
    "beta[1]",
    "alpha1",
    "alpha2",
    "smc_gamma[0]",
    "smc_gamma[1]",
    "boundary_layer",
    "gamma_max[0]",
    "gamma_max[1]",
    "integral_limit[0]",
    "integral_limit[1]",
    "switch_blend_s",
    "fallback_law",
    "fallback_max_abs_sliding",
    "fallback_max_abs_voltage_v",
];

/// The `[controller]` keys that may change while running (the TOML keys: `c` is one key of two
/// values).
pub const SETTABLE: [&str; 16] = [
    "law",
    "k_x",
    "k_y",
    "k_phi",
    "c",
    "beta",
    "alpha1",
    "alpha2",
    "smc_gamma",
    "boundary_layer",
    "gamma_max",
    "integral_limit",
    "switch_blend_s",
    "fallback_law",
    "fallback_max_abs_sliding",
    "fallback_max_abs_voltage_v",
];

/// Index of `law` in [`KEYS`].
pub const LAW: usize = 0;
/// Index of `fallback_law` in [`KEYS`].
pub const FALLBACK_LAW: usize = 18;

/// A law as a number (its index in [`DynamicLaw::ALL`]).
pub fn law_code(law: DynamicLaw) -> f64 {
    DynamicLaw::ALL.iter().position(|l| *l == law).unwrap_or(0) as f64
}

/// The law of a number ([`law_code`]); `None` for a number that names none.
pub fn law_of_code(code: f64) -> Option<DynamicLaw> {
    DynamicLaw::ALL
        .iter()
        .enumerate()
        .find(|(i, _)| *i as f64 == code)
        .map(|(_, law)| *law)
}

/// The run-time parameters of `config`, as numbers, with `generation`.
pub fn of_config(config: &ControllerConfig, generation: u64) -> ControllerParameters {
    // No bound (absent, or infinite as the file allows) is 0.
    let one = |b: f64| if b.is_finite() { b } else { 0.0 };
    let bound = |b: Option<[f64; 2]>| b.map_or([0.0; 2], |[r, l]| [one(r), one(l)]);
    let [gamma_max_r, gamma_max_l] = bound(config.gamma_max);
    let [integral_r, integral_l] = bound(config.integral_limit);
    ControllerParameters {
        generation,
        values: [
            law_code(config.law),
            config.k_x,
            config.k_y,
            config.k_phi,
            config.c[0],
            config.c[1],
            config.beta[0],
            config.beta[1],
            config.alpha1,
            config.alpha2,
            config.smc_gamma[0],
            config.smc_gamma[1],
            config.boundary_layer,
            gamma_max_r,
            gamma_max_l,
            integral_r,
            integral_l,
            config.switch_blend_s,
            config.fallback_law.map_or(-1.0, law_code),
            config.fallback_max_abs_sliding.map_or(0.0, one),
            config.fallback_max_abs_voltage_v.map_or(0.0, one),
        ],
    }
}

/// The mask of the values that differ between `a` and `b`, bit for bit (bit `i`: `KEYS[i]`).
pub fn differing(a: &[f64; PARAMETER_COUNT], b: &[f64; PARAMETER_COUNT]) -> u32 {
    (0..PARAMETER_COUNT)
        .filter(|&i| a[i].to_bits() != b[i].to_bits())
        .fold(0, |mask, i| mask | (1 << i))
}

/// `current` with `values` where `mask` has the value's bit, as `generation`: a change applied
/// to what a controller runs with (the loop, a replay). Allocation-free.
pub fn merged(
    current: &ControllerParameters,
    values: &[f64; PARAMETER_COUNT],
    mask: u32,
    generation: u64,
) -> ControllerParameters {
    let mut merged = ControllerParameters {
        generation,
        values: current.values,
    };
    for (i, value) in values.iter().enumerate() {
        if mask & (1 << i) != 0 {
            merged.values[i] = *value;
        }
    }
    merged
}

/// `config` with the run-time parameters `values` (its other keys kept), validated as a
/// configuration file is ([`ControllerConfig::validate`]); the error names the key, the value
/// and the range. Allocation-free.
pub fn apply(
    config: &ControllerConfig,
    values: &[f64; PARAMETER_COUNT],
) -> Result<ControllerConfig, ParameterError> {
    let law = |field: &'static str, code: f64| {
        law_of_code(code).ok_or(ParameterError {
            field,
            value: code,
            allowed: "a law's index in DynamicLaw::ALL (0 asmc, 1 smc, 2 tanh, 3 asmc-robust)",
        })
    };
    // 0 is "no bound" (the key absent from the file; an element of a pair: infinity).
    let one = |b: f64| if b == 0.0 { f64::INFINITY } else { b };
    let bound = |[r, l]: [f64; 2]| (r != 0.0 || l != 0.0).then_some([one(r), one(l)]);
    let optional = |value: f64| (value != 0.0).then_some(value);
    let v = values;
    let changed = ControllerConfig {
        law: law("law", v[LAW])?,
        k_x: v[1],
        k_y: v[2],
        k_phi: v[3],
        c: [v[4], v[5]],
        beta: [v[6], v[7]],
        alpha1: v[8],
        alpha2: v[9],
        smc_gamma: [v[10], v[11]],
        boundary_layer: v[12],
        gamma_max: bound([v[13], v[14]]),
        integral_limit: bound([v[15], v[16]]),
        switch_blend_s: v[17],
        fallback_law: if v[FALLBACK_LAW] == -1.0 {
            None
        } else {
            Some(law("fallback_law", v[FALLBACK_LAW])?)
        },
        fallback_max_abs_sliding: optional(v[19]),
        fallback_max_abs_voltage_v: optional(v[20]),
        ..*config
    };
    changed.validate()?;
    Ok(changed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_settable_key_round_trips_and_the_keys_match_the_toml_names() {
        let config = ControllerConfig {
            law: DynamicLaw::Tanh,
            c: [40.0, 45.0],
            gamma_max: Some([7.0, f64::INFINITY]),
            fallback_law: Some(DynamicLaw::AsmcRobust),
            fallback_max_abs_voltage_v: Some(100.0),
            ..ControllerConfig::default()
        };
        let parameters = of_config(&config, 3);
        assert_eq!(parameters.generation, 3);
        assert_eq!(
            apply(&ControllerConfig::default(), &parameters.values),
            Ok(config)
        );
        let plain = ControllerConfig::default();
        assert_eq!(apply(&config, &of_config(&plain, 0).values), Ok(plain));
        for key in KEYS {
            let base = key.split('[').next().unwrap_or(key);
            assert!(SETTABLE.contains(&base), "{key}");
        }
        for law in DynamicLaw::ALL {
            assert_eq!(law_of_code(law_code(law)), Some(law));
        }
        assert_eq!(law_of_code(0.5), None);
    }

    #[test]
    fn values_out_of_range_are_refused_naming_the_key() {
        let config = ControllerConfig::default();
        let mut values = of_config(&config, 0).values;
        values[1] = -1.0;
        let err = apply(&config, &values).unwrap_err();
        assert_eq!(err.field, "k_x");
        values[1] = f64::NAN;
        assert_eq!(apply(&config, &values).unwrap_err().field, "k_x");
        let mut values = of_config(&config, 0).values;
        values[LAW] = 9.0;
        assert_eq!(apply(&config, &values).unwrap_err().field, "law");
        values[LAW] = f64::NAN;
        assert_eq!(apply(&config, &values).unwrap_err().field, "law");
        // All zeros (a resume file of an older layout) is never a valid set.
        assert!(apply(&config, &[0.0; PARAMETER_COUNT]).is_err());
    }
}
