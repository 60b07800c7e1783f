//! The stack and other local users. Needs root (to create a user and run commands as it); skips
//! with a message where it cannot. The user `wmr-test-outsider` is created once and left in place
//! (tests in parallel never race on deleting it).
//!
//! - A stack run by an unprivileged user starts, warns once per real-time feature it cannot get,
//!   and `summary.json` says what it got.
//! - A user outside the stack's account can neither publish nor read: every file of the instance
//!   is owner-only (the node counter, which iceoryx2 makes 0666, included), the outsider cannot
//!   open the shared memory, and the tools run as the outsider fail with an error saying why.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const OUTSIDER: &str = "wmr-test-outsider";

/// Why the test cannot run here, if it cannot.
fn cannot_run() -> Option<String> {
    // SAFETY: geteuid cannot fail.
    if unsafe { libc::geteuid() } != 0 {
        return Some("not root: cannot create a user or run commands as one".into());
    }
    for tool in ["useradd", "runuser", "id"] {
        let found = Command::new("sh")
            .args(["-c", &format!("command -v {tool}")])
            .stdout(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if !found {
            return Some(format!("`{tool}` is not installed"));
        }
    }
    let exists = Command::new("id")
        .arg(OUTSIDER)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !exists {
        let made = Command::new("useradd")
            .args([
                "--system",
                "--no-create-home",
                "--shell",
                "/usr/sbin/nologin",
                OUTSIDER,
            ])
            .status();
        // Another test may have created it meanwhile.
        let exists = Command::new("id")
            .arg(OUTSIDER)
            .stdout(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if !exists {
            return Some(format!("cannot create user {OUTSIDER}: {made:?}"));
        }
    }
    None
}

/// A directory everybody may enter, holding copies of the binaries (the checkout may sit in a
/// home directory the outsider cannot traverse).
fn public_binaries() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    let source = Path::new(env!("CARGO_BIN_EXE_wmr-stack"))
        .parent()
        .unwrap()
        .to_owned();
    for name in [
        "wmr-stack",
        "wmr-plant",
        "wmr-controller",
        "wmr-logger",
        "wmr-fault",
    ] {
        std::fs::copy(source.join(name), dir.path().join(name)).unwrap();
    }
    let bin = dir.path().to_owned();
    (dir, bin)
}

fn as_outsider(program: &Path, args: &[&str], envs: &[(&str, &str)]) -> Output {
    let mut command = Command::new("runuser");
    command.args(["-u", OUTSIDER, "--", "env"]);
    for (k, v) in envs {
        command.arg(format!("{k}={v}"));
    }
    command.arg(program).args(args).current_dir("/");
    command.output().unwrap()
}

#[test]
fn an_unprivileged_user_runs_the_stack_with_one_warning_per_missing_feature() {
    if let Some(why) = cannot_run() {
        eprintln!("SKIPPED: {why}");
        return;
    }
    let (_bin_dir, bin) = public_binaries();
    let run = tempfile::tempdir().unwrap();
    let status = Command::new("chown")
        .arg(OUTSIDER)
        .arg(run.path())
        .status()
        .unwrap();
    assert!(status.success());
    let out = run.path().join("r");
    let instance = format!("u{}", std::process::id());
    let output = as_outsider(
        &bin.join("wmr-stack"),
        &[
            "run",
            "--instance",
            &instance,
            "--duration",
            "2",
            "--out",
            out.to_str().unwrap(),
        ],
        &[("WMR_LOG", "warn")],
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    for process in ["plant", "controller"] {
        let rt = &summary["rt"][process];
        assert_eq!(rt["policy"], "SCHED_OTHER", "{process}: {rt}");
        assert_eq!(rt["memory_locked"], false, "{process}: {rt}");
        let warnings: Vec<&str> = rt["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .map(|w| w.as_str().unwrap())
            .collect();
        assert_eq!(warnings.len(), 2, "{process}: {warnings:?}");
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("SCHED_FIFO") && w.contains("RLIMIT_RTPRIO")),
            "{warnings:?}"
        );
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("mlockall") && w.contains("RLIMIT_MEMLOCK")),
            "{warnings:?}"
        );
        // One line each on stderr, named by the process.
        assert_eq!(
            stderr
                .lines()
                .filter(|l| l.starts_with(&format!("wmr-{process}:")) && l.contains("WARN"))
                .count(),
            2,
            "{stderr}"
        );
    }
    // The loops ran and nothing was lost.
    assert_eq!(summary["samples"]["sensor"]["lost"], 0, "{summary}");
    assert!(summary["steps"].as_u64().unwrap() > 1000, "{summary}");
}

#[test]
fn a_user_outside_the_stack_can_neither_publish_commands_nor_read_the_sensor_stream() {
    if let Some(why) = cannot_run() {
        eprintln!("SKIPPED: {why}");
        return;
    }
    let (_bin_dir, bin) = public_binaries();
    let run = tempfile::tempdir().unwrap();
    let instance = format!("o{}", std::process::id());
    let mut stack = Command::new(bin.join("wmr-stack"))
        .args([
            "run",
            "--instance",
            &instance,
            "--duration",
            "4",
            "--fault-injection",
            "--out",
        ])
        .arg(run.path())
        .env("WMR_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    // Wait until the plant publishes.
    let prefix = format!("wmr_{instance}_");
    let deadline = Instant::now() + Duration::from_secs(10);
    let files = loop {
        let files: Vec<PathBuf> = std::fs::read_dir("/dev/shm")
            .unwrap()
            .filter_map(Result::ok)
            .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
            .map(|e| e.path())
            .collect();
        if files
            .iter()
            .filter(|f| f.extension().is_some_and(|e| e == "data"))
            .count()
            >= 5
        {
            break files;
        }
        assert!(
            Instant::now() < deadline,
            "the stack did not start: {files:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    std::thread::sleep(Duration::from_millis(300));
    // Every file of the instance is the stack user's alone, the node counter included.
    for file in &files {
        let Ok(meta) = std::fs::metadata(file) else {
            continue; // removed meanwhile
        };
        assert_eq!(meta.uid(), 0, "{}", file.display());
        assert_eq!(
            meta.mode() & 0o077,
            0,
            "{} is {:o}",
            file.display(),
            meta.mode()
        );
    }
    // The outsider cannot open the shared memory, for reading or for writing.
    for file in files
        .iter()
        .filter(|f| f.extension().is_some_and(|e| e == "data"))
    {
        let read = as_outsider(
            Path::new("/bin/dd"),
            &[&format!("if={}", file.display()), "of=/dev/null", "count=1"],
            &[],
        );
        assert!(!read.status.success(), "read {}", file.display());
        assert!(
            String::from_utf8_lossy(&read.stderr).contains("Permission denied"),
            "{read:?}"
        );
        let write = as_outsider(
            Path::new("/bin/dd"),
            &[
                "if=/dev/zero",
                &format!("of={}", file.display()),
                "count=1",
                "conv=notrunc",
            ],
            &[],
        );
        assert!(!write.status.success(), "write {}", file.display());
    }
    // The tools, run as the outsider against the stack's iceoryx2 directory, fail and say why.
    let ipc_dir = "/tmp/iceoryx2-wmr-0/";
    let corrupt = as_outsider(
        &bin.join("wmr-fault"),
        &[
            "--instance",
            &instance,
            "corrupt",
            "sensor",
            "--ticks",
            "100",
            "--mode",
            "nan",
        ],
        &[("WMR_IPC_DIR", ipc_dir)],
    );
    assert!(!corrupt.status.success(), "{corrupt:?}");
    let message = String::from_utf8_lossy(&corrupt.stderr);
    assert!(message.contains("belongs to another user"), "{message}");
    let rearm = as_outsider(
        &bin.join("wmr-stack"),
        &["rearm", "--instance", &instance],
        &[("WMR_IPC_DIR", ipc_dir)],
    );
    assert!(!rearm.status.success(), "{rearm:?}");
    // With its own iceoryx2 directory the outsider sees no such instance at all.
    let alone = as_outsider(
        &bin.join("wmr-stack"),
        &["rearm", "--instance", &instance],
        &[],
    );
    assert!(!alone.status.success(), "{alone:?}");
    assert!(stack.wait().unwrap().success());
    // Nothing reached the stack: no corrupted sample, no request answered.
    let events = std::fs::read_to_string(run.path().join("events.jsonl")).unwrap();
    for kind in [
        "FaultInjected",
        "SensorFault",
        "SafeStopCleared",
        "RequestRefused",
    ] {
        assert!(!events.contains(kind), "{kind} in {events}");
    }
}
