//! `report-contact.svg`: how close each method's episodes came at contact, against the capture
//! range.

use actgaze_core::Condition;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::tick_label;
use super::{
    Drawn, FONT, LOSS_AVG, NOTE, TERM_COLOURS, TITLE_H, WIDTH, decimals_for, render_svg, shorten,
    shorten_to,
};
use crate::error::Result;
use crate::failures::{CaptureRange, percentile};

/// Height of one method's strip, pixels.
const ROW_H: u32 = 56;
/// Space above the strips (the capture label) and below them (tick labels, axis title).
const ABOVE: u32 = 26;
const BELOW: u32 = 56;
/// Width of the legend column on the right.
const LEGEND_W: u32 = 220;
/// Radius of one episode's mark.
const MARK_R: i32 = 3;
const CAPTURE: RGBColor = RGBColor(0xd6, 0x27, 0x28);
/// The colour of the never-touched counts.
const GREY: RGBColor = RGBColor(0x66, 0x66, 0x66);
const MEDIAN: RGBColor = RGBColor(0x11, 0x11, 0x11);
/// Colours of the methods, in row order: the loss curves' palette.
const METHOD_COLOURS: [RGBColor; 4] = [LOSS_AVG, TERM_COLOURS[2], TERM_COLOURS[0], TERM_COLOURS[1]];

/// What [`contact_svg`] draws for one method.
#[derive(Debug, Clone, PartialEq)]
pub struct ContactRow {
    /// The method (`base`, `actgaze`, ...).
    pub method: String,
    /// The closest lateral error at contact of each episode that touched the target, mm.
    pub lateral_mm: Vec<f64>,
    /// Episodes that never touched the target.
    pub never_touched: usize,
}

impl ContactRow {
    /// The finite errors.
    fn errors(&self) -> Vec<f64> {
        self.lateral_mm
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .collect()
    }
}

fn colour(i: usize) -> RGBColor {
    METHOD_COLOURS[i % METHOD_COLOURS.len()]
}

/// Renders the closest lateral error at contact as a standalone SVG document: title
/// `"<task> (<condition>): closest lateral error at contact"`, one horizontal strip per method
/// (one colour each) with one dot per touching episode (spread vertically by a fixed sequence
/// so that equal errors stay visible) and a black tick at the median, a linear x axis in mm
/// from 0, the capture range as a dashed, labelled vertical line (with a light band from the
/// smallest to the largest range when it differs between seeds), and a legend that gives each
/// method's touched and never-touched episodes. Non-finite errors are skipped.
///
/// ```
/// use actgaze_core::Condition;
/// use actgaze_eval::plot::{ContactRow, contact_svg};
/// let rows = [ContactRow { method: "base".into(), lateral_mm: vec![0.4, 2.0], never_touched: 1 }];
/// let svg = contact_svg("straw", Condition::Clean, None, &rows).expect("drawn");
/// assert!(svg.starts_with("<svg") && svg.contains("1 never touched"));
/// ```
///
/// # Errors
/// [`crate::EvalError::Plot`] when plotters fails to draw.
pub fn contact_svg(
    task: &str,
    condition: Condition,
    capture: Option<&CaptureRange>,
    rows: &[ContactRow],
) -> Result<String> {
    let strips = rows.len().max(1);
    let height = TITLE_H + ABOVE + ROW_H * strips as u32 + BELOW;
    let legend_h = TITLE_H + 18 * (2 * rows.len() as u32 + 4);
    let title = format!("{task} ({condition}): closest lateral error at contact");
    render_svg(
        &format!("the contact plot of {task}"),
        height.max(legend_h),
        |root| {
            let root = root.titled(&title, (FONT, 18))?;
            let (plot, legend) = root.split_horizontally(WIDTH - LEGEND_W);
            strips_chart(&plot, capture, rows)?;
            legend_column(&legend, capture.is_some(), rows)
        },
    )
}

/// The strips, the capture range and the x axis.
fn strips_chart<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    capture: Option<&CaptureRange>,
    rows: &[ContactRow],
) -> Drawn
where
    DB::ErrorType: 'static,
{
    let n = rows.len().max(1) as f64;
    let hi = rows
        .iter()
        .flat_map(ContactRow::errors)
        .chain(capture.map(|c| c.lateral_mm_span.1))
        .fold(0.0, f64::max);
    let hi = if hi > 0.0 { hi * 1.04 } else { 1.0 };
    let mut chart = ChartBuilder::on(area)
        .margin(8)
        .margin_top(ABOVE)
        .x_label_area_size(46)
        .y_label_area_size(90)
        .build_cartesian_2d(0.0..hi, 0.0..n)?;
    let decimals = decimals_for(hi);
    chart
        .configure_mesh()
        .disable_y_mesh()
        .y_labels(0)
        .x_labels(8)
        .x_desc("closest lateral error at contact (mm)")
        .x_label_formatter(&|v| tick_label(*v, decimals))
        .label_style((FONT, 12))
        .axis_desc_style((FONT, 14))
        .draw()?;
    // Row i's strip spans y in [n - i - 1, n - i]: the first row on top.
    let mid = |i: usize| n - i as f64 - 0.5;

    if let Some(c) = capture {
        if c.varies() {
            let (a, b) = c.lateral_mm_span;
            chart.draw_series(std::iter::once(Rectangle::new(
                [(a, 0.0), (b, n)],
                CAPTURE.mix(0.08).filled(),
            )))?;
        }
        let cx = c.lateral_mm;
        chart.draw_series(DashedLineSeries::new(
            [(cx, 0.0), (cx, n)],
            5,
            3,
            CAPTURE.stroke_width(2),
        ))?;
        let span = if c.varies() {
            format!(" ({:.2}-{:.2})", c.lateral_mm_span.0, c.lateral_mm_span.1)
        } else {
            String::new()
        };
        let (px, py) = chart.backend_coord(&(cx, n));
        let base = area.get_base_pixel();
        let style = TextStyle::from((FONT, 12).into_font())
            .color(&CAPTURE)
            .pos(Pos::new(HPos::Center, VPos::Bottom));
        area.draw(&Text::new(
            format!("capture range {:.2} mm{span}", c.lateral_mm),
            (px - base.0, py - base.1 - 4),
            style,
        ))?;
    }

    let label_style = TextStyle::from((FONT, 12).into_font())
        .color(&BLACK)
        .pos(Pos::new(HPos::Right, VPos::Center));
    for (i, row) in rows.iter().enumerate() {
        if i > 0 {
            let y = n - i as f64;
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(0.0, y), (hi, y)],
                BLACK.mix(0.2),
            )))?;
        }
        let (px, py) = chart.backend_coord(&(0.0, mid(i)));
        let base = area.get_base_pixel();
        area.draw(&Text::new(
            shorten_to(&row.method, 11),
            (px - base.0 - 6, py - base.1),
            label_style.clone(),
        ))?;
        let errors = row.errors();
        let dot = colour(i).mix(0.7).filled();
        chart.draw_series(errors.iter().enumerate().map(|(k, &mm)| {
            // The golden-ratio sequence spreads the dots over the middle 60% of the strip.
            let jitter = ((k as f64 * 0.618_034).fract() - 0.5) * 0.6;
            Circle::new((mm, mid(i) + jitter), MARK_R, dot)
        }))?;
        if let Some(median) = percentile(&errors, 0.5) {
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(median, mid(i) - 0.4), (median, mid(i) + 0.4)],
                MEDIAN.stroke_width(3),
            )))?;
        }
    }
    if rows.iter().all(|r| r.errors().is_empty()) {
        let style = TextStyle::from((FONT, 16).into_font())
            .color(&NOTE)
            .pos(Pos::new(HPos::Center, VPos::Center));
        chart.plotting_area().draw(&Text::new(
            "no episode touched the target",
            (hi / 2.0, n / 2.0),
            style,
        ))?;
    }
    Ok(())
}

/// The legend: each method's touched and never-touched episodes, then the median and the
/// capture range.
fn legend_column<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    capture: bool,
    rows: &[ContactRow],
) -> Drawn
where
    DB::ErrorType: 'static,
{
    let text = |s: String, (x, y): (i32, i32), colour: &'static RGBColor| {
        let style = TextStyle::from((FONT, 12).into_font())
            .color(colour)
            .pos(Pos::new(HPos::Left, VPos::Center));
        Text::new(s, (x, y), style)
    };
    let mut y = ABOVE as i32 + 12;
    for (i, row) in rows.iter().enumerate() {
        area.draw(&Circle::new((12, y), MARK_R, colour(i).filled()))?;
        let touched = row.errors().len();
        let label = shorten(&format!("{}: {touched} touched", row.method));
        area.draw(&text(label, (30, y), &BLACK))?;
        let never = format!("{} never touched", row.never_touched);
        area.draw(&text(never, (30, y + 18), &GREY))?;
        y += 38;
    }
    area.draw(&PathElement::new(
        vec![(0, y), (24, y)],
        MEDIAN.stroke_width(3),
    ))?;
    area.draw(&text("median".into(), (30, y), &BLACK))?;
    if capture {
        y += 18;
        for x in [0, 8, 16] {
            let dash = PathElement::new(vec![(x, y), (x + 5, y)], CAPTURE.stroke_width(2));
            area.draw(&dash)?;
        }
        area.draw(&text("capture range".into(), (30, y), &BLACK))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::tests::{count, texts};
    use super::*;

    /// Checks that every tag of `svg` is closed in order and that `&` only starts an entity.
    fn assert_well_formed(svg: &str) {
        let mut open: Vec<&str> = Vec::new();
        let mut rest = svg;
        while let Some(start) = rest.find('<') {
            let text = &rest[..start];
            for (i, _) in text.match_indices('&') {
                let entity = &text[i..];
                assert!(
                    ["&amp;", "&lt;", "&gt;", "&quot;", "&apos;"]
                        .iter()
                        .any(|e| entity.starts_with(e)),
                    "bare & in {text:?}"
                );
            }
            let end = rest[start..].find('>').expect("unterminated tag") + start;
            let tag = &rest[start + 1..end];
            assert!(!tag.contains('<'), "nested < in {tag:?}");
            assert_eq!(
                tag.matches('"').count() % 2,
                0,
                "unbalanced quotes in {tag:?}"
            );
            if let Some(name) = tag.strip_prefix('/') {
                assert_eq!(open.pop(), Some(name.trim()), "closing {name}");
            } else if !tag.ends_with('/') {
                let name = tag.split_whitespace().next().expect("tag name");
                open.push(name);
            }
            rest = &rest[end + 1..];
        }
        assert!(open.is_empty(), "unclosed {open:?}");
        assert!(rest.trim().is_empty(), "text after the root: {rest:?}");
    }

    /// The `cx` of the circles drawn in `colour` left of the legend column (the episodes' dots).
    fn dots(svg: &str, colour: RGBColor) -> Vec<f64> {
        let hex = format!("\"#{:02X}{:02X}{:02X}\"", colour.0, colour.1, colour.2);
        svg.lines()
            .filter(|l| l.starts_with("<circle ") && l.contains(&hex))
            .filter_map(|l| {
                let at = l.find(" cx=\"")? + 5;
                l[at..].split('"').next()?.parse().ok()
            })
            .filter(|&x: &f64| x < f64::from(WIDTH - LEGEND_W))
            .collect()
    }

    fn rows() -> Vec<ContactRow> {
        vec![
            ContactRow {
                method: "actgaze".into(),
                lateral_mm: vec![0.5, 1.0, 1.0, 7.5, f64::NAN],
                never_touched: 2,
            },
            ContactRow {
                method: "base".into(),
                lateral_mm: vec![3.0, 10.0],
                never_touched: 5,
            },
        ]
    }

    const CAPTURE_RANGE: CaptureRange = CaptureRange {
        lateral_mm: 2.5,
        lateral_mm_span: (2.4, 2.6),
        yaw_deg: None,
    };

    fn svg(capture: Option<&CaptureRange>, rows: &[ContactRow]) -> String {
        contact_svg("straw", Condition::Glare, capture, rows).expect("drawn")
    }

    #[test]
    fn one_mark_per_touching_episode_and_the_capture_line_at_its_millimetres() {
        let s = svg(Some(&CAPTURE_RANGE), &rows());
        assert_well_formed(&s);
        let labels = texts(&s);
        for label in [
            "straw (glare): closest lateral error at contact",
            "closest lateral error at contact (mm)",
            "capture range 2.50 mm (2.40-2.60)",
            "actgaze: 4 touched",
            "2 never touched",
            "base: 2 touched",
            "5 never touched",
            "median",
            "capture range",
            "actgaze",
            "base",
        ] {
            assert!(labels.iter().any(|t| t == label), "{label}: {labels:?}");
        }
        // Four finite errors and two: one dot each (the NaN left out), on one linear mm axis.
        let (a, b) = (dots(&s, METHOD_COLOURS[0]), dots(&s, METHOD_COLOURS[1]));
        assert_eq!((a.len(), b.len()), (4, 2), "{s}");
        let px_per_mm = (b[1] - b[0]) / 7.0;
        assert!(px_per_mm > 20.0, "{px_per_mm}");
        for (x, mm) in a.iter().zip([0.5, 1.0, 1.0, 7.5]) {
            let expected = b[0] + (mm - 3.0) * px_per_mm;
            assert!(
                (x - expected).abs() <= 1.5,
                "{mm} mm at {x}, not {expected}"
            );
        }
        // One legend mark per method, on the right.
        assert_eq!(count(&s, "circle", METHOD_COLOURS[0]), 5);
        // The capture line's dashes sit at 2.5 mm.
        let dash_x: Vec<f64> = s
            .lines()
            .filter(|l| l.starts_with("<polyline ") && l.contains("\"#D62728\""))
            .filter_map(|l| {
                let at = l.find("points=\"")? + 8;
                l[at..].split(',').next()?.parse().ok()
            })
            .filter(|&x: &f64| x < f64::from(WIDTH - LEGEND_W))
            .collect();
        assert!(dash_x.len() >= 5, "{s}");
        let expected = b[0] - 0.5 * px_per_mm;
        assert!(
            dash_x.iter().all(|x| (x - expected).abs() <= 1.5),
            "{dash_x:?} against {expected}"
        );
    }

    #[test]
    fn no_touches_and_odd_names_still_give_a_well_formed_plot() {
        let rows = [ContactRow {
            method: "a<b>&\"c\"".into(),
            lateral_mm: vec![],
            never_touched: 3,
        }];
        let s = contact_svg("t&k", Condition::Clean, None, &rows).expect("drawn");
        assert_well_formed(&s);
        let labels = texts(&s);
        assert!(labels.iter().any(|t| t == "no episode touched the target"));
        assert!(labels.iter().any(|t| t == "3 never touched"));
        assert!(
            labels.iter().any(|t| t == "a&lt;b&gt;&amp;&quot;c&quot;"),
            "{labels:?}"
        );
        assert!(dots(&s, METHOD_COLOURS[0]).is_empty());
        assert!(!s.contains("#D62728"), "no capture range drawn");
        assert!(!s.contains("NaN") && !s.contains("inf"));
        let empty = svg(Some(&CAPTURE_RANGE), &[]);
        assert_well_formed(&empty);
        assert!(
            texts(&empty)
                .iter()
                .any(|t| t == "capture range 2.50 mm (2.40-2.60)")
        );
    }

    #[test]
    fn the_checker_catches_unbalanced_tags() {
        let bad = std::panic::catch_unwind(|| assert_well_formed("<svg><g></svg>"));
        assert!(bad.is_err());
        let bare = std::panic::catch_unwind(|| assert_well_formed("<svg><text>a & b</text></svg>"));
        assert!(bare.is_err());
    }
}
