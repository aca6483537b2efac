//! The policies: which legs share a learned controller, what a controller sees and acts on,
//! and who runs it (the legs or the coordinator). One type per policy, each in its own file
//! ([`SingleLeg`], [`Tripod`], [`Independent`], [`Centralized`]), implementing [`Policy`];
//! [`PolicyKind`] is only the tag that names one in configs, on the bus and in logs.
//! Adding a policy is a file with its type and a line in the `policies!` table below.
//!
//! How a run's controller groups and phases the legs is `crate::controller_config::assignment`.

mod centralized;
mod independent;
mod single_leg;
mod tripod;

pub use centralized::Centralized;
pub use independent::Independent;
pub use single_leg::SingleLeg;
pub use tripod::Tripod;

use crate::messages::NEIGHBOUR_MESSAGE_LEN;
use crate::messages::UnknownCode;
use crate::{JointKind, LEG_COUNT, Leg, NUM_JOINTS};
use serde::{Deserialize, Serialize};

/// Who runs a policy's controllers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Decider {
    /// Each leg process runs its group's controller on its local observation (decentralized).
    Legs,
    /// The coordinator runs one controller on the whole body state; the legs relay its
    /// commands (`StepInfo::command`).
    Coordinator,
}

/// A way of splitting the robot's control into learned controllers. What a controller then
/// sees, in order and by name, and what its actions mean follows from these answers
/// ([`crate::policy_io::Posing`]).
pub trait Policy: Send + Sync + std::fmt::Debug {
    /// The name in configs, on the command line and in logs (kebab-case).
    fn name(&self) -> &'static str;
    /// Group of every leg: legs of a group act with the same weights, learned by one learner
    /// (the group's first leg).
    fn groups(&self) -> [u8; LEG_COUNT];
    /// Who runs the controllers.
    fn decider(&self) -> Decider {
        Decider::Legs
    }
    /// The joints of a leg its controller acts on and observes; the others are held at the
    /// standing pose. A coordinator-run policy acts on these joints of every leg.
    fn joints(&self) -> &'static [JointKind] {
        &JointKind::ALL
    }
    /// Whether a leg's controller also sees its neighbours' messages of the previous step.
    fn hears_neighbours(&self) -> bool {
        false
    }
    /// Size of a controller's observation and action, before the features the walk's posing
    /// adds to every observation (phase clock, heading); `robot`: with the robot's own senses
    /// (loads and contact, `controller.observe = "robot"`).
    fn dims(&self, robot: bool) -> (usize, usize) {
        match self.decider() {
            Decider::Coordinator => {
                let senses = if robot { NUM_JOINTS + LEG_COUNT } else { 0 };
                (CENTRAL_OBS + senses, NUM_JOINTS)
            }
            Decider::Legs => {
                let joints = self.joints().len();
                let heard = if self.hears_neighbours() {
                    MAX_NEIGHBOURS * NEIGHBOUR_MESSAGE_LEN
                } else {
                    0
                };
                let senses = if robot { joints + 1 } else { 0 };
                (2 * joints + 3 + senses + heard, joints)
            }
        }
    }
}

/// Up to three neighbours (front, rear, opposite).
pub const MAX_NEIGHBOURS: usize = 3;
/// Size of the centralized observation: 18 angles, 18 velocities, torso height, roll, pitch.
pub const CENTRAL_OBS: usize = 2 * NUM_JOINTS + 3;

/// The table of policies: variant of [`PolicyKind`] (its kebab-case is the policy's name) and
/// the type that implements it. Codes on the bus are the positions in this table.
macro_rules! policies {
    ($($(#[$doc:meta])* $variant:ident => $policy:expr),+ $(,)?) => {
        /// Names a [`Policy`] in configs (`controller.policy`), on the command line, on the
        /// bus (its code) and in logs.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
        #[serde(rename_all = "kebab-case")]
        pub enum PolicyKind {
            $($(#[$doc])* $variant),+
        }

        impl PolicyKind {
            /// Every policy, in code order.
            pub const ALL: [PolicyKind; [$(stringify!($variant)),+].len()] =
                [$(PolicyKind::$variant),+];

            /// The policy this tag names.
            pub fn policy(self) -> &'static dyn Policy {
                match self {
                    $(PolicyKind::$variant => &$policy),+
                }
            }
        }
    };
}

policies! {
    /// [`SingleLeg`]: one controller for all six legs (the paper's Fig. 2, left).
    SingleLeg => SingleLeg,
    /// [`Tripod`]: one controller per tripod.
    Tripod => Tripod,
    /// [`Independent`]: one controller per leg, hearing its neighbours.
    Independent => Independent,
    /// [`Centralized`]: one controller for all 18 joints, run by the coordinator.
    Centralized => Centralized,
}

impl Default for PolicyKind {
    /// The paper's stand-up policy.
    fn default() -> PolicyKind {
        PolicyKind::SingleLeg
    }
}

impl PolicyKind {
    /// Group of every leg ([`Policy::groups`]).
    pub fn groups(self) -> [u8; LEG_COUNT] {
        self.policy().groups()
    }

    /// The name used in configs and on the command line ([`Policy::name`]).
    pub fn name(self) -> &'static str {
        self.policy().name()
    }

    /// Whether the legs decide (a decentralized policy), not the coordinator.
    pub fn legs_decide(self) -> bool {
        self.policy().decider() == Decider::Legs
    }

    /// The policy's code on the bus (`StepInfo::policy`).
    pub fn code(self) -> u8 {
        PolicyKind::ALL
            .iter()
            .position(|&p| p == self)
            .expect("every policy is in ALL") as u8
    }

    /// An optional policy's code (`CtlReply::policy`): none is `u8::MAX`.
    pub fn encode(policy: Option<PolicyKind>) -> u8 {
        policy.map_or(u8::MAX, PolicyKind::code)
    }

    /// The inverse of [`PolicyKind::encode`].
    pub fn decode(code: u8, field: &'static str) -> Result<Option<PolicyKind>, UnknownCode> {
        match code {
            u8::MAX => Ok(None),
            c => PolicyKind::try_from(c).map(Some).map_err(|e| UnknownCode {
                field,
                code: e.code,
            }),
        }
    }
}

impl TryFrom<u8> for PolicyKind {
    type Error = UnknownCode;
    fn try_from(code: u8) -> Result<PolicyKind, UnknownCode> {
        PolicyKind::ALL
            .get(usize::from(code))
            .copied()
            .ok_or(UnknownCode {
                field: "StepInfo::policy",
                code,
            })
    }
}

impl std::fmt::Display for PolicyKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for PolicyKind {
    type Err = crate::config::UnknownName;
    fn from_str(s: &str) -> Result<PolicyKind, Self::Err> {
        PolicyKind::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = PolicyKind::ALL.iter().map(|p| p.name()).collect();
                crate::config::UnknownName {
                    what: "policy",
                    given: s.to_string(),
                    choices: names.join(", "),
                }
            })
    }
}

/// The tripod gait's phase offsets (cycles): 0 for {L1, R2, L3}, ½ for {R1, L2, R3}.
pub fn phase_offsets() -> [f32; LEG_COUNT] {
    Leg::ALL.map(|l| 0.5 * l.tripod() as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fifth policy as a user would add one: the front, middle and rear pair of legs each
    /// share a controller, mirrored, acting on femur and tibia. Defining the type is all it
    /// takes for the posing (features, names, commands, grouping) to serve it; a line in
    /// the `policies!` table would give it a name in configs and a code on the bus.
    #[derive(Debug)]
    struct Pairs;

    impl Policy for Pairs {
        fn name(&self) -> &'static str {
            "pairs"
        }
        fn groups(&self) -> [u8; LEG_COUNT] {
            Leg::ALL.map(|l| (l.index() % 3) as u8)
        }
        fn joints(&self) -> &'static [JointKind] {
            &[JointKind::Femur, JointKind::Tibia]
        }
    }

    #[test]
    fn a_policy_is_a_type_the_posing_serves() {
        use crate::policy_io::{Observation, Posing};
        let mut config = crate::RunConfig::default();
        config.controller.mirror = true;
        let posing = Posing::of(&config, &Pairs);
        assert_eq!(posing.dims(), (7, 2));
        assert_eq!(posing.feature_names().len(), 7);
        assert_eq!(posing.action_names(), ["femur", "tibia"]);
        assert!(posing.mirror, "the legs decide: mirroring applies");
        let groups = Pairs.groups();
        assert_eq!(groups[Leg::L1.index()], groups[Leg::R1.index()]);
        assert_ne!(groups[Leg::L1.index()], groups[Leg::L2.index()]);
        // Mirrored: a right leg seeing the left leg's roll negated gives the same features.
        let left = Observation {
            roll: 0.2,
            torso_height: 0.11,
            ..Observation::default()
        };
        let right = Observation { roll: -0.2, ..left };
        let (mut a, mut b) = ([0.0; 7], [0.0; 7]);
        assert_eq!(posing.features(Leg::L1, &left, &mut a), 7);
        posing.features(Leg::R1, &right, &mut b);
        assert_eq!(a, b);
    }

    #[test]
    fn every_registered_policy_is_named_by_its_tag() {
        for kind in PolicyKind::ALL {
            let tag = serde_json::to_value(kind).unwrap();
            assert_eq!(
                tag,
                kind.policy().name(),
                "the serde tag is the policy's name"
            );
            assert_eq!(kind.name().parse::<PolicyKind>(), Ok(kind));
            assert_eq!(PolicyKind::try_from(kind.code()), Ok(kind));
        }
        assert!(PolicyKind::Centralized.policy().decider() == Decider::Coordinator);
        assert_eq!(
            PolicyKind::ALL.iter().filter(|p| p.legs_decide()).count(),
            3
        );
    }
}
