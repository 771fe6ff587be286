//! Loss curves of a run as SVG: one `loss-<stage>.svg` per stage of `metrics.jsonl`.
//!
//! The upper panel holds the training `loss` (thin), its centred moving average (thick) and
//! `val_loss` (markers joined by a line); a lower panel, where the stage logs them, holds the
//! other loss terms (`align_loss`, `candidate_term`, `camera_term`, `clean_action_loss`,
//! `gaze_loss`, any `*_loss` / `*_term`), never `lr`, `grad_norm` or `grad_cosine`. Each panel
//! picks a log10 y axis when all its values are positive and span more than a factor 10, else a
//! linear one. The SVG text is written by hand with fixed precision, so the same metrics give the
//! same bytes.
//!
//! [`contact_svg`] draws `report-contact.svg` (the report's closest lateral errors at contact
//! against the capture range) with the same axes, ticks and escaping.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use actgaze_core::CoreError;
use actgaze_core::run::MetricLine;

use crate::error::Result;

mod contact;
pub use contact::{ContactRow, contact_svg};

/// One line of `metrics.jsonl`: the step and its finite numeric values (`loss`, `val_loss`,
/// `lr`, ...), without `stage` and `step`.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricRow {
    /// The optimizer step the values belong to.
    pub step: usize,
    /// Metric name to value; only finite numbers (JSON `null`, strings and booleans are left out).
    pub values: BTreeMap<String, f64>,
}

/// Reads a `metrics.jsonl` and groups its rows by stage, each stage in ascending step order.
/// Blank lines are skipped; when a stage logs a step twice, the later line wins.
///
/// # Errors
/// [`CoreError::Io`] when the file cannot be read; [`CoreError::Json`] naming the file and the
/// 1-based line number when a line is not a [`MetricLine`] (a JSON object with a string
/// `stage`, a non-negative integer `step` and numeric or `null` values).
pub fn read_metrics(path: &Path) -> Result<BTreeMap<String, Vec<MetricRow>>> {
    let text = actgaze_core::io::read_to_string(path).map_err(CoreError::from)?;
    parse_metrics(&text, path)
}

fn parse_metrics(text: &str, path: &Path) -> Result<BTreeMap<String, Vec<MetricRow>>> {
    let mut stages: BTreeMap<String, BTreeMap<usize, MetricRow>> = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let bad = |message: String| CoreError::Json {
            path: path.to_path_buf(),
            message: format!("line {}: {message}", i + 1),
        };
        let m = MetricLine::parse(line).map_err(|e| bad(e.to_string()))?;
        let values = m
            .values()
            .into_iter()
            .map(|(k, v)| (k.to_owned(), v))
            .collect();
        let step = m.step;
        stages
            .entry(m.stage)
            .or_default()
            .insert(step, MetricRow { step, values });
    }
    Ok(stages
        .into_iter()
        .map(|(stage, rows)| (stage, rows.into_values().collect()))
        .collect())
}

/// Writes `loss-<stage>.svg` for every stage of `run_dir/metrics.jsonl` into `run_dir`, see
/// [`write_loss_curves_into`].
///
/// # Errors
/// As [`write_loss_curves_into`].
pub fn write_loss_curves(run_dir: &Path) -> Result<Vec<PathBuf>> {
    write_loss_curves_into(run_dir, run_dir)
}

/// Writes `loss-<stage>.svg` for every stage of `run_dir/metrics.jsonl` into `out_dir`
/// (atomically, creating it), in stage-name order, and returns the paths. Characters of a stage
/// name other than ASCII letters, digits, `-`, `_` and `.` become `_` in the file name. A run
/// without `metrics.jsonl` gives no files and no error.
///
/// # Errors
/// As [`read_metrics`]; [`CoreError::Io`] when a file cannot be written.
pub fn write_loss_curves_into(run_dir: &Path, out_dir: &Path) -> Result<Vec<PathBuf>> {
    let metrics = run_dir.join("metrics.jsonl");
    let text = match actgaze_core::io::read_to_string(&metrics) {
        Ok(text) => text,
        Err(e) if e.is_not_found() => return Ok(Vec::new()),
        Err(e) => return Err(CoreError::from(e).into()),
    };
    let mut written = Vec::new();
    for (stage, rows) in parse_metrics(&text, &metrics)? {
        let path = out_dir.join(format!("loss-{}.svg", file_stem(&stage)));
        actgaze_core::run::atomic_write(&path, loss_curve_svg(&stage, &rows).as_bytes())?;
        written.push(path);
    }
    Ok(written)
}

fn file_stem(stage: &str) -> String {
    stage
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') {
                c
            } else {
                '_'
            }
        })
        .collect()
}

// Layout in SVG user units.
const WIDTH: f64 = 890.0;
const LEFT: f64 = 78.0;
const PLOT_W: f64 = 590.0;
const LEGEND_X: f64 = LEFT + PLOT_W + 18.0;
const TITLE_H: f64 = 46.0;
const MAIN_H: f64 = 300.0;
const TERMS_H: f64 = 200.0;
const PANEL_GAP: f64 = 58.0;
const BOTTOM: f64 = 52.0;
const LEGEND_CHARS: usize = 24;

const LOSS_RAW: &str = "#9ecae1";
const LOSS_AVG: &str = "#1f5fa8";
const VAL: &str = "#d62728";
const TERM_COLOURS: [&str; 8] = [
    "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f",
];

/// Whether `key` goes to the lower panel: a loss-like term other than `loss` and `val_loss`.
fn is_term(key: &str) -> bool {
    key != "val_loss" && (key.ends_with("_loss") || key.ends_with("_term"))
}

/// How a series is drawn.
#[derive(Clone, Copy)]
enum Style {
    /// A line of the given width.
    Line(f64),
    /// Markers joined by a line.
    Markers,
}

struct Series {
    label: String,
    colour: &'static str,
    style: Style,
    points: Vec<(f64, f64)>,
}

/// Renders the loss curves of one stage as a standalone SVG document: title
/// `"<stage>: loss curves"`, x axis `step`, a panel with `loss`, its moving average (centred
/// window of `max(1, n / 20)` points) and `val_loss`, and — when the rows hold any — a second
/// panel with the other loss terms. Non-finite values are skipped; rows need not be sorted.
///
/// ```
/// use std::collections::BTreeMap;
/// use actgaze_eval::plot::{loss_curve_svg, MetricRow};
/// let rows: Vec<MetricRow> = (1..=50)
///     .map(|step| MetricRow {
///         step,
///         values: BTreeMap::from([("loss".to_string(), 1.0 / step as f64)]),
///     })
///     .collect();
/// let svg = loss_curve_svg("stage1", &rows);
/// assert!(svg.starts_with("<svg") && svg.contains("stage1: loss curves"));
/// ```
pub fn loss_curve_svg(stage: &str, rows: &[MetricRow]) -> String {
    let mut rows: Vec<&MetricRow> = rows.iter().collect();
    rows.sort_by_key(|r| r.step);
    let series_of = |key: &str| -> Vec<(f64, f64)> {
        rows.iter()
            .filter_map(|r| {
                let v = *r.values.get(key)?;
                v.is_finite().then_some((r.step as f64, v))
            })
            .collect()
    };

    let loss = series_of("loss");
    let window = (loss.len() / 20).max(1);
    let mut main = Vec::new();
    if !loss.is_empty() {
        let avg = moving_average(&loss, window);
        main.push(Series {
            label: "loss".into(),
            colour: LOSS_RAW,
            style: Style::Line(1.0),
            points: loss,
        });
        main.push(Series {
            label: format!("loss, moving avg ({window})"),
            colour: LOSS_AVG,
            style: Style::Line(2.4),
            points: avg,
        });
    }
    let val = series_of("val_loss");
    if !val.is_empty() {
        main.push(Series {
            label: "val_loss".into(),
            colour: VAL,
            style: Style::Markers,
            points: val,
        });
    }

    let keys: std::collections::BTreeSet<&str> = rows
        .iter()
        .flat_map(|r| r.values.keys().map(String::as_str))
        .filter(|k| is_term(k))
        .collect();
    let terms: Vec<Series> = keys
        .into_iter()
        .map(|k| (k, series_of(k)))
        .filter(|(_, p)| !p.is_empty())
        .zip(TERM_COLOURS.iter().cycle())
        .map(|((k, points), colour)| Series {
            label: k.to_owned(),
            colour,
            style: Style::Line(1.3),
            points,
        })
        .collect();

    let steps = rows.iter().map(|r| r.step as f64);
    let x_axis = match (steps.clone().reduce(f64::min), steps.reduce(f64::max)) {
        (Some(lo), Some(hi)) => Axis::linear(lo, hi, 1.0),
        _ => Axis::linear(0.0, 1.0, 1.0),
    };

    let mut height = TITLE_H + MAIN_H + BOTTOM;
    if !terms.is_empty() {
        height += PANEL_GAP + TERMS_H;
    }
    let mut svg = String::new();
    open_svg(&mut svg, height);
    let _ = writeln!(
        svg,
        "<text x=\"{LEFT:.1}\" y=\"28.0\" font-size=\"16\" font-weight=\"bold\">{}: loss curves</text>",
        escape(stage)
    );
    panel(&mut svg, TITLE_H, MAIN_H, &x_axis, &main, "loss");
    let mut bottom = TITLE_H + MAIN_H;
    if !terms.is_empty() {
        let top = bottom + PANEL_GAP;
        panel(&mut svg, top, TERMS_H, &x_axis, &terms, "loss terms");
        bottom = top + TERMS_H;
    }
    let _ = writeln!(
        svg,
        "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"12\">step</text>",
        LEFT + PLOT_W / 2.0,
        bottom + 38.0
    );
    svg.push_str("</svg>\n");
    svg
}

/// Centred moving average over `window` points (fewer at the ends).
fn moving_average(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let mut prefix = Vec::with_capacity(points.len() + 1);
    prefix.push(0.0);
    for (_, v) in points {
        prefix.push(prefix[prefix.len() - 1] + v);
    }
    let back = (window - 1) / 2;
    let ahead = window - 1 - back;
    (0..points.len())
        .map(|i| {
            let lo = i.saturating_sub(back);
            let hi = (i + ahead).min(points.len() - 1);
            (
                points[i].0,
                (prefix[hi + 1] - prefix[lo]) / (hi + 1 - lo) as f64,
            )
        })
        .collect()
}

/// One axis: the data range mapped onto [0, 1], with its ticks.
struct Axis {
    log: bool,
    /// Range in axis units (log10 of the value on a log axis).
    lo: f64,
    hi: f64,
    /// Tick positions in axis units and their labels.
    ticks: Vec<(f64, String)>,
}

impl Axis {
    /// A linear axis over `[lo, hi]` widened to whole multiples of a 1-2-5 tick step of at least
    /// `min_step`.
    fn linear(lo: f64, hi: f64, min_step: f64) -> Axis {
        let (lo, hi) = if hi > lo {
            (lo, hi)
        } else {
            let pad = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
            (lo - pad, hi + pad)
        };
        let step = nice_step((hi - lo) / 5.0).max(min_step);
        let (k0, k1) = ((lo / step).floor() as i64, (hi / step).ceil() as i64);
        let decimals = (-step.log10().floor()).clamp(0.0, 12.0) as usize;
        let largest = k0.abs().max(k1.abs()) as f64 * step;
        // Very large or very small values get a mantissa precise enough to tell ticks apart.
        let exponent = !(1e-3..1e6).contains(&largest);
        let precision = (largest.log10().floor() - step.log10().floor()).clamp(0.0, 6.0) as usize;
        let ticks = (k0..=k1)
            .map(|k| {
                let v = k as f64 * step;
                let label = if exponent && k != 0 {
                    format!("{v:.precision$e}")
                } else if exponent {
                    "0".to_owned()
                } else {
                    format!("{v:.decimals$}")
                };
                (v, label)
            })
            .collect();
        Axis {
            log: false,
            lo: k0 as f64 * step,
            hi: k1 as f64 * step,
            ticks,
        }
    }

    /// A log10 axis over positive `[lo, hi]` with a little padding; decades are labelled, and
    /// also 2x and 5x when fewer than three decades are in range.
    fn log(lo: f64, hi: f64) -> Axis {
        let (a, b) = (lo.log10(), hi.log10());
        let pad = 0.04 * (b - a);
        let (a, b) = (a - pad, b + pad);
        let decades = (a.floor() as i32)..=(b.ceil() as i32);
        let inside = decades
            .clone()
            .filter(|&e| f64::from(e) >= a && f64::from(e) <= b)
            .count();
        let mantissas: &[f64] = if inside < 3 { &[1.0, 2.0, 5.0] } else { &[1.0] };
        let every = inside.div_ceil(8).max(1) as i32;
        let ticks = decades
            .filter(|e| e.rem_euclid(every) == 0)
            .flat_map(|e| mantissas.iter().map(move |&m| (m, e)))
            .map(|(m, e)| (m.log10() + f64::from(e), log_label(m, e)))
            .filter(|(t, _)| *t >= a && *t <= b)
            .collect();
        Axis {
            log: true,
            lo: a,
            hi: b,
            ticks,
        }
    }

    /// The axis for `values` (finite): log10 when all are positive and span more than a factor
    /// 10, else linear.
    fn for_values(values: impl Iterator<Item = f64> + Clone) -> Axis {
        let lo = values.clone().fold(f64::INFINITY, f64::min);
        let hi = values.fold(f64::NEG_INFINITY, f64::max);
        if !lo.is_finite() {
            Axis::linear(0.0, 1.0, 0.0)
        } else if lo > 0.0 && hi / lo > 10.0 {
            Axis::log(lo, hi)
        } else {
            Axis::linear(lo, hi, 0.0)
        }
    }

    /// Position of `value` on [0, 1].
    fn frac(&self, value: f64) -> f64 {
        let t = if self.log { value.log10() } else { value };
        (t - self.lo) / (self.hi - self.lo)
    }

    /// Position of a tick (already in axis units) on [0, 1].
    fn tick_frac(&self, t: f64) -> f64 {
        (t - self.lo) / (self.hi - self.lo)
    }
}

/// The 1-2-5 multiple of a power of ten at or above `raw`.
fn nice_step(raw: f64) -> f64 {
    if raw <= 0.0 || !raw.is_finite() {
        return 1.0;
    }
    let exp = raw.log10().floor() as i32;
    let base = 10f64.powi(exp);
    let f = raw / base;
    let m = if f <= 1.0 + 1e-9 {
        1.0
    } else if f <= 2.0 + 1e-9 {
        2.0
    } else if f <= 5.0 + 1e-9 {
        5.0
    } else {
        10.0
    };
    m * base
}

fn log_label(mantissa: f64, exp: i32) -> String {
    if (-4..=5).contains(&exp) {
        let v = mantissa * 10f64.powi(exp);
        let decimals = (-exp).max(0) as usize;
        format!("{v:.decimals$}")
    } else {
        format!("{mantissa:.0}e{exp}")
    }
}

/// Light grid lines at the ticks of `x` (vertical) and of `y` (horizontal, when given) over a
/// panel `h` high at `top`.
/// Opens an SVG document `WIDTH` wide and `height` high on a white background.
fn open_svg(svg: &mut String, height: f64) {
    let _ = writeln!(
        svg,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{WIDTH:.0}\" height=\"{height:.0}\" \
         viewBox=\"0 0 {WIDTH:.0} {height:.0}\" font-family=\"DejaVu Sans, Arial, sans-serif\" \
         font-size=\"11\">"
    );
    let _ = writeln!(
        svg,
        "<rect x=\"0\" y=\"0\" width=\"{WIDTH:.0}\" height=\"{height:.0}\" fill=\"white\"/>"
    );
}

fn grid(svg: &mut String, top: f64, h: f64, x: &Axis, y: Option<&Axis>) {
    let bottom = top + h;
    let right = LEFT + PLOT_W;
    let _ = writeln!(svg, "<g stroke=\"#e4e4e4\" stroke-width=\"1\">");
    for (t, _) in &x.ticks {
        let xx = LEFT + x.tick_frac(*t) * PLOT_W;
        let _ = writeln!(
            svg,
            "<line x1=\"{xx:.1}\" y1=\"{top:.1}\" x2=\"{xx:.1}\" y2=\"{bottom:.1}\"/>"
        );
    }
    if let Some(y) = y {
        for (t, _) in &y.ticks {
            let yy = bottom - y.tick_frac(*t) * h;
            let _ = writeln!(
                svg,
                "<line x1=\"{LEFT:.1}\" y1=\"{yy:.1}\" x2=\"{right:.1}\" y2=\"{yy:.1}\"/>"
            );
        }
    }
    svg.push_str("</g>\n");
}

/// The frame of a panel `h` high at `top`.
fn frame(svg: &mut String, top: f64, h: f64) {
    let _ = writeln!(
        svg,
        "<rect x=\"{LEFT:.1}\" y=\"{top:.1}\" width=\"{PLOT_W:.1}\" height=\"{h:.1}\" \
         fill=\"none\" stroke=\"#444\" stroke-width=\"1\"/>"
    );
}

/// The tick labels of `x` below a panel whose bottom edge is at `bottom`.
fn x_tick_labels(svg: &mut String, bottom: f64, x: &Axis) {
    let _ = writeln!(svg, "<g fill=\"#333\" text-anchor=\"middle\">");
    for (t, label) in &x.ticks {
        let xx = LEFT + x.tick_frac(*t) * PLOT_W;
        let _ = writeln!(
            svg,
            "<text x=\"{xx:.1}\" y=\"{:.1}\">{label}</text>",
            bottom + 16.0
        );
    }
    svg.push_str("</g>\n");
}

/// Draws one panel: frame, grid, tick labels, the series and their legend.
fn panel(svg: &mut String, top: f64, h: f64, x: &Axis, series: &[Series], y_label: &str) {
    let bottom = top + h;
    let y = Axis::for_values(series.iter().flat_map(|s| s.points.iter().map(|p| p.1)));
    let px = |step: f64| LEFT + x.frac(step) * PLOT_W;
    let py = |v: f64| bottom - y.frac(v) * h;

    grid(svg, top, h, x, (!series.is_empty()).then_some(&y));
    frame(svg, top, h);
    x_tick_labels(svg, bottom, x);
    let scale = if y.log { " (log scale)" } else { "" };
    let _ = writeln!(
        svg,
        "<text x=\"18.0\" y=\"{cy:.1}\" text-anchor=\"middle\" font-size=\"12\" \
         transform=\"rotate(-90 18.0 {cy:.1})\">{}{scale}</text>",
        escape(y_label),
        cy = top + h / 2.0
    );

    if series.is_empty() {
        let _ = writeln!(
            svg,
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" fill=\"#888\">no finite values</text>",
            LEFT + PLOT_W / 2.0,
            top + h / 2.0
        );
        return;
    }

    let _ = writeln!(svg, "<g fill=\"#333\" text-anchor=\"end\">");
    for (t, label) in &y.ticks {
        let yy = bottom - y.tick_frac(*t) * h;
        let _ = writeln!(
            svg,
            "<text x=\"{:.1}\" y=\"{:.1}\">{label}</text>",
            LEFT - 6.0,
            yy + 4.0
        );
    }
    svg.push_str("</g>\n");

    for s in series {
        let pixels: Vec<(f64, f64)> = s.points.iter().map(|&(a, b)| (px(a), py(b))).collect();
        let width = match s.style {
            Style::Line(w) => w,
            Style::Markers => 1.4,
        };
        let _ = write!(
            svg,
            "<polyline fill=\"none\" stroke=\"{}\" stroke-width=\"{width:.1}\" \
             stroke-linejoin=\"round\" points=\"",
            s.colour
        );
        for (i, (a, b)) in thin_out(&pixels).into_iter().enumerate() {
            if i > 0 {
                svg.push(' ');
            }
            let _ = write!(svg, "{a:.1},{b:.1}");
        }
        svg.push_str("\"/>\n");
        if let Style::Markers = s.style {
            let _ = writeln!(svg, "<g fill=\"{}\">", s.colour);
            for (a, b) in &pixels {
                let _ = writeln!(svg, "<circle cx=\"{a:.1}\" cy=\"{b:.1}\" r=\"2.8\"/>");
            }
            svg.push_str("</g>\n");
        }
    }

    let spacing = ((h - 12.0) / series.len() as f64).min(18.0);
    for (i, s) in series.iter().enumerate() {
        let ly = top + 12.0 + spacing * i as f64;
        let (x0, x1) = (LEGEND_X, LEGEND_X + 24.0);
        let width = match s.style {
            Style::Line(w) => w,
            Style::Markers => 1.4,
        };
        let _ = writeln!(
            svg,
            "<line x1=\"{x0:.1}\" y1=\"{ly:.1}\" x2=\"{x1:.1}\" y2=\"{ly:.1}\" stroke=\"{}\" \
             stroke-width=\"{width:.1}\"/>",
            s.colour
        );
        if let Style::Markers = s.style {
            let _ = writeln!(
                svg,
                "<circle cx=\"{:.1}\" cy=\"{ly:.1}\" r=\"2.8\" fill=\"{}\"/>",
                x0 + 12.0,
                s.colour
            );
        }
        let _ = writeln!(
            svg,
            "<text x=\"{:.1}\" y=\"{:.1}\" fill=\"#222\">{}</text>",
            x1 + 6.0,
            ly + 4.0,
            escape(&shorten(&s.label))
        );
    }
}

/// Keeps at most four points per pixel column (first, lowest, highest, last) so that a long run
/// draws the same envelope with a bounded number of points.
fn thin_out(pixels: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(pixels.len().min(4 * PLOT_W as usize + 8));
    let mut start = 0;
    while start < pixels.len() {
        let column = pixels[start].0.floor();
        let mut end = start + 1;
        while end < pixels.len() && pixels[end].0.floor() == column {
            end += 1;
        }
        let group = &pixels[start..end];
        if group.len() <= 4 {
            out.extend_from_slice(group);
        } else {
            let by_y = |a: &&(f64, f64), b: &&(f64, f64)| a.1.total_cmp(&b.1);
            let lo = group.iter().enumerate().min_by(|a, b| by_y(&a.1, &b.1));
            let hi = group.iter().enumerate().max_by(|a, b| by_y(&a.1, &b.1));
            let mut keep = vec![0, group.len() - 1];
            keep.extend(lo.map(|(i, _)| i));
            keep.extend(hi.map(|(i, _)| i));
            keep.sort_unstable();
            keep.dedup();
            out.extend(keep.into_iter().map(|i| group[i]));
        }
        start = end;
    }
    out
}

fn shorten(label: &str) -> String {
    shorten_to(label, LEGEND_CHARS)
}

/// `label` cut to `chars` characters (at least 1), the last one an ellipsis.
fn shorten_to(label: &str, chars: usize) -> String {
    if label.chars().count() <= chars {
        label.to_owned()
    } else {
        let mut s: String = label.chars().take(chars.saturating_sub(1)).collect();
        s.push('…');
        s
    }
}

/// `text` with the five XML special characters escaped.
pub(crate) fn escape(text: &str) -> String {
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

    /// A fresh directory under the system temp dir, removed on drop.
    struct TempDir(PathBuf);

    impl TempDir {
        fn new(name: &str) -> TempDir {
            let dir = std::env::temp_dir().join(format!(
                "actgaze-plot-{name}-{}-{:?}",
                std::process::id(),
                std::thread::current().id()
            ));
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).expect("create temp dir");
            TempDir(dir)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn row(step: usize, values: &[(&str, f64)]) -> MetricRow {
        MetricRow {
            step,
            values: values.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect(),
        }
    }

    /// `n` rows of `loss` going geometrically from `first` to `last`.
    fn curve(first: f64, last: f64, n: usize) -> Vec<MetricRow> {
        (0..n)
            .map(|i| {
                let f = i as f64 / (n - 1) as f64;
                row(i + 1, &[("loss", first * (last / first).powf(f))])
            })
            .collect()
    }

    const METRICS: &str = r#"{"stage":"stage1","step":2,"loss":0.8,"lr":0.001,"grad_norm":1.5}
{"stage":"stage1","step":1,"loss":1.0,"lr":0.001,"grad_norm":2.0}
{"stage":"gaze","step":1,"loss":2.0,"candidate_term":1.5,"camera_term":0.5,"clean_action_loss":0.3,"lr":0.001,"grad_norm":1.0}

{"stage":"stage1","step":3,"loss":null,"val_loss":0.7,"lr":0.001,"grad_norm":1.0}
{"stage":"gaze","step":2,"loss":1.8,"candidate_term":1.4,"camera_term":0.4,"clean_action_loss":0.3,"lr":0.001,"grad_norm":1.0,"val_loss":1.9}
{"stage":"stage1","step":2,"loss":0.75,"lr":0.001,"grad_norm":1.4}
"#;

    #[test]
    fn rows_are_grouped_by_stage_in_step_order_and_the_last_duplicate_wins() {
        let dir = TempDir::new("group");
        let path = dir.0.join("metrics.jsonl");
        std::fs::write(&path, METRICS).expect("write metrics");
        let stages = read_metrics(&path).expect("parse");
        assert_eq!(
            stages.keys().collect::<Vec<_>>(),
            vec!["gaze", "stage1"],
            "stages"
        );
        let steps: Vec<usize> = stages["stage1"].iter().map(|r| r.step).collect();
        assert_eq!(steps, vec![1, 2, 3]);
        assert_eq!(stages["stage1"][1].values["loss"], 0.75);
        assert!(
            !stages["stage1"][2].values.contains_key("loss"),
            "null is left out"
        );
        assert_eq!(stages["stage1"][2].values["val_loss"], 0.7);
        assert_eq!(stages["gaze"].len(), 2);
        assert_eq!(stages["gaze"][0].values["candidate_term"], 1.5);
    }

    #[test]
    fn a_malformed_line_is_an_error_naming_the_file_and_line() {
        let dir = TempDir::new("malformed");
        let path = dir.0.join("metrics.jsonl");
        for bad in [
            "{\"stage\":\"stage1\",\"step\":",
            "[1, 2]",
            "{\"step\":3,\"loss\":1.0}",
            "{\"stage\":\"stage1\",\"step\":-1}",
        ] {
            let text = format!("{{\"stage\":\"stage1\",\"step\":1,\"loss\":1.0}}\n\n{bad}\n");
            std::fs::write(&path, text).expect("write metrics");
            let err = read_metrics(&path).expect_err(bad).to_string();
            assert!(err.contains("line 3"), "{bad}: {err}");
            assert!(err.contains("metrics.jsonl"), "{bad}: {err}");
        }
    }

    #[test]
    fn the_svg_has_a_title_and_one_polyline_per_series() {
        let rows = read_metrics_text(METRICS);
        let svg = loss_curve_svg("stage1", &rows["stage1"]);
        assert!(svg.starts_with("<svg"), "{svg}");
        assert!(svg.trim_end().ends_with("</svg>"), "{svg}");
        assert!(svg.contains("stage1: loss curves"));
        // loss, its moving average, val_loss; no lower panel without loss terms.
        assert_eq!(svg.matches("<polyline").count(), 3, "{svg}");
        assert_eq!(
            svg.matches("<circle").count(),
            2,
            "one marker and its legend"
        );
        assert!(!svg.contains("loss terms"));
        assert!(!svg.contains("grad_norm") && !svg.contains(">lr<"));

        let svg = loss_curve_svg("gaze", &rows["gaze"]);
        // loss, average, val_loss, then candidate_term, camera_term, clean_action_loss.
        assert_eq!(svg.matches("<polyline").count(), 6, "{svg}");
        for term in [
            "candidate_term",
            "camera_term",
            "clean_action_loss",
            "loss terms",
        ] {
            assert!(svg.contains(term), "{term}");
        }
    }

    #[test]
    fn the_stage_name_is_escaped_in_the_title() {
        let svg = loss_curve_svg("a<b&c", &curve(1.0, 0.5, 5));
        assert!(svg.contains("a&lt;b&amp;c: loss curves"), "{svg}");
        assert_eq!(file_stem("stage3/r2 x"), "stage3_r2_x");
    }

    #[test]
    fn log_scale_for_a_thousandfold_drop_and_linear_for_a_small_one() {
        let svg = loss_curve_svg("stage1", &curve(1.0, 0.001, 100));
        assert!(svg.contains("loss (log scale)"), "{svg}");
        for label in [">1<", ">0.1<", ">0.01<", ">0.001<"] {
            assert!(svg.contains(label), "{label}");
        }
        let svg = loss_curve_svg("stage1", &curve(0.5, 0.4, 100));
        assert!(!svg.contains("log scale"), "{svg}");
        assert!(svg.contains(">0.40<") && svg.contains(">0.50<"), "{svg}");
        // Positive but not more than a factor 10: still linear.
        let tenfold = [row(1, &[("loss", 1.0)]), row(2, &[("loss", 0.1)])];
        assert!(!loss_curve_svg("s", &tenfold).contains("log scale"));
        // A value at or below zero rules out the log axis.
        let mut rows = curve(1.0, 0.001, 10);
        rows.push(row(11, &[("loss", 0.0)]));
        assert!(!loss_curve_svg("s", &rows).contains("log scale"));
    }

    #[test]
    fn non_finite_values_are_skipped() {
        let mut rows = curve(1.0, 0.5, 10);
        rows.push(row(11, &[("loss", f64::NAN)]));
        rows.push(row(
            12,
            &[("loss", f64::INFINITY), ("align_loss", f64::NAN)],
        ));
        let svg = loss_curve_svg("s", &rows);
        assert!(!svg.contains("NaN") && !svg.contains("inf"), "{svg}");
        assert!(
            !svg.contains("loss terms"),
            "an all-NaN term draws no panel"
        );
        assert_eq!(svg.matches("<polyline").count(), 2);
    }

    #[test]
    fn a_single_row_or_a_stage_without_loss_still_renders_finite_coordinates() {
        let one = loss_curve_svg("s", &[row(5, &[("loss", 0.3), ("val_loss", 0.3)])]);
        assert!(!one.contains("NaN") && !one.contains("inf"), "{one}");
        assert_eq!(one.matches("<polyline").count(), 3);
        let none = loss_curve_svg(
            "s",
            &[row(1, &[("gaze_loss", 0.2)]), row(2, &[("lr", 1.0)])],
        );
        assert!(none.contains("no finite values"), "{none}");
        assert!(
            none.contains("gaze_loss") && !none.contains("NaN"),
            "{none}"
        );
        assert_eq!(none.matches("<polyline").count(), 1);
        let empty = loss_curve_svg("s", &[]);
        assert!(empty.starts_with("<svg") && empty.contains("no finite values"));
    }

    #[test]
    fn the_moving_average_is_centred_and_keeps_the_mean_of_a_constant() {
        let points: Vec<(f64, f64)> = (0..7).map(|i| (i as f64, i as f64)).collect();
        let avg = moving_average(&points, 3);
        let values: Vec<f64> = avg.iter().map(|p| p.1).collect();
        assert_eq!(values, vec![0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 5.5]);
        let flat = moving_average(&[(0.0, 2.0); 9], 4);
        assert!(flat.iter().all(|p| (p.1 - 2.0).abs() < 1e-12));
        assert_eq!(moving_average(&points, 1), points);
    }

    #[test]
    fn long_runs_draw_a_bounded_number_of_points() {
        let rows = curve(1.0, 0.01, 50_000);
        let svg = loss_curve_svg("stage1", &rows);
        assert!(svg.len() < 200_000, "{} bytes", svg.len());
    }

    #[test]
    fn the_same_metrics_give_the_same_bytes_and_files_per_stage() {
        let dir = TempDir::new("write");
        assert!(write_loss_curves(&dir.0).expect("no metrics").is_empty());
        std::fs::write(dir.0.join("metrics.jsonl"), METRICS).expect("write metrics");
        let paths = write_loss_curves(&dir.0).expect("write curves");
        assert_eq!(
            paths,
            vec![dir.0.join("loss-gaze.svg"), dir.0.join("loss-stage1.svg")]
        );
        let first = std::fs::read(&paths[1]).expect("read svg");
        write_loss_curves(&dir.0).expect("write again");
        assert_eq!(std::fs::read(&paths[1]).expect("read svg"), first);
        let rows = read_metrics_text(METRICS);
        assert_eq!(
            loss_curve_svg("stage1", &rows["stage1"]).into_bytes(),
            first,
            "file equals the rendered string"
        );
        let out = dir.0.join("plots");
        let elsewhere = write_loss_curves_into(&dir.0, &out).expect("write into");
        assert_eq!(
            elsewhere,
            vec![out.join("loss-gaze.svg"), out.join("loss-stage1.svg")]
        );
    }

    fn read_metrics_text(text: &str) -> BTreeMap<String, Vec<MetricRow>> {
        parse_metrics(text, Path::new("metrics.jsonl")).expect("parse")
    }
}
