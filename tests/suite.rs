//! The integration tests, one module per issue file, built as one test binary: as 33 binaries
//! at opt-level 3 they took about 270 CPU-s to compile, as one 90 s. Run one file's tests with
//! `cargo test --test suite issue_11_arm::` (a name filter), one test by its name.

mod common;

mod issue_10_labels;
mod issue_10_npy_hardening;
mod issue_10_proprio;
mod issue_10_rh20t_reader;
mod issue_10_rh20t_training;
mod issue_10_round_trip;
mod issue_11_arm;
mod issue_11_hand;
mod issue_11_label_noise;
mod issue_11_motion;
mod issue_12_lerobot;
mod issue_12_rerun;
mod issue_12_video;
mod issue_2_cli;
mod issue_2_pick_place;
mod issue_2_real_labels;
mod issue_2_scene_validation;
mod issue_37_house;
mod issue_38_generalise;
mod issue_3_cli;
mod issue_3_render;
mod issue_4_generate;
mod issue_4_npy_interop;
mod issue_7_cli;
mod issue_7_learning;
mod issue_7_perceiver;
mod issue_7_sequence;
mod issue_8_backbone;
mod issue_8_end_to_end;
mod issue_8_human;
mod issue_9_alignment;
mod issue_9_joint;
mod issue_9_quickstart;
