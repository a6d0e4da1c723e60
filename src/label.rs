//! The auto-labeller: a pure function from a recorded physical trace to one phase per tick (and
//! so per frame). It never reads the script's intended phase; it sees only what a motion-capture
//! rig and a robot's proprioception would: effector pose and velocity, aperture, contacts and the
//! object's state.
//!
//! # Signals
//! - **motion class** of the effector: still (speed < `still_speed_mps`), up, down or horizontal
//!   (dominant velocity component). Still runs shorter than `min_pause_s` are the slow ends of a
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
//!   lifts the object, Lifting follows; otherwise the grasp failed and the label stays Grasping
//!   while the digits still touch the object, then falls back to Nothing/Reaching.
//! - **Lifting**: held, effector moving up, and the object airborne (or about to leave the
//!   surface within this upward motion).
//! - **Holding**: held, airborne, effector still for at least `min_pause_s`.
//! - **Transporting**: held, airborne, effector moving horizontally.
//! - **Placing**: held, effector moving down, and then resting on the surface until release.
//! - **Releasing**: from an opening onset while a lifted object is held until the effector
//!   starts to move away. Opening on an object that was never lifted aborts the grasp (Grasping
//!   while the digits still touch it); it releases nothing.
//!
//! A slipping object is never Lifting or Transporting while it rests on the table: both need
//! the object airborne (Lifting looks ahead only within one upward motion).

use crate::phase::Phase;
use crate::scene::MIN_PAUSE_S;
use crate::sim::{TickRecord, Trace};

/// Thresholds of the labeller. Defaults suit noise-free simulated proprioception.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LabelParams {
    /// Effector speed (from differenced positions) below which it counts as still. Default
    /// 1e-5 m/s: below what single-precision positions near 1 m resolve at 240 Hz, so any
    /// measurable displacement is motion.
    pub still_speed_mps: f64,
    /// Shortest stillness that is a pause rather than the end of a motion. Default
    /// [`MIN_PAUSE_S`] (0.25 s).
    pub min_pause_s: f64,
    /// Aperture change that marks closing or opening. Default 3 mm: a scene keeps at least 10 mm
    /// between the open digits and the object, while a held object jostles the digits by less.
    pub aperture_event_m: f64,
    /// How long contact must be lost before the object counts as let go. Default 0.02 s.
    pub contact_debounce_s: f64,
}

impl Default for LabelParams {
    fn default() -> Self {
        LabelParams {
            still_speed_mps: 1e-5,
            min_pause_s: MIN_PAUSE_S,
            aperture_event_m: 3e-3,
            contact_debounce_s: 0.02,
        }
    }
}

/// How the effector moves at one instant (shared with [`crate::proprio`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Motion {
    Still,
    Up,
    Down,
    Horizontal,
}

fn dominant_direction(velocity: &[f64; 3]) -> Option<Motion> {
    let horizontal = velocity[0].hypot(velocity[1]);
    let vertical = velocity[2];
    if horizontal == 0.0 && vertical == 0.0 {
        None
    } else if vertical.abs() >= horizontal {
        Some(if vertical > 0.0 {
            Motion::Up
        } else {
            Motion::Down
        })
    } else {
        Some(Motion::Horizontal)
    }
}

/// Effector velocity by finite differences of its recorded position (zero at the first tick).
/// Differencing the pose, rather than trusting a velocity channel, reads exactly zero while the
/// effector rests and works the same on real proprioception.
fn effector_velocities(ticks: &[TickRecord], dt_s: f64) -> Vec<[f64; 3]> {
    let mut previous = ticks
        .first()
        .map(|t| t.effector_position_m)
        .unwrap_or_default();
    ticks
        .iter()
        .map(|tick| {
            let p = tick.effector_position_m;
            let v = [0, 1, 2].map(|i| (p[i] - previous[i]) / dt_s);
            previous = p;
            v
        })
        .collect()
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// Per-tick motion class, with short still runs folded into the surrounding motion.
fn motion_classes(velocities: &[[f64; 3]], params: &LabelParams, dt_s: f64) -> Vec<Motion> {
    let raw: Vec<Motion> = velocities
        .iter()
        .map(|v| {
            if norm(v) < params.still_speed_mps {
                Motion::Still
            } else {
                dominant_direction(v).unwrap_or(Motion::Still)
            }
        })
        .collect();
    let min_ticks = (params.min_pause_s / dt_s).round() as usize;
    let mut classes = raw.clone();
    let mut start = 0;
    while start < raw.len() {
        let end = (start..raw.len())
            .find(|&t| raw[t] != raw[start])
            .unwrap_or(raw.len());
        // A short still run between motions (not at the very start or end of the recording).
        if raw[start] == Motion::Still && end - start < min_ticks && start > 0 && end < raw.len() {
            let mut previous = raw[start - 1];
            for t in start..end {
                let class = dominant_direction(&velocities[t]).unwrap_or(previous);
                classes[t] = class;
                previous = class;
            }
        }
        start = end;
    }
    classes
}

/// Aperture steps smaller than these are noise when walking back to an onset. Open digits rest
/// on their stops, where only single-precision resolution (about 6e-8 m near 1 m) blurs the
/// aperture; digits squeezing an object jitter by microns.
const OPEN_APERTURE_NOISE_M: f64 = 1e-7;
const HELD_APERTURE_NOISE_M: f64 = 1e-5;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum ApertureEvent {
    Closing,
    Opening,
}

/// Closing and opening onsets, alternating, starting with a closing. An event is detected when
/// the aperture moves `threshold_m` past its extreme since the previous event; its onset is found
/// by walking back along the strictly monotone stretch that led there, which stops at the flat
/// (noisy) aperture before the digits started to move.
fn aperture_events(ticks: &[TickRecord], threshold_m: f64) -> Vec<Option<ApertureEvent>> {
    let aperture: Vec<f64> = ticks.iter().map(|t| t.aperture_m).collect();
    let mut events = vec![None; ticks.len()];
    let mut looking_for = ApertureEvent::Closing;
    let mut extreme = aperture.first().copied().unwrap_or_default();
    for (t, &a) in aperture.iter().enumerate() {
        let detected = match looking_for {
            ApertureEvent::Closing => {
                extreme = extreme.max(a);
                a < extreme - threshold_m
            }
            ApertureEvent::Opening => {
                extreme = extreme.min(a);
                a > extreme + threshold_m
            }
        };
        if !detected {
            continue;
        }
        let mut onset = t;
        while onset > 0
            && match looking_for {
                ApertureEvent::Closing => {
                    aperture[onset - 1] > aperture[onset] + OPEN_APERTURE_NOISE_M
                }
                ApertureEvent::Opening => {
                    aperture[onset - 1] < aperture[onset] - HELD_APERTURE_NOISE_M
                }
            }
        {
            onset -= 1;
        }
        events[onset] = Some(looking_for);
        looking_for = match looking_for {
            ApertureEvent::Closing => ApertureEvent::Opening,
            ApertureEvent::Opening => ApertureEvent::Closing,
        };
        extreme = a;
    }
    events
}

/// Both digits touch the object, with release hysteresis.
fn held_signal(ticks: &[TickRecord], debounce_ticks: usize) -> Vec<bool> {
    let mut last_held: Option<usize> = None;
    ticks
        .iter()
        .enumerate()
        .map(|(t, tick)| {
            if tick.digit_touch[0] && tick.digit_touch[1] {
                last_held = Some(t);
            }
            last_held.is_some_and(|last| t - last <= debounce_ticks)
        })
        .collect()
}

fn airborne(tick: &TickRecord) -> bool {
    !(tick.object_on_table || tick.object_on_distractor)
}

fn distance_to_object(tick: &TickRecord) -> f64 {
    let (e, o) = (tick.effector_position_m, tick.object_position_m);
    ((e[0] - o[0]).powi(2) + (e[1] - o[1]).powi(2) + (e[2] - o[2]).powi(2)).sqrt()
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
    let velocities = effector_velocities(ticks, context.dt_s);
    let speeds: Vec<f64> = velocities.iter().map(norm).collect();
    let classes = motion_classes(&velocities, params, context.dt_s);
    let events = aperture_events(ticks, params.aperture_event_m);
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
        let previous = t.saturating_sub(1);
        if distance_to_object(&ticks[t]) <= distance_to_object(&ticks[previous]) {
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
    let motion_onset = |t: usize| {
        t > 0 && speeds[t] >= params.still_speed_mps && speeds[t - 1] < params.still_speed_mps
    };

    let mut labels = Vec::with_capacity(ticks.len());
    let mut state = State::Free;
    for t in 0..ticks.len() {
        let tick = &ticks[t];
        let event = events[t];
        // Transitions first, then the label of the state at this tick.
        state = match state {
            State::Free if event == Some(ApertureEvent::Closing) && object_between_digits(tick) => {
                State::Grasping
            }
            State::Carrying { .. } if event == Some(ApertureEvent::Opening) && held[t] => {
                State::Releasing
            }
            State::Grasping if motion_onset(t) => {
                if held[t] && lifting_at(t) {
                    State::Carrying { lowered: false }
                } else if held[t] {
                    State::Grasping
                } else {
                    State::Free
                }
            }
            // Opening before anything was lifted aborts the grasp; it is not a release.
            State::Grasping if event == Some(ApertureEvent::Opening) && !held[t] => State::Free,
            State::Carrying { .. } if !held[t] => State::Free,
            State::Carrying { lowered } => State::Carrying {
                lowered: lowered || classes[t] == Motion::Down,
            },
            State::Releasing
                if event == Some(ApertureEvent::Closing) && object_between_digits(tick) =>
            {
                State::Grasping
            }
            State::Releasing if motion_onset(t) => State::Free,
            other => other,
        };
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

/// Fraction of positions where two label sequences agree (1 for two empty sequences).
pub fn agreement(a: &[Phase], b: &[Phase]) -> f64 {
    let n = a.len().min(b.len());
    if n == 0 {
        return 1.0;
    }
    a.iter().zip(b).filter(|(x, y)| x == y).count() as f64 / n as f64
}
