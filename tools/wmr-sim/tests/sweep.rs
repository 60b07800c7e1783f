//! `wmr-sim sweep`: a grid and a Monte-Carlo run end to end, their files the same whatever the
//! number of threads, and the specs that cannot run refused naming the key.

use std::path::Path;
use std::process::{Command, Output};

fn wmr_sim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_wmr-sim"))
        .args(args)
        .output()
        .expect("wmr-sim starts")
}

fn spec(dir: &Path, name: &str, text: &str) -> String {
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

fn sweep_ok(spec: &str, out: &Path, jobs: &str) -> (String, String) {
    let output = wmr_sim(&[
        "sweep",
        spec,
        "--out",
        out.to_str().unwrap(),
        "--jobs",
        jobs,
    ]);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    (
        std::fs::read_to_string(out.join("sweep.csv")).unwrap(),
        std::fs::read_to_string(out.join("summary.json")).unwrap(),
    )
}

#[test]
fn a_k_e_grid_shows_where_each_law_holds_and_is_the_same_on_one_or_two_threads() {
    let dir = tempfile::tempdir().unwrap();
    let grid = spec(
        dir.path(),
        "grid.toml",
        "scenario = \"paper\"\nlaws = [\"asmc\", \"asmc-robust\"]\nduration_s = 10.0\n\
         [grid]\nparameters = [{ name = \"controller_model.k_e_v_s_rad\", from = 0.9, to = 1.1, steps = 5 }]\n",
    );
    let one = sweep_ok(&grid, &dir.path().join("one"), "1");
    let two = sweep_ok(&grid, &dir.path().join("two"), "2");
    assert_eq!(one, two, "--jobs 1 and --jobs 2 differ");
    let mut rows = csv::Reader::from_reader(one.0.as_bytes());
    let header = rows.headers().unwrap().clone();
    assert_eq!(&header[2], "controller_model.k_e_v_s_rad");
    let diverged = header.iter().position(|h| h == "diverged").unwrap();
    let rows: Vec<csv::StringRecord> = rows.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 10);
    for row in &rows {
        let factor: f64 = row[2].parse().unwrap();
        let did = &row[diverged] == "true";
        match &row[1] {
            // The paper's law over-cancels the back-EMF damping above the robot's k_e.
            "asmc" => assert_eq!(did, factor > 1.0 + 1e-9, "{row:?}"),
            "asmc-robust" => assert!(!did, "{row:?}"),
            other => panic!("law {other}"),
        }
    }
    let summary: serde_json::Value = serde_json::from_str(&one.1).unwrap();
    assert_eq!(summary["runs"], 10);
    assert_eq!(summary["laws"]["asmc-robust"]["fraction_stable"], 1.0);
    assert_eq!(summary["laws"]["asmc"]["fraction_stable"], 0.6);
    // The report: the stability map, and the paper law's worst run is a diverged one.
    let report = std::fs::read_to_string(dir.path().join("one/report.md")).unwrap();
    assert!(
        report.contains("figures/sweep_stability_map.png"),
        "{report}"
    );
    let asmc = report.lines().find(|l| l.starts_with("| asmc |")).unwrap();
    assert!(
        asmc.contains("(diverged)") && asmc.contains("| 0.6000 |"),
        "{asmc}"
    );
}

#[test]
fn a_seeded_monte_carlo_gives_the_same_files_twice_and_another_seed_others() {
    let dir = tempfile::tempdir().unwrap();
    let text = |seed: u64| {
        format!(
            "scenario = \"nodist\"\nlaws = [\"asmc-robust\"]\nduration_s = 2.0\n\
             [monte_carlo]\nsamples = 6\nseed = {seed}\n\
             bounds = {{ \"controller_model.mass_kg\" = 0.1, \"robot.resistance_ohm\" = 0.05 }}\n"
        )
    };
    let a = spec(dir.path(), "a.toml", &text(1));
    let b = spec(dir.path(), "b.toml", &text(2));
    let first = sweep_ok(&a, &dir.path().join("a1"), "2");
    let again = sweep_ok(&a, &dir.path().join("a2"), "1");
    let other = sweep_ok(&b, &dir.path().join("b"), "2");
    assert_eq!(first, again);
    assert_ne!(first.0, other.0);
    let rows: Vec<csv::StringRecord> = csv::Reader::from_reader(first.0.as_bytes())
        .records()
        .map(Result::unwrap)
        .collect();
    assert_eq!(rows.len(), 6);
    for row in &rows {
        // Column 2: controller_model.mass_kg, column 3: robot.resistance_ohm (sorted names).
        let mass: f64 = row[2].parse().unwrap();
        let resistance: f64 = row[3].parse().unwrap();
        assert!(
            (0.9..=1.1).contains(&mass) && (0.95..=1.05).contains(&resistance),
            "{row:?}"
        );
    }
}

#[test]
fn specs_that_cannot_run_are_refused_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let head = "scenario = \"paper\"\nlaws = [\"asmc\"]\nduration_s = 1.0\n";
    for (name, body, expected) in [
        (
            "unknown.toml",
            "[grid]\nparameters = [{ name = \"controller_model.k_x\", from = 0.9, to = 1.1, steps = 3 }]\n",
            "unknown parameter \"controller_model.k_x\"",
        ),
        (
            "empty.toml",
            "[grid]\nparameters = [{ name = \"robot.mass_kg\", from = 0.9, to = 1.1, steps = 0 }]\n",
            "grid.parameters[0].steps = 0 is not allowed",
        ),
        (
            "negative.toml",
            "[monte_carlo]\nsamples = -5\nseed = 1\nbounds = { \"robot.mass_kg\" = 0.1 }\n",
            "samples",
        ),
        (
            "unphysical.toml",
            "[monte_carlo]\nsamples = 5\nseed = 1\nbounds = { \"robot.r_m\" = 1.5 }\n",
            "monte_carlo.bounds.\"robot.r_m\" = 1.5 is not allowed",
        ),
        (
            "factor.toml",
            "[grid]\nparameters = [{ name = \"robot.r_m\", from = -0.5, to = 1.1, steps = 3 }]\n",
            "grid.parameters[0].from = -0.5 is not allowed",
        ),
        (
            "latency.toml",
            "[grid]\nparameters = [{ name = \"timing.command_latency_ticks\", from = 0, to = 2.5, steps = 3 }]\n",
            "grid.parameters[0].to = 2.5 is not allowed: expected a whole number of ticks",
        ),
        (
            "probability.toml",
            "[monte_carlo]\nsamples = 5\nseed = 1\nbounds = { \"timing.missed_tick_probability\" = 1.5 }\n",
            "monte_carlo.bounds.\"timing.missed_tick_probability\" = 1.5 is not allowed",
        ),
        (
            "noise.toml",
            "[grid]\nparameters = [{ name = \"sensor.heading_noise_rad\", from = -0.1, to = 0.1, steps = 3 }]\n",
            "grid.parameters[0].from = -0.1 is not allowed: expected a standard deviation >= 0",
        ),
        (
            "disturbance.toml",
            "[monte_carlo]\nsamples = 5\nseed = 1\nbounds = { \"disturbance.amplitude\" = 1.2 }\n",
            "monte_carlo.bounds.\"disturbance.amplitude\" = 1.2 is not allowed",
        ),
        (
            "neither.toml",
            "",
            "exactly one of [grid] and [monte_carlo] (neither)",
        ),
        (
            // Issue 27: once aborted on a 32 GB allocation; now refused with the estimate.
            "huge.toml",
            "[grid]\nparameters = [{ name = \"robot.mass_kg\", from = 0.9, to = 1.1, steps = 4000000000 }, { name = \"robot.r_m\", from = 0.9, to = 1.1, steps = 4000000000 }]\n",
            "the sweep asks for 16000000000000000000 runs (points x laws): at most 1000000 are allowed",
        ),
        (
            "large.toml",
            "[grid]\nparameters = [{ name = \"robot.mass_kg\", from = 0.9, to = 1.1, steps = 20000 }, { name = \"robot.r_m\", from = 0.9, to = 1.1, steps = 20000 }]\n",
            "the sweep asks for 400000000 runs",
        ),
    ] {
        let path = spec(dir.path(), name, &format!("{head}{body}"));
        let output = wmr_sim(&[
            "sweep",
            &path,
            "--out",
            dir.path().join("x").to_str().unwrap(),
        ]);
        assert_eq!(output.status.code(), Some(1), "{name}");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.contains(expected), "{name}: {stderr}");
        assert!(stderr.contains(name), "{name} names the file: {stderr}");
    }
}

#[test]
fn shards_merged_equal_the_whole_sweep() {
    let dir = tempfile::tempdir().unwrap();
    let mc = spec(
        dir.path(),
        "mc.toml",
        "scenario = \"nodist\"\nlaws = [\"asmc\", \"asmc-robust\"]\nduration_s = 2.0\n\
         [monte_carlo]\nsamples = 5\nseed = 7\nbounds = { \"controller_model.k_e_v_s_rad\" = 0.1 }\n",
    );
    let whole = sweep_ok(&mc, &dir.path().join("whole"), "2");
    for i in 0..3 {
        let out = dir.path().join(format!("s{i}"));
        let output = wmr_sim(&[
            "sweep",
            &mc,
            "--out",
            out.to_str().unwrap(),
            "--shard",
            &format!("{i}/3"),
        ]);
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
    let shards: Vec<String> = (0..3)
        .map(|i| {
            dir.path()
                .join(format!("s{i}"))
                .to_str()
                .unwrap()
                .to_owned()
        })
        .collect();
    let merged_dir = dir.path().join("merged");
    let mut args = vec![
        "sweep",
        mc.as_str(),
        "--out",
        merged_dir.to_str().unwrap(),
        "--merge",
    ];
    args.extend(shards.iter().map(String::as_str));
    let output = wmr_sim(&args);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let merged = (
        std::fs::read_to_string(merged_dir.join("sweep.csv")).unwrap(),
        std::fs::read_to_string(merged_dir.join("summary.json")).unwrap(),
    );
    assert_eq!(merged, whole);
    // A missing slice is refused, naming the run.
    let output = wmr_sim(&[
        "sweep",
        &mc,
        "--out",
        merged_dir.to_str().unwrap(),
        "--merge",
        &shards[0],
        &shards[1],
    ]);
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("is in no shard"), "{stderr}");
    let output = wmr_sim(&[
        "sweep",
        &mc,
        "--out",
        merged_dir.to_str().unwrap(),
        "--shard",
        "3/3",
    ]);
    assert_eq!(output.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&output.stderr).contains("--shard 3/3"));
}

#[test]
fn a_shared_reference_gives_the_same_run_bit_for_bit() {
    let mut scenario = wmr_config::Scenario::builtin("paper").unwrap();
    scenario.controller.law = wmr_controller::DynamicLaw::AsmcRobust;
    let duration_s = 10.0;
    let table = wmr_controller::ReferenceTable::new(
        &scenario.reference,
        scenario.nominal_model().d_m,
        scenario.timing.period_s,
        scenario.plant.substeps,
        (duration_s / scenario.timing.period_s) as u64 + 1,
    )
    .unwrap();
    let mut own_rows = Vec::new();
    let own = wmr_sim::simulate_streaming(&scenario, duration_s, |rows| {
        own_rows.extend_from_slice(rows);
        Ok(())
    })
    .unwrap();
    let mut shared_rows = Vec::new();
    let options = wmr_sim::RunOptions {
        reference: Some(&table),
        ..wmr_sim::RunOptions::default()
    };
    let shared = wmr_sim::simulate_with(&scenario, duration_s, &options, |rows| {
        shared_rows.extend_from_slice(rows);
        Ok(())
    })
    .unwrap();
    assert_eq!(own_rows, shared_rows);
    assert_eq!(own.iae.map(f64::to_bits), shared.iae.map(f64::to_bits));
    assert_eq!(own.chattering_v_per_s, shared.chattering_v_per_s);
}

#[test]
fn perturbations_are_seeded_paired_across_laws_and_one_run_can_be_written_in_full() {
    let dir = tempfile::tempdir().unwrap();
    let mc = spec(
        dir.path(),
        "perturbed.toml",
        "scenario = \"paper\"\nlaws = [\"asmc\", \"asmc-robust\"]\nduration_s = 3.0\n\
         [monte_carlo]\nsamples = 3\nseed = 5\n\
         bounds = { \"disturbance.amplitude\" = 1.0, \"sensor.position_noise_m\" = 0.002, \
         \"sensor.turn_rate_noise_rad_s\" = 0.01, \"timing.missed_tick_probability\" = 0.1, \
         \"timing.command_latency_ticks\" = 4 }\n",
    );
    let first = sweep_ok(&mc, &dir.path().join("a"), "2");
    let again = sweep_ok(&mc, &dir.path().join("b"), "1");
    assert_eq!(first, again, "same spec and seed, same files");
    let mut reader = csv::Reader::from_reader(first.0.as_bytes());
    let header = reader.headers().unwrap().clone();
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let rows: Vec<csv::StringRecord> = reader.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 6);
    for pair in rows.chunks(2) {
        // The two laws of one sample run the same values.
        let values = |r: &csv::StringRecord| -> Vec<String> {
            (2..col("iae_1")).map(|i| r[i].to_owned()).collect()
        };
        assert_eq!(values(&pair[0]), values(&pair[1]));
        let latency: f64 = pair[0][col("timing.command_latency_ticks")]
            .parse()
            .unwrap();
        assert!(latency.fract() == 0.0 && (0.0..=4.0).contains(&latency));
        let p: f64 = pair[0][col("timing.missed_tick_probability")]
            .parse()
            .unwrap();
        assert!((0.0..=0.1).contains(&p));
    }
    // Run 3 in full: its figures are its row's.
    let one = dir.path().join("run3");
    let output = wmr_sim(&["sweep", &mc, "--run", "3", "--out", one.to_str().unwrap()]);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(one.join("summary.json")).unwrap()).unwrap();
    let iae: f64 = rows[3][col("iae_1")].parse().unwrap();
    assert_eq!(summary["iae"][0].as_f64().unwrap().to_bits(), iae.to_bits());
    assert!(one.join("trajectory.csv").is_file() && one.join("scenario.toml").is_file());
    // The sweep's report has its figure.
    let report = std::fs::read_to_string(dir.path().join("a/report.md")).unwrap();
    assert!(report.contains("sweep_iae_distribution.png"), "{report}");
    assert!(
        dir.path()
            .join("a/figures/sweep_iae_distribution.png")
            .is_file()
    );
    let out_of_range = wmr_sim(&["sweep", &mc, "--run", "6", "--out", one.to_str().unwrap()]);
    assert_eq!(out_of_range.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out_of_range.stderr).contains("--run 6 is not allowed"));
}

#[test]
fn a_two_parameter_grid_over_a_perturbation_draws_its_stability_map() {
    let dir = tempfile::tempdir().unwrap();
    let grid = spec(
        dir.path(),
        "latency.toml",
        "scenario = \"nodist\"\nlaws = [\"asmc-robust\"]\nduration_s = 2.0\n\
         [grid]\nparameters = [{ name = \"controller_model.mass_kg\", from = 0.9, to = 1.1, steps = 2 }, \
         { name = \"timing.command_latency_ticks\", from = 0, to = 3, steps = 4 }]\n",
    );
    let (csv_text, _) = sweep_ok(&grid, &dir.path().join("g"), "2");
    let rows: Vec<csv::StringRecord> = csv::Reader::from_reader(csv_text.as_bytes())
        .records()
        .map(Result::unwrap)
        .collect();
    let latencies: Vec<&str> = rows.iter().map(|r| &r[3]).collect();
    assert_eq!(latencies, ["0", "1", "2", "3", "0", "1", "2", "3"]);
    // A command latency changes the run; none at all is the plain run.
    let iae = |r: &csv::StringRecord| r[4].parse::<f64>().unwrap();
    assert_ne!(iae(&rows[0]), iae(&rows[3]));
    assert!(
        dir.path()
            .join("g/figures/sweep_stability_map.svg")
            .is_file()
    );
}
