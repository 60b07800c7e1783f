//! Live missions, the reference's side (issue 30, `docs/missions.md`): a running reference takes a
//! new trajectory of point C at a tick and passes to it continuously.
//!
//! **Continuity.** The new trajectory starts at the switch (its time 0 is the switch tick of the
//! reference) and is *blended in* from what the reference was doing: over `blend` ticks point C's
//! desired position is `p = p_old + s(u) (p_new - p_old)` with `u` from 0 to 1 and `s` the quintic
//! smoothstep (`s`, `s'`, `s''` are 0 at `u = 0`, and `s = 1`, `s' = s'' = 0` at `u = 1`): at the
//! switch, the desired position, velocity and acceleration of point C are the old reference's
//! exactly, and at the blend's end the new one's. The heading goes on being integrated through
//! point C's kinematics from the blended motion (it does not jump), so `v_d`, `w_d` and their
//! derivatives (which eq. 10 and the analytic `etadot_c` use) are continuous: the voltage has no
//! step but what the law's own dynamics give. The old reference keeps running during the blend
//! (a trajectory: its spline; the paper's formula: its pose integrated as before, its motion at
//! the RK4 stages from its analytic heading).
//!
//! Pure and allocation-free: the trajectory comes in an `Arc` built elsewhere.

use std::sync::Arc;

use crate::trajectory::{PointMotion, Trajectory};

/// The quintic smoothstep at `u` (clamped to `[0, 1]`) and its first two derivatives in `u`.
#[inline]
pub fn smoothstep(u: f64) -> [f64; 3] {
    let u = u.clamp(0.0, 1.0);
    let u2 = u * u;
    [
        u2 * u * (10.0 + u * (-15.0 + 6.0 * u)),
        u2 * (30.0 + u * (-60.0 + 30.0 * u)),
        u * (60.0 + u * (-180.0 + 120.0 * u)),
    ]
}

/// Point C's motion for a robot with heading `phi` moving with body velocities `(v, w)` and
/// accelerations `(vdot, wdot)`, point C at `d_m` ahead of the axle and at `position` (eq. 2 and
/// its derivative).
#[inline]
pub fn point_c_motion(
    position: [f64; 2],
    phi: f64,
    [v, w]: [f64; 2],
    [vdot, wdot]: [f64; 2],
    d_m: f64,
) -> PointMotion {
    let (sin, cos) = phi.sin_cos();
    PointMotion {
        position,
        velocity: [v * cos - d_m * w * sin, v * sin + d_m * w * cos],
        acceleration: [
            vdot * cos - v * w * sin - d_m * (wdot * sin + w * w * cos),
            vdot * sin + v * w * cos + d_m * (wdot * cos - w * w * sin),
        ],
    }
}

/// `old + s (new - old)` with `s = [s, s', s'']` in time (1/s, 1/s^2): position, velocity and
/// acceleration by the product rule.
#[inline]
pub fn blended(old: &PointMotion, new: &PointMotion, [s, ds, dds]: [f64; 3]) -> PointMotion {
    let mut out = PointMotion::default();
    for i in 0..2 {
        let (dp, dv, da) = (
            new.position[i] - old.position[i],
            new.velocity[i] - old.velocity[i],
            new.acceleration[i] - old.acceleration[i],
        );
        out.position[i] = old.position[i] + s * dp;
        out.velocity[i] = old.velocity[i] + s * dv + ds * dp;
        out.acceleration[i] = old.acceleration[i] + s * da + 2.0 * ds * dv + dds * dp;
    }
    out
}

/// A trajectory followed from reference tick `start_tick` (its time 0), and the segment of the
/// last evaluation (a search hint).
#[derive(Debug, Clone, PartialEq)]
pub struct Followed {
    /// The trajectory.
    pub trajectory: Arc<Trajectory>,
    /// Its search hint.
    pub segment: usize,
    /// The reference tick of its time 0.
    pub start_tick: u64,
}

/// What a blend starts from: the reference that ran before the mission.
#[derive(Debug, Clone, PartialEq)]
pub enum BlendFrom {
    /// The scenario's paper formula, with its own desired pose (integrated on during the blend).
    Paper {
        /// Its pose `[x_m, y_m, phi_rad]` at the generator's tick.
        pose: [f64; 3],
    },
    /// A trajectory (the scenario's or an earlier mission's).
    Trajectory(Followed),
}

/// A blend in progress: from what, over how many ticks from the mission's start.
#[derive(Debug, Clone, PartialEq)]
pub struct Blend {
    /// The old reference.
    pub from: BlendFrom,
    /// Its length, ticks (> 0).
    pub ticks: u64,
}

/// The mission a generator follows: its number, its trajectory from its start tick, and the
/// blend from the reference before it while that lasts.
#[derive(Debug, Clone, PartialEq)]
pub struct MissionState {
    /// The mission's number (1, 2, ...: the run's accepted missions in order).
    pub id: u32,
    /// Its trajectory.
    pub followed: Followed,
    /// The blend in, while it lasts.
    pub blend: Option<Blend>,
}

/// Why a mission cannot start now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MissionRefused {
    /// The previous mission is still being blended in.
    #[error("mission {id} is still being blended in ({left} ticks left): send the next one after")]
    Blending {
        /// The mission blending in.
        id: u32,
        /// Ticks of its blend left.
        left: u64,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_smoothstep_starts_and_ends_flat() {
        assert_eq!(smoothstep(0.0), [0.0, 0.0, 0.0]);
        let end = smoothstep(1.0);
        assert!((end[0] - 1.0).abs() < 1e-15 && end[1].abs() < 1e-12 && end[2].abs() < 1e-12);
        // Its derivatives are its derivatives.
        let h = 1e-6;
        for u in [0.1, 0.37, 0.5, 0.81] {
            let [s, ds, dds] = smoothstep(u);
            let (before, after) = (smoothstep(u - h), smoothstep(u + h));
            assert!(((after[0] - before[0]) / (2.0 * h) - ds).abs() < 1e-6);
            assert!(((after[1] - before[1]) / (2.0 * h) - dds).abs() < 1e-5);
            assert!(s > 0.0 && s < 1.0);
        }
    }

    #[test]
    fn point_c_motion_is_the_derivative_of_point_c() {
        // A robot turning with v = 0.3 + 0.1 t, w = 0.2 sin t, heading phi(t) = 0.2 (1 - cos t).
        let d = 0.15;
        let at = |t: f64| {
            let phi: f64 = 0.2 * (1.0 - t.cos());
            let (v, w) = (0.3 + 0.1 * t, 0.2 * t.sin());
            (phi, [v, w], [0.1, 0.2 * t.cos()])
        };
        let h = 1e-5;
        let t = 0.7;
        let (phi, vel, acc) = at(t);
        let motion = point_c_motion([0.0; 2], phi, vel, acc, d);
        let velocity_at = |t: f64| {
            let (phi, vel, acc) = at(t);
            point_c_motion([0.0; 2], phi, vel, acc, d).velocity
        };
        let (before, after) = (velocity_at(t - h), velocity_at(t + h));
        for i in 0..2 {
            let numeric = (after[i] - before[i]) / (2.0 * h);
            assert!((numeric - motion.acceleration[i]).abs() < 1e-8, "{i}");
        }
    }
}
