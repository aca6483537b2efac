//! What the recorder keeps of the messages it receives, and what it notices missing: pure
//! logic, no I/O.

use serde::Serialize;
use shared::LEG_COUNT;
use shared::bus_log::{Kind, Message};
use shared::run_config::RecordMode;
use std::collections::BTreeMap;

/// Which messages go into the log.
pub struct Selection {
    mode: RecordMode,
    evaluating: bool,
    /// The episode of the newest body state (weights carry no episode: they are kept while
    /// this episode or the next is recorded).
    episode: Option<u64>,
    /// Episodes whose body states were kept.
    kept: u64,
}

impl Selection {
    pub fn new(mode: RecordMode, evaluating: bool) -> Selection {
        Selection {
            mode,
            evaluating,
            episode: None,
            kept: 0,
        }
    }

    pub fn episodes_kept(&self) -> u64 {
        self.kept
    }

    pub fn keeps(&mut self, message: &Message) -> bool {
        let chosen = |e: u64| self.mode.records_episode(e, self.evaluating);
        if let Message::State(s) = message {
            if self.episode != Some(s.episode) && chosen(s.episode) {
                self.kept += 1;
            }
            self.episode = Some(s.episode);
        }
        match message.episode() {
            Some(e) => chosen(e),
            None => self.episode.is_none_or(|e| chosen(e) || chosen(e + 1)),
        }
    }
}

/// Messages that should have come and did not: per stream (a kind from one leg), a step of an
/// episode skipped. The recorder's buffers hold [`bus::RECORDER_STEPS`] steps; if it
/// falls further behind, the oldest messages are lost, and this says how many. (In real time
/// a leg that acts on the freshest state also skips steps: gaps there are not losses.)
#[derive(Default)]
pub struct Continuity {
    /// Per (kind, leg): the last (episode, step) seen.
    last: BTreeMap<(Kind, u8), (u64, u64)>,
    /// The last body state's `seq`.
    last_seq: Option<u64>,
    pub gaps: BTreeMap<Kind, u64>,
}

impl Continuity {
    pub fn see(&mut self, message: &Message) {
        let (kind, leg) = match message {
            Message::State(s) => {
                if let Some(last) = self.last_seq
                    && s.seq > last + 1
                {
                    *self.gaps.entry(Kind::State).or_default() += s.seq - last - 1;
                }
                self.last_seq = Some(s.seq);
                return;
            }
            Message::Info(_) => (Kind::Info, LEG_COUNT as u8),
            Message::Command(c) => (Kind::Command, c.leg),
            Message::Neighbour(n) => (Kind::Neighbour, n.leg),
            Message::Transition(_) | Message::Weights(_) => return,
        };
        let (Some(episode), step) = (message.episode(), message.stamp().step) else {
            return;
        };
        let last = self.last.insert((kind, leg), (episode, step));
        if let Some((e, s)) = last
            && e == episode
            && step > s + 1
        {
            *self.gaps.entry(kind).or_default() += step - s - 1;
        }
    }
}

/// What the recorder writes beside the log (`recording.json`).
#[derive(Debug, Default, Serialize)]
pub struct RecordingSummary {
    pub mode: String,
    /// Episodes with at least one body state in the log.
    pub episodes: u64,
    /// Records per message kind (`state`, `info`, `command`, `neighbour`, `transition`,
    /// `weights`).
    pub records: BTreeMap<Kind, u64>,
    /// Steps missing from a stream of the log (see [`Continuity`]).
    pub gaps: BTreeMap<Kind, u64>,
    pub bytes: u64,
    /// Bytes of the log per message kind.
    pub bytes_per_kind: BTreeMap<Kind, u64>,
    /// The recorder's work per wake-up (receive, encode, write), µs.
    pub work: shared::latency::LatencySummary,
    /// Whether the recorder stopped before the run ended (SIGINT/SIGTERM).
    pub interrupted: bool,
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::bus_log::Weights;
    use shared::messages::{BodyState, LegCommand, Stamp};

    fn state(episode: u64, step: u64, seq: u64) -> Message {
        Message::State(BodyState {
            episode,
            seq,
            stamp: Stamp::unsent(step),
            ..BodyState::default()
        })
    }

    fn command(episode: u64, step: u64, leg: u8) -> Message {
        Message::Command(LegCommand {
            episode,
            leg,
            stamp: Stamp::unsent(step),
            ..LegCommand::default()
        })
    }

    fn weights() -> Message {
        Message::Weights(Weights {
            stamp: Stamp::default(),
            valid_from: 0,
            group: 0,
            values: Vec::new(),
        })
    }

    #[test]
    fn every_nth_keeps_its_episodes_and_the_weights_around_them() {
        let mut s = Selection::new(RecordMode::Every(3), false);
        assert!(s.keeps(&weights()), "before any state");
        assert!(s.keeps(&state(0, 0, 0)));
        assert!(s.keeps(&command(0, 0, 2)));
        assert!(!s.keeps(&state(1, 0, 10)));
        assert!(!s.keeps(&weights()), "episodes 1 and 2 are not recorded");
        assert!(!s.keeps(&command(1, 0, 2)));
        assert!(!s.keeps(&state(2, 0, 20)));
        assert!(s.keeps(&weights()), "the weights episode 3 starts with");
        assert!(s.keeps(&state(3, 0, 30)));
        let mut eval = Selection::new(RecordMode::Evaluation, false);
        assert!(!eval.keeps(&state(0, 0, 0)), "a training records nothing");
    }

    #[test]
    fn skipped_steps_are_counted_per_stream() {
        let mut c = Continuity::default();
        for m in [
            state(0, 0, 0),
            command(0, 0, 1),
            command(0, 0, 2),
            state(0, 1, 1),
            command(0, 1, 1),
            state(0, 4, 4),
            command(0, 4, 1),
            command(0, 4, 2),
            // A new episode starts again at step 0: no gap.
            state(1, 0, 5),
            command(1, 0, 1),
        ] {
            c.see(&m);
        }
        assert_eq!(c.gaps.get(&Kind::State), Some(&2));
        assert_eq!(c.gaps.get(&Kind::Command), Some(&(2 + 3)));
    }
}
