//! Every experiment file the project ships loads: as a set of trainings or as a walking study,
//! with its `[quick]` preset too where it has one.

use experiment::spec::Experiment;
use experiment::study::walking::{WalkingStudy, is_study_file};
use std::path::Path;

#[test]
fn every_shipped_experiment_file_loads() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        seen += 1;
        let has_quick = std::fs::read_to_string(&path).unwrap().contains("[quick]");
        for quick in [false, true].into_iter().filter(|&q| !q || has_quick) {
            let loaded = if is_study_file(&path) {
                WalkingStudy::load(&path, quick).map(|_| ())
            } else {
                Experiment::load(&path, quick).map(|_| ())
            };
            if let Err(e) = loaded {
                panic!("{} (quick: {quick}): {e}", path.display());
            }
        }
    }
    assert!(seen >= 10, "{seen} experiment files");
    let study = WalkingStudy::load(&dir.join("walking-study.toml"), false).unwrap();
    assert_eq!(study.conditions.len(), 39);
    assert_eq!(study.eval_episodes, 3);
}
