//! Dynamixel protocol 1.0, both sides: instruction packets (what the servo bus sends) and
//! status packets (what a servo answers), in fixed buffers, with an incremental [`Decoder`]
//! that finds packets in a byte stream and checks their checksums.
//!
//! A packet is `FF FF id length code params… checksum`: `length` counts the params plus 2,
//! `code` is the instruction (or, in a status packet, the servo's error bits) and the
//! checksum is `!(id + length + code + Σ params)` over the low byte. Nothing here allocates.

use std::fmt;

/// The id every servo obeys (and none answers).
pub const BROADCAST: u8 = 0xFE;
/// The longest packet: header, id, length (at most 255), checksum.
pub const MAX_PACKET: usize = 4 + 255;
/// The longest parameter list.
pub const MAX_PARAMS: usize = 253;

/// The instructions used here (protocol 1.0 has REG_WRITE, ACTION and RESET too).
pub mod instruction {
    pub const PING: u8 = 0x01;
    pub const READ_DATA: u8 = 0x02;
    pub const WRITE_DATA: u8 = 0x03;
    pub const SYNC_WRITE: u8 = 0x83;

    /// The instruction's name, for messages.
    pub fn name(code: u8) -> &'static str {
        match code {
            PING => "PING",
            READ_DATA => "READ_DATA",
            WRITE_DATA => "WRITE_DATA",
            0x04 => "REG_WRITE",
            0x05 => "ACTION",
            0x06 => "RESET",
            SYNC_WRITE => "SYNC_WRITE",
            _ => "an unknown instruction",
        }
    }
}

/// The error byte of a status packet.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ErrorBits(pub u8);

impl ErrorBits {
    pub const INPUT_VOLTAGE: u8 = 1 << 0;
    pub const ANGLE_LIMIT: u8 = 1 << 1;
    pub const OVERHEATING: u8 = 1 << 2;
    pub const RANGE: u8 = 1 << 3;
    pub const CHECKSUM: u8 = 1 << 4;
    pub const OVERLOAD: u8 = 1 << 5;
    pub const INSTRUCTION: u8 = 1 << 6;
    const NAMES: [&'static str; 7] = [
        "input voltage",
        "angle limit",
        "overheating",
        "range",
        "checksum",
        "overload",
        "instruction",
    ];

    pub fn is_empty(self) -> bool {
        self.0 == 0
    }
}

impl fmt::Display for ErrorBits {
    /// `overheating, overload (status error 0x24)`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut first = true;
        for (bit, name) in Self::NAMES.iter().enumerate() {
            if self.0 & (1 << bit) != 0 {
                write!(f, "{}{name}", if first { "" } else { ", " })?;
                first = false;
            }
        }
        if first {
            write!(f, "no error")?;
        }
        write!(f, " (status error {:#04x})", self.0)
    }
}

/// What is wrong with bytes that should be a packet.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    #[error("a packet from id {id} with checksum {got:#04x}, expected {expected:#04x}")]
    Checksum { id: u8, got: u8, expected: u8 },
    #[error("a packet from id {id} with length {length} (at least 2)")]
    Length { id: u8, length: u8 },
    #[error("{params} parameters do not fit in a packet (at most {MAX_PARAMS})")]
    TooLong { params: usize },
}

/// One packet's bytes, header to checksum.
#[derive(Clone, Copy)]
pub struct Packet {
    bytes: [u8; MAX_PACKET],
    len: usize,
}

impl fmt::Debug for Packet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Packet({:02x?})", self.bytes())
    }
}

impl PartialEq for Packet {
    fn eq(&self, other: &Packet) -> bool {
        self.bytes() == other.bytes()
    }
}

/// The checksum of a packet's bytes from the id to the last parameter.
pub fn checksum(body: &[u8]) -> u8 {
    !body.iter().fold(0u8, |s, b| s.wrapping_add(*b))
}

impl Packet {
    /// A packet to or from `id` with `code` (an instruction, or a status's error bits) and
    /// `params` written by `fill` into a slice of `params` bytes.
    fn build(
        id: u8,
        code: u8,
        params: usize,
        fill: impl FnOnce(&mut [u8]),
    ) -> Result<Packet, CodecError> {
        if params > MAX_PARAMS {
            return Err(CodecError::TooLong { params });
        }
        let mut p = Packet {
            bytes: [0; MAX_PACKET],
            len: params + 6,
        };
        p.bytes[..5].copy_from_slice(&[0xFF, 0xFF, id, (params + 2) as u8, code]);
        fill(&mut p.bytes[5..5 + params]);
        p.bytes[5 + params] = checksum(&p.bytes[2..5 + params]);
        Ok(p)
    }

    /// An instruction packet.
    pub fn instruction(id: u8, instruction: u8, params: &[u8]) -> Result<Packet, CodecError> {
        Self::build(id, instruction, params.len(), |out| {
            out.copy_from_slice(params)
        })
    }

    /// PING.
    pub fn ping(id: u8) -> Packet {
        Self::build(id, instruction::PING, 0, |_| {}).expect("no params")
    }

    /// READ_DATA of `len` bytes from `address`.
    pub fn read(id: u8, address: u8, len: u8) -> Packet {
        Self::build(id, instruction::READ_DATA, 2, |out| {
            out.copy_from_slice(&[address, len])
        })
        .expect("two params")
    }

    /// WRITE_DATA of `data` at `address` (at most 252 bytes).
    pub fn write(id: u8, address: u8, data: &[u8]) -> Result<Packet, CodecError> {
        Self::build(id, instruction::WRITE_DATA, data.len() + 1, |out| {
            out[0] = address;
            out[1..].copy_from_slice(data);
        })
    }

    /// SYNC_WRITE of `data_len` bytes at `address` to each servo of `entries` (id, its bytes).
    pub fn sync_write<'a>(
        address: u8,
        data_len: u8,
        entries: impl ExactSizeIterator<Item = (u8, &'a [u8])>,
    ) -> Result<Packet, CodecError> {
        let params = 2 + entries.len() * (1 + usize::from(data_len));
        let mut bad = false;
        let p = Self::build(BROADCAST, instruction::SYNC_WRITE, params, |out| {
            out[..2].copy_from_slice(&[address, data_len]);
            let n = 1 + usize::from(data_len);
            for (chunk, (id, data)) in out[2..].chunks_exact_mut(n).zip(entries) {
                bad |= data.len() != usize::from(data_len);
                chunk[0] = id;
                chunk[1..].copy_from_slice(&data[..n - 1]);
            }
        })?;
        debug_assert!(!bad, "a SYNC_WRITE entry of the wrong length");
        Ok(p)
    }

    /// A status packet of servo `id`.
    pub fn status(id: u8, error: ErrorBits, params: &[u8]) -> Result<Packet, CodecError> {
        Self::build(id, error.0, params.len(), |out| out.copy_from_slice(params))
    }

    pub fn bytes(&self) -> &[u8] {
        &self.bytes[..self.len]
    }

    pub fn id(&self) -> u8 {
        self.bytes[2]
    }

    /// The instruction (instruction packet) or the error bits (status packet).
    pub fn code(&self) -> u8 {
        self.bytes[4]
    }

    pub fn params(&self) -> &[u8] {
        &self.bytes[5..self.len - 1]
    }

    /// Corrupts the checksum (the emulator's fault injection).
    pub fn corrupt_checksum(&mut self) {
        self.bytes[self.len - 1] ^= 0x5A;
    }
}

/// Finds packets in a stream of bytes: [`Decoder::push`] the bytes read, then take
/// [`Decoder::packet`] until `None`. Bytes before a header are skipped; a packet with a bad
/// checksum or length is reported and skipped.
pub struct Decoder {
    buf: [u8; 2 * MAX_PACKET],
    len: usize,
}

impl Default for Decoder {
    fn default() -> Self {
        Decoder {
            buf: [0; 2 * MAX_PACKET],
            len: 0,
        }
    }
}

impl Decoder {
    /// Room for this many more bytes.
    pub fn room(&self) -> usize {
        self.buf.len() - self.len
    }

    /// Appends bytes (at most [`Decoder::room`]; the rest is dropped: call `packet` first).
    pub fn push(&mut self, bytes: &[u8]) {
        let n = bytes.len().min(self.room());
        self.buf[self.len..self.len + n].copy_from_slice(&bytes[..n]);
        self.len += n;
    }

    /// Bytes held that are not yet a packet (or the packets not yet taken).
    pub fn held(&self) -> usize {
        self.len
    }

    /// Drops every byte held.
    pub fn clear(&mut self) {
        self.len = 0;
    }

    fn consume(&mut self, n: usize) {
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
    }

    /// The next whole packet, or the error of the next bad one; `None` until more bytes come.
    pub fn packet(&mut self) -> Option<Result<Packet, CodecError>> {
        // A header is FF FF then an id other than FF (ids are 0..=253, broadcast 254).
        let start = (0..self.len.saturating_sub(2))
            .find(|&i| self.buf[i] == 0xFF && self.buf[i + 1] == 0xFF && self.buf[i + 2] != 0xFF);
        let Some(start) = start else {
            // Keep a trailing FF or FF FF: it may start a header.
            let keep = self.buf[..self.len]
                .iter()
                .rev()
                .take(2)
                .take_while(|b| **b == 0xFF)
                .count();
            self.consume(self.len - keep);
            return None;
        };
        self.consume(start);
        if self.len < 4 {
            return None;
        }
        let (id, length) = (self.buf[2], self.buf[3]);
        if length < 2 {
            self.consume(2);
            return Some(Err(CodecError::Length { id, length }));
        }
        let total = usize::from(length) + 4;
        if self.len < total {
            return None;
        }
        let got = self.buf[total - 1];
        let expected = checksum(&self.buf[2..total - 1]);
        let result = if got == expected {
            let mut p = Packet {
                bytes: [0; MAX_PACKET],
                len: total,
            };
            p.bytes[..total].copy_from_slice(&self.buf[..total]);
            Ok(p)
        } else {
            Err(CodecError::Checksum { id, got, expected })
        };
        self.consume(total);
        Some(result)
    }
}

/// Time on the wire of `bytes` at `baud` (8N1: 10 bits a byte), µs.
pub fn wire_us(bytes: usize, baud: u32) -> f64 {
    bytes as f64 * 10.0 * 1e6 / f64::from(baud)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The examples of the ROBOTIS e-manual's protocol 1.0 page.
    #[test]
    fn packets_match_the_manuals_examples() {
        // Read the internal temperature of id 1: FF FF 01 04 02 2B 01 CC.
        assert_eq!(
            Packet::read(1, 0x2B, 1).bytes(),
            &[0xFF, 0xFF, 0x01, 0x04, 0x02, 0x2B, 0x01, 0xCC]
        );
        // Its answer, 32 °C: FF FF 01 03 00 20 DB.
        let status = Packet::status(1, ErrorBits(0), &[0x20]).unwrap();
        assert_eq!(status.bytes(), &[0xFF, 0xFF, 0x01, 0x03, 0x00, 0x20, 0xDB]);
        // Set the id of every servo to 1: FF FF FE 04 03 03 01 F6.
        assert_eq!(
            Packet::write(BROADCAST, 3, &[1]).unwrap().bytes(),
            &[0xFF, 0xFF, 0xFE, 0x04, 0x03, 0x03, 0x01, 0xF6]
        );
        // Ping id 1: FF FF 01 02 01 FB.
        assert_eq!(
            Packet::ping(1).bytes(),
            &[0xFF, 0xFF, 0x01, 0x02, 0x01, 0xFB]
        );
        // SYNC_WRITE of position and speed to ids 0..=3:
        let data: [[u8; 4]; 4] = [
            [0x10, 0x00, 0x50, 0x01],
            [0x20, 0x02, 0x60, 0x03],
            [0x30, 0x00, 0x70, 0x01],
            [0x20, 0x02, 0x80, 0x03],
        ];
        let entries = data.iter().enumerate().map(|(i, d)| (i as u8, &d[..]));
        let sync = Packet::sync_write(0x1E, 4, entries).unwrap();
        assert_eq!(
            sync.bytes()[..7],
            [0xFF, 0xFF, 0xFE, 0x18, 0x83, 0x1E, 0x04]
        );
        assert_eq!(*sync.bytes().last().unwrap(), 0x12);
        assert_eq!(sync.bytes().len(), 28);
    }

    #[test]
    fn decoder_round_trips_packets_split_anywhere_with_noise_between() {
        let a = Packet::read(7, 36, 8);
        let b =
            Packet::status(7, ErrorBits(ErrorBits::OVERLOAD), &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        let mut stream = vec![0x00, 0x13, 0xFF];
        stream.extend_from_slice(a.bytes());
        stream.extend_from_slice(&[0xFF]);
        stream.extend_from_slice(b.bytes());
        for split in 0..stream.len() {
            let mut d = Decoder::default();
            let mut got = Vec::new();
            for part in [&stream[..split], &stream[split..]] {
                d.push(part);
                while let Some(p) = d.packet() {
                    got.push(p.unwrap());
                }
            }
            assert_eq!(got, vec![a, b], "split at {split}");
        }
        assert_eq!(b.params(), &[1, 2, 3, 4, 5, 6, 7, 8]);
        assert_eq!((b.id(), b.code()), (7, ErrorBits::OVERLOAD));
    }

    #[test]
    fn a_bad_checksum_is_reported_and_the_next_packet_still_found() {
        let mut bad = Packet::status(3, ErrorBits(0), &[0x20]).unwrap();
        bad.corrupt_checksum();
        let good = Packet::ping(4);
        let mut d = Decoder::default();
        d.push(bad.bytes());
        d.push(good.bytes());
        assert!(matches!(
            d.packet(),
            Some(Err(CodecError::Checksum { id: 3, .. }))
        ));
        assert_eq!(d.packet(), Some(Ok(good)));
        assert_eq!(d.packet(), None);
        d.push(&[0xFF, 0xFF, 9, 1, 0]);
        assert_eq!(
            d.packet(),
            Some(Err(CodecError::Length { id: 9, length: 1 }))
        );
    }

    #[test]
    fn error_bits_name_themselves() {
        let e = ErrorBits(ErrorBits::OVERHEATING | ErrorBits::OVERLOAD);
        assert_eq!(e.to_string(), "overheating, overload (status error 0x24)");
        assert!(Packet::instruction(1, 3, &[0; 254]).is_err());
        assert!((wire_us(8, 1_000_000) - 80.0).abs() < 1e-9);
    }
}
