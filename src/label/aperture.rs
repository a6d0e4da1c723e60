//! Aperture events (closing, opening) with their onsets walked back through the noise band,
//! and the contact and table signals of the held object.

use super::signals::Signals;
use crate::synth::sim::TickRecord;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum ApertureEvent {
    Closing,
    Opening,
}

/// Closing and opening onsets, alternating, starting with a closing. An event is detected when
/// the aperture moves `threshold_m` past its extreme since the previous event; its onset is found
/// by walking back along the strictly monotone stretch that led there, which stops at the flat
/// (noisy) aperture before the digits started to move.
pub(crate) fn aperture_events(signals: &Signals, threshold_m: f64) -> Vec<Option<ApertureEvent>> {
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
pub(crate) fn held_signal(ticks: &[TickRecord], debounce_ticks: usize) -> Vec<bool> {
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

pub(crate) fn airborne(tick: &TickRecord) -> bool {
    !(tick.object_on_table || tick.object_on_distractor)
}
