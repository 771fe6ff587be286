//! PNG heatmap overlays: one row per map (base attention, gaze, refined attention), one column
//! per camera view, each map upsampled from its 16x16 patch grid and blended over the image with
//! a perceptual colour ramp; the ground-truth patches are outlined.

use std::path::Path;

use actgaze_core::{GRID, MultiViewImage, PATCHES_PER_VIEW};

use crate::error::{EvalError, Result};

/// A dark-blue to yellow ramp (viridis-like) for `x` in [0, 1].
fn ramp(x: f32) -> [f32; 3] {
    const STOPS: [[f32; 3]; 5] = [
        [0.27, 0.00, 0.33],
        [0.23, 0.32, 0.55],
        [0.13, 0.57, 0.55],
        [0.37, 0.79, 0.38],
        [0.99, 0.91, 0.14],
    ];
    let x = x.clamp(0.0, 1.0) * (STOPS.len() - 1) as f32;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f32;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    [
        a[0] + (b[0] - a[0]) * f,
        a[1] + (b[1] - a[1]) * f,
        a[2] + (b[2] - a[2]) * f,
    ]
}

/// Renders the overlay sheet of one frame: `rows` are `(label, map [views * 256])`; `mask` marks
/// the ground-truth patches. Each view's map is scaled by its own maximum over all rows so that
/// rows are comparable. Returns RGB bytes `[height, width, 3]` and the size.
pub fn overlay(
    image: &MultiViewImage,
    rows: &[(&str, &[f32])],
    mask: &[bool],
) -> (Vec<u8>, usize, usize) {
    let side = image.side();
    let views = image.views();
    let patch = side / GRID;
    let gap = 2;
    let width = views * side + (views - 1) * gap;
    let height = rows.len() * side + (rows.len().saturating_sub(1)) * gap;
    let mut out = vec![255u8; width * height * 3];
    let plane = side * side;
    for (r, (_, map)) in rows.iter().enumerate() {
        for v in 0..views {
            let peak = rows
                .iter()
                .flat_map(|(_, m)| m[v * PATCHES_PER_VIEW..(v + 1) * PATCHES_PER_VIEW].iter())
                .copied()
                .fold(1e-12f32, f32::max);
            let px = image.view(v);
            for y in 0..side {
                for x in 0..side {
                    let p = (y / patch) * GRID + x / patch;
                    let z = map[v * PATCHES_PER_VIEW + p] / peak;
                    let colour = ramp(z.sqrt());
                    let alpha = 0.65 * z.sqrt().clamp(0.0, 1.0) + 0.15;
                    let edge = mask[v * PATCHES_PER_VIEW + p]
                        && (y % patch == 0
                            || x % patch == 0
                            || y % patch == patch - 1
                            || x % patch == patch - 1);
                    let (ox, oy) = (v * (side + gap) + x, r * (side + gap) + y);
                    let o = (oy * width + ox) * 3;
                    for c in 0..3 {
                        let base = px[c * plane + y * side + x];
                        let value = if edge {
                            [1.0, 0.1, 0.6][c]
                        } else {
                            base * (1.0 - alpha) + colour[c] * alpha
                        };
                        out[o + c] = (value.clamp(0.0, 1.0) * 255.0).round() as u8;
                    }
                }
            }
        }
    }
    (out, width, height)
}

/// Smallest view side of a written sheet: smaller views are enlarged (nearest neighbour) so a
/// person can see the patches.
pub const MIN_VIEW_PIXELS: usize = 192;

/// `rgb` enlarged by an integer `factor` (nearest neighbour).
pub fn enlarge(rgb: &[u8], width: usize, height: usize, factor: usize) -> (Vec<u8>, usize, usize) {
    if factor <= 1 {
        return (rgb.to_vec(), width, height);
    }
    let (w, h) = (width * factor, height * factor);
    let mut out = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let (o, i) = ((y * w + x) * 3, ((y / factor) * width + x / factor) * 3);
            out[o..o + 3].copy_from_slice(&rgb[i..i + 3]);
        }
    }
    (out, w, h)
}

/// Writes an RGB buffer as a PNG.
///
/// # Errors
/// [`EvalError::Run`] naming the file on an encoding or write failure.
pub fn write_png(path: &Path, rgb: &[u8], width: usize, height: usize) -> Result<()> {
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, width as u32, height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let err = |e: png::EncodingError| EvalError::Run {
            path: path.to_path_buf(),
            reason: e.to_string(),
        };
        let mut w = enc.write_header().map_err(err)?;
        w.write_image_data(rgb).map_err(err)?;
    }
    actgaze_core::run::atomic_write(path, &bytes)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sheet_has_one_row_per_map_and_one_column_per_view() {
        let image = MultiViewImage::zeros(3, 32).expect("valid");
        let map = vec![1.0 / 768.0; 768];
        let (rgb, w, h) = overlay(&image, &[("a", &map), ("b", &map)], &vec![false; 768]);
        assert_eq!((w, h), (3 * 32 + 4, 2 * 32 + 2));
        assert_eq!(rgb.len(), w * h * 3);
    }

    #[test]
    fn enlarging_repeats_pixels() {
        let (out, w, h) = enlarge(&[1, 2, 3, 4, 5, 6], 2, 1, 2);
        assert_eq!((w, h), (4, 2));
        assert_eq!(&out[..12], &[1, 2, 3, 1, 2, 3, 4, 5, 6, 4, 5, 6]);
        assert_eq!(&out[12..], &out[..12]);
    }

    #[test]
    fn hot_patches_are_brighter_than_cold_ones() {
        let image = MultiViewImage::zeros(1, 16).expect("valid");
        let mut map = vec![0.0; 256];
        map[0] = 1.0;
        let (rgb, w, _) = overlay(&image, &[("a", &map)], &vec![false; 256]);
        let lum = |x: usize, y: usize| {
            rgb[(y * w + x) * 3..(y * w + x) * 3 + 3]
                .iter()
                .map(|&v| v as u32)
                .sum::<u32>()
        };
        assert!(lum(0, 0) > lum(15, 15));
    }
}
