//! Open-loop replay of a recorded run (`run.mcap`, a black-box dump): every telemetry record the
//! controller published carries the call of the control law that made it
//! ([`ControllerInput`]: step, hold, refuse or safe output, the flags passed, the
//! re-synchronisation before it); the replay makes the same calls on the same samples through
//! the controller library, from the recorded start, across every controller process of the run
//! (cold ones from zero, warm ones from the state the previous one last published), and compares
//! every output, and the state after it, with the recorded one bit for bit. With another
//! scenario (another law or gains) the same inputs give the counterfactual commands instead.
//!
//! The decisions behind each call (the sensor watchdog's verdict, staleness, when to
//! re-synchronise) depend on the wall clock and are not recomputed: they are what the run
//! recorded. What the replay checks is everything the control law computes from them.

use std::path::{Path, PathBuf};

use wmr_config::Scenario;
use wmr_controller::{ControlOutput, TrackingController, parameters};
use wmr_rundir::mcap_log::{MCAP_FILE, McapReadError, McapRun, topics};
use wmr_rundir::records::{EventDetail, EventRecord};
use wmr_shared_types::{
    ControllerParameters, ControllerTelemetry, controller_call, controller_resync,
};

/// Why a replay could not run.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// A run directory without a recording.
    #[error(
        "{dir} has no {MCAP_FILE}: nothing to replay (a run recorded before run.mcap existed, or not a run directory)"
    )]
    NoRecording {
        /// The directory.
        dir: PathBuf,
    },
    /// The recording could not be read.
    #[error(transparent)]
    Recording(#[from] McapReadError),
    /// The recording's scenario does not load.
    #[error("{path}: the recorded scenario does not load: {message}")]
    Scenario {
        /// The recording.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// No telemetry record carries its call (recorded by an older layout), or none at all.
    #[error(
        "{path}: no telemetry record says which call made it (recorded before layout 5?): nothing to compare"
    )]
    NoInputs {
        /// The recording.
        path: PathBuf,
    },
    /// A record's call is not one this replay knows.
    #[error("{path}: telemetry record {index} (tick {tick}) has an unknown call {call}")]
    UnknownCall {
        /// The recording.
        path: PathBuf,
        /// The record's number.
        index: usize,
        /// Its tick.
        tick: u64,
        /// The call.
        call: u32,
    },
    /// The scenario's controller could not be built.
    #[error("building the controller of the replay: {0}")]
    Controller(String),
}

/// The first difference between a recorded and a replayed record.
#[derive(Debug, Clone, PartialEq)]
pub struct Divergence {
    /// The telemetry record's number in the recording (from 0).
    pub record: usize,
    /// Its plant tick.
    pub tick: u64,
    /// The field (`voltage_v[0]`, `state.gamma_hat[1]`, `mode`, ...).
    pub field: String,
    /// The recorded value.
    pub recorded: f64,
    /// The replayed value.
    pub replayed: f64,
}

/// What a replay found.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReplayReport {
    /// Records replayed and compared (up to the divergence, if any).
    pub compared: u64,
    /// Records with no call (a simulation's missed ticks, whose output is the one held).
    pub skipped: u64,
    /// Controller processes in the recording.
    pub controllers: usize,
    /// How many of them started warm.
    pub warm_starts: usize,
    /// The recording began inside a controller's life (a black-box dump): the replay resumed
    /// from its first record's state and compared from the second.
    pub resumed_mid_run: bool,
    /// Run-time parameter changes applied (`wmr-stack set`, the monitor), as recorded.
    pub parameter_changes: usize,
    /// Gaps in one controller's records (its telemetry sequence jumped: a logger that was down,
    /// samples lost on the way, a recording file removed for the disk budget): at each, the
    /// replay resumed from the record after the gap, as for a recording that begins mid-run.
    pub gaps: usize,
    /// The first divergence.
    pub divergence: Option<Divergence>,
}

/// A recorded run, opened for replay.
#[derive(Debug)]
pub struct Recorded {
    /// The recording.
    pub run: McapRun,
    /// The scenario it ran.
    pub scenario: Scenario,
}

impl Recorded {
    /// Opens `path`: a run directory (its recording files, `run.mcap` and the ones it was split
    /// into, read as one) or an MCAP file. An unfinished file (its writer was killed) is read up
    /// to its last whole record: [`McapRun::cuts`] says where.
    pub fn open(path: &Path) -> Result<Self, ReplayError> {
        let file = if path.is_dir() {
            if wmr_rundir::mcap_log::segments_in(path).map_or(true, |found| found.is_empty()) {
                return Err(ReplayError::NoRecording {
                    dir: path.to_owned(),
                });
            }
            path.join(MCAP_FILE)
        } else {
            path.to_owned()
        };
        let run = McapRun::open(path)?;
        let text = run
            .metadata
            .get("scenario_toml")
            .cloned()
            .unwrap_or_default();
        let scenario =
            recorded_scenario_with(&text, run.reference_text.as_deref()).map_err(|e| {
                ReplayError::Scenario {
                    path: file.clone(),
                    message: e.to_string(),
                }
            })?;
        Ok(Self { run, scenario })
    }

    /// The program version that recorded it.
    pub fn program_version(&self) -> &str {
        self.run
            .metadata
            .get("program_version")
            .map_or("(not recorded)", String::as_str)
    }
}

/// The scenario a recording ran, from its `scenario.toml` (which holds every key, defaults
/// included). Keys added to the controller after the recording was made take the value that
/// reproduces the program that made it: without `[controller.model_uncertainty]` (recorded before
/// `asmc-robust` had a robust gain), every bound is 0.
pub fn recorded_scenario(text: &str) -> Result<Scenario, wmr_config::ConfigError> {
    recorded_scenario_with(text, None)
}

/// [`recorded_scenario`] with the reference file's text as the recording holds it
/// (`reference.csv` attachment): a reference from a file is loaded from it, never from the file
/// the scenario names (which may have changed or be gone). Without it, from that file.
pub fn recorded_scenario_with(
    text: &str,
    reference_text: Option<&str>,
) -> Result<Scenario, wmr_config::ConfigError> {
    const ORIGIN: &str = "the recorded scenario.toml";
    let mut scenario = match reference_text {
        Some(reference) => Scenario::from_toml_str_with_reference(text, ORIGIN, reference)?,
        None => Scenario::from_toml_str(text, ORIGIN)?,
    };
    let has_bounds = text.parse::<toml::Table>().is_ok_and(|table| {
        table
            .get("controller")
            .and_then(|controller| controller.get("model_uncertainty"))
            .is_some()
    });
    if !has_bounds {
        scenario.controller.model_uncertainty = wmr_controller::ModelUncertainty::uniform(0.0);
    }
    Ok(scenario)
}

/// The program version of this replay, as recordings name theirs.
pub fn this_version() -> String {
    format!("wmr-rt {}", env!("CARGO_PKG_VERSION"))
}

/// Replays `recorded` through the controller of `scenario` (the recorded one for a check,
/// another for a counterfactual), calling `each` with every recorded record and the replayed
/// output and state (as a telemetry record: the computed fields filled, the state after the
/// call). With `compare`, stops at the first field that differs, bit for bit.
pub fn replay(
    recorded: &Recorded,
    scenario: &Scenario,
    compare: bool,
    mut each: impl FnMut(&ControllerTelemetry, &ControllerTelemetry),
) -> Result<ReplayReport, ReplayError> {
    let path = recorded.run.path().to_owned();
    let telemetry = recorded.run.telemetry()?;
    if telemetry
        .iter()
        .all(|(_, t)| t.input.call == controller_call::NONE)
    {
        return Err(ReplayError::NoInputs { path });
    }
    // Whether each controller process started warm, in order.
    let starts: Vec<bool> = recorded
        .run
        .decode::<EventRecord>(topics::EVENTS)?
        .into_iter()
        .filter_map(|(_, e)| match e.detail {
            EventDetail::ProcessStarted { warm } if e.source == "controller" => Some(warm),
            _ => None,
        })
        .collect();
    let mut report = ReplayReport::default();
    let mut controller: Option<TrackingController> = None;
    let mut last_seq = 0;
    let mut last_state = None;
    // The run-time parameters the last call was recorded with: a new generation is a change an
    // operator made, applied before the call (as the values that changed, so that a
    // counterfactual configuration gets the same changes).
    let mut last_parameters = telemetry
        .first()
        .map(|(_, t)| t.input.parameters)
        .unwrap_or_default();
    // A recording that begins inside a controller's life (a black-box dump) resumes it from its
    // first record's state and compares from the next record on; its later processes are matched
    // to the `ProcessStarted` events it holds.
    let joined_late = telemetry.first().is_some_and(|(_, t)| t.header.seq != 1);
    for (index, (_, t)) in telemetry.iter().enumerate() {
        if index == 0 && joined_late {
            let mut resumed = scenario
                .build_controller()
                .map_err(|e| ReplayError::Controller(e.to_string()))?;
            resumed.restore(&t.state);
            controller = Some(resumed);
            report.controllers = 1;
            report.resumed_mid_run = true;
            last_seq = t.header.seq;
            last_state = Some(t.state);
            continue;
        }
        // A new controller process: its telemetry's sequence starts over.
        if controller.is_none() || t.header.seq <= last_seq {
            let mut fresh = scenario
                .build_controller()
                .map_err(|e| ReplayError::Controller(e.to_string()))?;
            let started = report.controllers - usize::from(joined_late);
            let warm = starts.get(started).copied().unwrap_or(false);
            if warm && let Some(state) = &last_state {
                fresh.restore(state);
                report.warm_starts += 1;
            }
            report.controllers += 1;
            controller = Some(fresh);
            last_parameters = t.input.parameters;
        }
        // A gap in this controller's records: what it computed in between is not here, so
        // the replay resumes from the first record after it.
        if t.header.seq > last_seq + 1
            && let Some(c) = controller.as_mut()
        {
            c.restore(&t.state);
            report.gaps += 1;
            last_seq = t.header.seq;
            last_state = Some(t.state);
            last_parameters = t.input.parameters;
            continue;
        }
        last_seq = t.header.seq;
        last_state = Some(t.state);
        let Some(c) = controller.as_mut() else {
            continue;
        };
        let input = t.input;
        if input.parameters.generation != last_parameters.generation {
            apply_recorded_change(c, &last_parameters, &input.parameters)
                .map_err(|e| ReplayError::Controller(format!("tick {}: {e}", t.tick)))?;
            report.parameter_changes += 1;
        }
        last_parameters = input.parameters;
        match input.resync {
            controller_resync::RESYNC => {
                c.resync(t.tick);
            }
            controller_resync::PAUSED => {
                c.resync_paused(t.tick, input.driven_until_tick);
            }
            _ => {}
        }
        let mut out: ControlOutput = match input.call {
            controller_call::NONE => {
                report.skipped += 1;
                continue;
            }
            controller_call::STEP => c.step(t.tick, t.measured_pose, t.measured_velocity),
            controller_call::HOLD => c.hold(t.tick),
            controller_call::REFUSE => c.refuse(t.tick, input.call_flags),
            controller_call::SAFE_OUTPUT => c.safe_output(input.call_flags),
            call => {
                return Err(ReplayError::UnknownCall {
                    path,
                    index,
                    tick: t.tick,
                    call,
                });
            }
        };
        out.flags |= input.added_flags;
        let mut replayed = ControllerTelemetry {
            state: c.snapshot(),
            input,
            ..*t
        };
        out.fill_telemetry(t.tick, t.measured_pose, t.measured_velocity, &mut replayed);
        each(t, &replayed);
        report.compared += 1;
        if compare && let Some((field, recorded, replayed)) = first_difference(t, &replayed) {
            report.divergence = Some(Divergence {
                record: index,
                tick: t.tick,
                field,
                recorded,
                replayed,
            });
            break;
        }
    }
    Ok(report)
}

/// Applies the change from the recorded parameters `before` to `after` to `controller`: the
/// values that differ, with the recorded generation (the replayed controller's other values
/// stay, which for a replay on the recorded configuration are the same).
fn apply_recorded_change(
    controller: &mut TrackingController,
    before: &ControllerParameters,
    after: &ControllerParameters,
) -> Result<(), wmr_controller::ParameterError> {
    let changed = parameters::differing(&before.values, &after.values);
    let requested = parameters::merged(
        &controller.parameters(),
        &after.values,
        changed,
        after.generation,
    );
    controller.set_parameters(&requested)
}

/// The first field of what the controller computes that differs between `a` (recorded) and `b`
/// (replayed), bit for bit: `(name, a, b)`.
pub fn first_difference(
    a: &ControllerTelemetry,
    b: &ControllerTelemetry,
) -> Option<(String, f64, f64)> {
    let arrays: [(&str, &[f64], &[f64]); 17] = [
        ("voltage_v", &a.voltage_v, &b.voltage_v),
        ("reference_pose", &a.reference_pose, &b.reference_pose),
        ("virtual_velocity", &a.virtual_velocity, &b.virtual_velocity),
        ("pose_error", &a.pose_error, &b.pose_error),
        ("velocity_error", &a.velocity_error, &b.velocity_error),
        ("sliding", &a.sliding, &b.sliding),
        ("gamma_hat", &a.gamma_hat, &b.gamma_hat),
        (
            "state.reference_pose",
            &a.state.reference_pose,
            &b.state.reference_pose,
        ),
        (
            "state.integral_ev",
            &a.state.integral_ev,
            &b.state.integral_ev,
        ),
        ("state.gamma_hat", &a.state.gamma_hat, &b.state.gamma_hat),
        (
            "state.last_velocity_error",
            &a.state.last_velocity_error,
            &b.state.last_velocity_error,
        ),
        (
            "state.last_sliding",
            &a.state.last_sliding,
            &b.state.last_sliding,
        ),
        (
            "state.previous_eta_c",
            &a.state.previous_eta_c,
            &b.state.previous_eta_c,
        ),
        ("measured_pose", &a.measured_pose, &b.measured_pose),
        ("state.transfer_v", &a.state.transfer_v, &b.state.transfer_v),
        (
            "state.last_voltage_v",
            &a.state.last_voltage_v,
            &b.state.last_voltage_v,
        ),
        (
            "state.parameters.values",
            &a.state.parameters.values,
            &b.state.parameters.values,
        ),
    ];
    for (name, x, y) in arrays {
        for (i, (x, y)) in x.iter().zip(y).enumerate() {
            if x.to_bits() != y.to_bits() {
                return Some((format!("{name}[{i}]"), *x, *y));
            }
        }
    }
    let counters = [
        ("mode", u64::from(a.mode), u64::from(b.mode)),
        ("state.last_tick", a.state.last_tick, b.state.last_tick),
        (
            "state.reference_tick",
            a.state.reference_tick,
            b.state.reference_tick,
        ),
        (
            "state.reference_lag_ticks",
            a.state.reference_lag_ticks,
            b.state.reference_lag_ticks,
        ),
        (
            "state.flags",
            u64::from(a.state.flags),
            u64::from(b.state.flags),
        ),
        (
            "state.parameters.generation",
            a.state.parameters.generation,
            b.state.parameters.generation,
        ),
    ];
    counters
        .into_iter()
        .find(|(_, x, y)| x != y)
        .map(|(name, x, y)| (name.to_owned(), x as f64, y as f64))
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmr_controller::ModelUncertainty;

    #[test]
    fn a_recording_made_before_the_robust_gain_replays_without_it() {
        let mut ran = Scenario::builtin("paper").unwrap();
        ran.controller.model_uncertainty = ModelUncertainty::uniform(0.2);
        let text = ran.to_toml_string().unwrap();
        // Recorded now: the section is in the file, as it ran.
        assert_eq!(
            recorded_scenario(&text)
                .unwrap()
                .controller
                .model_uncertainty,
            ModelUncertainty::uniform(0.2)
        );
        // Recorded before the section existed: no robust gain, as that program ran it.
        let mut table: toml::Table = text.parse().unwrap();
        table["controller"]
            .as_table_mut()
            .unwrap()
            .remove("model_uncertainty")
            .unwrap();
        let older = recorded_scenario(&toml::to_string(&table).unwrap()).unwrap();
        assert_eq!(
            older.controller.model_uncertainty,
            ModelUncertainty::uniform(0.0)
        );
        // A scenario written by hand without it still gets the documented defaults.
        let by_hand = Scenario::from_toml_str(&toml::to_string(&table).unwrap(), "x").unwrap();
        assert_eq!(
            by_hand.controller.model_uncertainty,
            ModelUncertainty::default()
        );
    }
}
