//! Procedural surface textures, generated on the CPU (deterministic, no assets needed) and
//! uploaded once as the layers of one texture array. Each texel is a brightness multiplier in
//! [0, 1] applied to the surface colour.

use crate::scene::TextureKind;

/// Texels per side of each layer.
pub const TEXTURE_SIZE: u32 = 256;

/// Array layer of a texture kind.
pub fn layer(kind: TextureKind) -> u32 {
    match kind {
        TextureKind::Plain => 0,
        TextureKind::Wood => 1,
        TextureKind::Tiles => 2,
        TextureKind::Speckle => 3,
    }
}

/// Integer hash to [0, 1): value noise without a random generator.
fn hash(x: u32, y: u32, salt: u32) -> f64 {
    let mut h =
        x.wrapping_mul(0x8DA6_B343) ^ y.wrapping_mul(0xD816_3841) ^ salt.wrapping_mul(0xCB1A_B31F);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5BD1_E995);
    h ^= h >> 15;
    f64::from(h) / f64::from(u32::MAX)
}

/// Smoothly interpolated value noise with period `cells` (tiles seamlessly).
fn value_noise(u: f64, v: f64, cells: u32, salt: u32) -> f64 {
    let (x, y) = (u * f64::from(cells), v * f64::from(cells));
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let smooth = |t: f64| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (smooth(fx), smooth(fy));
    let at = |dx: f64, dy: f64| {
        let xi = ((x0 + dx) as i64).rem_euclid(i64::from(cells)) as u32;
        let yi = ((y0 + dy) as i64).rem_euclid(i64::from(cells)) as u32;
        hash(xi, yi, salt)
    };
    let top = at(0.0, 0.0) * (1.0 - sx) + at(1.0, 0.0) * sx;
    let bottom = at(0.0, 1.0) * (1.0 - sx) + at(1.0, 1.0) * sx;
    top * (1.0 - sy) + bottom * sy
}

fn texel(kind: TextureKind, u: f64, v: f64) -> f64 {
    match kind {
        TextureKind::Plain => 1.0,
        TextureKind::Wood => {
            // Rings along u, distorted by low-frequency noise, plus fine grain.
            let warp = 3.0 * value_noise(u, v, 4, 1);
            let rings = 0.5 + 0.5 * (std::f64::consts::TAU * (8.0 * u + warp)).sin();
            let grain = value_noise(u, v * 0.25, 64, 2);
            0.62 + 0.25 * rings + 0.13 * grain
        }
        TextureKind::Tiles => {
            let (fu, fv) = ((u * 4.0).fract(), (v * 4.0).fract());
            let grout = fu < 0.04 || fv < 0.04;
            let tile = ((u * 4.0) as u32 + (v * 4.0) as u32) % 2;
            if grout {
                0.45
            } else {
                0.8 + 0.12 * f64::from(tile) + 0.08 * value_noise(u, v, 32, 3)
            }
        }
        TextureKind::Speckle => {
            0.7 + 0.3 * (0.6 * value_noise(u, v, 16, 4) + 0.4 * value_noise(u, v, 128, 5))
        }
    }
}

/// RGBA8 texels of every layer, layer after layer.
pub fn texture_array_texels() -> Vec<u8> {
    let n = TEXTURE_SIZE as usize;
    let mut texels = Vec::with_capacity(TextureKind::ALL.len() * n * n * 4);
    for kind in TextureKind::ALL {
        for y in 0..n {
            for x in 0..n {
                let value = texel(
                    kind,
                    (x as f64 + 0.5) / n as f64,
                    (y as f64 + 0.5) / n as f64,
                );
                let byte = (value.clamp(0.0, 1.0) * 255.0).round() as u8;
                texels.extend_from_slice(&[byte, byte, byte, 255]);
            }
        }
    }
    texels
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layers_are_in_order_and_distinct() {
        for (i, kind) in TextureKind::ALL.iter().enumerate() {
            assert_eq!(layer(*kind) as usize, i);
        }
        let texels = texture_array_texels();
        let layer_bytes = (TEXTURE_SIZE * TEXTURE_SIZE * 4) as usize;
        assert_eq!(texels.len(), 4 * layer_bytes);
        assert!(
            texels[..layer_bytes].iter().all(|&b| b == 255),
            "plain is white"
        );
        let mean = |l: usize| {
            texels[l * layer_bytes..(l + 1) * layer_bytes]
                .iter()
                .step_by(4)
                .map(|&b| f64::from(b))
                .sum::<f64>()
                / (layer_bytes / 4) as f64
        };
        for l in 1..4 {
            let m = mean(l);
            assert!(m > 100.0 && m < 250.0, "layer {l} mean {m}");
        }
    }
}
