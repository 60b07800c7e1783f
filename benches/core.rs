//! Benchmarks of the core libraries: one controller step (on the paper's reference and on a
//! trajectory file's), one plant tick (10 RK4 sub-steps), loading and checking a 10,000-sample
//! trajectory, planning and checking a 10,000-waypoint path, and the whole 100 s `paper` scenario
//! through the offline simulator.
//!
//! Run: `cargo bench --bench core`. Figures and the machine they ran on go in the README.

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use wmr_rt::config::Scenario;

/// One step of `scenario`'s controller per iteration; the reference advances one tick per step,
/// as in the real loop.
fn bench_steps(c: &mut Criterion, name: &str, scenario: &Scenario) {
    let mut controller = scenario.build_controller().unwrap();
    let mut tick = 0u64;
    c.bench_function(name, |b| {
        b.iter(|| {
            let out = controller.step(
                black_box(tick),
                black_box([0.3, 0.4, 0.01]),
                black_box([0.2, 0.01]),
            );
            tick += 1;
            out
        })
    });
}

fn controller_step(c: &mut Criterion) {
    bench_steps(c, "controller_step", &Scenario::builtin("paper").unwrap());
}

/// A meandering route of 10,000 samples, one a second (point C at about 0.15 m/s: 1.5 km), as
/// CSV text.
fn long_route_csv() -> String {
    let mut text = String::from("t,x,y\n");
    for k in 0..10_000 {
        let t = f64::from(k);
        let (x, y) = (0.15 * t, 3.0 * (0.01 * t).sin() + 0.5 * (0.037 * t).sin());
        text.push_str(&format!("{t},{x},{y}\n"));
    }
    text
}

fn controller_step_on_a_trajectory(c: &mut Criterion) {
    let path = std::env::temp_dir().join(format!("wmr-bench-route-{}.csv", std::process::id()));
    std::fs::write(&path, long_route_csv()).unwrap();
    let (scenario, _) = Scenario::load_with_trajectory(None, Some("paper"), &path).unwrap();
    let _ = std::fs::remove_file(&path);
    bench_steps(c, "controller_step_trajectory", &scenario);
}

/// The load check of the benchmarks' routes: point C at 0.15 m, checked every millisecond.
fn route_check() -> wmr_rt::controller::trajectory::TrajectoryCheck {
    wmr_rt::controller::trajectory::TrajectoryCheck {
        d_m: 0.15,
        heading_tolerance_rad: 0.05,
        step_s: 1e-3,
        limits: Default::default(),
    }
}

fn load_a_10000_sample_trajectory(c: &mut Criterion) {
    let text = long_route_csv();
    let check = route_check();
    let mut group = c.benchmark_group("trajectory");
    group.sample_size(10);
    // The load's check integrates the heading over the whole route at the period (1 ms: 1e7
    // RK4 steps for 10,000 s).
    group.bench_function("load_and_check_10000_samples", |b| {
        b.iter(|| {
            wmr_rt::controller::trajectory::Trajectory::parse_csv(
                "route.csv",
                black_box(&text),
                &check,
            )
            .unwrap()
            .duration_s()
        })
    });
    group.finish();
}

/// A meandering route of 10,000 waypoints 0.5 m apart along x (about 5 km), as CSV text.
fn long_waypoints_csv() -> String {
    let mut text = String::from("x,y\n");
    for k in 0..10_000 {
        let x = 0.5 * f64::from(k);
        let y = 3.0 * (0.05 * x).sin() + 0.5 * (0.2 * x).sin();
        text.push_str(&format!("{x},{y}\n"));
    }
    text
}

fn plan_a_10000_waypoint_path(c: &mut Criterion) {
    use wmr_rt::controller::path::{PathLimits, plan_csv};
    let text = long_waypoints_csv();
    let limits = PathLimits {
        speed_m_s: 0.3,
        accel_m_s2: 0.2,
        angular_speed_rad_s: 0.5,
        curvature_1_m: 2.5,
        accel_ramp_s: 0.5,
    };
    let check = route_check();
    let mut group = c.benchmark_group("path");
    group.sample_size(10);
    // The plan (grid, profile, averaging, samples) and the trajectory's load check over the
    // whole route at the period.
    group.bench_function("plan_and_check_10000_waypoints", |b| {
        b.iter(|| {
            plan_csv("route.csv", black_box(&text), &limits, &check)
                .unwrap()
                .duration_s()
        })
    });
    group.finish();
}

fn plant_tick(c: &mut Criterion) {
    let scenario = Scenario::builtin("paper").unwrap();
    let mut plant = scenario.build_plant().unwrap();
    c.bench_function("plant_tick_10_substeps", |b| {
        b.iter(|| plant.advance(black_box([12.0, 11.0]), 1))
    });
}

fn paper_100s(c: &mut Criterion) {
    let scenario = Scenario::builtin("paper").unwrap();
    let mut group = c.benchmark_group("wmr_sim");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(10));
    group.bench_function("paper_100s", |b| {
        b.iter(|| wmr_rt::sim::simulate(&scenario, 100.0).unwrap().summary.iae)
    });
    group.finish();
}

criterion_group!(
    benches,
    controller_step,
    controller_step_on_a_trajectory,
    load_a_10000_sample_trajectory,
    plan_a_10000_waypoint_path,
    plant_tick,
    paper_100s
);
criterion_main!(benches);
