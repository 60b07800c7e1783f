//! Records written to run directories (not sent over IPC): one schema for every writer, so that the
//! offline simulator and the real-time logger produce files that compare column by column.

use serde::{Deserialize, Serialize};

/// Column names of `trajectory.csv`, in order (the serialised field names of [`TrajectoryRow`]).
pub const TRAJECTORY_HEADER: [&str; 20] = [
    "t", "x", "y", "phi", "v", "w", "x_d", "y_d", "phi_d", "v_c", "w_c", "e_x", "e_y", "e_phi",
    "s1", "s2", "gamma1", "gamma2", "u_r", "u_l",
];

/// One row of `trajectory.csv`: the state at `t_k` before `u_k` is applied, and the `u_k` computed
/// from it. SI units: s, m, rad, m/s, rad/s, V.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TrajectoryRow {
    /// Plant time `t_k = k h`, s.
    pub t: f64,
    /// Pose of point C, m.
    pub x: f64,
    /// Pose of point C, m.
    pub y: f64,
    /// Heading, rad.
    pub phi: f64,
    /// Linear velocity, m/s.
    pub v: f64,
    /// Angular velocity, rad/s.
    pub w: f64,
    /// Desired pose, m.
    pub x_d: f64,
    /// Desired pose, m.
    pub y_d: f64,
    /// Desired heading, rad.
    pub phi_d: f64,
    /// Virtual linear velocity (eq. 10), m/s.
    pub v_c: f64,
    /// Virtual angular velocity (eq. 10), rad/s.
    pub w_c: f64,
    /// Pose error in the robot frame, m.
    pub e_x: f64,
    /// Pose error in the robot frame, m.
    pub e_y: f64,
    /// Heading error, rad.
    pub e_phi: f64,
    /// Sliding variable S_1 (eq. 14), m/s.
    pub s1: f64,
    /// Sliding variable S_2 (eq. 14), rad/s.
    pub s2: f64,
    /// Adaptive gain used at this tick (eq. 17), channel 1.
    pub gamma1: f64,
    /// Adaptive gain used at this tick (eq. 17), channel 2.
    pub gamma2: f64,
    /// Right motor voltage, V.
    pub u_r: f64,
    /// Left motor voltage, V.
    pub u_l: f64,
}

impl TrajectoryRow {
    /// Whether a telemetry record is a controller step with a row: not a safe output sent for want
    /// of any sample (`SENSOR_STALE`), nor one for a sample refused for its header
    /// (`SENSOR_BAD_HEADER`), whose tick and values mean nothing.
    pub fn is_step(telemetry: &crate::ControllerTelemetry) -> bool {
        use crate::controller_flags::{SENSOR_BAD_HEADER, SENSOR_STALE};
        telemetry.mode & (SENSOR_STALE | SENSOR_BAD_HEADER) == 0
    }

    /// The row of one controller step, from the telemetry it published: the measurement it used,
    /// and what it computed from it. `period_s` turns the tick into time.
    pub fn from_telemetry(telemetry: &crate::ControllerTelemetry, period_s: f64) -> Self {
        let t = telemetry;
        Self {
            t: t.tick as f64 * period_s,
            x: t.measured_pose[0],
            y: t.measured_pose[1],
            phi: t.measured_pose[2],
            v: t.measured_velocity[0],
            w: t.measured_velocity[1],
            x_d: t.reference_pose[0],
            y_d: t.reference_pose[1],
            phi_d: t.reference_pose[2],
            v_c: t.virtual_velocity[0],
            w_c: t.virtual_velocity[1],
            e_x: t.pose_error[0],
            e_y: t.pose_error[1],
            e_phi: t.pose_error[2],
            s1: t.sliding[0],
            s2: t.sliding[1],
            gamma1: t.gamma_hat[0],
            gamma2: t.gamma_hat[1],
            u_r: t.voltage_v[0],
            u_l: t.voltage_v[1],
        }
    }
}

/// The tracking bound, m: a run tracked only if the position error of point C at its last step,
/// `hypot(e_x, e_y)`, is at most the larger of this and the error at its first step (a run may
/// end before its start-up transient has settled, but never farther off than it began).
pub const TRACKING_BOUND_M: f64 = 0.05;

/// Whether a run that began `initial_error_m` and ended `final_error_m` from its reference (the
/// position error of point C, m) kept within [`TRACKING_BOUND_M`]. NaN is never within.
pub fn within_tracking_bound(initial_error_m: f64, final_error_m: f64) -> bool {
    final_error_m <= TRACKING_BOUND_M.max(initial_error_m)
}

/// Whether a run tracked, as its `summary.json` says it (`tracking`): `never` if no step
/// tracked; `lost` if its last step was the safe output for want of a usable measurement (not a
/// hold during the plant's safe stop: [`step_lost_tracking`]), if it ended in the latched stop of
/// the safety envelope, or if its tracking error ended beyond the bound
/// ([`within_tracking_bound`]): a run is judged by its error, never by whose steps they were;
/// otherwise `tracked` if every step's output was the control law's, `partly` if some were the
/// safe output. For `lost` and `never` the run's figures mean nothing: its IAE and final pose
/// error are written as null, never as a perfect zero, and `wmr-stack` exits non-zero.
pub fn tracking_verdict(
    steps: u64,
    tracked_steps: u64,
    ended_lost: bool,
    within_bound: bool,
) -> &'static str {
    if tracked_steps == 0 {
        "never"
    } else if ended_lost || !within_bound {
        "lost"
    } else if tracked_steps < steps {
        "partly"
    } else {
        "tracked"
    }
}

/// Whether the figures of a run with this verdict (IAE, final pose error) are meaningful.
pub fn verdict_has_figures(verdict: &str) -> bool {
    matches!(verdict, "tracked" | "partly")
}

/// Whether a step with these controller flags gave the safe output for want of a usable
/// measurement (stale, refused or non-finite input, an invalid tick), as opposed to tracking or
/// holding while the plant is in safe stop.
pub fn step_lost_tracking(flags: u32) -> bool {
    use crate::controller_flags::{PLANT_STOPPED, SAFE_OUTPUT};
    flags & SAFE_OUTPUT != 0 && flags & PLANT_STOPPED == 0
}

#[cfg(test)]
mod tracking_tests {
    use super::{step_lost_tracking, tracking_verdict, verdict_has_figures, within_tracking_bound};
    use crate::controller_flags::{PLANT_STOPPED, SAFE_OUTPUT, SENSOR_STALE};

    #[test]
    fn a_run_is_judged_by_its_tracked_steps_and_how_it_ended() {
        assert_eq!(tracking_verdict(0, 0, false, true), "never");
        assert_eq!(tracking_verdict(40, 0, true, true), "never");
        assert_eq!(tracking_verdict(40, 1, true, true), "lost");
        assert_eq!(tracking_verdict(40, 39, false, true), "partly");
        assert_eq!(tracking_verdict(40, 40, false, true), "tracked");
        assert_eq!(
            tracking_verdict(40, 40, false, false),
            "lost",
            "every step the law's, but off the reference"
        );
        assert!(within_tracking_bound(0.5, 0.5) && within_tracking_bound(0.0, 0.05));
        assert!(!within_tracking_bound(0.5, 0.51) && !within_tracking_bound(0.01, 0.06));
        assert!(!within_tracking_bound(0.5, f64::NAN));
        assert!(verdict_has_figures("partly") && !verdict_has_figures("lost"));
        assert!(step_lost_tracking(SAFE_OUTPUT | SENSOR_STALE));
        assert!(!step_lost_tracking(SAFE_OUTPUT | PLANT_STOPPED));
        assert!(!step_lost_tracking(0));
    }
}
