//! Inverse kinematics by damped least squares, and an arm placed in the world that follows a
//! TCP path.
//!
//! Each iteration takes the 6-D error (position; rotation as the axis-angle of
//! `R_target R^-1`, weighted by a length so both are in metres), the geometric Jacobian J and
//! `dq = J^T (J J^T + lambda^2 I)^-1 e`, plus the redundant joint's motion towards the rest
//! posture projected into J's null space (`(I - J^+ J) k (q_rest - q)`), the step capped per
//! joint and the result clamped to the joint limits. Following a path, each frame starts from the
//! previous frame's solution, so the arm moves continuously and never flips between equivalent
//! postures.

use std::path::PathBuf;
use std::sync::Arc;

use nalgebra::{DMatrix, DVector, Isometry3, Translation3, UnitQuaternion, Vector3};

use super::{ArmError, ArmModel};
use crate::scene::Scene;
use crate::synth::sim::effector::EffectorGeometry;

/// Solver settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IkOptions {
    pub max_iterations: usize,
    /// Converged below both.
    pub position_tolerance_m: f64,
    pub rotation_tolerance_rad: f64,
    /// A frame of [`Arm::follow`] is unreachable above either.
    pub accept_position_m: f64,
    pub accept_rotation_rad: f64,
    /// Damping of the least-squares step.
    pub damping: f64,
    /// Metres per radian of rotation error in the stacked error.
    pub rotation_weight_m: f64,
    /// Null-space pull towards the rest posture, per iteration.
    pub rest_gain: f64,
    /// Largest change of one joint per iteration.
    pub max_step_rad: f64,
}

impl Default for IkOptions {
    fn default() -> IkOptions {
        IkOptions {
            max_iterations: 200,
            position_tolerance_m: 1e-6,
            rotation_tolerance_rad: 1e-5,
            accept_position_m: 1e-3,
            accept_rotation_rad: 1f64.to_radians(),
            damping: 0.01,
            rotation_weight_m: 0.2,
            rest_gain: 0.05,
            max_step_rad: 0.2,
        }
    }
}

/// The result of one solve: the closest posture found and how far its TCP is from the target.
#[derive(Clone, Debug, PartialEq)]
pub struct IkSolution {
    pub q_rad: Vec<f64>,
    pub position_error_m: f64,
    pub rotation_error_rad: f64,
    pub iterations: usize,
}

/// An arm placed in the world with a tool on its flange.
#[derive(Clone, Debug, PartialEq)]
pub struct Arm {
    pub model: Arc<ArmModel>,
    /// World pose of the URDF's root link.
    pub base: Isometry3<f64>,
    /// Flange -> TCP (the TCP frame in RH20T's axes: z along the approach): the coupling, then
    /// the gripper's palm down to the TCP.
    pub flange_to_tcp: Isometry3<f64>,
    /// The coupling between the flange and the palm, along the approach.
    pub mount_length_m: f64,
    /// Where the redundancy is pulled and where a path's first solve starts.
    pub rest_rad: Vec<f64>,
    /// Where the arm parks when it is not used (human demonstrations).
    pub park_rad: Vec<f64>,
    pub options: IkOptions,
}

/// Postures along a TCP path and how closely they follow it.
#[derive(Clone, Debug, PartialEq)]
pub struct ArmPath {
    /// One posture per TCP pose.
    pub q_rad: Vec<Vec<f64>>,
    /// Largest TCP errors over the path.
    pub worst_position_error_m: f64,
    pub worst_rotation_error_rad: f64,
    /// The first frame beyond the accept tolerances, if any.
    pub first_unreachable: Option<usize>,
}

impl Arm {
    /// The scene's arm (`[robot]`) with the gripper on its flange: the TCP sits the palm's
    /// height beyond the flange along the approach. `None` for a scene without an arm.
    pub fn for_scene(scene: &Scene) -> Result<Option<Arm>, ArmError> {
        let Some(spec) = &scene.robot else {
            return Ok(None);
        };
        let model = match (&spec.model, &spec.urdf) {
            (_, Some(urdf)) => ArmModel::load(urdf, &spec.flange_link)?,
            (Some(name), None) => ArmModel::builtin(name, &spec.flange_link)?,
            (None, None) => {
                return Err(ArmError::Urdf {
                    path: PathBuf::from("robot"),
                    message: "neither robot.model nor robot.urdf is given".into(),
                });
            }
        };
        let park = spec.park_rad.as_ref().unwrap_or(&spec.rest_rad);
        for (field, posture) in [("robot.rest_rad", &spec.rest_rad), ("robot.park_rad", park)] {
            if posture.len() != model.dof() {
                return Err(ArmError::BadPosture {
                    field,
                    message: format!(
                        "{} angles for the {} joints of {}",
                        posture.len(),
                        model.dof(),
                        model.source.display()
                    ),
                });
            }
            for (joint, &v) in model.joints.iter().zip(posture) {
                if v < joint.lower_rad || v > joint.upper_rad {
                    return Err(ArmError::BadPosture {
                        field,
                        message: format!(
                            "{v} rad for {} is outside its limits [{}, {}]",
                            joint.name, joint.lower_rad, joint.upper_rad
                        ),
                    });
                }
            }
        }
        let geometry = EffectorGeometry::gripper(&scene.gripper);
        let base = Isometry3::from_parts(
            Translation3::from(Vector3::from(spec.base_m)),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), spec.base_yaw_rad),
        );
        Ok(Some(Arm {
            model: Arc::new(model),
            base,
            flange_to_tcp: Isometry3::translation(
                0.0,
                0.0,
                spec.mount_length_m + geometry.palm_top_above_tcp_m(),
            ),
            mount_length_m: spec.mount_length_m,
            rest_rad: spec.rest_rad.clone(),
            park_rad: park.clone(),
            options: IkOptions::default(),
        }))
    }

    /// The flange in the world at posture `q` (its z along the approach, into the gripper).
    pub fn flange(&self, q: &[f64]) -> Result<Isometry3<f64>, ArmError> {
        Ok(self.base * self.model.tip(q)?)
    }

    /// The TCP in the world at posture `q`.
    pub fn tcp(&self, q: &[f64]) -> Result<Isometry3<f64>, ArmError> {
        Ok(self.base * self.model.tip(q)? * self.flange_to_tcp)
    }

    /// World pose of every link visual at `q`, in `model.visuals` order.
    pub fn visual_poses(&self, q: &[f64]) -> Result<Vec<Isometry3<f64>>, ArmError> {
        Ok(self
            .model
            .visual_poses(q)?
            .into_iter()
            .map(|p| self.base * p)
            .collect())
    }

    fn clamp(&self, q: &mut [f64]) {
        for (v, joint) in q.iter_mut().zip(&self.model.joints) {
            *v = v.clamp(joint.lower_rad, joint.upper_rad);
        }
    }

    /// Damped-least-squares IK for a world TCP pose, starting from `seed`.
    pub fn solve(&self, tcp_world: &Isometry3<f64>, seed: &[f64]) -> Result<IkSolution, ArmError> {
        let model = &self.model;
        let n = model.dof();
        if seed.len() != n {
            return Err(ArmError::JointCount {
                expected: n,
                got: seed.len(),
            });
        }
        let o = &self.options;
        let target = self.base.inverse() * tcp_world * self.flange_to_tcp.inverse();
        let mut q = seed.to_vec();
        self.clamp(&mut q);
        let mut iterations = 0;
        loop {
            let frames = model.frames(&q)?;
            let tip = frames[n] * model.tail;
            let p = tip.translation.vector;
            let e_p = target.translation.vector - p;
            let e_r = (target.rotation * tip.rotation.inverse()).scaled_axis();
            let (position_error_m, rotation_error_rad) = (e_p.norm(), e_r.norm());
            if (position_error_m <= o.position_tolerance_m
                && rotation_error_rad <= o.rotation_tolerance_rad)
                || iterations >= o.max_iterations
            {
                return Ok(IkSolution {
                    q_rad: q,
                    position_error_m,
                    rotation_error_rad,
                    iterations,
                });
            }
            iterations += 1;
            let w = o.rotation_weight_m;
            let mut jacobian = DMatrix::<f64>::zeros(6, n);
            for (i, joint) in model.joints.iter().enumerate() {
                let frame = &frames[i + 1];
                let axis: Vector3<f64> = frame.rotation * joint.axis.into_inner();
                let linear = axis.cross(&(p - frame.translation.vector));
                for k in 0..3 {
                    jacobian[(k, i)] = linear[k];
                    jacobian[(3 + k, i)] = w * axis[k];
                }
            }
            let error =
                DVector::from_iterator(6, e_p.iter().copied().chain(e_r.iter().map(|v| w * v)));
            let jt = jacobian.transpose();
            let gram = &jacobian * &jt + DMatrix::<f64>::identity(6, 6) * (o.damping * o.damping);
            let Some(inverse) = gram.try_inverse() else {
                return Ok(IkSolution {
                    q_rad: q,
                    position_error_m,
                    rotation_error_rad,
                    iterations,
                });
            };
            let pseudo = &jt * inverse;
            let mut dq = &pseudo * &error;
            let rest = DVector::from_iterator(
                n,
                self.rest_rad
                    .iter()
                    .zip(&q)
                    .map(|(r, v)| o.rest_gain * (r - v)),
            );
            let null = DMatrix::<f64>::identity(n, n) - &pseudo * &jacobian;
            dq += null * rest;
            let largest = dq.amax();
            if largest > o.max_step_rad {
                dq *= o.max_step_rad / largest;
            }
            for (v, d) in q.iter_mut().zip(dq.iter()) {
                *v += d;
            }
            self.clamp(&mut q);
        }
    }

    /// Postures following `tcps` (world, one per frame): the first solve starts at the rest
    /// posture, each later one at the previous solution.
    pub fn follow(&self, tcps: &[Isometry3<f64>]) -> Result<ArmPath, ArmError> {
        let o = &self.options;
        let mut path = ArmPath {
            q_rad: Vec::with_capacity(tcps.len()),
            worst_position_error_m: 0.0,
            worst_rotation_error_rad: 0.0,
            first_unreachable: None,
        };
        let mut seed = self.rest_rad.clone();
        for (frame, tcp) in tcps.iter().enumerate() {
            let solution = self.solve(tcp, &seed)?;
            path.worst_position_error_m =
                path.worst_position_error_m.max(solution.position_error_m);
            path.worst_rotation_error_rad = path
                .worst_rotation_error_rad
                .max(solution.rotation_error_rad);
            if path.first_unreachable.is_none()
                && (solution.position_error_m > o.accept_position_m
                    || solution.rotation_error_rad > o.accept_rotation_rad)
            {
                path.first_unreachable = Some(frame);
            }
            seed.clone_from(&solution.q_rad);
            path.q_rad.push(solution.q_rad);
        }
        Ok(path)
    }
}
