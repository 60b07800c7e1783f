//! Issue 4's "must be shown": every fault leads to its safe state, an event, and recovery, shown
//! on the real stack (three processes, iceoryx2, the supervisor) through `wmr-fault campaign`.
//!
//! The tests run one at a time (a lock): each starts a whole stack at SCHED_FIFO, and two of them
//! at once on a 2-vCPU machine would make each other's faults. Bounds are generous; the measured
//! figures are printed and written to each run's `verdicts.json`. A test that fails while the
//! hypervisor stole tens of ms from this VM is run again, and says so on standard error
//! (`wmr_test_support::run_again_if_the_host_stole`); one that fails on a quiet host fails.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use wmr_shared_types::controller_flags;
use wmr_test_support::{
    assert_succeeded, events, one_stack_at_a_time, run_again_if_the_host_stole, run_stack,
    start_stack, summary, wait_for_event, wmr_stack,
};

fn instance(test: &str) -> String {
    wmr_test_support::instance_name("f", test)
}

/// The events of `source` and `kind` among `events`.
fn of<'a>(
    events: &'a [serde_json::Value],
    source: &'a str,
    kind: &'a str,
) -> impl Iterator<Item = &'a serde_json::Value> + 'a {
    events
        .iter()
        .filter(move |e| e["source"] == source && e["kind"] == kind)
}

/// `(t_s, gamma1, |e|)` per trajectory row.
fn trajectory(dir: &Path) -> Vec<(f64, f64, f64)> {
    let mut reader = csv::Reader::from_path(dir.join("trajectory.csv")).expect("trajectory.csv");
    reader
        .deserialize::<std::collections::HashMap<String, f64>>()
        .map(|row| {
            let row = row.expect("row parses");
            (row["t"], row["gamma1"], row["e_x"].hypot(row["e_y"]))
        })
        .collect()
}

/// Runs a campaign of `faults` (TOML `[[fault]]` tables) over `duration_s`; returns the run
/// directory (kept in a temporary directory) and whether every verdict passed.
fn campaign(
    test: &str,
    duration_s: f64,
    scenario_toml: Option<&str>,
    faults: &str,
) -> (tempfile::TempDir, PathBuf, serde_json::Value) {
    let dir = tempfile::tempdir().unwrap();
    let mut text = format!("name = '{test}'\nduration_s = {duration_s}\n");
    if let Some(scenario) = scenario_toml {
        std::fs::write(dir.path().join("scenario.toml"), scenario).unwrap();
        text.push_str("config = 'scenario.toml'\n");
    }
    text.push_str(faults);
    let file = dir.path().join("campaign.toml");
    std::fs::write(&file, text).unwrap();
    let run_dir = dir.path().join("run");
    let output = Command::new(env!("CARGO_BIN_EXE_wmr-fault"))
        .args(["--instance", &instance(test), "--log", "warn", "campaign"])
        .arg(&file)
        .arg("--run-dir")
        .arg(&run_dir)
        .output()
        .expect("wmr-fault starts");
    let stdout = String::from_utf8_lossy(&output.stdout);
    println!("{stdout}\n{}", String::from_utf8_lossy(&output.stderr));
    let verdicts: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("verdicts.json")).expect("verdicts.json written"),
    )
    .expect("verdicts parse");
    assert_eq!(
        output.status.success(),
        verdicts["passed"] == true,
        "the exit code says what the verdicts say"
    );
    (dir, run_dir, verdicts)
}

fn assert_passed(verdicts: &serde_json::Value) {
    let failed: Vec<_> = verdicts["verdicts"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|v| v["pass"] != true)
        .collect();
    assert!(failed.is_empty(), "failed checks: {failed:#?}");
}

/// A campaign of faults on the embedded `paper` scenario (see [`campaign`]).
struct Case {
    /// The instance's and the campaign's name.
    name: &'static str,
    /// The run's length, s.
    duration_s: f64,
    /// `[[fault]]` tables.
    faults: &'static str,
}

impl Case {
    /// Runs the campaign (one stack at a time, again if the host stole), asserts that every
    /// verdict passed, then `check`s its run directory.
    fn passes(&self, check: impl Fn(&Path)) {
        let _one = one_stack_at_a_time();
        run_again_if_the_host_stole(|| {
            let (_keep, run, verdicts) = campaign(self.name, self.duration_s, None, self.faults);
            assert_passed(&verdicts);
            check(&run);
        });
    }
}

/// The campaign cases of the tests below: each a name (its instance, `f<pid>-<name>`), the run's
/// length and its faults (`[[fault]]` tables with their expectations, `config/campaigns/`'s
/// format), on the embedded `paper` scenario.
const STOP_CTL: Case = Case {
    name: "stop-ctl",
    duration_s: 4.0,
    faults: "[[fault]]\nat_s = 1.5\naction = 'stop'\nprocess = 'controller'\nfor_s = 0.05\n\
    [fault.expect]\nsafe_stop_plant_clock_max_ms = 100.0\nrestarts = 0\n\
    error_below_m = 0.1\nrecovered_within_s = 2.0\n",
};

const KILL_PLANT: Case = Case {
    name: "kill-plant",
    duration_s: 5.0,
    faults: "[[fault]]\nat_s = 1.5\naction = 'kill'\nprocess = 'plant'\n\
    [fault.expect]\nsensor_fault = true\nrestarts = 1\n\
    error_below_m = 0.1\nrecovered_within_s = 2.0\n",
};

const LOGGER: Case = Case {
    name: "logger",
    duration_s: 6.0,
    faults: "[[fault]]\nat_s = 1.5\naction = 'kill'\nprocess = 'logger'\n\
    [fault.expect]\nno_safe_stop = true\nrestarts = 1\n\
    [[fault]]\nat_s = 3.5\naction = 'stop'\nprocess = 'logger'\nfor_s = 0.5\n\
    [fault.expect]\nno_safe_stop = true\nrestarts = 0\n",
};

const PAIRS: Case = Case {
    name: "pairs",
    duration_s: 7.0,
    faults: "[[fault]]\nat_s = 1.5\naction = 'kill'\nprocess = 'logger'\n\
    [[fault]]\nat_s = 1.5\naction = 'kill'\nprocess = 'controller'\n\
    [fault.expect]\nrestarts = 1\n\
    [[fault]]\nat_s = 4.0\naction = 'kill'\nprocess = 'logger'\n\
    [[fault]]\nat_s = 4.0\naction = 'kill'\nprocess = 'plant'\n\
    [fault.expect]\nrestarts = 1\n",
};

const DELAY: Case = Case {
    name: "delay",
    duration_s: 4.0,
    faults: "[[fault]]\nat_s = 1.5\naction = 'delay'\nprocess = 'controller'\nticks = 100\nby_s = 0.0015\n\
    [fault.expect]\nmin_overruns = 50\nno_safe_stop = true\n",
};

const CORRUPT: Case = Case {
    name: "corrupt",
    duration_s: 4.0,
    faults: "[[fault]]\nat_s = 1.5\naction = 'corrupt'\nticks = 20\ncorruption = 'out-of-range'\n\
    [fault.expect]\nsafe_output_within_ticks = 1\nsensor_fault = true\nno_safe_stop = true\n",
};

/// 20 samples whose sequence number goes backwards, then 20 stamped 1 s in the future; the
/// values in them are right, so only the header check can catch them.
const GARBAGE: Case = Case {
    name: "garbage",
    duration_s: 5.0,
    faults: "[[fault]]\nat_s = 1.5\naction = 'corrupt'\nticks = 20\ncorruption = 'seq-backwards'\n\
    [fault.expect]\nsensor_fault = true\nno_safe_stop = true\n\
    [[fault]]\nat_s = 3.0\naction = 'corrupt'\nticks = 20\ncorruption = 'future-stamp'\n\
    [fault.expect]\nsensor_fault = true\nno_safe_stop = true\n",
};

/// 15 commands with a sequence number going backwards (shorter than the watchdog's 20 ms
/// timeout: nothing but the refusal), then 100 with absurd voltages (the plant holds, then
/// safe-stops, then re-arms on clean commands).
const GARBAGE_COMMANDS: Case = Case {
    name: "garbage-commands",
    duration_s: 5.0,
    faults: "[[fault]]\nat_s = 1.5\naction = 'corrupt'\nprocess = 'controller'\nticks = 15\n\
    corruption = 'seq-backwards'\n\
    [[fault]]\nat_s = 3.0\naction = 'corrupt'\nprocess = 'controller'\nticks = 100\n\
    corruption = 'out-of-range'\n",
};

/// Kills every process of `instance` (the launcher included) with SIGKILL.
fn kill_all(instance: &str) {
    let stack = ["wmr-stack", "wmr-plant", "wmr-controller", "wmr-logger"];
    for pid in wmr_test_support::pids_of(instance, &stack) {
        // SAFETY: kill(2) on a pid of this test's own stack, read from /proc.
        unsafe { libc::kill(pid, libc::SIGKILL) };
    }
}

#[test]
fn kill_controller_safe_stop_restart_and_warm_vs_cold_recovery() {
    let _one = one_stack_at_a_time();
    run_again_if_the_host_stole(|| {
        let fault = "[[fault]]\nat_s = 2.0\naction = 'kill'\nprocess = 'controller'\n\
                     [fault.expect]\nsafe_stop_plant_clock_max_ms = 100.0\nrestarts = 1\n\
                     error_below_m = 0.1\nrecovered_within_s = 3.0\n";
        // The same scenario twice: the embedded `paper`, and `paper` with cold restarts.
        let paper = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/paper.toml"),
        )
        .unwrap();
        assert!(!paper.contains("[runtime]"));
        let cold = format!("{paper}\n[runtime]\nwarm_restart = false\n");
        let mut gamma_after = Vec::new();
        for (kind, scenario) in [("warm", None), ("cold", Some(cold.as_str()))] {
            let (_keep, run, verdicts) =
                campaign(&format!("kill-ctl-{kind}"), 5.0, scenario, fault);
            assert_passed(&verdicts);
            let events = events(&run);
            // The plant's own measure: last good command to safe stop <= timeout + grace + 2 ticks
            // (plus slack for a host stall of the plant's vCPU).
            let safe_stop = of(&events, "plant", "SafeStopEntered")
                .next()
                .expect("safe stop");
            let ns = safe_stop["since_last_command_ns"].as_u64().unwrap();
            assert!(ns >= 40_000_000, "not before timeout + grace: {ns} ns");
            let restarted = of(&events, "supervisor", "ProcessRestarted")
                .next()
                .expect("restart event");
            assert_eq!(restarted["subject"], "controller");
            assert_eq!(restarted["warm"], kind == "warm");
            assert!(of(&events, "supervisor", "ProcessExited").any(|e| {
                e["subject"] == "controller" && e["signal"] == 9 && e["exit_code"].is_null()
            }));
            assert!(
                of(&events, "plant", "SafeStopCleared").next().is_some(),
                "re-armed"
            );
            // gamma_hat just before the kill and at the first step of the new controller.
            let rows = trajectory(&run);
            let kill_t = verdicts_fault_tick(&run) as f64 * 1e-3;
            let before = rows.iter().rev().find(|r| r.0 < kill_t).unwrap();
            // The outage is the longest gap after it (detection, back-off and start-up: hundreds of
            // ms); a host stall of the old controller before it died is a shorter one.
            let gap = rows
                .windows(2)
                .filter(|w| w[0].0 >= before.0)
                .max_by(|a, b| (a[1].0 - a[0].0).total_cmp(&(b[1].0 - b[0].0)))
                .expect("an outage in the trajectory");
            let after = gap[1];
            let peak_after = rows
                .iter()
                .filter(|r| r.0 >= after.0 && r.0 < after.0 + 2.0)
                .map(|r| r.2)
                .fold(0.0, f64::max);
            let at_end = rows.last().unwrap().2;
            println!(
                "{kind} restart: gamma1 {:.5} -> {:.5}; |e| {:.4} m before the kill, {:.4} m at the \
                 first new step, peak {peak_after:.4} m in the 2 s after it, {at_end:.4} m at the end; \
                 IAE {}",
                before.1,
                after.1,
                before.2,
                after.2,
                summary(&run)["iae"]
            );
            gamma_after.push((before.1, after.1));
            // Replay: both controller processes, the second warm from the first one's last state or
            // cold from zero, give every recorded command again, bit for bit.
            let report = assert_replays_bit_for_bit(&run);
            assert_eq!(report.controllers, 2, "{kind}: {report:?}");
            assert_eq!(
                report.warm_starts,
                usize::from(kind == "warm"),
                "{kind}: {report:?}"
            );
        }
        // Warm: the adaptive gain carries over; cold: it starts again from zero.
        let (warm_before, warm_after) = gamma_after[0];
        let (cold_before, cold_after) = gamma_after[1];
        assert!(
            warm_before > 0.0 && cold_before > 0.0,
            "the gain had adapted before the kill"
        );
        assert!(
            (warm_after - warm_before).abs() < 0.5 * warm_before,
            "warm restart keeps gamma: {warm_before} -> {warm_after}"
        );
        assert!(
            cold_after < 0.5 * cold_before,
            "cold restart resets gamma: {cold_before} -> {cold_after}"
        );
    });
}

/// Replays the run in `run` through the controller library (`wmr-replay`): every record
/// compared, none different.
fn assert_replays_bit_for_bit(run: &Path) -> wmr_replay::ReplayReport {
    let recorded = wmr_replay::Recorded::open(run).unwrap();
    let report = wmr_replay::replay(&recorded, &recorded.scenario, true, |_, _| {}).unwrap();
    assert_eq!(report.divergence, None, "{report:?}");
    assert!(report.compared > 1000, "{report:?}");
    report
}

/// The tick of the first injected fault (from the run's `faults.json`).
fn verdicts_fault_tick(run: &Path) -> u64 {
    let faults: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("faults.json")).unwrap()).unwrap();
    faults[0]["tick"].as_u64().unwrap()
}

#[test]
fn sigstop_controller_50ms_safe_stop_then_recovery_without_restart() {
    STOP_CTL.passes(|run| {
        let events = events(run);
        assert!(of(&events, "plant", "SafeStopEntered").count() >= 1);
        assert_eq!(
            of(&events, "plant", "SafeStopEntered").count(),
            of(&events, "plant", "SafeStopCleared").count(),
            "every safe stop re-armed"
        );
        assert_eq!(of(&events, "supervisor", "ProcessRestarted").count(), 0);
    });
}

#[test]
fn kill_plant_stale_sensor_safe_output_then_the_loop_resumes() {
    KILL_PLANT.passes(|run| {
        let events = events(run);
        let stale = of(&events, "controller", "SensorFault")
            .next()
            .expect("stale sensor event");
        assert_eq!(
            stale["reasons"],
            controller_flags::SENSOR_STALE,
            "the SENSOR_STALE bit"
        );
        let s = summary(run);
        assert!(
            s["stale_output_steps"].as_u64().unwrap() > 0,
            "the controller published its safe output while the plant was down"
        );
        // The restarted plant resumed where the old one stopped: the loop goes on to the end.
        let started: Vec<_> = of(&events, "plant", "ProcessStarted").collect();
        assert_eq!(started.len(), 2);
        assert_eq!(started[1]["warm"], true, "resumed, not from tick 0");
        let rows = trajectory(run);
        assert!(rows.last().unwrap().0 > 4.9, "tracking went on to the end");
        assert!(
            rows.windows(2).all(|w| w[1].0 > w[0].0),
            "time never goes back"
        );
    });
}

#[test]
fn logger_kill_and_stall_leave_the_loops_alone_and_losses_are_counted_exactly() {
    LOGGER.passes(|run| {
        let events = events(run);
        // (No safe stop: checked by the verdicts, which tell a host stall from the fault.)
        // The supervisor's events about the logger's death reached the restarted logger.
        assert!(
            of(&events, "supervisor", "ProcessExited").any(|e| e["subject"] == "logger"),
            "the logger's own exit is in its log"
        );
        let s = summary(run);
        assert_eq!(s["logger_resumes"], 1);
        let telemetry = &s["samples"]["telemetry"];
        let n = |k: &str| telemetry[k].as_u64().unwrap();
        assert_eq!(n("published"), n("logged") + n("lost"));
        assert!(n("lost") > 0, "samples were published while no logger ran");
        // Logged means recorded: one trajectory row per logged telemetry sample.
        let rows = trajectory(run).len() as u64;
        assert_eq!(
            rows + s["stale_output_steps"].as_u64().unwrap(),
            n("logged")
        );
        // The lost samples are the gap in the file, exactly.
        let expected_rows = n("published") - s["stale_output_steps"].as_u64().unwrap();
        assert_eq!(expected_rows - rows, n("lost"));
        // The loops never waited for the logger: a loop blocked by the 500 ms stall would wake up
        // once, about 500 ms late (a `LateWakeup` event says how late). This VM's own stalls are
        // tens of ms, up to ~135 ms measured; scattered late ticks say nothing about the logger.
        let worst_ms = events
            .iter()
            .filter(|e| e["kind"] == "LateWakeup" && e["source"] != "logger")
            .map(|e| e["late_ns"].as_f64().unwrap() / 1e6)
            .fold(0.0, f64::max);
        println!(
            "worst late wake-up of a loop {worst_ms:.1} ms; {} plant deadline misses, {} missed ticks",
            s["deadline_misses"]["plant"], s["missed_ticks"]
        );
        assert!(worst_ms < 300.0, "a loop woke up {worst_ms} ms late");
    });
}

/// Issue 11, case 9: the logger killed together with a publisher (the controller, then the
/// plant). What the dead publisher sent after the logger's last checkpoint reached nobody; the
/// supervisor's `LastPublished` account of the dead publisher makes it count as lost, so that
/// `published = logged + lost` holds on every topic with the gap counted (it used to say lost 0
/// with about 100 samples missing from the file).
#[test]
fn a_logger_killed_together_with_a_publisher_still_accounts_for_every_sample() {
    PAIRS.passes(|run| {
        // Among the verdicts: published = logged + lost on every topic.
        let events = events(run);
        let last_published = |subject: &str, topic: &str| {
            of(&events, "supervisor", "LastPublished")
                .filter(|e| e["subject"] == subject && e["topic"] == topic)
                .count()
        };
        assert_eq!(last_published("controller", "command"), 1, "{events:#?}");
        assert_eq!(last_published("controller", "telemetry"), 1);
        assert_eq!(last_published("plant", "sensor"), 1);
        let s = summary(run);
        assert_eq!(s["logger_resumes"], 2);
        for topic in ["sensor", "command", "telemetry"] {
            let c = &s["samples"][topic];
            let n = |k: &str| c[k].as_u64().unwrap();
            assert_eq!(n("published"), n("logged") + n("lost"), "{topic}: {c}");
            assert!(
                n("lost") > 0,
                "{topic}: what the dead publisher sent while no logger ran is lost: {c}"
            );
        }
        // Logged means recorded: one row per logged telemetry sample with a measurement.
        let telemetry = &s["samples"]["telemetry"];
        let rows = trajectory(run).len() as u64;
        assert_eq!(
            rows + s["stale_output_steps"].as_u64().unwrap()
                + s["refused_input_steps"].as_u64().unwrap(),
            telemetry["logged"].as_u64().unwrap()
        );
    });
}

#[test]
fn delay_injection_counts_overruns_without_burst_and_the_plant_holds() {
    DELAY.passes(|run| {
        let events = events(run);
        let accepted = of(&events, "controller", "FaultInjected")
            .next()
            .expect("the controller accepted the delay");
        let first = accepted["tick"].as_u64().unwrap();
        // Overruns that start within the delayed stretch (100 iterations take 150-200 ticks); host
        // noise can add a few of its own.
        let overruns: u64 = of(&events, "controller", "Overrun")
            .filter(|e| (first..first + 300).contains(&e["tick"].as_u64().unwrap()))
            .map(|e| e["iterations"].as_u64().unwrap())
            .sum();
        assert!((50..=250).contains(&overruns), "{overruns} overruns");
        // No burst: an iteration that takes 1.5 ms serves the next deadline late or skips it, never
        // two at once, so 100 ms of delayed work holds at most 100 / 1.5 iterations (+ the edges);
        // no tick is answered twice and time never goes back; nothing is replayed afterwards.
        let rows = trajectory(run);
        let window: Vec<_> = rows
            .iter()
            .filter(|r| (first as f64 * 1e-3..first as f64 * 1e-3 + 0.1).contains(&r.0))
            .collect();
        assert!(
            window.len() <= 68,
            "{} steps in 100 delayed ticks",
            window.len()
        );
        assert!(rows.windows(2).all(|w| w[1].0 > w[0].0));
        let s = summary(run);
        assert!(
            s["steps"].as_u64().unwrap() <= s["samples"]["sensor"]["published"].as_u64().unwrap()
        );
        assert!(s["overruns"]["controller"].as_u64().unwrap() >= 50);
    });
}

#[test]
fn corrupted_sensor_samples_give_a_safe_output_within_one_tick_then_recovery() {
    CORRUPT.passes(|run| {
        let events = events(run);
        // (A host stall can make an earlier, stale-input fault: look from the corruption on.)
        let corrupted_at = of(&events, "plant", "FaultInjected").next().unwrap()["tick"]
            .as_u64()
            .unwrap();
        let fault = of(&events, "controller", "SensorFault")
            .find(|e| e["tick"].as_u64().unwrap() >= corrupted_at)
            .unwrap();
        assert_eq!(
            fault["reasons"],
            controller_flags::SENSOR_OUT_OF_RANGE,
            "the SENSOR_OUT_OF_RANGE bit"
        );
        let corrupted_from = of(&events, "plant", "FaultInjected").next().unwrap()["tick"]
            .as_u64()
            .unwrap();
        let recovered = of(&events, "controller", "SensorRecovered")
            .find(|e| e["tick"].as_u64().unwrap() >= corrupted_at)
            .unwrap()["tick"]
            .as_u64()
            .unwrap();
        assert!(
            recovered >= corrupted_from + 20 && recovered <= corrupted_from + 200,
            "recovered at {recovered}, corrupted from {corrupted_from}"
        );
        // The corrupted ticks were answered with zero voltage, not with the garbage.
        let rows = trajectory(run);
        assert!(
            rows.iter().all(|r| r.2 < 1.0),
            "no 1e9 m error reached the log as a step"
        );
        // Replay: the refused samples as refusals, every command bit for bit.
        let report = assert_replays_bit_for_bit(run);
        assert_eq!(report.controllers, 1, "{report:?}");
    });
}

#[test]
fn samples_with_garbage_headers_give_the_safe_output_and_say_so() {
    GARBAGE.passes(|run| {
        let events = events(run);
        let injected: Vec<u64> = of(&events, "plant", "FaultInjected")
            .map(|e| e["tick"].as_u64().unwrap())
            .collect();
        assert_eq!(injected.len(), 2, "{injected:?}");
        for from in &injected {
            // The controller's fault names the header (SENSOR_BAD_HEADER), then it recovers.
            let fault = of(&events, "controller", "SensorFault")
                .find(|e| e["tick"].as_u64().unwrap() >= *from)
                .unwrap_or_else(|| panic!("no sensor fault after tick {from}"));
            assert_eq!(
                fault["reasons"],
                controller_flags::SENSOR_BAD_HEADER,
                "the SENSOR_BAD_HEADER bit: {fault}"
            );
            let recovered = of(&events, "controller", "SensorRecovered")
                .find(|e| e["tick"].as_u64().unwrap() >= *from)
                .unwrap_or_else(|| panic!("no recovery after tick {from}"));
            assert!(
                recovered["tick"].as_u64().unwrap() <= from + 500,
                "{recovered}"
            );
        }
        let s = summary(run);
        // Every garbage sample the controller took was answered with the safe output, without a row.
        let refused = s["refused_input_steps"].as_u64().unwrap();
        assert!(
            (10..=40).contains(&refused),
            "refused_input_steps {refused}: {s}"
        );
        // The trajectory has no row at a tick from the garbage: no time beyond the run.
        assert!(trajectory(run).iter().all(|r| r.0 <= 5.0));
        // The accounting still holds: the backwards sequence numbers are counted, not logged twice.
        for topic in ["sensor", "command", "telemetry"] {
            let c = &s["samples"][topic];
            assert_eq!(
                c["published"].as_u64().unwrap(),
                c["logged"].as_u64().unwrap() + c["lost"].as_u64().unwrap(),
                "{topic}: {c}"
            );
        }
    });
}

#[test]
fn garbage_commands_are_not_applied_and_the_plant_says_so() {
    GARBAGE_COMMANDS.passes(|run| {
        let events = events(run);
        let injected: Vec<u64> = of(&events, "controller", "FaultInjected")
            .map(|e| e["tick"].as_u64().unwrap())
            .collect();
        assert_eq!(injected.len(), 2, "{events:?}");
        let refusals: Vec<&serde_json::Value> = of(&events, "plant", "InputRefused").collect();
        // The first episode: sequence numbers (reason 1); the second: implausible values (4).
        let first = refusals
            .iter()
            .find(|e| e["tick"].as_u64().unwrap() >= injected[0])
            .unwrap_or_else(|| panic!("no InputRefused after tick {}: {events:?}", injected[0]));
        assert_eq!(first["reasons"], 1, "{first}");
        let second = refusals
            .iter()
            .find(|e| e["tick"].as_u64().unwrap() >= injected[1])
            .unwrap_or_else(|| panic!("no InputRefused after tick {}", injected[1]));
        assert_eq!(second["reasons"], 4, "{second}");
        // 100 ms of absurd commands: the plant reached its safe stop (not the absurd voltage), and
        // left it once clean commands came back.
        let stop = of(&events, "plant", "SafeStopEntered")
            .find(|e| e["tick"].as_u64().unwrap() >= injected[1])
            .expect("safe stop during the absurd commands");
        assert!(
            stop["tick"].as_u64().unwrap() <= injected[1] + 100,
            "{stop}"
        );
        assert!(
            of(&events, "plant", "SafeStopCleared")
                .any(|e| e["tick"].as_u64().unwrap() > injected[1])
        );
        // The robot never saw the 1e9 V: the tracking error stays small.
        assert!(trajectory(run).iter().all(|r| r.2 < 1.0));
    });
}

#[test]
fn a_stack_killed_with_sigkill_everywhere_restarts_cleanly_on_the_same_instance() {
    let _one = one_stack_at_a_time();
    run_again_if_the_host_stole(|| {
        let name = instance("kill-all");
        let dir = tempfile::tempdir().unwrap();
        let first_dir = dir.path().join("first");
        let mut first = start_stack(&name, &first_dir, &["--duration", "0"]);
        // Wait until the plant runs, then kill everything at once.
        wait_for_event(&first_dir, &mut first, "plant", "ProcessStarted");
        kill_all(&name);
        let _ = first.wait();
        std::thread::sleep(Duration::from_millis(100));
        let prefix = format!("wmr_{name}_");
        let leftovers = || {
            std::fs::read_dir("/dev/shm")
                .unwrap()
                .flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
                .count()
        };
        assert!(leftovers() > 0, "kill -9 leaves iceoryx2 resources behind");
        let output = run_stack(&name, &dir.path().join("second"), &["--duration", "2"]);
        assert_succeeded(&output);
        let s = summary(&dir.path().join("second"));
        assert_eq!(s["samples"]["sensor"]["lost"], 0);
        println!("second stack: {}", String::from_utf8_lossy(&output.stdout));
        // It ran (the count is loose: a busy host can make a 2 s run lose many late ticks).
        assert!(s["steps"].as_u64().unwrap() > 200, "{}", s["steps"]);
        assert_eq!(
            leftovers(),
            0,
            "the new stack cleaned up the dead one's resources"
        );
    });
}

#[test]
fn the_default_campaign_passes_end_to_end() {
    let _one = one_stack_at_a_time();
    run_again_if_the_host_stole(|| {
        let file =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/campaigns/default.toml");
        let dir = tempfile::tempdir().unwrap();
        let run_dir = dir.path().join("run");
        let output = Command::new(env!("CARGO_BIN_EXE_wmr-fault"))
            .args([
                "--instance",
                &instance("default"),
                "--log",
                "warn",
                "campaign",
            ])
            .arg(&file)
            .arg("--run-dir")
            .arg(&run_dir)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&output.stdout);
        println!("{stdout}");
        let verdicts: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run_dir.join("verdicts.json")).unwrap())
                .unwrap();
        assert_passed(&verdicts);
        assert!(output.status.success());
        // Every fault of the campaign was measured, not skipped.
        let faults: std::collections::BTreeSet<_> = verdicts["verdicts"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v["fault"].as_str().unwrap().to_owned())
            .collect();
        let campaign = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/campaigns/default.toml"),
        )
        .unwrap();
        let in_the_file = campaign.matches("[[fault]]").count();
        assert_eq!(
            in_the_file, 10,
            "the supervisor kill and the double start are in it"
        );
        assert_eq!(faults.len(), in_the_file + 1, "{faults:?}");
    });
}

#[test]
fn the_devices_campaign_passes_end_to_end_against_emulated_servos() {
    let _one = one_stack_at_a_time();
    run_again_if_the_host_stole(|| {
        // The campaign and its scenario in a directory of their own, the servos' port in it.
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let dir = tempfile::tempdir().unwrap();
        let port = dir.path().join("servos");
        let scenario = std::fs::read_to_string(repo.join("config/examples/dynamixel-devsim.toml"))
            .unwrap()
            .replace(
                "port = \"/tmp/wmr-dynamixel-devsim\"",
                &format!("port = \"{}\"", port.display()),
            );
        assert!(scenario.contains(&port.display().to_string()));
        std::fs::write(dir.path().join("scenario.toml"), scenario).unwrap();
        let text = std::fs::read_to_string(repo.join("config/campaigns/devices.toml")).unwrap();
        let campaign = text.replace(
            "config = \"../examples/dynamixel-devsim.toml\"",
            "config = \"scenario.toml\"",
        );
        assert_ne!(campaign, text, "the scenario is the example's");
        let file = dir.path().join("devices.toml");
        std::fs::write(&file, &campaign).unwrap();
        let run_dir = dir.path().join("run");
        let output = Command::new(env!("CARGO_BIN_EXE_wmr-fault"))
            .args([
                "--instance",
                &instance("devices"),
                "--log",
                "warn",
                "campaign",
            ])
            .arg(&file)
            .arg("--run-dir")
            .arg(&run_dir)
            .output()
            .unwrap();
        println!("{}", String::from_utf8_lossy(&output.stdout));
        let verdicts: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run_dir.join("verdicts.json")).unwrap())
                .unwrap();
        assert_passed(&verdicts);
        assert!(output.status.success());
        let checks: Vec<_> = verdicts["verdicts"].as_array().unwrap().iter().collect();
        let faults: std::collections::BTreeSet<_> = checks
            .iter()
            .map(|v| v["fault"].as_str().unwrap())
            .collect();
        assert_eq!(
            faults.len(),
            campaign.matches("[[fault]]").count() + 1,
            "{faults:?}"
        );
        // The device's own watchdog was measured, not skipped.
        assert!(
            checks
                .iter()
                .any(|v| v["check"] == "the device's own watchdog stopped the motors"),
            "{checks:?}"
        );
    });
}

#[test]
fn one_shot_requests_are_refused_when_fault_injection_is_off() {
    let _one = one_stack_at_a_time();
    run_again_if_the_host_stole(|| {
        let name = instance("refused");
        let dir = tempfile::tempdir().unwrap();
        let mut run = start_stack(&name, dir.path(), &["--duration", "4"]);
        wait_for_event(dir.path(), &mut run, "plant", "ProcessStarted");
        let delay = Command::new(env!("CARGO_BIN_EXE_wmr-fault"))
            .args([
                "--instance",
                &name,
                "delay",
                "controller",
                "--for-ticks",
                "10",
                "--by",
                "1ms",
            ])
            .output()
            .unwrap();
        assert!(!delay.status.success());
        let stderr = String::from_utf8_lossy(&delay.stderr);
        assert!(stderr.contains("fault injection is disabled"), "{stderr}");
        // The explicit re-arm is an operator request, always answered: not in safe stop here.
        let rearm = wmr_stack(&["rearm", "--instance", &name]).output().unwrap();
        assert!(!rearm.status.success());
        assert!(String::from_utf8_lossy(&rearm.stderr).contains("not in safe stop"));
        assert!(run.wait().unwrap().success());
    });
}

#[test]
fn explicit_rearm_rule_keeps_the_plant_in_safe_stop_until_asked() {
    let _one = one_stack_at_a_time();
    run_again_if_the_host_stole(|| {
        let name = instance("rearm");
        let dir = tempfile::tempdir().unwrap();
        let paper = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/paper.toml"),
        )
        .unwrap();
        let config = dir.path().join("explicit-rearm.toml");
        std::fs::write(
            &config,
            format!("{paper}\n[plant.watchdog]\nrearm_after_commands = 0\n"),
        )
        .unwrap();
        let run_dir = dir.path().join("run");
        let config_arg = config.to_str().unwrap();
        let mut run = start_stack(
            &name,
            &run_dir,
            &["--duration", "4", "--config", config_arg],
        );
        wait_for_event(&run_dir, &mut run, "plant", "ProcessStarted");
        let fault = |args: &[&str]| {
            Command::new(env!("CARGO_BIN_EXE_wmr-fault"))
                .args(["--instance", &name])
                .args(args)
                .output()
                .unwrap()
        };
        assert!(
            fault(&["stop", "controller", "--for", "100ms"])
                .status
                .success()
        );
        // Commands flow again, but with the explicit rule the plant stays in safe stop...
        std::thread::sleep(Duration::from_millis(500));
        let rearm = wmr_stack(&["rearm", "--instance", &name]).output().unwrap();
        assert!(
            rearm.status.success(),
            "{}",
            String::from_utf8_lossy(&rearm.stderr)
        );
        assert!(run.wait().unwrap().success());
        let events = events(&run_dir);
        let entered = of(&events, "plant", "SafeStopEntered")
            .next()
            .expect("safe stop");
        let cleared: Vec<_> = of(&events, "plant", "SafeStopCleared").collect();
        assert_eq!(cleared.len(), 1, "cleared once, by the request");
        assert_eq!(cleared[0]["by_request"], true, "explicitly");
        // ...until the request: at least 400 ms of commands came in between.
        let held_ticks = cleared[0]["tick"].as_u64().unwrap() - entered["tick"].as_u64().unwrap();
        assert!(held_ticks >= 400, "re-armed after {held_ticks} ticks");
    });
}

/// Issue 11, case 1: a controller restarted while the plant is in safe stop must not launch the
/// robot when the plant re-arms (it once applied ~1000 V: 5.9 m/s for 70 ms). For automatic and
/// explicit re-arm, warm and cold restarts, |u| and the speed after the kill stay within 10% of
/// the scenario's normal figures (its peak voltage and peak speed over a whole undisturbed
/// `wmr-sim` run).
#[test]
fn a_rearm_after_a_controller_restart_never_launches_the_robot() {
    let _one = one_stack_at_a_time();
    run_again_if_the_host_stole(|| {
        let paper_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/paper.toml");
        let paper = std::fs::read_to_string(&paper_path).unwrap();
        let normal = wmr_sim::simulate(
            &wmr_config::Scenario::from_file(&paper_path).unwrap(),
            100.0,
        )
        .unwrap();
        let peak_speed = normal.rows.iter().map(|r| r.v.abs()).fold(0.0, f64::max);
        let max_voltage = 1.1 * normal.summary.max_abs_voltage_v;
        let max_speed = 1.1 * peak_speed;
        println!(
            "normal figures (wmr-sim, 100 s): peak {:.2} V, {peak_speed:.3} m/s",
            normal.summary.max_abs_voltage_v
        );
        let bounds = format!("max_voltage_v = {max_voltage}\nmax_speed_m_s = {max_speed}\n");
        for (rearm, warm) in [
            ("explicit", true),
            ("explicit", false),
            ("auto", true),
            ("auto", false),
        ] {
            let rule = if rearm == "explicit" { 0 } else { 10 };
            let scenario = format!(
                "{paper}\n[runtime]\nwarm_restart = {warm}\n[plant.watchdog]\nrearm_after_commands = {rule}\n"
            );
            let mut faults = format!(
                "[[fault]]\nat_s = 2.0\naction = 'kill'\nprocess = 'controller'\n\
                 [fault.expect]\nrestarts = 1\n{bounds}"
            );
            if rearm == "explicit" {
                faults.push_str(&format!(
                    "[[fault]]\nat_s = 4.5\naction = 'rearm'\n[fault.expect]\nrearmed = true\n{bounds}"
                ));
            } else {
                faults.push_str("rearmed = true\n");
            }
            let name = format!("rearm-{rearm}-{}", if warm { "warm" } else { "cold" });
            let (_keep, run, verdicts) = campaign(&name, 8.0, Some(&scenario), &faults);
            assert_passed(&verdicts);
            let events = events(&run);
            assert!(
                of(&events, "controller", "ControllerResynced").any(|e| e["paused"] == true),
                "{name}: the restarted controller paused its reference"
            );
        }
    });
}
