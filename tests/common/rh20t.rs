//! A small RH20T-shaped tree made by the tests: `.npy` files written by NumPy itself (through
//! tools/write_npy.py), JPEG/PNG frames, an H.264 `color.mp4` and a two-plane `depth.mp4`
//! encoded by OpenH264, a dirty label CSV, and broken variants. What each part holds is
//! described next to it, so the tests can check exact numbers.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{Value as J, json};

pub const W: u32 = 64;
pub const H: u32 = 48;
pub const FRAMES: usize = 8;
/// The overhead D400 camera of cfg2 and an L515 (serial starts with a letter: quarter-mm).
pub const CAM_A: &str = "104122061850";
pub const CAM_B: &str = "f0172289";
pub const CALIB: &str = "1629448000000";
pub const T0: u64 = 1_629_448_209_593;
pub const HUMAN_T0: u64 = 1_629_448_900_000;
/// Camera B's frames are this much later than A's (within A's half gap of 50 ms).
pub const B_OFFSET_MS: u64 = 30;
pub const ROBOT: &str = "task_0004_user_0007_scene_0001_cfg_0002";
pub const HUMAN: &str = "task_0004_user_0007_scene_0001_cfg_0002_human";
/// Rated 1 (failed), calib folder missing.
pub const FAILED: &str = "task_0004_user_0007_scene_0002_cfg_0002";
/// No metadata.json, truncated tcp.npy, gripper.npy pickling a foreign global.
pub const BROKEN: &str = "task_0004_user_0007_scene_0003_cfg_0002";
/// Camera A frame of the robot scene without a depth frame.
pub const NO_DEPTH_FRAME: usize = 5;
/// Camera A frame of the robot scene whose TCP row is NaN.
pub const NAN_TCP_FRAME: usize = 7;
/// Robot labels: per camera-A frame (None = blank ID).
pub const ROBOT_LABELS: [Option<&str>; FRAMES] = [
    Some("reaching"),
    Some("reaching"),
    Some("grasping"),
    Some("lifting "),
    Some("holding"),
    Some("transporting"),
    None,
    Some("placing"),
];

pub fn color_ts(k: usize) -> u64 {
    T0 + 100 * k as u64
}

pub fn human_ts(k: usize) -> u64 {
    HUMAN_T0 + 100 * k as u64
}

/// A smooth test picture with a square that moves with `k`.
pub fn picture(k: usize, seed: u8) -> Vec<u8> {
    let mut rgb = Vec::with_capacity((W * H * 3) as usize);
    for y in 0..H {
        for x in 0..W {
            let inside = (x as usize).abs_diff(16 + 4 * k) < 6 && y.abs_diff(24) < 6;
            let (r, g, b) = if inside {
                (230, 40, 40)
            } else {
                (
                    (x * 3) as u8 ^ seed,
                    (y * 4) as u8,
                    (120 + (x + y) / 2) as u8,
                )
            };
            rgb.extend_from_slice(&[r, g, b]);
        }
    }
    rgb
}

/// Depth in stored units: a slanted plane (crosses low-byte wraps) plus the frame index.
pub fn depth_units(k: usize, scale: u16) -> Vec<u16> {
    (0..H)
        .flat_map(|y| (0..W).map(move |x| (600 + 3 * x as u16 + 5 * y as u16 + k as u16) * scale))
        .collect()
}

pub fn tcp_of(k: usize) -> [f64; 7] {
    [
        0.01 * k as f64,
        -0.2,
        0.3 + 0.005 * k as f64,
        1.0,
        0.0,
        0.0,
        0.0,
    ]
}

pub fn width_mm_of(k: usize) -> f64 {
    80.0 - 5.0 * k as f64
}

fn nd(values: &[f64], shape: &[usize]) -> J {
    let flat: Vec<J> = values
        .iter()
        .map(|v| if v.is_nan() { J::Null } else { json!(v) })
        .collect();
    json!({"$nd": flat, "dtype": "float64", "shape": shape})
}

fn write(path: &Path, bytes: &[u8]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, bytes).unwrap();
}

fn jpg(path: &Path, rgb: &[u8]) {
    write(
        path,
        &alignsim::vocab::rgbd::color_jpeg(rgb, W, H, 95).unwrap(),
    );
}

fn png16(path: &Path, units: &[u16]) {
    write(
        path,
        &alignsim::vocab::rgbd::depth_png(units, W, H).unwrap(),
    );
}

/// A pickle npy naming `os.system` (never to be executed), as a hostile file would.
pub fn foreign_global_npy() -> Vec<u8> {
    let pickle: &[u8] = b"\x80\x03cos\nsystem\nq\x00X\x04\x00\x00\x00echoq\x01\x85q\x02Rq\x03.";
    let mut header = "{'descr': '|O', 'fortran_order': False, 'shape': (), }".to_string();
    while !(10 + header.len() + 1).is_multiple_of(64) {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(pickle);
    out
}

/// The robot scene's frames (extracted layout): camera A with one frame missing its depth,
/// camera B offset in time.
fn robot_frames(robot: &Path) {
    for k in 0..FRAMES {
        let a = robot.join(format!("cam_{CAM_A}"));
        jpg(
            &a.join(format!("color/{}.jpg", color_ts(k))),
            &picture(k, 0),
        );
        if k != NO_DEPTH_FRAME {
            png16(
                &a.join(format!("depth/{}.png", color_ts(k) + 2)),
                &depth_units(k, 1),
            );
        }
        let b = robot.join(format!("cam_{CAM_B}"));
        let tb = color_ts(k) + B_OFFSET_MS;
        jpg(&b.join(format!("color/{tb}.jpg")), &picture(k, 0x55));
        png16(&b.join(format!("depth/{tb}.png")), &depth_units(k, 4));
    }
}

/// The human twin as RH20T's raw release has it: `color.mp4`, two-plane `depth.mp4` and
/// `timestamps.npy`, camera A only.
fn raw_human_scene(cfg: &Path, npy: &mut dyn FnMut(PathBuf, J, bool)) {
    let human = cfg.join(HUMAN);
    write(
        &human.join("metadata.json"),
        json!({"calib": CALIB, "rating": 8}).to_string().as_bytes(),
    );
    let cam = human.join(format!("cam_{CAM_A}"));
    std::fs::create_dir_all(&cam).unwrap();
    let mut color =
        alignsim::formats::video::Mp4H264Writer::create(&cam.join("color.mp4"), W, H, 10).unwrap();
    let mut depth =
        alignsim::formats::video::Mp4H264Writer::create(&cam.join("depth.mp4"), W, 2 * H, 10)
            .unwrap();
    for k in 0..FRAMES {
        color.push_rgb(&picture(k, 0x22)).unwrap();
        depth
            .push_luma(&alignsim::formats::video::planes_from_depth(&depth_units(
                k, 1,
            )))
            .unwrap();
    }
    assert_eq!(color.finish().unwrap(), FRAMES as u64);
    assert_eq!(depth.finish().unwrap(), FRAMES as u64);
    let listed: Vec<u64> = (0..FRAMES).map(human_ts).collect();
    npy(
        cam.join("timestamps.npy"),
        json!({"$dict": [["color", listed], ["depth", listed]]}),
        false,
    );
}

/// A failed demonstration (rating 1) whose calib folder is missing.
fn failed_scene(cfg: &Path) {
    let failed = cfg.join(FAILED);
    write(
        &failed.join("metadata.json"),
        json!({"calib": 1_600_000_000_000u64, "rating": 1})
            .to_string()
            .as_bytes(),
    );
    for k in 0..3 {
        let a = failed.join(format!("cam_{CAM_A}"));
        jpg(
            &a.join(format!("color/{}.jpg", color_ts(k) + 10_000)),
            &picture(k, 9),
        );
        png16(
            &a.join(format!("depth/{}.png", color_ts(k) + 10_000)),
            &depth_units(k, 1),
        );
    }
}

/// The upstream-format label CSVs of the robot and the human scene into `labels`.
fn write_labels(labels: &Path) {
    let mut text = String::from("Timestamp,ID\n");
    for k in [1, 0, 2, 3, 4, 5, 6, 7] {
        let ts = color_ts(k) + if k % 2 == 1 { 3 } else { 0 };
        text.push_str(&format!("{ts},{}\n", ROBOT_LABELS[k].unwrap_or("")));
    }
    write(
        &labels.join("Camera_1_Labelled_Robot_0004.csv"),
        text.as_bytes(),
    );
    let mut text = String::from("Timestamp,ID\n");
    for k in 0..FRAMES {
        let id = if k < 4 { "reaching" } else { "grasping" };
        text.push_str(&format!("{},{id}\n", human_ts(k)));
    }
    write(
        &labels.join("Camera_1_Labelled_Human_0004.csv"),
        text.as_bytes(),
    );
}

/// Builds the tree under `root` (`root/RH20T_cfg2/...`, labels in `root/labels`) with the given
/// python's NumPy; returns (dataset root, labels dir). Panics if NumPy fails.
pub fn build(root: &Path, python: &str) -> (PathBuf, PathBuf) {
    let cfg = root.join("RH20T_cfg2");
    let mut spec: Vec<J> = Vec::new();
    let mut npy = |path: PathBuf, value: J, plain: bool| {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        spec.push(json!({"path": path.display().to_string(), "value": value, "plain": plain}));
    };
    // Calibration at 1280x720 (scaled by 64 / 1280 when read); extrinsics element [0].
    let calib = cfg.join("calib").join(CALIB);
    let k_a = [
        912.0, 0.0, 640.0, 0.0, 0.0, 910.0, 360.0, 0.0, 0.0, 0.0, 1.0, 0.0,
    ];
    let k_b = [
        600.0, 0.0, 650.0, 0.0, 0.0, 601.0, 355.0, 0.0, 0.0, 0.0, 1.0, 0.0,
    ];
    npy(
        calib.join("intrinsics.npy"),
        json!({"$dict": [[CAM_A, nd(&k_a, &[3, 4])], [CAM_B, nd(&k_b, &[3, 4])]]}),
        false,
    );
    let e_a = [
        1.0, 0.0, 0.0, 0.1, 0.0, -1.0, 0.0, 0.2, 0.0, 0.0, -1.0, 1.5, 0.0, 0.0, 0.0, 1.0,
    ];
    let e_b = [
        0.0, 1.0, 0.0, -0.3, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.2, 0.0, 0.0, 0.0, 1.0,
    ];
    npy(
        calib.join("extrinsics.npy"),
        json!({"$dict": [[CAM_A, nd(&e_a, &[1, 4, 4])], [CAM_B, nd(&e_b, &[1, 4, 4])]]}),
        false,
    );
    npy(
        calib.join("tcp.npy"),
        nd(&[0.5, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0], &[7]),
        true,
    );

    // The robot scene: extracted layout, two cameras.
    let robot = cfg.join(ROBOT);
    write(
        &robot.join("metadata.json"),
        json!({"calib": CALIB.parse::<u64>().unwrap(), "rating": 7, "start_time": T0, "end_time": T0 + 800})
            .to_string()
            .as_bytes(),
    );
    robot_frames(&robot);
    for (serial, offset) in [(CAM_A, 0), (CAM_B, B_OFFSET_MS)] {
        let listed: Vec<u64> = (0..FRAMES).map(|k| color_ts(k) + offset).collect();
        npy(
            robot.join(format!("cam_{serial}/timestamps.npy")),
            json!({"$dict": [["color", listed], ["depth", listed]]}),
            false,
        );
    }
    // TCP rows in a shuffled order, 4 ms after the frames, one row NaN; B's exact.
    let order = [3, 0, 7, 1, 6, 2, 5, 4];
    let rows = |serial_offset: u64, jitter: u64, nan: Option<usize>| -> Vec<J> {
        order
            .iter()
            .map(|&k| {
                let mut pose = tcp_of(k).to_vec();
                if Some(k) == nan {
                    pose[2] = f64::NAN;
                }
                json!({"$dict": [
                    ["timestamp", color_ts(k) + serial_offset + jitter],
                    ["tcp", nd(&pose, &[7])],
                    ["robot_ft", nd(&[0.0; 6], &[6])],
                ]})
            })
            .collect()
    };
    npy(
        robot.join("transformed/tcp.npy"),
        json!({"$dict": [[CAM_A, rows(0, 4, Some(NAN_TCP_FRAME))], [CAM_B, rows(B_OFFSET_MS, 0, None)]]}),
        false,
    );
    // Gripper data only under camera B, keyed by int timestamps (numpy int64 for one).
    let gripper: Vec<J> = (0..FRAMES)
        .map(|k| {
            let ts = color_ts(k) + B_OFFSET_MS;
            let key = if k == 0 {
                json!({"$np": "int64", "v": ts})
            } else {
                json!(ts)
            };
            json!([key, {"$dict": [
                ["gripper_command", nd(&[width_mm_of(k), 0.0, 0.0], &[3])],
                ["gripper_info", nd(&[width_mm_of(k), 0.0, 0.0], &[3])],
            ]}])
        })
        .collect();
    npy(
        robot.join("transformed/gripper.npy"),
        json!({"$dict": [[CAM_B, {"$dict": gripper}]]}),
        false,
    );

    // The human twin: raw release (videos + timestamps.npy), camera A only.
    raw_human_scene(&cfg, &mut npy);

    // A failed demonstration whose calib folder is missing.
    failed_scene(&cfg);

    // Broken files: no metadata, a truncated tcp.npy, a pickle with a foreign global.
    let broken = cfg.join(BROKEN);
    for k in 0..2 {
        let a = broken.join(format!("cam_{CAM_A}"));
        jpg(
            &a.join(format!("color/{}.jpg", color_ts(k) + 20_000)),
            &picture(k, 3),
        );
        png16(
            &a.join(format!("depth/{}.png", color_ts(k) + 20_000)),
            &depth_units(k, 1),
        );
    }
    let tcp_whole = robot.join("transformed/tcp.npy");
    let broken_tcp = broken.join("transformed/tcp.npy");
    npy(
        broken_tcp.clone(),
        json!({"$dict": [[CAM_A, rows(20_000, 0, None)]]}),
        false,
    );

    let spec_path = root.join("npy_spec.json");
    std::fs::write(&spec_path, serde_json::to_vec(&spec).unwrap()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/write_npy.py");
    let out = Command::new(python)
        .arg(&script)
        .arg(&spec_path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{python} tools/write_npy.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(tcp_whole.exists());
    let bytes = std::fs::read(&broken_tcp).unwrap();
    std::fs::write(&broken_tcp, &bytes[..bytes.len() / 2]).unwrap();
    write(
        &broken.join("transformed/gripper.npy"),
        &foreign_global_npy(),
    );

    // Labels: the robot scene's camera-A frames, rows out of order, odd frames 3 ms off,
    // one blank ID, a trailing space; the human scene's frames exact.
    let labels = root.join("labels");
    write_labels(&labels);
    (root.to_path_buf(), labels)
}
