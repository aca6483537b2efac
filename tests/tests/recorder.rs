//! End-to-end tests of the flight recorder (`record`) and of `replay leg`: each launches the
//! real processes on an instance named for the test; a guard stops them all when it ends.

use e2e_tests::*;
use shared::bus_log::{self, Kind, Message};
use std::ffi::OsStr;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

const STEPS: u64 = 40;

/// A short tripod training (leaders learn from their members' transitions and publish weights).
fn tripod(dir: &Path, record: &str, episodes: u64) -> std::path::PathBuf {
    let record = format!("record = \"{record}\"");
    let episodes = format!("episodes = {episodes}");
    let steps = format!("episode_steps = {STEPS}");
    config(
        dir,
        "tripod.toml",
        "stand-up.toml",
        &[
            ("", &record),
            ("", &episodes),
            ("", &steps),
            ("controller", "policy = \"tripod\""),
            ("controller.ddpg", "hidden = 16"),
            ("controller.ddpg", "batch_size = 16"),
            ("controller.ddpg", "warmup_steps = 30"),
        ],
    )
}

fn replay(run: &Path, leg: &str, episode: Option<u64>) -> (i32, String, String) {
    let mut command = Command::new(bin_dir().join("replay"));
    command.args(["leg"]).arg(run).args(["--leg", leg]);
    if let Some(e) = episode {
        command.args(["--episode", &e.to_string()]);
    }
    let out = command.output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The simulator's task, fed each step's recorded commands and info, publishes the recorded
/// states bit for bit (all but the wall-clock fields: send stamps and transport latency).
fn sim_states_follow_from_the_recorded_commands_and_infos(dir: &Path, log: &bus_log::BusLog) {
    use shared::Step;
    use shared::clock::Monotonic;
    use sim_server::task::{SimInput, SimOutput, SimTask};
    use std::collections::BTreeMap;
    let config = shared::RunConfig::load(&dir.join(shared::run_dir::CONFIG)).unwrap();
    let mut task = SimTask::new(&config, sim_server::RobotModel::load(None).unwrap()).unwrap();
    let mut states = BTreeMap::new();
    let mut inputs: BTreeMap<(u64, u64), Vec<(Monotonic, SimInput)>> = BTreeMap::new();
    for r in &log.records {
        let at = r.received;
        match r.message {
            Message::State(s) => {
                states.insert((s.episode, s.stamp.step), s);
            }
            Message::Command(command) => {
                let key = (command.episode, command.stamp.step);
                inputs
                    .entry(key)
                    .or_default()
                    .push((at, SimInput::Command(command)));
            }
            Message::Info(info) => {
                let key = (info.episode, info.stamp.step);
                inputs
                    .entry(key)
                    .or_default()
                    .push((at, SimInput::StepInfo(info)));
            }
            _ => {}
        }
    }
    let comparable = |mut s: shared::messages::BodyState| {
        s.stamp.sent = shared::clock::Monotonic::ZERO;
        s.command_latency_us = [0.0; 6];
        s
    };
    assert!(task.start(Monotonic::ZERO).unwrap().publish);
    let mut published = vec![comparable(task.publish(Monotonic::ZERO))];
    let mut out = SimOutput::default();
    for step_inputs in inputs.values() {
        for (at, input) in step_inputs {
            task.step(*at, input, &mut out).unwrap();
            if out.publish {
                published.push(comparable(task.publish(Monotonic::ZERO)));
            }
        }
    }
    let recorded: Vec<_> = states.into_values().map(comparable).collect();
    assert_eq!(published.len(), recorded.len());
    for (p, r) in published.iter().zip(&recorded) {
        assert_eq!(p, r, "episode {} step {}", r.episode, r.stamp.step);
    }
}

fn counts(log: &bus_log::BusLog) -> [usize; 5] {
    [
        Kind::State,
        Kind::Info,
        Kind::Command,
        Kind::Neighbour,
        Kind::Transition,
    ]
    .map(|k| log.count(k))
}

#[test]
fn a_recorded_run_holds_exactly_its_episodes_messages_and_its_legs_replay_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    let dir = run_to_end(
        &tripod(tmp.path(), "all", 3),
        &instance("record-all"),
        &runs,
        Duration::from_secs(60),
    );
    let log = bus_log::read(&dir.join("bus.log")).unwrap();
    assert_eq!(log.truncated, None);
    // Per episode: states and infos of steps 0..=40, a command and a message per leg and
    // state, and from each of the four members a transition per step after the first.
    let states = 3 * (STEPS as usize + 1);
    assert_eq!(
        counts(&log),
        [
            states,
            states,
            6 * states,
            6 * states,
            4 * 3 * STEPS as usize
        ]
    );
    assert!(log.count(Kind::Weights) > 0);
    assert_eq!(log.episodes(), [0, 1, 2]);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("recording.json")).unwrap())
            .unwrap();
    assert_eq!(summary["gaps"], serde_json::json!({}), "{summary}");
    assert_eq!(summary["records"]["command"], 6 * states, "{summary}");

    sim_states_follow_from_the_recorded_commands_and_infos(&dir, &log);

    // A leader (L1 leads L1 R2 L3) and a member (R3, of L2's group).
    for leg in ["L1", "R3"] {
        let (code, out, err) = replay(&dir, leg, None);
        assert_eq!(code, 0, "{leg}: {out}\n{err}");
        assert!(
            out.contains(&format!("identical over {states} steps")),
            "{out}"
        );
    }

    // One command of L2 changed in the log: the replay names that step.
    let mut tampered = bus_log::read(&dir.join("bus.log")).unwrap();
    let target = tampered
        .records
        .iter_mut()
        .find_map(|r| match &mut r.message {
            Message::Command(c) if c.leg == 1 && c.episode == 1 && c.stamp.step == 17 => Some(c),
            _ => None,
        })
        .expect("L2's command of episode 1 step 17");
    target.command[2] = f32::from_bits(target.command[2].to_bits() ^ 1);
    let mut w = bus_log::LogWriter::create(&dir.join("bus.log")).unwrap();
    for r in &tampered.records {
        w.write(r).unwrap();
    }
    w.flush().unwrap();
    let (code, _, err) = replay(&dir, "L2", None);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("episode 1 step 17: the command differs"),
        "{err}"
    );
    let (code, out, err) = replay(&dir, "L2", Some(0));
    assert_eq!(code, 0, "before the change it replays: {out}\n{err}");
}

#[test]
fn every_nth_episode_is_recorded_and_a_learning_leg_needs_the_episodes_before_it() {
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    let dir = run_to_end(
        &tripod(tmp.path(), "every-2", 3),
        &instance("record-every"),
        &runs,
        Duration::from_secs(60),
    );
    let log = bus_log::read(&dir.join("bus.log")).unwrap();
    assert_eq!(log.episodes(), [0, 2]);
    let states = 2 * (STEPS as usize + 1);
    assert_eq!(
        counts(&log),
        [
            states,
            states,
            6 * states,
            6 * states,
            4 * 2 * STEPS as usize
        ]
    );
    assert!(
        log.records
            .iter()
            .all(|r| r.message.episode().is_none_or(|e| e != 1))
    );
    let (code, out, err) = replay(&dir, "R2", Some(0));
    assert_eq!(code, 0, "{out}\n{err}");
    let (code, _, err) = replay(&dir, "R2", Some(2));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("episode 1 is not in the bus log"), "{err}");

    // An evaluation learns nothing: any recorded episode replays on its own.
    let eval_runs = tmp.path().join("eval");
    let mut eval = Launch::start_with(
        &[
            OsStr::new("--eval"),
            dir.as_os_str(),
            OsStr::new("--eval-episodes"),
            OsStr::new("2"),
            OsStr::new("--record"),
            OsStr::new("evaluation"),
        ],
        &instance("record-eval"),
        &eval_runs,
    );
    let (status, out, err) = eval.wait(Duration::from_secs(60));
    assert!(status.success(), "{out}\n{err}");
    let eval_dir = only_run_dir(&eval_runs);
    assert_eq!(
        bus_log::read(&eval_dir.join("bus.log")).unwrap().episodes(),
        [0, 1]
    );
    let (code, out, err) = replay(&eval_dir, "L3", Some(1));
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(out.contains("of episode 1:"), "{out}");
}

#[test]
fn without_recording_there_is_no_recorder_and_no_log() {
    let tmp = tempfile::tempdir().unwrap();
    // A training told to record evaluations only records nothing.
    let cfg = tripod(tmp.path(), "evaluation", 1);
    let runs = tmp.path().join("runs");
    let dir = run_to_end(
        &cfg,
        &instance("record-off"),
        &runs,
        Duration::from_secs(60),
    );
    let processes = std::fs::read_to_string(dir.join("processes.json")).unwrap();
    assert!(!processes.contains("recorder"), "{processes}");
    assert!(processes.contains("coordinator"), "{processes}");
    assert!(!dir.join("bus.log").exists());
    assert!(!dir.join("recording.json").exists());
    let (code, _, err) = replay(&dir, "L1", None);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("recorded nothing"), "{err}");
}

#[test]
fn a_killed_recorder_is_named_and_what_it_wrote_reads_back() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "long.toml",
        "stand-up-scripted.toml",
        &[("", "episodes = 10000"), ("", "record = \"all\"")],
    );
    let name = instance("record-kill");
    let runs = tmp.path().join("runs");
    let mut run = Launch::start(&cfg, &name, &runs);
    run.wait_for_line("episode 3/", Duration::from_secs(30));
    let dir = only_run_dir(&runs);
    let pids: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("processes.json")).unwrap())
            .unwrap();
    let pid = pids["recorder"].as_u64().expect("a recorder") as i32;
    // SAFETY: the recorder of this test's instance.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let (status, _, err) = run.wait(Duration::from_secs(10));
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!(
            "recorder (pid {pid}) was killed by signal 9 (SIGKILL)"
        )),
        "{err}"
    );
    // Whole episodes were flushed as they ended: at least the first two read back intact.
    let log = bus_log::read(&dir.join("bus.log")).unwrap();
    let steps = |e: u64| {
        log.records
            .iter()
            .filter(|r| matches!(&r.message, Message::State(s) if s.episode == e))
            .count()
    };
    assert_eq!((steps(0), steps(1)), (151, 151));
    match log.truncated {
        // Killed mid-record: the partial tail is named, after the whole records.
        Some((offset, len)) => assert!(len > 0 && offset > 0, "{:?}", log.truncated),
        // Killed between records: the file read to its end as whole records.
        None => assert!(log.records.len() >= 2 * 151),
    }
    wait_until_gone(&name, Duration::from_secs(10));
}
