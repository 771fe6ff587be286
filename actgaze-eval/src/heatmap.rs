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
    let gap = GAP;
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

/// Pixels between two views (columns) and two maps (rows) of an [`overlay`] sheet.
pub const GAP: usize = 2;

/// Colour stops of the ramp at `sqrt(z)` = 0, 0.25, ..., 1, as CSS hex (the colour bar).
fn ramp_hex(x: f32) -> String {
    let c = ramp(x);
    format!(
        "#{:02x}{:02x}{:02x}",
        (c[0] * 255.0).round() as u8,
        (c[1] * 255.0).round() as u8,
        (c[2] * 255.0).round() as u8
    )
}

/// The labelled sheet of one frame as SVG: the [`overlay`] PNG (`png`, `width` x `height`
/// pixels, each view `cell` pixels square with `gap` pixels between) embedded, the map's name
/// left of each row, the camera's above each column, a title, the colour bar of the ramp (a
/// patch's value over the view's peak, colour at its square root) and the ground-truth outline's
/// legend. Text is SVG text, so no font is needed to write it.
#[allow(clippy::too_many_arguments)]
pub fn labelled_sheet_svg(
    png: &[u8],
    width: usize,
    height: usize,
    cell: usize,
    gap: usize,
    rows: &[&str],
    cameras: &[&str],
    title: &str,
) -> String {
    use base64::Engine as _;
    use std::fmt::Write as _;
    // A column label `view: key` (a dataset's camera feature) takes two lines.
    let two_lines = cameras.iter().any(|c| c.contains(": "));
    let (left, top, bottom) = (150usize, if two_lines { 64 } else { 48 }, 64usize);
    let (w, h) = (left + width + 16, top + height + bottom);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" \
         viewBox=\"0 0 {w} {h}\" font-family=\"sans-serif\" font-size=\"14\">"
    );
    let _ = writeln!(s, "<rect width=\"{w}\" height=\"{h}\" fill=\"white\"/>");
    let _ = writeln!(
        s,
        "<text x=\"{left}\" y=\"18\" font-size=\"15\" font-weight=\"bold\">{}</text>",
        escape(title)
    );
    for (v, name) in cameras.iter().enumerate() {
        let x = left + v * (cell + gap) + cell / 2;
        let (view, key) = name.split_once(": ").unwrap_or((name, ""));
        let y = if key.is_empty() { top - 8 } else { top - 22 };
        let _ = writeln!(
            s,
            "<text x=\"{x}\" y=\"{y}\" text-anchor=\"middle\">{}</text>",
            escape(view)
        );
        if !key.is_empty() {
            let _ = writeln!(
                s,
                "<text x=\"{x}\" y=\"{}\" text-anchor=\"middle\" font-size=\"11\" \
                 fill=\"#444\">{}</text>",
                top - 8,
                escape(key)
            );
        }
    }
    for (r, name) in rows.iter().enumerate() {
        let y = top + r * (cell + gap) + cell / 2;
        let _ = writeln!(
            s,
            "<text x=\"{}\" y=\"{y}\" text-anchor=\"end\" dominant-baseline=\"middle\">{}</text>",
            left - 10,
            escape(name)
        );
    }
    let data = base64::engine::general_purpose::STANDARD.encode(png);
    let _ = writeln!(
        s,
        "<image x=\"{left}\" y=\"{top}\" width=\"{width}\" height=\"{height}\" \
         style=\"image-rendering:pixelated\" href=\"data:image/png;base64,{data}\"/>"
    );
    // The colour bar: value over the view's peak, colour at its square root.
    let (bx, by, bw, bh) = (left, top + height + 14, 240usize, 12usize);
    let _ = writeln!(s, "<defs><linearGradient id=\"ramp\">");
    for i in 0..=8 {
        let t = i as f32 / 8.0;
        let _ = writeln!(
            s,
            "<stop offset=\"{:.3}\" stop-color=\"{}\"/>",
            t,
            ramp_hex(t)
        );
    }
    let _ = writeln!(s, "</linearGradient></defs>");
    let _ = writeln!(
        s,
        "<rect x=\"{bx}\" y=\"{by}\" width=\"{bw}\" height=\"{bh}\" fill=\"url(#ramp)\" stroke=\"#333\"/>"
    );
    for (z, label) in [(0.0f32, "0"), (0.25, "0.25"), (1.0, "1")] {
        let x = bx as f32 + z.sqrt() * bw as f32;
        let _ = writeln!(
            s,
            "<text x=\"{x:.1}\" y=\"{}\" text-anchor=\"middle\" font-size=\"12\">{label}</text>",
            by + bh + 14
        );
    }
    let _ = writeln!(
        s,
        "<text x=\"{}\" y=\"{}\" font-size=\"12\">map value / the view's peak over all rows</text>",
        bx + bw + 12,
        by + bh - 1
    );
    let (lx, ly) = (bx + bw + 12, by + bh + 22);
    let _ = writeln!(
        s,
        "<rect x=\"{lx}\" y=\"{}\" width=\"12\" height=\"12\" fill=\"none\" stroke=\"#ff1a99\" stroke-width=\"2\"/>\
         <text x=\"{}\" y=\"{ly}\" font-size=\"12\">ground-truth relevant patch</text>",
        ly - 11,
        lx + 18
    );
    s.push_str("</svg>\n");
    s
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
    actgaze_core::run::write_png(path, rgb, width, height)?;
    Ok(())
}

/// Writes one frame's heatmap sheet into `dir`: `<name>.png`, the overlay of `rows` on `image`
/// (enlarged to at least [`MIN_VIEW_PIXELS`] per view), and `<name>.svg`, the same sheet with
/// `labels` per row, `cameras` per column, `title` and the colour bar.
///
/// # Errors
/// [`EvalError::Run`] naming the directory on an encoding failure; write errors.
#[allow(clippy::too_many_arguments)]
pub fn write_sheet(
    dir: &Path,
    name: &str,
    image: &MultiViewImage,
    mask: &[bool],
    rows: &[(&str, &[f32])],
    labels: &[&str],
    cameras: &[&str],
    title: &str,
) -> Result<()> {
    let (rgb, w, h) = overlay(image, rows, mask);
    let factor = MIN_VIEW_PIXELS.div_ceil(image.side());
    let (rgb, w, h) = enlarge(&rgb, w, h, factor);
    write_png(&dir.join(format!("{name}.png")), &rgb, w, h)?;
    let png = actgaze_core::run::encode_png(&rgb, w, h).map_err(|reason| EvalError::Run {
        path: dir.to_path_buf(),
        reason,
    })?;
    let svg = labelled_sheet_svg(
        &png,
        w,
        h,
        image.side() * factor,
        GAP * factor,
        labels,
        cameras,
        title,
    );
    actgaze_core::run::atomic_write(&dir.join(format!("{name}.svg")), svg.as_bytes())?;
    Ok(())
}

/// `text` with the five XML special characters escaped.
fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            _ => out.push(c),
        }
    }
    out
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

    #[test]
    fn the_labelled_sheet_names_every_row_and_camera_and_embeds_the_png() {
        use base64::Engine as _;
        let image = MultiViewImage::zeros(3, 16).expect("valid");
        let map = vec![1.0 / 768.0; 768];
        let (rgb, w, h) = overlay(&image, &[("a", &map), ("b", &map)], &vec![false; 768]);
        let png = actgaze_core::run::encode_png(&rgb, w, h).expect("encodes");
        let svg = labelled_sheet_svg(
            &png,
            w,
            h,
            16,
            GAP,
            &["base attention", "gaze <head>"],
            &["head", "wrist_left", "wrist_right"],
            "straw & co",
        );
        for text in [
            ">base attention<",
            ">gaze &lt;head&gt;<",
            ">head<",
            ">wrist_left<",
            ">wrist_right<",
            ">straw &amp; co<",
            "linearGradient",
        ] {
            assert!(svg.contains(text), "{text}");
        }
        let data = svg
            .split("base64,")
            .nth(1)
            .and_then(|t| t.split('"').next())
            .expect("an embedded image");
        let back = base64::engine::general_purpose::STANDARD
            .decode(data)
            .expect("base64");
        assert_eq!(back, png);
    }
}
