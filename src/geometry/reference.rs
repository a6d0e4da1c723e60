//! Straightforward versions of the fused voxeliser: build the point cloud, then bin it with a
//! map. Slow and obviously right; the tests compare [`super::Voxelizer`] against these.

use std::collections::BTreeMap;

use super::{DepthView, PointCloud, VOXEL_CHANNELS, VoxelConfig, VoxelError, back_project};

/// Per occupied cell (linear index): (count, sums of x, y, z, r, g, b).
pub fn bin(cloud: &PointCloud, config: &VoxelConfig) -> BTreeMap<usize, (u32, [f64; 6])> {
    let inverse_cell = config.inverse_cell_m();
    let mut cells: BTreeMap<usize, (u32, [f64; 6])> = BTreeMap::new();
    for (xyz, rgb) in cloud.xyz_m.iter().zip(&cloud.rgb) {
        let p = xyz.map(f64::from);
        let Some(cell) = config.cell_of(&p, &inverse_cell) else {
            continue;
        };
        let entry = cells.entry(config.linear(cell)).or_default();
        entry.0 += 1;
        for c in 0..3 {
            entry.1[c] += f64::from(xyz[c]);
            entry.1[3 + c] += f64::from(rgb[c]);
        }
    }
    cells
}

/// Dense tokens, `V^3 * VOXEL_CHANNELS` values.
pub fn dense(view: &DepthView<'_>, config: &VoxelConfig) -> Result<Vec<f32>, VoxelError> {
    dense_views(std::slice::from_ref(view), config)
}

/// Dense tokens of the union of several views' point clouds (each back-projected into the
/// frame of the bounds by its `camera_to_world`), concatenated in view order.
pub fn dense_views(views: &[DepthView<'_>], config: &VoxelConfig) -> Result<Vec<f32>, VoxelError> {
    config.validate()?;
    let mut union = PointCloud::default();
    for view in views {
        let cloud = back_project(view)?;
        union.xyz_m.extend(cloud.xyz_m);
        union.rgb.extend(cloud.rgb);
    }
    let cells = bin(&union, config);
    let mut out = Vec::with_capacity(config.voxel_count() * VOXEL_CHANNELS);
    for linear in 0..config.voxel_count() {
        let (count, sums) = cells.get(&linear).copied().unwrap_or_default();
        out.extend_from_slice(&config.token(linear, count, &sums));
    }
    Ok(out)
}
