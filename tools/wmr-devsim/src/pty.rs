//! A device served on a fresh pseudo-terminal by a thread of this process: what the tests and
//! the benchmarks open a drive on (the `wmr-devsim` binary has its own loop, with the true
//! trajectory, the events file and the unplugging).

use std::io::{Read, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serialport::SerialPort;

use crate::{DeviceEvent, EmulatedDevice};

/// How long the service waits for a host while none has the port open, s.
const IDLE_STEP_S: f64 = 0.001;

/// One step of a device's service: its robot brought to `now_s`, then the bytes `received`
/// taken; what it answers is in `reply` (cleared first).
pub fn serve<D: EmulatedDevice + ?Sized>(
    device: &mut D,
    now_s: f64,
    received: &[u8],
    reply: &mut Vec<u8>,
) {
    device.advance_to(now_s);
    reply.clear();
    for byte in received {
        device.on_byte(now_s, *byte, reply);
    }
}

/// An emulated device answering on a pseudo-terminal until [`PtyDevice::finish`].
#[derive(Debug)]
pub struct PtyDevice {
    port: String,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<Vec<DeviceEvent>>>,
}

impl PtyDevice {
    /// Serves `device` on a new pseudo-terminal; the drive opens [`Self::port`].
    pub fn start<D: EmulatedDevice>(mut device: D) -> std::io::Result<Self> {
        let (mut master, slave) = serialport::TTYPort::pair().map_err(std::io::Error::other)?;
        let port = slave
            .name()
            .ok_or_else(|| std::io::Error::other("unnamed"))?;
        // The drive opens it by name, exclusively: this end lets go of it.
        drop(slave);
        master
            .set_timeout(Duration::from_millis(1))
            .map_err(std::io::Error::other)?;
        let stop = Arc::new(AtomicBool::new(false));
        let stopping = Arc::clone(&stop);
        let thread = std::thread::spawn(move || {
            let started = Instant::now();
            let mut events = Vec::new();
            let mut input = [0u8; 256];
            let mut reply = Vec::new();
            while !stopping.load(Ordering::Relaxed) {
                let got = match master.read(&mut input) {
                    Ok(n) => n,
                    Err(e) if e.kind() == std::io::ErrorKind::TimedOut => 0,
                    // A hang-up while no drive has the other end open: wait a step.
                    Err(_) => {
                        std::thread::sleep(Duration::from_secs_f64(IDLE_STEP_S));
                        0
                    }
                };
                let now_s = started.elapsed().as_secs_f64();
                serve(&mut device, now_s, &input[..got], &mut reply);
                if !reply.is_empty() {
                    let _ = master.write_all(&reply);
                }
                events.extend(device.take_events());
            }
            events
        });
        Ok(Self {
            port,
            stop,
            thread: Some(thread),
        })
    }

    /// The pseudo-terminal's path.
    pub fn port(&self) -> &str {
        &self.port
    }

    /// Stops the device (its pseudo-terminal closes) and returns its events.
    pub fn finish(mut self) -> Vec<DeviceEvent> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_default()
    }
}

impl Drop for PtyDevice {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}
