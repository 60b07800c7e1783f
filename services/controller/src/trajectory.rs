//! Time-stamped trajectories of point C (`[reference] kind = "trajectory"`, `docs/missions.md`):
//! samples `t, x, y` (and optionally `phi`) of the desired position of point C, the point the law
//! tracks `d_m` ahead of the axle, interpolated by a natural cubic spline per axis (C2: the
//! desired velocities and their derivatives, which eq. 10 and the analytic `etadot_c` need, exist
//! and are continuous), with the robot's heading derived from the path through point C's
//! kinematics.
//!
//! **The heading.** With point C at `d > 0` ahead of the axle, eq. 2 gives `xdot_C = v cos phi -
//! d w sin phi`, `ydot_C = v sin phi + d w cos phi`; solved for the body velocities,
//! `v = xdot cos phi + ydot sin phi` and `d w = ydot cos phi - xdot sin phi`. So the heading is
//! not the path's tangent: it obeys `phidot = (ydot cos phi - xdot sin phi) / d`, integrated (RK4,
//! the reference's sub-steps) from its initial value, and tends to the tangent while the robot
//! drives forwards (the zero dynamics of point C are stable for `v > 0`). The initial heading is
//! the file's `phi` of the first sample when given, else the direction of the first motion (from the
//! first sample to the first one more than 1 mm away), else 0. Differentiating once more:
//! `vdot = xddot cos phi + yddot sin phi + d w^2` and
//! `wdot = (yddot cos phi - xddot sin phi - v w) / d`. With `d = 0` the heading is the tangent
//! itself, which needs a path without stops; that is refused (`d_m` must be > 0 here).
//!
//! Pure: parsing takes the file's text, nothing here reads a file or a clock.

use wmr_model::AngleNear;

/// How far a given `phi` may be from the heading the path implies before the file is refused, rad.
pub const DEFAULT_HEADING_TOLERANCE_RAD: f64 = 0.05;

/// How far point C must have moved from its first sample (m) for that displacement to give the
/// initial heading.
const FIRST_MOTION_M: f64 = 1e-3;

/// A backwards `v` (m/s) beyond this is a reversal of the path (a cusp) and refused; slower, it is
/// the natural spline's ringing where a sampled trajectory starts from or comes to rest (up to
/// 1.3e-4 m/s measured on the library's paths), which moves the robot back by less than a
/// tenth of a millimetre.
const REVERSAL_M_S: f64 = 1e-3;

/// Why a trajectory file is refused: the file, the line (1-based, the header is line 1 when there
/// is one) where known, and the reason.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{file}{}: {reason}", line.map_or(String::new(), |l| format!(": line {l}")))]
pub struct TrajectoryError {
    /// The file's name as the user gave it.
    pub file: String,
    /// The line, when one is at fault.
    pub line: Option<usize>,
    /// What is wrong, with the value and what is allowed.
    pub reason: String,
}

/// One natural cubic spline `s(t)` through `(t_i, y_i)`: per segment `[t_i, t_{i+1}]`,
/// `s = a + b u + c u^2 + d u^3` with `u = t - t_i`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct CubicSpline {
    /// `[a, b, c, d]` of each segment.
    pub(crate) coefficients: Vec<[f64; 4]>,
}

impl CubicSpline {
    /// The natural spline (zero second derivative at both ends) through `values` at the strictly
    /// increasing `times` (at least two).
    pub(crate) fn natural(times: &[f64], values: &[f64]) -> Self {
        Self::with_end_slopes(times, values, None, None)
    }

    /// The spline through `values` at the strictly increasing `times` (at least two), each end
    /// clamped to a given first derivative or, where `None`, natural (zero second derivative):
    /// the tridiagonal system of the knots' second derivatives `m_i` solved by the Thomas
    /// algorithm.
    pub(crate) fn with_end_slopes(
        times: &[f64],
        values: &[f64],
        start_slope: Option<f64>,
        end_slope: Option<f64>,
    ) -> Self {
        let n = times.len();
        let h: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
        let chord = |i: usize| (values[i + 1] - values[i]) / h[i];
        // Row i: lower[i] m_{i-1} + diagonal[i] m_i + upper[i] m_{i+1} = rhs[i].
        let (mut lower, mut diagonal) = (vec![0.0; n], vec![1.0; n]);
        let (mut upper, mut rhs) = (vec![0.0; n], vec![0.0; n]);
        if let Some(slope) = start_slope {
            diagonal[0] = 2.0 * h[0];
            upper[0] = h[0];
            rhs[0] = 6.0 * (chord(0) - slope);
        }
        for i in 1..n - 1 {
            lower[i] = h[i - 1];
            diagonal[i] = 2.0 * (h[i - 1] + h[i]);
            upper[i] = h[i];
            rhs[i] = 6.0 * (chord(i) - chord(i - 1));
        }
        if let Some(slope) = end_slope {
            lower[n - 1] = h[n - 2];
            diagonal[n - 1] = 2.0 * h[n - 2];
            rhs[n - 1] = 6.0 * (slope - chord(n - 2));
        }
        for i in 1..n {
            let w = lower[i] / diagonal[i - 1];
            diagonal[i] -= w * upper[i - 1];
            rhs[i] -= w * rhs[i - 1];
        }
        let mut m = vec![0.0; n];
        m[n - 1] = rhs[n - 1] / diagonal[n - 1];
        for i in (0..n - 1).rev() {
            m[i] = (rhs[i] - upper[i] * m[i + 1]) / diagonal[i];
        }
        let coefficients = (0..n - 1)
            .map(|i| {
                let a = values[i];
                let b = chord(i) - h[i] * (2.0 * m[i] + m[i + 1]) / 6.0;
                [a, b, m[i] / 2.0, (m[i + 1] - m[i]) / (6.0 * h[i])]
            })
            .collect();
        Self { coefficients }
    }

    /// Value, first and second derivative on `segment` at `u` past its start.
    #[inline]
    pub(crate) fn evaluate(&self, segment: usize, u: f64) -> [f64; 3] {
        let [a, b, c, d] = self.coefficients[segment];
        [
            a + u * (b + u * (c + u * d)),
            b + u * (2.0 * c + u * 3.0 * d),
            2.0 * c + u * 6.0 * d,
        ]
    }
}

/// A trajectory of point C, checked and interpolated: shared (`Arc`) by every generator that
/// follows it, never changed.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    times: Vec<f64>,
    x: CubicSpline,
    y: CubicSpline,
    initial_heading_rad: f64,
    /// The largest `|v|` and `|w|` along the path (m/s, rad/s), found by the load's check.
    speed_bounds: (f64, f64),
}

/// Position, velocity and acceleration of point C at one time: `[x, y]`, `[xdot, ydot]`,
/// `[xddot, yddot]` (m, m/s, m/s^2).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PointMotion {
    /// `[x_m, y_m]`.
    pub position: [f64; 2],
    /// `[xdot_m_s, ydot_m_s]`.
    pub velocity: [f64; 2],
    /// `[xddot_m_s2, yddot_m_s2]`.
    pub acceleration: [f64; 2],
}

impl Trajectory {
    /// Parses a CSV trajectory: a header naming the columns `t`, `x`, `y` and optionally `phi`
    /// (in any order; `t_s`, `x_m`, `y_m`, `phi_rad` also accepted; other columns ignored), then
    /// one sample per line; `#` starts a comment line. Times strictly increasing (s), positions in
    /// m, `phi` in rad. `file` names the file in errors; `check` says what the trajectory is checked
    /// against (the heading's tolerance, point C's offset, the check's step, the limits).
    pub fn parse_csv(
        file: &str,
        text: &str,
        check: &TrajectoryCheck,
    ) -> Result<Self, TrajectoryError> {
        let refuse = |line: Option<usize>, reason: String| TrajectoryError {
            file: file.to_owned(),
            line,
            reason,
        };
        check.check_offset(file)?;
        let rows = read_numbers(
            file,
            text,
            &[
                Column::required("t", &["t", "t_s"]),
                Column::required("x", &["x", "x_m"]),
                Column::required("y", &["y", "y_m"]),
                Column::optional("phi", &["phi", "phi_rad"]),
            ],
        )?;
        let mut samples = Samples::default();
        for row in rows {
            let [t, x, y, phi] = [0, 1, 2, 3].map(|i| row.values[i]);
            let t = t.unwrap_or_default();
            if let Some(&previous) = samples.times.last()
                && t <= previous
            {
                return Err(refuse(
                    Some(row.line),
                    format!(
                        "t = {t} s is not after the previous sample's {previous} s: times must increase strictly"
                    ),
                ));
            }
            samples.times.push(t);
            samples.xs.push(x.unwrap_or_default());
            samples.ys.push(y.unwrap_or_default());
            samples.phis.push(phi);
            samples.lines.push(row.line);
        }
        Self::from_samples(file, &samples, check)
    }

    /// The trajectory through `samples` (times strictly increasing, values finite: as
    /// [`Self::parse_csv`] leaves them), checked as `check` says; `file` names the source in
    /// errors and the samples' `lines` the line each came from.
    pub(crate) fn from_samples(
        file: &str,
        samples: &Samples,
        check: &TrajectoryCheck,
    ) -> Result<Self, TrajectoryError> {
        check.check_offset(file)?;
        let Samples {
            times,
            xs,
            ys,
            phis,
            ..
        } = samples;
        if times.len() < 2 {
            return Err(TrajectoryError {
                file: file.to_owned(),
                line: None,
                reason: format!("{} sample(s): a trajectory needs at least 2", times.len()),
            });
        }
        let x = CubicSpline::natural(times, xs);
        let y = CubicSpline::natural(times, ys);
        let mut trajectory = Self {
            times: times.clone(),
            x,
            y,
            initial_heading_rad: 0.0,
            speed_bounds: (0.0, 0.0),
        };
        trajectory.initial_heading_rad = match phis[0] {
            Some(phi) => phi,
            None => trajectory.direction_of_first_motion(xs, ys),
        };
        trajectory.check_heading(file, check, samples)?;
        Ok(trajectory)
    }

    /// Time of the first sample, s (the reference's time 0 is this sample).
    pub fn start_s(&self) -> f64 {
        self.times[0]
    }

    /// Length in time, s.
    pub fn duration_s(&self) -> f64 {
        self.times[self.times.len() - 1] - self.times[0]
    }

    /// The largest `|v|` (m/s) and `|w|` (rad/s) the path asks of the robot (sampled at the
    /// check's sub-steps).
    pub fn speed_bounds(&self) -> (f64, f64) {
        self.speed_bounds
    }

    /// The heading at the first sample, rad.
    pub fn initial_heading_rad(&self) -> f64 {
        self.initial_heading_rad
    }

    /// The segment of `t` (the last one beyond the end, the first before the start), searched
    /// from `hint` forwards (amortised O(1) along a run), else by bisection.
    #[inline]
    fn segment(&self, t: f64, hint: usize) -> usize {
        let last = self.times.len() - 2;
        let hint = hint.min(last);
        if self.times[hint] <= t && (hint == last || t < self.times[hint + 1]) {
            return hint;
        }
        if hint < last
            && self.times[hint + 1] <= t
            && (hint + 1 == last || t < self.times[hint + 2])
        {
            return hint + 1;
        }
        self.times
            .partition_point(|s| *s <= t)
            .saturating_sub(1)
            .min(last)
    }

    /// Point C's motion at `t` seconds after the first sample (`segment` a search hint, returned
    /// updated). Past the last sample, the last position at rest.
    #[inline]
    pub fn motion(&self, t_since_start_s: f64, segment: &mut usize) -> PointMotion {
        let t = self.times[0] + t_since_start_s.max(0.0);
        let end = self.times[self.times.len() - 1];
        if t >= end {
            let last = self.times.len() - 2;
            *segment = last;
            let u = end - self.times[last];
            let (x, y) = (self.x.evaluate(last, u), self.y.evaluate(last, u));
            return PointMotion {
                position: [x[0], y[0]],
                ..PointMotion::default()
            };
        }
        *segment = self.segment(t, *segment);
        let u = t - self.times[*segment];
        let (x, y) = (self.x.evaluate(*segment, u), self.y.evaluate(*segment, u));
        PointMotion {
            position: [x[0], y[0]],
            velocity: [x[1], y[1]],
            acceleration: [x[2], y[2]],
        }
    }

    /// The direction of point C's first motion, rad: from the first sample to the first one more
    /// than [`FIRST_MOTION_M`] away (not the spline's slope at the start, which rings backwards
    /// where a sampled trajectory starts from rest); 0 for a trajectory that never moves.
    fn direction_of_first_motion(&self, xs: &[f64], ys: &[f64]) -> f64 {
        xs.iter()
            .zip(ys)
            .map(|(x, y)| (x - xs[0], y - ys[0]))
            .find(|(dx, dy)| dx.hypot(*dy) > FIRST_MOTION_M)
            .map_or(0.0, |(dx, dy)| dy.atan2(dx))
    }

    /// Integrates the heading over the whole trajectory with the check's step and checks each
    /// given `phi` against it, that the robot never drives backwards (a cusp: the path reverses)
    /// and that point C stays within the declared limits, naming the line of the sample at or
    /// after the fault.
    fn check_heading(
        &mut self,
        file: &str,
        check: &TrajectoryCheck,
        samples: &Samples,
    ) -> Result<(), TrajectoryError> {
        let d_m = check.d_m;
        let mut phi = self.initial_heading_rad;
        let mut t = 0.0;
        let mut segment = 0;
        for (i, (given, line)) in samples.phis.iter().zip(&samples.lines).enumerate() {
            let knot = self.times[i] - self.times[0];
            while t < knot {
                let h = check.step_s.min(knot - t);
                phi = self.integrate_heading(d_m, t, phi, h, 1, &mut segment);
                t += h;
                let motion = self.motion(t, &mut segment);
                let [v, w] = body_velocities(&motion, phi, d_m);
                self.speed_bounds.0 = self.speed_bounds.0.max(v.abs());
                self.speed_bounds.1 = self.speed_bounds.1.max(w.abs());
                let at = || {
                    format!(
                        "at t = {:.3} s, x = {:.3} m, y = {:.3} m",
                        self.times[0] + t,
                        motion.position[0],
                        motion.position[1]
                    )
                };
                let refuse = |reason: String| TrajectoryError {
                    file: file.to_owned(),
                    line: Some(*line),
                    reason,
                };
                if v < -REVERSAL_M_S {
                    return Err(refuse(format!(
                        "the robot would drive backwards (v = {v:.4} m/s) {}: the path reverses \
                         (a cusp); split it into two missions",
                        at()
                    )));
                }
                if let Some(excess) = check.limits.excess(&motion) {
                    return Err(refuse(format!("{excess} {}", at())));
                }
            }
            if let Some(phi_given) = given {
                let difference = wrap_angle(phi_given - phi);
                if difference.abs() > check.heading_tolerance_rad {
                    return Err(TrajectoryError {
                        file: file.to_owned(),
                        line: Some(*line),
                        reason: format!(
                            "phi = {phi_given} rad is {difference:.4} rad from the heading the \
                             path implies through point C's kinematics ({phi:.4} rad); allowed: \
                             within {} rad (leave phi out to derive it)",
                            check.heading_tolerance_rad
                        ),
                    });
                }
            }
        }
        Ok(())
    }
}

/// A column of a CSV file of numbers: its name in errors, the header names it goes by, and
/// whether the file must have it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Column {
    name: &'static str,
    aliases: &'static [&'static str],
    required: bool,
}

impl Column {
    pub(crate) const fn required(name: &'static str, aliases: &'static [&'static str]) -> Self {
        Self {
            name,
            aliases,
            required: true,
        }
    }

    pub(crate) const fn optional(name: &'static str, aliases: &'static [&'static str]) -> Self {
        Self {
            name,
            aliases,
            required: false,
        }
    }
}

/// One row of a CSV file of numbers: its line (1-based, the header is line 1 when there is one)
/// and the value of each column asked for, in their order (`None`: an optional column the file
/// lacks, or an empty cell of it).
pub(crate) struct NumberRow {
    pub(crate) line: usize,
    pub(crate) values: Vec<Option<f64>>,
}

/// Reads a CSV file of numbers (the trajectory's and the path's): a header naming `columns` (in
/// any order; other columns ignored), `#` comment lines, every value asked for finite; refusals
/// name `file`, the line and the value.
pub(crate) fn read_numbers(
    file: &str,
    text: &str,
    columns: &[Column],
) -> Result<Vec<NumberRow>, TrajectoryError> {
    let refuse = |line: Option<usize>, reason: String| TrajectoryError {
        file: file.to_owned(),
        line,
        reason,
    };
    let mut reader = csv::ReaderBuilder::new()
        .comment(Some(b'#'))
        .trim(csv::Trim::All)
        .flexible(false)
        .from_reader(text.as_bytes());
    let headers = reader
        .headers()
        .map_err(|e| refuse(Some(1), format!("the header: {e}")))?
        .clone();
    let positions: Vec<Option<usize>> = columns
        .iter()
        .map(|c| headers.iter().position(|h| c.aliases.contains(&h)))
        .collect();
    if columns
        .iter()
        .zip(&positions)
        .any(|(c, p)| c.required && p.is_none())
    {
        let names = |required: bool| -> Vec<&str> {
            columns
                .iter()
                .filter(|c| c.required == required)
                .map(|c| c.name)
                .collect()
        };
        let required = names(true);
        let listed = match required.split_last() {
            Some((last, [])) => (*last).to_owned(),
            Some((last, rest)) => format!("{} and {last}", rest.join(", ")),
            None => String::new(),
        };
        let optional = names(false);
        let optional = if optional.is_empty() {
            String::new()
        } else {
            format!(" ({} optional)", optional.join(", "))
        };
        return Err(refuse(
            Some(1),
            format!(
                "the header {:?} must name the columns {listed}{optional}",
                headers.iter().collect::<Vec<_>>()
            ),
        ));
    }
    let mut rows = Vec::new();
    for record in reader.records() {
        let record = record.map_err(|e| {
            refuse(
                e.position().map(|p| p.line() as usize),
                format!("not a CSV row: {e}"),
            )
        })?;
        let line = record.position().map_or(0, |p| p.line() as usize);
        let mut values = Vec::with_capacity(columns.len());
        for (column, position) in columns.iter().zip(&positions) {
            let cell = position.and_then(|p| record.get(p)).unwrap_or("");
            if !column.required && cell.is_empty() {
                values.push(None);
                continue;
            }
            let name = column.name;
            let value: f64 = cell
                .parse()
                .map_err(|_| refuse(Some(line), format!("{name} = {cell:?} is not a number")))?;
            if !value.is_finite() {
                return Err(refuse(
                    Some(line),
                    format!("{name} = {value} is not allowed: expected a finite number"),
                ));
            }
            values.push(Some(value));
        }
        rows.push(NumberRow { line, values });
    }
    Ok(rows)
}

/// The samples of a trajectory before interpolation: times (s, strictly increasing), point C's
/// positions (m), the headings given (rad) and the line of the file each came from.
#[derive(Debug, Clone, Default)]
pub(crate) struct Samples {
    pub(crate) times: Vec<f64>,
    pub(crate) xs: Vec<f64>,
    pub(crate) ys: Vec<f64>,
    pub(crate) phis: Vec<Option<f64>>,
    pub(crate) lines: Vec<usize>,
}

/// What a trajectory is checked against when it is loaded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryCheck {
    /// Point C's offset ahead of the axle, m (> 0).
    pub d_m: f64,
    /// How far a given `phi` may be from the derived heading, rad.
    pub heading_tolerance_rad: f64,
    /// The integration step of the check, s (the scenario's period: the loop integrates the same
    /// heading with finer sub-steps, the difference far below any tolerance).
    pub step_s: f64,
    /// The limits point C's motion must keep.
    pub limits: MotionLimits,
}

impl TrajectoryCheck {
    fn check_offset(&self, file: &str) -> Result<(), TrajectoryError> {
        let d_m = self.d_m;
        if d_m > 0.0 && d_m.is_finite() {
            return Ok(());
        }
        Err(TrajectoryError {
            file: file.to_owned(),
            line: None,
            reason: format!(
                "robot.d_m = {d_m}: a trajectory needs point C ahead of the axle (d_m > 0), or \
                 the heading would be the path's tangent, undefined where the robot stops"
            ),
        })
    }
}

/// Declared limits of point C's motion along its path (`[reference]` keys; `None`: not limited).
/// The turning rate and the curvature are judged only where C moves faster than
/// [`MOVING_M_S`] (at rest a path has no direction).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotionLimits {
    /// Point C's speed `|(xdot, ydot)|`, m/s.
    pub speed_m_s: Option<f64>,
    /// Point C's acceleration along its path (tangential), m/s^2.
    pub accel_m_s2: Option<f64>,
    /// The rate at which point C's direction of travel turns (its speed times the path's
    /// curvature: the robot's `w` in a steady turn), rad/s.
    pub angular_speed_rad_s: Option<f64>,
    /// The curvature of point C's path (1 / turning radius), 1/m.
    pub curvature_1_m: Option<f64>,
}

/// Below this speed of point C (m/s) its path's curvature and turning rate are not judged.
pub const MOVING_M_S: f64 = 0.01;

impl Trajectory {
    /// The largest speed (m/s), tangential acceleration (m/s^2) and turning rate (rad/s) of
    /// point C along the whole trajectory, sampled every `step_s`: what a plan's limits bound.
    pub fn peak_path_kinematics(&self, step_s: f64) -> [f64; 3] {
        let (mut segment, mut peak) = (0, [0.0f64; 3]);
        let steps = (self.duration_s() / step_s) as usize;
        for k in 0..=steps {
            let motion = self.motion(k as f64 * step_s, &mut segment);
            let (speed, accel, turning, _) = path_kinematics(&motion);
            peak[0] = peak[0].max(speed);
            peak[1] = peak[1].max(accel.abs());
            peak[2] = peak[2].max(turning.unwrap_or(0.0).abs());
        }
        peak
    }
}

/// Point C's speed, tangential acceleration, turning rate and curvature in `motion` (the last two
/// `None` below [`MOVING_M_S`]).
pub fn path_kinematics(motion: &PointMotion) -> (f64, f64, Option<f64>, Option<f64>) {
    let [xdot, ydot] = motion.velocity;
    let [xddot, yddot] = motion.acceleration;
    let speed = xdot.hypot(ydot);
    if speed < MOVING_M_S {
        return (speed, xddot.hypot(yddot), None, None);
    }
    let tangential = (xdot * xddot + ydot * yddot) / speed;
    let turning = (xdot * yddot - ydot * xddot) / (speed * speed);
    (speed, tangential, Some(turning), Some(turning / speed))
}

impl MotionLimits {
    /// The first limit `motion` exceeds, said with the key, the value and the limit.
    fn excess(&self, motion: &PointMotion) -> Option<String> {
        if *self == Self::default() {
            return None;
        }
        let (speed, accel, turning, curvature) = path_kinematics(motion);
        let over = |value: f64, limit: Option<f64>| limit.is_some_and(|l| value.abs() > l);
        if over(speed, self.speed_m_s) {
            return Some(format!(
                "point C's speed {speed:.4} m/s is over reference.max_speed_m_s = {} m/s",
                self.speed_m_s.unwrap_or_default()
            ));
        }
        if over(accel, self.accel_m_s2) {
            return Some(format!(
                "point C's acceleration along the path {accel:.4} m/s^2 is over \
                 reference.max_accel_m_s2 = {} m/s^2",
                self.accel_m_s2.unwrap_or_default()
            ));
        }
        if let Some(turning) = turning
            && over(turning, self.angular_speed_rad_s)
        {
            return Some(format!(
                "point C's direction turns at {turning:.4} rad/s, over \
                 reference.max_angular_speed_rad_s = {} rad/s",
                self.angular_speed_rad_s.unwrap_or_default()
            ));
        }
        if let Some(curvature) = curvature
            && over(curvature, self.curvature_1_m)
        {
            let limit = self.curvature_1_m.unwrap_or_default();
            return Some(format!(
                "the path's curvature {curvature:.4} 1/m (a turn of radius {:.3} m) is over \
                 reference.max_curvature_1_m = {limit} 1/m (radius {:.3} m)",
                1.0 / curvature.abs(),
                1.0 / limit
            ));
        }
        None
    }
}

/// Whether the CSV `text`'s header (its first line that is not a `#` comment) names a time column
/// (`t` or `t_s`): a trajectory's, not a path's of waypoints.
pub fn names_times(text: &str) -> bool {
    text.lines()
        .map(str::trim)
        .find(|line| !line.is_empty() && !line.starts_with('#'))
        .is_some_and(|header| header.split(',').any(|h| matches!(h.trim(), "t" | "t_s")))
}

/// `(v, w)` of a robot with heading `phi` whose point C (at `d_m`) moves as `motion`.
#[inline]
pub fn body_velocities(motion: &PointMotion, phi: f64, d_m: f64) -> [f64; 2] {
    let (sin, cos) = phi.sin_cos();
    let [xdot, ydot] = motion.velocity;
    [xdot * cos + ydot * sin, (ydot * cos - xdot * sin) / d_m]
}

/// `(vdot, wdot)` of that robot (see the module's documentation).
#[inline]
pub fn body_accelerations(motion: &PointMotion, phi: f64, d_m: f64) -> [f64; 2] {
    let (sin, cos) = phi.sin_cos();
    let [xddot, yddot] = motion.acceleration;
    let [v, w] = body_velocities(motion, phi, d_m);
    [
        xddot * cos + yddot * sin + d_m * w * w,
        (yddot * cos - xddot * sin - v * w) / d_m,
    ]
}

impl Trajectory {
    /// Point C's velocity `[xdot, ydot]` at `t` s after the start (0 past the end).
    #[inline]
    fn velocity_at(&self, t_since_start_s: f64, segment: &mut usize) -> [f64; 2] {
        let t = self.times[0] + t_since_start_s.max(0.0);
        if t >= self.times[self.times.len() - 1] {
            return [0.0; 2];
        }
        *segment = self.segment(t, *segment);
        let u = t - self.times[*segment];
        let derivative = |s: &CubicSpline| {
            let [_, b, c, d] = s.coefficients[*segment];
            b + u * (2.0 * c + u * 3.0 * d)
        };
        [derivative(&self.x), derivative(&self.y)]
    }

    /// The heading after `steps` RK4 steps of `h` from `phi` at `t0` s after the start
    /// (`phidot = (ydot cos phi - xdot sin phi) / d_m`): the same as [`heading_step`] repeated,
    /// to a few ulps, at half its cost (C's velocity depends on time only: the two mid-step stages
    /// share one evaluation, and each step's end is the next one's start; the sines are anchored
    /// at `phi`, [`AngleNear`]).
    #[inline]
    pub fn integrate_heading(
        &self,
        d_m: f64,
        t0: f64,
        phi: f64,
        h: f64,
        steps: u32,
        segment: &mut usize,
    ) -> f64 {
        let anchor = AngleNear::new(phi);
        let rate = |[xdot, ydot]: [f64; 2], z: f64| {
            let (sin, cos) = anchor.sin_cos(z);
            (ydot * cos - xdot * sin) / d_m
        };
        let (half, sixth) = (0.5 * h, h / 6.0);
        let mut phi = phi;
        let mut start = self.velocity_at(t0, segment);
        for j in 0..steps {
            let t = t0 + f64::from(j) * h;
            let middle = self.velocity_at(t + half, segment);
            let end = self.velocity_at(t0 + f64::from(j + 1) * h, segment);
            let k1 = rate(start, phi);
            let k2 = rate(middle, phi + k1 * half);
            let k3 = rate(middle, phi + k2 * half);
            let k4 = rate(end, phi + k3 * h);
            phi += (k1 + (k2 + k3) * 2.0 + k4) * sixth;
            start = end;
        }
        phi
    }
}

/// `angle` wrapped into `(-pi, pi]`.
fn wrap_angle(angle: f64) -> f64 {
    let wrapped = angle.rem_euclid(std::f64::consts::TAU);
    if wrapped > std::f64::consts::PI {
        wrapped - std::f64::consts::TAU
    } else {
        wrapped
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmr_model::rk4_step;

    /// One RK4 step of the heading `phidot = w(t, phi)` from `t` (s after the start) over `h`: the
    /// plain formulation ([`rk4_step`]), the reference [`Trajectory::integrate_heading`] is tested
    /// against.
    #[inline]
    fn heading_step(
        trajectory: &Trajectory,
        d_m: f64,
        t: f64,
        phi: f64,
        h: f64,
        segment: &mut usize,
    ) -> f64 {
        let state = nalgebra::Vector1::new(phi);
        let next = rk4_step(t, &state, h, |t, q| {
            let motion = trajectory.motion(t, segment);
            nalgebra::Vector1::new(body_velocities(&motion, q.x, d_m)[1])
        });
        next.x
    }

    const D: f64 = 0.15;
    const H: f64 = 1e-4;

    /// The check of a trajectory at `step_s` with point C at `D`, the default tolerance, no limits.
    fn check(step_s: f64) -> TrajectoryCheck {
        TrajectoryCheck {
            d_m: D,
            heading_tolerance_rad: DEFAULT_HEADING_TOLERANCE_RAD,
            step_s,
            limits: MotionLimits::default(),
        }
    }

    fn csv_of(samples: impl Iterator<Item = (f64, f64, f64)>) -> String {
        let mut text = String::from("t,x,y\n");
        for (t, x, y) in samples {
            text.push_str(&format!("{t},{x},{y}\n"));
        }
        text
    }

    #[test]
    fn the_spline_is_c2_and_interpolates_its_knots() {
        let times = [0.0, 1.0, 2.5, 3.0, 5.0];
        let values = [0.0, 1.0, -1.0, 0.5, 2.0];
        let s = CubicSpline::natural(&times, &values);
        for i in 0..4 {
            let h = times[i + 1] - times[i];
            assert!((s.evaluate(i, 0.0)[0] - values[i]).abs() < 1e-12);
            assert!((s.evaluate(i, h)[0] - values[i + 1]).abs() < 1e-12);
            if i < 3 {
                let (end, start) = (s.evaluate(i, h), s.evaluate(i + 1, 0.0));
                assert!((end[1] - start[1]).abs() < 1e-12, "C1 at knot {}", i + 1);
                assert!((end[2] - start[2]).abs() < 1e-12, "C2 at knot {}", i + 1);
            }
        }
        // Natural ends.
        assert!(s.evaluate(0, 0.0)[2].abs() < 1e-12);
        assert!(s.evaluate(3, 2.0)[2].abs() < 1e-12);
    }

    #[test]
    fn a_straight_line_gives_the_tangent_heading_and_constant_speed() {
        // 0.2 m/s along 30 degrees: a spline through points of a line is that line.
        let a = 30f64.to_radians();
        let text = csv_of((0..=20).map(|k| {
            let t = f64::from(k) * 0.5;
            (t, 1.0 + 0.2 * t * a.cos(), -2.0 + 0.2 * t * a.sin())
        }));
        let trajectory = Trajectory::parse_csv("line.csv", &text, &check(H)).unwrap();
        assert!((trajectory.initial_heading_rad() - a).abs() < 1e-12);
        let mut segment = 0;
        let motion = trajectory.motion(3.3, &mut segment);
        let [v, w] = body_velocities(&motion, a, D);
        assert!((v - 0.2).abs() < 1e-12 && w.abs() < 1e-12, "v {v}, w {w}");
        // Past the end: the last position, at rest.
        let end = trajectory.motion(100.0, &mut segment);
        assert_eq!(end.velocity, [0.0, 0.0]);
        assert!((end.position[0] - (1.0 + 2.0 * a.cos())).abs() < 1e-12);
    }

    #[test]
    fn on_a_circle_the_derived_heading_lags_the_tangent_by_the_offset_angle() {
        // Point C on a circle of radius R at speed V: in steady state the axle's midpoint runs on
        // a circle of radius sqrt(R^2 - d^2) and the heading lags C's tangent by asin(d / R).
        let (radius, speed) = (1.0, 0.3);
        let omega = speed / radius;
        let text = csv_of((0..=400).map(|k| {
            let t = f64::from(k) * 0.1;
            (
                t,
                radius * (omega * t).sin(),
                radius * (1.0 - (omega * t).cos()),
            )
        }));
        let trajectory = Trajectory::parse_csv("circle.csv", &text, &check(H)).unwrap();
        let (mut phi, mut t, mut segment) = (trajectory.initial_heading_rad(), 0.0, 0);
        while t < 30.0 {
            phi = heading_step(&trajectory, D, t, phi, 1e-3, &mut segment);
            t += 1e-3;
        }
        let tangent = omega * t;
        let expected = tangent - (D / radius).asin();
        assert!(
            wrap_angle(phi - expected).abs() < 1e-3,
            "phi {phi}, expected {expected}"
        );
        let motion = trajectory.motion(t, &mut segment);
        let [v, w] = body_velocities(&motion, phi, D);
        assert!((w - omega).abs() < 1e-3, "w {w}");
        assert!(
            (v - speed * (1.0 - (D / radius).powi(2)).sqrt()).abs() < 1e-3,
            "v {v}"
        );
    }

    #[test]
    fn the_loops_heading_integration_is_the_plain_rk4() {
        let text = csv_of((0..=60).map(|k| {
            let t = f64::from(k) * 0.25;
            (t, 0.2 * t + 0.3 * (0.4 * t).sin(), 0.5 * (0.3 * t).sin())
        }));
        let trajectory = Trajectory::parse_csv("wave.csv", &text, &check(1e-3)).unwrap();
        let (mut plain, mut fast) = (
            trajectory.initial_heading_rad(),
            trajectory.initial_heading_rad(),
        );
        let (mut a, mut b) = (0, 0);
        for tick in 0..15_000u32 {
            let t0 = f64::from(tick) * 1e-3;
            for j in 0..10 {
                plain = heading_step(
                    &trajectory,
                    D,
                    t0 + f64::from(j) * 1e-4,
                    plain,
                    1e-4,
                    &mut a,
                );
            }
            fast = trajectory.integrate_heading(D, t0, fast, 1e-4, 10, &mut b);
        }
        assert!((plain - fast).abs() < 1e-12, "{plain} vs {fast}");
    }

    #[test]
    fn accelerations_are_the_derivatives_of_the_velocities() {
        let text = csv_of((0..=60).map(|k| {
            let t = f64::from(k) * 0.25;
            (t, 0.2 * t + 0.3 * (0.4 * t).sin(), 0.5 * (0.3 * t).sin())
        }));
        let trajectory = Trajectory::parse_csv("wave.csv", &text, &check(H)).unwrap();
        let (mut phi, mut t, mut segment) = (trajectory.initial_heading_rad(), 0.0, 0);
        let h = 1e-4;
        while t < 6.0 {
            phi = heading_step(&trajectory, D, t, phi, h, &mut segment);
            t += h;
        }
        let here = trajectory.motion(t, &mut segment);
        let [vdot, wdot] = body_accelerations(&here, phi, D);
        let next_phi = heading_step(&trajectory, D, t, phi, h, &mut segment);
        let next = trajectory.motion(t + h, &mut segment);
        let (now, later) = (
            body_velocities(&here, phi, D),
            body_velocities(&next, next_phi, D),
        );
        let numeric = [(later[0] - now[0]) / h, (later[1] - now[1]) / h];
        assert!((numeric[0] - vdot).abs() < 1e-3, "{numeric:?} vs {vdot}");
        assert!((numeric[1] - wdot).abs() < 1e-3, "{numeric:?} vs {wdot}");
    }

    #[test]
    fn bad_files_are_refused_with_the_line_and_the_reason() {
        let cases = [
            (
                "t,x\n0,0\n1,1\n",
                Some(1),
                "must name the columns t, x and y",
            ),
            (
                "t,x,y\n0,0,0\n1,0.1,0\n1,0.2,0\n",
                Some(4),
                "times must increase strictly",
            ),
            (
                "t,x,y\n0,0,0\n0.5,0.1,0\n1,NaN,0\n",
                Some(4),
                "x = NaN is not allowed",
            ),
            (
                "t,x,y\n0,0,0\n1,abc,0\n",
                Some(3),
                "x = \"abc\" is not a number",
            ),
            ("# c\nt,x,y\n0,0,0\n1,abc,0\n", Some(4), "is not a number"),
            ("t,x,y\n0,0,0\n", None, "at least 2"),
            ("t,x,y\n0,0,0\n1,1\n", Some(3), "not a CSV row"),
            (
                "t,x,y,phi\n0,0,0,0\n1,0.2,0,0\n2,0.4,0,1.0\n3,0.6,0,0\n",
                Some(4),
                "from the heading the path implies",
            ),
            (
                "t,x,y\n0,0,0\n1,0.2,0\n2,0.4,0\n3,0.2,0\n4,0,0\n",
                Some(5),
                "drive backwards",
            ),
        ];
        for (text, line, reason) in cases {
            let error = Trajectory::parse_csv("bad.csv", text, &check(H)).unwrap_err();
            assert_eq!(error.file, "bad.csv");
            assert!(error.reason.contains(reason), "{text:?}: {error}");
            if line.is_some() {
                assert_eq!(error.line, line, "{text:?}: {error}");
            }
        }
        let error = Trajectory::parse_csv(
            "ok.csv",
            "t,x,y\n0,0,0\n1,1,0\n",
            &TrajectoryCheck {
                d_m: 0.0,
                ..check(H)
            },
        )
        .unwrap_err();
        assert!(error.reason.contains("d_m > 0"), "{error}");
    }

    #[test]
    fn a_given_heading_that_agrees_is_accepted_and_starts_the_integration() {
        let text = "# a line along y\nt_s,x_m,y_m,phi_rad\n0,0,0,1.58\n1,0,0.2,\n2,0,0.4,1.56\n";
        let trajectory = Trajectory::parse_csv("y.csv", text, &check(H)).unwrap();
        // The given heading starts the integration (0.009 rad off the tangent: within 0.05).
        assert_eq!(trajectory.initial_heading_rad(), 1.58);
        assert_eq!(trajectory.duration_s(), 2.0);
    }
}
