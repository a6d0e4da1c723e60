//! The rapier world of one demonstration: a static table, the dynamic target and distractors,
//! and one embodiment ([`effector`]). The script drives it through [`World::step`]; every step
//! appends a [`TickRecord`] of the physical state.
//!
//! Friction combines with the `Min` rule everywhere, so an object's friction is what limits its
//! grasp (digit pads are grippier than any object) and a near-zero-friction object really slips.
//! Dynamic bodies never sleep: kinematic bodies do not wake sleeping ones.

pub mod effector;
pub mod instance;
pub mod trace;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rapier3d::prelude::*;

pub use effector::{Effector, EffectorGeometry};
pub use instance::{ObjectInstance, SceneInstance, Shape};
pub use trace::{TickRecord, Trace, TraceContext, TraceDigest};

use crate::scene::Scene;
use crate::vocab::phase::Phase;

/// A contact point closer than this counts as touching.
pub const TOUCH_DISTANCE_M: f64 = 0.001;

/// Solver iterations per step; grasps need more than rapier's default of 4 to hold without
/// creeping.
const SOLVER_ITERATIONS: usize = 8;

/// Contact stiffness as a natural frequency. rapier's default (30 Hz) scales stiffness by mass,
/// which lets a 40 N squeeze push 50 g fingers centimetres into a light object; 500 Hz keeps
/// penetration under a millimetre.
const CONTACT_NATURAL_FREQUENCY_HZ: f32 = 500.0;
const CONTACT_DAMPING_RATIO: f32 = 1.0;

/// What the script asks of the world for one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Command {
    /// Where the TCP should be at the end of the step.
    pub tcp: Isometry3<f64>,
    /// Motor target of each digit's inner surface (distance from the TCP).
    pub digit_target_m: f64,
    /// Compliant digits: each is driven this far closer than it is, so two digits squeezing
    /// an object held off-centre press equally and a relaxing hand lets go without pushing it
    /// sideways; at 0, each holds where it is until `digit_target_m` opens past it. `None`:
    /// both follow `digit_target_m`.
    pub digit_yield_m: Option<f64>,
    pub intended: Phase,
}

/// A body with its single collider.
#[derive(Clone, Copy, Debug)]
pub struct Object {
    pub body: RigidBodyHandle,
    pub collider: ColliderHandle,
    /// For a sphere: its radius and the torque (N m) rolling resistance opposes its spin with
    /// while it touches the table.
    rolling: Option<(f64, f64)>,
}

pub struct World {
    gravity: Vector3<f32>,
    params: IntegrationParameters,
    pipeline: PhysicsPipeline,
    islands: IslandManager,
    broad_phase: DefaultBroadPhase,
    narrow_phase: NarrowPhase,
    bodies: RigidBodySet,
    colliders: ColliderSet,
    impulse_joints: ImpulseJointSet,
    multibody_joints: MultibodyJointSet,
    ccd: CCDSolver,
    table: ColliderHandle,
    target: Object,
    distractors: Vec<Object>,
    effector: Effector,
    context: TraceContext,
    time_s: f64,
    steps: u64,
}

fn f32_pose(pose: &Isometry3<f64>) -> Isometry3<f32> {
    pose.cast::<f32>()
}

fn object_collider(object: &ObjectInstance) -> ColliderBuilder {
    let builder = match object.shape {
        Shape::Box { size_m } => ColliderBuilder::cuboid(
            (0.5 * size_m[0]) as f32,
            (0.5 * size_m[1]) as f32,
            (0.5 * size_m[2]) as f32,
        ),
        // rapier's cylinder axis is local y; turn it to world z.
        Shape::Cylinder { radius_m, height_m } => {
            ColliderBuilder::cylinder((0.5 * height_m) as f32, radius_m as f32)
                .rotation(Vector3::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0))
        }
        Shape::Sphere { radius_m } => ColliderBuilder::ball(radius_m as f32),
    };
    builder
        .mass(object.mass_kg as f32)
        .friction(object.friction as f32)
        .friction_combine_rule(CoefficientCombineRule::Min)
}

fn insert_object(
    object: &ObjectInstance,
    bodies: &mut RigidBodySet,
    colliders: &mut ColliderSet,
) -> Object {
    let pose = Isometry3::from_parts(
        Translation3::from(Vector3::from(object.position_m).cast::<f32>()),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), object.yaw_rad as f32),
    );
    let body = bodies.insert(RigidBodyBuilder::dynamic().pose(pose).can_sleep(false));
    let collider = colliders.insert_with_parent(object_collider(object), body, bodies);
    let rolling = match object.shape {
        Shape::Sphere { radius_m } => Some((
            radius_m,
            object.rolling_resistance
                * object.mass_kg
                * crate::synth::sim::trace::GRAVITY_MPS2
                * radius_m,
        )),
        _ => None,
    };
    Object {
        body,
        collider,
        rolling,
    }
}

impl World {
    /// Builds the world for one layout and embodiment geometry, TCP at `tcp_start`, digits open.
    pub fn new(
        scene: &Scene,
        layout: &SceneInstance,
        geometry: EffectorGeometry,
        tcp_start: Isometry3<f64>,
    ) -> World {
        let embodiment = geometry.embodiment;
        let mut bodies = RigidBodySet::new();
        let mut colliders = ColliderSet::new();
        let mut impulse_joints = ImpulseJointSet::new();
        let table_spec = &scene.table;
        let table = colliders.insert(
            ColliderBuilder::cuboid(
                (0.5 * table_spec.size_m[0]) as f32,
                (0.5 * table_spec.size_m[1]) as f32,
                (0.5 * table_spec.thickness_m) as f32,
            )
            .translation(Vector3::new(
                0.0,
                0.0,
                (table_spec.height_m - 0.5 * table_spec.thickness_m) as f32,
            ))
            .friction(table_spec.friction as f32)
            .friction_combine_rule(CoefficientCombineRule::Min),
        );
        let target = insert_object(&layout.target, &mut bodies, &mut colliders);
        let distractors = layout
            .distractors
            .iter()
            .map(|object| insert_object(object, &mut bodies, &mut colliders))
            .collect();
        let effector = Effector::insert(
            geometry,
            f32_pose(&tcp_start),
            &mut bodies,
            &mut colliders,
            &mut impulse_joints,
        );
        let params = IntegrationParameters {
            dt: scene.dt_s() as f32,
            num_solver_iterations: SOLVER_ITERATIONS,
            friction_model: FrictionModel::Coulomb,
            contact_softness: SpringCoefficients::new(
                CONTACT_NATURAL_FREQUENCY_HZ,
                CONTACT_DAMPING_RATIO,
            ),
            ..IntegrationParameters::default()
        };
        let context = TraceContext {
            embodiment,
            dt_s: scene.dt_s(),
            ticks_per_frame: scene.ticks_per_frame(),
            table_top_m: table_spec.height_m,
            object_rest_center_z_m: layout.target.position_m[2],
            object_footprint_radius_m: layout.target.shape.footprint_radius_m(),
            max_opening_m: scene.max_opening_m(embodiment),
            place_region: layout.place_region(scene),
        };
        World {
            gravity: Vector3::new(0.0, 0.0, -9.81),
            params,
            pipeline: PhysicsPipeline::new(),
            islands: IslandManager::new(),
            broad_phase: DefaultBroadPhase::new(),
            narrow_phase: NarrowPhase::new(),
            bodies,
            colliders,
            impulse_joints,
            multibody_joints: MultibodyJointSet::new(),
            ccd: CCDSolver::new(),
            table,
            target,
            distractors,
            effector,
            context,
            time_s: 0.0,
            steps: 0,
        }
    }

    pub fn context(&self) -> &TraceContext {
        &self.context
    }

    /// Physics steps taken so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Lets the objects settle on the table with the effector held still, before recording.
    pub fn settle(&mut self, duration_s: f64) {
        let tcp = *self.bodies[self.effector.palm].position();
        let steps = (duration_s / self.context.dt_s).round() as usize;
        for _ in 0..steps {
            self.bodies[self.effector.palm].set_next_kinematic_position(tcp);
            self.physics_step();
        }
    }

    /// Rolling resistance: a sphere touching the table loses spin as if a torque of
    /// `rolling_resistance m g r` opposed it (never reversing it).
    fn resist_rolling(&mut self) {
        let dt = self.context.dt_s;
        for object in std::iter::once(&self.target).chain(&self.distractors) {
            let Some((radius_m, torque_nm)) = object.rolling else {
                continue;
            };
            if !self.touches(object.collider, self.table) {
                continue;
            }
            let body = &mut self.bodies[object.body];
            let spin = body.angvel().cast::<f64>();
            let speed = spin.norm();
            if speed == 0.0 {
                continue;
            }
            // Solid sphere: I = 2/5 m r^2.
            let inertia = 0.4 * f64::from(body.mass()) * radius_m * radius_m;
            let impulse = (torque_nm * dt).min(inertia * speed);
            body.apply_torque_impulse((-spin / speed * impulse).cast::<f32>(), true);
        }
    }

    fn physics_step(&mut self) {
        self.resist_rolling();
        self.pipeline.step(
            &self.gravity,
            &self.params,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.impulse_joints,
            &mut self.multibody_joints,
            &mut self.ccd,
            &(),
            &(),
        );
        self.steps += 1;
    }

    /// Applies a command, advances one tick and records the resulting state.
    pub fn step(&mut self, command: &Command) -> TickRecord {
        self.bodies[self.effector.palm].set_next_kinematic_position(f32_pose(&command.tcp));
        let targets = match command.digit_yield_m {
            Some(depth) => {
                let openings = self.effector.digit_openings_m(&self.bodies);
                openings.map(|s| {
                    if depth > 0.0 {
                        s - depth
                    } else {
                        command.digit_target_m.max(s)
                    }
                })
            }
            None => [command.digit_target_m; 2],
        };
        self.effector
            .set_digit_targets(targets, &mut self.impulse_joints);
        self.physics_step();
        self.time_s += self.context.dt_s;
        self.record(command)
    }

    /// Closest contact distance and summed normal impulse between two colliders.
    fn contact(&self, a: ColliderHandle, b: ColliderHandle) -> (f64, f64) {
        let Some(pair) = self.narrow_phase.contact_pair(a, b) else {
            return (f64::INFINITY, 0.0);
        };
        let mut closest = f64::INFINITY;
        let mut impulse = 0.0;
        for manifold in &pair.manifolds {
            for point in &manifold.points {
                closest = closest.min(f64::from(point.dist));
                impulse += f64::from(point.data.impulse);
            }
        }
        (closest, impulse)
    }

    fn touches(&self, a: ColliderHandle, b: ColliderHandle) -> bool {
        self.contact(a, b).0 <= TOUCH_DISTANCE_M
    }

    fn record(&self, command: &Command) -> TickRecord {
        let palm = &self.bodies[self.effector.palm];
        let object = &self.bodies[self.target.body];
        let mut grip_impulse = 0.0;
        let digit_touch = self.effector.digits.map(|digit| {
            let (distance, impulse) = self.contact(digit.collider, self.target.collider);
            grip_impulse += impulse;
            distance <= TOUCH_DISTANCE_M
        });
        let vec3 = |v: &Vector3<f32>| [v.x, v.y, v.z].map(f64::from);
        let quat = |q: &UnitQuaternion<f32>| [q.w, q.i, q.j, q.k].map(f64::from);
        let openings = self.effector.digit_openings_m(&self.bodies);
        TickRecord {
            time_s: self.time_s,
            effector_position_m: vec3(palm.translation()),
            effector_rotation_wxyz: quat(palm.rotation()),
            effector_velocity_mps: vec3(palm.linvel()),
            aperture_m: openings[0] + openings[1],
            digit_openings_m: openings,
            digit_target_m: command.digit_target_m,
            digit_touch,
            grip_force_n: grip_impulse / self.context.dt_s,
            object_position_m: vec3(object.translation()),
            object_rotation_wxyz: quat(object.rotation()),
            object_velocity_mps: vec3(object.linvel()),
            object_angular_velocity_radps: vec3(object.angvel()),
            object_on_table: self.touches(self.target.collider, self.table),
            object_on_distractor: self
                .distractors
                .iter()
                .any(|d| self.touches(self.target.collider, d.collider)),
            distractor_poses: self
                .distractors
                .iter()
                .map(|d| {
                    let body = &self.bodies[d.body];
                    (vec3(body.translation()), quat(body.rotation()))
                })
                .collect(),
            intended: command.intended,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rolling_ball_slows_at_five_sevenths_of_its_rolling_resistance_times_g() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/pick_place.toml");
        let scene = Scene::load(&path).unwrap();
        let mut layout = SceneInstance::sample(&scene, 3);
        let radius_m = 0.025;
        let table_top = scene.table.height_m;
        layout.target.shape = Shape::Sphere { radius_m };
        layout.target.position_m = [-0.3, -0.2, table_top + radius_m];
        layout.target.rolling_resistance = 0.01;
        layout.distractors.clear();
        let geometry = EffectorGeometry::for_embodiment(&scene, crate::scene::Embodiment::Robot);
        let tcp = Isometry3::translation(0.3, 0.3, table_top + 0.3);
        let mut world = World::new(&scene, &layout, geometry, tcp);
        world.settle(0.2);
        // Roll it along +x at 0.3 m/s without slipping.
        let v0 = 0.3;
        let body = &mut world.bodies[world.target.body];
        body.set_linvel(Vector3::new(v0 as f32, 0.0, 0.0), true);
        body.set_angvel(Vector3::new(0.0, (v0 / radius_m) as f32, 0.0), true);
        let hold = Command {
            tcp,
            digit_target_m: 0.04,
            digit_yield_m: None,
            intended: Phase::Nothing,
        };
        let dt = world.context.dt_s;
        let (t1, t2) = (0.5, 2.0);
        let mut speeds = Vec::new();
        let mut t = 0.0;
        while t < t2 + 1e-9 {
            let record = world.step(&hold);
            t += dt;
            speeds.push((t, record.object_velocity_mps[0]));
        }
        let at = |time: f64| {
            speeds
                .iter()
                .min_by(|a, b| (a.0 - time).abs().total_cmp(&(b.0 - time).abs()))
                .unwrap()
                .1
        };
        // Rolling without slipping under a resisting torque C m g r: a = 5/7 C g.
        let measured = (at(t1) - at(t2)) / (t2 - t1);
        let expected = 5.0 / 7.0 * 0.01 * crate::synth::sim::trace::GRAVITY_MPS2;
        assert!(
            (measured / expected - 1.0).abs() < 0.1,
            "deceleration {measured} m/s^2, expected {expected}"
        );
    }
}
