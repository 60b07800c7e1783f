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
    /// User to log in with: to read (the bridges' or the router's reading endpoints) and to
    /// send requests (the robot's requests endpoint).
    #[arg(long, global = true)]
    user: Option<String>,
    /// File whose first line is the user's password (mode 600, ours, no link).
    #[arg(long, global = true)]
    password_file: Option<PathBuf>,
    /// Read without logging in, from bridges in the open mode: anyone on the network could
    /// have declared what it shows, and every row says `open`.
    #[arg(long, global = true)]
    open: bool,
    /// The fleet's certificate authority (PEM), for tls/ endpoints (with --tls-cert, --tls-key).
    #[arg(long, global = true)]
    tls_ca: Option<PathBuf>,
    /// This end's certificate (PEM), signed by --tls-ca; its common name must be --user.
    #[arg(long, global = true)]
    tls_cert: Option<PathBuf>,
    /// Its private key (PEM; mode 600, ours, no link).
    #[arg(long, global = true)]
    tls_key: Option<PathBuf>,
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
    /// Print the configuration of a fleet router (zenohd -c FILE) that takes only peers that
    /// log in, and lets each robot's bridge user alone publish and declare that robot's keys.
    RouterConfig {
        /// The user:password file of every peer (bridges, operators, readers).
        #[arg(long)]
        users: PathBuf,
        /// Endpoint to listen on, repeatable.
        #[arg(long, default_values_t = ["tcp/0.0.0.0:7447".to_owned()])]
        listen: Vec<String>,
        /// A robot and the user its bridge logs in as (ROBOT=USER), repeatable.
        #[arg(long = "robot", required = true)]
        robots: Vec<String>,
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
    /// The robot's requests endpoint (default: what its summary advertises).
    #[arg(long)]
    requests_endpoint: Vec<String>,
}

impl Cli {
    /// The TLS files (`--tls-ca`, `--tls-cert`, `--tls-key`), if given.
    fn tls(&self) -> anyhow::Result<Option<wmr_fleet::TlsFiles>> {
        match (&self.tls_ca, &self.tls_cert, &self.tls_key) {
            (None, None, None) => Ok(None),
            (Some(ca), Some(certificate), Some(private_key)) => Ok(Some(wmr_fleet::TlsFiles {
                ca: ca.clone(),
                certificate: certificate.clone(),
                private_key: private_key.clone(),
            })),
            _ => anyhow::bail!("--tls-ca, --tls-cert and --tls-key go together"),
        }
    }

    /// The user and password (`--user`, `--password-file`), if given.
    fn credentials(&self) -> anyhow::Result<Option<Credentials>> {
        match (&self.user, &self.password_file) {
            (None, None) => Ok(None),
            (Some(user), Some(file)) => {
                wmr_fleet::check_robot_name("--user", user)?;
                Ok(Some(Credentials {
                    user: user.clone(),
                    password: wmr_fleet::read_password(file)?,
                }))
            }
            _ => anyhow::bail!("--user and --password-file go together"),
        }
    }

    /// The credentials to read with: None only with `--open`.
    fn reading_credentials(&self) -> anyhow::Result<Option<Credentials>> {
        let credentials = self.credentials()?;
        anyhow::ensure!(
            credentials.is_some() || self.open,
            "reading needs --user USER --password-file FILE (or --open, for bridges in the open \
             mode: anyone could have declared what it shows)"
        );
        Ok(credentials)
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
        tls: cli.tls()?,
        ..NetworkConfig::default()
    };
    // The tool's settings are its command-line options: checked before anything else.
    network.validate_as(|key| format!("--{}", key.replace('_', "-")))?;
    let request = |robot: &str, name: &str, payload: &str, args: &CredentialArgs| {
        let credentials = cli.reading_credentials()?;
        let session = fleet::open(&network, credentials.as_ref(), fleet::DEFAULT_TIMEOUT)?;
        let endpoints =
            (!args.requests_endpoint.is_empty()).then(|| args.requests_endpoint.clone());
        let answer = fleet::request(
            &session,
            robot,
            name,
            payload,
            credentials.as_ref(),
            endpoints,
            network.tls.as_ref(),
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
            let credentials = cli.reading_credentials()?;
            let session = fleet::open(&network, credentials.as_ref(), timeout)?;
            let rows = fleet::status(&session, expect, timeout, credentials.is_some())?;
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
            let credentials = cli.reading_credentials()?;
            let session = fleet::open(&network, credentials.as_ref(), fleet::DEFAULT_TIMEOUT)?;
            if credentials.is_none() {
                eprintln!(
                    "wmr-fleet: reading OPEN (unauthenticated): anyone on the network could have \
                     declared what follows"
                );
            }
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
        Command::RouterConfig {
            users,
            listen,
            robots,
        } => {
            let robots = robots
                .iter()
                .map(|pair| {
                    pair.split_once('=')
                        .map(|(r, u)| (r.to_owned(), u.to_owned()))
                        .with_context(|| format!("--robot {pair:?}: expected ROBOT=USER"))
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            let users_file = std::path::absolute(users)
                .with_context(|| format!("--users {}", users.display()))?;
            // Checked as the router will need it: ours, mode 600, no link, every user valid.
            let known = wmr_fleet::read_users_file("--users", &users_file)?;
            for (robot, user) in &robots {
                anyhow::ensure!(
                    known.iter().any(|(_, u)| u == user),
                    "--robot {robot}={user}: expected a user of {}",
                    users_file.display()
                );
            }
            let plan = wmr_fleet::RouterPlan {
                listen: listen.clone(),
                users_file,
                robots,
                lease_ms: wmr_fleet::DEFAULT_LEASE_MS,
                tls: network.tls.clone(),
            };
            println!("{}", serde_json::to_string_pretty(&plan.zenoh_json()?)?);
            Ok(())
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
                let result = cli.credentials().and_then(|credentials| {
                    let authentication = wmr_fleet::Authentication::login(credentials.as_ref());
                    wmr_fleet::simulate::run(
                        &network,
                        &authentication,
                        prefix,
                        *robots,
                        *rate,
                        &stop,
                    )
                });
                stop.store(true, std::sync::atomic::Ordering::Relaxed);
                result
            })
        }
    }
}
