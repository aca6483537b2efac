//! What one leg may see at a step: its own joints, the torso values it is allowed, its
//! neighbours' messages of the previous step, and its group and phase.

use shared::messages::{BodyState, NEIGHBOUR_MESSAGE_LEN, NeighbourMessage};
pub use shared::policy_io::{MAX_NEIGHBOURS, Observation};
use shared::{JOINTS_PER_LEG, Leg};

/// Neighbour messages, the two newest per neighbour: a neighbour's message of the current step
/// can arrive before this leg acts, and must not hide the one of the previous step, which the
/// observation uses (whatever the timing, so that lockstep runs stay deterministic).
#[derive(Clone, Debug)]
pub struct NeighbourInbox {
    neighbours: [Option<Leg>; MAX_NEIGHBOURS],
    latest: [Option<NeighbourMessage>; MAX_NEIGHBOURS],
    previous: [Option<NeighbourMessage>; MAX_NEIGHBOURS],
}

impl NeighbourInbox {
    pub fn new(leg: Leg) -> NeighbourInbox {
        let mut neighbours = [None; MAX_NEIGHBOURS];
        for (slot, n) in neighbours.iter_mut().zip(leg.neighbours()) {
            *slot = Some(n);
        }
        NeighbourInbox {
            neighbours,
            latest: [None; MAX_NEIGHBOURS],
            previous: [None; MAX_NEIGHBOURS],
        }
    }

    /// Keeps `m` if it is from a neighbour; messages from other legs are ignored.
    pub fn offer(&mut self, m: &NeighbourMessage) {
        for i in 0..MAX_NEIGHBOURS {
            if self.neighbours[i].map(|l| l.index() as u8) == Some(m.leg) {
                self.previous[i] = self.latest[i];
                self.latest[i] = Some(*m);
            }
        }
    }

    /// Each neighbour's values of `episode` sent at step `step - 1`; zero if there is none.
    fn values(&self, episode: u64, step: u64) -> [[f32; NEIGHBOUR_MESSAGE_LEN]; MAX_NEIGHBOURS] {
        std::array::from_fn(|i| {
            [self.latest[i], self.previous[i]]
                .into_iter()
                .flatten()
                .find(|m| m.episode == episode && m.stamp.step + 1 == step)
                .map_or([0.0; NEIGHBOUR_MESSAGE_LEN], |m| m.values)
        })
    }
}

/// Builds the observation of `leg` from the state of one step and its (group, phase).
pub fn observe(
    leg: Leg,
    state: &BodyState,
    (group, phase): (u8, f32),
    inbox: &NeighbourInbox,
) -> Observation {
    let j = leg.index() * JOINTS_PER_LEG;
    let mut angle = [0.0; JOINTS_PER_LEG];
    let mut velocity = [0.0; JOINTS_PER_LEG];
    angle.copy_from_slice(&state.joint_angle[j..j + JOINTS_PER_LEG]);
    velocity.copy_from_slice(&state.joint_velocity[j..j + JOINTS_PER_LEG]);
    Observation {
        time: state.sim_time as f32,
        joint_angle: angle,
        joint_velocity: velocity,
        torso_height: state.torso_position[2],
        roll: state.torso_rpy[0],
        pitch: state.torso_rpy[1],
        foot_contact: state.foot_contact[leg.index()] != 0,
        neighbours: inbox.values(state.episode, state.stamp.step),
        group,
        phase,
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
        let mut inbox = NeighbourInbox::new(Leg::R1);
        let msg = |leg: Leg, step: u64, v: f32| NeighbourMessage {
            stamp: Stamp { step, sent_ns: 0 },
            episode: 2,
            leg: leg.index() as u8,
            values: [v; NEIGHBOUR_MESSAGE_LEN],
        };
        inbox.offer(&msg(Leg::R2, 4, 1.0)); // rear neighbour, previous step
        inbox.offer(&msg(Leg::R2, 5, 9.0)); // …and its message of this step, arrived early
        inbox.offer(&msg(Leg::L1, 5, 2.0)); // opposite, but only of this step: not yet
        inbox.offer(&msg(Leg::L3, 4, 3.0)); // not a neighbour
        let o = observe(Leg::R1, &state, (1, 0.5), &inbox);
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
        assert_eq!((o.group, o.phase), (1, 0.5));
    }
}
