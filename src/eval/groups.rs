//! Scores grouped by what a sequence is: the kind and primary nuisance that `odbot synth
//! random` records per sequence in `index.csv` (`name,kind,primary_nuisance,frames`), each
//! group scored like the totals ([`Totals`]: frames pooled over the group's sequences).

use super::sequence::SequenceResult;
use super::Totals;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The file beside the sequences that names each one's kind and primary nuisance.
pub const INDEX_FILE: &str = "index.csv";

/// The group value of a sequence `index.csv` does not name.
pub const UNGROUPED: &str = "-";

/// Why groups cannot be formed.
#[derive(Debug, thiserror::Error)]
pub enum GroupError {
    #[error("--by {value}: unknown grouping (expected kind, nuisance or kind,nuisance)")]
    UnknownGrouping { value: String },
    #[error("--by: no {INDEX_FILE} in or above any input ({inputs}): the kind and nuisance of a sequence come from the {INDEX_FILE} that `odbot synth random` writes")]
    NoIndex { inputs: String },
    #[error("{path}: cannot read: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: line 1: expected a header with columns name, kind and primary_nuisance, found {found:?}")]
    Header { path: PathBuf, found: String },
    #[error("{path}: line {line}: expected {columns} comma-separated cells, found {found:?}")]
    Row {
        path: PathBuf,
        line: usize,
        columns: usize,
        found: String,
    },
}

/// What sequences are grouped by (`--by`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Grouping {
    Kind,
    Nuisance,
}

impl Grouping {
    pub fn name(self) -> &'static str {
        match self {
            Grouping::Kind => "kind",
            Grouping::Nuisance => "nuisance",
        }
    }

    /// `kind`, `nuisance` or both comma-separated (`kind,nuisance`), in the order given;
    /// a repeated value counts once.
    pub fn parse_list(text: &str) -> Result<Vec<Grouping>, GroupError> {
        let mut out = Vec::new();
        for part in text.split(',').map(str::trim) {
            let g = match part {
                "kind" => Grouping::Kind,
                "nuisance" | "primary_nuisance" => Grouping::Nuisance,
                _ => {
                    return Err(GroupError::UnknownGrouping {
                        value: text.to_string(),
                    })
                }
            };
            if !out.contains(&g) {
                out.push(g);
            }
        }
        Ok(out)
    }
}

/// A sequence's kind and primary nuisance as `index.csv` names them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SequenceClass {
    pub kind: String,
    pub nuisance: String,
}

impl SequenceClass {
    pub fn value(&self, by: Grouping) -> &str {
        match by {
            Grouping::Kind => &self.kind,
            Grouping::Nuisance => &self.nuisance,
        }
    }
}

/// `index.csv` read: sequence name (the sub-directory's name) to its class.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SequenceIndex {
    pub path: PathBuf,
    pub classes: HashMap<String, SequenceClass>,
}

impl SequenceIndex {
    /// The index that describes the sequences of `input`: `input/index.csv` for a directory of
    /// sequences, the parent's for one sequence directory of such a set; `None` when there is
    /// neither. A file that exists but is malformed is an error naming file and line.
    pub fn find(input: &Path) -> Result<Option<SequenceIndex>, GroupError> {
        let own = input.join(INDEX_FILE);
        let path = if input.is_dir() && own.is_file() {
            own
        } else {
            match input.parent().map(|p| p.join(INDEX_FILE)) {
                Some(p) if p.is_file() => p,
                _ => return Ok(None),
            }
        };
        let text = std::fs::read_to_string(&path).map_err(|source| GroupError::Io {
            path: path.clone(),
            source,
        })?;
        Self::parse(&text, &path).map(Some)
    }

    /// Parses `index.csv` text: a header naming at least `name`, `kind` and
    /// `primary_nuisance` (in any order; other columns are ignored), then one row per
    /// sequence. Names and values hold no commas (`synth random` writes identifiers).
    pub fn parse(text: &str, path: &Path) -> Result<SequenceIndex, GroupError> {
        let mut lines = text.lines().enumerate();
        let header = lines.next().map_or("", |(_, l)| l.trim());
        let cols: Vec<&str> = header.split(',').map(str::trim).collect();
        let col = |name: &str| cols.iter().position(|c| *c == name);
        let (Some(name_col), Some(kind_col), Some(nuisance_col)) =
            (col("name"), col("kind"), col("primary_nuisance"))
        else {
            return Err(GroupError::Header {
                path: path.to_path_buf(),
                found: header.to_string(),
            });
        };
        let mut classes = HashMap::new();
        for (i, line) in lines {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let cells: Vec<&str> = line.split(',').map(str::trim).collect();
            if cells.len() != cols.len() {
                return Err(GroupError::Row {
                    path: path.to_path_buf(),
                    line: i + 1,
                    columns: cols.len(),
                    found: line.to_string(),
                });
            }
            classes.insert(
                cells[name_col].to_string(),
                SequenceClass {
                    kind: cells[kind_col].to_string(),
                    nuisance: cells[nuisance_col].to_string(),
                },
            );
        }
        Ok(SequenceIndex {
            path: path.to_path_buf(),
            classes,
        })
    }
}

/// One group's scores.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Group {
    /// The kind or nuisance, [`UNGROUPED`] for sequences the index does not name.
    pub value: String,
    pub totals: Totals,
}

/// Groups `results` by `by`: `classes[i]` is the class of `results[i]`. Groups are in the
/// order their first sequence appears; each is scored over its sequences as [`Totals::of`]
/// scores all of them.
pub fn group(
    results: &[SequenceResult],
    classes: &[Option<SequenceClass>],
    by: Grouping,
    threshold: f64,
) -> Vec<Group> {
    let mut order: Vec<String> = Vec::new();
    let mut members: HashMap<String, Vec<&SequenceResult>> = HashMap::new();
    for (i, r) in results.iter().enumerate() {
        let value = classes
            .get(i)
            .and_then(Option::as_ref)
            .map_or(UNGROUPED, |c| c.value(by))
            .to_string();
        if !members.contains_key(&value) {
            order.push(value.clone());
        }
        members.entry(value).or_default().push(r);
    }
    order
        .into_iter()
        .map(|value| {
            let totals = Totals::of(
                members.get(&value).into_iter().flatten().copied(),
                threshold,
            );
            Group { value, totals }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::sequence::{ContinuousScores, SequenceSpec};

    fn result(name: &str, presence: &[f64], desired: &[f64]) -> SequenceResult {
        SequenceResult {
            spec: SequenceSpec {
                name: name.into(),
                video: name.into(),
                labels: None,
                truth_csv: None,
            },
            presence: presence.to_vec(),
            labels: None,
            desired: Some(desired.to_vec()),
            distance_m: None,
            binary: None,
            continuous: Some(ContinuousScores::of(presence, desired, None, 0.55)),
        }
    }

    #[test]
    fn groupings_parse_and_a_bad_value_names_itself() {
        assert_eq!(
            Grouping::parse_list("kind,nuisance").expect("both"),
            [Grouping::Kind, Grouping::Nuisance]
        );
        assert_eq!(
            Grouping::parse_list("nuisance, kind,nuisance").expect("both"),
            [Grouping::Nuisance, Grouping::Kind]
        );
        let e = Grouping::parse_list("kind,colour").expect_err("colour");
        assert!(e.to_string().contains("kind,colour"), "{e}");
    }

    #[test]
    fn index_rows_are_read_by_header_and_a_short_row_names_its_line() {
        let p = Path::new("set/index.csv");
        let text = "name,kind,primary_nuisance,frames\nseq_0000,approach,noise,40\n\nseq_0001,clear,shadow,30\n";
        let index = SequenceIndex::parse(text, p).expect("index");
        assert_eq!(index.classes.len(), 2);
        assert_eq!(index.classes["seq_0001"].value(Grouping::Kind), "clear");
        assert_eq!(
            index.classes["seq_0001"].value(Grouping::Nuisance),
            "shadow"
        );
        let e = SequenceIndex::parse("name,kind,primary_nuisance\na,b,c\nd,e\n", p)
            .expect_err("short row");
        assert!(e.to_string().contains("line 3"), "{e}");
        let e = SequenceIndex::parse("name,kind\n", p).expect_err("header");
        assert!(e.to_string().contains("primary_nuisance"), "{e}");
    }

    #[test]
    fn groups_keep_first_seen_order_and_pool_their_own_frames() {
        let class = |k: &str, n: &str| {
            Some(SequenceClass {
                kind: k.into(),
                nuisance: n.into(),
            })
        };
        let results = [
            result("a", &[0.1, 0.2], &[0.0, 0.0]),
            result("b", &[0.5, 0.5, 0.5], &[0.4, 0.4, 0.4]),
            result("c", &[0.3], &[0.0]),
            result("d", &[0.9], &[0.9]),
        ];
        let classes = [
            class("clear", "noise"),
            class("approach", "noise"),
            class("clear", "shadow"),
            None,
        ];
        let by_kind = group(&results, &classes, Grouping::Kind, 0.55);
        let values: Vec<&str> = by_kind.iter().map(|g| g.value.as_str()).collect();
        assert_eq!(values, ["clear", "approach", UNGROUPED]);
        let clear = &by_kind[0].totals;
        assert_eq!((clear.sequences, clear.frames), (2, 3));
        // Pooled over a's two frames and c's one: (0.01 + 0.04 + 0.09) / 3.
        let mse = clear.mse.expect("mse");
        assert!((mse - 0.14 / 3.0).abs() < 1e-12, "{mse}");
        let by_nuisance = group(&results, &classes, Grouping::Nuisance, 0.55);
        let sizes: Vec<(&str, usize)> = by_nuisance
            .iter()
            .map(|g| (g.value.as_str(), g.totals.sequences))
            .collect();
        assert_eq!(sizes, [("noise", 2), ("shadow", 1), (UNGROUPED, 1)]);
    }
}
