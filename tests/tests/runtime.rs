//! End-to-end tests of the multi-process runtime: each launches the real launcher, which starts
//! sim-server, six leg-agents and the coordinator on a bus instance named for the test. A
//! guard stops every process of the test when it ends, also when it fails.
#![allow(clippy::too_many_lines)]

use e2e_tests::*;
use shared::run_dir;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn scripted_stand_up_reaches_the_goal_height_and_logs_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "stand.toml",
        "stand-up-scripted.toml",
        &[("", "episodes = 2")],
    );
    let runs = tmp.path().join("runs");
    let mut run = Launch::start(&cfg, &instance("stand"), &runs);
    let (status, out, err) = run.wait(Duration::from_secs(60));
    assert!(status.success(), "launch failed: {out}\n{err}");
    assert!(out.contains("all 8 processes ready"), "{out}");
    assert!(out.contains("episode 2/2"), "{out}");

    let dir = only_run_dir(&runs);
    for file in [
        "config.toml",
        "revision.txt",
        "episodes.csv",
        "steps.csv",
        "latency.json",
        "summary.json",
        "processes.json",
    ] {
        assert!(
            dir.join(file).is_file(),
            "{file} missing in {}",
            dir.display()
        );
    }
    let written =
        shared::RunConfig::load(&dir.join("config.toml")).expect("the run's config is valid");
    assert_eq!(written.episodes, 2);
    let progress = run_dir::read_progress(&dir).expect("progress.json after the last episode");
    assert_eq!((progress.episodes_done, progress.episodes), (2, 2));
    assert_eq!(progress.steps, 300);
    let summary = run_dir::read_summary(&dir).unwrap();
    assert_eq!(summary.outcome, run_dir::Outcome::Finished);
    assert_eq!((summary.episodes, summary.steps), (2, 300));

    let (header, episodes) = csv(&dir.join("episodes.csv"));
    assert_eq!(episodes.len(), 2);
    assert_eq!(header[2], "return_L1");
    // 150 steps with rewards in [-1, 0.5].
    for row in &episodes {
        assert_eq!(row[1], 150.0);
        assert!((-150.0..=75.0).contains(&row[2]), "{row:?}");
    }

    let (header, steps) = csv(&dir.join("steps.csv"));
    let h = header.iter().position(|c| c == "torso_height").unwrap();
    assert_eq!(steps.len(), 150);
    assert!(
        steps[0][h] < 0.05,
        "the episode starts lying, torso at {}",
        steps[0][h]
    );
    let goal = 0.11;
    for row in &steps[steps.len() - 50..] {
        assert!(
            (row[h] - goal).abs() < 0.15 * goal,
            "torso at {} m at step {}",
            row[h],
            row[0]
        );
        assert!(row[1] > 0.3, "reward {} at the goal height", row[1]);
    }

    let latency: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("latency.json")).unwrap()).unwrap();
    for leg in ["L1", "L2", "L3", "R1", "R2", "R3"] {
        assert!(
            latency["sim"]["leg_send_to_sim_receive"][leg]["count"]
                .as_u64()
                .unwrap()
                >= 300,
            "{latency}"
        );
        assert!(
            latency[leg]["leg_compute"]["count"].as_u64().unwrap() >= 300,
            "{latency}"
        );
    }
    assert!(
        latency["sim"]["round_state_published_to_last_command"]["count"]
            .as_u64()
            .unwrap()
            >= 300,
        "{latency}"
    );
    assert!(
        processes_of(&run.instance).is_empty(),
        "processes left running"
    );
}

#[test]
fn lockstep_runs_with_the_same_seed_write_identical_logs() {
    let tmp = tempfile::tempdir().unwrap();
    let changes = [
        ("", "seed = 7"),
        ("", "episodes = 2"),
        ("episode", "perturbation = 0.1"),
    ];
    let cfg = config(tmp.path(), "det.toml", "stand-up-scripted.toml", &changes);
    let mut logs = Vec::new();
    for (i, cfg) in [
        cfg.clone(),
        cfg,
        config(
            tmp.path(),
            "other.toml",
            "stand-up-scripted.toml",
            &[
                ("", "seed = 8"),
                ("", "episodes = 2"),
                ("episode", "perturbation = 0.1"),
            ],
        ),
    ]
    .iter()
    .enumerate()
    {
        let runs = tmp.path().join(format!("runs{i}"));
        let dir = run_to_end(
            cfg,
            &instance(&format!("det{i}")),
            &runs,
            Duration::from_secs(60),
        );
        logs.push((
            std::fs::read(dir.join("steps.csv")).unwrap(),
            std::fs::read(dir.join("episodes.csv")).unwrap(),
        ));
    }
    assert!(logs[0] == logs[1], "two runs with seed 7 differ");
    assert!(logs[0] != logs[2], "seeds 7 and 8 gave the same run");
}

#[test]
fn a_killed_leg_stops_the_run_and_the_next_launch_is_clean() {
    let tmp = tempfile::tempdir().unwrap();
    let long = endless_config(tmp.path());
    let name = instance("kill");
    let runs = tmp.path().join("runs");
    let mut run = Launch::start(&long, &name, &runs);
    run.wait_for_line("episode 2/", Duration::from_secs(30));
    let pids: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(only_run_dir(&runs).join("processes.json")).unwrap(),
    )
    .unwrap();
    let leg = pids["leg-agent L2"].as_u64().unwrap() as i32;
    unsafe { libc::kill(leg, libc::SIGKILL) };
    // The launcher stops the others and names the dead one (how fast is measured by
    // `scripts/reliability`, not asserted here).
    let (status, _, err) = run.wait(Duration::from_secs(30));
    assert!(!status.success());
    assert!(
        err.contains("leg-agent L2") && err.contains("SIGKILL"),
        "{err}"
    );
    wait_until_gone(&name, Duration::from_secs(10));

    // Same instance name again: the dead leg's stale resources must not get in the way.
    let short = config(
        tmp.path(),
        "short.toml",
        "stand-up-scripted.toml",
        &[("", "episodes = 1")],
    );
    let runs = tmp.path().join("runs-again");
    let mut again = Launch::start(&short, &name, &runs);
    let (status, out, err) = again.wait(Duration::from_secs(60));
    assert!(status.success(), "relaunch failed: {out}\n{err}");
}

#[test]
fn bad_configs_are_refused_before_any_process_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let cases = [
        (vec![("sim", "dt = 0.5")], "sim.dt"),
        (vec![("", "episodes = 0")], "episodes"),
        (vec![("controller", "kind = \"ddpq\"")], "ddpq"),
        (vec![("task", "kind = \"fly\"")], "fly"),
        (vec![("stepping", "timeout = 5")], "timeout"),
    ];
    for (i, (changes, field)) in cases.into_iter().enumerate() {
        let cfg = config(
            tmp.path(),
            &format!("bad{i}.toml"),
            "stand-up-scripted.toml",
            &changes,
        );
        let name = instance(&format!("bad{i}"));
        let runs = tmp.path().join("runs");
        let mut run = Launch::start(&cfg, &name, &runs);
        let (status, _, err) = run.wait(Duration::from_secs(20));
        assert_eq!(status.code(), Some(2), "{err}");
        assert!(
            err.contains(field),
            "error for {field} does not name it: {err}"
        );
        assert!(processes_of(&name).is_empty());
        assert!(
            !runs.exists(),
            "a run directory was created for a bad config"
        );
    }
    // A robot model the simulator would refuse is refused before anything starts, too.
    let urdf = tmp.path().join("bad.urdf");
    std::fs::write(
        &urdf,
        "<robot name=\"x\"><link name=\"base_link\"/></robot>",
    )
    .unwrap();
    let model_line = format!("model = \"{}\"", urdf.display());
    let cfg = config(
        tmp.path(),
        "bad-model.toml",
        "stand-up-scripted.toml",
        &[("sim", &model_line)],
    );
    let name = instance("bad-model");
    let mut run = Launch::start(&cfg, &name, &tmp.path().join("runs"));
    let (status, _, err) = run.wait(Duration::from_secs(20));
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(
        err.contains("sim.model") && err.contains("bad.urdf"),
        "{err}"
    );
    assert!(processes_of(&name).is_empty());
    assert!(!tmp.path().join("runs").exists());

    let mut missing = Launch::start(
        &tmp.path().join("nope.toml"),
        &instance("missing"),
        &tmp.path().join("runs"),
    );
    let (status, _, err) = missing.wait(Duration::from_secs(20));
    assert_eq!(status.code(), Some(2));
    assert!(err.contains("nope.toml"), "{err}");
}

#[test]
fn two_instances_run_side_by_side() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "pair.toml",
        "stand-up-scripted.toml",
        &[("", "episodes = 2")],
    );
    let walk = config(
        tmp.path(),
        "walk.toml",
        "walk.toml",
        &[("", "episodes = 1")],
    );
    let mut a = Launch::start(&cfg, &instance("pair-a"), &tmp.path().join("a"));
    let mut b = Launch::start(&walk, &instance("pair-b"), &tmp.path().join("b"));
    let (sa, out_a, err_a) = a.wait(Duration::from_secs(60));
    let (sb, out_b, err_b) = b.wait(Duration::from_secs(60));
    assert!(sa.success(), "{out_a}\n{err_a}");
    assert!(sb.success(), "{out_b}\n{err_b}");
    let (_, ea) = csv(&only_run_dir(&tmp.path().join("a")).join("episodes.csv"));
    let (_, eb) = csv(&only_run_dir(&tmp.path().join("b")).join("episodes.csv"));
    assert_eq!((ea.len(), eb.len()), (2, 1));
}

#[test]
fn a_closed_stdout_does_not_end_the_run() {
    // `scripts/launch CONFIG | head -1`: the reader goes after the first line.
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "closed.toml",
        "stand-up-scripted.toml",
        &[("", "episodes = 3")],
    );
    build_binaries();
    let name = instance("closed");
    let mut child = Command::new(bin_dir().join("launch"))
        .arg(&cfg)
        .args(["--instance", &name, "--runs-dir"])
        .arg(tmp.path().join("runs"))
        .current_dir(workspace())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let _guard = Cleanup(name.clone());
    let mut first = String::new();
    let mut stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    std::io::BufRead::read_line(&mut stdout, &mut first).unwrap();
    assert!(first.starts_with("instance "), "{first}");
    drop(stdout);
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary = run_dir::read_summary(&only_run_dir(&tmp.path().join("runs"))).unwrap();
    assert_eq!(summary.outcome, run_dir::Outcome::Finished);
    assert_eq!(summary.episodes, 3);
}

#[test]
fn control_client_reports_status_and_stops_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let long = endless_config(tmp.path());
    let name = instance("ctl");
    let runs = tmp.path().join("runs");
    let mut run = Launch::start(&long, &name, &runs);
    run.wait_for_line("episode 1/", Duration::from_secs(30));
    let status = ctl(&name, &["status"]);
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(
        status.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&status.stderr)
    );
    assert!(text.contains("/10000") && text.contains("R3"), "{text}");
    // The same instance name again: refused as such, and the running instance goes on.
    let twice = Command::new(bin_dir().join("launch"))
        .arg(&long)
        .args(["--instance", &name, "--runs-dir"])
        .arg(tmp.path().join("twice"))
        .current_dir(workspace())
        .output()
        .unwrap();
    assert!(!twice.status.success());
    let err = String::from_utf8_lossy(&twice.stderr);
    assert!(err.contains("already running"), "{err}");
    assert!(ctl(&name, &["status"]).status.success());
    let stop = ctl(&name, &["stop"]);
    assert!(stop.status.success());
    let (status, out, err) = run.wait(Duration::from_secs(10));
    assert!(status.success(), "{out}\n{err}");
    let summary = run_dir::read_summary(&only_run_dir(&runs)).unwrap();
    assert_eq!(summary.outcome, run_dir::Outcome::Stopped);

    // No such instance: a clear error, not a hang.
    let none = ctl(&instance("nobody"), &["status"]);
    assert!(!none.status.success());
    assert!(String::from_utf8_lossy(&none.stderr).contains("no running instance"));
}

/// `ctl command` reaches every process: from the next step on, each step info the coordinator
/// sends carries the commanded velocity (and the bus log has it).
#[test]
fn a_commanded_velocity_goes_out_in_every_step_info_from_the_next_step() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "commanded.toml",
        "stand-up-scripted.toml",
        &[
            ("", "episodes = 10000"),
            ("", "episode_steps = 30"),
            ("", "record = \"all\""),
        ],
    );
    let name = instance("command");
    let runs = tmp.path().join("runs");
    let mut run = Launch::start(&cfg, &name, &runs);
    run.wait_for_line("episode 1/", Duration::from_secs(30));
    let bad = ctl(&name, &["command", "--vx", "nan"]);
    assert!(
        !bad.status.success(),
        "a velocity that is not a number is refused"
    );
    let command = ctl(&name, &["command", "--vx", "0.2", "--wz", "-0.5"]);
    let text = String::from_utf8_lossy(&command.stdout);
    assert!(command.status.success(), "{text}");
    assert!(
        text.contains("vx 0.2 m/s") && text.contains("wz -0.5 rad/s"),
        "{text}"
    );
    run.wait_for_line("episode 2/", Duration::from_secs(30));
    let status = String::from_utf8_lossy(&ctl(&name, &["status"]).stdout).to_string();
    assert!(
        status.contains("vx +0.200 m/s  vy +0.000 m/s  wz -0.500 rad/s"),
        "{status}"
    );
    assert!(ctl(&name, &["stop"]).status.success());
    let (status, out, err) = run.wait(Duration::from_secs(10));
    assert!(status.success(), "{out}\n{err}");
    let log = shared::bus_log::read(&only_run_dir(&runs).join("bus.log")).unwrap();
    let velocities: Vec<[f32; 3]> = (log.records.iter())
        .filter_map(|r| match &r.message {
            shared::bus_log::Message::Info(i) => Some(i.velocity),
            _ => None,
        })
        .collect();
    let first = (velocities.iter())
        .position(|v| *v == [0.2, 0.0, -0.5])
        .expect("the commanded velocity in a step info");
    assert!(first > 0 && velocities[..first].iter().all(|v| *v == [0.0; 3]));
    assert!(velocities[first..].iter().all(|v| *v == [0.2, 0.0, -0.5]));
}

/// `ctl drive`, the keyboard teleop, driven from a pipe: each key changes the command by a
/// step, and the command holds on a lease: when the client is killed, the coordinator stops
/// the walk once the lease runs out (the teleop's dead-man).
#[test]
fn ctl_drive_steps_the_command_and_a_killed_drive_stops_the_walk_within_its_lease() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "drive.toml",
        "stand-up-scripted.toml",
        &[("", "episodes = 100000"), ("", "episode_steps = 30")],
    );
    let name = instance("drive");
    let runs = tmp.path().join("runs");
    let mut run = Launch::start(&cfg, &name, &runs);
    run.wait_for_line("episode 1/", Duration::from_secs(30));
    let drive = Command::new(bin_dir().join("coordinator"))
        .args(["ctl", "--instance", &name, "drive", "--lease-ms", "400"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut drive = KillOnDrop(drive);
    let out = lines(drive.0.stdout.take().unwrap());
    let mut keys = drive.0.stdin.take().unwrap();
    std::io::Write::write_all(&mut keys, b"wwwa").unwrap();
    let commanded = |v: &str| {
        let status = String::from_utf8_lossy(&ctl(&name, &["status"]).stdout).to_string();
        status.contains(v)
    };
    let driven = "velocity commanded  vx +0.150 m/s  vy +0.000 m/s  wz +0.250 rad/s";
    poll_until("the driven command", Duration::from_secs(10), || {
        commanded(driven)
    });
    let shown = out.recv_timeout(Duration::from_secs(5)).unwrap();
    assert!(shown.starts_with("driving"), "{shown}");
    // Held while the client refreshes it: past several leases.
    std::thread::sleep(Duration::from_millis(1200));
    assert!(commanded(driven), "renewed within its lease");
    // Killed, it cannot stop the walk itself: the lease does.
    drive.0.kill().unwrap();
    drive.0.wait().unwrap();
    poll_until("the walk stopped", Duration::from_secs(5), || {
        commanded("velocity commanded  vx +0.000 m/s  vy +0.000 m/s  wz +0.000 rad/s")
    });
    run.wait_for_line("not renewed within its lease", Duration::from_secs(5));
    assert!(ctl(&name, &["stop"]).status.success());
    let (status, out, err) = run.wait(Duration::from_secs(10));
    assert!(status.success(), "{out}\n{err}");
}

#[test]
fn real_time_stepping_runs_on_the_wall_clock() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "rt.toml",
        "stand-up-scripted.toml",
        &[
            ("", "episodes = 1"),
            ("", "episode_steps = 50"),
            ("stepping", "mode = \"real-time\""),
        ],
    );
    let runs = tmp.path().join("runs");
    let mut run = Launch::start(&cfg, &instance("rt"), &runs);
    let (status, out, err) = run.wait(Duration::from_secs(30));
    assert!(status.success(), "{out}\n{err}");
    // (The pacing on the wall clock is tested with an injected clock in sim-server's task.)
    let dir = only_run_dir(&runs);
    let (_, steps) = csv(&dir.join("steps.csv"));
    assert!(steps.len() >= 45, "{} steps logged", steps.len());
    let latency: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("latency.json")).unwrap()).unwrap();
    assert!(latency["sim"]["late_commands"]["L1"].is_u64(), "{latency}");
    // Every leg's commands were applied, and their age measured.
    for leg in ["L1", "L2", "L3", "R1", "R2", "R3"] {
        let age = &latency["sim"]["legs"][leg]["command_age"];
        assert!(age["count"].as_u64().unwrap() >= 40, "{latency}");
        assert!(age["p50_us"].is_f64(), "{latency}");
    }
}

fn mean_of_last(path: &Path, column: &str, n: usize) -> f64 {
    let (header, rows) = csv(path);
    let c = header.iter().position(|h| h == column).unwrap();
    let tail = &rows[rows.len() - n..];
    tail.iter().map(|r| r[c]).sum::<f64>() / n as f64
}

fn policy_hashes(dir: &Path) -> Vec<String> {
    ["L1", "L2", "L3", "R1", "R2", "R3"]
        .iter()
        .map(|leg| {
            let v: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(dir.join(format!("policy-{leg}.json"))).unwrap(),
            )
            .unwrap();
            v["fnv1a"].as_str().unwrap().to_string()
        })
        .collect()
}

#[test]
fn a_short_seeded_ddpg_training_beats_a_random_policy() {
    let tmp = tempfile::tempdir().unwrap();
    let trained = config(
        tmp.path(),
        "trained.toml",
        "stand-up.toml",
        &[("", "episodes = 12")],
    );
    // The same run with warm-up over the whole run: uniformly random actions throughout.
    let random = config(
        tmp.path(),
        "random.toml",
        "stand-up.toml",
        &[
            ("", "episodes = 12"),
            ("controller.ddpg", "warmup_steps = 1000000"),
        ],
    );
    let mut returns = Vec::new();
    let mut dirs = Vec::new();
    for (i, cfg) in [trained, random].iter().enumerate() {
        let runs = tmp.path().join(format!("runs{i}"));
        dirs.push(run_to_end(
            cfg,
            &instance(&format!("learn{i}")),
            &runs,
            Duration::from_secs(120),
        ));
        returns.push(mean_of_last(
            &dirs[i].join("episodes.csv"),
            "mean_return",
            3,
        ));
    }
    // Measured: about +50 per episode trained (rewards in [-1, 0.5] over 150 steps), about
    // -50 random.
    assert!(
        returns[0] > returns[1] + 50.0,
        "trained {} vs random {}",
        returns[0],
        returns[1]
    );
    assert!(returns[0] > 25.0, "trained return {}", returns[0]);
    // The learner's diagnostics: a row per 200 updates, the critic's loss finite and the
    // updates counted up.
    let text = std::fs::read_to_string(dirs[0].join("learning-0.csv")).unwrap();
    let mut lines = text.lines();
    assert!(
        lines
            .next()
            .unwrap()
            .starts_with("update,policy,critic_loss,actor_loss,mean_q")
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert!(rows.len() >= 5, "{} rows", rows.len());
    let updates: Vec<u64> = rows.iter().map(|r| r[0].parse().unwrap()).collect();
    assert!(
        updates.windows(2).all(|w| w[1] == w[0] + 200),
        "{updates:?}"
    );
    for r in &rows {
        assert_eq!(r[1], "single-leg");
        let critic_loss: f64 = r[2].parse().unwrap();
        assert!(critic_loss.is_finite() && critic_loss >= 0.0, "{r:?}");
    }
    // The random run never warmed up: no updates, no rows.
    let random_log = std::fs::read_to_string(dirs[1].join("learning-0.csv")).unwrap();
    assert_eq!(random_log.lines().count(), 1, "{random_log}");

    // The saved policy, run greedily, stands as well as it did while training.
    build_binaries();
    let eval_runs = tmp.path().join("eval");
    let out = Command::new(bin_dir().join("launch"))
        .arg("--eval")
        .arg(&dirs[0])
        .args([
            "--eval-episodes",
            "2",
            "--instance",
            &instance("learn-eval"),
            "--runs-dir",
        ])
        .arg(&eval_runs)
        .current_dir(workspace())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let eval = mean_of_last(
        &only_run_dir(&eval_runs).join("episodes.csv"),
        "mean_return",
        2,
    );
    assert!(
        eval > returns[1] + 50.0,
        "greedy evaluation {eval} vs random {}",
        returns[1]
    );
}

#[test]
fn legs_of_a_group_hold_identical_weights() {
    let tmp = tempfile::tempdir().unwrap();
    for (i, policy) in ["single-leg", "tripod"].iter().enumerate() {
        let cfg = config(
            tmp.path(),
            &format!("{policy}.toml"),
            "stand-up.toml",
            &[
                ("", "episodes = 2"),
                ("controller", &format!("policy = \"{policy}\"")),
                ("controller.ddpg", "warmup_steps = 100"),
            ],
        );
        let runs = tmp.path().join(format!("runs{i}"));
        let mut run = Launch::start(&cfg, &instance(&format!("group{i}")), &runs);
        let (status, out, err) = run.wait(Duration::from_secs(60));
        assert!(status.success(), "{out}\n{err}");
        let h = policy_hashes(&only_run_dir(&runs));
        if *policy == "single-leg" {
            assert!(h.iter().all(|x| *x == h[0]), "single-leg: {h:?}");
        } else {
            // Tripods {L1, R2, L3} and {R1, L2, R3}: L1 L2 L3 R1 R2 R3 → a b a b a b.
            assert!(
                h[0] == h[2] && h[0] == h[4] && h[1] == h[3] && h[1] == h[5],
                "tripod: {h:?}"
            );
            assert_ne!(h[0], h[1], "the two tripods learned the same weights");
        }
    }
}

#[test]
fn a_trained_policy_is_checkpointed_evaluated_and_a_corrupt_checkpoint_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "ckpt.toml",
        "stand-up.toml",
        &[
            ("", "episodes = 3"),
            ("controller.ddpg", "warmup_steps = 100"),
        ],
    );
    let runs = tmp.path().join("runs");
    let trained = run_to_end(&cfg, &instance("ckpt"), &runs, Duration::from_secs(60));
    let group = trained.join("checkpoints/group-0");
    for f in [
        "actor.safetensors",
        "critic.safetensors",
        "actor_optimizer.bin",
        "critic_optimizer.bin",
    ] {
        assert!(group.join(f).is_file(), "{f} missing");
    }

    let eval = |name: &str, runs: &Path| {
        build_binaries();
        Command::new(bin_dir().join("launch"))
            .args(["--eval"])
            .arg(&trained)
            .args(["--instance", &instance(name), "--runs-dir"])
            .arg(runs)
            .current_dir(workspace())
            .output()
            .unwrap()
    };
    let eval_runs = tmp.path().join("eval");
    let out = eval("eval", &eval_runs);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dir = only_run_dir(&eval_runs);
    assert!(
        dir.file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with("stand-up-eval-")
    );
    let (header, steps) = csv(&dir.join("steps.csv"));
    assert_eq!(steps.len(), 150);
    assert!(
        header.iter().any(|h| h == "torque_L1_tibia") && header.iter().any(|h| h == "torso_height")
    );

    std::fs::write(group.join("actor.safetensors"), b"not a checkpoint").unwrap();
    let out = eval("corrupt", &tmp.path().join("eval2"));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("actor.safetensors"), "{err}");
    assert!(processes_of(&instance("corrupt")).is_empty());
    assert!(
        !tmp.path().join("eval2").exists(),
        "refused before anything is written"
    );

    // A resume of the corrupt run is refused too, and leaves its directory as it was.
    let before = tree_contents(&trained);
    let out = Command::new(bin_dir().join("launch"))
        .arg("--resume")
        .arg(&trained)
        .args(["--episodes", "4", "--instance", &instance("corrupt-resume")])
        .current_dir(workspace())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("actor.safetensors"), "{err}");
    assert!(
        tree_contents(&trained) == before,
        "the run directory changed"
    );
}

/// Every file under `dir` with its contents, sorted by path.
fn tree_contents(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut files = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for entry in std::fs::read_dir(&d).unwrap().flatten() {
            let path = entry.path();
            if path.is_dir() {
                todo.push(path);
            } else {
                files.push((path.clone(), std::fs::read(&path).unwrap()));
            }
        }
    }
    files.sort();
    files
}

#[test]
fn lockstep_learning_is_deterministic_whatever_the_wait_strategy() {
    // Independent legs read their neighbours' messages: the messages of the current step may
    // or may not have arrived when a leg acts, and must not change what it does. The step
    // budget ends the run inside its third episode (a stop the simulator hears from the
    // coordinator, not from the episode count), and the checkpoints' counters say that every
    // leader made the same updates on the same transitions up to the end.
    let tmp = tempfile::tempdir().unwrap();
    let mut logs = Vec::new();
    for (i, wait) in ["block", "yield"].iter().enumerate() {
        let cfg = config(
            tmp.path(),
            &format!("{wait}.toml"),
            "stand-up.toml",
            &[
                ("", "episodes = 3"),
                ("", "total_steps = 400"),
                ("controller", "policy = \"independent\""),
                ("controller.ddpg", "warmup_steps = 100"),
                ("stepping", &format!("wait = \"{wait}\"")),
            ],
        );
        let runs = tmp.path().join(format!("runs{i}"));
        let dir = run_to_end(
            &cfg,
            &instance(&format!("detlearn{i}")),
            &runs,
            Duration::from_secs(120),
        );
        let counters: Vec<String> = (0..6)
            .map(|g| {
                let path = dir.join(format!("checkpoints/group-{g}/counters.json"));
                std::fs::read_to_string(path).unwrap()
            })
            .collect();
        logs.push((
            std::fs::read(dir.join("episodes.csv")).unwrap(),
            std::fs::read(dir.join("steps.csv")).unwrap(),
            policy_hashes(&dir),
            counters,
        ));
    }
    assert!(
        logs[0] == logs[1],
        "the same seed learned differently with block and yield waits"
    );
}

#[test]
fn resume_continues_the_episode_count_and_the_replay_buffer() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "resume.toml",
        "stand-up.toml",
        &[
            ("", "episodes = 3"),
            ("controller", "checkpoint_every = 1"),
            ("controller.ddpg", "warmup_steps = 300"),
        ],
    );
    let runs = tmp.path().join("runs");
    let dir = run_to_end(&cfg, &instance("resume"), &runs, Duration::from_secs(60));
    let counters = |dir: &Path| -> serde_json::Value {
        serde_json::from_str(
            &std::fs::read_to_string(dir.join("checkpoints/group-0/counters.json")).unwrap(),
        )
        .unwrap()
    };
    let before = counters(&dir);

    build_binaries();
    let out = Command::new(bin_dir().join("launch"))
        .arg("--resume")
        .arg(&dir)
        .args(["--episodes", "5", "--instance", &instance("resumed")])
        .current_dir(workspace())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (header, episodes) = csv(&dir.join("episodes.csv"));
    let numbers: Vec<f64> = episodes.iter().map(|r| r[0]).collect();
    assert_eq!(numbers, vec![0.0, 1.0, 2.0, 3.0, 4.0]);
    // The summary counts the whole run, both launches.
    let summary = run_dir::read_summary(&dir).unwrap();
    assert_eq!((summary.episodes, summary.steps), (5, 5 * 150));
    assert_eq!(summary.first_episode, 3);
    let mean = header.iter().position(|h| h == "mean_return").unwrap();
    let logged = episodes.iter().map(|r| r[mean]).sum::<f64>() / 5.0;
    assert!(
        (summary.mean_return - logged).abs() < 1e-3,
        "{summary:?} vs {logged}"
    );
    let after = counters(&dir);
    // Six legs' transitions of two more episodes went into the same learner.
    let added = after["steps"].as_u64().unwrap() - before["steps"].as_u64().unwrap();
    assert!(added >= 6 * 2 * 149, "{before} → {after}");
    assert!(after["updates"].as_u64().unwrap() > before["updates"].as_u64().unwrap());
    assert_eq!(
        std::fs::read_to_string(dir.join("revision.txt"))
            .unwrap()
            .lines()
            .count(),
        2
    );

    // Nothing left to run: refused.
    let out = Command::new(bin_dir().join("launch"))
        .arg("--resume")
        .arg(&dir)
        .current_dir(workspace())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("first_episode"));
}

#[test]
fn a_policy_switch_takes_effect_at_an_episode_boundary_for_all_legs() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "switch.toml",
        "stand-up.toml",
        &[
            ("", "episodes = 400"),
            ("", "episode_steps = 50"),
            ("", "progress_every = 1"),
            ("controller.ddpg", "warmup_steps = 100"),
        ],
    );
    let name = instance("switch");
    let runs = tmp.path().join("runs");
    let mut run = Launch::start(&cfg, &name, &runs);
    run.wait_for_line("episode 2/", Duration::from_secs(60));
    let switch = ctl(&name, &["switch", "tripod"]);
    assert!(
        switch.status.success(),
        "{}",
        String::from_utf8_lossy(&switch.stderr)
    );
    let line = run.wait_for_line("policy single-leg -> tripod", Duration::from_secs(30));
    run.wait_for_line("episode 8/", Duration::from_secs(60));
    assert!(ctl(&name, &["stop"]).status.success());
    let (status, out, err) = run.wait(Duration::from_secs(30));
    assert!(status.success(), "{line}\n{out}\n{err}");

    let dir = only_run_dir(&runs);
    let text = std::fs::read_to_string(dir.join("switches.csv")).unwrap();
    let rows: Vec<&str> = text.lines().skip(1).collect();
    assert_eq!(rows.len(), 1, "{text}");
    let cells: Vec<&str> = rows[0].split(',').collect();
    assert_eq!(cells[1..], ["single-leg", "tripod"]);
    let at: usize = cells[0].parse().unwrap();
    assert!(at >= 1, "the switch cannot precede the request");
    // At an episode boundary: the episode before the switch ran its full length.
    let (header, episodes) = csv(&dir.join("episodes.csv"));
    let steps = header.iter().position(|h| h == "steps").unwrap();
    assert_eq!(episodes[at - 1][steps], 50.0);
    // The old controller was handed on, and all legs follow the tripod grouping.
    assert!(
        dir.join(format!("switches/episode-{at}/group-0/complete"))
            .is_file()
    );
    let h = policy_hashes(&dir);
    assert!(
        h[0] == h[2] && h[0] == h[4] && h[1] == h[3] && h[1] == h[5] && h[0] != h[1],
        "legs after the switch: {h:?}"
    );
    let summary = run_dir::read_summary(&dir).unwrap();
    assert_eq!(summary.policy.as_deref(), Some("tripod"));
    assert_eq!(summary.switches[0].episode, at as u64);
    // A scripted run refuses a switch.
    let scripted = config(
        tmp.path(),
        "scripted.toml",
        "stand-up-scripted.toml",
        &[("", "episodes = 10000")],
    );
    let name2 = instance("switch-scripted");
    let run = Launch::start(&scripted, &name2, &tmp.path().join("scripted"));
    run.wait_for_line("episode 1/", Duration::from_secs(30));
    let refused = ctl(&name2, &["switch", "tripod"]);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("refused"));
}

#[test]
fn the_centralized_controller_runs_in_the_coordinator_and_the_legs_relay_it() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "central.toml",
        "stand-up.toml",
        &[
            ("", "episodes = 4"),
            ("controller", "policy = \"centralized\""),
            ("controller.ddpg", "warmup_steps = 100"),
        ],
    );
    let runs = tmp.path().join("runs");
    let trained = run_to_end(&cfg, &instance("central"), &runs, Duration::from_secs(90));
    let group = trained.join("checkpoints/group-0");
    assert_eq!(
        std::fs::read_to_string(group.join("policy.txt")).unwrap(),
        "centralized"
    );
    // The coordinator's actor takes the full state (39) and commands 18 joints.
    let actor = std::fs::read(group.join("actor.safetensors")).unwrap();
    let header_len = u64::from_le_bytes(actor[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&actor[8..8 + header_len]).unwrap();
    let shapes: Vec<String> = header
        .as_object()
        .unwrap()
        .values()
        .filter_map(|t| t.get("shape"))
        .map(|s| s.to_string())
        .collect();
    assert!(shapes.contains(&"[39,64]".to_string()), "{shapes:?}");
    assert!(shapes.contains(&"[64,18]".to_string()), "{shapes:?}");
    // The legs relayed the commands: the joints moved under torque in the last episode.
    let (header, steps) = csv(&trained.join("steps.csv"));
    let tibia = header.iter().position(|h| h == "torque_R3_tibia").unwrap();
    assert!(steps.iter().any(|r| r[tibia].abs() > 0.05));
    // No leg learned: only the coordinator holds a controller.
    assert!(!trained.join("checkpoints/group-1").exists());
    for leg in ["L1", "R3"] {
        let p: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(trained.join(format!("policy-{leg}.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(p["leader"], false);
    }
}

/// Kills a client process (`ctl drive`) when dropped, also when the test fails.
struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Kills the experiment runner and every process of its instances (`x<pid>-…`) when dropped.
struct Runner(Child);

impl Drop for Runner {
    fn drop(&mut self) {
        let prefix = format!("x{}-", self.0.id());
        let _ = self.0.kill();
        let _ = self.0.wait();
        for entry in std::fs::read_dir("/proc").unwrap().flatten() {
            let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
                continue;
            };
            if let Ok(cmdline) = std::fs::read(entry.path().join("cmdline"))
                && cmdline
                    .split(|b| *b == 0)
                    .any(|a| a.starts_with(prefix.as_bytes()))
            {
                unsafe { libc::kill(pid, libc::SIGKILL) };
            }
        }
    }
}

/// Runs `experiment ARG` (a file or a directory) into `out`, `jobs` trainings at once, to its
/// end; its stdout.
fn run_experiment(arg: &Path, out: &Path, jobs: u32) -> String {
    let mut runner = Runner(
        Command::new(bin_dir().join("experiment"))
            .arg(arg)
            .args(["--jobs", &jobs.to_string(), "--out"])
            .arg(out)
            .current_dir(workspace())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let start = Instant::now();
    let status = loop {
        if let Some(s) = runner.0.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "experiment still running"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stdout = String::new();
    std::io::Read::read_to_string(runner.0.stdout.as_mut().unwrap(), &mut stdout).unwrap();
    assert!(status.success(), "{stdout}");
    stdout
}

/// An experiment continued (`experiment DIR`) runs the latency-study evaluations a finished
/// training lacks, and trains nothing again.
#[test]
fn a_continued_experiment_runs_the_study_evaluations_it_lacks() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("tiny-study.toml");
    std::fs::write(
        &file,
        format!(
            "name = \"tiny-study\"\nbase = \"{}\"\nepisodes = 2\nepisode_steps = 20\n\
             [[training]]\nname = \"one\"\npolicy = \"single-leg\"\nseed = 1\n\
             [study]\ndelays = [0, 2]\nscopes = [\"all\"]\n",
            workspace().join("configs/stand-up.toml").display()
        ),
    )
    .unwrap();
    build_binaries();
    let out = tmp.path().join("out");
    run_experiment(&file, &out, 1);
    let dir = only_run_dir(&out);
    let rows = || std::fs::read_to_string(dir.join("study.csv")).unwrap();
    let before = rows();
    assert_eq!(before.lines().count(), 3, "{before}");
    assert!(!before.contains("not run"), "{before}");
    let trained = |d: &Path| std::fs::read_dir(d).unwrap().count();
    let entries = trained(&dir.join("one"));
    // The study's evaluation under `all-d2` is lost (an interrupted sitting, say).
    std::fs::remove_dir_all(dir.join("one/study/all-d2")).unwrap();
    run_experiment(&dir, &out, 1);
    assert!(dir.join("one/study/all-d2").is_dir());
    let after = rows();
    assert_eq!(
        after, before,
        "the lost evaluation ran again, as it ran first"
    );
    assert_eq!(trained(&dir.join("one")), entries, "nothing trained again");
    assert!(!dir.join("one.unfinished-1").exists());
}

#[test]
fn the_experiment_runner_reports_the_paper_measures_from_the_logs_with_figures() {
    let tmp = tempfile::tempdir().unwrap();
    let base = workspace().join("configs/stand-up.toml");
    let file = tmp.path().join("tiny.toml");
    let trainings = "[[training]]\nname = \"one\"\npolicy = \"single-leg\"\nseed = 1\n\
                     paper = { mean = 0.323, sd = 0.271 }\n\
                     [[training]]\nname = \"two\"\npolicy = \"tripod\"\nseed = 2\n\
                     [[training]]\nname = \"three\"\npolicy = \"tripod\"\nseed = 2\nfrom = \"two\"\n";
    std::fs::write(
        &file,
        format!(
            "name = \"tiny\"\nbase = \"{}\"\nepisodes = 3\nepisode_steps = 20\n{trainings}",
            base.display()
        ),
    )
    .unwrap();
    build_binaries();
    let out = tmp.path().join("out");
    let stdout = run_experiment(&file, &out, 2);
    assert!(stdout.contains("| one | single-leg | 1 |"), "{stdout}");
    let dir = only_run_dir(&out);
    let table = std::fs::read_to_string(dir.join("table.md")).unwrap();
    for name in ["one", "two"] {
        let training = dir.join(name);
        let run = std::fs::read_dir(&training)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .find(|p| p.join("episodes.csv").is_file())
            .unwrap();
        // The table's mean and SD are those of every logged step reward.
        let text = std::fs::read_to_string(run.join("rewards.csv")).unwrap();
        let values: Vec<f64> = text
            .lines()
            .skip(1)
            .flat_map(|l| l.split(',').skip(1).map(|v| v.parse::<f64>().unwrap()))
            .collect();
        assert_eq!(values.len(), 3 * 20);
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        // The sample SD (n − 1), the one denominator of every report (experiment::stats).
        let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>()
            / (values.len() - 1) as f64)
            .sqrt();
        let row = table
            .lines()
            .find(|l| l.starts_with(&format!("| {name} |")))
            .unwrap();
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        assert_eq!(cells[4], format!("{mean:.3}"), "{row}");
        assert_eq!(cells[5], format!("{sd:.3}"), "{row}");
        for fig in [
            "fig3-reward-heatmap.png",
            "fig3-reward-heatmap.svg",
            "fig4-evaluation.png",
        ] {
            assert!(run.join(fig).is_file(), "{name}: {fig} missing");
        }
        // Fig. 4 comes from a greedy evaluation run of the trained controller.
        assert!(training.join("eval").read_dir().unwrap().count() == 1);
    }
    assert!(table.contains("| 0.323 | 0.2710 |"), "{table}");
    // A curriculum's stage waited for the training it starts from (two jobs at once) and
    // resumed from that one's run.
    let run_of = |name: &str| {
        (std::fs::read_dir(dir.join(name)).unwrap().flatten())
            .map(|e| e.path())
            .find(|p| p.join("episodes.csv").is_file())
            .unwrap()
    };
    let config = shared::RunConfig::load(&run_of("three").join("config.toml")).unwrap();
    let two = std::fs::canonicalize(run_of("two")).unwrap();
    assert_eq!(config.controller.resume.as_deref(), Some(two.as_path()));
    assert!(table.lines().any(|l| l.starts_with("| three |")), "{table}");
    for fig in [
        "curves-single-leg.png",
        "curves-tripod.png",
        "curves-policies.png",
    ] {
        assert!(dir.join(fig).is_file(), "{fig} missing");
    }

    // A bad file is refused before anything runs, naming the entry.
    std::fs::write(
        &file,
        format!(
            "name = \"tiny\"\nbase = \"{}\"\nepisodes = 3\nepisode_steps = 20\n\
             [[training]]\nname = \"bad\"\npolicy = \"octopod\"\nseed = 1\n",
            base.display()
        ),
    )
    .unwrap();
    let refused = Command::new(bin_dir().join("experiment"))
        .arg(&file)
        .output()
        .unwrap();
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        err.contains("training[0] `bad`: unknown policy `octopod`"),
        "{err}"
    );
}
