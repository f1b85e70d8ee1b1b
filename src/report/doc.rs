//! The report's page, written twice from one list of blocks: `report.md` (Markdown, the
//! figures linked as files beside it) and `index.html` (self-contained HTML with a small inline
//! style sheet, the figures as `<img>` of the same files, so the directory reads offline in
//! any browser). The experiments build a [`Doc`]; nothing here computes a number.
//!
//! Numbers are formatted by [`num`] and [`sci`], which write a non-finite value as Rust
//! prints it (`NaN`, `inf`) rather than hiding it: the report's test refuses such a page, so a
//! broken measure shows up there instead of as a blank cell.

use std::fmt::Write as _;

/// One piece of the page.
#[derive(Clone, Debug, PartialEq)]
pub enum Block {
    /// Level 2 or 3.
    Heading(u8, String),
    Paragraph(String),
    Table {
        header: Vec<String>,
        rows: Vec<Vec<String>>,
    },
    /// A figure file in the report directory and its caption.
    Figure {
        file: String,
        caption: String,
    },
}

/// The page: a title and blocks in reading order.
#[derive(Clone, Debug, Default)]
pub struct Doc {
    pub title: String,
    pub blocks: Vec<Block>,
}

impl Doc {
    pub fn new(title: &str) -> Self {
        Self {
            title: title.to_string(),
            blocks: Vec::new(),
        }
    }

    pub fn h2(&mut self, text: &str) {
        self.blocks.push(Block::Heading(2, text.to_string()));
    }

    pub fn h3(&mut self, text: &str) {
        self.blocks.push(Block::Heading(3, text.to_string()));
    }

    pub fn p(&mut self, text: impl Into<String>) {
        self.blocks.push(Block::Paragraph(text.into()));
    }

    pub fn table(&mut self, header: &[&str], rows: Vec<Vec<String>>) {
        self.blocks.push(Block::Table {
            header: header.iter().map(|h| h.to_string()).collect(),
            rows,
        });
    }

    pub fn figure(&mut self, file: &str, caption: impl Into<String>) {
        self.blocks.push(Block::Figure {
            file: file.to_string(),
            caption: caption.into(),
        });
    }

    /// Every figure file the page links, in order.
    pub fn figure_files(&self) -> Vec<&str> {
        self.blocks
            .iter()
            .filter_map(|b| match b {
                Block::Figure { file, .. } => Some(file.as_str()),
                _ => None,
            })
            .collect()
    }

    /// The page as Markdown (GitHub tables; `|` in cells escaped).
    pub fn to_markdown(&self) -> String {
        let mut out = format!("# {}\n", self.title);
        let cell = |s: &str| s.replace('|', "\\|");
        for b in &self.blocks {
            out.push('\n');
            match b {
                Block::Heading(level, text) => {
                    let _ = writeln!(out, "{} {text}", "#".repeat(*level as usize));
                }
                Block::Paragraph(text) => {
                    let _ = writeln!(out, "{text}");
                }
                Block::Table { header, rows } => {
                    let row = |cells: &[String]| {
                        let inner: Vec<String> = cells.iter().map(|c| cell(c)).collect();
                        format!("| {} |\n", inner.join(" | "))
                    };
                    out.push_str(&row(header));
                    let _ = writeln!(out, "|{}", " --- |".repeat(header.len()));
                    for r in rows {
                        out.push_str(&row(r));
                    }
                }
                Block::Figure { file, caption } => {
                    let _ = writeln!(out, "![{}]({file})\n\n*{caption}*", cell(caption));
                }
            }
        }
        out
    }

    /// The page as one HTML document; figures are `<img>` of the files beside it.
    pub fn to_html(&self) -> String {
        let mut out =
            String::from("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n");
        let _ = writeln!(out, "<title>{}</title>", escape(&self.title));
        out.push_str(
            "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;line-height:1.4}\
             table{border-collapse:collapse;margin:1em 0;font-size:90%}\
             td,th{border:1px solid #bbb;padding:2px 6px;text-align:right}\
             th{background:#eee}td:first-child,th:first-child{text-align:left}\
             figure{margin:1em 0}img{max-width:100%;border:1px solid #ddd}\
             figcaption{font-style:italic;font-size:90%}</style>\n</head>\n<body>\n",
        );
        let _ = writeln!(out, "<h1>{}</h1>", escape(&self.title));
        for b in &self.blocks {
            match b {
                Block::Heading(level, text) => {
                    let _ = writeln!(out, "<h{level}>{}</h{level}>", escape(text));
                }
                Block::Paragraph(text) => {
                    let _ = writeln!(out, "<p>{}</p>", inline_code(&escape(text)));
                }
                Block::Table { header, rows } => {
                    out.push_str("<table>\n<tr>");
                    for h in header {
                        let _ = write!(out, "<th>{}</th>", escape(h));
                    }
                    out.push_str("</tr>\n");
                    for r in rows {
                        out.push_str("<tr>");
                        for c in r {
                            let _ = write!(out, "<td>{}</td>", inline_code(&escape(c)));
                        }
                        out.push_str("</tr>\n");
                    }
                    out.push_str("</table>\n");
                }
                Block::Figure { file, caption } => {
                    let _ = writeln!(
                        out,
                        "<figure><img src=\"{}\" alt=\"{}\"><figcaption>{}</figcaption></figure>",
                        escape(file),
                        escape(caption),
                        escape(caption)
                    );
                }
            }
        }
        out.push_str("</body>\n</html>\n");
        out
    }
}

/// HTML text escaping.
fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Markdown's `code` spans as `<code>` (the only inline markup the report uses).
fn inline_code(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut open = false;
    for ch in s.chars() {
        if ch == '`' {
            out.push_str(if open { "</code>" } else { "<code>" });
            open = !open;
        } else {
            out.push(ch);
        }
    }
    if open {
        out.push_str("</code>");
    }
    out
}

/// `x` with `decimals` digits after the point; a value that rounds to zero is written without
/// a sign (`-0.000` reads like a measurement below zero).
pub fn num(x: f64, decimals: usize) -> String {
    let s = format!("{x:.decimals$}");
    match s.strip_prefix('-') {
        Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
        _ => s,
    }
}

/// `x` in scientific notation with 2 decimals (`1.23e-4`).
pub fn sci(x: f64) -> String {
    format!("{x:.2e}")
}

/// An optional number, `-` when absent.
pub fn opt(x: Option<f64>, decimals: usize) -> String {
    x.map_or_else(|| "-".to_string(), |v| num(v, decimals))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Doc {
        let mut d = Doc::new("Report");
        d.h2("Training");
        d.p("MSE `1e-4` & more");
        d.table(&["a", "b"], vec![vec!["1".into(), "x|y".into()]]);
        d.figure("fig.svg", "a <figure>");
        d
    }

    #[test]
    fn markdown_has_headings_tables_and_figure_links() {
        let md = sample().to_markdown();
        assert!(md.starts_with("# Report\n"));
        assert!(md.contains("\n## Training\n"));
        assert!(md.contains("| a | b |\n| --- | --- |\n| 1 | x\\|y |\n"));
        assert!(md.contains("![a <figure>](fig.svg)"));
    }

    #[test]
    fn html_escapes_text_and_links_the_same_figures() {
        let d = sample();
        let html = d.to_html();
        assert!(html.contains("<h2>Training</h2>"));
        assert!(html.contains("<p>MSE <code>1e-4</code> &amp; more</p>"));
        assert!(html.contains("<img src=\"fig.svg\" alt=\"a &lt;figure&gt;\">"));
        assert_eq!(d.figure_files(), vec!["fig.svg"]);
    }

    #[test]
    fn non_finite_numbers_are_written_visibly_not_hidden() {
        assert_eq!(num(f64::NAN, 3), "NaN");
        assert_eq!(sci(f64::INFINITY), "inf");
        assert_eq!(num(0.12345, 3), "0.123");
        assert_eq!(num(-0.00001, 3), "0.000");
        assert_eq!(num(-0.5, 1), "-0.5");
        assert_eq!(opt(None, 2), "-");
    }
}
