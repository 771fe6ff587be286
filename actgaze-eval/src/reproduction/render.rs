//! [`to_markdown()`]: `reproduce.md`, the combined tables shaped like the paper's. Each table is
//! built from named [`Column`]s (a heading, a cell per row, and for Tables I and II the mean
//! over the tasks in the `**avg**` row), so no cell depends on its column's position.

use super::combine::{Combined, GroundingRow, RoundRow, SgtRow, SuccessRow, VariantCell};
use crate::markdown::{Column, Table};
use crate::report::{SgtTable, Success};

/// The note under the ablation table of `reproduce.md`.
pub const ABLATION_NOTE: &str = "*w/o CF supervision* is an interpretation: the paper says only \
    \"train the gaze head only through the action objective\". Here the head's map rescales the \
    frozen policy's vision tokens (`tokens * N * g`, the identity for a uniform map) so that the \
    action loss can reach the head, one mechanism among others (`actgaze-train/src/stage2.rs`). \
    *w/o staged training* trains for as many policy steps as ActGaze took: Stage I's actual \
    steps plus Stage III's.\n\n";

/// The combined report as Markdown, tables shaped like the paper's.
pub fn to_markdown(c: &Combined) -> String {
    let mut s = format!(
        "# ActGaze reproduction on the simulator (preset `{}`)\n\n",
        c.preset
    );
    if !c.pending.is_empty() {
        s.push_str(&format!(
            "**Partial:** {} experiments not finished ({}); their cells show —.\n\n",
            c.pending.len(),
            c.pending.join(", ")
        ));
    }
    s.push_str(&table1_markdown(&c.table1));
    s.push_str(&table2_markdown(&c.table2));
    s.push_str(&variant_markdown(
        "Ablation: closed-loop success",
        &c.ablation,
        &["w/o CF supervision", "w/o staged training", "ActGaze"],
    ));
    s.push_str(ABLATION_NOTE);
    s.push_str(&variant_markdown(
        "Robustness: closed-loop success under visual conditions",
        &c.robustness,
        &["base", "ActGaze"],
    ));
    s.push_str(
        "S_GT in each condition's column is scored on the held-out frames rendered under that \
         condition (the same expert episodes and ground-truth boxes as the clean frames; \
         distractors never count as relevant).\n\n",
    );
    s.push_str(&rounds_markdown(&c.rounds));
    s.push_str(&table3_markdown(&c.table3));
    s.push_str(&sources_markdown(c));
    s
}

/// Table I: per task, S_GT (%) of the four maps (the paper-loss head's after the gaze head's),
/// the chance level and the frames, with the maps' and chance's means over the tasks.
fn table1_markdown(rows: &[SgtRow]) -> String {
    let sgt = |of: fn(&SgtTable) -> Option<f64>| move |r: &SgtRow| r.s_gt.as_ref().and_then(of);
    let columns = [
        Column::new("task", |r: &SgtRow| r.task.clone()).summary(|_| "**avg**".into()),
        percent("base attention", sgt(|t| t.base_attention)),
        percent("gaze head", sgt(|t| t.gaze_head)),
        percent(
            "gaze head (paper loss, camera-mass weight 0)",
            |r: &SgtRow| r.gaze_head_paper_loss,
        ),
        percent("refined attention", sgt(|t| t.refined_attention)),
        percent("chance", sgt(|t| Some(t.chance))),
        Column::new("frames", |r: &SgtRow| {
            r.s_gt.as_ref().map_or("—".into(), |t| t.frames.to_string())
        }),
    ];
    format!(
        "## Table I: S_GT (%) on held-out expert frames\n\n{}\n\
         A config with a camera-mass term (`gaze.camera_mass_weight` > 0; 0, the paper's \
         loss, in the quick preset) adds it to the paper's Stage II loss; the paper-loss \
         column is then a head trained with weight 0 from the same Stage I policy, seeds and \
         steps (`literal-<task>`), scored on the same frames, and the head itself otherwise.\n\n",
        Table::of(&columns, rows)
    )
}

/// Table II: per task, the success of base and ActGaze and their McNemar p, with the mean
/// success rates (%) over the tasks.
fn table2_markdown(rows: &[SuccessRow]) -> String {
    let success = |heading: &str, of: fn(&SuccessRow) -> Option<&Success>| {
        Column::new(heading, move |r: &SuccessRow| cell(of(r)))
            .summary(move |rows: &[SuccessRow]| pct(mean(rows.iter().map(|r| of(r).map(rate)))))
    };
    let columns = [
        Column::new("task", |r: &SuccessRow| r.task.clone()).summary(|_| "**avg**".into()),
        success("base", |r| r.base.as_ref()),
        success("ActGaze", |r| r.actgaze.as_ref()),
        Column::new("McNemar p", |r: &SuccessRow| p_value(r.p)),
    ];
    format!(
        "## Table II: closed-loop success, base against ActGaze (paired seeds, Wilson 95%)\n\n\
         {}\n",
        Table::of(&columns, rows)
    )
}

/// The ablation or robustness table `title`: per method of `methods`, its success in each
/// column of `cells` (task or condition, in the cells' order), the mean rate, and the S_GT of
/// its gaze head and attention per column.
fn variant_markdown(title: &str, cells: &[VariantCell], methods: &[&str]) -> String {
    let mut headings: Vec<&str> = Vec::new();
    for v in cells {
        if !headings.contains(&v.column.as_str()) {
            headings.push(&v.column);
        }
    }
    let headings = &headings;
    let find = move |m: &str, col: &str| cells.iter().find(|v| v.method == m && v.column == col);
    let mut columns = vec![Column::new("method", |m: &&str| m.to_string())];
    columns.extend(
        headings
            .iter()
            .map(|col| Column::new(*col, move |m: &&str| cell(find(m, col).map(|v| &v.success)))),
    );
    columns.push(Column::new("avg", move |m: &&str| {
        pct(mean(
            headings
                .iter()
                .map(|col| find(m, col).map(|v| rate(&v.success))),
        ))
    }));
    columns.push(Column::new("S_GT gaze / attention", move |m: &&str| {
        let per_column: Vec<String> = headings
            .iter()
            .map(|col| {
                let v = find(m, col);
                format!(
                    "{} / {}",
                    pct(v.and_then(|v| v.s_gt_gaze)),
                    pct(v.and_then(|v| v.s_gt_attention))
                )
            })
            .collect();
        per_column.join("; ")
    }));
    format!("## {title}\n\n{}\n", Table::of(&columns, methods))
}

/// The iterative-refinement table: per round, S_GT (%) of its gaze head and attention, and its
/// success.
fn rounds_markdown(rows: &[RoundRow]) -> String {
    let columns = [
        Column::new("round", |r: &RoundRow| r.round.to_string()),
        Column::new("S_GT gaze", |r: &RoundRow| pct(r.s_gt_gaze)),
        Column::new("S_GT attention", |r: &RoundRow| pct(r.s_gt_attention)),
        Column::new("success", |r: &RoundRow| cell(r.success.as_ref())),
    ];
    format!(
        "## Iterative refinement: S_GT (%) and success per round\n\n{}\n\
         Round 0 is the base policy, round 1 the standard ActGaze run; S_GT attention is the \
         round's policy attention.\n\n",
        Table::of(&columns, rows)
    )
}

/// Table III: per method, success per task (Wilson 95 %) and its mean, then the paired tests
/// against ActGaze and the S_GT of each method's attention; nothing without rows.
fn table3_markdown(rows: &[GroundingRow]) -> String {
    if rows.is_empty() {
        return String::new();
    }
    let mut tasks: Vec<&str> = Vec::new();
    let mut methods: Vec<&str> = Vec::new();
    for r in rows {
        if !tasks.contains(&r.task.as_str()) {
            tasks.push(&r.task);
        }
        if !methods.contains(&r.method.as_str()) {
            methods.push(&r.method);
        }
    }
    let tasks = &tasks;
    let find = move |m: &str, t: &str| rows.iter().find(|r| r.method == m && r.task == t);
    let success_of = move |m: &str, t: &str| find(m, t).and_then(|r| r.success.as_ref());
    let mut success = vec![Column::new("method", |m: &&str| m.to_string())];
    success.extend(
        tasks
            .iter()
            .map(|t| Column::new(*t, move |m: &&str| cell(success_of(m, t)))),
    );
    success.push(Column::new("avg (%)", move |m: &&str| {
        pct(mean(tasks.iter().map(|t| success_of(m, t).map(rate))))
    }));
    let mut tests = vec![Column::new("method", |m: &&str| m.to_string())];
    for t in tasks {
        tests.push(Column::new(format!("{t}: p"), move |m: &&str| {
            p_value(find(m, t).and_then(|r| r.p_vs_actgaze))
        }));
        tests.push(Column::new(format!("{t}: S_GT"), move |m: &&str| {
            pct(find(m, t).and_then(|r| r.s_gt_attention))
        }));
    }
    format!(
        "## Table III: ActGaze against the visual-grounding baselines (closed-loop success, \
         paired seeds, Wilson 95%)\n\n{}\
         \nExact McNemar p against ActGaze on the same seeds, and S_GT (%) of each policy's \
         attention:\n\n{}\
         \nEach baseline starts from the task's Stage I policy and trains for Stage III's steps \
         on Stage III's batches; its boxes are the object-level boxes of the two objects the \
         instruction names, through the detector-noise model (`grounding.detector`) or exact \
         (oracle).\n\n",
        Table::of(&success, &methods),
        Table::of(&tests, &methods)
    )
}

/// The sources: each experiment's report file and wall time.
fn sources_markdown(c: &Combined) -> String {
    let mut s = String::from("## Sources\n\n");
    for (id, src) in &c.sources {
        let wall = c
            .wall_s
            .get(id)
            .map_or(String::new(), |w| format!(" ({w:.0} s)"));
        s.push_str(&format!("- {id}: `{src}`{wall}\n"));
    }
    s
}

/// A column of percentages `value(row)`, with their mean over the rows in the summary row
/// (— when a row has none).
fn percent<'a, R>(heading: &str, value: impl Fn(&R) -> Option<f64> + Copy + 'a) -> Column<'a, R> {
    Column::new(heading, move |r: &R| pct(value(r)))
        .summary(move |rows: &[R]| pct(mean(rows.iter().map(value))))
}

/// A share as a percentage with two decimals, — when missing.
fn pct(v: Option<f64>) -> String {
    v.map_or("—".into(), |v| format!("{:.2}", 100.0 * v))
}

/// A success cell, `successes/episodes [lo–hi%]`, — when missing.
fn cell(c: Option<&Success>) -> String {
    c.map_or("—".into(), |c| {
        format!(
            "{}/{} [{:.0}–{:.0}%]",
            c.successes,
            c.episodes,
            100.0 * c.ci95.0,
            100.0 * c.ci95.1
        )
    })
}

/// A p value with three decimals, — when missing.
fn p_value(p: Option<f64>) -> String {
    p.map_or("—".into(), |p| format!("{p:.3}"))
}

/// The mean of the values, none when any is missing or there are none.
fn mean(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Option<Vec<f64>> = values.collect();
    v.filter(|v| !v.is_empty())
        .map(|v| v.iter().sum::<f64>() / v.len() as f64)
}

/// The success rate.
fn rate(c: &Success) -> f64 {
    c.successes as f64 / c.episodes.max(1) as f64
}
