//! Proof that the real-time paths of the libraries allocate nothing: a counting global allocator
//! counts every allocation made on the test's own thread while the hot loop runs.

use wmr_rt::config::Scenario;
use wmr_rt::controller::{DynamicLaw, parameters};
use wmr_runtime::alloc_count::{CountingAllocator, allocations};

// The same counting allocator the loop processes install: a per-thread counter, so the other
// tests running in parallel do not disturb the count.
#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// Allocations made on this thread while `f` runs.
fn allocations_during(f: impl FnOnce()) -> u64 {
    let before = allocations();
    f();
    allocations() - before
}

#[test]
fn the_counter_sees_an_allocation() {
    // Guards against a counter that can never fire.
    let n = allocations_during(|| {
        std::hint::black_box(Vec::<u8>::with_capacity(16));
    });
    assert_eq!(n, 1);
}

#[test]
fn controller_step_and_plant_advance_allocate_nothing() {
    // A trajectory file's reference too (issue 30): its spline and heading in the loop.
    let figure_eight =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/examples/figure-eight.toml");
    let figure_eight = Scenario::from_file(&figure_eight).unwrap();
    for (name, law) in [
        ("paper", DynamicLaw::Asmc),
        ("paper", DynamicLaw::Smc),
        ("paper", DynamicLaw::Tanh),
        ("paper", DynamicLaw::AsmcRobust),
        ("driver24v", DynamicLaw::Asmc),
        ("sin", DynamicLaw::Asmc),
        ("figure-eight", DynamicLaw::Asmc),
        ("figure-eight", DynamicLaw::AsmcRobust),
    ] {
        let mut scenario = match name {
            "figure-eight" => figure_eight.clone(),
            _ => Scenario::builtin(name).unwrap(),
        };
        scenario.controller.law = law;
        // A noise term exercises the band-limited generator too.
        scenario
            .plant
            .disturbance
            .push(wmr_rt::plant::DisturbanceSpec::Noise {
                std_dev: [0.1, 0.1],
                cutoff_hz: 5.0,
                seed: 1,
                components: 16,
            });
        let mut plant = scenario.build_plant().unwrap();
        let mut controller = scenario.build_controller().unwrap();
        let n = allocations_during(|| {
            for k in 0..5_000 {
                let state = plant.state();
                let out = controller.step(k, state.pose, state.velocity);
                // Faulty inputs and skipped ticks take other branches; they must not allocate either.
                if k % 997 == 0 {
                    std::hint::black_box(controller.step(k, [f64::NAN; 3], [0.0; 2]));
                }
                std::hint::black_box(controller.snapshot());
                // A run-time parameter change (a law switch and a gain) and its bumpless transfer.
                if k % 1500 == 700 {
                    let mut requested = controller.parameters();
                    let next = (requested.values[parameters::LAW] + 1.0) % 4.0;
                    requested.values[parameters::LAW] = next;
                    requested.values[1] *= 1.01;
                    requested.generation += 1;
                    assert!(controller.set_parameters(&requested).is_ok());
                }
                let ticks = if k % 1000 == 500 { 3 } else { 1 };
                plant.advance(out.voltage_v, ticks);
                std::hint::black_box(plant.wheel_speeds_rad_s());
            }
        });
        assert_eq!(n, 0, "{name}/{law:?}: {n} allocations in the hot loop");
    }
}

#[test]
fn fault_paths_allocate_nothing() {
    use wmr_rt::controller::SensorWatchdog;
    use wmr_runtime::OverrunMonitor;
    use wmr_runtime::requests::FaultState;
    use wmr_shared_types::{ProcessId, Request, RequestKind};

    let scenario = Scenario::default_scenario().unwrap();
    let mut plant = scenario.build_plant().unwrap();
    let mut controller = scenario.build_controller().unwrap();
    let mut watchdog = SensorWatchdog::new(&scenario.controller.sensor_watchdog).unwrap();
    let mut command_watchdog =
        wmr_rt::plant::CommandWatchdog::new(&scenario.plant.watchdog, scenario.timing.period_s, 0)
            .unwrap();
    let mut overruns = OverrunMonitor::default();
    let mut headers = wmr_runtime::header_check::HeaderCheck::default();
    let mut faults = FaultState::new(ProcessId::Plant, true);
    let request = Request {
        ticks: 3,
        delay_ns: 1_000,
        corruption: 1,
        ..wmr_runtime::requests::new_request(
            ProcessId::Supervisor,
            1,
            ProcessId::Plant,
            RequestKind::CorruptSensor,
        )
    };
    let n = allocations_during(|| {
        let mut tick = 0u64;
        for k in 0..3_000u64 {
            let now_ns = k * 1_000_000;
            let state = plant.state();
            // Every 500 ticks: a corrupted sample, a stall, a plant restart.
            let pose = if k % 500 == 1 {
                [f64::NAN; 3]
            } else {
                state.pose
            };
            if k % 500 == 250 {
                std::hint::black_box(watchdog.on_no_sample(now_ns + 50_000_000));
            }
            let verdict = watchdog.on_sample(now_ns, pose, state.velocity);
            let out = if verdict.usable {
                if k % 500 == 400 {
                    std::hint::black_box(controller.resync(tick + 2000));
                    tick += 2000;
                }
                // Every 500 ticks, 50 ticks of the plant in safe stop (hold, paused re-sync,
                // bumpless re-engagement).
                match k % 500 {
                    100..150 => controller.hold(tick),
                    150 => {
                        std::hint::black_box(controller.resync_paused(tick, tick - 20));
                        controller.hold(tick)
                    }
                    _ => controller.step(tick, pose, state.velocity),
                }
            } else {
                controller.refuse(tick, verdict.flags)
            };
            std::hint::black_box(controller.safe_output(0));
            // Headers: mostly fresh, every 7th going backwards, every 11th from the future,
            // a new publisher every 1000 ticks; a refused one enters the watchdog as a fault.
            let seq = if k % 7 == 3 { k / 2 } else { k + 1 };
            let stamp = if k % 11 == 5 {
                now_ns + 5_000_000_000
            } else {
                now_ns
            };
            let header = wmr_shared_types::Header::new(ProcessId::Plant, seq, stamp);
            if let wmr_runtime::header_check::HeaderVerdict::Refused { .. } =
                headers.check(u128::from(k / 1000), &header, now_ns, k % 13 != 0)
            {
                std::hint::black_box(watchdog.on_refused(
                    now_ns,
                    wmr_shared_types::controller_flags::SENSOR_BAD_HEADER,
                ));
            }
            let fresh = (k % 100 != 0).then_some(out.voltage_v);
            std::hint::black_box(command_watchdog.update(tick, fresh));
            let _ = std::hint::black_box(command_watchdog.rearm(tick, out.voltage_v));
            std::hint::black_box(command_watchdog.output(tick, 1, out.voltage_v, [1.0, 1.0]));
            std::hint::black_box(overruns.record(tick, (k % 3) * 600_000, 1_000_000));
            std::hint::black_box(faults.accept(request));
            std::hint::black_box(faults.take_corruption());
            std::hint::black_box(faults.inject_delay());
            plant.advance(out.voltage_v, 1);
            tick += 1;
        }
        std::hint::black_box(controller.resync(0));
    });
    assert_eq!(n, 0, "{n} allocations on the fault paths");
}

/// Odometry runs in the drive's loop: its step (unwrap, arc integration, the velocity window)
/// allocates nothing.
#[test]
fn odometry_allocates_nothing() {
    use wmr_rt::model::odometry::{EncoderGeometry, EncoderUnwrap, Odometry};
    let geometry = EncoderGeometry {
        counts_per_wheel_rev: 4096.0,
        wheel_radius_m: 0.03,
        half_track_m: 0.09,
        point_c_ahead_m: 0.15,
        direction: [1.0, -1.0],
    };
    let mut odometry = Odometry::new(geometry, [0.0; 3], 64).unwrap();
    let mut encoders = [EncoderUnwrap::default(); 2];
    let n = allocations_during(|| {
        for k in 0..10_000u32 {
            let raw = [
                k.wrapping_mul(7).wrapping_sub(100),
                0u32.wrapping_sub(k * 3),
            ];
            let counts = [encoders[0].update(raw[0]), encoders[1].update(raw[1])];
            std::hint::black_box(odometry.update(counts, if k % 9 == 0 { 0.0 } else { 0.001 }));
        }
    });
    assert_eq!(n, 0, "{n} allocations in odometry");
}

#[test]
fn a_trajectory_references_resets_and_restores_allocate_nothing() {
    // The reference's own paths on a trajectory file: hold, paused and forward re-syncs, a reset
    // to tick 0 (the generator copied back from its start), a warm restart's restore.
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/examples/figure-eight.toml");
    let scenario = Scenario::from_file(&path).unwrap();
    let mut plant = scenario.build_plant().unwrap();
    let mut controller = scenario.build_controller().unwrap();
    let n = allocations_during(|| {
        let mut tick = 0u64;
        for k in 0..2_000u64 {
            let state = plant.state();
            let out = match k % 400 {
                100..120 => controller.hold(tick),
                120 => {
                    std::hint::black_box(controller.resync_paused(tick, tick - 5));
                    controller.hold(tick)
                }
                300 => {
                    tick += 500;
                    std::hint::black_box(controller.resync(tick));
                    controller.step(tick, state.pose, state.velocity)
                }
                _ => controller.step(tick, state.pose, state.velocity),
            };
            let snapshot = controller.snapshot();
            assert!(controller.restore(&snapshot));
            plant.advance(out.voltage_v, 1);
            tick += 1;
        }
        std::hint::black_box(controller.resync(0));
    });
    assert_eq!(n, 0, "{n} allocations on a trajectory's reference paths");
}

#[test]
fn a_live_missions_switch_and_blend_allocate_nothing() {
    // A mission (its trajectory built before, as the controller's helper thread will) started
    // on a running reference and blended in, then a second one after it: the generator's whole
    // mission path, from the paper's reference and from a trajectory.
    use std::sync::Arc;
    use wmr_rt::controller::ReferenceGenerator;
    use wmr_rt::controller::trajectory::{MotionLimits, Trajectory, TrajectoryCheck};
    let scenario = Scenario::builtin("paper").unwrap();
    let mut generator =
        ReferenceGenerator::new(&scenario.reference, 0.15, scenario.timing.period_s, 10).unwrap();
    generator.advance_to(5_000);
    let [x, y, phi] = generator.pose();
    let line = |speed: f64, angle: f64| {
        let text: String = std::iter::once("t,x,y\n".to_owned())
            .chain((0..=100).map(|k| {
                let t = f64::from(k) * 0.1;
                format!(
                    "{t},{},{}\n",
                    x + speed * t * angle.cos(),
                    y + speed * t * angle.sin()
                )
            }))
            .collect();
        let check = TrajectoryCheck {
            d_m: 0.15,
            heading_tolerance_rad: 0.05,
            step_s: 1e-3,
            limits: MotionLimits::default(),
        };
        Arc::new(Trajectory::parse_csv("line.csv", &text, &check).unwrap())
    };
    let (first, second) = (line(0.3, phi + 0.2), line(0.2, phi));
    // The owner keeps its clones: nothing is freed in the loop.
    let keep = (first.clone(), second.clone());
    let n = allocations_during(|| {
        generator.start_mission(1, first, 1_000).unwrap();
        for tick in 5_001..8_000 {
            generator.advance_to(tick);
            std::hint::black_box(generator.desired());
        }
        generator.start_mission(2, second, 500).unwrap();
        for tick in 8_000..9_000 {
            generator.advance_to(tick);
            std::hint::black_box(generator.desired());
        }
    });
    assert_eq!(n, 0, "{n} allocations on a mission's switch and blend");
    drop(keep);
}
