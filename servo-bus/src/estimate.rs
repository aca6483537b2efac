//! The estimator of what the servos do not measure lives in the `robot` crate, where the
//! simulator's controllers run it too (`controller.observe = "robot"`).

pub use robot::estimate::{Estimate, Estimator};
