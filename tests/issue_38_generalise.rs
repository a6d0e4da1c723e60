//! Issue 38: robot voxels in a fixed workspace frame, fused from every calibrated camera, so a
//! moved camera with its correct extrinsics sees the same grid.

use alignsim::geometry::{DepthView, VOXEL_CHANNELS, VoxelConfig, Voxelizer, reference};
use alignsim::scene::camera::Intrinsics;
use nalgebra::{Isometry3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SMALL: Intrinsics = Intrinsics {
    width: 160,
    height: 120,
    fx: 150.0,
    fy: 150.0,
    cx: 79.5,
    cy: 59.5,
};

/// A camera at `eye` looking at `target`, as camera-to-world in the optical convention (z
/// forward, y down: world up is the image's up).
fn looking_at(eye: [f64; 3], target: [f64; 3]) -> Isometry3<f64> {
    Isometry3::face_towards(
        &Point3::from(eye),
        &Point3::from(target),
        &-Vector3::z(), // the optical y axis points down
    )
}

/// Random colour and depth in 0.5..1.5 m with a few holes.
fn random_view(seed: u64) -> (Vec<u8>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = (SMALL.width * SMALL.height) as usize;
    let depth = (0..n)
        .map(|_| {
            if rng.random_range(0..10) == 0 {
                0.0
            } else {
                rng.random_range(0.5..1.5)
            }
        })
        .collect();
    let color = (0..3 * n).map(|_| rng.random()).collect();
    (color, depth)
}

#[test]
fn fused_views_are_the_voxels_of_their_union_point_cloud() {
    let poses = [
        looking_at([0.0, -0.6, 0.7], [0.0, 0.0, 0.0]),
        looking_at([0.5, 0.3, 0.8], [0.0, 0.0, 0.05]),
    ];
    let frames = [random_view(1), random_view(2)];
    let config = VoxelConfig {
        bounds_min_m: [-0.6, -0.6, -0.2],
        bounds_max_m: [0.6, 0.6, 1.0],
        cells: 24,
    };
    let views: Vec<DepthView<'_>> = frames
        .iter()
        .zip(&poses)
        .map(|((color, depth), pose)| DepthView {
            intrinsics: &SMALL,
            color_rgb: color,
            depth_m: depth,
            camera_to_world: Some(pose),
        })
        .collect();
    let mut voxelizer = Voxelizer::new(config.clone()).unwrap();
    let mut fused = vec![0.0f32; config.voxel_count() * VOXEL_CHANNELS];
    voxelizer.dense_views_into(&views, &mut fused).unwrap();
    // The reference: both clouds back-projected, concatenated, then binned with a map.
    let union = reference::dense_views(&views, &config).unwrap();
    assert_eq!(fused, union, "fused voxels differ from the union cloud's");
    // Both views matter: cells only one of them fills exist, and the fused grid has more
    // occupied cells than either alone.
    let occupied = |tokens: &[f32]| -> Vec<bool> {
        tokens.chunks(VOXEL_CHANNELS).map(|t| t[9] > 0.0).collect()
    };
    let alone: Vec<Vec<bool>> = views
        .iter()
        .map(|view| occupied(&voxelizer.dense(view).unwrap()))
        .collect();
    let both = occupied(&fused);
    let count = |cells: &[bool]| cells.iter().filter(|&&c| c).count();
    assert!(count(&both) > count(&alone[0]).max(count(&alone[1])));
    for cell in 0..both.len() {
        assert_eq!(both[cell], alone[0][cell] || alone[1][cell], "cell {cell}");
    }
    // The sparse form keeps the same occupied cells and tokens.
    let sparse = voxelizer.sparse_views(&views, None, 0).unwrap();
    assert_eq!(sparse.len(), count(&both));
    for (token, &linear) in sparse
        .tokens
        .chunks(VOXEL_CHANNELS)
        .zip(&sparse.voxel_index)
    {
        let l = linear as usize;
        assert_eq!(token, &fused[l * VOXEL_CHANNELS..(l + 1) * VOXEL_CHANNELS]);
    }
    // A view whose buffers do not match its intrinsics fails the whole call, naming the size.
    let short = DepthView {
        depth_m: &frames[0].1[1..],
        ..views[0]
    };
    let error = voxelizer
        .dense_views_into(&[views[1], short], &mut fused)
        .unwrap_err();
    assert!(error.to_string().contains("160x120"), "{error}");
}

/// A static tabletop: a 0.4 m square table top at z = 0 and a 10 cm box on it, ray-cast from
/// `camera_to_world` into metric depth along the optical axis (0 where a ray misses).
fn ray_cast(camera_to_world: &Isometry3<f64>) -> (Vec<u8>, Vec<f32>) {
    let k = SMALL;
    let eye = camera_to_world.translation.vector;
    let (box_min, box_max) = ([0.02, -0.05, 0.0], [0.12, 0.05, 0.1]);
    let mut depth = Vec::new();
    let mut color = Vec::new();
    for v in 0..k.height {
        for u in 0..k.width {
            let ray = Vector3::new(
                (f64::from(u) - k.cx) / k.fx,
                (f64::from(v) - k.cy) / k.fy,
                1.0,
            );
            let d = camera_to_world.rotation * ray; // t along d is the optical-axis depth
            let mut hit: Option<(f64, [u8; 3])> = None;
            // The box, by slabs.
            let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
            for a in 0..3 {
                let (p, q) = ((box_min[a] - eye[a]) / d[a], (box_max[a] - eye[a]) / d[a]);
                t0 = t0.max(p.min(q));
                t1 = t1.min(p.max(q));
            }
            if t0 <= t1 && t0 > 0.0 {
                hit = Some((t0, [200, 30, 30]));
            }
            // The table top.
            let t = -eye.z / d.z;
            let p = eye + t * d;
            if t > 0.0 && p.x.abs() <= 0.2 && p.y.abs() <= 0.2 && hit.is_none_or(|(h, _)| t < h) {
                hit = Some((t, [120, 120, 120]));
            }
            let (z, rgb) = hit.map_or((0.0, [0, 0, 0]), |(t, c)| (t as f32, c));
            depth.push(z);
            color.extend_from_slice(&rgb);
        }
    }
    (color, depth)
}

/// Occupied cells of a dense grid, as (i, j, k).
fn occupied_cells(config: &VoxelConfig, tokens: &[f32]) -> Vec<[usize; 3]> {
    tokens
        .chunks(VOXEL_CHANNELS)
        .enumerate()
        .filter(|(_, t)| t[9] > 0.0)
        .map(|(l, _)| config.cell(l))
        .collect()
}

/// The share of `a`'s cells with a cell of `b` at most one cell away on every axis.
fn within_a_voxel(a: &[[usize; 3]], b: &[[usize; 3]]) -> f64 {
    let near = a
        .iter()
        .filter(|p| {
            b.iter()
                .any(|q| (0..3).all(|axis| p[axis].abs_diff(q[axis]) <= 1))
        })
        .count();
    near as f64 / a.len().max(1) as f64
}

#[test]
fn a_moved_camera_with_its_extrinsics_sees_the_same_workspace_voxels() {
    let config = VoxelConfig {
        bounds_min_m: [-0.3, -0.3, -0.05],
        bounds_max_m: [0.3, 0.3, 0.25],
        cells: 24, // 2.5 cm across, 1.25 cm high
    };
    let nominal = looking_at([0.0, -0.35, 0.9], [0.0, 0.0, 0.0]);
    // Moved 10 cm and turned 5 degrees about its own vertical axis.
    let moved = {
        let shifted = looking_at([0.07, -0.3, 0.96], [0.0, 0.0, 0.0]);
        shifted * nalgebra::UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 5f64.to_radians())
    };
    assert!((moved.translation.vector - nominal.translation.vector).norm() > 0.09);
    let grid = |frame: &(Vec<u8>, Vec<f32>), pose: Option<&Isometry3<f64>>| {
        let view = DepthView {
            intrinsics: &SMALL,
            color_rgb: &frame.0,
            depth_m: &frame.1,
            camera_to_world: pose,
        };
        Voxelizer::new(config.clone())
            .unwrap()
            .dense(&view)
            .unwrap()
    };
    let (a, b) = (ray_cast(&nominal), ray_cast(&moved));
    let cells_a = occupied_cells(&config, &grid(&a, Some(&nominal)));
    let cells_b = occupied_cells(&config, &grid(&b, Some(&moved)));
    assert!(
        cells_a.len() > 300,
        "{} cells: the table is not in view",
        cells_a.len()
    );
    let (ab, ba) = (
        within_a_voxel(&cells_a, &cells_b),
        within_a_voxel(&cells_b, &cells_a),
    );
    assert!(
        ab >= 0.99 && ba >= 0.99,
        "within a voxel: {ab:.3} / {ba:.3}"
    );
    // The box's top (z 0.1) is in the same layer of cells from both cameras.
    let top = |cells: &[[usize; 3]]| cells.iter().map(|c| c[2]).max().unwrap();
    assert_eq!(top(&cells_a), top(&cells_b));
    // The check has teeth: the moved camera's depth placed with the nominal extrinsics (a
    // stale calibration) misses by several voxels.
    let stale = occupied_cells(&config, &grid(&b, Some(&nominal)));
    let wrong = within_a_voxel(&stale, &cells_a);
    assert!(wrong < 0.9, "a stale calibration still matched {wrong:.3}");
}

/// Frame 0 of a one-episode robot job on the tiny scene (two fixed cameras), optionally with
/// the overhead camera moved, voxelised as `inputs` says.
#[cfg(feature = "render")]
fn tiny_grid(
    dir: &std::path::Path,
    move_overhead: bool,
    inputs: &alignsim::data::RobotInputs,
) -> Vec<[usize; 3]> {
    use alignsim::formats::episode::ImageFormat;
    if !dir.exists() {
        let mut job =
            crate::common::tiny_job(1, 3, ImageFormat::Png, alignsim::FrameSampling::default());
        job.embodiments = vec![alignsim::Embodiment::Robot];
        if move_overhead {
            let overhead = &mut job.scene.cameras[0];
            assert_eq!(overhead.name, "104122061850");
            // 10 cm sideways and down, looking 4 cm off the old target: about 5 degrees.
            overhead.eye_m = Some([0.08, -0.06, 1.72]);
            overhead.look_at_m = Some([0.04, 0.0, 0.75]);
        }
        alignsim::generate::generate(dir, &job, &|_| {}).unwrap();
    }
    let index =
        alignsim::train::robot::robot_index(&[dir.to_path_buf()], &Default::default()).unwrap();
    let first = index.samples_of(&[0])[0];
    assert_eq!(first.frame, 0);
    let batch = inputs.batch(&index, &[first]).unwrap();
    if !inputs.frame.is_camera() {
        // The table top (z = 0.75 m) fills most occupied cells of a workspace grid.
        let heights: Vec<f32> = batch
            .values
            .chunks(VOXEL_CHANNELS)
            .filter(|t| t[9] > 0.0)
            .map(|t| t[2])
            .collect();
        let on_table = heights.iter().filter(|&&z| (z - 0.75).abs() < 0.02).count();
        assert!(
            on_table * 2 > heights.len(),
            "{on_table} of {} cells at the table top",
            heights.len()
        );
    }
    occupied_cells(&inputs.voxels, &batch.values)
}

/// The generated scene, not a ray cast: the tiny scene's first frame seen by its cameras at
/// their nominal poses and with the overhead camera moved 10 cm: the workspace grid (both
/// cameras fused) keeps its cells (within a voxel, and IoU >= 0.9); the paper's camera-frame
/// grid of that camera does not (IoU < 0.5).
#[cfg(feature = "render")]
#[test]
fn a_generated_scene_keeps_its_workspace_grid_when_a_camera_moves() {
    use alignsim::data::RobotInputs;
    let root = crate::common::RemovedAfter(crate::common::temp_dir("issue38-moved-camera"));
    let (nominal, moved) = (root.join("nominal"), root.join("moved"));
    let workspace = RobotInputs::workspace(21);
    let a = tiny_grid(&nominal, false, &workspace);
    let b = tiny_grid(&moved, true, &workspace);
    assert!(a.len() > 100, "{} occupied cells", a.len());
    let (ab, ba) = (within_a_voxel(&a, &b), within_a_voxel(&b, &a));
    assert!(
        ab >= 0.97 && ba >= 0.97,
        "workspace grid within a voxel: {ab:.3} / {ba:.3}"
    );
    let camera = RobotInputs::default();
    let (ca, cb) = (
        tiny_grid(&nominal, false, &camera),
        tiny_grid(&moved, true, &camera),
    );
    let iou = |x: &[[usize; 3]], y: &[[usize; 3]]| {
        let both = x.iter().filter(|c| y.contains(c)).count();
        both as f64 / (x.len() + y.len() - both) as f64
    };
    // Exactly the same cells, measured: about 1.0 in the workspace frame, 0.15 in the camera's.
    let (workspace_iou, camera_iou) = (iou(&a, &b), iou(&ca, &cb));
    assert!(
        workspace_iou >= 0.9,
        "workspace grid IoU {workspace_iou:.3}"
    );
    assert!(
        camera_iou < 0.5,
        "camera-frame grid IoU {camera_iou:.3}: the move did not show"
    );
    // Naming the cameras: the overhead one alone is a subset of the fused grid.
    let overhead = RobotInputs {
        frame: alignsim::data::VoxelFrame::Workspace {
            cameras: vec!["104122061850".into()],
        },
        ..RobotInputs::workspace(21)
    };
    let alone = tiny_grid(&nominal, false, &overhead);
    assert!(alone.len() < a.len() && alone.iter().all(|c| a.contains(c)));
    // An unknown serial is named.
    let bad = RobotInputs {
        frame: alignsim::data::VoxelFrame::Workspace {
            cameras: vec!["000000000000".into()],
        },
        ..RobotInputs::workspace(21)
    };
    let index =
        alignsim::train::robot::robot_index(std::slice::from_ref(&nominal), &Default::default())
            .unwrap();
    let error = bad.batch(&index, &index.samples_of(&[0])[..1]).unwrap_err();
    assert!(error.to_string().contains("000000000000"), "{error}");
}

/// Occupied cells of frame 0 of the first episode in `dir`, voxelised as `inputs` says.
#[cfg(feature = "render")]
fn first_frame_cells(
    dir: &std::path::Path,
    inputs: &alignsim::data::RobotInputs,
) -> Vec<[usize; 3]> {
    let index =
        alignsim::train::robot::robot_index(&[dir.to_path_buf()], &Default::default()).unwrap();
    let first = index.samples_of(&[0])[0];
    let batch = inputs.batch(&index, &[first]).unwrap();
    occupied_cells(&inputs.voxels, &batch.values)
}

/// `frame = { kind = "base" }`: the robot base comes from the in-hand camera's calibration
/// (rh20t_api's `extrinsics_base_aligned`), so when the table marker, the calibration's world,
/// is moved (every camera's extrinsics rewritten by NumPy as another RH20T calibration would
/// give them, the calibration TCP in the base frame unchanged), the base grid keeps its cells
/// while the workspace grid moves with the marker. On alignsim's own episodes the base is the
/// world, so both grids agree there.
#[cfg(feature = "render")]
#[test]
fn the_base_grid_stays_put_when_the_marker_moves() {
    use alignsim::data::{RobotInputs, VoxelFrame};
    let Some(python) = crate::common::numpy_python() else {
        return;
    };
    let root = crate::common::RemovedAfter(crate::common::temp_dir("issue38-base"));
    let (nominal, moved) = (root.join("nominal"), root.join("moved"));
    let mut job = crate::common::tiny_job(
        1,
        3,
        alignsim::formats::episode::ImageFormat::Png,
        alignsim::FrameSampling::default(),
    );
    job.scene = crate::issue_10_round_trip::tiny_with_in_hand().0;
    job.embodiments = vec![alignsim::Embodiment::Robot];
    alignsim::generate::generate(&nominal, &job, &|_| {}).unwrap();
    let copied = std::process::Command::new("cp")
        .arg("-r")
        .arg(&nominal)
        .arg(&moved)
        .status()
        .unwrap();
    assert!(copied.success());
    // The marker 12 cm along x, 8 cm along y and 5 cm up, turned 20 degrees about z: every
    // camera's world-to-camera E becomes E inv(W).
    let calib = std::fs::read_dir(moved.join("calib"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path()
        .join("extrinsics.npy");
    let script = "import sys, numpy as np\n\
        p = sys.argv[1]\n\
        d = np.load(p, allow_pickle=True).item()\n\
        a = np.radians(20.0)\n\
        w = np.array([[np.cos(a), -np.sin(a), 0, 0.12], [np.sin(a), np.cos(a), 0, 0.08], [0, 0, 1, 0.05], [0, 0, 0, 1.0]])\n\
        np.save(p, {k: np.stack([v[0] @ np.linalg.inv(w)]) for k, v in d.items()})\n";
    let output = std::process::Command::new(&python)
        .args(["-c", script])
        .arg(&calib)
        .output()
        .unwrap();
    crate::common::assert_success(&output);
    let inputs = |frame: VoxelFrame| RobotInputs {
        frame,
        ..RobotInputs::workspace(21)
    };
    let base = inputs(VoxelFrame::Base { cameras: vec![] });
    let workspace = inputs(VoxelFrame::Workspace { cameras: vec![] });
    let (base_a, base_b) = (
        first_frame_cells(&nominal, &base),
        first_frame_cells(&moved, &base),
    );
    let (work_a, work_b) = (
        first_frame_cells(&nominal, &workspace),
        first_frame_cells(&moved, &workspace),
    );
    assert!(base_a.len() > 100, "{} occupied cells", base_a.len());
    // alignsim's base is its world: the same grid.
    assert_eq!(base_a, work_a);
    let iou = |x: &[[usize; 3]], y: &[[usize; 3]]| {
        let both = x.iter().filter(|c| y.contains(c)).count();
        both as f64 / (x.len() + y.len() - both) as f64
    };
    let (base_iou, workspace_iou) = (iou(&base_a, &base_b), iou(&work_a, &work_b));
    assert!(
        base_iou >= 0.95 && within_a_voxel(&base_a, &base_b) >= 0.99,
        "base grid after the marker moved: IoU {base_iou:.3}"
    );
    assert!(
        workspace_iou < 0.5,
        "workspace grid IoU {workspace_iou:.3}: the marker move did not show"
    );
    // An RH20T episode without the in-hand camera's calibration names what is missing.
    let index =
        alignsim::train::robot::robot_index(std::slice::from_ref(&nominal), &Default::default())
            .unwrap();
    let mut stripped = index.clone();
    stripped.episodes[0].episode.metadata = serde_json::json!({});
    stripped.episodes[0]
        .episode
        .calib
        .world_to_camera
        .retain(|(serial, _)| serial != crate::issue_10_round_trip::IN_HAND);
    let error = base
        .batch(&stripped, &stripped.samples_of(&[0])[..1])
        .unwrap_err()
        .to_string();
    assert!(error.contains("in-hand camera 104422070042"), "{error}");
}

/// `[inputs] frame` in a robot config: the workspace frame reads from TOML, is written to the
/// run's config only when asked for (older configs read and hash as before), and the paper's
/// camera-frame box with it is refused naming the fields.
#[test]
fn the_workspace_frame_is_a_config_field_checked_against_the_box() {
    use alignsim::data::VoxelFrame;
    use alignsim::run::config::RobotConfig;
    let dir = crate::common::RemovedAfter(crate::common::temp_dir("issue38-config"));
    std::fs::create_dir_all(&*dir).unwrap();
    let load = |text: &str| {
        let path = dir.join("robot.toml");
        std::fs::write(&path, text).unwrap();
        RobotConfig::load(&path).and_then(|mut c| c.validate().map(|()| c))
    };
    let config = load(
        "[inputs]\nframe = { kind = \"workspace\", cameras = [\"104122061850\"] }\n\
         voxels = { bounds_min_m = [-0.5, -0.5, 0.7], bounds_max_m = [0.5, 0.5, 1.7], cells = 21 }\n",
    )
    .unwrap();
    assert_eq!(
        config.inputs.frame,
        VoxelFrame::Workspace {
            cameras: vec!["104122061850".into()]
        }
    );
    let error = load("[inputs]\nframe = { kind = \"workspace\" }\n").unwrap_err();
    let message = error.to_string();
    assert!(
        message.contains("inputs.voxels") && message.contains("bounds_min_m"),
        "{message}"
    );
    // The base frame too needs its box; an unknown frame is named.
    let error = load("[inputs]\nframe = { kind = \"base\" }\n").unwrap_err();
    assert!(
        error.to_string().contains("inputs.frame is base"),
        "{error}"
    );
    let base = load(
        "[inputs]\nframe = { kind = \"base\" }\n\
         voxels = { bounds_min_m = [-0.5, -0.5, 0.7], bounds_max_m = [0.5, 0.5, 1.7], cells = 21 }\n",
    )
    .unwrap();
    assert_eq!(base.inputs.frame, VoxelFrame::Base { cameras: vec![] });
    let error = load("[inputs]\nframe = { kind = \"marker\" }\n").unwrap_err();
    assert!(error.to_string().contains("marker"), "{error}");
    // The default stays out of the serialised config, so existing runs' JSON is unchanged.
    let default = serde_json::to_value(RobotConfig::default()).unwrap();
    assert!(default["inputs"].get("frame").is_none(), "{default}");
    let workspace = serde_json::to_value(&config).unwrap();
    assert_eq!(workspace["inputs"]["frame"]["kind"], "workspace");
}

/// `train robot` and `eval` on workspace inputs, end to end on a generated tiny-scene job: the
/// run records the frame, the voxel cache fills with fused grids and is read back, and `eval`
/// gives the same predictions from the cache as without it.
#[cfg(feature = "render")]
#[test]
fn a_robot_run_trains_and_evaluates_on_workspace_voxels_through_the_cache() {
    use crate::common;
    let root = common::RemovedAfter(common::temp_dir("issue38-train"));
    let data = root.join("data");
    let mut job = common::tiny_job(
        4,
        11,
        alignsim::formats::episode::ImageFormat::Jpg,
        alignsim::FrameSampling::default(),
    );
    job.embodiments = vec![alignsim::Embodiment::Robot];
    alignsim::generate::generate(&data, &job, &|_| {}).unwrap();
    let config = root.join("robot.toml");
    std::fs::write(
        &config,
        "[model]\nwidth = 32\nlatents = 8\nheads = 2\nhidden = 32\n\
         [inputs]\nframe = { kind = \"workspace\" }\n\
         voxels = { bounds_min_m = [-0.5, -0.5, 0.7], bounds_max_m = [0.5, 0.5, 1.7], cells = 8 }\n\
         [split]\ntrain_fraction = 0.5\nval_fraction = 0.25\ntest_fraction = 0.25\n\
         [train]\nbatch_size = 8\nsamples_per_epoch = 32\n",
    )
    .unwrap();
    let (run, cache) = (root.join("run"), root.join("cache"));
    let output = common::alignsim()
        .args(["train", "robot", "--epochs", "1", "--data"])
        .arg(&data)
        .arg("--config")
        .arg(&config)
        .arg("--cache")
        .arg(&cache)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    common::assert_success(&output);
    let recorded: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(recorded["robot"]["inputs"]["frame"]["kind"], "workspace");
    let cached = walk_count(&cache);
    assert!(cached > 0, "no voxel cache entries");
    let eval = |cache: Option<&std::path::Path>, csv: &str| {
        let mut command = common::alignsim();
        command
            .args(["eval", "--run"])
            .arg(&run)
            .arg("--predictions")
            .arg(root.join(csv));
        if let Some(dir) = cache {
            command.arg("--cache").arg(dir);
        }
        common::assert_success(&command.output().unwrap());
        std::fs::read_to_string(root.join(csv)).unwrap()
    };
    let through_cache = eval(Some(&cache), "cached.csv");
    let direct = eval(None, "direct.csv");
    assert!(through_cache.lines().count() > 1);
    assert_eq!(
        through_cache, direct,
        "cached fused grids predict differently"
    );
}

/// Files below `dir`.
#[cfg(feature = "render")]
fn walk_count(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir).map_or(0, |entries| {
        entries
            .flatten()
            .map(|e| {
                let path = e.path();
                if path.is_dir() { walk_count(&path) } else { 1 }
            })
            .sum()
    })
}

// ---- Item 5: cross-configuration through the RH20T reader ----

/// RH20T-style robot episodes of the tiny scene into `dir`, seen by rig A (the scene's cameras:
/// cfg2's overhead 104122061850 and front 036422060215) or by rig B, as another configuration
/// would place its cameras: other serials (one an L515, whose depth RH20T stores in
/// quarter-millimetres), the overhead camera 10 cm off and tilted about 5 degrees, the second
/// camera moved from the front to the front-right corner (about 30 degrees around the table).
#[cfg(feature = "render")]
fn rig_episodes(dir: &std::path::Path, episodes: u64, seed: u64, rig_b: bool) {
    let mut job = crate::common::tiny_job(
        episodes,
        seed,
        alignsim::formats::episode::ImageFormat::Jpg,
        alignsim::FrameSampling::default(),
    );
    job.embodiments = vec![alignsim::Embodiment::Robot];
    if rig_b {
        let cameras = &mut job.scene.cameras;
        assert_eq!(cameras.len(), 2);
        cameras[0].name = "750612070851".into();
        cameras[0].eye_m = Some([0.08, -0.06, 1.72]);
        cameras[0].look_at_m = Some([0.04, 0.0, 0.75]);
        cameras[1].name = "f0461559".into();
        cameras[1].eye_m = Some([0.47, -0.82, 1.2]);
        cameras[1].look_at_m = Some([0.0, 0.0, 0.78]);
    }
    alignsim::generate::generate(dir, &job, &|_| {}).unwrap();
}

/// Issue 38 item 5: a workspace-frame robot model trained through the RH20T reader
/// (`--data rh20t:DIR`) on episodes of one camera rig scores far above the majority class on
/// episodes of another rig (other serials, depth units and poses), read the same way: the
/// reader's calib extrinsics put both rigs' voxels in the same grid.
#[cfg(feature = "render")]
#[test]
fn a_model_trained_on_one_rh20t_rig_reads_another_rig() {
    use crate::common;
    let root = common::RemovedAfter(common::temp_dir("issue38-rigs"));
    let (a, b) = (root.join("rig_a"), root.join("rig_b"));
    rig_episodes(&a, 10, 21, false);
    rig_episodes(&b, 4, 77, true);
    // What the RH20T reader sees of each rig: its serials and the calib poses of its cameras.
    let rig = |dir: &std::path::Path| {
        let dataset = alignsim::formats::rh20t::Dataset::open(dir, &Default::default()).unwrap();
        let episode = &dataset.scenes[0].episode;
        episode
            .cameras
            .iter()
            .map(|c| {
                let pose = c.world_to_camera.expect("calib extrinsics").inverse();
                (c.serial.clone(), pose.translation.vector)
            })
            .collect::<Vec<_>>()
    };
    let (rig_a, rig_b) = (rig(&a), rig(&b));
    let position = |rig: &[(String, nalgebra::Vector3<f64>)], serial: &str| {
        let found = rig.iter().find(|(s, _)| s == serial);
        found
            .unwrap_or_else(|| panic!("no camera {serial} in {rig:?}"))
            .1
    };
    assert_eq!(rig_a.len(), 2);
    assert_eq!(rig_b.len(), 2);
    // (rig A's camera, the one in its place in rig B)
    for (serial_a, serial_b) in [
        ("104122061850", "750612070851"),
        ("036422060215", "f0461559"),
    ] {
        let moved_m = (position(&rig_a, serial_a) - position(&rig_b, serial_b)).norm();
        assert!(moved_m > 0.09, "{serial_b} moved only {moved_m:.3} m");
    }
    let spec = |dir: &std::path::Path| format!("rh20t:{}", dir.display());
    let config = root.join("robot.toml");
    std::fs::write(
        &config,
        "[model]\nwidth = 32\nlatents = 8\nheads = 2\nhidden = 32\n\
         [inputs]\ntokens = \"sparse\"\ninput = { kind = \"motion\", frames_back = 2 }\n\
         frame = { kind = \"workspace\" }\n\
         voxels = { bounds_min_m = [-0.4, -0.4, 0.7], bounds_max_m = [0.4, 0.4, 1.3], cells = 16 }\n\
         [split]\ntrain_fraction = 0.8\nval_fraction = 0.2\ntest_fraction = 0.0\n\
         [train]\nseed = 1\nepochs = 20\nbatch_size = 16\nsamples_per_epoch = 480\nval_samples = 120\n\
         optimizer = { lr = 0.002 }\n",
    )
    .unwrap();
    let run = root.join("run");
    let output = common::alignsim()
        .args(["train", "robot", "--data", &spec(&a), "--config"])
        .arg(&config)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    common::assert_success(&output);
    let score = |data: &std::path::Path| {
        let output = common::alignsim()
            .args(["eval", "--run"])
            .arg(&run)
            .args(["--data", &spec(data), "--split", "all", "--json"])
            .output()
            .unwrap();
        common::assert_success(&output);
        let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        let confusion: Vec<Vec<u64>> = serde_json::from_value(report["confusion"].clone()).unwrap();
        let rows: Vec<u64> = confusion.iter().map(|r| r.iter().sum()).collect();
        let frames: u64 = rows.iter().sum();
        let majority = *rows.iter().max().unwrap() as f64 / frames as f64;
        (
            report["frame_accuracy"].as_f64().unwrap(),
            report["macro_accuracy"].as_f64().unwrap(),
            majority,
            frames,
        )
    };
    // Measured: 0.779 (macro 0.818) on rig B's 303 frames for seeds 1 and 2, majority 0.241;
    // the paper's camera-frame input cannot move between rigs at all (see the grids above).
    let (accuracy, macro_accuracy, majority, frames) = score(&b);
    eprintln!(
        "rig B: accuracy {accuracy:.3}, macro {macro_accuracy:.3}, majority {majority:.3} \
         ({frames} frames)"
    );
    assert!(frames > 100, "{frames} frames of rig B");
    assert!(
        accuracy >= majority + 0.3 && macro_accuracy >= 0.5,
        "rig B: accuracy {accuracy:.3} (majority {majority:.3}), macro {macro_accuracy:.3}"
    );
}

// ---- Item 2: scene families ----

/// The fields of one refused family scene: `(dotted path, new value)` edits of
/// `scenes/family.toml`.
fn family_errors(edits: &[(&str, toml::Value)]) -> Vec<String> {
    let mut tree = crate::common::tree("family");
    for (path, value) in edits {
        // Set the field, adding it to its table when the file leaves it out.
        let (parent, key) = path.rsplit_once('.').expect("a dotted path");
        match crate::common::at(&mut tree, parent).as_table_mut() {
            Some(table) => {
                table.insert(key.into(), value.clone());
            }
            None => *crate::common::at(&mut tree, path) = value.clone(),
        }
    }
    match crate::common::parse(&tree) {
        Ok(_) => Vec::new(),
        Err(e) => e
            .validation_errors()
            .iter()
            .map(|v| v.field.clone())
            .collect(),
    }
}

#[test]
fn a_family_with_out_of_range_fields_is_refused_naming_the_field() {
    assert_eq!(
        family_errors(&[]),
        Vec::<String>::new(),
        "the shipped family"
    );
    let float = toml::Value::Float;
    let array = |v: &[f64]| toml::Value::Array(v.iter().map(|&x| float(x)).collect());
    let cases: Vec<(Vec<(&str, toml::Value)>, &str)> = vec![
        (
            vec![("family.layout.mirror_probability", float(1.5))],
            "family.layout.mirror_probability",
        ),
        (
            vec![("family.layout.shift_m", array(&[0.03, -0.01]))],
            "family.layout.shift_m[1]",
        ),
        // A bottle too wide for the gripper: the object entry is named, not `target`.
        (
            vec![("family.objects.3.radius_m", array(&[0.03, 0.06]))],
            "family.objects[3].radius_m",
        ),
        (
            vec![("family.objects.1.weight", float(-1.0))],
            "family.objects[1].weight",
        ),
        // A place region over the spawn region of the same layout.
        (
            vec![(
                "family.layout.layouts.2.place.center_m",
                array(&[-0.18, 0.06]),
            )],
            "family.layout.layouts[2].place",
        ),
        // A spawn region off the table once the shift widens it.
        (
            vec![(
                "family.layout.layouts.1.spawn.center_m",
                array(&[-0.55, 0.0]),
            )],
            "family.layout.layouts[1].spawn.center_m[0]",
        ),
        (
            vec![(
                "family.distractors.count",
                toml::Value::Array(vec![toml::Value::Integer(3), toml::Value::Integer(1)]),
            )],
            "family.distractors.count",
        ),
        // A distractor taller than the lift clears.
        (
            vec![("family.distractors.objects.2.height_m", array(&[0.2, 0.3]))],
            "motion.lift_height_m",
        ),
        (
            vec![("family.distractors.objects.1.radius_m", array(&[0.0, 0.02]))],
            "family.distractors.objects[1].radius_m.min",
        ),
        (
            vec![("family.cameras.rotation_range_rad", float(0.5))],
            "family.cameras.rotation_range_rad",
        ),
        (
            vec![("family.cameras.position_range_m", float(0.6))],
            "family.cameras.position_range_m",
        ),
    ];
    for (edits, field) in cases {
        let errors = family_errors(&edits);
        assert!(
            errors.iter().any(|e| e == field),
            "{edits:?}: expected an error naming {field}, got {errors:?}"
        );
    }
    // An object's own problem is reported once per effector, not once per layout.
    let bottle = family_errors(&[("family.objects.3.radius_m", array(&[0.03, 0.06]))]);
    assert_eq!(
        bottle
            .iter()
            .filter(|f| *f == "family.objects[3].radius_m")
            .count(),
        2,
        "the gripper and the hand, in no particular layout: {bottle:?}"
    );
    // Rigs naming a camera the scene does not have, the in-hand camera, one camera twice, a
    // camera inside the table slab, and one 5 cm above the table that the 8 cm position range
    // would move into it.
    let mut tree = crate::common::tree("family");
    let rigs: toml::Table = toml::from_str(
        r#"
        [[rigs]]
        name = "wrong"
        poses = [
            { camera = "nope", eye_m = [0.0, 0.7, 1.5], look_at_m = [0.0, 0.0, 0.75] },
            { camera = "104422070042", eye_m = [0.0, 0.7, 1.5], look_at_m = [0.0, 0.0, 0.75] },
            { camera = "036422060215", eye_m = [0.0, 0.0, 0.74], look_at_m = [0.0, 0.0, 0.0] },
            { camera = "036422060215", eye_m = [0.0, 0.7, 1.5], look_at_m = [0.0, 0.0, 0.75] },
        ]
        [[rigs]]
        name = "low"
        poses = [{ camera = "036422060215", eye_m = [0.0, 0.3, 0.8], look_at_m = [0.0, 0.0, 0.75] }]
        "#,
    )
    .unwrap();
    crate::common::at(&mut tree, "family.cameras")
        .as_table_mut()
        .unwrap()
        .insert("rigs".into(), rigs["rigs"].clone());
    let error = crate::common::parse(&tree).unwrap_err();
    let fields: Vec<&str> = error
        .validation_errors()
        .iter()
        .map(|e| e.field.as_str())
        .collect();
    for field in [
        "family.cameras.rigs[0].poses[0].camera",
        "family.cameras.rigs[0].poses[1].camera",
        "family.cameras.rigs[0].poses[2].eye_m",
        "family.cameras.rigs[0].poses[3].camera",
        "family.cameras.position_range_m",
    ] {
        assert!(fields.contains(&field), "{field} in {fields:?}");
    }
    let moved: Vec<String> = error
        .validation_errors()
        .iter()
        .filter(|e| e.field == "family.cameras.position_range_m")
        .map(|e| e.expected.clone())
        .collect();
    assert!(
        moved
            .iter()
            .any(|m| m.contains("family.cameras.rigs[1].poses[0]")),
        "{moved:?}"
    );
    assert!(
        moved.iter().all(|m| !m.contains("keeps cameras[")),
        "the nominal cameras are clear: {moved:?}"
    );
    // The message names the file's field and what is allowed.
    assert!(
        error.to_string().contains("one of the scene's cameras"),
        "{error}"
    );
}

#[test]
fn family_episodes_draw_their_own_object_layout_distractors_and_rig() {
    use alignsim::synth::sim::{SceneInstance, Shape};
    let scene = crate::common::load("family");
    let family = scene
        .family
        .clone()
        .expect("scenes/family.toml has [family]");
    let seeds = 400u64;
    let mut objects = std::collections::BTreeMap::<String, usize>::new();
    let mut mirrored = 0;
    let mut layouts = [0usize; 4];
    let mut distractors = [0usize; 4];
    for e in 0..seeds {
        let seed = alignsim::vocab::seed::episode_seed(38, e);
        let instance = SceneInstance::sample(&scene, seed);
        assert_eq!(
            instance,
            SceneInstance::sample(&scene, seed),
            "deterministic"
        );
        let draw = instance.family.clone().expect("a family draw");
        *objects.entry(draw.object.clone()).or_default() += 1;
        mirrored += usize::from(draw.mirrored);
        layouts[draw.layout] += 1;
        distractors[draw.distractors] += 1;
        // The target starts in its drawn layout's (mirrored, shifted) spawn region.
        let layout = family.layout.layouts[draw.layout];
        let sign = if draw.mirrored { -1.0 } else { 1.0 };
        for i in 0..2 {
            let centre = if i == 0 {
                sign * layout.spawn.center_m[0]
            } else {
                layout.spawn.center_m[1]
            } + draw.shift_m[i];
            assert!(draw.shift_m[i].abs() <= family.layout.shift_m[i]);
            assert!(
                (instance.target.position_m[i] - centre).abs()
                    <= layout.spawn.half_extent_m[i] + 1e-12,
                "seed {seed}: target at {:?}, draw {draw:?}",
                instance.target.position_m
            );
        }
        // The place target is on the other side of the table from the spawn, as the layout's.
        assert!(
            (instance.place_target_m[0] - instance.target.position_m[0]).signum()
                == sign * (layout.place.center_m[0] - layout.spawn.center_m[0]).signum()
        );
        let shape_matches = match (draw.object.as_str(), &instance.target.shape) {
            ("box", Shape::Box { .. }) | ("ball", Shape::Sphere { .. }) => true,
            ("cylinder", Shape::Cylinder { height_m, .. }) => *height_m <= 0.07,
            ("bottle", Shape::Cylinder { height_m, .. }) => *height_m >= 0.18,
            _ => false,
        };
        assert!(shape_matches, "{draw:?}: {:?}", instance.target.shape);
        assert!(instance.distractors.len() <= draw.distractors);
    }
    // Uniform weights over four objects and four layouts, mirror half the time, 0-3 distractors.
    let n = seeds as f64;
    for (name, count) in &objects {
        assert!(
            (*count as f64 / n - 0.25).abs() < 0.07,
            "{name}: {count} of {seeds}"
        );
    }
    assert_eq!(objects.len(), 4, "{objects:?}");
    assert!((mirrored as f64 / n - 0.5).abs() < 0.08, "{mirrored}");
    assert!(layouts.iter().all(|&c| c > 60), "{layouts:?}");
    assert!(distractors.iter().all(|&c| c > 60), "{distractors:?}");

    // Each fixed camera moves within the range around its nominal pose, differently per
    // episode; the in-hand camera keeps its mount; the same seed gives the same rig.
    let nominal: Vec<_> = scene
        .cameras
        .iter()
        .map(alignsim::scene::camera::Camera::from_spec)
        .collect();
    let range = family.cameras.position_range_m;
    let mut moved = Vec::new();
    for e in 0..50 {
        let seed = alignsim::vocab::seed::episode_seed(38, e);
        let cameras = scene.episode_cameras(seed);
        assert_eq!(cameras, scene.episode_cameras(seed));
        for (camera, nominal) in cameras.iter().zip(&nominal) {
            let offset = camera.center() - nominal.center();
            if camera.tcp_to_camera.is_some() {
                assert_eq!(camera, nominal);
                continue;
            }
            assert!(offset.amax() <= range + 1e-9, "{}: {offset:?}", camera.name);
            let angle = camera
                .world_to_camera
                .rotation
                .angle_to(&nominal.world_to_camera.rotation);
            // Three turns of up to r about the camera's axes: at most sqrt(3) r in all.
            assert!(angle <= 3f64.sqrt() * family.cameras.rotation_range_rad + 1e-9);
            moved.push(offset.norm());
        }
    }
    let mean = moved.iter().sum::<f64>() / moved.len() as f64;
    // Uniform per axis in [-r, r]: the mean distance is about 0.96 r.
    assert!((mean / range - 0.96).abs() < 0.15, "mean move {mean}");

    // A scene without [family] draws what it always drew.
    let plain = crate::common::load("pick_place");
    let instance = SceneInstance::sample(&plain, 5);
    assert_eq!(instance.family, None);
    let layout = plain.episode_layout(5);
    assert_eq!(layout.target, plain.target);
    assert_eq!(layout.place, plain.place);
    let cameras = plain.episode_cameras(5);
    assert_eq!(cameras, nominal);
}

/// Every object of the family is picked and placed by both embodiments, on either side and in
/// every layout, with the arm reaching every frame (32 episodes: all four objects and both
/// sides come up; issue 11's 100 seeds per shape are `issue_2_pick_place`'s).
#[test]
fn family_demonstrations_succeed_on_every_object_and_layout() {
    use alignsim::demo::with_arm;
    use alignsim::synth::arm::Arm;
    use rayon::prelude::*;
    let scene = crate::common::load("family");
    let arm = Arm::for_scene(&scene)
        .unwrap()
        .expect("the family has the arm");
    let jobs: Vec<(u64, alignsim::Embodiment)> = (0..32)
        .flat_map(|e| alignsim::Embodiment::ALL.map(|emb| (e, emb)))
        .collect();
    let runs: Vec<_> = jobs
        .par_iter()
        .map(|&(e, embodiment)| {
            let seed = alignsim::vocab::seed::episode_seed(381, e);
            let demo = with_arm(alignsim::run_demo(&scene, seed, embodiment), &arm).unwrap();
            let draw = demo.layout.family.clone().unwrap();
            (
                embodiment,
                draw,
                demo.outcome.success,
                demo.label_agreement(),
            )
        })
        .collect();
    for embodiment in alignsim::Embodiment::ALL {
        let mine: Vec<_> = runs.iter().filter(|r| r.0 == embodiment).collect();
        let rate = mine.iter().filter(|r| r.2).count() as f64 / mine.len() as f64;
        let failed: Vec<_> = mine.iter().filter(|r| !r.2).map(|r| &r.1).collect();
        println!("{embodiment}: success {rate:.3}; failed: {failed:?}");
        assert!(
            rate >= 0.95,
            "{embodiment}: success {rate}; failed {failed:?}"
        );
        let ok: Vec<f64> = mine.iter().filter(|r| r.2).map(|r| r.3).collect();
        let agreement = ok.iter().sum::<f64>() / ok.len() as f64;
        assert!(
            agreement >= 0.95,
            "{embodiment}: label agreement {agreement}"
        );
        // Both sides and every object came up, and each succeeded at least once.
        for mirrored in [false, true] {
            assert!(mine.iter().any(|r| r.1.mirrored == mirrored && r.2));
        }
        for object in ["box", "cylinder", "ball", "bottle"] {
            assert!(
                mine.iter().any(|r| r.1.object == object && r.2),
                "{embodiment}: no successful {object}"
            );
        }
    }
}

/// The held-out scenes differ from the default exactly as their names say.
#[test]
fn held_out_scenes_differ_from_the_default_only_as_named() {
    use alignsim::scene::camera::Camera;
    let load = |name: &str| {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("scenes/held_out")
            .join(format!("{name}.toml"));
        alignsim::Scene::load(&path).unwrap_or_else(|e| panic!("{name}: {e}"))
    };
    let default = crate::common::load("pick_place");
    let same_but = |mut scene: alignsim::Scene, what: &str| {
        scene.name = default.name.clone();
        match what {
            "layout" => {
                scene.target.spawn = default.target.spawn;
                scene.place = default.place;
            }
            _ => scene.cameras = default.cameras.clone(),
        }
        assert_eq!(scene, default, "{what}");
    };
    let mirrored = load("mirrored");
    assert_eq!(
        mirrored.target.spawn.center_m,
        [
            -default.target.spawn.center_m[0],
            default.target.spawn.center_m[1]
        ]
    );
    assert_eq!(
        mirrored.place.center_m,
        [-default.place.center_m[0], default.place.center_m[1]]
    );
    same_but(mirrored, "layout");

    let moved = load("moved_rig");
    for (a, b) in moved.cameras.iter().zip(&default.cameras) {
        let (a, b) = (Camera::from_spec(a), Camera::from_spec(b));
        if a.tcp_to_camera.is_some() {
            assert_eq!(a, b);
            continue;
        }
        let distance = (a.center() - b.center()).norm();
        let angle = a
            .world_to_camera
            .rotation
            .angle_to(&b.world_to_camera.rotation)
            .to_degrees();
        assert!((distance - 0.10).abs() < 1e-6, "{}: {distance}", a.name);
        assert!((angle - 5.0).abs() < 1e-4, "{}: {angle}", a.name);
    }
    same_but(moved, "cameras");

    let side = load("side_rig");
    for (a, b) in side.cameras.iter().zip(&default.cameras) {
        let (a, b) = (Camera::from_spec(a), Camera::from_spec(b));
        if a.tcp_to_camera.is_none() {
            assert!((a.center() - b.center()).norm() > 0.5, "{}", a.name);
        }
    }
    // Issue 39's augment target: the everyday scene seen by the side rig, nothing else.
    let side_cameras = side.cameras.clone();
    same_but(side, "cameras");
    let mut both = load("everyday_side_rig");
    assert_eq!(both.cameras, side_cameras);
    let everyday = crate::common::load("everyday");
    both.cameras = everyday.cameras.clone();
    both.name = everyday.name.clone();
    assert_eq!(both, everyday);
}
