//! The independent baseline of a joint configuration: each branch trained alone and selected
//! on its own validation split (a human run with the configuration's `[human]` backbone and
//! head; a robot sequence run with its `[robot]` head over the per-frame model), on the same
//! data and split, then assembled side by side as a joint run
//! ([`super::joint::assemble_independent`]) so both are scored on the same test pairs as a
//! jointly trained run. Unlike a joint run with lambda 0, neither branch shares the other's
//! early stop, best epoch or learning-rate schedule.

use std::path::{Path, PathBuf};

use super::TrainError;
use super::epochs::Progress;
use super::human::{HumanRequest, train_human};
use super::joint::{JointRequest, assemble_independent};
use super::robot::RobotRequest;
use crate::data::index::IndexOptions;
use crate::run::config::{HumanConfig, JointConfig, RobotConfig, SequenceSettings};
use crate::run::{self, RunConfig};

/// Where the independent baseline's three run folders go.
#[derive(Clone, Debug)]
pub struct IndependentRuns {
    /// The human run (unless the configuration names `init_human`, which is used as it is).
    pub human: PathBuf,
    /// The robot sequence run (unless the configuration names `init_robot`).
    pub robot: PathBuf,
    /// The assembled joint run that `eval` scores.
    pub assembled: PathBuf,
}

impl IndependentRuns {
    /// `DIR`, `DIR-human` and `DIR-robot` side by side.
    pub fn beside(assembled: &Path) -> IndependentRuns {
        let with = |suffix: &str| {
            let mut name = assembled.file_name().unwrap_or_default().to_os_string();
            name.push(suffix);
            assembled.with_file_name(name)
        };
        IndependentRuns {
            human: with("-human"),
            robot: with("-robot"),
            assembled: assembled.to_path_buf(),
        }
    }
}

/// The camera the joint run's index labels: the configuration's, else its frames run's.
fn joint_camera(config: &JointConfig) -> Result<Option<String>, TrainError> {
    if config.data.camera.is_some() {
        return Ok(config.data.camera.clone());
    }
    let frames_run = match (&config.robot.frames_run, &config.init_robot) {
        (Some(f), _) => f.clone(),
        (None, Some(r)) => {
            let rc: RunConfig = run::read_json(r, run::CONFIG_FILE)?;
            match &rc.robot_config(r)?.sequence {
                Some(s) => s.frames_run.clone(),
                None => return Ok(None),
            }
        }
        (None, None) => return Ok(None),
    };
    let rc: RunConfig = run::read_json(&frames_run, run::CONFIG_FILE)?;
    Ok(rc.robot_config(&frames_run)?.data.camera.clone())
}

/// The human run that trains the joint configuration's human branch alone: its backbone, head,
/// split and training settings, on the camera the joint run labels.
pub fn human_config(config: &JointConfig) -> Result<HumanConfig, TrainError> {
    Ok(HumanConfig {
        data: IndexOptions {
            camera: joint_camera(config)?,
            embodiments: Vec::new(),
            mix: config.data.mix.clone(),
        },
        split: config.split.clone(),
        backbone: config.human.backbone.clone(),
        head: config.human.head.clone(),
        train: config.train.clone(),
    })
}

/// The robot sequence run that trains the joint configuration's robot head alone over its
/// frames run (whose split it copies).
pub fn robot_config(config: &JointConfig) -> Result<RobotConfig, TrainError> {
    let frames_run = config
        .robot
        .frames_run
        .clone()
        .ok_or_else(|| TrainError::Config("robot.frames_run is not set".into()))?;
    let head = &config.robot.head;
    if head.deltas || head.standardize {
        return Err(TrainError::Config(
            "robot.head: deltas and standardize have no robot sequence run to train them alone \
             (the independent baseline); leave them off for the robot head"
                .into(),
        ));
    }
    Ok(RobotConfig {
        sequence: Some(SequenceSettings {
            frames_run,
            hidden: head.hidden,
            layers: head.layers,
            bidirectional: head.bidirectional,
            dropout: head.dropout,
            window: head.window,
        }),
        split: config.split.clone(),
        train: config.train.clone(),
        ..RobotConfig::default()
    })
}

/// Trains (or continues) both single-branch runs of `config` on `data` and assembles them into
/// `runs.assembled`; returns the configuration whose `init_human` and `init_robot` name the
/// two runs (what a joint run started from them takes).
pub fn train_independent(
    data: &[PathBuf],
    config: &JointConfig,
    runs: &IndependentRuns,
    cache_dir: Option<&Path>,
    progress: &mut dyn FnMut(Progress),
) -> Result<JointConfig, TrainError> {
    let human = match &config.init_human {
        Some(run) => run.clone(),
        None => {
            progress(Progress::Info(format!(
                "independent human run: {}",
                runs.human.display()
            )));
            train_human(
                &HumanRequest {
                    data: data.to_vec(),
                    out: runs.human.clone(),
                    config: human_config(config)?,
                    resume: true,
                    cache_dir: cache_dir.map(Path::to_path_buf),
                },
                progress,
            )?;
            runs.human.clone()
        }
    };
    let robot = match &config.init_robot {
        Some(run) => run.clone(),
        None => {
            progress(Progress::Info(format!(
                "independent robot sequence run: {}",
                runs.robot.display()
            )));
            super::train_robot(
                &RobotRequest {
                    data: data.to_vec(),
                    out: runs.robot.clone(),
                    config: robot_config(config)?,
                    resume: true,
                    cache_dir: cache_dir.map(Path::to_path_buf),
                },
                progress,
            )?;
            runs.robot.clone()
        }
    };
    let assembled = JointConfig {
        init_human: Some(human),
        init_robot: Some(robot),
        lambda: 0.0,
        ..config.clone()
    };
    assemble_independent(
        &JointRequest {
            data: data.to_vec(),
            out: runs.assembled.clone(),
            config: assembled.clone(),
            resume: true,
            cache_dir: cache_dir.map(Path::to_path_buf),
        },
        progress,
    )?;
    Ok(assembled)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_runs_sit_beside_the_assembled_one() {
        let runs = IndependentRuns::beside(Path::new("out/seed-1-independent"));
        assert_eq!(runs.human, Path::new("out/seed-1-independent-human"));
        assert_eq!(runs.robot, Path::new("out/seed-1-independent-robot"));
    }

    /// Each single-branch run takes the joint configuration's part for its branch, its split
    /// and its training settings.
    #[test]
    fn the_single_branch_configs_carry_the_joint_settings() {
        let mut config = JointConfig::default();
        config.data.camera = Some("cam".into());
        config.split.seed = 5;
        config.train.seed = 9;
        config.human.head.hidden = 33;
        config.robot.frames_run = Some("frames".into());
        config.robot.head.hidden = 44;
        config.robot.head.bidirectional = true;
        let human = human_config(&config).unwrap();
        assert_eq!(human.data.camera.as_deref(), Some("cam"));
        assert_eq!(
            (human.split.seed, human.train.seed, human.head.hidden),
            (5, 9, 33)
        );
        let robot = robot_config(&config).unwrap();
        let sequence = robot.sequence.unwrap();
        assert_eq!(sequence.frames_run, Path::new("frames"));
        assert_eq!((sequence.hidden, sequence.bidirectional), (44, true));
        assert_eq!((robot.split.seed, robot.train.seed), (5, 9));
        config.robot.head.standardize = true;
        let err = robot_config(&config).unwrap_err().to_string();
        assert!(err.contains("robot.head"), "{err}");
    }
}
