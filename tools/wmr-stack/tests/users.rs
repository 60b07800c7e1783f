//! The stack and other local users. Needs root (to create a user and run commands as it): those
//! tests are `#[ignore]`d, so that a run without root says they were not run, and `.ci/run` runs
//! them as root (`cargo test -- --ignored`); run without root, they fail saying why. The user `wmr-test-outsider` is created once and left in place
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

use wmr_shared_types::controller_flags;
use wmr_test_support::{assert_succeeded, run_again_if_the_host_stole, run_stack, start_stack};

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

/// The outsider's uid (`id -u`).
fn outsider_uid() -> u32 {
    let output = Command::new("id").args(["-u", OUTSIDER]).output().unwrap();
    String::from_utf8(output.stdout)
        .unwrap()
        .trim()
        .parse()
        .unwrap()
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
#[ignore = "needs root; run as root with `cargo test -- --ignored` (.ci/run does)"]
fn an_unprivileged_user_runs_the_stack_with_one_warning_per_missing_feature() {
    if let Some(why) = cannot_run() {
        panic!("cannot run here: {why}");
    }
    run_again_if_the_host_stole(|| {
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
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                .unwrap();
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
    });
}

#[test]
#[ignore = "needs root; run as root with `cargo test -- --ignored` (.ci/run does)"]
fn a_user_outside_the_stack_can_neither_publish_commands_nor_read_the_sensor_stream() {
    run_again_if_the_host_stole(|| {
        if let Some(why) = cannot_run() {
            panic!("cannot run here: {why}");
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
        // Every process has its node (and has made the node counter its own) once the plant started.
        let started = Instant::now();
        while !std::fs::read_to_string(run.path().join("events.jsonl"))
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .any(|e| e["source"] == "plant" && e["kind"] == "ProcessStarted")
        {
            assert!(
                started.elapsed() < Duration::from_secs(20),
                "the plant never started"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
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
        // The tools, run as the outsider against the stack's IPC directory, fail and say why.
        let ipc_dir = wmr_runtime::ipc::ipc_root_dir();
        let ipc_dir = ipc_dir.as_str();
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
        assert!(
            message.contains(&format!("instance {instance} is not this user's"))
                && message.contains("belongs to uid 0 (root)"),
            "{message}"
        );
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
        // Nothing reached the stack: no corrupted sample, no request answered. (A host stall can
        // make the plant safe-stop and re-arm by itself, `by_request: false`, and the controller's
        // input go stale, a `SensorFault` for `SENSOR_STALE` alone: neither is a request.)
        let events: Vec<serde_json::Value> =
            std::fs::read_to_string(run.path().join("events.jsonl"))
                .unwrap()
                .lines()
                .map(|l| serde_json::from_str(l).unwrap())
                .collect();
        let answered = |e: &serde_json::Value| match e["kind"].as_str() {
            Some("FaultInjected" | "RequestRefused") => true,
            Some("SensorFault") => {
                e["reasons"].as_u64().map(|r| r as u32) != Some(controller_flags::SENSOR_STALE)
            }
            Some("SafeStopCleared") => e["by_request"] != false,
            _ => false,
        };
        let reached: Vec<_> = events.iter().filter(|e| answered(e)).collect();
        assert!(reached.is_empty(), "{reached:#?} in {events:#?}");
    });
}

/// Waits until a file of `instance` whose name ends with `suffix` shows in /dev/shm; returns it.
fn wait_for_segment(instance: &str, suffix: &str, stack: &mut std::process::Child) -> PathBuf {
    let prefix = format!("wmr_{instance}_");
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let found = std::fs::read_dir("/dev/shm")
            .unwrap()
            .filter_map(Result::ok)
            .map(|e| e.path())
            .find(|p| {
                let name = p.file_name().unwrap().to_string_lossy().into_owned();
                name.starts_with(&prefix) && name.ends_with(suffix)
            });
        if let Some(path) = found {
            return path;
        }
        assert!(stack.try_wait().unwrap().is_none(), "the stack exited");
        assert!(Instant::now() < deadline, "no {suffix} segment");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Issue 11, case 10: another local user creates the instance's node counter first (16 zero
/// bytes, mode 0666, as the attack was reproduced). The owner's stack refuses to start, naming
/// the file and its owner, instead of failing with `UnableToGenerateUniqueNodeId` or running on
/// a segment the intruder can write; once the file is gone, it starts.
#[test]
#[ignore = "needs root; run as root with `cargo test -- --ignored` (.ci/run does)"]
fn a_node_counter_squatted_by_another_user_is_refused_naming_the_file_and_its_owner() {
    if let Some(why) = cannot_run() {
        panic!("cannot run here: {why}");
    }
    let instance = format!("q{}", std::process::id());
    let run = tempfile::tempdir().unwrap();
    // The counter's name, as the stack creates it.
    let mut first = start_stack(&instance, &run.path().join("first"), &["--duration", "0"]);
    let counter = wait_for_segment(&instance, ".global_mgmt", &mut first);
    // SAFETY: kill(2) on our child.
    unsafe { libc::kill(first.id() as i32, libc::SIGTERM) };
    assert!(first.wait().unwrap().success());
    assert!(!counter.exists(), "a clean stop removes the counter");
    // The outsider squats it.
    let squat = as_outsider(
        Path::new("/bin/sh"),
        &[
            "-c",
            &format!(
                "head -c 16 /dev/zero > {0} && chmod 666 {0}",
                counter.display()
            ),
        ],
        &[],
    );
    assert!(squat.status.success(), "{squat:?}");
    let refused = run_stack(&instance, &run.path().join("refused"), &["--duration", "1"]);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success(), "{stderr}");
    assert!(
        stderr.contains(&counter.display().to_string()) && stderr.contains(OUTSIDER),
        "names the file and its owner: {stderr}"
    );
    assert!(!stderr.contains("UnableToGenerateUniqueNodeId"), "{stderr}");
    // The intruder's file was not written to, nor made the owner's.
    let meta = std::fs::metadata(&counter).unwrap();
    assert_ne!(meta.uid(), 0);
    assert_eq!(std::fs::read(&counter).unwrap(), vec![0u8; 16]);
    std::fs::remove_file(&counter).unwrap();
    assert_succeeded(&run_stack(
        &instance,
        &run.path().join("ok"),
        &["--duration", "0.5"],
    ));
}

/// Issue 11, case 10: the IPC directory of a user without a runtime directory is
/// `/tmp/wmr-rt-<uid>`; one created first by someone else (here root, mode 0777) is refused with
/// a message naming it and its owner, and nothing of the stack starts.
#[test]
#[ignore = "needs root; run as root with `cargo test -- --ignored` (.ci/run does)"]
fn an_ipc_directory_created_first_by_someone_else_is_refused() {
    if let Some(why) = cannot_run() {
        panic!("cannot run here: {why}");
    }
    let (_bin_dir, bin) = public_binaries();
    let uid = outsider_uid().to_string();
    let squatted = PathBuf::from(format!("/tmp/wmr-rt-{uid}"));
    let _ = std::fs::remove_dir_all(&squatted);
    std::fs::create_dir(&squatted).unwrap();
    std::fs::set_permissions(&squatted, std::fs::Permissions::from_mode(0o777)).unwrap();
    let run = tempfile::tempdir().unwrap();
    std::fs::set_permissions(run.path(), std::fs::Permissions::from_mode(0o777)).unwrap();
    let instance = format!("d{}", std::process::id());
    let out = run.path().join("r");
    let output = as_outsider(
        &bin.join("wmr-stack"),
        &[
            "run",
            "--instance",
            &instance,
            "--duration",
            "1",
            "--out",
            out.to_str().unwrap(),
        ],
        &[("WMR_LOG", "warn")],
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    std::fs::remove_dir_all(&squatted).unwrap();
    assert!(!output.status.success(), "{stderr}");
    assert!(
        stderr.contains(&squatted.display().to_string())
            && stderr.contains("belongs to another user (uid 0, root)")
            && stderr.contains("777"),
        "{stderr}"
    );
    assert_eq!(stderr.trim().lines().count(), 1, "one line: {stderr}");
    assert!(!out.exists(), "nothing started");
}

/// Issue 11, case 10: with `$XDG_RUNTIME_DIR`, the IPC directory is `$XDG_RUNTIME_DIR/wmr-rt`;
/// a tool on an instance that does not run says so, creating nothing (no directory, no
/// `global_mgmt` segment left behind).
#[test]
fn tools_on_a_missing_instance_say_so_and_leave_nothing_behind() {
    let runtime = tempfile::tempdir().unwrap();
    let instance = format!("m{}", std::process::id());
    let output = Command::new(env!("CARGO_BIN_EXE_wmr-stack"))
        .args(["rearm", "--instance", &instance])
        .env("XDG_RUNTIME_DIR", runtime.path())
        .env_remove("WMR_IPC_DIR")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    let lock = runtime
        .path()
        .join("wmr-rt")
        .join(format!("wmr_{instance}.lock"));
    assert!(
        stderr.contains(&format!("instance {instance} is not running"))
            && stderr.contains(&lock.display().to_string()),
        "{stderr}"
    );
    let fault =
        Command::new(Path::new(env!("CARGO_BIN_EXE_wmr-stack")).with_file_name("wmr-fault"))
            .args(["--instance", &instance, "corrupt", "sensor", "--ticks", "5"])
            .env("XDG_RUNTIME_DIR", runtime.path())
            .env_remove("WMR_IPC_DIR")
            .output()
            .unwrap();
    assert!(!fault.status.success());
    assert!(
        String::from_utf8_lossy(&fault.stderr).contains("is not running"),
        "{fault:?}"
    );
    assert!(
        !runtime.path().join("wmr-rt").exists(),
        "no IPC directory created"
    );
    let prefix = format!("wmr_{instance}_");
    let left: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

/// A Foxglove client in plain Python (no package needed): connects with the Foxglove
/// subprotocol, sends one `setParameters` and prints the first `status` message it gets.
const SET_CLIENT_PY: &str = r#"
import base64, json, os, socket, struct, sys
port, params = int(sys.argv[1]), json.loads(sys.argv[2])
s = socket.create_connection(("127.0.0.1", port), timeout=10)
key = base64.b64encode(os.urandom(16)).decode()
s.sendall(("GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
           "Sec-WebSocket-Key: %s\r\nSec-WebSocket-Version: 13\r\n"
           "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n" % key).encode())
buf = b""
while b"\r\n\r\n" not in buf:
    buf += s.recv(4096)
buf = buf.split(b"\r\n\r\n", 1)[1]
def send_text(text):
    data, mask = text.encode(), os.urandom(4)
    head = bytes([0x81]) + (bytes([0x80 | len(data)]) if len(data) < 126 else bytes([0x80 | 126]) + struct.pack(">H", len(data)))
    s.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))
def read_exact(n):
    global buf
    while len(buf) < n:
        chunk = s.recv(65536)
        if not chunk:
            raise SystemExit("closed")
        buf += chunk
    out, buf = buf[:n], buf[n:]
    return out
send_text(json.dumps({"op": "setParameters", "id": "outsider", "parameters": params}))
while True:
    b0, b1 = read_exact(2)
    n = b1 & 0x7f
    if n == 126:
        n = struct.unpack(">H", read_exact(2))[0]
    elif n == 127:
        n = struct.unpack(">Q", read_exact(8))[0]
    payload = read_exact(n)
    if b0 & 0x0f == 1:
        message = json.loads(payload)
        if message.get("op") == "status":
            print(message["message"])
            break
"#;

/// The hostile trial of issue 27: another local user drives the robot through the monitor of a
/// stack that allows its owner to tune it. Every set is refused (the client is not the owner),
/// recorded with its uid and address, nothing changes, the robot keeps its normal speed.
#[test]
#[ignore = "needs root; run as root with `cargo test -- --ignored` (.ci/run does)"]
fn another_user_cannot_change_the_robot_through_the_monitor() {
    if let Some(why) = cannot_run() {
        panic!("cannot run here: {why}");
    }
    let outsider_uid = outsider_uid();
    let dir = tempfile::tempdir().unwrap();
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    let client = dir.path().join("set_client.py");
    std::fs::write(&client, SET_CLIENT_PY).unwrap();
    std::fs::set_permissions(&client, std::fs::Permissions::from_mode(0o644)).unwrap();
    let out = dir.path().join("run");
    let instance = format!("u{}-monitor", std::process::id());
    let port = wmr_test_support::free_port();
    let listen = format!("127.0.0.1:{port}");
    let monitor = ["--monitor", &listen, "--monitor-writes", "owner"];
    let mut stack = start_stack(
        &instance,
        &out,
        &[&["--duration", "6"], &monitor[..]].concat(),
    );
    // The monitor serves once it accepts a connection.
    let start = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(stack.try_wait().unwrap().is_none(), "the stack exited");
        assert!(start.elapsed() < Duration::from_secs(20), "no monitor");
        std::thread::sleep(Duration::from_millis(20));
    }
    let attack = r#"[{"name": "c", "value": [0.0, 0.0]}, {"name": "beta", "value": [0.0, 0.0]}]"#;
    // The system's Python (the outsider cannot enter root's home, where a pyenv would be).
    let python = Path::new("/usr/bin/python3");
    assert!(python.exists(), "cannot run here: no /usr/bin/python3");
    let output = as_outsider(
        python,
        &[client.to_str().unwrap(), &port.to_string(), attack],
        &[],
    );
    let said = String::from_utf8_lossy(&output.stdout);
    assert!(
        said.contains("refused, nothing applied")
            && said.contains(&format!("this client is uid {outsider_uid}")),
        "{said}{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let status = stack.wait().unwrap();
    assert!(status.success(), "the run tracked to its end");
    let events = std::fs::read_to_string(out.join("events.jsonl")).unwrap();
    assert!(!events.contains("\"ParameterChanged\""), "{events}");
    for key in ["c", "beta"] {
        let refusal = wmr_test_support::monitor_refusal_of(&events, key);
        assert!(
            refusal.contains(&format!("\"uid\":{outsider_uid}"))
                && refusal.contains("\"client\":\"127.0.0.1:"),
            "{refusal}"
        );
    }
    // The robot kept about the paper's speed: a run peaks near 0.31 m/s; the attack drove it to
    // 6 m/s. The bound leaves room for the catch-up after a host stall (a safe output, then the
    // reference ahead): 0.42 m/s was seen once in CI with no parameter changed (the events above
    // say so), on a host whose build ran 20 % slower than the day before. The run's own account
    // of its timing is in the message.
    let peak = wmr_test_support::peak_forward_speed_m_s(&out);
    let summary = std::fs::read_to_string(out.join("summary.json")).unwrap_or_default();
    let timing: serde_json::Value = serde_json::from_str(&summary).unwrap_or_default();
    assert!(
        peak < 0.5,
        "peak speed {peak} m/s; deadline misses {}, safe output ticks {}, stale output steps {}",
        timing["deadline_misses"],
        timing["safe_output_ticks"],
        timing["stale_output_steps"]
    );
}
