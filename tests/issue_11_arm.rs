//! Issue 11, item 1: the arm. Inverse kinematics follows every scripted TCP pose of the default
//! scene's robot demonstrations (`scenes/pick_place.toml`) within 1 mm and 1 degree, with joint
//! limits respected and joint speeds within the URDF's velocity limits (so no flips between frames).

use crate::common;

use alignsim::scene::camera::rh20t_tcp;
use alignsim::synth::arm::Arm;
use alignsim::{Embodiment, run_demo};
use rayon::prelude::*;

#[test]
fn ik_reaches_every_scripted_tcp_of_100_seeds_within_limits_and_speeds() {
    let scene = common::load("pick_place");
    let arm = Arm::for_scene(&scene)
        .unwrap()
        .expect("the scene has an arm");
    let dt_s = scene.dt_s();
    let results: Vec<(u64, f64, f64, f64, f64)> = (0..100u64)
        .into_par_iter()
        .map(|seed| {
            let demo = run_demo(&scene, seed, Embodiment::Robot);
            let tcps: Vec<_> = demo
                .frame_ticks
                .iter()
                .map(|&t| rh20t_tcp(&demo.trace.ticks[t].effector_pose()))
                .collect();
            let path = arm.follow(&tcps).unwrap();
            assert_eq!(path.first_unreachable, None, "seed {seed}: {path:?}");
            let (mut worst_p, mut worst_r, mut worst_speed_share) = (0.0f64, 0.0f64, 0.0f64);
            let mut lowest_joint_m = f64::INFINITY;
            for (k, (q, target)) in path.q_rad.iter().zip(&tcps).enumerate() {
                assert!(
                    arm.model.within_limits(q, 1e-12),
                    "seed {seed} frame {k}: {q:?}"
                );
                // Recomputed from the posture, not taken from the solver's report.
                let reached = arm.tcp(q).unwrap();
                let dp = (reached.translation.vector - target.translation.vector).norm();
                let dr = (reached.rotation.inverse() * target.rotation).angle();
                // Joint centres from the elbow on stay clear of the table top.
                for frame in &arm.model.frames(q).unwrap()[2..] {
                    lowest_joint_m = lowest_joint_m.min((arm.base * frame).translation.z);
                }
                worst_p = worst_p.max(dp);
                worst_r = worst_r.max(dr);
                if k > 0 {
                    let gap_s = (demo.frame_ticks[k] - demo.frame_ticks[k - 1]) as f64 * dt_s;
                    for (j, joint) in arm.model.joints.iter().enumerate() {
                        let speed = (q[j] - path.q_rad[k - 1][j]).abs() / gap_s;
                        worst_speed_share = worst_speed_share.max(speed / joint.max_speed_radps);
                    }
                }
            }
            (seed, worst_p, worst_r, worst_speed_share, lowest_joint_m)
        })
        .collect();
    let worst =
        |f: fn(&(u64, f64, f64, f64, f64)) -> f64| results.iter().map(f).fold(0.0f64, f64::max);
    let (p, r, s) = (worst(|r| r.1), worst(|r| r.2), worst(|r| r.3));
    let lowest = results.iter().map(|r| r.4).fold(f64::INFINITY, f64::min);
    println!(
        "100 seeds: worst TCP error {:.2e} m, {:.2e} deg; fastest joint at {:.1} % of its \
         limit; lowest joint centre {:.3} m above the table top",
        p,
        r.to_degrees(),
        100.0 * s,
        lowest - scene.table.height_m
    );
    assert!(p <= 1e-3, "position error {p} m");
    assert!(
        r.to_degrees() <= 1.0,
        "rotation error {} deg",
        r.to_degrees()
    );
    assert!(s <= 1.0, "a joint exceeded its velocity limit ({s} of it)");
    // Links are about 0.1 m thick: their centres keep more than a radius off the table.
    assert!(
        lowest - scene.table.height_m > 0.06,
        "a joint centre {lowest} m high"
    );
}

fn with_robot(name: &str, robot: &str) -> Result<alignsim::Scene, alignsim::scene::SceneError> {
    let mut tree = common::tree(name);
    let table: toml::Table = robot.parse().unwrap();
    tree.insert("robot".into(), toml::Value::Table(table));
    common::parse(&tree)
}

const RIZON: &str = r#"
model = "flexiv_rizon4"
base_m = [0.0, -0.50, 0.75]
base_yaw_rad = -1.5707963
rest_rad = [0.0, 1.1, 0.0, -1.22, 0.0, 2.37, 0.0]
park_rad = [0.0, -0.1, 0.0, -1.72, 0.0, 3.12, 0.0]
"#;

#[test]
fn bad_robot_specs_are_refused_naming_the_field() {
    let error = with_robot("tiny", &RIZON.replace("flexiv_rizon4", "ur5"))
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("robot.model") && error.contains("flexiv_rizon4"),
        "{error}"
    );
    let both = format!("{RIZON}\nurdf = \"arm.urdf\"");
    let error = with_robot("tiny", &both).unwrap_err().to_string();
    assert!(error.contains("exactly one of robot.model"), "{error}");
    let error = with_robot(
        "tiny",
        &RIZON.replace("-0.1, 0.0, -1.72, 0.0, 3.12, 0.0]", "0.0]"),
    )
    .unwrap_err()
    .to_string();
    assert!(error.contains("robot.park_rad"), "{error}");
    // Checked against the URDF when the arm is built: 6 angles for 7 joints, and a limit.
    let scene = with_robot(
        "tiny",
        &RIZON
            .replace(
                "[0.0, 1.1, 0.0, -1.22, 0.0, 2.37, 0.0]",
                "[0.0, 1.1, 0.0, -1.22, 0.0, 2.37]",
            )
            .replace("park_rad = [0.0, -0.1, 0.0, -1.72, 0.0, 3.12, 0.0]", ""),
    )
    .unwrap();
    let error = Arm::for_scene(&scene).unwrap_err().to_string();
    assert!(
        error.contains("robot.rest_rad") && error.contains("6 angles for the 7 joints"),
        "{error}"
    );
    let scene = with_robot("tiny", &RIZON.replace("-1.72", "-2.9")).unwrap();
    let error = Arm::for_scene(&scene).unwrap_err().to_string();
    assert!(
        error.contains("robot.park_rad") && error.contains("joint4"),
        "{error}"
    );
    let scene = with_robot(
        "tiny",
        &RIZON.replace(
            "model = \"flexiv_rizon4\"",
            "urdf = \"/nonexistent/arm.urdf\"",
        ),
    )
    .unwrap();
    let error = Arm::for_scene(&scene).unwrap_err().to_string();
    assert!(error.contains("/nonexistent/arm.urdf"), "{error}");
}

/// `transformed/joint.npy` of a generated robot episode: serial -> timestamp -> 7 angles, one
/// entry per frame, and the arm at those angles puts its TCP where `tcp_base.npy` says (the
/// base frame there is the world, the table marker's).
#[cfg(feature = "render")]
#[test]
fn generated_robot_episodes_record_joint_angles_that_reproduce_the_tcp() {
    use alignsim::demo::FrameSampling;
    use alignsim::formats::episode::ImageFormat;
    use alignsim::formats::npy::{self, Value};
    use alignsim::generate::{GenerateOptions, generate};
    use nalgebra::{Quaternion, UnitQuaternion, Vector3};

    let scene = with_robot("tiny", RIZON).unwrap();
    let arm = Arm::for_scene(&scene).unwrap().unwrap();
    let out = common::temp_dir("issue_11_arm_generate");
    let options = GenerateOptions {
        scene_file: "tiny+robot".into(),
        scene_sha256: String::new(),
        scene,
        episodes: 1,
        seed: 3,
        embodiments: vec![Embodiment::Robot, Embodiment::Human],
        workers: 1,
        shard: None,
        resume: false,
        image_format: ImageFormat::Jpg,
        sampling: FrameSampling::default(),
        retry_failed: false,
    };
    let manifest = generate(&out, &options, &|_| {}).unwrap();
    let episodes = &manifest.episodes[0].episodes;
    let robot_dir = out.join(&episodes[0].dir);
    let human_dir = out.join(&episodes[1].dir);
    assert!(!human_dir.join("transformed/joint.npy").exists());
    let read = |path: &std::path::Path| npy::read(&std::fs::read(path).unwrap()).unwrap();
    let joints = read(&robot_dir.join("transformed/joint.npy"));
    let tcp_base = read(&robot_dir.join("transformed/tcp_base.npy"));
    let Value::Dict(serials) = &joints else {
        panic!("{joints:?}")
    };
    assert_eq!(serials.len(), 2);
    let (serial, per_time) = &serials[0];
    let Value::Str(serial) = serial else { panic!() };
    let Value::Dict(per_time) = per_time else {
        panic!()
    };
    let Some(Value::List(tcps)) = tcp_base.get(serial) else {
        panic!("{tcp_base:?}")
    };
    assert_eq!(per_time.len(), tcps.len());
    assert!(per_time.len() > 20);
    for ((t, q), tcp) in per_time.iter().zip(tcps) {
        let Value::Array(q) = q else { panic!() };
        let q = q.data.to_f64().unwrap();
        assert_eq!(q.len(), 7);
        assert_eq!(Some(t), tcp.get("timestamp"));
        let Some(Value::Array(pose)) = tcp.get("tcp") else {
            panic!()
        };
        let p = pose.data.to_f64().unwrap();
        let reached = arm.tcp(&q).unwrap();
        let dp = (reached.translation.vector - Vector3::new(p[0], p[1], p[2])).norm();
        let target = UnitQuaternion::from_quaternion(Quaternion::new(p[3], p[4], p[5], p[6]));
        let dr = (reached.rotation.inverse() * target).angle();
        assert!(
            dp < 1e-3 && dr < 1f64.to_radians(),
            "{t:?}: {dp} m, {dr} rad"
        );
    }
    std::fs::remove_dir_all(&out).unwrap();
}

/// Pixels whose centre (OpenCV: pixel i's centre at u = i) lies inside a projected triangle of
/// the arm's link meshes as the URDF ships them (unsimplified), each at its link's pose.
#[cfg(feature = "render")]
fn projected_mask(arm: &Arm, q: &[f64], camera: &alignsim::scene::camera::Camera) -> Vec<bool> {
    use alignsim::synth::arm::mesh::read_stl;
    use nalgebra::Point3;
    let intrinsics = &camera.intrinsics;
    let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
    let mut mask = vec![false; w * h];
    for (visual, pose) in arm.model.visuals.iter().zip(arm.visual_poses(q).unwrap()) {
        let mesh = read_stl(&visual.mesh, visual.scale).unwrap();
        let to_camera = camera.world_to_camera * pose;
        for corners in mesh.positions_m.chunks_exact(3) {
            let projected: Vec<(f64, f64)> = corners
                .iter()
                .filter_map(|c| {
                    let p =
                        to_camera * Point3::new(f64::from(c[0]), f64::from(c[1]), f64::from(c[2]));
                    (p.z > 0.05).then(|| {
                        (
                            intrinsics.fx * p.x / p.z + intrinsics.cx,
                            intrinsics.fy * p.y / p.z + intrinsics.cy,
                        )
                    })
                })
                .collect();
            let [a, b, c] = projected.as_slice() else {
                continue;
            };
            let edge = |p: &(f64, f64), q: &(f64, f64), x: f64, y: f64| {
                (q.0 - p.0) * (y - p.1) - (q.1 - p.1) * (x - p.0)
            };
            let u0 = a.0.min(b.0).min(c.0).ceil().max(0.0) as usize;
            let u1 = a.0.max(b.0).max(c.0).floor().min(w as f64 - 1.0);
            let v0 = a.1.min(b.1).min(c.1).ceil().max(0.0) as usize;
            let v1 = a.1.max(b.1).max(c.1).floor().min(h as f64 - 1.0);
            if u1 < 0.0 || v1 < 0.0 {
                continue;
            }
            for v in v0..=v1 as usize {
                for u in u0..=u1 as usize {
                    let (x, y) = (u as f64, v as f64);
                    let e = [edge(a, b, x, y), edge(b, c, x, y), edge(c, a, x, y)];
                    if e.iter().all(|&s| s >= 0.0) || e.iter().all(|&s| s <= 0.0) {
                        mask[v * w + u] = true;
                    }
                }
            }
        }
    }
    mask
}

/// The arm as drawn (simplified meshes, through the GPU pipeline and the scene's attachments)
/// against the URDF's own meshes projected through the pinhole model at the same posture: the
/// silhouettes agree to within 2 pixels everywhere and overlap by more than 99 % (measured
/// 0.996-0.998).
#[cfg(feature = "render")]
#[test]
fn the_rendered_arm_silhouette_matches_its_projected_meshes() {
    use alignsim::render::{Lighting, RenderScene, Renderer, View};
    use alignsim::scene::camera::{Camera, Intrinsics, look_at};
    use nalgebra::{Point3, Vector3};

    // Root on the floor and no coupling, so neither column nor coupling is drawn: only the
    // URDF's links.
    let spec = format!(
        "{}mount_length_m = 0.0\n",
        RIZON.replace("[0.0, -0.50, 0.75]", "[0.0, 0.0, 0.0]")
    );
    let scene = with_robot("tiny", &spec).unwrap();
    let arm = Arm::for_scene(&scene).unwrap().unwrap();
    let intrinsics = Intrinsics::from_spec(&common::load("pick_place").cameras[0]);
    let camera = Camera {
        name: "oblique".into(),
        intrinsics,
        world_to_camera: look_at(
            &Point3::new(1.3, -0.9, 0.9),
            &Point3::new(0.0, 0.1, 0.35),
            &Vector3::z(),
        ),
        tcp_to_camera: None,
    };
    let lighting = Lighting {
        direction: Vector3::new(0.2, 0.3, -1.0).normalize(),
        intensity: 0.8,
        color: [1.0; 3],
        ambient: 0.3,
    };
    let mut render_scene = RenderScene::new(
        Vec::new(),
        lighting,
        vec![camera.clone()],
        Point3::new(0.0, 0.0, 0.3),
        1.0,
    );
    render_scene.add_arm(&arm).unwrap();
    assert_eq!(render_scene.objects.len(), arm.model.visuals.len());
    let mut renderer = Renderer::new().expect("a Vulkan adapter (run tools/setup.sh)");
    renderer.load(&render_scene);
    let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
    for q in [
        arm.rest_rad.clone(),
        arm.park_rad.clone(),
        vec![0.4, 0.9, -0.3, -1.4, 0.5, 2.0, 1.0],
    ] {
        let poses = render_scene.poses_with_arm(None, Some(&q));
        let view = View {
            camera: &render_scene.cameras[0],
            poses: &poses,
            shadows: true,
            reuse_shadow_map: false,
            noise_seed: 0,
        };
        let image = renderer.render(&render_scene, &[view]).unwrap().remove(0);
        let drawn: Vec<bool> = image.depth_m.iter().map(|&z| z > 0.0).collect();
        let projected = projected_mask(&arm, &q, &camera);
        let both = drawn
            .iter()
            .zip(&projected)
            .filter(|(a, b)| **a && **b)
            .count();
        let either = drawn
            .iter()
            .zip(&projected)
            .filter(|(a, b)| **a || **b)
            .count();
        assert!(either > 5_000, "the arm fills {either} pixels");
        let iou = both as f64 / either as f64;
        // Every pixel set in one mask has a set pixel of the other within 2 pixels.
        let near = |mask: &[bool], u: usize, v: usize| {
            (v.saturating_sub(2)..=(v + 2).min(h - 1))
                .any(|y| (u.saturating_sub(2)..=(u + 2).min(w - 1)).any(|x| mask[y * w + x]))
        };
        let mut stray = 0;
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                if (drawn[i] && !near(&projected, u, v)) || (projected[i] && !near(&drawn, u, v)) {
                    stray += 1;
                }
            }
        }
        println!("posture {q:?}: {either} pixels, IoU {iou:.4}, {stray} beyond 2 px");
        assert!(iou > 0.99, "IoU {iou}");
        assert_eq!(stray, 0);
    }
}

/// The gripper drawn on a parked arm (human episodes) sits where the arm's TCP is: its palm at
/// the palm's offset above the parked TCP, the approach pointing the way the TCP's z does.
#[cfg(feature = "render")]
#[test]
fn a_parked_arm_carries_the_gripper_at_its_tcp() {
    use alignsim::render::{Attachment, RenderScene};
    use alignsim::scene::camera::rh20t_tcp;
    use alignsim::synth::sim::{EffectorGeometry, SceneInstance};
    use nalgebra::Vector3;

    let scene = with_robot("tiny", RIZON).unwrap();
    let arm = Arm::for_scene(&scene).unwrap().unwrap();
    let layout = SceneInstance::sample(&scene, 5);
    let mut render_scene = RenderScene::for_episode(&scene, &layout, Embodiment::Human, 5);
    let before = render_scene.objects.len();
    render_scene.add_arm(&arm).unwrap();
    let geometry = EffectorGeometry::gripper(&scene.gripper);
    render_scene.add_parked_gripper(&geometry);
    let added = &render_scene.objects[before..];
    let on_flange = added
        .iter()
        .filter(|o| o.attachment == Attachment::ArmFlange)
        .count();
    // The coupling, the palm and two fingers.
    assert_eq!(on_flange, 1 + geometry.palm_parts.len() + 2);
    let poses = render_scene.poses(None);
    let tcp = arm.tcp(&arm.park_rad).unwrap();
    // The flange's objects in order: the coupling, then the palm.
    let palm_index = (before..render_scene.objects.len())
        .filter(|&i| render_scene.objects[i].attachment == Attachment::ArmFlange)
        .nth(1)
        .unwrap();
    let palm = poses[palm_index];
    // rh20t_tcp(palm frame) is the TCP frame; the palm part sits at its offset along palm z.
    let palm_frame =
        palm * nalgebra::Isometry3::translation(0.0, 0.0, -geometry.palm_parts[0].position_m[2]);
    let back = rh20t_tcp(&palm_frame);
    assert!((back.translation.vector - tcp.translation.vector).norm() < 1e-9);
    assert!((back.rotation.inverse() * tcp.rotation).angle() < 1e-9);
    // The palm is above the TCP along the approach's reverse.
    let up = tcp.rotation * -Vector3::z();
    let lift = (palm.translation.vector - tcp.translation.vector).dot(&up);
    assert!(
        (lift - geometry.palm_parts[0].position_m[2]).abs() < 1e-9,
        "{lift}"
    );
}

/// `robot.urdf` is read relative to the scene file, and its meshes relative to the URDF: a copy
/// of the Rizon beside a scene file gives the built-in arm's kinematics, its meshes from the copy.
#[test]
fn a_urdf_file_resolves_against_the_scene_file() {
    use alignsim::synth::arm::MeshSource;
    let dir = common::temp_dir("issue_11_arm_urdf");
    let robot_dir = dir.join("robot");
    std::fs::create_dir_all(robot_dir.join("graphics")).unwrap();
    let assets = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/flexiv_rizon4");
    std::fs::copy(
        assets.join("flexiv_rizon4.urdf"),
        robot_dir.join("arm.urdf"),
    )
    .unwrap();
    for entry in std::fs::read_dir(assets.join("graphics")).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(
            &path,
            robot_dir.join("graphics").join(path.file_name().unwrap()),
        )
        .unwrap();
    }
    let mut tree = common::tree("tiny");
    let spec = RIZON.replace("model = \"flexiv_rizon4\"", "urdf = \"robot/arm.urdf\"");
    tree.insert("robot".into(), toml::Value::Table(spec.parse().unwrap()));
    let scene_file = dir.join("scene.toml");
    std::fs::write(&scene_file, toml::to_string(&tree).unwrap()).unwrap();
    let from_file = Arm::for_scene(&alignsim::Scene::load(&scene_file).unwrap())
        .unwrap()
        .unwrap();
    let builtin = Arm::for_scene(&with_robot("tiny", RIZON).unwrap())
        .unwrap()
        .unwrap();
    assert_eq!(from_file.model.joints, builtin.model.joints);
    for visual in &from_file.model.visuals {
        let MeshSource::File(path) = &visual.mesh else {
            panic!("{:?}", visual.mesh)
        };
        assert!(
            path.starts_with(&robot_dir) && path.is_file(),
            "{}",
            path.display()
        );
    }
    let (a, b) = (
        from_file.tcp(&from_file.rest_rad).unwrap(),
        builtin.tcp(&builtin.rest_rad).unwrap(),
    );
    assert!((a.translation.vector - b.translation.vector).norm() < 1e-12);
    std::fs::remove_dir_all(&dir).unwrap();
}
