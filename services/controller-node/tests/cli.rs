//! `wmr-controller` refuses bad arguments with a clear error (and, as a side effect of having an
//! integration test, cargo builds the binary for the stack tests).

use std::process::Command;

#[test]
fn bad_instance_name_is_refused() {
    let output = Command::new(env!("CARGO_BIN_EXE_wmr-controller"))
        .args(["--instance", "bad/name", "--duration", "1"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("bad/name") && stderr.contains("A-Z"),
        "{stderr}"
    );
}

#[test]
fn bad_duration_is_refused() {
    let output = Command::new(env!("CARGO_BIN_EXE_wmr-controller"))
        .args(["--duration", "-1", "--instance", "cli"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--duration"), "{stderr}");
}
