//! Issue 10: our export, read back by the RH20T reader, gives the same frames, labels, TCP,
//! gripper and calibration as the episode reader, and no problem beyond what alignsim's layout
//! lacks by design.
#![cfg(feature = "render")]

use crate::common;

use alignsim::formats::episode::manifest::sha256_hex;
use alignsim::formats::episode::{Dataset as Episodes, Decode, ImageFormat};
use alignsim::formats::rh20t::{Dataset, ReadOptions};
use alignsim::generate::{self, GenerateOptions};
use alignsim::{Embodiment, FrameSampling};
use common::temp_dir;

/// Generates `episodes` robot + human pairs of `scene` (read from `text`) into `out`.
fn generate_pairs(
    out: &std::path::Path,
    scene: alignsim::Scene,
    scene_file: &str,
    text: &[u8],
    episodes: u64,
    seed: u64,
) {
    let options = GenerateOptions {
        scene_file: scene_file.into(),
        scene_sha256: sha256_hex(text),
        scene,
        episodes,
        seed,
        embodiments: Embodiment::ALL.to_vec(),
        workers: 2,
        shard: None,
        resume: false,
        image_format: ImageFormat::Jpg,
        sampling: FrameSampling::default(),
        retry_failed: false,
    };
    generate::generate(out, &options, &|_| {}).unwrap();
}

#[test]
fn the_rh20t_reader_reads_our_export_as_the_episode_reader_does() {
    let scene = common::load("tiny");
    let out = temp_dir("rh20t-roundtrip");
    let text = std::fs::read(common::scene_path(&scene.name)).unwrap();
    let file = format!("scenes/{}.toml", scene.name);
    generate_pairs(&out, scene, &file, &text, 2, 11);
    let episodes = Episodes::open(&out).unwrap();
    let dataset = Dataset::open(&out, &ReadOptions::default()).unwrap();
    assert_eq!(dataset.scenes.len(), 4);
    assert_eq!(dataset.pairs().len(), 2);
    assert!(dataset.problems.is_empty(), "{:#?}", dataset.problems);
    for scene in &dataset.scenes {
        let reference = episodes.open_episode(&scene.entry.folder).unwrap();
        let read = &scene.episode;
        assert_eq!(read.labels, reference.labels);
        assert_eq!(read.cameras.len(), reference.cameras.len());
        for (c, (a, b)) in read.cameras.iter().zip(&reference.cameras).enumerate() {
            assert_eq!(a.serial, b.serial);
            assert_eq!(a.intrinsics, b.intrinsics);
            assert_eq!(a.world_to_camera, b.world_to_camera);
            assert!(a.intrinsics.is_some() && a.world_to_camera.is_some());
            assert_eq!(a.color, b.color);
            assert!(a.joins.iter().all(|j| j.depth.is_some() && j.tcp.is_some()));
            for k in 0..a.color.len() {
                let x = read.decode(c, k, Decode::Both).unwrap();
                let y = reference.decode(c, k, Decode::Both).unwrap();
                assert_eq!(x, y, "{} camera {c} frame {k}", scene.entry.folder);
                assert!(x.label.is_some());
                assert_eq!(x.gripper_width_m.is_some(), !scene.entry.name.human);
            }
        }
    }
    // Our export's TCP (per camera) goes back into the table frame through the extrinsics:
    // what the proprioception labeller reads is the simulated TCP and aperture.
    for scene in dataset.scenes.iter().filter(|s| !s.entry.name.human) {
        let samples =
            alignsim::formats::rh20t::proprio_labels::frame_samples(&scene.episode, 0).unwrap();
        let (trace, frame_ticks) = scene.episode.trace().unwrap();
        assert_eq!(samples.len(), frame_ticks.len());
        for ((_, sample), &tick) in samples.iter().zip(&frame_ticks) {
            let record = &trace.ticks[tick];
            for a in 0..3 {
                let error = (sample.tcp_m[a] - record.effector_position_m[a]).abs();
                assert!(error < 1e-5, "axis {a}: {error} m");
            }
            assert!((sample.gripper_width_m - record.aperture_m).abs() < 1e-9);
        }
    }
    // The wrist wrench: zero before the grasp, the object's weight straight down while it is
    // held still in the air, the same force rotated into each camera's axes.
    for scene in dataset.scenes.iter().filter(|s| !s.entry.name.human) {
        let episode = &scene.episode;
        let mass = episode.metadata["alignsim"]["layout"]["target"]["mass_kg"]
            .as_f64()
            .unwrap();
        let read = |file: &str| {
            alignsim::formats::npy::read(&std::fs::read(episode.dir.join(file)).unwrap()).unwrap()
        };
        let base = read("transformed/force_torque_base.npy");
        let cams = read("transformed/force_torque.npy");
        let serial = &episode.cameras[0].serial;
        let rows = |v: &alignsim::formats::npy::Value, s: &str| -> Vec<(u64, Vec<f64>)> {
            v.get(s)
                .unwrap()
                .as_list()
                .unwrap()
                .iter()
                .map(|r| {
                    let z = r
                        .get("zeroed")
                        .unwrap()
                        .as_array()
                        .unwrap()
                        .data
                        .to_f64()
                        .unwrap();
                    (r.get("timestamp").unwrap().as_i64().unwrap() as u64, z)
                })
                .collect()
        };
        let (base, cam) = (rows(&base, serial), rows(&cams, serial));
        assert_eq!(base.len(), episode.cameras[0].color.len());
        let r = episode.cameras[0].world_to_camera.unwrap().rotation;
        let weight = mass * alignsim::synth::sim::trace::GRAVITY_MPS2;
        let mut carried = Vec::new();
        for ((ts, f), (_, g)) in base.iter().zip(&cam) {
            let rotated = r * nalgebra::Vector3::new(f[0], f[1], f[2]);
            assert!((rotated - nalgebra::Vector3::new(g[0], g[1], g[2])).norm() < 1e-9);
            match episode.label_at(*ts) {
                Some(alignsim::Phase::Reaching | alignsim::Phase::Nothing) => {
                    assert!(f.iter().all(|x| *x == 0.0), "{f:?} before the grasp")
                }
                Some(alignsim::Phase::Holding) => {
                    assert!((f[2] + weight).abs() < 0.05 * weight, "{f:?} vs {weight} N");
                }
                _ => {}
            }
            if f[2] != 0.0 {
                carried.push(f.clone());
            }
        }
        // The object leaves the table and lands at rest: over the carry its acceleration
        // averages out and the mean force is its weight, straight down.
        assert!(carried.len() >= 5, "{} carried frames", carried.len());
        let mean = |k: usize| carried.iter().map(|f| f[k]).sum::<f64>() / carried.len() as f64;
        assert!(
            (mean(2) + weight).abs() < 0.1 * weight,
            "mean {} vs -{weight} N",
            mean(2)
        );
        assert!(mean(0).hypot(mean(1)) < 0.1 * weight);
    }
    std::fs::remove_dir_all(&out).ok();
}

pub(crate) const IN_HAND: &str = "104422070042";

/// The tiny scene plus the default scene's in-hand camera (RH20T cfg2's), at the tiny cameras'
/// 96 x 54.
pub(crate) fn tiny_with_in_hand() -> (alignsim::Scene, toml::Table) {
    let mut tree = common::tree("tiny");
    let default = common::tree("pick_place");
    let mut camera = default["cameras"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"].as_str() == Some(IN_HAND))
        .expect("the default scene has the in-hand camera")
        .as_table()
        .unwrap()
        .clone();
    let scale = 96.0 / 640.0;
    for key in ["fx", "fy", "cx", "cy"] {
        let value = camera[key].as_float().unwrap() * scale;
        camera.insert(key.into(), toml::Value::Float(value));
    }
    camera.insert("width".into(), toml::Value::Integer(96));
    camera.insert("height".into(), toml::Value::Integer(54));
    tree.get_mut("cameras")
        .unwrap()
        .as_array_mut()
        .unwrap()
        .push(toml::Value::Table(camera));
    (common::parse(&tree).unwrap(), tree)
}

fn matrix_of(value: &alignsim::formats::npy::Value) -> nalgebra::Matrix4<f64> {
    let data = value.as_array().unwrap().data.to_f64().unwrap();
    assert_eq!(data.len(), 16);
    nalgebra::Matrix4::from_row_slice(&data)
}

/// rh20t_api's `pose_array_quat_2_matrix`: x y z, then quaternion w x y z.
fn pose_matrix(pose: &[f64]) -> nalgebra::Matrix4<f64> {
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        pose[3], pose[4], pose[5], pose[6],
    ));
    nalgebra::Isometry3::from_parts(nalgebra::Translation3::new(pose[0], pose[1], pose[2]), q)
        .to_homogeneous()
}

#[test]
fn the_in_hand_camera_rides_on_the_gripper_and_gives_rh20t_api_its_robot_base() {
    let (scene, tree) = tiny_with_in_hand();
    let mount = scene
        .cameras
        .iter()
        .find(|c| c.name == IN_HAND)
        .unwrap()
        .tcp_to_camera
        .unwrap();
    let tc_mat = nalgebra::Matrix4::from_fn(|r, c| mount[r][c]);
    let out = temp_dir("rh20t-in-hand");
    let text = toml::to_string(&tree).unwrap();
    generate_pairs(
        &out,
        scene.clone(),
        "tiny + in-hand camera",
        text.as_bytes(),
        1,
        5,
    );
    let episodes = Episodes::open(&out).unwrap();
    let read = |path: std::path::PathBuf| {
        alignsim::formats::npy::read(&std::fs::read(&path).unwrap())
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    };
    let open = |human: bool| {
        let (folder, _) = episodes
            .episodes
            .iter()
            .find(|(_, name)| name.human == human)
            .unwrap();
        episodes.open_episode(folder).unwrap()
    };
    let (robot, human) = (open(false), open(true));

    // rh20t_api's extrinsics_base_aligned: base_world = inv(E[in_hand]) tc_mat inv(calib_tcp).
    // Without an arm the base is the world (table marker) frame, so it must be the identity,
    // and every camera's base-aligned extrinsics are its marker extrinsics.
    let calib = out
        .join("calib")
        .join(robot.metadata["calib"].as_u64().unwrap().to_string());
    let extrinsics = read(calib.join("extrinsics.npy"));
    let calib_tcp = read(calib.join("tcp.npy"));
    let calib_tcp = calib_tcp.as_array().unwrap();
    assert_eq!(calib_tcp.shape, vec![7]);
    let calib_tcp = pose_matrix(&calib_tcp.data.to_f64().unwrap());
    let in_hand_extrinsics = matrix_of(extrinsics.get(IN_HAND).unwrap());
    let base_world =
        in_hand_extrinsics.try_inverse().unwrap() * tc_mat * calib_tcp.try_inverse().unwrap();
    let error = (base_world - nalgebra::Matrix4::identity()).abs().max();
    assert!(
        error < 1e-9,
        "base_world off the identity by {error}:\n{base_world}"
    );
    // The calibration TCP points its approach axis (z) straight down at the table.
    assert!((calib_tcp.fixed_view::<3, 1>(0, 2) + nalgebra::Vector3::z()).norm() < 1e-9);

    // transformed/tcp.npy: in the in-hand camera the TCP is its constant mount in the robot
    // episode; in the human one the camera is parked, so the hand's TCP moves in its view.
    let tcp_rows = |episode: &alignsim::formats::episode::Episode| -> Vec<nalgebra::Matrix4<f64>> {
        read(episode.dir.join("transformed/tcp.npy"))
            .get(IN_HAND)
            .unwrap()
            .as_list()
            .unwrap()
            .iter()
            .map(|r| {
                pose_matrix(
                    &r.get("tcp")
                        .unwrap()
                        .as_array()
                        .unwrap()
                        .data
                        .to_f64()
                        .unwrap(),
                )
            })
            .collect()
    };
    let robot_tcp = tcp_rows(&robot);
    assert_eq!(robot_tcp.len(), robot.labels.len());
    for m in &robot_tcp {
        assert!((m - tc_mat).abs().max() < 1e-9, "{m}");
    }
    let human_tcp = tcp_rows(&human);
    let travel = human_tcp
        .iter()
        .map(|m| (m.fixed_view::<3, 1>(0, 3) - human_tcp[0].fixed_view::<3, 1>(0, 3)).norm())
        .fold(0.0, f64::max);
    assert!(
        travel > 0.05,
        "the hand moved {travel} m in the parked camera's view"
    );

    // The render: the top face of the gripper's palm sits at a fixed depth below the in-hand
    // camera (tc_mat's 0.2915 m minus the palm top's height above the TCP) in every robot
    // frame, while the table below the gripper comes and goes with the lift.
    let c = robot.camera_index(IN_HAND).unwrap();
    let k = alignsim::scene::camera::Intrinsics::from_spec(
        scene.cameras.iter().find(|c| c.name == IN_HAND).unwrap(),
    );
    let palm_top_m = 0.5 * scene.gripper.finger_length_m + scene.gripper.palm_size_m[2];
    let expected_m = 0.2915 - palm_top_m;
    // Palm point (x 0, y -0.01, top): TCP axes (palm y, palm x, -palm z), then tc_mat.
    let point = tc_mat * nalgebra::Vector4::new(-0.01, 0.0, -palm_top_m, 1.0);
    let [u, v] = k
        .project(&nalgebra::Point3::new(point.x, point.y, point.z))
        .unwrap();
    let (u, v) = (u.round() as usize, v.round() as usize);
    let mut centre_depths = Vec::new();
    for f in 0..robot.labels.len() {
        let frame = robot.decode(c, f, Decode::Both).unwrap();
        let depth = f64::from(frame.depth_m[v * frame.width as usize + u]);
        assert!(
            (depth - expected_m).abs() < 2e-3,
            "frame {f}: palm depth {depth} m at ({u}, {v}), expected {expected_m} m"
        );
        let centre = (frame.height as usize / 2) * frame.width as usize + frame.width as usize / 2;
        centre_depths.push(f64::from(frame.depth_m[centre]));
    }
    let (lo, hi) = centre_depths
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), &d| (lo.min(d), hi.max(d)));
    assert!(
        hi - lo > 0.05,
        "the view below the gripper spans {lo}..{hi} m over the demonstration"
    );
    std::fs::remove_dir_all(&out).ok();
}
