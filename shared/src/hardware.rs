//! `[hardware]`: the real robot. With `kind = "dynamixel"` the process `servo-bus` takes
//! `sim-server`'s place on the bus of the run: it drives the PhantomX's 18 AX-12A servos over
//! Dynamixel protocol 1.0 and publishes the `BodyState` the legs and the coordinator consume.
//! Without the table a run is the simulator's, unchanged.
//!
//! ```toml
//! [hardware]
//! kind = "dynamixel"
//! port = "/dev/ttyUSB0"        # the USB2AX / U2D2 (one chain for all 18 servos)
//! baud = 1000000
//! # ids = [2, 4, 6, ...]       # 18 servo ids in joint order (L1 coxa, femur, tibia, L2 ...);
//! #                            # the default is the PhantomX's (odd right, even left)
//! # offsets = [0.0, ...]       # rad: each joint's angle where its servo reads 512 (calibrate)
//! # signs = [1, ...]           # +1 or -1: the servo turns with the URDF axis or against it
//! # bus = "per-leg"            # with leg_ports = ["/dev/ttyUSB0", ...] in leg order
//! command_timeout_ms = 100     # the dead-man: hold, then torque off after twice this
//! ```

use crate::config::{ConfigError, ensure};
use crate::topology::{JOINTS_PER_LEG, JointKind, LEG_COUNT, Leg, NUM_JOINTS, joint_name};
use serde::{Deserialize, Serialize};

/// What drives the robot's joints.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum HardwareKind {
    /// AX-12A servos on Dynamixel protocol 1.0 (the PhantomX MK-II).
    #[default]
    Dynamixel,
}

/// How the servos are chained.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum BusLayout {
    /// One half-duplex chain for all 18 servos on `port` (the PhantomX as built).
    #[default]
    One,
    /// One port per leg (`leg_ports`), each with that leg's three servos, read in parallel.
    PerLeg,
}

/// The `[hardware]` table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HardwareConfig {
    pub kind: HardwareKind,
    /// The serial device of the chain (`bus = "one"`).
    pub port: String,
    /// Baud rate of every port (the AX-12A's default is 1 000 000).
    pub baud: u32,
    /// The servo id of each joint, in joint order (L1 coxa, femur, tibia, L2 …, R3 tibia).
    pub ids: [u8; NUM_JOINTS],
    /// Each joint's angle (rad, URDF convention) at which its servo reads its centre, 512.
    pub offsets: [f32; NUM_JOINTS],
    /// +1 where the servo's positive turn is the URDF joint's positive turn, −1 where it is
    /// the opposite.
    pub signs: [i8; NUM_JOINTS],
    pub bus: BusLayout,
    /// `bus = "per-leg"`: the six ports, in leg order L1 L2 L3 R1 R2 R3.
    pub leg_ports: Vec<String>,
    /// The servos' return delay time, µs (0..=510, a multiple of 2). Written to every servo at
    /// start-up; the AX-12A's factory setting is 500.
    pub return_delay_us: u32,
    /// How long the servo bus waits for a status packet beyond its wire time, ms.
    pub reply_timeout_ms: f32,
    /// Tries of a transaction that got no reply or a corrupt one.
    pub tries: u32,
    /// While stepping, a servo whose state read got no usable reply in `tries` tries keeps its
    /// last reading for that step (counted as a missed read); this many missed steps in a row
    /// of one servo stop the run, named. 0: the first missed read stops it. The dry run and
    /// the start-up are never lenient.
    pub missed_reads: u32,
    /// The dead-man: when no complete set of the six legs' commands has arrived for this
    /// long, the servos hold their present position; after as long again torque goes off.
    pub command_timeout_ms: u64,
    /// The servos' torque limit, a fraction of their maximum torque (set before torque on).
    pub torque_limit: f32,
    /// Joint speed of the moves to an episode's first pose (start-up and between episodes),
    /// rad/s.
    pub pose_speed: f32,
    /// A foot touches the ground when its femur's and tibia's loads add up to more than this
    /// share of the maximum torque (standing on six feet they add up to 0.15, a lifted leg's
    /// to 0.03).
    pub contact_load: f32,
    /// The id of an IMU on the (first) chain, which answers protocol 1.0 reads of its roll,
    /// pitch and heading (docs/hardware.md, *An IMU*; `dxl-emulator --imu ID` emulates one).
    /// Unset: the robot has none, and roll, pitch and heading are the feet's estimate. A walk
    /// trained with `controller.imu = true` needs one.
    pub imu_id: Option<u8>,
}

/// The PhantomX MK-II's servo ids: front, middle, rear rows of 6 (1–6, 7–12, 13–18), in each
/// row coxa, femur, tibia pairs, the right servo odd and the left even.
pub const PHANTOMX_IDS: [u8; NUM_JOINTS] = phantomx_ids();

const fn phantomx_ids() -> [u8; NUM_JOINTS] {
    let mut ids = [0; NUM_JOINTS];
    let mut j = 0;
    while j < NUM_JOINTS {
        let (leg, joint) = (j / JOINTS_PER_LEG, j % JOINTS_PER_LEG);
        let (row, left) = (leg % 3, leg < 3);
        ids[j] = (6 * row + 2 * joint + 1 + left as usize) as u8;
        j += 1;
    }
    ids
}

impl Default for HardwareConfig {
    fn default() -> Self {
        HardwareConfig {
            kind: HardwareKind::Dynamixel,
            port: "/dev/ttyUSB0".into(),
            baud: 1_000_000,
            ids: PHANTOMX_IDS,
            offsets: [0.0; NUM_JOINTS],
            signs: [1; NUM_JOINTS],
            bus: BusLayout::One,
            leg_ports: Vec::new(),
            return_delay_us: 500,
            reply_timeout_ms: 3.0,
            tries: 3,
            missed_reads: 3,
            command_timeout_ms: 100,
            torque_limit: 1.0,
            pose_speed: 1.0,
            contact_load: 0.07,
            imu_id: None,
        }
    }
}

/// The joint a servo drives, for messages: `servo 7 (R2 coxa)`.
pub fn servo_name(id: u8, joint: usize) -> String {
    let leg = Leg::ALL[joint / JOINTS_PER_LEG];
    let kind = JointKind::ALL[joint % JOINTS_PER_LEG];
    format!("servo {id} ({})", joint_name(leg, kind))
}

impl HardwareConfig {
    /// Checks every key; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        ensure(
            [
                57_600, 115_200, 200_000, 250_000, 400_000, 500_000, 1_000_000,
            ]
            .contains(&self.baud),
            "hardware.baud",
            format!(
                "{} is not an AX-12A baud rate (57600, 115200, 200000, 250000, 400000, 500000, \
                 1000000)",
                self.baud
            ),
        )?;
        ensure(
            self.imu_id.is_none_or(|id| id <= 253),
            "hardware.imu_id",
            "protocol 1.0 ids are 0..=253",
        )?;
        self.validate_ids()?;
        self.validate_ports()?;
        for (j, s) in self.signs.iter().enumerate() {
            ensure(
                *s == 1 || *s == -1,
                "hardware.signs",
                format!("joint {j} has {s}: each sign is 1 or -1"),
            )?;
        }
        for (j, o) in self.offsets.iter().enumerate() {
            ensure(
                o.is_finite() && o.abs() <= 1.0,
                "hardware.offsets",
                format!("joint {j} has {o} rad: an offset is within ±1 rad (recalibrate)"),
            )?;
        }
        ensure(
            self.return_delay_us <= 510 && self.return_delay_us.is_multiple_of(2),
            "hardware.return_delay_us",
            "must be an even number of µs in 0..=510 (the AX-12A counts it in 2 µs)",
        )?;
        self.validate_timing()
    }

    fn validate_ids(&self) -> Result<(), ConfigError> {
        for (j, &id) in self.ids.iter().enumerate() {
            ensure(
                id <= 253,
                "hardware.ids",
                format!("joint {j} has id {id}: protocol 1.0 ids are 0..=253"),
            )?;
            if self.imu_id == Some(id) {
                return Err(ConfigError::invalid(
                    "hardware.imu_id",
                    format!("id {id} is joint {j}'s servo's"),
                ));
            }
            if let Some(k) = self.ids[..j].iter().position(|&other| other == id) {
                return Err(ConfigError::invalid(
                    "hardware.ids",
                    format!("id {id} is given to joints {k} and {j}"),
                ));
            }
        }
        Ok(())
    }

    fn validate_ports(&self) -> Result<(), ConfigError> {
        match self.bus {
            BusLayout::One => ensure(
                !self.port.is_empty() && self.leg_ports.is_empty(),
                "hardware.port",
                "one chain needs a port, and no leg_ports (those are for bus = \"per-leg\")",
            ),
            BusLayout::PerLeg => ensure(
                self.leg_ports.len() == LEG_COUNT && self.leg_ports.iter().all(|p| !p.is_empty()),
                "hardware.leg_ports",
                format!(
                    "bus = \"per-leg\" needs six ports in leg order, got {}",
                    self.leg_ports.len()
                ),
            ),
        }
    }

    fn validate_timing(&self) -> Result<(), ConfigError> {
        ensure(
            self.reply_timeout_ms.is_finite() && (0.1..=1000.0).contains(&self.reply_timeout_ms),
            "hardware.reply_timeout_ms",
            "must be in 0.1..=1000",
        )?;
        ensure(
            (1..=10).contains(&self.tries),
            "hardware.tries",
            "must be in 1..=10",
        )?;
        ensure(
            self.missed_reads <= 50,
            "hardware.missed_reads",
            "must be in 0..=50 (steps in a row a servo may go unread, its last reading standing \
             in)",
        )?;
        ensure(
            (10..=10_000).contains(&self.command_timeout_ms),
            "hardware.command_timeout_ms",
            "must be in 10..=10000",
        )?;
        ensure(
            self.torque_limit.is_finite() && self.torque_limit > 0.0 && self.torque_limit <= 1.0,
            "hardware.torque_limit",
            "must be in (0, 1]: a fraction of the servo's maximum torque",
        )?;
        ensure(
            self.pose_speed.is_finite() && (0.2..=6.0).contains(&self.pose_speed),
            "hardware.pose_speed",
            "must be in 0.2..=6 rad/s (the AX-12A turns at most 6.2; slower, a move across a \
             joint's range outlasts the run's start-up wait)",
        )?;
        ensure(
            self.contact_load.is_finite() && (0.0..1.0).contains(&self.contact_load),
            "hardware.contact_load",
            "must be in 0..1",
        )
    }

    /// The ports and, for each, the joints on it (one chain: all 18; per leg: the leg's 3).
    pub fn chains(&self) -> Vec<(String, Vec<usize>)> {
        match self.bus {
            BusLayout::One => vec![(self.port.clone(), (0..NUM_JOINTS).collect())],
            BusLayout::PerLeg => (self.leg_ports.iter().enumerate())
                .map(|(leg, p)| {
                    let joints = leg * JOINTS_PER_LEG..(leg + 1) * JOINTS_PER_LEG;
                    (p.clone(), joints.collect())
                })
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phantomx_ids_are_odd_right_even_left_by_row() {
        assert_eq!(&PHANTOMX_IDS[..3], &[2, 4, 6]); // L1
        assert_eq!(&PHANTOMX_IDS[3..6], &[8, 10, 12]); // L2
        assert_eq!(&PHANTOMX_IDS[9..12], &[1, 3, 5]); // R1
        assert_eq!(&PHANTOMX_IDS[15..], &[13, 15, 17]); // R3
        let mut sorted = PHANTOMX_IDS;
        sorted.sort();
        assert_eq!(sorted, std::array::from_fn(|i| i as u8 + 1));
        assert!(HardwareConfig::default().validate().is_ok());
    }

    #[test]
    fn bad_keys_are_refused_by_name() {
        let bad = |f: &dyn Fn(&mut HardwareConfig), key: &str| {
            let mut c = HardwareConfig::default();
            f(&mut c);
            let e = c.validate().expect_err(key).to_string();
            assert!(e.contains(key), "{e}");
        };
        bad(&|c| c.baud = 9600, "hardware.baud");
        bad(&|c| c.ids[4] = c.ids[0], "hardware.ids");
        bad(&|c| c.ids[0] = 254, "hardware.ids");
        bad(&|c| c.signs[3] = 0, "hardware.signs");
        bad(&|c| c.offsets[3] = f32::NAN, "hardware.offsets");
        bad(&|c| c.return_delay_us = 3, "hardware.return_delay_us");
        bad(&|c| c.bus = BusLayout::PerLeg, "hardware.leg_ports");
        bad(&|c| c.command_timeout_ms = 0, "hardware.command_timeout_ms");
        bad(&|c| c.torque_limit = 1.5, "hardware.torque_limit");
        assert_eq!(servo_name(7, 12), "servo 7 (R2_coxa)");
    }
}
