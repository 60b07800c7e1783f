//! `cargo bench --bench jitter`: `wmr-bench` on its default cells (idle, SCHED_FIFO, timer and
//! sensor trigger, unpinned), 10 s per measurement, into `target/bench-jitter/` with its report.
//! It starts the real processes, so build them first: `cargo build --release`.
//! Extra arguments after `--` go to `wmr-bench` (e.g. `cargo bench --bench jitter -- --load
//! idle,stress`).

use clap::Parser;

fn main() {
    // The process binaries live in target/release, two levels above this bench's executable.
    if std::env::var_os("WMR_BIN_DIR").is_none()
        && let Some(dir) = std::env::current_exe()
            .ok()
            .and_then(|exe| exe.parent()?.parent().map(std::path::Path::to_path_buf))
    {
        // SAFETY: single-threaded at this point; nothing else reads the environment yet.
        unsafe { std::env::set_var("WMR_BIN_DIR", dir) };
    }
    // cargo passes `--bench`; everything else is wmr-bench's.
    let extra: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let mut argv = vec![
        "wmr-bench".to_owned(),
        "--out".into(),
        "target/bench-jitter".into(),
        "--report".into(),
    ];
    argv.extend(extra);
    let args = wmr_bench::BenchArgs::parse_from(argv);
    match wmr_bench::run(&args) {
        Ok(bench) => print!("{}", bench.key_table_text()),
        Err(error) => {
            eprintln!("jitter bench: {error:#}");
            std::process::exit(1);
        }
    }
}
