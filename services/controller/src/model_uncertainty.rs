//! `[controller.model_uncertainty]`: how far the robot's parameters may be from those of the
//! controller's model, as declared by whoever measured them, and what `asmc-robust` makes of it.
//!
//! `asmc-robust` leaves the motor's own back-EMF damping on the velocity error (see
//! `docs/robust-law.md`): its error decays at the motor's damping rate plus `C`'s. A robot whose
//! true damping is below the model's decays slower than the model promises; the law adds
//! `K_r e_v`, with `K_r` the worst shortfall of the damping over the declared bounds, so that the
//! decay rate is at least the model's for every robot within them.

use serde::{Deserialize, Serialize};
use wmr_model::{Dynamics, ParameterError, RobotParams};

/// Relative bounds of the robot's parameters around the model's: the robot's `p` is within
/// `p_model * (1 ± bound)`. Field names are the TOML keys and those of `[robot]`; every bound
/// from 0 to 0.5, default 0.1 (±10%, what careful bench measurements of a DC motor's constants
/// and a robot's mass and inertia give over temperature and between units).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelUncertainty {
    /// Of `d_m` (point C's offset).
    pub d_m: f64,
    /// Of `b_m` (half the wheel track).
    pub b_m: f64,
    /// Of `r_m` (the wheel radius).
    pub r_m: f64,
    /// Of `mass_kg`.
    pub mass_kg: f64,
    /// Of `inertia_kg_m2`.
    pub inertia_kg_m2: f64,
    /// Of `gear_ratio`.
    pub gear_ratio: f64,
    /// Of `resistance_ohm` (the armature's, hot or cold).
    pub resistance_ohm: f64,
    /// Of `k_e_v_s_rad` (the back-EMF constant).
    pub k_e_v_s_rad: f64,
    /// Of `k_tau_n_m_a` (the torque constant).
    pub k_tau_n_m_a: f64,
}

/// The default bound of every parameter, relative.
pub const DEFAULT_BOUND: f64 = 0.1;

/// The largest bound accepted: a parameter known to no better than ±50% is not modelled.
pub const MAX_BOUND: f64 = 0.5;

impl Default for ModelUncertainty {
    fn default() -> Self {
        Self::uniform(DEFAULT_BOUND)
    }
}

impl ModelUncertainty {
    /// Every parameter within `bound` (relative).
    pub fn uniform(bound: f64) -> Self {
        Self {
            d_m: bound,
            b_m: bound,
            r_m: bound,
            mass_kg: bound,
            inertia_kg_m2: bound,
            gear_ratio: bound,
            resistance_ohm: bound,
            k_e_v_s_rad: bound,
            k_tau_n_m_a: bound,
        }
    }

    /// Every bound with the key of its parameter, in the order of [`RobotParams::FIELD_NAMES`].
    fn bounds(&self) -> [(&'static str, f64); 9] {
        let values = [
            self.d_m,
            self.b_m,
            self.r_m,
            self.mass_kg,
            self.inertia_kg_m2,
            self.gear_ratio,
            self.resistance_ohm,
            self.k_e_v_s_rad,
            self.k_tau_n_m_a,
        ];
        std::array::from_fn(|i| (RobotParams::FIELD_NAMES[i], values[i]))
    }

    /// Checks every bound (0 to [`MAX_BOUND`]); errors name the field.
    pub fn validate(&self) -> Result<(), ParameterError> {
        for (field, value) in self.bounds() {
            if !(0.0..=MAX_BOUND).contains(&value) {
                return Err(ParameterError {
                    field,
                    value,
                    allowed: "a relative bound from 0 to 0.5",
                });
            }
        }
        Ok(())
    }

    /// The worst relative shortfall of the robot's back-EMF damping `[Aa11, Aa22]` below the
    /// model's, over every robot within the bounds: `1 - min(Aa_ii(robot) / Aa_ii(model))`, in
    /// `[0, 1)`. The damping is a product of powers of the parameters, so its extremes are at
    /// the corners of the box: all 512 are evaluated.
    pub fn damping_shortfall(&self, model: &RobotParams) -> Result<[f64; 2], ParameterError> {
        Ok(self.corners(model)?.shortfall)
    }

    /// `K_r`, 1/s: `shortfall * |Aa_ii(model)|`, the gain on the velocity error that restores,
    /// for the robot with the least damping within the bounds, the model's decay rate; capped
    /// at [`LATENCY_MARGIN`] times the least `|Aa_ii(robot)| / g_i(robot)` over the bounds
    /// (`g_i` the robot's input gain over the model's): a proportional gain through the motor's
    /// first-order lag that stays below the lag's own rate, `g K_r < |Aa|`, is stable whatever
    /// the command latency, for every robot within them. The defaults are not capped for Table I
    /// (`g K_r / |Aa|` at most 0.75 and 0.96).
    pub fn robust_gain_per_s(&self, model: &RobotParams) -> Result<[f64; 2], ParameterError> {
        let corners = self.corners(model)?;
        let nominal = Dynamics::new(model)?;
        let sized = [
            corners.shortfall[0] * nominal.aa11_per_s.abs(),
            corners.shortfall[1] * nominal.aa22_per_s.abs(),
        ];
        Ok(std::array::from_fn(|i| {
            sized[i].min(LATENCY_MARGIN * corners.least_damping_over_gain_per_s[i])
        }))
    }

    /// The extremes of the box of bounds around `model`, from its 512 corners.
    fn corners(&self, model: &RobotParams) -> Result<Corners, ParameterError> {
        self.validate()?;
        let nominal = Dynamics::new(model)?;
        // `Ba = diag(alpha1, alpha2) [[1, 1], [1, -1]]`: the input-gain ratio of each channel.
        let gains = |d: &Dynamics| [d.ba[(0, 0)], d.ba[(1, 0)]];
        let nominal_gain = gains(&nominal);
        let bounds = self.bounds();
        let mut lowest = [1.0_f64; 2];
        let mut least_damping_over_gain_per_s = [f64::INFINITY; 2];
        for corner in 0..1_u32 << bounds.len() {
            let robot = model.scaled(std::array::from_fn(|i| {
                let sign = if corner >> i & 1 == 1 { 1.0 } else { -1.0 };
                1.0 + sign * bounds[i].1
            }));
            let corner = Dynamics::new(&robot)?;
            let damping = [corner.aa11_per_s, corner.aa22_per_s];
            let nominal_damping = [nominal.aa11_per_s, nominal.aa22_per_s];
            let gain = gains(&corner);
            for i in 0..2 {
                lowest[i] = lowest[i].min(damping[i] / nominal_damping[i]);
                let g = gain[i] / nominal_gain[i];
                least_damping_over_gain_per_s[i] =
                    least_damping_over_gain_per_s[i].min(damping[i].abs() / g);
            }
        }
        Ok(Corners {
            shortfall: lowest.map(|ratio| (1.0 - ratio).max(0.0)),
            least_damping_over_gain_per_s,
        })
    }
}

/// What [`ModelUncertainty::corners`] finds.
struct Corners {
    shortfall: [f64; 2],
    /// The least `|Aa_ii| / g_i` of a robot within the bounds, 1/s.
    least_damping_over_gain_per_s: [f64; 2],
}

/// The largest `g K_r / |Aa|` [`ModelUncertainty::robust_gain_per_s`] allows: below 1, the
/// gain alone cannot destabilise the loop through any latency.
pub const LATENCY_MARGIN: f64 = 0.99;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shortfall_is_the_worst_corner_of_the_damping_monomial() {
        let model = RobotParams::table_i();
        // Aa11 goes as N^2 k_tau k_e / (R r^2 m): the least damping has N, k_tau, k_e low and
        // R, r, m high; Aa22 as N^2 k_tau k_e b^2 / (R r^2 I).
        let (low, high) = (0.9_f64, 1.1_f64);
        let aa11 = low.powi(4) / high.powi(4);
        let aa22 = low.powi(6) / high.powi(4);
        let shortfall = ModelUncertainty::default()
            .damping_shortfall(&model)
            .unwrap();
        assert!((shortfall[0] - (1.0 - aa11)).abs() < 1e-12, "{shortfall:?}");
        assert!((shortfall[1] - (1.0 - aa22)).abs() < 1e-12, "{shortfall:?}");
        // One parameter only: k_e within 3% leaves a 3% shortfall on both channels.
        let k_e_only = ModelUncertainty {
            k_e_v_s_rad: 0.03,
            ..ModelUncertainty::uniform(0.0)
        };
        let shortfall = k_e_only.damping_shortfall(&model).unwrap();
        assert!((shortfall[0] - 0.03).abs() < 1e-12 && (shortfall[1] - 0.03).abs() < 1e-12);
        let gain = k_e_only.robust_gain_per_s(&model).unwrap();
        let nominal = Dynamics::new(&model).unwrap();
        assert!((gain[0] - 0.03 * nominal.aa11_per_s.abs()).abs() < 1e-9);
    }

    #[test]
    fn the_gain_stays_below_the_latency_independent_limit() {
        let model = RobotParams::table_i();
        let nominal = Dynamics::new(&model).unwrap();
        let sized = |bounds: ModelUncertainty| {
            let shortfall = bounds.damping_shortfall(&model).unwrap();
            [
                shortfall[0] * nominal.aa11_per_s.abs(),
                shortfall[1] * nominal.aa22_per_s.abs(),
            ]
        };
        // The defaults: g K_r / |Aa| is at most 0.75 (N and k_e low, r high) and 0.96: not capped.
        let defaults = ModelUncertainty::default();
        assert_eq!(defaults.robust_gain_per_s(&model).unwrap(), sized(defaults));
        let worst = 1.1 / (0.9 * 0.9);
        let gain = defaults.robust_gain_per_s(&model).unwrap();
        assert!((worst * gain[0] / nominal.aa11_per_s.abs() - 0.75).abs() < 0.01);
        // Every bound at its ceiling would size K_r beyond what the loop carries: capped.
        let wide = ModelUncertainty::uniform(MAX_BOUND);
        let gain = wide.robust_gain_per_s(&model).unwrap();
        let uncapped = sized(wide);
        assert!(gain[0] < uncapped[0], "{gain:?} {uncapped:?}");
        // The least |Aa11| / g11 of that box: N, k_e low, r high (g = N k_tau / (R r m)).
        let least = nominal.aa11_per_s.abs() * 0.5 * 0.5 / 1.5;
        assert!(
            (gain[0] - LATENCY_MARGIN * least).abs() < 1e-6 * least,
            "{gain:?}"
        );
    }

    #[test]
    fn an_exact_model_needs_no_robust_gain() {
        let model = RobotParams::table_i();
        let gain = ModelUncertainty::uniform(0.0)
            .robust_gain_per_s(&model)
            .unwrap();
        assert_eq!(gain, [0.0, 0.0]);
    }

    #[test]
    fn bounds_out_of_range_are_refused_naming_the_key() {
        for value in [-0.01, 0.51, f64::NAN] {
            let bad = ModelUncertainty {
                k_tau_n_m_a: value,
                ..ModelUncertainty::default()
            };
            let err = bad.validate().unwrap_err();
            assert_eq!(err.field, "k_tau_n_m_a");
            assert!(err.to_string().contains("0 to 0.5"), "{err}");
        }
    }
}
