//! The auto-labeller: a pure function from a recorded physical trace to one phase per tick (and
//! so per frame). It never reads the script's intended phase; it sees only what a motion-capture
//! rig and a robot's proprioception would: effector pose and velocity, aperture, contacts and the
//! object's state.
//!
//! # Signals
//! - **motion class** of the effector: still or up, down or horizontal (dominant velocity
//!   component). Stillness is a threshold with hysteresis, never exact: a motion is detected
//!   where the line-fitted speed passes `still_speed_mps` (5 mm/s, above a hand's tremor) and
//!   extends either way while the speed stays above a lower threshold (finite differences on
//!   noise-free signals, down to `extend_factor` times the speed the effector shows while
//!   still). On noisy signals the fits see a motion coming before it starts, so each
//!   motion's start and end are then placed by a rest-then-departure fit on the raw positions
//!   (`refine_motion_ends`). Still runs shorter than `min_pause_s` are the slow ends of a
//!   motion, not pauses, and take the class their (tiny) velocity points to.
//! - **closing / opening onsets**: the aperture falls (rises) `aperture_event_m` below (above)
//!   its extreme since the previous event; the onset is the last tick at that extreme.
//! - **held**: both digits touch the object, staying true until contact has been lost for
//!   `contact_debounce_s` (hysteresis against contact flicker).
//! - **supported**: the object touches the table or a distractor; **airborne** is its negation.
//!
//! # Phase definitions
//! - **Nothing**: no object in hand and the effector still, or moving away from the object.
//! - **Reaching**: no object in hand, effector moving and its distance to the object not
//!   increasing; stillness shorter than `min_pause_s` between a reach and the grasp (or the next
//!   reach) is the reach coming to rest.
//! - **Grasping**: from a closing onset with the object between the digits, through contact and
//!   the aperture stalling on the object, until the effector starts to move (a still-to-moving
//!   transition; a closing that begins while the reach is still decelerating waits for the
//!   next one). If that motion
//!   lifts the object, Lifting follows. Opening and moving other than up while the object
//!   stays between the digits is a re-grasp (still Grasping); rising without the object, or
//!   the object leaving the space between the digits, ends a failed grasp (Nothing/Reaching).
//! - **Lifting**: held, effector moving up, and the object airborne (or about to leave the
//!   surface within this upward motion).
//! - **Holding**: held, airborne, effector still for at least `min_pause_s`.
//! - **Transporting**: held, airborne, effector moving horizontally.
//! - **Placing**: held, effector moving down, and then resting on the surface until release.
//! - **Releasing**: from an opening onset while a lifted object is held until the effector
//!   starts to move away. Opening on an object that was never lifted releases nothing.
//!
//! A slipping object is never Lifting or Transporting while it rests on the table: both need
//! the object airborne (Lifting looks ahead only within one upward motion).

mod aperture;
mod motion;
pub mod proprio;
mod signals;

use aperture::{ApertureEvent, airborne, aperture_events, held_signal};
pub(crate) use motion::{Motion, best_boundary, motion_classes, refine_motion_ends};
use signals::Signals;

use crate::scene::MIN_PAUSE_S;
use crate::synth::sim::{TickRecord, Trace};
use crate::vocab::phase::Phase;

/// Thresholds of the labeller. Defaults suit noise-free simulated proprioception.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LabelParams {
    /// Effector speed (from line fits over +-`aperture_half_window_s` on noise-free signals)
    /// below which it counts as still. Default 5 mm/s: a hand's tremor (tens of microns at
    /// 8-12 Hz) and a held object's jostle stay below it, a scripted or human motion passes it
    /// within a few milliseconds of its start.
    pub still_speed_mps: f64,
    /// The least speed down to which a detected motion extends either way (hysteresis, on
    /// finite-difference speeds for noise-free signals). The threshold used is the larger of
    /// this and `extend_factor` times the speed the effector shows while still (tremor,
    /// jostle), or of its noise. Default 1e-5 m/s: below what single-precision positions near
    /// 1 m resolve at 240 Hz.
    pub extend_speed_mps: f64,
    /// Shortest stillness that is a pause rather than the end of a motion. Default
    /// [`MIN_PAUSE_S`] (0.25 s).
    pub min_pause_s: f64,
    /// Aperture change that marks closing or opening. Default 3 mm: a scene keeps at least 10 mm
    /// between the open digits and the object, while a held object jostles the digits by less.
    pub aperture_event_m: f64,
    /// How long contact must be lost before the object counts as let go. Default 0.02 s.
    pub contact_debounce_s: f64,
    /// Noisy signals only: the longest half span of the line fits that give velocity. Default
    /// 0.25 s.
    pub smoothing_half_window_s: f64,
    /// Noisy signals only: the still threshold the velocity fit aims for; the fit is made as
    /// short as reaches it (from `aperture_half_window_s` up to `smoothing_half_window_s`),
    /// so light noise keeps short phases sharp. Default 5 mm/s.
    pub resolved_speed_mps: f64,
    /// Noisy signals only: half the span of the aperture's moving average. Default 0.05 s
    /// (closing and opening take a few tenths of a second, and an onset is placed on the
    /// smoothed signal).
    pub aperture_half_window_s: f64,
    /// Noisy signals only: multiple of the measured noise (of a fitted speed, of the smoothed
    /// aperture's slope) below which a change is noise. Default 4.5 (a speed is the norm of
    /// three noisy components).
    pub noise_factor: f64,
    /// A detected motion extends either way while its speed stays above this multiple of its
    /// noise (noisy signals) or of the effector's speed while still (noise-free ones). Default
    /// 2.5.
    pub extend_factor: f64,
    /// Noisy signals only: the least displacement (m) from where a grasp or a release began
    /// that counts as having left it. Default 1 mm.
    pub min_leave_m: f64,
}

impl Default for LabelParams {
    fn default() -> Self {
        LabelParams {
            still_speed_mps: 5e-3,
            extend_speed_mps: 1e-5,
            min_pause_s: MIN_PAUSE_S,
            aperture_event_m: 3e-3,
            contact_debounce_s: 0.02,
            smoothing_half_window_s: 0.25,
            resolved_speed_mps: 5e-3,
            aperture_half_window_s: 0.05,
            noise_factor: 4.5,
            extend_factor: 2.5,
            min_leave_m: 1e-3,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum State {
    Free,
    Grasping,
    /// `lowered`: the object has been brought down since it was lifted.
    Carrying {
        lowered: bool,
    },
    Releasing,
}

/// Labels every tick of a trace.
pub fn label_ticks(trace: &Trace, params: &LabelParams) -> Vec<Phase> {
    let ticks = &trace.ticks;
    let context = &trace.context;
    if ticks.is_empty() {
        return Vec::new();
    }
    let signals = Signals::of(ticks, params, context.dt_s);
    let (classes, moving) = motion_classes(&signals, params, context.dt_s);
    let events = aperture_events(&signals, params.aperture_event_m);
    let held = held_signal(
        ticks,
        (params.contact_debounce_s / context.dt_s).round() as usize,
    );

    // For every tick of an upward motion: the first tick at or after it, within the same
    // upward run, where the held object is airborne.
    let mut lift_ahead: Vec<Option<usize>> = vec![None; ticks.len()];
    let mut next_airborne: Option<usize> = None;
    for t in (0..ticks.len()).rev() {
        if classes[t] != Motion::Up {
            next_airborne = None;
            continue;
        }
        if held[t] && airborne(&ticks[t]) {
            next_airborne = Some(t);
        }
        lift_ahead[t] = next_airborne;
    }

    let free_label = |t: usize| -> Phase {
        if classes[t] == Motion::Still {
            return Phase::Nothing;
        }
        // Closing in: the effector's velocity has no component away from the object.
        let (e, o) = (ticks[t].effector_position_m, ticks[t].object_position_m);
        let v = signals.velocities[t];
        let away: f64 = (0..3).map(|a| v[a] * (e[a] - o[a])).sum();
        if away <= 0.0 {
            Phase::Reaching
        } else {
            Phase::Nothing
        }
    };
    let object_between_digits = |tick: &TickRecord| {
        let (e, o) = (tick.effector_position_m, tick.object_position_m);
        (e[0] - o[0]).hypot(e[1] - o[1]) < 0.5 * context.max_opening_m
    };
    let lifting_at = |t: usize| classes[t] == Motion::Up && lift_ahead[t].is_some();
    // The effector starts to move: still at the previous tick, moving now.
    let motion_onset = |t: usize| t > 0 && moving[t] && !moving[t - 1];

    // Noisy signals: the effector has risen (grasp) or moved (release) beyond the margin from
    // where the grasp or release began.
    let displaced = |t: usize, anchor: usize, rise_only: bool| {
        let (p, q) = (signals.positions[t], signals.positions[anchor]);
        let d = if rise_only {
            p[2] - q[2]
        } else {
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        };
        signals.leave_margin_m.is_some_and(|m| d > m)
    };

    // Noisy signals: the effector has risen beyond the margin above its lowest point since
    // the grasp began.
    let risen = |t: usize, anchor: usize| {
        let lowest = signals.positions[anchor..=t]
            .iter()
            .map(|p| p[2])
            .fold(f64::INFINITY, f64::min);
        signals
            .leave_margin_m
            .is_some_and(|m| signals.positions[t][2] - lowest > m)
    };

    let mut labels = Vec::with_capacity(ticks.len());
    let mut state = State::Free;
    // The tick the current grasp or release began.
    let mut anchor = 0;
    for t in 0..ticks.len() {
        let tick = &ticks[t];
        let event = events[t];
        let noisy = signals.leave_margin_m.is_some();
        // Transitions first, then the label of the state at this tick.
        let previous = state;
        state = match state {
            State::Free if event == Some(ApertureEvent::Closing) && object_between_digits(tick) => {
                State::Grasping
            }
            State::Carrying { .. } if event == Some(ApertureEvent::Opening) && held[t] => {
                State::Releasing
            }
            // Under noise a grasp's still moment may be shorter than the velocity fit can
            // resolve: a held object lifting off is the end of the grasp, and rising without
            // it is a failed grasp.
            State::Grasping if noisy && held[t] && lifting_at(t) && risen(t, anchor) => {
                State::Carrying { lowered: false }
            }
            State::Grasping if noisy && !held[t] && displaced(t, anchor, true) => State::Free,
            State::Grasping if !noisy && motion_onset(t) => {
                if held[t] && lifting_at(t) {
                    State::Carrying { lowered: false }
                } else if held[t] || (classes[t] != Motion::Up && object_between_digits(tick)) {
                    // Still holding, or adjusting around the object for another try.
                    State::Grasping
                } else {
                    State::Free
                }
            }
            // Opening before anything was lifted is not a release: a re-grasp while the
            // object stays between the digits, an aborted grasp once it does not.
            State::Grasping if !held[t] && !object_between_digits(tick) => State::Free,
            State::Carrying { .. } if !held[t] => State::Free,
            State::Carrying { lowered } => State::Carrying {
                lowered: lowered || classes[t] == Motion::Down,
            },
            State::Releasing
                if event == Some(ApertureEvent::Closing) && object_between_digits(tick) =>
            {
                State::Grasping
            }
            State::Releasing if noisy && !held[t] && moving[t] && displaced(t, anchor, false) => {
                State::Free
            }
            State::Releasing if !noisy && motion_onset(t) => State::Free,
            other => other,
        };
        if state != previous && matches!(state, State::Grasping | State::Releasing) {
            anchor = t;
        }
        let label = match state {
            State::Free => free_label(t),
            State::Grasping => Phase::Grasping,
            State::Releasing => Phase::Releasing,
            State::Carrying { lowered } => match classes[t] {
                Motion::Up if airborne(tick) || lifting_at(t) => Phase::Lifting,
                Motion::Down => Phase::Placing,
                Motion::Horizontal | Motion::Still if airborne(tick) => {
                    if classes[t] == Motion::Still {
                        Phase::Holding
                    } else {
                        Phase::Transporting
                    }
                }
                // Held but resting on a surface.
                _ if lowered => Phase::Placing,
                _ => Phase::Grasping,
            },
        };
        labels.push(label);
    }
    absorb_reach_tails(
        &mut labels,
        (params.min_pause_s / context.dt_s).round() as usize,
    );
    labels
}

/// A reach ends with the effector slowing to a stop; the still ticks before the digits start
/// closing (or the next reach leg starts) are the end of Reaching, not a pause, unless they last
/// at least `min_ticks`.
fn absorb_reach_tails(labels: &mut [Phase], min_ticks: usize) {
    let mut start = 0;
    while start < labels.len() {
        let end = (start..labels.len())
            .find(|&t| labels[t] != labels[start])
            .unwrap_or(labels.len());
        let short_pause = labels[start] == Phase::Nothing && end - start < min_ticks;
        let after_reach = start > 0 && labels[start - 1] == Phase::Reaching;
        let before_grasp_or_reach =
            end < labels.len() && matches!(labels[end], Phase::Grasping | Phase::Reaching);
        if short_pause && after_reach && before_grasp_or_reach {
            labels[start..end].fill(Phase::Reaching);
        }
        start = end;
    }
}

/// Independent Gaussian noise on what the labeller reads of a trace, drawn afresh at every
/// physics tick: the effector's and the object's positions (each axis) and the aperture.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct TickNoise {
    pub position_sd_m: f64,
    pub aperture_sd_m: f64,
}

/// A copy of `trace` with `noise` added (seeded), for testing the labeller on realistic
/// signals; contacts and support flags are left exact.
pub fn with_tick_noise(trace: &Trace, noise: &TickNoise, seed: u64) -> Trace {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let normal = |sd: f64| Normal::new(0.0, sd.max(0.0)).expect("finite deviation");
    let (position, aperture) = (normal(noise.position_sd_m), normal(noise.aperture_sd_m));
    let mut noisy = trace.clone();
    for tick in &mut noisy.ticks {
        for x in tick
            .effector_position_m
            .iter_mut()
            .chain(tick.object_position_m.iter_mut())
        {
            *x += position.sample(&mut rng);
        }
        tick.aperture_m += aperture.sample(&mut rng);
    }
    noisy
}

/// Fraction of positions where two label sequences agree (1 for two empty sequences).
pub fn agreement(a: &[Phase], b: &[Phase]) -> f64 {
    let n = a.len().min(b.len());
    if n == 0 {
        return 1.0;
    }
    a.iter().zip(b).filter(|(x, y)| x == y).count() as f64 / n as f64
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    use super::motion::{Motion, refine_motion_ends};
    use super::signals::{fitted_velocities, noise_sd, norm};

    /// White noise of deviation s reads as s (within sampling error); a smooth min-jerk move
    /// sampled at 240 Hz, which a second difference would read as microns, reads as almost
    /// nothing; the sum reads as the noise.
    #[test]
    fn noise_is_measured_from_fourth_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let normal = Normal::new(0.0, 2e-3).unwrap();
        let dt = 1.0 / 240.0;
        let smooth: Vec<f64> = (0..2400)
            .map(|i| {
                let tau = (i as f64 * dt / 10.0).min(1.0);
                0.3 * (10.0 * tau.powi(3) - 15.0 * tau.powi(4) + 6.0 * tau.powi(5))
            })
            .collect();
        let noise: Vec<f64> = (0..2400).map(|_| normal.sample(&mut rng)).collect();
        let measured = noise_sd(noise.iter().copied());
        assert!((measured / 2e-3 - 1.0).abs() < 0.06, "{measured}");
        assert!(noise_sd(smooth.iter().copied()) < 1e-8);
        let both = noise_sd(smooth.iter().zip(&noise).map(|(a, b)| a + b));
        assert!((both / 2e-3 - 1.0).abs() < 0.06, "{both}");
    }

    /// Line fits recover a constant velocity exactly, ends included.
    #[test]
    fn line_fits_recover_a_constant_velocity() {
        let dt = 1.0 / 240.0;
        let v = [0.1, -0.05, 0.02];
        let positions: Vec<[f64; 3]> = (0..100)
            .map(|i| v.map(|c| 0.5 + c * i as f64 * dt))
            .collect();
        for fitted in fitted_velocities(&positions, 12, dt) {
            for a in 0..3 {
                assert!((fitted[a] - v[a]).abs() < 1e-9, "{fitted:?}");
            }
        }
    }

    /// A min-jerk move of 0.2 m over 0.6 s from tick 300 (240 Hz), along a diagonal, with 2 mm
    /// of independent noise per axis and tick. The line fits of +-60 ticks that the labeller
    /// uses at this noise find the motion about 34 ticks before it starts and after it ends.
    /// The rest-then-departure fit places both ends about 8 ticks inside the move (a cubic
    /// cannot follow a move this fast over the whole window; on the scenes' slower moves it
    /// labels better than a quartic or quintic, whose extra terms add noise), never more than
    /// 15 ticks off.
    #[test]
    fn motion_boundaries_are_placed_by_the_rest_then_departure_fit() {
        let (start, ticks, half, n) = (300usize, 144usize, 60usize, 760usize);
        let end = start + ticks;
        let min_jerk = |tau: f64| {
            let tau = tau.clamp(0.0, 1.0);
            tau.powi(3) * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        };
        let clean: Vec<[f64; 3]> = (0..n)
            .map(|k| {
                let x = 0.2 * min_jerk((k as f64 - start as f64) / ticks as f64);
                [0.3 + 0.8 * x, -0.1 + 0.6 * x, 0.05]
            })
            .collect();
        let sd = 2e-3 * (12.0f64 / (121.0 * (121.0 * 121.0 - 1.0))).sqrt() * 240.0;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let normal = Normal::new(0.0, 2e-3).unwrap();
        let (mut detected, mut refined) = (Vec::new(), Vec::new());
        for _ in 0..40 {
            let noisy: Vec<[f64; 3]> = clean
                .iter()
                .map(|p| p.map(|x| x + normal.sample(&mut rng)))
                .collect();
            let velocities = fitted_velocities(&noisy, half, 1.0 / 240.0);
            let mut raw: Vec<Motion> = velocities
                .iter()
                .map(|v| {
                    if norm(v) > 4.5 * sd {
                        Motion::Horizontal
                    } else {
                        Motion::Still
                    }
                })
                .collect();
            // The motion run through the middle of the move (noise near the recording's ends
            // is the labeller's concern elsewhere).
            let bounds = |raw: &[Motion]| {
                let mid = (start + end) / 2;
                let first = (0..mid).rev().find(|&k| raw[k] == Motion::Still).unwrap() + 1;
                let last = (mid..n).find(|&k| raw[k] == Motion::Still).unwrap();
                (first as f64 - start as f64, last as f64 - end as f64)
            };
            detected.push(bounds(&raw));
            refine_motion_ends(&mut raw, &noisy, &velocities, half);
            refined.push(bounds(&raw));
        }
        let mean = |v: &[(f64, f64)], i: usize| {
            v.iter()
                .map(|e| if i == 0 { e.0 } else { e.1 })
                .sum::<f64>()
                / v.len() as f64
        };
        let worst = |v: &[(f64, f64)], i: usize| {
            v.iter()
                .map(|e| if i == 0 { e.0 } else { e.1 }.abs())
                .fold(0.0, f64::max)
        };
        for (i, what) in ["start", "end"].iter().enumerate() {
            println!(
                "{what}: line fit {:.1} ticks off on average, refined {:.1} (worst {})",
                mean(&detected, i),
                mean(&refined, i),
                worst(&refined, i)
            );
            assert!(mean(&detected, i).abs() > 20.0);
            assert!(mean(&refined, i).abs() < 10.0, "{what}: {refined:?}");
            assert!(worst(&refined, i) <= 15.0, "{what}: {refined:?}");
        }
    }
}
