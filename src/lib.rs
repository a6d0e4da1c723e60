//! alignsim: synthetic, physically labelled pick-and-place demonstrations for aligning human
//! intentions (RGB) with robot actions (RGB-D).
//!
//! The modules read as the pipeline, lowest layer first; a module only uses those above it in
//! this list (`tests/layers.rs` checks it):
//! - [`vocab`]: phase classes and grammar, seeds, the RGB-D buffer, atomic writes.
//! - [`scene`]: validated scene specs and the cameras they place.
//! - [`synth`]: the rapier world, scripted demonstrations, the arm's kinematics, the depth
//!   sensor model.
//! - [`label`]: phases from physical state (full-state and proprioception labellers).
//! - [`demo`]: one demonstration end to end (layout, script, physics, labels, outcome).
//! - [`render`] (feature `render`): headless wgpu RGB + metric depth of demonstrations.
//! - [`formats`]: npy, video, the episode folder, RH20T, LeRobot.
//! - [`generate`] (feature `render`): the parallel, resumable generator (demo -> render ->
//!   episode files).
//! - [`geometry`]: back-projection and PerAct voxel grids.
//! - [`model`]: candle models and kernels, parameters, checkpoints, Adam.
//! - [`align`]: common timelines of a human and a robot sequence (phase progress, DTW), the
//!   alignment score on them, and its differentiable form.
//! - [`data`]: sample index, splits, samplers, parallel voxel batches, caches.
//! - [`run`]: the run folder (config, split, metrics, checkpoints) and the training configs.
//! - [`infer`]: a model applied to samples (predictions, frozen features, the human image
//!   backbone as a run uses it).
//! - [`eval`]: metrics, a joint run's per-pair results, plots, reports.
//! - [`train`]: training loops, experiments, sweeps.
//! - [`viz`]: rerun recordings (feature `rerun`).
//! - [`pipeline`]: the commands' work as library calls (evaluating a run folder; the
//!   quickstart, feature `render`).
//!
//! The reader and everything from [`geometry`] down build without the `render` feature.
//! The `alignsim` binary's command line lives in `src/cli/` and is not part of the library.

pub mod vocab;

pub mod scene;

pub mod synth;

pub mod label;

pub mod demo;

#[cfg(feature = "render")]
pub mod render;

pub mod formats;

#[cfg(feature = "render")]
pub mod generate;

pub mod geometry;

pub mod model;

pub mod align;

pub mod data;

pub mod run;

pub mod infer;

pub mod eval;

pub mod train;

pub mod viz;

pub mod pipeline;

pub use demo::{Demo, FrameSampling, Outcome, run_demo, run_demo_sampled};
pub use scene::{Embodiment, Scene};
pub use vocab::phase::Phase;
