//! Deadline-miss diagnostics: whose was each miss of a loop.
//!
//! - [`canary`]: a thread per CPU (`wmr-stack` runs them) that wakes every millisecond at an
//!   absolute deadline above the loops' priority and publishes how late it woke
//!   (`CanaryBatch`es on the `canary` topic): the machine's own lateness, CPU by CPU.
//! - [`attribution`]: the logger's verdict on each of a loop's misses against the canaries of its
//!   CPU (`own`, `outside`, `unattributed`). Pure: no IPC, no clock; unit-tested on samples.

pub mod attribution;
pub mod canary;
