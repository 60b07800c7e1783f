//! What the drive tests against the emulated devices share: a device served on a
//! pseudo-terminal, and ticks of a drive against it.

use std::time::{Duration, Instant};

use wmr_devsim::pty::PtyDevice;
use wmr_devsim::{DeviceEvent, EmulatedDevice};
use wmr_drive::{Drive, DriveError, DriveReading};

/// An emulated device served on a pseudo-terminal, and its port.
pub struct Bench {
    device: PtyDevice,
    /// The pseudo-terminal's path: the drive's port.
    pub port: String,
}

impl Bench {
    /// Serves `device` on a new pseudo-terminal.
    pub fn serve(device: impl EmulatedDevice) -> Self {
        let device = PtyDevice::start(device).expect("a pty");
        let port = device.port().to_owned();
        Self { device, port }
    }

    /// Stops the device (its pseudo-terminal closes) and returns its events.
    pub fn finish(self) -> Vec<DeviceEvent> {
        self.device.finish()
    }
}

/// CLOCK_MONOTONIC, ns (the drives' deadlines).
pub fn now_ns() -> u64 {
    wmr_drive::bus::now_ns()
}

/// Budget of a test tick's write and read, ns: generous, the point is what moves, not how fast
/// the device thread answers (it runs unprivileged, beside whatever else runs).
const TICK_BUDGET_NS: u64 = 50_000_000;

/// One tick `tick` of `volts` on both wheels: written, a `period` later read.
pub fn tick<D: Drive>(
    drive: &mut D,
    tick: u64,
    volts: [f64; 2],
    period: Duration,
) -> Result<DriveReading, DriveError> {
    drive
        .write(volts, now_ns() + TICK_BUDGET_NS)
        .expect("written");
    std::thread::sleep(period);
    drive.read(tick, now_ns() + TICK_BUDGET_NS)
}

/// Ticks of `volts` on both wheels every `period` for `duration`; the last reading.
pub fn drive_for<D: Drive>(
    drive: &mut D,
    volts: [f64; 2],
    period: Duration,
    duration: Duration,
) -> DriveReading {
    let begun = Instant::now();
    let mut reading = *drive.last();
    while begun.elapsed() < duration {
        reading = tick(drive, reading.tick + 1, volts, period).expect("read");
    }
    reading
}

/// Ticks of `volts` every `period` until a read fails (within 2 s, else the test fails): its
/// error.
pub fn drive_until_error<D: Drive>(drive: &mut D, volts: [f64; 2], period: Duration) -> DriveError {
    let begun = Instant::now();
    let mut next = drive.last().tick;
    loop {
        assert!(
            begun.elapsed() < Duration::from_secs(2),
            "no error reported"
        );
        next += 1;
        if let Err(error) = tick(drive, next, volts, period) {
            return error;
        }
    }
}
