//! `wmr-bridge`: one robot's stack on Zenoh (see [`wmr_fleet::bridge`]).

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use wmr_fleet::bridge::{BridgeConfig, RequestsConfig};

/// Publishes a running stack's telemetry, events, histograms and safe state on Zenoh under
/// wmr/<robot>/, answers status and summary, and hands authenticated peers' requests to the
/// stack's own request path.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// Bridge configuration file (TOML; config/fleet/bridge.toml documents every key). The
    /// options below override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The robot's name on the network (required without --config).
    #[arg(long)]
    robot: Option<String>,
    /// Stack instance to bridge.
    #[arg(long)]
    instance: Option<String>,
    /// Telemetry rate, Hz.
    #[arg(long)]
    rate: Option<f64>,
    /// Zenoh mode of the open session: peer or client (of a zenohd router).
    #[arg(long, value_parser = parse_mode)]
    mode: Option<wmr_fleet::ZenohMode>,
    /// Endpoint of the open session (tcp/HOST:PORT), repeatable; replaces the file's.
    #[arg(long)]
    listen: Vec<String>,
    /// Endpoint to connect to (a router or a peer), repeatable; replaces the file's.
    #[arg(long)]
    connect: Vec<String>,
    /// No UDP multicast scouting (explicit endpoints only).
    #[arg(long)]
    no_multicast: bool,
    /// Endpoint of the authenticated session that takes requests, repeatable (needs --users).
    #[arg(long)]
    requests_listen: Vec<String>,
    /// The `user:password` file of the peers that may connect (read, and with
    /// --requests-listen send requests); mode 600, ours, no link.
    #[arg(long)]
    users: Option<PathBuf>,
    /// The open mode: anyone on the network reads without logging in, and anyone may declare
    /// this robot's keys (wmr-fleet marks every row it reads so).
    #[arg(long)]
    open: bool,
    /// The bridge's own user where it connects (a router: --connect).
    #[arg(long)]
    user: Option<String>,
    /// File whose first line is that user's password (mode 600, ours, no link).
    #[arg(long)]
    password_file: Option<PathBuf>,
    /// The fleet's certificate authority (PEM), for tls/ endpoints (with --tls-cert, --tls-key).
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// The bridge's certificate (PEM), signed by --tls-ca, naming its host (and its user, where
    /// it logs in to a router).
    #[arg(long)]
    tls_cert: Option<PathBuf>,
    /// Its private key (PEM; mode 600, ours, no link).
    #[arg(long)]
    tls_key: Option<PathBuf>,
    /// Users of --users allowed to send requests (comma-separated; required with
    /// --requests-listen).
    #[arg(long, value_delimiter = ',')]
    operators: Vec<String>,
}

fn parse_mode(text: &str) -> Result<wmr_fleet::ZenohMode, String> {
    match text {
        "peer" => Ok(wmr_fleet::ZenohMode::Peer),
        "client" => Ok(wmr_fleet::ZenohMode::Client),
        other => Err(format!("{other:?}: expected peer or client")),
    }
}

fn config(args: &Args) -> anyhow::Result<BridgeConfig> {
    let mut config = match (&args.config, &args.robot) {
        (Some(path), _) => BridgeConfig::from_file(path)?,
        (None, Some(robot)) => BridgeConfig::new(robot),
        (None, None) => anyhow::bail!("--robot NAME (or --config FILE) is required"),
    };
    if let Some(robot) = &args.robot {
        config.robot.clone_from(robot);
    }
    if let Some(instance) = &args.instance {
        config.instance.clone_from(instance);
    }
    if let Some(rate) = args.rate {
        config.rate_hz = rate;
    }
    if let Some(mode) = args.mode {
        config.network.mode = mode;
    }
    if !args.listen.is_empty() {
        config.network.listen.clone_from(&args.listen);
    }
    if !args.connect.is_empty() {
        config.network.connect.clone_from(&args.connect);
    }
    if args.no_multicast {
        config.network.multicast_scouting = false;
    }
    if args.open {
        config.reading.open = true;
    }
    match (&args.tls_ca, &args.tls_cert, &args.tls_key) {
        (None, None, None) => {}
        (Some(ca), Some(certificate), Some(private_key)) => {
            config.network.tls = Some(wmr_fleet::TlsFiles {
                ca: ca.clone(),
                certificate: certificate.clone(),
                private_key: private_key.clone(),
            });
        }
        _ => anyhow::bail!("--tls-ca, --tls-cert and --tls-key go together"),
    }
    if args.user.is_some() || args.password_file.is_some() {
        config.reading.user.clone_from(&args.user);
        config.reading.password_file.clone_from(&args.password_file);
    }
    match (&args.users, args.requests_listen.is_empty()) {
        (Some(users), true) => config.reading.users_file = Some(users.clone()),
        (Some(users), false) => {
            config.reading.users_file = Some(users.clone());
            config.requests = Some(RequestsConfig {
                listen: args.requests_listen.clone(),
                dictionary_file: users.clone(),
                operators: args.operators.clone(),
                advertise: None,
            });
        }
        (None, true) => {}
        (None, false) => anyhow::bail!("--requests-listen needs --users"),
    }
    config.validate().context("the bridge's settings")?;
    Ok(config)
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    // Zenoh's refused logins and denied writes, which only its own log lines tell, become
    // events.
    let (zenoh_watch, zenoh_saw) = wmr_fleet::bridge::ZenohWatch::layer();
    wmr_rundir::logging::init_logging_with(None, "bridge", Some(zenoh_watch));
    wmr_runtime::exit_on_error_or_stop_signal("wmr-bridge", || {
        let config = config(&args)?;
        let shutdown = wmr_runtime::Shutdown::install()?;
        wmr_fleet::bridge::run(&config, &shutdown, zenoh_saw)
    })
}
