//! `wmr-bridge`: one robot's stack on Zenoh.
//!
//! A non-real-time process beside the stack. It taps the instance's topics as one more
//! subscriber with safe overflow (a stopped or slow bridge loses its own oldest samples; no
//! loop ever waits for it) and publishes under `wmr/<robot>/` ([`crate::keys`]). It never
//! writes to a loop's input: the only things it sends the stack are the requests of
//! authenticated peers, through the stack's own request path (the `requests` topic and the
//! controller's parameter service), which checks them as it checks `wmr-stack rearm` and `set`.
//!
//! Two Zenoh sessions that never meet: the reading one (publications, liveliness, `status`,
//! `summary`, and a `request/**` queryable that only refuses and logs the refusal as an event),
//! which by default takes only peers that log in and lets them read and nothing else
//! ([`crate::Authentication::Reading`]; `[reading] open = true` is the explicit open mode),
//! and, when `[requests]` is configured, the requests one (user-password, access control that
//! lets each user ask only under its own name) that alone declares the request queryables,
//! listens on its own endpoints, never scouts, and connects to no peer it hears of.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::{Deserialize, Serialize};
use wmr_rundir::histogram::LatencyHistogram;
use wmr_rundir::mcap_log::HistogramInterval;
use wmr_rundir::records::{EventDetail, EventRecord, StatusReport};
use wmr_runtime::loop_kit::EventSink;
use wmr_runtime::requests::{Answer, describe_refusal, new_request, send_request};
use wmr_runtime::tap::{TapSubscriber, subscribe};
use wmr_runtime::{Instance, Shutdown, Topic, open_running_topic};
use wmr_shared_types::{
    ControllerTelemetry, Corruption, Event, EventKind, HistogramSnapshot, NetworkRefusal,
    NetworkRequest, NetworkWrite, ProcessId, Request, RequestKind, RunStatus,
};
use zenoh::Wait;
use zenoh::bytes::Encoding;

use crate::{
    Authentication, FleetConfigError, NetworkConfig, RobotSummary, SafeState, ZenohMode,
    check_endpoint, check_robot_name, invalid, keys,
};

/// Why Zenoh refused a peer's login, as the bridge learns it ([`ZenohWatch`]); the code is the
/// `NetworkLoginRefused` event's `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoginRefusal {
    /// A user of the file with a wrong password.
    WrongPassword = 1,
    /// A user the file does not know.
    UnknownUser = 2,
}

/// A write Zenoh's access control denied a peer ([`ZenohWatch`]): what a spoofer declares.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriteDenial {
    /// The peer's Zenoh id.
    pub zid: String,
    /// The user it logged in as (`None`: none, or not known from Zenoh's lines).
    pub user: Option<String>,
    /// What it tried.
    pub write: NetworkWrite,
    /// On which key expression.
    pub key: String,
}

/// What the bridge learns from Zenoh's own log lines.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ZenohSaw {
    /// A refused login, with the peer's address when Zenoh's establishment said it.
    LoginRefused {
        /// Why.
        refusal: LoginRefusal,
        /// The peer's address (the far end of the link that failed).
        peer: Option<std::net::SocketAddr>,
    },
    /// A write on the fleet's keys that access control denied.
    WriteDenied(WriteDenial),
}

/// Where Zenoh says it refused a login: its debug lines on link establishment (and, at trace
/// level, the link each handshake message came on).
const ZENOH_ESTABLISHMENT: &str = "zenoh_transport::unicast::establishment";

/// Where Zenoh's access control says what it denied (trace level).
const ZENOH_ACCESS_CONTROL: &str = "zenoh::net::routing::interceptor::access_control";

/// A tracing layer that watches Zenoh for what it refuses and tells the application nothing
/// of: refused logins (a debug line, `UsrPwd extension - Recv OpenSyn. Invalid password.` or
/// `Invalid user.`, naming neither the user nor the address: the address is the link of the
/// `OpenSyn` that the same thread received just before, from Zenoh's trace line) and writes
/// its access control denied (a trace line naming the peer's id, the message and the key, and
/// the first time for a key also the peer's subject with the user it logged in as). Zenoh
/// also decides every message kind ahead for a key it caches (`caching permissions for`,
/// then one line per kind, the last `Declare Liveliness Subscriber`, all on one thread): those
/// lines are no peer's doing and teach only who each peer is. It sees them whatever the log
/// filter.
pub struct ZenohWatch {
    saw: std::sync::mpsc::Sender<ZenohSaw>,
    /// Per Zenoh thread: the far end of the link of the last `OpenSyn` it received, and
    /// whether it is filling access control's cache.
    threads: std::sync::Mutex<std::collections::HashMap<std::thread::ThreadId, ThreadSeen>>,
    /// The user each peer (by Zenoh id) logged in as, from access control's lines.
    users_by_zid: std::sync::Mutex<std::collections::HashMap<String, String>>,
}

/// What [`ZenohWatch`] remembers of one of Zenoh's threads.
#[derive(Debug, Default)]
struct ThreadSeen {
    last_open_syn: Option<std::net::SocketAddr>,
    filling_cache: bool,
}

/// Most peers whose user [`ZenohWatch`] remembers (beyond, it forgets them all and learns anew).
const MAX_PEERS_REMEMBERED: usize = 4096;

impl ZenohWatch {
    /// The layer, filtered to Zenoh's establishment and access-control lines, for
    /// [`wmr_rundir::logging::init_logging_with`], and where what it saw arrives (for
    /// [`run`]).
    pub fn layer() -> (
        wmr_rundir::logging::ExtraLayer,
        std::sync::mpsc::Receiver<ZenohSaw>,
    ) {
        use tracing_subscriber::Layer;
        let (saw, arrive) = std::sync::mpsc::channel();
        let filter = tracing_subscriber::filter::Targets::new()
            .with_target(ZENOH_ESTABLISHMENT, tracing::Level::TRACE)
            .with_target(ZENOH_ACCESS_CONTROL, tracing::Level::TRACE);
        let watch = Self {
            saw,
            threads: std::sync::Mutex::new(std::collections::HashMap::new()),
            users_by_zid: std::sync::Mutex::new(std::collections::HashMap::new()),
        };
        (Box::new(watch.with_filter(filter)), arrive)
    }

    /// The refusal a line of Zenoh's says, if any.
    pub fn refusal_in(line: &str) -> Option<LoginRefusal> {
        const SAYS: &str = "UsrPwd extension - Recv OpenSyn. Invalid ";
        let rest = &line[line.find(SAYS)? + SAYS.len()..];
        if rest.starts_with("password") {
            Some(LoginRefusal::WrongPassword)
        } else if rest.starts_with("user") {
            Some(LoginRefusal::UnknownUser)
        } else {
            None
        }
    }

    /// The peer's address in Zenoh's trace line of a received `OpenSyn`
    /// (`Establishment Accept OpenSyn: tcp/127.0.0.1:7447 => tcp/127.0.0.1:40522. Received:
    /// ...`: the far end is after `=>`).
    pub fn open_syn_peer_in(line: &str) -> Option<std::net::SocketAddr> {
        const SAYS: &str = "Establishment Accept OpenSyn: ";
        let link = &line[line.find(SAYS)? + SAYS.len()..];
        let far = link.split(" => ").nth(1)?;
        let far = far.split(". Received").next()?;
        let (_protocol, address) = far.split_once('/')?;
        let address = address.split(['?', '#']).next()?;
        address.parse().ok()
    }

    /// The peer (Zenoh id) and the user it logged in as, from a line of access control's that
    /// names its subject (`{zid} on Interface(lo)+Username(reader)+... is ...`).
    pub fn peer_user_in(line: &str) -> Option<(String, String)> {
        let (zid, rest) = line.split_once(" on ")?;
        let subject = rest.split(" is ").next()?;
        // The subject's parts joined by `+`: `Interface(lo)+Username(reader)+...`.
        let user = subject.split('+').find_map(|part| {
            part.strip_prefix("Username(")
                .and_then(|u| u.strip_suffix(')'))
        })?;
        Some((zid.trim().to_owned(), user.to_owned()))
    }

    /// The write a line of Zenoh's access control says it denied, if any: `{zid} on {subject}
    /// is unauthorized to {message} (ingress) on {key}`, or from its cache `Using cached
    /// result: {zid} is unauthorized to ...`. Only the writes a spoofer makes (puts, deletes,
    /// replies, queryables, liveliness tokens) coming in from a peer count. (A line of a cache
    /// fill reads the same for puts, deletes and replies: [`ZenohWatch`] tells them apart.)
    pub fn denial_in(line: &str) -> Option<WriteDenial> {
        const DENIED: &str = " is unauthorized to ";
        const CACHED: &str = "Using cached result: ";
        let at = line.find(DENIED)?;
        let (who, rest) = (&line[..at], &line[at + DENIED.len()..]);
        let (message, key) = rest.split_once(" (ingress) on ")?;
        let write = match message {
            "Put" => NetworkWrite::Put,
            "Delete" => NetworkWrite::Delete,
            "Reply" => NetworkWrite::Reply,
            "Declare Queryable" => NetworkWrite::Queryable,
            "Liveliness Token" => NetworkWrite::LivelinessToken,
            _ => return None,
        };
        // From its cache, Zenoh names no user (the watch knows it from an earlier line).
        let (zid, user) = match who.strip_prefix(CACHED) {
            Some(zid) => (zid, None),
            None => {
                let (zid, _subject) = who.split_once(" on ")?;
                (zid, Self::peer_user_in(line).map(|(_, user)| user))
            }
        };
        Some(WriteDenial {
            zid: zid.trim().to_owned(),
            user,
            write,
            key: key.trim().to_owned(),
        })
    }
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for ZenohWatch {
    fn on_event(
        &self,
        event: &tracing::Event<'_>,
        _context: tracing_subscriber::layer::Context<'_, S>,
    ) {
        struct Message(String);
        impl tracing::field::Visit for Message {
            fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
                if field.name() == "message" {
                    self.0 = format!("{value:?}");
                }
            }
        }
        let mut message = Message(String::new());
        event.record(&mut message);
        let line = message.0.as_str();
        let Ok(mut threads) = self.threads.lock() else {
            return;
        };
        let seen = threads.entry(std::thread::current().id()).or_default();
        if let Some(peer) = Self::open_syn_peer_in(line) {
            seen.last_open_syn = Some(peer);
            return;
        }
        if let Some(refusal) = Self::refusal_in(line) {
            let peer = seen.last_open_syn.take();
            let _ = self.saw.send(ZenohSaw::LoginRefused { refusal, peer });
            return;
        }
        if line.contains("caching permissions for") {
            seen.filling_cache = true;
            return;
        }
        let filling = seen.filling_cache;
        if filling && line.contains("Declare Liveliness Subscriber (") {
            // The cache fill's last line.
            seen.filling_cache = false;
        }
        drop(threads);
        let Ok(mut users) = self.users_by_zid.lock() else {
            return;
        };
        if let Some((zid, user)) = Self::peer_user_in(line) {
            if users.len() >= MAX_PEERS_REMEMBERED && !users.contains_key(&zid) {
                users.clear();
            }
            users.insert(zid, user);
        }
        if filling {
            return;
        }
        if let Some(mut denial) = Self::denial_in(line) {
            if denial.user.is_none() {
                denial.user = users.get(&denial.zid).cloned();
            }
            let _ = self.saw.send(ZenohSaw::WriteDenied(denial));
        }
    }
}

/// Highest `rate_hz`, Hz (the loops' own rate).
pub const MAX_RATE_HZ: f64 = 1000.0;

/// Default telemetry rate, Hz.
pub const DEFAULT_RATE_HZ: f64 = 20.0;

/// The bridge's settings (`config/fleet/bridge.toml` documents every key).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeConfig {
    /// The robot's name on the network (one key chunk: `wmr/<robot>/...`).
    pub robot: String,
    /// The stack instance to bridge.
    #[serde(default = "default_instance")]
    pub instance: String,
    /// Telemetry rate, Hz (events, histograms, status: all of them).
    #[serde(default = "default_rate")]
    pub rate_hz: f64,
    /// The reading session: where it listens and connects.
    #[serde(default)]
    pub network: NetworkConfig,
    /// Who may read (default: only peers that log in).
    #[serde(default)]
    pub reading: ReadingConfig,
    /// The authenticated session that takes requests (absent: every request is refused).
    #[serde(default)]
    pub requests: Option<RequestsConfig>,
}

fn default_instance() -> String {
    wmr_runtime::DEFAULT_INSTANCE.to_owned()
}

fn default_rate() -> f64 {
    DEFAULT_RATE_HZ
}

/// Who may read what the bridge publishes (`[reading]`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReadingConfig {
    /// `true`: the open mode: anyone on the network reads, and anyone may declare this robot's
    /// keys (a spoofed robot cannot be told from the real one); `wmr-fleet` marks every row it
    /// reads so. Default `false`: authenticated reading.
    pub open: bool,
    /// The `user:password` file of the peers that may connect to the reading session (readers
    /// and operators); absent: `requests.dictionary_file`. A relative path is relative to the
    /// bridge's configuration file. Mode 600, ours, no link.
    pub users_file: Option<PathBuf>,
    /// The bridge's own user where the reading session connects (a router: `network.connect`).
    pub user: Option<String>,
    /// The file whose first line is that user's password (mode 600, ours, no link).
    pub password_file: Option<PathBuf>,
}

/// The authenticated session of a bridge.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RequestsConfig {
    /// Its endpoints (`tcp/HOST:PORT`), apart from the open session's.
    pub listen: Vec<String>,
    /// The `user:password` file (one pair per line) of the peers that may connect; a relative
    /// path is relative to the bridge's configuration file.
    pub dictionary_file: PathBuf,
    /// Users of the file allowed to send requests (required, at least one: the file also
    /// holds the readers by default, and a reader is no operator unless named here).
    pub operators: Vec<String>,
    /// Where operators reach this session, as the summary tells them (`tcp/robot1.lan:7448`);
    /// absent: `listen` (right unless it listens on a wildcard address such as 0.0.0.0).
    #[serde(default)]
    pub advertise: Option<Vec<String>>,
}

impl RequestsConfig {
    /// The endpoints the summary advertises.
    pub fn advertised(&self) -> Vec<String> {
        self.advertise
            .clone()
            .unwrap_or_else(|| self.listen.clone())
    }
}

impl BridgeConfig {
    /// Settings for `robot` with every default (open session in peer mode, no requests).
    pub fn new(robot: &str) -> Self {
        Self {
            robot: robot.to_owned(),
            instance: default_instance(),
            rate_hz: DEFAULT_RATE_HZ,
            network: NetworkConfig::default(),
            reading: ReadingConfig::default(),
            requests: None,
        }
    }

    /// The users file of the reading session: `reading.users_file`, else the requests'.
    pub fn reading_users_file(&self) -> Option<&Path> {
        self.reading
            .users_file
            .as_deref()
            .or(self.requests.as_ref().map(|r| r.dictionary_file.as_path()))
    }

    /// Reads a bridge configuration file (a relative `dictionary_file` is taken from the
    /// file's directory).
    pub fn from_file(path: &Path) -> Result<Self, FleetConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| FleetConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        let mut config: Self = toml::from_str(&text).map_err(|e| FleetConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let from_here = |file: &mut PathBuf| {
            if file.is_relative() {
                *file = dir.join(&*file);
            }
        };
        if let Some(requests) = config.requests.as_mut() {
            from_here(&mut requests.dictionary_file);
        }
        for file in [
            config.reading.users_file.as_mut(),
            config.reading.password_file.as_mut(),
        ]
        .into_iter()
        .flatten()
        {
            from_here(file);
        }
        if let Some(tls) = config.network.tls.as_mut() {
            for file in [&mut tls.ca, &mut tls.certificate, &mut tls.private_key] {
                from_here(file);
            }
        }
        Ok(config)
    }

    /// Checks every field; the error names the field, its value and what is allowed.
    pub fn validate(&self) -> Result<(), FleetConfigError> {
        check_robot_name("robot", &self.robot)?;
        Instance::new(&self.instance)
            .map_err(|e| invalid("instance", &self.instance, &e.to_string()))?;
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0 && self.rate_hz <= MAX_RATE_HZ) {
            return Err(invalid(
                "rate_hz",
                self.rate_hz,
                "expected > 0 and <= 1000 Hz",
            ));
        }
        self.network.validate("network")?;
        self.validate_reading()?;
        if let Some(requests) = &self.requests {
            if requests.listen.is_empty() {
                return Err(invalid(
                    "requests.listen",
                    "[]",
                    "expected at least one tcp/HOST:PORT endpoint of its own",
                ));
            }
            for endpoint in &requests.listen {
                check_endpoint("requests.listen", endpoint)?;
                if endpoint.starts_with("tls/") && self.network.tls.is_none() {
                    return Err(invalid(
                        "requests.listen",
                        format!("{endpoint:?}"),
                        "expected network.tls (ca, certificate, private_key) for a tls/ endpoint",
                    ));
                }
                if self.network.listen.contains(endpoint) {
                    return Err(invalid(
                        "requests.listen",
                        endpoint,
                        "expected an endpoint apart from network.listen's",
                    ));
                }
            }
            for endpoint in requests.advertise.iter().flatten() {
                check_endpoint("requests.advertise", endpoint)?;
            }
            if requests.operators.is_empty() {
                return Err(invalid(
                    "requests.operators",
                    "[]",
                    "expected at least one user of requests.dictionary_file who may send \
                     requests",
                ));
            }
        }
        Ok(())
    }
}

impl BridgeConfig {
    fn validate_reading(&self) -> Result<(), FleetConfigError> {
        let reading = &self.reading;
        if let Some(user) = &reading.user {
            check_robot_name("reading.user", user)?;
        }
        if reading.user.is_some() != reading.password_file.is_some() {
            return Err(invalid(
                "reading.password_file",
                reading
                    .password_file
                    .as_ref()
                    .map_or_else(|| "(none)".to_owned(), |p| p.display().to_string()),
                "expected reading.user and reading.password_file together",
            ));
        }
        if reading.open {
            return Ok(());
        }
        const OPEN: &str =
            "(or reading.open = true, --open: anyone reads, and may spoof this robot)";
        if self.network.listen.is_empty() && self.network.connect.is_empty() {
            return Err(invalid(
                "network.listen",
                "[]",
                &format!(
                    "expected an endpoint to listen or connect on: authenticated reading takes \
                     explicit endpoints {OPEN}"
                ),
            ));
        }
        if !self.network.listen.is_empty() && self.reading_users_file().is_none() {
            return Err(invalid(
                "reading.users_file",
                "(none)",
                &format!(
                    "expected the user:password file of the peers that may read (--users) {OPEN}"
                ),
            ));
        }
        if !self.network.connect.is_empty() && reading.user.is_none() {
            return Err(invalid(
                "reading.user",
                "(none)",
                &format!(
                    "expected the bridge's user and password file where it connects \
                     (network.connect) {OPEN}"
                ),
            ));
        }
        Ok(())
    }
}

/// The reply of `wmr/<robot>/status` while the robot's stack does not run (JSON, in place of a
/// status report).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusUnavailable {
    /// The robot.
    pub robot: String,
    /// Why there is no status.
    pub error: String,
}

/// What a request answer carries (JSON), accepted or not.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RequestReply {
    /// Whether the stack did it.
    pub ok: bool,
    /// The stack's answer (`re-armed`, `applied from tick N: ...`), or why not.
    pub answer: String,
    /// For a refusal by the bridge itself: `unauthenticated` or `unknown_request`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refusal: Option<String>,
}

/// A fault asked through `wmr/<robot>/request/fault` (JSON), honoured only by a stack that
/// allows fault injection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
pub enum FaultRequest {
    /// `delay_ns` of busy compute in each of the next `ticks` iterations of a loop.
    Delay {
        /// `plant` or `controller`.
        target: String,
        /// Iterations.
        ticks: u64,
        /// Extra compute per iteration, ns.
        delay_ns: u64,
    },
    /// `ticks` corrupted sensor samples from the plant.
    CorruptSensor {
        /// Samples.
        ticks: u64,
        /// `nan`, `out_of_range`, `sequence_backwards`, `future_stamp`.
        corruption: String,
    },
    /// `ticks` corrupted commands from the controller.
    CorruptCommand {
        /// Commands.
        ticks: u64,
        /// As for [`FaultRequest::CorruptSensor`].
        corruption: String,
    },
}

impl FaultRequest {
    /// The stack's request for this fault (`seq`: the bridge's request count).
    pub fn to_request(&self, seq: u64) -> Result<Request, String> {
        let corruption = |name: &str| {
            Ok(match name {
                "nan" => Corruption::NotANumber,
                "out_of_range" => Corruption::OutOfRange,
                "sequence_backwards" => Corruption::SequenceBackwards,
                "future_stamp" => Corruption::FutureStamp,
                other => {
                    return Err(format!(
                        "corruption = {other:?}: expected nan, out_of_range, \
                         sequence_backwards or future_stamp"
                    ));
                }
            } as u32)
        };
        Ok(match self {
            Self::Delay {
                target,
                ticks,
                delay_ns,
            } => {
                let target = match target.as_str() {
                    "plant" => ProcessId::Plant,
                    "controller" => ProcessId::Controller,
                    other => {
                        return Err(format!("target = {other:?}: expected plant or controller"));
                    }
                };
                Request {
                    ticks: *ticks,
                    delay_ns: *delay_ns,
                    ..new_request(ProcessId::Bridge, seq, target, RequestKind::Delay)
                }
            }
            Self::CorruptSensor {
                ticks,
                corruption: c,
            } => Request {
                ticks: *ticks,
                corruption: corruption(c)?,
                ..new_request(
                    ProcessId::Bridge,
                    seq,
                    ProcessId::Plant,
                    RequestKind::CorruptSensor,
                )
            },
            Self::CorruptCommand {
                ticks,
                corruption: c,
            } => Request {
                ticks: *ticks,
                corruption: corruption(c)?,
                ..new_request(
                    ProcessId::Bridge,
                    seq,
                    ProcessId::Controller,
                    RequestKind::CorruptCommand,
                )
            },
        })
    }
}

/// How long the bridge waits for the stack's answer to a request.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(2);
/// The bridge's poll period.
const POLL: Duration = Duration::from_millis(5);
/// How often the bridge checks that the stack still holds its instance.
const RUNNING_CHECK: Duration = Duration::from_millis(50);
/// A stack from which no sample came for this long is down (a hung stack, a lockstep run
/// that waits): its token is withdrawn.
const STALE_AFTER: Duration = Duration::from_secs(1);
/// Subscriber buffers of the tap (the bridge polls every 5 ms).
const TAP_BUFFER: usize = 64;

fn zenoh_error(what: &str) -> impl FnOnce(zenoh::Error) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("{what}: {e}")
}

/// Runs the bridge until a termination signal. Prints one line on stdout once both sessions
/// listen (`wmr-bridge: robot R ready: reading on ..., requests on ...`). `zenoh_saw`: what a
/// [`ZenohWatch`] sees, each refused login a `NetworkLoginRefused` event and each denied write
/// a `NetworkWriteDenied`.
pub fn run(
    config: &BridgeConfig,
    shutdown: &Shutdown,
    zenoh_saw: std::sync::mpsc::Receiver<ZenohSaw>,
) -> anyhow::Result<()> {
    config.validate()?;
    // The users files: ours alone, no link (Zenoh reads them by their path), before anything
    // opens; their users, by line, for the events that name who asked.
    let users = match &config.requests {
        Some(requests) => {
            let users =
                crate::read_users_file("requests.dictionary_file", &requests.dictionary_file)?;
            for operator in &requests.operators {
                if !users.iter().any(|(_, u)| u == operator) {
                    return Err(invalid(
                        "requests.operators",
                        operator,
                        "expected a user of requests.dictionary_file",
                    )
                    .into());
                }
            }
            users
        }
        None => Vec::new(),
    };
    // Who may read, by line, for the events that name a peer whose write was denied.
    let mut reading_users = Vec::new();
    let reading = if config.reading.open {
        tracing::warn!(
            robot = config.robot,
            "reading is open: anyone on the network reads, and may declare this robot's keys"
        );
        Authentication::None
    } else {
        let users_file = match (&config.reading.users_file, config.reading_users_file()) {
            (Some(file), _) => {
                reading_users = crate::read_users_file("reading.users_file", file)?;
                Some(file.clone())
            }
            (None, file) => {
                reading_users.clone_from(&users);
                file.map(Path::to_path_buf)
            }
        }
        .filter(|_| !config.network.listen.is_empty());
        let login = match (&config.reading.user, &config.reading.password_file) {
            (Some(user), Some(file)) => Some(crate::Credentials {
                user: user.clone(),
                password: crate::read_password_as("reading.password_file", file)?,
            }),
            _ => None,
        };
        Authentication::Reading {
            users_file,
            login,
            robot: config.robot.clone(),
        }
    };
    if let Some(tls) = &config.network.tls {
        tls.check("network.tls")?;
    }
    let robot = config.robot.as_str();
    let instance = Instance::new(&config.instance).context("instance")?;
    let open = zenoh::open(config.network.zenoh_config(&reading)?)
        .wait()
        .map_err(zenoh_error("opening the reading Zenoh session"))?;
    let authenticated = match &config.requests {
        None => None,
        Some(requests) => {
            let network = NetworkConfig {
                mode: ZenohMode::Peer,
                listen: requests.listen.clone(),
                connect: Vec::new(),
                multicast_scouting: false,
                lease_ms: config.network.lease_ms,
                tls: config.network.tls.clone(),
            };
            let authentication = Authentication::Acceptor {
                dictionary_file: requests.dictionary_file.clone(),
                users: users.iter().map(|(_, u)| u.clone()).collect(),
                robot: robot.to_owned(),
            };
            Some(
                zenoh::open(network.zenoh_config(&authentication)?)
                    .wait()
                    .map_err(zenoh_error("opening the authenticated Zenoh session"))?,
            )
        }
    };
    let counters = Arc::new(Counters::default());
    let stop = Arc::new(AtomicBool::new(false));
    // The request thread's events (who asked, who was refused), emitted by the relay, which
    // holds the stack's events topic.
    let (audit_sender, audit) = std::sync::mpsc::channel::<AuditEvent>();
    let requests_endpoints = config
        .requests
        .as_ref()
        .map(RequestsConfig::advertised)
        .unwrap_or_default();
    let server = match authenticated {
        Some(session) => {
            let queryable = session
                .declare_queryable(keys::of(robot, &format!("{}/**", keys::REQUEST)))
                .wait()
                .map_err(zenoh_error("the request queryable"))?;
            let (instance, stop, counters) =
                (instance.clone(), Arc::clone(&stop), Arc::clone(&counters));
            let askers = Askers {
                robot: robot.to_owned(),
                users: users.clone(),
                operators: config
                    .requests
                    .as_ref()
                    .map(|r| r.operators.clone())
                    .unwrap_or_default(),
                events: audit_sender,
            };
            Some(
                std::thread::Builder::new()
                    .name("requests".into())
                    .spawn(move || {
                        serve_requests(&queryable, &instance, &stop, &counters, &askers);
                        drop(session);
                    })
                    .context("spawning the request thread")?,
            )
        }
        None => None,
    };
    let mut relay = Relay::new(
        &open,
        config,
        requests_endpoints.clone(),
        Arc::clone(&counters),
        audit,
        Watched {
            saw: zenoh_saw,
            reading_users,
            denials_seen: std::collections::BTreeSet::new(),
        },
    )?;
    println!(
        "wmr-bridge: robot {robot} ready: reading ({}) on {}, requests on {}",
        if config.reading.open {
            "OPEN: anyone reads"
        } else {
            "authenticated"
        },
        match (
            config.network.listen.is_empty(),
            config.network.connect.is_empty()
        ) {
            (false, _) => config.network.listen.join(" "),
            (true, false) => format!("the session to {}", config.network.connect.join(" ")),
            (true, true) => "the scouted network".to_owned(),
        },
        if requests_endpoints.is_empty() {
            "none (every request is refused)".to_owned()
        } else {
            requests_endpoints.join(" ")
        }
    );
    tracing::info!(robot, instance = instance.name(), "bridge ready");
    let result = relay.run(&instance, shutdown);
    stop.store(true, Ordering::Relaxed);
    if let Some(server) = server {
        let _ = server.join();
    }
    result
}

/// What the request thread and the relay count together.
#[derive(Debug, Default)]
struct Counters {
    taken: AtomicU64,
    refused: AtomicU64,
}

/// An event the request thread asks the relay to emit on the stack's events topic.
#[derive(Debug, Clone, Copy)]
struct AuditEvent {
    kind: EventKind,
    request: Option<NetworkRequest>,
    value: [f64; 2],
}

/// Who may ask the request thread, and where it reports.
struct Askers {
    robot: String,
    /// The users of the requests' users file, with their lines.
    users: Vec<(u32, String)>,
    /// `requests.operators`.
    operators: Vec<String>,
    events: std::sync::mpsc::Sender<AuditEvent>,
}

impl Askers {
    fn line_of(&self, user: &str) -> Option<u32> {
        self.users
            .iter()
            .find(|(_, u)| u == user)
            .map(|(line, _)| *line)
    }

    fn is_operator(&self, user: &str) -> bool {
        self.line_of(user).is_some() && self.operators.iter().any(|o| o == user)
    }
}

/// Answers the authenticated peers' requests through the stack's own request path, one at a
/// time (each waits for the stack's answer), until `stop`. The key names the user (the
/// session's access control lets each user ask only under its own name); a user who is not an
/// operator is refused, and every request taken or refused is an event naming the user's line.
fn serve_requests(
    queryable: &zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    instance: &Instance,
    stop: &AtomicBool,
    counters: &Counters,
    askers: &Askers,
) {
    let mut seq = 0;
    while !stop.load(Ordering::Relaxed) {
        let query = match queryable.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(query)) => query,
            Ok(None) => continue,
            Err(_) => break,
        };
        seq += 1;
        let (user, name) = keys::user_and_request(query.key_expr().as_str())
            .map(|(u, n)| (u.to_owned(), n.to_owned()))
            .unwrap_or_default();
        let request = NetworkRequest::ALL.into_iter().find(|r| r.name() == name);
        let line = askers.line_of(&user);
        let user_value = f64::from(line.unwrap_or(0));
        let refusal = match request {
            None => Some(NetworkRefusal::UnknownRequest),
            Some(_) if !askers.is_operator(&user) => Some(NetworkRefusal::NotAnOperator),
            Some(_) => None,
        };
        let reply = if let Some(refusal) = refusal {
            counters.refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(
                robot = askers.robot,
                user,
                request = name,
                reason = refusal.name(),
                "refused a request of an authenticated peer"
            );
            let _ = askers.events.send(AuditEvent {
                kind: EventKind::NetworkRequestRefused,
                request,
                value: [f64::from(refusal as u32), user_value],
            });
            RequestReply {
                ok: false,
                answer: match refusal {
                    NetworkRefusal::NotAnOperator => format!(
                        "refused: user {user} is not an operator of robot {} (the bridge's \
                         requests.operators)",
                        askers.robot
                    ),
                    _ => format!("unknown request {name:?}: expected rearm, set or fault"),
                },
                refusal: Some(refusal.name().to_owned()),
            }
        } else {
            let text = query
                .payload()
                .map(|p| {
                    p.try_to_string()
                        .map(|s| s.into_owned())
                        .unwrap_or_default()
                })
                .unwrap_or_default();
            let outcome = handle_request(instance, &name, &text, seq);
            counters.taken.fetch_add(1, Ordering::Relaxed);
            tracing::info!(
                user,
                request = name,
                ok = outcome.is_ok(),
                "request from an operator"
            );
            let _ = askers.events.send(AuditEvent {
                kind: EventKind::NetworkRequestTaken,
                request,
                value: [if outcome.is_ok() { 1.0 } else { 0.0 }, user_value],
            });
            match outcome {
                Ok(answer) => RequestReply {
                    ok: true,
                    answer,
                    refusal: None,
                },
                Err(e) => RequestReply {
                    ok: false,
                    answer: format!("{e:#}"),
                    refusal: None,
                },
            }
        };
        let json = serde_json::to_string(&reply).unwrap_or_default();
        let _ = query
            .reply(query.key_expr().clone(), json)
            .encoding(Encoding::APPLICATION_JSON)
            .wait();
    }
}

/// Hands one request to the stack; its answer, or why it was refused.
fn handle_request(instance: &Instance, name: &str, text: &str, seq: u64) -> anyhow::Result<String> {
    let ask = |request: Request| -> anyhow::Result<String> {
        match send_request(instance, request, REQUEST_TIMEOUT)? {
            Answer::Done => Ok("done".to_owned()),
            Answer::Refused(reason) => {
                anyhow::bail!("refused by the stack: {}", describe_refusal(reason))
            }
        }
    };
    match name {
        "rearm" => ask(new_request(
            ProcessId::Bridge,
            seq,
            ProcessId::Plant,
            RequestKind::Rearm,
        ))
        .map(|_| "re-armed".to_owned()),
        "set" => {
            let assignments: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
            anyhow::ensure!(!assignments.is_empty(), "set: expected KEY=VALUE lines");
            wmr_runtime::parameters::set(instance, &assignments, REQUEST_TIMEOUT)
        }
        "fault" => {
            let fault: FaultRequest =
                serde_json::from_str(text).context("fault: not a fault request")?;
            let request = fault.to_request(seq).map_err(anyhow::Error::msg)?;
            ask(request).map(|_| "injected".to_owned())
        }
        other => anyhow::bail!("unknown request {other:?}: expected rearm, set or fault"),
    }
}

/// The stack as the bridge sees it while it runs: the tap and the events publisher.
struct Attached {
    _node: iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
    telemetry: TapSubscriber<ControllerTelemetry>,
    events: TapSubscriber<Event>,
    histograms: TapSubscriber<HistogramSnapshot>,
    status: TapSubscriber<RunStatus>,
    event_sink: EventSink,
    last_sample: Instant,
    last_tick: u64,
    /// Declared while attached; dropping it withdraws it.
    _token: zenoh::liveliness::LivelinessToken,
}

/// The open session's side of the bridge: publishers, queryables, and what it knows.
struct Relay<'a> {
    session: &'a zenoh::Session,
    robot: String,
    rate_hz: f64,
    telemetry: zenoh::pubsub::Publisher<'a>,
    events: zenoh::pubsub::Publisher<'a>,
    histograms: zenoh::pubsub::Publisher<'a>,
    safe_state: zenoh::pubsub::Publisher<'a>,
    status_queryable:
        zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    summary_queryable:
        zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    refusing_queryable:
        zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    /// When the next telemetry sample is due.
    next_telemetry: Instant,
    deserializer: hdrhistogram::serialization::Deserializer,
    status: Option<StatusReport>,
    state: Option<SafeState>,
    summary: RobotSummary,
    histogram_totals: BTreeMap<String, LatencyHistogram>,
    counters: Arc<Counters>,
    /// The request thread's events, emitted while the stack runs.
    audit: std::sync::mpsc::Receiver<AuditEvent>,
    /// What Zenoh refused ([`ZenohWatch`]).
    watched: Watched,
    /// Whether reading is open (a request on the reading session is then unauthenticated).
    open_reading: bool,
}

impl<'a> Relay<'a> {
    fn new(
        session: &'a zenoh::Session,
        config: &BridgeConfig,
        requests_endpoints: Vec<String>,
        counters: Arc<Counters>,
        audit: std::sync::mpsc::Receiver<AuditEvent>,
        watched: Watched,
    ) -> anyhow::Result<Self> {
        let robot = config.robot.as_str();
        let publisher = |topic: &str, encoding: Encoding| {
            session
                .declare_publisher(keys::of(robot, topic))
                .encoding(encoding)
                .wait()
                .map_err(zenoh_error("a publisher"))
        };
        let queryable = |key: String| {
            session
                .declare_queryable(key)
                .wait()
                .map_err(zenoh_error("a queryable"))
        };
        Ok(Self {
            session,
            robot: robot.to_owned(),
            rate_hz: config.rate_hz,
            telemetry: publisher(
                keys::TELEMETRY,
                Encoding::APPLICATION_PROTOBUF.with_schema("wmr_rt.ControllerTelemetry"),
            )?,
            events: publisher(keys::EVENTS, Encoding::APPLICATION_JSON)?,
            histograms: publisher(keys::HISTOGRAMS, Encoding::APPLICATION_JSON)?,
            safe_state: publisher(keys::SAFE_STATE, Encoding::APPLICATION_JSON)?,
            status_queryable: queryable(keys::of(robot, keys::STATUS))?,
            summary_queryable: queryable(keys::of(robot, keys::SUMMARY))?,
            refusing_queryable: queryable(keys::of(robot, &format!("{}/**", keys::REQUEST)))?,
            next_telemetry: Instant::now(),
            deserializer: hdrhistogram::serialization::Deserializer::new(),
            status: None,
            state: None,
            summary: RobotSummary {
                robot: robot.to_owned(),
                instance: config.instance.clone(),
                stack_up: false,
                rate_hz: config.rate_hz,
                requests_endpoints,
                published: BTreeMap::new(),
                requests_taken: 0,
                requests_refused: 0,
                logins_refused: 0,
                writes_denied: 0,
                histograms: BTreeMap::new(),
            },
            histogram_totals: BTreeMap::new(),
            counters,
            audit,
            watched,
            open_reading: config.reading.open,
        })
    }

    fn run(&mut self, instance: &Instance, shutdown: &Shutdown) -> anyhow::Result<()> {
        let mut attached: Option<Attached> = None;
        let mut last_check = Instant::now() - RUNNING_CHECK;
        while !shutdown.requested() {
            if last_check.elapsed() >= RUNNING_CHECK {
                last_check = Instant::now();
                match attached.as_ref() {
                    None if instance.require_running().is_ok() => {
                        match self.attach(instance) {
                            Ok(stack) => {
                                tracing::info!(robot = self.robot, "the stack runs: up");
                                attached = Some(stack);
                            }
                            // A stack that is starting has its lock before its topics.
                            Err(e) => tracing::debug!("not attached yet: {e:#}"),
                        }
                    }
                    Some(stack)
                        if instance.require_running().is_err()
                            || stack.last_sample.elapsed() > STALE_AFTER =>
                    {
                        tracing::warn!(robot = self.robot, "the stack stopped: down");
                        attached = None;
                        self.detached();
                        // The bridge's node was perhaps the instance's last: then nothing of
                        // the stopped stack is left behind.
                        let _ = instance.remove_segment_if_unused();
                    }
                    _ => {}
                }
            }
            if let Some(stack) = attached.as_mut() {
                self.drain(stack);
            }
            self.answer_queries(attached.as_mut());
            std::thread::sleep(POLL);
        }
        if attached.take().is_some() {
            let _ = instance.remove_segment_if_unused();
        }
        Ok(())
    }

    fn attach(&mut self, instance: &Instance) -> anyhow::Result<Attached> {
        let node = instance.node("bridge")?;
        let events_topic = open_running_topic::<Event>(&node, instance, Topic::Events)?;
        let stack = Attached {
            telemetry: subscribe(&node, instance, Topic::Telemetry, TAP_BUFFER)?,
            events: subscribe(&node, instance, Topic::Events, TAP_BUFFER)?,
            histograms: subscribe(&node, instance, Topic::Histograms, TAP_BUFFER)?,
            status: subscribe(&node, instance, Topic::Status, 2)?,
            event_sink: EventSink::on(&events_topic, instance, ProcessId::Bridge)?,
            _node: node,
            last_sample: Instant::now(),
            last_tick: 0,
            _token: self
                .session
                .liveliness()
                .declare_token(keys::of(&self.robot, keys::ALIVE))
                .wait()
                .map_err(zenoh_error("the liveliness token"))?,
        };
        self.summary.stack_up = true;
        self.histogram_totals.clear();
        Ok(stack)
    }

    fn detached(&mut self) {
        self.summary.stack_up = false;
        self.status = None;
        if let Some(state) = self.state.as_mut() {
            state.plant = "down".into();
            state.controller = "down".into();
        }
        self.publish_state();
    }

    fn put(&mut self, which: Which, payload: Vec<u8>) {
        let (publisher, key) = match which {
            Which::Telemetry => (&self.telemetry, keys::TELEMETRY),
            Which::Events => (&self.events, keys::EVENTS),
            Which::Histograms => (&self.histograms, keys::HISTOGRAMS),
            Which::SafeState => (&self.safe_state, keys::SAFE_STATE),
        };
        // Zenoh drops what a congested link cannot take (the default for puts): a cut-off
        // network costs the bridge nothing but the samples.
        if publisher.put(payload).wait().is_ok() {
            match self.summary.published.get_mut(key) {
                Some(count) => *count += 1,
                None => {
                    self.summary.published.insert(key.to_owned(), 1);
                }
            }
        }
    }

    fn publish_state(&mut self) {
        if let Some(json) = self.state.as_ref().and_then(|s| serde_json::to_vec(s).ok()) {
            self.put(Which::SafeState, json);
        }
    }

    fn drain(&mut self, stack: &mut Attached) {
        let mut newest = None;
        while let Ok(Some(t)) = stack.telemetry.receive() {
            stack.last_sample = Instant::now();
            stack.last_tick = t.tick;
            newest = Some(*t);
        }
        // The newest sample at most every 1/rate s of the bridge's clock: the network's rate,
        // whatever the stack's period.
        if let Some(t) = newest
            && Instant::now() >= self.next_telemetry
        {
            self.next_telemetry = Instant::now() + Duration::from_secs_f64(1.0 / self.rate_hz);
            self.relay_telemetry(&t);
        }
        while let Ok(Some(event)) = stack.events.receive() {
            let record = EventRecord::of(&event);
            match record.detail {
                EventDetail::SafeStopEntered { .. } | EventDetail::SafeStopCleared { .. } => {
                    let plant = if matches!(record.detail, EventDetail::SafeStopEntered { .. }) {
                        "safe_stop"
                    } else {
                        "running"
                    };
                    let controller = self
                        .state
                        .as_ref()
                        .map_or_else(|| "tracking".to_owned(), |s| s.controller.clone());
                    let plant_time_s = self.state.as_ref().map_or(0.0, |s| s.plant_time_s);
                    self.state = Some(SafeState {
                        plant: plant.into(),
                        controller,
                        plant_time_s,
                    });
                    self.publish_state();
                }
                _ => {}
            }
            if let Ok(json) = serde_json::to_vec(&record) {
                self.put(Which::Events, json);
            }
        }
        while let Ok(Some(h)) = stack.histograms.receive() {
            let Some((recorded, interval)) =
                HistogramInterval::of_snapshot(&h, &mut self.deserializer)
            else {
                continue;
            };
            match self.histogram_totals.get_mut(&recorded.name) {
                Some(total) => total.add_interval(&interval),
                None => {
                    let mut total = LatencyHistogram::new();
                    total.add_interval(&interval);
                    self.histogram_totals.insert(recorded.name.clone(), total);
                }
            }
            if let Ok(json) = serde_json::to_vec(&recorded) {
                self.put(Which::Histograms, json);
            }
        }
        let mut newest_status = None;
        while let Ok(Some(status)) = stack.status.receive() {
            stack.last_sample = Instant::now();
            newest_status = Some(StatusReport::of(&status));
        }
        if let Some(report) = newest_status {
            self.state = Some(SafeState {
                plant: report.plant.clone(),
                controller: report.controller.clone(),
                plant_time_s: report.plant_time_s,
            });
            self.status = Some(report);
            self.publish_state();
        }
    }

    fn relay_telemetry(&mut self, t: &ControllerTelemetry) {
        use prost::Message;
        let payload = wmr_rundir::mcap_log::wire::ControllerTelemetry::from(t).encode_to_vec();
        self.put(Which::Telemetry, payload);
    }

    /// Answers `status` and `summary`, refuses every request that reached the reading session,
    /// and emits the request thread's events (in the stack's log when it runs).
    fn answer_queries(&mut self, mut stack: Option<&mut Attached>) {
        while let Ok(saw) = self.watched.saw.try_recv() {
            match saw {
                ZenohSaw::LoginRefused { refusal, peer } => {
                    self.summary.logins_refused += 1;
                    tracing::warn!(
                        robot = self.robot,
                        ?refusal,
                        peer = ?peer,
                        "Zenoh refused a peer's login"
                    );
                    if let Some(stack) = stack.as_deref_mut() {
                        stack.event_sink.emit(
                            EventKind::NetworkLoginRefused,
                            stack.last_tick,
                            refusal as u64,
                            [peer.map_or(-1.0, wmr_shared_types::pack_ipv4_endpoint), 0.0],
                        );
                    }
                }
                ZenohSaw::WriteDenied(denial) => {
                    self.summary.writes_denied += 1;
                    // One event per peer, write and key (a spoofer's every put would be one
                    // otherwise), for at most MAX_DENIALS_RECORDED of them: the count goes on.
                    if self.watched.denials_seen.len() >= MAX_DENIALS_RECORDED
                        || !self.watched.denials_seen.insert((
                            denial.zid.clone(),
                            denial.write as u32,
                            denial.key.clone(),
                        ))
                    {
                        continue;
                    }
                    let own_robot = denial.key.starts_with(&keys::of(&self.robot, ""));
                    let user_line = denial
                        .user
                        .as_ref()
                        .and_then(|user| self.watched.reading_users.iter().find(|(_, u)| u == user))
                        .map_or(0, |(line, _)| *line);
                    tracing::warn!(
                        robot = self.robot,
                        zid = denial.zid,
                        user = denial.user.as_deref().unwrap_or("(none)"),
                        write = denial.write.name(),
                        key = denial.key,
                        "access control denied a peer's write on the fleet's keys"
                    );
                    if let Some(stack) = stack.as_deref_mut() {
                        stack.event_sink.emit(
                            EventKind::NetworkWriteDenied,
                            stack.last_tick,
                            denial.write as u64,
                            [f64::from(user_line), f64::from(u8::from(own_robot))],
                        );
                    }
                }
            }
        }
        while let Ok(audit) = self.audit.try_recv() {
            if let Some(stack) = stack.as_deref_mut() {
                stack.event_sink.emit(
                    audit.kind,
                    stack.last_tick,
                    audit.request.map_or(0, |r| r as u64),
                    audit.value,
                );
            }
        }
        while let Ok(Some(query)) = self.status_queryable.try_recv() {
            let _ = match &self.status {
                Some(status) => query
                    .reply(
                        keys::of(&self.robot, keys::STATUS),
                        serde_json::to_vec(status).unwrap_or_default(),
                    )
                    .encoding(Encoding::APPLICATION_JSON)
                    .wait(),
                // A robot whose bridge is up but whose stack is not: the fleet lists it down.
                // A reply on the robot's own key (an error reply carries the query's key,
                // `wmr/*/status`, which the reading session's access control does not let out).
                None => query
                    .reply(
                        keys::of(&self.robot, keys::STATUS),
                        serde_json::to_vec(&StatusUnavailable {
                            robot: self.robot.clone(),
                            error: "its stack is not running (or has no status yet)".into(),
                        })
                        .unwrap_or_default(),
                    )
                    .encoding(Encoding::APPLICATION_JSON)
                    .wait(),
            };
        }
        while let Ok(Some(query)) = self.summary_queryable.try_recv() {
            self.summary.requests_taken = self.counters.taken.load(Ordering::Relaxed);
            self.summary.requests_refused = self.counters.refused.load(Ordering::Relaxed);
            self.summary.histograms = self
                .histogram_totals
                .iter()
                .map(|(name, h)| (name.clone(), h.summary()))
                .collect();
            let _ = query
                .reply(
                    keys::of(&self.robot, keys::SUMMARY),
                    serde_json::to_vec(&self.summary).unwrap_or_default(),
                )
                .encoding(Encoding::APPLICATION_JSON)
                .wait();
        }
        while let Ok(Some(query)) = self.refusing_queryable.try_recv() {
            let name = query
                .key_expr()
                .as_str()
                .rsplit('/')
                .next()
                .unwrap_or_default();
            let request = NetworkRequest::ALL.into_iter().find(|r| r.name() == name);
            let refusal = match request {
                None => NetworkRefusal::UnknownRequest,
                Some(_) if self.open_reading => NetworkRefusal::Unauthenticated,
                Some(_) => NetworkRefusal::ReadingSession,
            };
            self.counters.refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(
                robot = self.robot,
                request = name,
                reason = refusal.name(),
                "refused a request on the reading session"
            );
            if let Some(stack) = stack.as_deref_mut() {
                stack.event_sink.emit(
                    EventKind::NetworkRequestRefused,
                    stack.last_tick,
                    request.map_or(0, |r| r as u64),
                    [f64::from(refusal as u32), 0.0],
                );
            }
            let reply = RequestReply {
                ok: false,
                answer: format!(
                    "refused: robot {} takes requests only on its requests endpoint, from its \
                     operators (wmr-fleet --user and --password-file; docs/fleet.md)",
                    self.robot
                ),
                refusal: Some(refusal.name().to_owned()),
            };
            let _ = query
                .reply(
                    query.key_expr().clone(),
                    serde_json::to_vec(&reply).unwrap_or_default(),
                )
                .encoding(Encoding::APPLICATION_JSON)
                .wait();
        }
    }
}

/// Most distinct denied writes (peer, write, key) recorded as events; beyond, only counted.
const MAX_DENIALS_RECORDED: usize = 256;

/// What the relay learns from Zenoh's own lines, and what it needs to record it.
struct Watched {
    /// What a [`ZenohWatch`] saw.
    saw: std::sync::mpsc::Receiver<ZenohSaw>,
    /// The reading users file's users, by line (a denied peer's user as its line).
    reading_users: Vec<(u32, String)>,
    /// The denied writes recorded so far (peer, write, key).
    denials_seen: std::collections::BTreeSet<(String, u32, String)>,
}

/// The bridge's publications.
#[derive(Debug, Clone, Copy)]
enum Which {
    Telemetry,
    Events,
    Histograms,
    SafeState,
}
