//! Switching the law on a running controller (issue 16, item 3): bumpless for every pair of
//! laws on the paper scenario, and the automatic fallback when the voltage leaves its bound.

use wmr_rt::config::Scenario;
use wmr_rt::controller::{DynamicLaw, FallbackBound, TrackingController, parameters};
use wmr_rt::shared_types::controller_flags;

/// The paper scenario run tick by tick through the plant and `controller` for `ticks`, calling
/// `before_tick(tick, controller)` first; the voltages of every tick.
fn run_closed_loop(
    scenario: &Scenario,
    controller: &mut TrackingController,
    ticks: u64,
    mut before_tick: impl FnMut(u64, &mut TrackingController),
) -> Vec<([f64; 2], u32)> {
    let mut plant = scenario.build_plant().unwrap();
    let mut outputs = Vec::new();
    for tick in 0..ticks {
        before_tick(tick, controller);
        let state = plant.state();
        let out = controller.step(tick, state.pose, state.velocity);
        outputs.push((out.voltage_v, out.flags));
        plant.advance(out.voltage_v, 1);
    }
    outputs
}

/// Largest per-channel change of the voltage from one tick to the next over `ticks`.
fn largest_change(voltages: &[([f64; 2], u32)], ticks: std::ops::Range<usize>) -> f64 {
    ticks
        .map(|k| {
            let (a, b) = (voltages[k - 1].0, voltages[k].0);
            (a[0] - b[0]).abs().max((a[1] - b[1]).abs())
        })
        .fold(0.0, f64::max)
}

const SWITCH_TICK: u64 = 20_000;

/// Runs the paper scenario on `from`, switches to `to` at [`SWITCH_TICK`] with `blend_s`, and
/// returns the change across the switch tick, the largest of the 100 ticks before, and the run.
fn switch(from: DynamicLaw, to: DynamicLaw, blend_s: f64) -> (f64, f64, Vec<([f64; 2], u32)>) {
    let mut scenario = Scenario::builtin("paper").unwrap();
    scenario.controller.law = from;
    scenario.controller.switch_blend_s = blend_s;
    let mut controller = scenario.build_controller().unwrap();
    let run = run_closed_loop(&scenario, &mut controller, SWITCH_TICK + 2000, |tick, c| {
        if tick == SWITCH_TICK {
            let mut requested = c.parameters();
            requested.values[parameters::LAW] = parameters::law_code(to);
            requested.generation += 1;
            c.set_parameters(&requested).unwrap();
            assert_eq!(c.config().law, to);
        }
    });
    let k = SWITCH_TICK as usize;
    let across = largest_change(&run, k..k + 1);
    let before = largest_change(&run, k - 100..k);
    (across, before, run)
}

#[test]
fn every_law_switch_is_bumpless_on_the_paper_scenario() {
    for from in DynamicLaw::ALL {
        for to in DynamicLaw::ALL.into_iter().filter(|to| *to != from) {
            let (across, before, run) = switch(from, to, 0.1);
            assert!(
                across <= before,
                "{} -> {}: the voltage changed by {across} V across the switch, at most {before} \
                 V per tick in the 100 ticks before",
                from.name(),
                to.name()
            );
            let k = SWITCH_TICK as usize;
            assert_ne!(run[k].1 & controller_flags::LAW_SWITCHED, 0);
            // The new law runs: the transfer has decayed after ten time constants, and the loop
            // still tracks (voltages of the paper's magnitude).
            let after = largest_change(&run, k + 1..run.len());
            assert!(
                after < 5.0,
                "{} -> {}: {after} V per tick after the switch",
                from.name(),
                to.name()
            );
        }
    }
}

#[test]
fn without_the_transfer_some_switch_jumps_so_the_test_above_can_fail() {
    let jumps: Vec<_> = DynamicLaw::ALL
        .into_iter()
        .flat_map(|from| DynamicLaw::ALL.into_iter().map(move |to| (from, to)))
        .filter(|(from, to)| from != to)
        .filter(|(from, to)| {
            let (across, before, _) = switch(*from, *to, 0.0);
            across > before
        })
        .collect();
    assert!(
        !jumps.is_empty(),
        "a hard switch (switch_blend_s = 0) was expected to jump for some pair"
    );
}

#[test]
fn a_switch_keeps_the_state_and_a_warm_restart_mid_transfer_continues_it() {
    let scenario = Scenario::builtin("paper").unwrap();
    let mut controller = scenario.build_controller().unwrap();
    let mut restarted = None;
    run_closed_loop(&scenario, &mut controller, SWITCH_TICK + 50, |tick, c| {
        if tick == SWITCH_TICK {
            let mut requested = c.parameters();
            requested.values[parameters::LAW] = parameters::law_code(DynamicLaw::Smc);
            requested.generation = 7;
            c.set_parameters(&requested).unwrap();
        }
        if tick == SWITCH_TICK + 20 {
            // A warm restart from the published state resumes the law, the parameters and the
            // transfer term.
            let state = c.snapshot();
            assert_ne!(state.transfer_v, [0.0; 2]);
            assert_eq!(state.parameters.generation, 7);
            let mut fresh = scenario.build_controller().unwrap();
            assert!(fresh.restore(&state));
            assert_eq!(fresh.config().law, DynamicLaw::Smc);
            assert_eq!(fresh.snapshot(), state);
            restarted = Some(fresh);
        }
    });
    assert!(restarted.is_some());
}

#[test]
fn the_fallback_law_takes_over_a_diverging_loop_and_it_tracks() {
    // The paper's law with a back-EMF constant 3% high in its model diverges (issue 15).
    let mut scenario = Scenario::builtin("paper").unwrap();
    let mut model = scenario.robot;
    model.k_e_v_s_rad *= 1.03;
    scenario.controller_model = Some(model);
    scenario.controller.fallback_law = Some(DynamicLaw::AsmcRobust);
    scenario.controller.fallback_max_abs_voltage_v = Some(40.0);
    scenario.controller.validate().unwrap();
    let mut controller = scenario.build_controller().unwrap();
    let ticks = (scenario.timing.duration_s / scenario.timing.period_s) as u64;
    let mut engaged = Vec::new();
    let mut plant = scenario.build_plant().unwrap();
    for tick in 0..ticks {
        let state = plant.state();
        let out = controller.step(tick, state.pose, state.velocity);
        if let Some(trigger) = out.fallback {
            engaged.push((tick, trigger));
        }
        plant.advance(out.voltage_v, 1);
    }
    assert_eq!(engaged.len(), 1, "{engaged:?}");
    let (tick, trigger) = engaged[0];
    assert_eq!(trigger.from, DynamicLaw::Asmc);
    assert_eq!(trigger.bound, FallbackBound::Voltage);
    assert!(trigger.value > 40.0);
    assert_eq!(controller.config().law, DynamicLaw::AsmcRobust);
    // It stays there (back only on request), and the robot ends on its trajectory.
    let end = plant.state();
    let last = controller.step(ticks, end.pose, end.velocity);
    let errors = last.kinematic.pose_error;
    assert!(
        errors.iter().all(|e| e.abs() < 0.05),
        "engaged at tick {tick}; final pose error {errors:?}"
    );
    // Without the fallback the same loop diverges.
    scenario.controller.fallback_law = None;
    scenario.controller.fallback_max_abs_voltage_v = None;
    let mut plain = scenario.build_controller().unwrap();
    let run = run_closed_loop(&scenario, &mut plain, ticks, |_, _| {});
    let peak = run
        .iter()
        .map(|(u, _)| u[0].abs().max(u[1].abs()))
        .fold(0.0, f64::max);
    assert!(
        peak > 1000.0,
        "expected the plain law to diverge: peak {peak} V"
    );
}
