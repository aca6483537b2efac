//! Every topic of the bus in one table ([`Topic::spec`]): its service name under
//! `hexapod/<instance>/`, payload, limits, and which processes publish and read it. The bus
//! (the `bus` crate) opens its services from it, a placement derives from it which
//! topics cross between hosts, the bus log names its kinds by it, and the bridge forwards by it.
//!
//! | service | payload | publishers | readers | waited on |
//! |---|---|---|---|---|
//! | `body-state` | `BodyState` | sim-server | 6 legs, coordinator, recorder | legs, coordinator |
//! | `step-info` | `StepInfo` | coordinator | 6 legs, sim-server, recorder | sim-server, relaying legs |
//! | `leg-command` | `LegCommand` | 6 legs | sim-server, recorder | sim-server |
//! | `neighbour` | `NeighbourMessage` | 6 legs | 6 legs, recorder | no: read with the next step |
//! | `control` | `Control` | coordinator | all | all |
//! | `ready` | `Ready` | all | coordinator | no: polled at start-up |
//! | `transition` | `Transition` | 6 legs | 6 legs (each leader its group's), recorder | no: drained each step |
//! | `weights` | `PolicyWeights` | 6 legs (group leaders) | 6 legs, recorder | members, at sync steps |
//!
//! The `ctl` request-response service (the coordinator serves `coordinator ctl`) is not a topic:
//! it never crosses hosts and is not recorded.

use crate::messages::{PROCESSES, Process};
use crate::topology::LEG_COUNT;

/// Payloads that can travel on the bus.
#[cfg(feature = "bus")]
pub trait Payload: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + Copy + 'static {}
#[cfg(feature = "bus")]
impl<T: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + Copy + 'static> Payload for T {}

/// Samples a subscriber keeps before the oldest is dropped.
pub const SUBSCRIBER_BUFFER: usize = 4;
/// Control steps of messages the deep subscribers (the recorder's, the bridge's) hold before the
/// oldest is dropped.
pub const RECORDER_STEPS: usize = 64;

/// Kinds of process, as a set.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Roles {
    pub sim: bool,
    pub legs: bool,
    pub coordinator: bool,
    pub recorder: bool,
}

impl Roles {
    const NONE: Roles = Roles {
        sim: false,
        legs: false,
        coordinator: false,
        recorder: false,
    };
    const ALL: Roles = Roles {
        sim: true,
        legs: true,
        coordinator: true,
        recorder: true,
    };
    const SIM: Roles = Roles {
        sim: true,
        ..Roles::NONE
    };
    const LEGS: Roles = Roles {
        legs: true,
        ..Roles::NONE
    };
    const COORDINATOR: Roles = Roles {
        coordinator: true,
        ..Roles::NONE
    };
    const NOT_SIM: Roles = Roles {
        sim: false,
        ..Roles::ALL
    };
    const NOT_COORDINATOR: Roles = Roles {
        coordinator: false,
        ..Roles::ALL
    };
    const SIM_RECORDER: Roles = Roles {
        sim: true,
        recorder: true,
        ..Roles::NONE
    };
    const LEGS_RECORDER: Roles = Roles {
        legs: true,
        recorder: true,
        ..Roles::NONE
    };

    pub fn contains(self, p: Process) -> bool {
        match p {
            Process::Sim => self.sim,
            Process::Leg(_) => self.legs,
            Process::Coordinator => self.coordinator,
            Process::Recorder => self.recorder,
        }
    }
}

/// A topic's row of the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TopicSpec {
    /// The service name under `hexapod/<instance>/`.
    pub name: &'static str,
    /// The payload's type, in [`crate::messages`].
    pub payload: &'static str,
    pub max_publishers: usize,
    /// Samples a subscriber keeps, and a deep subscriber (the recorder's, the bridge's).
    pub buffer: usize,
    pub deep_buffer: usize,
    /// Whether readers wait on it: an event service `<name>/ready` wakes them.
    pub waited_on: bool,
    pub producers: Roles,
    /// Readers; the recorder reads what it records.
    pub consumers: Roles,
}

const STEP: usize = SUBSCRIBER_BUFFER;
const DEEP: usize = RECORDER_STEPS;
const LEGS_DEEP: usize = LEG_COUNT * RECORDER_STEPS;
const READY: usize = PROCESSES + 1;

/// The topics, written once: each row gives the variant, its payload (a type of
/// [`crate::messages`]), the `Bus` method that opens it, the service name, and its limits,
/// producers and readers. From it come [`Topic`] and [`Topic::ALL`], the table behind
/// [`Topic::spec`], each payload's [`OnTopic`], the `Bus` methods, and `with_payload!`.
macro_rules! topics {
    ($d:tt $(
        $(#[$doc:meta])*
        $variant:ident($payload:ident) $accessor:ident $name:literal, publishers $publishers:expr,
        buffers ($buffer:expr, $deep:expr), waited $waited:literal, $producers:ident => $readers:ident;
    )*) => {
        /// The bus's topics.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
        pub enum Topic {
            $($(#[$doc])* $variant,)*
        }

        const TOPICS: usize = [$(stringify!($variant)),*].len();

        impl Topic {
            pub const ALL: [Topic; TOPICS] = [$(Topic::$variant),*];
        }

        /// The table: a row per topic, in the order of [`Topic::ALL`].
        const TABLE: [TopicSpec; TOPICS] = [$(
            TopicSpec {
                name: $name,
                payload: stringify!($payload),
                max_publishers: $publishers,
                buffer: $buffer,
                deep_buffer: $deep,
                waited_on: $waited,
                producers: Roles::$producers,
                consumers: Roles::$readers,
            },
        )*];

        $(
            #[cfg(feature = "bus")]
            impl OnTopic for crate::messages::$payload {
                const TOPIC: Topic = Topic::$variant;
            }
        )*

        /// `impl Bus` with an accessor per topic (`bus.body_state()`, …), each opening its
        /// topic's channel: expanded by the `bus` crate beside its `Bus`, `Channel` and
        /// `BusError`.
        #[macro_export]
        macro_rules! topic_accessors {
            () => {
                impl Bus {
                    $(
                        $(#[$doc])*
                        pub fn $accessor(
                            &self,
                        ) -> Result<Channel<$crate::messages::$payload>, BusError> {
                            self.open()
                        }
                    )*
                }
            };
        }

        #[macro_export]
        macro_rules! with_payload {
            ($d topic:expr, $d T:ident => $d body:expr) => {
                match $d topic {
                    $($crate::topics::Topic::$variant => {
                        type $d T = $crate::messages::$payload;
                        $d body
                    })*
                }
            };
        }
    };
}

// The leading `$` is handed to the macro so that the `with_payload!` it defines can have
// metavariables of its own. A row: variant(payload) accessor "name", limits, producers => readers.
topics! { $
    /// The simulator's state after each control step.
    BodyState(BodyState) body_state "body-state", publishers 1,
        buffers (STEP, DEEP), waited true, SIM => NOT_SIM;
    /// The coordinator's rewards and assignments for each step.
    StepInfo(StepInfo) step_info "step-info", publishers 1,
        buffers (STEP, DEEP), waited true, COORDINATOR => NOT_COORDINATOR;
    /// The six legs' commands.
    LegCommand(LegCommand) leg_command "leg-command", publishers LEG_COUNT,
        buffers (2 * LEG_COUNT, LEGS_DEEP), waited true, LEGS => SIM_RECORDER;
    /// Messages between neighbouring legs.
    Neighbour(NeighbourMessage) neighbour "neighbour", publishers LEG_COUNT,
        buffers (2 * LEG_COUNT, LEGS_DEEP), waited false, LEGS => LEGS_RECORDER;
    /// Start and stop, from the coordinator to all.
    Control(Control) control "control", publishers 1,
        buffers (STEP, STEP), waited true, COORDINATOR => ALL;
    /// The start-up readiness barrier.
    Ready(Ready) ready "ready", publishers READY,
        buffers (4 * READY, 4 * READY), waited false, ALL => COORDINATOR;
    /// Experience from every learning leg to its group's leader.
    Transition(Transition) transition "transition", publishers LEG_COUNT,
        buffers (8 * LEG_COUNT, LEGS_DEEP), waited false, LEGS => LEGS_RECORDER;
    /// Actor weights from group leaders to their members: 32 KiB each, at most once per sync
    /// step and group.
    Weights(PolicyWeights) weights "weights", publishers LEG_COUNT,
        buffers (2 * LEG_COUNT, 4 * LEG_COUNT), waited true, LEGS => LEGS_RECORDER;
}

impl Topic {
    /// Its row of the table.
    pub const fn spec(self) -> TopicSpec {
        TABLE[self as usize]
    }

    /// Its service name under `hexapod/<instance>/`.
    pub const fn name(self) -> &'static str {
        self.spec().name
    }

    pub fn from_name(name: &str) -> Option<Topic> {
        Topic::ALL.into_iter().find(|t| t.name() == name)
    }

    /// Whether `process` publishes on this topic.
    pub fn produced_by(self, process: Process) -> bool {
        self.spec().producers.contains(process)
    }

    /// Whether `process` reads this topic.
    pub fn consumed_by(self, process: Process) -> bool {
        self.spec().consumers.contains(process)
    }
}

/// A payload and the topic it travels on.
#[cfg(feature = "bus")]
pub trait OnTopic: Payload {
    const TOPIC: Topic;
}

#[cfg(test)]
mod tests {
    use super::*;
    #[cfg(feature = "bus")]
    use crate::messages::{
        BodyState, Control, LegCommand, NeighbourMessage, PolicyWeights, Ready, StepInfo,
        Transition,
    };
    use crate::topology::Leg;

    #[cfg(feature = "bus")]
    fn payload<T: OnTopic>() -> (&'static str, &'static str) {
        let full = std::any::type_name::<T>();
        (T::TOPIC.spec().payload, full.rsplit("::").next().unwrap())
    }

    #[cfg(feature = "bus")]
    #[test]
    fn every_payload_is_named_by_its_row_and_every_row_has_one_payload() {
        let rows = [
            payload::<BodyState>(),
            payload::<StepInfo>(),
            payload::<LegCommand>(),
            payload::<NeighbourMessage>(),
            payload::<Control>(),
            payload::<Ready>(),
            payload::<Transition>(),
            payload::<PolicyWeights>(),
        ];
        for (row, ty) in rows {
            assert_eq!(row, ty);
        }
        let mut names: Vec<_> = Topic::ALL.iter().map(|t| t.name()).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), Topic::ALL.len());
        assert!(
            Topic::ALL
                .iter()
                .all(|&t| Topic::from_name(t.name()) == Some(t))
        );
    }

    #[cfg(feature = "bus")]
    #[test]
    fn with_payload_names_the_type_whose_topic_it_is() {
        for t in Topic::ALL {
            assert_eq!(with_payload!(t, T => T::TOPIC), t);
            let size = with_payload!(t, T => std::mem::size_of::<T>());
            assert!(size > 0, "{t:?}");
        }
    }

    #[test]
    fn the_recorder_reads_what_the_processes_say_to_each_other() {
        let leg = Process::Leg(Leg::L2);
        assert!(Topic::LegCommand.produced_by(leg));
        assert!(!Topic::LegCommand.consumed_by(leg));
        assert!(Topic::LegCommand.consumed_by(Process::Sim));
        for t in [
            Topic::BodyState,
            Topic::StepInfo,
            Topic::LegCommand,
            Topic::Neighbour,
            Topic::Transition,
            Topic::Weights,
        ] {
            assert!(t.consumed_by(Process::Recorder), "{t:?}");
            assert!(t.spec().deep_buffer >= t.spec().buffer, "{t:?}");
        }
        assert!(!Topic::Ready.consumed_by(Process::Recorder));
    }
}
