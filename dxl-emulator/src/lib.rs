//! `dxl-emulator`: 18 AX-12A servos on a pseudo-terminal, for testing the servo bus without a
//! robot. They answer PING, READ_DATA, WRITE_DATA and SYNC_WRITE with status packets (error
//! bits, checksums) from a control table of the addresses used; the replies take the wire
//! time of their bytes at the configured baud plus each servo's return delay time; and the
//! servos move the simulated robot: the goals drive `sim-server`'s physics in position mode,
//! with the same AX-12A model, and the present position, speed and load are read from it.
//!
//! Faults: a missing id (never answers), one that falls silent, corrupt checksums at a rate, a
//! late reply, and an overheated or overloaded servo (its error bit in every status, torque
//! off, as the AX-12A's alarm shutdown does).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use servo_bus::ax12::{self, JointMap, address};
use servo_bus::protocol::{
    BROADCAST, CodecError, Decoder, ErrorBits, Packet, instruction, wire_us,
};
use shared::hardware::HardwareConfig;
use shared::latency::LatencyStats;
use shared::{InitialPose, NUM_JOINTS, SimConfig};
use sim_server::{JointMode, RobotModel, Simulation};
use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The faults to inject.
#[derive(Clone, Debug, Default)]
pub struct Faults {
    /// Ids that never answer.
    pub missing: Vec<u8>,
    /// Share of status packets sent with a corrupt checksum.
    pub bad_checksum_rate: f64,
    /// (id, µs): that servo answers this much later.
    pub late: Vec<(u8, u64)>,
    /// (id, s): that servo stops answering this long after the emulator starts (it still
    /// obeys: a broken return line).
    pub silent: Vec<(u8, f64)>,
    /// (id, s): that servo overheats this long after the emulator starts.
    pub overheat: Vec<(u8, f64)>,
    /// (id, s): that servo is overloaded this long after the emulator starts.
    pub overload: Vec<(u8, f64)>,
}

/// One servo: its control table and what it has been through.
#[derive(Clone, Debug)]
struct Servo {
    joint: usize,
    map: JointMap,
    table: [u8; address::END],
    /// The goal the position loop tracks now (moves towards the goal at the moving speed).
    target: f32,
    /// Each change of torque enable: (seconds since start, on).
    torque_changes: Vec<(f64, bool)>,
    /// The torque limit register when torque first went on.
    limit_at_enable: Option<u16>,
}

impl Servo {
    fn new(joint: usize, map: JointMap) -> Servo {
        let mut table = [0u8; address::END];
        table[0..2].copy_from_slice(&ax12::MODEL_AX12A.to_le_bytes());
        table[address::FIRMWARE as usize] = 24;
        table[address::ID as usize] = map.id;
        table[4] = 1; // baud register: 1 Mbps
        table[address::RETURN_DELAY as usize] = 250;
        table[6..8].copy_from_slice(&0u16.to_le_bytes());
        table[8..10].copy_from_slice(&1023u16.to_le_bytes());
        table[11] = 70; // temperature limit
        table[14..16].copy_from_slice(&1023u16.to_le_bytes());
        table[16] = 2; // status return level: answer everything
        table[address::ALARM_SHUTDOWN as usize] = 0x24; // overheating, overload
        table[address::TORQUE_LIMIT as usize..][..2].copy_from_slice(&1023u16.to_le_bytes());
        table[address::PRESENT_VOLTAGE as usize] = 120;
        table[address::PRESENT_TEMPERATURE as usize] = 35;
        Servo {
            joint,
            map,
            table,
            target: 0.0,
            torque_changes: Vec::new(),
            limit_at_enable: None,
        }
    }

    fn get16(&self, at: u8) -> u16 {
        ax12::u16_at(&self.table, usize::from(at))
    }

    fn torque_on(&self) -> bool {
        self.table[address::TORQUE_ENABLE as usize] != 0
    }

    /// Writes `data` at `at` (the status error if it runs past the table).
    fn write(&mut self, at: u8, data: &[u8], since_start: f64) -> ErrorBits {
        let at = usize::from(at);
        if at + data.len() > address::END {
            return ErrorBits(ErrorBits::RANGE);
        }
        let was = self.torque_on();
        self.table[at..at + data.len()].copy_from_slice(data);
        if self.torque_on() != was {
            self.torque_changes.push((since_start, self.torque_on()));
            if self.torque_on() && self.limit_at_enable.is_none() {
                self.limit_at_enable = Some(self.get16(address::TORQUE_LIMIT));
            }
            eprintln!(
                "dxl-emulator: {} torque {}",
                shared::hardware::servo_name(self.map.id, self.joint),
                if self.torque_on() { "on" } else { "off" }
            );
        }
        ErrorBits(0)
    }
}

/// What the emulator has of each servo, shared by the serial and the physics threads.
struct State {
    servos: Vec<Servo>,
    /// Overheat and overload errors in force (by servo index).
    alarms: Vec<u8>,
    start: Instant,
    /// The physics' torso height, m (the truth the servo bus estimates).
    torso_height: f32,
    torso_rpy: [f32; 3],
    /// The torso height at the last step every servo had torque on.
    powered_height: Option<f32>,
    /// While every servo had torque on: the torso's (x, y) at the first such step and at the
    /// last, the emulated seconds, the lowest torso and the largest tilt.
    powered: Option<Powered>,
    /// The fastest joint while its moving speed was limited, rad/s, averaged over 0.1 s.
    max_limited_speed: f32,
    /// Each joint's angle 0.1 s ago, if its moving speed was limited then.
    limited_since: [Option<f32>; NUM_JOINTS],
    instructions: std::collections::BTreeMap<&'static str, u64>,
    corrupted: u64,
    /// From an instruction's arrival to its status packet written, and how much later than
    /// the AX-12A's timing (wire time and return delay) that write was.
    reply: shared::latency::LatencyStats,
    reply_late: shared::latency::LatencyStats,
    /// How long working out an instruction's status took (the servo state's lock included).
    answer: shared::latency::LatencyStats,
    /// Status packets not sent because the master had sent its next instruction before them.
    superseded: u64,
    /// Instructions the IMU answered (`--imu`).
    imu_reads: u64,
    /// A serving thread asked for a real-time priority and the kernel refused it.
    realtime_refused: bool,
    /// Below this torso height the truth counts a fall, m.
    fall_height_m: f32,
}

/// The torso height above which the robot has stood up, m (it lies at 0.02 m and stands at
/// 0.09–0.12 m): the powered truth is counted from then, so that getting up is no fall.
const STOOD_M: f32 = 0.07;

/// How long the torso must stay below the fall height to count as a fall, s (3 control steps
/// of 20 ms, as a run on the robot confirms a fall).
const FALL_CONFIRM_S: f64 = 0.06;

/// The walk task's fall height: 0.7 of its 0.11 m goal (configs/walk-learn.toml), m.
pub const DEFAULT_FALL_HEIGHT_M: f32 = 0.077;

/// The simulated truth while every servo had torque on, from when the robot first stood.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct Powered {
    /// The torso's (x, y) when torque first went on everywhere, and now, m.
    pub from_m: [f32; 2],
    pub to_m: [f32; 2],
    /// Emulated seconds with every servo's torque on.
    pub seconds: f64,
    /// The torso's lowest height, m, from when it first stood above the fall height (the rise
    /// to it from lying is not counted), and its largest tilt (roll or pitch), rad.
    pub min_height_m: f32,
    pub max_tilt_rad: f32,
    /// Falls in the simulated truth: once the torso has stood above the fall height
    /// (`--fall-height`), each time it stays below it for 60 ms or more in a row (a walk
    /// task's confirmation on the robot); and the seconds it spent below it.
    pub falls: u32,
    pub below_fall_s: f64,
    /// How long it has been below the fall height now, s.
    #[serde(skip)]
    below_now_s: f64,
    /// Whether the torso has stood above the fall height yet (the rise from lying to it is no
    /// fall, and the lowest height is counted from then).
    #[serde(skip)]
    armed: bool,
}

impl Powered {
    /// The torso's travel while powered, (x, y) m.
    pub fn travel_m(&self) -> [f32; 2] {
        [self.to_m[0] - self.from_m[0], self.to_m[1] - self.from_m[1]]
    }
}

/// The emulator's report (`--report FILE`), written when it stops.
#[derive(Debug, serde::Serialize)]
pub struct Report {
    pub servos: Vec<ServoReport>,
    pub instructions: std::collections::BTreeMap<&'static str, u64>,
    pub corrupted_replies: u64,
    /// From an instruction's last byte read to its status packet written, µs: the return
    /// delay and the wire time of both packets, and whatever the machine added.
    pub reply_us: shared::latency::LatencySummary,
    /// How much later than the AX-12A's own timing each status packet was written, µs.
    pub reply_late_us: shared::latency::LatencySummary,
    /// Status packets the emulator did not send because, by the time it came to them (a busy
    /// machine had kept it waiting), the master had given up and sent its next instruction:
    /// on a real half-duplex bus they would have collided with it. Their instructions took
    /// effect all the same.
    pub superseded_replies: u64,
    /// How long the emulator took to work out each status (its lock, shared with the physics
    /// thread, included), µs: the part of `reply_late_us` that is not the wake-up after the
    /// return delay's sleep nor the write.
    pub answer_us: shared::latency::LatencySummary,
    /// Instructions the emulated IMU answered (`--imu ID`; 0 without one).
    pub imu_reads: u64,
    /// Whether the serving threads ran at a real-time priority (`--no-realtime`: no; or the
    /// kernel refused it).
    pub realtime: bool,
    /// The simulated torso at the end: height (m), roll, pitch, yaw (rad).
    pub torso_height_m: f32,
    pub torso_rpy: [f32; 3],
    /// The torso height at the last step every servo had torque on, m.
    pub torso_height_powered_m: Option<f32>,
    /// The simulated truth while every servo had torque on, from when the torso first stood
    /// above 0.07 m (None: never).
    pub powered: Option<Powered>,
    /// Its travel, (x, y) m, and its mean speed over the powered time, m/s.
    pub powered_travel_m: Option<[f32; 2]>,
    pub powered_speed_m_s: Option<f64>,
    /// The fastest any joint turned while its servo's moving speed was limited, rad/s, over
    /// 0.1 s windows (impacts and the catch of the torso's weight are faster, and brief).
    pub max_speed_while_limited_rad_s: f32,
}

#[derive(Debug, serde::Serialize)]
pub struct ServoReport {
    pub id: u8,
    pub joint: String,
    pub torque_enabled: bool,
    pub torque_changes: Vec<(f64, bool)>,
    pub goal_position: u16,
    pub present_position: u16,
    pub torque_limit: u16,
    /// The torque limit when torque first went on (None: it never did).
    pub torque_limit_at_enable: Option<u16>,
    pub return_delay_us: u32,
}

/// The emulated servos.
pub struct Emulator {
    state: Arc<Mutex<State>>,
    faults: Faults,
    /// An IMU on the first chain (`--imu ID`): its id and what it gets wrong.
    imu: Option<(u8, robot::estimate::ImuError)>,
    /// Serve at a real-time priority (`SCHED_FIFO`), as hardware keeps its timing whatever
    /// else the machine runs.
    realtime: bool,
    baud: u32,
    stop: Arc<AtomicBool>,
}

impl Emulator {
    /// 18 servos of `hardware` (ids, offsets, signs, baud) on the robot of `sim`, which lies
    /// in `pose` with torque off.
    pub fn new(hardware: &HardwareConfig, faults: Faults, model: &RobotModel) -> Emulator {
        let maps = JointMap::all(hardware, model);
        let servos = (0..NUM_JOINTS)
            .filter(|j| !faults.missing.contains(&maps[*j].id))
            .map(|j| Servo::new(j, maps[j]))
            .collect();
        Emulator {
            state: Arc::new(Mutex::new(State {
                servos,
                alarms: Vec::new(),
                start: Instant::now(),
                torso_height: 0.0,
                torso_rpy: [0.0; 3],
                powered_height: None,
                powered: None,
                max_limited_speed: 0.0,
                limited_since: [None; NUM_JOINTS],
                instructions: Default::default(),
                corrupted: 0,
                reply: shared::latency::LatencyStats::new(),
                reply_late: shared::latency::LatencyStats::new(),
                answer: shared::latency::LatencyStats::new(),
                superseded: 0,
                imu_reads: 0,
                realtime_refused: false,
                fall_height_m: DEFAULT_FALL_HEIGHT_M,
            })),
            faults,
            imu: None,
            realtime: false,
            baud: hardware.baud,
            stop: Arc::new(AtomicBool::new(false)),
        }
    }

    /// An IMU answers as `id` on the first chain (servo_bus::imu's table): the simulated
    /// torso's roll, pitch and heading, with an IMU's errors drawn from `seed`.
    pub fn with_imu(mut self, id: u8, seed: u64) -> Emulator {
        self.imu = Some((id, robot::estimate::ImuError::new(seed)));
        self
    }

    /// The serving threads ask for a real-time priority (`SCHED_FIFO` 20), and the physics
    /// thread for one below it (10): a status packet is then written on time although the
    /// machine is busy (where the kernel refuses it, they run at the normal priority and the
    /// report says so). They block between packets, sleep through each reply's delay and
    /// between physics steps, so they take no more CPU than at the normal one.
    pub fn realtime(mut self, on: bool) -> Emulator {
        self.realtime = on;
        self
    }

    /// Below `m` the simulated torso counts as fallen (`Powered::falls`).
    pub fn fall_height(self, m: f32) -> Emulator {
        self.state.lock().expect("emulator state").fall_height_m = m;
        self
    }

    /// The flag that stops both threads.
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }

    /// Runs the physics on its own thread, 1 ms steps on the wall clock, until stopped.
    pub fn spawn_physics(
        &self,
        sim: SimConfig,
        model: RobotModel,
        pose: InitialPose,
    ) -> std::thread::JoinHandle<()> {
        let (state, stop, faults) = (self.state.clone(), self.stop.clone(), self.faults.clone());
        let realtime = self.realtime;
        std::thread::spawn(move || {
            // Below the serving threads: a status never waits behind a physics step that a
            // busy machine has preempted while it holds the servos' state.
            if realtime && !fifo(10) {
                state.lock().expect("emulator state").realtime_refused = true;
            }
            let mut sim = Simulation::new(
                SimConfig {
                    actuation: shared::Actuation::Position,
                    ..sim
                },
                model,
            );
            sim.reset(pose, 0.0, 0);
            physics(&mut sim, &state, &stop, &faults);
        })
    }

    /// Answers the packets that come on `port` until stopped, as the servos of `joints` (a
    /// leg's chain) or all of them.
    pub fn serve(
        &self,
        port: &mut std::fs::File,
        seed: u64,
        joints: std::ops::Range<usize>,
    ) -> std::io::Result<()> {
        if self.realtime && !fifo(20) {
            self.state.lock().expect("emulator state").realtime_refused = true;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut decoder = Decoder::default();
        let mut buf = [0u8; 512];
        let mut wire_free = Instant::now();
        let (mut replies, mut late) = (LatencyStats::new(), LatencyStats::new());
        let mut answering = LatencyStats::new();
        let mut superseded = 0;
        while !self.stop.load(Ordering::Relaxed) {
            if !readable(port, 50)? {
                continue;
            }
            let n = match port.read(&mut buf[..decoder.room().min(512)]) {
                Ok(0) => continue,
                Ok(n) => n,
                Err(e) if e.raw_os_error() == Some(libc::EIO) => {
                    // The other side closed: wait for the next to open it.
                    std::thread::sleep(Duration::from_millis(20));
                    continue;
                }
                Err(e) => return Err(e),
            };
            let arrived = Instant::now();
            decoder.push(&buf[..n]);
            while let Some(p) = decoder.packet() {
                let start = wire_free.max(arrived);
                let answered = Instant::now();
                let (reply, bytes) = match p {
                    Ok(p) => (self.answer(&p, &mut rng, &joints), p.bytes().len()),
                    Err(e) => (self.corrupt_instruction(e, &joints), 6),
                };
                answering.record(answered.elapsed().as_nanos() as u64);
                let done = start + micros(wire_us(bytes, self.baud));
                wire_free = done;
                if let Some((packet, delay_us)) = reply {
                    let at = done
                        + Duration::from_micros(delay_us)
                        + micros(wire_us(packet.bytes().len(), self.baud));
                    sleep_until(at);
                    // The master sends its next instruction only after this status or after
                    // giving up on it: if one is here already, this status is too late to be
                    // of use, and answering every such one would put the emulator ever
                    // further behind.
                    if decoder.held() > 0 || readable(port, 0)? {
                        superseded += 1;
                        continue;
                    }
                    port.write_all(packet.bytes())?;
                    let written = Instant::now();
                    let ns = |d: Duration| d.as_nanos() as u64;
                    replies.record(ns(written.saturating_duration_since(arrived)));
                    late.record(ns(written.saturating_duration_since(at)));
                    wire_free = at;
                }
            }
        }
        // This thread's reply timing goes into the report as it stops: not under the lock that
        // the physics takes at every step.
        let mut state = self.state.lock().expect("emulator state");
        state.reply.merge(&replies);
        state.reply_late.merge(&late);
        state.answer.merge(&answering);
        state.superseded += superseded;
        Ok(())
    }

    /// A packet with a bad checksum: the servo it names answers with the checksum error bit.
    fn corrupt_instruction(
        &self,
        e: CodecError,
        joints: &std::ops::Range<usize>,
    ) -> Option<(Packet, u64)> {
        let CodecError::Checksum { id, .. } = e else {
            return None;
        };
        let state = self.state.lock().expect("emulator state");
        let servo = (state.servos.iter()).find(|s| s.map.id == id && joints.contains(&s.joint))?;
        let delay = u64::from(servo.table[address::RETURN_DELAY as usize]) * 2;
        Some((
            Packet::status(id, ErrorBits(ErrorBits::CHECKSUM), &[]).expect("empty"),
            delay,
        ))
    }

    /// The status packet answering `p`, and the return delay before it, µs.
    fn answer(
        &self,
        p: &Packet,
        rng: &mut ChaCha8Rng,
        joints: &std::ops::Range<usize>,
    ) -> Option<(Packet, u64)> {
        let mut state = self.state.lock().expect("emulator state");
        let since = state.start.elapsed().as_secs_f64();
        *state
            .instructions
            .entry(instruction::name(p.code()))
            .or_default() += 1;
        if p.code() == instruction::SYNC_WRITE {
            sync_write(&mut state, p.params(), since, joints);
            return None;
        }
        let id = p.id();
        if let Some((imu, error)) = self.imu.filter(|(imu, _)| *imu == id && joints.start == 0) {
            // Read when asked: the truth of the last physics step, as the IMU measures it.
            let rpy = error.read(0, (since * 1e3) as u64, since as f32, state.torso_rpy);
            let table = servo_bus::imu::table(rpy);
            let (error, params) = match p.code() {
                instruction::PING => (ErrorBits(0), Vec::new()),
                instruction::READ_DATA if p.params().len() == 2 => {
                    let (at, len) = (usize::from(p.params()[0]), usize::from(p.params()[1]));
                    match table.get(at..at + len) {
                        Some(bytes) => (ErrorBits(0), bytes.to_vec()),
                        None => (ErrorBits(ErrorBits::RANGE), Vec::new()),
                    }
                }
                _ => (ErrorBits(ErrorBits::INSTRUCTION), Vec::new()),
            };
            state.imu_reads += 1;
            let packet = Packet::status(imu, error, &params).expect("short");
            return Some((packet, 0));
        }
        let targets: Vec<usize> = (0..state.servos.len())
            .filter(|&i| joints.contains(&state.servos[i].joint))
            .filter(|&i| id == BROADCAST || state.servos[i].map.id == id)
            .collect();
        let mut reply = None;
        for i in targets {
            let alarm = state.alarms.get(i).copied().unwrap_or(0);
            let servo = &mut state.servos[i];
            let (error, params) = execute(servo, p, since);
            let error = ErrorBits(error.0 | alarm);
            let silent = (self.faults.silent.iter()).any(|&(sid, at)| sid == id && since >= at);
            if id != BROADCAST && !silent {
                let mut packet = Packet::status(id, error, params.as_slice()).expect("short");
                if rng.random_bool(self.faults.bad_checksum_rate.clamp(0.0, 1.0)) {
                    packet.corrupt_checksum();
                    state.corrupted += 1;
                }
                let servo = &state.servos[i];
                let late = (self.faults.late.iter())
                    .find(|(lid, _)| *lid == id)
                    .map_or(0, |(_, us)| *us);
                let delay = u64::from(servo.table[address::RETURN_DELAY as usize]) * 2 + late;
                reply = Some((packet, delay));
            }
        }
        reply
    }

    /// The report of every servo now.
    pub fn report(&self) -> Report {
        let state = self.state.lock().expect("emulator state");
        Report {
            servos: (state.servos.iter())
                .map(|s| ServoReport {
                    id: s.map.id,
                    joint: shared::hardware::servo_name(s.map.id, s.joint),
                    torque_enabled: s.torque_on(),
                    torque_changes: s.torque_changes.clone(),
                    goal_position: s.get16(address::GOAL_POSITION),
                    present_position: s.get16(address::PRESENT_POSITION),
                    torque_limit: s.get16(address::TORQUE_LIMIT),
                    torque_limit_at_enable: s.limit_at_enable,
                    return_delay_us: u32::from(s.table[address::RETURN_DELAY as usize]) * 2,
                })
                .collect(),
            instructions: state.instructions.clone(),
            corrupted_replies: state.corrupted,
            reply_us: state.reply.summary(),
            reply_late_us: state.reply_late.summary(),
            superseded_replies: state.superseded,
            answer_us: state.answer.summary(),
            imu_reads: state.imu_reads,
            realtime: self.realtime && !state.realtime_refused,
            torso_height_m: state.torso_height,
            torso_rpy: state.torso_rpy,
            torso_height_powered_m: state.powered_height,
            powered: state.powered,
            powered_travel_m: state.powered.map(|p| p.travel_m()),
            powered_speed_m_s: state.powered.filter(|p| p.seconds > 0.0).map(|p| {
                let [x, y] = p.travel_m();
                f64::from(x.hypot(y)) / p.seconds
            }),
            max_speed_while_limited_rad_s: state.max_limited_speed,
        }
    }
}

/// What a servo does with an instruction addressed to it: the error bits and parameters of
/// its answer.
fn execute(servo: &mut Servo, p: &Packet, since: f64) -> (ErrorBits, Vec<u8>) {
    let params = p.params();
    match p.code() {
        instruction::PING => (ErrorBits(0), Vec::new()),
        instruction::READ_DATA if params.len() == 2 => {
            let (at, len) = (usize::from(params[0]), usize::from(params[1]));
            if at + len > address::END {
                (ErrorBits(ErrorBits::RANGE), Vec::new())
            } else {
                (ErrorBits(0), servo.table[at..at + len].to_vec())
            }
        }
        instruction::WRITE_DATA if !params.is_empty() => {
            (servo.write(params[0], &params[1..], since), Vec::new())
        }
        _ => (ErrorBits(ErrorBits::INSTRUCTION), Vec::new()),
    }
}

fn sync_write(state: &mut State, params: &[u8], since: f64, joints: &std::ops::Range<usize>) {
    let [at, len, rest @ ..] = params else {
        return;
    };
    let n = 1 + usize::from(*len);
    for entry in rest.chunks_exact(n) {
        let mine = |s: &&mut Servo| s.map.id == entry[0] && joints.contains(&s.joint);
        if let Some(servo) = state.servos.iter_mut().find(mine) {
            servo.write(*at, &entry[1..], since);
        }
    }
}

/// The physics loop: every ms, each servo's goal (at its moving speed, its torque limit, torque
/// on or off) into the simulation, a step, and the present values back into the tables.
fn physics(sim: &mut Simulation, state: &Mutex<State>, stop: &AtomicBool, faults: &Faults) {
    let dt = sim.config().dt;
    let stall = sim.config().servo.stall_torque;
    let mut commands = sim.sensors().joint_angle;
    let start = Instant::now();
    let mut steps: u64 = 0;
    {
        let mut s = state.lock().expect("emulator state");
        for servo in &mut s.servos {
            // At power-on a servo's goal is where it stands.
            let q = sim.sensors().joint_angle[servo.joint];
            servo.target = q;
            let units = servo.map.units(q).to_le_bytes();
            servo.table[address::GOAL_POSITION as usize..][..2].copy_from_slice(&units);
        }
    }
    while !stop.load(Ordering::Relaxed) {
        {
            let mut s = state.lock().expect("emulator state");
            let since = s.start.elapsed().as_secs_f64();
            alarms(&mut s, faults, since);
            let present = sim.sensors().clone();
            let window = steps.is_multiple_of((0.1 / dt).round() as u64);
            let mut limited = [false; NUM_JOINTS];
            for servo in &mut s.servos {
                commands[servo.joint] = drive(servo, sim, &present, dt as f32, &mut limited);
                write_present(servo, &present, stall);
            }
            if window {
                limited_speed(&mut s, &limited, &present.joint_angle);
            }
            observe_truth(&mut s, &present, dt);
        }
        sim.set_commands(&commands);
        sim.step();
        steps += 1;
        let due = start + Duration::from_secs_f64(steps as f64 * dt);
        if due > Instant::now() {
            sleep_until(due);
        } else if Instant::now() - due > Duration::from_millis(50) {
            // Far behind (a busy machine): the emulated time slips rather than races.
            steps = (start.elapsed().as_secs_f64() / dt) as u64;
        }
    }
}

/// Every 0.1 s: the fastest any joint turned over the window while its moving speed was limited.
fn limited_speed(s: &mut State, limited: &[bool; NUM_JOINTS], angles: &[f32; NUM_JOINTS]) {
    let mut fastest = s.max_limited_speed;
    for ((since, &on), &now) in (s.limited_since.iter_mut()).zip(limited).zip(angles) {
        if let (Some(then), true) = (*since, on) {
            fastest = fastest.max((now - then).abs() / 0.1);
        }
        *since = on.then_some(now);
    }
    s.max_limited_speed = fastest;
}

/// The simulated truth of a physics step: the torso now, and while every servo has torque on,
/// its travel, time, lowest height and largest tilt.
fn observe_truth(s: &mut State, present: &sim_server::SensorState, dt: f64) {
    s.torso_height = present.torso_position[2];
    s.torso_rpy = present.torso_rpy;
    if s.servos.len() == NUM_JOINTS && s.servos.iter().all(Servo::torque_on) {
        s.powered_height = Some(present.torso_position[2]);
        let [x, y, z] = present.torso_position;
        if s.powered.is_none() && z < STOOD_M {
            return; // still getting up from lying
        }
        let tilt = present.torso_rpy[0].abs().max(present.torso_rpy[1].abs());
        let fall_height = s.fall_height_m;
        let p = s.powered.get_or_insert(Powered {
            from_m: [x, y],
            to_m: [x, y],
            seconds: 0.0,
            min_height_m: z,
            max_tilt_rad: tilt,
            falls: 0,
            below_fall_s: 0.0,
            below_now_s: 0.0,
            armed: false,
        });
        p.to_m = [x, y];
        p.seconds += dt;
        p.max_tilt_rad = p.max_tilt_rad.max(tilt);
        if !p.armed {
            p.armed = z >= fall_height;
            p.min_height_m = z;
        } else if z < fall_height {
            p.min_height_m = p.min_height_m.min(z);
            let before = p.below_now_s;
            p.below_now_s += dt;
            p.below_fall_s += dt;
            p.falls += u32::from(before < FALL_CONFIRM_S && p.below_now_s >= FALL_CONFIRM_S);
        } else {
            p.min_height_m = p.min_height_m.min(z);
            p.below_now_s = 0.0;
        }
    }
}

/// One servo's part of a physics step: its target moves towards the goal at the moving speed,
/// torque on or off, its torque limit; returns the target.
fn drive(
    servo: &mut Servo,
    sim: &mut Simulation,
    present: &sim_server::SensorState,
    dt: f32,
    limited: &mut [bool; NUM_JOINTS],
) -> f32 {
    let j = servo.joint;
    let goal = servo.map.angle(servo.get16(address::GOAL_POSITION));
    let speed = servo.get16(address::MOVING_SPEED) & 0x3FF;
    let max_step = if speed == 0 {
        f32::INFINITY
    } else {
        f32::from(speed) * ax12::RAD_S_PER_SPEED_UNIT * dt
    };
    servo.target += (goal - servo.target).clamp(-max_step, max_step);
    let on = servo.torque_on();
    let mode = if on {
        JointMode::Active
    } else {
        JointMode::Disabled
    };
    let joint = shared::Joint::from_index(j).expect("one of the 18 joints");
    sim.set_joint_mode(joint, mode);
    if !on {
        servo.target = present.joint_angle[j];
    }
    limited[j] = on && speed != 0;
    let limit = f32::from(servo.get16(address::TORQUE_LIMIT).min(1023)) / 1023.0;
    sim.set_torque_scale(joint, limit);
    servo.target
}

fn write_present(servo: &mut Servo, present: &sim_server::SensorState, stall: f32) {
    let j = servo.joint;
    let m = servo.map;
    let put = |table: &mut [u8; address::END], at: u8, v: u16| {
        table[usize::from(at)..][..2].copy_from_slice(&v.to_le_bytes());
    };
    let speed = m.sign * present.joint_velocity[j] / ax12::RAD_S_PER_SPEED_UNIT;
    let load = m.sign * present.joint_torque[j] / stall * 1023.0;
    put(
        &mut servo.table,
        address::PRESENT_POSITION,
        m.units(present.joint_angle[j]),
    );
    put(
        &mut servo.table,
        address::PRESENT_SPEED,
        ax12::to_signed_10bit(speed),
    );
    put(
        &mut servo.table,
        address::PRESENT_LOAD,
        ax12::to_signed_10bit(load),
    );
    servo.table[address::MOVING as usize] = u8::from(present.joint_velocity[j].abs() > 0.05);
}

/// Starts the overheat and overload faults due by `since`: the error bit, the temperature,
/// and torque off (the alarm shutdown).
fn alarms(s: &mut State, faults: &Faults, since: f64) {
    if s.alarms.len() != s.servos.len() {
        s.alarms = vec![0; s.servos.len()];
    }
    let due = |list: &[(u8, f64)], id: u8| list.iter().any(|(f, at)| *f == id && since >= *at);
    for i in 0..s.servos.len() {
        let id = s.servos[i].map.id;
        let mut bits = 0;
        if due(&faults.overheat, id) {
            bits |= ErrorBits::OVERHEATING;
            s.servos[i].table[address::PRESENT_TEMPERATURE as usize] = 78;
        }
        if due(&faults.overload, id) {
            bits |= ErrorBits::OVERLOAD;
        }
        if bits != 0 && s.alarms[i] == 0 && s.servos[i].torque_on() {
            s.servos[i].write(address::TORQUE_ENABLE, &[0], since);
        }
        s.alarms[i] = bits;
    }
}

/// This thread at real-time priority `priority` (`SCHED_FIFO`); false where the kernel refuses.
fn fifo(priority: i32) -> bool {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: sets this thread's (0) policy from a sched_param we own.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
}

fn micros(us: f64) -> Duration {
    Duration::from_nanos((us * 1e3) as u64)
}

fn sleep_until(at: Instant) {
    let now = Instant::now();
    if at > now {
        std::thread::sleep(at - now);
    }
}

/// Whether `port` has bytes within `ms`.
fn readable(port: &std::fs::File, ms: i32) -> std::io::Result<bool> {
    use std::os::fd::AsRawFd;
    let mut fd = libc::pollfd {
        fd: port.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one pollfd we own, for the call's duration.
    let n = unsafe { libc::poll(&mut fd, 1, ms) };
    if n < 0 {
        let e = std::io::Error::last_os_error();
        return if e.kind() == std::io::ErrorKind::Interrupted {
            Ok(false)
        } else {
            Err(e)
        };
    }
    if n > 0 && fd.revents & libc::POLLHUP != 0 && fd.revents & libc::POLLIN == 0 {
        // No slave end open at all (the emulator holds one, so this should not be): poll
        // returns at once in this state; a short back-off keeps it from spinning, short enough
        // not to delay a servo bus that opens the port now beyond its reply timeout.
        std::thread::sleep(Duration::from_millis(1));
        return Ok(false);
    }
    Ok(n > 0)
}

/// A pseudo-terminal: the master side the emulator serves and the slave's path, which the
/// servo bus opens as its serial port. The emulator keeps the slave open too, so that the
/// servo bus may close and open it again.
pub struct Pty {
    pub master: std::fs::File,
    _slave: std::fs::File,
    pub path: std::path::PathBuf,
}

impl Pty {
    pub fn open() -> std::io::Result<Pty> {
        use std::os::fd::FromRawFd;
        let last = std::io::Error::last_os_error;
        // SAFETY: plain libc calls on a descriptor this function owns; ptsname_r writes into
        // the buffer it is given.
        unsafe {
            let fd = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY);
            if fd < 0 {
                return Err(last());
            }
            let master = std::fs::File::from_raw_fd(fd);
            if libc::grantpt(fd) != 0 || libc::unlockpt(fd) != 0 {
                return Err(last());
            }
            let mut name = [0 as libc::c_char; 128];
            if libc::ptsname_r(fd, name.as_mut_ptr(), name.len()) != 0 {
                return Err(last());
            }
            let path = std::ffi::CStr::from_ptr(name.as_ptr())
                .to_string_lossy()
                .into_owned();
            let slave = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .custom_flags(libc::O_NOCTTY)
                .open(&path)?;
            raw(&slave)?;
            raw(&master)?;
            Ok(Pty {
                master,
                _slave: slave,
                path: path.into(),
            })
        }
    }
}

use std::os::unix::fs::OpenOptionsExt;

/// Raw mode: no echo, no line discipline, bytes as they are.
fn raw(file: &std::fs::File) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    // SAFETY: termios calls on a descriptor we own, with a termios struct we own.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        if libc::tcgetattr(file.as_raw_fd(), &mut t) != 0 {
            return Err(std::io::Error::last_os_error());
        }
        libc::cfmakeraw(&mut t);
        if libc::tcsetattr(file.as_raw_fd(), libc::TCSANOW, &t) != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}
