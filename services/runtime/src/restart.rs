//! What a restarted loop process resumes from: the last state its predecessor published, kept by
//! the supervisor (`wmr-stack`) and handed over as a small JSON file (`--resume-from FILE`).
//!
//! - The controller resumes from [`wmr_shared_types::ControllerState`] (the integral of `e_v`,
//!   `gamma_hat`, the reference's tick and pose; serialised as it is): a *warm* restart, with no
//!   transient from a reset adaptive state.
//! - The plant emulator resumes from its last sensor sample (tick, pose, velocity): the emulated
//!   robot stood still while its process was down.
//!
//! Without a file (or with one that does not parse) a process starts cold.

use std::path::Path;

use anyhow::Context;
use serde::{Deserialize, Serialize};
use wmr_shared_types::SensorSample;

/// The plant emulator's resume state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlantResume {
    /// The tick to resume at (one after the last published one, or later).
    pub tick: u64,
    /// Pose of point C, `[x_m, y_m, phi_rad]`.
    pub pose: [f64; 3],
    /// Body velocities, `[v_m_s, w_rad_s]`.
    pub velocity: [f64; 2],
}

impl PlantResume {
    /// From the last sample a plant published: one tick later, same state.
    pub fn after(sample: &SensorSample) -> Self {
        Self {
            tick: sample.tick + 1,
            pose: sample.pose,
            velocity: sample.velocity,
        }
    }

    /// Whether every value is finite (a corrupted sample must not be resumed from).
    pub fn is_finite(&self) -> bool {
        self.pose
            .iter()
            .chain(&self.velocity)
            .all(|x| x.is_finite())
    }
}

/// Writes a resume state as JSON.
pub fn write(path: &Path, value: &impl Serialize) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(value).context("encoding the resume state")?;
    std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))
}

/// Reads a resume state written by [`write`].
pub fn read<T: for<'de> Deserialize<'de>>(path: &Path) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// The resume state at `path` for a restarted process (`None`: no `--resume-from`), or `None`
/// with a warning saying why the start is cold (missing, unreadable, or not a state).
pub fn read_resume<T: for<'de> Deserialize<'de>>(path: Option<&Path>) -> Option<T> {
    let path = path?;
    match read(path) {
        Ok(state) => Some(state),
        Err(e) => {
            tracing::warn!("cannot resume ({e:#}): cold start");
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmr_shared_types::ControllerState;

    /// A parameter set with every value finite and distinct (the JSON has no infinity).
    fn distinct_parameters() -> wmr_shared_types::ControllerParameters {
        wmr_shared_types::ControllerParameters {
            generation: 2,
            values: std::array::from_fn(|i| i as f64 * 0.5 - 1.0),
        }
    }

    #[test]
    fn controller_state_round_trips_through_json() {
        let state = ControllerState {
            last_tick: 41,
            reference_tick: 41,
            reference_pose: [1.0, 2.0, 0.25],
            integral_ev: [1e-3, -2e-3],
            gamma_hat: [0.5, 0.75],
            last_velocity_error: [0.1, -0.1],
            last_sliding: [0.2, -0.2],
            previous_eta_c: [0.3, 0.4],
            reference_lag_ticks: 7,
            flags: 0b1011,
            reserved: 0,
            transfer_v: [0.5, -0.25],
            last_voltage_v: [3.0, -4.0],
            parameters: distinct_parameters(),
        };
        let dir = std::env::temp_dir().join(format!("wmr-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("controller.json");
        write(&path, &state).unwrap();
        let back: ControllerState = read(&path).unwrap();
        assert_eq!(back, state);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn plant_resumes_one_tick_after_its_last_sample() {
        let sample = SensorSample {
            tick: 99,
            pose: [1.0, 2.0, 3.0],
            velocity: [0.1, 0.2],
            ..SensorSample::default()
        };
        let resume = PlantResume::after(&sample);
        assert_eq!(resume.tick, 100);
        assert!(resume.is_finite());
        assert!(
            !PlantResume {
                pose: [f64::NAN; 3],
                ..resume
            }
            .is_finite()
        );
    }
}
