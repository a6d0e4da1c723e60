//! One concrete layout drawn from a scene's ranges: object shapes, masses, frictions, colours,
//! start poses and the place target. Drawn from the episode's `Layout` stream, so the robot and
//! the human demonstration of one episode seed see the same layout.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::scene::family::LayoutDraw;
use crate::scene::{ObjectSpec, Scene, ShapeKind};
use crate::vocab::seed::{self, Stream};

/// A sampled primitive shape (full extents, metres).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Shape {
    Box { size_m: [f64; 3] },
    Cylinder { radius_m: f64, height_m: f64 },
    Sphere { radius_m: f64 },
}

impl Shape {
    pub fn height_m(&self) -> f64 {
        match *self {
            Shape::Box { size_m } => size_m[2],
            Shape::Cylinder { height_m, .. } => height_m,
            Shape::Sphere { radius_m } => 2.0 * radius_m,
        }
    }

    /// Radius of the smallest vertical cylinder around the object's footprint.
    pub fn footprint_radius_m(&self) -> f64 {
        match *self {
            Shape::Box { size_m } => 0.5 * size_m[0].hypot(size_m[1]),
            Shape::Cylinder { radius_m, .. } | Shape::Sphere { radius_m } => radius_m,
        }
    }
}

/// A sampled object resting on the table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectInstance {
    pub shape: Shape,
    pub mass_kg: f64,
    pub friction: f64,
    pub color: [f64; 3],
    /// Centre of the object at rest, world frame.
    pub position_m: [f64; 3],
    pub yaw_rad: f64,
    /// Rolling resistance coefficient on the table (spheres).
    #[serde(default)]
    pub rolling_resistance: f64,
}

/// Everything random about an episode's layout.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneInstance {
    pub target: ObjectInstance,
    pub distractors: Vec<ObjectInstance>,
    /// Where the target's centre should end up, on the table (x, y).
    pub place_target_m: [f64; 2],
    /// What a scene family drew for this episode (`None` without `[family]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub family: Option<LayoutDraw>,
}

/// Footprint gap kept between sampled objects, and between distractors and the grasp/place
/// sites, so the digits can close and the carried object can come down.
const LAYOUT_GAP_M: f64 = 0.03;
const MAX_LAYOUT_TRIES: usize = 200;

fn sample_object(spec: &ObjectSpec, table_top_m: f64, rng: &mut impl Rng) -> ObjectInstance {
    let shape = match spec.shape {
        ShapeKind::Box => {
            let size = spec.size_m.expect("validated: box has size_m");
            Shape::Box {
                size_m: [
                    size[0].sample(rng),
                    size[1].sample(rng),
                    size[2].sample(rng),
                ],
            }
        }
        ShapeKind::Cylinder => Shape::Cylinder {
            radius_m: spec.radius_m.expect("validated").sample(rng),
            height_m: spec.height_m.expect("validated").sample(rng),
        },
        ShapeKind::Sphere => Shape::Sphere {
            radius_m: spec.radius_m.expect("validated").sample(rng),
        },
    };
    let mass_kg = spec.mass_kg.sample(rng);
    let friction = spec.friction.sample(rng);
    let color = [
        spec.color[0].sample(rng),
        spec.color[1].sample(rng),
        spec.color[2].sample(rng),
    ];
    let x = spec.spawn.center_m[0] + spec.spawn.half_extent_m[0] * rng.random_range(-1.0..=1.0);
    let y = spec.spawn.center_m[1] + spec.spawn.half_extent_m[1] * rng.random_range(-1.0..=1.0);
    let yaw_rad = spec.yaw_rad.sample(rng);
    ObjectInstance {
        position_m: [x, y, table_top_m + 0.5 * shape.height_m()],
        shape,
        mass_kg,
        friction,
        color,
        yaw_rad,
        rolling_resistance: spec.rolling_resistance,
    }
}

fn horizontal_distance(a: [f64; 3], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

impl SceneInstance {
    /// The place region this layout's target goes to: a family's drawn one, else the scene's.
    pub fn place_region(&self, scene: &Scene) -> crate::scene::RegionSpec {
        self.family.as_ref().map_or(scene.place, |draw| draw.place)
    }

    /// Draws the layout of episode `episode_seed`.
    pub fn sample(scene: &Scene, episode_seed: u64) -> SceneInstance {
        let specs = scene.episode_layout(episode_seed);
        let mut rng = seed::rng(episode_seed, Stream::Layout);
        let table_top_m = scene.table.height_m;
        let target = sample_object(&specs.target, table_top_m, &mut rng);
        // The place target keeps the whole footprint inside the place region.
        let margin = target.shape.footprint_radius_m();
        let place_target_m = [0, 1].map(|i| {
            let free = (specs.place.half_extent_m[i] - margin).max(0.0);
            specs.place.center_m[i] + free * rng.random_range(-1.0..=1.0)
        });
        let mut distractors: Vec<ObjectInstance> = Vec::new();
        // Digits open around the target: keep distractors clear of the open hand too.
        let hand_reach_m = 0.5 * scene.gripper.max_opening_m.max(scene.hand.max_opening_m) + 0.03;
        for spec in &specs.distractors {
            // Rejection sampling; a distractor that finds no free spot is left out (logged),
            // which keeps crowded scenes valid instead of failing the episode.
            let placed = (0..MAX_LAYOUT_TRIES).find_map(|_| {
                let candidate = sample_object(spec, table_top_m, &mut rng);
                let radius = candidate.shape.footprint_radius_m();
                let target_xy = [target.position_m[0], target.position_m[1]];
                let clear_of_target = horizontal_distance(candidate.position_m, target_xy)
                    > radius + target.shape.footprint_radius_m().max(hand_reach_m) + LAYOUT_GAP_M;
                let clear_of_place = horizontal_distance(candidate.position_m, place_target_m)
                    > radius + margin.max(hand_reach_m) + LAYOUT_GAP_M;
                let clear_of_others = distractors.iter().all(|other| {
                    horizontal_distance(
                        candidate.position_m,
                        [other.position_m[0], other.position_m[1]],
                    ) > radius + other.shape.footprint_radius_m() + LAYOUT_GAP_M
                });
                (clear_of_target && clear_of_place && clear_of_others).then_some(candidate)
            });
            match placed {
                Some(distractor) => distractors.push(distractor),
                None => tracing::debug!("no free spot for a distractor in episode {episode_seed}"),
            }
        }
        SceneInstance {
            target,
            distractors,
            place_target_m,
            family: specs.draw,
        }
    }
}
