//! PNG heatmap overlays: one row per map (base attention, gaze, refined attention), one column
//! per camera view, each map upsampled from its 16x16 patch grid and blended over the image with
//! plotters' viridis colour map; the ground-truth patches are outlined. The labelled sheet around
//! it (map and camera names, title, colour bar, legend) is drawn with plotters' SVG backend.

use std::path::Path;

use actgaze_core::{GRID, MultiViewImage, PATCHES_PER_VIEW};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::error::{EvalError, Result};

/// The colour of `x` in [0, 1] on plotters' viridis colour map (dark blue to yellow), the
/// overlay's and its colour bar's; `x` is clamped to [0, 1] and NaN reads as 0.
fn viridis(x: f32) -> RGBColor {
    ViridisRGB::get_color(if x.is_nan() { 0.0 } else { x })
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
                    let RGBColor(red, green, blue) = viridis(z.sqrt());
                    let colour = [red, green, blue].map(|byte| f32::from(byte) / 255.0);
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

/// The font of every label: a generic family, resolved by whoever displays the SVG.
const FONT: &str = "sans-serif";
/// plotters' SVG backend writes a font of size `s` as `font-size` `s / 1.24`; labels are given
/// in SVG pixels and scaled by this.
const SVG_FONT_SCALE: f64 = 1.24;
/// Width of the row labels' column, left of the sheet.
const LEFT: usize = 150;
/// Margin right of the sheet.
const RIGHT: usize = 16;
/// Height of the title and column labels above the sheet: one line per camera, or two when a
/// camera is named `view: key`.
const TOP_ONE_LINE: usize = 48;
const TOP_TWO_LINES: usize = 64;
/// Height of the colour bar, its ticks and the legend below the sheet.
const BOTTOM: usize = 64;
/// Size of the colour bar, pixels.
const BAR_W: usize = 240;
const BAR_H: usize = 12;
/// The ground-truth outline (the overlay's `[1.0, 0.1, 0.6]`).
const GT_EDGE: RGBColor = RGBColor(0xff, 0x1a, 0x99);
/// The colour of a camera's dataset key under its view's name.
const KEY_GREY: RGBColor = RGBColor(0x44, 0x44, 0x44);
/// The colour bar's outline.
const BAR_EDGE: RGBColor = RGBColor(0x33, 0x33, 0x33);
/// The colour bar's caption, right of the bar.
const BAR_CAPTION: &str = "map value / the view's peak over all rows";
/// The legend's text, right of its square.
const LEGEND_TEXT: &str = "ground-truth relevant patch";
/// Where the caption and the legend start, right of the bar's left edge.
const BAR_TEXT_X: usize = BAR_W + 12;

/// A generous estimate of the width, in SVG pixels, of `text` at `size` (before
/// [`SVG_FONT_SCALE`]): 0.6 em a character, wider than sans-serif's average, so that a sheet is
/// never narrower than what is written on it.
fn text_width(text: &str, size: f64) -> usize {
    (text.chars().count() as f64 * size * SVG_FONT_SCALE * 0.6).ceil() as usize
}

/// What drawing on plotters' SVG backend returns.
type Drawn = std::result::Result<(), Box<dyn std::error::Error>>;

/// Where the parts of a labelled sheet go, in SVG pixels.
struct Layout {
    /// The overlay image's size.
    width: usize,
    height: usize,
    /// One view's side and the gap between views and rows.
    cell: usize,
    gap: usize,
    /// Top of the overlay image.
    top: usize,
    /// The document's width: the overlay's or, where wider, the title's or the colour bar's
    /// caption and legend.
    document_width: usize,
}

impl Layout {
    /// The layout of an overlay `width` x `height` with views `cell` square and `gap` apart,
    /// under `title`; `two_lines` when a column label takes two lines.
    fn new(
        width: usize,
        height: usize,
        (cell, gap): (usize, usize),
        title: &str,
        two_lines: bool,
    ) -> Layout {
        let top = if two_lines {
            TOP_TWO_LINES
        } else {
            TOP_ONE_LINE
        };
        let under =
            BAR_TEXT_X + text_width(BAR_CAPTION, 12.0).max(18 + text_width(LEGEND_TEXT, 12.0));
        let document_width = width.max(under).max(text_width(title, 15.0));
        Layout {
            width,
            height,
            cell,
            gap,
            top,
            document_width: LEFT + document_width + RIGHT,
        }
    }

    /// The whole document's size.
    fn size(&self) -> (u32, u32) {
        let h = self.top + self.height + BOTTOM;
        (self.document_width as u32, h as u32)
    }

    /// The centre of view (column) or map (row) `i` along its axis, from the image's edge.
    fn centre(&self, i: usize) -> usize {
        i * (self.cell + self.gap) + self.cell / 2
    }

    /// Top-left corner of the colour bar.
    fn bar(&self) -> (usize, usize) {
        (LEFT, self.top + self.height + 14)
    }
}

/// The style of a label of `size` SVG pixels in `face` and `colour`, anchored at its position
/// by `anchor` (horizontal, vertical).
fn text_style(
    size: f64,
    face: FontStyle,
    colour: RGBColor,
    (h, v): (HPos, VPos),
) -> TextStyle<'static> {
    TextStyle {
        font: (FONT, size * SVG_FONT_SCALE).into_font().style(face),
        color: colour.to_backend_color(),
        pos: Pos::new(h, v),
    }
}

/// A point on plotters' backend: x right, y down, in SVG pixels.
type Point = (i32, i32);

/// The backend point of the SVG pixel `(x, y)`.
fn coord((x, y): (usize, usize)) -> Point {
    (x as i32, y as i32)
}

/// `text` in `style` at `(x, y)`.
fn label(
    text: &str,
    at: (usize, usize),
    style: TextStyle<'static>,
) -> Text<'static, Point, String> {
    Text::new(text.to_owned(), coord(at), style)
}

/// The labelled sheet of one frame as SVG, drawn with plotters' SVG backend: the [`overlay`]
/// PNG (`png`, `width` x `height` pixels, each view `cell` pixels square with `gap` pixels
/// between) embedded, the map's name left of each row, the camera's above each column (a
/// camera named `view: key` takes two lines, the key smaller and grey), a title, the colour bar
/// of the colour map (a patch's value over the view's peak, colour at its square root) and the
/// ground-truth outline's legend. Text is SVG text (plotters escapes it), so no font is needed
/// to write it. plotters' SVG backend embeds a bitmap only by re-encoding it (with the `image`
/// crate, under a `data:png` URL) and cannot set `image-rendering`, so the PNG goes in as one
/// `<image>` element written here, as the written `<name>.png` holds it.
///
/// # Errors
/// [`EvalError::Plot`] when plotters fails to draw.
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
) -> Result<String> {
    let two_lines = cameras.iter().any(|c| c.contains(": "));
    let layout = Layout::new(width, height, (cell, gap), title, two_lines);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, layout.size()).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| e.into())
            .and_then(|()| headings(&root, &layout, rows, cameras, title))
            .and_then(|()| colour_bar(&root, &layout))
            .and_then(|()| legend(&root, &layout))
            .and_then(|()| root.present().map_err(|e| e.into()))
            .map_err(|e| EvalError::Plot {
                what: format!("the heatmap sheet {title:?}"),
                message: e.to_string(),
            })?;
    }
    embed_png(&mut svg, png, &layout)?;
    Ok(svg)
}

/// The title, each camera's name above its column and each map's name left of its row.
fn headings(
    root: &DrawingArea<SVGBackend<'_>, Shift>,
    layout: &Layout,
    rows: &[&str],
    cameras: &[&str],
    title: &str,
) -> Drawn {
    let normal = FontStyle::Normal;
    let title_style = text_style(15.0, FontStyle::Bold, BLACK, (HPos::Left, VPos::Bottom));
    root.draw(&label(title, (LEFT, 18), title_style))?;
    let top = layout.top;
    let above = (HPos::Center, VPos::Bottom);
    for (v, name) in cameras.iter().enumerate() {
        let x = LEFT + layout.centre(v);
        let (view, key) = name.split_once(": ").unwrap_or((name, ""));
        let y = if key.is_empty() { top - 8 } else { top - 22 };
        root.draw(&label(view, (x, y), text_style(14.0, normal, BLACK, above)))?;
        if !key.is_empty() {
            let style = text_style(11.0, normal, KEY_GREY, above);
            root.draw(&label(key, (x, top - 8), style))?;
        }
    }
    let left_of = text_style(14.0, normal, BLACK, (HPos::Right, VPos::Center));
    for (r, name) in rows.iter().enumerate() {
        let at = (LEFT - 10, top + layout.centre(r));
        root.draw(&label(name, at, left_of.clone()))?;
    }
    Ok(())
}

/// The colour bar under the sheet: the colour map from `sqrt(z)` = 0 to 1, one rectangle per run of
/// equal colour, outlined, with ticks at z = 0, 0.25 and 1 and a caption.
fn colour_bar(root: &DrawingArea<SVGBackend<'_>, Shift>, layout: &Layout) -> Drawn {
    let (bx, by) = layout.bar();
    let colour = |i: usize| viridis((i as f32 + 0.5) / BAR_W as f32);
    let mut start = 0;
    while start < BAR_W {
        let c = colour(start);
        let end = (start + 1..BAR_W)
            .find(|&i| colour(i) != c)
            .unwrap_or(BAR_W);
        let corners = [(bx + start, by), (bx + end, by + BAR_H)].map(coord);
        root.draw(&Rectangle::new(corners, c.filled()))?;
        start = end;
    }
    let outline = [(bx, by), (bx + BAR_W, by + BAR_H)].map(coord);
    root.draw(&Rectangle::new(outline, BAR_EDGE))?;
    let below = text_style(12.0, FontStyle::Normal, BLACK, (HPos::Center, VPos::Bottom));
    for (z, tick) in [(0.0f32, "0"), (0.25, "0.25"), (1.0, "1")] {
        let x = bx + (z.sqrt() * BAR_W as f32).round() as usize;
        root.draw(&label(tick, (x, by + BAR_H + 14), below.clone()))?;
    }
    let right = text_style(12.0, FontStyle::Normal, BLACK, (HPos::Left, VPos::Bottom));
    let at = (bx + BAR_TEXT_X, by + BAR_H - 1);
    root.draw(&label(BAR_CAPTION, at, right))?;
    Ok(())
}

/// The ground-truth outline's legend: its square (2 pixels wide) and what it marks.
fn legend(root: &DrawingArea<SVGBackend<'_>, Shift>, layout: &Layout) -> Drawn {
    let (bx, by) = layout.bar();
    let (lx, ly) = (bx + BAR_TEXT_X, by + BAR_H + 22);
    let (x0, y0, side) = (lx, ly - 11, 12);
    // Starting mid-edge, so that the path's two ends meet on a straight stretch.
    let square = [
        (x0 + side / 2, y0),
        (x0 + side, y0),
        (x0 + side, y0 + side),
        (x0, y0 + side),
        (x0, y0),
        (x0 + side / 2, y0),
    ];
    let square = PathElement::new(square.map(coord).to_vec(), GT_EDGE.stroke_width(2));
    root.draw(&square)?;
    let style = text_style(12.0, FontStyle::Normal, BLACK, (HPos::Left, VPos::Bottom));
    root.draw(&label(LEGEND_TEXT, (lx + 18, ly), style))?;
    Ok(())
}

/// Puts the overlay `png` into `svg` as one `<image>` at the sheet's place, drawn pixelated,
/// before the document's closing tag.
///
/// # Errors
/// [`EvalError::Plot`] when `svg` has no closing `</svg>`.
fn embed_png(svg: &mut String, png: &[u8], layout: &Layout) -> Result<()> {
    use base64::Engine as _;
    let at = svg.rfind("</svg>").ok_or_else(|| EvalError::Plot {
        what: "the heatmap sheet".to_owned(),
        message: "plotters wrote no closing </svg>".to_owned(),
    })?;
    let data = base64::engine::general_purpose::STANDARD.encode(png);
    let image = format!(
        "<image x=\"{LEFT}\" y=\"{}\" width=\"{}\" height=\"{}\" \
         style=\"image-rendering:pixelated\" href=\"data:image/png;base64,{data}\"/>\n",
        layout.top, layout.width, layout.height
    );
    svg.insert_str(at, &image);
    Ok(())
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
/// [`EvalError::Run`] naming the directory on an encoding failure; [`EvalError::Plot`] when
/// plotters fails to draw the SVG; write errors.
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
    )?;
    actgaze_core::run::atomic_write(&dir.join(format!("{name}.svg")), svg.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plot::tests::texts;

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
    fn the_overlay_blends_the_colour_map_that_the_bar_shows() {
        // On a black frame a pixel is the map's colour times its opacity: 0.8 at the peak,
        // 0.15 at zero.
        let image = MultiViewImage::zeros(1, 16).expect("valid");
        let mut map = vec![0.0; 256];
        map[0] = 1.0;
        let (rgb, w, _) = overlay(&image, &[("a", &map)], &vec![false; 256]);
        let pixel = |x: usize, y: usize| &rgb[(y * w + x) * 3..(y * w + x) * 3 + 3];
        for ((x, y), at, alpha) in [((0, 0), 1.0, 0.8), ((15, 15), 0.0, 0.15)] {
            let RGBColor(red, green, blue) = viridis(at);
            for (got, want) in pixel(x, y).iter().zip([red, green, blue]) {
                let want = f32::from(want) * alpha;
                assert!(
                    (f32::from(*got) - want).abs() <= 0.5,
                    "{got} against {want}"
                );
            }
        }
        assert_eq!(viridis(f32::NAN), viridis(0.0));
        assert_eq!(viridis(2.0), viridis(1.0));
    }

    /// The sheet of two maps over three 16-pixel views, as [`write_sheet`] draws it (each view
    /// enlarged 12 times to 192 pixels), and the PNG it embeds.
    fn sheet(rows: &[&str], cameras: &[&str], title: &str) -> (String, Vec<u8>) {
        let image = MultiViewImage::zeros(3, 16).expect("valid");
        let map = vec![1.0 / 768.0; 768];
        let (rgb, w, h) = overlay(&image, &[("a", &map), ("b", &map)], &vec![false; 768]);
        let (rgb, w, h) = enlarge(&rgb, w, h, 12);
        let png = actgaze_core::run::encode_png(&rgb, w, h).expect("encodes");
        let svg = labelled_sheet_svg(&png, w, h, CELL, GAP * 12, rows, cameras, title);
        (svg.expect("drawn"), png)
    }

    /// A view's side in [`sheet`], and the overlay's size: three views and two rows, 24 apart.
    const CELL: usize = 192;
    const SHEET: (usize, usize) = (3 * CELL + 2 * 24, 2 * CELL + 24);
    /// A view's pitch in [`sheet`].
    const PITCH: f64 = (CELL + 24) as f64;

    const ROWS: [&str; 2] = ["base attention", "gaze <head>"];
    const CAMERAS: [&str; 3] = ["head", "wrist_left", "wrist_right"];

    /// The opening tags of `tag` elements, one per line as the SVG backend writes them.
    fn tags<'a>(svg: &'a str, tag: &str) -> Vec<&'a str> {
        let open = format!("<{tag} ");
        svg.lines().filter(|l| l.starts_with(&open)).collect()
    }

    /// Attribute `name` of the opening tag `tag`.
    fn attr<'a>(tag: &'a str, name: &str) -> Option<&'a str> {
        let key = format!(" {name}=\"");
        let at = tag.find(&key)? + key.len();
        tag[at..].split('"').next()
    }

    /// The opening tag of the `<text>` element that reads `body`.
    fn text_tag<'a>(svg: &'a str, body: &str) -> &'a str {
        let lines: Vec<&str> = svg.lines().collect();
        lines
            .windows(2)
            .find(|w| w[0].starts_with("<text ") && w[1].trim() == body)
            .map(|w| w[0])
            .unwrap_or_else(|| panic!("no text {body:?} in {svg}"))
    }

    /// The `(x, y)` of the `<text>` element that reads `body`.
    fn text_at(svg: &str, body: &str) -> (f64, f64) {
        let tag = text_tag(svg, body);
        let number = |name| {
            attr(tag, name)
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| panic!("{name} of {tag}"))
        };
        (number("x"), number("y"))
    }

    /// One `<svg>` root holding everything, every `<text>` closed, and `&` in text only as an
    /// entity.
    fn assert_well_formed(svg: &str) {
        assert!(svg.starts_with("<svg "), "{svg}");
        assert!(svg.ends_with("</svg>\n"), "{svg}");
        assert_eq!(svg.matches("<svg").count(), 1, "{svg}");
        assert_eq!(svg.matches("</svg>").count(), 1, "{svg}");
        assert_eq!(svg.matches("<text").count(), svg.matches("</text>").count());
        for t in texts(svg) {
            for (i, _) in t.match_indices('&') {
                let entity = &t[i..];
                assert!(
                    ["&amp;", "&lt;", "&gt;", "&quot;", "&apos;"]
                        .iter()
                        .any(|e| entity.starts_with(e)),
                    "bare & in {t:?}"
                );
            }
            assert!(!t.contains('<') && !t.contains('>'), "unescaped in {t:?}");
        }
    }

    #[test]
    fn the_labelled_sheet_names_every_row_and_camera_escaped_and_embeds_the_png() {
        use base64::Engine as _;
        let (svg, png) = sheet(&ROWS, &CAMERAS, "straw & co");
        assert_well_formed(&svg);
        let labels = texts(&svg);
        for text in [
            "base attention",
            "gaze &lt;head&gt;",
            "head",
            "wrist_left",
            "wrist_right",
            "straw &amp; co",
        ] {
            assert!(labels.iter().any(|t| t == text), "{text}: {labels:?}");
        }
        assert_eq!(
            attr(text_tag(&svg, "straw &amp; co"), "font-weight"),
            Some("bold")
        );
        let images = tags(&svg, "image");
        assert_eq!(images.len(), 1, "{svg}");
        let data = attr(images[0], "href")
            .and_then(|h| h.strip_prefix("data:image/png;base64,"))
            .expect("an embedded PNG");
        let back = base64::engine::general_purpose::STANDARD
            .decode(data)
            .expect("base64");
        assert_eq!(back, png);
    }

    #[test]
    fn each_map_is_a_row_and_each_camera_a_column_over_its_view() {
        let (svg, _) = sheet(&ROWS, &CAMERAS, "t");
        let image = tags(&svg, "image")[0];
        let at = |name| attr(image, name).and_then(|v| v.parse::<f64>().ok());
        // The overlay at (LEFT, 48), its size.
        let (x0, y0) = (LEFT as f64, TOP_ONE_LINE as f64);
        assert_eq!([at("x"), at("y")], [Some(x0), Some(y0)]);
        let (w, h) = (SHEET.0 as f64, SHEET.1 as f64);
        assert_eq!([at("width"), at("height")], [Some(w), Some(h)]);
        let half = (CELL / 2) as f64;
        for (r, row) in ["base attention", "gaze &lt;head&gt;"].iter().enumerate() {
            let (x, y) = text_at(&svg, row);
            assert_eq!((x, y), (x0 - 10.0, y0 + half + PITCH * r as f64), "{row}");
            assert_eq!(attr(text_tag(&svg, row), "text-anchor"), Some("end"));
        }
        for (v, camera) in CAMERAS.iter().enumerate() {
            let (x, y) = text_at(&svg, camera);
            assert_eq!((x, y), (x0 + half + PITCH * v as f64, y0 - 8.0), "{camera}");
            assert_eq!(attr(text_tag(&svg, camera), "text-anchor"), Some("middle"));
        }
        let (w, h) = (LEFT + SHEET.0 + RIGHT, TOP_ONE_LINE + SHEET.1 + BOTTOM);
        assert!(
            svg.starts_with(&format!("<svg width=\"{w}\" height=\"{h}\"")),
            "{svg}"
        );
    }

    #[test]
    fn a_one_camera_sheet_is_wide_enough_for_its_caption_legend_and_title() {
        let image = MultiViewImage::zeros(1, 16).expect("valid");
        let map = vec![1.0 / 256.0; 256];
        let (rgb, w, h) = overlay(&image, &[("a", &map)], &[false; 256]);
        let (rgb, w, h) = enlarge(&rgb, w, h, 12);
        let png = actgaze_core::run::encode_png(&rgb, w, h).expect("encodes");
        let title = "a title longer than one 192-pixel view and the row labels beside it";
        let svg = labelled_sheet_svg(&png, w, h, CELL, GAP * 12, &["a"], &["head"], title)
            .expect("drawn");
        assert_well_formed(&svg);
        let width: f64 = svg
            .lines()
            .next()
            .and_then(|l| attr(l, "width"))
            .and_then(|v| v.parse().ok())
            .expect("the document's width");
        // Each text's end at half an em a character, less than any sans-serif font takes.
        for (text, size) in [(BAR_CAPTION, 12.0), (LEGEND_TEXT, 12.0), (title, 15.0)] {
            let (x, _) = text_at(&svg, &text.replace('\'', "&apos;"));
            let end = x + text.chars().count() as f64 * size * 0.5;
            assert!(
                end <= width,
                "{text:?} ends at {end}, the sheet is {width} wide"
            );
        }
    }

    #[test]
    fn a_dataset_camera_is_named_by_its_view_over_its_grey_key() {
        let cameras = ["head: observation.images.head", "wrist_left", "wrist_right"];
        let (svg, _) = sheet(&ROWS, &cameras, "t");
        assert_well_formed(&svg);
        let top = TOP_TWO_LINES as f64;
        assert_eq!(attr(tags(&svg, "image")[0], "y"), Some("64"));
        let x = (LEFT + CELL / 2) as f64;
        assert_eq!(text_at(&svg, "head"), (x, top - 22.0));
        let key = "observation.images.head";
        assert_eq!(text_at(&svg, key), (x, top - 8.0));
        assert_eq!(attr(text_tag(&svg, key), "fill"), Some("#444444"));
        // A camera without a key keeps its one line, next to the sheet.
        assert_eq!(text_at(&svg, "wrist_left").1, top - 8.0);
    }

    #[test]
    fn the_colour_bar_runs_the_colour_map_under_its_ticks_beside_the_legend() {
        let (svg, _) = sheet(&ROWS, &CAMERAS, "t");
        let (bx, by) = (LEFT as f64, (TOP_ONE_LINE + SHEET.1 + 14) as f64);
        let hex = |c: RGBColor| format!("#{:02X}{:02X}{:02X}", c.0, c.1, c.2);
        let bar: Vec<&str> = tags(&svg, "rect")
            .into_iter()
            .filter(|r| attr(r, "y") == Some(by.to_string().as_str()))
            .filter(|r| attr(r, "fill") != Some("none"))
            .collect();
        let number = |r: &str, name| attr(r, name).and_then(|v| v.parse::<f64>().ok());
        // Runs of one colour, left to right, covering the bar from dark to bright.
        assert!(bar.len() > 20, "{svg}");
        let mut x = bx;
        for r in &bar {
            assert_eq!(number(r, "x"), Some(x), "{r}");
            assert_eq!(number(r, "height"), Some(BAR_H as f64), "{r}");
            x += number(r, "width").expect("width");
        }
        assert_eq!(x, bx + BAR_W as f64);
        assert_eq!(
            attr(bar[0], "fill"),
            Some(hex(viridis(0.5 / 240.0)).as_str())
        );
        let last = viridis(239.5 / 240.0);
        assert_eq!(attr(bar[bar.len() - 1], "fill"), Some(hex(last).as_str()));
        let outline = tags(&svg, "rect")
            .into_iter()
            .filter(|r| attr(r, "stroke") == Some("#333333"))
            .collect::<Vec<_>>();
        assert_eq!(outline.len(), 1, "{svg}");
        assert_eq!(number(outline[0], "width"), Some(BAR_W as f64));
        // z = 0, 0.25 and 1 at the square root of z along the bar.
        for (tick, along) in [("0", 0.0), ("0.25", 0.5), ("1", 1.0)] {
            let (x, y) = text_at(&svg, tick);
            assert_eq!((x, y), (bx + along * BAR_W as f64, by + 26.0), "{tick}");
        }
        text_at(&svg, "map value / the view&apos;s peak over all rows");
        let (lx, _) = text_at(&svg, "ground-truth relevant patch");
        assert_eq!(lx, bx + BAR_W as f64 + 30.0);
        let square = tags(&svg, "polyline");
        assert_eq!(square.len(), 1, "{svg}");
        assert_eq!(attr(square[0], "stroke"), Some(hex(GT_EDGE).as_str()));
        assert_eq!(attr(square[0], "stroke-width"), Some("2"));
    }

    #[test]
    fn a_written_sheet_is_the_png_and_the_svg_that_embeds_it() {
        let dir = std::env::temp_dir().join(format!("actgaze-heatmap-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let image = MultiViewImage::zeros(3, 16).expect("valid");
        let map = vec![1.0 / 768.0; 768];
        let rows: [(&str, &[f32]); 2] = [("a", &map), ("b", &map)];
        let mask = vec![false; 768];
        write_sheet(&dir, "f", &image, &mask, &rows, &ROWS, &CAMERAS, "t").expect("written");
        let png = std::fs::read(dir.join("f.png")).expect("the overlay");
        let svg = std::fs::read_to_string(dir.join("f.svg")).expect("the sheet");
        let mut names: Vec<_> = std::fs::read_dir(&dir)
            .expect("the directory")
            .map(|e| e.expect("an entry").file_name())
            .collect();
        names.sort();
        let _ = std::fs::remove_dir_all(&dir);
        assert_eq!(names, ["f.png", "f.svg"], "no temporary left");
        // 16-pixel views are enlarged 12 times to 192.
        assert_eq!((svg, png), sheet(&ROWS, &CAMERAS, "t"));
    }

    #[test]
    fn the_checks_catch_an_unescaped_or_unclosed_sheet() {
        let (svg, _) = sheet(&ROWS, &CAMERAS, "t");
        let unclosed = svg.replacen("</text>", "", 1);
        assert!(std::panic::catch_unwind(|| assert_well_formed(&unclosed)).is_err());
        let bare = svg.replacen("wrist_left", "a & b", 1);
        assert!(std::panic::catch_unwind(|| assert_well_formed(&bare)).is_err());
        let truncated = &svg[..svg.len() / 2];
        assert!(std::panic::catch_unwind(|| assert_well_formed(truncated)).is_err());
    }
}
