//! The stage layering of docs/architecture.md, checked on the sources: every `crate::<stage>` path
//! in `src/**/*.rs` (in `use` lines, grouped `use crate::{…}` and inline paths, test modules
//! included; comments and string literals are not code and are skipped) must name a stage that the
//! "Allowed imports" table lets the file's stage import. The table is read from the doc, so the doc
//! and the code cannot drift apart.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The pipeline; a stage may never import one after it, whatever the table says.
const ORDER: [&str; 7] = [
    "dataset", "label", "samples", "model", "policy", "train", "runtime",
];

/// Stage → the stages it may import (`None`: any, as for `cli`).
type Table = BTreeMap<String, Option<BTreeSet<String>>>;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn table() -> Table {
    let doc = std::fs::read_to_string(repo().join("docs/architecture.md")).unwrap();
    assert!(
        doc.contains(&ORDER.join(" → ")),
        "docs/architecture.md does not state the order {}",
        ORDER.join(" → ")
    );
    let section = doc
        .split("## Allowed imports")
        .nth(1)
        .expect("docs/architecture.md has no \"## Allowed imports\" section");
    let mut t = Table::new();
    for line in section.lines().skip_while(|l| !l.starts_with('|')) {
        if !line.starts_with('|') {
            break;
        }
        let cells: Vec<&str> = line.trim_matches('|').split('|').map(str::trim).collect();
        let stage = cells[0].trim_matches('`').trim_end_matches('/');
        if stage == "stage" || stage.starts_with('-') {
            continue;
        }
        let allowed = match cells[1] {
            "any" => None,
            "–" | "-" => Some(BTreeSet::new()),
            c => Some(
                c.split(',')
                    .map(|s| s.trim().trim_matches('`').to_string())
                    .collect(),
            ),
        };
        t.insert(stage.to_string(), allowed);
    }
    assert!(!t.is_empty(), "the Allowed imports table has no rows");
    t
}

fn rs_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rs_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The source with comments and the insides of string and char literals blanked (newlines kept,
/// so byte offsets keep their line numbers).
fn code_only(src: &str) -> String {
    let b = src.as_bytes();
    let mut out = b.to_vec();
    let blank = |out: &mut Vec<u8>, from: usize, to: usize| {
        for c in &mut out[from..to] {
            if *c != b'\n' {
                *c = b' ';
            }
        }
    };
    let mut i = 0;
    while i < b.len() {
        if b[i..].starts_with(b"//") {
            let end = b[i..]
                .iter()
                .position(|&c| c == b'\n')
                .map_or(b.len(), |e| i + e);
            blank(&mut out, i, end);
            i = end;
        } else if b[i..].starts_with(b"/*") {
            let (mut depth, mut j) = (1, i + 2);
            while j < b.len() && depth > 0 {
                if b[j..].starts_with(b"/*") {
                    depth += 1;
                    j += 2;
                } else if b[j..].starts_with(b"*/") {
                    depth -= 1;
                    j += 2;
                } else {
                    j += 1;
                }
            }
            blank(&mut out, i, j);
            i = j;
        } else if b[i] == b'r'
            && (i == 0 || !is_ident(b[i - 1]))
            && b.get(i + 1).is_some_and(|&c| c == b'"' || c == b'#')
        {
            let hashes = b[i + 1..].iter().take_while(|&&c| c == b'#').count();
            if b.get(i + 1 + hashes) != Some(&b'"') {
                i += 1;
                continue;
            }
            let close: Vec<u8> = std::iter::once(b'"')
                .chain(std::iter::repeat_n(b'#', hashes))
                .collect();
            let start = i + 2 + hashes;
            let end = b[start..]
                .windows(close.len())
                .position(|w| w == close.as_slice())
                .map_or(b.len(), |e| start + e);
            blank(&mut out, start, end);
            i = (end + close.len()).min(b.len());
        } else if b[i] == b'"' {
            let mut j = i + 1;
            while j < b.len() && b[j] != b'"' {
                j += if b[j] == b'\\' { 2 } else { 1 };
            }
            blank(&mut out, i + 1, j.min(b.len()));
            i = j + 1;
        } else if b[i] == b'\'' {
            // a char literal ('x', '\n', '\u{..}', '"'); otherwise a lifetime
            let end = if b.get(i + 1) == Some(&b'\\') {
                b[i + 2..]
                    .iter()
                    .position(|&c| c == b'\'')
                    .map(|e| i + 2 + e)
            } else {
                let ch = src[i + 1..].chars().next().map_or(1, char::len_utf8);
                (b.get(i + 1 + ch) == Some(&b'\'')).then_some(i + 1 + ch)
            };
            match end {
                Some(e) => {
                    blank(&mut out, i + 1, e);
                    i = e + 1;
                }
                None => i += 1,
            }
        } else {
            i += 1;
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn is_ident(c: u8) -> bool {
    c.is_ascii_alphanumeric() || c == b'_'
}

fn ident_at(b: &[u8], i: usize) -> &str {
    let n = b[i..].iter().take_while(|&&c| is_ident(c)).count();
    std::str::from_utf8(&b[i..i + n]).unwrap()
}

fn skip_ws(b: &[u8], mut i: usize) -> usize {
    while i < b.len() && b[i].is_ascii_whitespace() {
        i += 1;
    }
    i
}

/// The stages named by the paths at `i` (just after `crate::`): one identifier, or the first
/// identifier of each item of a `{…}` group. Returns (offset, stage).
fn stages_at(b: &[u8], i: usize) -> Vec<(usize, String)> {
    let i = skip_ws(b, i);
    if i < b.len() && is_ident(b[i]) {
        return vec![(i, ident_at(b, i).to_string())];
    }
    let mut out = Vec::new();
    if b.get(i) != Some(&b'{') {
        return out;
    }
    let (mut depth, mut j, mut item_start) = (1, i + 1, true);
    while j < b.len() && depth > 0 {
        match b[j] {
            b'{' => depth += 1,
            b'}' => depth -= 1,
            b',' if depth == 1 => item_start = true,
            c if item_start && depth == 1 && is_ident(c) => {
                let id = ident_at(b, j);
                if id != "self" {
                    out.push((j, id.to_string()));
                }
                item_start = false;
                j += id.len();
                continue;
            }
            _ => {}
        }
        j += 1;
    }
    out
}

/// Every stage a file's code names, with its byte offset: `crate::x`, and `super::…::x` that climbs
/// to the crate root. `module` is the file's module path below the crate (`["train", "run"]`).
fn imports(code: &str, module: &[String]) -> Vec<(usize, String)> {
    let b = code.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let word_start = i == 0 || !(is_ident(b[i - 1]) || b[i - 1] == b':' || b[i - 1] == b'$');
        if word_start && b[i..].starts_with(b"crate::") {
            out.extend(stages_at(b, i + "crate::".len()));
            i += "crate::".len();
        } else if word_start && b[i..].starts_with(b"super::") {
            let mut up = 0;
            let mut j = i;
            while b[j..].starts_with(b"super::") {
                up += 1;
                j = skip_ws(b, j + "super::".len());
            }
            if up >= module.len() {
                out.extend(stages_at(b, j));
            }
            i = j;
        } else {
            i += 1;
        }
    }
    out
}

fn module_path(rel: &Path) -> Vec<String> {
    let mut m: Vec<String> = rel
        .with_extension("")
        .iter()
        .map(|c| c.to_string_lossy().into_owned())
        .collect();
    if m.last().is_some_and(|l| l == "mod") {
        m.pop();
    }
    m
}

/// The forbidden imports of one file, as `file:line: stage imports crate::x`.
fn violations(rel: &Path, src: &str, t: &Table) -> Vec<String> {
    // lib.rs and main.rs are the crate root, not a stage
    if matches!(rel.to_str(), Some("lib.rs" | "main.rs")) {
        return vec![];
    }
    let module = module_path(rel);
    let stage = &module[0];
    let Some(allowed) = t.get(stage.as_str()) else {
        return vec![format!(
            "src/{}: stage {stage:?} is not in the Allowed imports table of docs/architecture.md",
            rel.display()
        )];
    };
    let code = code_only(src);
    let mut out = Vec::new();
    for (at, to) in imports(&code, &module) {
        if to == *stage {
            continue;
        }
        let later = match (
            ORDER.iter().position(|s| s == stage),
            ORDER.iter().position(|s| *s == to),
        ) {
            (Some(a), Some(b)) => b > a,
            _ => false,
        };
        let ok = allowed.as_ref().is_none_or(|a| a.contains(&to)) && !later;
        if !ok {
            let line = code[..at].matches('\n').count() + 1;
            let why = if later {
                "a later stage"
            } else {
                "not in its row of the table"
            };
            out.push(format!(
                "src/{}:{line}: {stage} imports crate::{to} ({why})",
                rel.display()
            ));
        }
    }
    out
}

#[test]
fn stages_import_only_what_the_table_allows() {
    let t = table();
    let src = repo().join("src");
    let mut files = Vec::new();
    rs_files(&src, &mut files);
    files.sort();
    assert!(
        files.len() > 50,
        "found only {} files under src/",
        files.len()
    );
    let mut bad = Vec::new();
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        bad.extend(violations(rel, &std::fs::read_to_string(f).unwrap(), &t));
    }
    assert!(
        bad.is_empty(),
        "forbidden imports (see docs/architecture.md, Allowed imports):\n{}",
        bad.join("\n")
    );
}

#[test]
fn the_table_never_allows_a_later_stage() {
    let t = table();
    for (i, s) in ORDER.iter().enumerate() {
        let allowed = t
            .get(*s)
            .unwrap_or_else(|| panic!("{s} has no row"))
            .as_ref()
            .unwrap_or_else(|| panic!("{s} may import anything"));
        for later in &ORDER[i..] {
            assert!(!allowed.contains(*later), "{s} is allowed {later}");
        }
    }
    let util = t.get("util").expect("util has a row");
    assert_eq!(
        util.as_ref().map(BTreeSet::len),
        Some(0),
        "util imports no stage"
    );
}

#[test]
fn the_checker_sees_grouped_inline_and_super_paths_but_not_comments() {
    let t = table();
    let src = r#"
//! [`crate::train::run`] in a doc comment
use crate::model::Pi05;
use crate::{dataset::Dataset, train::{self, export}};
/* crate::runtime::serve */
fn f() -> &'static str {
    let _ = crate::runtime::serve::Server::bind;
    let _ = super::super::train::run;
    let _ = '"';
    "crate::train::run"
}
"#;
    let v = violations(Path::new("policy/x.rs"), src, &t);
    assert_eq!(
        v,
        [
            "src/policy/x.rs:4: policy imports crate::train (a later stage)",
            "src/policy/x.rs:7: policy imports crate::runtime (a later stage)",
            "src/policy/x.rs:8: policy imports crate::train (a later stage)",
        ]
    );
    let robots = violations(
        Path::new("robots/xarm/client.rs"),
        "use crate::wire::Value;\nuse crate::dataset::Dataset;\n",
        &t,
    );
    assert_eq!(
        robots,
        ["src/robots/xarm/client.rs:2: robots imports crate::dataset (not in its row of the table)"]
    );
}
