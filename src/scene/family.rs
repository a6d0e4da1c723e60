//! Scene families (`[family]`): ranges over what one scene file fixes, each episode (pair)
//! drawing its own concrete layout, object and camera rig from its seed. A family varies
//! - the layout: alternative spawn and place regions, mirrored across the table's centre line
//!   (x = 0) with a probability, and shifted as a whole;
//! - the target object: a weighted list of shapes with size ranges (box, cylinder, sphere, a tall
//!   bottle, ...), each taking the scene's `[target]` for what it leaves out;
//! - distractors: how many, drawn from a list of object specs;
//! - the camera rig: alternative rigs (poses by camera name) and a range of position and
//!   rotation around each fixed camera's pose.
//!
//! The draws come from the episode's `FamilyLayout` and `FamilyRig` streams, so a scene without
//! `[family]` draws exactly what it drew before, and the robot and the human demonstration of
//! one episode seed share the draw.

use nalgebra::{UnitQuaternion, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::camera::Camera;
use super::{CameraSpec, ObjectSpec, Range, RegionSpec, Scene, ShapeKind};
use crate::vocab::seed::{self, Stream};

/// What varies between the episodes of a scene family (`[family]`). Every part is optional.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FamilySpec {
    pub layout: LayoutFamily,
    /// Target objects to draw from (by `weight`); empty: the scene's `[target]`.
    pub objects: Vec<FamilyObject>,
    pub distractors: DistractorFamily,
    pub cameras: RigFamily,
}

/// Where the target starts and where it goes (`[family.layout]`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LayoutFamily {
    /// Alternative layouts, drawn uniformly; empty: the scene's `target.spawn` and `place`.
    pub layouts: Vec<LayoutSpec>,
    /// Probability of mirroring the drawn layout (and the distractors' spawn regions) across
    /// the table's centre line x = 0: the target then starts on the other side. Default 0.
    pub mirror_probability: f64,
    /// Uniform shift of the whole layout (spawn and place together) per table axis
    /// (half-width). Default [0, 0].
    pub shift_m: [f64; 2],
}

/// One layout: the target's spawn region and the place region.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LayoutSpec {
    pub spawn: RegionSpec,
    pub place: RegionSpec,
}

/// One target object of a family (`[[family.objects]]`): a shape with its size ranges; the
/// other fields default to the scene's `[target]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FamilyObject {
    /// A name for reports (`box`, `bottle`, ...).
    pub name: String,
    /// Relative probability of this object. Default 1.
    #[serde(default = "one")]
    pub weight: f64,
    pub shape: ShapeKind,
    #[serde(default)]
    pub size_m: Option<[Range; 3]>,
    #[serde(default)]
    pub radius_m: Option<Range>,
    #[serde(default)]
    pub height_m: Option<Range>,
    #[serde(default)]
    pub mass_kg: Option<Range>,
    #[serde(default)]
    pub friction: Option<Range>,
    #[serde(default)]
    pub color: Option<[Range; 3]>,
    #[serde(default)]
    pub yaw_rad: Option<Range>,
}

fn one() -> f64 {
    1.0
}

/// Distractors added to the scene's own (`[family.distractors]`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DistractorFamily {
    /// How many, drawn uniformly from [min, max]. Default [0, 0].
    pub count: [u32; 2],
    /// The specs they are drawn from (with replacement), each with its spawn region.
    pub objects: Vec<ObjectSpec>,
}

/// The camera rig (`[family.cameras]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RigFamily {
    /// Alternative rigs: poses for some of the scene's fixed cameras, by name.
    pub rigs: Vec<RigSpec>,
    /// Whether the scene's own rig is one of the choices (drawn uniformly with `rigs`).
    /// Default true.
    pub include_nominal: bool,
    /// Uniform move of each fixed camera's centre per world axis (half-width), after the rig
    /// is drawn. Default 0.
    pub position_range_m: f64,
    /// Uniform turn of each fixed camera about each of its own axes (half-width). Default 0.
    pub rotation_range_rad: f64,
}

impl Default for RigFamily {
    fn default() -> Self {
        RigFamily {
            rigs: Vec::new(),
            include_nominal: true,
            position_range_m: 0.0,
            rotation_range_rad: 0.0,
        }
    }
}

/// One alternative rig (`[[family.cameras.rigs]]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigSpec {
    pub name: String,
    pub poses: Vec<CameraPose>,
}

/// A fixed camera's pose in a rig, as a `[[cameras]]` entry gives it: `eye_m` + `look_at_m`
/// (+ `up`) or `world_to_camera`. Cameras a rig does not name keep their pose. (These are
/// [`CameraSpec`]'s pose fields, repeated: serde cannot flatten a shared struct into one that
/// denies unknown fields.)
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraPose {
    pub camera: String,
    #[serde(default)]
    pub eye_m: Option<[f64; 3]>,
    #[serde(default)]
    pub look_at_m: Option<[f64; 3]>,
    #[serde(default)]
    pub up: Option<[f64; 3]>,
    #[serde(default)]
    pub world_to_camera: Option<[[f64; 4]; 4]>,
}

impl CameraPose {
    /// `spec` with this pose.
    pub fn applied_to(&self, spec: &CameraSpec) -> CameraSpec {
        CameraSpec {
            eye_m: self.eye_m,
            look_at_m: self.look_at_m,
            up: self.up,
            world_to_camera: self.world_to_camera,
            ..spec.clone()
        }
    }
}

/// What an episode drew from `[family.layout]`, `[[family.objects]]` and
/// `[family.distractors]` (recorded in the episode's layout).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LayoutDraw {
    /// The `[[family.objects]]` entry's name, or "target" for the scene's own.
    pub object: String,
    /// Index into `family.layout.layouts` (0 when the scene's own layout is used).
    pub layout: usize,
    pub mirrored: bool,
    pub shift_m: [f64; 2],
    /// Distractors drawn from `family.distractors` (beside the scene's own).
    pub distractors: usize,
    /// The place region drawn (where success is judged).
    pub place: RegionSpec,
}

/// The concrete specs an episode's layout is sampled from.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeLayout {
    pub target: ObjectSpec,
    pub place: RegionSpec,
    pub distractors: Vec<ObjectSpec>,
    /// `None` for a scene without `[family]`.
    pub draw: Option<LayoutDraw>,
}

/// `region` mirrored across x = 0 (when `mirror`) and shifted.
fn moved_region(region: &RegionSpec, mirror: bool, shift_m: [f64; 2]) -> RegionSpec {
    let x = if mirror {
        -region.center_m[0]
    } else {
        region.center_m[0]
    };
    RegionSpec {
        center_m: [x + shift_m[0], region.center_m[1] + shift_m[1]],
        half_extent_m: region.half_extent_m,
    }
}

/// A yaw range seen in the mirror (x -> -x turns yaw into -yaw).
fn mirrored_yaw(range: &Range) -> Range {
    match *range {
        Range::Fixed(v) => Range::Fixed(-v),
        Range::Between([low, high]) => Range::Between([-high, -low]),
    }
}

impl FamilyObject {
    /// The target spec this entry makes of the scene's `[target]`, spawning in `spawn`.
    pub fn spec(&self, base: &ObjectSpec, spawn: RegionSpec) -> ObjectSpec {
        ObjectSpec {
            shape: self.shape,
            size_m: self.size_m,
            radius_m: self.radius_m,
            height_m: self.height_m,
            mass_kg: self.mass_kg.unwrap_or(base.mass_kg),
            friction: self.friction.unwrap_or(base.friction),
            color: self.color.unwrap_or(base.color),
            spawn,
            yaw_rad: self.yaw_rad.unwrap_or(base.yaw_rad),
            rolling_resistance: base.rolling_resistance,
        }
    }
}

/// Index drawn from `weights` (validated: non-negative with a positive sum).
fn weighted(weights: impl Iterator<Item = f64> + Clone, rng: &mut impl Rng) -> usize {
    let total: f64 = weights.clone().sum();
    let mut left = rng.random_range(0.0..total);
    let mut last = 0;
    for (i, w) in weights.enumerate() {
        if w > 0.0 {
            last = i;
            if left < w {
                return i;
            }
            left -= w;
        }
    }
    last
}

/// The layout alternatives of a family: its `layouts`, or the scene's own.
pub(super) fn layouts(scene: &Scene, family: &FamilySpec) -> Vec<LayoutSpec> {
    if family.layout.layouts.is_empty() {
        vec![LayoutSpec {
            spawn: scene.target.spawn,
            place: scene.place,
        }]
    } else {
        family.layout.layouts.clone()
    }
}

impl Scene {
    /// The target, place region and distractors episode `episode_seed` is sampled from: the
    /// scene's own, or a family's draw.
    pub fn episode_layout(&self, episode_seed: u64) -> EpisodeLayout {
        let Some(family) = &self.family else {
            return EpisodeLayout {
                target: self.target.clone(),
                place: self.place,
                distractors: self.distractors.clone(),
                draw: None,
            };
        };
        let mut rng = seed::rng(episode_seed, Stream::FamilyLayout);
        let alternatives = layouts(self, family);
        let layout_index = rng.random_range(0..alternatives.len());
        let layout = alternatives[layout_index];
        let mirror = rng.random_bool(family.layout.mirror_probability.clamp(0.0, 1.0));
        let shift_m = family
            .layout
            .shift_m
            .map(|half| Range::symmetric(half).sample(&mut rng));
        let spawn = moved_region(&layout.spawn, mirror, shift_m);
        let place = moved_region(&layout.place, mirror, shift_m);
        let (object, mut target) = if family.objects.is_empty() {
            let mut target = self.target.clone();
            target.spawn = spawn;
            ("target".to_string(), target)
        } else {
            let i = weighted(family.objects.iter().map(|o| o.weight), &mut rng);
            let entry = &family.objects[i];
            (entry.name.clone(), entry.spec(&self.target, spawn))
        };
        if mirror {
            target.yaw_rad = mirrored_yaw(&target.yaw_rad);
        }
        let [low, high] = family.distractors.count;
        let count = if family.distractors.objects.is_empty() || high == 0 {
            0
        } else {
            rng.random_range(low..=high) as usize
        };
        let drawn = (0..count).map(|_| {
            let i = rng.random_range(0..family.distractors.objects.len());
            family.distractors.objects[i].clone()
        });
        let distractors = self
            .distractors
            .iter()
            .cloned()
            .chain(drawn)
            .map(|mut d| {
                d.spawn = moved_region(&d.spawn, mirror, [0.0, 0.0]);
                if mirror {
                    d.yaw_rad = mirrored_yaw(&d.yaw_rad);
                }
                d
            })
            .collect();
        EpisodeLayout {
            target,
            place,
            distractors,
            draw: Some(LayoutDraw {
                object,
                layout: layout_index,
                mirrored: mirror,
                shift_m,
                distractors: count,
                place,
            }),
        }
    }

    /// The cameras of episode `episode_seed` before the appearance jitter: the scene's, or a
    /// family's drawn rig, each fixed camera moved within `family.cameras`' ranges.
    pub fn episode_cameras(&self, episode_seed: u64) -> Vec<Camera> {
        let Some(family) = &self.family else {
            return self.cameras.iter().map(Camera::from_spec).collect();
        };
        let rigs = &family.cameras;
        let mut rng = seed::rng(episode_seed, Stream::FamilyRig);
        let nominal = usize::from(rigs.include_nominal);
        let choices = nominal + rigs.rigs.len();
        let choice = if choices > 1 {
            rng.random_range(0..choices)
        } else {
            0
        };
        let rig = choice.checked_sub(nominal).map(|i| &rigs.rigs[i]);
        let p = rigs.position_range_m;
        let r = rigs.rotation_range_rad;
        self.cameras
            .iter()
            .map(|spec| {
                let pose = rig.and_then(|rig| rig.poses.iter().find(|q| q.camera == spec.name));
                let camera = match pose {
                    Some(pose) => Camera::from_spec(&pose.applied_to(spec)),
                    None => Camera::from_spec(spec),
                };
                let shift = Vector3::from_fn(|_, _| Range::symmetric(p).sample(&mut rng));
                let turn = UnitQuaternion::from_euler_angles(
                    Range::symmetric(r).sample(&mut rng),
                    Range::symmetric(r).sample(&mut rng),
                    Range::symmetric(r).sample(&mut rng),
                );
                camera.moved(&shift, &turn)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weighted_draws_follow_the_weights_and_skip_zero() {
        let mut rng = seed::rng(1, Stream::FamilyLayout);
        let weights = [1.0, 0.0, 3.0];
        let mut counts = [0usize; 3];
        for _ in 0..4000 {
            counts[weighted(weights.iter().copied(), &mut rng)] += 1;
        }
        assert_eq!(counts[1], 0);
        let share = counts[2] as f64 / 4000.0;
        assert!((share - 0.75).abs() < 0.03, "{counts:?}");
    }

    #[test]
    fn a_mirrored_region_and_yaw_change_sides() {
        let region = RegionSpec {
            center_m: [-0.15, 0.02],
            half_extent_m: [0.06, 0.08],
        };
        let moved = moved_region(&region, true, [0.01, -0.02]);
        assert_eq!(moved.center_m, [0.16, 0.0]);
        assert_eq!(moved.half_extent_m, region.half_extent_m);
        assert_eq!(
            mirrored_yaw(&Range::Between([-0.2, 0.6])),
            Range::Between([-0.6, 0.2])
        );
    }
}
