//! Benchmarks of the core libraries: one controller step, one plant tick (10 RK4 sub-steps) and the
//! whole 100 s `paper` scenario through the offline simulator.
//!
//! Run: `cargo bench --bench core`. Figures and the machine they ran on go in the README.

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use wmr_rt::config::Scenario;

fn controller_step(c: &mut Criterion) {
    let scenario = Scenario::builtin("paper").unwrap();
    let mut controller = scenario.build_controller().unwrap();
    let mut tick = 0u64;
    // The reference advances one tick per step, as in the real loop.
    c.bench_function("controller_step", |b| {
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

criterion_group!(benches, controller_step, plant_tick, paper_100s);
criterion_main!(benches);
