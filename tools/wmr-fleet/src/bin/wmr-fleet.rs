//! `wmr-fleet`: every robot's state, live lines of one, and the operator's requests (see
//! [`wmr_fleet::fleet`]).

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Parser, Subcommand};
use wmr_fleet::NetworkConfig;
use wmr_fleet::bridge::FaultRequest;
use wmr_fleet::fleet::{self, Credentials};

/// Many robots, one view: the fleet's robots over Zenoh.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// Endpoint to connect to (a bridge, a router), repeatable; none: multicast scouting only.
    #[arg(long, global = true)]
    connect: Vec<String>,
    /// Zenoh mode: peer, or client of a zenohd router.
    #[arg(long, global = true, default_value = "peer", value_parser = parse_mode)]
    mode: wmr_fleet::ZenohMode,
    /// No UDP multicast scouting (explicit endpoints only).
    #[arg(long, global = true)]
    no_multicast: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// A table of every robot: alive, safe state, IAE so far, misses, lost, last event.
    Status {
        /// JSON, for scripts.
        #[arg(long)]
        json: bool,
        /// Robots to list even when nothing answers for them (comma-separated).
        #[arg(long, value_delimiter = ',')]
        expect: Vec<String>,
        /// How long to wait for answers, ms.
        #[arg(long, default_value_t = 800)]
        timeout_ms: u64,
    },
    /// Live lines of one robot (`*`: every robot): up and down, events, safe state, telemetry.
    Watch {
        /// The robot, or `*`.
        robot: String,
        /// JSON lines, for scripts.
        #[arg(long)]
        json: bool,
        /// Telemetry at most every this many seconds, per robot.
        #[arg(long, default_value_t = 1.0)]
        every: f64,
        /// Stop after this many seconds (default: at Ctrl-C).
        #[arg(long = "for")]
        for_s: Option<f64>,
    },
    /// Re-arm a robot's plant out of safe stop (the stack's explicit re-arm rule).
    Rearm {
        /// The robot.
        robot: String,
        #[command(flatten)]
        credentials: CredentialArgs,
    },
    /// Change run-time parameters of a robot's controller (all or none).
    Set {
        /// The robot.
        robot: String,
        /// KEY=VALUE assignments (`wmr-stack get` lists the keys).
        #[arg(required = true)]
        assignments: Vec<String>,
        #[command(flatten)]
        credentials: CredentialArgs,
    },
    /// Inject a fault (only a stack run with fault injection enabled takes it).
    Fault {
        /// The robot.
        robot: String,
        /// The fault, as JSON: {"kind":"delay","target":"controller","ticks":10,
        /// "delay_ns":2000000}, {"kind":"corrupt_sensor","ticks":5,"corruption":"nan"}, ...
        fault: String,
        #[command(flatten)]
        credentials: CredentialArgs,
    },
    /// Publish what N bridges would (the scale benchmark's load generator).
    Simulate {
        /// How many robots.
        #[arg(long, default_value_t = 100)]
        robots: usize,
        /// Their names: PREFIX-000, PREFIX-001, ...
        #[arg(long, default_value = "sim")]
        prefix: String,
        /// Endpoint to listen on (tcp/HOST:PORT), repeatable.
        #[arg(long)]
        listen: Vec<String>,
        /// Telemetry rate per robot, Hz.
        #[arg(long, default_value_t = wmr_fleet::bridge::DEFAULT_RATE_HZ)]
        rate: f64,
    },
}

#[derive(Debug, clap::Args)]
struct CredentialArgs {
    /// User for the robot's authenticated session (without it the request goes over the
    /// open network, and the robot refuses it).
    #[arg(long)]
    user: Option<String>,
    /// File whose first line is the user's password.
    #[arg(long)]
    password_file: Option<PathBuf>,
    /// The robot's requests endpoint (default: what its summary advertises).
    #[arg(long)]
    requests_endpoint: Vec<String>,
}

impl CredentialArgs {
    fn credentials(&self) -> anyhow::Result<Option<Credentials>> {
        match (&self.user, &self.password_file) {
            (None, None) => Ok(None),
            (Some(user), Some(file)) => Ok(Some(Credentials {
                user: user.clone(),
                password: wmr_fleet::read_password(file)?,
            })),
            _ => anyhow::bail!("--user and --password-file go together"),
        }
    }
}

fn parse_mode(text: &str) -> Result<wmr_fleet::ZenohMode, String> {
    match text {
        "peer" => Ok(wmr_fleet::ZenohMode::Peer),
        "client" => Ok(wmr_fleet::ZenohMode::Client),
        other => Err(format!("{other:?}: expected peer or client")),
    }
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    wmr_runtime::init_logging(None, "fleet");
    wmr_runtime::exit_on_error_or_stop_signal("wmr-fleet", || run(&cli))
}

fn run(cli: &Cli) -> anyhow::Result<()> {
    let mut network = NetworkConfig {
        mode: cli.mode,
        connect: cli.connect.clone(),
        multicast_scouting: !cli.no_multicast,
        ..NetworkConfig::default()
    };
    let request = |robot: &str, name: &str, payload: &str, args: &CredentialArgs| {
        let session = fleet::open(&network, fleet::DEFAULT_TIMEOUT)?;
        let endpoints =
            (!args.requests_endpoint.is_empty()).then(|| args.requests_endpoint.clone());
        let answer = fleet::request(
            &session,
            robot,
            name,
            payload,
            args.credentials()?.as_ref(),
            endpoints,
        )?;
        println!("wmr-fleet: robot {robot}: {answer}");
        anyhow::Ok(())
    };
    match &cli.command {
        Command::Status {
            json,
            expect,
            timeout_ms,
        } => {
            let timeout = Duration::from_millis(*timeout_ms);
            let session = fleet::open(&network, timeout)?;
            let rows = fleet::status(&session, expect, timeout)?;
            if *json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                print!("{}", fleet::table(&rows));
            }
            Ok(())
        }
        Command::Watch {
            robot,
            json,
            every,
            for_s,
        } => {
            if robot != "*" {
                wmr_fleet::check_robot_name("ROBOT", robot)?;
            }
            anyhow::ensure!(
                every.is_finite() && *every >= 0.0,
                "--every {every}: expected a number of seconds >= 0"
            );
            let shutdown = wmr_runtime::Shutdown::install()?;
            let session = fleet::open(&network, fleet::DEFAULT_TIMEOUT)?;
            let start = Instant::now();
            let until = for_s.map(Duration::from_secs_f64);
            let stop = || shutdown.requested() || until.is_some_and(|u| start.elapsed() >= u);
            fleet::watch(
                &session,
                robot,
                Duration::from_secs_f64(*every),
                stop,
                |line| {
                    if *json {
                        println!("{}", serde_json::to_string(line).unwrap_or_default());
                    } else {
                        println!("{}", line.text());
                    }
                },
            )
        }
        Command::Rearm { robot, credentials } => request(robot, "rearm", "", credentials),
        Command::Set {
            robot,
            assignments,
            credentials,
        } => request(robot, "set", &assignments.join("\n"), credentials),
        Command::Fault {
            robot,
            fault,
            credentials,
        } => {
            let parsed: FaultRequest =
                serde_json::from_str(fault).context("the fault (JSON, see --help)")?;
            request(
                robot,
                "fault",
                &serde_json::to_string(&parsed)?,
                credentials,
            )
        }
        Command::Simulate {
            robots,
            prefix,
            listen,
            rate,
        } => {
            network.listen.clone_from(listen);
            let shutdown = wmr_runtime::Shutdown::install()?;
            let stop = AtomicBool::new(false);
            std::thread::scope(|scope| {
                scope.spawn(|| {
                    while !shutdown.requested() && !stop.load(std::sync::atomic::Ordering::Relaxed)
                    {
                        std::thread::sleep(Duration::from_millis(20));
                    }
                    stop.store(true, std::sync::atomic::Ordering::Relaxed);
                });
                let result = wmr_fleet::simulate::run(&network, prefix, *robots, *rate, &stop);
                stop.store(true, std::sync::atomic::Ordering::Relaxed);
                result
            })
        }
    }
}
