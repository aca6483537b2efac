//! The one error type of a leg's library: what stops its controller.

use learning::{LearnerError, WorkerError};
use shared::messages::{MAX_PARAMS, UnknownCode};

/// Why a leg's controller cannot go on.
#[derive(Debug, thiserror::Error)]
pub enum LegError {
    /// The coordinator's step info carries a code this build does not know.
    #[error("step info: {0}")]
    BadMessage(#[from] UnknownCode),
    /// The leader's weights do not fit this leg's actor.
    #[error("weights from the leader: {0}")]
    Weights(String),
    /// A group's learner could not be made (fresh, resumed, loaded or taken over).
    #[error("the learner of group {group}: {source}")]
    NewLearner { group: u8, source: LearnerError },
    #[error("the actor has {0} parameters; the bus carries at most {MAX_PARAMS}")]
    TooManyParameters(usize),
    /// A leader's checkpoint, snapshot or hand-on failed.
    #[error(transparent)]
    Learner(#[from] LearnerError),
    #[error(transparent)]
    LearnerThread(#[from] WorkerError),
    /// The robot's senses (`controller.observe = "robot"`) could not be modelled.
    #[error(transparent)]
    Senses(#[from] robot::ModelError),
}
