//! alignsim: synthetic, physically labelled pick-and-place demonstrations for aligning human
//! intentions (RGB) with robot actions (RGB-D).
//!
//! Layers, lowest first; a module only uses those above it in this list:
//! - [`phase`], [`scene`], [`seed`]: the vocabulary (phase classes, validated scene specs, seed
//!   derivation).
//! - [`sim`], [`script`], [`label`]: the rapier world, scripted demonstrations, auto-labelling;
//!   [`arm`]: a URDF arm's kinematics and inverse kinematics (posed from the scripted TCP).
//! - [`demo`]: one demonstration end to end (layout, script, physics, labels, outcome).
//! - [`render`] (feature `render`): headless wgpu RGB + metric depth of demonstrations.
//! - [`episode`] (on-disk RH20T layout: writer, reader, manifest) over [`npy`] (the pickle/npy
//!   codec), [`rgbd`] (the RGB-D image buffer) and [`fsio`] (atomic writes), vocabulary level.
//! - [`rh20t`]: real RH20T data (so far its phase label CSVs), format level.
//! - [`generate`] (feature `render`): the parallel, resumable generator (demo -> render ->
//!   episode files).
//! - [`geometry`]: back-projection and PerAct voxel grids.
//! - [`align`]: common timelines of a human and a robot sequence (phase progress, DTW) and the
//!   alignment score on them (vocabulary level: phases and probabilities only).
//! - [`data`]: sample index, splits, samplers, parallel voxel batches, voxel cache.
//! - [`model`]: candle models (the paper's Perceiver, its fused attention kernel), parameters,
//!   checkpoints, Adam.
//! - [`eval`], [`train`]: metrics and plots; training loops and run folders.
//!
//! The reader and everything from [`geometry`] down build without the `render` feature.
//! [`camera`] (pinhole intrinsics and poses) sits with the vocabulary.
//!
//! The `alignsim` binary's command line lives in `src/cli/` and is not part of the library.

pub mod align;
pub mod arm;
pub mod camera;
pub mod data;
pub mod demo;
pub mod episode;
pub mod eval;
pub mod fsio;
#[cfg(feature = "render")]
pub mod generate;
pub mod geometry;
pub mod label;
pub mod lerobot;
pub mod model;
pub mod npy;
pub mod phase;
pub mod proprio;
#[cfg(feature = "render")]
pub mod render;
pub mod rgbd;
pub mod rh20t;
pub mod scene;
pub mod script;
pub mod seed;
pub mod sensor;
pub mod sim;
pub mod train;
pub mod video;
#[cfg(feature = "rerun")]
pub mod view;

pub use demo::{Demo, FrameSampling, Outcome, run_demo, run_demo_sampled};
pub use phase::Phase;
pub use scene::{Embodiment, Scene};
