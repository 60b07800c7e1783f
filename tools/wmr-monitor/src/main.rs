//! `wmr-monitor`: a running wmr-rt instance in Foxglove, live (see the library, [`wmr_monitor`]).

use clap::Parser;

/// Serves a running instance's channels (the same as run.mcap) and its controller's run-time
/// parameters on a Foxglove WebSocket.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// Stack instance to watch.
    #[arg(long, default_value = wmr_runtime::DEFAULT_INSTANCE)]
    instance: String,
    /// Address of the WebSocket server (HOST:PORT).
    #[arg(long, default_value = "127.0.0.1:8765")]
    listen: String,
    /// Rate of the sensor, command, telemetry and pose channels, Hz (events, histograms and
    /// the status: all of them).
    #[arg(long, default_value_t = 50.0)]
    rate: f64,
    /// How long to wait for the instance to run, s.
    #[arg(long, default_value_t = 30.0)]
    wait: f64,
    /// Who may change the robot's parameters: `none` (read-only: every set is refused and
    /// recorded) or `owner` (clients on loopback running as this monitor's uid).
    #[arg(long, default_value = "none", value_parser = wmr_monitor::Writes::parse)]
    writes: wmr_monitor::Writes,
    /// The instance's run directory: a reference from a file is shown as `/reference/path`
    /// (`wmr-stack run --monitor` passes it).
    #[arg(long)]
    run_dir: Option<std::path::PathBuf>,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    wmr_runtime::init_logging(None, "monitor");
    wmr_runtime::exit_on_error_or_stop_signal("wmr-monitor", || {
        wmr_monitor::run(&wmr_monitor::MonitorOptions {
            instance: args.instance.clone(),
            listen: args.listen.clone(),
            rate_hz: args.rate,
            wait_s: args.wait,
            writes: args.writes,
            run_dir: args.run_dir.clone(),
        })
    })
}
