//! Triangle meshes of the primitive shapes (box, cylinder, sphere, capsule, ellipsoid, plane), in the shape's
//! local frame, with outward normals and counter-clockwise front faces.

use std::f64::consts::{PI, TAU};

use bytemuck::{Pod, Zeroable};

/// One vertex as the GPU sees it.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct Vertex {
    pub position: [f32; 3],
    pub normal: [f32; 3],
}

/// An indexed triangle list.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<Vertex>,
    pub indices: Vec<u32>,
}

/// Segments around round shapes. 32 keeps a 5 cm cylinder's silhouette within a quarter pixel
/// of the true circle at 640x360 and 1 m.
const ROUND_SEGMENTS: usize = 32;
const SPHERE_RINGS: usize = 16;

impl Mesh {
    fn push(&mut self, position: [f64; 3], normal: [f64; 3]) -> u32 {
        self.vertices.push(Vertex {
            position: position.map(|v| v as f32),
            normal: normal.map(|v| v as f32),
        });
        (self.vertices.len() - 1) as u32
    }

    fn quad(&mut self, corners: [u32; 4]) {
        let [a, b, c, d] = corners;
        self.indices.extend_from_slice(&[a, b, c, a, c, d]);
    }

    /// Axis-aligned box centred on the origin with the given half extents.
    pub fn cuboid(half: [f64; 3]) -> Mesh {
        let mut mesh = Mesh::default();
        // For each face: normal axis, sign; the two in-plane axes ordered so that (u x v) = n.
        for axis in 0..3 {
            for sign in [-1.0, 1.0] {
                let (u, v) = if sign > 0.0 {
                    ((axis + 1) % 3, (axis + 2) % 3)
                } else {
                    ((axis + 2) % 3, (axis + 1) % 3)
                };
                let mut normal = [0.0; 3];
                normal[axis] = sign;
                let corner = |su: f64, sv: f64| {
                    let mut p = [0.0; 3];
                    p[axis] = sign * half[axis];
                    p[u] = su * half[u];
                    p[v] = sv * half[v];
                    p
                };
                let ids = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                    .map(|(a, b)| mesh.push(corner(a, b), normal));
                mesh.quad(ids);
            }
        }
        mesh
    }

    /// Cylinder along local z, centred on the origin.
    pub fn cylinder(radius: f64, half_height: f64) -> Mesh {
        let mut mesh = Mesh::default();
        let ring = |i: usize| {
            let angle = TAU * i as f64 / ROUND_SEGMENTS as f64;
            (angle.cos(), angle.sin())
        };
        for i in 0..ROUND_SEGMENTS {
            let (c0, s0) = ring(i);
            let (c1, s1) = ring(i + 1);
            let a = mesh.push([radius * c0, radius * s0, -half_height], [c0, s0, 0.0]);
            let b = mesh.push([radius * c1, radius * s1, -half_height], [c1, s1, 0.0]);
            let c = mesh.push([radius * c1, radius * s1, half_height], [c1, s1, 0.0]);
            let d = mesh.push([radius * c0, radius * s0, half_height], [c0, s0, 0.0]);
            mesh.quad([a, b, c, d]);
        }
        for sign in [-1.0, 1.0] {
            let center = mesh.push([0.0, 0.0, sign * half_height], [0.0, 0.0, sign]);
            for i in 0..ROUND_SEGMENTS {
                let (c0, s0) = ring(i);
                let (c1, s1) = ring(i + 1);
                let p0 = mesh.push(
                    [radius * c0, radius * s0, sign * half_height],
                    [0.0, 0.0, sign],
                );
                let p1 = mesh.push(
                    [radius * c1, radius * s1, sign * half_height],
                    [0.0, 0.0, sign],
                );
                if sign > 0.0 {
                    mesh.indices.extend_from_slice(&[center, p0, p1]);
                } else {
                    mesh.indices.extend_from_slice(&[center, p1, p0]);
                }
            }
        }
        mesh
    }

    /// Capsule along local z: a cylinder of `half_height` capped by hemispheres. A sphere is a
    /// capsule with `half_height` 0.
    pub fn capsule(radius: f64, half_height: f64) -> Mesh {
        Mesh::capsule_with(radius, half_height, ROUND_SEGMENTS, SPHERE_RINGS)
    }

    /// [`Mesh::capsule`] with `segments` around and `rings` pole to pole (even), for small
    /// parts seen from afar (a finger's phalanx: 12 and 8).
    pub fn capsule_with(radius: f64, half_height: f64, segments: usize, rings: usize) -> Mesh {
        let (round_segments, sphere_rings) = (segments.max(3), (rings.max(2) + 1) & !1);
        let mut mesh = Mesh::default();
        // Rings from the bottom pole to the top pole; the equator ring is doubled so the
        // cylinder part sits between the two hemispheres.
        let mut rings: Vec<(f64, f64)> = Vec::new(); // (polar angle, z offset)
        for r in 0..=sphere_rings {
            let theta = PI * r as f64 / sphere_rings as f64; // 0 = bottom pole
            let offset = if r * 2 < sphere_rings {
                -half_height
            } else {
                half_height
            };
            rings.push((theta, offset));
            if r * 2 == sphere_rings && half_height > 0.0 {
                rings.insert(rings.len() - 1, (theta, -half_height));
            }
        }
        let columns = round_segments + 1;
        for &(theta, offset) in &rings {
            let (sin_t, cos_t) = (theta.sin(), -theta.cos());
            for i in 0..columns {
                let phi = TAU * i as f64 / round_segments as f64;
                let normal = [sin_t * phi.cos(), sin_t * phi.sin(), cos_t];
                mesh.push(
                    [
                        radius * normal[0],
                        radius * normal[1],
                        radius * normal[2] + offset,
                    ],
                    normal,
                );
            }
        }
        for r in 0..rings.len() - 1 {
            for i in 0..round_segments {
                let a = (r * columns + i) as u32;
                let b = a + 1;
                let c = b + columns as u32;
                let d = a + columns as u32;
                mesh.quad([a, b, c, d]);
            }
        }
        mesh
    }

    pub fn sphere(radius: f64) -> Mesh {
        Mesh::capsule(radius, 0.0)
    }

    /// Axis-aligned ellipsoid centred on the origin with the given semi-axes (a unit sphere
    /// scaled; normals scaled by the inverse and renormalised, as a scaling transforms them).
    pub fn ellipsoid(half: [f64; 3]) -> Mesh {
        let mut mesh = Mesh::sphere(1.0);
        for v in &mut mesh.vertices {
            let n: [f64; 3] = std::array::from_fn(|i| f64::from(v.normal[i]) / half[i]);
            let length = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            v.position = std::array::from_fn(|i| (f64::from(v.position[i]) * half[i]) as f32);
            v.normal = n.map(|c| (c / length) as f32);
        }
        mesh
    }

    /// A square in the z = 0 plane facing +z.
    pub fn plane(half_extent: f64) -> Mesh {
        let mut mesh = Mesh::default();
        let ids = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            .map(|(x, y)| mesh.push([x * half_extent, y * half_extent, 0.0], [0.0, 0.0, 1.0]));
        mesh.quad(ids);
        mesh
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Signed volume by the divergence theorem: positive only if every face winds outwards.
    fn volume(mesh: &Mesh) -> f64 {
        mesh.indices
            .chunks(3)
            .map(|t| {
                let [a, b, c] =
                    [0, 1, 2].map(|k| mesh.vertices[t[k] as usize].position.map(f64::from));
                let cross = [
                    a[1] * b[2] - a[2] * b[1],
                    a[2] * b[0] - a[0] * b[2],
                    a[0] * b[1] - a[1] * b[0],
                ];
                (cross[0] * c[0] + cross[1] * c[1] + cross[2] * c[2]) / 6.0
            })
            .sum()
    }

    #[test]
    fn closed_meshes_enclose_their_analytic_volume() {
        let cube = volume(&Mesh::cuboid([0.02, 0.03, 0.04]));
        // Single-precision vertices: exact to ~1e-7 relative.
        assert!(
            (cube / (8.0 * 0.02 * 0.03 * 0.04) - 1.0).abs() < 1e-6,
            "{cube}"
        );
        // Inscribed polygons: volume slightly below the analytic one (1 - sin(2pi/n)/(2pi/n)).
        let cylinder = volume(&Mesh::cylinder(0.02, 0.03));
        let exact = PI * 0.02 * 0.02 * 0.06;
        assert!(
            cylinder < exact && cylinder > 0.99 * exact,
            "{cylinder} vs {exact}"
        );
        let sphere = volume(&Mesh::sphere(0.03));
        let exact = 4.0 / 3.0 * PI * 0.03f64.powi(3);
        assert!(
            sphere < exact && sphere > 0.97 * exact,
            "{sphere} vs {exact}"
        );
        let capsule = volume(&Mesh::capsule(0.01, 0.02));
        let exact = 4.0 / 3.0 * PI * 1e-6 + PI * 1e-4 * 0.04;
        assert!(
            capsule < exact && capsule > 0.97 * exact,
            "{capsule} vs {exact}"
        );
        let coarse = volume(&Mesh::capsule_with(0.01, 0.02, 12, 8));
        assert!(
            coarse < exact && coarse > 0.9 * exact,
            "{coarse} vs {exact}"
        );
        let half = [0.044, 0.045, 0.0175];
        let ellipsoid = Mesh::ellipsoid(half);
        let exact = 4.0 / 3.0 * PI * half[0] * half[1] * half[2];
        let v = volume(&ellipsoid);
        assert!(v < exact && v > 0.97 * exact, "{v} vs {exact}");
        // Every vertex on the surface, its normal the unit gradient there.
        for vertex in &ellipsoid.vertices {
            let p = vertex.position.map(f64::from);
            let n = vertex.normal.map(f64::from);
            let level: f64 = (0..3).map(|i| (p[i] / half[i]).powi(2)).sum();
            assert!((level - 1.0).abs() < 1e-5, "{p:?} off the surface: {level}");
            let g: [f64; 3] = std::array::from_fn(|i| p[i] / (half[i] * half[i]));
            let g_norm = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            for i in 0..3 {
                assert!((n[i] - g[i] / g_norm).abs() < 1e-4, "{p:?}: normal {n:?}");
            }
        }
    }
}
