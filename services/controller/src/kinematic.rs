//! The backstepping kinematic controller of paper eq. 10 and the analytic derivative of its output.

use serde::{Deserialize, Serialize};
use wmr_model::{point_c_velocity, point_c_velocity_from};

use crate::reference::DesiredState;

/// Which form of the angular virtual velocity to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum KinematicLaw {
    /// Eq. 10 exactly as printed: `w_c = w_d + k_y e_y + v_d k_phi sin(e_phi)` (the default).
    #[default]
    Printed,
    /// Kanayama's form `w_c = w_d + v_d (k_y e_y + k_phi sin e_phi)`, for which eq. 13 holds exactly.
    Kanayama,
}

/// Which rotation takes the world-frame error into the robot frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorRotation {
    /// `e_x = cos(phi) dx + sin(phi) dy`, `e_y = -sin(phi) dx + cos(phi) dy` (the default; correct).
    #[default]
    Standard,
    /// The transposed rotation printed in the paper. Wrong: the loop diverges once phi passes about
    /// pi/2. Kept only as a regression guard on MODEL.md.
    PaperPrinted,
}

/// Gains and form of the kinematic law.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KinematicGains {
    /// `k_x`, 1/s.
    pub k_x: f64,
    /// `k_y`, 1/(m s) (printed law) or 1/m^2 (Kanayama).
    pub k_y: f64,
    /// `k_phi`, 1/m (printed law) or 1/m (Kanayama).
    pub k_phi: f64,
    /// Form of `w_c`.
    pub law: KinematicLaw,
    /// Error rotation.
    pub rotation: ErrorRotation,
}

/// Tracking errors and the virtual velocities computed from them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KinematicOutput {
    /// `[e_x_m, e_y_m, e_phi_rad]` in the robot frame.
    pub pose_error: [f64; 3],
    /// `eta_c = [v_c_m_s, w_c_rad_s]` (eq. 10).
    pub eta_c: [f64; 2],
    /// Analytic time derivative of `eta_c` along the measured motion, `[m/s^2, rad/s^2]`.
    pub etadot_c: [f64; 2],
}

impl KinematicGains {
    /// Eq. 10 and its derivative for the measured pose and velocities of point C (at `d_m`).
    ///
    /// `etadot_c` follows from the error dynamics with the measured `eta`:
    /// `e_xy = R(phi) (p_d - p)`, so `edot_xy = Rdot(phi) (p_d - p) + R(phi) (pdot_d - pdot)`, with
    /// `pdot` from eq. 2 for the robot and for the reference, and `edot_phi = w_d - w`.
    #[inline]
    pub fn compute(
        &self,
        d_m: f64,
        desired: &DesiredState,
        pose: &[f64; 3],
        velocity: &[f64; 2],
    ) -> KinematicOutput {
        let [x_d, y_d, phi_d] = desired.pose;
        let [v_d, w_d] = desired.velocity;
        let [vdot_d, wdot_d] = desired.acceleration;
        let [x, y, phi] = *pose;
        let [v, w] = *velocity;
        let (sin, cos) = phi.sin_cos();
        // sigma = +1: standard rotation; -1: the paper's transposed one.
        let sigma = match self.rotation {
            ErrorRotation::Standard => 1.0,
            ErrorRotation::PaperPrinted => -1.0,
        };
        let (dx, dy) = (x_d - x, y_d - y);
        let e_x = cos * dx + sigma * sin * dy;
        let e_y = -sigma * sin * dx + cos * dy;
        let e_phi = phi_d - phi;

        let robot = point_c_velocity_from(d_m, (sin, cos), v, w);
        let reference = point_c_velocity(d_m, phi_d, v_d, w_d);
        let (ddx, ddy) = (reference[0] - robot[0], reference[1] - robot[1]);
        let edot_x = w * (-sin * dx + sigma * cos * dy) + cos * ddx + sigma * sin * ddy;
        let edot_y = w * (-sigma * cos * dx - sin * dy) - sigma * sin * ddx + cos * ddy;
        let edot_phi = w_d - w;

        let (sin_e, cos_e) = e_phi.sin_cos();
        let v_c = v_d * cos_e + self.k_x * e_x;
        let vdot_c = vdot_d * cos_e - v_d * sin_e * edot_phi + self.k_x * edot_x;
        let (w_c, wdot_c) = match self.law {
            KinematicLaw::Printed => (
                w_d + self.k_y * e_y + v_d * self.k_phi * sin_e,
                wdot_d + self.k_y * edot_y + self.k_phi * (vdot_d * sin_e + v_d * cos_e * edot_phi),
            ),
            KinematicLaw::Kanayama => {
                let inner = self.k_y * e_y + self.k_phi * sin_e;
                let inner_dot = self.k_y * edot_y + self.k_phi * cos_e * edot_phi;
                (w_d + v_d * inner, wdot_d + vdot_d * inner + v_d * inner_dot)
            }
        };
        KinematicOutput {
            pose_error: [e_x, e_y, e_phi],
            eta_c: [v_c, w_c],
            etadot_c: [vdot_c, wdot_c],
        }
    }

    /// Lyapunov function of eq. 11, `V0 = (e_x^2 + e_y^2) / 2 + (1 - cos e_phi) / k_y`.
    pub fn lyapunov_v0(&self, pose_error: &[f64; 3]) -> f64 {
        let [e_x, e_y, e_phi] = *pose_error;
        0.5 * (e_x * e_x + e_y * e_y) + (1.0 - e_phi.cos()) / self.k_y
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gains(law: KinematicLaw, rotation: ErrorRotation) -> KinematicGains {
        KinematicGains {
            k_x: 1.0,
            k_y: 1.0,
            k_phi: 1.5,
            law,
            rotation,
        }
    }

    /// Propagates robot and reference with eq. 2 over a tiny step and compares the finite
    /// difference of eta_c with the analytic etadot_c.
    #[test]
    fn analytic_derivative_matches_a_central_difference() {
        let d = 0.15;
        for law in [KinematicLaw::Printed, KinematicLaw::Kanayama] {
            for rotation in [ErrorRotation::Standard, ErrorRotation::PaperPrinted] {
                let g = gains(law, rotation);
                let pose = [0.3, -0.2, 2.1];
                let vel = [0.25, -0.4];
                let desired = DesiredState {
                    pose: [0.1, 0.4, 1.7],
                    velocity: [0.3, 0.05],
                    acceleration: [0.02, 0.007],
                };
                let at = |dt: f64| {
                    let pd = point_c_velocity(d, pose[2], vel[0], vel[1]);
                    let rd = point_c_velocity(
                        d,
                        desired.pose[2],
                        desired.velocity[0],
                        desired.velocity[1],
                    );
                    let p = [
                        pose[0] + pd[0] * dt,
                        pose[1] + pd[1] * dt,
                        pose[2] + pd[2] * dt,
                    ];
                    let r = DesiredState {
                        pose: [
                            desired.pose[0] + rd[0] * dt,
                            desired.pose[1] + rd[1] * dt,
                            desired.pose[2] + rd[2] * dt,
                        ],
                        velocity: [
                            desired.velocity[0] + desired.acceleration[0] * dt,
                            desired.velocity[1] + desired.acceleration[1] * dt,
                        ],
                        acceleration: desired.acceleration,
                    };
                    g.compute(d, &r, &p, &vel).eta_c
                };
                let h = 1e-6;
                let (plus, minus) = (at(h), at(-h));
                let analytic = g.compute(d, &desired, &pose, &vel).etadot_c;
                for i in 0..2 {
                    let numeric = (plus[i] - minus[i]) / (2.0 * h);
                    assert!(
                        (numeric - analytic[i]).abs() < 1e-6,
                        "{law:?} {rotation:?} channel {i}: {numeric} vs {analytic:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn paper_initial_condition_by_hand() {
        let g = gains(KinematicLaw::Printed, ErrorRotation::Standard);
        let desired = DesiredState {
            pose: [0.0; 3],
            velocity: [0.3, 0.0],
            acceleration: [0.0, 0.007],
        };
        let out = g.compute(0.15, &desired, &[0.3, 0.4, 0.0], &[0.0, 0.0]);
        assert_eq!(out.pose_error, [-0.3, -0.4, 0.0]);
        assert!((out.eta_c[0] - 0.0).abs() < 1e-15);
        assert!((out.eta_c[1] - -0.4).abs() < 1e-15);
        assert!((out.etadot_c[0] - 0.3).abs() < 1e-15);
        assert!((out.etadot_c[1] - 0.007).abs() < 1e-15);
    }
}
