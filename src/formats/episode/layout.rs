//! Path templates, names and timestamps of the on-disk layout (one output folder = one RH20T
//! configuration folder).
//!
//! ```text
//! OUT/manifest.json
//! OUT/calib/<calib_ts>/{intrinsics,extrinsics,tcp}.npy
//! OUT/task_0004_user_0001_scene_SSSS_cfg_0002[_human]/
//!     metadata.json  labels.csv  sim/trace.npy
//!     cam_<serial>/{color/<ts>.jpg|png, depth/<ts>.png, timestamps.npy}
//!         (`generate --video`: {color.mp4, depth.mp4, timestamps.npy})
//!     transformed/{tcp.npy, tcp_base.npy, gripper.npy, force_torque.npy,
//!         force_torque_base.npy (the last three robot only)}
//! ```

use std::sync::LazyLock;

use regex::Regex;

use crate::scene::Embodiment;

/// Version of this layout; readers refuse newer major versions.
pub const FORMAT_VERSION: u32 = 1;
/// RH20T's pick-and-place task.
pub const TASK_ID: u32 = 4;
/// Synthetic episodes claim user 1 and configuration 2 (the source paper's: cameras
/// 104122061850 overhead and 036422060215, both D400, millimetre depth).
pub const USER_ID: u32 = 1;
pub const CFG_ID: u32 = 2;
/// RH20T's overhead camera of configurations 1 and 2, the one the source paper's labels are
/// for: the default camera wherever an episode has it (else the first serial in order).
pub const OVERHEAD_SERIAL: &str = "104122061850";
pub const MANIFEST_FILE: &str = "manifest.json";
pub const METADATA_FILE: &str = "metadata.json";
pub const LABELS_FILE: &str = "labels.csv";
pub const TRACE_FILE: &str = "sim/trace.npy";
pub const CALIB_DIR: &str = "calib";
pub const TIMESTAMPS_FILE: &str = "timestamps.npy";
/// RH20T's raw release: H.264 colour and two-plane depth videos per camera.
pub const COLOR_VIDEO_FILE: &str = "color.mp4";
pub const DEPTH_VIDEO_FILE: &str = "depth.mp4";
pub const TCP_FILE: &str = "transformed/tcp.npy";
pub const GRIPPER_FILE: &str = "transformed/gripper.npy";
/// Robot episodes of a scene with an arm: serial -> timestamp -> joint angles (rad, float64).
pub const JOINT_FILE: &str = "transformed/joint.npy";
pub const TCP_BASE_FILE: &str = "transformed/tcp_base.npy";
pub const FORCE_TORQUE_FILE: &str = "transformed/force_torque.npy";
pub const FORCE_TORQUE_BASE_FILE: &str = "transformed/force_torque_base.npy";
/// Prefix of folders being written; they are renamed when complete and never read.
pub const PARTIAL_PREFIX: &str = ".partial-";
/// Width the calibration intrinsics refer to (RH20T calibrates at 1280x720; readers scale by
/// image width / 1280).
pub const CALIB_WIDTH: f64 = 1280.0;

/// Deterministic epoch of episode 0 (2023-11-14T22:13:20Z), in milliseconds.
pub const EPOCH_MS: u64 = 1_700_000_000_000;
/// Episodes start an hour apart; the human demonstration half an hour after the robot's, as
/// RH20T recorded them at different times.
const EPISODE_SPACING_MS: u64 = 3_600_000;
const HUMAN_OFFSET_MS: u64 = 1_800_000;

/// Folder name of an episode (`index` counts from 0; scene numbers from 1).
pub fn episode_dir_name(index: u64, embodiment: Embodiment) -> String {
    let suffix = match embodiment {
        Embodiment::Robot => "",
        Embodiment::Human => "_human",
    };
    format!(
        "task_{TASK_ID:04}_user_{USER_ID:04}_scene_{:04}_cfg_{CFG_ID:04}{suffix}",
        index + 1
    )
}

/// Timestamp (ms) at which an episode's recording starts.
pub fn episode_start_ms(index: u64, embodiment: Embodiment) -> u64 {
    let start = EPOCH_MS + index * EPISODE_SPACING_MS;
    match embodiment {
        Embodiment::Robot => start,
        Embodiment::Human => start + HUMAN_OFFSET_MS,
    }
}

/// Calibration folder name of an episode pair: its robot start time.
pub fn calib_name(index: u64) -> String {
    episode_start_ms(index, Embodiment::Robot).to_string()
}

/// Depth PNG units per metre for a camera: RH20T's D400 cameras store millimetres, its L515
/// cameras (serials starting with a letter) quarter-millimetres. The writer follows the same
/// rule, so a camera named with a leading letter stores quarter-millimetres too (the shipped
/// scenes use cfg2's numeric D400 serials).
pub fn depth_units_per_m(serial: &str) -> f64 {
    if serial.starts_with(|c: char| c.is_ascii_alphabetic()) {
        4000.0
    } else {
        1000.0
    }
}

pub fn camera_dir(serial: &str) -> String {
    format!("cam_{serial}")
}

/// The parts of an RH20T scene folder name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EpisodeName {
    pub task: u32,
    pub user: u32,
    pub scene: u32,
    pub cfg: u32,
    pub human: bool,
    /// A trailing `_N` some RH20T names carry.
    pub repeat: Option<u32>,
}

static NAME: LazyLock<Regex> = LazyLock::new(|| {
    Regex::new(r"^task_(\d+)_user_(\d+)_scene_(\d+)_cfg_(\d+)(_human)?(?:_(\d+))?$")
        .expect("valid regex")
});

/// Parses an RH20T scene folder name; `None` for anything else.
pub fn parse_episode_name(name: &str) -> Option<EpisodeName> {
    let caps = NAME.captures(name)?;
    let number = |i: usize| caps.get(i).and_then(|m| m.as_str().parse().ok());
    Some(EpisodeName {
        task: number(1)?,
        user: number(2)?,
        scene: number(3)?,
        cfg: number(4)?,
        human: caps.get(5).is_some(),
        repeat: number(6),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_real_variants_parse() {
        let name = episode_dir_name(41, Embodiment::Human);
        assert_eq!(name, "task_0004_user_0001_scene_0042_cfg_0002_human");
        let parsed = parse_episode_name(&name).unwrap();
        assert_eq!(
            (parsed.task, parsed.scene, parsed.human, parsed.repeat),
            (4, 42, true, None)
        );
        let repeat = parse_episode_name("task_0035_user_0010_scene_0007_cfg_0002_2").unwrap();
        assert_eq!(
            (
                repeat.task,
                repeat.user,
                repeat.cfg,
                repeat.human,
                repeat.repeat
            ),
            (35, 10, 2, false, Some(2))
        );
        assert!(parse_episode_name("calib").is_none());
        assert!(parse_episode_name(".partial-task_0004_user_0001_scene_0001_cfg_0001").is_none());
        assert_eq!(
            episode_dir_name(12344, Embodiment::Robot),
            "task_0004_user_0001_scene_12345_cfg_0002"
        );
    }

    #[test]
    fn timestamps_are_13_digit_and_pairs_do_not_overlap() {
        let start = episode_start_ms(0, Embodiment::Robot);
        assert_eq!(start.to_string().len(), 13);
        assert!(episode_start_ms(0, Embodiment::Human) > start + 600_000);
        assert!(
            episode_start_ms(1, Embodiment::Robot)
                > episode_start_ms(0, Embodiment::Human) + 600_000
        );
    }
}
