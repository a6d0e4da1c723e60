//! Labels from proprioception alone: TCP position and gripper width over time, as RH20T's
//! `transformed/tcp.npy` and `gripper.npy` hold them (about 10 Hz, millimetre jitter, a
//! quantised width), for the many demonstrations nobody labelled by hand. Unlike
//! [`crate::label`], it never sees contacts or the object, and it does not rely on
//! bit-identical poses: speeds come from local least-squares fits whose noise level is
//! estimated from the signal itself.
//!
//! # Signals
//! - **speed and direction** of the TCP: the slope of a line fitted to positions within
//!   ±`fit_window_s / 2`; **still** below `max(min_speed_mps, noise_factor * fitted-slope
//!   noise)`, the noise taken from the median absolute second difference of the positions.
//!   A line fit blurs each motion's start and end by up to half a window, so each one is
//!   placed again on the raw positions by the labeller's own rest-then-departure fit
//!   ([`crate::label`]'s `refine_motion_ends`), the same code on both labellers.
//! - **gripper state**: open above `open - margin`, where `open` is a high quantile of the
//!   width; **closing** is the fall from open to a stall, its onset placed by the same
//!   rest-then-departure fit on the widths (a smooth close stays inside the jittered, quantised
//!   width's band for its first 0.1-0.2 s); **opening** the rise back.
//!
//! # Phases (one demonstration: reach, grasp, carry, release)
//! - before the closing onset: Reaching while moving (and through short pauses), Nothing during
//!   pauses, each pause's ends found on positions (where the TCP comes within noise of the
//!   pause's middle, and where it leaves); a stillness shorter than `min_pause_s` between the
//!   reach and the grasp is the reach coming to rest, as the full-state labeller has it;
//! - Grasping from the closing onset until the TCP moves again after the width stalls;
//! - while held (up to the opening onset): Lifting moving up, Transporting moving
//!   horizontally, Placing moving down and resting after the last descent, Holding still for at
//!   least `min_pause_s` in the air;
//! - Releasing from the opening onset until the TCP moves away; Nothing after.

use crate::label::Motion;
use crate::scene::MIN_PAUSE_S;
use crate::vocab::phase::Phase;

/// One proprioceptive sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProprioSample {
    pub time_s: f64,
    /// TCP position in a frame whose z axis points up (the robot base or the table marker).
    pub tcp_m: [f64; 3],
    pub gripper_width_m: f64,
}

/// Thresholds of the proprioception labeller.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProprioParams {
    /// Span of the local line fits that give velocity. Default 1.5 s (at 10 Hz and 3 mm of
    /// jitter, shorter fits cannot tell a slow approach from a pause).
    pub fit_window_s: f64,
    /// Speed below which the TCP is still, whatever the noise. Default 5 mm/s.
    pub min_speed_mps: f64,
    /// Multiple of the estimated per-axis slope noise below which the speed counts as still.
    /// Default 3.5 (pure noise exceeds it on 2-3 % of samples, isolated ones).
    pub noise_factor: f64,
    /// Width below `open` that counts as closed: `max(min_margin_m, margin_fraction * (open -
    /// closed))`. Defaults 3 mm and 0.3.
    pub min_margin_m: f64,
    pub margin_fraction: f64,
    /// Shortest stillness that is a pause rather than the end of a motion. Default
    /// [`MIN_PAUSE_S`].
    pub min_pause_s: f64,
    /// Displacement from a grasp or release position that ends that phase:
    /// `max(min_displacement_m, noise_factor * position noise)`. Default 2 mm.
    pub min_displacement_m: f64,
}

impl Default for ProprioParams {
    fn default() -> Self {
        ProprioParams {
            fit_window_s: 1.5,
            min_speed_mps: 0.005,
            noise_factor: 3.5,
            min_margin_m: 3e-3,
            margin_fraction: 0.3,
            min_pause_s: MIN_PAUSE_S,
            min_displacement_m: 2e-3,
        }
    }
}

/// Slopes of least-squares lines through the samples within ±half of each sample.
fn fitted_velocities(samples: &[ProprioSample], half_s: f64) -> Vec<[f64; 3]> {
    let n = samples.len();
    let (mut lo, mut hi) = (0, 0);
    (0..n)
        .map(|i| {
            let t = samples[i].time_s;
            while samples[lo].time_s < t - half_s {
                lo += 1;
            }
            while hi + 1 < n && samples[hi + 1].time_s <= t + half_s {
                hi += 1;
            }
            let window = &samples[lo..=hi];
            let m = window.len() as f64;
            let mean_t = window.iter().map(|s| s.time_s).sum::<f64>() / m;
            let stt: f64 = window.iter().map(|s| (s.time_s - mean_t).powi(2)).sum();
            if stt <= 0.0 {
                return [0.0; 3];
            }
            [0, 1, 2].map(|a| {
                let mean_x = window.iter().map(|s| s.tcp_m[a]).sum::<f64>() / m;
                window
                    .iter()
                    .map(|s| (s.time_s - mean_t) * (s.tcp_m[a] - mean_x))
                    .sum::<f64>()
                    / stt
            })
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Position noise (m, per axis) from the median absolute second difference: for white noise of
/// deviation s it is 0.6745 * sqrt(6) * s; smooth motion adds little.
fn position_noise_m(samples: &[ProprioSample]) -> f64 {
    let d2: Vec<f64> = samples
        .windows(3)
        .flat_map(|w| {
            (0..3).map(move |a| (w[0].tcp_m[a] - 2.0 * w[1].tcp_m[a] + w[2].tcp_m[a]).abs())
        })
        .collect();
    median(d2) / (0.6745 * 6f64.sqrt())
}

/// Mean spacing (s) of time-sorted samples; 0 for fewer than two.
fn sample_spacing_s(samples: &[ProprioSample]) -> f64 {
    match samples {
        [first, .., last] => (last.time_s - first.time_s) / (samples.len() - 1) as f64,
        _ => 0.0,
    }
}

/// The still threshold (m/s) for these samples and parameters.
pub fn still_speed_mps(samples: &[ProprioSample], params: &ProprioParams) -> f64 {
    let n = samples.len();
    if n < 3 {
        return params.min_speed_mps;
    }
    let dt = sample_spacing_s(samples);
    let half = params.fit_window_s / 2.0;
    let m = ((2.0 * half / dt).floor() + 1.0).max(2.0);
    // Slope deviation of an m-point fit with spacing dt: s * sqrt(12 / (m (m^2 - 1))) / dt.
    let slope_noise = position_noise_m(samples) * (12.0 / (m * (m * m - 1.0))).sqrt() / dt;
    params.min_speed_mps.max(params.noise_factor * slope_noise)
}

/// The mean position of samples k-1..=k+1 (clipped at the ends).
fn mean_position(samples: &[ProprioSample], k: usize) -> [f64; 3] {
    let part = &samples[k.saturating_sub(1)..(k + 2).min(samples.len())];
    let m = part.len() as f64;
    [0, 1, 2].map(|a| part.iter().map(|s| s.tcp_m[a]).sum::<f64>() / m)
}

/// Per-axis median position of a stretch.
fn median_position(stretch: &[ProprioSample]) -> [f64; 3] {
    [0, 1, 2].map(|a| median(stretch.iter().map(|s| s.tcp_m[a]).collect()))
}

fn distance_m(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Displacement (m) beyond which the TCP has moved rather than jittered.
fn displacement_m(samples: &[ProprioSample], params: &ProprioParams) -> f64 {
    params
        .min_displacement_m
        .max(params.noise_factor * position_noise_m(samples))
}

fn motions(samples: &[ProprioSample], params: &ProprioParams) -> Vec<Motion> {
    let displacement = displacement_m(samples, params);
    let velocities = fitted_velocities(samples, params.fit_window_s / 2.0);
    let still = still_speed_mps(samples, params);
    let mut out: Vec<Motion> = velocities
        .iter()
        .map(|v| {
            let horizontal = v[0].hypot(v[1]);
            if (horizontal * horizontal + v[2] * v[2]).sqrt() < still {
                Motion::Still
            } else if v[2].abs() >= horizontal {
                if v[2] > 0.0 { Motion::Up } else { Motion::Down }
            } else {
                Motion::Horizontal
            }
        })
        .collect();
    if samples.len() >= 2 {
        let half = (params.fit_window_s / 2.0 / sample_spacing_s(samples)).round() as usize;
        let positions: Vec<[f64; 3]> = samples.iter().map(|s| s.tcp_m).collect();
        crate::label::refine_motion_ends(&mut out, &positions, &velocities, half);
    }
    // A still run is a pause only where the TCP stays within noise of the run's median
    // position; samples drifting away from it are the slow ends of the neighbouring motions,
    // and a stationary core shorter than a pause is no pause at all.
    let mut i = 0;
    while i < out.len() {
        if out[i] != Motion::Still {
            i += 1;
            continue;
        }
        let start = i;
        while i < out.len() && out[i] == Motion::Still {
            i += 1;
        }
        let (before, after) = (start.checked_sub(1).map(|k| out[k]), out.get(i).copied());
        let Some(fill) = before.or(after) else {
            continue;
        };
        let center = median_position(&samples[start..i]);
        let near: Vec<bool> = (start..i)
            .map(|k| distance_m(&mean_position(samples, k), &center) <= displacement)
            .collect();
        let core_start = near.iter().position(|&n| n).map(|p| start + p);
        let core_end = near.iter().rposition(|&n| n).map(|p| start + p + 1);
        let (core_start, core_end) = match (core_start, core_end) {
            (Some(a), Some(b))
                if samples[b - 1].time_s - samples[a].time_s >= params.min_pause_s =>
            {
                (a, b)
            }
            // No pause: split the run between the neighbours at its middle.
            _ => {
                let mid = start + (i - start) / 2;
                (mid, mid)
            }
        };
        for (k, slot) in out.iter_mut().enumerate().take(i).skip(start) {
            if k < core_start {
                *slot = before.unwrap_or(fill);
            } else if k >= core_end {
                *slot = after.unwrap_or(fill);
            }
        }
    }
    out
}

/// The gripper's closing onset, stall, opening onset and reopened index, if it closed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct GripperEvents {
    closing: usize,
    stalled: usize,
    opening: usize,
    reopened: usize,
}

fn gripper_events(samples: &[ProprioSample], params: &ProprioParams) -> Option<GripperEvents> {
    let widths: Vec<f64> = samples.iter().map(|s| s.gripper_width_m).collect();
    let mut sorted = widths.clone();
    sorted.sort_by(f64::total_cmp);
    let open = sorted[(sorted.len() * 9) / 10];
    // The held width: the median of the lower quarter (a long stall on the object).
    let closed = sorted[sorted.len() / 8];
    let margin = params
        .min_margin_m
        .max(params.margin_fraction * (open - closed));
    let threshold = open - margin;
    let is_closed: Vec<bool> = widths.iter().map(|&w| w < threshold).collect();
    // The longest closed run is the grasp.
    let (mut best, mut i) = (None::<(usize, usize)>, 0);
    while i < is_closed.len() {
        if !is_closed[i] {
            i += 1;
            continue;
        }
        let start = i;
        while i < is_closed.len() && is_closed[i] {
            i += 1;
        }
        if best.is_none_or(|(s, e)| i - start > e - s) {
            best = Some((start, i));
        }
    }
    let (first_closed, end) = best?;
    // The closing onset: the last sample before the crossing still on the open plateau
    // (within three median absolute deviations of the open width, at least 1.5 mm).
    let tolerance = 0.25 * margin;
    let plateau: Vec<f64> = widths
        .iter()
        .filter(|&&w| w >= threshold)
        .map(|w| (w - open).abs())
        .collect();
    let open_tolerance = (3.0 * median(plateau)).max(1.5e-3).min(tolerance);
    let closing = (0..first_closed)
        .rev()
        .find(|&k| widths[k] >= open - open_tolerance)
        .map_or(0, |k| k + 1)
        .min(first_closed);
    // A smooth close moves the quantised, jittered width by under a millimetre at first, so it
    // leaves the plateau's band a sample or more after it starts: the onset is placed again by
    // the labeller's rest-then-departure fit on the widths, at or before the band's estimate.
    let fit_window = closing.saturating_sub(6)..(first_closed + 3).min(end);
    let candidates = fit_window.start + 2..closing + 1;
    let closing = if candidates.is_empty() || fit_window.end < closing + 3 {
        closing
    } else {
        let points: Vec<[f64; 3]> = widths.iter().map(|&w| [w, 0.0, 0.0]).collect();
        crate::label::best_boundary(&points, fit_window, candidates, false)
    };
    // The stall: the first closed sample within tolerance of the run's median width.
    let held = median(widths[first_closed..end].to_vec());
    let stalled = (first_closed..end)
        .find(|&k| (widths[k] - held).abs() <= tolerance)
        .unwrap_or(first_closed);
    // The opening onset: the last sample of the run within tolerance of the held width.
    let mut opening = (stalled..end)
        .rev()
        .find(|&k| (widths[k] - held).abs() <= tolerance)
        .unwrap_or(end - 1);
    opening = opening.min(end - 1);
    let reopened = end.min(samples.len() - 1);
    Some(GripperEvents {
        closing,
        stalled,
        opening,
        reopened,
    })
}

/// Distance (m) of the 3-sample mean position around each index from the mean position of the
/// still stretch `anchor` (non-empty).
fn distance_from(
    samples: &[ProprioSample],
    anchor: std::ops::Range<usize>,
) -> impl Fn(usize) -> f64 + '_ {
    let mean = |r: std::ops::Range<usize>| {
        let n = r.len() as f64;
        [0, 1, 2].map(|a| samples[r.clone()].iter().map(|s| s.tcp_m[a]).sum::<f64>() / n)
    };
    let at = mean(anchor);
    move |k: usize| {
        let p = mean(k.saturating_sub(1)..(k + 2).min(samples.len()));
        distance_m(&p, &at)
    }
}

/// Where the TCP starts to move away from a still stretch `anchor`, at or after `from`: the
/// departure is confirmed where the 3-sample mean position lies farther than `threshold_m`
/// from the anchor's mean, and dated after the last sample before it within `low_m`
/// (hysteresis). Located on positions rather than on fitted speeds, so the window of the fits
/// does not blur it.
fn moved_from(
    samples: &[ProprioSample],
    anchor: std::ops::Range<usize>,
    from: usize,
    threshold_m: f64,
    low_m: f64,
) -> Option<usize> {
    if anchor.is_empty() {
        return None;
    }
    let distance = distance_from(samples, anchor);
    // Confirmed with the high threshold, dated with a low one (hysteresis): the departure
    // starts after the last sample, going back, that is still within noise of the anchor.
    let confirmed = (from..samples.len()).find(|&k| distance(k) > threshold_m)?;
    let start = (from..confirmed)
        .rev()
        .find(|&k| distance(k) <= low_m)
        .map_or(from, |k| k + 1);
    Some(start)
}

/// The mirror of [`moved_from`]: where the TCP arrived at the still stretch `anchor`, going
/// back in time from its start (not before `until`): the last sample farther than
/// `threshold_m` confirms the approach, and the arrival is the first sample after it within
/// `low_m`.
fn arrived_at(
    samples: &[ProprioSample],
    anchor: std::ops::Range<usize>,
    until: usize,
    threshold_m: f64,
    low_m: f64,
) -> Option<usize> {
    if anchor.is_empty() {
        return None;
    }
    let stay = anchor.start;
    let distance = distance_from(samples, anchor);
    let confirmed = (until..stay).rev().find(|&k| distance(k) > threshold_m)?;
    Some(
        (confirmed + 1..stay)
            .find(|&k| distance(k) <= low_m)
            .unwrap_or(stay),
    )
}

/// One phase per sample (samples sorted by time). Without a grasp in the data every sample is
/// Reaching while moving or Nothing while still.
pub fn label_proprio(samples: &[ProprioSample], params: &ProprioParams) -> Vec<Phase> {
    if samples.is_empty() {
        return Vec::new();
    }
    let motion = motions(samples, params);
    let mut out = vec![Phase::Nothing; samples.len()];
    let Some(g) = gripper_events(samples, params) else {
        for (slot, m) in out.iter_mut().zip(&motion) {
            *slot = if *m == Motion::Still {
                Phase::Nothing
            } else {
                Phase::Reaching
            };
        }
        return out;
    };
    // Before the grasp: Reaching while moving (short pauses are folded into the motion),
    // Nothing during longer pauses. The fits blur a reach's slow start and end into the
    // pauses around it, so each pause's ends are found again on positions: the reach arrives
    // where the TCP comes within noise of the pause's middle, and leaves where it moves away.
    let displacement = displacement_m(samples, params);
    let low = displacement / 3.0;
    let dt_s = sample_spacing_s(samples);
    let mut k = 0;
    while k < g.closing {
        if motion[k] != Motion::Still {
            out[k] = Phase::Reaching;
            k += 1;
            continue;
        }
        let start = k;
        while k < g.closing && motion[k] == Motion::Still {
            k += 1;
        }
        let (end, n) = (k, k - start);
        // The pause's middle third (its first two thirds at the start of the data).
        let anchor = if start == 0 {
            0..(2 * n / 3).max(1)
        } else {
            start + n / 3..(end - n / 3).max(start + n / 3 + 1)
        };
        if start > 0
            && let Some(arrival) = arrived_at(samples, anchor.clone(), 0, displacement, low)
        {
            // A stillness shorter than a pause between the reach and the grasp is the reach
            // coming to rest (as the full-state labeller defines it).
            let arrival = arrival.clamp(start, end);
            let rest = if end == g.closing && (end - arrival) as f64 * dt_s < params.min_pause_s {
                end
            } else {
                arrival
            };
            for slot in &mut out[start..rest] {
                *slot = Phase::Reaching;
            }
        }
        if end < g.closing
            && let Some(departure) =
                moved_from(samples, anchor.clone(), anchor.end, displacement, low)
        {
            for slot in &mut out[departure.clamp(start, end)..end] {
                *slot = Phase::Reaching;
            }
        }
    }
    // Grasping until the TCP moves away from where it stalled.
    let grasp_end = moved_from(
        samples,
        g.closing..g.stalled + 1,
        g.stalled,
        displacement,
        displacement / 3.0,
    )
    .unwrap_or(g.opening)
    .min(g.opening);
    for slot in &mut out[g.closing..grasp_end] {
        *slot = Phase::Grasping;
    }
    // Carried: by motion; stillness after the last descent is Placing.
    let last_down = (grasp_end..g.opening)
        .rev()
        .find(|&k| motion[k] == Motion::Down);
    // The carry starts with motion: stillness between the grasp and the first fitted motion is
    // that motion's slow start.
    let first_carry = (grasp_end..g.opening).find(|&k| motion[k] != Motion::Still);
    for k in grasp_end..g.opening {
        let m = match first_carry {
            Some(f) if k < f => motion[f],
            _ => motion[k],
        };
        out[k] = match m {
            Motion::Up => Phase::Lifting,
            Motion::Horizontal => Phase::Transporting,
            Motion::Down => Phase::Placing,
            Motion::Still if last_down.is_some_and(|d| k > d) => Phase::Placing,
            Motion::Still => Phase::Holding,
        };
    }
    // Releasing until the TCP moves away from where it opened.
    // The release ends on the confirmed departure: it is short, and noise crosses a low
    // threshold early.
    let release_end = moved_from(
        samples,
        g.opening..g.reopened + 1,
        g.reopened,
        displacement,
        displacement,
    )
    .unwrap_or(samples.len());
    for slot in &mut out[g.opening..release_end.max(g.opening)] {
        *slot = Phase::Releasing;
    }
    out
}

/// What real proprioception adds to a simulated trace: sampling at `rate_hz`, Gaussian jitter
/// on every TCP coordinate and on the width, the width quantised to `width_step_m`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ProprioNoise {
    pub rate_hz: f64,
    pub position_sd_m: f64,
    pub width_sd_m: f64,
    pub width_step_m: f64,
}

impl ProprioNoise {
    /// RH20T-like: 10 Hz, the given position jitter, 0.5 mm width jitter, whole millimetres.
    pub fn rh20t(position_sd_m: f64) -> ProprioNoise {
        ProprioNoise {
            rate_hz: 10.0,
            position_sd_m,
            width_sd_m: 5e-4,
            width_step_m: 1e-3,
        }
    }
}

/// Samples of a simulated trace as noisy proprioception (seeded): the tick index of each sample
/// and the sample. The trace's aperture is the gripper width.
pub fn samples_from_trace(
    trace: &crate::synth::sim::Trace,
    noise: &ProprioNoise,
    seed: u64,
) -> (Vec<usize>, Vec<ProprioSample>) {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let jitter = |sd: f64| Normal::new(0.0, sd.max(0.0)).expect("finite deviation");
    let (position, width) = (jitter(noise.position_sd_m), jitter(noise.width_sd_m));
    let every = ((1.0 / noise.rate_hz) / trace.context.dt_s)
        .round()
        .max(1.0) as usize;
    let ticks: Vec<usize> = (0..trace.ticks.len()).step_by(every).collect();
    let samples = ticks
        .iter()
        .map(|&i| {
            let tick = &trace.ticks[i];
            let mut w = tick.aperture_m + width.sample(&mut rng);
            if noise.width_step_m > 0.0 {
                w = (w / noise.width_step_m).round() * noise.width_step_m;
            }
            ProprioSample {
                time_s: tick.time_s,
                tcp_m: tick
                    .effector_position_m
                    .map(|x| x + position.sample(&mut rng)),
                gripper_width_m: w,
            }
        })
        .collect();
    (ticks, samples)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scripted pick-and-place at 10 Hz: reach 1 s, grasp 1 s, lift 1 s, carry 2 s, place
    /// 1 s, release 1 s, retreat 1 s.
    fn scripted() -> (Vec<ProprioSample>, Vec<Phase>) {
        let mut samples = Vec::new();
        let mut labels = Vec::new();
        let mut p = [0.0, 0.0, 0.3];
        let mut width = 0.08;
        let steps: [(Phase, usize, [f64; 3], f64); 7] = [
            (Phase::Reaching, 10, [0.02, 0.0, -0.02], 0.0),
            (Phase::Grasping, 10, [0.0; 3], -0.004),
            (Phase::Lifting, 10, [0.0, 0.0, 0.015], 0.0),
            (Phase::Transporting, 20, [0.0, 0.015, 0.0], 0.0),
            (Phase::Placing, 10, [0.0, 0.0, -0.015], 0.0),
            (Phase::Releasing, 10, [0.0; 3], 0.004),
            (Phase::Nothing, 10, [0.0, 0.0, 0.02], 0.0),
        ];
        let mut t = 0.0;
        for (phase, n, step, dw) in steps {
            for k in 0..n {
                samples.push(ProprioSample {
                    time_s: t,
                    tcp_m: p,
                    gripper_width_m: width,
                });
                labels.push(phase);
                t += 0.1;
                for a in 0..3 {
                    p[a] += step[a];
                }
                // The grasp stalls on a 40 mm object after 6 samples; release mirrors it.
                if k < 6 || dw > 0.0 {
                    width = (width + dw).clamp(0.04, 0.08);
                }
            }
        }
        (samples, labels)
    }

    /// Standard normal draws (Box-Muller on a 64-bit LCG), deterministic per seed.
    fn gaussian(seed: u64) -> impl FnMut() -> f64 {
        let mut state = seed;
        move || {
            let mut u = || {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
            };
            let (a, b) = (u(), u());
            (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
        }
    }

    #[test]
    fn the_closing_onset_is_placed_where_the_close_starts() {
        // An 85 mm open width with RH20T-like jitter (0.5 mm, whole millimetres), then a
        // minimum-jerk close to 45 mm over 0.8 s starting between samples, a 3 s hold and a
        // reopening. Its first 0.1-0.2 s move the width by under a millimetre, inside the
        // plateau's noise band.
        let (open, held, close_s) = (0.085, 0.045, 0.8);
        let mut errors = Vec::new();
        for trial in 0..60u64 {
            let mut gauss = gaussian(1000 + trial);
            let onset_s = 3.0 + 0.0173 * trial as f64;
            let width = |t: f64| {
                let u = ((t - onset_s) / close_s).clamp(0.0, 1.0);
                let closed = open - (open - held) * u.powi(3) * (10.0 - 15.0 * u + 6.0 * u * u);
                if t > onset_s + 4.0 { open } else { closed }
            };
            let samples: Vec<ProprioSample> = (0..90)
                .map(|i| {
                    let t = i as f64 * 0.1;
                    let w = width(t) + 0.0005 * gauss();
                    ProprioSample {
                        time_s: t,
                        tcp_m: [0.0, 0.0, 0.3],
                        gripper_width_m: (w * 1000.0).round() / 1000.0,
                    }
                })
                .collect();
            let events = gripper_events(&samples, &ProprioParams::default()).unwrap();
            // The first sample at which the width has started to fall.
            let truth = (onset_s / 0.1).floor() as i64 + 1;
            errors.push(events.closing as i64 - truth);
        }
        let mean = errors.iter().map(|e| e.abs() as f64).sum::<f64>() / errors.len() as f64;
        let late = errors.iter().filter(|&&e| e > 0).count();
        // The plateau band alone is late by 1-3 samples on most trials (mean 1.6).
        // Refined: mean 0.13 samples, 6 of 60 late by one, 2 early by one. The plateau band
        // alone is late by 1-2 samples on every trial (mean 1.37).
        assert!(mean <= 0.4, "mean |error| {mean} samples: {errors:?}");
        assert!(late <= 12, "{late} of 60 late: {errors:?}");
        assert!(errors.iter().all(|e| e.abs() <= 1), "{errors:?}");
    }

    #[test]
    fn a_clean_scripted_demo_is_labelled_phase_by_phase() {
        let (samples, truth) = scripted();
        let labels = label_proprio(&samples, &ProprioParams::default());
        let agree = labels.iter().zip(&truth).filter(|(a, b)| a == b).count();
        assert!(
            agree as f64 / truth.len() as f64 > 0.9,
            "{agree} of {}: {labels:?}",
            truth.len()
        );
        for phase in Phase::ALL {
            if truth.contains(&phase) {
                assert!(labels.contains(&phase), "{phase:?} missing: {labels:?}");
            }
        }
    }

    #[test]
    fn the_noise_estimate_recovers_white_noise() {
        // Still samples with a deterministic pseudo-noise of known deviation.
        let mut gauss = gaussian(12345);
        let samples: Vec<ProprioSample> = (0..3000)
            .map(|i| ProprioSample {
                time_s: i as f64 * 0.1,
                tcp_m: [0.003 * gauss(), 0.003 * gauss(), 0.3 + 0.003 * gauss()],
                gripper_width_m: 0.08,
            })
            .collect();
        let s = position_noise_m(&samples);
        assert!((s - 0.003).abs() < 0.0003, "{s}");
        // Pure noise is still at the derived threshold.
        let motion = motions(&samples, &ProprioParams::default());
        let moving = motion.iter().filter(|m| **m != Motion::Still).count();
        assert!(moving < 150, "{moving} of 3000 noise samples move");
    }
}
