//! Point-C kinematics (paper eq. 2) and the fixed-step RK4 integrator shared by the plant and the
//! reference generator.

use nalgebra::SVector;

/// Sine and cosine of angles close to a fixed anchor angle, without a libm call per evaluation.
///
/// RK4 evaluates `sin`/`cos` of the heading (and of time-driven sinusoids) at every stage, 40 times
/// per 1 ms tick, always within a few mrad of the value at the tick's start. `AngleNear` computes
/// `sin_cos` of the anchor once and then uses the angle-addition formulas with Taylor polynomials
/// of the small offset `e`: for `|e| <= 0.03` rad the truncation error is below 1e-19, far under
/// one ulp. Larger offsets fall back to `f64::sin_cos`. Results differ from a direct `sin_cos` by
/// at most a couple of ulps, and are deterministic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AngleNear {
    anchor_rad: f64,
    sin_anchor: f64,
    cos_anchor: f64,
}

impl AngleNear {
    /// Largest offset from the anchor served by the polynomials, rad.
    pub const MAX_OFFSET_RAD: f64 = 0.03;

    /// Anchors at `anchor_rad` (one `sin_cos` call).
    #[inline]
    pub fn new(anchor_rad: f64) -> Self {
        let (sin_anchor, cos_anchor) = anchor_rad.sin_cos();
        Self {
            anchor_rad,
            sin_anchor,
            cos_anchor,
        }
    }

    /// `(sin(angle), cos(angle))`.
    #[inline]
    pub fn sin_cos(&self, angle_rad: f64) -> (f64, f64) {
        let e = angle_rad - self.anchor_rad;
        // NaN offsets also take the libm path.
        if !Self::serves(e) {
            return angle_rad.sin_cos();
        }
        self.combine(Self::offset_sin_cos(e))
    }

    /// The anchor, rad.
    #[inline]
    pub fn anchor_rad(&self) -> f64 {
        self.anchor_rad
    }

    /// Whether an offset `e_rad` from the anchor is served by the polynomials (false for NaN).
    #[inline]
    pub fn serves(e_rad: f64) -> bool {
        e_rad.abs() <= Self::MAX_OFFSET_RAD
    }

    /// `(sin e, cos e)` of a small offset by the Taylor polynomials (`|e| <= MAX_OFFSET_RAD`);
    /// branch-free, so that a batch of lanes vectorises.
    #[inline]
    pub fn offset_sin_cos(e_rad: f64) -> (f64, f64) {
        const S3: f64 = 1.0 / 6.0;
        const S5: f64 = 1.0 / 20.0;
        const S7: f64 = 1.0 / 42.0;
        const C2: f64 = 0.5;
        const C4: f64 = 1.0 / 12.0;
        const C6: f64 = 1.0 / 30.0;
        const C8: f64 = 1.0 / 56.0;
        let e = e_rad;
        let e2 = e * e;
        let sin_e = e * (1.0 - e2 * S3 * (1.0 - e2 * S5 * (1.0 - e2 * S7)));
        let cos_e = 1.0 - e2 * C2 * (1.0 - e2 * C4 * (1.0 - e2 * C6 * (1.0 - e2 * C8)));
        (sin_e, cos_e)
    }

    /// `(sin, cos)` of anchor + e from `(sin e, cos e)` (angle addition).
    #[inline]
    pub fn combine(&self, (sin_e, cos_e): (f64, f64)) -> (f64, f64) {
        (
            self.sin_anchor * cos_e + self.cos_anchor * sin_e,
            self.cos_anchor * cos_e - self.sin_anchor * sin_e,
        )
    }
}

/// Velocity of point C in the world frame, eq. 2: `[xdot_m_s, ydot_m_s, phidot_rad_s]` for heading
/// `phi_rad` and body velocities `v_m_s`, `w_rad_s`, with C at `d_m` ahead of the axle.
#[inline]
pub fn point_c_velocity(d_m: f64, phi_rad: f64, v_m_s: f64, w_rad_s: f64) -> [f64; 3] {
    point_c_velocity_from(d_m, phi_rad.sin_cos(), v_m_s, w_rad_s)
}

/// [`point_c_velocity`] with `(sin phi, cos phi)` already known.
#[inline]
pub fn point_c_velocity_from(
    d_m: f64,
    (sin, cos): (f64, f64),
    v_m_s: f64,
    w_rad_s: f64,
) -> [f64; 3] {
    [
        v_m_s * cos - d_m * w_rad_s * sin,
        v_m_s * sin + d_m * w_rad_s * cos,
        w_rad_s,
    ]
}

/// One classic fourth-order Runge-Kutta step of `y' = f(t, y)` from `(t_s, y)` over `dt_s`.
#[inline]
pub fn rk4_step<const N: usize>(
    t_s: f64,
    y: &SVector<f64, N>,
    dt_s: f64,
    mut f: impl FnMut(f64, &SVector<f64, N>) -> SVector<f64, N>,
) -> SVector<f64, N> {
    let half = 0.5 * dt_s;
    let k1 = f(t_s, y);
    let k2 = f(t_s + half, &(y + k1 * half));
    let k3 = f(t_s + half, &(y + k2 * half));
    let k4 = f(t_s + dt_s, &(y + k3 * dt_s));
    y + (k1 + (k2 + k3) * 2.0 + k4) * (dt_s / 6.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector1;

    #[test]
    fn rk4_is_fourth_order_on_exponential_decay() {
        // y' = -y, y(0) = 1: the error at t = 1 must shrink ~16x when the step halves.
        let error = |steps: usize| {
            let dt = 1.0 / steps as f64;
            let mut y = Vector1::new(1.0);
            for i in 0..steps {
                y = rk4_step(i as f64 * dt, &y, dt, |_, y| -y);
            }
            (y.x - (-1.0f64).exp()).abs()
        };
        let ratio = error(10) / error(20);
        assert!((14.0..18.0).contains(&ratio), "ratio {ratio}");
    }

    #[test]
    fn angle_near_matches_libm_to_a_few_ulps() {
        for anchor in [0.0, 0.7, -2.5, 3.2, 1e3] {
            let near = AngleNear::new(anchor);
            for i in -300..=300 {
                let angle = anchor + f64::from(i) * 1e-4;
                let (s, c) = near.sin_cos(angle);
                let (s_ref, c_ref) = angle.sin_cos();
                assert!((s - s_ref).abs() <= 4.0 * f64::EPSILON, "{anchor} {i}");
                assert!((c - c_ref).abs() <= 4.0 * f64::EPSILON, "{anchor} {i}");
            }
            // Far from the anchor (and for NaN) it falls back to libm.
            assert_eq!(near.sin_cos(anchor + 1.0), (anchor + 1.0).sin_cos());
            assert!(near.sin_cos(f64::NAN).0.is_nan());
        }
    }

    #[test]
    fn point_c_moves_sideways_when_turning_in_place() {
        let [xd, yd, phid] = point_c_velocity(0.15, 0.0, 0.0, 1.0);
        assert_eq!(xd, 0.0);
        assert!((yd - 0.15).abs() < 1e-15);
        assert_eq!(phid, 1.0);
    }
}
