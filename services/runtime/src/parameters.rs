//! Run-time parameters of a running controller, the tools' side: the parameter service
//! (`wmr/<instance>/parameters`, iceoryx2 request-response) and the requests a tool makes on it
//! ([`get`], [`set`]: `wmr-stack get/set`, the monitor, the fleet bridge). The controller
//! serves it (`wmr_controller_node::parameter_service`: a non-real-time thread of the controller process
//! and the lock-free handoff to its loop), with the rules of the configuration file.

use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::prelude::*;
use wmr_shared_types::{
    Header, ParameterRequest, ParameterResponse, ProcessId, parameter_request, parameter_status,
};

use crate::ipc::TopicError;
use crate::{Instance, monotonic_ns};

/// The service's name under the instance.
pub const SERVICE: &str = "parameters";

/// Requests a tool sends at most for one answer (see [`ask`]).
const MAX_ATTEMPTS: usize = 3;

/// A tool sends its request again after this long without an answer (longer than a live
/// controller takes to answer a change: 2 s, after which it takes the change back).
const RESEND_AFTER: Duration = Duration::from_millis(2500);

/// The request-response service of run-time parameters.
pub type ParameterService = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    ParameterRequest,
    (),
    ParameterResponse,
    (),
>;

/// Opens (or creates) the instance's parameter service.
pub fn open_service(
    node: &Node<ipc::Service>,
    instance: &Instance,
) -> Result<ParameterService, TopicError> {
    let name = instance
        .service_name(SERVICE)
        .map_err(|e| TopicError::Open {
            topic: SERVICE,
            instance: instance.name().to_owned(),
            source: e.into(),
        })?;
    node.service_builder(&name)
        .request_response::<ParameterRequest, ParameterResponse>()
        // A restarted controller may overlap its dead predecessor for a moment.
        .max_servers(2)
        .max_clients(8)
        .max_nodes(10)
        .max_active_requests_per_client(MAX_ATTEMPTS)
        .max_response_buffer_size(2)
        .open_or_create()
        .map_err(|e| TopicError::Open {
            topic: SERVICE,
            instance: instance.name().to_owned(),
            source: Box::new(e),
        })
}

/// The run-time parameters in effect on a running instance's controller, one `key = value` line
/// each (`keys`, space-separated: only those; empty: all); an error says why not.
pub fn get(instance: &Instance, keys: &str, timeout: Duration) -> anyhow::Result<String> {
    let response = ask(instance, parameter_request::GET, keys, timeout)?;
    anyhow::ensure!(
        response.status == parameter_status::CURRENT,
        "the controller of instance {}: {}",
        instance.name(),
        response.text()
    );
    Ok(response.text())
}

/// Changes run-time parameters of a running instance's controller (`KEY=VALUE` assignments,
/// all or none): the controller's account of the change (`applied from tick N ...`), or an error
/// carrying its refusal.
pub fn set<S: AsRef<str>>(
    instance: &Instance,
    assignments: &[S],
    timeout: Duration,
) -> anyhow::Result<String> {
    let lines: Vec<&str> = assignments.iter().map(AsRef::as_ref).collect();
    let response = ask(instance, parameter_request::SET, &lines.join("\n"), timeout)?;
    anyhow::ensure!(
        response.status == parameter_status::APPLIED,
        "the controller of instance {} refused the change: {}",
        instance.name(),
        response.text()
    );
    Ok(response.text())
}

/// Asks the controller of a running instance (tool side): `kind` is a [`parameter_request`]
/// value, `text` its keys or assignments. Fails with a clear message when no controller serves
/// the instance or none answers within `timeout`.
pub fn ask(
    instance: &Instance,
    kind: u32,
    text: &str,
    timeout: Duration,
) -> anyhow::Result<ParameterResponse> {
    instance.require_running()?;
    let node = instance.node("parameter-tool")?;
    let service = open_service(&node, instance)?;
    let client = service
        .client_builder()
        .create()
        .context("parameter service: client")?;
    let start = Instant::now();
    while service.dynamic_config().number_of_servers() == 0 {
        anyhow::ensure!(
            start.elapsed() < timeout,
            "no controller of instance {} serves parameters (is the stack running?)",
            instance.name()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let deadline = timeout + RESEND_AFTER * MAX_ATTEMPTS as u32;
    // A request can reach a server that just died (a controller killed and not yet cleaned
    // up) and never be answered: without an answer it is sent again (to the restarted server),
    // every earlier one still awaited. Sending again is harmless: a request states values, not
    // steps (a repeated change finds nothing to change).
    let mut pending = Vec::new();
    let mut next_send = Instant::now();
    while start.elapsed() < deadline {
        if Instant::now() >= next_send && pending.len() < MAX_ATTEMPTS {
            let header = Header::new(
                ProcessId::Supervisor,
                pending.len() as u64 + 1,
                monotonic_ns(),
            );
            pending.push(
                client
                    .send_copy(ParameterRequest::new(header, kind, text))
                    .context("sending the parameter request")?,
            );
            next_send = Instant::now() + RESEND_AFTER;
        }
        for request in &pending {
            if let Some(response) = request.receive().context("receiving the answer")? {
                return Ok(*response);
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    anyhow::bail!(
        "no answer from the controller of instance {} within {deadline:?}",
        instance.name()
    )
}
