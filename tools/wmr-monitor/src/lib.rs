//! `wmr-monitor`: watch and tune a running wmr-rt instance from Foxglove.
//!
//! A non-real-time process that subscribes the instance's topics as one more subscriber with
//! safe overflow (a slow or stopped monitor loses its own oldest samples; it never slows or
//! blocks a loop) and serves a Foxglove WebSocket (the `foxglove` crate's server) with the
//! channels and schemas of `run.mcap` ([`wmr_rundir::mcap_log::channel_specs`]): sensor,
//! command and telemetry decimated to `--rate`, the poses of the robot and the reference in
//! `world`, every event (also as a log message), every histogram interval, and `/status` (the
//! logger's figures so far: lost samples, misses). The controller's run-time parameters are the
//! server's Foxglove parameters: a client's get goes through the controller's own parameter
//! service.
//!
//! **Only the owner changes the robot.** The monitor is read-only by default (`--writes none`):
//! every `setParameters` is refused and recorded (`MonitorRequestRefused`: the client's address,
//! its uid, each key asked). With `--writes owner`, a set goes through the parameter service
//! (every check of `wmr-stack set` applies) only for a client on loopback whose socket belongs to
//! the uid running the monitor (the kernel's socket tables say whose it is: [`peer`]); any other
//! client is refused and recorded the same way. Each connection gets a Foxglove server of its
//! own behind the monitor's listener, so that every request is known to come from that client.
//! A monitor that cannot listen on its address says so as an event (`MonitorUnavailable`).

pub mod peer;

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use anyhow::Context;
use foxglove::websocket::{
    Capability, GetParametersResponder, Parameter, ParameterHandler, ParameterValue,
    SetParametersResponder, Status,
};
use foxglove::{
    ChannelBuilder, PartialMetadata, RawChannel, WebSocketServer, WebSocketServerHandle,
};
use iceoryx2::prelude::*;
use wmr_rundir::mcap_log::{HistogramInterval, RunChannel, RunEncoder, channel_specs};
use wmr_rundir::records::{EventRecord, StatusReport};
use wmr_runtime::loop_kit::EventSink;
use wmr_runtime::tap::{TapSubscriber, TickDecimator, subscribe};
use wmr_runtime::{Instance, Shutdown, Topic};
use wmr_shared_types::{
    ActuatorCommand, ControllerTelemetry, Event, EventKind, HistogramSnapshot, ProcessId,
    RunStatus, SensorSample,
};

use crate::peer::Peer;

/// The monitor's own channel beside the run's: the logger's status, about once a second.
pub const STATUS_TOPIC: &str = "/status";

/// Highest `--rate`, Hz (the loops' own rate).
pub const MAX_RATE_HZ: f64 = 1000.0;

/// How the monitor runs.
#[derive(Debug, Clone)]
pub struct MonitorOptions {
    /// The instance to watch.
    pub instance: String,
    /// Host and port of the WebSocket server.
    pub listen: String,
    /// Rate of the sensor, command, telemetry and pose channels, Hz.
    pub rate_hz: f64,
    /// How long to wait for the instance to run, s.
    pub wait_s: f64,
    /// Who may change the robot's parameters through the monitor.
    pub writes: Writes,
    /// The run directory of the instance, when known: a reference from a file (its
    /// `scenario.toml` and the trajectory or path it names) is shown as `/reference/path`.
    pub run_dir: Option<std::path::PathBuf>,
}

/// How often the monitor publishes the planned path again (a client that subscribes later sees
/// it within this), s.
pub const PATH_REPUBLISH_S: f64 = 2.0;

/// The planned path of the run in `run_dir` as an encoded `/reference/path` message (`None`: no
/// run directory, or a reference that is not from a file); a scenario that does not load is a
/// warning, not an error (the monitor shows the rest).
fn planned_path(run_dir: Option<&std::path::Path>) -> Option<Vec<u8>> {
    use foxglove::Encode;
    let scenario_file = run_dir?.join("scenario.toml");
    let scenario = match wmr_config::Scenario::from_file(&scenario_file) {
        Ok(scenario) => scenario,
        Err(e) => {
            tracing::warn!(
                "monitor: no planned path from {}: {e}",
                scenario_file.display()
            );
            return None;
        }
    };
    let recorded = wmr_rundir::mcap_log::RecordedReference::of(&scenario.reference)?;
    let mut data = Vec::new();
    Encode::encode(&recorded.scene(), &mut data).ok()?;
    Some(data)
}

/// Who may change the robot through the monitor (`--writes`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Writes {
    /// Nobody: every set is refused and recorded (the default).
    #[default]
    None,
    /// Clients on loopback whose socket belongs to the monitor's own uid (the stack's owner).
    Owner,
}

impl Writes {
    /// Parses `none` or `owner`.
    pub fn parse(text: &str) -> Result<Self, String> {
        match text {
            "none" => Ok(Self::None),
            "owner" => Ok(Self::Owner),
            other => Err(format!(
                "--writes {other} is not allowed: expected none (read-only, the default) or owner"
            )),
        }
    }
}

/// The most clients served at once (each has a Foxglove server of its own).
pub const MAX_CLIENTS: usize = 8;

/// Subscriber buffers: a few polls of a 1 kHz topic (the monitor polls every 5 ms; what
/// overflows is the monitor's loss alone).
const SAMPLE_BUFFER: usize = 64;
/// Poll period of the monitor's loop.
const POLL: Duration = Duration::from_millis(5);

type Sub<T> = TapSubscriber<T>;

struct Subscribers {
    sensor: Sub<SensorSample>,
    command: Sub<ActuatorCommand>,
    telemetry: Sub<ControllerTelemetry>,
    events: Sub<Event>,
    histograms: Sub<HistogramSnapshot>,
    status: Sub<RunStatus>,
}

/// How long a monitor that cannot serve waits for the logger to take its `MonitorUnavailable`.
const RECORD_TIMEOUT: Duration = Duration::from_secs(3);

/// Waits until the logger's status says the monitor is down (the logger took the
/// `MonitorUnavailable` event: a publisher that went at once would take its event with it, as
/// it once did), at most [`RECORD_TIMEOUT`] (then a warning: the event may be lost).
fn wait_until_recorded(
    node: &iceoryx2::node::Node<ipc::Service>,
    instance: &wmr_runtime::Instance,
    events: &EventSink,
) {
    let subscriber =
        wmr_runtime::ipc::open_running_topic::<RunStatus>(node, instance, Topic::Status)
            .ok()
            .and_then(|topic| topic.subscriber_builder().create().ok());
    let start = Instant::now();
    while start.elapsed() < RECORD_TIMEOUT {
        events.update_connections();
        if let Some(subscriber) = &subscriber {
            while let Ok(Some(status)) = subscriber.receive() {
                if status.services_down & wmr_shared_types::service_flags::MONITOR != 0 {
                    return;
                }
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    tracing::warn!(
        "the logger did not confirm the MonitorUnavailable event within {RECORD_TIMEOUT:?}"
    );
}

/// Runs the monitor until a termination signal or the instance stops. The last process of the
/// instance to leave removes its node-counter segment: a monitor that outlived its stack leaves
/// nothing behind.
pub fn run(options: &MonitorOptions) -> anyhow::Result<()> {
    let instance = Instance::new(&options.instance).context("--instance")?;
    let served = serve(options, &instance);
    let _ = instance.remove_segment_if_unused();
    served
}

fn serve(options: &MonitorOptions, instance: &Instance) -> anyhow::Result<()> {
    anyhow::ensure!(
        options.rate_hz.is_finite() && options.rate_hz > 0.0 && options.rate_hz <= MAX_RATE_HZ,
        "--rate {} is not allowed: expected a rate > 0 and <= {MAX_RATE_HZ} Hz",
        options.rate_hz
    );
    let (host, port) = options
        .listen
        .rsplit_once(':')
        .and_then(|(host, port)| Some((host.to_owned(), port.parse::<u16>().ok()?)))
        .with_context(|| format!("--listen {}: expected HOST:PORT", options.listen))?;
    let shutdown = Shutdown::install()?;
    // A stack that is starting has its lock before its topics: wait for both.
    let start = Instant::now();
    let (_node, subscribers) = loop {
        let attempt = instance
            .require_running()
            .map_err(anyhow::Error::new)
            .and_then(|()| subscribe_all(instance));
        match attempt {
            Ok(subscribed) => break subscribed,
            Err(e) if start.elapsed().as_secs_f64() >= options.wait_s || shutdown.requested() => {
                return Err(e.context(format!("waited {} s for the instance", options.wait_s)));
            }
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    };
    // The channels first, so that a client sees them all on connection.
    let channels = channel_specs()
        .into_iter()
        .map(|spec| {
            ChannelBuilder::new(spec.topic)
                .message_encoding(spec.message_encoding)
                .schema(spec.schema)
                .build_raw()
                .with_context(|| format!("channel {}", spec.topic))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let status_channel = {
        use foxglove::Encode;
        ChannelBuilder::new(STATUS_TOPIC)
            .message_encoding(StatusReport::get_message_encoding())
            .schema(StatusReport::get_schema())
            .build_raw()
            .context("channel /status")?
    };
    let node = instance.node("monitor-events")?;
    let events_topic =
        wmr_runtime::ipc::open_running_topic::<Event>(&node, instance, Topic::Events)?;
    let mut event_sink = EventSink::on(&events_topic, instance, ProcessId::Monitor)?;
    let listener = match TcpListener::bind((host.as_str(), port)) {
        Ok(listener) => listener,
        Err(e) => {
            // value[0]: the OS error (98: another process holds the port).
            let os_error = e.raw_os_error().unwrap_or(-1);
            event_sink.emit(
                EventKind::MonitorUnavailable,
                0,
                u64::from(port),
                [f64::from(os_error), 0.0],
            );
            wait_until_recorded(&node, instance, &event_sink);
            return Err(anyhow::Error::new(e).context(format!(
                "listening on {} (event MonitorUnavailable)",
                options.listen
            )));
        }
    };
    let local = listener.local_addr().context("the listener's address")?;
    let (requests, asked) = mpsc::channel::<Asked>();
    let context = Arc::new(ClientContext {
        instance: instance.clone(),
        writes: options.writes,
        owner_uid: owner_uid(),
        requests,
        clients: AtomicUsize::new(0),
    });
    std::thread::Builder::new()
        .name("monitor-accept".into())
        .spawn(move || accept_loop(&listener, local, &context))
        .context("starting the monitor's accept thread")?;
    tracing::info!(
        instance = instance.name(),
        port = local.port(),
        writes = ?options.writes,
        "serving Foxglove on ws://{}",
        options.listen
    );
    let mut relay = Relay {
        encoder: None,
        channels,
        status_channel,
        rate_hz: options.rate_hz,
        sensor: TickDecimator::new(1),
        command: TickDecimator::new(1),
        telemetry: TickDecimator::new(1),
        deserializer: hdrhistogram::serialization::Deserializer::new(),
        plant_time_ns: 0,
    };
    let path = planned_path(options.run_dir.as_deref());
    let mut last_path: Option<Instant> = None;
    let mut last_running_check = Instant::now();
    while !shutdown.requested() {
        relay.drain(&subscribers);
        if let Some(path) = &path
            && last_path.is_none_or(|t| t.elapsed().as_secs_f64() >= PATH_REPUBLISH_S)
        {
            last_path = Some(Instant::now());
            relay.channels[RunChannel::ReferencePath as usize]
                .log_with_meta(path, PartialMetadata::with_log_time(relay.plant_time_ns));
        }
        while let Ok(request) = asked.try_recv() {
            let kind = if request.taken {
                EventKind::MonitorRequestTaken
            } else {
                EventKind::MonitorRequestRefused
            };
            event_sink.emit(
                kind,
                0,
                request.key_index,
                [
                    request.peer.uid.map_or(-1.0, f64::from),
                    request.peer.packed_ipv4(),
                ],
            );
        }
        if last_running_check.elapsed() > Duration::from_secs(1) {
            last_running_check = Instant::now();
            if instance.require_running().is_err() {
                tracing::info!(instance = instance.name(), "the instance stopped");
                break;
            }
        }
        std::thread::sleep(POLL);
    }
    Ok(())
}

/// A node of the monitor and its subscribers to the instance's topics.
fn subscribe_all(instance: &Instance) -> anyhow::Result<(Node<ipc::Service>, Subscribers)> {
    let node = instance.node("monitor")?;
    let subscribers = Subscribers {
        sensor: subscribe(&node, instance, Topic::Sensor, SAMPLE_BUFFER)?,
        command: subscribe(&node, instance, Topic::Command, SAMPLE_BUFFER)?,
        telemetry: subscribe(&node, instance, Topic::Telemetry, SAMPLE_BUFFER)?,
        events: subscribe(&node, instance, Topic::Events, SAMPLE_BUFFER)?,
        histograms: subscribe(&node, instance, Topic::Histograms, SAMPLE_BUFFER)?,
        status: subscribe(&node, instance, Topic::Status, 2)?,
    };
    Ok((node, subscribers))
}

/// What the monitor relays: decimation state and the encoder of the run's channels.
struct Relay {
    /// The encoder of the run's channels, once the control period is known (from the first
    /// sensor sample after tick 0).
    encoder: Option<RunEncoder>,
    channels: Vec<Arc<RawChannel>>,
    status_channel: Arc<RawChannel>,
    rate_hz: f64,
    /// The decimation of the 1 kHz channels to `rate_hz`.
    sensor: TickDecimator,
    command: TickDecimator,
    telemetry: TickDecimator,
    deserializer: hdrhistogram::serialization::Deserializer,
    /// Plant time of the newest sensor sample, ns.
    plant_time_ns: u64,
}

impl Relay {
    fn drain(&mut self, subscribers: &Subscribers) {
        if self.encoder.is_none() {
            // The period of the run: plant time over ticks.
            while let Ok(Some(s)) = subscribers.sensor.receive() {
                if s.tick > 0 {
                    let period_s = s.plant_time_ns as f64 * 1e-9 / s.tick as f64;
                    self.encoder = Some(RunEncoder::new(period_s));
                    self.sensor = TickDecimator::for_rate(period_s, self.rate_hz);
                    self.command = self.sensor;
                    self.telemetry = self.sensor;
                }
            }
        }
        let Some(encoder) = self.encoder.as_mut() else {
            return;
        };
        let channels = &self.channels;
        let emit = |c: RunChannel, ns: u64, data: &[u8]| {
            channels[c as usize].log_with_meta(data, PartialMetadata::with_log_time(ns));
        };
        while let Ok(Some(s)) = subscribers.sensor.receive() {
            self.plant_time_ns = s.plant_time_ns;
            if self.sensor.due(s.tick) {
                encoder.sensor(&s, emit);
            }
        }
        while let Ok(Some(c)) = subscribers.command.receive() {
            if self.command.due(c.tick) {
                encoder.command(&c, emit);
            }
        }
        while let Ok(Some(t)) = subscribers.telemetry.receive() {
            if self.telemetry.due(t.tick) {
                encoder.telemetry(&t, emit);
            }
        }
        while let Ok(Some(e)) = subscribers.events.receive() {
            encoder.event(&EventRecord::of(&e), emit);
        }
        while let Ok(Some(h)) = subscribers.histograms.receive() {
            if let Some((recorded, _)) = HistogramInterval::of_snapshot(&h, &mut self.deserializer)
            {
                encoder.histogram(&recorded, emit);
            }
        }
        while let Ok(Some(status)) = subscribers.status.receive() {
            if let Ok(json) = serde_json::to_vec(&StatusReport::of(&status)) {
                let ns = (status.plant_time_s * 1e9).round() as u64;
                self.status_channel
                    .log_with_meta(&json, PartialMetadata::with_log_time(ns));
            }
        }
    }
}

/// The uid the monitor runs as: the stack's owner (the instance's IPC files are owner-only).
fn owner_uid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// A key a client asked to change, refused or taken, handed to the main loop (which owns the
/// events publisher): who asked, for every request.
#[derive(Debug, Clone, Copy)]
struct Asked {
    /// The key's index in `SETTABLE` (`u64::MAX`: no such key).
    key_index: u64,
    peer: Peer,
    /// Taken (handed to the controller) rather than refused.
    taken: bool,
}

/// A parameter's name as a client sends it (`k_x` or `controller.k_x`) as its index in
/// `SETTABLE` (`u64::MAX`: no such key).
fn settable_index(name: &str) -> u64 {
    let key = name.strip_prefix("controller.").unwrap_or(name);
    wmr_controller::parameters::SETTABLE
        .iter()
        .position(|k| *k == key)
        .map_or(u64::MAX, |i| i as u64)
}

/// What every client's server shares.
struct ClientContext {
    instance: Instance,
    writes: Writes,
    owner_uid: u32,
    requests: mpsc::Sender<Asked>,
    clients: AtomicUsize,
}

/// Accepts clients until the process ends: each gets a Foxglove server of its own on loopback,
/// spliced to its connection.
fn accept_loop(listener: &TcpListener, local: SocketAddr, context: &Arc<ClientContext>) {
    for stream in listener.incoming() {
        let stream = match stream {
            Ok(stream) => stream,
            Err(e) => {
                tracing::warn!("monitor: accepting a client: {e}");
                std::thread::sleep(Duration::from_millis(50));
                continue;
            }
        };
        let Ok(addr) = stream.peer_addr() else {
            continue;
        };
        if context.clients.fetch_add(1, Ordering::SeqCst) >= MAX_CLIENTS {
            context.clients.fetch_sub(1, Ordering::SeqCst);
            tracing::warn!("monitor: {addr} refused: already {MAX_CLIENTS} clients");
            continue;
        }
        let peer = Peer::identify(addr, local);
        let context = Arc::clone(context);
        let served = std::thread::Builder::new()
            .name("monitor-client".into())
            .spawn(move || {
                if let Err(e) = serve_client(stream, peer, &context) {
                    tracing::warn!("monitor: client {}: {e:#}", peer.addr);
                }
                context.clients.fetch_sub(1, Ordering::SeqCst);
            });
        if let Err(e) = served {
            tracing::warn!("monitor: no thread for client {addr}: {e}");
        }
    }
}

/// Serves one client: a Foxglove server of its own on an ephemeral loopback port (the channels
/// are the process's, so it sees them all), the client's connection spliced to it both ways.
fn serve_client(client: TcpStream, peer: Peer, context: &Arc<ClientContext>) -> anyhow::Result<()> {
    let may_write = context.writes == Writes::Owner && peer.uid == Some(context.owner_uid);
    tracing::info!(
        client = %peer.addr,
        uid = ?peer.uid,
        may_write,
        "monitor: a client connected"
    );
    let server_handle: SharedServer = Arc::new(Mutex::new(None));
    let parameters = Arc::new(FoxgloveParameters {
        context: Arc::clone(context),
        peer,
        may_write,
        server: Arc::clone(&server_handle),
    });
    let server = WebSocketServer::new()
        .name(format!("wmr-rt {}", context.instance.name()))
        .bind("127.0.0.1", 0)
        .capabilities([Capability::Parameters])
        .parameter_handler(parameters)
        .start_blocking()
        .context("starting the client's WebSocket server")?;
    let inner = match TcpStream::connect(("127.0.0.1", server.port())) {
        Ok(inner) => inner,
        Err(e) => {
            let _ = server.stop();
            return Err(anyhow::Error::new(e).context("connecting to the client's server"));
        }
    };
    let port = server.port();
    if let Ok(mut slot) = server_handle.lock() {
        *slot = Some(server);
    }
    tracing::debug!(port, "monitor: the client's server");
    let (client_read, inner_write) = (client.try_clone()?, inner.try_clone()?);
    let upstream = std::thread::Builder::new()
        .name("monitor-splice".into())
        .spawn(move || splice(client_read, inner_write))?;
    splice(inner, client);
    let _ = upstream.join();
    let server = server_handle.lock().ok().and_then(|mut slot| slot.take());
    if let Some(server) = server {
        let _ = server.stop();
    }
    Ok(())
}

/// Copies `from` into `to` until either closes, then shuts both down.
fn splice(mut from: TcpStream, mut to: TcpStream) {
    let _ = std::io::copy(&mut from, &mut to);
    let _ = from.shutdown(std::net::Shutdown::Both);
    let _ = to.shutdown(std::net::Shutdown::Both);
}

/// The controller's run-time parameters as one client's Foxglove parameters: a get goes through
/// the controller's parameter service (on a thread of its own: it waits for the controller's
/// answer); a set too, when this client may write, else it is refused and recorded.
struct FoxgloveParameters {
    context: Arc<ClientContext>,
    peer: Peer,
    may_write: bool,
    server: SharedServer,
}

/// One client's server, once started (taken out to stop it).
type SharedServer = Arc<Mutex<Option<WebSocketServerHandle>>>;

/// How long a Foxglove parameter request waits for the parameter service.
const PARAMETER_TIMEOUT: Duration = Duration::from_secs(2);

impl FoxgloveParameters {
    /// The parameters in effect (`names`: all when empty), as Foxglove parameters.
    fn current(instance: &Instance, names: &[String]) -> anyhow::Result<Vec<Parameter>> {
        let listing = wmr_runtime::parameters::get(instance, &names.join(" "), PARAMETER_TIMEOUT)?;
        Ok(parse_listing(&listing))
    }

    fn status(server: &SharedServer, status: Status) {
        if let Ok(slot) = server.lock()
            && let Some(server) = slot.as_ref()
        {
            server.publish_status(status);
        }
    }

    /// Why this client may not write, for its status line.
    fn refusal_reason(&self) -> String {
        match (self.context.writes, self.peer.uid) {
            (Writes::None, _) => {
                "the monitor is read-only (start it with --writes owner to allow the stack's owner)"
                    .into()
            }
            (Writes::Owner, Some(uid)) => format!(
                "only the stack's owner (uid {}) may change the robot; this client is uid {uid}",
                self.context.owner_uid
            ),
            (Writes::Owner, None) => format!(
                "only the stack's owner (uid {}) on loopback may change the robot; client {} \
                 could not be identified",
                self.context.owner_uid, self.peer.addr
            ),
        }
    }
}

impl ParameterHandler for FoxgloveParameters {
    fn get(
        &self,
        _client: foxglove::websocket::AnyClient,
        names: Vec<String>,
        _request_id: Option<String>,
        responder: GetParametersResponder,
    ) {
        let instance = self.context.instance.clone();
        let server = Arc::clone(&self.server);
        std::thread::spawn(move || match Self::current(&instance, &names) {
            Ok(parameters) => responder.respond(parameters),
            Err(e) => {
                Self::status(&server, Status::error(format!("parameters: {e:#}")));
                responder.respond(Vec::new());
            }
        });
    }

    fn set(
        &self,
        _client: foxglove::websocket::AnyClient,
        parameters: Vec<Parameter>,
        _request_id: Option<String>,
        responder: SetParametersResponder,
    ) {
        let instance = self.context.instance.clone();
        let names: Vec<String> = parameters.iter().map(|p| p.name.clone()).collect();
        let server = Arc::clone(&self.server);
        if !self.may_write {
            let reason = self.refusal_reason();
            tracing::warn!(
                client = %self.peer.addr,
                uid = ?self.peer.uid,
                keys = ?names,
                "monitor: a set was refused: {reason}"
            );
            for name in &names {
                let _ = self.context.requests.send(Asked {
                    key_index: settable_index(name),
                    peer: self.peer,
                    taken: false,
                });
            }
            std::thread::spawn(move || {
                Self::status(
                    &server,
                    Status::error(format!("refused, nothing applied: {reason}")),
                );
                responder.respond(Self::current(&instance, &names).unwrap_or_default());
            });
            return;
        }
        let assignments: Result<Vec<String>, String> = parameters.iter().map(assignment).collect();
        tracing::info!(
            client = %self.peer.addr,
            uid = ?self.peer.uid,
            keys = ?names,
            "monitor: the owner asked for a set"
        );
        // Who asked, for every write handed to the controller (the controller's own checks
        // may still refuse it: its ParameterChanged events say what it applied).
        if assignments.is_ok() {
            for name in &names {
                let _ = self.context.requests.send(Asked {
                    key_index: settable_index(name),
                    peer: self.peer,
                    taken: true,
                });
            }
        }
        std::thread::spawn(move || {
            let outcome = assignments.map_err(anyhow::Error::msg).and_then(|lines| {
                wmr_runtime::parameters::set(&instance, &lines, PARAMETER_TIMEOUT)
            });
            match outcome {
                Ok(applied) => Self::status(&server, Status::info(applied)),
                Err(e) => Self::status(
                    &server,
                    Status::error(format!("refused, nothing applied: {e:#}")),
                ),
            }
            // The values in effect now, changed or not.
            let current = Self::current(&instance, &names).unwrap_or_default();
            if let Ok(slot) = server.lock()
                && let Some(server) = slot.as_ref()
            {
                server.publish_parameter_values(current.clone());
            }
            responder.respond(current);
        });
    }
}

/// `key = value` lines (`wmr-stack get`) as Foxglove parameters: numbers, arrays of numbers,
/// strings (a law; `none` for an absent optional key).
pub fn parse_listing(listing: &str) -> Vec<Parameter> {
    listing
        .lines()
        .filter_map(|line| {
            let (key, value) = line.split_once('=')?;
            let (key, value) = (key.trim(), value.trim());
            let value = if value == "none" {
                ParameterValue::String("none".into())
            } else {
                toml_value(
                    &format!("v = {value}")
                        .parse::<toml::Table>()
                        .ok()?
                        .remove("v")?,
                )?
            };
            Some(Parameter {
                name: key.to_owned(),
                r#type: None,
                value: Some(value),
            })
        })
        .collect()
}

fn toml_value(value: &toml::Value) -> Option<ParameterValue> {
    Some(match value {
        toml::Value::Float(x) => ParameterValue::Float64(*x),
        toml::Value::Integer(i) => ParameterValue::Float64(*i as f64),
        toml::Value::String(s) => ParameterValue::String(s.clone()),
        toml::Value::Boolean(b) => ParameterValue::Bool(*b),
        toml::Value::Array(items) => {
            ParameterValue::Array(items.iter().map(toml_value).collect::<Option<Vec<_>>>()?)
        }
        _ => return None,
    })
}

/// A Foxglove parameter as a `KEY=VALUE` assignment of `wmr-stack set` (TOML values); what the
/// controller would refuse anyway (a wrong type) is left to it, so the answer names the key.
pub fn assignment(parameter: &Parameter) -> Result<String, String> {
    fn text(value: &ParameterValue) -> Result<String, String> {
        Ok(match value {
            // `{:?}` keeps a float a float (1.0, not 1) and spells NaN and infinity as TOML does
            // not: those the controller refuses by name.
            ParameterValue::Float64(x) if x.is_finite() => format!("{x:?}"),
            ParameterValue::Float64(x) if x.is_nan() => "nan".into(),
            ParameterValue::Float64(x) => if *x > 0.0 { "inf" } else { "-inf" }.into(),
            ParameterValue::Integer(i) => i.to_string(),
            ParameterValue::Bool(b) => b.to_string(),
            ParameterValue::String(s) if s == "none" => "none".into(),
            ParameterValue::String(s) => toml::Value::String(s.clone()).to_string(),
            ParameterValue::Array(items) => format!(
                "[{}]",
                items
                    .iter()
                    .map(text)
                    .collect::<Result<Vec<_>, _>>()?
                    .join(", ")
            ),
            ParameterValue::Dict(_) => return Err("a dictionary is no parameter value".into()),
        })
    }
    let value = parameter
        .value
        .as_ref()
        .ok_or_else(|| format!("{}: no value given", parameter.name))?;
    Ok(format!("{}={}", parameter.name, text(value)?))
}
