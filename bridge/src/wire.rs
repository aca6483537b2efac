//! How a bus payload travels in a Zenoh sample: postcard's serde encoding of the message as it
//! is (stamps untouched), and for actor weights only the values in use. Encoding writes into a
//! buffer the bridge keeps; decoding fills the payload type on the stack.

use serde::{Deserialize, Serialize};
use shared::clock::Monotonic;
use shared::messages::{
    BodyState, Control, LegCommand, MAX_PARAMS, NeighbourMessage, PolicyWeights, Ready, Stamp,
    StepInfo, Transition,
};
use shared::topics::{OnTopic, Topic};

#[derive(Debug, thiserror::Error)]
pub enum WireError {
    #[error("{topic}: {message}")]
    Codec {
        topic: &'static str,
        message: String,
    },
}

fn codec(topic: Topic, e: impl std::fmt::Display) -> WireError {
    WireError::Codec {
        topic: topic.name(),
        message: e.to_string(),
    }
}

/// A payload the bridge forwards (on its topic, `OnTopic::TOPIC`).
pub trait Wire: OnTopic {
    /// Writes the message into `buf`; the number of bytes written.
    fn encode(&self, buf: &mut [u8]) -> Result<usize, WireError>;
    fn decode(bytes: &[u8]) -> Result<Self, WireError>;
    /// Its stamp; `None` for readiness, which has none.
    fn stamp_mut(&mut self) -> Option<&mut Stamp>;
    /// When the sender sent it (zero where the message has no stamp): the bridge sends what it
    /// collected in this order, which is the order the messages were sent in on its host.
    fn sent(&self) -> Monotonic;
    /// Moves the send time onto another host's clock, `by` ns later.
    fn shift(&mut self, by: i64) {
        if let Some(s) = self.stamp_mut()
            && !s.sent.is_zero()
        {
            s.sent = s.sent.shifted(by);
        }
    }
}

macro_rules! serde_wire {
    ($($ty:ty, $stamp:expr, $sent:expr;)*) => {$(
        impl Wire for $ty {
            fn encode(&self, buf: &mut [u8]) -> Result<usize, WireError> {
                postcard::to_slice(self, buf)
                    .map(|b| b.len())
                    .map_err(|e| codec(Self::TOPIC, e))
            }
            fn decode(bytes: &[u8]) -> Result<Self, WireError> {
                postcard::from_bytes(bytes).map_err(|e| codec(Self::TOPIC, e))
            }
            fn stamp_mut(&mut self) -> Option<&mut Stamp> {
                let stamp: fn(&mut $ty) -> Option<&mut Stamp> = $stamp;
                stamp(self)
            }
            fn sent(&self) -> Monotonic {
                let sent: fn(&$ty) -> Monotonic = $sent;
                sent(self)
            }
        }
    )*};
}

serde_wire! {
    BodyState, |m| Some(&mut m.stamp), |m| m.stamp.sent;
    StepInfo, |m| Some(&mut m.stamp), |m| m.stamp.sent;
    LegCommand, |m| Some(&mut m.stamp), |m| m.stamp.sent;
    NeighbourMessage, |m| Some(&mut m.stamp), |m| m.stamp.sent;
    Control, |m| Some(&mut m.stamp), |m| m.stamp.sent;
    Ready, |_| None, |_| Monotonic::ZERO;
    Transition, |m| Some(&mut m.stamp), |m| m.stamp.sent;
}

/// The fields of [`PolicyWeights`] before its values.
#[derive(Serialize, Deserialize)]
struct WeightsHeader {
    stamp: Stamp,
    valid_from: u64,
    group: u8,
    len: u32,
}

impl Wire for PolicyWeights {
    fn encode(&self, buf: &mut [u8]) -> Result<usize, WireError> {
        let len = (self.len as usize).min(MAX_PARAMS);
        let header = WeightsHeader {
            stamp: self.stamp,
            valid_from: self.valid_from,
            group: self.group,
            len: len as u32,
        };
        let at = postcard::to_slice(&header, buf)
            .map_err(|e| codec(Self::TOPIC, e))?
            .len();
        let end = at + 4 * len;
        let out = buf
            .get_mut(at..end)
            .ok_or_else(|| codec(Self::TOPIC, "buffer too small"))?;
        for (chunk, v) in out.chunks_exact_mut(4).zip(&self.values[..len]) {
            chunk.copy_from_slice(&v.to_le_bytes());
        }
        Ok(end)
    }

    fn decode(bytes: &[u8]) -> Result<Self, WireError> {
        let (h, rest): (WeightsHeader, &[u8]) =
            postcard::take_from_bytes(bytes).map_err(|e| codec(Self::TOPIC, e))?;
        let len = h.len as usize;
        if len > MAX_PARAMS || rest.len() != 4 * len {
            return Err(codec(
                Self::TOPIC,
                format!("{len} values announced, {} bytes of them", rest.len()),
            ));
        }
        let mut w = PolicyWeights {
            stamp: h.stamp,
            valid_from: h.valid_from,
            group: h.group,
            len: h.len,
            values: [0.0; MAX_PARAMS],
        };
        for (v, chunk) in w.values.iter_mut().zip(rest.chunks_exact(4)) {
            *v = f32::from_le_bytes(chunk.try_into().expect("4 bytes"));
        }
        Ok(w)
    }

    fn stamp_mut(&mut self) -> Option<&mut Stamp> {
        Some(&mut self.stamp)
    }

    fn sent(&self) -> Monotonic {
        self.stamp.sent
    }
}

/// Bytes a buffer needs for the largest message.
pub const MAX_ENCODED: usize = std::mem::size_of::<PolicyWeights>() + 64;

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip<T: Wire + PartialEq>(m: T) {
        let mut buf = vec![0u8; MAX_ENCODED];
        let n = m.encode(&mut buf).unwrap();
        assert_eq!(T::decode(&buf[..n]).unwrap(), m);
        assert!(T::decode(&buf[..n / 2]).is_err(), "a cut message decodes");
    }

    #[test]
    fn every_payload_arrives_as_it_was_sent() {
        let stamp = Stamp {
            step: 17,
            sent: Monotonic::from_ns(123_456_789),
        };
        round_trip(BodyState {
            stamp,
            episode: 2,
            seq: 900,
            torso_position: [0.1, -0.2, 0.11],
            ..BodyState::default()
        });
        round_trip(LegCommand {
            stamp,
            leg: 4,
            command: [0.5, -1.5, f32::MIN_POSITIVE],
            ..LegCommand::default()
        });
        round_trip(Control { stamp, command: 2 });
        round_trip(Ready {
            process: 3,
            pid: 77,
        });
        let mut t = Transition {
            stamp,
            reward: -0.25,
            ..Transition::default()
        };
        t.obs[31] = 9.0;
        round_trip(t);
    }

    #[test]
    fn weights_travel_as_the_values_in_use() {
        let mut w = PolicyWeights {
            stamp: Stamp {
                step: 300,
                sent: Monotonic::from_ns(5),
            },
            valid_from: 300,
            group: 1,
            len: 1000,
            values: [0.0; MAX_PARAMS],
        };
        for (i, v) in w.values.iter_mut().take(1000).enumerate() {
            *v = i as f32 * 0.5;
        }
        let mut buf = vec![0u8; MAX_ENCODED];
        let n = w.encode(&mut buf).unwrap();
        assert!(n < 4 * 1000 + 32, "{n} bytes for 1000 values");
        let back = PolicyWeights::decode(&buf[..n]).unwrap();
        assert_eq!(
            (back.stamp, back.valid_from, back.group, back.len),
            (w.stamp, w.valid_from, w.group, w.len)
        );
        assert_eq!(back.values[..], w.values[..]);
        assert!(PolicyWeights::decode(&buf[..n - 4]).is_err());
    }
}
