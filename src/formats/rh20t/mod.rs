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
pub use reader::{Dataset, Inspection, ReadOptions, Scene, SceneEntry, discover};
