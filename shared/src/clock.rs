//! The system-wide monotonic clock, so that a timestamp taken in one process can be compared
//! with one taken in another (`std::time::Instant` cannot be sent between processes), and the
//! one type its times have: [`Monotonic`]. The simulated clock's time is a [`SimTime`].

#[cfg(feature = "bus")]
use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

/// A time on `CLOCK_MONOTONIC`, ns: when a message was sent or received, or when a step's
/// input was handed over. Zero stands for "not stamped".
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize,
)]
#[cfg_attr(feature = "bus", derive(ZeroCopySend), type_name("hexapod::Monotonic"))]
#[serde(transparent)]
#[repr(C)]
pub struct Monotonic {
    ns: u64,
}

impl Monotonic {
    /// Not stamped.
    pub const ZERO: Monotonic = Monotonic { ns: 0 };

    /// The clock now.
    pub fn now() -> Monotonic {
        Monotonic { ns: monotonic_ns() }
    }

    pub const fn from_ns(ns: u64) -> Monotonic {
        Monotonic { ns }
    }

    pub const fn ns(self) -> u64 {
        self.ns
    }

    pub const fn is_zero(self) -> bool {
        self.ns == 0
    }

    /// Nanoseconds from `earlier` to this time (0 if `earlier` is later).
    pub const fn since(self, earlier: Monotonic) -> u64 {
        self.ns.saturating_sub(earlier.ns)
    }

    /// This time `ns` nanoseconds later.
    pub const fn plus_ns(self, ns: u64) -> Monotonic {
        Monotonic {
            ns: self.ns.saturating_add(ns),
        }
    }

    /// This time moved by `ns` nanoseconds, either way (another host's clock onto this one).
    pub const fn shifted(self, ns: i64) -> Monotonic {
        Monotonic {
            ns: self.ns.saturating_add_signed(ns),
        }
    }
}

/// A time on the simulated clock: seconds since the episode's reset (the robot's own clock
/// since its episode began, on the real robot). Never compared with a [`Monotonic`].
#[derive(Clone, Copy, Debug, Default, PartialEq, PartialOrd, Serialize, Deserialize)]
#[cfg_attr(feature = "bus", derive(ZeroCopySend), type_name("hexapod::SimTime"))]
#[serde(transparent)]
#[repr(C)]
pub struct SimTime {
    s: f64,
}

impl SimTime {
    /// The episode's reset.
    pub const ZERO: SimTime = SimTime { s: 0.0 };

    pub const fn from_secs(s: f64) -> SimTime {
        SimTime { s }
    }

    pub const fn secs(self) -> f64 {
        self.s
    }

    /// This time `dt` seconds later.
    pub fn plus_secs(self, dt: f64) -> SimTime {
        SimTime { s: self.s + dt }
    }
}

/// `CLOCK_MONOTONIC` in nanoseconds.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid timespec to write into; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[cfg(test)]
mod tests {
    use super::{Monotonic, SimTime};

    #[test]
    fn monotonic_time_does_not_go_back() {
        let a = Monotonic::now();
        let b = Monotonic::now();
        assert!(!a.is_zero() && b >= a);
        assert_eq!(a.since(b), 0, "a time before another is no time after it");
    }

    #[test]
    fn a_time_moves_by_nanoseconds_and_saturates() {
        let t = Monotonic::from_ns(1_000);
        assert_eq!(t.plus_ns(500).since(t), 500);
        assert_eq!(t.shifted(-400).ns(), 600);
        assert_eq!(t.shifted(-4_000), Monotonic::ZERO);
        assert_eq!(Monotonic::from_ns(u64::MAX).plus_ns(1).ns(), u64::MAX);
    }

    #[test]
    fn a_time_is_written_as_its_nanoseconds_or_its_seconds() {
        let t = Monotonic::from_ns(42);
        assert_eq!(
            postcard::to_stdvec(&t).unwrap(),
            postcard::to_stdvec(&42u64).unwrap()
        );
        let s = SimTime::from_secs(0.25).plus_secs(0.5);
        assert_eq!(s.secs(), 0.75);
        assert_eq!(
            postcard::to_stdvec(&s).unwrap(),
            postcard::to_stdvec(&0.75f64).unwrap()
        );
        assert_eq!(serde_json::to_string(&s).unwrap(), "0.75");
    }
}
