//! Every service of the system, on one screen: its name under `hexapod/<instance>/`, payload,
//! and limits. Processes open their ports through [`Bus`], never by spelling a name.
//!
//! | service | payload | publishers | subscribers | notes |
//! |---|---|---|---|---|
//! | `body-state` | [`BodyState`] | 1 (sim-server) | 8 (6 legs, coordinator, recorder) | paired with event `body-state/ready` |
//! | `leg-command` | [`LegCommand`] | 6 (legs) | 2 (sim-server, recorder) | paired with event `leg-command/ready` |
//! | `neighbour` | [`NeighbourMessage`] | 6 | 8 | read with the next step's state |
//! | `step-info` | [`StepInfo`] | 1 (coordinator) | 8 | paired with event `step-info/ready` |
//!
//! Pub-sub wakes nobody: each topic that a process waits on has an event service beside it,
//! and the process blocks in one WaitSet on the listeners. History is 0 (a sample sent before a
//! subscriber connects is lost), so start-up goes through a readiness barrier.

use crate::messages::{BodyState, LegCommand, NeighbourMessage, StepInfo};
use crate::topology::LEG_COUNT;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

/// Failure to open a service or a port, with the service named.
#[derive(Debug, thiserror::Error)]
#[error("bus service `{service}`: {message}")]
pub struct BusError {
    pub service: String,
    pub message: String,
}

fn err(service: &str, e: impl std::fmt::Debug) -> BusError {
    BusError {
        service: service.to_string(),
        message: format!("{e:?}"),
    }
}

/// Subscribers per topic: 6 legs, the coordinator and a recorder.
pub const MAX_SUBSCRIBERS: usize = LEG_COUNT + 2;
/// Samples a subscriber keeps before the oldest is dropped.
pub const SUBSCRIBER_BUFFER: usize = 4;

/// One instance of the system: its node and the names of its services.
pub struct Bus {
    instance: String,
    node: Node<ipc::Service>,
}

/// A topic and the event service that announces new samples on it.
pub struct Topic<T: std::fmt::Debug + ZeroCopySend + 'static> {
    pub pubsub: PubSubFactory<ipc::Service, T, ()>,
    pub event: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
    name: String,
}

impl Bus {
    /// Creates this process's node for `instance` (letters, digits, `-` and `_`).
    pub fn new(instance: &str, process: &str) -> Result<Bus, BusError> {
        if instance.is_empty()
            || !instance
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(err(
                instance,
                "instance names use letters, digits, '-' and '_'",
            ));
        }
        // iceoryx2's own log goes to stderr; keep it to errors unless IOX2_LOG_LEVEL says otherwise.
        set_log_level_from_env_or(LogLevel::Error);
        let name = NodeName::new(&format!("{instance}-{process}")).map_err(|e| err(process, e))?;
        let node = NodeBuilder::new()
            .name(&name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| err(process, e))?;
        Ok(Bus {
            instance: instance.to_string(),
            node,
        })
    }

    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// Full service name of `topic` in this instance.
    pub fn service_name(&self, topic: &str) -> String {
        format!("hexapod/{}/{topic}", self.instance)
    }

    fn topic<T: std::fmt::Debug + ZeroCopySend + 'static>(
        &self,
        topic: &str,
        publishers: usize,
    ) -> Result<Topic<T>, BusError> {
        let name = self.service_name(topic);
        let service_name = ServiceName::new(&name).map_err(|e| err(&name, e))?;
        let pubsub = self
            .node
            .service_builder(&service_name)
            .publish_subscribe::<T>()
            .max_publishers(publishers)
            .max_subscribers(MAX_SUBSCRIBERS)
            .history_size(0)
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .open_or_create()
            .map_err(|e| err(&name, e))?;
        let event_name = format!("{name}/ready");
        let event_service = ServiceName::new(&event_name).map_err(|e| err(&event_name, e))?;
        let event = self
            .node
            .service_builder(&event_service)
            .event()
            .max_notifiers(publishers)
            .max_listeners(MAX_SUBSCRIBERS)
            .open_or_create()
            .map_err(|e| err(&event_name, e))?;
        Ok(Topic {
            pubsub,
            event,
            name,
        })
    }

    /// The simulator's state after each control step.
    pub fn body_state(&self) -> Result<Topic<BodyState>, BusError> {
        self.topic("body-state", 1)
    }

    /// The six legs' commands.
    pub fn leg_command(&self) -> Result<Topic<LegCommand>, BusError> {
        self.topic("leg-command", LEG_COUNT)
    }

    /// Messages between neighbouring legs.
    pub fn neighbour(&self) -> Result<Topic<NeighbourMessage>, BusError> {
        self.topic("neighbour", LEG_COUNT)
    }

    /// The coordinator's rewards and assignments.
    pub fn step_info(&self) -> Result<Topic<StepInfo>, BusError> {
        self.topic("step-info", 1)
    }
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> Topic<T> {
    pub fn publisher(&self) -> Result<Publisher<ipc::Service, T, ()>, BusError> {
        self.pubsub
            .publisher_builder()
            .create()
            .map_err(|e| err(&self.name, e))
    }

    pub fn subscriber(&self) -> Result<Subscriber<ipc::Service, T, ()>, BusError> {
        self.pubsub
            .subscriber_builder()
            .create()
            .map_err(|e| err(&self.name, e))
    }

    pub fn notifier(&self) -> Result<Notifier<ipc::Service>, BusError> {
        self.event
            .notifier_builder()
            .create()
            .map_err(|e| err(&self.name, e))
    }

    pub fn listener(&self) -> Result<Listener<ipc::Service>, BusError> {
        self.event
            .listener_builder()
            .create()
            .map_err(|e| err(&self.name, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::Stamp;

    fn instance(test: &str) -> String {
        format!("test-{test}-{}", std::process::id())
    }

    #[test]
    fn body_state_published_arrives_with_its_step_and_wakes_the_listener() {
        let name = instance("arrives");
        let sim = Bus::new(&name, "sim").unwrap();
        let leg = Bus::new(&name, "leg").unwrap();
        let sim_topic = sim.body_state().unwrap();
        let leg_topic = leg.body_state().unwrap();
        let publisher = sim_topic.publisher().unwrap();
        let notifier = sim_topic.notifier().unwrap();
        let subscriber = leg_topic.subscriber().unwrap();
        let listener = leg_topic.listener().unwrap();

        let state = BodyState {
            stamp: Stamp {
                step: 42,
                sent_ns: 7,
            },
            episode: 3,
            torso_position: [0.0, 0.0, 0.11],
            ..BodyState::default()
        };
        publisher.send_copy(state).unwrap();
        notifier.notify().unwrap();

        let mut woken = 0;
        listener
            .timed_wait(|_| woken += 1, std::time::Duration::from_secs(2))
            .unwrap();
        assert!(woken > 0, "the listener was not woken");
        let sample = subscriber.receive().unwrap().expect("the sample arrives");
        assert_eq!(*sample, state);
        assert!(subscriber.receive().unwrap().is_none());
    }

    #[test]
    fn instances_do_not_see_each_other() {
        let a = Bus::new(&instance("a"), "sim").unwrap();
        let b = Bus::new(&instance("b"), "leg").unwrap();
        let publisher = a.step_info().unwrap().publisher().unwrap();
        let subscriber = b.step_info().unwrap().subscriber().unwrap();
        publisher.send_copy(StepInfo::default()).unwrap();
        assert!(subscriber.receive().unwrap().is_none());
        assert_ne!(a.service_name("step-info"), b.service_name("step-info"));
    }

    #[test]
    fn bad_instance_names_are_refused() {
        let e = Bus::new("a/b", "sim").err().expect("refused").to_string();
        assert!(e.contains("a/b"), "{e}");
        assert!(Bus::new("", "sim").is_err());
    }
}
