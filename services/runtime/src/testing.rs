//! Fixtures for the tests of the node libraries and the tools (never for a loop: they allocate
//! and panic freely): a stack instance of a test's own, draining a subscriber, finding a
//! process or a free port, and running a timing test again when the host stole the CPU.

use std::path::PathBuf;

use iceoryx2::prelude::*;

use crate::ipc::SegmentCleanup;
use crate::{ProcessArgs, ProcessSetup};

/// A stack instance of a test's own: the default scenario resolved as a process would resolve
/// it, a fresh run directory (removed when dropped), an iceoryx2 node, and the removal of the
/// instance's files once its nodes are gone. Declare it after the ports it outlives.
pub struct TestInstance {
    /// The resolved setup (instance `<label>-<pid>`).
    pub setup: ProcessSetup,
    /// A node of the instance.
    pub node: Node<ipc::Service>,
    run_dir: PathBuf,
    _cleanup: SegmentCleanup,
}

impl TestInstance {
    /// A new instance named `<label>-<pid>` (`label` at most 20 characters).
    ///
    /// # Panics
    /// When the instance or its node cannot be made (a test fixture).
    pub fn new(label: &str) -> Self {
        let name = format!("{label}-{}", std::process::id());
        let run_dir = std::env::temp_dir().join(format!("wmr-test-{name}"));
        let args = ProcessArgs {
            scenario: None,
            config: None,
            instance: name,
            mode: None,
            duration: None,
            run_dir: Some(run_dir.clone()),
            fault_injection: false,
            log: None,
        };
        let setup = args.resolve().expect("the default scenario resolves");
        let node = setup
            .instance
            .node("test")
            .expect("a node of the test instance");
        let cleanup = SegmentCleanup(setup.instance.clone());
        Self {
            setup,
            node,
            run_dir,
            _cleanup: cleanup,
        }
    }
}

impl Drop for TestInstance {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.run_dir);
    }
}

/// Every sample pending on `subscriber`, oldest first.
pub fn drain<T: core::fmt::Debug + Copy + ZeroCopySend + 'static>(
    subscriber: &iceoryx2::port::subscriber::Subscriber<ipc::Service, T, ()>,
) -> Vec<T> {
    std::iter::from_fn(|| subscriber.receive().ok().flatten().map(|sample| *sample)).collect()
}

/// A free TCP port on 127.0.0.1 (the kernel's choice, released for the process that takes it).
///
/// # Panics
/// When no socket can be bound on loopback (a test fixture).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|listener| listener.local_addr())
        .map(|address| address.port())
        .expect("a free port on 127.0.0.1")
}

/// The pid of the running process whose program name ends with `program` and one of whose
/// arguments is `instance` (a stack's child, say), read from `/proc`.
pub fn pid_of(program: &str, instance: &str) -> Option<libc::pid_t> {
    std::fs::read_dir("/proc")
        .ok()?
        .filter_map(Result::ok)
        .find_map(|entry| {
            let pid: libc::pid_t = entry.file_name().to_str()?.parse().ok()?;
            let cmdline = std::fs::read(entry.path().join("cmdline")).ok()?;
            let args: Vec<String> = cmdline
                .split(|b| *b == 0)
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect();
            let matches = args.first()?.ends_with(program) && args.iter().any(|a| a == instance);
            matches.then_some(pid)
        })
}

/// CPU time the hypervisor has taken from each CPU of this machine so far (the `steal` column
/// of `/proc/stat`, converted from clock ticks to ms); empty where it cannot be read (not Linux,
/// no such column).
pub fn steal_ms_per_cpu() -> Vec<u64> {
    // SAFETY: sysconf(3) has no preconditions.
    let ticks_per_s = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    let ms_per_tick = if ticks_per_s > 0 {
        1000 / ticks_per_s as u64
    } else {
        10
    };
    let Ok(stat) = std::fs::read_to_string("/proc/stat") else {
        return Vec::new();
    };
    stat.lines()
        .filter(|line| line.starts_with("cpu") && !line.starts_with("cpu "))
        .filter_map(|line| line.split_whitespace().nth(8)?.parse::<u64>().ok())
        .map(|ticks| ticks * ms_per_tick)
        .collect()
}

/// How much CPU time the host must have taken from one CPU during a failed attempt for
/// [`run_again_if_the_host_stole`] to run it again (ms). `/proc/stat` counts in 10 ms clock
/// ticks: two of them, so more than one whole tick was stolen.
pub const HOST_STEAL_MS: u64 = 20;

/// How many attempts [`run_again_if_the_host_stole`] makes at most.
pub const ATTEMPTS: usize = 3;

/// Runs `attempt`, a test of the stack's timing behaviour on this machine, and runs it again
/// (up to [`ATTEMPTS`] in all) when it failed (panicked) *while the hypervisor stole at least
/// [`HOST_STEAL_MS`] from a CPU of this VM*: a host stall of tens of ms is something no loop on
/// a guest can prevent, and the verdict on such an attempt says nothing about the stack. An
/// attempt that fails on a quiet host, or the last attempt, fails the test with its own panic.
/// Every attempt run again is written to the real standard error (not the test's captured
/// output), with the test's name (its thread's), its failure and the steal seen, so that a CI
/// log shows it.
///
/// # Panics
/// With the failed attempt's panic, as described.
pub fn run_again_if_the_host_stole(mut attempt: impl FnMut()) {
    use std::io::Write;
    let thread = std::thread::current();
    let test = thread.name().unwrap_or("a test");
    for n in 1..=ATTEMPTS {
        let before = steal_ms_per_cpu();
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(&mut attempt));
        let Err(panic) = outcome else {
            return;
        };
        let stolen: Vec<u64> = steal_ms_per_cpu()
            .iter()
            .zip(&before)
            .map(|(after, before)| after.saturating_sub(*before))
            .collect();
        if !worth_another_attempt(n, &stolen) {
            let _ = writeln!(
                std::io::stderr(),
                "{test}: attempt {n} of {ATTEMPTS} failed with host steal {stolen:?} ms per CPU: \
                 not run again"
            );
            std::panic::resume_unwind(panic);
        }
        let message = panic
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| panic.downcast_ref::<&str>().copied())
            .unwrap_or("(no message)");
        let _ = writeln!(
            std::io::stderr(),
            "{test}: attempt {n} of {ATTEMPTS} failed while the host stole {stolen:?} ms per CPU \
             from this VM (at least {HOST_STEAL_MS} ms counts as a host stall): run again. It \
             failed with: {message}"
        );
    }
}

/// Whether attempt `n` (from 1), failed while the host stole `stolen_ms` per CPU, is run again.
fn worth_another_attempt(n: usize, stolen_ms: &[u64]) -> bool {
    n < ATTEMPTS && stolen_ms.iter().any(|ms| *ms >= HOST_STEAL_MS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_failure_under_host_steal_is_run_again_and_never_past_the_last_attempt() {
        assert!(worth_another_attempt(1, &[0, HOST_STEAL_MS]));
        assert!(worth_another_attempt(ATTEMPTS - 1, &[HOST_STEAL_MS * 5, 0]));
        assert!(!worth_another_attempt(1, &[HOST_STEAL_MS - 10, 0]));
        assert!(!worth_another_attempt(1, &[]));
        assert!(!worth_another_attempt(ATTEMPTS, &[HOST_STEAL_MS * 5, 0]));
    }

    #[test]
    fn a_passing_attempt_runs_once_and_a_failing_one_fails_the_test() {
        let mut runs = 0;
        run_again_if_the_host_stole(|| runs += 1);
        assert_eq!(runs, 1);
        let mut runs = 0;
        let failed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            run_again_if_the_host_stole(|| {
                runs += 1;
                panic!("always");
            })
        }));
        assert!(failed.is_err());
        assert!((1..=ATTEMPTS).contains(&runs), "{runs}");
    }

    #[test]
    fn steal_is_read_per_cpu_on_linux() {
        let steal = steal_ms_per_cpu();
        // Every CPU this process may run on is a line of /proc/stat (and there may be more).
        let usable = std::thread::available_parallelism().map_or(1, usize::from);
        assert!(steal.len() >= usable, "{steal:?} for {usable} CPUs");
    }
}
