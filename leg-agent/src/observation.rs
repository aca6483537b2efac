//! What one leg may see at a step: its own joints, the torso values it is allowed, its
//! neighbours' messages of the previous step, and its group and phase.

use shared::delay_line::DelayLine;
use shared::latency_knobs::{Delay, LegKnobs, Stream, draw};
use shared::messages::{BodyState, NEIGHBOUR_MESSAGE_LEN, NeighbourMessage};
pub use shared::policy_io::{MAX_NEIGHBOURS, Observation};
use shared::velocity::Velocity;
use shared::{JOINTS_PER_LEG, Leg};

/// Neighbour messages on their way to this leg. A neighbour's message of step j is seen from
/// step j + 1 (plus the leg's `neighbour_delay`), whatever the timing: one of the current step
/// can arrive before this leg acts and must stay hidden, so that lockstep runs stay
/// deterministic. The newest message seen is used; a dropped one (`neighbour_drop`) never is.
#[derive(Clone, Debug)]
pub struct NeighbourInbox {
    leg: Leg,
    neighbours: [Option<Leg>; MAX_NEIGHBOURS],
    lines: [DelayLine<NeighbourMessage>; MAX_NEIGHBOURS],
    delay: Delay,
    drop: f32,
    seed: u64,
    control_dt: f64,
    dropped: u64,
}

/// Episode and step as one ordered key (steps stay below 2³²).
fn key(episode: u64, step: u64) -> u64 {
    (episode << 32) | (step & 0xffff_ffff)
}

impl NeighbourInbox {
    /// The inbox of `leg`, with its neighbour-message knobs (a delay in ms counts as the
    /// control steps of `control_dt` s it spans, rounded up).
    pub fn new(leg: Leg, knobs: &LegKnobs, seed: u64, control_dt: f64) -> NeighbourInbox {
        let mut neighbours = [None; MAX_NEIGHBOURS];
        for (slot, n) in neighbours.iter_mut().zip(leg.neighbours()) {
            *slot = Some(n);
        }
        let capacity = knobs.neighbour_delay.max_steps(control_dt) as usize + 3;
        NeighbourInbox {
            leg,
            neighbours,
            lines: std::array::from_fn(|_| DelayLine::new(capacity)),
            delay: knobs.neighbour_delay,
            drop: knobs.neighbour_drop,
            seed,
            control_dt,
            dropped: 0,
        }
    }

    /// Keeps `m` if it is from a neighbour and not lost; messages from other legs are ignored.
    pub fn offer(&mut self, m: &NeighbourMessage) {
        let Some(i) = (0..MAX_NEIGHBOURS)
            .find(|&i| self.neighbours[i].map(|l| l.index() as u8) == Some(m.leg))
        else {
            return;
        };
        let (me, from) = (self.leg.index(), usize::from(m.leg));
        let (episode, step) = (m.episode, m.stamp.step);
        if self.drop > 0.0
            && draw(self.seed, Stream::NeighbourDrop, me, from, episode, step)
                < f64::from(self.drop)
        {
            self.dropped += 1;
            return;
        }
        let u = if self.delay.is_random() {
            draw(self.seed, Stream::NeighbourDelay, me, from, episode, step)
        } else {
            0.0
        };
        let delay = u64::from(self.delay.steps(u, self.control_dt));
        let origin = key(episode, step);
        self.lines[i].push(origin, origin + 1 + delay, *m);
    }

    /// Each neighbour's newest values of `episode` seen at step `step`; zero if there is none.
    /// (A line keeps the newest `delay + 3` messages: all that can be due or on their way.)
    fn values(&self, episode: u64, step: u64) -> [[f32; NEIGHBOUR_MESSAGE_LEN]; MAX_NEIGHBOURS] {
        let now = key(episode, step);
        std::array::from_fn(|i| match self.lines[i].peek_due(now) {
            Some((origin, m)) if origin >> 32 == episode => m.values,
            _ => [0.0; NEIGHBOUR_MESSAGE_LEN],
        })
    }

    /// Messages lost on the way to this leg.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// Builds the observation of `leg` at step `now` (`(episode, step)`) from the body state it
/// sees (that of step `now`, or an older one under an observation delay), its group and phase,
/// and the velocity commanded at this step.
pub fn observe(
    leg: Leg,
    state: &BodyState,
    now: (u64, u64),
    group: u8,
    phase: f32,
    commanded: Velocity,
    inbox: &NeighbourInbox,
) -> Observation {
    let j = leg.index() * JOINTS_PER_LEG;
    let mut angle = [0.0; JOINTS_PER_LEG];
    let mut velocity = [0.0; JOINTS_PER_LEG];
    let mut torque = [0.0; JOINTS_PER_LEG];
    angle.copy_from_slice(&state.joint_angle[j..j + JOINTS_PER_LEG]);
    velocity.copy_from_slice(&state.joint_velocity[j..j + JOINTS_PER_LEG]);
    torque.copy_from_slice(&state.joint_torque[j..j + JOINTS_PER_LEG]);
    Observation {
        time: state.sim_time.secs() as f32,
        joint_angle: angle,
        joint_velocity: velocity,
        joint_torque: torque,
        torso_height: state.torso_position[2],
        roll: state.torso_rpy[0],
        pitch: state.torso_rpy[1],
        yaw: state.torso_rpy[2],
        foot_contact: state.foot_contact[leg.index()] != 0,
        neighbours: inbox.values(now.0, now.1),
        group,
        phase,
        velocity: commanded,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::messages::Stamp;

    #[test]
    fn observation_takes_own_joints_and_neighbours_of_the_previous_step() {
        let mut state = BodyState::default();
        for i in 0..18 {
            state.joint_angle[i] = i as f32;
        }
        state.torso_position[2] = 0.1;
        state.episode = 2;
        state.stamp.step = 5;
        let mut inbox = NeighbourInbox::new(Leg::R1, &LegKnobs::default(), 1, 0.02);
        let msg = |leg: Leg, step: u64, v: f32| NeighbourMessage {
            stamp: Stamp::unsent(step),
            episode: 2,
            leg: leg.index() as u8,
            values: [v; NEIGHBOUR_MESSAGE_LEN],
        };
        inbox.offer(&msg(Leg::R2, 4, 1.0)); // rear neighbour, previous step
        inbox.offer(&msg(Leg::R2, 5, 9.0)); // …and its message of this step, arrived early
        inbox.offer(&msg(Leg::L1, 5, 2.0)); // opposite, but only of this step: not yet
        inbox.offer(&msg(Leg::L3, 4, 3.0)); // not a neighbour
        let o = observe(Leg::R1, &state, (2, 5), 1, 0.5, [0.1, 0.0, 0.2], &inbox);
        assert_eq!(o.joint_angle, [9.0, 10.0, 11.0]);
        assert_eq!(o.torso_height, 0.1);
        assert_eq!(
            o.neighbours[0], [1.0; 4],
            "R1's first neighbour is R2, at the previous step"
        );
        assert_eq!(
            o.neighbours[1], [0.0; 4],
            "L1's message of this step is not visible yet"
        );
        assert_eq!((o.group, o.phase, o.velocity), (1, 0.5, [0.1, 0.0, 0.2]));
    }

    fn message(leg: Leg, episode: u64, step: u64) -> NeighbourMessage {
        NeighbourMessage {
            stamp: Stamp::unsent(step),
            episode,
            leg: leg.index() as u8,
            values: [step as f32 + 1.0; NEIGHBOUR_MESSAGE_LEN],
        }
    }

    #[test]
    fn neighbour_messages_arrive_late_or_never_as_the_knobs_say() {
        let knobs = |text: &str| {
            let c: shared::RunConfig =
                shared::config::parse_toml(text, std::path::Path::new("t.toml")).unwrap();
            c.latency.leg(Leg::L1)
        };
        let mut late = NeighbourInbox::new(
            Leg::L1,
            &knobs("[latency.L1]\nneighbour_delay_ms = 30.0"),
            1,
            0.02,
        );
        let mut seen = Vec::new();
        for step in 0..8 {
            late.offer(&message(Leg::L2, 0, step));
            seen.push(late.values(0, step)[0][0]);
        }
        // 30 ms at 50 Hz: 2 steps. The message of step j is seen from step j + 3.
        assert_eq!(seen, [0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(late.values(1, 0)[0], [0.0; 4], "nothing of another episode");

        let mut lossy = NeighbourInbox::new(
            Leg::L1,
            &knobs("[latency.all]\nneighbour_drop = 0.5"),
            3,
            0.02,
        );
        let mut held = 0;
        for step in 0..400 {
            lossy.offer(&message(Leg::L2, 0, step));
            let v = lossy.values(0, step + 1)[0][0];
            assert!(v <= step as f32 + 1.0, "never a message from the future");
            held += u32::from(v < step as f32 + 1.0);
        }
        assert!((150..250).contains(&lossy.dropped()), "{}", lossy.dropped());
        assert_eq!(
            u64::from(held),
            lossy.dropped(),
            "a lost message leaves the last one seen"
        );
    }
}
