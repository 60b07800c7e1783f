//! The `wmr-sim` command as a user runs it: files, formats, determinism, errors.

use std::path::Path;
use std::process::{Command, Output};

use wmr_shared_types::record::TRAJECTORY_HEADER;

fn wmr_sim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_wmr-sim"))
        .args(args)
        .output()
        .expect("wmr-sim starts")
}

fn run_ok(out: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["--out", out.to_str().unwrap(), "--quiet"];
    args.extend_from_slice(extra);
    let output = wmr_sim(&args);
    assert!(
        output.status.success(),
        "wmr-sim failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

#[test]
fn an_out_directory_others_may_write_or_a_link_is_refused_by_name_before_anything_is_written() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let shared = dir.path().join("shared");
    std::fs::create_dir(&shared).unwrap();
    std::fs::set_permissions(&shared, std::fs::Permissions::from_mode(0o777)).unwrap();
    let link = dir.path().join("link");
    std::os::unix::fs::symlink(dir.path(), &link).unwrap();
    for (out, says) in [(&shared, "mode 777"), (&link, "symbolic link")] {
        let output = wmr_sim(&["--out", out.to_str().unwrap(), "--quiet"]);
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{stderr}");
        assert!(
            stderr.contains(&out.display().to_string()) && stderr.contains(says),
            "{stderr}"
        );
    }
    assert_eq!(
        std::fs::read_dir(&shared).unwrap().count(),
        0,
        "written into"
    );
    // The directory it makes is ours, and nobody else may write to it.
    let made = dir.path().join("made");
    run_ok(&made, &["--duration", "0.5"]);
    let mode = std::fs::metadata(&made).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode & 0o022, 0, "mode {mode:o}");
}

#[test]
fn writes_the_documented_csv_and_json() {
    let dir = tempfile::tempdir().unwrap();
    run_ok(dir.path(), &["--duration", "2"]);
    let csv = std::fs::read_to_string(dir.path().join("trajectory.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next().unwrap(),
        "t,x,y,phi,v,w,x_d,y_d,phi_d,v_c,w_c,e_x,e_y,e_phi,s1,s2,gamma1,gamma2,u_r,u_l"
    );
    assert_eq!(TRAJECTORY_HEADER.join(","), csv.lines().next().unwrap());
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 2000);
    assert!(rows.iter().all(|r| r.len() == 20));
    assert_eq!(rows[0][0], 0.0);
    assert!((rows[1999][0] - 1.999).abs() < 1e-12);

    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap())
            .unwrap();
    for key in [
        "iae",
        "ise",
        "max_abs_voltage_v",
        "final_pose_error",
        "chattering_v_per_s",
        "steps",
        "wall_time_s",
    ] {
        assert!(summary.get(key).is_some(), "summary.json lacks {key}");
    }
    assert_eq!(summary["steps"], 2000);
    assert_eq!(summary["iae"].as_array().unwrap().len(), 2);
    assert_eq!(summary["final_pose_error"].as_array().unwrap().len(), 3);
    assert_eq!(summary["scenario"], "paper");
    assert_eq!(summary["law"], "asmc");
}

#[test]
fn two_runs_give_byte_identical_csv() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    run_ok(a.path(), &["--duration", "20", "--scenario", "sin"]);
    run_ok(b.path(), &["--duration", "20", "--scenario", "sin"]);
    let csv_a = std::fs::read(a.path().join("trajectory.csv")).unwrap();
    let csv_b = std::fs::read(b.path().join("trajectory.csv")).unwrap();
    assert!(csv_a.len() > 1_000_000);
    assert!(csv_a == csv_b, "the CSVs differ");
}

#[test]
fn law_flag_selects_the_dynamic_law() {
    let dir = tempfile::tempdir().unwrap();
    run_ok(dir.path(), &["--duration", "1", "--law", "smc"]);
    let summary = std::fs::read_to_string(dir.path().join("summary.json")).unwrap();
    assert!(summary.contains("\"law\": \"smc\""), "{summary}");
    // Not only echoed: the classic law has no adaptive gain, so gamma stays at its start while
    // ASMC's moves.
    let column = TRAJECTORY_HEADER
        .iter()
        .position(|c| *c == "gamma1")
        .unwrap();
    let gammas = |dir: &Path| -> Vec<f64> {
        let csv = std::fs::read_to_string(dir.join("trajectory.csv")).unwrap();
        csv.lines()
            .skip(1)
            .map(|l| l.split(',').nth(column).unwrap().parse().unwrap())
            .collect()
    };
    let smc = gammas(dir.path());
    assert!(smc.windows(2).all(|w| w[0] == w[1]), "SMC's gamma1 moved");
    let asmc_dir = tempfile::tempdir().unwrap();
    run_ok(asmc_dir.path(), &["--duration", "1", "--law", "asmc"]);
    let asmc = gammas(asmc_dir.path());
    assert!(
        asmc.windows(2).any(|w| w[0] != w[1]),
        "ASMC's gamma1 never moved"
    );
    let refused = wmr_sim(&["--law", "pid", "--duration", "1"]);
    assert_eq!(refused.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(
        stderr.contains("unknown law `pid`: expected one of asmc, smc, tanh, asmc-robust"),
        "{stderr}"
    );
}

#[test]
fn prints_a_human_summary() {
    let dir = tempfile::tempdir().unwrap();
    let output = wmr_sim(&["--duration", "1", "--out", dir.path().to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success());
    assert!(
        stdout.contains("IAE") && stdout.contains("real time"),
        "{stdout}"
    );
}

#[test]
fn bad_arguments_give_clear_errors() {
    let output = wmr_sim(&["--duration", "-1"]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("--duration = -1") && stderr.contains("> 0"),
        "{stderr}"
    );

    // Beyond the documented maximum: a one-line refusal, not a panic or a 160 TB allocation.
    for huge in ["1e300", "1e9", "1000001"] {
        let output = wmr_sim(&["--duration", huge, "--out", "/nonexistent/never-written"]);
        assert_eq!(output.status.code(), Some(1), "{huge}");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(
            stderr.contains("--duration = ") && stderr.contains("at most 1e6"),
            "{stderr}"
        );
        assert_eq!(stderr.lines().count(), 1, "{stderr}");
    }

    let output = wmr_sim(&["--scenario", "nope"]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("unknown scenario `nope`"));

    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "name = \"bad\"\n[robot]\nmass_kg = -1.0\n").unwrap();
    let output = wmr_sim(&["--config", bad.to_str().unwrap()]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("robot.mass_kg") && stderr.contains("-1") && stderr.contains("> 0"),
        "{stderr}"
    );
}

#[test]
fn report_renders_the_tracking_figures_and_records_what_ran() {
    let dir = tempfile::tempdir().unwrap();
    run_ok(dir.path(), &["--duration", "2", "--law", "smc", "--report"]);
    // The configuration that ran, with the overrides, loads back.
    let ran = wmr_config::Scenario::from_file(&dir.path().join("scenario.toml")).unwrap();
    assert_eq!(ran.timing.duration_s, 2.0);
    assert_eq!(ran.controller.law, wmr_controller::DynamicLaw::Smc);
    let machine: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("machine.json")).unwrap())
            .unwrap();
    assert!(machine["logical_cpus"].as_u64().unwrap() >= 1, "{machine}");
    let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(md.contains("offline simulation"), "{md}");
    assert!(md.contains("2000 controller steps"), "{md}");
    assert!(md.contains("law = \"smc\""), "{md}");
    wmr_report::figures::verify_figures(
        &dir.path().join("figures"),
        &[
            ("path", 1),
            ("pose_errors", 1),
            ("velocity_errors", 1),
            ("voltages", 1),
            ("sliding_gamma", 2),
        ],
    )
    .unwrap();
}

#[test]
fn a_run_that_lost_tracking_has_no_perfect_score() {
    // A disturbance of 1e300 makes the plant non-finite from the first step on: the controller
    // tracks tick 0 only, then gives its safe output, and the summary must not show IAE [0, 0].
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("nan.toml");
    std::fs::write(
        &config,
        "name = \"nan\"\n[[plant.disturbance]]\nkind = \"step\"\namplitude = [1e300, 1e300]\nstart_s = 0.0\nend_s = 10.0\n",
    )
    .unwrap();
    let out = dir.path().join("run");
    run_ok(
        &out,
        &["--config", config.to_str().unwrap(), "--duration", "0.5"],
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["tracking"], "lost", "{summary}");
    assert_eq!(summary["tracked_steps"], 1);
    assert!(
        summary["iae"][0].is_null() && summary["iae"][1].is_null(),
        "{summary}"
    );
    assert!(summary["final_pose_error"][0].is_null(), "{summary}");
    // The paper scenario tracks every step.
    let paper = dir.path().join("paper");
    run_ok(&paper, &["--duration", "0.5"]);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(paper.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["tracking"], "tracked", "{summary}");
    assert_eq!(summary["tracked_steps"], 500);
}

#[test]
fn writes_run_mcap_with_the_stacks_channels_and_every_tick() {
    use wmr_rundir::mcap_log::{McapRun, topics};
    let dir = tempfile::tempdir().unwrap();
    run_ok(dir.path(), &["--duration", "2"]);
    let run = McapRun::read(&dir.path().join("run.mcap")).unwrap();
    assert!(run.finished);
    assert_eq!(run.metadata["mode"], "simulation");
    let scenario = std::fs::read_to_string(dir.path().join("scenario.toml")).unwrap();
    assert_eq!(run.metadata["scenario_toml"], scenario);
    for topic in [topics::SENSOR, topics::COMMAND, topics::TELEMETRY] {
        assert_eq!(run.count(topic), 2000, "{topic}");
        assert!(run.channels[topic].log_times_monotonic);
    }
    for topic in [topics::ROBOT_POSE, topics::REFERENCE_POSE, topics::TF] {
        assert_eq!(run.count(topic), 200, "{topic} at 100 Hz");
    }
    // The telemetry is the trajectory's source: the same voltages, bit for bit.
    let rows: Vec<csv::StringRecord> = csv::Reader::from_path(dir.path().join("trajectory.csv"))
        .unwrap()
        .records()
        .map(Result::unwrap)
        .collect();
    let telemetry = run.telemetry().unwrap();
    for (row, (log_time_ns, t)) in rows.iter().zip(&telemetry) {
        assert_eq!(*log_time_ns, t.tick * 1_000_000);
        assert_eq!(row[18].parse::<f64>().unwrap(), t.voltage_v[0]);
    }
    // wmr-report draws the same figures from the recording alone.
    let alone = tempfile::tempdir().unwrap();
    let mcap = alone.path().join("copy.mcap");
    std::fs::copy(dir.path().join("run.mcap"), &mcap).unwrap();
    let from_files = wmr_report::render(dir.path(), None).unwrap();
    let from_mcap = wmr_report::render(&mcap, None).unwrap();
    assert_eq!(from_files.figures, from_mcap.figures);
    for figure in from_mcap.figures.iter().filter(|f| f.ends_with(".png")) {
        let read = |d: &Path| std::fs::read(d.join("figures").join(figure)).unwrap();
        assert!(read(dir.path()) == read(alone.path()), "{figure} differs");
    }
}
