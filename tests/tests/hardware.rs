//! The robot path end to end, against `dxl-emulator`: `launch` starts `servo-bus` in
//! sim-server's place when the config has `[hardware]`, and the six leg processes and the
//! coordinator run unchanged, scripted and learned; every way a run ends (its end, `ctl stop`,
//! Ctrl-C, a killed leg, a hung leg) ends with torque off on all 18 servos.
#![allow(clippy::too_many_lines)]

use e2e_tests::*;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// A running emulator: stopped when dropped, also when the test fails.
struct Emulator {
    child: Child,
    link: PathBuf,
    report: PathBuf,
    /// One robot run at a time: the bus runs with the shipped reply timeout (3 ms), which a
    /// real AX-12A meets by far and so must the emulator; five launches of nine processes
    /// with their emulators beside each other on two cores would test the machine's
    /// scheduler instead. Declared last, so the turn passes on after the emulator is gone.
    _turn: std::sync::MutexGuard<'static, ()>,
}

static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

impl Emulator {
    fn start(dir: &Path, args: &[&str]) -> Emulator {
        build_binaries();
        // A test that failed holding the turn poisons it; the next test still takes it.
        let turn = ONE_AT_A_TIME
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let link = dir.join("dxl");
        let report = dir.join("emulator.json");
        let child = Command::new(bin_dir().join("dxl-emulator"))
            .arg("--link")
            .arg(&link)
            .arg("--report")
            .arg(&report)
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start dxl-emulator");
        // Stopped when dropped, also if it never comes up.
        let emulator = Emulator {
            child,
            link,
            report,
            _turn: turn,
        };
        wait_for_file(&emulator.link, Duration::from_secs(10));
        emulator
    }

    /// The `[hardware]` lines of a config for this emulator.
    fn hardware(&self) -> Vec<(&'static str, String)> {
        vec![
            ("hardware", "kind = \"dynamixel\"".into()),
            ("hardware", format!("port = \"{}\"", self.link.display())),
            ("hardware", "pose_speed = 3.0".into()),
            ("hardware", "torque_limit = 0.9".into()),
            // Generous where the shipped values (3 ms, 100 ms) are about the machine: these
            // tests are about how a run on the robot ends, and a busy machine of two cores can
            // leave the emulator or the nine processes unscheduled for longer than that (seen
            // beside two busy loops: no reply for 60 ms, no command for 450 ms). The shipped
            // timings have tests of their own, one emulator at a time and nothing beside it
            // (dxl-emulator/tests/emulator.rs), and `scripts/reliability --robot`.
            ("hardware", "reply_timeout_ms = 50.0".into()),
            ("hardware", "command_timeout_ms = 1000".into()),
        ]
    }

    fn stop(mut self) -> serde_json::Value {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        assert!(self.child.wait().unwrap().success());
        serde_json::from_str(&std::fs::read_to_string(&self.report).unwrap()).unwrap()
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn robot_config(dir: &Path, emulator: &Emulator, base: &str, extra: &[(&str, &str)]) -> PathBuf {
    let hardware = emulator.hardware();
    let mut changes: Vec<(&str, &str)> = hardware.iter().map(|(t, l)| (*t, l.as_str())).collect();
    changes.push(("stepping", "mode = \"real-time\""));
    changes.extend_from_slice(extra);
    config(dir, "robot.toml", base, &changes)
}

fn torque_off_everywhere(report: &serde_json::Value) {
    let servos = report["servos"].as_array().unwrap();
    assert_eq!(servos.len(), 18);
    for s in servos {
        assert_eq!(s["torque_enabled"], false, "{s}");
        let changes = s["torque_changes"].as_array().unwrap();
        assert!(changes.len() >= 2, "torque went on and off: {s}");
    }
}

#[test]
fn a_scripted_stand_up_runs_on_the_emulated_robot_and_ends_in_torque_off() {
    let tmp = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(tmp.path(), &[]);
    let cfg = robot_config(
        tmp.path(),
        &emulator,
        "stand-up-scripted.toml",
        &[("", "episodes = 2"), ("", "episode_steps = 100")],
    );
    let check = Command::new(bin_dir().join("launch"))
        .arg(&cfg)
        .arg("--check")
        .current_dir(workspace())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&check.stdout);
    assert!(check.status.success(), "{text}");
    assert!(
        text.contains("18 servos answered; torque was not enabled"),
        "{text}"
    );

    let runs = tmp.path().join("runs");
    let run = run_to_end(
        &cfg,
        &instance("robot-scripted"),
        &runs,
        Duration::from_secs(90),
    );
    let report = emulator.stop();
    torque_off_everywhere(&report);
    for s in report["servos"].as_array().unwrap() {
        assert_eq!(
            s["torque_limit_at_enable"], 921,
            "set before torque on: {s}"
        );
    }
    // The robot stood, and the servo bus's estimate of its height is the simulated truth.
    let truth = report["torso_height_powered_m"].as_f64().unwrap();
    let (header, rows) = csv(&run.join("episodes.csv"));
    let at = header
        .iter()
        .position(|h| h == "final_torso_height")
        .unwrap();
    let estimate = rows.last().unwrap()[at];
    assert!(truth > 0.09, "the emulated robot stood up: {truth} m");
    assert!(
        (estimate - truth).abs() < 0.005,
        "estimated {estimate} m, truly {truth} m"
    );
    let bus: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("servo-bus.json")).unwrap())
            .unwrap();
    // Two episodes, each ended once, however late the coordinator's word came; the robot
    // stepped exactly 100 in each.
    let col = header.iter().position(|h| h == "episode").unwrap();
    let episodes: Vec<f64> = rows.iter().map(|r| r[col]).collect();
    assert_eq!(episodes, [0.0, 1.0], "episodes.csv");
    assert_eq!(bus["steps"], 200, "{bus}");
    assert_eq!(bus["bus_us_per_step"]["count"], 200, "{bus}");
    assert_eq!(bus["held_steps"], 0, "{bus}");
    assert!(bus["end"].as_str().unwrap().contains("torque off"), "{bus}");
    // Every step's state was answered by the six legs' commands (measured, not bounded: how
    // long that takes is `servo-bus bench`'s to say).
    assert!(
        bus["state_to_command_us"]["count"].as_u64().unwrap() > 0,
        "{bus}"
    );
}

#[test]
fn a_learned_stand_up_trained_in_simulation_runs_on_the_emulated_robot() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "learn.toml",
        "stand-up.toml",
        &[
            ("", "episodes = 3"),
            ("", "episode_steps = 100"),
            ("controller.ddpg", "warmup_steps = 100"),
        ],
    );
    let trained = run_to_end(
        &cfg,
        &instance("robot-train"),
        &tmp.path().join("train"),
        Duration::from_secs(90),
    );
    let emulator = Emulator::start(tmp.path(), &[]);
    let lines: Vec<String> = std::iter::once("[hardware]".to_string())
        .chain(emulator.hardware().into_iter().map(|(_, l)| l))
        .collect();
    let with = tmp.path().join("robot.toml");
    std::fs::write(&with, lines.join("\n") + "\n").unwrap();
    let runs = tmp.path().join("eval");
    let name = instance("robot-eval");
    let mut eval = Launch::start_with(
        &[
            "--eval".as_ref(),
            trained.as_os_str(),
            "--eval-with".as_ref(),
            with.as_os_str(),
        ],
        &name,
        &runs,
    );
    let (status, out, err) = eval.wait(Duration::from_secs(90));
    assert!(status.success(), "{out}\n{err}");
    let run = only_run_dir(&runs);
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("[hardware]"), "{config}");
    let (_, rows) = csv(&run.join("episodes.csv"));
    assert_eq!(rows.len(), 1);
    let report = emulator.stop();
    torque_off_everywhere(&report);
    assert!(
        report["instructions"]["SYNC_WRITE"].as_u64().unwrap() > 90,
        "{report}"
    );
}

/// The pid of `who` (as the launcher names it) in the only run of `runs`, once it is running.
fn pid_of(runs: &Path, who: &str) -> i32 {
    let dir = only_run_dir(runs);
    let text = std::fs::read_to_string(dir.join("processes.json")).unwrap();
    let pids: serde_json::Value = serde_json::from_str(&text).unwrap();
    pids[who]
        .as_i64()
        .unwrap_or_else(|| panic!("no {who} in {pids}")) as i32
}

/// How a test ends a run: with the launcher, the run's directory.
type Ending = dyn Fn(&Launch, &Path);

#[test]
fn every_way_a_run_on_the_robot_ends_turns_torque_off() {
    let tmp = tempfile::tempdir().unwrap();
    let endings: [(&str, &Ending); 4] = [
        ("ctl-stop", &|run, _| {
            assert!(ctl(&run.instance, &["stop"]).status.success());
        }),
        ("sigint", &|run, _| {
            // SAFETY: signalling the test's own launcher.
            unsafe { libc::kill(run.child.id() as i32, libc::SIGINT) };
        }),
        ("killed-leg", &|_, runs| {
            // SAFETY: a process of this test's instance.
            unsafe { libc::kill(pid_of(runs, "leg-agent L2"), libc::SIGKILL) };
        }),
        ("hung-leg", &|_, runs| {
            // A stopped leg is not dead: the dead-man holds, then turns torque off.
            // SAFETY: a process of this test's instance.
            unsafe { libc::kill(pid_of(runs, "leg-agent R3"), libc::SIGSTOP) };
        }),
    ];
    for (ending, end) in endings {
        let dir = tmp.path().join(ending);
        std::fs::create_dir_all(&dir).unwrap();
        let emulator = Emulator::start(&dir, &[]);
        let cfg = robot_config(
            &dir,
            &emulator,
            "stand-up-scripted.toml",
            &[("", "episodes = 10000")],
        );
        let runs = dir.join("runs");
        let mut run = Launch::start(&cfg, &instance(&format!("robot-{ending}")), &runs);
        run.wait_for_line("running 10000 episodes", Duration::from_secs(30));
        // The robot is under the legs' control: its steps are counted.
        wait_for_step(&run.instance, 25, Duration::from_secs(30));
        end(&run, &runs);
        let (status, out, err) = run.wait(Duration::from_secs(30));
        match ending {
            "ctl-stop" => assert!(status.success(), "{ending}: {out}\n{err}"),
            // The launcher's exit status for an interrupted run.
            "sigint" => assert_eq!(status.code(), Some(130), "{ending}: {out}\n{err}"),
            "killed-leg" => assert!(
                !status.success() && err.contains("leg-agent L2"),
                "{ending}: {out}\n{err}"
            ),
            "hung-leg" => assert!(
                !status.success() && err.contains("dead-man") && err.contains("R3"),
                "{ending}: {out}\n{err}"
            ),
            other => unreachable!("{other}"),
        }
        drop(run);
        let report = emulator.stop();
        torque_off_everywhere(&report);
    }
}

#[test]
fn a_servo_that_overheats_during_a_run_stops_it_named_with_torque_off() {
    let tmp = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(tmp.path(), &["--overheat", "5:4"]);
    let cfg = robot_config(
        tmp.path(),
        &emulator,
        "stand-up-scripted.toml",
        &[("", "episodes = 10000")],
    );
    let mut run = Launch::start(&cfg, &instance("robot-overheat"), &tmp.path().join("runs"));
    let (status, out, err) = run.wait(Duration::from_secs(60));
    assert!(!status.success(), "{out}\n{err}");
    assert!(
        err.contains("servo 5 (R1_tibia) said overheating (status error 0x04) to READ_DATA"),
        "{out}\n{err}"
    );
    assert!(
        err.contains("servo-bus") && err.contains("stopping the others"),
        "{err}"
    );
    drop(run);
    torque_off_everywhere(&emulator.stop());
}

/// A walk on the emulated robot, judged by the emulator's simulated truth, not by the servo
/// bus's estimate: the scripted tripod gait (configs/walk.toml) carries the torso forward
/// and it never falls.
#[test]
fn a_walk_on_the_emulated_robot_carries_it_forward_without_a_fall() {
    let tmp = tempfile::tempdir().unwrap();
    let (report, _) = scripted_walk_on_the_robot(tmp.path(), &[], &[], "robot-walk");
    assert_eq!(report["imu_reads"], 0, "no IMU on this robot");
}

/// The same walk on a robot with an IMU on its bus (`hardware.imu_id`, `dxl-emulator --imu`):
/// the servo bus reads it at every step, and the tilt the run measured is the IMU's, within
/// its error of the simulated truth's.
#[test]
fn on_a_robot_with_an_imu_the_walk_measures_the_tilt_it_had() {
    let tmp = tempfile::tempdir().unwrap();
    let (report, run) = scripted_walk_on_the_robot(
        tmp.path(),
        &["--imu", "200"],
        &[("hardware", "imu_id = 200")],
        "robot-imu",
    );
    let steps = 250;
    assert!(
        report["imu_reads"].as_u64().unwrap() >= steps,
        "the IMU was read at every step: {}",
        report["imu_reads"]
    );
    let (header, rows) = csv(&run.join("walk.csv"));
    let col = |name: &str| rows[0][header.iter().position(|h| h == name).unwrap()];
    let measured = col("max_roll_deg").max(col("max_pitch_deg"));
    let truth = report["powered"]["max_tilt_rad"]
        .as_f64()
        .unwrap()
        .to_degrees();
    assert!(
        measured <= truth + 2.0,
        "the run measured a tilt of {measured}° where the torso's largest was {truth}°"
    );
}

/// The scripted tripod walk for 5 s on an emulator started with `args`, its config with
/// `extra`: checks that it went forward with no fall, returns the emulator's report and the
/// run directory.
fn scripted_walk_on_the_robot(
    dir: &Path,
    args: &[&str],
    extra: &[(&str, &str)],
    name: &str,
) -> (serde_json::Value, PathBuf) {
    let mut emulator_args = vec!["--pose", "standing"];
    emulator_args.extend_from_slice(args);
    let emulator = Emulator::start(dir, &emulator_args);
    let mut changes = vec![("", "episodes = 1"), ("", "episode_steps = 250")];
    changes.extend_from_slice(extra);
    let cfg = robot_config(dir, &emulator, "walk.toml", &changes);
    let run = run_to_end(
        &cfg,
        &instance(name),
        &dir.join("runs"),
        Duration::from_secs(90),
    );
    let report = emulator.stop();
    torque_off_everywhere(&report);
    let (header, rows) = csv(&run.join("walk.csv"));
    let fell = header.iter().position(|h| h == "fell").unwrap();
    assert_eq!(rows.len(), 1);
    assert_eq!(rows[0][fell], 0.0, "no fall ended the episode");
    let powered = &report["powered"];
    let [x, y] = [0, 1].map(|i| report["powered_travel_m"][i].as_f64().unwrap());
    assert!(x > 0.1, "the torso travelled ({x}, {y}) m: {powered}");
    assert!(y.abs() < x, "mostly forward: ({x}, {y}) m");
    let goal = 0.11;
    assert!(
        powered["min_height_m"].as_f64().unwrap() > 0.5 * goal,
        "the torso never fell: {powered}"
    );
    assert_eq!(
        powered["falls"], 0,
        "no fall in the simulated truth: {powered}"
    );
    assert!(
        powered["max_tilt_rad"].as_f64().unwrap() < 30f64.to_radians(),
        "{powered}"
    );
    (report, run)
}
