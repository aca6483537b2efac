//! Learning to walk in the real processes: a short seeded training of `configs/walk-learn.toml`
//! (tripod, phase clock, TD3) moves the torso forward where a random policy does not, in
//! training and in its greedy evaluation, and the evaluation reports the walk's measures.
#![allow(clippy::too_many_lines)]

use e2e_tests::{
    Launch, bin_dir, build_binaries, config, csv, instance, only_run_dir, run_to_end, workspace,
};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

/// Mean of `column` over the last `n` rows of a run's `walk.csv`.
fn mean_of_last(run: &Path, column: &str, n: usize) -> f64 {
    let (header, rows) = csv(&run.join("walk.csv"));
    let c = header
        .iter()
        .position(|h| h == column)
        .unwrap_or_else(|| panic!("no column {column} in {header:?}"));
    let tail = &rows[rows.len().saturating_sub(n)..];
    tail.iter().map(|r| r[c]).sum::<f64>() / tail.len() as f64
}

/// `launch --eval RUN` on an instance named for `test`, into `runs`: its stdout, once it has
/// succeeded.
fn evaluate(run: &Path, test: &str, runs: &Path) -> String {
    let out = Command::new(bin_dir().join("launch"))
        .arg("--eval")
        .arg(run)
        .args(["--instance", &instance(test), "--runs-dir"])
        .arg(runs)
        .current_dir(workspace())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

#[test]
fn a_short_seeded_walking_training_beats_a_random_policy_on_forward_progress() {
    let tmp = tempfile::tempdir().unwrap();
    let short = [
        ("", "total_steps = 24000"),
        ("", "episode_steps = 500"),
        ("", "progress_every = 1"),
        // The whole budget, without greedy evaluations on the way (the test below has them).
        ("training", "evaluate_every_steps = 0"),
        ("training", "stop_at = \"budget\""),
    ];
    let trained = config(tmp.path(), "trained.toml", "walk-learn.toml", &short);
    let mut random_changes = short.to_vec();
    // Warm-up over the whole run: uniformly random actions in the action box throughout.
    random_changes.push(("controller.ddpg", "warmup_steps = 1000000"));
    let random = config(
        tmp.path(),
        "random.toml",
        "walk-learn.toml",
        &random_changes,
    );
    let mut dirs = Vec::new();
    for (i, cfg) in [trained, random].iter().enumerate() {
        let runs = tmp.path().join(format!("runs{i}"));
        dirs.push(run_to_end(
            cfg,
            &instance(&format!("walk{i}")),
            &runs,
            Duration::from_secs(300),
        ));
    }
    let (trained_speed, random_speed) = (
        mean_of_last(&dirs[0], "speed_m_s", 5),
        mean_of_last(&dirs[1], "speed_m_s", 5),
    );
    // Measured (seed 1, 24 000 steps of 500-step episodes): trained 0.23 m/s over its last 5
    // episodes, random 0.025 m/s; the greedy evaluation 0.30 m/s.
    assert!(
        trained_speed > random_speed + MARGIN,
        "trained {trained_speed} m/s against random {random_speed} m/s"
    );

    // The greedy evaluation walks forward too, and says how well against the bar.
    build_binaries();
    let eval_runs = tmp.path().join("eval");
    let stdout = evaluate(&dirs[0], "walk-eval", &eval_runs);
    assert!(stdout.contains("walk: "), "{stdout}");
    assert!(stdout.contains("walking bar"), "{stdout}");
    let eval = only_run_dir(&eval_runs);
    let eval_speed = mean_of_last(&eval, "speed_m_s", 1);
    assert!(
        eval_speed > random_speed + MARGIN,
        "greedy evaluation {eval_speed} m/s against random {random_speed} m/s"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(eval.join("summary.json")).unwrap()).unwrap();
    assert!(
        (summary["walk"]["speed_m_s"].as_f64().unwrap() - eval_speed).abs() < 1e-9,
        "{summary}"
    );
    // The evaluation's steps carry what the footfall diagram needs.
    let (header, rows) = csv(&eval.join("steps.csv"));
    for column in ["torso_x", "forward_velocity", "contact_L1", "contact_R3"] {
        assert!(header.iter().any(|h| h == column), "{column}: {header:?}");
    }
    assert_eq!(rows.len(), 500);
}

/// Forward speed by which the trained controller must beat the random one, m/s: half of the
/// smaller measured difference (see above).
const MARGIN: f64 = 0.1;

/// `[training] evaluate_every_steps`: greedy evaluations of snapshots while a training runs,
/// in launches of their own; the training is the same step for step with them or without, and
/// the last line reports the greedy walk of the checkpoint it saved.
#[test]
fn greedy_evaluations_during_a_training_leave_it_unchanged_and_report_its_greedy_walk() {
    let tmp = tempfile::tempdir().unwrap();
    let short = |every: &'static str| {
        vec![
            ("", "total_steps = 3000"),
            ("", "episode_steps = 200"),
            ("", "progress_every = 5"),
            ("training", every),
            ("training", "stop_at = \"budget\""),
            // Trained on rough ground, evaluated on the flat where the bar is defined.
            ("training", "evaluate_nominal = true"),
            ("terrain", "kind = \"heightfield\""),
            ("terrain", "amplitude_m = 0.01"),
        ]
    };
    let with = config(
        tmp.path(),
        "with.toml",
        "walk-learn.toml",
        &short("evaluate_every_steps = 1000"),
    );
    let without = config(
        tmp.path(),
        "without.toml",
        "walk-learn.toml",
        &short("evaluate_every_steps = 0"),
    );
    let mut dirs = Vec::new();
    let mut outputs = Vec::new();
    for (i, cfg) in [with, without].iter().enumerate() {
        let runs = tmp.path().join(format!("runs{i}"));
        let mut run = Launch::start(cfg, &instance(&format!("greedy{i}")), &runs);
        let (status, out, err) = run.wait(Duration::from_secs(300));
        assert!(status.success(), "{out}\n{err}");
        outputs.push(out);
        dirs.push(only_run_dir(&runs));
    }
    let read = |run: &Path, file: &str| std::fs::read_to_string(run.join(file)).unwrap();
    assert_eq!(
        read(&dirs[0], "episodes.csv"),
        read(&dirs[1], "episodes.csv"),
        "the training's episodes, with and without greedy evaluations"
    );
    for leg in ["L1", "R1"] {
        let file = format!("policy-{leg}.json");
        assert_eq!(read(&dirs[0], &file), read(&dirs[1], &file), "{file}");
    }
    // Snapshots at the first episode ends from 1000 and from 2000 steps (none at the last: the
    // saved checkpoint is evaluated), each evaluated, then the saved checkpoint.
    let text = read(&dirs[0], "greedy.csv");
    let steps: Vec<u64> = (text.lines().skip(1))
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(steps.len(), 3, "{text}");
    assert!((1000..2000).contains(&steps[0]), "{text}");
    assert!((2000..3000).contains(&steps[1]), "{text}");
    assert_eq!(steps[2], 3000, "{text}");
    for s in &steps[..2] {
        assert!(
            dirs[0]
                .join(format!("evals/steps-{s}/checkpoints/group-1/complete"))
                .exists(),
            "both tripods' networks in the snapshot"
        );
    }
    // `evaluate_nominal`: the evaluations ran on flat ground.
    let snapshot = dirs[0].join(format!("evals/steps-{}", steps[0]));
    let eval_run = (std::fs::read_dir(&snapshot).unwrap().flatten())
        .map(|e| e.path())
        .find(|p| p.join("summary.json").is_file())
        .expect("the snapshot's evaluation run");
    let load = |run: &Path| shared::RunConfig::load(&run.join("config.toml")).unwrap();
    assert_eq!(
        load(&eval_run).terrain,
        shared::scenario::TerrainConfig::default(),
        "flat"
    );
    assert_ne!(
        load(&dirs[0]).terrain,
        shared::scenario::TerrainConfig::default()
    );
    let summary: serde_json::Value = serde_json::from_str(&read(&dirs[0], "summary.json")).unwrap();
    assert_eq!(summary["greedy"]["steps"], 3000, "{summary}");
    assert!(summary["greedy"]["speed_m_s"].is_f64(), "{summary}");
    let last = outputs[0].lines().last().unwrap_or_default();
    assert!(
        last.starts_with("greedy walk of the actors at 3000 steps") && last.contains("walking bar"),
        "{}",
        outputs[0]
    );
    assert!(
        !outputs[1].contains("greedy evaluation"),
        "no evaluation without [training]: {}",
        outputs[1]
    );
    // An evaluation of that run is itself the greedy walk: none of its own along the way.
    let eval_runs = tmp.path().join("eval");
    let mut eval = Launch::start_with(
        &[
            std::ffi::OsStr::new("--eval"),
            dirs[0].as_os_str(),
            std::ffi::OsStr::new("--eval-episodes"),
            std::ffi::OsStr::new("1"),
        ],
        &instance("greedy-eval"),
        &eval_runs,
    );
    let (status, out, err) = eval.wait(Duration::from_secs(60));
    assert!(status.success(), "{out}\n{err}");
    let eval_dir = only_run_dir(&eval_runs);
    let config = shared::RunConfig::load(&eval_dir.join("config.toml")).unwrap();
    assert_eq!(
        config.training,
        shared::run_config::TrainingConfig::default()
    );
    assert!(!eval_dir.join("evals").exists(), "{out}");
}

/// A steered walk (`configs/walk-steer.toml`, `[commands]`): its evaluation walks the
/// evaluation schedule, the same for every controller, and reports how it tracked it:
/// `tracking.csv` per step and `tracking` (per segment and as means) in `summary.json`.
#[test]
fn a_steered_walks_evaluation_follows_the_schedule_and_reports_its_tracking() {
    let tmp = tempfile::tempdir().unwrap();
    let short = [
        ("", "total_steps = 1500"),
        ("", "episode_steps = 500"),
        ("training", "evaluate_every_steps = 0"),
        ("controller.ddpg", "warmup_steps = 1000"),
    ];
    let cfg = config(tmp.path(), "steer.toml", "walk-steer.toml", &short);
    let trained = run_to_end(
        &cfg,
        &instance("steer-train"),
        &tmp.path().join("runs"),
        Duration::from_secs(300),
    );
    build_binaries();
    let eval_runs = tmp.path().join("eval");
    let stdout = evaluate(&trained, "steer-eval", &eval_runs);
    assert!(stdout.contains("tracking: error_vel_xy"), "{stdout}");
    let eval = only_run_dir(&eval_runs);
    let dt = 0.02;
    let config = shared::RunConfig::load(&eval.join("config.toml")).unwrap();
    assert!(
        config.episode_steps >= shared::velocity::Scheduled::steps(dt),
        "the whole schedule fits the evaluation's episode"
    );
    // Every step's command is the schedule's, up to the end (or a fall).
    let (header, rows) = csv(&eval.join("tracking.csv"));
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    assert!(rows.len() > 100, "{} rows", rows.len());
    for r in &rows {
        let at = shared::velocity::Scheduled::at(r[col("step")] as u64, dt);
        let c = at.velocity();
        assert_eq!(
            [
                r[col("command_vx")],
                r[col("command_vy")],
                r[col("command_wz")]
            ]
            .map(|v| v as f32),
            c,
            "step {}",
            r[col("step")]
        );
    }
    let summary: shared::run_dir::Summary =
        serde_json::from_str(&std::fs::read_to_string(eval.join("summary.json")).unwrap()).unwrap();
    let t = summary.tracking.expect("tracking in summary.json");
    assert_eq!(t.segments.len(), shared::velocity::SCHEDULE.len());
    assert_eq!(t.segments[0].name, "stand");
    let reached: Vec<_> = t.segments.iter().filter(|s| s.steps > 0).collect();
    assert_eq!(reached.len(), t.segments_reached);
    assert!(t.fell || t.segments_reached == t.segments.len(), "{t:?}");
    if let Some(first) = reached.first() {
        // A segment's error is the distance of its mean... at least that of its mean velocity.
        let mean_miss =
            (f64::from(first.command_vx) - first.vx).hypot(f64::from(first.command_vy) - first.vy);
        assert!(first.error_vel_xy + 1e-9 >= mean_miss, "{first:?}");
    }
    let n = reached.len().max(1) as f64;
    let mean = reached.iter().map(|s| s.error_vel_xy).sum::<f64>() / n;
    assert!((t.error_vel_xy - mean).abs() < 1e-9, "{t:?}");
}
