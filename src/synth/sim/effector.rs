//! The two embodiments as one mechanism: a kinematic palm that the script moves, and two
//! dynamic digits on prismatic joints driven by force-based position motors. The robot gripper
//! has box fingers; the human-hand stand-in has a capsule thumb and index, a palm and a forearm.
//! Grasping is physical for both: friction between the digits and the object is all that holds
//! it.
//!
//! Palm frame: origin at the tool centre point (TCP, midway between the digit pads at mid-pad
//! height), x the closing direction, z up. A digit's joint coordinate `s` is the distance of its
//! inner surface from the TCP, so the aperture (gap between the digits) is `s_left + s_right`.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, UnitVector3, Vector3};
use rapier3d::prelude::*;

use crate::scene::{Embodiment, GripperSpec, HandSpec, Scene};

/// Digit motor stiffness. With force-based motors this is N/m: at 3 kN/m a 2 cm position error
/// already asks for 60 N, so the squeeze saturates at `grip_force_n` once the digit stalls.
const DIGIT_STIFFNESS_N_PER_M: f64 = 3000.0;

/// Collider shape of one digit or palm part, in the palm frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PartShape {
    /// Half extents.
    Cuboid([f64; 3]),
    /// Capsule along the part's local z.
    Capsule { half_height_m: f64, radius_m: f64 },
}

/// A collider rigidly attached to the palm.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PalmPart {
    pub shape: PartShape,
    /// Pose in the palm frame.
    pub position_m: [f64; 3],
    /// Rotation about palm x (radians), to tilt a forearm.
    pub tilt_x_rad: f64,
}

/// Geometry and actuation of one embodiment, derived from its scene spec.
#[derive(Clone, Debug, PartialEq)]
pub struct EffectorGeometry {
    pub embodiment: Embodiment,
    pub palm_parts: Vec<PalmPart>,
    /// Shape of the left and right digit (local frame centred on the digit).
    pub digit_shapes: [PartShape; 2],
    /// Digit centre height above the TCP (palm z), per digit.
    pub digit_center_z_m: [f64; 2],
    /// Distance from a digit's inner surface to its centre along the closing axis.
    pub digit_half_thickness_m: f64,
    /// Height of the digit pads' lower end below the TCP.
    pub pad_half_length_m: f64,
    pub max_opening_m: f64,
    pub grip_force_n: f64,
    pub digit_friction: f64,
    pub digit_mass_kg: f64,
}

impl EffectorGeometry {
    /// The geometry of `embodiment` as the scene describes it.
    pub fn for_embodiment(scene: &Scene, embodiment: Embodiment) -> EffectorGeometry {
        match embodiment {
            Embodiment::Robot => EffectorGeometry::gripper(&scene.gripper),
            Embodiment::Human => EffectorGeometry::hand(&scene.hand),
        }
    }

    pub fn gripper(spec: &GripperSpec) -> EffectorGeometry {
        let half_length = 0.5 * spec.finger_length_m;
        let finger = PartShape::Cuboid([
            0.5 * spec.finger_thickness_m,
            0.5 * spec.finger_width_m,
            half_length,
        ]);
        let palm = PalmPart {
            shape: PartShape::Cuboid(spec.palm_size_m.map(|v| 0.5 * v)),
            position_m: [0.0, 0.0, half_length + 0.5 * spec.palm_size_m[2]],
            tilt_x_rad: 0.0,
        };
        EffectorGeometry {
            embodiment: Embodiment::Robot,
            palm_parts: vec![palm],
            digit_shapes: [finger, finger],
            digit_center_z_m: [0.0, 0.0],
            digit_half_thickness_m: 0.5 * spec.finger_thickness_m,
            pad_half_length_m: half_length,
            max_opening_m: spec.max_opening_m,
            grip_force_n: spec.grip_force_n,
            digit_friction: spec.finger_friction,
            digit_mass_kg: spec.finger_mass_kg,
        }
    }

    /// Thumb on the left (−x), index on the right (+x). Both tips sit at the same height; the
    /// pad is the shorter digit's length.
    pub fn hand(spec: &HandSpec) -> EffectorGeometry {
        let radius = spec.digit_radius_m;
        let pad_half = 0.5 * spec.thumb_length_m.min(spec.index_length_m);
        let digit = |length: f64| PartShape::Capsule {
            half_height_m: 0.5 * length - radius,
            radius_m: radius,
        };
        let longest = spec.thumb_length_m.max(spec.index_length_m);
        let palm_bottom = -pad_half + longest;
        let palm_half = spec.palm_size_m.map(|v| 0.5 * v);
        let palm_center_z = palm_bottom + palm_half[2];
        // The forearm leaves the back (+y) of the palm rising at 45 degrees.
        let tilt = std::f64::consts::FRAC_PI_4;
        let forearm_half = 0.5 * spec.forearm_length_m;
        let forearm = PalmPart {
            shape: PartShape::Capsule {
                half_height_m: (forearm_half - spec.forearm_radius_m).max(0.0),
                radius_m: spec.forearm_radius_m,
            },
            // The capsule's lower cap overlaps the palm's back edge, as a wrist would.
            position_m: [
                0.0,
                palm_half[1] - spec.forearm_radius_m + forearm_half * tilt.sin(),
                palm_center_z + forearm_half * tilt.cos(),
            ],
            // Rotating local z by +45 degrees about x tilts it towards −y; we want +y.
            tilt_x_rad: -tilt,
        };
        EffectorGeometry {
            embodiment: Embodiment::Human,
            palm_parts: vec![
                PalmPart {
                    shape: PartShape::Cuboid(palm_half),
                    position_m: [0.0, 0.0, palm_center_z],
                    tilt_x_rad: 0.0,
                },
                forearm,
            ],
            digit_shapes: [digit(spec.thumb_length_m), digit(spec.index_length_m)],
            digit_center_z_m: [
                -pad_half + 0.5 * spec.thumb_length_m,
                -pad_half + 0.5 * spec.index_length_m,
            ],
            digit_half_thickness_m: radius,
            pad_half_length_m: pad_half,
            max_opening_m: spec.max_opening_m,
            grip_force_n: spec.grip_force_n,
            digit_friction: spec.skin_friction,
            digit_mass_kg: spec.digit_mass_kg,
        }
    }

    /// Height of the palm's (and forearm's) lowest point above the TCP: a grasp must keep the
    /// object's top below it.
    pub fn palm_bottom_above_tcp_m(&self) -> f64 {
        self.palm_parts
            .iter()
            .map(|part| part.position_m[2] - part_half_z_m(part))
            .fold(f64::INFINITY, f64::min)
    }

    /// Height of the palm's (and forearm's) highest point above the TCP: where an arm's flange
    /// meets the gripper.
    pub fn palm_top_above_tcp_m(&self) -> f64 {
        self.palm_parts
            .iter()
            .map(|part| part.position_m[2] + part_half_z_m(part))
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// Height of the TCP above the fingertips.
    pub fn tcp_above_tips_m(&self) -> f64 {
        self.pad_half_length_m
    }

    /// How far inside a stalled digit its target must be for the motor to press with the full
    /// grip force.
    pub fn saturation_depth_m(&self) -> f64 {
        self.grip_force_n / DIGIT_STIFFNESS_N_PER_M
    }
}

/// Half extent along palm z of a part tilted about x.
fn part_half_z_m(part: &PalmPart) -> f64 {
    let (c, s) = (part.tilt_x_rad.cos().abs(), part.tilt_x_rad.sin().abs());
    match part.shape {
        PartShape::Cuboid(h) => c * h[2] + s * h[1],
        PartShape::Capsule {
            half_height_m,
            radius_m,
        } => c * half_height_m + radius_m,
    }
}

fn collider_for(shape: PartShape) -> ColliderBuilder {
    match shape {
        PartShape::Cuboid(half) => {
            ColliderBuilder::cuboid(half[0] as f32, half[1] as f32, half[2] as f32)
        }
        PartShape::Capsule {
            half_height_m,
            radius_m,
        } => ColliderBuilder::capsule_z(half_height_m as f32, radius_m as f32),
    }
}

/// One digit in the world.
#[derive(Clone, Copy, Debug)]
pub struct Digit {
    pub body: RigidBodyHandle,
    pub collider: ColliderHandle,
    pub joint: ImpulseJointHandle,
    /// −1 for the left digit, +1 for the right one.
    pub side: f64,
}

/// The embodiment's handles in a rapier world.
#[derive(Clone, Debug)]
pub struct Effector {
    pub geometry: EffectorGeometry,
    pub palm: RigidBodyHandle,
    pub palm_colliders: Vec<ColliderHandle>,
    pub digits: [Digit; 2],
}

impl Effector {
    /// Inserts the effector with its TCP at `tcp` and both digits open.
    pub fn insert(
        geometry: EffectorGeometry,
        tcp: Isometry3<f32>,
        bodies: &mut RigidBodySet,
        colliders: &mut ColliderSet,
        joints: &mut ImpulseJointSet,
    ) -> Effector {
        let palm = bodies.insert(RigidBodyBuilder::kinematic_position_based().pose(tcp));
        let palm_colliders = geometry
            .palm_parts
            .iter()
            .map(|part| {
                let local = Isometry3::from_parts(
                    Translation3::from(Vector3::from(part.position_m.map(|v| v as f32))),
                    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), part.tilt_x_rad as f32),
                );
                let collider = collider_for(part.shape)
                    .position(local)
                    .friction(geometry.digit_friction as f32)
                    .friction_combine_rule(CoefficientCombineRule::Min);
                colliders.insert_with_parent(collider, palm, bodies)
            })
            .collect();
        let half_open = 0.5 * geometry.max_opening_m;
        let digits = [0usize, 1].map(|i| {
            let side = if i == 0 { -1.0 } else { 1.0 };
            let center_local = Vector3::new(
                (side * (half_open + geometry.digit_half_thickness_m)) as f32,
                0.0,
                geometry.digit_center_z_m[i] as f32,
            );
            let world = tcp * Translation3::from(center_local);
            let body = bodies.insert(
                RigidBodyBuilder::dynamic()
                    .pose(world)
                    .can_sleep(false)
                    .additional_solver_iterations(4),
            );
            let collider = colliders.insert_with_parent(
                collider_for(geometry.digit_shapes[i])
                    .mass(geometry.digit_mass_kg as f32)
                    .friction(geometry.digit_friction as f32)
                    .friction_combine_rule(CoefficientCombineRule::Min),
                body,
                bodies,
            );
            let axis = UnitVector3::new_normalize(Vector3::new(side as f32, 0.0, 0.0));
            let joint = PrismaticJointBuilder::new(axis)
                .local_anchor1(Point3::new(0.0, 0.0, geometry.digit_center_z_m[i] as f32))
                .local_anchor2(Point3::new(
                    (-side * geometry.digit_half_thickness_m) as f32,
                    0.0,
                    0.0,
                ))
                .limits([0.0, half_open as f32])
                .motor_model(MotorModel::ForceBased)
                .motor_position(
                    half_open as f32,
                    DIGIT_STIFFNESS_N_PER_M as f32,
                    critical_damping(geometry.digit_mass_kg) as f32,
                )
                .motor_max_force(geometry.grip_force_n as f32)
                .contacts_enabled(false);
            let joint = joints.insert(palm, body, joint, true);
            Digit {
                body,
                collider,
                joint,
                side,
            }
        });
        Effector {
            geometry,
            palm,
            palm_colliders,
            digits,
        }
    }

    /// Sets each digit's motor target: its inner surface at `s_m[i]` from the TCP.
    pub fn set_digit_targets(&self, s_m: [f64; 2], joints: &mut ImpulseJointSet) {
        let damping = critical_damping(self.geometry.digit_mass_kg) as f32;
        for (digit, s_m) in self.digits.iter().zip(s_m) {
            if let Some(joint) = joints.get_mut(digit.joint, true) {
                joint.data.set_motor_position(
                    JointAxis::LinX,
                    s_m as f32,
                    DIGIT_STIFFNESS_N_PER_M as f32,
                    damping,
                );
            }
        }
    }

    /// Each digit's inner-surface distance from the TCP, measured from the bodies' poses.
    pub fn digit_openings_m(&self, bodies: &RigidBodySet) -> [f64; 2] {
        let palm = bodies[self.palm].position();
        self.digits.map(|digit| {
            let local =
                palm.inverse_transform_point(&Point3::from(*bodies[digit.body].translation()));
            digit.side * f64::from(local.x) - self.geometry.digit_half_thickness_m
        })
    }
}

fn critical_damping(mass_kg: f64) -> f64 {
    2.0 * (DIGIT_STIFFNESS_N_PER_M * mass_kg).sqrt()
}
