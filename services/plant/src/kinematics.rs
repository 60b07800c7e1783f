//! Point-C kinematics (paper eq. 2) and the fixed-step RK4 integrator shared by the plant and the
//! reference generator.

use nalgebra::SVector;

/// Velocity of point C in the world frame, eq. 2: `[xdot_m_s, ydot_m_s, phidot_rad_s]` for heading
/// `phi_rad` and body velocities `v_m_s`, `w_rad_s`, with C at `d_m` ahead of the axle.
#[inline]
pub fn point_c_velocity(d_m: f64, phi_rad: f64, v_m_s: f64, w_rad_s: f64) -> [f64; 3] {
    let (sin, cos) = phi_rad.sin_cos();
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
    fn point_c_moves_sideways_when_turning_in_place() {
        let [xd, yd, phid] = point_c_velocity(0.15, 0.0, 0.0, 1.0);
        assert_eq!(xd, 0.0);
        assert!((yd - 0.15).abs() < 1e-15);
        assert_eq!(phid, 1.0);
    }
}
