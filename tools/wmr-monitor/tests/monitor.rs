//! The monitor against a real stack (issue 16): a WebSocket client receives the advertised
//! channels (those of run.mcap), subscribes and decodes more than a second of poses and latency
//! intervals; gets and sets the controller's parameters through the Foxglove protocol (a bad
//! value refused with the reason, a good one applied and replayed bit for bit); a monitor killed
//! with -9 or stopped for a second costs the stack nothing, and a new one reconnects.

use std::collections::BTreeMap;
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use tungstenite::client::IntoClientRequest;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};
use wmr_test_support::{Running, free_port, one_stack_at_a_time as one_stack};

type Socket = WebSocket<MaybeTlsStream<TcpStream>>;

/// A monitor of `instance` on `port`; `writes`: `none` (read-only) or `owner`.
fn start_monitor(instance: &str, port: u16, writes: &str) -> Child {
    Command::new(env!("CARGO_BIN_EXE_wmr-monitor"))
        .args([
            "--instance",
            instance,
            "--listen",
            &format!("127.0.0.1:{port}"),
        ])
        .args(["--rate", "50", "--writes", writes])
        .stdout(Stdio::null())
        .spawn()
        .unwrap()
}

/// Connects to the monitor (it accepts once its server is up) with Foxglove's subprotocol.
fn connect(port: u16, monitor: &mut Child) -> Socket {
    let start = Instant::now();
    loop {
        let mut request = format!("ws://127.0.0.1:{port}")
            .into_client_request()
            .unwrap();
        request
            .headers_mut()
            .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
        if let Ok((socket, _)) = tungstenite::connect(request) {
            if let MaybeTlsStream::Plain(stream) = socket.get_ref() {
                stream
                    .set_read_timeout(Some(Duration::from_secs(5)))
                    .unwrap();
            }
            return socket;
        }
        assert!(monitor.try_wait().unwrap().is_none(), "it exited");
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "no WebSocket server"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The next JSON message with `"op" == op` (binary messages before it are skipped).
fn next_op(socket: &mut Socket, op: &str) -> serde_json::Value {
    let start = Instant::now();
    loop {
        assert!(start.elapsed() < Duration::from_secs(10), "no {op}");
        if let Message::Text(text) = socket.read().unwrap() {
            let value: serde_json::Value = serde_json::from_str(&text).unwrap();
            if value["op"] == op {
                return value;
            }
        }
    }
}

/// The `parameterValues` answering the request `id`.
fn values_for(socket: &mut Socket, id: &str) -> serde_json::Value {
    loop {
        let values = next_op(socket, "parameterValues");
        if values["id"] == id {
            return values;
        }
    }
}

/// The advertised channels: topic -> (id, schema name, encoding).
fn channels(socket: &mut Socket) -> BTreeMap<String, (u64, String, String)> {
    let mut out = BTreeMap::new();
    // The server advertises what exists on connection (possibly in several messages).
    let start = Instant::now();
    while out.len() < 10 && start.elapsed() < Duration::from_secs(10) {
        let advertise = next_op(socket, "advertise");
        for c in advertise["channels"].as_array().unwrap() {
            out.insert(
                c["topic"].as_str().unwrap().to_owned(),
                (
                    c["id"].as_u64().unwrap(),
                    c["schemaName"].as_str().unwrap_or_default().to_owned(),
                    c["encoding"].as_str().unwrap().to_owned(),
                ),
            );
        }
    }
    out
}

fn send(socket: &mut Socket, value: serde_json::Value) {
    socket
        .send(Message::Text(value.to_string().into()))
        .unwrap();
}

/// A parameter's value in a `parameterValues` message.
fn parameter(values: &serde_json::Value, name: &str) -> serde_json::Value {
    values["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == name)
        .map(|p| p["value"].clone())
        .unwrap_or(serde_json::Value::Null)
}

fn stop_for(pid: u32, how_long: Duration) {
    // SAFETY: signalling the monitor this test started.
    unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
    std::thread::sleep(how_long);
    // SAFETY: as above.
    unsafe { libc::kill(pid as i32, libc::SIGCONT) };
}

#[test]
fn a_websocket_client_watches_and_tunes_a_running_stack_through_the_monitor() {
    use foxglove::Decode;
    let _one = one_stack();
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let instance = format!("t{}-monitor", std::process::id());
    let mut stack = Running::stack(
        Command::new(wmr_test_support::binary("wmr-stack"))
            .args(["run", "--instance", &instance, "--duration", "12", "--out"])
            .arg(&run_dir)
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
        &instance,
    );
    let port = free_port();
    let mut monitor = start_monitor(&instance, port, "owner");
    let mut socket = connect(port, &mut monitor);
    let info = next_op(&mut socket, "serverInfo");
    assert!(
        info["capabilities"]
            .as_array()
            .unwrap()
            .iter()
            .any(|c| c == "parameters"),
        "{info}"
    );
    let advertised = channels(&mut socket);
    for (topic, schema) in [
        ("/robot/pose", "foxglove.PoseInFrame"),
        ("/reference/pose", "foxglove.PoseInFrame"),
        ("/tf", "foxglove.FrameTransforms"),
        ("/telemetry", "wmr_rt.ControllerTelemetry"),
        ("/sensor", "wmr_rt.SensorSample"),
        ("/log", "foxglove.Log"),
    ] {
        assert_eq!(advertised[topic].1, schema, "{topic}: {advertised:?}");
    }
    for topic in ["/events", "/histograms", "/status", "/command"] {
        assert!(advertised.contains_key(topic), "{topic}: {advertised:?}");
    }
    let id = |topic: &str| advertised[topic].0;
    send(
        &mut socket,
        serde_json::json!({"op": "subscribe", "subscriptions": [
            {"id": 1, "channelId": id("/robot/pose")},
            {"id": 2, "channelId": id("/histograms")},
            {"id": 3, "channelId": id("/status")},
        ]}),
    );
    // More than a second of poses (by their plant time), latency intervals and a status.
    let (mut poses, mut first_ns, mut last_ns) = (0, None, 0u64);
    let (mut intervals, mut statuses) = (Vec::new(), 0);
    let start = Instant::now();
    while !(last_ns.saturating_sub(first_ns.unwrap_or(u64::MAX)) > 1_000_000_000
        && !intervals.is_empty()
        && statuses > 0)
    {
        assert!(start.elapsed() < Duration::from_secs(15), "not enough data");
        let Message::Binary(data) = socket.read().unwrap() else {
            continue;
        };
        assert_eq!(data[0], 1, "message data");
        let subscription = u32::from_le_bytes(data[1..5].try_into().unwrap());
        let log_time = u64::from_le_bytes(data[5..13].try_into().unwrap());
        let payload = &data[13..];
        match subscription {
            1 => {
                let pose = foxglove::messages::PoseInFrame::decode(payload).unwrap();
                assert_eq!(pose.frame_id, "world");
                assert!(pose.pose.unwrap().position.unwrap().x.is_finite());
                poses += 1;
                first_ns.get_or_insert(log_time);
                last_ns = log_time;
            }
            2 => {
                let interval: serde_json::Value = serde_json::from_slice(payload).unwrap();
                assert!(interval["p99_ns"].as_u64().is_some(), "{interval}");
                intervals.push(interval["name"].as_str().unwrap().to_owned());
            }
            3 => {
                let status: serde_json::Value = serde_json::from_slice(payload).unwrap();
                assert!(status["lost"]["sensor"].is_u64(), "{status}");
                statuses += 1;
            }
            other => panic!("subscription {other}"),
        }
    }
    // Decimated to about 50 Hz: about 50 poses a second, not 1000.
    let seconds = (last_ns - first_ns.unwrap()) as f64 * 1e-9;
    assert!(
        (poses as f64) < 80.0 * (seconds + 0.1),
        "{poses} poses in {seconds} s"
    );
    send(
        &mut socket,
        serde_json::json!({"op": "unsubscribe", "subscriptionIds": [1, 2, 3]}),
    );

    // The controller's parameters as Foxglove parameters.
    send(
        &mut socket,
        serde_json::json!({"op": "getParameters", "parameterNames": [], "id": "all"}),
    );
    let all = values_for(&mut socket, "all");
    assert_eq!(parameter(&all, "k_x"), serde_json::json!(1.0), "{all}");
    assert_eq!(parameter(&all, "law"), serde_json::json!("asmc"), "{all}");
    assert_eq!(
        parameter(&all, "c"),
        serde_json::json!([50.0, 50.0]),
        "{all}"
    );
    // Refused, each saying why, nothing applied.
    for (value, says) in [
        (
            serde_json::json!(-1.0),
            "controller.k_x = -1 is not allowed",
        ),
        (serde_json::json!("fast"), "k_x = \"fast\""),
        (serde_json::json!(true), "k_x = true"),
    ] {
        send(
            &mut socket,
            serde_json::json!({"op": "setParameters", "id": says,
                "parameters": [{"name": "k_x", "value": value}]}),
        );
        let status = next_op(&mut socket, "status");
        let message = status["message"].as_str().unwrap();
        assert!(
            message.contains("refused") && message.contains(says),
            "{status}"
        );
        let values = values_for(&mut socket, says);
        assert_eq!(
            parameter(&values, "k_x"),
            serde_json::json!(1.0),
            "{values}"
        );
    }
    send(
        &mut socket,
        serde_json::json!({"op": "setParameters", "id": "bad",
            "parameters": [{"name": "speed", "value": 3.0}]}),
    );
    let status = next_op(&mut socket, "status");
    assert!(
        status["message"]
            .as_str()
            .unwrap()
            .contains("unknown key `speed`"),
        "{status}"
    );
    // Applied: the answer names the tick.
    send(
        &mut socket,
        serde_json::json!({"op": "setParameters", "id": "good",
            "parameters": [{"name": "k_x", "value": 1.25}]}),
    );
    let status = next_op(&mut socket, "status");
    let applied_tick: u64 = status["message"]
        .as_str()
        .unwrap()
        .split("applied from tick ")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|tick| tick.parse().ok())
        .unwrap_or_else(|| panic!("no tick in {status}"));
    let values = values_for(&mut socket, "good");
    assert_eq!(
        parameter(&values, "k_x"),
        serde_json::json!(1.25),
        "{values}"
    );
    let owner_port = match socket.get_ref() {
        MaybeTlsStream::Plain(stream) => stream.local_addr().unwrap().port(),
        _ => unreachable!("a plain connection"),
    };
    drop(socket);

    // The monitor stopped for a second, then killed with -9: the stack does not notice; a new
    // monitor serves again, read-only by default: a set is refused, nothing applied, recorded.
    stop_for(monitor.id(), Duration::from_secs(1));
    monitor.kill().unwrap();
    monitor.wait().unwrap();
    let port = free_port();
    let mut monitor = start_monitor(&instance, port, "none");
    let mut socket = connect(port, &mut monitor);
    assert!(channels(&mut socket).contains_key("/robot/pose"));
    let client_port = match socket.get_ref() {
        MaybeTlsStream::Plain(stream) => stream.local_addr().unwrap().port(),
        _ => unreachable!("a plain connection"),
    };
    send(
        &mut socket,
        serde_json::json!({"op": "setParameters", "id": "ro",
            "parameters": [{"name": "c", "value": [0.0, 0.0]}, {"name": "beta", "value": [0.0, 0.0]}]}),
    );
    let status = next_op(&mut socket, "status");
    assert!(
        status["message"]
            .as_str()
            .unwrap()
            .contains("refused, nothing applied: the monitor is read-only"),
        "{status}"
    );
    let values = values_for(&mut socket, "ro");
    assert_eq!(
        parameter(&values, "c"),
        serde_json::json!([50.0, 50.0]),
        "{values}"
    );
    drop(socket);
    assert!(stack.wait().unwrap().success());
    let _ = monitor.wait();

    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["tracking"], "tracked", "{summary}");
    for topic in ["sensor", "command", "telemetry", "events"] {
        assert_eq!(summary["samples"][topic]["lost"], 0, "{topic}: {summary}");
    }
    let events = std::fs::read_to_string(run_dir.join("events.jsonl")).unwrap();
    assert!(
        !events.contains("ProcessRestarted") && !events.contains("ProcessStalled"),
        "{events}"
    );
    assert_eq!(
        events.matches("\"ParameterChanged\"").count(),
        1,
        "{events}"
    );
    // The read-only monitor's refusals: one per key, with the client's address and uid.
    // SAFETY: geteuid cannot fail.
    let me = unsafe { libc::geteuid() };
    for key in ["c", "beta"] {
        let refusal = wmr_test_support::monitor_refusal_of(&events, key);
        assert!(
            refusal.contains(&format!("\"uid\":{me}"))
                && refusal.contains(&format!("\"client\":\"127.0.0.1:{client_port}\"")),
            "{refusal}"
        );
    }
    // Who asked, for every write the owner's monitor took and handed to the controller: k_x
    // four times (three refused by the controller's own checks, one applied) and the unknown
    // key, each with the owner's uid and address.
    let taken: Vec<&str> = events
        .lines()
        .filter(|line| line.contains("\"MonitorRequestTaken\""))
        .collect();
    assert_eq!(taken.len(), 5, "{events}");
    for line in &taken {
        assert!(
            line.contains(&format!("\"uid\":{me}"))
                && line.contains(&format!("\"client\":\"127.0.0.1:{owner_port}\"")),
            "{line}"
        );
    }
    assert_eq!(
        taken
            .iter()
            .filter(|line| line.contains("\"key\":\"k_x\""))
            .count(),
        4,
        "{events}"
    );
    assert!(
        wmr_test_support::monitor_event_of(&events, "MonitorRequestTaken", "unknown")
            .contains("\"uid\"")
    );
    // The telemetry: k_x 1 before the answered tick, 1.25 from it on.
    let telemetry = wmr_rundir::mcap_log::McapRun::read(&run_dir.join("run.mcap"))
        .unwrap()
        .telemetry()
        .unwrap();
    for (_, t) in &telemetry {
        let expected = if t.tick < applied_tick { 1.0 } else { 1.25 };
        assert_eq!(t.state.parameters.values[1], expected, "tick {}", t.tick);
    }
    assert!(telemetry.iter().any(|(_, t)| t.tick == applied_tick));
    // The run, with its change made through the WebSocket, replays bit for bit.
    let replay = Command::new(wmr_test_support::binary("wmr-replay"))
        .arg(&run_dir)
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&replay.stdout);
    assert!(
        replay.status.success() && said.contains("1 parameter change(s)"),
        "{said}{}",
        String::from_utf8_lossy(&replay.stderr)
    );
}

/// Issue 30: a run of a reference from a file shows its whole planned path on the monitor
/// (`/reference/path`, a `foxglove.SceneUpdate` line strip in `world`), to a client that
/// subscribes at any time (published again every 2 s).
#[test]
fn the_monitor_shows_the_planned_path_of_a_reference_from_a_file() {
    use foxglove::Decode;
    let _one = one_stack();
    let dir = tempfile::tempdir().unwrap();
    let instance = format!("t{}-monitor-path", std::process::id());
    let port = free_port();
    let config = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../config/examples/warehouse-path.toml");
    let mut stack = Running::stack(
        Command::new(wmr_test_support::binary("wmr-stack"))
            .args([
                "run",
                "--instance",
                &instance,
                "--duration",
                "6",
                "--config",
            ])
            .arg(&config)
            .arg("--out")
            .arg(dir.path().join("run"))
            .arg("--monitor")
            .arg(format!("127.0.0.1:{port}"))
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
        &instance,
    );
    let mut socket = connect(port, &mut stack);
    let advertised = channels(&mut socket);
    assert_eq!(
        advertised["/reference/path"].1, "foxglove.SceneUpdate",
        "{advertised:?}"
    );
    send(
        &mut socket,
        serde_json::json!({"op": "subscribe", "subscriptions": [
            {"id": 1, "channelId": advertised["/reference/path"].0},
        ]}),
    );
    let start = Instant::now();
    let scene = loop {
        assert!(start.elapsed() < Duration::from_secs(5), "no path");
        let Message::Binary(data) = socket.read().unwrap() else {
            continue;
        };
        break foxglove::messages::SceneUpdate::decode(&data[13..]).unwrap();
    };
    let entity = &scene.entities[0];
    assert_eq!(entity.frame_id, "world");
    let points = &entity.lines[0].points;
    // The warehouse route: 37.9 s from (0, 0) to (0, 2.5), a point at least every 1 cm.
    assert!(points.len() > 100, "{} points", points.len());
    let (first, last) = (&points[0], &points[points.len() - 1]);
    assert!(first.x.abs() < 1e-9 && first.y.abs() < 1e-9, "{first:?}");
    assert!(
        last.x.abs() < 1e-6 && (last.y - 2.5).abs() < 1e-6,
        "{last:?}"
    );
    drop(socket);
    assert!(stack.wait().unwrap().success());
}

#[test]
fn wmr_stack_run_with_monitor_serves_the_run_and_stops_it_at_the_end() {
    let _one = one_stack();
    let dir = tempfile::tempdir().unwrap();
    let instance = format!("t{}-with-monitor", std::process::id());
    let port = free_port();
    let mut stack = Running::stack(
        Command::new(wmr_test_support::binary("wmr-stack"))
            .args(["run", "--instance", &instance, "--duration", "3", "--out"])
            .arg(dir.path().join("run"))
            .arg("--monitor")
            .arg(format!("127.0.0.1:{port}"))
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
        &instance,
    );
    let mut socket = connect(port, &mut stack);
    assert!(channels(&mut socket).contains_key("/telemetry"));
    drop(socket);
    assert!(stack.wait().unwrap().success());
    // The monitor went with the run: nothing listens any more.
    assert!(std::net::TcpStream::connect(("127.0.0.1", port)).is_err());
}

#[test]
fn a_monitor_that_cannot_listen_is_an_event_and_a_status_the_operator_sees() {
    let _one = one_stack();
    let dir = tempfile::tempdir().unwrap();
    let instance = format!("t{}-monitor-down", std::process::id());
    // Another process holds the port.
    let holder = std::net::TcpListener::bind(("127.0.0.1", 0)).unwrap();
    let port = holder.local_addr().unwrap().port();
    let run_dir = dir.path().join("run");
    let mut stack = Running::stack(
        Command::new(wmr_test_support::binary("wmr-stack"))
            .args(["run", "--instance", &instance, "--duration", "8", "--out"])
            .arg(&run_dir)
            .arg("--monitor")
            .arg(format!("127.0.0.1:{port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
        &instance,
    );
    // The run goes on without its view, and its status says so.
    let start = Instant::now();
    let status = loop {
        let output = Command::new(wmr_test_support::binary("wmr-stack"))
            .args(["status", "--instance", &instance, "--json"])
            .output()
            .unwrap();
        if output.status.success() {
            let status: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
            if status["services_down"] == serde_json::json!(["monitor"]) {
                break status;
            }
        }
        assert!(
            start.elapsed() < Duration::from_secs(7),
            "no status with the monitor down: {}",
            String::from_utf8_lossy(&output.stdout)
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(status["plant"], "running", "{status}");
    let line = Command::new(wmr_test_support::binary("wmr-stack"))
        .args(["status", "--instance", &instance])
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&line.stdout).contains("DOWN: monitor"),
        "{line:?}"
    );
    assert!(stack.wait().unwrap().success());
    let events = std::fs::read_to_string(run_dir.join("events.jsonl")).unwrap();
    let unavailable: Vec<serde_json::Value> = events
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .filter(|e: &serde_json::Value| e["kind"] == "MonitorUnavailable")
        .collect();
    assert_eq!(unavailable.len(), 1, "{events}");
    assert_eq!(unavailable[0]["port"], port, "{unavailable:?}");
    assert_eq!(unavailable[0]["os_error"], 98, "{unavailable:?}");
    drop(holder);
}
