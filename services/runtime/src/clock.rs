//! CLOCK_MONOTONIC time and absolute-deadline periodic waiting (`clock_nanosleep(TIMER_ABSTIME)`).

/// Current CLOCK_MONOTONIC time, ns. A syscall-free vDSO read; allocation-free.
#[inline]
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until CLOCK_MONOTONIC reaches `deadline_ns` (absolute; restarts after signals).
#[inline]
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                core::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// One wake-up of a [`PeriodicTimer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wake {
    /// Index of the period this wake-up serves (0 for the first).
    pub tick: u64,
    /// Its absolute deadline, ns.
    pub deadline_ns: u64,
    /// When the thread actually woke, ns.
    pub woke_ns: u64,
    /// Whole periods skipped since the previous wake-up (0 when on time).
    pub skipped: u64,
}

impl Wake {
    /// `woke - deadline`, ns (0 if early, which clock_nanosleep never is).
    pub fn latency_ns(&self) -> u64 {
        self.woke_ns.saturating_sub(self.deadline_ns)
    }
}

/// An absolute-deadline periodic timer: deadline k is `start + k * period`, never drifting.
///
/// Overrun policy: after a late wake-up that passed whole periods, the skipped deadlines are not
/// replayed; the next deadline is the first one still in the future, and `skipped` says how many
/// were passed over (never a burst of catch-up iterations).
#[derive(Debug, Clone)]
pub struct PeriodicTimer {
    start_ns: u64,
    period_ns: u64,
    next_tick: u64,
}

impl PeriodicTimer {
    /// A timer whose tick 0 is at `start_ns`.
    pub fn new(start_ns: u64, period_ns: u64) -> Self {
        Self {
            start_ns,
            period_ns: period_ns.max(1),
            next_tick: 0,
        }
    }

    /// Deadline of tick `k`, ns.
    pub fn deadline_of(&self, tick: u64) -> u64 {
        self.start_ns + tick * self.period_ns
    }

    /// Sleeps until the next deadline and returns the wake-up. Allocation-free.
    pub fn wait(&mut self) -> Wake {
        let tick = self.next_tick;
        let deadline_ns = self.deadline_of(tick);
        sleep_until_ns(deadline_ns);
        let woke_ns = monotonic_ns();
        // Skip every deadline already passed: the next one is the first in the future.
        let late_periods = woke_ns.saturating_sub(deadline_ns) / self.period_ns;
        self.next_tick = tick + 1 + late_periods;
        Wake {
            tick,
            deadline_ns,
            woke_ns,
            skipped: late_periods,
        }
    }

    /// The tick the next [`Self::wait`] will serve.
    pub fn next_tick(&self) -> u64 {
        self.next_tick
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deadlines_are_absolute_and_late_wakeups_skip_without_burst() {
        let period = 2_000_000;
        let mut timer = PeriodicTimer::new(monotonic_ns() + period, period);
        let first = timer.wait();
        assert_eq!(first.tick, 0);
        assert!(first.woke_ns >= first.deadline_ns);
        assert_eq!(timer.next_tick(), 1 + first.skipped);
        // Sleep through 5.5 periods past the next deadline: the next wake-up skips at least 5
        // of them instead of replaying them (a host stall can only make it skip more).
        let expected_tick = timer.next_tick();
        sleep_until_ns(timer.deadline_of(expected_tick) + 5 * period + period / 2);
        let late = timer.wait();
        assert_eq!(late.tick, expected_tick);
        assert!(late.skipped >= 5, "{late:?}");
        let next = timer.wait();
        assert_eq!(next.tick, late.tick + 1 + late.skipped);
        assert_eq!(next.deadline_ns, timer.deadline_of(next.tick));
    }
}
