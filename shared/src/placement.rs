//! Which host runs which process (`[placement]`), how the hosts reach each other
//! (`[network]`), and which topics must cross between them (from the table of
//! [`crate::topics`]).
//!
//! A run config without `[placement]` runs on one host. With it, the processes are split into
//! *parts*: each part is started on its own host by `launch --part NAME`, with a `bridge`
//! process that forwards the bus over Zenoh. Every process not listed belongs to the part
//! [`MAIN_PART`].
//!
//! ```toml
//! [placement]
//! host-b = ["L1", "L2", "L3"]   # the rest (sim, coordinator, R1–R3) is part "main"
//!
//! [network]
//! listen = "tcp/0.0.0.0:7447"          # the coordinator's part listens here
//! connect = ["tcp/10.0.0.1:7447"]      # the other parts connect to it
//! ```

use crate::config::ConfigError;
use crate::messages::Process;
use crate::topics::Topic;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The part of every process a placement does not list.
pub const MAIN_PART: &str = "main";

/// Part name → the processes it runs (`sim`, `coordinator`, `recorder`, `L1` … `R3`).
pub type Placement = BTreeMap<String, Vec<String>>;

/// How the parts of a placed run find each other.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetworkConfig {
    /// Zenoh endpoint the coordinator's part listens on. Nothing listens without a placement.
    pub listen: String,
    /// Endpoints the other parts connect to (the coordinator host's `listen` address).
    pub connect: Vec<String>,
    /// How long a part waits for the others to join, s: the coordinator's readiness barrier and
    /// a connecting part's first connection.
    pub join_timeout_s: f64,
    /// A link silent this long is down, ms (Zenoh's lease; keep-alives go 4 times as often).
    /// Keep it below `stepping.timeout_ms`, so that a lost host is named before a missing
    /// command is.
    pub lease_ms: u64,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        NetworkConfig {
            listen: "tcp/0.0.0.0:7447".into(),
            connect: Vec::new(),
            join_timeout_s: 60.0,
            lease_ms: 1000,
        }
    }
}

/// One host's share of a placed run.
#[derive(Clone, Debug, PartialEq)]
pub struct Part {
    pub name: String,
    /// The processes this part runs, in start order (the coordinator last).
    pub roles: Vec<Process>,
    /// Every part of the run, this one included.
    pub parts: Vec<String>,
    /// Whether this part holds the coordinator: it listens, the others connect to it.
    pub hub: bool,
    /// Topics a local process publishes and a process of another part reads.
    pub exports: Vec<Topic>,
    /// Topics a local process reads and a process of another part publishes.
    pub imports: Vec<Topic>,
}

fn invalid(message: String) -> ConfigError {
    ConfigError::invalid("placement", message)
}

/// Checks a placement: known process names, each in one part at most, part names that can be
/// Zenoh key chunks.
pub fn validate(placement: &Placement) -> Result<(), ConfigError> {
    let mut seen: BTreeMap<Process, &str> = BTreeMap::new();
    for (part, names) in placement {
        if part.is_empty()
            || part.len() > 32
            || !part
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(invalid(format!(
                "part name `{part}`: use 1 to 32 letters, digits, '-' and '_'"
            )));
        }
        for name in names {
            let role = Process::from_short_name(name).ok_or_else(|| {
                invalid(format!(
                    "part `{part}`: unknown process `{name}` (use sim, coordinator, recorder, \
                     L1, L2, L3, R1, R2, R3)"
                ))
            })?;
            if let Some(other) = seen.insert(role, part) {
                return Err(invalid(format!(
                    "`{name}` is placed in both `{other}` and `{part}`"
                )));
            }
        }
    }
    Ok(())
}

/// The part that runs `role`.
pub fn part_of(placement: &Placement, role: Process) -> &str {
    placement
        .iter()
        .find(|(_, names)| {
            names
                .iter()
                .any(|n| Process::from_short_name(n) == Some(role))
        })
        .map_or(MAIN_PART, |(part, _)| part.as_str())
}

/// The share of part `name` of a (validated) placement; `records` says whether the recorder
/// runs. An error names the parts there are when `name` runs nothing.
pub fn part(placement: &Placement, name: &str, records: bool) -> Result<Part, ConfigError> {
    let all = Process::all(records);
    let roles: Vec<Process> = all
        .iter()
        .copied()
        .filter(|&r| part_of(placement, r) == name)
        .collect();
    let mut parts: Vec<String> = all
        .iter()
        .map(|&r| part_of(placement, r).to_string())
        .collect();
    parts.sort();
    parts.dedup();
    if roles.is_empty() {
        return Err(invalid(format!(
            "part `{name}` runs no process; the parts are {}",
            parts.join(", ")
        )));
    }
    let remote: Vec<Process> = all.iter().copied().filter(|r| !roles.contains(r)).collect();
    let crosses = |from: &[Process], to: &[Process], t: Topic| {
        from.iter().any(|&r| t.produced_by(r)) && to.iter().any(|&r| t.consumed_by(r))
    };
    Ok(Part {
        name: name.to_string(),
        hub: roles.contains(&Process::Coordinator),
        exports: Topic::ALL
            .into_iter()
            .filter(|&t| crosses(&roles, &remote, t))
            .collect(),
        imports: Topic::ALL
            .into_iter()
            .filter(|&t| crosses(&remote, &roles, t))
            .collect(),
        roles,
        parts,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::topology::Leg;

    fn placement(text: &str) -> Placement {
        toml::from_str(text).unwrap()
    }

    #[test]
    fn unlisted_processes_run_in_main_and_only_needed_topics_cross() {
        let p = placement(r#"host-b = ["L1", "L2", "L3"]"#);
        validate(&p).unwrap();
        let main = part(&p, MAIN_PART, false).unwrap();
        assert!(main.hub);
        assert_eq!(main.parts, vec!["host-b", "main"]);
        assert_eq!(main.roles.len(), 5);
        assert_eq!(*main.roles.last().unwrap(), Process::Coordinator);
        let b = part(&p, "host-b", false).unwrap();
        assert!(!b.hub);
        assert_eq!(
            b.roles,
            vec![
                Process::Leg(Leg::L1),
                Process::Leg(Leg::L2),
                Process::Leg(Leg::L3)
            ]
        );
        // Legs send commands, messages, transitions, weights and readiness; they read states,
        // infos, control, and the other legs' messages, transitions and weights.
        use Topic::*;
        assert_eq!(
            b.exports,
            vec![LegCommand, Neighbour, Ready, Transition, Weights]
        );
        assert_eq!(
            b.imports,
            vec![BodyState, StepInfo, Neighbour, Control, Transition, Weights]
        );
        assert_eq!(main.exports, b.imports);
        assert_eq!(main.imports, b.exports);
    }

    #[test]
    fn with_every_leg_away_nothing_leg_to_leg_crosses() {
        let p = placement(r#"legs = ["L1", "L2", "L3", "R1", "R2", "R3"]"#);
        let main = part(&p, MAIN_PART, false).unwrap();
        use Topic::*;
        assert_eq!(main.exports, vec![BodyState, StepInfo, Control]);
        assert_eq!(main.imports, vec![LegCommand, Ready]);
        // With the recorder at home, it wants the legs' traffic too.
        let main = part(&p, MAIN_PART, true).unwrap();
        assert_eq!(
            main.imports,
            vec![LegCommand, Neighbour, Ready, Transition, Weights]
        );
    }

    #[test]
    fn bad_placements_are_named() {
        let e = validate(&placement(r#"b = ["L1", "L7"]"#)).unwrap_err();
        assert!(e.to_string().contains("unknown process `L7`"), "{e}");
        let e = validate(&placement("b = [\"L1\"]\nc = [\"L1\"]")).unwrap_err();
        assert!(e.to_string().contains("both `b` and `c`"), "{e}");
        let e = validate(&placement(r#""b/x" = ["L1"]"#)).unwrap_err();
        assert!(e.to_string().contains("part name"), "{e}");
        let e = part(&placement(r#"b = ["L1"]"#), "c", false).unwrap_err();
        assert!(e.to_string().contains("the parts are b, main"), "{e}");
    }
}
