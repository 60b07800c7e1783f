//! The real-time stack as a user runs it: three processes over iceoryx2, launched by `wmr-stack`.
//! Every test uses its own instance name, so they run in parallel without meeting. Timing bounds
//! are generous: this machine is a small VM whose host can stall a vCPU for tens of ms. The tests
//! of timing behaviour that fail while the host stole that much from the VM are run again, and
//! say so on standard error (`wmr_test_support::run_again_if_the_host_stole`).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use wmr_config::Scenario;
use wmr_test_support::{
    one_stack_at_a_time as one_stack, pid_of, run_again_if_the_host_stole, run_ok, stack_run,
    stack_says, start_program, start_stack, summary, wmr_stack,
};

fn instance(test: &str) -> String {
    wmr_test_support::instance_name("t", test)
}

/// Waits until `stack` has recorded `rows` trajectory rows in `dir` (the logger flushes every
/// 200 ms), failing after 30 s or when it exits first: readiness and progress by what the run
/// wrote, never by a fixed sleep.
fn wait_for_rows(dir: &Path, rows: usize, stack: &mut std::process::Child) {
    let start = Instant::now();
    loop {
        let written = std::fs::read_to_string(dir.join("trajectory.csv"))
            .map(|text| text.lines().count().saturating_sub(1))
            .unwrap_or(0);
        if written >= rows {
            return;
        }
        assert!(
            stack.try_wait().unwrap().is_none(),
            "the stack exited after {written} rows"
        );
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "{written} of {rows} rows after 30 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Shared-memory files of an instance still in /dev/shm.
fn shm_files(instance: &str) -> Vec<String> {
    let prefix = format!("wmr_{instance}_");
    std::fs::read_dir("/dev/shm")
        .map(|entries| {
            entries
                .filter_map(Result::ok)
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|name| name.starts_with(&prefix))
                .collect()
        })
        .unwrap_or_default()
}

fn trajectory_rows(dir: &Path) -> Vec<wmr_shared_types_row::Row> {
    let mut reader = csv::Reader::from_path(dir.join("trajectory.csv")).expect("trajectory.csv");
    let header: Vec<String> = reader
        .headers()
        .unwrap()
        .iter()
        .map(str::to_owned)
        .collect();
    assert_eq!(
        header.join(","),
        "t,x,y,phi,v,w,x_d,y_d,phi_d,v_c,w_c,e_x,e_y,e_phi,s1,s2,gamma1,gamma2,u_r,u_l"
    );
    reader
        .records()
        .map(|r| {
            let r = r.expect("row parses");
            r.iter()
                .map(|x| x.parse::<f64>().expect("number"))
                .collect()
        })
        .collect()
}

mod wmr_shared_types_row {
    /// One parsed CSV row.
    pub type Row = Vec<f64>;
}

fn assert_lockstep_equals_sim(scenario: &str, test: &str) {
    let scenario_config = Scenario::builtin(scenario).unwrap();
    assert_lockstep_equals_sim_of(&["--scenario", scenario], &scenario_config, test);
}

/// [`assert_lockstep_equals_sim`] of the scenario `scenario_args` select (`scenario_config`).
fn assert_lockstep_equals_sim_of(scenario_args: &[&str], scenario_config: &Scenario, test: &str) {
    let scenario = &scenario_config.name;
    let _one = one_stack();
    let dir = tempfile::tempdir().unwrap();
    let name = instance(test);
    let mut args = scenario_args.to_vec();
    args.extend(["--mode", "lockstep", "--duration", "10"]);
    run_ok(&mut stack_run(&name, dir.path(), &args));
    let sim_dir = tempfile::tempdir().unwrap();
    let run = wmr_sim::simulate(scenario_config, 10.0).unwrap();
    wmr_sim::write_run(&run, sim_dir.path()).unwrap();
    let stack_csv = std::fs::read(dir.path().join("trajectory.csv")).unwrap();
    let sim_csv = std::fs::read(sim_dir.path().join("trajectory.csv")).unwrap();
    assert_eq!(trajectory_rows(dir.path()).len(), 10_000);
    assert!(
        stack_csv == sim_csv,
        "{scenario}: the lockstep stack and wmr-sim differ"
    );
    let s = summary(dir.path());
    assert_eq!(s["mode"], "lockstep");
    for topic in ["sensor", "command", "telemetry"] {
        assert_eq!(s["samples"][topic]["lost"], 0, "{topic}: {s}");
        assert_eq!(s["samples"][topic]["published"], 10_000, "{topic}: {s}");
    }
    assert!(shm_files(&name).is_empty(), "{:?}", shm_files(&name));
    // A reference from a file is in the recording whole: the replay below loads it from there
    // (the run directory's copy removed), and the planned path is a line in `world`.
    let copy = dir.path().join("reference.csv");
    if copy.exists() {
        let recorded = wmr_rundir::mcap_log::McapRun::read(&dir.path().join("run.mcap")).unwrap();
        assert_eq!(
            recorded.reference_text.as_deref(),
            Some(std::fs::read_to_string(&copy).unwrap().as_str())
        );
        assert_eq!(
            recorded.count(wmr_rundir::mcap_log::topics::REFERENCE_PATH),
            1,
            "{:?}",
            recorded.channels
        );
        std::fs::remove_file(&copy).unwrap();
    }
    // Replayed, the recorded inputs give every recorded command again, and those are wmr-sim's.
    let replayed = assert_replays_bit_for_bit(dir.path());
    assert_eq!(replayed.len(), 10_000);
    for (row, voltage) in run.rows.iter().zip(&replayed) {
        assert_eq!(
            [row.u_r, row.u_l].map(f64::to_bits),
            voltage.map(f64::to_bits)
        );
    }
}

/// Replays the run in `dir` (`wmr-replay`'s library): every record compared, no divergence;
/// returns the replayed voltages.
fn assert_replays_bit_for_bit(dir: &Path) -> Vec<[f64; 2]> {
    let recorded = wmr_replay::Recorded::open(dir).unwrap();
    let mut voltages = Vec::new();
    let report = wmr_replay::replay(&recorded, &recorded.scenario, true, |_, replayed| {
        voltages.push(replayed.voltage_v);
    })
    .unwrap();
    assert_eq!(report.divergence, None, "{report:?}");
    assert_eq!(report.compared as usize, voltages.len());
    assert!(report.compared > 0);
    voltages
}

/// Issue 27: the safety envelope is applied alike in the plant process and in `wmr-sim`, so a
/// lockstep run that leaves it (gains that diverge: `c = 0`, `beta = 0`) is still byte-identical
/// to the simulator, through the stop and the controller's hold after it.
#[test]
fn lockstep_run_through_an_envelope_stop_is_bit_identical_to_wmr_sim() {
    let _one = one_stack();
    let dir = tempfile::tempdir().unwrap();
    let name = instance("lock-envelope");
    let mut diverging = Scenario::builtin("paper").unwrap();
    diverging.controller.c = [0.0, 0.0];
    diverging.controller.beta = [0.0, 0.0];
    let config = dir.path().join("diverging.toml");
    std::fs::write(&config, diverging.to_toml_string().unwrap()).unwrap();
    let out = dir.path().join("run");
    let output = wmr_stack(&[
        "run",
        "--mode",
        "lockstep",
        "--duration",
        "3",
        "--instance",
        &name,
    ])
    .arg("--config")
    .arg(&config)
    .arg("--out")
    .arg(&out)
    .output()
    .unwrap();
    assert!(
        !output.status.success(),
        "a run stopped by the envelope fails"
    );
    let s = summary(&out);
    assert_eq!(s["tracking"], "lost", "{s}");
    assert_eq!(
        s["envelope_stops"][0]["limit"], "max_wheel_speed_rad_s",
        "{s}"
    );
    let sim = wmr_sim::simulate(&Scenario::from_file(&config).unwrap(), 3.0).unwrap();
    assert_eq!(sim.summary.envelope_stops.len(), 1, "{:?}", sim.summary);
    assert_eq!(
        s["envelope_stops"][0]["plant_time_s"].as_f64().unwrap(),
        sim.summary.envelope_stops[0].plant_time_s
    );
    let sim_dir = tempfile::tempdir().unwrap();
    wmr_sim::write_run(&sim, sim_dir.path()).unwrap();
    let stack_csv = std::fs::read(out.join("trajectory.csv")).unwrap();
    let sim_csv = std::fs::read(sim_dir.path().join("trajectory.csv")).unwrap();
    assert!(
        stack_csv == sim_csv,
        "the lockstep stack and wmr-sim differ"
    );
}

#[test]
fn lockstep_run_is_bit_identical_to_wmr_sim_on_nodist() {
    assert_lockstep_equals_sim("nodist", "lock-nodist");
}

#[test]
fn lockstep_run_is_bit_identical_to_wmr_sim_on_paper() {
    assert_lockstep_equals_sim("paper", "lock-paper");
}

/// Issue 30: a trajectory from a file (`[reference] kind = "trajectory"`), the same in the
/// stack's processes (which load the run directory's scenario) and in `wmr-sim`, and replayed.
#[test]
fn lockstep_run_is_bit_identical_to_wmr_sim_on_a_trajectory_file() {
    let config =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/examples/figure-eight.toml");
    let scenario = Scenario::from_file(&config).unwrap();
    let config = config.display().to_string();
    assert_lockstep_equals_sim_of(&["--config", &config], &scenario, "lock-fig8");
}

/// Issue 30: a path of waypoints (`[reference] kind = "path"`), planned by every process from the
/// run directory's copy, the same in the stack and in `wmr-sim` (which the missions tests show
/// tracked), and replayed.
#[test]
fn lockstep_run_is_bit_identical_to_wmr_sim_on_a_path_of_waypoints() {
    let config =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/examples/warehouse-path.toml");
    let scenario = Scenario::from_file(&config).unwrap();
    let config = config.display().to_string();
    assert_lockstep_equals_sim_of(&["--config", &config], &scenario, "lock-path");
}

/// Issue 30: a path the driver cannot follow is refused before motion (the offline closed loop),
/// saying where and by how much, with nothing started and no run directory made; the owner's
/// `accept_infeasible = true` drives it anyway, with a warning, and the run directory records
/// the check.
#[test]
fn a_path_the_driver_cannot_follow_is_refused_before_motion() {
    let _one = one_stack();
    let dir = tempfile::tempdir().unwrap();
    let example =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/examples/warehouse-path.toml");
    let waypoints =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/paths/warehouse-waypoints.csv");
    // 0.25 m/s of the paper's robot needs about 41 V: a 24 V driver cannot.
    let text = std::fs::read_to_string(&example).unwrap().replace(
        "../paths/warehouse-waypoints.csv",
        &waypoints.display().to_string(),
    ) + "\n[actuator]\nvoltage_limit_v = 24.0\n";
    let config = dir.path().join("w24.toml");
    std::fs::write(&config, &text).unwrap();
    let config = config.display().to_string();
    let out = dir.path().join("run");
    let name = instance("infeasible");
    let args = [
        "--config",
        config.as_str(),
        "--mode",
        "lockstep",
        "--duration",
        "1",
    ];
    let output = stack_run(&name, &out, &args).output().unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    for part in [
        "refused before motion",
        "V on the",
        "over the 24.00 V",
        "at t =",
        "accept_infeasible = true drives it anyway",
    ] {
        assert!(stderr.contains(part), "`{stderr}` should contain `{part}`");
    }
    assert!(!out.exists(), "nothing is made for a refused run");
    assert!(shm_files(&name).is_empty(), "{:?}", shm_files(&name));
    // The owner accepts it anyway: it runs, warned, and the check is recorded.
    std::fs::write(
        dir.path().join("w24.toml"),
        text.replace(
            "accel_ramp_s = 0.5",
            "accel_ramp_s = 0.5\naccept_infeasible = true",
        ),
    )
    .unwrap();
    let output = run_ok(&mut stack_run(&name, &out, &args));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("accept_infeasible = true asks") && stderr.contains("V on the"),
        "{stderr}"
    );
    let recorded: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("feasibility.json")).unwrap()).unwrap();
    assert_eq!(recorded["accepted_anyway"], true, "{recorded}");
    assert_eq!(recorded["refusal"]["reason"], "voltage", "{recorded}");
    assert_eq!(recorded["voltage_limit_v"], 24.0, "{recorded}");
}

/// The run directory holds the trajectory it followed, and its `scenario.toml` (what every child
/// and every restart loads) names that copy, never the original file (which may be edited
/// while the robot drives).
#[test]
fn a_trajectory_runs_from_the_run_directorys_copy() {
    let _one = one_stack();
    let dir = tempfile::tempdir().unwrap();
    let original = dir.path().join("line.csv");
    let text = "t,x,y\n0,0,0\n1,0.1,0\n2,0.2,0\n";
    std::fs::write(&original, text).unwrap();
    let config = dir.path().join("line.toml");
    std::fs::write(
        &config,
        "name = \"line\"\n[reference]\nkind = \"trajectory\"\nfile = \"line.csv\"\n",
    )
    .unwrap();
    let out = dir.path().join("run");
    let config = config.display().to_string();
    run_ok(&mut stack_run(
        &instance("lock-copy"),
        &out,
        &["--config", &config, "--mode", "lockstep", "--duration", "1"],
    ));
    assert_eq!(
        std::fs::read_to_string(out.join("reference.csv")).unwrap(),
        text
    );
    let recorded = std::fs::read_to_string(out.join("scenario.toml")).unwrap();
    assert!(recorded.contains("file = \"reference.csv\""), "{recorded}");
    let ran = Scenario::from_file(&out.join("scenario.toml")).unwrap();
    assert_eq!(
        ran.reference.file.as_deref().map(Path::new),
        Some(out.join("reference.csv").canonicalize().unwrap().as_path())
    );
}

#[test]
fn a_realtime_runs_mcap_holds_every_logged_record_with_its_schema_and_the_scenario() {
    use wmr_rundir::mcap_log::{McapRun, topics};
    let _one = one_stack();
    let dir = tempfile::tempdir().unwrap();
    let name = instance("mcap");
    run_ok(&mut stack_run(
        &name,
        dir.path(),
        &["--scenario", "nodist", "--duration", "10"],
    ));
    let s = summary(dir.path());
    let run = McapRun::read(&dir.path().join("run.mcap")).unwrap();
    assert!(run.finished, "the logger finished the file");
    // `/reference/path` has a message only with a reference from a file (the lockstep trajectory
    // and path tests check it); this run follows the paper's formula.
    assert_eq!(run.count(topics::REFERENCE_PATH), 0);
    for topic in topics::ALL
        .into_iter()
        .filter(|t| *t != topics::REFERENCE_PATH)
    {
        let channel = run
            .channels
            .get(topic)
            .unwrap_or_else(|| panic!("no {topic} in {:?}", run.channels));
        assert!(
            !channel.schema_name.is_empty() && !channel.schema_encoding.is_empty(),
            "{topic}: {channel:?}"
        );
        assert!(channel.log_times_monotonic, "{topic}: log times go back");
    }
    // Message counts equal what the logger counted as logged.
    for (topic, logged) in [
        (topics::SENSOR, "sensor"),
        (topics::COMMAND, "command"),
        (topics::TELEMETRY, "telemetry"),
        (topics::EVENTS, "events"),
        (topics::HISTOGRAMS, "histograms"),
    ] {
        assert_eq!(
            run.count(topic),
            s["samples"][logged]["logged"].as_u64().unwrap(),
            "{topic}: {}",
            s["samples"][logged]
        );
    }
    assert_eq!(run.count(topics::LOG), run.count(topics::EVENTS));
    let scenario = std::fs::read_to_string(dir.path().join("scenario.toml")).unwrap();
    assert_eq!(run.metadata["scenario_toml"], scenario);
    assert_eq!(run.metadata["mode"], "realtime");
    assert!(run.metadata["program_version"].starts_with("wmr-rt "));
    // The records decode as the shared-memory types, in tick order.
    let sensor = run.sensor().unwrap();
    assert!(sensor.windows(2).all(|w| w[1].1.tick > w[0].1.tick));
    let telemetry = run.telemetry().unwrap();
    assert_eq!(telemetry.len() as u64, run.count(topics::TELEMETRY));
    assert!(
        telemetry
            .iter()
            .all(|(_, t)| t.header.layout_version == wmr_shared_types::LAYOUT_VERSION)
    );
    // Replayed through the controller library: every command and state bit for bit.
    let replayed = assert_replays_bit_for_bit(dir.path());
    assert_eq!(replayed.len() as u64, run.count(topics::TELEMETRY));
    // The report from the recording alone draws the same figures as from the run's other files.
    let alone = tempfile::tempdir().unwrap();
    std::fs::copy(dir.path().join("run.mcap"), alone.path().join("run.mcap")).unwrap();
    let from_files = wmr_report::render(dir.path(), None).unwrap();
    let from_mcap = wmr_report::render(alone.path(), None).unwrap();
    assert_eq!(from_files.figures, from_mcap.figures);
    assert!(
        from_mcap
            .figures
            .iter()
            .any(|f| f == "latency_percentiles.png")
    );
    for figure in from_mcap.figures.iter().filter(|f| f.ends_with(".png")) {
        let read = |d: &Path| std::fs::read(d.join("figures").join(figure)).unwrap();
        assert!(read(dir.path()) == read(alone.path()), "{figure} differs");
    }
}

#[test]
fn realtime_run_tracks_logs_everything_and_cleans_up() {
    let _one = one_stack();
    run_again_if_the_host_stole(|| {
        let dir = tempfile::tempdir().unwrap();
        let name = instance("rt");
        let output = run_ok(&mut stack_run(
            &name,
            dir.path(),
            &["--scenario", "nodist", "--duration", "3", "--report"],
        ));
        let stdout = String::from_utf8_lossy(&output.stdout);
        assert!(
            stdout.contains("realtime run of scenario nodist"),
            "{stdout}"
        );
        assert!(stdout.contains("report.md"), "{stdout}");
        assert!(stdout.contains("plant.wakeup_latency"), "{stdout}");

        let s = summary(dir.path());
        assert_eq!(s["mode"], "realtime");
        // Nothing lost in the logger.
        for topic in ["sensor", "command", "telemetry", "events", "canary"] {
            let c = &s["samples"][topic];
            assert_eq!(c["lost"], 0, "{topic}: {c}");
            assert_eq!(c["logged"], c["published"], "{topic}: {c}");
        }
        // Every sample was published (no failed loan or send: `PublishFailed` would count it).
        assert_eq!(s["publish_failures"], serde_json::json!({}), "{s}");
        // The loops allocate nothing of their own: what is counted is iceoryx2 0.10's one allocation
        // per loaned sample (tests/iceoryx2_allocation.rs), one sample per plant cycle and two per
        // controller step, plus the rare events.
        let allocations = &s["allocations_per_cycle"];
        let (plant, controller) = (
            allocations["plant"].as_f64().unwrap(),
            allocations["controller"].as_f64().unwrap(),
        );
        assert!((0.9..=1.2).contains(&plant), "plant: {allocations}");
        assert!(
            (1.9..=2.2).contains(&controller),
            "controller: {allocations}"
        );
        // Physics follows the clock: every tick is either published or counted as missed.
        let published = s["samples"]["sensor"]["published"].as_u64().unwrap();
        assert_eq!(published + s["missed_ticks"].as_u64().unwrap(), 3000, "{s}");
        // The controller answers most ticks (host stalls and the other tests' real-time threads on
        // these 2 vCPUs can make it skip samples: the bound is generous on purpose).
        let steps = s["steps"].as_u64().unwrap();
        assert!(steps >= 1500, "steps {steps}: {s}");
        // About one value per tick in every histogram (at most one per tick, plus the values the
        // coordinated-omission view adds for stalls).
        // The canaries' histogram has one value per CPU per millisecond.
        let canaries = s["canary"]["cpus"].as_object().map_or(0, |c| c.len()) as u64;
        assert!(canaries >= 1, "no canary ran: {s}");
        for (name, h) in s["histograms"].as_object().unwrap() {
            let count = h["count"].as_u64().unwrap();
            if name == "plant.bus_time" {
                assert_eq!(count, 0, "the emulator drive has no bus: {s}");
                continue;
            }
            let per_tick = if name.starts_with("canary.") {
                canaries
            } else {
                1
            };
            assert!(
                (1500 * per_tick..=3300 * per_tick).contains(&count),
                "{name}: {count} values for 3000 ticks: {s}"
            );
            assert!(h["p50_ns"].as_u64().unwrap() <= h["max_ns"].as_u64().unwrap());
        }
        // It tracks: the pose error shrinks from its initial 0.5 m.
        let rows = trajectory_rows(dir.path());
        assert_eq!(rows.len() as u64, steps);
        let error = |r: &Vec<f64>| r[11].hypot(r[12]);
        // The first step comes on one of the first samples: a host stall of the controller's vCPU
        // at start (this VM's reach tens of ms) makes it take a later one (the newest wins).
        assert!(rows[0][0] < 0.05, "first step at t = {}", rows[0][0]);
        assert!((error(&rows[0]) - 0.5).abs() < 0.05, "{}", error(&rows[0]));
        assert!(
            error(rows.last().unwrap()) < 0.2,
            "final error {}",
            error(rows.last().unwrap())
        );
        // The files are complete and parse.
        let events = std::fs::read_to_string(dir.path().join("events.jsonl")).unwrap();
        let kinds: Vec<String> = events
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["kind"].to_string())
            .collect();
        assert_eq!(
            kinds
                .iter()
                .filter(|k| k.contains("ProcessStarted"))
                .count(),
            2
        );
        assert_eq!(
            kinds
                .iter()
                .filter(|k| k.contains("ProcessStopping"))
                .count(),
            2
        );
        let hlog = std::fs::read(dir.path().join("histograms.hlog")).unwrap();
        let intervals: Vec<_> =
            hdrhistogram::serialization::interval_log::IntervalLogIterator::new(&hlog)
                .filter_map(|entry| match entry {
                    Ok(hdrhistogram::serialization::interval_log::LogEntry::Interval(i)) => Some(i),
                    _ => None,
                })
                .collect();
        assert!(intervals.len() >= 3 * 10, "{} intervals", intervals.len());
        assert!(
            intervals
                .iter()
                .any(|i| i.tag().map(|t| t.as_str()) == Some("controller.ipc_hop"))
        );
        for process in ["plant", "controller", "logger"] {
            let rt: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(dir.path().join(format!("rt-{process}.json"))).unwrap(),
            )
            .unwrap();
            assert!(rt["policy"].is_string(), "{process}: {rt}");
            assert_eq!(s["rt"][process], rt);
        }
        assert!(
            shm_files(&name).is_empty(),
            "left behind: {:?}",
            shm_files(&name)
        );
        // The report: tracking and latency figures, valid images of their size, and the run's
        // configuration and machine recorded at its start.
        let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
        assert!(md.contains("real-time stack run"), "{md}");
        assert!(md.contains("| `controller.wakeup_latency` |"), "{md}");
        assert!(!md.contains("did not record its machine"), "{md}");
        assert!(md.contains("name = \"nodist\""), "{md}");
        wmr_report::figures::verify_figures(
            &dir.path().join("figures"),
            &[
                ("path", 1),
                ("sliding_gamma", 2),
                ("latency_percentiles", 1),
                ("ipc_percentiles", 1),
                ("latency_histogram", 1),
                ("wakeup_over_time", 1),
            ],
        )
        .unwrap();
        let ran = Scenario::from_file(&dir.path().join("scenario.toml")).unwrap();
        assert_eq!(ran.name, "nodist");
        assert_eq!(ran.timing.duration_s, 3.0);
    });
}

#[test]
fn sigint_stops_the_stack_cleanly_with_files_flushed() {
    let _one = one_stack();
    let dir = tempfile::tempdir().unwrap();
    let name = instance("sigint");
    // A run with an end (a run with none writes no trajectory.csv), stopped long before it.
    let mut child = stack_run(
        &name,
        dir.path(),
        &["--scenario", "paper", "--duration", "600"],
    )
    .stdout(Stdio::piped())
    .spawn()
    .unwrap();
    wait_for_rows(dir.path(), 600, &mut child);
    // SAFETY: signalling our own child.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "wmr-stack did not stop"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "{status}");
    let s = summary(dir.path());
    let steps = s["steps"].as_u64().unwrap();
    assert!(steps > 500, "steps {steps}");
    assert_eq!(trajectory_rows(dir.path()).len() as u64, steps);
    assert_eq!(s["samples"]["telemetry"]["lost"], 0, "{s}");
    assert!(
        shm_files(&name).is_empty(),
        "left behind: {:?}",
        shm_files(&name)
    );
}

#[test]
fn two_instances_run_at_once_without_interfering() {
    let _one = one_stack();
    run_again_if_the_host_stole(|| {
        let dirs = [tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap()];
        let names = [instance("twin-a"), instance("twin-b")];
        let children: Vec<_> = dirs
            .iter()
            .zip(&names)
            .zip(["nodist", "sin"])
            .map(|((dir, name), scenario)| {
                start_stack(
                    name,
                    dir.path(),
                    &["--scenario", scenario, "--duration", "2"],
                )
            })
            .collect();
        for mut child in children {
            assert!(child.wait().unwrap().success());
        }
        for ((dir, name), scenario) in dirs.iter().zip(&names).zip(["nodist", "sin"]) {
            let s = summary(dir.path());
            assert_eq!(s["scenario"], scenario);
            assert_eq!(s["instance"], name.as_str());
            let published = s["samples"]["sensor"]["published"].as_u64().unwrap();
            assert_eq!(published + s["missed_ticks"].as_u64().unwrap(), 2000, "{s}");
            assert_eq!(s["samples"]["sensor"]["lost"], 0, "{s}");
            assert!(shm_files(name).is_empty());
        }
    });
}

#[test]
fn pingpong_measures_the_raw_iceoryx2_hop() {
    let _one = one_stack();
    let dir = tempfile::tempdir().unwrap();
    for wakeup in ["busy", "event"] {
        let json = dir.path().join(format!("{wakeup}.json"));
        let name = instance(&format!("pp-{wakeup}"));
        let output = Command::new(env!("CARGO_BIN_EXE_wmr-stack"))
            .args([
                "pingpong",
                "--samples",
                "300",
                "--wakeup",
                wakeup,
                "--instance",
                &name,
                "--json",
                json.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        let result: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(result["one_way"]["count"], 300);
        let p50 = result["one_way"]["p50_ns"].as_u64().unwrap();
        assert!(p50 > 0 && p50 < 50_000_000, "{result}");
        assert!(shm_files(&name).is_empty(), "{:?}", shm_files(&name));
    }
}

#[test]
fn stalled_controller_makes_the_plant_safe_stop_then_rearm() {
    let _one = one_stack();
    run_again_if_the_host_stole(|| {
        let dir = tempfile::tempdir().unwrap();
        let name = instance("stall");
        let mut child = start_stack(
            &name,
            dir.path(),
            &["--scenario", "nodist", "--duration", "4"],
        );
        wait_for_rows(dir.path(), 500, &mut child);
        stop_for(
            pid_of("wmr-controller", &name).expect("the controller runs"),
            Duration::from_millis(200),
        );
        assert!(child.wait().unwrap().success());
        let events = std::fs::read_to_string(dir.path().join("events.jsonl")).unwrap();
        let events: Vec<serde_json::Value> = events
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let entered: Vec<_> = events
            .iter()
            .filter(|e| e["kind"] == "SafeStopEntered")
            .collect();
        let cleared: Vec<_> = events
            .iter()
            .filter(|e| e["kind"] == "SafeStopCleared")
            .collect();
        assert!(!entered.is_empty(), "no safe stop: {events:?}");
        assert!(!cleared.is_empty(), "no re-arm after SIGCONT: {events:?}");
        // Safe stop within command_timeout + grace + 2 ticks of the plant's clock (20 + 20 + 2 ms),
        // plus the longest stall of the plant's own loop measured in this run (a host stall of its
        // vCPU adds its length to the plant's tick count; this VM's reach tens of ms).
        let ns = entered[0]["since_last_command_ns"].as_u64().unwrap();
        let longest_period_ns = summary(dir.path())["histograms"]["plant.period"]["max_ns"]
            .as_u64()
            .unwrap();
        let stall_ns = longest_period_ns.saturating_sub(1_000_000);
        assert!(
            (40_000_000..=42_000_000 + stall_ns).contains(&ns),
            "{ns} ns from last command to safe stop (longest plant period {longest_period_ns} ns)"
        );
        assert!(cleared[0]["tick"].as_u64() > entered[0]["tick"].as_u64());
        assert_eq!(entered[0]["source"], "plant");
    });
}

/// Stops process `pid` of this test's own stack (SIGSTOP) for `how_long`, then lets it go on.
fn stop_for(pid: libc::pid_t, how_long: Duration) {
    // SAFETY: signalling a process of this test's own stack.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(how_long);
    // SAFETY: as above.
    unsafe { libc::kill(pid, libc::SIGCONT) };
}

/// Waits until the run's histograms cover `seconds` of plant time (the plant's progress, for a
/// black-box run, which writes no rows).
fn wait_for_plant_seconds(dir: &Path, seconds: usize, stack: &mut std::process::Child) {
    let start = Instant::now();
    loop {
        let intervals = std::fs::read(dir.join("histograms.hlog"))
            .map(|bytes| wmr_rundir::hlog::read_intervals(&bytes))
            .unwrap_or_default();
        if intervals.iter().filter(|i| i.tag == "plant.period").count() >= seconds {
            return;
        }
        assert!(
            stack.try_wait().unwrap().is_none(),
            "the stack exited early"
        );
        assert!(start.elapsed() < Duration::from_secs(30), "no progress");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_black_box_run_dumps_the_seconds_before_a_fault_and_keeps_no_continuous_log() {
    run_again_if_the_host_stole(|| {
        use wmr_rundir::mcap_log::{McapRun, topics};
        let _one = one_stack();
        let dir = tempfile::tempdir().unwrap();
        let name = instance("blackbox");
        let mut scenario = Scenario::builtin("nodist").unwrap();
        scenario.logger.mode = wmr_config::LoggerMode::Blackbox;
        scenario.logger.blackbox_window_s = 2.0;
        scenario.logger.blackbox_after_s = 0.5;
        let config = dir.path().join("blackbox.toml");
        std::fs::write(&config, scenario.to_toml_string().unwrap()).unwrap();
        let run_dir = dir.path().join("run");
        let mut child = start_stack(
            &name,
            &run_dir,
            &["--config", config.to_str().unwrap(), "--duration", "6"],
        );
        // The operator's request: the black box writes the seconds before it.
        wait_for_plant_seconds(&run_dir, 2, &mut child);
        let dump = Command::new(env!("CARGO_BIN_EXE_wmr-stack"))
            .args(["dump", "--instance", &name])
            .output()
            .unwrap();
        assert!(
            dump.status.success(),
            "{}",
            String::from_utf8_lossy(&dump.stderr)
        );
        assert!(String::from_utf8_lossy(&dump.stdout).contains("is writing its black box"));
        wait_for_plant_seconds(&run_dir, 3, &mut child);
        // The fault: the controller stopped for 200 ms makes the plant safe-stop.
        stop_for(
            pid_of("wmr-controller", &name).expect("the controller runs"),
            Duration::from_millis(200),
        );
        assert!(child.wait().unwrap().success());
        let s = summary(&run_dir);
        assert_eq!(s["logger_mode"], "blackbox");
        let dumps = s["blackbox_dumps"].as_array().unwrap();
        // The SIGSTOP's safe stop, after three seconds of histograms (tick 2500 at least, less what
        // a host stall skipped); a host stall may have made an earlier one, with a dump of its own.
        let dump = dumps
            .iter()
            .find(|d| d["trigger"] == "SafeStopEntered" && d["trigger_tick"].as_u64() >= Some(2500))
            .unwrap_or_else(|| panic!("no dump for the safe stop: {dumps:?}"));
        let (trigger, first, last) = (
            dump["trigger_tick"].as_u64().unwrap(),
            dump["first_tick"].as_u64().unwrap(),
            dump["last_tick"].as_u64().unwrap(),
        );
        // It covers the seconds before the fault (2 s, less the ticks a host stall skipped) and
        // the fault itself.
        assert!(first + 1500 <= trigger, "{dump}");
        assert!(last >= trigger, "{dump}");
        let requested = dumps
            .iter()
            .find(|d| d["trigger"] == "DumpRequested")
            .unwrap_or_else(|| panic!("no dump for the request: {dumps:?}"));
        let requested_at = requested["trigger_tick"].as_u64().unwrap();
        assert!(
            requested_at >= 2000 && requested_at < trigger,
            "{requested}"
        );
        assert!(
            requested["first_tick"].as_u64().unwrap() + 1500 <= requested_at,
            "{requested}"
        );
        let recording = McapRun::read(&run_dir.join(dump["file"].as_str().unwrap())).unwrap();
        assert_eq!(
            recording.count(topics::SENSOR),
            dump["sensor_samples"].as_u64().unwrap()
        );
        assert!(recording.count(topics::TELEMETRY) > 1000);
        assert_eq!(recording.metadata["blackbox_trigger"], "SafeStopEntered");
        let events: Vec<(u64, wmr_rundir::records::EventRecord)> =
            recording.decode(topics::EVENTS).unwrap();
        assert!(
            events
                .iter()
                .any(|(_, e)| e.detail.kind_name() == "SafeStopEntered")
        );
        // No continuous log: no rows, and run.mcap holds the events and histograms only.
        assert_eq!(trajectory_rows(&run_dir).len(), 0);
        let run = McapRun::read(&run_dir.join("run.mcap")).unwrap();
        assert_eq!(run.count(topics::SENSOR), 0);
        assert!(run.count(topics::EVENTS) > 0 && run.count(topics::HISTOGRAMS) > 0);
        // The dump replays: from its first record's state, every later command bit for bit.
        let dump_recording =
            wmr_replay::Recorded::open(&run_dir.join(dump["file"].as_str().unwrap())).unwrap();
        let report =
            wmr_replay::replay(&dump_recording, &dump_recording.scenario, true, |_, _| {}).unwrap();
        assert_eq!(report.divergence, None, "{report:?}");
        assert!(
            report.resumed_mid_run && report.compared > 1000,
            "{report:?}"
        );
        // The dump alone makes a report.
        let rendered = wmr_report::render(
            &run_dir.join(dump["file"].as_str().unwrap()),
            Some(dir.path()),
        )
        .unwrap();
        assert!(
            rendered.figures.iter().any(|f| f == "path.png"),
            "{:?}",
            rendered.figures
        );
    });
}

#[test]
fn check_validates_without_running() {
    let good =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/examples/paper-sensor.toml");
    let output = Command::new(env!("CARGO_BIN_EXE_wmr-stack"))
        .args(["check", "--config"])
        .arg(&good)
        .output()
        .unwrap();
    assert!(output.status.success());
    assert!(String::from_utf8_lossy(&output.stdout).contains("is valid"));
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "name = 'bad'\n[timing]\nperiod_s = 0.0\n").unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_wmr-stack"))
        .args(["check", "--config"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("timing.period_s") && stderr.contains('0'),
        "{stderr}"
    );
}

/// A 5 s run of `nodist` with the plant pinned to CPU 0 and the controller to CPU 1 (the
/// canaries run on both), in `dir`; returns the running stack.
fn start_pinned_stack(dir: &Path, name: &str) -> wmr_test_support::Running {
    let config = dir.join("pinned.toml");
    std::fs::write(
        &config,
        "name = \"pinned\"\n[timing]\nperiod_s = 0.001\nduration_s = 5.0\n\
         [plant]\ninitial_pose = [0.3, 0.4, 0.0]\n\
         [runtime.plant]\ncpu = 0\n[runtime.controller]\ncpu = 1\n",
    )
    .unwrap();
    let run_dir = dir.join("run");
    let mut child = start_stack(name, &run_dir, &["--config", config.to_str().unwrap()]);
    wait_for_rows(&run_dir, 500, &mut child);
    child
}

/// The controller's `DeadlineMiss` verdicts published between `from_ns` and `to_ns` (the
/// logger publishes each once the canary's record has come: within a few seconds).
fn controller_misses(run_dir: &Path, from_ns: u64, to_ns: u64) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run_dir.join("events.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|e| e["kind"] == "DeadlineMiss" && e["subject"] == "controller")
        .filter(|e| (from_ns..=to_ns).contains(&e["stamp_ns"].as_u64().unwrap()))
        .collect()
}

fn can_run_canaries() -> bool {
    // SAFETY: geteuid cannot fail.
    let root = unsafe { libc::geteuid() } == 0;
    // SAFETY: sysconf only returns a value.
    let cpus = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    assert!(root, "needs root (SCHED_FIFO loops and canaries)");
    cpus >= 2
}

#[test]
#[ignore = "needs root; run as root with `cargo test -- --ignored` (.ci/run does)"]
fn a_controller_stopped_by_sigstop_misses_by_its_own_doing() {
    run_again_if_the_host_stole(|| {
        if !can_run_canaries() {
            eprintln!("skipped: one CPU");
            return;
        }
        let _one = one_stack();
        let dir = tempfile::tempdir().unwrap();
        let name = instance("own");
        let mut child = start_pinned_stack(dir.path(), &name);
        let controller = pid_of("wmr-controller", &name).expect("the controller runs");
        let stopped_ns = wmr_runtime::monotonic_ns();
        stop_for(controller, Duration::from_millis(20));
        assert!(child.wait().unwrap().success());
        let run_dir = dir.path().join("run");
        // The stopped wait: 20 ms and more (a host stall on top only lengthens it), judged within
        // the give-up delay; the canary of the controller's CPU ran on time while it was stopped.
        // (A host stall of its own in the same seconds may add an `outside` miss: not asserted.)
        let stopped: Vec<_> = controller_misses(&run_dir, stopped_ns, stopped_ns + 3_000_000_000)
            .into_iter()
            .filter(|e| e["late_ns"].as_u64().unwrap() >= 15_000_000)
            .collect();
        assert!(
            stopped.iter().any(|m| m["cause"] == "own" && m["cpu"] == 1),
            "no own 20 ms miss on CPU 1 after SIGSTOP: {stopped:?}"
        );
        let s = summary(&run_dir);
        assert!(
            s["deadline_misses"]["controller"]["own"].as_u64().unwrap() >= 1,
            "{s}"
        );
        assert_eq!(s["samples"]["canary"]["lost"], 0, "{s}");
    });
}

#[test]
#[ignore = "needs root; run as root with `cargo test -- --ignored` (.ci/run does)"]
fn a_controller_whose_cpu_a_fifo_99_load_takes_misses_by_the_machines_doing() {
    run_again_if_the_host_stole(|| {
        if !can_run_canaries() {
            eprintln!("skipped: one CPU");
            return;
        }
        let _one = one_stack();
        let dir = tempfile::tempdir().unwrap();
        let name = instance("outside");
        let mut child = start_pinned_stack(dir.path(), &name);
        // A busy loop at the highest priority, pinned to the controller's CPU, for 20 ms: above the
        // canary (90) and the loops (80), as a host stall of that vCPU would be.
        let (from_ns, to_ns) = std::thread::spawn(|| {
            // SAFETY: a zeroed cpu_set_t with CPU 1 set; sched_setscheduler on this thread.
            unsafe {
                let mut set: libc::cpu_set_t = core::mem::zeroed();
                libc::CPU_SET(1, &mut set);
                assert_eq!(
                    libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set),
                    0
                );
                let param = libc::sched_param { sched_priority: 99 };
                assert_eq!(libc::sched_setscheduler(0, libc::SCHED_FIFO, &param), 0);
            }
            let from = wmr_runtime::monotonic_ns();
            while wmr_runtime::monotonic_ns() < from + 20_000_000 {
                std::hint::spin_loop();
            }
            (from, wmr_runtime::monotonic_ns())
        })
        .join()
        .unwrap();
        assert!(child.wait().unwrap().success());
        let run_dir = dir.path().join("run");
        // The verdicts on the misses of the load's 20 ms, published within the give-up delay.
        let misses = controller_misses(&run_dir, from_ns, to_ns + 3_000_000_000);
        let loaded: Vec<_> = misses
            .iter()
            .filter(|e| e["late_ns"].as_u64().unwrap() >= 10_000_000)
            .collect();
        assert!(
            loaded
                .iter()
                .any(|m| m["cause"] == "outside" && m["cpu"] == 1),
            "no outside miss on CPU 1 under the load: {misses:?}"
        );
        // None of them the stack's (the host may add unattributed ones: bursts the canary saw
        // only in part).
        let own: Vec<_> = misses.iter().filter(|e| e["cause"] == "own").collect();
        assert!(own.is_empty(), "own misses around the load: {own:?}");
        let s = summary(&run_dir);
        assert!(
            s["deadline_misses"]["controller"]["outside"]
                .as_u64()
                .unwrap()
                >= 1,
            "{s}"
        );
    });
}

/// Run-time parameters on a running stack (issue 16): refused changes leave the controller
/// untouched and say why; an accepted one takes effect on the answered tick (telemetry shows the
/// new values and law from that tick on), is recorded as events, survives a kill -9 of the
/// controller (warm restart), and the run replays bit for bit.
#[test]
fn set_changes_the_running_controller_from_the_answered_tick_and_replays_bit_for_bit() {
    use wmr_rundir::mcap_log::McapRun;
    use wmr_shared_types::controller_flags;
    let _one = one_stack();
    run_again_if_the_host_stole(|| {
        let dir = tempfile::tempdir().unwrap();
        let name = instance("set");
        let run_dir = dir.path().join("run");
        let mut child = start_stack(&name, &run_dir, &["--duration", "10"]);
        wait_for_plant_seconds(&run_dir, 2, &mut child);
        let (ok, out, err) = stack_says(&["get", "--instance", &name, "k_x", "law"]);
        assert!(ok, "{err}");
        assert_eq!(out, "law = \"asmc\"\nk_x = 1.0\n");
        // The keys as the scenario file spells them, too.
        let (ok, spelled, err) = stack_says(&[
            "get",
            "--instance",
            &name,
            "controller.k_x",
            "controller.law",
        ]);
        assert!(ok, "{err}");
        assert_eq!(spelled, out);
        // Refused, each naming what is wrong; nothing of a partly valid change is applied.
        for (assignments, says) in [
            (
                &["k_x=-1"][..],
                "controller.k_x = -1 is not allowed: expected a finite number > 0",
            ),
            (&["k_x=nan"][..], "controller.k_x = NaN is not allowed"),
            (&["speed=3"][..], "unknown key `speed`"),
            (&["k_x=fast"][..], "k_x = fast"),
            (&["law=pid"][..], "unknown variant `pid`"),
            (
                &["k_x=2", "alpha1=0"][..],
                "controller.alpha1 = 0 is not allowed",
            ),
        ] {
            let mut args = vec!["set", "--instance", &name];
            args.extend_from_slice(assignments);
            let (ok, _, err) = stack_says(&args);
            assert!(
                !ok && err.contains("refused the change") && err.contains(says),
                "{err}"
            );
        }
        let (_, out, _) = stack_says(&["get", "--instance", &name, "k_x"]);
        assert_eq!(
            out, "k_x = 1.0\n",
            "a refused change left the controller untouched"
        );
        // Accepted: a gain and the law on one tick.
        let (ok, out, err) = stack_says(&["set", "--instance", &name, "k_x=1.5", "law=smc"]);
        assert!(ok, "{err}");
        let tick: u64 = out
            .split("applied from tick ")
            .nth(1)
            .and_then(|rest| rest.split_whitespace().next())
            .and_then(|t| t.parse().ok())
            .unwrap_or_else(|| panic!("no tick in {out:?}"));
        assert!(
            out.contains("k_x: 1 -> 1.5") && out.contains("law: asmc -> smc"),
            "{out}"
        );
        // `wmr-stack status` shows it within about a second (the logger's status samples).
        let start = Instant::now();
        loop {
            let (ok, out, err) = stack_says(&["status", "--instance", &name, "--json"]);
            assert!(ok, "{err}");
            let status: serde_json::Value = serde_json::from_str(&out).unwrap();
            if status["parameters_generation"] == 1 {
                assert_eq!(status["law"], "smc", "{status}");
                assert_eq!(status["duration_s"], 10.0, "{status}");
                assert!(status["plant_time_s"].as_f64().unwrap() > 2.0, "{status}");
                assert!(status["lost"]["sensor"].is_u64(), "{status}");
                break;
            }
            assert!(
                start.elapsed() < Duration::from_secs(5),
                "status never showed the change"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        let (ok, line, _) = stack_says(&["status", "--instance", &name]);
        assert!(
            ok && line.starts_with("t ") && line.contains("smc"),
            "{line}"
        );
        // A warm restart of the controller keeps what was set.
        let controller = pid_of("wmr-controller", &name).expect("the controller runs");
        // SAFETY: killing a process of this test's own stack.
        unsafe { libc::kill(controller, libc::SIGKILL) };
        let start = Instant::now();
        loop {
            let (ok, out, err) = stack_says(&["get", "--instance", &name, "k_x", "law"]);
            let pid = pid_of("wmr-controller", &name);
            if ok && pid.is_some_and(|pid| pid != controller) {
                assert_eq!(out, "law = \"smc\"\nk_x = 1.5\n", "after the warm restart");
                break;
            }
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "no restarted controller: {pid:?} (killed {controller}): {out} {err}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        assert!(child.wait().unwrap().success());

        let events = std::fs::read_to_string(run_dir.join("events.jsonl")).unwrap();
        let changed: Vec<serde_json::Value> = events
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|e| e["kind"] == "ParameterChanged")
            .collect();
        assert_eq!(changed.len(), 2, "{changed:?}");
        assert!(
        changed
            .iter()
            .all(|e| e["tick"].as_u64() == Some(tick) && e["source"] == "controller-parameters")
    );
        assert!(
            changed
                .iter()
                .any(|e| e["key"] == "k_x" && e["old"] == 1.0 && e["new"] == 1.5)
        );
        assert!(
            changed
                .iter()
                .any(|e| e["key"] == "law" && e["laws"][1] == "smc")
        );
        // The telemetry: the old values before the tick, the new ones from it on; the law switched
        // there (smc's fixed gain from then on).
        let telemetry = McapRun::read(&run_dir.join("run.mcap"))
            .unwrap()
            .telemetry()
            .unwrap();
        let mut seen_switch = false;
        for (_, t) in &telemetry {
            let k_x = t.state.parameters.values[1];
            if t.tick < tick {
                assert_eq!(
                    (k_x, t.state.parameters.generation),
                    (1.0, 0),
                    "tick {}",
                    t.tick
                );
            } else {
                assert_eq!(
                    (k_x, t.state.parameters.generation),
                    (1.5, 1),
                    "tick {}",
                    t.tick
                );
                assert_eq!(t.input.parameters.generation, 1);
                if t.tick == tick {
                    assert_ne!(t.mode & controller_flags::LAW_SWITCHED, 0);
                    seen_switch = true;
                }
                if t.mode & controller_flags::SAFE_OUTPUT == 0 {
                    assert_eq!(t.gamma_hat, [5.0, 5.0], "smc's gain at tick {}", t.tick);
                }
            }
        }
        assert!(seen_switch, "no record of tick {tick}");
        assert_replays_bit_for_bit(&run_dir);
    });
}

/// The fallback law on the real stack: the paper's law on a model whose back-EMF constant is 3%
/// high diverges; with `fallback_law` the controller switches by itself at the voltage bound,
/// records `FallbackEngaged`, keeps the fallback law, and the run replays bit for bit.
#[test]
fn the_controller_falls_back_by_itself_records_it_and_replays() {
    let _one = one_stack();
    let dir = tempfile::tempdir().unwrap();
    let name = instance("fallback");
    let mut scenario = Scenario::builtin("paper").unwrap();
    let mut model = scenario.robot;
    model.k_e_v_s_rad *= 1.03;
    scenario.controller_model = Some(model);
    scenario.controller.fallback_law = Some(wmr_controller::DynamicLaw::AsmcRobust);
    scenario.controller.fallback_max_abs_voltage_v = Some(40.0);
    let config = dir.path().join("fallback.toml");
    std::fs::write(&config, scenario.to_toml_string().unwrap()).unwrap();
    let run_dir = dir.path().join("run");
    run_ok(&mut stack_run(
        &name,
        &run_dir,
        &[
            "--config",
            config.to_str().unwrap(),
            "--mode",
            "lockstep",
            "--duration",
            "3",
        ],
    ));
    let events = std::fs::read_to_string(run_dir.join("events.jsonl")).unwrap();
    let engaged: Vec<serde_json::Value> = events
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|e| e["kind"] == "FallbackEngaged")
        .collect();
    assert_eq!(engaged.len(), 1, "{events}");
    let e = &engaged[0];
    assert_eq!(
        (&e["source"], &e["from"], &e["bound"]),
        (&"controller".into(), &"asmc".into(), &"voltage".into()),
        "{e}"
    );
    assert!(e["value"].as_f64().unwrap() > 40.0, "{e}");
    assert_eq!(summary(&run_dir)["tracking"], "tracked");
    assert_replays_bit_for_bit(&run_dir);
}

/// The recorder handshake: a lockstep run is far shorter than a preempted logger's pause, and
/// its loops start only once the logger is connected to their publishers. With the logger
/// stopped (SIGSTOP) after it came up, the loops publish nothing; once it goes on, the run is
/// recorded whole.
#[test]
fn the_loops_start_only_once_the_logger_is_connected_to_their_publishers() {
    use iceoryx2::prelude::*;
    let name = instance("handshake");
    let _cleanup = wmr_test_support::InstanceCleanup::of_stack(&name);
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let args = [
        "--instance",
        &name,
        "--mode",
        "lockstep",
        "--duration",
        "0.3",
        "--run-dir",
        run_dir.to_str().unwrap(),
    ];
    let instance = wmr_runtime::Instance::new(&name).unwrap();
    let node = instance.node("test").unwrap();
    let qos = args_setup(&args).qos;
    let mut logger = start_program("wmr-logger", &args);
    let mut announced = wmr_runtime::recorder::recorder_announced(&node, &instance, qos).unwrap();
    let start = Instant::now();
    while !announced.seen() {
        assert!(logger.try_wait().unwrap().is_none(), "the logger exited");
        assert!(start.elapsed() < Duration::from_secs(30), "no announcement");
        std::thread::sleep(Duration::from_millis(5));
    }
    logger.signal(libc::SIGSTOP);
    let sensor = wmr_runtime::open_topic::<wmr_shared_types::SensorSample>(
        &node,
        &instance,
        wmr_runtime::Topic::Sensor,
        qos,
    )
    .unwrap();
    let samples = sensor
        .subscriber_builder()
        .buffer_size(512)
        .create()
        .unwrap();
    let mut controller = start_program("wmr-controller", &args);
    let mut plant = start_program("wmr-plant", &args);
    // Both loops are at their start: their publishers exist (the plant's sensor, the
    // controller's command publisher, which it creates last).
    let command = wmr_runtime::open_topic::<wmr_shared_types::ActuatorCommand>(
        &node,
        &instance,
        wmr_runtime::Topic::Command,
        qos,
    )
    .unwrap();
    let start = Instant::now();
    while sensor.dynamic_config().number_of_publishers() == 0
        || command.dynamic_config().number_of_publishers() == 0
    {
        assert!(start.elapsed() < Duration::from_secs(30), "no loop came up");
        std::thread::sleep(Duration::from_millis(5));
    }
    // The whole run takes about 0.1 s here; held for a second, it must not have begun.
    std::thread::sleep(Duration::from_secs(1));
    assert!(
        samples.receive().unwrap().is_none(),
        "the plant published before the logger was connected"
    );
    assert!(
        plant.try_wait().unwrap().is_none(),
        "the plant ran unrecorded"
    );
    logger.signal(libc::SIGCONT);
    for (name, process) in [
        ("plant", &mut plant),
        ("controller", &mut controller),
        ("logger", &mut logger),
    ] {
        let status = process.wait().unwrap();
        assert!(status.success(), "{name}: {status}");
    }
    let summary = summary(&run_dir);
    assert_eq!(summary["steps"], 300, "{summary:#}");
    assert_eq!(summary["tracked_steps"], 300, "{summary:#}");
    for topic in ["sensor", "command", "telemetry", "events"] {
        assert_eq!(summary["samples"][topic]["lost"], 0, "{topic}: {summary:#}");
    }
    assert_eq!(
        summary["samples"]["sensor"]["published"], 300,
        "{summary:#}"
    );
}

/// The setup the stack's processes resolve from `args` (their topics' quality of service).
fn args_setup(args: &[&str]) -> wmr_runtime::ProcessSetup {
    use clap::Parser;
    #[derive(Parser)]
    struct Args {
        #[command(flatten)]
        common: wmr_runtime::ProcessArgs,
    }
    let parsed = Args::parse_from(std::iter::once("test").chain(args.iter().copied()));
    parsed.common.resolve().unwrap()
}

/// A lockstep run never starts unrecorded: with no logger at all, the plant refuses once the
/// start-up timeout passed, and says why.
#[test]
fn a_lockstep_run_without_a_logger_is_refused_at_start() {
    let name = instance("nologger");
    let _cleanup = wmr_test_support::InstanceCleanup::of_stack(&name);
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("quick.toml");
    let mut quick = Scenario::builtin("paper").unwrap();
    quick.runtime.startup_timeout_s = 0.5;
    std::fs::write(&config, quick.to_toml_string().unwrap()).unwrap();
    let run_dir = dir.path().join("run");
    let args = [
        "--instance",
        &name,
        "--config",
        config.to_str().unwrap(),
        "--mode",
        "lockstep",
        "--duration",
        "0.1",
        "--run-dir",
        run_dir.to_str().unwrap(),
    ];
    let _controller = start_program("wmr-controller", &args);
    let output = wmr_test_support::program("wmr-plant", &args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("the recorder is not connected") && stderr.contains("no logger"),
        "{stderr}"
    );
}
