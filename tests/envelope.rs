//! Issue 27: whatever run-time values are accepted, the robot stays within the safety envelope.
//! A property test over the running controller's ranges (`RuntimeRanges`): every gain drawn
//! log-uniformly within a decade of the paper's, every law, applied from the first tick (the
//! worst time for a change: the start-up transient), kept only when the ranges accept it; the
//! closed loop run in `wmr-sim`, which applies the envelope as the plant process does. The robot's
//! forward speed and wheel speeds never exceed the envelope by more than what one tick of
//! coasting after the stop adds (5% allowed).

use proptest::prelude::*;
use wmr_rt::config::Scenario;
use wmr_rt::config::parameters::apply_runtime_change;
use wmr_rt::controller::DynamicLaw;

/// A factor within a decade either way, drawn log-uniformly.
fn factor() -> impl Strategy<Value = f64> {
    (-1.0f64..=1.0).prop_map(|e| 10f64.powf(e))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn no_accepted_change_drives_the_robot_out_of_its_envelope(
        k in (factor(), factor(), factor()),
        c in (factor(), factor()),
        beta in (factor(), factor()),
        adaptation in (factor(), factor()),
        law in 0usize..DynamicLaw::ALL.len(),
    ) {
        let mut scenario = Scenario::builtin("paper").unwrap();
        let file = scenario.controller;
        let assignments = [
            format!("k_x={:?}", file.k_x * k.0),
            format!("k_y={:?}", file.k_y * k.1),
            format!("k_phi={:?}", file.k_phi * k.2),
            format!("c=[{:?}, {:?}]", file.c[0] * c.0, file.c[1] * c.1),
            format!("beta=[{:?}, {:?}]", file.beta[0] * beta.0, file.beta[1] * beta.1),
            format!("alpha1={:?}", file.alpha1 * adaptation.0),
            format!("alpha2={:?}", file.alpha2 * adaptation.1),
            format!("law={}", DynamicLaw::ALL[law].name()),
        ];
        let changed = apply_runtime_change(&file, &file, &assignments, scenario.timing.period_s);
        prop_assume!(changed.is_ok());
        scenario.controller = changed.unwrap();
        let envelope = scenario.safety_envelope().unwrap();
        let run = wmr_rt::sim::simulate(&scenario, 4.0).unwrap();
        let (b, r) = (scenario.robot.b_m, scenario.robot.r_m);
        let mut peak_speed = 0.0f64;
        let mut peak_wheel = 0.0f64;
        for row in &run.rows {
            peak_speed = peak_speed.max(row.v.abs());
            let wheels = [(row.v + b * row.w) / r, (row.v - b * row.w) / r];
            peak_wheel = wheels.iter().fold(peak_wheel, |m, w| m.max(w.abs()));
        }
        prop_assert!(
            peak_speed <= 1.05 * envelope.max_speed_m_s,
            "peak {} m/s against {} m/s: {:?} {:?}", peak_speed, envelope.max_speed_m_s, assignments, run.summary.envelope_stops
        );
        prop_assert!(
            peak_wheel <= 1.05 * envelope.max_wheel_speed_rad_s,
            "peak wheel {} rad/s against {}: {:?}", peak_wheel, envelope.max_wheel_speed_rad_s, assignments
        );
    }
}
