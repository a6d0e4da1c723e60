//! The per-tick physical record of a demonstration: effector pose and velocity, digit aperture,
//! contacts, object pose and velocity, and the script's intended phase (kept for evaluation
//! only; the auto-labeller never reads it). Digests are computed per part so a determinism
//! failure names the subsystem that diverged.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::scene::{Embodiment, RegionSpec};
use crate::vocab::phase::Phase;

/// Physical state after one physics step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TickRecord {
    pub time_s: f64,
    /// Tool centre point, world frame.
    pub effector_position_m: [f64; 3],
    pub effector_rotation_wxyz: [f64; 4],
    pub effector_velocity_mps: [f64; 3],
    /// Gap between the digits' inner surfaces.
    pub aperture_m: f64,
    /// Each digit's inner-surface distance from the TCP (left, right); they sum to the aperture.
    pub digit_openings_m: [f64; 2],
    /// Commanded digit position (inner surface from the TCP) during this tick.
    pub digit_target_m: f64,
    /// Whether the left and right digit touch the target.
    pub digit_touch: [bool; 2],
    /// Normal force the digits press on the target with (sum over both).
    pub grip_force_n: f64,
    pub object_position_m: [f64; 3],
    pub object_rotation_wxyz: [f64; 4],
    pub object_velocity_mps: [f64; 3],
    pub object_angular_velocity_radps: [f64; 3],
    /// The target touches the table.
    pub object_on_table: bool,
    /// The target touches a distractor.
    pub object_on_distractor: bool,
    /// Distractor poses (position, rotation w x y z), in layout order.
    pub distractor_poses: Vec<([f64; 3], [f64; 4])>,
    /// What the script meant to do at this tick. Ground truth for evaluation only.
    pub intended: Phase,
}

impl TickRecord {
    /// The palm pose (TCP-centred palm frame of [`crate::synth::sim::effector`]), world frame.
    pub fn effector_pose(&self) -> nalgebra::Isometry3<f64> {
        let [w, i, j, k] = self.effector_rotation_wxyz;
        nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::from(nalgebra::Vector3::from(self.effector_position_m)),
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, i, j, k)),
        )
    }
}

/// Fixed facts about the episode that the labeller and the success check need.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraceContext {
    pub embodiment: Embodiment,
    pub dt_s: f64,
    pub ticks_per_frame: usize,
    pub table_top_m: f64,
    /// Height of the target's centre when it rests on the table.
    pub object_rest_center_z_m: f64,
    /// Horizontal radius of the target's footprint.
    pub object_footprint_radius_m: f64,
    pub max_opening_m: f64,
    pub place_region: RegionSpec,
}

/// A whole demonstration's physical record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trace {
    pub context: TraceContext,
    pub ticks: Vec<TickRecord>,
}

/// SHA-256 digests of a trace, whole and per part (hex).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TraceDigest {
    pub total: String,
    pub effector: String,
    pub digits: String,
    pub object: String,
    pub contacts: String,
}

fn feed(hasher: &mut Sha256, values: &[f64]) {
    for value in values {
        hasher.update(value.to_le_bytes());
    }
}

impl Trace {
    pub fn digest(&self) -> TraceDigest {
        let mut effector = Sha256::new();
        let mut digits = Sha256::new();
        let mut object = Sha256::new();
        let mut contacts = Sha256::new();
        for tick in &self.ticks {
            feed(&mut effector, &[tick.time_s]);
            feed(&mut effector, &tick.effector_position_m);
            feed(&mut effector, &tick.effector_rotation_wxyz);
            feed(&mut effector, &tick.effector_velocity_mps);
            feed(&mut digits, &[tick.aperture_m, tick.grip_force_n]);
            feed(&mut digits, &tick.digit_openings_m);
            feed(&mut digits, &[tick.digit_target_m]);
            feed(&mut object, &tick.object_position_m);
            feed(&mut object, &tick.object_rotation_wxyz);
            feed(&mut object, &tick.object_velocity_mps);
            feed(&mut object, &tick.object_angular_velocity_radps);
            for (position, rotation) in &tick.distractor_poses {
                feed(&mut object, position);
                feed(&mut object, rotation);
            }
            contacts.update([
                u8::from(tick.digit_touch[0]),
                u8::from(tick.digit_touch[1]),
                u8::from(tick.object_on_table),
                u8::from(tick.object_on_distractor),
                tick.intended.index() as u8,
            ]);
        }
        let parts = [effector, digits, object, contacts].map(|h| h.finalize());
        let mut total = Sha256::new();
        for part in &parts {
            total.update(part);
        }
        TraceDigest {
            total: format!("{:x}", total.finalize()),
            effector: format!("{:x}", parts[0]),
            digits: format!("{:x}", parts[1]),
            object: format!("{:x}", parts[2]),
            contacts: format!("{:x}", parts[3]),
        }
    }
}

/// Standard gravity (m/s^2) the wrist wrench uses; the world's gravity points along -z.
pub const GRAVITY_MPS2: f64 = 9.81;

/// The wrench (force N, torque N m about the TCP, world axes) the held object exerts on the
/// wrist, per tick: `m (g - a)` while both digits touch it and it touches neither the table
/// nor a distractor, zero otherwise (a supported object's share of the load is not recorded
/// by the physics trace, so it counts as carried by its support). `a` is the object's
/// acceleration from velocity differences over +-`half_window` ticks.
pub fn wrist_wrench(trace: &Trace, object_mass_kg: f64, half_window: usize) -> Vec<[f64; 6]> {
    let ticks = &trace.ticks;
    let dt = trace.context.dt_s;
    (0..ticks.len())
        .map(|i| {
            let t = &ticks[i];
            let held = t.digit_touch[0] && t.digit_touch[1];
            if !held || t.object_on_table || t.object_on_distractor {
                return [0.0; 6];
            }
            let (lo, hi) = (
                i.saturating_sub(half_window),
                (i + half_window).min(ticks.len() - 1),
            );
            let span = (hi - lo) as f64 * dt;
            let a = if span > 0.0 {
                [0, 1, 2].map(|k| {
                    (ticks[hi].object_velocity_mps[k] - ticks[lo].object_velocity_mps[k]) / span
                })
            } else {
                [0.0; 3]
            };
            let f = [
                -object_mass_kg * a[0],
                -object_mass_kg * a[1],
                -object_mass_kg * (GRAVITY_MPS2 + a[2]),
            ];
            let r = [0, 1, 2].map(|k| t.object_position_m[k] - t.effector_position_m[k]);
            [
                f[0],
                f[1],
                f[2],
                r[1] * f[2] - r[2] * f[1],
                r[2] * f[0] - r[0] * f[2],
                r[0] * f[1] - r[1] * f[0],
            ]
        })
        .collect()
}
