//! Every shipped task and labeler loads, validates, and fits the labelers it is meant for.

use std::collections::BTreeSet;
use std::path::Path;

use unimem::label::{self, Task};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn all_nine_tasks_load() {
    let tasks = label::list_tasks(&root().join("tasks")).unwrap();
    let names: Vec<&str> = tasks.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "BeanScoop",
            "HammerMeasure",
            "OccludedTap",
            "PlateRecall",
            "TableClean",
            "TapScoopPour",
            "UpDown",
            "UpDown3Times",
            "UpDownSpatial"
        ]
    );
    for (n, p) in &tasks {
        let t = Task::load(p).unwrap_or_else(|e| panic!("{n}: {e}"));
        assert_eq!(&t.name, n);
        for prof in t.file.profiles.keys() {
            t.configure(Some(prof), &[])
                .unwrap_or_else(|e| panic!("{n} profile {prof}: {e}"));
        }
    }
}

#[test]
fn labelers_fit_their_tasks() {
    let dir = root().join("labelers");
    let labs = label::load_labelers(&dir).unwrap();
    assert_eq!(labs.len(), 5);
    let xarm = ["HammerMeasure", "BeanScoop", "TableClean", "TapScoopPour"];
    let sim = [
        "UpDown",
        "UpDown3Times",
        "OccludedTap",
        "UpDownSpatial",
        "PlateRecall",
    ];
    for l in &labs {
        let tasks: &[&str] = if l.name.starts_with("xarm") {
            &xarm
        } else {
            &sim
        };
        for t in tasks {
            let task = label::load_task(&root().join("tasks"), t).unwrap();
            task.check_labeler(l)
                .unwrap_or_else(|e| panic!("{} with {}: {e}", t, l.name));
        }
    }
}

#[test]
fn labeler_detection_is_unambiguous() {
    let labs = label::load_labelers(&root().join("labelers")).unwrap();
    let cols = |c: &[&str]| c.iter().map(|s| s.to_string()).collect::<BTreeSet<_>>();
    let cases = [
        (
            cols(&[
                "observation.state",
                "observation.gripper_position",
                "action",
                "human_event",
                "observation.images.exterior",
            ]),
            "xarm_samples",
        ),
        (
            cols(&[
                "state",
                "gripper_position",
                "actions",
                "human_event",
                "wrist_image_left",
            ]),
            "xarm_authors",
        ),
        (
            cols(&["state", "actions", "image", "wrist_image"]),
            "libero_authors",
        ),
        (
            cols(&[
                "observation.state",
                "action",
                "observation.images.image",
                "observation.images.image2",
            ]),
            "libero_lerobot",
        ),
        (
            cols(&[
                "observation.state",
                "action",
                "observation.images.agentview",
                "observation.images.eye_in_hand",
            ]),
            "panda_samples",
        ),
    ];
    for (c, want) in cases {
        assert_eq!(label::detect_labeler(&labs, &c, None).unwrap().name, want);
    }
    let e = label::detect_labeler(&labs, &cols(&["foo"]), None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no labeler matches") && e.contains("xarm_samples"),
        "{e}"
    );
    // two maps that both fit: the error lists both
    let mut dup = labs.clone();
    dup.push({
        let mut l = labs
            .iter()
            .find(|l| l.name == "xarm_samples")
            .unwrap()
            .clone();
        l.name = "xarm_copy".into();
        l
    });
    let e = label::detect_labeler(
        &dup,
        &cols(&["observation.state", "observation.gripper_position"]),
        None,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("several") && e.contains("xarm_samples") && e.contains("xarm_copy"),
        "{e}"
    );
}

#[test]
fn unknown_task_or_labeler_lists_available() {
    let e = label::load_task(&root().join("tasks"), "TapScoopPur")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no task `TapScoopPur`")
            && e.contains("TapScoopPour")
            && e.contains("UpDown3Times"),
        "{e}"
    );
    let e = label::load_labeler(&root().join("labelers"), "ur5")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no labeler `ur5`") && e.contains("xarm_authors"),
        "{e}"
    );
}

#[test]
fn engine_types_are_send_and_sync() {
    fn is<T: Send + Sync>() {}
    is::<label::Task>();
    is::<label::Labeler>();
    is::<label::RawEpisode>();
    is::<label::EpisodeLabels>();
    is::<label::LabelError>();
}

#[test]
fn file_name_must_match_the_name_inside() {
    let dir = std::env::temp_dir().join(format!("unimem-label-names-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(root().join("tasks/UpDown.yaml")).unwrap();
    std::fs::write(dir.join("UpDownCopy.yaml"), &text).unwrap();
    let e = Task::load(&dir.join("UpDownCopy.yaml")).unwrap_err();
    assert!(
        e.to_string().contains("UpDownCopy.yaml:")
            && e.message.contains("must live in UpDown.yaml"),
        "{e}"
    );
    let text = std::fs::read_to_string(root().join("labelers/xarm_samples.yaml")).unwrap();
    std::fs::write(dir.join("other.yaml"), &text).unwrap();
    let e = label::Labeler::load(&dir.join("other.yaml")).unwrap_err();
    assert!(e.message.contains("must live in xarm_samples.yaml"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
