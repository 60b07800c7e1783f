//! The paper's claims, reproduced by the offline closed loop (MODEL.md, "What the paper claims").

use wmr_rt::config::Scenario;
use wmr_rt::controller::{DynamicLaw, ErrorRotation};
use wmr_rt::sim::{SimRun, simulate};

fn run(scenario: &Scenario) -> SimRun {
    simulate(scenario, scenario.timing.duration_s).expect("scenario runs")
}

fn with_law(name: &str, law: DynamicLaw) -> Scenario {
    let mut scenario = Scenario::builtin(name).unwrap();
    scenario.controller.law = law;
    scenario
}

#[test]
fn initial_voltage_matches_the_hand_derivation() {
    let scenario = Scenario::builtin("paper").unwrap();
    let run = simulate(&scenario, 0.001).unwrap();
    let row = run.rows[0];
    assert!((row.u_r - -10.953).abs() < 5e-4, "u_r(0) = {}", row.u_r);
    assert!((row.u_l - 10.990).abs() < 5e-4, "u_l(0) = {}", row.u_l);
}

#[test]
fn nodist_converges() {
    let run = run(&Scenario::builtin("nodist").unwrap());
    assert_eq!(run.rows.len(), 100_000);
    for row in run.rows.iter().filter(|r| r.t >= 50.0) {
        let errors = [
            row.e_x,
            row.e_y,
            row.e_phi,
            row.v_c - row.v,
            row.w_c - row.w,
        ];
        assert!(
            errors.iter().all(|e| e.abs() < 1e-5),
            "t = {}: errors {errors:?}",
            row.t
        );
    }
    assert!(
        run.summary.final_v0 < 1e-12,
        "V0 = {}",
        run.summary.final_v0
    );
    // Without disturbance the IAEs are about 0.001 and 0.008 (MODEL.md).
    let iae = run.summary.iae;
    assert!(
        (0.0005..0.002).contains(&iae[0]) && (0.004..0.012).contains(&iae[1]),
        "{iae:?}"
    );
}

#[test]
fn paper_scenario_reproduces_the_published_iae_within_2_percent() {
    let run = run(&Scenario::builtin("paper").unwrap());
    let [iae1, iae2] = run.summary.iae;
    assert!((iae1 / 0.1122 - 1.0).abs() < 0.02, "IAE1 = {iae1}");
    assert!((iae2 / 0.1201 - 1.0).abs() < 0.02, "IAE2 = {iae2}");
    // Bounded, unsaturated voltages peaking near 51 V (MODEL.md).
    assert!(
        (45.0..60.0).contains(&run.summary.max_abs_voltage_v),
        "{}",
        run.summary.max_abs_voltage_v
    );
    // Errors stay bounded under the disturbance.
    assert!(
        run.summary
            .max_abs_pose_error_second_half
            .iter()
            .all(|e| *e < 0.01)
    );
}

#[test]
fn adaptive_law_removes_the_chattering_of_classic_smc() {
    let asmc = run(&with_law("paper", DynamicLaw::Asmc)).summary;
    let smc = run(&with_law("paper", DynamicLaw::Smc)).summary;
    assert_eq!(smc.law, "smc");
    for i in 0..2 {
        let ratio = smc.chattering_v_per_s[i] / asmc.chattering_v_per_s[i];
        assert!(
            ratio >= 100.0,
            "channel {i}: SMC/ASMC total variation = {ratio}"
        );
    }
    for summary in [&asmc, &smc] {
        assert!(summary.max_abs_voltage_v < 80.0, "{summary:?}");
        assert!(
            summary
                .max_abs_pose_error_second_half
                .iter()
                .all(|e| *e < 0.05)
        );
    }
}

#[test]
fn boundary_layer_law_tracks_without_chattering() {
    let tanh = run(&with_law("paper", DynamicLaw::Tanh)).summary;
    let smc = run(&with_law("paper", DynamicLaw::Smc)).summary;
    assert!(tanh.chattering_v_per_s[0] * 100.0 < smc.chattering_v_per_s[0]);
    assert!(
        tanh.max_abs_pose_error_second_half
            .iter()
            .all(|e| *e < 0.01)
    );
}

/// Regression guard on MODEL.md: the rotation printed in the paper diverges once phi passes about
/// pi/2 (until the safety envelope stops the robot, if it leaves the envelope first); the
/// standard rotation tracks the whole 100 s.
#[test]
fn printed_rotation_diverges_standard_rotation_does_not() {
    let mut printed = Scenario::builtin("paper").unwrap();
    printed.controller.error_rotation = ErrorRotation::PaperPrinted;
    let printed = run(&printed);
    let errors_grew_at = printed
        .rows
        .iter()
        .find(|r| !(r.e_x.abs() < 1.0 && r.e_y.abs() < 1.0 && r.u_r.is_finite()))
        .map(|r| r.t);
    let stopped_at = printed
        .summary
        .envelope_stops
        .first()
        .map(|stop| stop.plant_time_s);
    let diverged_at = match (errors_grew_at, stopped_at) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    };
    assert_eq!(printed.summary.tracking, "lost", "{:?}", printed.summary);
    let t = diverged_at.expect("the printed rotation must diverge");
    assert!((10.0..60.0).contains(&t), "diverged at t = {t}");

    let standard = run(&Scenario::builtin("paper").unwrap());
    assert!(
        standard
            .rows
            .iter()
            .all(|r| r.e_x.abs() < 0.6 && r.e_y.abs() < 0.6 && r.u_r.abs() < 100.0)
    );
    assert!(standard.summary.envelope_stops.is_empty());
}

#[test]
fn kanayama_variant_also_converges() {
    let mut scenario = Scenario::builtin("nodist").unwrap();
    scenario.controller.kinematic_law = wmr_rt::controller::KinematicLaw::Kanayama;
    let summary = run(&scenario).summary;
    assert!(
        summary.final_pose_error.iter().all(|e| e.abs() < 1e-4),
        "{summary:?}"
    );
    // It is another law, not the default one under another name: the transient differs.
    let default = run(&Scenario::builtin("nodist").unwrap()).summary;
    let change = (summary.iae[0] / default.iae[0] - 1.0).abs();
    assert!(change > 1e-3, "Kanayama's IAE1 equals eq. 10's: {change}");
}

#[test]
fn saturating_driver_stays_within_its_limit_and_tracks() {
    // driver24v: a 24 V driver saturates at the start; anti-windup keeps the loop well behaved.
    let run = run(&Scenario::builtin("driver24v").unwrap());
    assert!(
        run.summary.saturated_ticks > 100,
        "the start must saturate: {:?}",
        run.summary
    );
    assert!(run.summary.max_abs_voltage_v <= 24.0);
    assert!(
        run.summary.final_pose_error.iter().all(|e| e.abs() < 1e-5),
        "{:?}",
        run.summary
    );
}

#[test]
fn finite_difference_etadot_changes_the_voltages_but_not_the_tracking() {
    let analytic = run(&Scenario::builtin("paper").unwrap());
    let mut scenario = Scenario::builtin("paper").unwrap();
    scenario.controller.etadot_c = wmr_rt::controller::EtadotSource::FiniteDifference;
    let fd = run(&scenario);
    // At 1 kHz the finite difference of eta_c is close to its derivative: the IAE moves by about
    // 2e-5 (measured), well under 1%.
    for i in 0..2 {
        let change = (fd.summary.iae[i] / analytic.summary.iae[i] - 1.0).abs();
        assert!(change < 0.01, "IAE{} changed by {change}", i + 1);
    }
    // But the source is really switched: the voltages differ.
    let largest = analytic
        .rows
        .iter()
        .zip(&fd.rows)
        .map(|(a, b)| (a.u_r - b.u_r).abs().max((a.u_l - b.u_l).abs()))
        .fold(0.0, f64::max);
    assert!(
        largest > 1e-6,
        "finite differences changed no voltage: {largest} V"
    );
}
