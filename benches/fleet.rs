//! `cargo bench --bench fleet`: what the Zenoh fleet costs and how it scales (docs/fleet.md).
//!
//! 1. One robot: a real stack (the paper scenario, realtime) and its `wmr-bridge` at the default
//!    rate; for `SECONDS` a Zenoh subscriber on `wmr/<robot>/**` counts the messages and payload
//!    bytes per key; the bytes on the loopback interface over the window (`/proc/net/dev`: the
//!    bridge's stream with Zenoh's framing, and the keep-alives both ways; iceoryx2 is shared
//!    memory, not loopback), the bridge's CPU time (utime + stime) and resident memory are read
//!    from `/proc`.
//! 2. A hundred robots: `wmr-fleet simulate --robots 100` publishes what 100 bridges would, and
//!    `wmr-fleet status --json` is timed (wall clock of the whole command) `RUNS` times.
//!
//! It starts the real processes, so build them first: `cargo build --release`. Arguments after
//! `--`: `SECONDS` (default 20) and `RUNS` (default 20).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use wmr_runtime::testing::free_port;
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

fn one_robot(seconds: f64) {
    let bins = bin_dir();
    let dir = tempfile::tempdir().expect("a temporary directory");
    let instance = format!("bench-fleet-{}", std::process::id());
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
    let mut bridge = Command::new(bins.join("wmr-bridge"))
        // The open mode: this measures the relay, and the reader below does not log in.
        .args([
            "--robot",
            robot,
            "--instance",
            &instance,
            "--no-multicast",
            "--open",
        ])
        .args(["--listen", &format!("tcp/127.0.0.1:{port}")])
        .env("WMR_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .expect("wmr-bridge starts");
    wait_for_line(&mut bridge, "ready");
    let bridge_pid = bridge.id();
    let _bridge = Stopped(bridge);
    let mut config = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v).expect("a valid Zenoh setting");
    };
    set(&mut config, "mode", "\"peer\"");
    set(&mut config, "scouting/multicast/enabled", "false");
    set(
        &mut config,
        "connect/endpoints",
        &format!("[\"tcp/127.0.0.1:{port}\"]"),
    );
    let session = zenoh::open(config).wait().expect("a Zenoh session");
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
        "one robot, default rate ({} Hz), {elapsed:.1} s:",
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
        let start = Instant::now();
        let output = Command::new(bins.join("wmr-fleet"))
            .args([
                "--no-multicast",
                "--open",
                "--connect",
                &format!("tcp/127.0.0.1:{port}"),
            ])
            .args(["status", "--json"])
            .env("WMR_LOG", "warn")
            .output()
            .expect("wmr-fleet status runs");
        times.push(start.elapsed().as_secs_f64() * 1e3);
        let rows: Vec<serde_json::Value> =
            serde_json::from_slice(&output.stdout).expect("status JSON");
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
    one_robot(seconds);
    hundred_robots(runs.max(1));
}
