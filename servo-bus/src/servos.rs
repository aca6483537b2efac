//! The robot's 18 servos on their chains: check, prepare, read the state, write the goals,
//! move to a pose at a bounded speed, hold, and torque off.

use crate::ax12::{self, JointMap, address, u16_at};
use crate::chain::{Chain, ChainError, ChainStats};
use crate::imu;
use crate::protocol::{BROADCAST, Packet};
use shared::NUM_JOINTS;
use shared::hardware::HardwareConfig;
use std::time::{Duration, Instant};

/// How long a reply may be late during the start-up (the dry run, the preparation), ms, when
/// `hardware.reply_timeout_ms` is shorter.
pub const START_UP_TIMEOUT_MS: f32 = 20.0;

/// What the servos said in one read of all 18.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Readings {
    pub angle: [f32; NUM_JOINTS],
    pub speed: [f32; NUM_JOINTS],
    /// Signed share of the maximum torque.
    pub load: [f32; NUM_JOINTS],
    pub voltage: [f32; NUM_JOINTS],
    pub temperature: [u8; NUM_JOINTS],
    /// The IMU's roll, pitch and heading since it powered on, rad (`hardware.imu_id`).
    pub imu: Option<[f32; 3]>,
}

/// One servo's answer to the dry run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ServoInfo {
    pub id: u8,
    pub joint: String,
    pub model: u16,
    pub firmware: u8,
    pub voltage: f32,
    pub temperature: u8,
    pub position: u16,
}

/// The chains and the joints on each.
pub struct ServoSet {
    chains: Vec<(Chain, Vec<usize>)>,
    pub maps: [JointMap; NUM_JOINTS],
    config: HardwareConfig,
    /// The last read.
    pub last: Readings,
    /// When each chain's part of the last read began and ended (chains of their own are read
    /// at once: these spans overlap).
    pub last_read_spans: Vec<(Instant, Instant)>,
    /// Whether torque may be on (false after `torque_off`).
    powered: bool,
    /// Each servo's missed state reads in a row (see `hardware.missed_reads`), and whether it
    /// has been read at all (a missed read keeps the last reading only if there is one).
    missed: [u32; NUM_JOINTS],
    read_once: [bool; NUM_JOINTS],
    /// Whether a missed read may stand in for a step (set by `lenient`).
    lenient: bool,
    /// The IMU's missed reads in a row (it is read on the first chain, after the servos).
    imu_missed: u32,
}

impl ServoSet {
    /// Opens every port of the config. Until [`ServoSet::start_stepping`] a reply may be
    /// [`START_UP_TIMEOUT_MS`] late: the start-up is not timed, and the run's other processes
    /// load their networks on the same cores meanwhile.
    pub fn open(h: &HardwareConfig, model: &robot::RobotModel) -> Result<ServoSet, ChainError> {
        let mut chains = Vec::new();
        for (port, joints) in h.chains() {
            let chain = Chain::open(
                &port,
                h.baud,
                h.return_delay_us,
                h.reply_timeout_ms.max(START_UP_TIMEOUT_MS),
                h.tries,
            )?;
            chains.push((chain, joints));
        }
        Ok(ServoSet {
            chains,
            maps: JointMap::all(h, model),
            config: h.clone(),
            last: Readings::default(),
            last_read_spans: Vec::new(),
            powered: false,
            missed: [0; NUM_JOINTS],
            read_once: [false; NUM_JOINTS],
            lenient: false,
            imu_missed: 0,
        })
    }

    /// Every chain's counts, by port.
    pub fn stats(&self) -> Vec<(String, ChainStats)> {
        (self.chains.iter())
            .map(|(c, _)| (c.name().to_string(), c.stats))
            .collect()
    }

    /// The dry run: pings every servo and reads its model, firmware, voltage and temperature.
    /// Torque stays off.
    pub fn check(&mut self) -> Result<Vec<ServoInfo>, ChainError> {
        let mut out = Vec::new();
        for (chain, joints) in &mut self.chains {
            for &j in joints.iter() {
                let id = self.maps[j].id;
                chain.request(&Packet::ping(id), (id, j), 0)?;
                let head =
                    chain.request(&Packet::read(id, address::MODEL_NUMBER, 3), (id, j), 3)?;
                let tail =
                    chain.request(&Packet::read(id, address::PRESENT_POSITION, 8), (id, j), 8)?;
                let (head, tail) = (head.params(), tail.params());
                // The dry run's reading is each servo's first: a missed read later keeps it.
                store(&self.maps[j], j, tail, &mut self.last);
                self.read_once[j] = true;
                out.push(ServoInfo {
                    id,
                    joint: shared::hardware::servo_name(id, j),
                    model: u16_at(head, 0),
                    firmware: head[2],
                    voltage: f32::from(tail[6]) / 10.0,
                    temperature: tail[7],
                    position: u16_at(tail, 0),
                });
            }
        }
        if let (Some(id), Some((chain, _))) = (self.config.imu_id, self.chains.first_mut()) {
            let who = (id, imu::WHO);
            chain.request(&Packet::ping(id), who, 0)?;
            let head = chain.request(&Packet::read(id, address::MODEL_NUMBER, 2), who, 2)?;
            let model = u16_at(head.params(), 0);
            if model != imu::MODEL {
                return Err(ChainError::ImuModel { id, model });
            }
            let reply = chain.request(&imu_read(id), who, imu::ATTITUDE_LEN.into())?;
            self.last.imu = Some(imu::decode(reply.params()));
        }
        Ok(out)
    }

    /// Before torque goes on: every servo is an AX-12A; the return delay, the torque limit
    /// and the moving speed are set. Torque stays off.
    pub fn prepare(&mut self) -> Result<(), ChainError> {
        let delay = (self.config.return_delay_us / 2) as u8;
        let limit = (self.config.torque_limit * 1023.0).round() as u16;
        for (chain, joints) in &mut self.chains {
            for &j in joints.iter() {
                let id = self.maps[j].id;
                let model =
                    chain.request(&Packet::read(id, address::MODEL_NUMBER, 2), (id, j), 2)?;
                let model = u16_at(model.params(), 0);
                if model != ax12::MODEL_AX12A {
                    return Err(ChainError::Model {
                        servo: shared::hardware::servo_name(id, j),
                        model,
                    });
                }
                let write = |a: u8, d: &[u8]| Packet::write(id, a, d).expect("short");
                chain.request(&write(address::RETURN_DELAY, &[delay]), (id, j), 0)?;
                chain.set_return_delay(self.config.return_delay_us);
                chain.request(
                    &write(address::TORQUE_LIMIT, &limit.to_le_bytes()),
                    (id, j),
                    0,
                )?;
            }
        }
        Ok(())
    }

    /// From now on (after the start-up's checks): replies within `hardware.reply_timeout_ms`,
    /// and a servo's missed state read tolerated for `hardware.missed_reads` reads in a row,
    /// its last reading standing in (never before its first reading).
    pub fn start_stepping(&mut self) {
        let timeout = Duration::from_secs_f32(self.config.reply_timeout_ms / 1000.0);
        for (chain, _) in &mut self.chains {
            chain.set_reply_timeout(timeout);
        }
        self.lenient = true;
    }

    /// Reads every servo's position, speed, load, voltage and temperature, and the IMU's
    /// attitude if there is one. Chains of their own (`bus = "per-leg"`) are read at once,
    /// each on a thread of its own for the read; the IMU after them, on the first.
    pub fn read(&mut self) -> Result<&Readings, ChainError> {
        self.read_servos()?;
        self.read_imu()?;
        Ok(&self.last)
    }

    /// The IMU's part of a read: a missed one keeps its last reading as a servo's does.
    fn read_imu(&mut self) -> Result<(), ChainError> {
        let (Some(id), Some((chain, _))) = (self.config.imu_id, self.chains.first_mut()) else {
            return Ok(());
        };
        let allowed = if self.lenient {
            self.config.missed_reads
        } else {
            0
        };
        match chain.request(&imu_read(id), (id, imu::WHO), imu::ATTITUDE_LEN.into()) {
            Ok(reply) => {
                self.imu_missed = 0;
                self.last.imu = Some(imu::decode(reply.params()));
            }
            Err(e) if e.is_transient() && self.last.imu.is_some() && self.imu_missed < allowed => {
                self.imu_missed += 1;
                chain.stats.missed_reads += 1;
            }
            Err(e) => return Err(e),
        }
        Ok(())
    }

    fn read_servos(&mut self) -> Result<(), ChainError> {
        let maps = &self.maps;
        let allowed = if self.lenient {
            self.config.missed_reads
        } else {
            0
        };
        self.last_read_spans.clear();
        if let [(chain, joints)] = self.chains.as_mut_slice() {
            let start = Instant::now();
            let mut servos = Servos {
                maps,
                readings: &mut self.last,
                missed: &mut self.missed,
                read_once: &mut self.read_once,
                allowed,
            };
            servos.read_chain(chain, joints)?;
            self.last_read_spans.push((start, Instant::now()));
            return Ok(());
        }
        let now = Instant::now();
        let mut parts = [self.last; shared::LEG_COUNT];
        let mut missed = [self.missed; shared::LEG_COUNT];
        let mut read_once = [self.read_once; shared::LEG_COUNT];
        let mut spans = [(now, now); shared::LEG_COUNT];
        let mut results: [Result<(), ChainError>; shared::LEG_COUNT] =
            std::array::from_fn(|_| Ok(()));
        std::thread::scope(|scope| {
            let chains = (self.chains.iter_mut().zip(&mut parts))
                .zip(missed.iter_mut().zip(&mut read_once))
                .zip(&mut results)
                .zip(&mut spans);
            for (((((chain, joints), part), (missed, read_once)), result), span) in chains {
                scope.spawn(move || {
                    let start = Instant::now();
                    let mut servos = Servos {
                        maps,
                        readings: part,
                        missed,
                        read_once,
                        allowed,
                    };
                    *result = servos.read_chain(chain, joints);
                    *span = (start, Instant::now());
                });
            }
        });
        for result in results {
            result?;
        }
        self.last_read_spans
            .extend_from_slice(&spans[..self.chains.len()]);
        self.merge(&parts, &missed, &read_once);
        Ok(())
    }

    /// Each chain's part of a parallel read, for the joints on it.
    fn merge(
        &mut self,
        parts: &[Readings],
        missed: &[[u32; NUM_JOINTS]],
        read_once: &[[bool; NUM_JOINTS]],
    ) {
        let chains = self
            .chains
            .iter()
            .zip(parts)
            .zip(missed.iter().zip(read_once));
        for (((_, joints), part), (missed, read_once)) in chains {
            for &j in joints {
                self.missed[j] = missed[j];
                self.read_once[j] = read_once[j];
                self.last.angle[j] = part.angle[j];
                self.last.speed[j] = part.speed[j];
                self.last.load[j] = part.load[j];
                self.last.voltage[j] = part.voltage[j];
                self.last.temperature[j] = part.temperature[j];
            }
        }
    }

    /// One SYNC_WRITE per chain of a two-byte register of every servo on it.
    fn sync_write(&mut self, at: u8, value: impl Fn(usize) -> u16) -> Result<(), ChainError> {
        for (chain, joints) in &mut self.chains {
            let data: [[u8; 2]; NUM_JOINTS] = std::array::from_fn(|j| value(j).to_le_bytes());
            let entries = joints.iter().map(|&j| (self.maps[j].id, &data[j][..]));
            let packet = Packet::sync_write(at, 2, entries).expect("18 servos fit");
            chain.send(&packet)?;
        }
        Ok(())
    }

    /// Sends the 18 goals (rad), clamped to the URDF's limits.
    pub fn write_goals(&mut self, goals: &[f32; NUM_JOINTS]) -> Result<(), ChainError> {
        let maps = self.maps;
        self.sync_write(address::GOAL_POSITION, |j| maps[j].goal(goals[j]))
    }

    /// Every servo holds the position it read last.
    pub fn hold(&mut self) -> Result<(), ChainError> {
        let here = self.last.angle;
        self.write_goals(&here)
    }

    fn torque(&mut self, on: bool) -> Result<(), ChainError> {
        let packet =
            Packet::write(BROADCAST, address::TORQUE_ENABLE, &[u8::from(on)]).expect("short");
        for (chain, _) in &mut self.chains {
            chain.send(&packet)?;
        }
        Ok(())
    }

    /// Torque off on every servo (a broadcast on each chain, sent twice).
    pub fn torque_off(&mut self) -> Result<(), ChainError> {
        self.powered = false;
        let first = self.torque(false);
        std::thread::sleep(Duration::from_millis(2));
        first.and(self.torque(false))
    }

    pub fn powered(&self) -> bool {
        self.powered
    }

    /// From wherever the robot is, to `pose` at `speed` rad/s at most: goals at the present
    /// position, torque on, a bounded moving speed, the pose, then wait until every joint is
    /// within 0.05 rad (or the move's time and 2 s more have passed). The moving speed is
    /// unlimited again afterwards (the legs' goals are tracked at the servo's own speed).
    pub fn move_to(&mut self, pose: &[f32; NUM_JOINTS], speed: f32) -> Result<(), ChainError> {
        self.read()?;
        self.hold()?;
        self.torque(true)?;
        self.powered = true;
        let units = ax12::moving_speed(speed);
        self.sync_write(address::MOVING_SPEED, |_| units)?;
        self.write_goals(pose)?;
        let far = (self.last.angle.iter().zip(pose))
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        let until = Instant::now() + Duration::from_secs_f32(far / speed + 2.0);
        loop {
            std::thread::sleep(Duration::from_millis(20));
            if crate::signals::terminated() {
                self.torque_off()?;
                return Err(ChainError::Other(
                    "SIGINT/SIGTERM during a move between poses: torque off".into(),
                ));
            }
            let angle = self.read()?.angle;
            let off = (angle.iter().zip(pose).zip(&self.maps))
                .map(|((a, b), m)| (a - b.clamp(m.lower, m.upper)).abs())
                .fold(0f32, f32::max);
            if off < 0.05 || Instant::now() > until {
                break;
            }
        }
        self.sync_write(address::MOVING_SPEED, |_| 0)
    }

    /// Calibration: the offsets that make the present positions read as `reference` (rad).
    pub fn offsets_for(
        &mut self,
        reference: &[f32; NUM_JOINTS],
    ) -> Result<[f32; NUM_JOINTS], ChainError> {
        self.read()?;
        let mut offsets = [0.0; NUM_JOINTS];
        for j in 0..NUM_JOINTS {
            let m = self.maps[j];
            // angle = offset + sign·(units − 512)·unit, so with the present units fixed:
            offsets[j] = reference[j] - (self.last.angle[j] - m.offset);
        }
        Ok(offsets)
    }
}

/// The readings a chain's read fills, and its servos' missed reads in a row.
struct Servos<'a> {
    maps: &'a [JointMap; NUM_JOINTS],
    readings: &'a mut Readings,
    missed: &'a mut [u32; NUM_JOINTS],
    read_once: &'a mut [bool; NUM_JOINTS],
    /// Missed reads in a row a servo may have before its error stops the read.
    allowed: u32,
}

impl Servos<'_> {
    /// Reads the servos of one chain. A servo whose reply is missing or corrupt in every try
    /// keeps its last reading, up to `allowed` reads in a row.
    fn read_chain(&mut self, chain: &mut Chain, joints: &[usize]) -> Result<(), ChainError> {
        for &j in joints {
            let m = &self.maps[j];
            let read = Packet::read(m.id, address::PRESENT_POSITION, ax12::STATE_LEN);
            let reply = match chain.request(&read, (m.id, j), usize::from(ax12::STATE_LEN)) {
                Ok(reply) => reply,
                Err(e)
                    if e.is_transient() && self.read_once[j] && self.missed[j] < self.allowed =>
                {
                    self.missed[j] += 1;
                    chain.stats.missed_reads += 1;
                    continue;
                }
                Err(e) => return Err(e),
            };
            self.missed[j] = 0;
            self.read_once[j] = true;
            store(m, j, reply.params(), self.readings);
        }
        Ok(())
    }
}

/// The IMU's attitude read.
fn imu_read(id: u8) -> Packet {
    Packet::read(id, imu::ATTITUDE, imu::ATTITUDE_LEN)
}

/// Joint `j`'s reading from the 8 bytes from its present position on (`p`).
fn store(m: &JointMap, j: usize, p: &[u8], r: &mut Readings) {
    r.angle[j] = m.angle(u16_at(p, 0));
    r.speed[j] = m.speed(u16_at(p, 2));
    r.load[j] = m.load(u16_at(p, 4));
    r.voltage[j] = f32::from(p[6]) / 10.0;
    r.temperature[j] = p[7];
}

impl Drop for ServoSet {
    /// Whatever ends the process short of SIGKILL, torque goes off.
    fn drop(&mut self) {
        if self.powered {
            let _ = self.torque_off();
        }
    }
}
