//! Disturbance models `Fa(t)` of eq. 9, in units of the body acceleration `[m/s^2, rad/s^2]`.
//!
//! Every model is a pure function of time (no internal state), so RK4 can evaluate it at its
//! intermediate stages and the same scenario always gives the same numbers. The total disturbance
//! is the sum of up to [`MAX_DISTURBANCE_TERMS`] terms, stored inline (no heap).

use arrayvec::ArrayVec;
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ParameterError;
use crate::kinematics::AngleNear;

/// Most disturbance terms one scenario may sum.
pub const MAX_DISTURBANCE_TERMS: usize = 8;
/// Most sinusoidal components of one band-limited noise term.
pub const MAX_NOISE_COMPONENTS: usize = 64;

/// One disturbance term as written in a scenario file (`[[plant.disturbance]]`, tagged by `kind`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum DisturbanceSpec {
    /// `amplitude * sin(omega t + phase)` on each channel.
    Sine {
        /// Amplitude per channel `[m/s^2, rad/s^2]`.
        amplitude: [f64; 2],
        /// Angular frequency, rad/s (0 gives a constant `amplitude * sin(phase)`).
        omega_rad_s: f64,
        /// Phase, rad (pi/2 turns the sine into a cosine). Default 0.
        #[serde(default)]
        phase_rad: f64,
    },
    /// `amplitude` while `start_s <= t < end_s`, else 0.
    Step {
        /// Value per channel inside the window `[m/s^2, rad/s^2]`.
        amplitude: [f64; 2],
        /// Window start, s (>= 0).
        start_s: f64,
        /// Window end, s (> start_s; `inf` for a step that never ends).
        end_s: f64,
    },
    /// Seeded band-limited noise: a sum of `components` sines per channel with frequencies drawn
    /// uniformly in (0, cutoff_hz] and random phases, scaled to the requested standard deviation.
    Noise {
        /// Standard deviation per channel `[m/s^2, rad/s^2]`.
        std_dev: [f64; 2],
        /// Highest frequency in the noise, Hz.
        cutoff_hz: f64,
        /// Seed of the random frequencies and phases (same seed, same noise).
        seed: u64,
        /// Number of sines per channel, 1 to [`MAX_NOISE_COMPONENTS`]. Default 32.
        #[serde(default = "default_noise_components")]
        components: u32,
    },
}

fn default_noise_components() -> u32 {
    32
}

/// Band-limited noise, precomputed from its seed.
#[derive(Debug, Clone, PartialEq)]
struct BandLimitedNoise {
    /// Amplitude of every component, per channel.
    amplitude: [f64; 2],
    /// Angular frequencies, rad/s, per channel.
    omega_rad_s: [ArrayVec<f64, MAX_NOISE_COMPONENTS>; 2],
    /// Phases, rad, per channel.
    phase_rad: [ArrayVec<f64, MAX_NOISE_COMPONENTS>; 2],
}

impl BandLimitedNoise {
    fn new(std_dev: [f64; 2], cutoff_hz: f64, seed: u64, components: usize) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut omega_rad_s: [ArrayVec<f64, MAX_NOISE_COMPONENTS>; 2] = Default::default();
        let mut phase_rad: [ArrayVec<f64, MAX_NOISE_COMPONENTS>; 2] = Default::default();
        for channel in 0..2 {
            for _ in 0..components {
                // (0, 1]: a zero frequency would be a constant offset, not noise.
                let fraction = 1.0 - rng.r#gen::<f64>();
                omega_rad_s[channel].push(core::f64::consts::TAU * cutoff_hz * fraction);
                phase_rad[channel].push(core::f64::consts::TAU * rng.r#gen::<f64>());
            }
        }
        // The mean power of a sine of amplitude a is a^2 / 2: n of them give std_dev^2.
        let scale = (2.0 / components as f64).sqrt();
        Self {
            amplitude: [std_dev[0] * scale, std_dev[1] * scale],
            omega_rad_s,
            phase_rad,
        }
    }

    fn value(&self, t_s: f64) -> Vector2<f64> {
        let channel = |c: usize| -> f64 {
            let sum: f64 = self.omega_rad_s[c]
                .iter()
                .zip(&self.phase_rad[c])
                .map(|(omega, phase)| (omega * t_s + phase).sin())
                .sum();
            self.amplitude[c] * sum
        };
        Vector2::new(channel(0), channel(1))
    }
}

/// One term of the disturbance, ready to evaluate.
#[derive(Debug, Clone, PartialEq)]
enum Term {
    Sine {
        amplitude: Vector2<f64>,
        omega_rad_s: f64,
        phase_rad: f64,
    },
    Step {
        amplitude: Vector2<f64>,
        start_s: f64,
        end_s: f64,
    },
    Noise(Box<BandLimitedNoise>),
}

/// The disturbance `Fa(t)`: a sum of terms, evaluated without allocation.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Disturbance {
    terms: ArrayVec<Term, MAX_DISTURBANCE_TERMS>,
}

impl Disturbance {
    /// No disturbance: `Fa = 0`.
    pub fn none() -> Self {
        Self::default()
    }

    /// Builds the disturbance from its specification, checking every value. Errors name the
    /// field inside the term (`amplitude`, `omega_rad_s`, ...); `terms` when there are too many.
    pub fn new(specs: &[DisturbanceSpec]) -> Result<Self, ParameterError> {
        if specs.len() > MAX_DISTURBANCE_TERMS {
            return Err(ParameterError {
                field: "terms",
                value: specs.len() as f64,
                allowed: "at most 8 disturbance terms",
            });
        }
        let mut terms = ArrayVec::new();
        for spec in specs {
            terms.push(Self::term(spec)?);
        }
        Ok(Self { terms })
    }

    fn term(spec: &DisturbanceSpec) -> Result<Term, ParameterError> {
        Ok(match *spec {
            DisturbanceSpec::Sine {
                amplitude,
                omega_rad_s,
                phase_rad,
            } => {
                for a in amplitude {
                    ParameterError::check_finite("amplitude", a)?;
                }
                ParameterError::check_finite("omega_rad_s", omega_rad_s)?;
                ParameterError::check_finite("phase_rad", phase_rad)?;
                Term::Sine {
                    amplitude: Vector2::from(amplitude),
                    omega_rad_s,
                    phase_rad,
                }
            }
            DisturbanceSpec::Step {
                amplitude,
                start_s,
                end_s,
            } => {
                for a in amplitude {
                    ParameterError::check_finite("amplitude", a)?;
                }
                ParameterError::check_non_negative("start_s", start_s)?;
                if end_s.is_nan() || end_s <= start_s {
                    return Err(ParameterError {
                        field: "end_s",
                        value: end_s,
                        allowed: "a time after start_s (inf for a step that never ends)",
                    });
                }
                Term::Step {
                    amplitude: Vector2::from(amplitude),
                    start_s,
                    end_s,
                }
            }
            DisturbanceSpec::Noise {
                std_dev,
                cutoff_hz,
                seed,
                components,
            } => {
                for s in std_dev {
                    ParameterError::check_non_negative("std_dev", s)?;
                }
                ParameterError::check_positive("cutoff_hz", cutoff_hz)?;
                if components == 0 || components as usize > MAX_NOISE_COMPONENTS {
                    return Err(ParameterError {
                        field: "components",
                        value: f64::from(components),
                        allowed: "an integer from 1 to 64",
                    });
                }
                Term::Noise(Box::new(BandLimitedNoise::new(
                    std_dev,
                    cutoff_hz,
                    seed,
                    components as usize,
                )))
            }
        })
    }

    /// `Fa(t)` at time `t_s`, `[m/s^2, rad/s^2]`.
    #[inline]
    pub fn value(&self, t_s: f64) -> Vector2<f64> {
        self.near(t_s).value(t_s)
    }

    /// An evaluator for times close to `t0_s` (within one control period): the sinusoids' phases
    /// are anchored at `t0_s`, so each evaluation costs no libm call (see [`AngleNear`]).
    #[inline]
    pub fn near(&self, t0_s: f64) -> DisturbanceNear<'_> {
        let anchors = self
            .terms
            .iter()
            .map(|term| match term {
                Term::Sine {
                    omega_rad_s,
                    phase_rad,
                    ..
                } => AngleNear::new(omega_rad_s * t0_s + phase_rad),
                _ => AngleNear::new(0.0),
            })
            .collect();
        DisturbanceNear {
            terms: &self.terms,
            anchors,
        }
    }

    /// An upper bound on `|Fa_i(t)|` per channel (Assumption 1's `delta`). For noise it is the sum
    /// of the component amplitudes, a hard bound.
    pub fn bound(&self) -> [f64; 2] {
        let mut bound = [0.0; 2];
        for term in &self.terms {
            let add = match term {
                Term::Sine { amplitude, .. } | Term::Step { amplitude, .. } => {
                    [amplitude.x.abs(), amplitude.y.abs()]
                }
                Term::Noise(noise) => [
                    noise.amplitude[0].abs() * noise.omega_rad_s[0].len() as f64,
                    noise.amplitude[1].abs() * noise.omega_rad_s[1].len() as f64,
                ],
            };
            bound[0] += add[0];
            bound[1] += add[1];
        }
        bound
    }
}

/// [`Disturbance`] evaluated near one instant (see [`Disturbance::near`]).
#[derive(Debug, Clone)]
pub struct DisturbanceNear<'a> {
    terms: &'a ArrayVec<Term, MAX_DISTURBANCE_TERMS>,
    anchors: ArrayVec<AngleNear, MAX_DISTURBANCE_TERMS>,
}

impl DisturbanceNear<'_> {
    /// `Fa(t)` at time `t_s`, `[m/s^2, rad/s^2]`.
    #[inline]
    pub fn value(&self, t_s: f64) -> Vector2<f64> {
        let mut total = Vector2::zeros();
        for (term, anchor) in self.terms.iter().zip(&self.anchors) {
            total += Self::term_value(term, anchor, t_s);
        }
        total
    }

    /// One term's value at `t_s`.
    #[inline]
    fn term_value(term: &Term, anchor: &AngleNear, t_s: f64) -> Vector2<f64> {
        match term {
            Term::Sine {
                amplitude,
                omega_rad_s,
                phase_rad,
            } => amplitude * anchor.sin_cos(omega_rad_s * t_s + phase_rad).0,
            Term::Step {
                amplitude,
                start_s,
                end_s,
            } => {
                if (*start_s..*end_s).contains(&t_s) {
                    *amplitude
                } else {
                    Vector2::zeros()
                }
            }
            Term::Noise(noise) => noise.value(t_s),
        }
    }

    /// `Fa` at each of `N` times, each equal to [`Self::value`] bit for bit; the sines of all the
    /// times are computed side by side (they vectorise), a term at a time as `value` sums them.
    #[inline(always)]
    pub fn values<const N: usize>(&self, t_s: &[f64; N]) -> [Vector2<f64>; N] {
        let mut total = [Vector2::zeros(); N];
        for (term, anchor) in self.terms.iter().zip(&self.anchors) {
            match term {
                Term::Sine {
                    amplitude,
                    omega_rad_s,
                    phase_rad,
                } => {
                    let angle: [f64; N] = std::array::from_fn(|i| omega_rad_s * t_s[i] + phase_rad);
                    let mut sin: [f64; N] = std::array::from_fn(|i| {
                        let e = angle[i] - anchor.anchor_rad();
                        anchor.combine(AngleNear::offset_sin_cos(e)).0
                    });
                    // Checked apart, so that libm is not called speculatively for every time.
                    let served = angle.iter().fold(true, |all, a| {
                        all & AngleNear::serves(a - anchor.anchor_rad())
                    });
                    if !served {
                        libm_where_unserved(anchor, &angle, &mut sin);
                    }
                    for (total, sin) in total.iter_mut().zip(sin) {
                        *total += amplitude * sin;
                    }
                }
                _ => {
                    for (total, t) in total.iter_mut().zip(t_s) {
                        *total += Self::term_value(term, anchor, *t);
                    }
                }
            }
        }
        total
    }
}

/// `sin` of the angles the polynomials of `anchor` do not serve, from libm (as
/// `AngleNear::sin_cos`); kept out of line so that the common path never calls it.
#[cold]
#[inline(never)]
fn libm_where_unserved(anchor: &AngleNear, angle: &[f64], sin: &mut [f64]) {
    for (sin, angle) in sin.iter_mut().zip(angle) {
        if !AngleNear::serves(angle - anchor.anchor_rad()) {
            *sin = angle.sin_cos().0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calibrated_paper_disturbance() {
        let fa = Disturbance::new(&[DisturbanceSpec::Sine {
            amplitude: [2.64, 2.68],
            omega_rad_s: 1.0,
            phase_rad: 0.0,
        }])
        .unwrap();
        let t = 0.7;
        assert_eq!(fa.value(t), Vector2::new(2.64 * t.sin(), 2.68 * t.sin()));
        assert_eq!(fa.bound(), [2.64, 2.68]);
    }

    #[test]
    fn step_window_is_half_open() {
        let fa = Disturbance::new(&[DisturbanceSpec::Step {
            amplitude: [1.0, -2.0],
            start_s: 1.0,
            end_s: 2.0,
        }])
        .unwrap();
        assert_eq!(fa.value(0.999), Vector2::zeros());
        assert_eq!(fa.value(1.0), Vector2::new(1.0, -2.0));
        assert_eq!(fa.value(2.0), Vector2::zeros());
    }

    #[test]
    fn noise_is_seeded_band_limited_and_has_the_requested_spread() {
        let spec = |seed| DisturbanceSpec::Noise {
            std_dev: [0.5, 0.1],
            cutoff_hz: 5.0,
            seed,
            components: 32,
        };
        let a = Disturbance::new(&[spec(7)]).unwrap();
        let b = Disturbance::new(&[spec(7)]).unwrap();
        let c = Disturbance::new(&[spec(8)]).unwrap();
        assert_eq!(a.value(3.3), b.value(3.3));
        assert_ne!(a.value(3.3), c.value(3.3));
        // Sample 200 s at 100 Hz: the empirical standard deviation is close to the requested one.
        let n = 20_000;
        let mut sum_sq = [0.0; 2];
        for i in 0..n {
            let v = a.value(i as f64 * 0.01);
            sum_sq[0] += v.x * v.x;
            sum_sq[1] += v.y * v.y;
        }
        let sd0 = (sum_sq[0] / n as f64).sqrt();
        let sd1 = (sum_sq[1] / n as f64).sqrt();
        assert!((sd0 - 0.5).abs() < 0.1, "{sd0}");
        assert!((sd1 - 0.1).abs() < 0.02, "{sd1}");
        let bound = a.bound();
        for i in 0..n {
            let v = a.value(i as f64 * 0.01);
            assert!(v.x.abs() <= bound[0] && v.y.abs() <= bound[1]);
        }
    }

    #[test]
    fn bad_terms_name_their_field() {
        let err = Disturbance::new(&[DisturbanceSpec::Step {
            amplitude: [1.0, 1.0],
            start_s: 2.0,
            end_s: 1.0,
        }])
        .unwrap_err();
        assert_eq!(err.field, "end_s");
        let err = Disturbance::new(&[DisturbanceSpec::Noise {
            std_dev: [1.0, 1.0],
            cutoff_hz: 1.0,
            seed: 0,
            components: 0,
        }])
        .unwrap_err();
        assert_eq!(err.field, "components");
        let too_many = [DisturbanceSpec::Sine {
            amplitude: [0.0; 2],
            omega_rad_s: 0.0,
            phase_rad: 0.0,
        }; MAX_DISTURBANCE_TERMS + 1];
        assert_eq!(Disturbance::new(&too_many).unwrap_err().field, "terms");
    }
}
