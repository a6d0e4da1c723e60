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

pub mod proprio;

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

/// How the effector moves at one instant (shared with [`crate::label::proprio`]).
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
/// Differencing the pose, rather than trusting a velocity channel, reads exactly zero while a
/// scripted effector rests and works the same on real proprioception.
fn effector_velocities(positions: &[[f64; 3]], dt_s: f64) -> Vec<[f64; 3]> {
    let mut previous = positions.first().copied().unwrap_or_default();
    positions
        .iter()
        .map(|&p| {
            let v = [0, 1, 2].map(|i| (p[i] - previous[i]) / dt_s);
            previous = p;
            v
        })
        .collect()
}

/// Noise (deviation per sample) of a signal from its median absolute fourth difference: for
/// white noise of deviation s that median is 0.6745 sqrt(70) s, while smooth motion sampled at
/// the physics rate adds almost nothing (a second difference would read a hand's steady
/// acceleration as microns of noise).
fn noise_sd(values: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = values.collect();
    let mut d4: Vec<f64> = v
        .windows(5)
        .map(|w| (w[0] - 4.0 * w[1] + 6.0 * w[2] - 4.0 * w[3] + w[4]).abs())
        .collect();
    if d4.is_empty() {
        return 0.0;
    }
    let mid = d4.len() / 2;
    let (_, median, _) = d4.select_nth_unstable_by(mid, f64::total_cmp);
    *median / (0.6745 * 70f64.sqrt())
}

/// Position noise at or below this is the simulator's own rounding: the labeller then reads
/// the exact positions (finite differences, exact stillness).
const NOISE_FREE_POSITION_M: f64 = 1e-6;
/// Aperture noise at or below this is digits jostling on a held object (microns): the labeller
/// then reads the exact aperture.
const NOISE_FREE_APERTURE_M: f64 = 2e-5;

/// Slopes of least-squares lines through positions `half` ticks either side of each tick
/// (fewer at the ends), m/s. A running sum keeps it linear in the trace length.
fn fitted_velocities(positions: &[[f64; 3]], half: usize, dt_s: f64) -> Vec<[f64; 3]> {
    let n = positions.len();
    (0..n)
        .map(|i| {
            let (lo, hi) = (i.saturating_sub(half), (i + half).min(n - 1));
            let m = (hi - lo + 1) as f64;
            if hi == lo {
                return [0.0; 3];
            }
            let mean_k = (lo + hi) as f64 / 2.0;
            let skk: f64 = (lo..=hi).map(|k| (k as f64 - mean_k).powi(2)).sum();
            [0, 1, 2].map(|a| {
                let mean_x = (lo..=hi).map(|k| positions[k][a]).sum::<f64>() / m;
                (lo..=hi)
                    .map(|k| (k as f64 - mean_k) * (positions[k][a] - mean_x))
                    .sum::<f64>()
                    / skk
                    / dt_s
            })
        })
        .collect()
}

/// Mean of `values` over `half` ticks either side (fewer at the ends).
fn moving_average(values: &[f64], half: usize) -> Vec<f64> {
    let n = values.len();
    let mut prefix = vec![0.0; n + 1];
    for (i, v) in values.iter().enumerate() {
        prefix[i + 1] = prefix[i] + v;
    }
    (0..n)
        .map(|i| {
            let (lo, hi) = (i.saturating_sub(half), (i + half + 1).min(n));
            (prefix[hi] - prefix[lo]) / (hi - lo) as f64
        })
        .collect()
}

/// What the labeller reads of a trace, conditioned for the noise it measures in it:
/// short line fits for stillness and finite differences for a motion's ends on noise-free
/// signals (a hand's tremor included); on noisy ones, velocities from fits sized to the noise,
/// a smoothed aperture, and thresholds that scale with the measured noise.
struct Signals {
    /// Velocities that decide stillness and direction.
    velocities: Vec<[f64; 3]>,
    /// Noise-free signals only: finite-difference velocities, which place a motion's start
    /// and end.
    differenced: Option<Vec<[f64; 3]>>,
    aperture: Vec<f64>,
    /// Speed below which the effector is still, per tick.
    still_speed_mps: Vec<f64>,
    /// Aperture changes smaller than these are noise when walking back to an onset (open,
    /// resting on the stops; closed on an object).
    open_aperture_noise_m: f64,
    held_aperture_noise_m: f64,
    /// Shortest motion between two stillnesses that is motion, not a noise excursion.
    min_motion_ticks: usize,
    /// A motion detected above `still_speed_mps` extends either way while the speed stays
    /// above this, per tick (hysteresis).
    extend_speed_mps: Vec<f64>,
    /// Noisy aperture only: an event's onset is the last tick within this of the extreme.
    onset_band_m: Option<f64>,
    /// Effector positions (smoothed over the aperture's window on noisy signals) and, on noisy
    /// signals only, the displacement beyond which the effector has left a grasp or release
    /// position: under noise a motion onset cannot be timed to a tick, so leaving is read from
    /// positions.
    positions: Vec<[f64; 3]>,
    leave_margin_m: Option<f64>,
    /// Noisy signals only: the positions as recorded, which place a motion's start and end.
    raw_positions: Option<Vec<[f64; 3]>>,
}

impl Signals {
    fn of(ticks: &[TickRecord], params: &LabelParams, dt_s: f64) -> Signals {
        let positions: Vec<[f64; 3]> = ticks.iter().map(|t| t.effector_position_m).collect();
        let position_noise = (0..3)
            .map(|a| noise_sd(positions.iter().map(move |p| p[a])))
            .fold(0.0, f64::max);
        let raw_aperture: Vec<f64> = ticks.iter().map(|t| t.aperture_m).collect();
        let aperture_noise = noise_sd(raw_aperture.iter().copied());
        let short_half = (params.aperture_half_window_s / dt_s).round().max(1.0) as usize;
        let longest_half = (params.smoothing_half_window_s / dt_s).round().max(1.0) as usize;
        // Deviation of an m-point fit's slope: s sqrt(12 / (m (m^2 - 1))) / dt. The fit is as
        // short as lets the still threshold reach `resolved_speed_mps`, within the bounds.
        let points_slope_sd = |m: usize| {
            let m = m as f64;
            position_noise * (12.0 / (m * (m * m - 1.0))).sqrt() / dt_s
        };
        let slope_sd = |half: usize| points_slope_sd(2 * half + 1);
        let half = (short_half..longest_half)
            .find(|&h| params.noise_factor * slope_sd(h) <= params.resolved_speed_mps)
            .unwrap_or(longest_half);
        let (velocities, differenced, still_speed_mps, min_motion_ticks, extend_speed_mps) =
            if position_noise <= NOISE_FREE_POSITION_M {
                // Fitted velocities decide stillness; finite differences, exact on these
                // signals, place a motion's start and end down to what the effector shows
                // while still.
                let fitted = fitted_velocities(&positions, short_half, dt_s);
                let raw = effector_velocities(&positions, dt_s);
                let mut still_speeds: Vec<f64> = fitted
                    .iter()
                    .zip(&raw)
                    .filter(|(f, _)| norm(f) < params.still_speed_mps)
                    .map(|(_, r)| norm(r))
                    .collect();
                let jitter = median(&mut still_speeds);
                let n = fitted.len();
                (
                    fitted,
                    Some(raw),
                    vec![params.still_speed_mps; n],
                    0,
                    vec![params.extend_speed_mps.max(params.extend_factor * jitter); n],
                )
            } else {
                // Near the ends of the recording a fit has fewer points and a noisier slope.
                let n = positions.len();
                let slope_sds: Vec<f64> = (0..n)
                    .map(|i| points_slope_sd((i + half).min(n - 1) - i.saturating_sub(half) + 1))
                    .collect();
                (
                    fitted_velocities(&positions, half, dt_s),
                    None,
                    slope_sds
                        .iter()
                        .map(|sd| params.still_speed_mps.max(params.noise_factor * sd))
                        .collect(),
                    half,
                    slope_sds
                        .iter()
                        .map(|sd| params.extend_speed_mps.max(params.extend_factor * sd))
                        .collect(),
                )
            };
        let (aperture, open_noise, held_noise, onset_band_m) = if aperture_noise
            <= NOISE_FREE_APERTURE_M
        {
            (
                raw_aperture,
                OPEN_APERTURE_NOISE_M,
                HELD_APERTURE_NOISE_M,
                None,
            )
        } else {
            // Successive averages share all but two samples: their difference has deviation
            // sqrt(2) s / (2 half + 1).
            let step_sd = 2f64.sqrt() * aperture_noise / (2 * short_half + 1) as f64;
            let tolerance = params.noise_factor * step_sd;
            (
                moving_average(&raw_aperture, short_half),
                OPEN_APERTURE_NOISE_M.max(tolerance),
                HELD_APERTURE_NOISE_M.max(tolerance),
                Some(params.noise_factor * aperture_noise / ((2 * short_half + 1) as f64).sqrt()),
            )
        };
        let raw_positions = (position_noise > NOISE_FREE_POSITION_M).then(|| positions.clone());
        let (positions, leave_margin_m) = if position_noise <= NOISE_FREE_POSITION_M {
            (positions, None)
        } else {
            let axis = |a: usize| {
                let x: Vec<f64> = positions.iter().map(|p| p[a]).collect();
                moving_average(&x, short_half)
            };
            let (x, y, z) = (axis(0), axis(1), axis(2));
            // Two smoothed positions differ by noise of sqrt(2) s / sqrt(2 half + 1) per axis.
            let sd = 2f64.sqrt() * position_noise / ((2 * short_half + 1) as f64).sqrt();
            (
                (0..positions.len()).map(|i| [x[i], y[i], z[i]]).collect(),
                Some(params.min_leave_m.max(params.noise_factor * sd)),
            )
        };
        Signals {
            differenced,
            velocities,
            positions,
            leave_margin_m,
            raw_positions,
            aperture,
            still_speed_mps,
            open_aperture_noise_m: open_noise,
            held_aperture_noise_m: held_noise,
            min_motion_ticks,
            extend_speed_mps,
            onset_band_m,
        }
    }
}

/// Median of `values` (0 for none); reorders them.
fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mid = values.len() / 2;
    *values.select_nth_unstable_by(mid, f64::total_cmp).1
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// Per-tick motion class, with short still runs folded into the surrounding motion, and
/// whether the effector moves at all (on noisy signals, a short motion between two
/// stillnesses is a noise excursion and counts as still in both).
fn motion_classes(signals: &Signals, params: &LabelParams, dt_s: f64) -> (Vec<Motion>, Vec<bool>) {
    let velocities = &signals.velocities;
    let class = |v: &[f64; 3]| dominant_direction(v).unwrap_or(Motion::Still);
    let mut raw: Vec<Motion> = velocities
        .iter()
        .zip(&signals.still_speed_mps)
        .map(|(v, &still)| {
            if norm(v) < still {
                Motion::Still
            } else {
                class(v)
            }
        })
        .collect();
    if let Some(differenced) = &signals.differenced {
        // Noise-free: a motion is a run of ticks whose differenced speed stays above the
        // hysteresis threshold and that the fitted speed finds moving somewhere (a fit smears
        // a fast start over its window; finite differences place it to the tick).
        let above: Vec<bool> = differenced
            .iter()
            .zip(&signals.extend_speed_mps)
            .map(|(v, &extend)| norm(v) >= extend)
            .collect();
        let mut start = 0;
        while start < raw.len() {
            let end = (start..raw.len())
                .find(|&t| above[t] != above[start])
                .unwrap_or(raw.len());
            let motion = above[start] && raw[start..end].iter().any(|&c| c != Motion::Still);
            for t in start..end {
                raw[t] = if motion {
                    dominant_direction(&velocities[t]).unwrap_or_else(|| class(&differenced[t]))
                } else {
                    Motion::Still
                };
            }
            start = end;
        }
    } else {
        let moving: Vec<bool> = raw.iter().map(|&c| c != Motion::Still).collect();
        let mut start = 0;
        while start < moving.len() {
            let end = (start..moving.len())
                .find(|&t| moving[t] != moving[start])
                .unwrap_or(moving.len());
            if moving[start]
                && end - start < signals.min_motion_ticks
                && start > 0
                && end < moving.len()
            {
                raw[start..end].fill(Motion::Still);
            }
            start = end;
        }
        // Hysteresis: a motion's slow start and end, above the lower threshold, are motion.
        let speed = |t: usize| norm(&velocities[t]);
        let moving: Vec<bool> = raw.iter().map(|&c| c != Motion::Still).collect();
        for t in 1..raw.len() {
            if moving[t] && !moving[t - 1] {
                let mut s = t;
                while s > 0
                    && raw[s - 1] == Motion::Still
                    && speed(s - 1) >= signals.extend_speed_mps[s - 1]
                {
                    s -= 1;
                    raw[s] = class(&velocities[s]);
                }
            }
        }
        for t in (0..raw.len().saturating_sub(1)).rev() {
            if moving[t] && !moving[t + 1] {
                let mut s = t;
                while s + 1 < raw.len()
                    && raw[s + 1] == Motion::Still
                    && speed(s + 1) >= signals.extend_speed_mps[s + 1]
                {
                    s += 1;
                    raw[s] = class(&velocities[s]);
                }
            }
        }
        if let Some(raw_positions) = &signals.raw_positions {
            refine_motion_ends(
                &mut raw,
                raw_positions,
                velocities,
                signals.min_motion_ticks,
            );
        }
    }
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
    let moving = raw.iter().map(|&c| c != Motion::Still).collect();
    (classes, moving)
}

/// Noisy signals: moves each motion's start and end to where the raw positions say it is. A
/// fit of `half` ticks either side finds a motion up to `half` ticks before it starts (and
/// after it ends), so each boundary is placed again by least squares over one window around
/// it: from the still side (back to `half` ticks before the detected start, or the previous
/// motion's end) to `2 half` ticks into the detected motion, where it is surely under way.
/// Each candidate boundary splits the window into the effector at rest and a smooth departure
/// from rest, c + a2 u^2 + a3 u^3 per axis (u ticks from the boundary: no velocity step, as
/// in any smooth human or planned move); the candidate with the least residual wins. Ends are
/// the mirror image.
pub(crate) fn refine_motion_ends(
    raw: &mut [Motion],
    positions: &[[f64; 3]],
    velocities: &[[f64; 3]],
    half: usize,
) {
    let n = raw.len();
    if half < 4 {
        return;
    }
    let moving: Vec<bool> = raw.iter().map(|&c| c != Motion::Still).collect();
    let mut runs = Vec::new();
    let mut start = 0;
    while start < n {
        let end = (start..n)
            .find(|&t| moving[t] != moving[start])
            .unwrap_or(n);
        if moving[start] {
            runs.push((start, end));
        }
        start = end;
    }
    let mut refined = runs.clone();
    let (least_still, least_moving) = (half / 4, half / 2);
    for (i, &(s, e)) in runs.iter().enumerate() {
        let previous_end = if i == 0 { 0 } else { refined[i - 1].1 };
        // A run shorter than a fit's half span is a noise excursion, not a motion to place.
        if e - s < half {
            continue;
        }
        let next_start = runs.get(i + 1).map_or(n, |r| r.0);
        let middle = (s + e) / 2;
        if s > 0 {
            let window = s.saturating_sub(half).max(previous_end)..(s + 2 * half).min(middle);
            let candidates = window.start + least_still..window.end.saturating_sub(least_moving);
            if !candidates.is_empty() {
                refined[i].0 = best_boundary(positions, window, candidates, false);
            }
        }
        if e < n {
            let window = (e.saturating_sub(2 * half)).max(middle)..(e + half).min(next_start);
            let candidates = window.start + least_moving..window.end.saturating_sub(least_still);
            if !candidates.is_empty() {
                refined[i].1 = best_boundary(positions, window, candidates, true);
            }
        }
    }
    let mut still = vec![true; n];
    for &(s, e) in &refined {
        still[s..e].fill(false);
    }
    let mut previous = Motion::Horizontal;
    for t in 0..n {
        if still[t] {
            raw[t] = Motion::Still;
        } else if raw[t] == Motion::Still {
            raw[t] = dominant_direction(&velocities[t]).unwrap_or(previous);
        }
        if raw[t] != Motion::Still {
            previous = raw[t];
        }
    }
}

/// The boundary among `candidates` whose rest-then-departure fit over `window` (see
/// [`refine_motion_ends`]) leaves the least squared residual: a start, or with `reversed` an
/// end (motion before the boundary, rest from it on).
pub(crate) fn best_boundary(
    positions: &[[f64; 3]],
    window: std::ops::Range<usize>,
    candidates: std::ops::Range<usize>,
    reversed: bool,
) -> usize {
    use nalgebra::{Matrix3, Vector3};
    let scale = window.len() as f64;
    let origin = positions[window.start];
    let mut best = (f64::INFINITY, candidates.start);
    for b in candidates {
        let mut gram = Matrix3::<f64>::zeros();
        let mut rhs = [Vector3::<f64>::zeros(); 3];
        let mut squares = [0.0; 3];
        for k in window.clone() {
            // Distance into the moving side, 0 on the still side.
            let d = if reversed {
                b as f64 - k as f64
            } else {
                k as f64 - b as f64
            };
            let u = (d / scale).max(0.0);
            let basis = Vector3::new(1.0, u * u, u * u * u);
            gram += basis * basis.transpose();
            for a in 0..3 {
                let y = positions[k][a] - origin[a];
                rhs[a] += basis * y;
                squares[a] += y * y;
            }
        }
        let Some(cholesky) = gram.cholesky() else {
            continue;
        };
        let residual: f64 = (0..3)
            .map(|a| squares[a] - rhs[a].dot(&cholesky.solve(&rhs[a])))
            .sum();
        if residual < best.0 {
            best = (residual, b);
        }
    }
    best.1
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
fn aperture_events(signals: &Signals, threshold_m: f64) -> Vec<Option<ApertureEvent>> {
    let aperture = &signals.aperture;
    let mut events = vec![None; aperture.len()];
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
        if let Some(band) = signals.onset_band_m {
            // Noisy: the last tick still within the noise band of the extreme.
            while onset > 0
                && match looking_for {
                    ApertureEvent::Closing => aperture[onset] < extreme - band,
                    ApertureEvent::Opening => aperture[onset] > extreme + band,
                }
            {
                onset -= 1;
            }
        }
        while signals.onset_band_m.is_none()
            && onset > 0
            && match looking_for {
                ApertureEvent::Closing => {
                    aperture[onset - 1] > aperture[onset] + signals.open_aperture_noise_m
                }
                ApertureEvent::Opening => {
                    aperture[onset - 1] < aperture[onset] - signals.held_aperture_noise_m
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

    use super::{Motion, fitted_velocities, noise_sd, norm, refine_motion_ends};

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
