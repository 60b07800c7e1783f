//! Anti-windup under voltage saturation, on the offline closed loop (the library's controller and
//! plant, no processes): a loop that saturates after a stop recovers its trajectory.

use std::path::Path;
use wmr_rt::config::Scenario;

/// Final position error (m) and IAE of `e_x` after the re-arm (m s) of the RoboClaw example's
/// robot, law and 24 V limit on the emulator plant, when the plant stops (0 V, the controller
/// holding, as on a bus fault's safe stop) for `held_ticks` from `stop_s` and then re-arms.
fn after_a_stop(stop_s: f64, held_ticks: u64) -> (f64, f64) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/examples/roboclaw-devsim.toml");
    let scenario = Scenario::from_file(&path).expect("the RoboClaw example");
    let mut plant = scenario.build_plant().expect("the plant");
    let mut controller = scenario.build_controller().expect("the controller");
    let h = scenario.timing.period_s;
    let stop = (stop_s / h).round() as u64;
    let steps = (10.0 / h).round() as u64;
    let (mut iae_x, mut last_error) = (0.0, [0.0; 3]);
    for tick in 0..steps {
        let state = plant.state();
        let out = if (stop..stop + held_ticks).contains(&tick) {
            controller.hold(tick)
        } else {
            controller.step(tick, state.pose, state.velocity)
        };
        if tick >= stop + held_ticks {
            last_error = out.kinematic.pose_error;
            iae_x += last_error[0].abs() * h;
        }
        plant.advance(out.voltage_v, 1);
    }
    (last_error[0].hypot(last_error[1]), iae_x)
}

#[test]
fn a_saturating_loop_recovers_its_trajectory_after_a_safe_stop() {
    let (undisturbed_error, _) = after_a_stop(4.0, 0);
    for (stop_s, held_ticks) in [(1.2, 10), (3.1, 10), (4.0, 12), (6.0, 25)] {
        let (final_error, iae_x) = after_a_stop(stop_s, held_ticks);
        // Latched in saturation (the integral frozen while wound up), the robot ran at the
        // limit's speed off the path: final error 0.12 m, IAE 0.48 m s after a 12-tick stop at
        // 4 s (measured on the stack through the emulated RoboClaw before the fix).
        assert!(
            final_error < undisturbed_error + 0.01 && iae_x < 0.05,
            "after {held_ticks} ticks stopped at {stop_s} s: final error {final_error} m \
             (undisturbed {undisturbed_error} m), IAE of e_x after it {iae_x} m s"
        );
    }
}
