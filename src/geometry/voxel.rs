//! ARM/PerAct voxel grids from RGB-D in one pass over the pixels.
//!
//! Cell (i, j, k) of a grid with V cells per axis over bounds [min, max) holds the points with
//! i = floor((x - min_x) * V / (max_x - min_x)) (likewise j for y, k for z); points with an
//! index outside 0..V on any axis are dropped. A token is the cell's 10 channels
//! ([`super::VOXEL_CHANNELS`]). Dense grids list all V^3 cells with linear index
//! (k V + j) V + i (x fastest, so neighbouring pixels of an image row share cache lines; the
//! model is permutation-invariant, positions live in the index channels); empty cells keep their index channels and are 0 elsewhere.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{DepthView, RayTable, VOXEL_CHANNELS, color_unit};

/// Why a view could not be voxelised.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum VoxelError {
    #[error(
        "image buffers do not match {width}x{height}: {depth} depth values, {color} colour bytes"
    )]
    Size {
        width: u32,
        height: u32,
        depth: usize,
        color: usize,
    },
    #[error("voxel grid: {field} = {value}: expected {expected}")]
    Config {
        field: &'static str,
        value: String,
        expected: &'static str,
    },
}

/// Grid bounds and resolution.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VoxelConfig {
    /// Lower corner (metres) in the frame the points are in. Default: the paper's
    /// [-0.3, -0.5, 0.6] (camera frame).
    pub bounds_min_m: [f64; 3],
    /// Upper corner (metres), exclusive. Default: [0.7, 0.5, 1.6] (a 1 m cube).
    pub bounds_max_m: [f64; 3],
    /// Cells per axis. Default 21 (9261 tokens, the run behind the paper's numbers); the paper's
    /// text says 100.
    pub cells: usize,
}

impl Default for VoxelConfig {
    fn default() -> VoxelConfig {
        VoxelConfig {
            bounds_min_m: [-0.3, -0.5, 0.6],
            bounds_max_m: [0.7, 0.5, 1.6],
            cells: 21,
        }
    }
}

impl VoxelConfig {
    /// Largest V accepted: V^3 cells must index with u32 and fit the scratch buffers.
    pub const MAX_CELLS: usize = 400;

    pub fn validate(&self) -> Result<(), VoxelError> {
        if self.cells == 0 || self.cells > Self::MAX_CELLS {
            return Err(VoxelError::Config {
                field: "cells",
                value: self.cells.to_string(),
                expected: "1 to 400 cells per axis",
            });
        }
        for axis in 0..3 {
            let (lo, hi) = (self.bounds_min_m[axis], self.bounds_max_m[axis]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(VoxelError::Config {
                    field: [
                        "bounds_min_m/bounds_max_m x",
                        "bounds_min_m/bounds_max_m y",
                        "bounds_min_m/bounds_max_m z",
                    ][axis],
                    value: format!("[{lo}, {hi}]"),
                    expected: "finite bounds with min < max",
                });
            }
        }
        Ok(())
    }

    /// V^3.
    pub fn voxel_count(&self) -> usize {
        self.cells.pow(3)
    }

    /// The cell of a point, `None` outside the bounds. `inverse_cell` is
    /// [`VoxelConfig::inverse_cell_m`] (a multiply per axis instead of a divide).
    #[inline]
    pub fn cell_of(&self, p: &[f64; 3], inverse_cell: &[f64; 3]) -> Option<[usize; 3]> {
        let mut index = [0usize; 3];
        let cells = self.cells as f64;
        for a in 0..3 {
            let t = (p[a] - self.bounds_min_m[a]) * inverse_cell[a];
            // Truncation is floor for t >= 0 (and avoids a libm `floor` call per axis).
            if !(t >= 0.0 && t < cells) {
                return None;
            }
            index[a] = t as usize;
        }
        Some(index)
    }

    /// Cells per metre along each axis, V / (max - min).
    pub fn inverse_cell_m(&self) -> [f64; 3] {
        std::array::from_fn(|a| self.cells as f64 / (self.bounds_max_m[a] - self.bounds_min_m[a]))
    }

    /// Linear token index of cell (i, j, k).
    #[inline]
    pub fn linear(&self, [i, j, k]: [usize; 3]) -> usize {
        (k * self.cells + j) * self.cells + i
    }

    /// Cell (i, j, k) of a linear index.
    #[inline]
    pub fn cell(&self, linear: usize) -> [usize; 3] {
        let v = self.cells;
        [linear % v, (linear / v) % v, linear / (v * v)]
    }

    /// The token of a cell with `count` points whose coordinate and colour sums are `sums`
    /// (`count` 0: an empty cell).
    pub fn token(&self, linear: usize, count: u32, sums: &[f64; 6]) -> [f32; VOXEL_CHANNELS] {
        let [i, j, k] = self.cell(linear);
        let v = self.cells as f32;
        let mut token = [0.0f32; VOXEL_CHANNELS];
        if count > 0 {
            let n = f64::from(count);
            for c in 0..6 {
                token[c] = (sums[c] / n) as f32;
            }
            token[9] = 1.0;
        }
        token[6] = i as f32 / v;
        token[7] = j as f32 / v;
        token[8] = k as f32 / v;
        token
    }
}

/// Occupied cells only.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SparseVoxels {
    /// `len * VOXEL_CHANNELS` values, one token per occupied cell, by increasing linear index.
    pub tokens: Vec<f32>,
    /// Linear index of each token's cell.
    pub voxel_index: Vec<u32>,
    /// Occupied cells before subsampling.
    pub occupied: usize,
}

impl SparseVoxels {
    pub fn len(&self) -> usize {
        self.voxel_index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.voxel_index.is_empty()
    }
}

/// A reusable voxeliser: its scratch buffers (per-cell counts and f64 sums) are allocated once
/// and only the cells a frame touched are cleared, so V = 100 costs what its points cost.
pub struct Voxelizer {
    config: VoxelConfig,
    /// Per cell: sums of x, y, z, r, g, b and the point count (as f64: one cache line per cell).
    cells: Vec<[f64; 7]>,
    touched: Vec<u32>,
}

impl std::fmt::Debug for Voxelizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Voxelizer")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

impl Voxelizer {
    pub fn new(config: VoxelConfig) -> Result<Voxelizer, VoxelError> {
        config.validate()?;
        let n = config.voxel_count();
        Ok(Voxelizer {
            config,
            cells: vec![[0.0; 7]; n],
            touched: Vec::new(),
        })
    }

    pub fn config(&self) -> &VoxelConfig {
        &self.config
    }

    /// Bins every valid pixel of every view (in view order, each in pixel order); fills
    /// `touched` with the occupied cells, sorted.
    fn accumulate(&mut self, views: &[DepthView<'_>]) -> Result<(), VoxelError> {
        for view in views {
            view.check()?;
        }
        for view in views {
            self.add_view(view);
        }
        self.touched.sort_unstable();
        Ok(())
    }

    /// Bins one checked view's valid pixels.
    fn add_view(&mut self, view: &DepthView<'_>) {
        let rays = RayTable::new(view.intrinsics);
        let inverse_cell = self.config.inverse_cell_m();
        let width = view.intrinsics.width as usize;
        let unit: [f64; 256] = std::array::from_fn(|b| f64::from(color_unit(b as u8)));
        let rows = view
            .depth_m
            .chunks_exact(width)
            .zip(view.color_rgb.chunks_exact(3 * width));
        for (v, (depth_row, color_row)) in rows.enumerate() {
            for (u, (&z, c)) in depth_row.iter().zip(color_row.chunks_exact(3)).enumerate() {
                // Points are f32, as the reference's point cloud stores them; binning widens
                // the f32 values so both bin identically at cell boundaries.
                let Some(point) = rays.point(u, v, z, view.camera_to_world) else {
                    continue;
                };
                let point = point.map(f64::from);
                let Some(cell) = self.config.cell_of(&point, &inverse_cell) else {
                    continue;
                };
                let linear = self.config.linear(cell);
                let s = &mut self.cells[linear];
                if s[6] == 0.0 {
                    self.touched.push(linear as u32);
                }
                s[0] += point[0];
                s[1] += point[1];
                s[2] += point[2];
                s[3] += unit[usize::from(c[0])];
                s[4] += unit[usize::from(c[1])];
                s[5] += unit[usize::from(c[2])];
                s[6] += 1.0;
            }
        }
    }

    fn clear(&mut self) {
        for &linear in &self.touched {
            self.cells[linear as usize] = [0.0; 7];
        }
        self.touched.clear();
    }

    fn token(&self, linear: usize) -> [f32; VOXEL_CHANNELS] {
        let cell = &self.cells[linear];
        let sums: &[f64; 6] = cell[..6].try_into().expect("six sums");
        self.config.token(linear, cell[6] as u32, sums)
    }

    /// All V^3 tokens, `V^3 * VOXEL_CHANNELS` values (the paper's input).
    pub fn dense(&mut self, view: &DepthView<'_>) -> Result<Vec<f32>, VoxelError> {
        let mut out = vec![0.0f32; self.config.voxel_count() * VOXEL_CHANNELS];
        self.dense_into(view, &mut out)?;
        Ok(out)
    }

    /// [`Voxelizer::dense`] into a caller's buffer of `V^3 * VOXEL_CHANNELS` values.
    pub fn dense_into(&mut self, view: &DepthView<'_>, out: &mut [f32]) -> Result<(), VoxelError> {
        self.dense_views_into(std::slice::from_ref(view), out)
    }

    /// Dense tokens of several views fused into one grid (PerAct's input: every calibrated
    /// camera, each mapped by its `camera_to_world` into the frame of the bounds): a cell's
    /// means are over the points of all views, exactly the voxels of their union point cloud.
    pub fn dense_views_into(
        &mut self,
        views: &[DepthView<'_>],
        out: &mut [f32],
    ) -> Result<(), VoxelError> {
        assert_eq!(out.len(), self.config.voxel_count() * VOXEL_CHANNELS);
        let result = self.accumulate(views);
        if result.is_ok() {
            for (linear, token) in out.chunks_exact_mut(VOXEL_CHANNELS).enumerate() {
                token.copy_from_slice(&self.config.token(linear, 0, &[0.0; 6]));
            }
            for &linear in &self.touched {
                let l = linear as usize;
                let token = self.token(l);
                out[l * VOXEL_CHANNELS..(l + 1) * VOXEL_CHANNELS].copy_from_slice(&token);
            }
        }
        self.clear();
        result
    }

    /// Occupied cells only; with `max_tokens`, a uniform subset of that many cells drawn with
    /// `seed` (kept in linear-index order).
    pub fn sparse(
        &mut self,
        view: &DepthView<'_>,
        max_tokens: Option<usize>,
        seed: u64,
    ) -> Result<SparseVoxels, VoxelError> {
        self.sparse_views(std::slice::from_ref(view), max_tokens, seed)
    }

    /// [`Voxelizer::sparse`] of several views fused into one grid (as
    /// [`Voxelizer::dense_views_into`] fuses them).
    pub fn sparse_views(
        &mut self,
        views: &[DepthView<'_>],
        max_tokens: Option<usize>,
        seed: u64,
    ) -> Result<SparseVoxels, VoxelError> {
        let result = self.accumulate(views);
        let out = result.map(|()| {
            let occupied = self.touched.len();
            let chosen: Vec<u32> = match max_tokens {
                Some(max) if max < occupied => {
                    let mut rng = ChaCha8Rng::seed_from_u64(seed);
                    let mut picks = rand::seq::index::sample(&mut rng, occupied, max).into_vec();
                    picks.sort_unstable();
                    picks.into_iter().map(|i| self.touched[i]).collect()
                }
                _ => self.touched.clone(),
            };
            let mut tokens = Vec::with_capacity(chosen.len() * VOXEL_CHANNELS);
            for &linear in &chosen {
                let l = linear as usize;
                tokens.extend_from_slice(&self.token(l));
            }
            SparseVoxels {
                tokens,
                voxel_index: chosen,
                occupied,
            }
        });
        self.clear();
        out
    }
}
