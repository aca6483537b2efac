//! How the legs are grouped and the groups phased at the start of a run (the coordinator
//! announces it from then on, in each `StepInfo`, for the next step). Scripted controllers: one group
//! when standing up, the two tripods half a cycle apart when walking. DDPG: the groups of the
//! configured policy (legs of a group share a controller), with the tripods' phases when
//! `controller.phase_clock` is on, else no phase.

use crate::run_config::{ControllerConfig, ControllerKind};
use crate::{LEG_COUNT, Leg};

/// The tripod gait's phase offsets (cycles): 0 for {L1, R2, L3}, ½ for {R1, L2, R3}.
pub fn phase_offsets() -> [f32; LEG_COUNT] {
    Leg::ALL.map(|l| 0.5 * l.tripod() as f32)
}

/// Group and phase offset (cycles) of every leg.
pub fn assignment(controller: &ControllerConfig) -> ([u8; LEG_COUNT], [f32; LEG_COUNT]) {
    match controller.kind {
        ControllerKind::Ddpg if controller.phase_clock => {
            (controller.policy.groups(), phase_offsets())
        }
        ControllerKind::Ddpg => (controller.policy.groups(), [0.0; LEG_COUNT]),
        ControllerKind::ScriptedStand => ([0; LEG_COUNT], [0.0; LEG_COUNT]),
        ControllerKind::ScriptedTripod => (Leg::ALL.map(|l| l.tripod() as u8), phase_offsets()),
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
