//! Feasible before it moves (issue 30, `docs/missions.md`): a reference from a file is run
//! offline through this simulator's closed loop, with the scenario's own law, gains, model and
//! robot, before the stack drives it; a reference that needs more voltage than the scenario
//! allows, leaves the safety envelope, or does not track within `reference.max_tracking_error_m`
//! is refused, saying where and by how much (`reference.accept_infeasible = true` drives it
//! anyway, with a warning).
//!
//! **What "needs" means.** The check runs the loop without the driver's voltage limit (and with
//! the envelope's voltage bound lifted): what the law then asks is what the reference needs. When
//! that never exceeds the limit, the constrained loop is the same run tick for tick (no clamp
//! ever acts), so its tracking figures are the robot's too; when it does exceed it, the reference
//! is refused at the first place it does, with the largest excess.
//!
//! **Tracking.** The distance of point C from its reference must fall within the bound (a robot
//! that starts off the path converges first) and then stay within it to the end of the check
//! (the reference's duration plus [`SETTLE_S`], so that the robot is seen to stop where the
//! reference ends).

use serde::Serialize;
use wmr_config::Scenario;

/// How long after the reference's end the check keeps running, s.
pub const SETTLE_S: f64 = 5.0;

/// A time and the reference's position of point C then: where on the path something happened.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Place {
    /// Time from the start of the reference, s.
    pub t_s: f64,
    /// Point C's desired position, m.
    pub x_m: f64,
    /// Point C's desired position, m.
    pub y_m: f64,
}

impl std::fmt::Display for Place {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "at t = {:.3} s (point C's reference at x = {:.3} m, y = {:.3} m)",
            self.t_s, self.x_m, self.y_m
        )
    }
}

/// Why a reference is not feasible.
#[derive(Debug, Clone, PartialEq, Serialize, thiserror::Error)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum Infeasibility {
    /// The law needs more voltage than the scenario allows.
    #[error(
        "the reference needs {needed_v:.2} V on the {wheel} wheel {at}: over the {limit_v:.2} V the \
         scenario allows (envelope.max_voltage_v, the driver's limit when it has one) by \
         {:.2} V ({:.1} %); first over it {first}",
        needed_v - limit_v,
        100.0 * (needed_v - limit_v) / limit_v
    )]
    Voltage {
        /// `right` or `left`.
        wheel: &'static str,
        /// The largest `|u|` the law asked for, V.
        needed_v: f64,
        /// The limit, V.
        limit_v: f64,
        /// Where it asked for it.
        at: Place,
        /// Where it first went over the limit.
        first: Place,
    },
    /// The offline run left another limit of the safety envelope (a wheel or the robot too fast).
    #[error(
        "the offline run leaves the safety envelope {at}: {limit} = {value:.4} over its bound {bound}"
    )]
    Envelope {
        /// The `[envelope]` key.
        limit: String,
        /// The value seen.
        value: f64,
        /// The bound.
        bound: f64,
        /// Where.
        at: Place,
    },
    /// Point C came within the bound and then left it.
    #[error(
        "point C is {error_m:.4} m from its reference {at}: over reference.max_tracking_error_m = \
         {bound_m} m by {:.4} m",
        error_m - bound_m
    )]
    Tracking {
        /// The largest distance after first coming within the bound, m.
        error_m: f64,
        /// The bound, m.
        bound_m: f64,
        /// Where.
        at: Place,
    },
    /// Point C never came within the bound.
    #[error(
        "point C never comes within reference.max_tracking_error_m = {bound_m} m of its \
         reference (closest {closest_m:.4} m {at})"
    )]
    NeverConverged {
        /// The closest it came, m.
        closest_m: f64,
        /// The bound, m.
        bound_m: f64,
        /// Where it came closest.
        at: Place,
    },
}

/// What the check found (`feasibility.json` in a run directory).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Feasibility {
    /// How long the check ran, s (the reference's duration plus [`SETTLE_S`]).
    pub checked_s: f64,
    /// The largest `|u|` the unconstrained law asked for, V, and where.
    pub peak_voltage_v: f64,
    /// Where.
    pub peak_voltage_at: Place,
    /// The voltage allowed, V.
    pub voltage_limit_v: f64,
    /// The largest distance of point C from its reference once within the bound, m (the largest
    /// overall when it never came within).
    pub max_tracking_error_m: f64,
    /// The bound, m.
    pub tracking_bound_m: f64,
    /// Why it is not feasible, when it is not.
    pub refusal: Option<Infeasibility>,
    /// The refusal was overridden (`reference.accept_infeasible = true`).
    pub accepted_anyway: bool,
    /// The check's wall time, s.
    pub wall_time_s: f64,
}

/// Runs the check for `scenario`'s reference: `None` for the paper's formula (nothing to check
/// before motion: it is the scenario's own, and its duration may be open), else what it found.
pub fn check(scenario: &Scenario) -> anyhow::Result<Option<Feasibility>> {
    let Some(trajectory) = scenario.reference.trajectory.clone() else {
        return Ok(None);
    };
    let started = std::time::Instant::now();
    let limit_v = scenario.safety_envelope()?.max_voltage_v;
    let bound_m = scenario.reference.max_tracking_error_m;
    let mut free = scenario.clone();
    free.actuator.voltage_limit_v = None;
    free.envelope.max_voltage_v = Some(f64::MAX);
    let checked_s = trajectory.duration_s() + SETTLE_S;
    let mut scan = Scan::new(limit_v, bound_m);
    let summary = crate::simulate_streaming(&free, checked_s, |rows| {
        rows.iter().for_each(|row| scan.add(row));
        Ok(())
    })?;
    let envelope = summary.envelope_stops.first().map(|stop| {
        let at = scan.place_at(stop.plant_time_s);
        Infeasibility::Envelope {
            limit: stop.limit.clone(),
            value: stop.value,
            bound: stop.bound,
            at,
        }
    });
    let refusal = scan
        .voltage_refusal()
        .or(envelope)
        .or(scan.tracking_refusal());
    Ok(Some(Feasibility {
        checked_s,
        peak_voltage_v: scan.peak_voltage.0,
        peak_voltage_at: scan.peak_voltage.2,
        voltage_limit_v: limit_v,
        max_tracking_error_m: if scan.converged {
            scan.worst_after.0
        } else {
            scan.worst_overall
        },
        tracking_bound_m: bound_m,
        accepted_anyway: refusal.is_some() && scenario.reference.accept_infeasible,
        refusal,
        wall_time_s: started.elapsed().as_secs_f64(),
    }))
}

/// The rows' figures, in one pass.
struct Scan {
    limit_v: f64,
    bound_m: f64,
    /// `(|u|, wheel, place)` of the largest voltage.
    peak_voltage: (f64, &'static str, Place),
    first_over: Option<Place>,
    converged: bool,
    /// `(error, place)` of the largest error after converging.
    worst_after: (f64, Place),
    worst_overall: f64,
    /// `(error, place)` of the smallest error before converging.
    closest: (f64, Place),
    /// `(t, x_d, y_d)` of the rows, one every 10 ms: for the place of an envelope stop.
    last_places: Vec<Place>,
}

impl Scan {
    fn new(limit_v: f64, bound_m: f64) -> Self {
        let nowhere = Place {
            t_s: 0.0,
            x_m: 0.0,
            y_m: 0.0,
        };
        Self {
            limit_v,
            bound_m,
            peak_voltage: (0.0, "right", nowhere),
            first_over: None,
            converged: false,
            worst_after: (0.0, nowhere),
            worst_overall: 0.0,
            closest: (f64::INFINITY, nowhere),
            last_places: Vec::new(),
        }
    }

    fn add(&mut self, row: &wmr_shared_types::record::TrajectoryRow) {
        let at = Place {
            t_s: row.t,
            x_m: row.x_d,
            y_m: row.y_d,
        };
        // One place every 10 ms is enough to name where an envelope stop happened.
        if self
            .last_places
            .last()
            .is_none_or(|p| row.t - p.t_s >= 0.01)
        {
            self.last_places.push(at);
        }
        for (u, wheel) in [(row.u_r, "right"), (row.u_l, "left")] {
            let u = if u.is_finite() {
                u.abs()
            } else {
                f64::INFINITY
            };
            if u > self.peak_voltage.0 {
                self.peak_voltage = (u, wheel, at);
            }
            if u > self.limit_v && self.first_over.is_none() {
                self.first_over = Some(at);
            }
        }
        let error = (row.x - row.x_d).hypot(row.y - row.y_d);
        let error = if error.is_finite() {
            error
        } else {
            f64::INFINITY
        };
        self.worst_overall = self.worst_overall.max(error);
        if !self.converged {
            if error < self.closest.0 {
                self.closest = (error, at);
            }
            self.converged = error <= self.bound_m;
        } else if error > self.worst_after.0 {
            self.worst_after = (error, at);
        }
    }

    /// `t_s` with the reference's position the scan kept closest before it (one every 10 ms).
    fn place_at(&self, t_s: f64) -> Place {
        let index = self.last_places.partition_point(|p| p.t_s <= t_s);
        let kept = self.last_places.get(index.saturating_sub(1));
        Place {
            t_s,
            x_m: kept.map_or(f64::NAN, |p| p.x_m),
            y_m: kept.map_or(f64::NAN, |p| p.y_m),
        }
    }

    fn voltage_refusal(&self) -> Option<Infeasibility> {
        let first = self.first_over?;
        let (needed_v, wheel, at) = self.peak_voltage;
        Some(Infeasibility::Voltage {
            wheel,
            needed_v,
            limit_v: self.limit_v,
            at,
            first,
        })
    }

    fn tracking_refusal(&self) -> Option<Infeasibility> {
        if !self.converged {
            return Some(Infeasibility::NeverConverged {
                closest_m: self.closest.0,
                bound_m: self.bound_m,
                at: self.closest.1,
            });
        }
        let (error_m, at) = self.worst_after;
        (error_m > self.bound_m).then_some(Infeasibility::Tracking {
            error_m,
            bound_m: self.bound_m,
            at,
        })
    }
}
