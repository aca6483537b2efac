//! What is wrong with an experiment or a study file: the file's error ([`SpecError`]) and one
//! entry's ([`Invalid`]).

use thiserror::Error;

#[derive(Debug, Error)]
pub enum SpecError {
    #[error("{path}: {message}")]
    Read { path: String, message: String },
    #[error("{path}: {entry}: {message}")]
    Invalid {
        path: String,
        entry: String,
        message: String,
    },
}

/// What is wrong with one entry of an experiment file; [`crate::spec::Experiment::load`] names the entry and
/// the file ([`SpecError::Invalid`]).
#[derive(Debug, Error)]
#[error("{0}")]
pub struct Invalid(pub String);

impl From<String> for Invalid {
    fn from(message: String) -> Invalid {
        Invalid(message)
    }
}

impl From<&str> for Invalid {
    fn from(message: &str) -> Invalid {
        Invalid(message.to_string())
    }
}
