//! `wmr-monitor`: watch and tune a running wmr-rt instance from Foxglove.
//!
//! A non-real-time process that subscribes the instance's topics as one more subscriber with
//! safe overflow (a slow or stopped monitor loses its own oldest samples; it never slows or
//! blocks a loop) and serves a Foxglove WebSocket (the `foxglove` crate's server) with the
//! channels and schemas of `run.mcap` ([`wmr_rundir::mcap_log::channel_specs`]): sensor,
//! command and telemetry decimated to `--rate`, the poses of the robot and the reference in
//! `world`, every event (also as a log message), every histogram interval, and `/status` (the
//! logger's figures so far: lost samples, misses). The controller's run-time parameters are the
//! server's Foxglove parameters: a client's get and set go through the controller's own
//! parameter service, so every check of `wmr-stack set` applies.

use std::sync::{Arc, OnceLock};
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
use wmr_runtime::tap::{TapSubscriber, TickDecimator, subscribe};
use wmr_runtime::{Instance, Shutdown, Topic};
use wmr_shared_types::{
    ActuatorCommand, ControllerTelemetry, Event, HistogramSnapshot, RunStatus, SensorSample,
};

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
}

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

/// Runs the monitor until a termination signal or the instance stops.
pub fn run(options: &MonitorOptions) -> anyhow::Result<()> {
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
    let instance = Instance::new(&options.instance).context("--instance")?;
    // A stack that is starting has its lock before its topics: wait for both.
    let start = Instant::now();
    let (_node, subscribers) = loop {
        let attempt = instance
            .require_running()
            .map_err(anyhow::Error::new)
            .and_then(|()| subscribe_all(&instance));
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
    let server_handle = Arc::new(OnceLock::new());
    let parameters = Arc::new(FoxgloveParameters {
        instance: instance.clone(),
        server: Arc::clone(&server_handle),
    });
    let server = WebSocketServer::new()
        .name(format!("wmr-rt {}", instance.name()))
        .bind(host, port)
        .capabilities([Capability::Parameters])
        .parameter_handler(parameters)
        .start_blocking()
        .with_context(|| format!("starting the WebSocket server on {}", options.listen))?;
    tracing::info!(
        instance = instance.name(),
        port = server.port(),
        "serving Foxglove on ws://{}",
        options.listen
    );
    // The parameter handler publishes statuses through it; the process's end stops it.
    let _ = server_handle.set(server);
    let mut relay = Relay {
        encoder: None,
        channels,
        status_channel,
        rate_hz: options.rate_hz,
        sensor: TickDecimator::new(1),
        command: TickDecimator::new(1),
        telemetry: TickDecimator::new(1),
        deserializer: hdrhistogram::serialization::Deserializer::new(),
    };
    let mut last_running_check = Instant::now();
    while !shutdown.requested() {
        relay.drain(&subscribers);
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

/// The controller's run-time parameters as the server's Foxglove parameters: each get and set
/// goes through the controller's parameter service (on a thread of its own: it waits for the
/// controller's answer).
struct FoxgloveParameters {
    instance: Instance,
    server: Arc<OnceLock<WebSocketServerHandle>>,
}

/// How long a Foxglove parameter request waits for the parameter service.
const PARAMETER_TIMEOUT: Duration = Duration::from_secs(2);

impl FoxgloveParameters {
    /// The parameters in effect (`names`: all when empty), as Foxglove parameters.
    fn current(instance: &Instance, names: &[String]) -> anyhow::Result<Vec<Parameter>> {
        let listing = wmr_runtime::parameters::get(instance, &names.join(" "), PARAMETER_TIMEOUT)?;
        Ok(parse_listing(&listing))
    }

    fn status(&self, status: Status) {
        if let Some(server) = self.server.get() {
            server.publish_status(status);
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
        let instance = self.instance.clone();
        let server = Arc::clone(&self.server);
        std::thread::spawn(move || match Self::current(&instance, &names) {
            Ok(parameters) => responder.respond(parameters),
            Err(e) => {
                if let Some(server) = server.get() {
                    server.publish_status(Status::error(format!("parameters: {e:#}")));
                }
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
        let instance = self.instance.clone();
        let names: Vec<String> = parameters.iter().map(|p| p.name.clone()).collect();
        let assignments: Result<Vec<String>, String> = parameters.iter().map(assignment).collect();
        let this = Self {
            instance: instance.clone(),
            server: Arc::clone(&self.server),
        };
        std::thread::spawn(move || {
            let outcome = assignments.map_err(anyhow::Error::msg).and_then(|lines| {
                wmr_runtime::parameters::set(&instance, &lines, PARAMETER_TIMEOUT)
            });
            match outcome {
                Ok(applied) => this.status(Status::info(applied)),
                Err(e) => this.status(Status::error(format!("refused, nothing applied: {e:#}"))),
            }
            // The values in effect now, changed or not.
            let current = Self::current(&instance, &names).unwrap_or_default();
            if let Some(server) = this.server.get() {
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
