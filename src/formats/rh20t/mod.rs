//! Real RH20T data as released (issue 10): the dataset reader ([`reader`]: discovery of
//! `RH20T_cfgN/` roots, configuration and scene folders, robot/human pairs, a separate depth
//! tree, failed demonstrations, the upstream label CSVs joined by timestamp, and every problem
//! found), the label CSVs themselves ([`labels`]) and `rh20t extract` ([`extract`]: raw videos
//! to the extracted layout). Scenes open into [`crate::formats::episode::Episode`], the type the
//! trainer reads.

pub mod extract;
pub mod labels;
pub mod proprio_labels;
pub mod reader;

pub use labels::{LabelFile, LabelLookup, LabelMatch, LabelRow, Problem, Rh20tError};

/// What rh20t_api's `configs/configs.json` says of one RH20T configuration that the robot base
/// frame needs (`Scene.extrinsics_base_aligned` there).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Configuration {
    pub robot: &'static str,
    /// Serials of the cameras mounted on the gripper (`in_hand`); they move with the arm, so
    /// their calibration pose holds only at calibration time.
    pub in_hand: &'static [&'static str],
    /// TCP frame to the first in-hand camera's optical frame (`tc_mat`, row-major).
    pub tc_mat: [[f64; 4]; 4],
    /// The aligned base frame in the robot's own base frame (`align_mat_base`): the same axes
    /// across robots.
    pub align_mat_base: [[f64; 4]; 4],
}

const IDENTITY: [[f64; 4]; 4] = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// RH20T configuration `cfg` (1-7), as rh20t_api's configs.json has it; `None` for another.
pub fn configuration(cfg: u32) -> Option<&'static Configuration> {
    const fn tc(rotation: [[f64; 3]; 3], t: [f64; 3]) -> [[f64; 4]; 4] {
        let r = rotation;
        [
            [r[0][0], r[0][1], r[0][2], t[0]],
            [r[1][0], r[1][1], r[1][2], t[1]],
            [r[2][0], r[2][1], r[2][2], t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }
    const QUARTER_TURN: [[f64; 3]; 3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
    const STRAIGHT: [[f64; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    const BACK_TURN: [[f64; 3]; 3] = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
    const UR5_BASE: [[f64; 4]; 4] = [
        [-1.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    // Configurations 6 and 7: the same arm, mount and cameras.
    const KUKA: Configuration = Configuration {
        robot: "kuka",
        in_hand: &["135122075425", "135122070361"],
        tc_mat: tc(QUARTER_TURN, [0.035, 0.055, 0.2]),
        align_mat_base: IDENTITY,
    };
    static CONFIGURATIONS: [Configuration; 7] = [
        Configuration {
            robot: "flexiv",
            in_hand: &["043322070878"],
            tc_mat: tc(QUARTER_TURN, [0.0, 0.077, 0.2665]),
            align_mat_base: IDENTITY,
        },
        Configuration {
            robot: "flexiv",
            in_hand: &["104422070042"],
            tc_mat: tc(QUARTER_TURN, [0.0, 0.077, 0.2915]),
            align_mat_base: IDENTITY,
        },
        Configuration {
            robot: "ur5",
            in_hand: &["045322071843"],
            tc_mat: tc(STRAIGHT, [0.027, 0.0775, 0.24]),
            align_mat_base: UR5_BASE,
        },
        Configuration {
            robot: "ur5",
            in_hand: &["045322071843"],
            tc_mat: tc(STRAIGHT, [0.027, 0.0775, 0.21]),
            align_mat_base: UR5_BASE,
        },
        Configuration {
            robot: "franka",
            in_hand: &["104422070042", "135122079702"],
            tc_mat: tc(BACK_TURN, [0.033, -0.05, 0.09]),
            align_mat_base: IDENTITY,
        },
        KUKA,
        KUKA,
    ];
    cfg.checked_sub(1)
        .and_then(|i| CONFIGURATIONS.get(i as usize))
}

/// Serials of the cameras mounted on the gripper in RH20T configuration `cfg`; empty for a
/// configuration RH20T does not have.
pub fn in_hand_serials(cfg: u32) -> &'static [&'static str] {
    configuration(cfg).map_or(&[], |c| c.in_hand)
}

/// A TCP pose as RH20T stores it: x y z (m), then a quaternion w x y z (7 values) or static
/// x-y-z Euler angles in radians (6 values: rh20t_api's `tcp_as_q`, transforms3d's `sxyz`).
pub fn tcp_pose(values: &[f64]) -> Result<Isometry3<f64>, String> {
    if values.iter().any(|v| !v.is_finite()) {
        return Err(format!("a TCP pose with a non-finite value: {values:?}"));
    }
    let rotation = match values.len() {
        7 => {
            let q = Quaternion::new(values[3], values[4], values[5], values[6]);
            if q.norm() < 1e-6 {
                return Err(format!("a TCP pose with a zero quaternion: {values:?}"));
            }
            UnitQuaternion::from_quaternion(q)
        }
        6 => UnitQuaternion::from_euler_angles(values[3], values[4], values[5]),
        n => {
            return Err(format!(
                "a TCP pose of {n} values: expected 7 (x y z qw qx qy qz) or 6 (x y z rx ry rz)"
            ));
        }
    };
    Ok(Isometry3::from_parts(
        Translation3::new(values[0], values[1], values[2]),
        rotation,
    ))
}

/// The robot's (aligned) base frame in the calibration's world (the table marker), as
/// rh20t_api's `Scene.extrinsics_base_aligned` builds it: `inv(E[in_hand]) tc_mat
/// inv(calib_tcp) align_mat_base`, from the in-hand camera's calibration extrinsics
/// (world to camera), the TCP-to-camera mount and the calibration TCP in the base frame.
pub fn base_to_world(
    world_to_in_hand: &Isometry3<f64>,
    tcp_to_camera: &Isometry3<f64>,
    calib_tcp_in_base: &Isometry3<f64>,
    align_mat_base: &Isometry3<f64>,
) -> Isometry3<f64> {
    world_to_in_hand.inverse() * tcp_to_camera * calib_tcp_in_base.inverse() * align_mat_base
}

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use crate::scene::camera::isometry_from_rows;

pub use reader::{Dataset, Inspection, ReadOptions, Scene, SceneEntry, discover};

/// The robot's (aligned) base frame of `episode` in its calibration world ([`base_to_world`]).
/// alignsim's episodes name their in-hand camera and its mount in `metadata.json`; without
/// one their base is the world itself (alignsim writes the calibration TCP in the world
/// frame). RH20T's own episodes take the in-hand camera, `tc_mat` and `align_mat_base` of
/// their configuration. The error says what is missing.
pub fn robot_base(episode: &crate::formats::episode::Episode) -> Result<Isometry3<f64>, String> {
    let (serial, tc_mat, align) = match episode.metadata["alignsim"]["cameras"].as_array() {
        Some(cameras) => {
            let Some(mounted) = cameras.iter().find(|c| !c["tcp_to_camera"].is_null()) else {
                return Ok(Isometry3::identity());
            };
            let rows: [[f64; 4]; 4] = serde_json::from_value(mounted["tcp_to_camera"].clone())
                .map_err(|e| format!("metadata.json alignsim.cameras[].tcp_to_camera: {e}"))?;
            let serial = mounted["serial"]
                .as_str()
                .ok_or("metadata.json alignsim.cameras[]: a mounted camera without a serial")?;
            (serial.to_string(), rows, IDENTITY)
        }
        None => {
            let cfg = episode.name.cfg;
            let conf = configuration(cfg)
                .ok_or_else(|| format!("configuration {cfg} is not one of RH20T's (1-7)"))?;
            if matches!(conf.robot, "franka" | "kuka") {
                // rh20t_api converts these robots' calib tcp.npy (rotation vectors, or
                // millimetres and Euler angles) before use; alignsim does not.
                return Err(format!(
                    "configuration {cfg} ({}): its calib tcp.npy is in the robot's own \
                     convention, which alignsim does not convert (configurations 1-4 only)",
                    conf.robot
                ));
            }
            (
                conf.in_hand[0].to_string(),
                conf.tc_mat,
                conf.align_mat_base,
            )
        }
    };
    let world_to_in_hand = episode.calib.world_to(&serial).ok_or_else(|| {
        format!("no calibration extrinsics for the in-hand camera {serial} (calib extrinsics.npy)")
    })?;
    let tcp = episode
        .calib
        .tcp
        .as_ref()
        .ok_or("no calibration TCP (calib tcp.npy)")?;
    let tcp = tcp_pose(tcp).map_err(|e| format!("calib tcp.npy: {e}"))?;
    Ok(base_to_world(
        world_to_in_hand,
        &isometry_from_rows(&tc_mat),
        &tcp,
        &isometry_from_rows(&align),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(m: &nalgebra::Matrix4<f64>) -> [[f64; 4]; 4] {
        std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
    }

    /// Reference values from rh20t_api itself (commit aa31244, `Scene.extrinsics_base_aligned`'s
    /// arithmetic: `E[fixed] @ calc_base_world_mat(E[in_hand], calib_tcp, conf.tcp_camera_mat)
    /// @ conf.align_mat_base`, the calib TCP through `tcp_as_q` where it has 6 values), with
    /// the configurations of its configs.json and the made-up extrinsics below.
    #[test]
    fn base_aligned_extrinsics_match_rh20t_api() {
        let e_in_hand = [
            [
                0.9107184718850753,
                -0.3451782503166788,
                -0.2268123463915262,
                0.12,
            ],
            [
                -0.38504559409259104,
                -0.908234556187979,
                -0.16385933423491184,
                -0.31,
            ],
            [
                -0.14943813247359922,
                0.23656281714238445,
                -0.9600553515857624,
                0.95,
            ],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let e_fixed = [
            [
                0.7638863337114384,
                0.3482171019426267,
                -0.5433438313660838,
                -0.05,
            ],
            [
                0.6434125828796868,
                -0.47614201627426533,
                0.5994239138792907,
                0.2,
            ],
            [
                -0.04997916927067833,
                -0.8074859938432094,
                -0.5877656441015052,
                1.1,
            ],
            [0.0, 0.0, 0.0, 1.0],
        ];
        type Case<'a> = (u32, &'a [f64], [[f64; 4]; 4]);
        let cases: [Case<'_>; 2] = [
            (
                2,
                &[0.45, -0.1, 0.3, 0.1, 0.9, 0.3, 0.2],
                [
                    [
                        -0.5298532580076055,
                        0.20238160834923755,
                        -0.8235880096144562,
                        -0.15243947221769283,
                    ],
                    [
                        -0.607264058299697,
                        0.5873585062717236,
                        0.5350143443008154,
                        0.8476864794520198,
                    ],
                    [
                        0.5920184865999609,
                        0.7836144904940344,
                        -0.18831474135517554,
                        1.0022912629911669,
                    ],
                    [0.0, 0.0, 0.0, 1.0],
                ],
            ),
            (
                3,
                &[-0.4, 0.25, 0.35, 3.0, -0.2, 0.6],
                [
                    [
                        -0.4043662494545641,
                        -0.8182579950233806,
                        -0.408585107269423,
                        -0.5646241792167827,
                    ],
                    [
                        -0.3534916673826604,
                        -0.2721966133454502,
                        0.8949595771733457,
                        0.4933186629133459,
                    ],
                    [
                        -0.8435233117069592,
                        0.5063228784714198,
                        -0.17918025935727352,
                        1.6512595526808198,
                    ],
                    [0.0, 0.0, 0.0, 1.0],
                ],
            ),
        ];
        for (cfg, tcp, expected) in cases {
            let conf = configuration(cfg).unwrap();
            let base = base_to_world(
                &isometry_from_rows(&e_in_hand),
                &isometry_from_rows(&conf.tc_mat),
                &tcp_pose(tcp).unwrap(),
                &isometry_from_rows(&conf.align_mat_base),
            );
            let got = rows(&(isometry_from_rows(&e_fixed) * base).to_homogeneous());
            for r in 0..4 {
                for c in 0..4 {
                    assert!(
                        (got[r][c] - expected[r][c]).abs() < 1e-12,
                        "cfg {cfg} [{r}][{c}]: {} against rh20t_api's {}",
                        got[r][c],
                        expected[r][c]
                    );
                }
            }
        }
    }

    #[test]
    fn configurations_are_rh20t_apis_and_odd_tcps_are_named() {
        assert_eq!(in_hand_serials(2), ["104422070042"]);
        assert_eq!(in_hand_serials(5), ["104422070042", "135122079702"]);
        assert!(configuration(0).is_none() && configuration(8).is_none());
        assert_eq!(configuration(2).unwrap().tc_mat[2][3], 0.2915);
        assert_eq!(configuration(4).unwrap().align_mat_base[0][0], -1.0);
        let error = tcp_pose(&[0.0; 5]).unwrap_err();
        assert!(error.contains("5 values"), "{error}");
        let error = tcp_pose(&[0.0, 0.0, f64::NAN, 1.0, 0.0, 0.0, 0.0]).unwrap_err();
        assert!(error.contains("non-finite"), "{error}");
        assert!(tcp_pose(&[0.0; 7]).unwrap_err().contains("zero quaternion"));
    }
}
