//! `wmr-fleet simulate`: what many bridges would publish, from one process, for the scale
//! benchmark and its test. Each simulated robot `<prefix>-NNN` declares its liveliness token,
//! answers `status` and `summary`, and publishes telemetry (a real `ControllerTelemetry`
//! encoding) at the bridge's rate, one histogram interval per histogram per second (a real V2
//! deflate encoding) and its safe state once a second.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use wmr_rundir::mcap_log::HistogramInterval;
use wmr_rundir::records::StatusReport;
use wmr_shared_types::{ControllerTelemetry, HISTOGRAM_NAMES, RunStatus};
use zenoh::Wait;
use zenoh::bytes::Encoding;

use crate::{Authentication, NetworkConfig, RobotSummary, SafeState, keys};

/// Most robots one `simulate` serves.
pub const MAX_ROBOTS: usize = 10_000;

/// The name of simulated robot `index` (`sim-007`).
pub fn robot_name(prefix: &str, index: usize) -> String {
    format!("{prefix}-{index:03}")
}

fn zenoh_error(what: &str) -> impl FnOnce(zenoh::Error) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("{what}: {e}")
}

/// Serves `robots` simulated robots on `network` until `stop`, logged in as `authentication`
/// says (a router's user; [`Authentication::None`]: open); prints a ready line once every
/// robot is declared.
pub fn run(
    network: &NetworkConfig,
    authentication: &Authentication,
    prefix: &str,
    robots: usize,
    rate_hz: f64,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    anyhow::ensure!(
        (1..=MAX_ROBOTS).contains(&robots),
        "--robots {robots}: expected 1 to {MAX_ROBOTS}"
    );
    anyhow::ensure!(
        rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= crate::bridge::MAX_RATE_HZ,
        "--rate {rate_hz}: expected > 0 and <= 1000 Hz"
    );
    crate::check_robot_name("--prefix", &robot_name(prefix, 0))?;
    network.validate("network")?;
    let session = zenoh::open(network.zenoh_config(authentication)?)
        .wait()
        .map_err(zenoh_error("opening the Zenoh session"))?;
    let start = Arc::new(Instant::now());
    // Declared as long as the simulation runs (dropping one undeclares it).
    let mut tokens = Vec::new();
    let mut queryables = Vec::new();
    let mut publishers = Vec::new();
    for index in 0..robots {
        let robot = robot_name(prefix, index);
        tokens.push(
            session
                .liveliness()
                .declare_token(keys::of(&robot, keys::ALIVE))
                .wait()
                .map_err(zenoh_error("a liveliness token"))?,
        );
        for topic in [keys::STATUS, keys::SUMMARY] {
            let (robot, start, key) = (robot.clone(), Arc::clone(&start), keys::of(&robot, topic));
            queryables.push(
                session
                    .declare_queryable(key.clone())
                    .callback(move |query| {
                        let payload = if topic == keys::STATUS {
                            serde_json::to_vec(&simulated_status(start.elapsed()))
                        } else {
                            serde_json::to_vec(&simulated_summary(&robot))
                        };
                        let _ = query
                            .reply(key.clone(), payload.unwrap_or_default())
                            .encoding(Encoding::APPLICATION_JSON)
                            .wait();
                    })
                    .wait()
                    .map_err(zenoh_error("a queryable"))?,
            );
        }
        let publisher = |topic: &str| {
            session
                .declare_publisher(keys::of(&robot, topic))
                .wait()
                .map_err(zenoh_error("a publisher"))
        };
        publishers.push([
            publisher(keys::TELEMETRY)?,
            publisher(keys::HISTOGRAMS)?,
            publisher(keys::SAFE_STATE)?,
        ]);
    }
    println!("wmr-fleet simulate: {robots} robots ready");
    let telemetry_period = Duration::from_secs_f64(1.0 / rate_hz);
    let histogram = histogram_payloads()?;
    let mut tick = 0_u64;
    let mut next = Instant::now();
    let mut next_second = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        if now >= next {
            next += telemetry_period;
            tick += (1000.0 / rate_hz) as u64;
            let telemetry = telemetry_payload(tick);
            for [telemetry_publisher, _, _] in &publishers {
                let _ = telemetry_publisher.put(telemetry.clone()).wait();
            }
        }
        if now >= next_second {
            next_second += Duration::from_secs(1);
            let state = serde_json::to_vec(&SafeState {
                plant: "running".into(),
                controller: "tracking".into(),
                plant_time_s: start.elapsed().as_secs_f64(),
            })?;
            for [_, histogram_publisher, state_publisher] in &publishers {
                for payload in &histogram {
                    let _ = histogram_publisher.put(payload.clone()).wait();
                }
                let _ = state_publisher.put(state.clone()).wait();
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    drop((tokens, queryables));
    Ok(())
}

fn simulated_status(elapsed: Duration) -> StatusReport {
    StatusReport::of(&RunStatus {
        plant_time_s: elapsed.as_secs_f64(),
        ..RunStatus::default()
    })
}

fn simulated_summary(robot: &str) -> RobotSummary {
    RobotSummary {
        robot: robot.to_owned(),
        instance: robot.to_owned(),
        stack_up: true,
        rate_hz: crate::bridge::DEFAULT_RATE_HZ,
        requests_endpoints: Vec::new(),
        published: Default::default(),
        requests_taken: 0,
        requests_refused: 0,
        logins_refused: 0,
        writes_denied: 0,
        histograms: Default::default(),
    }
}

/// A telemetry sample as the bridge encodes it.
fn telemetry_payload(tick: u64) -> Vec<u8> {
    use prost::Message;
    let t = ControllerTelemetry {
        tick,
        ..ControllerTelemetry::default()
    };
    wmr_rundir::mcap_log::wire::ControllerTelemetry::from(&t).encode_to_vec()
}

/// One second of histogram intervals as a bridge publishes them: one per histogram, each a
/// real interval of 1000 latencies around 20 us, V2 deflate encoded.
fn histogram_payloads() -> anyhow::Result<Vec<Vec<u8>>> {
    let mut interval = wmr_rundir::histogram::LatencyHistogram::new();
    for i in 0..1000_u64 {
        interval.record(15_000 + (i * 7919) % 20_000);
    }
    use hdrhistogram::serialization::Serializer;
    let mut encoded = Vec::new();
    hdrhistogram::serialization::V2DeflateSerializer::new()
        .serialize(interval.interval(), &mut encoded)
        .map_err(|e| anyhow::anyhow!("encoding a histogram: {e:?}"))?;
    HISTOGRAM_NAMES
        .iter()
        .map(|name| {
            let recorded =
                HistogramInterval::of(name, interval.interval(), &encoded, 0, 1_000_000_000);
            Ok(serde_json::to_vec(&recorded)?)
        })
        .collect()
}
