//! The run directory's side of wmr-rt, for every reader and writer of run directories (the
//! logger, `wmr-stack`, `wmr-fault`, `wmr-bench`, `wmr-report`, `wmr-sim`) with no IPC in it:
//! HdrHistogram interval logs (`histograms.hlog`, `baseline.hlog`), latency histograms and their
//! summaries, the MCAP recording (`run.mcap`), the machine block (`machine.json`), a CPU hog for loaded runs, and the logging
//! set-up every process shares. `wmr-report` and `wmr-sim` depend on this crate, never on the
//! process shell (`wmr-runtime`, which links iceoryx2); `.ci/run` checks it with `cargo tree`.

pub mod disk;
pub mod files;
pub mod histogram;
pub mod hlog;
pub mod load;
pub mod logging;
pub mod machine;
pub mod mcap_log;
pub mod private_dir;
pub mod records;

pub use logging::init_logging;
