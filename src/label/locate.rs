#![allow(clippy::needless_range_loop)]
//! Load-time errors with `file:line:column`, and a locator that finds the line of a key path
//! in YAML text (serde_norway reports syntax and shape errors itself; semantic errors use this).

use std::fmt;
use std::path::{Path, PathBuf};

/// A rule-file or labeler-file error at a position (1-based line and column; 0 = unknown).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct RuleError {
    pub path: PathBuf,
    pub line: usize,
    pub column: usize,
    pub message: String,
}

impl fmt::Display for RuleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.line > 0 {
            write!(
                f,
                "{}:{}:{}: {}",
                self.path.display(),
                self.line,
                self.column,
                self.message
            )
        } else {
            write!(f, "{}: {}", self.path.display(), self.message)
        }
    }
}

impl RuleError {
    pub fn io(path: &Path, e: &std::io::Error) -> RuleError {
        RuleError {
            path: path.to_path_buf(),
            line: 0,
            column: 0,
            message: format!("cannot read: {e}"),
        }
    }

    /// An error at the key path `keys` (e.g. `["steps", "scoop", "width"]`); the deepest key
    /// that can be found gives the position.
    pub fn at(path: &Path, text: &str, keys: &[&str], message: String) -> RuleError {
        let (line, column) = locate(text, keys).unwrap_or((0, 0));
        RuleError {
            path: path.to_path_buf(),
            line,
            column,
            message,
        }
    }
}

/// Convert a serde_norway error, keeping its location.
pub fn yaml_error(path: &Path, _text: &str, e: &serde_norway::Error) -> RuleError {
    let (line, column) = e
        .location()
        .map(|l| (l.line(), l.column()))
        .unwrap_or((0, 0));
    // serde_norway appends "at line X column Y"; the position is already in front
    let mut msg = e.to_string();
    if let Some(i) = msg.find(" at line ") {
        msg.truncate(i);
    }
    RuleError {
        path: path.to_path_buf(),
        line,
        column,
        message: msg,
    }
}

fn indent(l: &str) -> usize {
    l.len() - l.trim_start_matches(' ').len()
}

fn is_blank(l: &str) -> bool {
    let t = l.trim();
    t.is_empty() || t.starts_with('#')
}

/// Column (0-based, bytes) of `key:` as a mapping key in `line`, searching from `from`.
fn find_key(line: &str, key: &str, from: usize) -> Option<usize> {
    let b = line.as_bytes();
    let mut s = from;
    while let Some(off) = line.get(s..).and_then(|r| r.find(key)) {
        let i = s + off;
        let before_ok = i == 0 || matches!(b[i - 1], b' ' | b'{' | b',' | b'-' | b'"' | b'\'');
        let mut j = i + key.len();
        if j < b.len() && (b[j] == b'"' || b[j] == b'\'') {
            j += 1;
        }
        let after_ok = j < b.len() && b[j] == b':' && (j + 1 == b.len() || b[j + 1] == b' ');
        if before_ok && after_ok {
            return Some(i);
        }
        s = i + 1;
    }
    None
}

/// Best-effort position of a key path. Numeric segments pick the n-th `- ` item of a block
/// sequence. Returns the deepest found position (1-based).
pub fn locate(text: &str, keys: &[&str]) -> Option<(usize, usize)> {
    let lines: Vec<&str> = text.lines().collect();
    // current search region: lines [lo, hi), parent indentation, and start column on line lo
    let (mut lo, mut hi) = (0usize, lines.len());
    let mut col0 = 0usize;
    let mut best: Option<(usize, usize)> = None;
    let mut parent_indent: Option<usize> = None;
    for key in keys {
        let mut found: Option<(usize, usize)> = None;
        if let Ok(nth) = key.parse::<usize>() {
            // n-th block-sequence item in the region
            let mut item_indent: Option<usize> = None;
            let mut count = 0;
            for (li, l) in lines.iter().enumerate().take(hi).skip(lo) {
                if li == lo && col0 > 0 || is_blank(l) {
                    continue;
                }
                let t = l.trim_start();
                if t.starts_with("- ") || t == "-" {
                    let ind = indent(l);
                    if item_indent.is_none() {
                        item_indent = Some(ind);
                    }
                    if Some(ind) == item_indent {
                        if count == nth {
                            found = Some((li, ind));
                            break;
                        }
                        count += 1;
                    }
                }
            }
            if let Some((li, ind)) = found {
                // item spans until the next line at indentation <= ind
                let end = (li + 1..hi)
                    .find(|&k| !is_blank(lines[k]) && indent(lines[k]) <= ind)
                    .unwrap_or(hi);
                best = Some((li + 1, ind + 1));
                lo = li;
                hi = end;
                col0 = ind + 2;
                parent_indent = Some(ind);
                continue;
            }
            return best;
        }
        for li in lo..hi {
            let l = lines[li];
            if is_blank(l) {
                continue;
            }
            let from = if li == lo { col0 } else { 0 };
            if li > lo {
                if let Some(p) = parent_indent {
                    if indent(l) <= p && !l.trim_start().starts_with('-') {
                        break;
                    }
                }
            }
            if let Some(c) = find_key(l, key, from) {
                found = Some((li, c));
                break;
            }
        }
        let Some((li, c)) = found else { return best };
        best = Some((li + 1, c + 1));
        let ind = indent(lines[li]);
        // a flow mapping on the same line, or a block below it
        let end = (li + 1..hi)
            .find(|&k| {
                !is_blank(lines[k])
                    && indent(lines[k]) <= ind
                    && !(lines[k].trim_start().starts_with('-')
                        && indent(lines[k]) == ind
                        && c > ind)
            })
            .unwrap_or(hi);
        lo = li;
        hi = end.max(li + 1);
        col0 = c + key.len() + 1;
        parent_indent = Some(if c > ind { c } else { ind });
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    const Y: &str = "task: T\nsteps:\n  grab:\n    plateau: {signal: grip, at: c, length: 60}\n  scoop:\n    sliding_window:\n      width: 40\nevents:\n  - {id: 0, name: tap}\n  - id: 1\n    name: grab\n";

    #[test]
    fn finds_nested_keys() {
        assert_eq!(locate(Y, &["steps"]), Some((2, 1)));
        assert_eq!(
            locate(Y, &["steps", "scoop", "sliding_window", "width"]),
            Some((7, 7))
        );
        assert_eq!(
            locate(Y, &["steps", "grab", "plateau", "length"]),
            Some((4, 36))
        );
        assert_eq!(locate(Y, &["events", "1", "name"]), Some((11, 5)));
        assert_eq!(locate(Y, &["events", "0", "name"]), Some((9, 13)));
        // unknown deeper key: deepest found
        assert_eq!(locate(Y, &["steps", "grab", "nope"]), Some((3, 3)));
        assert_eq!(locate(Y, &["nope"]), None);
    }
}
