//! Motion classes of the effector per tick: the dominant direction of its velocity, still runs
//! folded into motions, and each motion's ends placed again by the rest-then-departure fit.

use super::LabelParams;
use super::signals::{Signals, norm};

/// How the effector moves at one instant (shared with [`crate::label::proprio`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Motion {
    Still,
    Up,
    Down,
    Horizontal,
}

pub(crate) fn dominant_direction(velocity: &[f64; 3]) -> Option<Motion> {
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

/// Per-tick motion class, with short still runs folded into the surrounding motion, and
/// whether the effector moves at all (on noisy signals, a short motion between two
/// stillnesses is a noise excursion and counts as still in both).
pub(crate) fn motion_classes(
    signals: &Signals,
    params: &LabelParams,
    dt_s: f64,
) -> (Vec<Motion>, Vec<bool>) {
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
