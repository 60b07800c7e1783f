//! Fixtures for the tests of the node libraries and the tools (never for a loop: they allocate
//! and panic freely): a stack instance of a test's own, and draining a subscriber.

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
