//! `cargo bench --bench fleet`: what the Zenoh fleet costs and how it scales (docs/fleet.md).
//!
//! 1. One robot: a real stack (the paper scenario, realtime) and its `wmr-bridge` at the default
//!    rate; for `SECONDS` a Zenoh subscriber on `wmr/<robot>/**` counts the messages and payload
//!    bytes per key; the bytes on the loopback interface over the window (`/proc/net/dev`: the
//!    bridge's stream with Zenoh's framing, and the keep-alives both ways; iceoryx2 is shared
//!    memory, not loopback), the bridge's CPU time (utime + stime) and resident memory are read
//!    from `/proc`.
//!    The same three ways: the open mode, authenticated reading (user-password login and
//!    access control, the default), and authenticated over mutual TLS (certificates made with
//!    the openssl command); in each, `wmr-fleet status --json` against the one robot is timed
//!    (wall clock of the whole command: the login's cost per connection) `RUNS` times.
//! 2. A hundred robots: `wmr-fleet simulate --robots 100` publishes what 100 bridges would, and
//!    `wmr-fleet status --json` is timed (wall clock of the whole command) `RUNS` times.
//!
//! It starts the real processes, so build them first: `cargo build --release`. Arguments after
//! `--`: `SECONDS` (default 20) and `RUNS` (default 20).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use wmr_test_support::free_port;
use zenoh::Wait;

fn bin_dir() -> PathBuf {
    // The binaries live in target/release, two levels above this bench's executable.
    std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent()?.parent().map(Path::to_path_buf))
        .unwrap_or_else(|| PathBuf::from("target/release"))
}

struct Stopped(Child);

impl Drop for Stopped {
    fn drop(&mut self) {
        // SAFETY: kill(2) on this bench's own child.
        unsafe { libc::kill(self.0.id() as libc::pid_t, libc::SIGINT) };
        let _ = self.0.wait();
    }
}

/// utime + stime of `pid`, s.
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let after = stat.rsplit_once(')').map_or("", |(_, rest)| rest);
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|f| f.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    // SAFETY: sysconf cannot fail for _SC_CLK_TCK.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    (ticks(11) + ticks(12)) / hz
}

fn proc_field(pid: u32, file: &str, key: &str) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/{file}"))
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix(key)?.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

fn wait_for_line(child: &mut Child, contains: &str) {
    let stdout = child.stdout.take().expect("piped stdout");
    let mut line = String::new();
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("a ready line");
    assert!(line.contains(contains), "{line}");
}

/// How the one robot's bridge is read.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Reading {
    /// `--open`: no login.
    Open,
    /// The default: a user-password login, default-deny access control.
    Authenticated,
    /// Authenticated, over mutual TLS.
    Tls,
}

/// Writes `text` to `path`, mode 600 (a users or password file the bridge takes).
fn write_secret(path: &Path, text: &str) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::write(path, text).expect("writing a secret");
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).expect("mode 600");
}

/// `--tls-ca`, `--tls-cert` and `--tls-key` of `files` (the bridge's and the fleet tool's).
fn tls_options(command: &mut Command, files: &wmr_fleet::TlsFiles) {
    command
        .arg("--tls-ca")
        .arg(&files.ca)
        .arg("--tls-cert")
        .arg(&files.certificate)
        .arg("--tls-key")
        .arg(&files.private_key);
}

fn one_robot(seconds: f64, runs: usize, reading: Reading) {
    let bins = bin_dir();
    let dir = tempfile::tempdir().expect("a temporary directory");
    let in_dir = |name: &str| dir.path().join(name);
    let (user, password) = ("bench-reader", "bench-password");
    write_secret(&in_dir("users"), &format!("{user}:{password}\n"));
    write_secret(&in_dir("password"), &format!("{password}\n"));
    let tls = (reading == Reading::Tls).then(|| {
        wmr_test_support::certificates(dir.path(), "bench-ca", &["bridge", user]);
        (
            wmr_fleet::TlsFiles {
                ca: in_dir("bench-ca.pem"),
                certificate: in_dir("bridge.pem"),
                private_key: in_dir("bridge.key"),
            },
            wmr_fleet::TlsFiles {
                ca: in_dir("bench-ca.pem"),
                certificate: in_dir(&format!("{user}.pem")),
                private_key: in_dir(&format!("{user}.key")),
            },
        )
    });
    let scheme = if tls.is_some() { "tls" } else { "tcp" };
    let instance = format!("bench-fleet-{}-{reading:?}", std::process::id());
    let robot = "bench-robot";
    let port = free_port();
    let _stack = Stopped(
        Command::new(bins.join("wmr-stack"))
            .args(["run", "--instance", &instance, "--log", "warn"])
            .args(["--duration", &(seconds + 10.0).to_string()])
            .arg("--run-dir")
            .arg(dir.path().join("run"))
            .stdout(Stdio::null())
            .spawn()
            .expect("wmr-stack starts"),
    );
    let endpoint = format!("{scheme}/127.0.0.1:{port}");
    let mut bridge = Command::new(bins.join("wmr-bridge"));
    bridge
        .args(["--robot", robot, "--instance", &instance, "--no-multicast"])
        .args(["--listen", &endpoint]);
    match reading {
        Reading::Open => {
            bridge.arg("--open");
        }
        Reading::Authenticated | Reading::Tls => {
            bridge.arg("--users").arg(in_dir("users"));
        }
    }
    if let Some((bridge_tls, _)) = &tls {
        tls_options(&mut bridge, bridge_tls);
    }
    let mut bridge = bridge
        .env("WMR_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .expect("wmr-bridge starts");
    wait_for_line(&mut bridge, "ready");
    let bridge_pid = bridge.id();
    let _bridge = Stopped(bridge);
    let network = wmr_fleet::NetworkConfig {
        mode: wmr_fleet::ZenohMode::Peer,
        listen: Vec::new(),
        connect: vec![endpoint.clone()],
        multicast_scouting: false,
        lease_ms: wmr_fleet::DEFAULT_LEASE_MS,
        tls: tls.as_ref().map(|(_, reader)| reader.clone()),
    };
    let credentials = (reading != Reading::Open).then(|| wmr_fleet::Credentials {
        user: user.to_owned(),
        password: password.to_owned(),
    });
    let session = wmr_fleet::fleet::open(&network, credentials.as_ref(), Duration::from_secs(5))
        .expect("the reading session");
    let subscriber = session
        .declare_subscriber(format!("wmr/{robot}/**"))
        .wait()
        .expect("a subscriber");
    // Wait for the stack to run: the first telemetry sample.
    let start = Instant::now();
    while subscriber
        .recv_timeout(Duration::from_millis(100))
        .ok()
        .flatten()
        .is_none_or(|s| !s.key_expr().as_str().ends_with("telemetry"))
    {
        assert!(start.elapsed() < Duration::from_secs(30), "no telemetry");
    }
    let (cpu0, loopback0) = (cpu_s(bridge_pid), loopback_bytes());
    let start = Instant::now();
    let mut per_key: std::collections::BTreeMap<String, (u64, u64)> = Default::default();
    while start.elapsed().as_secs_f64() < seconds {
        if let Ok(Some(sample)) = subscriber.recv_timeout(Duration::from_millis(50)) {
            let topic = sample
                .key_expr()
                .as_str()
                .rsplit('/')
                .next()
                .unwrap_or_default()
                .to_owned();
            let entry = per_key.entry(topic).or_default();
            entry.0 += 1;
            entry.1 += sample.payload().len() as u64;
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    let cpu = cpu_s(bridge_pid) - cpu0;
    let loopback = loopback_bytes().saturating_sub(loopback0);
    let rss_kb = proc_field(bridge_pid, "status", "VmRSS:");
    println!(
        "one robot, reading {reading:?}, default rate ({} Hz), {elapsed:.1} s:",
        wmr_fleet::bridge::DEFAULT_RATE_HZ
    );
    println!("| key | messages/s | payload bytes/s |");
    println!("|---|---|---|");
    let (mut messages, mut bytes) = (0, 0);
    for (key, (n, b)) in &per_key {
        println!(
            "| {key} | {:.1} | {:.0} |",
            *n as f64 / elapsed,
            *b as f64 / elapsed
        );
        messages += n;
        bytes += b;
    }
    println!(
        "| all | {:.1} | {:.0} |",
        messages as f64 / elapsed,
        bytes as f64 / elapsed
    );
    println!(
        "bridge: CPU {:.2} % of one core, RSS {} KiB; loopback {:.0} bytes/s",
        100.0 * cpu / elapsed,
        rss_kb,
        loopback as f64 / elapsed
    );
    drop(subscriber);
    let _ = session.close().wait();
    // The whole `wmr-fleet status` command against this one robot: a new session, its login
    // (and TLS handshake), both questions, the row.
    let mut times = Vec::new();
    for _ in 0..runs {
        let mut status = Command::new(bins.join("wmr-fleet"));
        status.args(["--no-multicast", "--connect", &endpoint]);
        match reading {
            Reading::Open => {
                status.arg("--open");
            }
            Reading::Authenticated | Reading::Tls => {
                status
                    .args(["--user", user, "--password-file"])
                    .arg(in_dir("password"));
            }
        }
        if let Some((_, reader)) = &tls {
            tls_options(&mut status, reader);
        }
        let (ms, rows) = timed_status(status, &["--expect", robot]);
        times.push(ms);
        assert!(
            rows.iter()
                .any(|r| r["robot"] == robot && r["alive"] == "up"),
            "{reading:?}: the robot is not up: {rows:?}"
        );
    }
    times.sort_by(f64::total_cmp);
    println!(
        "wmr-fleet status (the whole command, reading {reading:?}) over {runs} runs: p50 {:.0} \
         ms, max {:.0} ms",
        times[times.len() / 2],
        times[times.len() - 1]
    );
}

/// Runs `command` (a `wmr-fleet` with its connection and login options) as `status --json`
/// with `options`, the whole command timed: its wall time, ms, and its rows.
fn timed_status(mut command: Command, options: &[&str]) -> (f64, Vec<serde_json::Value>) {
    let start = Instant::now();
    let output = command
        .args(["status", "--json"])
        .args(options)
        .env("WMR_LOG", "warn")
        .output()
        .expect("wmr-fleet status runs");
    let ms = start.elapsed().as_secs_f64() * 1e3;
    let rows = serde_json::from_slice(&output.stdout).unwrap_or_else(|e| {
        panic!(
            "status JSON: {e}: {}",
            String::from_utf8_lossy(&output.stderr)
        )
    });
    (ms, rows)
}

/// Bytes received on the loopback interface so far (`/proc/net/dev`; what is sent on it is
/// received on it).
fn loopback_bytes() -> u64 {
    std::fs::read_to_string("/proc/net/dev")
        .unwrap_or_default()
        .lines()
        .find_map(|l| {
            l.trim()
                .strip_prefix("lo:")?
                .split_whitespace()
                .next()?
                .parse()
                .ok()
        })
        .unwrap_or(0)
}

fn hundred_robots(runs: usize) {
    let bins = bin_dir();
    let port = free_port();
    let mut simulate = Command::new(bins.join("wmr-fleet"))
        .args(["--no-multicast", "simulate", "--robots", "100"])
        .args(["--listen", &format!("tcp/127.0.0.1:{port}")])
        .env("WMR_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .expect("wmr-fleet simulate starts");
    wait_for_line(&mut simulate, "100 robots ready");
    let simulate_pid = simulate.id();
    let _simulate = Stopped(simulate);
    let cpu0 = cpu_s(simulate_pid);
    let started = Instant::now();
    let mut times = Vec::new();
    for _ in 0..runs {
        let mut status = Command::new(bins.join("wmr-fleet"));
        status.args([
            "--no-multicast",
            "--open",
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
        ]);
        let (ms, rows) = timed_status(status, &[]);
        times.push(ms);
        let up = rows.iter().filter(|r| r["alive"] == "up").count();
        assert_eq!(up, 100, "only {up} of 100 robots up");
    }
    let load_cpu = (cpu_s(simulate_pid) - cpu0) / started.elapsed().as_secs_f64();
    times.sort_by(f64::total_cmp);
    println!(
        "100 simulated robots: wmr-fleet status (the whole command) over {runs} runs: \
         p50 {:.0} ms, max {:.0} ms; all 100 up every time; the load generator used {:.1} % \
         of a core",
        times[times.len() / 2],
        times[times.len() - 1],
        100.0 * load_cpu
    );
}

fn main() {
    let numbers: Vec<f64> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let seconds = numbers.first().copied().unwrap_or(20.0);
    let runs = numbers.get(1).copied().unwrap_or(20.0) as usize;
    println!(
        "machine: {} CPUs, {}",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::fs::read_to_string("/proc/cpuinfo")
            .unwrap_or_default()
            .lines()
            .find_map(|l| l
                .strip_prefix("model name")?
                .split(':')
                .nth(1)
                .map(str::trim))
            .unwrap_or("unknown CPU")
            .to_owned()
    );
    for reading in [Reading::Open, Reading::Authenticated, Reading::Tls] {
        one_robot(seconds, runs.max(1), reading);
    }
    hundred_robots(runs.max(1));
}
