//! `wmr-plant`: the plant / sensor emulator process (see the library, [`wmr_plant_node`]).

use clap::Parser;

#[global_allocator]
static ALLOCATOR: wmr_runtime::alloc_count::CountingAllocator =
    wmr_runtime::alloc_count::CountingAllocator;

fn main() -> std::process::ExitCode {
    let args = wmr_plant_node::Args::parse();
    args.common.init_logging("plant");
    wmr_runtime::exit_on_error_or_stop_signal("wmr-plant", || wmr_plant_node::run(&args))
}
