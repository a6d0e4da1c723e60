//! Exact pinhole cameras: intrinsics (fx, fy, cx, cy at width x height) and a rigid
//! world-to-camera transform into the optical frame (x right, y down, z forward, metres).
//! Shared by the renderer (projection), the episode format (intrinsics/extrinsics files) and,
//! later, back-projection of depth to points.
//!
//! Pixel convention (OpenCV's): pixel (i, j) has its centre at u = i, v = j, so a point projects
//! to u = fx x / z + cx and lands in pixel round(u).

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};
use serde::{Deserialize, Serialize};

use crate::scene::{CameraSpec, Embodiment};

/// Pinhole intrinsics.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// RH20T camera 104122061850 at 640x360, the upstream robot branch's camera
    /// (reference.md section 1).
    pub const RH20T_104122061850_640X360: Intrinsics = Intrinsics {
        width: 640,
        height: 360,
        fx: 454.24841,
        fy: 453.82758,
        cx: 320.31549,
        cy: 175.66505,
    };

    /// The intrinsics a scene's camera entry states.
    pub fn from_spec(spec: &CameraSpec) -> Intrinsics {
        Intrinsics {
            width: spec.width,
            height: spec.height,
            fx: spec.fx,
            fy: spec.fy,
            cx: spec.cx,
            cy: spec.cy,
        }
    }

    /// Pixel coordinates (u, v) of a point in the camera frame; `None` behind the camera.
    pub fn project(&self, point_camera: &Point3<f64>) -> Option<[f64; 2]> {
        (point_camera.z > 0.0).then(|| {
            [
                self.fx * point_camera.x / point_camera.z + self.cx,
                self.fy * point_camera.y / point_camera.z + self.cy,
            ]
        })
    }

    /// The camera-frame point at pixel (u, v) with depth z (metres along the optical axis).
    pub fn back_project(&self, u: f64, v: f64, z_m: f64) -> Point3<f64> {
        Point3::new(
            (u - self.cx) * z_m / self.fx,
            (v - self.cy) * z_m / self.fy,
            z_m,
        )
    }
}

/// A named camera: intrinsics and pose.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    pub name: String,
    pub intrinsics: Intrinsics,
    /// Where the camera is; for a camera riding on the gripper, where it was last placed by
    /// [`Camera::at_tcp`].
    pub world_to_camera: Isometry3<f64>,
    /// For a camera riding on the gripper (RH20T's in-hand camera): the TCP frame, in RH20T's
    /// axes (see [`rh20t_tcp`]), to the camera frame. `None` for a fixed camera.
    pub tcp_to_camera: Option<Isometry3<f64>>,
}

/// RH20T's TCP axes in the palm frame of `sim::effector` (x closing, z up): z along the
/// approach (palm -z), y the closing direction (palm x), x = y cross z (palm y). Flexiv
/// configurations' `tc_mat` and calibration TCP are in these axes.
pub fn tcp_axes_in_palm() -> UnitQuaternion<f64> {
    let columns = Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(columns))
}

/// The TCP pose in RH20T's axes, from the palm pose (both TCP-centred, in the world frame).
pub fn rh20t_tcp(palm_world: &Isometry3<f64>) -> Isometry3<f64> {
    palm_world * Isometry3::from_parts(Translation3::identity(), tcp_axes_in_palm())
}

/// An episode's cameras at one frame: a camera riding on the gripper follows the frame's TCP
/// (`tcp`, RH20T's axes) in robot episodes; in human ones the arm, and with it the in-hand
/// camera, stays parked at the calibration TCP.
pub fn cameras_at_frame(
    cameras: &[Camera],
    embodiment: Embodiment,
    calib_tcp: &Isometry3<f64>,
    tcp: &Isometry3<f64>,
) -> Vec<Camera> {
    cameras
        .iter()
        .map(|c| match embodiment {
            Embodiment::Robot => c.at_tcp(tcp),
            Embodiment::Human => c.parked_at(calib_tcp),
        })
        .collect()
}

/// A rigid transform from a row-major 4x4 matrix (its rotation re-orthonormalised; the scene
/// checks validate scene matrices as rigid).
pub fn isometry_from_rows(matrix: &[[f64; 4]; 4]) -> Isometry3<f64> {
    let m = Matrix4::from_fn(|r, c| matrix[r][c]);
    let rotation = Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
    Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// World to camera optical frame for a camera at `eye` looking at `target`, with `up` appearing
/// upwards in the image.
pub fn look_at(eye: &Point3<f64>, target: &Point3<f64>, up: &Vector3<f64>) -> Isometry3<f64> {
    let z = (target - eye).normalize();
    let x = z.cross(up).normalize();
    let y = z.cross(&x);
    // Rows of the world-to-camera rotation are the camera axes in world coordinates.
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_rows(&[
        x.transpose(),
        y.transpose(),
        z.transpose(),
    ]));
    let rotation = UnitQuaternion::from_rotation_matrix(&rotation);
    let translation = -(rotation * eye.coords);
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

impl Camera {
    /// Builds the camera a validated scene entry describes.
    pub fn from_spec(spec: &CameraSpec) -> Camera {
        let tcp_to_camera = spec.tcp_to_camera.as_ref().map(isometry_from_rows);
        let world_to_camera = match (&spec.eye_m, &spec.look_at_m, &spec.world_to_camera) {
            (Some(eye), Some(target), _) => look_at(
                &Point3::from(*eye),
                &Point3::from(*target),
                &Vector3::from(spec.up.unwrap_or([0.0, 0.0, 1.0])),
            ),
            (_, _, Some(matrix)) => isometry_from_rows(matrix),
            // A riding camera starts as if the TCP sat at the world origin.
            _ => tcp_to_camera.expect("validated scenes give a camera pose"),
        };
        Camera {
            name: spec.name.clone(),
            intrinsics: Intrinsics::from_spec(spec),
            world_to_camera,
            tcp_to_camera,
        }
    }

    /// The camera when the TCP is at `tcp_world` (RH20T's axes, see [`rh20t_tcp`]): a camera
    /// riding on the gripper moves with it; a fixed one is returned as it is.
    pub fn at_tcp(&self, tcp_world: &Isometry3<f64>) -> Camera {
        let mut camera = self.clone();
        if let Some(mount) = &self.tcp_to_camera {
            camera.world_to_camera = mount * tcp_world.inverse();
        }
        camera
    }

    /// A riding camera left fixed where it is with the TCP at `tcp_world` (the in-hand camera
    /// of a human episode: the arm stays parked at its calibration pose).
    pub fn parked_at(&self, tcp_world: &Isometry3<f64>) -> Camera {
        let mut camera = self.at_tcp(tcp_world);
        camera.tcp_to_camera = None;
        camera
    }

    /// The camera with its centre moved by `shift_m` in the world and its axes turned by `turn`
    /// about themselves (a camera riding on the gripper is returned as it is: it keeps its
    /// calibrated mount).
    pub fn moved(&self, shift_m: &Vector3<f64>, turn: &UnitQuaternion<f64>) -> Camera {
        let mut camera = self.clone();
        if self.tcp_to_camera.is_none() {
            let center = self.center() + shift_m;
            let rotation = turn * self.world_to_camera.rotation;
            camera.world_to_camera =
                Isometry3::from_parts(Translation3::from(-(rotation * center.coords)), rotation);
        }
        camera
    }

    /// Camera centre in the world frame.
    pub fn center(&self) -> Point3<f64> {
        self.world_to_camera.inverse() * Point3::origin()
    }

    /// Pixel of a world point.
    pub fn project_world(&self, point_world: &Point3<f64>) -> Option<[f64; 2]> {
        self.intrinsics
            .project(&(self.world_to_camera * point_world))
    }

    /// Row-major 4x4 world-to-camera matrix.
    pub fn world_to_camera_rows(&self) -> [[f64; 4]; 4] {
        let m = self.world_to_camera.to_homogeneous();
        std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_puts_the_target_on_the_optical_axis() {
        let eye = Point3::new(0.3, -0.9, 1.2);
        let target = Point3::new(0.0, 0.0, 0.78);
        let pose = look_at(&eye, &target, &Vector3::z());
        let in_camera = pose * target;
        assert!(in_camera.x.abs() < 1e-12 && in_camera.y.abs() < 1e-12);
        assert!((in_camera.z - (target - eye).norm()).abs() < 1e-12);
        // World up appears upwards: a point above the target has negative camera y.
        assert!((pose * Point3::new(0.0, 0.0, 1.0)).y < 0.0);
        let camera = Camera {
            name: "c".into(),
            intrinsics: Intrinsics {
                width: 640,
                height: 360,
                fx: 454.0,
                fy: 453.0,
                cx: 320.3,
                cy: 175.7,
            },
            world_to_camera: pose,
            tcp_to_camera: None,
        };
        assert!((camera.center() - eye).norm() < 1e-12);
        let [u, v] = camera.project_world(&target).unwrap();
        assert!((u - 320.3).abs() < 1e-9 && (v - 175.7).abs() < 1e-9);
    }

    #[test]
    fn a_riding_camera_follows_the_tcp_and_rh20t_axes_point_along_the_approach() {
        // RH20T cfg2's tc_mat: the in-hand camera 0.2915 m behind the TCP along the approach.
        let tc_mat = [
            [0.0, -1.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 0.077],
            [0.0, 0.0, 1.0, 0.2915],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let mount = isometry_from_rows(&tc_mat);
        let camera = Camera {
            name: "104422070042".into(),
            intrinsics: Intrinsics::RH20T_104122061850_640X360,
            world_to_camera: mount,
            tcp_to_camera: Some(mount),
        };
        // A palm above the table with a yaw: the approach (TCP z) points straight down.
        let palm = Isometry3::from_parts(
            Translation3::new(0.1, -0.05, 0.95),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.4),
        );
        let tcp = rh20t_tcp(&palm);
        assert!((tcp * Vector3::z() + Vector3::z()).norm() < 1e-12);
        // TCP y is the palm's closing direction (palm x).
        assert!((tcp * Vector3::y() - palm * Vector3::x()).norm() < 1e-12);
        let moved = camera.at_tcp(&tcp);
        // The camera sits 0.2915 m above the TCP and looks down: the TCP is on its axis at
        // that depth, offset 0.077 m in image y.
        let tcp_in_camera = moved.world_to_camera * Point3::from(tcp.translation.vector);
        assert!((tcp_in_camera.coords - Vector3::new(0.0, 0.077, 0.2915)).norm() < 1e-12);
        assert!((moved.center().z - (0.95 + 0.2915)).abs() < 1e-12);
        // Parked: fixed there from now on.
        let parked = camera.parked_at(&tcp);
        assert_eq!(parked.tcp_to_camera, None);
        assert_eq!(parked.at_tcp(&Isometry3::identity()), parked);
    }

    #[test]
    fn back_projection_inverts_projection() {
        let k = Intrinsics::RH20T_104122061850_640X360;
        let point = Point3::new(0.12, -0.07, 0.93);
        let [u, v] = k.project(&point).unwrap();
        assert!((k.back_project(u, v, point.z) - point).norm() < 1e-12);
        assert!(k.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }
}
