//! Physical parameters (paper Table I) and the dynamics matrices of eq. 9 built from them.

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

use crate::ParameterError;

/// Geometry, mass and motor constants of the robot (paper Table I). Field names are the TOML keys;
/// a key left out takes its Table I value.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotParams {
    /// Distance from the axle midpoint P to point C (the centre of mass), m. Table I: 0.15.
    pub d_m: f64,
    /// Half the distance between the driving wheels, m (the wheels are 2b apart). Table I: 0.09.
    pub b_m: f64,
    /// Wheel radius, m. Table I: 0.03.
    pub r_m: f64,
    /// Total mass, kg. Table I: 4.
    pub mass_kg: f64,
    /// Moment of inertia about the vertical axis through C, kg m^2. Table I: 2.
    pub inertia_kg_m2: f64,
    /// Gear ratio N (motor turns per wheel turn). Table I: 54.
    pub gear_ratio: f64,
    /// Armature resistance R, ohm. Table I: 5.
    pub resistance_ohm: f64,
    /// Back-EMF constant k_e, V s/rad. Table I: 0.09.
    pub k_e_v_s_rad: f64,
    /// Torque constant k_tau, N m/A. Table I: 0.09.
    pub k_tau_n_m_a: f64,
}

impl Default for RobotParams {
    fn default() -> Self {
        Self::table_i()
    }
}

impl RobotParams {
    /// The paper's Table I, as read in MODEL.md.
    pub const fn table_i() -> Self {
        Self {
            d_m: 0.15,
            b_m: 0.09,
            r_m: 0.03,
            mass_kg: 4.0,
            inertia_kg_m2: 2.0,
            gear_ratio: 54.0,
            resistance_ohm: 5.0,
            k_e_v_s_rad: 0.09,
            k_tau_n_m_a: 0.09,
        }
    }

    /// Checks that every value is finite and physical. `d_m` may be 0 (C on the axle); every other
    /// value must be strictly positive.
    pub fn validate(&self) -> Result<(), ParameterError> {
        let [(d_field, d_m), others @ ..] = self.fields();
        ParameterError::check_non_negative(d_field, d_m)?;
        for (field, value) in others {
            ParameterError::check_positive(field, value)?;
        }
        Ok(())
    }

    /// The TOML keys of the parameters, in declaration order.
    pub const FIELD_NAMES: [&'static str; 9] = [
        "d_m",
        "b_m",
        "r_m",
        "mass_kg",
        "inertia_kg_m2",
        "gear_ratio",
        "resistance_ohm",
        "k_e_v_s_rad",
        "k_tau_n_m_a",
    ];

    /// Every parameter with its TOML key, in the order of [`Self::FIELD_NAMES`].
    pub fn fields(&self) -> [(&'static str, f64); 9] {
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
        std::array::from_fn(|i| (Self::FIELD_NAMES[i], values[i]))
    }

    /// These parameters, each multiplied by its factor (in the order of [`Self::FIELD_NAMES`]).
    pub fn scaled(&self, factors: [f64; 9]) -> Self {
        let [d, b, r, m, i, n, res, k_e, k_tau] = factors;
        Self {
            d_m: self.d_m * d,
            b_m: self.b_m * b,
            r_m: self.r_m * r,
            mass_kg: self.mass_kg * m,
            inertia_kg_m2: self.inertia_kg_m2 * i,
            gear_ratio: self.gear_ratio * n,
            resistance_ohm: self.resistance_ohm * res,
            k_e_v_s_rad: self.k_e_v_s_rad * k_e,
            k_tau_n_m_a: self.k_tau_n_m_a * k_tau,
        }
    }

    /// Voltage gain of the motor torque, `k1 = N k_tau / R` (eq. 8), N m/V.
    pub fn k1(&self) -> f64 {
        self.gear_ratio * self.k_tau_n_m_a / self.resistance_ohm
    }

    /// Back-EMF damping of the motor torque, `k2 = N^2 k_tau k_e / R` (eq. 8), N m s/rad.
    pub fn k2(&self) -> f64 {
        self.gear_ratio * self.gear_ratio * self.k_tau_n_m_a * self.k_e_v_s_rad
            / self.resistance_ohm
    }

    /// Wheel speeds `[omega_r, omega_l] = (v ± b w) / r`, rad/s.
    pub fn wheel_speeds_rad_s(&self, v_m_s: f64, w_rad_s: f64) -> [f64; 2] {
        [
            (v_m_s + self.b_m * w_rad_s) / self.r_m,
            (v_m_s - self.b_m * w_rad_s) / self.r_m,
        ]
    }
}

/// The closed-form dynamics of eq. 9, `etadot = Aa(eta) eta + Ba u + Fa`, with every constant
/// precomputed so that evaluating it costs a handful of multiplications.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dynamics {
    /// `Aa11 = -2 k2 / (r^2 m)`, 1/s.
    pub aa11_per_s: f64,
    /// `Aa22 = -2 k2 b^2 / (r^2 I)`, 1/s.
    pub aa22_per_s: f64,
    /// `d`, m: `Aa12 = d w`.
    pub d_m: f64,
    /// `m d / I`, 1/m: `Aa21 = -(m d / I) w`.
    pub m_d_over_i_per_m: f64,
    /// Input matrix `Ba` (eq. 9), `[[m/s^2/V], [rad/s^2/V]]`.
    pub ba: Matrix2<f64>,
    /// `Ba^-1`, computed once.
    pub ba_inv: Matrix2<f64>,
}

impl Dynamics {
    /// Builds eq. 9's matrices from validated parameters.
    pub fn new(params: &RobotParams) -> Result<Self, ParameterError> {
        params.validate()?;
        let p = params;
        let k1 = p.k1();
        let k2 = p.k2();
        let r2 = p.r_m * p.r_m;
        let ba = Matrix2::new(
            k1 / (p.r_m * p.mass_kg),
            k1 / (p.r_m * p.mass_kg),
            p.b_m * k1 / (p.r_m * p.inertia_kg_m2),
            -p.b_m * k1 / (p.r_m * p.inertia_kg_m2),
        );
        let Some(ba_inv) = ba.try_inverse().filter(|m| m.iter().all(|x| x.is_finite())) else {
            return Err(ParameterError {
                field: "b_m",
                value: p.b_m,
                allowed: "a value that makes the input matrix Ba invertible",
            });
        };
        Ok(Self {
            aa11_per_s: -2.0 * k2 / (r2 * p.mass_kg),
            aa22_per_s: -2.0 * k2 * p.b_m * p.b_m / (r2 * p.inertia_kg_m2),
            d_m: p.d_m,
            m_d_over_i_per_m: p.mass_kg * p.d_m / p.inertia_kg_m2,
            ba,
            ba_inv,
        })
    }

    /// The state matrix `Aa(eta)` of eq. 9 at angular velocity `w_rad_s`.
    pub fn aa(&self, w_rad_s: f64) -> Matrix2<f64> {
        Matrix2::new(
            self.aa11_per_s,
            self.d_m * w_rad_s,
            -self.m_d_over_i_per_m * w_rad_s,
            self.aa22_per_s,
        )
    }

    /// `Aa(eta) eta + Ba u + Fa`: the body acceleration `[m/s^2, rad/s^2]`.
    pub fn acceleration(
        &self,
        eta: &Vector2<f64>,
        u_v: &Vector2<f64>,
        fa: &Vector2<f64>,
    ) -> Vector2<f64> {
        self.aa(eta.y) * eta + self.ba * u_v + fa
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_i_constants_match_model_md() {
        let p = RobotParams::table_i();
        let dynamics = Dynamics::new(&p).expect("Table I is valid");
        assert!((p.k1() - 0.972).abs() < 1e-12);
        assert!((p.k2() - 4.72392).abs() < 1e-12);
        assert!((dynamics.aa11_per_s - -2624.4).abs() < 1e-9);
        assert!((dynamics.aa22_per_s - -42.515).abs() < 1e-3);
        let expected = Matrix2::new(8.1, 8.1, 1.458, -1.458);
        assert!((dynamics.ba - expected).abs().max() < 1e-12);
        assert!(
            (dynamics.ba * dynamics.ba_inv - Matrix2::identity())
                .abs()
                .max()
                < 1e-12
        );
    }

    #[test]
    fn non_physical_parameters_are_rejected_with_their_name() {
        let mut p = RobotParams::table_i();
        p.mass_kg = 0.0;
        let err = Dynamics::new(&p).unwrap_err();
        assert_eq!(err.field, "mass_kg");
        p.mass_kg = f64::NAN;
        assert_eq!(Dynamics::new(&p).unwrap_err().field, "mass_kg");
        let mut p = RobotParams::table_i();
        p.d_m = -0.1;
        assert_eq!(Dynamics::new(&p).unwrap_err().field, "d_m");
    }
}
