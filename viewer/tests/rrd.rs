//! An episode of a bus log converted to `.rrd` and read back with rerun's own decoder: the
//! entities of the robot, its feet and its time series are there, with one frame per state;
//! from a constructed log, and from a run the recorder recorded.

use shared::bus_log::{LogWriter, Message, Record};
use shared::messages::{BodyState, Stamp, StepInfo};
use shared::{RunConfig, run_dir};
use std::collections::BTreeMap;
use std::path::Path;

const STEPS: u64 = 12;

/// A run directory holding a config and a log of two episodes (the second has `STEPS` states).
fn recorded_run(dir: &Path) {
    recorded_run_of(dir, &RunConfig::default());
}

fn recorded_run_of(dir: &Path, config: &RunConfig) {
    std::fs::write(dir.join(run_dir::CONFIG), config.to_toml()).unwrap();
    let mut log = LogWriter::create(&dir.join(run_dir::BUS_LOG)).unwrap();
    let mut seq = 0;
    for (episode, steps) in [(0, 3), (1, STEPS)] {
        for step in 0..steps {
            let mut s = BodyState {
                stamp: Stamp::unsent(step),
                seq,
                episode,
                sim_time: shared::clock::SimTime::from_secs(step as f64 * 0.02),
                torso_position: [0.001 * step as f32, 0.0, 0.1],
                torso_quaternion: [0.0, 0.0, 0.0, 1.0],
                // No command has acted yet in any of these states.
                command_age_steps: [u32::MAX; 6],
                ..BodyState::default()
            };
            s.foot_contact[2] = 1;
            s.foot_force[2] = 3.0;
            s.joint_angle[4] = 0.02 * step as f32;
            let info = StepInfo {
                stamp: s.stamp,
                episode,
                reward: [0.1; 6],
                ..StepInfo::default()
            };
            for message in [Message::State(s), Message::Info(info)] {
                log.write(&Record {
                    received: shared::clock::Monotonic::from_ns(seq),
                    message,
                })
                .unwrap();
            }
            seq += 1;
        }
    }
    log.flush().unwrap();
}

fn rows_per_entity(rrd: &Path) -> BTreeMap<String, usize> {
    viewer::rows_per_entity(rrd).unwrap()
}

#[test]
fn an_episode_converts_to_an_rrd_that_rerun_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    recorded_run(dir.path());
    let written = viewer::write_rrd(dir.path(), None, None).unwrap();
    assert_eq!(written.episode, 1, "the last episode by default");
    assert_eq!(written.frames, STEPS as usize);
    assert_eq!(written.path, dir.path().join("episode-1.rrd"));
    let rows = rows_per_entity(&written.path);
    let model = robot::RobotModel::phantomx().unwrap();
    assert_eq!(model.links.len(), 19);
    for link in &model.links {
        let pose = format!("/robot/{}", link.name);
        assert_eq!(rows.get(&pose), Some(&(STEPS as usize)), "{pose}: {rows:?}");
        let shape = format!("/robot/{}/shape_0", link.name);
        assert_eq!(rows.get(&shape), Some(&0), "{shape} is static: {rows:?}");
    }
    for series in [
        "/world/feet",
        "/world/foot_forces",
        "/world/torso_path",
        "/plots/torso_height",
        "/plots/forward_speed",
        "/plots/reward/L1",
        "/plots/joint_angle/L2_femur",
        "/plots/joint_torque/R3_tibia",
    ] {
        assert_eq!(
            rows.get(series),
            Some(&(STEPS as usize)),
            "{series}: {rows:?}"
        );
    }
    // No command had acted: no latency to plot.
    assert!(!rows.contains_key("/plots/command_latency_us/L1"));

    let e = viewer::write_rrd(dir.path(), Some(7), None).unwrap_err();
    assert!(e.to_string().contains("episode 7 is not in the log"), "{e}");
}

#[test]
fn a_recorded_run_converts_with_a_frame_per_state() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = e2e_tests::config(
        tmp.path(),
        "walk.toml",
        "walk.toml",
        &[("", "episodes = 2"), ("", "record = \"all\"")],
    );
    let runs = tmp.path().join("runs");
    let name = e2e_tests::instance("rrd");
    let dir = e2e_tests::run_to_end(&cfg, &name, &runs, std::time::Duration::from_secs(60));
    let config = RunConfig::load(&dir.join(run_dir::CONFIG)).unwrap();
    let written = viewer::write_rrd(&dir, Some(0), None).unwrap();
    let states = config.episode_steps as usize + 1;
    assert_eq!(written.frames, states);
    let rows = rows_per_entity(&written.path);
    assert_eq!(rows.get("/robot/base_link"), Some(&states), "{rows:?}");
    assert_eq!(
        rows.get("/plots/command_latency_us/R2"),
        Some(&(states - 1))
    );
    assert!(rows.len() > 19 + 6 + 2 * 18, "{} entities", rows.len());
}

#[test]
fn rough_ground_and_faulty_legs_are_in_the_recording() {
    use shared::scenario::{FaultConfig, FaultMode, TerrainKind};
    let dir = tempfile::tempdir().unwrap();
    let mut config = RunConfig::default();
    config.terrain.kind = TerrainKind::Heightfield;
    config.terrain.amplitude_m = 0.02;
    for (leg, mode) in [("L1", FaultMode::Limp), ("R2", FaultMode::Removed)] {
        let fault = FaultConfig {
            mode,
            torque_scale: None,
            at_step: 0,
        };
        config.faults.insert(leg.into(), fault);
    }
    recorded_run_of(dir.path(), &config);
    let written = viewer::write_rrd(dir.path(), None, None).unwrap();
    let rows = rows_per_entity(&written.path);
    assert_eq!(
        rows.get("/faults"),
        Some(&0),
        "the faults, in words: {rows:?}"
    );
    assert_eq!(rows.get("/world/ground"), Some(&0));
    let model = robot::RobotModel::phantomx().unwrap();
    let link_of = |joint: usize| &model.links[model.joints[joint].child].name;
    let (l1_tibia, r2_tibia) = (link_of(2), link_of(shared::Leg::R2.index() * 3 + 2));
    assert!(
        rows.contains_key(&format!("/robot/{l1_tibia}/shape_0")),
        "a limp leg is drawn"
    );
    assert!(
        !rows.contains_key(&format!("/robot/{r2_tibia}/shape_0")),
        "a removed leg is not: {rows:?}"
    );
    // Without a fault there are no words for one.
    let flat = tempfile::tempdir().unwrap();
    recorded_run(flat.path());
    let rows = rows_per_entity(&viewer::write_rrd(flat.path(), None, None).unwrap().path);
    assert!(!rows.contains_key("/faults"));
}
