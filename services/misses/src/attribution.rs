//! Miss attribution: was a loop's deadline miss the stack's doing or the machine's?
//!
//! Each loop sample says when the loop was due (`deadline_ns`), how late it woke
//! (`wakeup_latency_ns`), on which CPU (`wake_cpu`) and how many deadlines it has missed so far.
//! The canary of every CPU ([`crate::canary`]) says how late *it* woke for each of its 1 ms
//! deadlines. A loop that missed a deadline waited from `D` (its deadline) to `W` (its wake-up);
//! against the canary of the CPU it woke on, that wait is:
//!
//! - **own** when the canary ran during the wait: one of its deadlines at or after `D` woke on
//!   time (less than [`CANARY_LATE_NS`] late) and before `W - WAKE_SLACK_NS`. The CPU was there for the stack's priorities, and the stack (the
//!   other loop on that CPU, the process stopped, its own work) did not run the loop; a wait that
//!   the machine only ended (or began) is still the stack's;
//! - **outside** otherwise, when the canary, whose priority is above the loops', was itself held
//!   off the CPU until about the loop's wake-up: one of its deadlines before `W` woke at least
//!   [`CANARY_LATE_NS`] late and no earlier than `W - WAKE_SLACK_NS`. Something above both (the
//!   host stalling the vCPU, a higher-priority thread, the kernel) had the CPU all along;
//! - **unattributed** when neither shows: no canary deadline fell inside the wait (a wait of
//!   less than a canary period), no canary ran on that CPU, or its record never came.
//!
//! Pure bookkeeping, no I/O: the logger feeds it and publishes its verdicts as
//! `DeadlineMiss` events. A miss is judged once the canary of its CPU has reported a deadline
//! past the loop's wake-up, or after [`GIVE_UP_NS`] with what is known.

use std::collections::VecDeque;

use wmr_shared_types::{CanaryBatch, LoopTiming, MissCause, ProcessId, UNKNOWN_CPU};

pub use wmr_shared_types::CANARY_LATE_NS;

/// How far apart the canary's and the loop's wake-ups may be to be the same release of the CPU
/// (the canary runs first, then the loop: 200 us).
pub const WAKE_SLACK_NS: u64 = 200_000;

/// How long a miss waits for its canary's record before it is judged with what is known (2 s).
pub const GIVE_UP_NS: u64 = 2_000_000_000;

/// How much canary history is kept per CPU (10 s: far more than a record's delay).
const KEEP_NS: u64 = 10_000_000_000;

/// Misses waiting for their canary at most (beyond: judged with what is known).
const MAX_PENDING: usize = 4096;

/// A loop's wait for the CPU: due at `deadline_ns`, running again at `woke_ns`, on `cpu`, after
/// it had gone to sleep on `sleep_cpu`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoopWait {
    /// The loop.
    pub process: ProcessId,
    /// The loop's tick (plant tick, or the controller's step) of the late iteration.
    pub tick: u64,
    /// The CPU it woke on ([`UNKNOWN_CPU`] when not known).
    pub cpu: u32,
    /// The CPU it had gone to sleep on, where its timer was armed (the same as `cpu` for a
    /// pinned loop; [`UNKNOWN_CPU`] when not known).
    pub sleep_cpu: u32,
    /// Its deadline, CLOCK_MONOTONIC ns.
    pub deadline_ns: u64,
    /// Its wake-up, CLOCK_MONOTONIC ns.
    pub woke_ns: u64,
}

impl LoopWait {
    /// The known CPUs among its wake and sleep CPUs, each once.
    fn cpus(&self) -> impl Iterator<Item = u32> {
        let sleep = (self.sleep_cpu != self.cpu).then_some(self.sleep_cpu);
        [Some(self.cpu), sleep]
            .into_iter()
            .flatten()
            .filter(|cpu| *cpu != UNKNOWN_CPU)
    }

    /// How late the loop woke, ns.
    pub fn late_ns(&self) -> u64 {
        self.woke_ns.saturating_sub(self.deadline_ns)
    }
}

/// One CPU's canary wake-ups, `(deadline_ns, latency_ns)` in deadline order.
#[derive(Debug, Clone, Default)]
struct CpuTimeline {
    wakes: VecDeque<(u64, u64)>,
    period_ns: u64,
}

/// The canaries' recent wake-ups, per CPU.
#[derive(Debug, Clone, Default)]
pub struct CanaryTimeline {
    cpus: Vec<CpuTimeline>,
}

impl CanaryTimeline {
    /// Adds a batch (batches of one CPU arrive in deadline order).
    pub fn add(&mut self, batch: &CanaryBatch) {
        if batch.cpu == UNKNOWN_CPU || batch.period_ns == 0 {
            return;
        }
        let slot = batch.cpu as usize;
        if self.cpus.len() <= slot {
            self.cpus.resize_with(slot + 1, CpuTimeline::default);
        }
        let timeline = &mut self.cpus[slot];
        timeline.period_ns = batch.period_ns;
        for (deadline_ns, latency_ns) in batch.wakes() {
            if timeline
                .wakes
                .back()
                .is_none_or(|(last, _)| deadline_ns > *last)
            {
                timeline.wakes.push_back((deadline_ns, latency_ns));
            }
        }
        if let Some(&(newest, _)) = timeline.wakes.back() {
            while timeline
                .wakes
                .front()
                .is_some_and(|(oldest, _)| oldest + KEEP_NS < newest)
            {
                timeline.wakes.pop_front();
            }
        }
    }

    /// The last canary deadline known on `cpu`, ns.
    fn known_until(&self, cpu: u32) -> Option<u64> {
        self.cpus
            .get(cpu as usize)
            .and_then(|t| t.wakes.back())
            .map(|(deadline, _)| *deadline)
    }

    /// Whether the canaries of `wait`'s CPUs have reported past its wake-up.
    fn covers(&self, wait: &LoopWait) -> bool {
        wait.cpus().all(|cpu| {
            self.known_until(cpu)
                .is_some_and(|until| until >= wait.woke_ns)
        })
    }

    /// The verdict on `wait` from what is known of the canaries of the CPU it slept on and the
    /// one it woke on (see the module's rules): `outside` when either says so (an unpinned loop
    /// whose timer CPU was taken was released late, wherever it then ran), else `own` when
    /// either does.
    pub fn judge(&self, wait: &LoopWait) -> MissCause {
        let verdicts = || wait.cpus().map(|cpu| self.judge_on(cpu, wait));
        if verdicts().any(|v| v == MissCause::Outside) {
            MissCause::Outside
        } else if verdicts().any(|v| v == MissCause::Own) {
            MissCause::Own
        } else {
            MissCause::Unattributed
        }
    }

    /// The verdict on `wait` from the canary of `cpu` alone.
    fn judge_on(&self, cpu: u32, wait: &LoopWait) -> MissCause {
        let Some(timeline) = self.cpus.get(cpu as usize) else {
            return MissCause::Unattributed;
        };
        let (d, w) = (wait.deadline_ns, wait.woke_ns);
        // A canary held off over the wait has a deadline at most a period before `d`.
        let from = d.saturating_sub(2 * timeline.period_ns);
        let start = timeline
            .wakes
            .partition_point(|(deadline, _)| *deadline < from);
        let mut held_off = false;
        for &(deadline, latency) in timeline.wakes.range(start..) {
            if deadline >= w {
                break;
            }
            let woke = deadline + latency;
            // An on-time wake-up during the wait (a late one only says when the canary got
            // the CPU back, and its own run then delays the loop).
            if deadline >= d && latency < CANARY_LATE_NS && woke + WAKE_SLACK_NS < w {
                return MissCause::Own;
            }
            held_off |= latency >= CANARY_LATE_NS && woke + WAKE_SLACK_NS >= w;
        }
        if held_off {
            MissCause::Outside
        } else {
            MissCause::Unattributed
        }
    }
}

/// The logger's attribution: loop samples and canary batches in, verdicts out.
#[derive(Debug, Clone, Default)]
pub struct Attribution {
    timeline: CanaryTimeline,
    pending: VecDeque<LoopWait>,
    /// `deadline_misses_total` last seen per loop (plant, controller).
    misses_seen: [Option<u64>; 2],
}

impl Attribution {
    /// Reads a loop sample's timing: a sample whose `deadline_misses_total` grew is a miss to
    /// judge. Samples without a measured deadline (lockstep mode, a stopping sample) are ignored.
    pub fn observe(&mut self, process: ProcessId, tick: u64, timing: &LoopTiming) {
        let slot = match process {
            ProcessId::Plant => 0,
            ProcessId::Controller => 1,
            _ => return,
        };
        let total = timing.deadline_misses_total;
        let seen = self.misses_seen[slot].replace(total);
        // A restarted loop counts from 0 again.
        let missed = match seen {
            Some(before) if total >= before => total > before,
            _ => total > 0 && seen.is_some(),
        };
        if missed && timing.deadline_ns != 0 {
            if self.pending.len() >= MAX_PENDING {
                self.pending.pop_front();
            }
            self.pending.push_back(LoopWait {
                process,
                tick,
                cpu: timing.wake_cpu,
                sleep_cpu: timing.sleep_cpu,
                deadline_ns: timing.deadline_ns,
                woke_ns: timing.deadline_ns + timing.wakeup_latency_ns,
            });
        }
    }

    /// Adds a canary batch.
    pub fn add_canary(&mut self, batch: &CanaryBatch) {
        self.timeline.add(batch);
    }

    /// Judges every pending miss whose canary has reported past its wake-up, or that has waited
    /// [`GIVE_UP_NS`] (at `now_ns`), handing each to `each`.
    pub fn judge_ready(&mut self, now_ns: u64, mut each: impl FnMut(&LoopWait, MissCause)) {
        let timeline = &self.timeline;
        self.pending.retain(|wait| {
            if timeline.covers(wait) || wait.woke_ns + GIVE_UP_NS <= now_ns {
                each(wait, timeline.judge(wait));
                false
            } else {
                true
            }
        });
    }

    /// Judges every pending miss with what is known (the run is over).
    pub fn finish(&mut self, mut each: impl FnMut(&LoopWait, MissCause)) {
        for wait in self.pending.drain(..) {
            each(&wait, self.timeline.judge(&wait));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmr_shared_types::{CANARY_BATCH_WAKES, CANARY_PERIOD_NS};

    const MS: u64 = 1_000_000;

    /// Canary batches of `cpu` from `from_ns` for `wakes` deadlines; `latency(deadline)` gives
    /// each wake-up's latency.
    fn canary(
        timeline: &mut CanaryTimeline,
        cpu: u32,
        from_ns: u64,
        wakes: usize,
        latency: impl Fn(u64) -> u64,
    ) {
        let mut first = from_ns;
        let mut left = wakes;
        while left > 0 {
            let n = left.min(CANARY_BATCH_WAKES);
            let mut batch = CanaryBatch {
                cpu,
                wakes: n as u32,
                period_ns: CANARY_PERIOD_NS,
                first_deadline_ns: first,
                ..CanaryBatch::default()
            };
            for i in 0..n {
                batch.wakeup_latency_ns[i] = latency(first + i as u64 * CANARY_PERIOD_NS);
            }
            timeline.add(&batch);
            first += n as u64 * CANARY_PERIOD_NS;
            left -= n;
        }
    }

    fn wait(cpu: u32, deadline_ns: u64, woke_ns: u64) -> LoopWait {
        LoopWait {
            process: ProcessId::Controller,
            tick: 0,
            cpu,
            sleep_cpu: cpu,
            deadline_ns,
            woke_ns,
        }
    }

    /// The CPU taken from `stall_from` to `stall_to`: a canary deadline inside wakes at its end.
    fn stalled(stall_from: u64, stall_to: u64) -> impl Fn(u64) -> u64 {
        move |deadline| {
            if (stall_from..stall_to).contains(&deadline) {
                stall_to - deadline + 3_000
            } else {
                20_000
            }
        }
    }

    #[test]
    fn a_loop_stopped_while_its_canary_ran_on_time_is_own() {
        let mut timeline = CanaryTimeline::default();
        canary(&mut timeline, 1, 1000 * MS, 100, |_| 25_000);
        // SIGSTOP for 20 ms: due at 1020.2 ms, woke at 1040.5 ms.
        let w = wait(1, 1020 * MS + 200_000, 1040 * MS + 500_000);
        assert_eq!(timeline.judge(&w), MissCause::Own);
    }

    #[test]
    fn a_loop_whose_cpu_was_taken_from_both_is_outside() {
        let mut timeline = CanaryTimeline::default();
        // A SCHED_FIFO 99 load on CPU 1 from 1019.7 ms to 1040 ms.
        let (from, to) = (1019 * MS + 700_000, 1040 * MS);
        canary(&mut timeline, 1, 1000 * MS, 100, stalled(from, to));
        canary(&mut timeline, 0, 1000 * MS, 100, |_| 20_000);
        let w = wait(1, 1020 * MS + 200_000, to + 40_000);
        assert_eq!(timeline.judge(&w), MissCause::Outside);
        // The same wait judged against the other CPU's canary, which ran on time: own.
        assert_eq!(
            timeline.judge(&wait(0, w.deadline_ns, w.woke_ns)),
            MissCause::Own
        );
        // An unpinned loop asleep on the taken CPU, woken on the other one: released late.
        let moved = LoopWait {
            sleep_cpu: 1,
            ..wait(0, w.deadline_ns, w.woke_ns)
        };
        assert_eq!(timeline.judge(&moved), MissCause::Outside);
    }

    #[test]
    fn a_stall_that_ends_before_the_loop_runs_leaves_the_rest_of_the_wait_own() {
        let mut timeline = CanaryTimeline::default();
        // The host took the CPU for 3 ms, then the stack kept the loop off it for 7 ms more.
        canary(&mut timeline, 0, 0, 100, stalled(10 * MS, 13 * MS));
        let w = wait(0, 10 * MS, 20 * MS);
        assert_eq!(timeline.judge(&w), MissCause::Own);
    }

    #[test]
    fn a_canary_catching_up_after_a_stall_is_no_proof_of_a_free_cpu() {
        let mut timeline = CanaryTimeline::default();
        // Held off from 10 ms to 30 ms, then one wake-up every 33 us per deadline passed (a
        // cyclictest-style catch-up burst, 0.66 ms long), the loop only after it.
        canary(&mut timeline, 1, 0, 40, |deadline| {
            if (10 * MS..=30 * MS).contains(&deadline) {
                let burst_ns = (deadline - 10 * MS) / MS * 33_000;
                30 * MS + burst_ns - deadline
            } else {
                20_000
            }
        });
        let w = wait(1, 10 * MS + 200_000, 30 * MS + 700_000);
        assert_eq!(timeline.judge(&w), MissCause::Outside);
    }

    #[test]
    fn a_wait_the_host_only_ended_is_still_own() {
        let mut timeline = CanaryTimeline::default();
        // The canary ran on time from 10 to 13 ms while the loop waited; then the host took the
        // CPU from 14 to 14.95 ms, just before the loop ran.
        canary(&mut timeline, 0, 0, 30, stalled(14 * MS, 14 * MS + 950_000));
        assert_eq!(timeline.judge(&wait(0, 10 * MS, 15 * MS)), MissCause::Own);
        // Held off from before the deadline to the wake-up, and never on time in between: outside.
        assert_eq!(
            timeline.judge(&wait(0, 14 * MS - 100_000, 14 * MS + 960_000)),
            MissCause::Outside
        );
    }

    #[test]
    fn without_a_canary_or_a_deadline_inside_the_wait_a_miss_is_unattributed() {
        let mut timeline = CanaryTimeline::default();
        assert_eq!(
            timeline.judge(&wait(0, MS, 3 * MS)),
            MissCause::Unattributed
        );
        canary(&mut timeline, 0, 0, 100, |_| 20_000);
        assert_eq!(
            timeline.judge(&wait(UNKNOWN_CPU, MS, 3 * MS)),
            MissCause::Unattributed
        );
        // A 1.05 ms wait whose only canary deadline came 50 us before the wake-up.
        let w = wait(0, 10 * MS - 1_000_000 + 10_000, 10 * MS + 50_000);
        assert_eq!(timeline.judge(&w), MissCause::Unattributed);
    }

    fn timing(misses: u64, deadline_ns: u64, late_ns: u64, cpu: u32) -> LoopTiming {
        LoopTiming {
            deadline_ns,
            wakeup_latency_ns: late_ns,
            deadline_misses_total: misses,
            wake_cpu: cpu,
            sleep_cpu: cpu,
            ..LoopTiming::default()
        }
    }

    #[test]
    fn misses_wait_for_their_canary_then_are_judged_once() {
        let mut attribution = Attribution::default();
        attribution.observe(ProcessId::Plant, 1, &timing(0, 10 * MS, 10_000, 0));
        attribution.observe(ProcessId::Plant, 2, &timing(1, 20 * MS, 5 * MS, 0));
        attribution.observe(ProcessId::Plant, 3, &timing(1, 26 * MS, 10_000, 0));
        let mut verdicts = Vec::new();
        attribution.judge_ready(30 * MS, |w, c| verdicts.push((*w, c)));
        assert!(verdicts.is_empty(), "no canary record yet: it waits");
        let mut batch_timeline = CanaryTimeline::default();
        canary(&mut batch_timeline, 0, 0, 16, |_| 20_000);
        for first in (0..48).step_by(16) {
            let mut batch = CanaryBatch {
                cpu: 0,
                wakes: 16,
                period_ns: CANARY_PERIOD_NS,
                first_deadline_ns: first * MS,
                ..CanaryBatch::default()
            };
            batch.wakeup_latency_ns = [20_000; CANARY_BATCH_WAKES];
            attribution.add_canary(&batch);
        }
        attribution.judge_ready(50 * MS, |w, c| verdicts.push((*w, c)));
        assert_eq!(verdicts.len(), 1);
        assert_eq!(verdicts[0].0.tick, 2);
        assert_eq!(verdicts[0].0.late_ns(), 5 * MS);
        assert_eq!(verdicts[0].1, MissCause::Own);
        attribution.judge_ready(60 * MS, |w, c| verdicts.push((*w, c)));
        assert_eq!(verdicts.len(), 1, "judged once");
    }

    #[test]
    fn a_miss_whose_canary_never_reports_is_judged_after_the_give_up_delay() {
        let mut attribution = Attribution::default();
        attribution.observe(ProcessId::Controller, 1, &timing(0, MS, 0, 1));
        attribution.observe(ProcessId::Controller, 2, &timing(1, 5 * MS, 2 * MS, 1));
        let mut verdicts = Vec::new();
        attribution.judge_ready(GIVE_UP_NS, |_, c| verdicts.push(c));
        assert!(verdicts.is_empty());
        attribution.judge_ready(GIVE_UP_NS + 7 * MS, |_, c| verdicts.push(c));
        assert_eq!(verdicts, [MissCause::Unattributed]);
        // A restarted loop (its total back to 0) then missing once is one more miss.
        attribution.observe(ProcessId::Controller, 3, &timing(0, 9 * MS, 0, 1));
        attribution.observe(ProcessId::Controller, 4, &timing(1, 12 * MS, 2 * MS, 1));
        attribution.finish(|_, c| verdicts.push(c));
        assert_eq!(verdicts.len(), 2);
    }
}
