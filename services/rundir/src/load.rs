//! CPU load for experiments: busy threads that keep CPUs occupied (the `hog` fault of
//! `wmr-fault`, and `wmr-bench`'s load where stress-ng is not installed).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Busy threads (SCHED_OTHER, not pinned), one per CPU asked for.
pub struct CpuHog {
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl CpuHog {
    /// Starts `cpus` threads that spin until `duration` has passed or [`Self::stop`] is called.
    pub fn start(cpus: usize, duration: Duration) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let threads = (0..cpus)
            .map(|_| {
                let stop = Arc::clone(&stop);
                std::thread::spawn(move || {
                    let end = Instant::now() + duration;
                    let mut x = 0u64;
                    while Instant::now() < end && !stop.load(Ordering::Relaxed) {
                        for _ in 0..10_000 {
                            x = std::hint::black_box(
                                x.wrapping_mul(6364136223846793005).wrapping_add(1),
                            );
                        }
                    }
                })
            })
            .collect();
        Self { stop, threads }
    }

    /// Waits until every thread has run its time.
    pub fn join(self) {
        for thread in self.threads {
            let _ = thread.join();
        }
    }

    /// Stops the threads now and waits for them.
    pub fn stop(self) {
        self.stop.store(true, Ordering::Relaxed);
        self.join();
    }
}
