//! [`PlantLanes`]: [`LANES`] independent plants advanced together, tick by tick, bit for bit as
//! each [`Plant`] alone would be, with their arithmetic laid out lane by lane so that the CPU
//! computes the lanes in vector instructions (AVX2 where the CPU has it, chosen at run time).
//!
//! A sweep runs many robots through the same scenario shape (same period, sub-steps and duration)
//! with different parameters: the plant's RK4 is most of a run's time, and one robot's derivative
//! is a chain of dependent operations that leaves most of the CPU's vector width idle. Eight robots
//! side by side fill it twice over: two 256-bit vectors whose independent chains hide each other's
//! latency. Every lane performs exactly the operations [`Plant::advance`] performs,
//! in the same order (IEEE arithmetic is deterministic; Rust never fuses a multiply and an add
//! unasked), so a lane's states equal a lone plant's bit for bit (tested).

use arrayvec::ArrayVec;
use nalgebra::SVector;

use crate::disturbance::DisturbanceNear;
use crate::kinematics::AngleNear;
use crate::plant::{AppliedVoltage, Plant};

/// Plants advanced together by [`PlantLanes`]: eight f64 lanes, two 256-bit vectors (measured:
/// 13% faster per run than four, and sixteen is slower again: the registers spill).
pub const LANES: usize = 8;

/// One value per lane.
type Lanes = [f64; LANES];

/// Why plants cannot run as lanes of one [`PlantLanes`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum LanesError {
    /// The plants integrate differently: their control periods, sub-steps or ticks differ.
    #[error("plant lanes must share the period, the sub-steps and the tick (lane {lane} differs)")]
    Mismatched {
        /// The first lane that differs from lane 0.
        lane: usize,
    },
}

/// [`LANES`] plants that share the control period, the sub-steps per period and the current tick,
/// advanced together one tick at a time. Their robots, motors, drivers, disturbances and states
/// are their own. Allocation-free after construction.
#[derive(Debug, Clone)]
pub struct PlantLanes {
    plants: [Plant; LANES],
    /// Every lane has lane 0's disturbance: it is evaluated once per time, for all.
    shared_disturbance: bool,
    aa11: Lanes,
    aa22: Lanes,
    d: Lanes,
    m_d_over_i: Lanes,
}

impl PlantLanes {
    /// The plants, as lanes. They must share the period, sub-steps and tick.
    pub fn new(plants: [Plant; LANES]) -> Result<Self, LanesError> {
        let first = &plants[0];
        if let Some(lane) = plants.iter().position(|p| {
            p.period_s().to_bits() != first.period_s().to_bits()
                || p.substeps() != first.substeps()
                || p.tick() != first.tick()
        }) {
            return Err(LanesError::Mismatched { lane });
        }
        let shared_disturbance = plants
            .iter()
            .all(|p| p.disturbance() == first.disturbance());
        let lanes = |f: fn(&Plant) -> f64| -> Lanes { std::array::from_fn(|l| f(&plants[l])) };
        let aa11 = lanes(|p| p.dynamics().aa11_per_s);
        let aa22 = lanes(|p| p.dynamics().aa22_per_s);
        let d = lanes(|p| p.dynamics().d_m);
        let m_d_over_i = lanes(|p| p.dynamics().m_d_over_i_per_m);
        Ok(Self {
            plants,
            shared_disturbance,
            aa11,
            aa22,
            d,
            m_d_over_i,
        })
    }

    /// The plants (their states are those of the current tick).
    pub fn plants(&self) -> &[Plant; LANES] {
        &self.plants
    }

    /// The tick every lane's state belongs to.
    pub fn tick(&self) -> u64 {
        self.plants[0].tick()
    }

    /// Holds each lane's `request_v` (through its driver) for one period: what
    /// `plants[l].advance(request_v[l], 1)` does, for every lane at once.
    pub fn advance(&mut self, request_v: [[f64; 2]; LANES]) -> [AppliedVoltage; LANES] {
        let applied: [AppliedVoltage; LANES] =
            std::array::from_fn(|l| self.plants[l].apply_driver(request_v[l]));
        // `Ba u` as the plant computes it (nalgebra), once per tick.
        let ba_u: [[f64; 2]; LANES] = std::array::from_fn(|l| {
            let u = nalgebra::Vector2::from(applied[l].voltage_v);
            (self.plants[l].dynamics().ba * u).into()
        });
        let ba_u0 = std::array::from_fn(|l| ba_u[l][0]);
        let ba_u1 = std::array::from_fn(|l| ba_u[l][1]);
        let state: [SVector<f64, 5>; LANES] =
            std::array::from_fn(|l| self.plants[l].state_vector());
        let mut y: [Lanes; 5] = std::array::from_fn(|i| std::array::from_fn(|l| state[l][i]));
        integrate_tick(self, &mut y, &ba_u0, &ba_u1);
        for (l, plant) in self.plants.iter_mut().enumerate() {
            plant.finish_tick(SVector::from(std::array::from_fn(|i| y[i][l])));
        }
        applied
    }
}

/// One tick of every lane: `substeps` RK4 steps, as [`Plant::advance`]'s loop. Dispatches to an
/// AVX2 build of the same code where the CPU has it.
fn integrate_tick(lanes: &PlantLanes, y: &mut [Lanes; 5], ba_u0: &Lanes, ba_u1: &Lanes) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above); the function is otherwise safe.
        unsafe { integrate_tick_avx2(lanes, y, ba_u0, ba_u1) };
        return;
    }
    integrate_tick_generic(lanes, y, ba_u0, ba_u1);
}

/// [`integrate_tick_generic`] compiled for AVX2 (four f64 a vector). Only the
/// instruction selection differs: no fused multiply-add is enabled, so results are identical.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn integrate_tick_avx2(lanes: &PlantLanes, y: &mut [Lanes; 5], ba_u0: &Lanes, ba_u1: &Lanes) {
    integrate_tick_generic(lanes, y, ba_u0, ba_u1);
}

#[inline(always)]
fn integrate_tick_generic(lanes: &PlantLanes, y: &mut [Lanes; 5], ba_u0: &Lanes, ba_u1: &Lanes) {
    let plant0 = &lanes.plants[0];
    let t0 = plant0.time_s();
    let substep_s = plant0.substep_s();
    let headings: [AngleNear; LANES] = std::array::from_fn(|l| AngleNear::new(y[2][l]));
    let half = 0.5 * substep_s;
    let sixth = substep_s / 6.0;
    // One evaluator for all lanes when they share the disturbance, else one per lane.
    let evaluators = if lanes.shared_disturbance { 1 } else { LANES };
    let near: ArrayVec<DisturbanceNear<'_>, LANES> = lanes.plants[..evaluators]
        .iter()
        .map(|plant| plant.disturbance().near(t0))
        .collect();
    let held = HeldOverTick {
        lanes,
        headings: &headings,
        ba_u0,
        ba_u1,
    };
    for j in 0..plant0.substeps() {
        let t = t0 + f64::from(j) * substep_s;
        let [fa_start, fa_half, fa_end] = stage_disturbance(&near, t, half, substep_s);
        let k1 = held.derivative(y, &fa_start);
        let k2 = held.derivative(&stage(y, &k1, half), &fa_half);
        let k3 = held.derivative(&stage(y, &k2, half), &fa_half);
        let k4 = held.derivative(&stage(y, &k3, substep_s), &fa_end);
        // `y + (k1 + (k2 + k3) * 2.0 + k4) * (dt / 6.0)`, as `rk4_step`.
        for i in 0..5 {
            for l in 0..LANES {
                y[i][l] += (k1[i][l] + (k2[i][l] + k3[i][l]) * 2.0 + k4[i][l]) * sixth;
            }
        }
    }
}

/// `Fa` at a sub-step's three stage times (k2 and k3 share theirs: `Fa` is a function of time
/// only), per lane, from one evaluator shared by every lane or one per lane; the times side by
/// side (the fourth is padding).
#[inline(always)]
fn stage_disturbance(
    near: &[DisturbanceNear<'_>],
    t_s: f64,
    half_s: f64,
    substep_s: f64,
) -> [[Lanes; 2]; 3] {
    let times = [t_s, t_s + half_s, t_s + substep_s, t_s + substep_s];
    let mut fa = [[[0.0; LANES]; 2]; 3];
    if let [shared] = near {
        let values = shared.values(&times);
        for (fa, value) in fa.iter_mut().zip(values) {
            *fa = [[value.x; LANES], [value.y; LANES]];
        }
    } else {
        for (l, near) in near.iter().enumerate() {
            for (fa, value) in fa.iter_mut().zip(near.values(&times)) {
                fa[0][l] = value.x;
                fa[1][l] = value.y;
            }
        }
    }
    fa
}

/// `y + k * h`, lane by lane.
#[inline(always)]
fn stage(y: &[Lanes; 5], k: &[Lanes; 5], h: f64) -> [Lanes; 5] {
    std::array::from_fn(|i| std::array::from_fn(|l| y[i][l] + k[i][l] * h))
}

/// What stays fixed over a tick's sub-steps: the lanes' constants, their headings' anchors and
/// their `Ba u` (the voltages are held).
struct HeldOverTick<'a> {
    lanes: &'a PlantLanes,
    headings: &'a [AngleNear; LANES],
    ba_u0: &'a Lanes,
    ba_u1: &'a Lanes,
}

impl HeldOverTick<'_> {
    /// The state derivative of every lane in state `s` with disturbance `fa`, the operations of
    /// `Plant::derivative` in its order.
    #[inline(always)]
    fn derivative(&self, s: &[Lanes; 5], fa: &[Lanes; 2]) -> [Lanes; 5] {
        let Self {
            lanes,
            headings,
            ba_u0,
            ba_u1,
        } = *self;
        let mut sin = [0.0; LANES];
        let mut cos = [0.0; LANES];
        let mut all_served = true;
        for l in 0..LANES {
            let e = s[2][l] - headings[l].anchor_rad();
            all_served &= AngleNear::serves(e);
            (sin[l], cos[l]) = headings[l].combine(AngleNear::offset_sin_cos(e));
        }
        if !all_served {
            libm_where_unserved(headings, &s[2], &mut sin, &mut cos);
        }
        let mut out = [[0.0; LANES]; 5];
        for l in 0..LANES {
            let (v, w) = (s[3][l], s[4][l]);
            // point_c_velocity_from
            out[0][l] = v * cos[l] - lanes.d[l] * w * sin[l];
            out[1][l] = v * sin[l] + lanes.d[l] * w * cos[l];
            out[2][l] = w;
            // Aa(w) eta + Ba u + Fa, with Aa = [[aa11, d w], [-(m d / I) w, aa22]]
            let aa12 = lanes.d[l] * w;
            let aa21 = -lanes.m_d_over_i[l] * w;
            out[3][l] = lanes.aa11[l] * v + aa12 * w + ba_u0[l] + fa[0][l];
            out[4][l] = aa21 * v + lanes.aa22[l] * w + ba_u1[l] + fa[1][l];
        }
        out
    }
}

/// The lanes whose heading the polynomials do not serve (a spinning or diverged robot) take
/// libm's values, as `AngleNear::sin_cos` does for them; out of line, so that the common path
/// never calls libm speculatively.
#[cold]
#[inline(never)]
fn libm_where_unserved(
    headings: &[AngleNear; LANES],
    phi_rad: &Lanes,
    sin: &mut Lanes,
    cos: &mut Lanes,
) {
    for l in 0..LANES {
        if !AngleNear::serves(phi_rad[l] - headings[l].anchor_rad()) {
            (sin[l], cos[l]) = phi_rad[l].sin_cos();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::disturbance::DisturbanceSpec;
    use crate::params::RobotParams;
    use crate::plant::{PlantConfig, PlantState};

    fn plant(scale: f64, disturbance: f64, pose: [f64; 3]) -> Plant {
        plant_limited(scale, disturbance, pose, Some(24.0))
    }

    fn plant_limited(scale: f64, disturbance: f64, pose: [f64; 3], limit: Option<f64>) -> Plant {
        let mut robot = RobotParams::table_i();
        robot.mass_kg *= scale;
        robot.k_e_v_s_rad *= 2.0 - scale;
        robot.d_m *= scale;
        let config = PlantConfig {
            initial_pose: pose,
            disturbance: vec![
                DisturbanceSpec::Sine {
                    amplitude: [2.64 * disturbance, 2.68],
                    omega_rad_s: 1.0,
                    phase_rad: 0.0,
                },
                DisturbanceSpec::Noise {
                    std_dev: [0.5, 0.2],
                    cutoff_hz: 5.0,
                    seed: 7,
                    components: 8,
                },
            ],
            ..PlantConfig::default()
        };
        Plant::new(&robot, &config, limit, 1e-3).unwrap()
    }

    /// Every lane equals its plant run alone, bit for bit, through turns, saturation, huge and
    /// non-finite requests, with shared and with distinct disturbances.
    fn assert_lanes_equal_lone_plants(plants: [Plant; LANES]) {
        let mut lone = plants.clone();
        let mut lanes = PlantLanes::new(plants).unwrap();
        for tick in 0..3000u32 {
            let t = f64::from(tick);
            let request: [[f64; 2]; LANES] = std::array::from_fn(|l| {
                let l = l as f64;
                match tick {
                    1000 => [f64::NAN, 5.0],
                    1500..=1600 => [1e6 * (l + 1.0), -1e6],
                    _ => [12.0 * (t * 0.01 + l).sin(), 9.0 * (t * 0.003 - l).cos()],
                }
            });
            let applied = lanes.advance(request);
            if tick == 1601 {
                let spun = lanes
                    .plants()
                    .iter()
                    .any(|p| p.state().velocity[1].abs() > 40.0);
                assert!(spun || lanes.plants().iter().all(|p| p.voltage_limit_v().is_some()));
            }
            for (l, plant) in lone.iter_mut().enumerate() {
                assert_eq!(plant.advance(request[l], 1), applied[l]);
                let (a, b): (PlantState, PlantState) = (plant.state(), lanes.plants()[l].state());
                let bits = |s: PlantState| s.pose.into_iter().chain(s.velocity).map(f64::to_bits);
                assert!(bits(a).eq(bits(b)), "tick {tick} lane {l}: {a:?} != {b:?}");
            }
        }
        assert_eq!(lanes.tick(), 3000);
    }

    #[test]
    fn lanes_equal_lone_plants_bit_for_bit() {
        let pose = |l: f64| [0.3 * l, -0.2, 3.0 * l - 4.0];
        assert_lanes_equal_lone_plants(std::array::from_fn(|l| {
            plant(0.8 + 0.1 * l as f64, 1.0, pose(l as f64))
        }));
        assert_lanes_equal_lone_plants(std::array::from_fn(|l| {
            plant(1.0, 0.5 * l as f64, pose(l as f64))
        }));
        // Without a driver limit the 1 MV requests spin the robots up until the heading moves
        // more than the polynomials serve in a tick (the libm path) and beyond.
        assert_lanes_equal_lone_plants(std::array::from_fn(|l| {
            let limit = (l % 2 == 0).then_some(24.0);
            plant_limited(1.0 + 0.05 * l as f64, 1.0, pose(l as f64), limit)
        }));
    }

    #[test]
    fn lanes_that_integrate_differently_are_refused() {
        let mut plants: [Plant; LANES] = std::array::from_fn(|_| plant(1.0, 1.0, [0.0; 3]));
        plants[2].advance([1.0, 1.0], 1);
        assert_eq!(
            PlantLanes::new(plants).unwrap_err(),
            LanesError::Mismatched { lane: 2 }
        );
    }
}
