//! `extends:` in labeler files: real files in a temp folder, loaded the way `unimem label` loads
//! them (`load_labeler` / `load_labelers` / `Labeler::load`).

use std::collections::BTreeMap;
use std::path::Path;

use unimem::label::{self, Labeler, RawColumn, RawEpisode, RuleError};

fn write(dir: &Path, file: &str, text: &str) {
    std::fs::write(dir.join(file), text).unwrap();
}

fn err(dir: &Path, name: &str) -> RuleError {
    match label::load_labeler(dir, name) {
        Ok(l) => panic!("{name} loaded: {l:?}"),
        Err(e) => e.downcast::<RuleError>().unwrap(),
    }
}

/// `Debug` of one signal: `SignalSpec` has no `PartialEq`, and every field shows there.
fn spec(l: &Labeler, signal: &str) -> String {
    format!("{:?}", l.signals[signal])
}

const BASE: &str = "\
# a parent map
labeler: base
description: the base layout
fps: 10
match:
  all: [pose, cam_a]
  none: [gripper_position]
signals:
  x: {column: pose, index: 0, unit: mm, convert: m_to_mm}
  y: {column: pose, index: 1, unit: mm, convert: m_to_mm, scale: 2, optional: true}
  grip: {column: grip, unit: gripper}
";

const CHILD: &str = "\
labeler: child
extends: base
match:
  all: [pose, cam_b]
signals:
  y: {column: pose, index: 2, unit: raw}
";

#[test]
fn a_child_overrides_match_and_one_signal_and_inherits_the_rest() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write(dir, "base.yaml", BASE);
    write(dir, "child.yaml", CHILD);
    let base = label::load_labeler(dir, "base").unwrap();
    let child = label::load_labeler(dir, "child").unwrap();
    assert_eq!(child.name, "child");
    assert_eq!(child.path, dir.join("child.yaml"));
    assert_eq!(child.extends.as_deref(), Some("base"));
    assert_eq!(base.extends, None);
    assert_eq!(child.description.as_deref(), Some("the base layout"));
    assert_eq!(child.fps, Some(10.0));
    // `match` is replaced whole: the parent's `none` does not carry over
    assert_eq!(child.matching.all, ["pose", "cam_b"]);
    assert!(child.matching.none.is_empty(), "{:?}", child.matching);
    assert_eq!(base.matching.none, ["gripper_position"]);
    assert_eq!(child.signals.keys().collect::<Vec<_>>(), ["grip", "x", "y"]);
    assert_eq!(spec(&child, "x"), spec(&base, "x"));
    assert_eq!(spec(&child, "grip"), spec(&base, "grip"));
    // the child's `y` replaces the parent's whole entry: no scale, convert or optional left
    let y = &child.signals["y"];
    assert_eq!((y.index, y.unit.as_str(), y.scale), (2, "raw", 1.0));
    assert_eq!(y.convert, unimem::label::signals::Convert::None);
    assert!(!y.optional);
    let ep = RawEpisode {
        episode_index: 0,
        fps: 10.0,
        len: 1,
        columns: BTreeMap::from([
            (
                "pose".to_string(),
                RawColumn {
                    dim: 3,
                    values: vec![0.001, 0.002, 0.003],
                },
            ),
            (
                "grip".to_string(),
                RawColumn {
                    dim: 1,
                    values: vec![0.5],
                },
            ),
        ]),
    };
    let s = child.extract(&ep, None).unwrap();
    assert!((s.map["x"][0] - 1.0).abs() < 1e-12, "{:?}", s.map);
    assert_eq!(s.map["y"], [0.003]);
    assert_eq!(s.map["grip"], [0.5]);
    assert!((base.extract(&ep, None).unwrap().map["y"][0] - 4.0).abs() < 1e-12);
    // every file of the folder loads, and detection tells the two apart by `match`
    let all = label::load_labelers(dir).unwrap();
    assert_eq!(all.len(), 2);
    let cols = |c: &[&str]| c.iter().map(|s| s.to_string()).collect();
    let pick = |c: &[&str]| {
        label::detect_labeler(&all, &cols(c), None)
            .unwrap()
            .name
            .clone()
    };
    assert_eq!(
        pick(&["pose", "grip", "cam_b", "gripper_position"]),
        "child"
    );
    assert_eq!(pick(&["pose", "grip", "cam_a"]), "base");
}

#[test]
fn a_chain_applies_each_level_over_the_one_it_extends() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write(dir, "base.yaml", BASE);
    // the middle one as .yml: parents are found the way `load_labeler` finds a name
    write(
        dir,
        "mid.yml",
        "labeler: mid\nextends: base\nfps: 30\nsignals:\n  z: {column: pose, index: 2, unit: m}\n  grip: {column: grip2, unit: flag}\n",
    );
    write(
        dir,
        "top.yaml",
        "labeler: top\nextends: mid\ndescription: the top\nsignals:\n  x: {column: pose, index: 1, unit: raw}\n",
    );
    let base = label::load_labeler(dir, "base").unwrap();
    let mid = label::load_labeler(dir, "mid").unwrap();
    let top = Labeler::load(&dir.join("top.yaml")).unwrap();
    assert_eq!(top.name, "top");
    assert_eq!(top.extends.as_deref(), Some("mid"));
    assert_eq!(mid.extends.as_deref(), Some("base"));
    assert_eq!(top.description.as_deref(), Some("the top"));
    assert_eq!(mid.description.as_deref(), Some("the base layout"));
    assert_eq!(top.fps, Some(30.0));
    assert_eq!(top.matching.all, ["pose", "cam_a"]);
    assert_eq!(top.matching.none, ["gripper_position"]);
    assert_eq!(
        top.signals.keys().collect::<Vec<_>>(),
        ["grip", "x", "y", "z"]
    );
    assert_eq!(spec(&top, "x"), "SignalSpec { column: One(\"pose\"), index: 1, unit: \"raw\", convert: None, rotation: None, scale: 1.0, offset: 0.0, unwrap: false, wrap: None, optional: false, description: None }");
    assert_eq!(spec(&top, "y"), spec(&base, "y"));
    assert_eq!(spec(&top, "z"), spec(&mid, "z"));
    assert_eq!(top.signals["grip"].unit, "flag");
    assert_eq!(base.signals["grip"].unit, "gripper");
}

#[test]
fn an_unknown_parent_is_an_error_at_its_line_that_lists_the_labelers() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write(dir, "base.yaml", BASE);
    write(
        dir,
        "other.yaml",
        &BASE.replace("labeler: base", "labeler: other"),
    );
    write(
        dir,
        "child.yaml",
        "# comment\nlabeler: child\n\nextends: bsae\nsignals:\n  y: {column: pose, unit: raw}\n",
    );
    let e = err(dir, "child");
    assert_eq!(e.path, dir.join("child.yaml"));
    assert_eq!((e.line, e.column), (4, 1), "{e}");
    assert!(
        e.message.contains("no labeler `bsae` to extend")
            && e.message.contains("(available: base, other)"),
        "{e}"
    );
    assert!(
        e.to_string()
            .starts_with(&format!("{}:4:1: ", dir.join("child.yaml").display())),
        "{e}"
    );
}

#[test]
fn a_cycle_is_an_error_that_names_the_chain() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write(dir, "a.yaml", "labeler: a\nextends: b\n");
    write(dir, "b.yaml", "labeler: b\nfps: 5\nextends: c\n");
    write(
        dir,
        "c.yaml",
        "labeler: c\nsignals:\n  x: {column: pose, unit: raw}\nextends: a\n",
    );
    // the error is where the loop closes, in the file whose parent is already on the chain
    let e = err(dir, "a");
    assert_eq!(e.path, dir.join("c.yaml"));
    assert_eq!((e.line, e.column), (4, 1), "{e}");
    assert!(
        e.message
            .contains("`extends:` makes a cycle: a extends b extends c extends a"),
        "{e}"
    );
    let e = err(dir, "b");
    assert_eq!((e.path.clone(), e.line), (dir.join("a.yaml"), 2), "{e}");
    assert!(e.message.contains("b extends c extends a extends b"), "{e}");
    // load_labelers reports it too instead of hanging
    assert!(label::load_labelers(dir).is_err());
}

#[test]
fn extending_itself_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write(
        dir,
        "solo.yaml",
        "labeler: solo\nfps: 10\nextends: solo\nsignals:\n  x: {column: pose, unit: raw}\n",
    );
    let e = err(dir, "solo");
    assert_eq!(e.path, dir.join("solo.yaml"));
    assert_eq!((e.line, e.column), (3, 1), "{e}");
    assert!(e.message.contains("labeler `solo` extends itself"), "{e}");
}

#[test]
fn an_error_in_the_parent_points_into_the_parent_file() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write(
        dir,
        "base.yaml",
        &BASE.replace("unit: gripper", "unit: grp"),
    );
    write(dir, "child.yaml", CHILD);
    let e = err(dir, "child");
    assert_eq!(e.path, dir.join("base.yaml"));
    assert_eq!(e.line, 11, "{e}");
    assert!(e.message.contains("unknown unit `grp`"), "{e}");
    // a parent whose name is not its file's is refused like any labeler
    write(
        dir,
        "base.yaml",
        &BASE.replace("labeler: base", "labeler: basis"),
    );
    let e = err(dir, "child");
    assert_eq!((e.path.clone(), e.line), (dir.join("base.yaml"), 2), "{e}");
    assert!(e.message.contains("must live in basis.yaml"), "{e}");
}

#[test]
fn signals_may_be_left_out_only_with_extends() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write(dir, "base.yaml", BASE);
    write(dir, "bare.yaml", "labeler: bare\nextends: base\n");
    let bare = label::load_labeler(dir, "bare").unwrap();
    assert_eq!(bare.signals.len(), 3);
    assert_eq!(bare.name, "bare");
    write(dir, "root.yaml", "# no parent\nlabeler: root\nfps: 10\n");
    let e = err(dir, "root");
    assert_eq!(e.line, 2, "{e}");
    assert!(e.message.contains("needs `signals:`"), "{e}");
}

#[test]
fn the_shipped_panda_samples_is_libero_lerobot_with_its_own_match() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("labelers");
    let panda = label::load_labeler(&dir, "panda_samples").unwrap();
    let libero = label::load_labeler(&dir, "libero_lerobot").unwrap();
    assert_eq!(panda.extends.as_deref(), Some("libero_lerobot"));
    assert_eq!(panda.name, "panda_samples");
    assert_eq!(
        panda.matching.all,
        [
            "observation.state",
            "action",
            "observation.images.agentview"
        ]
    );
    assert_eq!(panda.matching.none, libero.matching.none);
    assert_ne!(panda.description, libero.description);
    assert_eq!(panda.fps, Some(10.0));
    assert_eq!(
        format!("{:?}", panda.signals),
        format!("{:?}", libero.signals)
    );
    assert_eq!(panda.signals.len(), 13);
}
