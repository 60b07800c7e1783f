//! Real-time set-up of a loop thread: memory lock, pre-faulted stack, SCHED_FIFO priority, CPU
//! affinity and timer slack. Whatever the system refuses gives one clear warning and the process
//! goes on; [`RtReport`] says what was actually obtained (it goes into `summary.json`).

use serde::Serialize;
use thread_priority::{
    RealtimeThreadSchedulePolicy, ThreadPriority, ThreadSchedulePolicy,
    set_thread_priority_and_policy, thread_native_id,
};
use wmr_config::ProcessRtConfig;

/// Bytes of stack touched up-front so that the loop never page-faults on its stack.
const PREFAULT_STACK_BYTES: usize = 256 * 1024;

/// What one process's loop thread actually got.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct RtReport {
    /// Scheduling policy in effect (`SCHED_FIFO`, `SCHED_OTHER`, ...), read back from the kernel.
    pub policy: String,
    /// Priority in effect (0 for SCHED_OTHER).
    pub priority: i32,
    /// CPUs the thread may run on.
    pub affinity: Vec<usize>,
    /// Whether `mlockall(MCL_CURRENT | MCL_FUTURE)` succeeded.
    pub memory_locked: bool,
    /// Timer slack in effect, ns.
    pub timer_slack_ns: u64,
    /// One line per feature the system refused.
    pub warnings: Vec<String>,
}

fn policy_name(policy: libc::c_int) -> &'static str {
    match policy {
        libc::SCHED_FIFO => "SCHED_FIFO",
        libc::SCHED_RR => "SCHED_RR",
        libc::SCHED_OTHER => "SCHED_OTHER",
        libc::SCHED_BATCH => "SCHED_BATCH",
        libc::SCHED_IDLE => "SCHED_IDLE",
        _ => "unknown",
    }
}

#[inline(never)]
fn prefault_stack() {
    let mut block = [0u8; PREFAULT_STACK_BYTES];
    // Touch every page; black_box keeps the writes.
    for i in (0..PREFAULT_STACK_BYTES).step_by(4096) {
        block[i] = 1;
    }
    std::hint::black_box(&block);
}

/// Applies `config` to the calling thread (and `mlockall` to the process when `lock_memory`).
/// Call it once, before the loop.
pub fn apply(config: &ProcessRtConfig, lock_memory: bool) -> RtReport {
    let mut report = RtReport::default();
    if lock_memory {
        // SAFETY: plain syscall with constant flags.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            report.memory_locked = true;
        } else {
            report.warnings.push(format!(
                "mlockall failed ({}): memory may page-fault; raise RLIMIT_MEMLOCK or run with CAP_IPC_LOCK",
                std::io::Error::last_os_error()
            ));
        }
    }
    prefault_stack();

    // SAFETY: prctl(PR_SET_TIMERSLACK) takes an integer argument.
    let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) };
    if rc != 0 {
        report.warnings.push(format!(
            "cannot set timer slack to 1 ns ({}): wake-ups may be up to 50 us late",
            std::io::Error::last_os_error()
        ));
    }
    // SAFETY: PR_GET_TIMERSLACK returns the value.
    report.timer_slack_ns =
        unsafe { libc::prctl(libc::PR_GET_TIMERSLACK, 0, 0, 0, 0) }.max(0) as u64;

    if let Some(cpu) = config.cpu {
        // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET writes inside it.
        let rc = unsafe {
            let mut set: libc::cpu_set_t = core::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set)
        };
        if rc != 0 {
            report.warnings.push(format!(
                "cannot pin to CPU {cpu} ({}): running unpinned",
                std::io::Error::last_os_error()
            ));
        }
    }

    if let Some(priority) = config.priority {
        let result = ThreadPriority::from_posix(thread_priority::ScheduleParams {
            sched_priority: i32::from(priority),
        });
        let outcome = set_thread_priority_and_policy(
            thread_native_id(),
            result,
            ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
        );
        if let Err(error) = outcome {
            report.warnings.push(format!(
                "cannot set SCHED_FIFO priority {priority} ({error:?}): running SCHED_OTHER; \
                 grant CAP_SYS_NICE or raise RLIMIT_RTPRIO"
            ));
        }
    }

    // Read back what the kernel actually applied (the crate's cross-platform setter can silently
    // keep SCHED_OTHER, so never trust the request).
    // SAFETY: sched_getscheduler/sched_getparam on the calling thread with a valid out-pointer.
    unsafe {
        let policy = libc::sched_getscheduler(0);
        report.policy = policy_name(policy).to_owned();
        let mut param = libc::sched_param { sched_priority: 0 };
        if libc::sched_getparam(0, &mut param) == 0 {
            report.priority = param.sched_priority;
        }
    }
    report.affinity = allowed_cpus();
    if let Some(priority) = config.priority
        && (report.policy != "SCHED_FIFO" || report.priority != i32::from(priority))
        && report.warnings.iter().all(|w| !w.contains("SCHED_FIFO"))
    {
        report.warnings.push(format!(
            "asked for SCHED_FIFO {priority} but the kernel reports {} {}",
            report.policy, report.priority
        ));
    }
    for warning in &report.warnings {
        tracing::warn!("real-time set-up: {warning}");
    }
    report
}

/// CPUs the calling thread may run on (empty where the kernel does not say).
pub fn allowed_cpus() -> Vec<usize> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; sched_getaffinity writes inside it.
    unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        if libc::sched_getaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Vec::new();
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|cpu| libc::CPU_ISSET(*cpu, &set))
            .collect()
    }
}

/// Puts the calling thread back to SCHED_OTHER on every CPU: for the helper threads a loop
/// process starts after its own real-time set-up (a thread inherits its creator's policy,
/// priority and affinity, and a helper at the loop's priority on the loop's CPU delays the loop:
/// the canaries showed its misses as the stack's own). Best effort: a refusal is a warning.
pub fn leave_realtime() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_setscheduler on the calling thread with a valid parameter; a set with every
    // CPU is valid (the kernel keeps the allowed ones).
    let (policy_rc, affinity_rc) = unsafe {
        let policy_rc = libc::sched_setscheduler(0, libc::SCHED_OTHER, &param);
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        for cpu in 0..libc::CPU_SETSIZE as usize {
            libc::CPU_SET(cpu, &mut set);
        }
        let affinity_rc = libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set);
        (policy_rc, affinity_rc)
    };
    if policy_rc != 0 || affinity_rc != 0 {
        tracing::warn!(
            "a helper thread could not leave the loop's real-time set-up ({}): it may delay the loop",
            std::io::Error::last_os_error()
        );
    }
}
