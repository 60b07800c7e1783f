//! Paths from waypoints (`[reference] kind = "path"`, `docs/missions.md`): a CSV of waypoints of
//! point C (`x, y`, optional `phi`) turned into a smooth path, time-parametrised under declared
//! limits so that the robot starts and ends at rest, and handed to [`Trajectory`] as a
//! time-stamped trajectory (so that the loop evaluates a path exactly as it evaluates a file of
//! samples, with the same heading, checks and cost).
//!
//! **The path.** A cubic spline per axis through the waypoints, parametrised by the chord length
//! (the distance between consecutive waypoints): C2, its curvature continuous. A waypoint's `phi`
//! fixes the direction of travel of point C there (the spline's end slope, unit length): at the
//! first and the last waypoint the spline stays C2; at an interior one the spline is split into
//! two clamped ones (C1 there: the curvature may step, which the time parametrisation's
//! smoothing turns into a finite rate of change of `w`). The curvature is checked on a grid of at
//! most [`GRID_M`] along the path; a turn tighter than `max_curvature_1_m` is refused, naming the
//! waypoints around it.
//!
//! **The time parametrisation.** Point C's speed along the path is limited by `max_speed_m_s`
//! and by `max_angular_speed_rad_s / |curvature|` (its direction turns at speed times curvature),
//! each at [`PLAN_FRACTION`] of the limit; a forward and a backward pass under
//! `max_accel_m_s2` from rest to rest give the fastest profile (constant acceleration between grid
//! points). That profile's acceleration steps; its position along the path is then averaged in
//! time with a triangular kernel `accel_ramp_s` wide (two moving averages of half that width):
//! acceleration continuous, jerk at most `4 max_accel / accel_ramp_s`, speed and acceleration
//! never above the profile's bounds (an average of them), the speed limit taken beforehand as its
//! minimum within the distance the kernel can span (`max_speed * accel_ramp_s`), so that the
//! average respects it where it lands. The averaged motion starts and ends at rest with zero
//! acceleration; it is sampled every [`sample_interval_s`] and splined in time like a trajectory
//! file. The result is checked against the limits themselves (not the fraction) by the
//! trajectory's load check.
//!
//! Pure: parsing takes the file's text, nothing here reads a file or a clock.

use crate::trajectory::{
    Column, CubicSpline, MotionLimits, Samples, Trajectory, TrajectoryCheck, TrajectoryError,
    read_numbers,
};

/// The time parametrisation aims at this fraction of the speed, acceleration and turning-rate
/// limits, leaving room for the interpolation in time (measured on the library's paths: within
/// 1 % of the aim).
pub const PLAN_FRACTION: f64 = 0.98;

/// The largest spacing of the grid along the path on which the curvature is checked and the
/// speed profile computed, m (at least 8 grid steps between two waypoints).
pub const GRID_M: f64 = 0.02;

/// Two waypoints closer than this (m) are one point repeated: refused.
pub const MIN_WAYPOINT_SPACING_M: f64 = 1e-3;

/// The limits a path is planned under (`[reference]` keys of `kind = "path"`), SI units, each
/// finite and > 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathLimits {
    /// Point C's speed, m/s (`max_speed_m_s`).
    pub speed_m_s: f64,
    /// Point C's acceleration along the path, m/s^2 (`max_accel_m_s2`).
    pub accel_m_s2: f64,
    /// The rate at which point C's direction turns, rad/s (`max_angular_speed_rad_s`).
    pub angular_speed_rad_s: f64,
    /// The path's curvature, 1/m (`max_curvature_1_m`: the tightest turn has radius 1 / this).
    pub curvature_1_m: f64,
    /// The time over which a step of the acceleration is spread, s (`accel_ramp_s`).
    pub accel_ramp_s: f64,
}

impl PathLimits {
    /// The limits the planned trajectory is checked against (the curvature is the path's own,
    /// checked on the path before the time parametrisation).
    pub fn motion_limits(&self) -> MotionLimits {
        MotionLimits {
            speed_m_s: Some(self.speed_m_s),
            accel_m_s2: Some(self.accel_m_s2),
            angular_speed_rad_s: Some(self.angular_speed_rad_s),
            curvature_1_m: None,
        }
    }
}

/// The interval between the samples of a planned path, s: a tenth of the acceleration ramp, at
/// most 0.05 s.
pub fn sample_interval_s(accel_ramp_s: f64) -> f64 {
    (accel_ramp_s / 10.0).min(0.05)
}

/// One waypoint of point C: position (m), the direction of travel if given (rad), and its line.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Waypoint {
    x: f64,
    y: f64,
    phi: Option<f64>,
    line: usize,
}

/// The smooth path through the waypoints: per segment between waypoint `j` and `j + 1`, the
/// cubic `[a, b, c, d]` of `x` and of `y` in the local parameter `sigma` in `[0, h_j]`.
struct Geometry {
    x: Vec<[f64; 4]>,
    y: Vec<[f64; 4]>,
    h: Vec<f64>,
}

impl Geometry {
    /// Position, first and second derivative with respect to the parameter on `segment` at
    /// `sigma`: `[[x, y], [x', y'], [x'', y'']]`.
    fn evaluate(&self, segment: usize, sigma: f64) -> [[f64; 2]; 3] {
        let at = |[a, b, c, d]: [f64; 4]| {
            [
                a + sigma * (b + sigma * (c + sigma * d)),
                b + sigma * (2.0 * c + sigma * 3.0 * d),
                2.0 * c + sigma * 6.0 * d,
            ]
        };
        let (x, y) = (at(self.x[segment]), at(self.y[segment]));
        [[x[0], y[0]], [x[1], y[1]], [x[2], y[2]]]
    }

    /// `|P'(sigma)|`: the path's length per unit of parameter.
    fn rate(&self, segment: usize, sigma: f64) -> f64 {
        let [_, [xp, yp], _] = self.evaluate(segment, sigma);
        xp.hypot(yp)
    }

    /// Arc length on `segment` from `from` to `to` (3-point Gauss-Legendre: the rate is smooth
    /// over a grid step).
    fn length(&self, segment: usize, from: f64, to: f64) -> f64 {
        const NODES: [(f64, f64); 3] = [
            (-0.774_596_669_241_483_4, 5.0 / 9.0),
            (0.0, 8.0 / 9.0),
            (0.774_596_669_241_483_4, 5.0 / 9.0),
        ];
        let (mid, half) = (0.5 * (from + to), 0.5 * (to - from));
        NODES
            .iter()
            .map(|(node, weight)| weight * self.rate(segment, mid + half * node))
            .sum::<f64>()
            * half
    }
}

/// The grid along the path: point `k` is on `segment[k]` at parameter `sigma[k]`, arc length
/// `s[k]` from the start; the step from `k` to `k + 1` runs on `segment[k]` from `sigma[k]` to
/// `sigma[k] + step[k]`.
struct Grid {
    segment: Vec<usize>,
    sigma: Vec<f64>,
    step: Vec<f64>,
    s: Vec<f64>,
    curvature: Vec<f64>,
}

/// Plans the path of the waypoints in `text` (a CSV: a header naming `x` and `y`, optionally
/// `phi`; `x_m`, `y_m`, `phi_rad` also accepted; `#` starts a comment line) under `limits`, and
/// returns it as a trajectory checked by `check` (whose limits are replaced by the plan's).
/// `file` names the file in errors.
pub fn plan_csv(
    file: &str,
    text: &str,
    limits: &PathLimits,
    check: &TrajectoryCheck,
) -> Result<Trajectory, TrajectoryError> {
    plan_csv_from(file, text, limits, check, None)
}

/// Where a live mission's path starts: the reference's state at the switch (point C's desired
/// position, its direction of travel and speed, the desired heading).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathStart {
    /// Point C's position, m.
    pub position: [f64; 2],
    /// The direction point C moves in (or, at rest, the heading), rad.
    pub direction_rad: f64,
    /// Point C's speed, m/s (>= 0).
    pub speed_m_s: f64,
    /// The robot's desired heading, rad (the trajectory's initial heading).
    pub heading_rad: f64,
}

/// [`plan_csv`] from `start` (a live mission: the path begins at the reference's current point
/// C, in its direction of travel, at its speed, the file's first waypoint left out when it is
/// within 1 cm of it; before its time 0 the motion is taken on at that speed along that
/// direction, so the averaging starts from the reference's own motion), or from rest at the
/// first waypoint (`None`). Refused when the limits do not allow the start's speed there.
pub fn plan_csv_from(
    file: &str,
    text: &str,
    limits: &PathLimits,
    check: &TrajectoryCheck,
    start: Option<&PathStart>,
) -> Result<Trajectory, TrajectoryError> {
    let mut waypoints = parse_waypoints(file, text)?;
    let start_speed = start.map_or(0.0, |s| s.speed_m_s.max(0.0));
    if let Some(start) = start {
        let first = waypoints[0];
        if (first.x - start.position[0]).hypot(first.y - start.position[1]) < 0.01 {
            waypoints.remove(0);
        }
        waypoints.insert(
            0,
            Waypoint {
                x: start.position[0],
                y: start.position[1],
                phi: Some(start.direction_rad),
                line: first.line,
            },
        );
    }
    let geometry = smooth_path(&waypoints);
    let grid = grid_along(&geometry);
    check_curvature(file, &waypoints, &geometry, &grid, limits.curvature_1_m)?;
    let profile = SpeedProfile::fastest(&grid, limits, start_speed);
    if profile.v[0] + 1e-9 < start_speed {
        return Err(TrajectoryError {
            file: file.to_owned(),
            line: None,
            reason: format!(
                "the reference moves at {start_speed:.4} m/s where the mission starts: its \
                 limits allow at most {:.4} m/s there (max_speed_m_s, max_angular_speed_rad_s \
                 over the curvature, or max_accel_m_s2 to slow down before the first turn)",
                profile.v[0]
            ),
        });
    }
    let mut samples = sample_in_time(&waypoints, &geometry, &grid, &profile, limits.accel_ramp_s);
    if let Some(start) = start {
        samples.phis[0] = Some(start.heading_rad);
    }
    let check = TrajectoryCheck {
        limits: limits.motion_limits(),
        ..*check
    };
    Trajectory::from_samples(file, &samples, &check)
}

fn parse_waypoints(file: &str, text: &str) -> Result<Vec<Waypoint>, TrajectoryError> {
    let refuse = |line: Option<usize>, reason: String| TrajectoryError {
        file: file.to_owned(),
        line,
        reason,
    };
    let rows = read_numbers(
        file,
        text,
        &[
            Column::required("x", &["x", "x_m"]),
            Column::required("y", &["y", "y_m"]),
            Column::optional("phi", &["phi", "phi_rad"]),
        ],
    )?;
    let mut waypoints: Vec<Waypoint> = Vec::new();
    for row in rows {
        let line = row.line;
        let waypoint = Waypoint {
            x: row.values[0].unwrap_or_default(),
            y: row.values[1].unwrap_or_default(),
            phi: row.values[2],
            line,
        };
        if let Some(previous) = waypoints.last() {
            let spacing = (waypoint.x - previous.x).hypot(waypoint.y - previous.y);
            if spacing < MIN_WAYPOINT_SPACING_M {
                return Err(refuse(
                    Some(line),
                    format!(
                        "waypoint {} is {spacing:.6} m from the previous one (line {}): \
                         waypoints must be at least {MIN_WAYPOINT_SPACING_M} m apart",
                        waypoints.len() + 1,
                        previous.line
                    ),
                ));
            }
        }
        waypoints.push(waypoint);
    }
    if waypoints.len() < 2 {
        return Err(refuse(
            None,
            format!("{} waypoint(s): a path needs at least 2", waypoints.len()),
        ));
    }
    Ok(waypoints)
}

/// The chord-length cubic spline through the waypoints, split at interior waypoints with a
/// heading (see the module's documentation).
fn smooth_path(waypoints: &[Waypoint]) -> Geometry {
    let h: Vec<f64> = waypoints
        .windows(2)
        .map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y))
        .collect();
    let mut breaks: Vec<usize> = (1..waypoints.len() - 1)
        .filter(|&i| waypoints[i].phi.is_some())
        .collect();
    breaks.insert(0, 0);
    breaks.push(waypoints.len() - 1);
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for piece in breaks.windows(2) {
        let (first, last) = (piece[0], piece[1]);
        let mut u = vec![0.0];
        for length in &h[first..last] {
            u.push(u[u.len() - 1] + length);
        }
        let xs: Vec<f64> = waypoints[first..=last].iter().map(|w| w.x).collect();
        let ys: Vec<f64> = waypoints[first..=last].iter().map(|w| w.y).collect();
        let (start, end) = (waypoints[first].phi, waypoints[last].phi);
        let spline_x =
            CubicSpline::with_end_slopes(&u, &xs, start.map(f64::cos), end.map(f64::cos));
        let spline_y =
            CubicSpline::with_end_slopes(&u, &ys, start.map(f64::sin), end.map(f64::sin));
        x.extend_from_slice(&spline_x.coefficients);
        y.extend_from_slice(&spline_y.coefficients);
    }
    Geometry { x, y, h }
}

fn grid_along(geometry: &Geometry) -> Grid {
    let mut grid = Grid {
        segment: Vec::new(),
        sigma: Vec::new(),
        step: Vec::new(),
        s: Vec::new(),
        curvature: Vec::new(),
    };
    let mut s = 0.0;
    let curvature_at = |segment: usize, sigma: f64| {
        let [_, [xp, yp], [xpp, ypp]] = geometry.evaluate(segment, sigma);
        (xp * ypp - yp * xpp) / xp.hypot(yp).powi(3)
    };
    for (segment, &h) in geometry.h.iter().enumerate() {
        // The chord is shorter than the arc, so a grid of the chord's steps is at most as fine.
        let steps = ((h / GRID_M).ceil() as usize).max(8);
        let step = h / steps as f64;
        for k in 0..steps {
            let sigma = k as f64 * step;
            grid.segment.push(segment);
            grid.sigma.push(sigma);
            grid.step.push(step);
            grid.s.push(s);
            grid.curvature.push(curvature_at(segment, sigma));
            s += geometry.length(segment, sigma, sigma + step);
        }
    }
    let last = geometry.h.len() - 1;
    grid.segment.push(last);
    grid.sigma.push(geometry.h[last]);
    grid.step.push(0.0);
    grid.s.push(s);
    grid.curvature.push(curvature_at(last, geometry.h[last]));
    grid
}

fn check_curvature(
    file: &str,
    waypoints: &[Waypoint],
    geometry: &Geometry,
    grid: &Grid,
    limit_1_m: f64,
) -> Result<(), TrajectoryError> {
    let Some(k) = grid
        .curvature
        .iter()
        .position(|c| c.is_nan() || c.abs() > limit_1_m)
    else {
        return Ok(());
    };
    let segment = grid.segment[k];
    let [[x, y], ..] = geometry.evaluate(segment, grid.sigma[k]);
    let curvature = grid.curvature[k];
    Err(TrajectoryError {
        file: file.to_owned(),
        line: Some(waypoints[segment + 1].line),
        reason: format!(
            "between waypoints {} (line {}) and {} (line {}) the smoothed path turns with a \
             radius of {:.3} m at x = {x:.3} m, y = {y:.3} m: tighter than the \
             reference.max_curvature_1_m = {limit_1_m} 1/m allows (radius {:.3} m); spread the \
             waypoints of the turn or round it",
            segment + 1,
            waypoints[segment].line,
            segment + 2,
            waypoints[segment + 1].line,
            1.0 / curvature.abs(),
            1.0 / limit_1_m
        ),
    })
}

/// The fastest speed profile along the grid from rest to rest: point `k` reached at `t[k]` s
/// with speed `v[k]` m/s, constant acceleration `a[k]` m/s^2 from `k` to `k + 1`.
struct SpeedProfile {
    t: Vec<f64>,
    s: Vec<f64>,
    v: Vec<f64>,
    a: Vec<f64>,
    /// The speed before time 0 (0: from rest), m/s.
    start_speed: f64,
}

impl SpeedProfile {
    fn fastest(grid: &Grid, limits: &PathLimits, start_speed: f64) -> Self {
        let n = grid.s.len();
        let limit: Vec<f64> = grid
            .curvature
            .iter()
            .map(|c| PLAN_FRACTION * limits.speed_m_s.min(limits.angular_speed_rad_s / c.abs()))
            .collect();
        let limit = windowed_minimum(&grid.s, &limit, limits.speed_m_s * limits.accel_ramp_s);
        let accel = PLAN_FRACTION * limits.accel_m_s2;
        let mut v = vec![0.0; n];
        v[0] = start_speed.min(limit[0]);
        for k in 0..n - 1 {
            let ds = grid.s[k + 1] - grid.s[k];
            v[k + 1] = limit[k + 1].min((v[k] * v[k] + 2.0 * accel * ds).sqrt());
        }
        v[n - 1] = 0.0;
        for k in (0..n - 1).rev() {
            let ds = grid.s[k + 1] - grid.s[k];
            v[k] = v[k].min((v[k + 1] * v[k + 1] + 2.0 * accel * ds).sqrt());
        }
        let (mut t, mut a) = (vec![0.0; n], vec![0.0; n]);
        for k in 0..n - 1 {
            let ds = grid.s[k + 1] - grid.s[k];
            t[k + 1] = t[k] + 2.0 * ds / (v[k] + v[k + 1]);
            a[k] = (v[k + 1] * v[k + 1] - v[k] * v[k]) / (2.0 * ds);
        }
        Self {
            t,
            s: grid.s.clone(),
            v,
            a,
            start_speed,
        }
    }

    fn duration_s(&self) -> f64 {
        self.t[self.t.len() - 1]
    }

    /// Arc length at time `tau` (0 before the start, the whole length after the end); `hint` the
    /// grid step to search from.
    fn position(&self, tau: f64, hint: &mut usize) -> f64 {
        let last = self.t.len() - 1;
        if tau <= 0.0 {
            return self.start_speed * tau;
        }
        if tau >= self.t[last] {
            return self.s[last];
        }
        let k = self.step_at(tau, *hint);
        *hint = k;
        let dt = tau - self.t[k];
        self.s[k] + dt * (self.v[k] + 0.5 * self.a[k] * dt)
    }

    /// The step `k` with `t[k] <= tau < t[k + 1]` (`tau` within the profile).
    fn step_at(&self, tau: f64, hint: usize) -> usize {
        let last = self.t.len() - 2;
        let mut k = hint.min(last);
        if self.t[k] > tau {
            k = self.t.partition_point(|t| *t <= tau).saturating_sub(1);
        }
        while k < last && self.t[k + 1] <= tau {
            k += 1;
        }
        k
    }

    /// The arc length averaged with the triangular kernel of half-width `half_s` centred at `t`:
    /// exact (on each piece between breakpoints the integrand is a cubic, integrated by 2-point
    /// Gauss-Legendre).
    fn averaged_position(&self, t: f64, half_s: f64, hint: &mut usize) -> f64 {
        let (from, to) = (t - half_s, t + half_s);
        let mut breakpoints = vec![from, t, to];
        if from < 0.0 && 0.0 < to {
            breakpoints.push(0.0);
        }
        let end = self.duration_s();
        if from < end && end < to {
            breakpoints.push(end);
        }
        if to > 0.0 && from < end {
            let mut k = self.step_at(from.max(0.0), *hint);
            *hint = k;
            while k + 1 < self.t.len() && self.t[k + 1] < to {
                if self.t[k + 1] > from {
                    breakpoints.push(self.t[k + 1]);
                }
                k += 1;
            }
        }
        breakpoints.sort_by(f64::total_cmp);
        const NODE: f64 = 0.577_350_269_189_625_8;
        let kernel = |tau: f64| (half_s - (tau - t).abs()) / (half_s * half_s);
        let mut search = *hint;
        let mut total = 0.0;
        for piece in breakpoints.windows(2) {
            let (mid, half) = (0.5 * (piece[0] + piece[1]), 0.5 * (piece[1] - piece[0]));
            for tau in [mid - half * NODE, mid + half * NODE] {
                total += half * kernel(tau) * self.position(tau, &mut search);
            }
        }
        total
    }
}

/// For each point, the minimum of `values` over the points within `radius` of it in `s`
/// (non-decreasing): a sliding-window minimum (monotonic deque), O(n).
fn windowed_minimum(s: &[f64], values: &[f64], radius: f64) -> Vec<f64> {
    let n = s.len();
    let mut out = vec![0.0; n];
    let mut window: std::collections::VecDeque<usize> = std::collections::VecDeque::new();
    let (mut lo, mut hi) = (0, 0);
    for k in 0..n {
        while hi < n && s[hi] <= s[k] + radius {
            while window.back().is_some_and(|&j| values[j] >= values[hi]) {
                window.pop_back();
            }
            window.push_back(hi);
            hi += 1;
        }
        while s[lo] < s[k] - radius {
            lo += 1;
        }
        while window.front().is_some_and(|&j| j < lo) {
            window.pop_front();
        }
        out[k] = window.front().map_or(values[k], |&j| values[j]);
    }
    out
}

/// The averaged motion sampled every [`sample_interval_s`] from rest to rest: time 0 is half a
/// ramp before the profile starts, the last sample half a ramp after it ends.
fn sample_in_time(
    waypoints: &[Waypoint],
    geometry: &Geometry,
    grid: &Grid,
    profile: &SpeedProfile,
    accel_ramp_s: f64,
) -> Samples {
    let half = 0.5 * accel_ramp_s;
    let interval = sample_interval_s(accel_ramp_s);
    // From rest: time 0 half a ramp before the profile starts (the kernel sees rest only); on the
    // move: time 0 is the profile's start (the kernel sees the start's motion before it).
    let lead = if profile.start_speed > 0.0 { 0.0 } else { half };
    let total = profile.duration_s() + half + lead;
    let count = (total / interval).ceil() as usize;
    let mut samples = Samples::default();
    let (mut time_hint, mut grid_hint) = (0, 0);
    let start_direction = waypoints[0].phi.unwrap_or(0.0);
    for j in 0..=count {
        let t = (j as f64 * interval).min(total);
        let s = profile.averaged_position(t - lead, half, &mut time_hint);
        let (segment, sigma) = locate(geometry, grid, s, &mut grid_hint);
        let [[mut x, mut y], ..] = geometry.evaluate(segment, sigma);
        if s < 0.0 {
            // Before the path: on the start's line.
            x = waypoints[0].x + s * start_direction.cos();
            y = waypoints[0].y + s * start_direction.sin();
        }
        samples.times.push(t);
        samples.xs.push(x);
        samples.ys.push(y);
        samples
            .phis
            .push(if j == 0 { waypoints[0].phi } else { None });
        samples
            .lines
            .push(waypoints[(segment + 1).min(waypoints.len() - 1)].line);
        if t >= total {
            break;
        }
    }
    samples
}

/// The segment and parameter at arc length `s` (clamped to the path): the grid step by search
/// from `hint`, then two Newton steps on the step's arc length.
fn locate(geometry: &Geometry, grid: &Grid, s: f64, hint: &mut usize) -> (usize, f64) {
    let last = grid.s.len() - 1;
    if s >= grid.s[last] {
        return (grid.segment[last], grid.sigma[last]);
    }
    let s = s.max(0.0);
    let mut k = (*hint).min(last - 1);
    if grid.s[k] > s {
        k = grid.s.partition_point(|g| *g <= s).saturating_sub(1);
    }
    while k + 1 < last && grid.s[k + 1] <= s {
        k += 1;
    }
    *hint = k;
    let (segment, start) = (grid.segment[k], grid.sigma[k]);
    let length = grid.s[k + 1] - grid.s[k];
    let mut sigma = start + grid.step[k] * (s - grid.s[k]) / length;
    for _ in 0..2 {
        let along = grid.s[k] + geometry.length(segment, start, sigma);
        sigma -= (along - s) / geometry.rate(segment, sigma);
    }
    (segment, sigma.clamp(start, start + grid.step[k]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::{DEFAULT_HEADING_TOLERANCE_RAD, body_velocities};

    const D: f64 = 0.15;

    fn check() -> TrajectoryCheck {
        TrajectoryCheck {
            d_m: D,
            heading_tolerance_rad: DEFAULT_HEADING_TOLERANCE_RAD,
            step_s: 1e-3,
            limits: MotionLimits::default(),
        }
    }

    fn limits() -> PathLimits {
        PathLimits {
            speed_m_s: 0.3,
            accel_m_s2: 0.2,
            angular_speed_rad_s: 1.0,
            curvature_1_m: 4.0,
            accel_ramp_s: 0.5,
        }
    }

    /// The largest speed, tangential acceleration and turning rate of point C along the
    /// trajectory, sampled every millisecond, and the final position.
    fn extremes(trajectory: &Trajectory) -> ([f64; 3], [f64; 2]) {
        let end = trajectory.motion(trajectory.duration_s() + 1.0, &mut 0);
        (trajectory.peak_path_kinematics(1e-3), end.position)
    }

    #[test]
    fn a_straight_path_is_a_rest_to_rest_profile_at_the_limits() {
        let text = "x,y\n0,0\n2,0\n";
        let trajectory = plan_csv("line.csv", text, &limits(), &check()).unwrap();
        let (peak, end) = extremes(&trajectory);
        // Cruise at 98 % of 0.3 m/s, accelerate at 98 % of 0.2 m/s^2.
        assert!((peak[0] / 0.3 - PLAN_FRACTION).abs() < 0.005, "{peak:?}");
        assert!((peak[1] / 0.2 - PLAN_FRACTION).abs() < 0.01, "{peak:?}");
        assert!(
            (end[0] - 2.0).abs() < 1e-9 && end[1].abs() < 1e-12,
            "{end:?}"
        );
        // About 2 / 0.294 + 0.294 / 0.196 + the ramp: 8.8 s.
        assert!(
            (trajectory.duration_s() - 8.8).abs() < 0.1,
            "{}",
            trajectory.duration_s()
        );
        let mut segment = 0;
        let start = trajectory.motion(0.0, &mut segment);
        assert_eq!(start.position, [0.0, 0.0]);
        // At rest but for the time spline's ringing (10 um/s measured).
        assert!(start.velocity[0].abs() < 1e-4, "{:?}", start.velocity);
    }

    #[test]
    fn a_turn_is_slowed_to_the_turning_rate_limit() {
        // A quarter circle of radius 0.5 m between two straights: 0.3 m/s would turn at
        // 0.6 rad/s; with 0.4 rad/s allowed, C slows to 0.2 m/s in the turn.
        let mut text = String::from("x,y\n-1,0\n-0.5,0\n");
        for k in 0..=12 {
            let a = f64::from(k) / 12.0 * std::f64::consts::FRAC_PI_2;
            text.push_str(&format!("{},{}\n", 0.5 * a.sin(), 0.5 * (1.0 - a.cos())));
        }
        text.push_str("0.5,1.0\n0.5,2.0\n");
        let limits = PathLimits {
            angular_speed_rad_s: 0.4,
            ..limits()
        };
        let trajectory = plan_csv("turn.csv", &text, &limits, &check()).unwrap();
        let (peak, end) = extremes(&trajectory);
        eprintln!("turn peaks {peak:?}, duration {}", trajectory.duration_s());
        assert!(peak[2] <= 0.4 && peak[2] > 0.38, "{peak:?}");
        assert!(peak[0] <= 0.3 && peak[1] <= 0.2, "{peak:?}");
        assert!(
            (end[0] - 0.5).abs() < 1e-9 && (end[1] - 2.0).abs() < 1e-9,
            "{end:?}"
        );
    }

    #[test]
    fn a_given_heading_sets_the_direction_of_travel() {
        // Start heading north, end heading east: the path bends, it does not cut the corner.
        let text = "x,y,phi\n0,0,1.5707963267948966\n1,1,0\n";
        let trajectory = plan_csv("bend.csv", text, &limits(), &check()).unwrap();
        assert_eq!(
            trajectory.initial_heading_rad(),
            std::f64::consts::FRAC_PI_2
        );
        let mut segment = 0;
        let early = trajectory.motion(1.0, &mut segment);
        assert!(
            early.velocity[1] > 10.0 * early.velocity[0].abs(),
            "{early:?}"
        );
        let phi = trajectory.initial_heading_rad();
        let [v, _] = body_velocities(&early, phi, D);
        assert!(v > 0.0);
    }

    #[test]
    fn bad_waypoints_are_refused_with_the_line_and_the_reason() {
        let cases = [
            ("t,x\n0,0\n", Some(1), "must name the columns x and y"),
            ("x,y\n0,0\n", None, "at least 2"),
            ("x,y\n0,0\n1,NaN\n", Some(3), "y = NaN is not allowed"),
            (
                "x,y\n0,0\n1,0\n1,0.0001\n",
                Some(4),
                "at least 0.001 m apart",
            ),
            // A hairpin: the spline folds back within centimetres.
            (
                "x,y\n0,0\n1,0\n1,0.05\n0,0.05\n",
                Some(3),
                "tighter than the reference.max_curvature_1_m",
            ),
        ];
        for (text, line, reason) in cases {
            let error = plan_csv("bad.csv", text, &limits(), &check()).unwrap_err();
            assert_eq!(error.file, "bad.csv");
            assert!(error.reason.contains(reason), "{text:?}: {error}");
            if line.is_some() {
                assert_eq!(error.line, line, "{text:?}: {error}");
            }
        }
    }

    #[test]
    fn the_windowed_minimum_is_the_minimum_within_the_radius() {
        let s = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0];
        let values = [5.0, 4.0, 1.0, 6.0, 7.0, 3.0];
        assert_eq!(
            windowed_minimum(&s, &values, 1.0),
            vec![4.0, 1.0, 1.0, 1.0, 3.0, 3.0]
        );
        assert_eq!(windowed_minimum(&s, &values, 0.0), values.to_vec());
    }
}
