//! A non-real-time helper thread of a loop process (the stats thread, the parameter service):
//! it leaves the loop's priority and CPU, finishes its set-up (its own iceoryx2 node, ports and
//! allocations) before the loop's first tick, and is stopped and joined at the end.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::SyncSender;
use std::time::Duration;

use anyhow::Context;

/// How long [`HelperThread::spawn`] waits for the thread's set-up.
const SETUP_TIMEOUT: Duration = Duration::from_secs(10);

/// The thread's "set up" signal: the loop may start.
pub struct Ready(SyncSender<()>);

impl Ready {
    /// Says the set-up is done.
    pub fn signal(self) {
        let _ = self.0.send(());
    }
}

/// A started helper thread; [`HelperThread::finish`] stops and joins it, and so does dropping it
/// (an early return, a test's rig): the thread's node and ports never outlive their owner.
pub struct HelperThread {
    name: &'static str,
    stop: Arc<AtomicBool>,
    /// Taken by [`HelperThread::finish`] (or the drop).
    handle: Option<std::thread::JoinHandle<anyhow::Result<()>>>,
}

impl HelperThread {
    /// Starts `body(stop, ready)` on a thread named `wmr-<name>`, off the real-time
    /// scheduling the process has, and returns once it signalled `ready` (or failed, which
    /// [`Self::finish`] reports; or [`SETUP_TIMEOUT`] passed): its allocations (locked by
    /// mlockall, under the process's memory-map lock) would otherwise stall the loop's first
    /// iterations (the canaries showed the plant's first tick about 10 ms late, every run). The
    /// body runs until `stop` is set.
    pub fn spawn(
        name: &'static str,
        body: impl FnOnce(&AtomicBool, Ready) -> anyhow::Result<()> + Send + 'static,
    ) -> anyhow::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let thread_stop = Arc::clone(&stop);
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel(1);
        let handle = std::thread::Builder::new()
            .name(format!("wmr-{name}"))
            .spawn(move || {
                // Started by a loop after its real-time set-up: not at its priority, nor on its CPU.
                crate::rt::leave_realtime();
                let result = body(&thread_stop, Ready(ready_tx));
                if let Err(e) = &result {
                    tracing::error!("the {name} thread stopped: {e:#}");
                }
                result
            })
            .with_context(|| format!("starting the {name} thread"))?;
        let _ = ready_rx.recv_timeout(SETUP_TIMEOUT);
        Ok(Self {
            name,
            stop,
            handle: Some(handle),
        })
    }

    /// Stops the thread and returns how it ended.
    pub fn finish(mut self) -> anyhow::Result<()> {
        self.stop_and_join()
    }

    fn stop_and_join(&mut self) -> anyhow::Result<()> {
        self.stop.store(true, Ordering::Relaxed);
        match self.handle.take().map(std::thread::JoinHandle::join) {
            None | Some(Ok(Ok(()))) => Ok(()),
            Some(Ok(Err(e))) => Err(e),
            Some(Err(_)) => anyhow::bail!("the {} thread panicked", self.name),
        }
    }
}

impl Drop for HelperThread {
    fn drop(&mut self) {
        // How it ended was logged by the thread itself.
        let _ = self.stop_and_join();
    }
}
