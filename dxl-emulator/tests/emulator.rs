//! The servo bus against `dxl-emulator` on a pseudo-terminal: the dry run, the bus time per
//! step against the `one-bus` model, and every injected fault ending in an error that names
//! the servo and what it said, with torque off.

use servo_bus::ax12;
use servo_bus::chain::ChainStats;
use servo_bus::protocol::wire_us;
use servo_bus::servos::ServoSet;
use shared::hardware::HardwareConfig;
use shared::latency_knobs::BusProfile;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

/// A running emulator; stopped (SIGTERM, then SIGKILL) when dropped, also when a test fails.
struct Emulator {
    child: Child,
    link: PathBuf,
    report: PathBuf,
    /// One emulator at a time: the bus runs with the shipped reply timeout (3 ms), which a
    /// real AX-12A meets by far, and so must the emulator; nine of them with their physics
    /// beside each other on two cores would test the machine's scheduler instead.
    _turn: std::sync::MutexGuard<'static, ()>,
}

static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

impl Emulator {
    fn start(dir: &Path, args: &[&str]) -> Emulator {
        Emulator::start_as(dir, args, "dxl")
    }

    /// Started with `args`, once `dir/ready` (the link, or one of the links) exists.
    fn start_as(dir: &Path, args: &[&str], ready: &str) -> Emulator {
        // A test that failed holding the turn poisons it; the next test still takes it.
        let turn = ONE_AT_A_TIME
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let link = dir.join("dxl");
        let report = dir.join("emulator.json");
        let child = Command::new(env!("CARGO_BIN_EXE_dxl-emulator"))
            .arg("--link")
            .arg(&link)
            .arg("--report")
            .arg(&report)
            .args(args)
            .stdout(std::process::Stdio::null())
            .spawn()
            .expect("start dxl-emulator");
        // Stopped when dropped, also if it never comes up.
        let emulator = Emulator {
            child,
            link,
            report,
            _turn: turn,
        };
        let start = Instant::now();
        while !dir.join(ready).exists() {
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "no pseudo-terminal"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
        emulator
    }

    /// The shipped timings but for a generous reply timeout: these tests run beside other
    /// work, and a machine that leaves the emulator's thread unscheduled for more than the 3 ×
    /// 3.6 ms of the shipped timeout fails a bus that is not at fault (seen beside a training).
    /// The shipped timeout has a test of its own
    /// (`with_the_shipped_timings_every_servo_answers_or_the_emulator_says_it_was_late`) and
    /// `scripts/reliability --robot`. The moves between poses are faster than a robot's.
    fn hardware(&self) -> HardwareConfig {
        HardwareConfig {
            port: self.link.display().to_string(),
            reply_timeout_ms: 20.0,
            pose_speed: 3.0,
            ..HardwareConfig::default()
        }
    }

    /// The shipped timings as they are.
    fn shipped(&self) -> HardwareConfig {
        HardwareConfig {
            port: self.link.display().to_string(),
            ..HardwareConfig::default()
        }
    }

    /// Stops it and returns its report.
    fn stop(mut self) -> serde_json::Value {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let status = self.child.wait().unwrap();
        assert!(status.success(), "dxl-emulator: {status:?}");
        serde_json::from_str(&std::fs::read_to_string(&self.report).unwrap()).unwrap()
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn all_torque_off(report: &serde_json::Value) -> bool {
    (report["servos"].as_array().unwrap().iter()).all(|s| s["torque_enabled"] == false)
}

fn model() -> robot::RobotModel {
    robot::RobotModel::phantomx().unwrap()
}

#[test]
fn the_dry_run_finds_eighteen_ax12a_and_leaves_torque_off() {
    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(dir.path(), &[]);
    let mut servos = ServoSet::open(&emulator.hardware(), &model()).unwrap();
    let infos = servos.check().unwrap();
    assert_eq!(infos.len(), 18);
    assert!(
        infos
            .iter()
            .all(|s| s.model == 12 && s.voltage == 12.0 && s.temperature == 35)
    );
    assert_eq!(infos[0].joint, "servo 2 (L1_coxa)");
    let retries = servos.stats()[0].1.retries;
    drop(servos);
    let report = emulator.stop();
    assert!(all_torque_off(&report));
    // A PING each, and one more for each retry (a reply later than the timeout).
    let pings = report["instructions"]["PING"].as_u64().unwrap();
    assert!(
        (18..=18 + retries).contains(&pings),
        "{pings} PINGs, {retries} retries"
    );
    assert!(
        report["instructions"].get("WRITE_DATA").is_none(),
        "{report}"
    );
    // It served at a real-time priority wherever this machine grants one.
    assert_eq!(
        report["realtime"],
        realtime_allowed(),
        "{}",
        report["realtime"]
    );
}

/// Whether the kernel grants this process a real-time priority (tried on a thread of its own).
fn realtime_allowed() -> bool {
    std::thread::spawn(|| {
        let param = libc::sched_param { sched_priority: 20 };
        // SAFETY: sets this short-lived thread's policy from a sched_param we own.
        unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
    })
    .join()
    .unwrap()
}

/// `--no-realtime`: the normal priority, as the report says.
#[test]
fn without_realtime_the_emulator_serves_at_the_normal_priority() {
    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(dir.path(), &["--no-realtime"]);
    let mut servos = ServoSet::open(&emulator.hardware(), &model()).unwrap();
    servos.check().unwrap();
    drop(servos);
    assert_eq!(emulator.stop()["realtime"], false);
}

/// An IMU on the bus (`hardware.imu_id`, `dxl-emulator --imu`): the dry run finds it and
/// every read has its attitude, the simulated torso's within the IMU's error (the robot lies
/// flat); an IMU the config names but the bus lacks is named at the dry run.
#[test]
fn an_imu_on_the_bus_is_found_and_read_and_a_missing_one_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(dir.path(), &["--imu", "200"]);
    let hardware = HardwareConfig {
        imu_id: Some(200),
        ..emulator.hardware()
    };
    let mut servos = ServoSet::open(&hardware, &model()).unwrap();
    servos.check().unwrap();
    let first = servos.last.imu.expect("the dry run read the IMU");
    let read = servos
        .read()
        .unwrap()
        .imu
        .expect("a read has the IMU's attitude");
    let report = {
        drop(servos);
        emulator.stop()
    };
    let truth: Vec<f64> = (0..3)
        .map(|i| report["torso_rpy"][i].as_f64().unwrap())
        .collect();
    let error = f64::from(robot::estimate::ImuError::TILT_BIAS_RAD) + 0.02;
    for (axis, name) in ["roll", "pitch"].iter().enumerate() {
        for a in [first, read] {
            let off = (f64::from(a[axis]) - truth[axis]).abs();
            assert!(
                off < error,
                "{name} {} against the truth's {}",
                a[axis],
                truth[axis]
            );
        }
    }
    assert!(
        report["imu_reads"].as_u64().unwrap() >= 4,
        "{}",
        report["imu_reads"]
    );

    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(dir.path(), &[]);
    let hardware = HardwareConfig {
        imu_id: Some(200),
        ..emulator.hardware()
    };
    let mut servos = ServoSet::open(&hardware, &model()).unwrap();
    let e = servos.check().expect_err("no IMU answers").to_string();
    assert!(e.contains("the IMU (id 200) gave no answer to PING"), "{e}");
    drop(servos);
    emulator.stop();
}

/// With the shipped timings (3 ms reply timeout, 3 tries) the dry run and a second of control
/// steps get every servo's answer, unless the machine starved the emulator beyond that timeout,
/// which the emulator's own report then shows (its latest status was written later than the
/// servo bus waited): a busy machine's doing, which this test tells from the bus's.
#[test]
fn with_the_shipped_timings_every_servo_answers_or_the_emulator_says_it_was_late() {
    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(dir.path(), &[]);
    // Strict: no missed read may stand in, so that every late reply shows.
    let h = HardwareConfig {
        missed_reads: 0,
        ..emulator.shipped()
    };
    let result = (|| -> Result<usize, servo_bus::chain::ChainError> {
        let mut servos = ServoSet::open(&h, &model())?;
        let found = servos.check()?.len();
        servos.start_stepping();
        let goals = servos.read()?.angle;
        for _ in 0..50 {
            servos.write_goals(&goals)?;
            servos.read()?;
        }
        Ok(found)
    })();
    let report = emulator.stop();
    let late = report["reply_late_us"]["max_us"].as_f64().unwrap();
    match result {
        Ok(found) => assert_eq!(found, 18),
        // What it waited for is the wire time and the return delay (under 1 ms for these
        // packets) and the reply timeout: the emulator was later than the timeout.
        Err(e @ servo_bus::chain::ChainError::NoReply { waited_ms, .. }) => assert!(
            late > 1e3 * waited_ms - 1e3,
            "{e}, though the emulator was at most {late:.0} µs late: the bus's fault"
        ),
        Err(e) => panic!("{e}"),
    }
    assert!(report["reply_us"]["count"].as_u64().unwrap() >= 18 * 3);
}

/// A control step's bus traffic: its transactions (one SYNC_WRITE of the 18 goals, one
/// READ_DATA of 8 bytes per servo) and its bytes, counted per chain, over `steps` steps.
fn traffic(servos: &mut ServoSet, steps: u64) -> Vec<ChainStats> {
    let goals = servos.read().unwrap().angle;
    let before: Vec<_> = servos.stats().into_iter().map(|(_, s)| s).collect();
    for _ in 0..steps {
        servos.write_goals(&goals).unwrap();
        servos.read().unwrap();
    }
    (servos.stats().into_iter().zip(before))
        .map(|((_, after), before)| ChainStats {
            transactions: after.transactions - before.transactions,
            retries: after.retries - before.retries,
            strays: after.strays - before.strays,
            corrupt: after.corrupt - before.corrupt,
            timeouts: after.timeouts - before.timeouts,
            bytes_sent: after.bytes_sent - before.bytes_sent,
            bytes_received: after.bytes_received - before.bytes_received,
            missed_reads: after.missed_reads - before.missed_reads,
        })
        .collect()
}

/// A READ_DATA instruction (8 bytes) and its status of 8 parameters (14 bytes).
const READ_BYTES: u64 = 8;
const STATUS_BYTES: u64 = 6 + ax12::STATE_LEN as u64;
/// A SYNC_WRITE of `n` two-byte goals: 6 bytes of frame, address, length, 3 bytes a servo.
fn sync_write_bytes(n: u64) -> u64 {
    6 + 2 + 3 * n
}

/// The step's traffic on one chain of `servos` servos is what servo-bus is built to send, and
/// the latency study's bus model for it is the wire time of those bytes (10 bits a byte at
/// 1 Mbps) plus one return delay a read, within the 20 % the model's fit to a real bus adds
/// (the host's turnaround between transactions).
fn check_step_traffic(
    c: &ChainStats,
    servos: u64,
    steps: u64,
    return_delay_us: u32,
    modelled_ms: f64,
) {
    // A retry is a read sent again (a reply later than the reply timeout on a busy machine).
    assert_eq!(c.transactions - c.retries, steps * (1 + servos), "{c:?}");
    let step_bytes = sync_write_bytes(servos) + servos * READ_BYTES;
    assert_eq!(
        c.bytes_sent,
        steps * step_bytes + c.retries * READ_BYTES,
        "{c:?}"
    );
    assert!(c.bytes_received >= steps * servos * STATUS_BYTES, "{c:?}");
    let wire_ms = wire_us((step_bytes + servos * STATUS_BYTES) as usize, 1_000_000) / 1e3;
    let counted_ms = wire_ms + servos as f64 * f64::from(return_delay_us) / 1e3;
    assert!(
        (0.8..1.2).contains(&(counted_ms / modelled_ms)),
        "return delay {return_delay_us} µs: the counted bytes take {counted_ms:.2} ms a step, \
         the bus model says {modelled_ms:.2}"
    );
}

/// The control step on one bus of 18 against the latency study's `one-bus` profile, which
/// models it as the last leg's command delay, with the bytes servo-bus reads
/// (`bus_read_bytes = 8`). How long it takes here is `servo-bus bench`'s to say.
#[test]
fn a_step_on_one_bus_is_a_sync_write_and_eighteen_reads_and_the_one_bus_model_is_their_wire_time() {
    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(dir.path(), &[]);
    let mut h = emulator.hardware();
    for return_delay_us in [500, 0] {
        h.return_delay_us = return_delay_us;
        let mut servos = ServoSet::open(&h, &model()).unwrap();
        servos.prepare().unwrap();
        let modelled = BusProfile::OneBus.command_delay_ms(return_delay_us as f32, 8)[5] as f64;
        let counted = traffic(&mut servos, 20);
        assert_eq!(counted.len(), 1);
        check_step_traffic(&counted[0], 18, 20, return_delay_us, modelled);
    }
    let report = emulator.stop();
    assert!(
        report["servos"]
            .as_array()
            .unwrap()
            .iter()
            .all(|s| s["return_delay_us"] == 0)
    );
    // The emulator executed them in order: the 20 SYNC_WRITEs and their reads all came.
    assert!(
        report["instructions"]["SYNC_WRITE"].as_u64().unwrap() >= 40,
        "{report}"
    );
}

/// Six chains, one per leg, served at once: each carries its leg's step (what the
/// `bus-per-leg` profile models), and the six are read at the same time: their reads' spans
/// overlap.
#[test]
fn a_chain_per_leg_carries_its_legs_step_and_the_six_are_read_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start_as(dir.path(), &["--per-leg"], "dxl-R3");
    let mut h = emulator.hardware();
    h.bus = shared::hardware::BusLayout::PerLeg;
    h.leg_ports = (shared::Leg::ALL.iter())
        .map(|l| format!("{}-{l}", emulator.link.display()))
        .collect();
    let mut servos = ServoSet::open(&h, &model()).unwrap();
    assert_eq!(servos.check().unwrap().len(), 18);
    servos.prepare().unwrap();
    servos
        .move_to(
            &sim_server::pose::joint_angles(shared::InitialPose::Lying),
            3.0,
        )
        .unwrap();
    let modelled = BusProfile::BusPerLeg.command_delay_ms(500.0, 8)[0] as f64;
    let counted = traffic(&mut servos, 20);
    assert_eq!(counted.len(), 6);
    for c in &counted {
        check_step_traffic(c, 3, 20, 500, modelled);
    }
    // At once: in some read, every chain started before any had finished. (A read is six
    // threads, each waiting on its port most of its time; one read in 40 suffices, so that a
    // machine busy elsewhere does not decide it.)
    let overlapped = (0..40).any(|_| {
        servos.read().unwrap();
        let spans = &servos.last_read_spans;
        assert_eq!(spans.len(), 6);
        let last_start = spans.iter().map(|s| s.0).max().unwrap();
        let first_end = spans.iter().map(|s| s.1).min().unwrap();
        last_start < first_end
    });
    assert!(
        overlapped,
        "no read of the six chains overlapped: they were read in turn"
    );
    drop(servos);
    let report = emulator.stop();
    assert!(all_torque_off(&report));
    assert_eq!(report["servos"].as_array().unwrap().len(), 18);
}

/// Torque on at a pose, then reads until the servo set fails; its error, and the report.
fn fail_with(args: &[&str], h: impl Fn(&mut HardwareConfig)) -> (String, serde_json::Value) {
    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(dir.path(), args);
    let mut hardware = emulator.hardware();
    h(&mut hardware);
    let error = {
        let mut servos = ServoSet::open(&hardware, &model()).unwrap();
        let mut run = || -> Result<(), servo_bus::chain::ChainError> {
            servos.prepare()?;
            let pose = sim_server::pose::joint_angles(shared::InitialPose::Lying);
            servos.move_to(&pose, 3.0)?;
            let start = Instant::now();
            while start.elapsed() < Duration::from_secs(5) {
                servos.read()?;
            }
            Ok(())
        };
        let e = run().expect_err("the fault stops the servo bus");
        e.to_string()
        // The servo set is dropped here: torque off.
    };
    (error, emulator.stop())
}

#[test]
fn a_missing_servo_is_named() {
    let (e, report) = fail_with(&["--missing", "9"], |_| {});
    assert!(e.contains("servo 9 (R2_femur) gave no answer to"), "{e}");
    assert!(e.contains("3 tries"), "{e}");
    assert!(report["servos"].as_array().unwrap().len() == 17);
}

#[test]
fn corrupt_replies_are_retried_and_then_named() {
    let (e, report) = fail_with(&["--bad-checksum-rate", "1"], |_| {});
    assert!(
        e.contains("servo 2 (L1_coxa) answered PING")
            || e.contains("servo 2 (L1_coxa) answered READ_DATA"),
        "{e}"
    );
    assert!(
        e.contains("corrupt packet") && e.contains("checksum"),
        "{e}"
    );
    assert!(all_torque_off(&report));
    // A few corrupt replies cost a retry each, not the run.
    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(dir.path(), &["--bad-checksum-rate", "0.05", "--seed", "3"]);
    let mut servos = ServoSet::open(&emulator.hardware(), &model()).unwrap();
    for _ in 0..20 {
        servos.read().unwrap();
    }
    let retries = servos.stats()[0].1.retries;
    assert!(retries > 0, "no retry in 360 reads at 5 %");
    drop(servos);
    emulator.stop();
}

#[test]
fn a_late_servo_is_named_and_torque_goes_off() {
    let (e, report) = fail_with(&["--late", "14:100000"], |h| h.tries = 2);
    assert!(
        e.contains("servo 14 (L3_coxa) gave no answer") && e.contains("2 tries"),
        "{e}"
    );
    assert!(all_torque_off(&report), "{report}");
}

#[test]
fn while_stepping_a_missed_read_stands_in_for_a_few_steps_and_then_stops_the_run_named() {
    // Servo 14 falls silent 1.5 s in (its return line broken): every read of it misses then.
    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(dir.path(), &["--silent", "14:1.5"]);
    let mut h = emulator.hardware();
    h.tries = 2;
    h.missed_reads = 3;
    let joint = h.ids.iter().position(|&id| id == 14).unwrap();
    let mut servos = ServoSet::open(&h, &model()).unwrap();
    servos.start_stepping();
    let first = *servos.read().expect("every servo answers at first");
    // Each read of the 18 takes their wire time at least (~14 ms): 2 000 outlast 1.5 s.
    for _ in 0..2000 {
        if servos.stats()[0].1.missed_reads > 0 {
            break;
        }
        servos.read().expect("lenient: the first miss stands in");
    }
    // Its first miss is behind; the next two stand in for it too, with its last reading.
    assert_eq!(servos.stats()[0].1.missed_reads, 1);
    for read in 0..2 {
        let r = servos.read().unwrap_or_else(|e| panic!("read {read}: {e}"));
        assert!(
            r.voltage[joint] > 0.0,
            "servo 14's last reading stands in: {r:?}"
        );
        assert_eq!(r.temperature[joint], first.temperature[joint]);
    }
    assert_eq!(servos.stats()[0].1.missed_reads, 3);
    let e = servos
        .read()
        .expect_err("a fourth miss in a row")
        .to_string();
    assert!(e.contains("servo 14 (L3_coxa) gave no answer"), "{e}");
    drop(servos);
    emulator.stop();
    // Misses apart from each other never add up: a corrupt reply now and then, one try each.
    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(dir.path(), &["--bad-checksum-rate", "0.05", "--seed", "5"]);
    let mut h = emulator.hardware();
    h.tries = 1;
    h.missed_reads = 2;
    let mut servos = ServoSet::open(&h, &model()).unwrap();
    servos.start_stepping();
    for read in 0..40 {
        servos.read().unwrap_or_else(|e| panic!("read {read}: {e}"));
    }
    let stats = servos.stats()[0].1;
    // With one try, each corrupt (or late) reply is a missed read, and none stopped the run.
    assert!(
        stats.missed_reads > 0 && stats.missed_reads == stats.corrupt + stats.timeouts,
        "{stats:?}"
    );
    drop(servos);
    emulator.stop();
}

#[test]
fn a_servo_never_read_has_no_reading_to_keep_and_its_first_miss_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(dir.path(), &["--missing", "14"]);
    let h = HardwareConfig {
        tries: 2,
        ..emulator.hardware()
    };
    let mut servos = ServoSet::open(&h, &model()).unwrap();
    servos.start_stepping();
    let e = servos.read().expect_err("nothing to stand in").to_string();
    assert!(e.contains("servo 14 (L3_coxa) gave no answer"), "{e}");
    drop(servos);
    emulator.stop();
}

#[test]
fn an_overheated_or_overloaded_servo_says_so_and_everything_stops() {
    let (e, report) = fail_with(&["--overheat", "5:1.0"], |_| {});
    assert!(
        e.contains("servo 5 (R1_tibia) said overheating (status error 0x04)"),
        "{e}"
    );
    assert!(all_torque_off(&report), "{report}");
    let on = report["servos"][0]["torque_changes"].as_array().unwrap();
    assert!(on.len() >= 2, "torque went on, then off: {on:?}");
    let (e, report) = fail_with(&["--overload", "16:1.0"], |_| {});
    assert!(
        e.contains("servo 16 (L3_femur) said overload (status error 0x20)"),
        "{e}"
    );
    assert!(all_torque_off(&report));
}

#[test]
fn the_torque_limit_is_set_before_torque_goes_on_and_goals_stay_in_the_limits() {
    let dir = tempfile::tempdir().unwrap();
    let emulator = Emulator::start(dir.path(), &[]);
    let mut h = emulator.hardware();
    h.torque_limit = 0.5;
    let model = model();
    let mut servos = ServoSet::open(&h, &model).unwrap();
    servos.prepare().unwrap();
    servos
        .move_to(
            &sim_server::pose::joint_angles(shared::InitialPose::Standing),
            3.0,
        )
        .unwrap();
    servos.write_goals(&[10.0; 18]).unwrap();
    // A read on the same port comes after the SYNC_WRITE: the emulator has executed it.
    servos.read().unwrap();
    drop(servos);
    let report = emulator.stop();
    for (j, s) in report["servos"].as_array().unwrap().iter().enumerate() {
        assert_eq!(s["torque_limit_at_enable"], 512, "{s}");
        let upper = servo_bus::ax12::JointMap::all(&h, &model)[j].goal(model.joints[j].upper);
        assert_eq!(
            s["goal_position"], upper,
            "joint {j}: the goal clamped to the URDF limit"
        );
    }
    assert!(all_torque_off(&report));
}

#[test]
fn the_move_to_the_first_pose_is_slow_and_calibration_finds_the_offsets() {
    let dir = tempfile::tempdir().unwrap();
    // The emulated robot's servos are mounted off by these angles.
    let mut mounted = HardwareConfig::default();
    for (j, o) in mounted.offsets.iter_mut().enumerate() {
        *o = 0.02 * (j as f32 - 9.0);
    }
    let config = dir.path().join("robot.toml");
    let table = toml::to_string(&mounted).unwrap();
    let text = format!("[sim]\nactuation = \"position\"\n[hardware]\n{table}");
    std::fs::write(&config, text).unwrap();
    let emulator = Emulator::start(dir.path(), &["--config", config.to_str().unwrap()]);
    // Held at the reference pose by a servo bus that knows the mounting...
    let mut known = emulator.hardware();
    known.offsets = mounted.offsets;
    known.pose_speed = 0.5;
    let mut holding = ServoSet::open(&known, &model()).unwrap();
    holding.prepare().unwrap();
    let reference = sim_server::pose::joint_angles(shared::InitialPose::Standing);
    holding.move_to(&reference, 0.5).unwrap();
    // ... a calibration that does not know it finds it (one port, one opener: the same set,
    // its offsets forgotten).
    let angles = holding.read().unwrap().angle;
    holding.maps = servo_bus::ax12::JointMap::all(&emulator.hardware(), &model());
    let offsets = holding.offsets_for(&reference).unwrap();
    for j in 0..18 {
        // Calibrated where the joint truly stands (`here` off the reference, sagging under the
        // load), the offset makes that pose read as the reference.
        let here = angles[j] - reference[j];
        assert!(
            (offsets[j] - (mounted.offsets[j] - here)).abs() < 0.01,
            "joint {j}: {} for {} (the joint stands {here} off its goal)",
            offsets[j],
            mounted.offsets[j]
        );
    }
    drop(holding);
    let report = emulator.stop();
    let fastest = report["max_speed_while_limited_rad_s"].as_f64().unwrap();
    assert!(
        fastest < 0.5 * 1.5,
        "moved at {fastest} rad/s with pose_speed 0.5"
    );
    assert!(fastest > 0.1, "it moved: {fastest}");
}
