//! `wmr-replay` on simulations (the real-time and fault cases are in wmr-stack's and
//! wmr-fault's tests, which start stacks): bit for bit, the counterfactual, bad input.

use std::path::Path;
use std::process::Command;

fn wmr_replay(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_wmr-replay"))
        .args(args)
        .output()
        .expect("wmr-replay starts")
}

fn simulate(dir: &Path, seconds: f64) {
    let scenario = wmr_config::Scenario::builtin("paper").unwrap();
    wmr_sim::simulate_to_dir(&scenario, seconds, dir).unwrap();
}

#[test]
fn a_simulation_replays_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    simulate(dir.path(), 3.0);
    let output = wmr_replay(&[dir.path().to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert_eq!(output.status.code(), Some(0), "{stdout}");
    assert!(stdout.contains("3000 records compared"), "{stdout}");
    assert!(stdout.contains("bit-identical"), "{stdout}");
}

#[test]
fn a_changed_recording_is_a_divergence_named_by_tick_and_field() {
    let dir = tempfile::tempdir().unwrap();
    simulate(dir.path(), 1.0);
    let recorded = wmr_replay::Recorded::open(dir.path()).unwrap();
    // The same inputs through a controller with another gain: the first output differs.
    let mut other = recorded.scenario.clone();
    other.controller.k_x *= 1.0 + 1e-12;
    let report = wmr_replay::replay(&recorded, &other, true, |_, _| {}).unwrap();
    let divergence = report.divergence.expect("a divergence");
    assert_eq!(divergence.record, 0);
    assert!(divergence.field.starts_with("voltage_v"), "{divergence:?}");
    assert_ne!(divergence.recorded.to_bits(), divergence.replayed.to_bits());
    assert_eq!(report.compared, 1);
}

#[test]
fn a_counterfactual_law_writes_its_commands_beside_the_recorded_ones() {
    let dir = tempfile::tempdir().unwrap();
    simulate(dir.path(), 2.0);
    let out = dir.path().join("robust.csv");
    let output = wmr_replay(&[
        dir.path().to_str().unwrap(),
        "--law",
        "asmc-robust",
        "--out",
        out.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert_eq!(output.status.code(), Some(0), "{stdout}");
    assert!(stdout.contains("asmc-robust"), "{stdout}");
    let rows: Vec<csv::StringRecord> = csv::Reader::from_path(&out)
        .unwrap()
        .records()
        .map(Result::unwrap)
        .collect();
    assert_eq!(rows.len(), 2000);
    let differs = rows.iter().filter(|r| r[1] != r[3]).count();
    assert!(
        differs > 1000,
        "the other law computes other voltages: {differs}"
    );
}

#[test]
fn a_directory_without_a_recording_or_a_damaged_one_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let output = wmr_replay(&[dir.path().to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("has no run.mcap"), "{stderr}");
    simulate(dir.path(), 3.0);
    let mcap = dir.path().join("run.mcap");
    let bytes = std::fs::read(&mcap).unwrap();
    // Changed bytes in a finished file (its end magic is there): refused by name.
    let mut damaged = bytes.clone();
    let middle = damaged.len() / 2;
    for b in &mut damaged[middle..middle + 64] {
        *b ^= 0x5a;
    }
    std::fs::write(&mcap, &damaged).unwrap();
    let output = wmr_replay(&[dir.path().to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("run.mcap is not a readable MCAP file"),
        "{stderr}"
    );
    // Cut (its writer died): replayed up to its last whole record, and the cut said.
    std::fs::write(&mcap, &bytes[..bytes.len() / 2]).unwrap();
    let output = wmr_replay(&[dir.path().to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout}");
    assert!(stdout.contains("run.mcap was not finished"), "{stdout}");
    assert!(stdout.contains("bit-identical"), "{stdout}");
}

#[test]
fn a_sweep_run_with_noise_missed_ticks_and_latency_replays_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let spec: wmr_sim::sweep::SweepSpec = toml::from_str(
        "scenario = \"paper\"\nlaws = [\"asmc\"]\nduration_s = 2.0\n\
         [monte_carlo]\nsamples = 1\nseed = 4\n\
         bounds = { \"sensor.position_noise_m\" = 0.002, \"timing.missed_tick_probability\" = 0.1, \
         \"timing.command_latency_ticks\" = 3 }\n",
    )
    .unwrap();
    let sweep = wmr_sim::sweep::Sweep::new(&spec, dir.path()).unwrap();
    let run = dir.path().join("run0");
    wmr_sim::sweep::write_one(&sweep, 0, &run).unwrap();
    let recorded = wmr_replay::Recorded::open(&run).unwrap();
    let report = wmr_replay::replay(&recorded, &recorded.scenario, true, |_, _| {}).unwrap();
    assert_eq!(report.divergence, None, "{report:?}");
    // The missed ticks have no call (the plant held the command): skipped, the rest compared.
    assert!(report.skipped > 50, "{report:?}");
    assert_eq!(report.compared + report.skipped, 2000, "{report:?}");
}
