//! The emulated device of a run whose `[drive] emulated_device = true`: `wmr-devsim KIND` started
//! before the stack, on a pseudo-terminal linked at the drive's port, and stopped after the
//! stack (the drive zeroes its outputs before it lets go of the port). Its true trajectory and its
//! own events land in the run directory (`device-truth.csv`, `device-events.jsonl`).

use std::io::BufRead;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::Context;
use wmr_drive::DriveKind;
use wmr_runtime::ProcessSetup;

/// The true trajectory of the emulated robot, in the run directory.
pub const TRUTH_FILE: &str = "device-truth.csv";

/// The emulated device's own events, in the run directory.
pub const EVENTS_FILE: &str = "device-events.jsonl";

/// A running emulated device.
pub struct EmulatedDevice {
    child: Child,
}

impl EmulatedDevice {
    /// Starts the device the scenario asks for, if any, and waits (at most
    /// `runtime.startup_timeout_s`) for its ready line: the port is linked then.
    pub fn start(setup: &ProcessSetup) -> anyhow::Result<Option<Self>> {
        let drive = &setup.scenario.drive;
        if !drive.emulated_device {
            return Ok(None);
        }
        let (kind, port) = match drive.kind {
            DriveKind::RoboClaw => ("roboclaw", drive.port()),
            DriveKind::Dynamixel => ("dynamixel", drive.port()),
            other => anyhow::bail!("no emulated device for drive.kind = {}", other.name()),
        };
        let port = port.context("the drive has no port")?;
        let run_dir = &setup.run_dir;
        let mut command = Command::new(wmr_runtime::sibling_binary("wmr-devsim")?);
        // An emulated device started with the run never outlives its launcher (a device that
        // must, for the watchdog tests, is started on its own).
        // SAFETY: prctl is async-signal-safe and the closure allocates nothing.
        unsafe {
            use std::os::unix::process::CommandExt;
            command.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM, 0, 0, 0) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let mut child = command
            .arg(kind)
            .arg("--config")
            .arg(run_dir.join(wmr_report::SCENARIO_FILE))
            .arg("--link")
            .arg(port)
            .arg("--truth")
            .arg(run_dir.join(TRUTH_FILE))
            .arg("--events")
            .arg(run_dir.join(EVENTS_FILE))
            .stdout(Stdio::piped())
            .spawn()
            .context("starting wmr-devsim")?;
        let stdout = child.stdout.take().context("wmr-devsim's output")?;
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut line = String::new();
            let _ = std::io::BufReader::new(stdout).read_line(&mut line);
            let _ = ready_tx.send(line);
        });
        let timeout = Duration::from_secs_f64(setup.scenario.runtime.startup_timeout_s);
        let mut device = Self { child };
        match ready_rx.recv_timeout(timeout) {
            Ok(line) if line.starts_with("wmr-devsim:") => {
                tracing::info!("{}", line.trim_end());
                Ok(Some(device))
            }
            Ok(line) => {
                device.stop();
                anyhow::bail!(
                    "wmr-devsim {kind} did not start: {}",
                    if line.is_empty() {
                        "it exited (see its log above)"
                    } else {
                        line.trim_end()
                    }
                )
            }
            Err(_) => {
                device.stop();
                anyhow::bail!("wmr-devsim {kind} was not ready within {timeout:?}")
            }
        }
    }

    /// Stops the device (SIGTERM, then SIGKILL after a second) and reaps it.
    pub fn stop(&mut self) {
        if let Ok(pid) = libc::pid_t::try_from(self.child.id()) {
            // SAFETY: a signal to our own child.
            unsafe { libc::kill(pid, libc::SIGTERM) };
        }
        for _ in 0..100 {
            if matches!(self.child.try_wait(), Ok(Some(_))) {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for EmulatedDevice {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            self.stop();
        }
    }
}

/// With an emulated device: the odometry against the device's true path
/// ([`wmr_rundir::records::OdometryCheck`]: across the path, and at equal times from the
/// recording's sensor samples, whose publish times and the truth's `mono_ns` share
/// CLOCK_MONOTONIC), added to `summary.json` as `odometry`; the true pose at each row's tick is
/// added to `trajectory.csv` beside the estimate (`x_true`, `y_true`, `phi_true`) and to
/// `run.mcap` as `/device/truth` beside `/robot/pose`; the velocity errors' IAE on the true
/// velocities too. Nothing when the run has no device truth or no trajectory.
pub fn record_odometry_check(
    run_dir: &std::path::Path,
) -> anyhow::Result<Option<wmr_rundir::records::OdometryCheck>> {
    let truth_path = run_dir.join(TRUTH_FILE);
    let trajectory_path = run_dir.join("trajectory.csv");
    let summary_path = run_dir.join(wmr_rundir::records::SUMMARY_FILE);
    if !truth_path.exists() || !trajectory_path.exists() || !summary_path.exists() {
        return Ok(None);
    }
    let truth = columns(&truth_path, ["x_m", "y_m", "v_m_s", "w_rad_s"])?;
    let estimate = columns(&trajectory_path, ["x", "y", "v", "w"])?;
    let Some(check) = wmr_rundir::records::OdometryCheck::of(&estimate, &truth) else {
        return Ok(None);
    };
    // Equal times: each recorded sensor sample against the truth at its publish time.
    let timed = columns(
        &truth_path,
        ["mono_ns", "x_m", "y_m", "phi_rad", "v_m_s", "w_rad_s"],
    )?;
    let samples = wmr_rundir::mcap_log::McapRun::read_run(run_dir)
        .and_then(|run| run.sensor())
        .with_context(|| format!("reading the sensor samples of {}", run_dir.display()))?;
    let mut true_at_tick = std::collections::BTreeMap::new();
    let mut pairs = Vec::with_capacity(samples.len());
    for (_, sample) in &samples {
        if let Some(truth) = truth_at(&timed, sample.header.stamp_ns as f64) {
            true_at_tick.insert(sample.tick, truth);
            pairs.push((sample.pose, [truth[0], truth[1], truth[2]]));
        }
    }
    // The velocity errors' IAE on the true velocities (the controller's own IAE is on the
    // measured, quantised ones): each row's virtual velocities against the truth at its tick.
    let commanded = columns(&trajectory_path, ["t", "v_c", "w_c"])?;
    let period_s = commanded
        .windows(2)
        .map(|w| w[1][0] - w[0][0])
        .find(|dt| *dt > 0.0)
        .unwrap_or(0.0);
    let mut true_iae = [0.0; 2];
    for [t, v_c, w_c] in &commanded {
        let tick = if period_s > 0.0 {
            (t / period_s).round() as u64
        } else {
            0
        };
        if let Some(truth) = true_at_tick.get(&tick) {
            true_iae[0] += period_s * (v_c - truth[3]).abs();
            true_iae[1] += period_s * (w_c - truth[4]).abs();
        }
    }
    let mut check = check.with_equal_time(&pairs);
    check.true_velocity_iae = (!true_at_tick.is_empty()).then_some(true_iae);
    add_true_pose(&trajectory_path, &true_at_tick)?;
    // And in the recording, at the rate of its pose views (one file: a split recording keeps
    // the truth in trajectory.csv only).
    let segments = wmr_rundir::mcap_log::segments_in(run_dir)
        .with_context(|| format!("listing the recording of {}", run_dir.display()))?;
    if let [(_, recording)] = segments.as_slice() {
        let view_ns = (1e9 / wmr_rundir::mcap_log::VIEW_RATE_HZ) as u64;
        let mut next_ns = 0;
        let mut truth = Vec::new();
        for (log_time, sample) in &samples {
            if *log_time >= next_ns
                && let Some(state) = true_at_tick.get(&sample.tick)
            {
                truth.push((*log_time, [state[0], state[1], state[2]]));
                next_ns = (log_time / view_ns + 1) * view_ns;
            }
        }
        wmr_rundir::mcap_log::add_device_truth(recording, &truth)
            .with_context(|| format!("adding the device's truth to {}", recording.display()))?;
    }
    let text = std::fs::read_to_string(&summary_path)
        .with_context(|| format!("reading {}", summary_path.display()))?;
    let mut summary: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("parsing {}", summary_path.display()))?;
    if let Some(object) = summary.as_object_mut() {
        object.insert("odometry".to_owned(), serde_json::to_value(check)?);
    }
    std::fs::write(
        &summary_path,
        serde_json::to_string_pretty(&summary)? + "\n",
    )
    .with_context(|| format!("writing {}", summary_path.display()))?;
    Ok(Some(check))
}

/// The true state `[x, y, phi, v, w]` at `mono_ns`, interpolated between the rows `[mono_ns,
/// x, y, phi, v, w]` around it (in time order); `None` outside them.
fn truth_at(rows: &[[f64; 6]], mono_ns: f64) -> Option<[f64; 5]> {
    let after = rows.partition_point(|row| row[0] < mono_ns);
    let (Some(a), Some(b)) = (rows.get(after.checked_sub(1)?), rows.get(after)) else {
        return None;
    };
    let span = b[0] - a[0];
    let t = if span > 0.0 {
        (mono_ns - a[0]) / span
    } else {
        0.0
    };
    let lerp = |i: usize| a[i] + t * (b[i] - a[i]);
    // The heading the short way round.
    let dphi = (b[3] - a[3] + core::f64::consts::PI).rem_euclid(core::f64::consts::TAU)
        - core::f64::consts::PI;
    Some([lerp(1), lerp(2), a[3] + t * dphi, lerp(4), lerp(5)])
}

/// Rewrites `trajectory.csv` with `x_true, y_true, phi_true, v_true, w_true` after its columns
/// (empty for a row whose tick has no truth), through a temporary file renamed over it.
fn add_true_pose(
    path: &std::path::Path,
    true_at_tick: &std::collections::BTreeMap<u64, [f64; 5]>,
) -> anyhow::Result<()> {
    use std::io::Write as _;
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header = lines.next().unwrap_or_default();
    if header.split(',').any(|h| h == "x_true") {
        return Ok(());
    }
    let period_s = lines
        .clone()
        .take(2)
        .filter_map(|l| l.split(',').next()?.parse::<f64>().ok())
        .collect::<Vec<_>>()
        .windows(2)
        .map(|w| w[1] - w[0])
        .next()
        .filter(|dt| *dt > 0.0);
    let Some(period_s) = period_s else {
        return Ok(());
    };
    let temporary = path.with_extension("csv.tmp");
    let mut out = std::io::BufWriter::new(
        std::fs::File::create(&temporary)
            .with_context(|| format!("creating {}", temporary.display()))?,
    );
    writeln!(out, "{header},x_true,y_true,phi_true,v_true,w_true")?;
    for line in lines {
        let tick = line
            .split(',')
            .next()
            .and_then(|t| t.parse::<f64>().ok())
            .map(|t| (t / period_s).round() as u64);
        match tick.and_then(|k| true_at_tick.get(&k)) {
            Some([x, y, phi, v, w]) => writeln!(out, "{line},{x},{y},{phi},{v},{w}")?,
            None => writeln!(out, "{line},,,,,")?,
        }
    }
    out.flush()
        .with_context(|| format!("writing {}", temporary.display()))?;
    drop(out);
    std::fs::rename(&temporary, path).with_context(|| format!("replacing {}", path.display()))?;
    Ok(())
}

/// Columns of a CSV file with a header, as numbers (rows with a missing or bad cell skipped).
fn columns<const N: usize>(
    path: &std::path::Path,
    names: [&str; N],
) -> anyhow::Result<Vec<[f64; N]>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let mut index = [0usize; N];
    for (slot, name) in index.iter_mut().zip(names) {
        *slot = header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{} has no column {name}", path.display()))?;
    }
    Ok(lines
        .filter_map(|line| {
            let cells: Vec<&str> = line.split(',').collect();
            let mut row = [0.0; N];
            for (value, i) in row.iter_mut().zip(index) {
                *value = cells.get(i)?.parse().ok()?;
            }
            Some(row)
        })
        .collect())
}
