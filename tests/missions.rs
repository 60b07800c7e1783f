//! Issue 30, references from files: `[reference] kind = "trajectory"` and `kind = "path"` tracked
//! offline with the paper's robot and Table I gains, a planned path within its limits, and a bad
//! trajectory or path refused at load with its file, line (or key) and reason.

use std::path::{Path, PathBuf};

use wmr_rt::config::{ConfigError, Scenario};
use wmr_rt::controller::DynamicLaw;
use wmr_rt::sim::{SimRun, simulate};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn figure_eight() -> Scenario {
    Scenario::from_file(&repo().join("config/examples/figure-eight.toml")).expect("the example")
}

/// Runs `scenario` for `duration_s` and asserts each IAE below `iae_bound` (m s) and the final
/// pose error below 1e-3; the run, for more checks.
fn assert_tracks(scenario: &Scenario, duration_s: f64, iae_bound: f64, label: &str) -> SimRun {
    let run = simulate(scenario, duration_s).expect("it runs");
    let (s, law) = (&run.summary, scenario.controller.law.name());
    assert!(
        s.iae.iter().all(|e| *e < iae_bound),
        "{label} {law}: IAE {:?}",
        s.iae
    );
    assert!(
        s.final_pose_error.iter().all(|e| e.abs() < 1e-3),
        "{label} {law}: {:?}",
        s.final_pose_error
    );
    run
}

#[test]
fn the_figure_eight_trajectory_is_tracked_by_both_adaptive_laws() {
    // Measured 2026-12-25 (70 s): asmc IAE [0.0147, 0.00047], asmc-robust [0.00090, 0.00030];
    // final pose errors below 1e-5. The bounds are generous; a heading derived as the path's
    // tangent (wrong for d > 0) or a reference whose velocities do not match its poses leaves
    // a lasting error far above them.
    for (law, bound) in [(DynamicLaw::Asmc, 0.03), (DynamicLaw::AsmcRobust, 0.01)] {
        let mut scenario = figure_eight();
        scenario.controller.law = law;
        let run = assert_tracks(&scenario, 70.0, bound, "figure-eight.csv");
        // The run's last tenth: the robot on the path (the trajectory ended at 60 s: at rest).
        for row in run.rows.iter().filter(|r| r.t > 63.0) {
            assert!(row.e_x.abs() < 1e-3 && row.e_y.abs() < 1e-3, "{row:?}");
        }
    }
}

#[test]
fn the_envelope_is_derived_from_the_trajectory() {
    // The figure eight asks at most 0.148 m/s of point C; the paper's reference 0.3 m/s: the
    // derived wheel-speed limit follows the trajectory.
    let ours = figure_eight().safety_envelope().unwrap();
    let paper = Scenario::builtin("paper")
        .unwrap()
        .safety_envelope()
        .unwrap();
    assert!(
        ours.max_wheel_speed_rad_s < 0.7 * paper.max_wheel_speed_rad_s,
        "{ours:?} vs {paper:?}"
    );
}

/// A scenario naming `csv` (written to a file of its own) as its trajectory.
fn with_trajectory(dir: &Path, csv: &str) -> PathBuf {
    std::fs::write(dir.join("bad.csv"), csv).unwrap();
    let scenario = dir.join("bad.toml");
    std::fs::write(
        &scenario,
        "name = \"bad\"\n[reference]\nkind = \"trajectory\"\nfile = \"bad.csv\"\n",
    )
    .unwrap();
    scenario
}

/// Loading `scenario` (`bad.toml`, naming `bad.csv`) is refused for its reference file, the
/// message naming the scenario, the key, the file, `line` and `reason`, the reason said once
/// (also as a program prints its error's chain).
fn assert_file_refused(scenario: &Path, line: &str, reason: &str) {
    let error = Scenario::from_file(scenario).expect_err("refused");
    assert!(matches!(error, ConfigError::Trajectory { .. }), "{error:?}");
    let message = error.to_string();
    for part in ["bad.toml", "reference.file", "bad.csv", line, reason] {
        assert!(
            message.contains(part),
            "`{message}` should contain `{part}`"
        );
    }
    let chain = format!("{:#}", anyhow::Error::new(error));
    assert_eq!(chain.matches(reason).count(), 1, "{chain}");
}

#[test]
fn a_bad_trajectory_is_refused_at_load_with_its_file_line_and_reason() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        (
            "t,x,y\n0,0,0\n2,0.1,0\n1,0.2,0\n",
            "line 4",
            "times must increase strictly",
        ),
        (
            "t,x,y\n0,0,0\n1,nan,0\n",
            "line 3",
            "x = NaN is not allowed",
        ),
        (
            "t,x,y\n0,0,0\n1,0.2,0\n2,0.4,0\n3,0.2,0\n4,0,0\n",
            "line",
            "drive backwards",
        ),
        (
            "t,x,y,phi\n0,0,0,0\n1,0.1,0,0.5\n",
            "line 3",
            "from the heading the path implies",
        ),
    ];
    for (csv, line, reason) in cases {
        assert_file_refused(&with_trajectory(dir.path(), csv), line, reason);
    }
    // No file key, and a file that is not there.
    std::fs::write(
        dir.path().join("nofile.toml"),
        "name = \"x\"\n[reference]\nkind = \"trajectory\"\n",
    )
    .unwrap();
    let message = Scenario::from_file(&dir.path().join("nofile.toml"))
        .unwrap_err()
        .to_string();
    assert!(
        message.contains("reference.file") && message.contains("needs `file`"),
        "{message}"
    );
    std::fs::write(
        dir.path().join("missing.toml"),
        "name = \"x\"\n[reference]\nkind = \"trajectory\"\nfile = \"nowhere.csv\"\n",
    )
    .unwrap();
    let error = Scenario::from_file(&dir.path().join("missing.toml")).unwrap_err();
    assert!(
        matches!(&error, ConfigError::Read { path, .. } if path.ends_with("nowhere.csv")),
        "{error:?}"
    );
}

/// `config/examples/figure-eight.toml` (Table I robot and gains, no disturbance) following the
/// library's `file` instead, the robot starting at its first pose.
fn on_library_path(file: &str) -> Scenario {
    let path = repo().join("config/paths").join(file);
    let (mut scenario, _) = Scenario::load_with_trajectory(
        Some(&repo().join("config/examples/figure-eight.toml")),
        None,
        &path,
    )
    .expect("a library path");
    let trajectory = scenario.reference.trajectory.clone().expect("loaded");
    let start = trajectory.motion(0.0, &mut 0).position;
    scenario.plant.initial_pose = [start[0], start[1], trajectory.initial_heading_rad()];
    scenario.timing.duration_s = trajectory.duration_s() + 5.0;
    scenario
}

#[test]
fn the_library_paths_are_tracked_by_both_adaptive_laws() {
    // docs/missions.md has the measured IAE; these bounds are 3-10x above them. The long route
    // (2925 s) is left to the docs: its run takes longer than a test should.
    for file in ["rounded-square.csv", "lane-change.csv", "u-turn.csv"] {
        for law in [DynamicLaw::Asmc, DynamicLaw::AsmcRobust] {
            let mut scenario = on_library_path(file);
            scenario.controller.law = law;
            assert_tracks(&scenario, scenario.timing.duration_s, 0.01, file);
        }
    }
}

fn warehouse_path() -> Scenario {
    Scenario::from_file(&repo().join("config/examples/warehouse-path.toml")).expect("the example")
}

#[test]
fn the_warehouse_path_is_tracked_by_both_adaptive_laws() {
    // Measured 2026-12-25 (40 s): asmc IAE [0.0010, 0.00002], asmc-robust [see docs]; the
    // bounds are 10x above.
    for law in [DynamicLaw::Asmc, DynamicLaw::AsmcRobust] {
        let mut scenario = warehouse_path();
        scenario.controller.law = law;
        let run = assert_tracks(&scenario, 40.0, 0.01, "warehouse-waypoints.csv");
        // Parked at the last waypoint.
        let last = run.rows.last().expect("rows");
        assert!(
            (last.x_d - 0.0).abs() < 1e-6 && (last.y_d - 2.5).abs() < 1e-6,
            "{last:?}"
        );
    }
}

#[test]
fn a_planned_path_keeps_its_limits_and_rests_at_both_ends() {
    let scenario = warehouse_path();
    let r = &scenario.reference;
    let trajectory = r.trajectory.clone().expect("planned");
    let peak = trajectory.peak_path_kinematics(1e-3);
    let limits = [
        r.max_speed_m_s.unwrap(),
        r.max_accel_m_s2.unwrap(),
        r.max_angular_speed_rad_s.unwrap(),
    ];
    eprintln!(
        "peaks {peak:?} of {limits:?}, {} s",
        trajectory.duration_s()
    );
    for (value, limit) in peak.iter().zip(limits) {
        // Within the limit, and using it (the plan aims at 98 % of each): not a crawl.
        assert!(
            *value <= limit && *value > 0.9 * limit,
            "{peak:?} vs {limits:?}"
        );
    }
    let (start, end) = (
        trajectory.motion(0.0, &mut 0),
        trajectory.motion(trajectory.duration_s(), &mut 0),
    );
    assert_eq!(start.position, [0.0, 0.0]);
    assert!(start.velocity.iter().all(|v| v.abs() < 1e-4), "{start:?}");
    assert!((end.position[0]).abs() < 1e-9 && (end.position[1] - 2.5).abs() < 1e-9);
    assert_eq!(end.velocity, [0.0, 0.0]);
    // Heading east at the start, as the first waypoint says.
    assert_eq!(trajectory.initial_heading_rad(), 0.0);
}

/// A scenario of `kind = "path"` on `csv` (written to a file of its own) with `limits` (TOML
/// lines of the `[reference]` section).
fn with_path(dir: &Path, csv: &str, limits: &str) -> PathBuf {
    std::fs::write(dir.join("bad.csv"), csv).unwrap();
    let scenario = dir.join("bad.toml");
    std::fs::write(
        &scenario,
        format!("name = \"bad\"\n[reference]\nkind = \"path\"\nfile = \"bad.csv\"\n{limits}"),
    )
    .unwrap();
    scenario
}

const LIMITS: &str = "max_speed_m_s = 0.3\nmax_accel_m_s2 = 0.2\nmax_angular_speed_rad_s = 1.0\nmax_curvature_1_m = 4.0\n";

#[test]
fn a_bad_path_is_refused_at_load_with_its_file_line_or_key_and_reason() {
    let dir = tempfile::tempdir().unwrap();
    // Refusals of the file: the file, the line, the reason.
    let cases = [
        ("x,y\n0,0\n1,nan\n", "line 3", "y = NaN is not allowed"),
        ("x,y\n0,0\n", "bad.csv", "at least 2"),
        ("x,y\n0,0\n1,0\n1,0\n", "line 4", "at least 0.001 m apart"),
        (
            // A hairpin 5 cm wide: the spline swings out before it, into a turn of radius 0.234 m
            // where the limit allows 0.25 m.
            "x,y\n0,0\n1,0\n1,0.05\n0,0.05\n",
            "line 3",
            "tighter than the reference.max_curvature_1_m = 4 1/m allows (radius 0.250 m)",
        ),
    ];
    for (csv, line, reason) in cases {
        assert_file_refused(&with_path(dir.path(), csv, LIMITS), line, reason);
    }
    // A missing limit, and one out of range: the key, the value, what is allowed.
    let ok = "x,y\n0,0\n1,0\n";
    let missing = with_path(dir.path(), ok, "max_speed_m_s = 0.3\n");
    let message = Scenario::from_file(&missing).unwrap_err().to_string();
    assert!(
        message.contains("reference.max_accel_m_s2") && message.contains("each is needed"),
        "{message}"
    );
    let negative = with_path(
        dir.path(),
        ok,
        &LIMITS.replace("max_accel_m_s2 = 0.2", "max_accel_m_s2 = -1.0"),
    );
    let message = Scenario::from_file(&negative).unwrap_err().to_string();
    assert!(
        message.contains("reference.max_accel_m_s2")
            && message.contains("-1")
            && message.contains("> 0"),
        "{message}"
    );
    // A trajectory faster than a limit it declares: refused where it leaves it.
    let fast = with_trajectory(dir.path(), "t,x,y\n0,0,0\n1,0.5,0\n2,1.0,0\n");
    let text = std::fs::read_to_string(&fast).unwrap() + "max_speed_m_s = 0.3\n";
    std::fs::write(&fast, text).unwrap();
    let message = Scenario::from_file(&fast).unwrap_err().to_string();
    assert!(
        message.contains("is over reference.max_speed_m_s = 0.3 m/s") && message.contains("at t ="),
        "{message}"
    );
}

/// The warehouse route on the scenario `edit` makes of it.
fn warehouse_with(edit: impl FnOnce(&mut String)) -> Scenario {
    let example = repo().join("config/examples/warehouse-path.toml");
    let mut text = std::fs::read_to_string(&example).unwrap();
    edit(&mut text);
    Scenario::from_toml_str_in(&text, "edited", &repo().join("config/examples")).expect("loads")
}

#[test]
fn the_check_before_motion_accepts_a_path_the_robot_can_follow() {
    use wmr_rt::sim::feasibility::check;
    let found = check(&warehouse_path()).unwrap().expect("a file reference");
    assert_eq!(found.refusal, None, "{found:?}");
    // Measured 2026-12-25: 43.25 V at most of the 87.9 V envelope, point C within 0.2 mm.
    assert!(found.peak_voltage_v < found.voltage_limit_v, "{found:?}");
    assert!(found.max_tracking_error_m < 0.005, "{found:?}");
    assert!(
        (found.checked_s - (warehouse_path().reference.trajectory.unwrap().duration_s() + 5.0))
            .abs()
            < 1e-9
    );
    // The paper's formula has nothing to check before motion.
    assert_eq!(check(&Scenario::builtin("paper").unwrap()).unwrap(), None);
}

#[test]
fn the_check_before_motion_refuses_what_the_driver_cannot_follow_and_says_where() {
    use wmr_rt::sim::feasibility::{Infeasibility, check};
    // A 24 V driver: 0.25 m/s of the paper's robot needs about 41 V of back-EMF.
    let fast = warehouse_with(|t| t.push_str("\n[actuator]\nvoltage_limit_v = 24.0\n"));
    let found = check(&fast).unwrap().expect("a file reference");
    let Some(Infeasibility::Voltage {
        needed_v,
        limit_v,
        first,
        ..
    }) = &found.refusal
    else {
        panic!("{found:?}");
    };
    assert_eq!(*limit_v, 24.0);
    assert!(*needed_v > 24.0, "{found:?}");
    // Where it first goes over: accelerating out of the bay, on the first straight.
    assert!(
        first.t_s > 0.0 && first.t_s < 5.0 && first.y_m.abs() < 0.05,
        "{first:?}"
    );
    let message = found.refusal.as_ref().unwrap().to_string();
    for part in [
        "V on the",
        "wheel at t =",
        "over the 24.00 V",
        "envelope.max_voltage_v",
        "first over it at t =",
    ] {
        assert!(
            message.contains(part),
            "`{message}` should contain `{part}`"
        );
    }
    // The same route at 0.1 m/s is within 24 V.
    let slow = warehouse_with(|t| {
        *t = t.replace("max_speed_m_s = 0.25", "max_speed_m_s = 0.1");
        t.push_str("\n[actuator]\nvoltage_limit_v = 24.0\n");
    });
    let found = check(&slow).unwrap().expect("a file reference");
    assert_eq!(found.refusal, None, "{found:?}");
    assert!(found.peak_voltage_v <= 24.0, "{found:?}");
}

#[test]
fn the_check_before_motion_refuses_what_does_not_track_within_its_bound() {
    use wmr_rt::sim::feasibility::{Infeasibility, check};
    // Within 0.2 mm measured: a 0.1 mm bound is left once the robot came within it.
    let tight = warehouse_with(|t| {
        *t = t.replace(
            "accel_ramp_s = 0.5",
            "accel_ramp_s = 0.5\nmax_tracking_error_m = 0.0001",
        );
    });
    let found = check(&tight).unwrap().expect("a file reference");
    let Some(Infeasibility::Tracking {
        error_m, bound_m, ..
    }) = found.refusal
    else {
        panic!("{found:?}");
    };
    assert!(error_m > bound_m && bound_m == 0.0001, "{found:?}");
    // A robot starting 0.3 m off the route with kinematic gains 100x below Table I's (a
    // convergence of about 100 s) never comes within the default 0.05 m in the check's 43 s.
    let off = warehouse_with(|t| {
        *t = t.replace(
            "initial_pose = [0.0, 0.0, 0.0]",
            "initial_pose = [0.0, 0.3, 0.0]",
        );
        t.push_str("\n[controller]\nk_x = 0.01\nk_y = 0.01\n");
    });
    let found = check(&off).unwrap().expect("a file reference");
    assert!(
        matches!(found.refusal, Some(Infeasibility::NeverConverged { closest_m, bound_m, .. }) if closest_m > bound_m),
        "{found:?}"
    );
    // Accepted anyway when the owner says so: still reported.
    let accepted = warehouse_with(|t| {
        *t = t.replace(
            "accel_ramp_s = 0.5",
            "accel_ramp_s = 0.5\nmax_tracking_error_m = 0.0001\naccept_infeasible = true",
        );
    });
    let found = check(&accepted).unwrap().expect("a file reference");
    assert!(
        found.refusal.is_some() && found.accepted_anyway,
        "{found:?}"
    );
}

/// A live mission planned from the paper reference's state at `tick` (point C's position,
/// direction and speed, the heading): a gentle S of waypoints ahead of it, in its frame.
fn mission_from(
    scenario: &Scenario,
    tick: u64,
) -> std::sync::Arc<wmr_rt::controller::trajectory::Trajectory> {
    use wmr_rt::controller::ReferenceGenerator;
    use wmr_rt::controller::mission::point_c_motion;
    use wmr_rt::controller::path::{PathLimits, PathStart, plan_csv_from};
    use wmr_rt::controller::trajectory::{MotionLimits, TrajectoryCheck};
    let model = scenario.nominal_model();
    let mut generator = ReferenceGenerator::new(
        &scenario.reference,
        model.d_m,
        scenario.timing.period_s,
        scenario.plant.substeps,
    )
    .unwrap();
    generator.advance_to(tick);
    let desired = generator.desired();
    let [x, y, phi] = desired.pose;
    let motion = point_c_motion(
        [x, y],
        phi,
        desired.velocity,
        desired.acceleration,
        model.d_m,
    );
    let [xdot, ydot] = motion.velocity;
    let direction = ydot.atan2(xdot);
    let (sin, cos) = direction.sin_cos();
    let mut text = String::from("x,y\n");
    for (along, across) in [(1.0, 0.0), (2.0, 0.3), (3.0, 0.8), (4.5, 0.8)] {
        let (wx, wy) = (
            x + along * cos - across * sin,
            y + along * sin + across * cos,
        );
        text.push_str(&format!("{wx},{wy}\n"));
    }
    let limits = PathLimits {
        speed_m_s: 0.35,
        accel_m_s2: 0.2,
        angular_speed_rad_s: 0.5,
        curvature_1_m: 2.5,
        accel_ramp_s: 0.5,
    };
    let check = TrajectoryCheck {
        d_m: model.d_m,
        heading_tolerance_rad: 0.05,
        step_s: scenario.timing.period_s,
        limits: MotionLimits::default(),
    };
    let start = PathStart {
        position: [x, y],
        direction_rad: direction,
        speed_m_s: xdot.hypot(ydot),
        heading_rad: phi,
    };
    std::sync::Arc::new(plan_csv_from("live.csv", &text, &limits, &check, Some(&start)).unwrap())
}

/// The largest change of the voltages from one row to the next among `rows`.
fn largest_voltage_step(rows: &[wmr_rt::shared_types::record::TrajectoryRow]) -> f64 {
    rows.windows(2)
        .map(|w| (w[1].u_r - w[0].u_r).abs().max((w[1].u_l - w[0].u_l).abs()))
        .fold(0.0, f64::max)
}

#[test]
fn a_live_mission_mid_run_takes_over_continuously_and_is_tracked() {
    use wmr_rt::sim::{RunOptions, ScheduledMission, simulate_with};
    let scenario = Scenario::builtin("nodist").unwrap();
    let switch = 10_000u64;
    let mission = mission_from(&scenario, switch);
    let run = |blend_s: f64| {
        let missions = [ScheduledMission {
            tick: switch,
            id: 1,
            trajectory: mission.clone(),
            blend_s,
        }];
        let options = RunOptions {
            missions: &missions,
            ..RunOptions::default()
        };
        let mut rows = Vec::new();
        let duration = switch as f64 * 1e-3 + mission.duration_s() + 5.0;
        let summary = simulate_with(&scenario, duration, &options, |chunk| {
            rows.extend_from_slice(chunk);
            Ok(())
        })
        .unwrap();
        (summary, rows)
    };
    let (summary, rows) = run(1.0);
    let k = switch as usize;
    // The desired pose goes on without a jump: point C moves about 0.3 mm a tick.
    for w in rows[k - 5..k + 5].windows(2) {
        let step = (w[1].x_d - w[0].x_d).hypot(w[1].y_d - w[0].y_d);
        assert!(step < 5e-4, "{step} m at t = {}", w[1].t);
    }
    // No step of the voltage: around the switch, a tick's change stays of the size the law's
    // own dynamics give before it (measured below); switched without a blend, it jumps.
    let before = largest_voltage_step(&rows[k - 500..k]);
    let across = largest_voltage_step(&rows[k - 1..k + 50]);
    let (_, abrupt) = run(1e-3);
    let jump = largest_voltage_step(&abrupt[k - 1..k + 50]);
    // Measured 2026-12-25: 0.30 mV a tick before, 0.54 mV across the blended switch, 127 mV
    // across the same switch unblended.
    assert!(
        across < 3.0 * before + 1e-3,
        "{across} V vs {before} V before"
    );
    assert!(
        jump > 5.0 * across,
        "unblended {jump} V vs blended {across} V"
    );
    // Tracked to its end: at rest at the last waypoint, point C on it.
    assert_eq!(summary.tracking, "tracked", "{summary:?}");
    let last = rows.last().unwrap();
    let end = mission.motion(mission.duration_s(), &mut 0).position;
    assert!((last.x_d - end[0]).abs() < 1e-9 && (last.y_d - end[1]).abs() < 1e-9);
    assert!((last.x - end[0]).hypot(last.y - end[1]) < 1e-3, "{last:?}");
}
