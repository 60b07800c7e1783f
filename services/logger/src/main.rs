//! `wmr-logger`: records a whole run (see the library, [`wmr_logger`]).

use clap::Parser;

fn main() -> std::process::ExitCode {
    let args = wmr_logger::Args::parse();
    args.common.init_logging("logger");
    wmr_runtime::exit_on_error_or_stop_signal("wmr-logger", || wmr_logger::run(&args))
}
