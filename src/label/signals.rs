//! The physical signals the labeller reads and the noise it measures in them: effector
//! velocities by differences or line fits, smoothed apertures, noise levels.

use super::LabelParams;
use crate::synth::sim::TickRecord;

/// Aperture steps smaller than these are noise when walking back to an onset. Open digits rest
/// on their stops, where only single-precision resolution (about 6e-8 m near 1 m) blurs the
/// aperture; digits squeezing an object jitter by microns.
pub(crate) const OPEN_APERTURE_NOISE_M: f64 = 1e-7;
pub(crate) const HELD_APERTURE_NOISE_M: f64 = 1e-5;

/// Effector velocity by finite differences of its recorded position (zero at the first tick).
/// Differencing the pose, rather than trusting a velocity channel, reads exactly zero while a
/// scripted effector rests and works the same on real proprioception.
pub(crate) fn effector_velocities(positions: &[[f64; 3]], dt_s: f64) -> Vec<[f64; 3]> {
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
pub(crate) fn noise_sd(values: impl Iterator<Item = f64>) -> f64 {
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
pub(crate) const NOISE_FREE_POSITION_M: f64 = 1e-6;
/// Aperture noise at or below this is digits jostling on a held object (microns): the labeller
/// then reads the exact aperture.
pub(crate) const NOISE_FREE_APERTURE_M: f64 = 2e-5;

/// Slopes of least-squares lines through positions `half` ticks either side of each tick
/// (fewer at the ends), m/s. A running sum keeps it linear in the trace length.
pub(crate) fn fitted_velocities(positions: &[[f64; 3]], half: usize, dt_s: f64) -> Vec<[f64; 3]> {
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
pub(crate) fn moving_average(values: &[f64], half: usize) -> Vec<f64> {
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
pub(crate) struct Signals {
    /// Velocities that decide stillness and direction.
    pub(crate) velocities: Vec<[f64; 3]>,
    /// Noise-free signals only: finite-difference velocities, which place a motion's start
    /// and end.
    pub(crate) differenced: Option<Vec<[f64; 3]>>,
    pub(crate) aperture: Vec<f64>,
    /// Speed below which the effector is still, per tick.
    pub(crate) still_speed_mps: Vec<f64>,
    /// Aperture changes smaller than these are noise when walking back to an onset (open,
    /// resting on the stops; closed on an object).
    pub(crate) open_aperture_noise_m: f64,
    pub(crate) held_aperture_noise_m: f64,
    /// Shortest motion between two stillnesses that is motion, not a noise excursion.
    pub(crate) min_motion_ticks: usize,
    /// A motion detected above `still_speed_mps` extends either way while the speed stays
    /// above this, per tick (hysteresis).
    pub(crate) extend_speed_mps: Vec<f64>,
    /// Noisy aperture only: an event's onset is the last tick within this of the extreme.
    pub(crate) onset_band_m: Option<f64>,
    /// Effector positions (smoothed over the aperture's window on noisy signals) and, on noisy
    /// signals only, the displacement beyond which the effector has left a grasp or release
    /// position: under noise a motion onset cannot be timed to a tick, so leaving is read from
    /// positions.
    pub(crate) positions: Vec<[f64; 3]>,
    pub(crate) leave_margin_m: Option<f64>,
    /// Noisy signals only: the positions as recorded, which place a motion's start and end.
    pub(crate) raw_positions: Option<Vec<[f64; 3]>>,
}

impl Signals {
    pub(crate) fn of(ticks: &[TickRecord], params: &LabelParams, dt_s: f64) -> Signals {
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
pub(crate) fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mid = values.len() / 2;
    *values.select_nth_unstable_by(mid, f64::total_cmp).1
}

pub(crate) fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}
