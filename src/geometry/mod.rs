//! Geometry shared by synthetic and real RGB-D: back-projection of metric depth to coloured
//! points ([`back_project`]) and ARM/PerAct voxel grids ([`Voxelizer`]), fused so that no
//! intermediate point cloud is built. [`reference`] holds the straightforward versions the fused
//! code is tested against.
//!
//! Conventions (reference.md section 1, "Robot branch"): camera optical frame (x right, y down,
//! z forward, metres); pixel (u, v) back-projects to x = (u - cx) z / fx, y = (v - cy) z / fy;
//! colour per point is RGB scaled to [-1, 1]. A depth of 0 (or not finite) is "no reading" and
//! yields no point.

pub mod reference;
mod voxel;

use nalgebra::Isometry3;

pub use voxel::{SparseVoxels, VoxelConfig, VoxelError, Voxelizer};

use crate::scene::camera::Intrinsics;

/// Channels per voxel token, in this order: mean x, y, z (metres), mean r, g, b ([-1, 1]),
/// i / V, j / V, k / V (i along x, j along y, k along z), occupancy (1 if any point).
pub const VOXEL_CHANNELS: usize = 10;

/// One RGB-D view to back-project: borrowed buffers of a decoded frame.
#[derive(Clone, Copy, Debug)]
pub struct DepthView<'a> {
    pub intrinsics: &'a Intrinsics,
    /// Row-major RGB8, `3 * width * height` bytes.
    pub color_rgb: &'a [u8],
    /// Row-major metres along the optical axis, `width * height` values; 0 = no reading.
    pub depth_m: &'a [f32],
    /// Maps camera-frame points into the frame the voxel bounds are given in; `None` keeps
    /// camera coordinates (the paper's setting).
    pub camera_to_world: Option<&'a Isometry3<f64>>,
}

impl DepthView<'_> {
    fn pixels(&self) -> usize {
        (self.intrinsics.width * self.intrinsics.height) as usize
    }

    /// Checks that the buffers match the intrinsics' image size.
    pub fn check(&self) -> Result<(), VoxelError> {
        let pixels = self.pixels();
        if self.depth_m.len() != pixels || self.color_rgb.len() != 3 * pixels {
            return Err(VoxelError::Size {
                width: self.intrinsics.width,
                height: self.intrinsics.height,
                depth: self.depth_m.len(),
                color: self.color_rgb.len(),
            });
        }
        Ok(())
    }
}

/// Coloured points: `xyz` in metres, `rgb` in [-1, 1], one entry per valid depth pixel in
/// row-major pixel order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    pub xyz_m: Vec<[f32; 3]>,
    pub rgb: Vec<[f32; 3]>,
}

/// Colour byte to [-1, 1].
#[inline]
pub fn color_unit(byte: u8) -> f32 {
    f32::from(byte) * (2.0 / 255.0) - 1.0
}

/// Back-projects every pixel with a depth reading (see the module docs for the conventions).
pub fn back_project(view: &DepthView<'_>) -> Result<PointCloud, VoxelError> {
    view.check()?;
    let mut cloud = PointCloud::default();
    let rays = RayTable::new(view.intrinsics);
    for v in 0..view.intrinsics.height as usize {
        for u in 0..view.intrinsics.width as usize {
            let p = v * view.intrinsics.width as usize + u;
            if let Some(point) = rays.point(u, v, view.depth_m[p], view.camera_to_world) {
                cloud.xyz_m.push(point);
                let c = &view.color_rgb[3 * p..3 * p + 3];
                cloud
                    .rgb
                    .push([color_unit(c[0]), color_unit(c[1]), color_unit(c[2])]);
            }
        }
    }
    Ok(cloud)
}

/// Per-column (u - cx) / fx and per-row (v - cy) / fy, so a point costs two multiplies. Every
/// back-projection in this module goes through it, so the fused voxeliser and the reference see
/// bit-identical points (binning at a cell boundary depends on that).
pub(crate) struct RayTable {
    x_per_z: Vec<f64>,
    y_per_z: Vec<f64>,
}

impl RayTable {
    pub(crate) fn new(k: &Intrinsics) -> RayTable {
        RayTable {
            x_per_z: (0..k.width).map(|u| (f64::from(u) - k.cx) / k.fx).collect(),
            y_per_z: (0..k.height)
                .map(|v| (f64::from(v) - k.cy) / k.fy)
                .collect(),
        }
    }

    /// The point of pixel (u, v) at depth `z_m` in f64, in the camera frame or mapped by
    /// `camera_to_world`; `None` without a reading.
    #[inline]
    pub(crate) fn point_f64(
        &self,
        u: usize,
        v: usize,
        z_m: f32,
        camera_to_world: Option<&Isometry3<f64>>,
    ) -> Option<[f64; 3]> {
        if !(z_m > 0.0 && z_m.is_finite()) {
            return None;
        }
        let z = f64::from(z_m);
        let camera = nalgebra::Point3::new(self.x_per_z[u] * z, self.y_per_z[v] * z, z);
        let p = match camera_to_world {
            Some(pose) => pose * camera,
            None => camera,
        };
        Some([p.x, p.y, p.z])
    }

    #[inline]
    pub(crate) fn point(
        &self,
        u: usize,
        v: usize,
        z_m: f32,
        camera_to_world: Option<&Isometry3<f64>>,
    ) -> Option<[f32; 3]> {
        self.point_f64(u, v, z_m, camera_to_world)
            .map(|p| p.map(|c| c as f32))
    }
}
