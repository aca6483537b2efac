//! An IMU on the servo bus (`hardware.imu_id`): a protocol 1.0 device, as a microcontroller
//! board with an IMU that answers on the Dynamixel bus is (ROBOTIS's OpenCR does so for the
//! TurtleBot3, with a control table of its own). This one's table, which its firmware (or
//! `dxl-emulator --imu ID`) serves: the model number at 0 (2 bytes, [`MODEL`]), the firmware
//! version at 2, and from [`ATTITUDE`] the roll, pitch and heading, each a signed 16-bit
//! value in hundredths of a degree, little-endian; the heading is since it powered on. It
//! answers PING and READ_DATA; writes are refused (its table is read-only).

/// Its model number.
pub const MODEL: u16 = 0x4955;
/// Where its roll, pitch and heading begin, and their length in bytes.
pub const ATTITUDE: u8 = 36;
pub const ATTITUDE_LEN: u8 = 6;
/// The length of its control table.
pub const TABLE_LEN: usize = ATTITUDE as usize + ATTITUDE_LEN as usize;
/// The joint index that names the IMU in the bus's errors (it drives no joint).
pub const WHO: usize = usize::MAX;

const UNIT_RAD: f32 = std::f32::consts::PI / 18_000.0;

/// Roll, pitch and heading (rad) from the bytes at [`ATTITUDE`].
pub fn decode(p: &[u8]) -> [f32; 3] {
    std::array::from_fn(|i| f32::from(i16::from_le_bytes([p[2 * i], p[2 * i + 1]])) * UNIT_RAD)
}

/// The bytes at [`ATTITUDE`] for roll, pitch and heading (rad, each within ±π).
pub fn encode(rpy: [f32; 3]) -> [u8; ATTITUDE_LEN as usize] {
    let mut out = [0; ATTITUDE_LEN as usize];
    for (i, a) in rpy.into_iter().enumerate() {
        let v = (a / UNIT_RAD).round().clamp(-32_768.0, 32_767.0) as i16;
        out[2 * i..2 * i + 2].copy_from_slice(&v.to_le_bytes());
    }
    out
}

/// The IMU's whole control table for an attitude (the emulator's).
pub fn table(rpy: [f32; 3]) -> [u8; TABLE_LEN] {
    let mut t = [0; TABLE_LEN];
    t[0..2].copy_from_slice(&MODEL.to_le_bytes());
    t[2] = 1;
    t[ATTITUDE as usize..].copy_from_slice(&encode(rpy));
    t
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_attitude_goes_through_the_table_to_a_hundredth_of_a_degree() {
        let rpy = [0.1, -0.25, 3.1];
        let t = super::table(rpy);
        assert_eq!(u16::from_le_bytes([t[0], t[1]]), super::MODEL);
        let back = super::decode(&t[super::ATTITUDE as usize..]);
        for (a, b) in rpy.iter().zip(back) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
    }
}
