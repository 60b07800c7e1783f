//! `wmr-controller`: the 1 kHz controller process (see the library, [`wmr_controller_node`]).

use clap::Parser;

#[global_allocator]
static ALLOCATOR: wmr_runtime::alloc_count::CountingAllocator =
    wmr_runtime::alloc_count::CountingAllocator;

fn main() -> std::process::ExitCode {
    let args = wmr_controller_node::Args::parse();
    args.common.init_logging("controller");
    wmr_runtime::exit_on_error_or_stop_signal("wmr-controller", || wmr_controller_node::run(&args))
}
