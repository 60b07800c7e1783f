//! `wmr-bench`: the stack's jitter against the machine's own limit; see the library.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let args = wmr_bench::BenchArgs::parse();
    wmr_runtime::init_logging(None, "bench");
    match wmr_bench::run(&args) {
        Ok(bench) => {
            print!("{}", bench.key_table_text());
            println!(
                "wmr-bench: results in {}",
                args.out.join("bench.json").display()
            );
            ExitCode::SUCCESS
        }
        Err(error) => {
            eprintln!("wmr-bench: error: {error:#}");
            ExitCode::FAILURE
        }
    }
}
