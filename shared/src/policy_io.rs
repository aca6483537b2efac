//! What each policy's controller sees and what its actions mean: the features it is given,
//! in a fixed order with a name each, and the joint commands an action in [-1, 1] stands for.
//! Legs (decentralized policies) and the coordinator (centralized) share these definitions,
//! and a policy switch uses the names to carry weights from one policy's network to another's.

use crate::messages::{BodyState, NEIGHBOUR_MESSAGE_LEN};
use crate::run_config::PolicyKind;
use crate::{Actuation, JOINTS_PER_LEG, JointKind, LEG_COUNT, Leg, NUM_JOINTS};

/// Up to three neighbours (front, rear, opposite).
pub const MAX_NEIGHBOURS: usize = 3;
/// Servo targets of the standing pose (coxa, femur, tibia), around which position actions
/// move the joints.
pub const STANDING: [f32; JOINTS_PER_LEG] = [0.0, 0.3, -0.2];
/// Position actuation: an action of ±1 moves the target this far from the standing pose, rad.
pub const POSITION_RANGE: f32 = 1.2;
/// Velocities are observed in units of the servo's no-load speed, rad/s.
pub const SPEED_SCALE: f32 = 6.2;
/// Torque on a held joint (single-leg's coxa, torque actuation): a soft PD at the control rate.
const HOLD_KP: f32 = 1.0;
const HOLD_KD: f32 = 0.05;
/// Size of the centralized observation: 18 angles, 18 velocities, torso height, roll, pitch.
pub const CENTRAL_OBS: usize = 2 * NUM_JOINTS + 3;

/// What one leg may see at a step: its own joints, the torso values it is allowed, its
/// neighbours' messages of the previous step, and its group and phase.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Observation {
    /// Simulated seconds since the episode began.
    pub time: f32,
    pub joint_angle: [f32; JOINTS_PER_LEG],
    pub joint_velocity: [f32; JOINTS_PER_LEG],
    pub torso_height: f32,
    pub roll: f32,
    pub pitch: f32,
    pub foot_contact: bool,
    /// Messages of the neighbours from the previous step, in `Leg::neighbours` order; zero
    /// when a neighbour has not spoken yet in this episode.
    pub neighbours: [[f32; NEIGHBOUR_MESSAGE_LEN]; MAX_NEIGHBOURS],
    /// Controller group and gait phase offset (cycles) of this leg, as the coordinator last
    /// announced them.
    pub group: u8,
    pub phase: f32,
}

/// Size of a policy's observation and action.
pub fn dims(policy: PolicyKind) -> (usize, usize) {
    match policy {
        PolicyKind::SingleLeg => (7, 2),
        PolicyKind::Tripod => (9, 3),
        PolicyKind::Independent => (9 + MAX_NEIGHBOURS * NEIGHBOUR_MESSAGE_LEN, 3),
        PolicyKind::Centralized => (CENTRAL_OBS, NUM_JOINTS),
    }
}

/// The joints a per-leg policy acts on: single-leg holds its coxa.
fn acted_joints(policy: PolicyKind) -> &'static [JointKind] {
    match policy {
        PolicyKind::SingleLeg => &[JointKind::Femur, JointKind::Tibia],
        _ => &JointKind::ALL,
    }
}

/// The name of every feature of a policy's observation, in order (`femur.q`, `L1.tibia.v`,
/// `height`, `n0.2` for value 2 of the first neighbour's message, …).
pub fn feature_names(policy: PolicyKind) -> Vec<String> {
    let torso = ["height", "roll", "pitch"].map(String::from);
    let joints = |legs: &[Option<Leg>], kinds: &[JointKind]| -> Vec<String> {
        let prefix = |l: &Option<Leg>| l.map(|l| format!("{l}.")).unwrap_or_default();
        let q = legs.iter().flat_map(|l| {
            kinds
                .iter()
                .map(move |k| format!("{}{}.q", prefix(l), k.name()))
        });
        let v = legs.iter().flat_map(|l| {
            kinds
                .iter()
                .map(move |k| format!("{}{}.v", prefix(l), k.name()))
        });
        q.chain(v).collect()
    };
    let mut names = match policy {
        PolicyKind::Centralized => {
            let legs: Vec<_> = Leg::ALL.into_iter().map(Some).collect();
            // All angles, then all velocities, leg-major like `BodyState`.
            let q = legs.iter().flat_map(|l| {
                JointKind::ALL
                    .iter()
                    .map(move |k| format!("{}.{}.q", l.expect("a leg"), k.name()))
            });
            let v = legs.iter().flat_map(|l| {
                JointKind::ALL
                    .iter()
                    .map(move |k| format!("{}.{}.v", l.expect("a leg"), k.name()))
            });
            q.chain(v).collect()
        }
        p => joints(&[None], acted_joints(p)),
    };
    names.extend(torso);
    if policy == PolicyKind::Independent {
        for n in 0..MAX_NEIGHBOURS {
            names.extend((0..NEIGHBOUR_MESSAGE_LEN).map(|i| format!("n{n}.{i}")));
        }
    }
    names
}

/// The name of every action of a policy (`femur`, `L2.coxa`, …).
pub fn action_names(policy: PolicyKind) -> Vec<String> {
    match policy {
        PolicyKind::Centralized => Leg::ALL
            .into_iter()
            .flat_map(|l| JointKind::ALL.map(|k| format!("{l}.{}", k.name())))
            .collect(),
        p => acted_joints(p)
            .iter()
            .map(|k| k.name().to_string())
            .collect(),
    }
}

/// For every input of `to`, the index of the same input in `from` (None: new input).
pub fn name_map(from: &[String], to: &[String]) -> Vec<Option<usize>> {
    to.iter()
        .map(|name| from.iter().position(|n| n == name))
        .collect()
}

/// The features a per-leg policy sees, into `out` (its first `dims(policy).0` values).
pub fn features(policy: PolicyKind, obs: &Observation, goal_height: f32, out: &mut [f32]) -> usize {
    let mut n = 0;
    let mut put = |v: f32| {
        out[n] = v;
        n += 1;
    };
    let kinds = acted_joints(policy);
    kinds.iter().for_each(|k| put(obs.joint_angle[k.index()]));
    kinds
        .iter()
        .for_each(|k| put(obs.joint_velocity[k.index()] / SPEED_SCALE));
    put(obs.torso_height / goal_height);
    put(obs.roll);
    put(obs.pitch);
    if policy == PolicyKind::Independent {
        obs.neighbours.iter().flatten().for_each(|&v| put(v));
    }
    n
}

/// The centralized policy's features: the whole body state, into `out` (`CENTRAL_OBS` values).
pub fn central_features(state: &BodyState, goal_height: f32, out: &mut [f32]) -> usize {
    out[..NUM_JOINTS].copy_from_slice(&state.joint_angle);
    for (o, v) in out[NUM_JOINTS..2 * NUM_JOINTS]
        .iter_mut()
        .zip(&state.joint_velocity)
    {
        *o = v / SPEED_SCALE;
    }
    out[2 * NUM_JOINTS] = state.torso_position[2] / goal_height;
    out[2 * NUM_JOINTS + 1] = state.torso_rpy[0];
    out[2 * NUM_JOINTS + 2] = state.torso_rpy[1];
    CENTRAL_OBS
}

/// The command of one joint for an action in [-1, 1], or for a held joint (`None`).
pub fn joint_command(
    actuation: Actuation,
    stall: f32,
    kind: JointKind,
    action: Option<f32>,
    angle: f32,
    velocity: f32,
) -> f32 {
    let j = kind.index();
    match (actuation, action) {
        (Actuation::Torque, Some(a)) => a * stall,
        (Actuation::Position, Some(a)) => STANDING[j] + a * POSITION_RANGE,
        (Actuation::Torque, None) => HOLD_KP * (STANDING[j] - angle) - HOLD_KD * velocity,
        (Actuation::Position, None) => STANDING[j],
    }
}

/// One leg's joint commands for a per-leg policy's action.
pub fn commands(
    policy: PolicyKind,
    actuation: Actuation,
    stall: f32,
    obs: &Observation,
    action: &[f32],
    out: &mut [f32; JOINTS_PER_LEG],
) {
    let kinds = acted_joints(policy);
    for kind in JointKind::ALL {
        let a = kinds.iter().position(|&k| k == kind).map(|i| action[i]);
        let j = kind.index();
        out[j] = joint_command(
            actuation,
            stall,
            kind,
            a,
            obs.joint_angle[j],
            obs.joint_velocity[j],
        );
    }
}

/// Every leg's joint commands for a centralized action (18 values, leg-major).
pub fn central_commands(
    actuation: Actuation,
    stall: f32,
    state: &BodyState,
    action: &[f32],
    out: &mut [[f32; JOINTS_PER_LEG]; LEG_COUNT],
) {
    for (leg, commands) in out.iter_mut().enumerate() {
        for kind in JointKind::ALL {
            let j = leg * JOINTS_PER_LEG + kind.index();
            commands[kind.index()] = joint_command(
                actuation,
                stall,
                kind,
                Some(action[j]),
                state.joint_angle[j],
                state.joint_velocity[j],
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_match_dims_and_features() {
        for p in PolicyKind::ALL {
            let (o, a) = dims(p);
            assert_eq!(feature_names(p).len(), o, "{p}");
            assert_eq!(action_names(p).len(), a, "{p}");
        }
        let obs = Observation {
            joint_angle: [0.1, 0.2, 0.3],
            joint_velocity: [6.2, 0.0, -6.2],
            torso_height: 0.055,
            ..Observation::default()
        };
        let mut x = [0.0; 32];
        assert_eq!(features(PolicyKind::SingleLeg, &obs, 0.11, &mut x), 7);
        assert_eq!(&x[..7], &[0.2, 0.3, 0.0, -1.0, 0.5, 0.0, 0.0]);
        assert_eq!(
            feature_names(PolicyKind::SingleLeg)[..4],
            ["femur.q", "tibia.q", "femur.v", "tibia.v"]
        );
        assert_eq!(features(PolicyKind::Tripod, &obs, 0.11, &mut x), 9);
        assert_eq!(&x[..6], &[0.1, 0.2, 0.3, 1.0, 0.0, -1.0]);
        assert_eq!(feature_names(PolicyKind::Centralized)[19], "L1.femur.v");
        let mut state = BodyState::default();
        state.joint_velocity[1] = 3.1;
        let mut c = [0.0; CENTRAL_OBS];
        central_features(&state, 0.11, &mut c);
        assert_eq!(c[19], 0.5);
    }

    #[test]
    fn single_leg_features_embed_into_tripod_by_name() {
        let map = name_map(
            &feature_names(PolicyKind::SingleLeg),
            &feature_names(PolicyKind::Tripod),
        );
        assert_eq!(
            map,
            [
                None,
                Some(0),
                Some(1),
                None,
                Some(2),
                Some(3),
                Some(4),
                Some(5),
                Some(6)
            ]
        );
        let actions = name_map(
            &action_names(PolicyKind::SingleLeg),
            &action_names(PolicyKind::Tripod),
        );
        assert_eq!(actions, [None, Some(0), Some(1)]);
    }

    #[test]
    fn actions_map_to_torques_or_targets_and_single_leg_holds_its_coxa() {
        let obs = Observation::default();
        let mut c = [0.0; 3];
        commands(
            PolicyKind::SingleLeg,
            Actuation::Torque,
            1.5,
            &obs,
            &[1.0, -0.5],
            &mut c,
        );
        assert_eq!(c[1..], [1.5, -0.75]);
        assert!(
            c[0].abs() < 1e-6,
            "coxa at its standing angle needs no holding torque"
        );
        commands(
            PolicyKind::Tripod,
            Actuation::Position,
            1.5,
            &obs,
            &[0.0, 1.0, -1.0],
            &mut c,
        );
        assert_eq!(
            c,
            [
                STANDING[0],
                STANDING[1] + POSITION_RANGE,
                STANDING[2] - POSITION_RANGE
            ]
        );
        let mut all = [[0.0; 3]; LEG_COUNT];
        let mut action = [0.0; NUM_JOINTS];
        action[3 * 4 + 2] = 1.0; // R2 tibia
        central_commands(
            Actuation::Position,
            1.5,
            &BodyState::default(),
            &action,
            &mut all,
        );
        assert_eq!(
            all[4],
            [STANDING[0], STANDING[1], STANDING[2] + POSITION_RANGE]
        );
        assert_eq!(all[0], STANDING);
    }
}
