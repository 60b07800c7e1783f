//! The law with a margin (`asmc-robust`, docs/robust-law.md) against the paper's (`asmc`), on the
//! paper scenario with a controller model that differs from the robot.

use wmr_rt::config::Scenario;
use wmr_rt::controller::{DynamicLaw, ModelUncertainty};
use wmr_rt::plant::RobotParams;
use wmr_rt::sim::{Summary as SimulationSummary, simulate};

/// The paper scenario run by `law` with a controller model whose parameters `change` alters.
fn run(law: DynamicLaw, change: impl Fn(&mut RobotParams)) -> SimulationSummary {
    run_declaring(law, ModelUncertainty::default(), change)
}

/// [`run`] with `bounds` declared in `[controller.model_uncertainty]`.
fn run_declaring(
    law: DynamicLaw,
    bounds: ModelUncertainty,
    change: impl Fn(&mut RobotParams),
) -> SimulationSummary {
    let mut scenario = Scenario::builtin("paper").unwrap();
    scenario.controller.law = law;
    scenario.controller.model_uncertainty = bounds;
    let mut model = scenario.robot;
    change(&mut model);
    scenario.controller_model = Some(model);
    simulate(&scenario, scenario.timing.duration_s)
        .expect("scenario runs")
        .summary
}

/// Tracked the whole run, voltages bounded, errors small at the end.
fn tracks(s: &SimulationSummary) -> bool {
    s.tracking == "tracked"
        && s.safe_output_ticks == 0
        && s.max_abs_voltage_v < 100.0
        && s.max_abs_pose_error_second_half.iter().all(|e| *e < 0.05)
}

#[test]
fn a_back_emf_constant_3_percent_high_diverges_with_asmc_and_tracks_with_asmc_robust() {
    let high_k_e = |m: &mut RobotParams| m.k_e_v_s_rad *= 1.03;
    let asmc = run(DynamicLaw::Asmc, high_k_e);
    assert!(!tracks(&asmc), "asmc was expected to diverge: {asmc:?}");
    let robust = run(DynamicLaw::AsmcRobust, high_k_e);
    assert!(tracks(&robust), "{robust:?}");
    // Within 30% of the paper law's IAE on the exact model.
    let nominal = run(DynamicLaw::Asmc, |_| {});
    for i in 0..2 {
        assert!(
            robust.iae[i] < 1.3 * nominal.iae[i],
            "IAE {:?} against the nominal {:?}",
            robust.iae,
            nominal.iae
        );
    }
}

#[test]
fn asmc_robust_tracks_every_one_parameter_mismatch_of_20_percent() {
    type Change = fn(&mut RobotParams, f64);
    let parameters: [(&str, Change); 9] = [
        ("d_m", |m, f| m.d_m *= f),
        ("b_m", |m, f| m.b_m *= f),
        ("r_m", |m, f| m.r_m *= f),
        ("mass_kg", |m, f| m.mass_kg *= f),
        ("inertia_kg_m2", |m, f| m.inertia_kg_m2 *= f),
        ("gear_ratio", |m, f| m.gear_ratio *= f),
        ("resistance_ohm", |m, f| m.resistance_ohm *= f),
        ("k_e_v_s_rad", |m, f| m.k_e_v_s_rad *= f),
        ("k_tau_n_m_a", |m, f| m.k_tau_n_m_a *= f),
    ];
    let mut failed = Vec::new();
    for (name, change) in parameters {
        for factor in [0.8, 1.2] {
            let s = run(DynamicLaw::AsmcRobust, |m| change(m, factor));
            if !tracks(&s) {
                failed.push(format!(
                    "{name} x{factor}: tracking {}, max |u| {:.1} V, IAE {:?}",
                    s.tracking, s.max_abs_voltage_v, s.iae
                ));
            }
        }
    }
    assert!(failed.is_empty(), "{failed:#?}");
}

#[test]
fn asmc_robust_chatters_no_more_than_twice_the_paper_law() {
    let paper = run(DynamicLaw::Asmc, |_| {});
    let robust = run(DynamicLaw::AsmcRobust, |_| {});
    assert!(tracks(&robust), "{robust:?}");
    for i in 0..2 {
        assert!(
            robust.chattering_v_per_s[i] <= 2.0 * paper.chattering_v_per_s[i],
            "channel {i}: {} against the paper law's {} V/s",
            robust.chattering_v_per_s[i],
            paper.chattering_v_per_s[i]
        );
    }
}

#[test]
fn the_declared_model_uncertainty_sizes_the_robust_gain() {
    let high_k_e: fn(&mut RobotParams) = |m| m.k_e_v_s_rad *= 1.1;
    // The structure alone keeps the loop stable (no robust gain: all bounds 0) ...
    let without = run_declaring(
        DynamicLaw::AsmcRobust,
        ModelUncertainty::uniform(0.0),
        high_k_e,
    );
    assert!(tracks(&without), "{without:?}");
    // ... and the gain sized for the default ±10% shrinks the error a model error leaves.
    let with = run(DynamicLaw::AsmcRobust, high_k_e);
    assert!(tracks(&with), "{with:?}");
    assert!(
        with.iae[0] < 0.95 * without.iae[0],
        "IAE with the robust gain {:?}, without {:?}",
        with.iae,
        without.iae
    );
}
