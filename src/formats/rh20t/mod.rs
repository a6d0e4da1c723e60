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

/// Serials of the cameras mounted on the gripper in RH20T configuration `cfg` (rh20t_api
/// `configs/configs.json`, `in_hand`); they move with the arm, so their calibration pose holds
/// only at calibration time. Empty for a configuration RH20T does not have.
pub fn in_hand_serials(cfg: u32) -> &'static [&'static str] {
    match cfg {
        1 => &["043322070878"],
        2 => &["104422070042"],
        3 | 4 => &["045322071843"],
        5 => &["104422070042", "135122079702"],
        6 | 7 => &["135122075425", "135122070361"],
        _ => &[],
    }
}
pub use reader::{Dataset, Inspection, ReadOptions, Scene, SceneEntry, discover};
