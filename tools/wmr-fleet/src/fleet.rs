//! `wmr-fleet`: every robot's state from anywhere on the network, and the operator's requests.
//!
//! Reading goes through a Zenoh session (peer, or client of a router) that logs in with the
//! operator's user and password (`--user`, `--password-file`); `--open` reads without, from
//! bridges in the open mode, and every row it shows says so. A request goes through a second
//! session that logs in to the robot's requests endpoint (from the robot's summary), under the
//! user's own key (`request/<user>/<name>`); without credentials it goes over the reading
//! session, where the bridge refuses it and logs the refusal.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::Context;
use wmr_rundir::records::StatusReport;
use zenoh::Wait;
use zenoh::sample::SampleKind;

pub use crate::Credentials;
use crate::bridge::{RequestReply, StatusUnavailable};
use crate::{Authentication, FleetRow, NetworkConfig, RobotSummary, SafeState, ZenohMode, keys};

/// How long `status` waits for the peers it connects to and for their answers.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_millis(800);

/// How long a request waits for the stack's answer (the bridge waits up to 2 s for the
/// stack, the parameter service resends for a few more).
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);

fn zenoh_error(what: &str) -> impl FnOnce(zenoh::Error) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("{what}: {e}")
}

/// Opens the fleet tool's reading session, logged in with `credentials` (None: the open mode),
/// and waits (up to `timeout`) until it is connected to every endpoint it was given (to at
/// least one peer or router when it was given none). Logged in, it reads only from the
/// endpoints it was given, and connected to none of them it fails in one line (a wrong user or
/// password, or nothing listens there: Zenoh does not say which).
pub fn open(
    network: &NetworkConfig,
    credentials: Option<&Credentials>,
    timeout: Duration,
) -> anyhow::Result<zenoh::Session> {
    // The tool's settings are its command-line options.
    network.validate_as(|key| format!("--{}", key.replace('_', "-")))?;
    if let Some(tls) = &network.tls {
        tls.check("--tls")?;
    }
    anyhow::ensure!(
        credentials.is_none() || !network.connect.is_empty(),
        "--connect: expected the endpoints of the bridges or the router to read from (logged \
         in, wmr-fleet reads only from the endpoints it is given)"
    );
    // Zenoh's error lists its internals (debug log); the line says what matters.
    let session = zenoh::open(network.zenoh_config(&Authentication::login(credentials))?)
        .wait()
        .map_err(|e| {
            tracing::debug!("opening the Zenoh session: {e}");
            anyhow::anyhow!(
                "connected to none of {}{}: a wrong user or password, or nothing listens there",
                network.connect.join(" "),
                credentials.map_or_else(String::new, |c| format!(" as user {}", c.user))
            )
        })?;
    let wanted = network.connect.len().max(1);
    let start = Instant::now();
    while start.elapsed() < timeout {
        let connected =
            session.info().peers_zid().wait().count() + session.info().routers_zid().wait().count();
        if connected >= wanted {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    if let Some(credentials) = credentials {
        let connected =
            session.info().peers_zid().wait().count() + session.info().routers_zid().wait().count();
        if connected == 0 {
            let _ = session.close().wait();
            anyhow::bail!(
                "connected to none of {} within {} ms as user {}: a wrong user or password, or \
                 nothing listens there",
                network.connect.join(" "),
                timeout.as_millis(),
                credentials.user
            );
        }
    }
    Ok(session)
}

/// The robots that answer on `session`, with `expected` ones that do not listed as down:
/// liveliness says who is up, each bridge's `status` queryable gives the figures. Every row
/// says how it was read (`authenticated`: a session that logged in, or `open`).
pub fn status(
    session: &zenoh::Session,
    expected: &[String],
    timeout: Duration,
    authenticated: bool,
) -> anyhow::Result<Vec<FleetRow>> {
    let alive_key = keys::of("*", keys::ALIVE);
    let status_key = keys::of("*", keys::STATUS);
    // Both questions at once; each ends when every answerer said its last word, or at the
    // timeout.
    let tokens = session
        .liveliness()
        .get(&alive_key)
        .timeout(timeout)
        .wait()
        .map_err(zenoh_error("asking who is alive"))?;
    // Every answer, not Zenoh's consolidation: of two answers on one key it keeps whichever
    // came last (neither has a timestamp), so a second answerer would hide or be hidden by
    // the robot's own bridge depending on the race; here both count.
    let statuses = session
        .get(&status_key)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .wait()
        .map_err(zenoh_error("asking for the status"))?;
    let mut alive = std::collections::BTreeSet::new();
    while let Ok(reply) = tokens.recv() {
        if let Ok(sample) = reply.result()
            && let Some(robot) = keys::robot_of(sample.key_expr().as_str())
        {
            alive.insert(robot.to_owned());
        }
    }
    // Per robot: its live report (the first, if several answered with one) and how many
    // answered.
    let mut answers: BTreeMap<String, (Option<StatusReport>, u32)> = BTreeMap::new();
    let mut answered = |robot: &str, report: Option<StatusReport>| {
        let entry = answers.entry(robot.to_owned()).or_default();
        entry.1 += 1;
        if entry.0.is_none() {
            entry.0 = report;
        }
    };
    while let Ok(reply) = statuses.recv() {
        match reply.result() {
            Ok(sample) => {
                let Some(robot) = keys::robot_of(sample.key_expr().as_str()) else {
                    continue;
                };
                let bytes = sample.payload().to_bytes();
                if let Ok(report) = serde_json::from_slice(&bytes) {
                    answered(robot, Some(report));
                } else if serde_json::from_slice::<StatusUnavailable>(&bytes).is_ok() {
                    // Its bridge is up, its stack is not.
                    answered(robot, None);
                }
            }
            // A bridge of an earlier version says its stack does not run in an error reply.
            Err(error) => {
                if let Ok(unavailable) =
                    serde_json::from_slice::<StatusUnavailable>(&error.payload().to_bytes())
                {
                    answered(&unavailable.robot, None);
                }
            }
        }
    }
    let mut robots = alive.clone();
    robots.extend(answers.keys().cloned());
    robots.extend(expected.iter().cloned());
    let reading = if authenticated {
        crate::READ_AUTHENTICATED
    } else {
        crate::READ_OPEN
    };
    Ok(robots
        .into_iter()
        .map(|robot| {
            let up = alive.contains(&robot);
            let (report, count) = answers
                .get(&robot)
                .map_or((None, 0), |(r, n)| (r.as_ref(), *n));
            let mut row = match report {
                Some(report) if up => FleetRow::of(&robot, true, report),
                _ => FleetRow::down(&robot),
            };
            row.status_answers = count;
            reading.clone_into(&mut row.reading);
            row
        })
        .collect())
}

/// The table of `wmr-fleet status`.
pub fn table(rows: &[FleetRow]) -> String {
    let mut out = format!(
        "{:<16} {:<13} {:<5} {:<10} {:<12} {:>9} {:>16} {:>7} {:>7}  {}\n",
        "robot",
        "read",
        "alive",
        "safe state",
        "controller",
        "time s",
        "IAE [m, rad]",
        "misses",
        "lost",
        "last event"
    );
    let dash = "-";
    for row in rows {
        let iae = row
            .iae
            .map_or_else(|| dash.to_owned(), |[a, b]| format!("{a:.3}, {b:.3}"));
        let number = |n: Option<u64>| n.map_or_else(|| dash.to_owned(), |n| n.to_string());
        out.push_str(&format!(
            "{:<16} {:<13} {:<5} {:<10} {:<12} {:>9} {:>16} {:>7} {:>7}  {}\n",
            row.robot,
            if row.reading == crate::READ_OPEN {
                "OPEN(unauth)"
            } else {
                row.reading.as_str()
            },
            row.alive,
            row.safe_state.as_deref().unwrap_or(dash),
            row.controller.as_deref().unwrap_or(dash),
            row.plant_time_s
                .map_or_else(|| dash.to_owned(), |t| format!("{t:.1}")),
            iae,
            number(row.misses),
            number(row.lost),
            if row.status_answers > 1 {
                format!(
                    "{} ANSWERS: two bridges name it, or someone spoofs it",
                    row.status_answers
                )
            } else {
                row.last_event.as_deref().unwrap_or(dash).to_owned()
            },
        ));
    }
    out
}

/// One robot's summary (its bridge's `summary` queryable).
pub fn summary(
    session: &zenoh::Session,
    robot: &str,
    timeout: Duration,
) -> anyhow::Result<RobotSummary> {
    let replies = session
        .get(keys::of(robot, keys::SUMMARY))
        .timeout(timeout)
        .wait()
        .map_err(zenoh_error("asking for the summary"))?;
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            return serde_json::from_slice(&sample.payload().to_bytes())
                .context("the bridge's summary");
        }
    }
    anyhow::bail!("robot {robot}: no bridge answered within {timeout:?} (is it up?)")
}

/// Sends request `name` (`rearm`, `set`, `fault`) with `payload` to `robot`. With
/// `credentials`, through a session authenticated to the robot's `requests` endpoints
/// (`endpoints`, or those its summary advertises); without, over the open `session`, where the
/// bridge refuses it. Returns the answer; a refusal is an error that says who refused and why.
pub fn request(
    session: &zenoh::Session,
    robot: &str,
    name: &str,
    payload: &str,
    credentials: Option<&Credentials>,
    endpoints: Option<Vec<String>>,
    tls: Option<&crate::TlsFiles>,
) -> anyhow::Result<String> {
    let reply = match credentials {
        None => ask(session, robot, ANONYMOUS, name, payload)?,
        Some(credentials) => {
            let endpoints = match endpoints {
                Some(endpoints) => endpoints,
                None => summary(session, robot, DEFAULT_TIMEOUT * 2)?.requests_endpoints,
            };
            anyhow::ensure!(
                !endpoints.is_empty(),
                "robot {robot} takes no requests (its bridge has no [requests] section)"
            );
            let network = NetworkConfig {
                mode: ZenohMode::Client,
                listen: Vec::new(),
                connect: endpoints.clone(),
                multicast_scouting: false,
                lease_ms: crate::DEFAULT_LEASE_MS,
                tls: tls.cloned(),
            };
            network.validate_as(|_| format!("robot {robot}'s advertised requests endpoint"))?;
            let authentication = Authentication::Initiator {
                user: credentials.user.clone(),
                password: credentials.password.clone(),
            };
            // Zenoh's error lists its internals; the line says what matters.
            let authenticated = zenoh::open(network.zenoh_config(&authentication)?)
                .wait()
                .map_err(|e| {
                    tracing::debug!("opening the requests session: {e}");
                    anyhow::anyhow!(
                        "robot {robot}: its requests endpoint {} refused user {} or is \
                         unreachable (a wrong user or password, or nothing listens there)",
                        endpoints.join(" "),
                        credentials.user
                    )
                })?;
            let reply = ask(&authenticated, robot, &credentials.user, name, payload);
            let _ = authenticated.close().wait();
            reply?
        }
    };
    if reply.ok {
        Ok(reply.answer)
    } else {
        anyhow::bail!("robot {robot}: {}", reply.answer)
    }
}

/// The user chunk of a request sent without credentials (refused by every bridge).
const ANONYMOUS: &str = "anonymous";

fn ask(
    session: &zenoh::Session,
    robot: &str,
    user: &str,
    name: &str,
    payload: &str,
) -> anyhow::Result<RequestReply> {
    let replies = session
        .get(keys::request(robot, user, name))
        .payload(payload)
        .timeout(REQUEST_TIMEOUT)
        .wait()
        .map_err(zenoh_error("sending the request"))?;
    let Ok(reply) = replies.recv() else {
        anyhow::bail!(
            "robot {robot}: nothing answered {name}: its bridge is gone, or it does not know \
             user {user}"
        )
    };
    match reply.result() {
        Ok(sample) => {
            serde_json::from_slice(&sample.payload().to_bytes()).context("the bridge's answer")
        }
        Err(e) => anyhow::bail!(
            "robot {robot}: {}",
            e.payload().try_to_string().unwrap_or_default()
        ),
    }
}

/// What `watch` prints, one line each (`--json`: one JSON object per line).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum WatchLine {
    /// The robot's liveliness token appeared (`up`) or went (`down`).
    Alive {
        /// The robot.
        robot: String,
        /// `up` or `down`.
        state: String,
        /// Seconds since the watch started.
        at_s: f64,
    },
    /// A telemetry sample (at most one per `--every` per robot).
    Telemetry {
        /// The robot.
        robot: String,
        /// Seconds since the watch started.
        at_s: f64,
        /// Plant tick.
        tick: u64,
        /// Measured pose `[x_m, y_m, phi_rad]`.
        pose: Vec<f64>,
        /// Pose error `[e_x_m, e_y_m, e_phi_rad]`.
        pose_error: Vec<f64>,
        /// Voltages `[u_r, u_l]`, V.
        voltage_v: Vec<f64>,
    },
    /// An event of the stack.
    Event {
        /// The robot.
        robot: String,
        /// Seconds since the watch started.
        at_s: f64,
        /// The event, as a line of `events.jsonl`.
        event: serde_json::Value,
    },
    /// The safe state changed.
    SafeState {
        /// The robot.
        robot: String,
        /// Seconds since the watch started.
        at_s: f64,
        /// The state.
        state: SafeState,
    },
}

impl WatchLine {
    /// The line for a terminal.
    pub fn text(&self) -> String {
        let fmt = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x:.3}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        match self {
            Self::Alive { robot, state, at_s } => format!("{at_s:9.3} {robot} {state}"),
            Self::Telemetry {
                robot,
                at_s,
                tick,
                pose,
                pose_error,
                voltage_v,
            } => format!(
                "{at_s:9.3} {robot} tick {tick} pose [{}] error [{}] u [{}] V",
                fmt(pose),
                fmt(pose_error),
                fmt(voltage_v)
            ),
            Self::Event { robot, at_s, event } => {
                format!("{at_s:9.3} {robot} event {event}")
            }
            Self::SafeState { robot, at_s, state } => format!(
                "{at_s:9.3} {robot} plant {} controller {}",
                state.plant, state.controller
            ),
        }
    }
}

/// Watches `robot` (`*`: every robot) until `stop()` says so, handing each line to `emit`:
/// liveliness changes, events and safe-state changes as they come, telemetry at most every
/// `every`.
pub fn watch(
    session: &zenoh::Session,
    robot: &str,
    every: Duration,
    stop: impl Fn() -> bool,
    mut emit: impl FnMut(&WatchLine),
) -> anyhow::Result<()> {
    use prost::Message;
    let start = Instant::now();
    let alive = session
        .liveliness()
        .declare_subscriber(keys::of(robot, keys::ALIVE))
        .history(true)
        .wait()
        .map_err(zenoh_error("the liveliness subscriber"))?;
    let data = session
        .declare_subscriber(keys::of(robot, "*"))
        .wait()
        .map_err(zenoh_error("the subscriber"))?;
    let mut next_telemetry: BTreeMap<String, Instant> = BTreeMap::new();
    let mut states: BTreeMap<String, SafeState> = BTreeMap::new();
    while !stop() {
        let mut idle = true;
        while let Ok(Some(sample)) = alive.try_recv() {
            idle = false;
            if let Some(name) = keys::robot_of(sample.key_expr().as_str()) {
                let state = if sample.kind() == SampleKind::Put {
                    "up"
                } else {
                    "down"
                };
                emit(&WatchLine::Alive {
                    robot: name.to_owned(),
                    state: state.into(),
                    at_s: start.elapsed().as_secs_f64(),
                });
            }
        }
        while let Ok(Some(sample)) = data.try_recv() {
            idle = false;
            let key = sample.key_expr().as_str();
            let Some(name) = keys::robot_of(key) else {
                continue;
            };
            let topic = key.rsplit('/').next().unwrap_or_default();
            let at_s = start.elapsed().as_secs_f64();
            let bytes = sample.payload().to_bytes();
            let line = match topic {
                keys::TELEMETRY => {
                    let due = next_telemetry
                        .get(name)
                        .is_none_or(|t| Instant::now() >= *t);
                    let Ok(t) = wmr_rundir::mcap_log::wire::ControllerTelemetry::decode(&*bytes)
                    else {
                        continue;
                    };
                    if !due {
                        continue;
                    }
                    next_telemetry.insert(name.to_owned(), Instant::now() + every);
                    WatchLine::Telemetry {
                        robot: name.to_owned(),
                        at_s,
                        tick: t.tick,
                        pose: t.measured_pose,
                        pose_error: t.pose_error,
                        voltage_v: t.voltage_v,
                    }
                }
                keys::EVENTS => match serde_json::from_slice(&bytes) {
                    Ok(event) => WatchLine::Event {
                        robot: name.to_owned(),
                        at_s,
                        event,
                    },
                    Err(_) => continue,
                },
                keys::SAFE_STATE => {
                    let Ok(state) = serde_json::from_slice::<SafeState>(&bytes) else {
                        continue;
                    };
                    let changed = states.get(name).is_none_or(|old| {
                        old.plant != state.plant || old.controller != state.controller
                    });
                    states.insert(name.to_owned(), state.clone());
                    if !changed {
                        continue;
                    }
                    WatchLine::SafeState {
                        robot: name.to_owned(),
                        at_s,
                        state,
                    }
                }
                _ => continue,
            };
            emit(&line);
        }
        if idle {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    Ok(())
}
