//! CLOCK_MONOTONIC time and absolute-deadline periodic waiting (`clock_nanosleep(TIMER_ABSTIME)`).

/// Current CLOCK_MONOTONIC time, ns. A syscall-free vDSO read; allocation-free.
#[inline]
pub fn monotonic_ns() -> u64 {
    clock_ns(libc::CLOCK_MONOTONIC)
}

/// `clock_gettime(clock)`, ns.
#[inline]
fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; the clocks used here always exist on Linux.
    unsafe { libc::clock_gettime(clock, &mut ts) };
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

/// CPU time the calling thread has used, ns.
#[inline]
pub fn thread_cpu_time_ns() -> u64 {
    clock_ns(libc::CLOCK_THREAD_CPUTIME_ID)
}

/// CPU time the calling process (all its threads) has used, ns.
pub fn process_cpu_time_ns() -> u64 {
    clock_ns(libc::CLOCK_PROCESS_CPUTIME_ID)
}

/// The CPU the calling thread runs on (`sched_getcpu`: glibc reads it from rseq or the vDSO, no
/// syscall, allocation-free); [`wmr_shared_types::UNKNOWN_CPU`] where the system does not say.
#[inline]
pub fn current_cpu() -> u32 {
    // SAFETY: sched_getcpu takes no argument and only returns a value.
    let cpu = unsafe { libc::sched_getcpu() };
    u32::try_from(cpu).unwrap_or(wmr_shared_types::UNKNOWN_CPU)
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
/// were passed over (never a burst of catch-up iterations). A deadline passed by less than one
/// period when the previous iteration ends is served at once, late: an iteration of 1.5 periods
/// of work runs about twice every three deadlines.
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

/// One overrun episode: consecutive loop iterations whose work exceeded the period.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OverrunEpisode {
    /// Tick of the first overrunning iteration.
    pub first_tick: u64,
    /// Iterations that overran.
    pub iterations: u64,
    /// Longest work of the episode, ns.
    pub max_work_ns: u64,
    /// It began within the loop's first [`START_UP_ITERATIONS`] iterations: the cold start (first
    /// touches of the loop's code, data and IPC pages), expected, and no fault.
    pub at_start: bool,
}

/// Iterations of a loop counted as its start-up for [`OverrunEpisode::at_start`].
pub const START_UP_ITERATIONS: u64 = 3;

/// Counts overruns (an iteration whose work, wake-up to publish, exceeded the period) and groups
/// consecutive ones into episodes, so that a loop reports one event per episode instead of one
/// per tick. The policy itself lives in [`PeriodicTimer`]: ticks whose deadline has passed are
/// skipped, never run in a burst. Allocation-free.
#[derive(Debug, Clone, Default)]
pub struct OverrunMonitor {
    total: u64,
    /// Iterations recorded (overrunning or not).
    iterations: u64,
    episode: Option<OverrunEpisode>,
}

impl OverrunMonitor {
    /// Overruns so far.
    pub fn total(&self) -> u64 {
        self.total
    }

    /// Records one iteration at `tick` that worked `work_ns` against `period_ns`. Returns the
    /// episode that this iteration ends (the first one that did not overrun after some that did).
    #[inline]
    pub fn record(&mut self, tick: u64, work_ns: u64, period_ns: u64) -> Option<OverrunEpisode> {
        self.iterations += 1;
        if work_ns > period_ns {
            self.total += 1;
            let at_start = self.iterations <= START_UP_ITERATIONS;
            let episode = self.episode.get_or_insert(OverrunEpisode {
                first_tick: tick,
                iterations: 0,
                max_work_ns: 0,
                at_start,
            });
            episode.iterations += 1;
            episode.max_work_ns = episode.max_work_ns.max(work_ns);
            None
        } else {
            self.episode.take()
        }
    }

    /// The episode still open at the end of a run, if any.
    pub fn finish(&mut self) -> Option<OverrunEpisode> {
        self.episode.take()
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

    #[test]
    fn overruns_are_counted_and_grouped_into_episodes() {
        let mut m = OverrunMonitor::default();
        assert_eq!(m.record(0, 500, 1000), None);
        assert_eq!(m.record(1, 1500, 1000), None);
        assert_eq!(m.record(3, 2500, 1000), None);
        let episode = m.record(5, 900, 1000).unwrap();
        assert_eq!(
            episode,
            OverrunEpisode {
                first_tick: 1,
                iterations: 2,
                max_work_ns: 2500,
                at_start: true,
            }
        );
        assert_eq!(m.total(), 2);
        assert_eq!(m.record(6, 900, 1000), None, "one report per episode");
        m.record(7, 1001, 1000);
        let last = m.finish().unwrap();
        assert_eq!(last.iterations, 1);
        assert!(!last.at_start, "the 6th iteration is past the start-up");
        assert_eq!(m.total(), 3);
    }
}
