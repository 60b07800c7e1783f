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
            "neither.toml",
            "",
            "exactly one of [grid] and [monte_carlo] (neither)",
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
    let shared = wmr_sim::simulate_sharing(&scenario, duration_s, Some(&table), |rows| {
        shared_rows.extend_from_slice(rows);
        Ok(())
    })
    .unwrap();
    assert_eq!(own_rows, shared_rows);
    assert_eq!(own.iae.map(f64::to_bits), shared.iae.map(f64::to_bits));
    assert_eq!(own.chattering_v_per_s, shared.chattering_v_per_s);
}
