//! Wheel-encoder odometry of a differential-drive robot, as a plain library (no I/O, no
//! allocation): what a real drive hands the controller instead of the emulator's true pose.
//!
//! - [`EncoderUnwrap`] turns a device's 32-bit encoder register (RoboClaw's quadrature count,
//!   DYNAMIXEL's Present Position) into a continuous count: each new reading is taken as the
//!   nearest step from the last one (a signed 32-bit difference), so a register that wraps past
//!   `u32::MAX` (or below 0) keeps counting. It needs fewer than 2^31 counts between two readings.
//! - [`Odometry`] integrates the wheels' travel into the pose of the axle midpoint P by exact arc
//!   integration, as ros2_controllers' `diff_drive_controller` does (`Odometry::integrateExact`:
//!   a circular arc for each step, the second-order Runge-Kutta step when the heading change is
//!   below 1e-6 rad), and reports the pose of point C, `d` ahead of P (paper eq. 1: `x_C = x_P +
//!   d cos(phi)`), as the controller uses it.
//! - Velocities are the travel over a rolling window of the last [`Odometry::window`] steps
//!   divided by its time (ros2_controllers' rolling mean, `velocity_rolling_window_size`): an
//!   encoder count of `2 pi r / counts_per_rev` metres over one 1 ms step would otherwise be a
//!   velocity step of metres per second.

use crate::{ParameterError, RobotParams};

/// The encoders and the wheels they measure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncoderGeometry {
    /// Encoder counts per wheel revolution (after the gearbox), counts/rev.
    pub counts_per_wheel_rev: f64,
    /// Wheel radius r, m.
    pub wheel_radius_m: f64,
    /// Half the distance between the wheels b, m.
    pub half_track_m: f64,
    /// Distance d from the axle midpoint P to point C, m.
    pub point_c_ahead_m: f64,
    /// Direction of each encoder `[right, left]`: +1 when its count grows as the wheel drives the
    /// robot forward, -1 when it falls.
    pub direction: [f64; 2],
}

impl EncoderGeometry {
    /// The encoders of `robot`'s wheels (its `r`, `b`, `d`), `counts_per_wheel_rev` a
    /// revolution, each counting in `direction` (`[right, left]`, +1 or -1).
    pub fn of(robot: &RobotParams, counts_per_wheel_rev: f64, direction: [i8; 2]) -> Self {
        Self {
            counts_per_wheel_rev,
            wheel_radius_m: robot.r_m,
            half_track_m: robot.b_m,
            point_c_ahead_m: robot.d_m,
            direction: direction.map(f64::from),
        }
    }

    /// The body velocities `[v_m_s, w_rad_s]` of wheel speeds `[omega_r, omega_l]` (rad/s):
    /// `v = r (omega_r + omega_l) / 2`, `w = r (omega_r - omega_l) / 2b`.
    pub fn body_velocity(&self, wheel_speed_rad_s: [f64; 2]) -> [f64; 2] {
        let (r, b) = (self.wheel_radius_m, self.half_track_m);
        [
            r * (wheel_speed_rad_s[0] + wheel_speed_rad_s[1]) / 2.0,
            r * (wheel_speed_rad_s[0] - wheel_speed_rad_s[1]) / (2.0 * b),
        ]
    }

    /// Checks every field: positive counts, radius and track; `d` not negative; directions +-1.
    pub fn validate(&self) -> Result<(), ParameterError> {
        ParameterError::check_positive("counts_per_wheel_rev", self.counts_per_wheel_rev)?;
        ParameterError::check_positive("wheel_radius_m", self.wheel_radius_m)?;
        ParameterError::check_positive("half_track_m", self.half_track_m)?;
        ParameterError::check_non_negative("point_c_ahead_m", self.point_c_ahead_m)?;
        for (field, sign) in [
            ("direction[0] (right)", self.direction[0]),
            ("direction[1] (left)", self.direction[1]),
        ] {
            if sign != 1.0 && sign != -1.0 {
                return Err(ParameterError {
                    field,
                    value: sign,
                    allowed: "1 or -1",
                });
            }
        }
        Ok(())
    }

    /// Wheel travel per encoder count, m.
    pub fn metres_per_count(&self) -> f64 {
        core::f64::consts::TAU * self.wheel_radius_m / self.counts_per_wheel_rev
    }
}

/// A 32-bit encoder register read as a continuous count.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EncoderUnwrap {
    last: Option<u32>,
    total: i64,
}

impl EncoderUnwrap {
    /// Takes a new reading of the register; returns the continuous count (the first reading is
    /// count 0: odometry measures travel from where it started).
    pub fn update(&mut self, raw: u32) -> i64 {
        if let Some(last) = self.last {
            // The nearest step: a signed 32-bit difference, whichever way the register wrapped.
            self.total += i64::from(raw.wrapping_sub(last) as i32);
        }
        self.last = Some(raw);
        self.total
    }
}

/// Longest velocity window [`Odometry`] keeps, steps.
pub const MAX_VELOCITY_WINDOW: usize = 64;

/// What one odometry step estimates.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OdometryEstimate {
    /// Pose of point C `[x, y, phi]`, m, m, rad (phi not wrapped: it counts turns).
    pub pose: [f64; 3],
    /// Body velocities `[v, w]` (forward speed of P, m/s; yaw rate, rad/s), over the window.
    pub velocity: [f64; 2],
    /// Wheel speeds `[right, left]`, rad/s, over the window.
    pub wheel_speed_rad_s: [f64; 2],
}

/// Differential-drive odometry from two wheels' encoder counts (see the module).
#[derive(Debug, Clone)]
pub struct Odometry {
    geometry: EncoderGeometry,
    /// Pose of the axle midpoint P `[x, y, phi]`.
    axle: [f64; 3],
    last_counts: Option<[i64; 2]>,
    /// The last steps' wheel travel `[right, left]` (m) and time (s), a ring of `window`.
    steps: [([f64; 2], f64); MAX_VELOCITY_WINDOW],
    window: usize,
    next: usize,
    filled: usize,
}

impl Odometry {
    /// The encoders and wheels it integrates.
    pub fn geometry(&self) -> &EncoderGeometry {
        &self.geometry
    }

    /// Odometry starting with point C at `pose_c` (`[x, y, phi]`), its velocities averaged over
    /// the last `window` steps (1 to [`MAX_VELOCITY_WINDOW`]).
    pub fn new(
        geometry: EncoderGeometry,
        pose_c: [f64; 3],
        window: usize,
    ) -> Result<Self, ParameterError> {
        geometry.validate()?;
        if !(1..=MAX_VELOCITY_WINDOW).contains(&window) {
            return Err(ParameterError {
                field: "velocity_window",
                value: window as f64,
                allowed: "1 to 64 steps",
            });
        }
        for (field, value) in [
            ("initial x", pose_c[0]),
            ("initial y", pose_c[1]),
            ("initial phi", pose_c[2]),
        ] {
            ParameterError::check_finite(field, value)?;
        }
        let d = geometry.point_c_ahead_m;
        let phi = pose_c[2];
        Ok(Self {
            geometry,
            axle: [pose_c[0] - d * phi.cos(), pose_c[1] - d * phi.sin(), phi],
            last_counts: None,
            steps: [([0.0; 2], 0.0); MAX_VELOCITY_WINDOW],
            window,
            next: 0,
            filled: 0,
        })
    }

    /// The velocity window, steps.
    pub fn window(&self) -> usize {
        self.window
    }

    /// Takes the continuous counts `[right, left]` (from [`EncoderUnwrap`]) read `dt_s` after
    /// the previous ones, and returns the new estimate. The first call sets the reference counts
    /// and moves nothing. A `dt_s` that is not positive (a repeated reading) moves the pose but
    /// leaves the velocities as they were. Allocation-free.
    pub fn update(&mut self, counts: [i64; 2], dt_s: f64) -> OdometryEstimate {
        let Some(last) = self.last_counts.replace(counts) else {
            return self.estimate();
        };
        let per_count = self.geometry.metres_per_count();
        let travel = [0, 1].map(|i| {
            // Differences of continuous counts are far below 2^53: exact as f64.
            (counts[i] - last[i]) as f64 * per_count * self.geometry.direction[i]
        });
        self.integrate(travel);
        if dt_s > 0.0 && dt_s.is_finite() {
            self.steps[self.next] = (travel, dt_s);
            self.next = (self.next + 1) % self.window;
            self.filled = (self.filled + 1).min(self.window);
        }
        self.estimate()
    }

    /// Exact arc integration of one step's wheel travel `[right, left]`, m.
    fn integrate(&mut self, [right, left]: [f64; 2]) {
        let linear = 0.5 * (right + left);
        let angular = (right - left) / (2.0 * self.geometry.half_track_m);
        let [x, y, heading] = &mut self.axle;
        if angular.abs() < 1e-6 {
            // Second-order Runge-Kutta (ros2_controllers' integrateRungeKutta2).
            let direction = *heading + 0.5 * angular;
            *x += linear * direction.cos();
            *y += linear * direction.sin();
            *heading += angular;
        } else {
            let old = *heading;
            let radius = linear / angular;
            *heading += angular;
            *x += radius * (heading.sin() - old.sin());
            *y -= radius * (heading.cos() - old.cos());
        }
    }

    /// The estimate now: point C's pose and the window's velocities.
    pub fn estimate(&self) -> OdometryEstimate {
        let [x, y, phi] = self.axle;
        let d = self.geometry.point_c_ahead_m;
        let (mut travel, mut time) = ([0.0; 2], 0.0);
        for (step, dt) in &self.steps[..self.filled] {
            travel[0] += step[0];
            travel[1] += step[1];
            time += dt;
        }
        let speed = if time > 0.0 {
            travel.map(|t| t / time)
        } else {
            [0.0; 2]
        };
        let r = self.geometry.wheel_radius_m;
        OdometryEstimate {
            pose: [x + d * phi.cos(), y + d * phi.sin(), phi],
            velocity: [
                0.5 * (speed[0] + speed[1]),
                (speed[0] - speed[1]) / (2.0 * self.geometry.half_track_m),
            ],
            wheel_speed_rad_s: speed.map(|s| s / r),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::f64::consts::{PI, TAU};

    /// Table I's wheels with a 4096-count encoder (an XL430's Present Position per turn).
    fn geometry() -> EncoderGeometry {
        EncoderGeometry {
            counts_per_wheel_rev: 4096.0,
            wheel_radius_m: 0.03,
            half_track_m: 0.09,
            point_c_ahead_m: 0.15,
            direction: [1.0, 1.0],
        }
    }

    #[test]
    fn a_32_bit_register_keeps_counting_across_its_wrap_both_ways() {
        let mut encoder = EncoderUnwrap::default();
        assert_eq!(encoder.update(u32::MAX - 2), 0);
        assert_eq!(encoder.update(3), 6, "up through the wrap");
        assert_eq!(encoder.update(u32::MAX), 2, "back down through it");
        assert_eq!(encoder.update(u32::MAX - 1000), -998);
        // A reading 2^31 - 1 counts on is still forward.
        let mut far = EncoderUnwrap::default();
        far.update(0);
        assert_eq!(far.update(i32::MAX as u32), i64::from(i32::MAX));
    }

    #[test]
    fn equal_travel_drives_straight_and_point_c_is_d_ahead() {
        let mut odometry = Odometry::new(geometry(), [0.15, 0.0, 0.0], 10).unwrap();
        odometry.update([0, 0], 0.001);
        // One wheel turn each: 2 pi r forward.
        let estimate = odometry.update([4096, 4096], 1.0);
        assert!(
            (estimate.pose[0] - (0.15 + TAU * 0.03)).abs() < 1e-12,
            "{estimate:?}"
        );
        assert_eq!(estimate.pose[1], 0.0);
        assert_eq!(estimate.pose[2], 0.0);
        assert!((estimate.velocity[0] - TAU * 0.03).abs() < 1e-12);
        assert!((estimate.wheel_speed_rad_s[0] - TAU).abs() < 1e-12);
    }

    #[test]
    fn opposite_travel_turns_on_the_spot_and_swings_point_c_around_p() {
        let mut odometry = Odometry::new(geometry(), [0.15, 0.0, 0.0], 1).unwrap();
        odometry.update([0, 0], 0.001);
        // Each wheel travels b * pi / 2 the opposite way: a quarter turn about P.
        let counts = (0.09 * PI / 2.0 / geometry().metres_per_count()).round() as i64;
        let estimate = odometry.update([counts, -counts], 0.5);
        let phi = estimate.pose[2];
        assert!((phi - PI / 2.0).abs() < 1e-3, "{phi}");
        // P stayed at the origin: C is d along the new heading.
        assert!((estimate.pose[0] - 0.15 * phi.cos()).abs() < 1e-12);
        assert!((estimate.pose[1] - 0.15 * phi.sin()).abs() < 1e-12);
        assert!(estimate.velocity[0].abs() < 1e-12);
        assert!((estimate.velocity[1] - phi / 0.5).abs() < 1e-9);
    }

    /// A constant-curvature drive, in steps of any size, ends on the closed-form circle: the
    /// integration is exact for arcs, not a first-order approximation.
    #[test]
    fn arcs_are_integrated_exactly_whatever_the_step() {
        let per_count = geometry().metres_per_count();
        let (right, left) = (30i64, 20i64);
        for steps in [1usize, 7, 1000] {
            let mut odometry = Odometry::new(geometry(), [0.15, 0.0, 0.0], 10).unwrap();
            odometry.update([0, 0], 0.001);
            let mut estimate = OdometryEstimate::default();
            for k in 1..=steps as i64 {
                estimate = odometry.update(
                    [
                        right * 1000 / steps as i64 * k,
                        left * 1000 / steps as i64 * k,
                    ],
                    0.001,
                );
            }
            let (sr, sl) = (
                (right * 1000 / steps as i64 * steps as i64) as f64 * per_count,
                (left * 1000 / steps as i64 * steps as i64) as f64 * per_count,
            );
            let angle = (sr - sl) / 0.18;
            let radius = 0.5 * (sr + sl) / angle;
            let p = [radius * angle.sin(), radius * (1.0 - angle.cos())];
            let c = [p[0] + 0.15 * angle.cos(), p[1] + 0.15 * angle.sin()];
            assert!(
                (estimate.pose[0] - c[0]).abs() < 1e-12,
                "{steps}: {estimate:?} vs {c:?}"
            );
            assert!(
                (estimate.pose[1] - c[1]).abs() < 1e-12,
                "{steps}: {estimate:?} vs {c:?}"
            );
            assert!((estimate.pose[2] - angle).abs() < 1e-12);
        }
    }

    #[test]
    fn a_reversed_encoder_is_read_the_right_way_round() {
        let reversed = EncoderGeometry {
            direction: [1.0, -1.0],
            ..geometry()
        };
        let mut odometry = Odometry::new(reversed, [0.0; 3], 4).unwrap();
        odometry.update([0, 0], 0.001);
        let estimate = odometry.update([100, -100], 0.01);
        assert!(estimate.velocity[0] > 0.0 && estimate.velocity[1].abs() < 1e-12);
    }

    #[test]
    fn velocities_are_the_windows_mean_and_ignore_a_repeated_reading() {
        let mut odometry = Odometry::new(geometry(), [0.0; 3], 4).unwrap();
        odometry.update([0, 0], 0.001);
        // One count every other millisecond: a 1-step estimate would jump between 0 and 2x.
        let mut counts = 0;
        let mut speeds = Vec::new();
        for k in 1..=20 {
            if k % 2 == 0 {
                counts += 1;
            }
            speeds.push(odometry.update([counts, counts], 0.001).velocity[0]);
        }
        let mean = geometry().metres_per_count() / 0.002;
        for speed in &speeds[4..] {
            assert!((speed - mean).abs() < 1e-12, "{speed} vs {mean}");
        }
        let before = odometry.estimate();
        let repeated = odometry.update([counts, counts], 0.0);
        assert_eq!(repeated.velocity, before.velocity);
    }

    #[test]
    fn bad_geometry_is_refused_naming_the_field() {
        let error = Odometry::new(
            EncoderGeometry {
                counts_per_wheel_rev: 0.0,
                ..geometry()
            },
            [0.0; 3],
            4,
        )
        .unwrap_err();
        assert_eq!(error.field, "counts_per_wheel_rev");
        let error = Odometry::new(
            EncoderGeometry {
                direction: [1.0, 0.5],
                ..geometry()
            },
            [0.0; 3],
            4,
        )
        .unwrap_err();
        assert!(
            error.to_string().contains("direction[1] (left) = 0.5"),
            "{error}"
        );
        let error = Odometry::new(geometry(), [0.0; 3], 65).unwrap_err();
        assert_eq!(error.field, "velocity_window");
        let error = Odometry::new(geometry(), [f64::NAN, 0.0, 0.0], 4).unwrap_err();
        assert_eq!(error.field, "initial x");
    }
}
