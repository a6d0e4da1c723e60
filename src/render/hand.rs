//! The human hand as drawn: a procedural articulated hand (four fingers and a thumb of three
//! phalanges each, on the stand-in's palm) posed per tick from the hand stand-in's physics.
//! The physics grasp stays on the two capsule digits (thumb at -x, index at +x of the palm
//! frame); the drawn digits curl with the grasp's closure, each stopping where it would enter
//! the object or the table (parry3d intersection tests), so none penetrates them.
//!
//! Palm frame: as the physics (`sim::effector`): origin at the TCP, x the closing axis, z up.
//! Each digit is a chain in a plane of constant y: its root on the palm's lower edge, its
//! phalanges pointing down and slightly outwards when open and curling inwards (towards the
//! object, about the palm's y axis) as the closure grows.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use parry3d::query;
use parry3d::shape::{Ball, Capsule, Cuboid, Cylinder, Shape as ParryShape};

use crate::scene::HandSpec;
use crate::synth::sim::Shape;

/// Outward lean of an open digit from straight down (rad).
const OPEN_LEAN_RAD: f64 = 0.9;
/// Inward bend of each joint (knuckle, middle, end) at full closure (rad).
const FULL_FLEX_RAD: [f64; 3] = [0.55, 0.8, 0.6];
/// Curl per unit of the physical digit's closure (1 - opening / half the full opening): a
/// hand closing to a third of its opening wants its digits fully curled, so they wrap the
/// object until they touch it.
const CLOSURE_GAIN: f64 = 2.5;
/// Bisection steps of the non-penetrating closure (resolution 2^-12 of the full curl).
const CURL_STEPS: usize = 12;
/// Phalanx lengths as fractions of the digit's length.
const PHALANX_SHARE: [f64; 3] = [0.45, 0.30, 0.25];

/// One drawn digit.
#[derive(Clone, Debug, PartialEq)]
pub struct DigitChain {
    /// Root (knuckle) in the palm frame.
    pub root_m: Vector3<f64>,
    /// +1: curls towards -x (the fingers, at +x); -1: towards +x (the thumb, at -x).
    pub side: f64,
    pub phalanx_lengths_m: [f64; 3],
    pub radius_m: f64,
    /// The physical digit whose opening sets the closure: 0 thumb, 1 index.
    pub physical: usize,
}

/// A digit's phalanges, the capsules' end points in the palm frame, at closure `c` in [0, 1].
fn phalanges(chain: &DigitChain, c: f64) -> [(Vector3<f64>, Vector3<f64>); 3] {
    let mut angle = OPEN_LEAN_RAD;
    let mut at = chain.root_m;
    std::array::from_fn(|k| {
        angle -= c * FULL_FLEX_RAD[k];
        let direction = Vector3::new(chain.side * angle.sin(), 0.0, -angle.cos());
        let start = at;
        at += direction * chain.phalanx_lengths_m[k];
        (start, at)
    })
}

/// The drawn hand: its digits and what they must not enter.
#[derive(Clone, Debug, PartialEq)]
pub struct HandRig {
    pub chains: Vec<DigitChain>,
    /// Half the opening at which the digits are fully open.
    half_open_m: f64,
    target: Shape,
    table_top_m: f64,
}

impl HandRig {
    /// Thumb and four fingers sized from the scene's hand: the index and thumb take the
    /// physical digits' lengths and radius, the other fingers follow human proportions.
    pub fn new(spec: &HandSpec, palm_bottom_z_m: f64, target: Shape, table_top_m: f64) -> HandRig {
        let r = spec.digit_radius_m;
        let half_x = 0.5 * spec.palm_size_m[0];
        let half_y = 0.5 * spec.palm_size_m[1];
        let chain = |y: f64, side: f64, length: f64, radius: f64, physical: usize| DigitChain {
            root_m: Vector3::new(side * half_x, y, palm_bottom_z_m + radius),
            side,
            phalanx_lengths_m: PHALANX_SHARE.map(|s| s * length),
            radius_m: radius,
            physical,
        };
        // Fingers side by side across the palm (index at the front, -y; the forearm leaves
        // the back, +y), the thumb opposite the index and middle fingers.
        let spacing = (2.0 * half_y - 2.0 * r) / 3.0;
        let finger_y = |i: usize| -half_y + r + spacing * i as f64;
        let index = spec.index_length_m;
        let chains = vec![
            chain(-0.35 * half_y, -1.0, spec.thumb_length_m, 1.1 * r, 0),
            chain(finger_y(0), 1.0, index, r, 1),
            chain(finger_y(1), 1.0, 1.08 * index, r, 1),
            chain(finger_y(2), 1.0, index, 0.95 * r, 1),
            chain(finger_y(3), 1.0, 0.8 * index, 0.85 * r, 1),
        ];
        HandRig {
            chains,
            half_open_m: 0.5 * spec.max_opening_m,
            target,
            table_top_m,
        }
    }

    /// Number of drawn bones (three per digit).
    pub fn bone_count(&self) -> usize {
        3 * self.chains.len()
    }

    /// Mesh dimensions of bone `i`: (radius, half height of the capsule's cylinder). The caps
    /// are centred on the joints, so neighbouring phalanges join smoothly.
    pub fn bone_capsule(&self, i: usize) -> (f64, f64) {
        let chain = &self.chains[i / 3];
        (chain.radius_m, 0.5 * chain.phalanx_lengths_m[i % 3])
    }

    /// Closure of each digit at the physical digits' openings: the physical digit's closure
    /// times [`CLOSURE_GAIN`], lowered to where the drawn digit would first touch the object or
    /// the table.
    pub fn closures(
        &self,
        tcp: &Isometry3<f64>,
        openings_m: [f64; 2],
        object: &Isometry3<f64>,
    ) -> Vec<f64> {
        // The target's parry shape and pose, built once for every test of this tick.
        let (shape, local) = parry_shape(&self.target);
        let obstacle = Obstacle {
            shape: shape.as_ref(),
            pose: object.cast::<f32>() * local,
        };
        self.chains
            .iter()
            .map(|chain| {
                let closed = 1.0 - openings_m[chain.physical] / self.half_open_m;
                let wanted = (CLOSURE_GAIN * closed).clamp(0.0, 1.0);
                if self.clear(chain, wanted, tcp, &obstacle) {
                    return wanted;
                }
                let (mut low, mut high) = (0.0, wanted);
                for _ in 0..CURL_STEPS {
                    let mid = 0.5 * (low + high);
                    if self.clear(chain, mid, tcp, &obstacle) {
                        low = mid;
                    } else {
                        high = mid;
                    }
                }
                low
            })
            .collect()
    }

    /// World pose of every bone (a capsule along its local z, centred), digit by digit from
    /// the thumb, knuckle to tip.
    pub fn bone_poses(
        &self,
        tcp: &Isometry3<f64>,
        openings_m: [f64; 2],
        object: &Isometry3<f64>,
    ) -> Vec<Isometry3<f64>> {
        let closures = self.closures(tcp, openings_m, object);
        self.chains
            .iter()
            .zip(closures)
            .flat_map(|(chain, c)| phalanges(chain, c).map(|(a, b)| tcp * bone_pose(a, b)))
            .collect()
    }

    /// No phalanx of `chain` at closure `c` enters the object or goes below the table top.
    fn clear(&self, chain: &DigitChain, c: f64, tcp: &Isometry3<f64>, obstacle: &Obstacle) -> bool {
        phalanges(chain, c).iter().all(|&(a, b)| {
            let (wa, wb) = (
                tcp * nalgebra::Point3::from(a),
                tcp * nalgebra::Point3::from(b),
            );
            if wa.z.min(wb.z) - chain.radius_m < self.table_top_m {
                return false;
            }
            let capsule = Capsule::new(wa.cast(), wb.cast(), chain.radius_m as f32);
            !query::intersection_test(
                &Isometry3::identity(),
                &capsule,
                &obstacle.pose,
                obstacle.shape,
            )
            .unwrap_or(false)
        })
    }
}

/// The target as parry sees it at one tick.
struct Obstacle<'a> {
    shape: &'a dyn ParryShape,
    pose: Isometry3<f32>,
}

/// The pose of a capsule along local z from `a` to `b`.
fn bone_pose(a: Vector3<f64>, b: Vector3<f64>) -> Isometry3<f64> {
    let rotation = UnitQuaternion::rotation_between(&Vector3::z(), &(b - a)).unwrap_or_else(|| {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    });
    Isometry3::from_parts(Translation3::from(0.5 * (a + b)), rotation)
}

/// The target as a parry shape and the shape's pose in the object's frame (parry's cylinder
/// runs along its local y, the simulator's along z).
fn parry_shape(shape: &Shape) -> (Box<dyn ParryShape>, Isometry3<f32>) {
    match *shape {
        Shape::Box { size_m } => (
            Box::new(Cuboid::new(Vector3::from(size_m.map(|v| 0.5 * v as f32)))),
            Isometry3::identity(),
        ),
        Shape::Cylinder { radius_m, height_m } => (
            Box::new(Cylinder::new(0.5 * height_m as f32, radius_m as f32)),
            Isometry3::rotation(Vector3::x() * std::f32::consts::FRAC_PI_2),
        ),
        Shape::Sphere { radius_m } => (Box::new(Ball::new(radius_m as f32)), Isometry3::identity()),
    }
}
