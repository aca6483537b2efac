//! The AX-12A: the control table addresses used here and the units of its registers.

use shared::hardware::HardwareConfig;
use std::f32::consts::PI;

/// Control table addresses (two-byte values are little-endian at the address and the next).
pub mod address {
    pub const MODEL_NUMBER: u8 = 0;
    pub const FIRMWARE: u8 = 2;
    pub const ID: u8 = 3;
    pub const RETURN_DELAY: u8 = 5;
    pub const CW_ANGLE_LIMIT: u8 = 6;
    pub const CCW_ANGLE_LIMIT: u8 = 8;
    pub const MAX_TORQUE: u8 = 14;
    pub const ALARM_SHUTDOWN: u8 = 18;
    pub const TORQUE_ENABLE: u8 = 24;
    pub const GOAL_POSITION: u8 = 30;
    pub const MOVING_SPEED: u8 = 32;
    pub const TORQUE_LIMIT: u8 = 34;
    pub const PRESENT_POSITION: u8 = 36;
    pub const PRESENT_SPEED: u8 = 38;
    pub const PRESENT_LOAD: u8 = 40;
    pub const PRESENT_VOLTAGE: u8 = 42;
    pub const PRESENT_TEMPERATURE: u8 = 43;
    pub const MOVING: u8 = 46;
    /// The table's length.
    pub const END: usize = 50;
}

/// The model number an AX-12A answers with.
pub const MODEL_AX12A: u16 = 12;

/// Bytes the servo bus reads from each servo every step: present position, speed, load,
/// voltage and temperature (addresses 36..44).
pub const STATE_LEN: u8 = 8;

/// A position unit: the AX-12A's 0..=1023 spans 300°.
pub const RAD_PER_UNIT: f32 = 300.0 / 1024.0 * PI / 180.0;
/// A speed unit: 0.111 rpm.
pub const RAD_S_PER_SPEED_UNIT: f32 = 0.111 * 2.0 * PI / 60.0;
/// The centre of the position range: the joint's offset angle.
pub const CENTRE: i32 = 512;

/// A register's signed magnitude: bits 0–9 the value, bit 10 the direction (set: clockwise,
/// negative here).
pub fn signed_10bit(raw: u16) -> f32 {
    let v = f32::from(raw & 0x3FF);
    if raw & 0x400 != 0 { -v } else { v }
}

/// The register of a signed magnitude (clamped to 1023).
pub fn to_signed_10bit(v: f32) -> u16 {
    let m = v.abs().round().min(1023.0) as u16;
    if v < 0.0 { m | 0x400 } else { m }
}

/// How one joint's angle maps to its servo's units: `units = 512 + sign · (q − offset) / unit`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointMap {
    pub id: u8,
    pub offset: f32,
    pub sign: f32,
    /// The URDF's limits, rad: goals are clamped to them.
    pub lower: f32,
    pub upper: f32,
}

impl JointMap {
    /// Every joint's map from the config and the model's limits.
    pub fn all(h: &HardwareConfig, model: &robot::RobotModel) -> [JointMap; shared::NUM_JOINTS] {
        std::array::from_fn(|j| JointMap {
            id: h.ids[j],
            offset: h.offsets[j],
            sign: f32::from(h.signs[j]),
            lower: model.joints[j].lower,
            upper: model.joints[j].upper,
        })
    }

    /// The goal position register of angle `q`, clamped to the joint's limits and the
    /// servo's range.
    pub fn goal(&self, q: f32) -> u16 {
        let q = if q.is_finite() { q } else { self.offset };
        let q = q.clamp(self.lower, self.upper);
        let units = CENTRE as f32 + self.sign * (q - self.offset) / RAD_PER_UNIT;
        units.round().clamp(0.0, 1023.0) as u16
    }

    /// The position register a servo at joint angle `q` reads (unclamped but for the range).
    pub fn units(&self, q: f32) -> u16 {
        let units = CENTRE as f32 + self.sign * (q - self.offset) / RAD_PER_UNIT;
        units.round().clamp(0.0, 1023.0) as u16
    }

    /// The joint angle of a position register.
    pub fn angle(&self, units: u16) -> f32 {
        self.offset + self.sign * (i32::from(units & 0x3FF) - CENTRE) as f32 * RAD_PER_UNIT
    }

    /// The joint speed of a present-speed register, rad/s.
    pub fn speed(&self, raw: u16) -> f32 {
        self.sign * signed_10bit(raw) * RAD_S_PER_SPEED_UNIT
    }

    /// The joint's load of a present-load register, a signed share of the maximum torque.
    pub fn load(&self, raw: u16) -> f32 {
        self.sign * signed_10bit(raw) / 1023.0
    }
}

/// The moving-speed register of a joint speed, rad/s (at least 1: 0 means "no limit").
pub fn moving_speed(rad_s: f32) -> u16 {
    (rad_s / RAD_S_PER_SPEED_UNIT).round().clamp(1.0, 1023.0) as u16
}

/// A little-endian two-byte register.
pub fn u16_at(bytes: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([bytes[at], bytes[at + 1]])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angles_round_trip_through_the_registers_within_half_a_unit() {
        let model = robot::RobotModel::phantomx().unwrap();
        let mut h = HardwareConfig::default();
        h.offsets[4] = 0.1;
        h.signs[4] = -1;
        let maps = JointMap::all(&h, &model);
        for (j, m) in maps.iter().enumerate() {
            for q in [-0.5f32, 0.0, 0.3, 1.0] {
                let q = q.clamp(m.lower, m.upper);
                let back = m.angle(m.goal(q));
                assert!(
                    (back - q).abs() <= RAD_PER_UNIT / 2.0 + 1e-6,
                    "joint {j}: {q} → {back}"
                );
            }
            assert_eq!(m.goal(10.0), m.goal(m.upper), "clamped to the URDF limit");
            assert_eq!(m.goal(f32::NAN), m.goal(m.offset));
        }
        assert_eq!(maps[0].goal(0.0), 512);
        assert!(
            maps[4].goal(0.2) < 512,
            "a negative sign turns the other way"
        );
        assert_eq!(signed_10bit(to_signed_10bit(-300.0)), -300.0);
        assert_eq!(signed_10bit(0x400 | 5), -5.0);
        assert_eq!(moving_speed(0.0), 1);
    }
}
