//! A serial bus with deadlines: the port is opened, configured and locked with the `serialport`
//! crate (raw mode, the baud rate, `TIOCEXCL` so that no second process opens it, and an
//! exclusive `flock`, which holds root back too), then every
//! exchange in the loop goes through its file descriptor with `poll` and `read`/`write`
//! (`rustix`: one syscall each, no allocation, the error a copyable `Errno`): a request written
//! whole and its reply read whole before an absolute deadline on CLOCK_MONOTONIC, or a
//! [`BusError`]. Nothing blocks past the deadline.

use std::os::fd::{AsRawFd, BorrowedFd};
use std::path::Path;

use rustix::event::{PollFd, PollFlags, Timespec, poll};
use rustix::io::Errno;

/// Why an exchange failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BusError {
    /// The deadline passed with `got` of the reply's bytes received.
    Timeout {
        /// Bytes of the reply that did arrive.
        got: usize,
    },
    /// The other end is gone (hang-up: a USB adapter unplugged, a pseudo-terminal closed).
    Closed,
    /// Another OS error (its number).
    Io(i32),
}

impl BusError {
    /// The drive's error for this failure of an exchange with `device` that had `budget_ns`.
    pub fn for_device(self, device: crate::DeviceName, budget_ns: u64) -> crate::DriveError {
        match self {
            Self::Timeout { .. } => crate::DriveError::Timeout {
                device,
                budget_us: budget_ns / 1000,
            },
            Self::Closed => crate::DriveError::PortClosed { device },
            Self::Io(errno) => crate::DriveError::Io { device, errno },
        }
    }

    /// An OS error on the port: EIO (a hung-up line: the adapter or the pseudo-terminal gone)
    /// and ENXIO / ENODEV (the device removed) are [`Self::Closed`].
    fn of(errno: Errno) -> Self {
        match errno {
            Errno::IO | Errno::NXIO | Errno::NODEV => Self::Closed,
            other => Self::Io(other.raw_os_error()),
        }
    }
}

/// Why the port could not be opened; every message names the port and says what to do.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// No such device.
    #[error("serial port {port}: no such device (is it plugged in? `ls -l /dev/serial/by-id/`)")]
    Missing {
        /// The port's path.
        port: String,
    },
    /// The user may not open it.
    #[error(
        "serial port {port}: permission denied (add the user to the port's group, usually `dialout`: `sudo usermod -aG dialout $USER`, then log in again)"
    )]
    PermissionDenied {
        /// The port's path.
        port: String,
    },
    /// Another process has it open, exclusively.
    #[error(
        "serial port {port}: busy (another process holds it open exclusively: `fuser -v {port}`)"
    )]
    Busy {
        /// The port's path.
        port: String,
    },
    /// Any other failure.
    #[error("serial port {port}: {message}")]
    Other {
        /// The port's path.
        port: String,
        /// What the OS or the crate said.
        message: String,
    },
}

/// An open, exclusively locked serial port.
#[derive(Debug)]
pub struct BusPort {
    port: serialport::TTYPort,
    /// Time of one byte on the wire (start bit, 8 data bits, stop bit), ns.
    byte_ns: u64,
}

impl BusPort {
    /// Opens `path` at `baud` (8N1, raw, no flow control), locked against other openers, with
    /// its stale input discarded.
    pub fn open(path: &Path, baud: u32) -> Result<Self, OpenError> {
        let port = path.display().to_string();
        if !path.exists() {
            return Err(OpenError::Missing { port });
        }
        if let Err(error) = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
        {
            return Err(match error.kind() {
                std::io::ErrorKind::PermissionDenied => OpenError::PermissionDenied { port },
                std::io::ErrorKind::NotFound => OpenError::Missing { port },
                _ if error.raw_os_error() == Some(Errno::BUSY.raw_os_error()) => {
                    OpenError::Busy { port }
                }
                _ => OpenError::Other {
                    port,
                    message: error.to_string(),
                },
            });
        }
        // Exclusive by default: serialport takes TIOCEXCL and an exclusive flock (which holds
        // root back too); failing the lock is its `NoDevice`.
        let opened = serialport::new(port.clone(), baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .open_native()
            .map_err(|e| match e.kind() {
                serialport::ErrorKind::NoDevice => OpenError::Busy { port: port.clone() },
                _ => OpenError::Other {
                    port: port.clone(),
                    message: e.to_string(),
                },
            })?;
        use serialport::SerialPort as _;
        opened
            .clear(serialport::ClearBuffer::All)
            .map_err(|e| OpenError::Other {
                port,
                message: e.to_string(),
            })?;
        Ok(Self {
            port: opened,
            byte_ns: Self::byte_time_ns(baud),
        })
    }

    /// Time of one byte at `baud` (10 bits: start, 8 data, stop), ns.
    pub const fn byte_time_ns(baud: u32) -> u64 {
        10 * 1_000_000_000 / baud as u64
    }

    /// Time of one byte on this port's wire, ns.
    pub fn byte_ns(&self) -> u64 {
        self.byte_ns
    }

    fn fd(&self) -> BorrowedFd<'_> {
        // SAFETY: the descriptor is the port's, open for as long as `self.port` lives, and the
        // borrow cannot outlive `&self` (serialport 4 implements `AsRawFd` but not `AsFd`).
        unsafe { BorrowedFd::borrow_raw(self.port.as_raw_fd()) }
    }

    /// Drops whatever was received and not read (a late reply to an earlier request).
    pub fn discard_input(&mut self) -> Result<(), BusError> {
        rustix::termios::tcflush(self.fd(), rustix::termios::QueueSelector::IFlush)
            .map_err(BusError::of)
    }

    /// Writes `request` whole, then reads `reply.len()` bytes, all before `deadline_ns`
    /// (CLOCK_MONOTONIC). Input left from earlier exchanges is dropped first. Allocation-free.
    pub fn exchange(
        &mut self,
        request: &[u8],
        reply: &mut [u8],
        deadline_ns: u64,
    ) -> Result<(), BusError> {
        self.discard_input()?;
        self.send(request, deadline_ns)?;
        self.receive(reply, deadline_ns)
    }

    /// Writes `request` whole before `deadline_ns`. Allocation-free.
    pub fn send(&mut self, request: &[u8], deadline_ns: u64) -> Result<(), BusError> {
        let mut written = 0;
        while written < request.len() {
            self.wait(PollFlags::OUT, deadline_ns)
                .map_err(|e| match e {
                    BusError::Timeout { .. } => BusError::Timeout { got: 0 },
                    other => other,
                })?;
            match rustix::io::write(self.fd(), &request[written..]) {
                Ok(n) => written += n,
                Err(Errno::AGAIN) | Err(Errno::INTR) => {}
                Err(e) => return Err(BusError::of(e)),
            }
        }
        Ok(())
    }

    /// Reads exactly `reply.len()` bytes before `deadline_ns`. Allocation-free.
    pub fn receive(&mut self, reply: &mut [u8], deadline_ns: u64) -> Result<(), BusError> {
        let mut got = 0;
        while got < reply.len() {
            self.wait(PollFlags::IN, deadline_ns).map_err(|e| match e {
                BusError::Timeout { .. } => BusError::Timeout { got },
                other => other,
            })?;
            match rustix::io::read(self.fd(), &mut reply[got..]) {
                Ok(0) => return Err(BusError::Closed),
                Ok(n) => got += n,
                Err(Errno::AGAIN) | Err(Errno::INTR) => {}
                Err(e) => return Err(BusError::of(e)),
            }
        }
        Ok(())
    }

    /// Waits until the port is ready for `flags`, at most until `deadline_ns`.
    fn wait(&self, flags: PollFlags, deadline_ns: u64) -> Result<(), BusError> {
        loop {
            let now = now_ns();
            if now >= deadline_ns {
                return Err(BusError::Timeout { got: 0 });
            }
            let left = deadline_ns - now;
            let timeout = Timespec {
                tv_sec: (left / 1_000_000_000) as i64,
                tv_nsec: (left % 1_000_000_000) as i64,
            };
            let fd = self.fd();
            let mut fds = [PollFd::new(&fd, flags)];
            match poll(&mut fds, Some(&timeout)) {
                Ok(0) => {}
                Ok(_) => {
                    let revents = fds[0].revents();
                    if revents.intersects(flags) {
                        return Ok(());
                    }
                    if revents.intersects(PollFlags::HUP | PollFlags::ERR | PollFlags::NVAL) {
                        return Err(BusError::Closed);
                    }
                }
                Err(Errno::INTR) => {}
                Err(e) => return Err(BusError::of(e)),
            }
        }
    }
}

/// CLOCK_MONOTONIC now, ns (the clock of the loops' deadlines).
pub fn now_ns() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}
