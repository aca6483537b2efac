//! Rough ground and a lost leg in the real processes: a short recorded walk of the scripted
//! tripod on a heightfield with L1 limp finishes, and its recording shows both (the limp leg's
//! servos give no torque while the others work; the first state stands where the simulator
//! puts the robot on that ground, not on flat ground).

use e2e_tests::{config, instance, run_to_end};
use shared::bus_log;
use shared::{JOINTS_PER_LEG, Leg, RunConfig, run_dir};
use std::time::Duration;

#[test]
fn a_recorded_walk_on_rough_ground_with_a_limp_leg_finishes_and_its_recording_shows_both() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "rough.toml",
        "walk.toml",
        &[
            ("", "episodes = 1"),
            ("", "episode_steps = 100"),
            ("", "record = \"all\""),
            ("terrain", "kind = \"heightfield\""),
            ("terrain", "amplitude_m = 0.02"),
            ("terrain", "seed = 3"),
            ("faults.L1", "mode = \"limp\""),
        ],
    );
    let runs = tmp.path().join("runs");
    let run = run_to_end(&cfg, &instance("rough"), &runs, Duration::from_secs(90));
    let config = RunConfig::load(&run.join(run_dir::CONFIG)).unwrap();
    assert_eq!(config.faults.len(), 1, "the run recorded its fault");
    let episode = bus_log::read_episode(&run.join(run_dir::BUS_LOG), Some(0)).unwrap();
    assert_eq!(episode.states.len(), 101);

    // The limp leg: no torque on its joints in any state; the others drive theirs.
    let l1 = Leg::L1.index() * JOINTS_PER_LEG..(Leg::L1.index() + 1) * JOINTS_PER_LEG;
    for s in &episode.states {
        assert!(
            s.joint_torque[l1.clone()].iter().all(|&t| t == 0.0),
            "{:?}",
            s.joint_torque
        );
    }
    let others_work = (episode.states.iter()).any(|s| {
        s.joint_torque[JOINTS_PER_LEG..]
            .iter()
            .any(|&t| t.abs() > 1e-3)
    });
    assert!(others_work, "the sound legs' servos give torque");

    // The ground: the first state is the simulator's reset on this heightfield.
    let model = sim_server::RobotModel::phantomx().unwrap();
    let reset_on = |grid| {
        let mut s =
            sim_server::Simulation::new(config.sim.clone(), model.clone()).with_terrain(grid);
        s.reset(
            config.episode.initial_pose,
            config.episode.perturbation,
            config.seed,
        );
        s.sensors().torso_position[2]
    };
    let rough = reset_on(config.terrain.grid());
    let flat = reset_on(None);
    let first = episode.states[0].torso_position[2];
    assert_eq!(
        first, rough,
        "the recorded start is the reset on the heightfield"
    );
    assert!(
        rough > flat + 0.005,
        "on 2 cm bumps the robot starts higher ({rough} m) than on flat ground ({flat} m)"
    );
}
