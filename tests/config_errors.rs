//! Bad configuration gives a clear error naming the key, the value and what is allowed: one test
//! per class of error.

use wmr_rt::config::{ConfigError, Scenario};

/// The built-in `paper` scenario with `from` replaced by `to`.
fn paper_with(from: &str, to: &str) -> String {
    let text = wmr_rt::config::BUILTIN_SCENARIOS[0].1;
    assert!(text.contains(from), "fixture: `{from}` not in paper.toml");
    text.replacen(from, to, 1)
}

fn error_of(text: &str) -> (ConfigError, String) {
    let err = Scenario::from_toml_str(text, "test.toml").expect_err("must be rejected");
    let message = err.to_string();
    (err, message)
}

fn assert_invalid(text: &str, key: &str, value: &str, allowed: &str) {
    let (err, message) = error_of(text);
    assert!(matches!(err, ConfigError::Invalid { .. }), "{err:?}");
    for part in ["test.toml", key, value, allowed] {
        assert!(
            message.contains(part),
            "`{message}` should contain `{part}`"
        );
    }
}

#[test]
fn unknown_key_is_named() {
    let (err, message) = error_of(&paper_with("mass_kg = 4.0", "mass_kg = 4.0\nmas_kg = 4.0"));
    assert!(matches!(err, ConfigError::Parse { .. }), "{err:?}");
    assert!(
        message.contains("robot") && message.contains("mas_kg"),
        "{message}"
    );
    let (_, message) = error_of(&paper_with("[timing]", "[timing]\nperiod = 1"));
    assert!(
        message.contains("timing") && message.contains("`period`"),
        "{message}"
    );
    let (_, message) = error_of(&paper_with("[robot]", "[robots]\n[robot]"));
    assert!(message.contains("robots"), "{message}");
}

#[test]
fn wrong_type_is_named() {
    let (err, message) = error_of(&paper_with("substeps = 10", "substeps = \"ten\""));
    assert!(matches!(err, ConfigError::Parse { .. }), "{err:?}");
    assert!(
        message.contains("plant.substeps") && message.contains("ten"),
        "{message}"
    );
    let (_, message) = error_of(&paper_with("c = [50.0, 50.0]", "c = [50.0]"));
    assert!(message.contains("controller.c"), "{message}");
    let (_, message) = error_of(&paper_with("law = \"asmc\"", "law = \"pid\""));
    assert!(
        message.contains("controller.law") && message.contains("pid"),
        "{message}"
    );
}

#[test]
fn non_positive_mass_is_rejected() {
    assert_invalid(
        &paper_with("mass_kg = 4.0", "mass_kg = 0.0"),
        "robot.mass_kg",
        "= 0",
        "> 0",
    );
    assert_invalid(
        &paper_with("mass_kg = 4.0", "mass_kg = -1.0"),
        "robot.mass_kg",
        "= -1",
        "> 0",
    );
}

#[test]
fn zero_substeps_are_rejected() {
    assert_invalid(
        &paper_with("substeps = 10", "substeps = 0"),
        "plant.substeps",
        "= 0",
        "from 1 to 1000",
    );
}

#[test]
fn non_positive_period_is_rejected() {
    for bad in ["0.0", "-0.001"] {
        assert_invalid(
            &paper_with("period_s = 0.001", &format!("period_s = {bad}")),
            "timing.period_s",
            "",
            "1e-5 s to 1 s",
        );
    }
}

#[test]
fn nan_and_infinity_are_rejected() {
    assert_invalid(
        &paper_with("k_x = 1.0", "k_x = nan"),
        "controller.k_x",
        "NaN",
        "finite",
    );
    assert_invalid(
        &paper_with("r_m = 0.03", "r_m = inf"),
        "robot.r_m",
        "inf",
        "finite",
    );
    assert_invalid(
        &paper_with(
            "initial_pose = [0.3, 0.4, 0.0]",
            "initial_pose = [0.3, nan, 0.0]",
        ),
        "plant.initial_pose",
        "NaN",
        "finite",
    );
}

#[test]
fn bad_disturbance_term_is_named_by_index() {
    let text = paper_with(
        "phase_rad = 0.0\n",
        "phase_rad = 0.0\n\n[[plant.disturbance]]\nkind = \"step\"\namplitude = [1.0, 1.0]\nstart_s = 5.0\nend_s = 2.0\n",
    );
    assert_invalid(&text, "plant.disturbance[1].end_s", "= 2", "after start_s");
    let (_, message) = error_of(&paper_with("kind = \"sine\"", "kind = \"square\""));
    assert!(
        message.contains("plant.disturbance") && message.contains("square"),
        "{message}"
    );
}

#[test]
fn syntax_error_is_one_line_with_its_position() {
    let (err, message) = error_of("name = \"x\"\n[robot\n");
    assert!(
        matches!(err, ConfigError::Syntax { line: 2, .. }),
        "{err:?}"
    );
    assert!(message.starts_with("test.toml:2:"), "{message}");
    assert!(!message.contains('\n'), "one line: {message}");
    assert!(!message.contains("key `.`"), "{message}");
    let (err, message) = error_of("name = \"x\"\n[timing]\nperiod_s = = 1\n");
    assert!(
        matches!(err, ConfigError::Syntax { line: 3, .. }),
        "{err:?}"
    );
    assert!(!message.contains('\n'), "one line: {message}");
}

#[test]
fn timeouts_shorter_than_two_periods_are_refused() {
    // 0.1 s period with the default 10 ms sensor timeout: 39 of 40 ticks would be safe output.
    assert_invalid(
        &paper_with("period_s = 0.001", "period_s = 0.1"),
        "controller.sensor_watchdog.sensor_timeout_s",
        "0.01",
        "2 x timing.period_s = 0.2 s",
    );
    let paper = wmr_rt::config::BUILTIN_SCENARIOS[0].1;
    assert_invalid(
        &format!("{paper}\n[plant.watchdog]\ncommand_timeout_s = 0.0015\n"),
        "plant.watchdog.command_timeout_s",
        "0.0015",
        "2 x timing.period_s = 0.002 s",
    );
    assert_invalid(
        &paper_with("[controller]", "[controller]\nmax_catch_up_ticks = 5"),
        "controller.max_catch_up_ticks",
        "5",
        "sensor_timeout_s / timing.period_s = 10 ticks",
    );
    // Two periods exactly is allowed.
    Scenario::from_toml_str(
        &format!("{paper}\n[controller.sensor_watchdog]\nsensor_timeout_s = 0.002\n"),
        "test.toml",
    )
    .unwrap();
}

#[test]
fn durations_beyond_the_documented_maximum_are_refused() {
    for bad in ["1e300", "1e7", "inf"] {
        let (err, message) = error_of(&paper_with(
            "duration_s = 100.0",
            &format!("duration_s = {bad}"),
        ));
        assert!(matches!(err, ConfigError::Invalid { .. }), "{err:?}");
        assert!(
            message.contains("timing.duration_s") && message.contains("at most 1e6"),
            "{message}"
        );
    }
}

#[test]
fn missing_file_names_the_path() {
    let err = Scenario::from_file(std::path::Path::new("/nonexistent/scenario.toml")).unwrap_err();
    assert!(matches!(err, ConfigError::Read { .. }));
    assert!(err.to_string().contains("/nonexistent/scenario.toml"));
}

#[test]
fn unknown_builtin_lists_the_alternatives() {
    let message = Scenario::builtin("papr").unwrap_err().to_string();
    assert!(
        message.contains("papr") && message.contains("paper"),
        "{message}"
    );
}

#[test]
fn minimal_file_takes_documented_defaults() {
    let scenario = Scenario::from_toml_str("name = \"minimal\"\n", "test.toml").unwrap();
    assert_eq!(scenario.robot, wmr_rt::plant::RobotParams::table_i());
    assert_eq!(scenario.timing.period_s, 0.001);
    assert_eq!(scenario.plant.substeps, 10);
    assert!(scenario.plant.disturbance.is_empty());
    assert_eq!(scenario.actuator.voltage_limit_v, None);
}

#[test]
fn fault_and_supervision_keys_are_checked_and_named() {
    let paper = wmr_rt::config::BUILTIN_SCENARIOS[0].1;
    let with = |extra: &str| format!("{paper}\n{extra}\n");
    assert_invalid(
        &with("[controller.sensor_watchdog]\nsensor_timeout_s = 0.0"),
        "controller.sensor_watchdog.sensor_timeout_s",
        "0",
        "> 0",
    );
    assert_invalid(
        &with("[controller.sensor_watchdog]\nresume_after_samples = 0"),
        "controller.sensor_watchdog.resume_after_samples",
        "0",
        ">= 1",
    );
    assert_invalid(
        &with("[controller.model_uncertainty]\nk_e_v_s_rad = 0.8"),
        "controller.model_uncertainty.k_e_v_s_rad",
        "0.8",
        "0 to 0.5",
    );
    assert_invalid(
        &with("[runtime.controller]\nmax_restarts = 500"),
        "runtime.controller.max_restarts",
        "500",
        "0 to 100",
    );
    assert_invalid(
        &with("[runtime.logger]\nrestart_backoff_s = 1.0\nrestart_backoff_max_s = 0.5"),
        "runtime.logger.restart_backoff_max_s",
        "0.5",
        ">= restart_backoff_s",
    );
    let (err, message) = error_of(&with("[runtime.plant]\nrestart = \"sometimes\""));
    assert!(matches!(err, ConfigError::Parse { .. }), "{err:?}");
    assert!(
        message.contains("runtime.plant.restart") && message.contains("sometimes"),
        "{message}"
    );
    // The defaults: on-failure everywhere, warm restarts, fault injection off.
    let scenario = Scenario::from_toml_str(paper, "paper").unwrap();
    assert_eq!(
        scenario.runtime.controller.restart,
        wmr_rt::config::RestartPolicy::OnFailure
    );
    assert!(scenario.runtime.warm_restart);
    assert!(!scenario.runtime.fault_injection);
    assert_eq!(scenario.runtime.controller.priority, Some(80));
    // A table there for its restart keys keeps the real-time priority; 0 asks for SCHED_OTHER.
    let text = with("[runtime.controller]\nrestart = \"never\"\n[runtime.plant]\npriority = 0");
    let scenario = Scenario::from_toml_str(&text, "t").unwrap();
    assert_eq!(scenario.runtime.controller.priority, Some(80));
    assert_eq!(scenario.runtime.plant.priority, None);
    assert_eq!(scenario.runtime.logger.priority, None);
}

#[test]
fn logger_keys_are_checked_and_named() {
    let paper = wmr_rt::config::BUILTIN_SCENARIOS[0].1;
    let with = |extra: &str| format!("{paper}\n{extra}\n");
    assert_invalid(
        &with("[logger]\nmode = \"blackbox\"\nblackbox_window_s = 0.5"),
        "logger.blackbox_window_s",
        "0.5",
        "1 s to 600 s",
    );
    assert_invalid(
        &with("[logger]\nblackbox_after_s = -1.0"),
        "logger.blackbox_after_s",
        "-1",
        "0 s to 60 s",
    );
    assert_invalid(
        &with("[logger]\nblackbox_max_dumps = 0"),
        "logger.blackbox_max_dumps",
        "0",
        "1 to 10000",
    );
    let (err, message) = error_of(&with("[logger]\nmode = \"everything\""));
    assert!(matches!(err, ConfigError::Parse { .. }), "{err:?}");
    assert!(
        message.contains("logger.mode") && message.contains("everything"),
        "{message}"
    );
    let scenario =
        Scenario::from_toml_str(&with("[logger]\nmode = \"blackbox\""), "t.toml").unwrap();
    assert_eq!(scenario.logger.mode, wmr_rt::config::LoggerMode::Blackbox);
    assert_eq!(scenario.logger.blackbox_window_s, 10.0);
}
