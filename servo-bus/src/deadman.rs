//! The dead-man: when no complete set of the six legs' commands has come for
//! `hardware.command_timeout_ms`, the servos hold where they are; after as long again, torque
//! goes off. Pure logic on a clock given to it (ns), so that the rule is tested without time
//! passing.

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
    since_ns: u64,
}

impl DeadMan {
    pub fn new(timeout_ms: u64) -> DeadMan {
        DeadMan {
            timeout_ns: timeout_ms * 1_000_000,
            newest: [None; LEG_COUNT],
            complete: None,
            since_ns: 0,
        }
    }

    /// An episode begins at `now_ns`: the legs have a timeout to send their first commands.
    pub fn start(&mut self, now_ns: u64) {
        self.newest = [None; LEG_COUNT];
        self.complete = None;
        self.since_ns = now_ns;
    }

    /// Leg `leg` sent its command of `step` at `now_ns`.
    pub fn command(&mut self, leg: usize, step: u64, now_ns: u64) {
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
            self.since_ns = now_ns;
        }
    }

    pub fn check(&self, now_ns: u64) -> Verdict {
        let quiet = now_ns.saturating_sub(self.since_ns);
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
    pub fn quiet_ms(&self, now_ns: u64) -> f64 {
        now_ns.saturating_sub(self.since_ns) as f64 / 1e6
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn a_silent_leg_holds_the_robot_then_turns_torque_off() {
        let mut d = DeadMan::new(100);
        d.start(0);
        assert_eq!(d.check(90 * MS), Verdict::Follow);
        for leg in 0..LEG_COUNT {
            d.command(leg, 0, 50 * MS);
        }
        assert_eq!(
            d.check(140 * MS),
            Verdict::Follow,
            "the set of step 0 came at 50 ms"
        );
        // Step 1 from five legs only: L3 is silent.
        for leg in [0, 1, 3, 4, 5] {
            d.command(leg, 1, 60 * MS);
        }
        assert_eq!(d.check(151 * MS), Verdict::Hold);
        assert_eq!(d.silent(), vec!["L3"]);
        assert_eq!(d.check(251 * MS), Verdict::TorqueOff);
        d.command(2, 1, 252 * MS);
        assert_eq!(
            d.check(253 * MS),
            Verdict::Follow,
            "the set is complete again"
        );
        assert!(d.silent().len() == 6);
    }

    #[test]
    fn nothing_at_all_after_the_start_is_caught_too() {
        let mut d = DeadMan::new(10);
        d.start(5 * MS);
        assert_eq!(d.check(16 * MS), Verdict::Hold);
        assert_eq!(d.check(26 * MS), Verdict::TorqueOff);
        assert_eq!(d.silent().len(), 6);
        d.command(9, 0, 0); // no such leg: ignored
    }
}
