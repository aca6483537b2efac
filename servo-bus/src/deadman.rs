//! The dead-man: when no complete set of the six legs' commands has come for
//! `hardware.command_timeout_ms`, the servos hold where they are; after as long again, torque
//! goes off. Pure logic on a clock given to it, so that the rule is tested without time
//! passing.

use shared::clock::Monotonic;
use shared::{LEG_COUNT, Leg};

/// What the servos are to do now.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Commands are coming: follow them.
    Follow,
    /// None complete for one timeout: hold the present position.
    Hold,
    /// None for two: torque off.
    TorqueOff,
}

#[derive(Clone, Debug)]
pub struct DeadMan {
    timeout_ns: u64,
    /// The newest step each leg has sent a command for, this episode.
    newest: [Option<u64>; LEG_COUNT],
    /// The newest step every leg has sent a command for.
    complete: Option<u64>,
    /// When the last set became complete (or the watch began).
    since: Monotonic,
}

impl DeadMan {
    pub fn new(timeout_ms: u64) -> DeadMan {
        DeadMan {
            timeout_ns: timeout_ms * 1_000_000,
            newest: [None; LEG_COUNT],
            complete: None,
            since: Monotonic::ZERO,
        }
    }

    /// An episode begins at `now`: the legs have a timeout to send their first commands.
    pub fn start(&mut self, now: Monotonic) {
        self.newest = [None; LEG_COUNT];
        self.complete = None;
        self.since = now;
    }

    /// Leg `leg`'s command of `step` came at `now`.
    pub fn command(&mut self, leg: usize, step: u64, now: Monotonic) {
        let Some(slot) = self.newest.get_mut(leg) else {
            return;
        };
        *slot = Some(slot.map_or(step, |s| s.max(step)));
        let all = self
            .newest
            .iter()
            .try_fold(u64::MAX, |m, s| s.map(|s| m.min(s)));
        if let Some(c) = all
            && self.complete.is_none_or(|done| c > done)
        {
            self.complete = Some(c);
            self.since = now;
        }
    }

    pub fn check(&self, now: Monotonic) -> Verdict {
        let quiet = now.since(self.since);
        if quiet > 2 * self.timeout_ns {
            Verdict::TorqueOff
        } else if quiet > self.timeout_ns {
            Verdict::Hold
        } else {
            Verdict::Follow
        }
    }

    /// The legs that have sent nothing newer than the last complete set, by name.
    pub fn silent(&self) -> Vec<&'static str> {
        (Leg::ALL.iter().zip(&self.newest))
            .filter(|(_, n)| match (n, self.complete) {
                (None, _) => true,
                (Some(n), Some(c)) => *n <= c,
                (Some(_), None) => false,
            })
            .map(|(l, _)| l.name())
            .collect()
    }

    /// How long no complete set has come, ms.
    pub fn quiet_ms(&self, now: Monotonic) -> f64 {
        now.since(self.since) as f64 / 1e6
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `ms` milliseconds on the clock.
    fn ms(ms: u64) -> Monotonic {
        Monotonic::from_ns(ms * 1_000_000)
    }

    #[test]
    fn a_silent_leg_holds_the_robot_then_turns_torque_off() {
        let mut d = DeadMan::new(100);
        d.start(Monotonic::ZERO);
        assert_eq!(d.check(ms(90)), Verdict::Follow);
        for leg in 0..LEG_COUNT {
            d.command(leg, 0, ms(50));
        }
        assert_eq!(
            d.check(ms(140)),
            Verdict::Follow,
            "the set of step 0 came at 50 ms"
        );
        // Step 1 from five legs only: L3 is silent.
        for leg in [0, 1, 3, 4, 5] {
            d.command(leg, 1, ms(60));
        }
        assert_eq!(d.check(ms(151)), Verdict::Hold);
        assert_eq!(d.silent(), vec!["L3"]);
        assert_eq!(d.check(ms(251)), Verdict::TorqueOff);
        d.command(2, 1, ms(252));
        assert_eq!(
            d.check(ms(253)),
            Verdict::Follow,
            "the set is complete again"
        );
        assert!(d.silent().len() == 6);
    }

    #[test]
    fn nothing_at_all_after_the_start_is_caught_too() {
        let mut d = DeadMan::new(10);
        d.start(ms(5));
        assert_eq!(d.check(ms(16)), Verdict::Hold);
        assert_eq!(d.check(ms(26)), Verdict::TorqueOff);
        assert_eq!(d.silent().len(), 6);
        d.command(9, 0, Monotonic::ZERO); // no such leg: ignored
    }
}
