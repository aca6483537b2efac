//! How the legs are grouped and the groups phased at the start of a run (the coordinator
//! announces it from then on, in each `StepInfo`, for the next step). Scripted controllers: one group
//! when standing up, the two tripods half a cycle apart when walking. DDPG: the groups of the
//! configured policy (legs of a group share a controller), no phase.

use crate::run_config::{ControllerConfig, ControllerKind};
use crate::{LEG_COUNT, Leg};

/// Group and phase offset (cycles) of every leg.
pub fn assignment(controller: &ControllerConfig) -> ([u8; LEG_COUNT], [f32; LEG_COUNT]) {
    match controller.kind {
        ControllerKind::Ddpg => (controller.policy.groups(), [0.0; LEG_COUNT]),
        ControllerKind::ScriptedStand => ([0; LEG_COUNT], [0.0; LEG_COUNT]),
        ControllerKind::ScriptedTripod => {
            let group = Leg::ALL.map(|l| l.tripod() as u8);
            (group, group.map(|g| 0.5 * f32::from(g)))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tripods_are_half_a_cycle_apart() {
        let tripod = ControllerConfig {
            kind: ControllerKind::ScriptedTripod,
            ..ControllerConfig::default()
        };
        let (group, phase) = assignment(&tripod);
        assert_eq!(group[Leg::L1.index()], group[Leg::R2.index()]);
        assert_ne!(group[Leg::L1.index()], group[Leg::R1.index()]);
        assert_eq!((phase[Leg::R1.index()] - phase[Leg::L1.index()]).abs(), 0.5);
        assert_eq!(assignment(&ControllerConfig::default()).0, [0; LEG_COUNT]);
        let ddpg = ControllerConfig {
            kind: ControllerKind::Ddpg,
            policy: crate::run_config::PolicyKind::Tripod,
            ..ControllerConfig::default()
        };
        assert_eq!(assignment(&ddpg).0, Leg::ALL.map(|l| l.tripod() as u8));
    }
}
