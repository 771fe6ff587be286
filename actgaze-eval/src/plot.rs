//! Loss curves of a run as SVG, drawn with `plotters`: one `loss-<stage>.svg` per stage of
//! `metrics.jsonl`.
//!
//! The upper panel holds the training `loss` (thin), its centred moving average (thick) and
//! `val_loss` (markers joined by a line); a lower panel, where the stage logs them, holds the
//! other loss terms (`align_loss`, `candidate_term`, `camera_term`, `clean_action_loss`,
//! `gaze_loss`, any `*_loss` / `*_term`, and Stage II's `candidate_floor` / `camera_floor`),
//! never `lr`, `grad_norm` or `grad_cosine`. Each panel picks a log10 y axis when all its values
//! are positive and span more than a factor 10, else a linear one. Text is SVG text (plotters' SVG backend with no font feature), so no system font
//! is needed to write a plot, and the same metrics give the same bytes.
//!
//! [`contact_svg`] draws `report-contact.svg` (the report's closest lateral errors at contact
//! against the capture range) with the same backend.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use actgaze_core::CoreError;
use actgaze_core::run::MetricLine;
use plotters::coord::Shift;
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::error::{EvalError, Result};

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
        let values = m.values().into_iter().collect();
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
        actgaze_core::run::atomic_write(&path, loss_curve_svg(&stage, &rows)?.as_bytes())?;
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

/// Width of every plot, pixels.
const WIDTH: u32 = 890;
/// Height of the title band.
const TITLE_H: u32 = 40;
/// Height of the loss panel, its axes included.
const MAIN_H: u32 = 360;
/// Height of the loss-terms panel, its axes included.
const TERMS_H: u32 = 260;
/// Legend labels are cut to this many characters.
const LEGEND_CHARS: usize = 30;
/// A series is thinned to its envelope over this many columns of the x range.
const COLUMNS: usize = 600;
/// The font of every label: a generic family, resolved by whoever displays the SVG.
const FONT: &str = "sans-serif";

const LOSS_RAW: RGBColor = RGBColor(0x9e, 0xca, 0xe1);
const LOSS_AVG: RGBColor = RGBColor(0x1f, 0x5f, 0xa8);
const VAL: RGBColor = RGBColor(0xd6, 0x27, 0x28);
const TERM_COLOURS: [RGBColor; 8] = [
    RGBColor(0x2c, 0xa0, 0x2c),
    RGBColor(0x94, 0x67, 0xbd),
    RGBColor(0xff, 0x7f, 0x0e),
    RGBColor(0x8c, 0x56, 0x4b),
    RGBColor(0xe3, 0x77, 0xc2),
    RGBColor(0x17, 0xbe, 0xcf),
    RGBColor(0xbc, 0xbd, 0x22),
    RGBColor(0x7f, 0x7f, 0x7f),
];
/// The colour of notes such as "no finite values".
const NOTE: RGBColor = RGBColor(0x88, 0x88, 0x88);

/// What drawing on plotters' SVG backend returns.
type Drawn = std::result::Result<(), Box<dyn std::error::Error>>;

/// Renders `draw` on a white SVG canvas `WIDTH` x `height` and returns the document.
fn render_svg(
    what: &str,
    height: u32,
    draw: impl FnOnce(&DrawingArea<SVGBackend<'_>, Shift>) -> Drawn,
) -> Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (WIDTH, height)).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| e.into())
            .and_then(|()| draw(&root))
            .and_then(|()| root.present().map_err(|e| e.into()))
            .map_err(|e| EvalError::Plot {
                what: what.to_owned(),
                message: e.to_string(),
            })?;
    }
    svg.push('\n');
    Ok(svg)
}

/// Whether `key` goes to the lower panel: a loss-like term other than `loss` and `val_loss`,
/// or the floor a Stage II term can reach (`candidate_floor`, `camera_floor`).
fn is_term(key: &str) -> bool {
    key != "val_loss"
        && (key.ends_with("_loss") || key.ends_with("_term") || key.ends_with("_floor"))
}

/// How a series is drawn.
#[derive(Clone, Copy)]
enum Style {
    /// A line of the given width.
    Line(u32),
    /// Markers joined by a thin line.
    Markers,
}

struct Series {
    label: String,
    colour: RGBColor,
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
/// let svg = loss_curve_svg("stage1", &rows).expect("drawn");
/// assert!(svg.starts_with("<svg") && svg.contains("stage1: loss curves"));
/// ```
///
/// # Errors
/// [`EvalError::Plot`] when plotters fails to draw.
pub fn loss_curve_svg(stage: &str, rows: &[MetricRow]) -> Result<String> {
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
            style: Style::Line(1),
            points: loss,
        });
        main.push(Series {
            label: format!("loss, moving avg ({window})"),
            colour: LOSS_AVG,
            style: Style::Line(3),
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
        .map(|((k, points), &colour)| Series {
            label: k.to_owned(),
            colour,
            style: Style::Line(1),
            points,
        })
        .collect();

    let steps = rows.iter().map(|r| r.step as f64);
    let x = match (steps.clone().reduce(f64::min), steps.reduce(f64::max)) {
        (Some(lo), Some(hi)) if hi > lo => lo..hi,
        (Some(at), _) => at - 0.5..at + 0.5,
        _ => 0.0..1.0,
    };
    let height = TITLE_H + MAIN_H + if terms.is_empty() { 0 } else { TERMS_H };
    render_svg(&format!("the loss curves of {stage}"), height, |root| {
        let root = root.titled(&format!("{stage}: loss curves"), (FONT, 20))?;
        if terms.is_empty() {
            panel(&root, x, &main, "loss")
        } else {
            let (upper, lower) = root.split_vertically(MAIN_H);
            panel(&upper, x.clone(), &main, "loss")?;
            panel(&lower, x, &terms, "loss terms")
        }
    })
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

/// Draws one panel of `series` over steps `x` with `y_label` on its y axis: log10 when all
/// values are positive and span more than a factor 10 (the label then says so), else linear;
/// "no finite values" when there are none.
fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    x: Range<f64>,
    series: &[Series],
    y_label: &str,
) -> Drawn
where
    DB::ErrorType: 'static,
{
    let values = series.iter().flat_map(|s| s.points.iter().map(|p| p.1));
    let lo = values.clone().fold(f64::INFINITY, f64::min);
    let hi = values.fold(f64::NEG_INFINITY, f64::max);
    if !lo.is_finite() {
        return chart(area, x, 0.0..1.0, 1, series, y_label, "no finite values");
    }
    if lo > 0.0 && hi / lo > 10.0 {
        // A twentieth of the span as margin on both sides, in log space.
        let pad = (hi / lo).powf(0.05);
        let y = (lo / pad..hi * pad).log_scale();
        // Tick labels show each power of ten exactly (see tick_label).
        let label = format!("{y_label} (log scale)");
        return chart(area, x, y, 0, series, &label, "");
    }
    let pad = if hi > lo {
        0.05 * (hi - lo)
    } else {
        0.1 * lo.abs().max(1e-6)
    };
    let decimals = decimals_for(hi - lo + 2.0 * pad);
    chart(area, x, lo - pad..hi + pad, decimals, series, y_label, "")
}

/// One chart on `area`: the mesh with its tick labels (`decimals` on the y axis), every series
/// with its legend entry, and `note` in the middle when it is not empty.
fn chart<DB: DrawingBackend, Y>(
    area: &DrawingArea<DB, Shift>,
    x: Range<f64>,
    y: Y,
    decimals: usize,
    series: &[Series],
    y_label: &str,
    note: &str,
) -> Drawn
where
    DB::ErrorType: 'static,
    Y: AsRangedCoord<Value = f64>,
    Y::CoordDescType: ValueFormatter<f64>,
{
    let mut chart = ChartBuilder::on(area)
        .margin(8)
        .margin_right(28)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(x.clone(), y)?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc(y_label)
        .x_labels(8)
        .y_labels(6)
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| tick_label(*v, decimals))
        .label_style((FONT, 12))
        .axis_desc_style((FONT, 14))
        .draw()?;
    if !note.is_empty() {
        let (cx, cy) = (
            (x.start + x.end) / 2.0,
            (chart.y_range().start + chart.y_range().end) / 2.0,
        );
        let style = TextStyle::from((FONT, 16).into_font())
            .color(&NOTE)
            .pos(Pos::new(HPos::Center, VPos::Center));
        chart
            .plotting_area()
            .draw(&Text::new(note, (cx, cy), style))?;
    }
    for s in series {
        let colour = s.colour;
        let points = thin_out(&s.points, &x);
        let drawn = match s.style {
            Style::Line(width) => chart
                .draw_series(LineSeries::new(points, colour.stroke_width(width)))?
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(width))
                }),
            Style::Markers => chart
                .draw_series(LineSeries::new(points, colour.stroke_width(1)).point_size(3))?
                .legend(move |(x, y)| Circle::new((x + 10, y), 3, colour.filled())),
        };
        drawn.label(shorten(&s.label));
    }
    if !series.is_empty() {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font((FONT, 12))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            .draw()?;
    }
    Ok(())
}

/// Decimals that tell apart the ticks of an axis spanning `span` (about six ticks).
fn decimals_for(span: f64) -> usize {
    if !(span > 0.0 && span.is_finite()) {
        return 2;
    }
    (-(span / 6.0).log10().floor()).clamp(0.0, 8.0) as usize
}

/// A tick label: `v` with `decimals` decimals, or a short exponent form when it is very large
/// or very small (as on a log axis spanning several decades).
fn tick_label(v: f64, decimals: usize) -> String {
    if v == 0.0 {
        return "0".to_owned();
    }
    let exp = v.abs().log10().floor() as i32;
    if (-4..=5).contains(&exp) {
        // On a log axis the ticks are 10^k (and multiples), so k decimals show them exactly.
        let decimals = decimals.max((-exp).max(0) as usize);
        format!("{v:.decimals$}")
    } else {
        format!("{:.0}e{exp}", v / 10f64.powi(exp))
    }
}

/// Keeps at most four points per column of the x range (first, lowest, highest, last; at most
/// [`COLUMNS`] columns) so that a long run draws the same envelope with a bounded number of
/// points. `points` are in ascending x.
fn thin_out(points: &[(f64, f64)], x: &Range<f64>) -> Vec<(f64, f64)> {
    let width = (x.end - x.start).max(f64::MIN_POSITIVE);
    let column = |p: &(f64, f64)| ((p.0 - x.start) / width * COLUMNS as f64).floor() as i64;
    let mut out = Vec::with_capacity(points.len().min(4 * COLUMNS + 8));
    let mut start = 0;
    while start < points.len() {
        let c = column(&points[start]);
        let mut end = start + 1;
        while end < points.len() && column(&points[end]) == c {
            end += 1;
        }
        let group = &points[start..end];
        if group.len() <= 4 {
            out.extend_from_slice(group);
        } else {
            let by_y = |a: &(usize, &(f64, f64)), b: &(usize, &(f64, f64))| a.1.1.total_cmp(&b.1.1);
            let lo = group.iter().enumerate().min_by(by_y);
            let hi = group.iter().enumerate().max_by(by_y);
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

#[cfg(test)]
pub(crate) mod tests {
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

    /// The text of every `<text>` element, trimmed (the SVG backend puts it on its own line).
    pub(crate) fn texts(svg: &str) -> Vec<String> {
        svg.split("<text")
            .skip(1)
            .filter_map(|t| {
                let body = &t[t.find('>')? + 1..];
                Some(body[..body.find("</text>")?].trim().to_owned())
            })
            .collect()
    }

    /// How many `<tag` elements are drawn in `colour` (as stroke or fill).
    pub(crate) fn count(svg: &str, tag: &str, colour: RGBColor) -> usize {
        let hex = format!("\"#{:02X}{:02X}{:02X}\"", colour.0, colour.1, colour.2);
        svg.lines()
            .filter(|l| l.starts_with(&format!("<{tag} ")) && l.contains(&hex))
            .count()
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

    fn svg(stage: &str, rows: &[MetricRow]) -> String {
        loss_curve_svg(stage, rows).expect("drawn")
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
    fn the_svg_has_a_title_one_line_per_series_and_a_legend() {
        let rows = read_metrics_text(METRICS);
        let s = svg("stage1", &rows["stage1"]);
        assert!(s.starts_with("<svg"), "{s}");
        assert!(s.trim_end().ends_with("</svg>"), "{s}");
        let labels = texts(&s);
        for label in [
            "stage1: loss curves",
            "step",
            "loss",
            "loss, moving avg (1)",
            "val_loss",
        ] {
            assert!(labels.iter().any(|t| t == label), "{label}: {labels:?}");
        }
        // Each line series is one polyline in the plot and one in the legend.
        assert_eq!(count(&s, "polyline", LOSS_RAW), 2, "{s}");
        assert_eq!(count(&s, "polyline", LOSS_AVG), 2, "{s}");
        // val_loss: its line, a marker per value and one in the legend.
        assert_eq!(count(&s, "polyline", VAL), 1, "{s}");
        assert_eq!(count(&s, "circle", VAL), 2, "{s}");
        assert!(!labels.iter().any(|t| t == "loss terms"));
        assert!(!s.contains("grad_norm") && !labels.iter().any(|t| t == "lr"));

        let s = svg("gaze", &rows["gaze"]);
        // Then candidate_term, camera_term and clean_action_loss in the lower panel.
        assert_lower_panel(
            &s,
            &[
                "candidate_term",
                "camera_term",
                "clean_action_loss",
                "loss terms",
            ],
            3,
        );
        assert_eq!(count(&s, "polyline", TERM_COLOURS[3]), 0);
    }

    #[test]
    fn stage2_floors_are_drawn_in_the_lower_panel_beside_their_terms() {
        let rows = read_metrics_text(
            r#"{"stage":"stage2","step":1,"loss":2.9,"candidate_term":2.7,"camera_term":1.1,"candidate_floor":0.7,"camera_floor":1.0}
{"stage":"stage2","step":2,"loss":2.5,"candidate_term":2.3,"camera_term":1.05,"candidate_floor":0.8,"camera_floor":1.0}
"#,
        );
        let s = svg("stage2", &rows["stage2"]);
        assert_lower_panel(
            &s,
            &[
                "candidate_term",
                "camera_term",
                "candidate_floor",
                "camera_floor",
            ],
            4,
        );
    }

    /// `s` shows every label of `labels`, and the first `series` term colours each draw one
    /// polyline in the plot and one in the legend.
    fn assert_lower_panel(s: &str, labels: &[&str], series: usize) {
        let drawn = texts(s);
        for label in labels {
            assert!(drawn.iter().any(|t| t == label), "{label}: {drawn:?}");
        }
        for colour in &TERM_COLOURS[..series] {
            assert_eq!(count(s, "polyline", *colour), 2, "{s}");
        }
    }

    #[test]
    fn the_stage_name_is_escaped_in_the_title() {
        let s = svg("a<b&c", &curve(1.0, 0.5, 5));
        assert!(s.contains("a&lt;b&amp;c: loss curves"), "{s}");
        assert_eq!(file_stem("stage3/r2 x"), "stage3_r2_x");
    }

    #[test]
    fn log_scale_for_a_thousandfold_drop_and_linear_for_a_small_one() {
        let labels = texts(&svg("stage1", &curve(1.0, 0.001, 100)));
        assert!(labels.iter().any(|t| t == "loss (log scale)"), "{labels:?}");
        for tick in ["1", "0.1", "0.01", "0.001"] {
            assert!(labels.iter().any(|t| t == tick), "{tick}: {labels:?}");
        }
        let labels = texts(&svg("stage1", &curve(0.5, 0.4, 100)));
        assert!(
            !labels.iter().any(|t| t.contains("log scale")),
            "{labels:?}"
        );
        assert!(labels.iter().any(|t| t == "0.40"), "{labels:?}");
        assert!(labels.iter().any(|t| t == "0.50"), "{labels:?}");
        // Positive but not more than a factor 10: still linear.
        let tenfold = [row(1, &[("loss", 1.0)]), row(2, &[("loss", 0.1)])];
        assert!(!svg("s", &tenfold).contains("log scale"));
        // A value at or below zero rules out the log axis.
        let mut rows = curve(1.0, 0.001, 10);
        rows.push(row(11, &[("loss", 0.0)]));
        assert!(!svg("s", &rows).contains("log scale"));
    }

    #[test]
    fn tick_labels_tell_the_ticks_apart() {
        assert_eq!(tick_label(0.0, 3), "0");
        assert_eq!(tick_label(0.45, decimals_for(0.1)), "0.45");
        assert_eq!(tick_label(2500.0, decimals_for(3000.0)), "2500");
        assert_eq!(tick_label(0.001, 0), "0.001");
        assert_eq!(tick_label(2e-7, 0), "2e-7");
        assert_eq!(tick_label(3e8, 0), "3e8");
    }

    #[test]
    fn non_finite_values_are_skipped() {
        let mut rows = curve(1.0, 0.5, 10);
        rows.push(row(11, &[("loss", f64::NAN)]));
        rows.push(row(
            12,
            &[("loss", f64::INFINITY), ("align_loss", f64::NAN)],
        ));
        let s = svg("s", &rows);
        assert!(!s.contains("NaN") && !s.contains("inf"), "{s}");
        assert!(
            !texts(&s).iter().any(|t| t == "loss terms"),
            "an all-NaN term draws no panel"
        );
        assert_eq!(count(&s, "polyline", LOSS_RAW), 2);
    }

    #[test]
    fn a_single_row_or_a_stage_without_loss_still_renders_finite_coordinates() {
        let one = svg("s", &[row(5, &[("loss", 0.3), ("val_loss", 0.3)])]);
        assert!(!one.contains("NaN") && !one.contains("inf"), "{one}");
        assert_eq!(count(&one, "circle", VAL), 2);
        let none = svg(
            "s",
            &[row(1, &[("gaze_loss", 0.2)]), row(2, &[("lr", 1.0)])],
        );
        let labels = texts(&none);
        assert!(labels.iter().any(|t| t == "no finite values"), "{none}");
        assert!(labels.iter().any(|t| t == "gaze_loss") && !none.contains("NaN"));
        assert_eq!(count(&none, "polyline", TERM_COLOURS[0]), 2);
        let empty = svg("s", &[]);
        assert!(empty.starts_with("<svg"));
        assert!(texts(&empty).iter().any(|t| t == "no finite values"));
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
    fn long_runs_draw_a_bounded_number_of_points_and_keep_the_envelope() {
        let rows = curve(1.0, 0.01, 50_000);
        let s = svg("stage1", &rows);
        assert!(s.len() < 200_000, "{} bytes", s.len());
        let points: Vec<(f64, f64)> = (0..10_000)
            .map(|i| (i as f64, if i == 5_003 { 9.0 } else { 1.0 }))
            .collect();
        let thin = thin_out(&points, &(0.0..9_999.0));
        assert!(thin.len() <= 4 * COLUMNS + 8, "{}", thin.len());
        assert!(thin.contains(&(5_003.0, 9.0)), "the spike is kept");
        assert_eq!(thin.first(), points.first());
        assert_eq!(thin.last(), points.last());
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
            svg("stage1", &rows["stage1"]).into_bytes(),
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
