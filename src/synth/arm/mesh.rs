//! Link meshes: STL files (binary or ASCII, through `stl_io`) as triangle lists with one
//! normal per face, in metres, in the mesh's own frame.

use std::io::{BufReader, Cursor, Read, Seek};
use std::path::{Path, PathBuf};

use super::{ArmError, MeshSource};

/// Triangles, three consecutive corners each (counter-clockwise seen from outside), with the
/// face normal repeated at each corner.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Triangles {
    pub positions_m: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
}

impl Triangles {
    pub fn triangle_count(&self) -> usize {
        self.positions_m.len() / 3
    }

    /// The mesh simplified by vertex clustering: corners snap to the mean of their cell of a
    /// `cell_m` grid, triangles whose corners share a cell vanish, duplicates go, normals are
    /// recomputed from the new winding. Keeps the silhouette to within a cell (CAD meshes carry
    /// far more detail than a 640x360 view resolves: 4 mm is about 2 pixels at 1 m).
    pub fn simplified(&self, cell_m: f32) -> Triangles {
        use std::collections::{BTreeSet, HashMap};
        let key = |p: &[f32; 3]| p.map(|v| (v / cell_m).floor() as i64);
        let mut cells: HashMap<[i64; 3], (usize, [f64; 3], usize)> = HashMap::new();
        let mut ids = Vec::with_capacity(self.positions_m.len());
        for p in &self.positions_m {
            let next = cells.len();
            let entry = cells.entry(key(p)).or_insert((next, [0.0; 3], 0));
            for (sum, &v) in entry.1.iter_mut().zip(p) {
                *sum += f64::from(v);
            }
            entry.2 += 1;
            ids.push(entry.0);
        }
        let mut centres = vec![[0.0f32; 3]; cells.len()];
        for (id, sum, count) in cells.values() {
            centres[*id] = sum.map(|v| (v / *count as f64) as f32);
        }
        let mut seen = BTreeSet::new();
        let mut out = Triangles::default();
        for corner in ids.chunks_exact(3) {
            let [a, b, c] = [corner[0], corner[1], corner[2]];
            if a == b || b == c || a == c {
                continue;
            }
            // The same triangle with the same winding, whichever corner comes first.
            let first = a.min(b).min(c);
            let rotated = if first == a {
                [a, b, c]
            } else if first == b {
                [b, c, a]
            } else {
                [c, a, b]
            };
            if !seen.insert(rotated) {
                continue;
            }
            let p = [centres[a], centres[b], centres[c]];
            let n = cross(sub(p[1], p[0]), sub(p[2], p[0]));
            let length = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if length.is_nan() || length <= 1e-14 {
                continue;
            }
            let n = n.map(|v| v / length);
            for corner in p {
                out.positions_m.push(corner);
                out.normals.push(n);
            }
        }
        out
    }

    /// Axis-aligned bounds (min, max).
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in &self.positions_m {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        (lo, hi)
    }
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Reads an STL file, scaled per axis. Degenerate (zero-area) triangles are dropped; the face
/// normal comes from the winding (the file's stored normal only breaks a tie of orientation:
/// where it disagrees with the winding, the corners are reordered to match it).
pub fn read_stl(source: &MeshSource, scale: [f64; 3]) -> Result<Triangles, ArmError> {
    let path = PathBuf::from(source.describe());
    match source {
        MeshSource::File(file) => {
            let opened = std::fs::File::open(file).map_err(|e| ArmError::Mesh {
                path: path.clone(),
                message: e.to_string(),
            })?;
            triangles(&mut BufReader::new(opened), &path, scale)
        }
        MeshSource::Builtin { bytes, .. } => triangles(&mut Cursor::new(*bytes), &path, scale),
    }
}

fn triangles<R: Read + Seek>(
    reader: &mut R,
    path: &Path,
    scale: [f64; 3],
) -> Result<Triangles, ArmError> {
    let error = |message: String| ArmError::Mesh {
        path: path.to_path_buf(),
        message,
    };
    let stl = stl_io::create_stl_reader(reader).map_err(|e| error(e.to_string()))?;
    let s = scale.map(|v| v as f32);
    let mut out = Triangles::default();
    for triangle in stl {
        let triangle = triangle.map_err(|e| error(e.to_string()))?;
        let mut corners = triangle
            .vertices
            .map(|v| [v.0[0] * s[0], v.0[1] * s[1], v.0[2] * s[2]]);
        let mut n = cross(sub(corners[1], corners[0]), sub(corners[2], corners[0]));
        let length = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if length.is_nan() || length <= 1e-14 {
            continue;
        }
        n = n.map(|v| v / length);
        let stored = triangle.normal.0;
        if n[0] * stored[0] + n[1] * stored[1] + n[2] * stored[2] < 0.0 {
            corners.swap(1, 2);
            n = n.map(|v| -v);
        }
        for corner in corners {
            out.positions_m.push(corner);
            out.normals.push(n);
        }
    }
    if out.positions_m.is_empty() {
        return Err(error("no triangles".into()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_rizon_base_and_refuses_garbage() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("assets/flexiv_rizon4/graphics/link0_body.stl");
        let mesh = read_stl(&MeshSource::File(path.clone()), [1.0; 3]).unwrap();
        // A binary STL's size is 84 + 50 bytes per triangle.
        let stored = (std::fs::metadata(&path).unwrap().len() - 84) / 50;
        assert!(mesh.triangle_count() as u64 <= stored);
        assert!(mesh.triangle_count() as u64 >= stored * 99 / 100);
        // The base is about 0.16 m across and 0.155 m tall (the first joint's height), in metres.
        let (lo, hi) = mesh.bounds();
        assert!(
            hi[2] - lo[2] > 0.12 && hi[2] - lo[2] < 0.25,
            "{lo:?} {hi:?}"
        );
        assert!(hi[0] - lo[0] > 0.1 && hi[0] - lo[0] < 0.3, "{lo:?} {hi:?}");
        for n in &mesh.normals {
            let length = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            assert!((length - 1.0).abs() < 1e-4);
        }
        // Simplified: far fewer triangles, bounds within a cell.
        let simple = mesh.simplified(0.004);
        assert!(
            simple.triangle_count() * 2 < mesh.triangle_count(),
            "{}",
            simple.triangle_count()
        );
        assert!(simple.triangle_count() > 100);
        let (slo, shi) = simple.bounds();
        for k in 0..3 {
            assert!((slo[k] - lo[k]).abs() <= 0.004 && (shi[k] - hi[k]).abs() <= 0.004);
        }

        let dir = std::env::temp_dir().join(format!("alignsim-stl-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let bad = dir.join("bad.stl");
        std::fs::write(&bad, b"not an stl at all").unwrap();
        let error = read_stl(&MeshSource::File(bad), [1.0; 3])
            .unwrap_err()
            .to_string();
        assert!(error.contains("bad.stl"), "{error}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
