//! An articulated robot arm from a URDF (RH20T's Flexiv Rizon 4 by default): the kinematic chain
//! from the root link to the flange, forward kinematics, the geometric Jacobian and inverse
//! kinematics by damped least squares, and an arm that follows a TCP path frame by frame.
//!
//! The arm is kinematic: it is posed from the scripted TCP (the gripper on its flange is what
//! the physics moves) and drawn, and its joint angles are recorded (`transformed/joint.npy`).
//! Physics level; no rendering here ([`mesh`] reads the link meshes for whoever draws them).

pub mod ik;
pub mod mesh;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};

pub use ik::{Arm, ArmPath, IkOptions, IkSolution};

/// Why an arm could not be loaded or posed.
#[derive(Debug, thiserror::Error)]
pub enum ArmError {
    #[error("{path}: cannot read the URDF: {message}")]
    Urdf { path: PathBuf, message: String },
    #[error("{path}: no link named {link:?} (links: {known})")]
    NoLink {
        path: PathBuf,
        link: String,
        known: String,
    },
    #[error(
        "{path}: joint {joint:?} is {kind}; only revolute, continuous and fixed joints are supported"
    )]
    UnsupportedJoint {
        path: PathBuf,
        joint: String,
        kind: String,
    },
    #[error("{path}: joint {joint:?} has lower limit {lower} above its upper limit {upper}")]
    BadLimits {
        path: PathBuf,
        joint: String,
        lower: f64,
        upper: f64,
    },
    #[error("{path}: joint {joint:?} has a zero axis")]
    ZeroAxis { path: PathBuf, joint: String },
    #[error("{path}: the chain to {link:?} has no movable joint")]
    NoJoints { path: PathBuf, link: String },
    #[error(
        "{path}: link {link:?} has a visual that is not a mesh ({kind}); only mesh visuals are drawn"
    )]
    UnsupportedVisual {
        path: PathBuf,
        link: String,
        kind: String,
    },
    #[error("{path}: cannot read the mesh: {message}")]
    Mesh { path: PathBuf, message: String },
    #[error("{field}: {message}")]
    BadPosture {
        field: &'static str,
        message: String,
    },
    #[error("expected {expected} joint values, got {got}")]
    JointCount { expected: usize, got: usize },
}

/// One movable (revolute or continuous) joint of the chain.
#[derive(Clone, Debug, PartialEq)]
pub struct ArmJoint {
    pub name: String,
    /// Rotation axis in the joint's frame.
    pub axis: Unit<Vector3<f64>>,
    /// Limits (infinite for a continuous joint).
    pub lower_rad: f64,
    pub upper_rad: f64,
    /// The URDF's velocity limit (infinite when it gives none).
    pub max_speed_radps: f64,
}

/// Where a link mesh's bytes come from.
#[derive(Clone, Debug, PartialEq)]
pub enum MeshSource {
    File(PathBuf),
    /// A mesh shipped inside the binary (a built-in robot), by its URDF file name.
    Builtin {
        name: String,
        bytes: &'static [u8],
    },
}

impl MeshSource {
    /// A name for messages.
    pub fn describe(&self) -> String {
        match self {
            MeshSource::File(path) => path.display().to_string(),
            MeshSource::Builtin { name, .. } => format!("(built in) {name}"),
        }
    }
}

/// The built-in robots' files: URDF text and meshes by the names the URDF uses.
struct BuiltinRobot {
    name: &'static str,
    urdf: &'static str,
    meshes: &'static [(&'static str, &'static [u8])],
}

macro_rules! rizon_mesh {
    ($file:literal) => {
        (
            concat!("graphics/", $file),
            include_bytes!(concat!("../../../assets/flexiv_rizon4/graphics/", $file)) as &[u8],
        )
    };
}

/// RH20T's Flexiv Rizon 4 (`assets/flexiv_rizon4/`, MIT, the RH20T authors).
const BUILTIN: &[BuiltinRobot] = &[BuiltinRobot {
    name: "flexiv_rizon4",
    urdf: include_str!("../../../assets/flexiv_rizon4/flexiv_rizon4.urdf"),
    meshes: &[
        rizon_mesh!("link0_body.stl"),
        rizon_mesh!("link1_assemble.stl"),
        rizon_mesh!("link2_assemble.stl"),
        rizon_mesh!("link3_assemble.stl"),
        rizon_mesh!("link4_assemble.stl"),
        rizon_mesh!("link5_assemble.stl"),
        rizon_mesh!("link6_assemble.stl"),
        rizon_mesh!("link7_assemble.stl"),
    ],
}];

/// A mesh drawn on one frame of the chain.
#[derive(Clone, Debug, PartialEq)]
pub struct LinkVisual {
    pub link: String,
    /// Which chain frame the mesh rides on: 0 is the root link, i the frame after joint i.
    pub frame: usize,
    /// Chain frame -> mesh frame (fixed joints and the visual's origin folded in).
    pub offset: Isometry3<f64>,
    pub mesh: MeshSource,
    pub scale: [f64; 3],
}

/// The kinematic chain of a URDF from its root link to a tip link.
#[derive(Clone, Debug, PartialEq)]
pub struct ArmModel {
    pub name: String,
    pub source: PathBuf,
    pub joints: Vec<ArmJoint>,
    /// Fixed transform from the previous movable joint's frame (or the root) to each movable
    /// joint's frame at zero angle.
    segments: Vec<Isometry3<f64>>,
    /// Last movable joint's frame -> tip link.
    tail: Isometry3<f64>,
    pub visuals: Vec<LinkVisual>,
}

fn urdf_pose(pose: &urdf_rs::Pose) -> Isometry3<f64> {
    let [r, p, y] = pose.rpy.0;
    Isometry3::from_parts(
        Translation3::new(pose.xyz[0], pose.xyz[1], pose.xyz[2]),
        UnitQuaternion::from_euler_angles(r, p, y),
    )
}

impl ArmModel {
    /// Reads `path` and builds the chain from its root to `tip_link`. Mesh file names are
    /// resolved against the URDF's folder (`package://` prefixes are refused by name).
    pub fn load(path: &Path, tip_link: &str) -> Result<ArmModel, ArmError> {
        let text = std::fs::read_to_string(path).map_err(|e| ArmError::Urdf {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let robot = urdf_rs::read_from_string(&text).map_err(|e| ArmError::Urdf {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let base_dir = path.parent().unwrap_or(Path::new("."));
        ArmModel::from_robot(&robot, path, tip_link, &|name| {
            Some(MeshSource::File(base_dir.join(name)))
        })
    }

    /// A robot shipped inside alignsim (`scene::BUILTIN_ROBOTS`).
    pub fn builtin(name: &str, tip_link: &str) -> Result<ArmModel, ArmError> {
        let path = PathBuf::from(format!("(built in) {name}.urdf"));
        let Some(robot) = BUILTIN.iter().find(|r| r.name == name) else {
            return Err(ArmError::Urdf {
                path,
                message: format!(
                    "no built-in robot {name:?} (built in: {})",
                    BUILTIN
                        .iter()
                        .map(|r| r.name)
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            });
        };
        let parsed = urdf_rs::read_from_string(robot.urdf).map_err(|e| ArmError::Urdf {
            path: path.clone(),
            message: e.to_string(),
        })?;
        ArmModel::from_robot(&parsed, &path, tip_link, &|file| {
            robot
                .meshes
                .iter()
                .find(|(n, _)| *n == file)
                .map(|(n, bytes)| MeshSource::Builtin {
                    name: n.to_string(),
                    bytes,
                })
        })
    }

    fn from_robot(
        robot: &urdf_rs::Robot,
        path: &Path,
        tip_link: &str,
        resolve: &dyn Fn(&str) -> Option<MeshSource>,
    ) -> Result<ArmModel, ArmError> {
        let err_path = || path.to_path_buf();
        let links: BTreeMap<&str, &urdf_rs::Link> =
            robot.links.iter().map(|l| (l.name.as_str(), l)).collect();
        if !links.contains_key(tip_link) {
            return Err(ArmError::NoLink {
                path: err_path(),
                link: tip_link.to_string(),
                known: links.keys().copied().collect::<Vec<_>>().join(", "),
            });
        }
        let parent_joint: BTreeMap<&str, &urdf_rs::Joint> = robot
            .joints
            .iter()
            .map(|j| (j.child.link.as_str(), j))
            .collect();
        // Walk up from the tip to the root, then run the chain root first.
        let mut chain = Vec::new();
        let mut link = tip_link;
        while let Some(joint) = parent_joint.get(link) {
            chain.push(*joint);
            link = joint.parent.link.as_str();
            if chain.len() > robot.joints.len() {
                return Err(ArmError::Urdf {
                    path: err_path(),
                    message: "the joints form a cycle".into(),
                });
            }
        }
        chain.reverse();
        let root = link;

        let mut joints = Vec::new();
        let mut segments = Vec::new();
        let mut visuals = Vec::new();
        let mut pending = Isometry3::identity();
        let mut add_visuals = |name: &str, frame: usize, offset: &Isometry3<f64>| {
            let Some(link) = links.get(name) else {
                return Err(ArmError::NoLink {
                    path: err_path(),
                    link: name.to_string(),
                    known: String::new(),
                });
            };
            for visual in &link.visual {
                let urdf_rs::Geometry::Mesh { filename, scale } = &visual.geometry else {
                    return Err(ArmError::UnsupportedVisual {
                        path: err_path(),
                        link: name.to_string(),
                        kind: format!("{:?}", visual.geometry),
                    });
                };
                if filename.contains("://") {
                    return Err(ArmError::Mesh {
                        path: PathBuf::from(filename),
                        message: "only file names relative to the URDF are supported".into(),
                    });
                }
                let mesh = resolve(filename).ok_or_else(|| ArmError::Mesh {
                    path: PathBuf::from(filename),
                    message: "not among the built-in robot's meshes".into(),
                })?;
                visuals.push(LinkVisual {
                    link: name.to_string(),
                    frame,
                    offset: offset * urdf_pose(&visual.origin),
                    mesh,
                    scale: scale.map(|s| s.0).unwrap_or([1.0; 3]),
                });
            }
            Ok(())
        };
        add_visuals(root, 0, &Isometry3::identity())?;
        for joint in chain {
            let origin = urdf_pose(&joint.origin);
            match joint.joint_type {
                urdf_rs::JointType::Fixed => pending *= origin,
                urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => {
                    let axis = Vector3::from(joint.axis.xyz.0);
                    let axis = Unit::try_new(axis, 1e-12).ok_or_else(|| ArmError::ZeroAxis {
                        path: err_path(),
                        joint: joint.name.clone(),
                    })?;
                    let (lower, upper) = if joint.joint_type == urdf_rs::JointType::Continuous {
                        (f64::NEG_INFINITY, f64::INFINITY)
                    } else {
                        (joint.limit.lower, joint.limit.upper)
                    };
                    if lower > upper || lower.is_nan() || upper.is_nan() {
                        return Err(ArmError::BadLimits {
                            path: err_path(),
                            joint: joint.name.clone(),
                            lower,
                            upper,
                        });
                    }
                    let velocity = joint.limit.velocity;
                    joints.push(ArmJoint {
                        name: joint.name.clone(),
                        axis,
                        lower_rad: lower,
                        upper_rad: upper,
                        max_speed_radps: if velocity > 0.0 {
                            velocity
                        } else {
                            f64::INFINITY
                        },
                    });
                    segments.push(pending * origin);
                    pending = Isometry3::identity();
                }
                ref other => {
                    return Err(ArmError::UnsupportedJoint {
                        path: err_path(),
                        joint: joint.name.clone(),
                        kind: format!("{other:?}").to_lowercase(),
                    });
                }
            }
            add_visuals(&joint.child.link, joints.len(), &pending)?;
        }
        if joints.is_empty() {
            return Err(ArmError::NoJoints {
                path: err_path(),
                link: tip_link.to_string(),
            });
        }
        Ok(ArmModel {
            name: robot.name.clone(),
            source: path.to_path_buf(),
            joints,
            segments,
            tail: pending,
            visuals,
        })
    }

    /// Degrees of freedom.
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    fn check(&self, q: &[f64]) -> Result<(), ArmError> {
        if q.len() != self.dof() {
            return Err(ArmError::JointCount {
                expected: self.dof(),
                got: q.len(),
            });
        }
        Ok(())
    }

    /// Chain frames in the root frame: `[root, after joint 1, ..., after joint n]`.
    pub fn frames(&self, q: &[f64]) -> Result<Vec<Isometry3<f64>>, ArmError> {
        self.check(q)?;
        let mut frames = Vec::with_capacity(self.dof() + 1);
        let mut current = Isometry3::identity();
        frames.push(current);
        for ((joint, segment), &angle) in self.joints.iter().zip(&self.segments).zip(q) {
            current = current
                * segment
                * Isometry3::from_parts(
                    Translation3::identity(),
                    UnitQuaternion::from_axis_angle(&joint.axis, angle),
                );
            frames.push(current);
        }
        Ok(frames)
    }

    /// The tip link (flange) in the root frame.
    pub fn tip(&self, q: &[f64]) -> Result<Isometry3<f64>, ArmError> {
        Ok(self.frames(q)?.last().expect("root frame") * self.tail)
    }

    /// Every visual's pose in the root frame, in `visuals` order.
    pub fn visual_poses(&self, q: &[f64]) -> Result<Vec<Isometry3<f64>>, ArmError> {
        let frames = self.frames(q)?;
        Ok(self
            .visuals
            .iter()
            .map(|v| frames[v.frame] * v.offset)
            .collect())
    }

    /// Whether `q` is within every joint's limits (to `tolerance_rad`).
    pub fn within_limits(&self, q: &[f64], tolerance_rad: f64) -> bool {
        q.len() == self.dof()
            && self
                .joints
                .iter()
                .zip(q)
                .all(|(j, &v)| v >= j.lower_rad - tolerance_rad && v <= j.upper_rad + tolerance_rad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rizon() -> ArmModel {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/flexiv_rizon4/flexiv_rizon4.urdf");
        let from_file = ArmModel::load(&path, "flange").unwrap();
        let builtin = ArmModel::builtin("flexiv_rizon4", "flange").unwrap();
        assert_eq!(from_file.joints, builtin.joints);
        builtin
    }

    /// Flange poses computed by hand from the URDF's joint origins (a separate NumPy chain of
    /// 4x4 matrices, `Rz Ry Rx` for rpy): at zero the arm stands up; at Flexiv's home posture
    /// [0, -40, 0, 90, 0, 40, 0] degrees the flange points down 0.687 m in front of the base.
    #[test]
    fn the_rizon_chain_matches_hand_computed_flange_poses() {
        let arm = rizon();
        assert_eq!(arm.dof(), 7);
        assert_eq!(arm.visuals.len(), 8);
        let zero = arm.tip(&[0.0; 7]).unwrap();
        let t = zero.translation.vector;
        // The URDF's half turns are 3.1415927, not pi: 1e-8 m of difference.
        assert!((t - Vector3::new(0.129, -0.11, 1.255)).norm() < 1e-6, "{t}");
        // Flange z along root +x, x along root -z.
        let r = zero.rotation.to_rotation_matrix();
        assert!((r * Vector3::z() - Vector3::x()).norm() < 1e-6);
        assert!((r * Vector3::x() + Vector3::z()).norm() < 1e-6);

        let home = [0.0f64, -40.0, 0.0, 90.0, 0.0, 40.0, 0.0].map(f64::to_radians);
        let pose = arm.tip(&home).unwrap();
        let t = pose.translation.vector;
        // The NumPy chain printed (0.687, -0.11, 0.294); exact values from the same matrices.
        assert!((t.y + 0.11).abs() < 1e-6, "{t}");
        assert!(
            (t.x - 0.687).abs() < 1e-3 && (t.z - 0.294).abs() < 1e-3,
            "{t}"
        );
        let down = pose.rotation * Vector3::z();
        assert!((down + Vector3::z()).norm() < 1e-6, "{down}");
    }

    #[test]
    fn bad_tips_and_counts_are_named() {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/flexiv_rizon4/flexiv_rizon4.urdf");
        let error = ArmModel::load(&path, "gripper").unwrap_err().to_string();
        assert!(
            error.contains("\"gripper\"") && error.contains("flange"),
            "{error}"
        );
        let error = rizon().tip(&[0.0; 6]).unwrap_err().to_string();
        assert!(error.contains("expected 7"), "{error}");
        let error = ArmModel::load(Path::new("/nonexistent.urdf"), "flange")
            .unwrap_err()
            .to_string();
        assert!(error.contains("/nonexistent.urdf"), "{error}");
    }
}
