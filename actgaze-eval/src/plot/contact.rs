//! `report-contact.svg`: how close each method's episodes came at contact, against the capture
//! range.

use std::fmt::Write as _;

use actgaze_core::Condition;

use super::{Axis, LEFT, LEGEND_X, PLOT_W, TITLE_H};
use super::{escape, frame, grid, open_svg, shorten, shorten_to, x_tick_labels};
use crate::failures::{CaptureRange, percentile};

/// Height of one method's strip, SVG units.
const ROW_H: f64 = 56.0;
/// Space below the strips for tick labels and the axis title.
const BOTTOM: f64 = 60.0;
/// Radius of one episode's mark.
const MARK_R: f64 = 3.2;
const CAPTURE: &str = "#d62728";
/// Colours of the methods, in row order.
const METHOD_COLOURS: [&str; 4] = ["#1f5fa8", "#ff7f0e", "#2ca02c", "#9467bd"];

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
/// let svg = contact_svg("straw", Condition::Clean, None, &rows);
/// assert!(svg.starts_with("<svg") && svg.contains("1 never touched"));
/// assert_eq!(svg.matches("class=\"contact\"").count(), 2);
/// ```
pub fn contact_svg(
    task: &str,
    condition: Condition,
    capture: Option<&CaptureRange>,
    rows: &[ContactRow],
) -> String {
    let values = |r: &ContactRow| -> Vec<f64> {
        r.lateral_mm
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .collect()
    };
    let hi = rows
        .iter()
        .flat_map(values)
        .chain(capture.map(|c| c.lateral_mm_span.1))
        .fold(0.0, f64::max);
    let x = Axis::linear(0.0, hi, 0.0);
    let px = |mm: f64| LEFT + x.frac(mm) * PLOT_W;

    let top = TITLE_H;
    let h = ROW_H * rows.len().max(1) as f64;
    let bottom = top + h;
    let legend_h = 18.0 * (2 * rows.len() + 3) as f64;
    let height = (bottom + BOTTOM).max(top + legend_h);
    let mut svg = String::new();
    open_svg(&mut svg, height);
    let _ = writeln!(
        svg,
        "<text x=\"{LEFT:.1}\" y=\"24.0\" font-size=\"16\" font-weight=\"bold\">{} ({}): closest \
         lateral error at contact</text>",
        escape(task),
        escape(&condition.to_string())
    );
    grid(&mut svg, top, h, &x, None);

    // The capture range: a band over its spread between seeds, then the line at its median.
    if let Some(c) = capture {
        if c.varies() {
            let (a, b) = (px(c.lateral_mm_span.0), px(c.lateral_mm_span.1));
            let _ = writeln!(
                svg,
                "<rect x=\"{a:.1}\" y=\"{top:.1}\" width=\"{:.1}\" height=\"{h:.1}\" \
                 fill=\"{CAPTURE}\" fill-opacity=\"0.08\"/>",
                b - a
            );
        }
        let cx = px(c.lateral_mm);
        let span = if c.varies() {
            format!(" ({:.2}-{:.2})", c.lateral_mm_span.0, c.lateral_mm_span.1)
        } else {
            String::new()
        };
        let _ = writeln!(
            svg,
            "<line class=\"capture\" x1=\"{cx:.1}\" y1=\"{top:.1}\" x2=\"{cx:.1}\" \
             y2=\"{bottom:.1}\" stroke=\"{CAPTURE}\" stroke-width=\"1.6\" \
             stroke-dasharray=\"5 3\"/>"
        );
        let _ = writeln!(
            svg,
            "<text x=\"{cx:.1}\" y=\"{:.1}\" text-anchor=\"middle\" fill=\"{CAPTURE}\">capture \
             range {:.2} mm{span}</text>",
            top - 5.0,
            c.lateral_mm
        );
    }

    // One strip per method: separators, the method's name, its dots and its median.
    let colour = |i: usize| METHOD_COLOURS[i % METHOD_COLOURS.len()];
    for (i, row) in rows.iter().enumerate() {
        let mid = top + ROW_H * (i as f64 + 0.5);
        if i > 0 {
            let y = top + ROW_H * i as f64;
            let _ = writeln!(
                svg,
                "<line x1=\"{LEFT:.1}\" y1=\"{y:.1}\" x2=\"{:.1}\" y2=\"{y:.1}\" stroke=\"#ccc\"/>",
                LEFT + PLOT_W
            );
        }
        let _ = writeln!(
            svg,
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\" fill=\"#333\">{}</text>",
            LEFT - 6.0,
            mid + 4.0,
            escape(&shorten_to(&row.method, 11))
        );
        let errors = values(row);
        let _ = writeln!(svg, "<g fill=\"{}\" fill-opacity=\"0.7\">", colour(i));
        for (k, &mm) in errors.iter().enumerate() {
            // The golden-ratio sequence spreads the dots over the middle 60% of the strip.
            let jitter = ((k as f64 * 0.618_034).fract() - 0.5) * 0.6 * ROW_H;
            let _ = writeln!(
                svg,
                "<circle class=\"contact\" cx=\"{:.1}\" cy=\"{:.1}\" r=\"{MARK_R:.1}\"/>",
                px(mm),
                mid + jitter
            );
        }
        svg.push_str("</g>\n");
        if let Some(median) = percentile(&errors, 0.5) {
            let mx = px(median);
            let _ = writeln!(
                svg,
                "<line class=\"median\" x1=\"{mx:.1}\" y1=\"{:.1}\" x2=\"{mx:.1}\" y2=\"{:.1}\" \
                 stroke=\"#111\" stroke-width=\"2.4\"/>",
                mid - 0.4 * ROW_H,
                mid + 0.4 * ROW_H
            );
        }
    }
    if rows.iter().all(|r| values(r).is_empty()) {
        let _ = writeln!(
            svg,
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" fill=\"#888\">no episode \
             touched the target</text>",
            LEFT + PLOT_W / 2.0,
            top + h / 2.0
        );
    }
    frame(&mut svg, top, h);
    x_tick_labels(&mut svg, bottom, &x);
    let _ = writeln!(
        svg,
        "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"12\">closest lateral \
         error at contact (mm)</text>",
        LEFT + PLOT_W / 2.0,
        bottom + 38.0
    );

    // Legend: each method's touched / never-touched episodes, then the median and the capture.
    let mut ly = top + 12.0;
    for (i, row) in rows.iter().enumerate() {
        let touched = values(row).len();
        let _ = writeln!(
            svg,
            "<circle cx=\"{:.1}\" cy=\"{ly:.1}\" r=\"{MARK_R:.1}\" fill=\"{}\"/>",
            LEGEND_X + 12.0,
            colour(i)
        );
        let _ = writeln!(
            svg,
            "<text x=\"{:.1}\" y=\"{:.1}\" fill=\"#222\">{}</text>",
            LEGEND_X + 30.0,
            ly + 4.0,
            escape(&shorten(&format!("{}: {touched} touched", row.method)))
        );
        let _ = writeln!(
            svg,
            "<text x=\"{:.1}\" y=\"{:.1}\" fill=\"#666\">{} never touched</text>",
            LEGEND_X + 30.0,
            ly + 22.0,
            row.never_touched
        );
        ly += 36.0;
    }
    let _ = writeln!(
        svg,
        "<line x1=\"{LEGEND_X:.1}\" y1=\"{ly:.1}\" x2=\"{:.1}\" y2=\"{ly:.1}\" stroke=\"#111\" \
         stroke-width=\"2.4\"/>",
        LEGEND_X + 24.0
    );
    let _ = writeln!(
        svg,
        "<text x=\"{:.1}\" y=\"{:.1}\" fill=\"#222\">median</text>",
        LEGEND_X + 30.0,
        ly + 4.0
    );
    if capture.is_some() {
        ly += 18.0;
        let _ = writeln!(
            svg,
            "<line x1=\"{LEGEND_X:.1}\" y1=\"{ly:.1}\" x2=\"{:.1}\" y2=\"{ly:.1}\" \
             stroke=\"{CAPTURE}\" stroke-width=\"1.6\" stroke-dasharray=\"5 3\"/>",
            LEGEND_X + 24.0
        );
        let _ = writeln!(
            svg,
            "<text x=\"{:.1}\" y=\"{:.1}\" fill=\"#222\">capture range</text>",
            LEGEND_X + 30.0,
            ly + 4.0
        );
    }
    svg.push_str("</svg>\n");
    svg
}

#[cfg(test)]
mod tests {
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

    /// The `name="..."` values of the elements of `svg` with class `class`.
    fn attribute(svg: &str, class: &str, name: &str) -> Vec<f64> {
        svg.lines()
            .filter(|l| l.contains(&format!("class=\"{class}\"")))
            .filter_map(|l| {
                let at = l.find(&format!(" {name}=\""))? + name.len() + 3;
                l[at..].split('"').next()?.parse().ok()
            })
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

    #[test]
    fn one_mark_per_touching_episode_and_the_capture_line_at_its_millimetres() {
        let svg = contact_svg("straw", Condition::Glare, Some(&CAPTURE_RANGE), &rows());
        assert_well_formed(&svg);
        assert!(svg.contains("straw (glare): closest lateral error at contact"));
        assert!(svg.contains("closest lateral error at contact (mm)"));
        assert!(svg.contains("capture range 2.50 mm (2.40-2.60)"), "{svg}");
        // Four finite errors and two: one dot each, the NaN left out.
        assert_eq!(svg.matches("class=\"contact\"").count(), 6);
        let xs = attribute(&svg, "contact", "cx");
        // The axis runs 0..10 mm (ticks of 2 mm) over PLOT_W units from LEFT.
        let at = |mm: f64| LEFT + mm / 10.0 * PLOT_W;
        let expected = [0.5, 1.0, 1.0, 7.5, 3.0, 10.0].map(|mm| (at(mm) * 10.0).round() / 10.0);
        assert_eq!(xs, expected.to_vec());
        assert_eq!(
            attribute(&svg, "capture", "x1"),
            vec![(at(2.5) * 10.0).round() / 10.0]
        );
        assert_eq!(attribute(&svg, "capture", "x1"), vec![225.5]);
        // Medians 1.0 (actgaze) and 6.5 (base).
        assert_eq!(attribute(&svg, "median", "x1"), vec![at(1.0), at(6.5)]);
        for legend in [
            "actgaze: 4 touched",
            "2 never touched",
            "base: 2 touched",
            "5 never touched",
        ] {
            assert!(svg.contains(legend), "{legend}");
        }
        // Two distinct colours for the two methods.
        assert!(svg.contains(METHOD_COLOURS[0]) && svg.contains(METHOD_COLOURS[1]));
    }

    #[test]
    fn no_touches_and_odd_names_still_give_a_well_formed_plot() {
        let rows = [ContactRow {
            method: "a<b>&\"c\"".into(),
            lateral_mm: vec![],
            never_touched: 3,
        }];
        let svg = contact_svg("t&k", Condition::Clean, None, &rows);
        assert_well_formed(&svg);
        assert!(svg.contains("no episode touched the target"));
        assert!(svg.contains("3 never touched"));
        assert!(!svg.contains("class=\"contact\"") && !svg.contains("class=\"capture\""));
        assert!(!svg.contains("NaN") && !svg.contains("inf"));
        let empty = contact_svg("straw", Condition::Clean, Some(&CAPTURE_RANGE), &[]);
        assert_well_formed(&empty);
        assert_eq!(empty.matches("class=\"capture\"").count(), 1);
    }

    #[test]
    fn the_checker_catches_unbalanced_tags() {
        let bad = std::panic::catch_unwind(|| assert_well_formed("<svg><g></svg>"));
        assert!(bad.is_err());
        let bare = std::panic::catch_unwind(|| assert_well_formed("<svg><text>a & b</text></svg>"));
        assert!(bare.is_err());
    }
}
