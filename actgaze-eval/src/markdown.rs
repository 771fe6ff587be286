//! Markdown tables for the reports: a [`Table`] is a header, an alignment per column and rows of
//! cells, rendered as GitHub-flavoured Markdown (`| a | b |`, then `|---|---|`). A row shorter
//! than the header leaves its last columns blank (`| |`), as a blank cell does
//! ([`Table::row_with_blanks`]); an empty cell given renders as `|  |`. [`Table::of`] builds a
//! table from named [`Column`]s, each with its heading and its cell of a row, so that no caller
//! places a cell by its column's position.
//!
//! ```
//! use actgaze_eval::markdown::{Align, Table};
//! let mut t = Table::new(["method", "success"]).align(1, Align::Right);
//! t.row(["base", "17/50"]).row(["ActGaze"]);
//! assert_eq!(
//!     t.to_string(),
//!     "| method | success |\n|---|--:|\n| base | 17/50 |\n| ActGaze | |\n"
//! );
//! ```

use std::fmt;

/// How a column's cells are aligned (the separator row's colons).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Align {
    /// The renderer's default (`---`), left in practice.
    #[default]
    Default,
    /// Left (`:--`).
    Left,
    /// Centred (`:-:`).
    Center,
    /// Right (`--:`), for numbers.
    Right,
}

impl Align {
    fn separator(self) -> &'static str {
        match self {
            Align::Default => "---",
            Align::Left => ":--",
            Align::Center => ":-:",
            Align::Right => "--:",
        }
    }
}

/// A Markdown table (see the module docs); `Display` renders it, each line ending in `\n`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Table {
    header: Vec<String>,
    align: Vec<Align>,
    /// The rows' cells as given, `None` for a blank one (a short row is padded when rendered).
    rows: Vec<Vec<Option<String>>>,
}

impl Table {
    /// A table with these column headings, every column [`Align::Default`].
    pub fn new<S: Into<String>>(header: impl IntoIterator<Item = S>) -> Self {
        let header: Vec<String> = header.into_iter().map(Into::into).collect();
        Table {
            align: vec![Align::Default; header.len()],
            header,
            rows: Vec::new(),
        }
    }

    /// Column `column` aligned `align` (a column past the header is ignored).
    pub fn align(mut self, column: usize, align: Align) -> Self {
        if let Some(a) = self.align.get_mut(column) {
            *a = align;
        }
        self
    }

    /// Appends a row; the columns a shorter row leaves out render blank.
    pub fn row<S: Into<String>>(&mut self, cells: impl IntoIterator<Item = S>) -> &mut Self {
        self.row_with_blanks(cells.into_iter().map(Some))
    }

    /// Appends a row whose `None` cells render blank (`| |`, as the columns a shorter row
    /// leaves out do).
    pub fn row_with_blanks<S: Into<String>>(
        &mut self,
        cells: impl IntoIterator<Item = Option<S>>,
    ) -> &mut Self {
        self.rows
            .push(cells.into_iter().map(|c| c.map(Into::into)).collect());
        self
    }

    /// The table of `rows` under `columns`: the headings, a row of cells per row, and when any
    /// column has a [`Column::summary`], the summary row under them (blank in the others).
    pub fn of<R>(columns: &[Column<'_, R>], rows: &[R]) -> Self {
        let mut t = Table::new(columns.iter().map(|c| c.heading.as_str()));
        for r in rows {
            t.row(columns.iter().map(|c| (c.cell)(r)));
        }
        if columns.iter().any(|c| c.summary.is_some()) {
            t.row_with_blanks(columns.iter().map(|c| c.summary.as_ref().map(|s| s(rows))));
        }
        t
    }

    /// The number of rows (the header and separator not counted).
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether the table has no rows.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }
}

/// A named column of a table whose rows are `R`s ([`Table::of`]): its heading, its cell in each
/// row, and optionally its cell in a summary row under the rows (an average, say).
pub struct Column<'a, R> {
    heading: String,
    cell: CellOf<'a, R>,
    summary: Option<SummaryOf<'a, R>>,
}

/// How a [`Column`] fills its cell in a row.
type CellOf<'a, R> = Box<dyn Fn(&R) -> String + 'a>;

/// How a [`Column`] fills its cell in the summary row, from all the rows.
type SummaryOf<'a, R> = Box<dyn Fn(&[R]) -> String + 'a>;

impl<'a, R> Column<'a, R> {
    /// The column `heading` whose cell in a row is `cell(row)`; blank in the summary row.
    pub fn new(heading: impl Into<String>, cell: impl Fn(&R) -> String + 'a) -> Self {
        Column {
            heading: heading.into(),
            cell: Box::new(cell),
            summary: None,
        }
    }

    /// The column with `summary(rows)` as its cell in the summary row.
    pub fn summary(mut self, summary: impl Fn(&[R]) -> String + 'a) -> Self {
        self.summary = Some(Box::new(summary));
        self
    }
}

/// One line: every cell as `| cell ` (a blank one as `| `), then a blank `| ` for each of the
/// `columns` left out.
fn line<'s>(
    f: &mut fmt::Formatter<'_>,
    cells: impl ExactSizeIterator<Item = Option<&'s str>>,
    columns: usize,
) -> fmt::Result {
    f.write_str("|")?;
    let given = cells.len();
    for c in cells {
        match c {
            Some(c) => write!(f, " {c} |")?,
            None => f.write_str(" |")?,
        }
    }
    for _ in given..columns {
        f.write_str(" |")?;
    }
    f.write_str("\n")
}

impl fmt::Display for Table {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let columns = self.header.len();
        line(f, self.header.iter().map(|h| Some(h.as_str())), columns)?;
        f.write_str("|")?;
        for a in &self.align {
            write!(f, "{}|", a.separator())?;
        }
        f.write_str("\n")?;
        for row in &self.rows {
            line(f, row.iter().map(Option::as_deref), columns)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_separator_and_rows_render_as_markdown() {
        let mut t = Table::new(["a", "b", "c"]).align(2, Align::Center);
        assert!(t.is_empty());
        t.row(["1", "2", "3"]).row(["x"]).row(["", "y", ""]);
        assert_eq!(t.len(), 3);
        assert_eq!(
            t.to_string(),
            "| a | b | c |\n|---|---|:-:|\n| 1 | 2 | 3 |\n| x | | |\n|  | y |  |\n"
        );
    }

    #[test]
    fn named_columns_fill_their_cells_and_the_summary_row() {
        let rows = [("a", 1), ("b", 2)];
        let columns = [
            Column::new("name", |r: &(&str, i32)| r.0.to_string()).summary(|_| "sum".into()),
            Column::new("note", |_: &(&str, i32)| String::new()),
            Column::new("n", |r: &(&str, i32)| r.1.to_string())
                .summary(|rows: &[(&str, i32)]| rows.iter().map(|r| r.1).sum::<i32>().to_string()),
            Column::new("last", |_: &(&str, i32)| "-".into()),
        ];
        assert_eq!(
            Table::of(&columns, &rows).to_string(),
            "| name | note | n | last |\n|---|---|---|---|\n| a |  | 1 | - |\n| b |  | 2 | - |\n\
             | sum | | 3 | |\n"
        );
        let plain = [Column::new("n", |r: &i32| r.to_string())];
        assert_eq!(Table::of(&plain, &[7]).to_string(), "| n |\n|---|\n| 7 |\n");
    }

    #[test]
    fn alignment_past_the_header_is_ignored_and_left_is_explicit() {
        let t = Table::new(["n"])
            .align(0, Align::Left)
            .align(5, Align::Right);
        assert_eq!(t.to_string(), "| n |\n|:--|\n");
    }
}
