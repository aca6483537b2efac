//! `replay leg`: re-drives one leg's task ([`LegTask`], the code the `leg-agent` process runs)
//! from a run's bus log, in the order a leg handles its inputs in lockstep, and checks that it
//! gives the recorded messages bit for bit: its commands, its neighbour messages, a member's
//! transitions, a leader's weights. A debugging tool and a determinism check in one: the first
//! step that differs is named.
//!
//! Per step k of an episode the leg is offered its neighbours' messages of step k−1, acts on
//! `BodyState{k}` (handed the recorded weights of the version it waits for), is offered the
//! transitions that could have arrived, learns, then handles `StepInfo{k}`. A learning leg's
//! state at episode N is the product of every step before it, so its replay starts at the run's
//! first episode and needs all of them in the log (`record = "all"`); a leg that does not learn
//! (scripted, evaluated, relaying) replays any recorded episode on its own.

use leg_agent::LegError;
use leg_agent::observation::NeighbourInbox;
use leg_agent::task::{Await, LegInput, LegOutput, LegTask};
use serde::Serialize;
use shared::Step;
use shared::bus_log::{self, BusLog, Message, Weights};
use shared::clock::Monotonic;
use shared::messages::{
    BodyState, LegCommand, MAX_PARAMS, NeighbourMessage, PolicyWeights, StepInfo, Transition,
};
use shared::run_config::{ControllerKind, SteppingMode};
use shared::run_dir;
use shared::{Leg, RunConfig};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Config(#[from] shared::ConfigError),
    #[error(transparent)]
    Log(#[from] bus_log::LogError),
    #[error("{0}")]
    Run(String),
    #[error("the leg's task failed at episode {episode} step {step}: {source:#}")]
    Task {
        episode: u64,
        step: u64,
        source: LegError,
    },
}

fn run_error(message: impl Into<String>) -> ReplayError {
    ReplayError::Run(message.into())
}

/// The first difference between the recording and the replay.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Mismatch {
    pub episode: u64,
    pub step: u64,
    /// What differs, e.g. `command` or `weights of group 0 from step 40`.
    pub what: String,
    pub recorded: String,
    pub replayed: String,
}

impl std::fmt::Display for Mismatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "episode {} step {}: the {} differs: recorded {}, replayed {}",
            self.episode, self.step, self.what, self.recorded, self.replayed
        )
    }
}

/// What a replay went through.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Report {
    pub leg: String,
    /// Episodes driven, in order (a learning leg: from the run's first).
    pub episodes: Vec<u64>,
    pub steps: u64,
    /// Recorded messages found identical, per kind.
    pub commands: u64,
    pub neighbour_messages: u64,
    pub transitions: u64,
    pub weights: u64,
    /// The first difference, if any.
    pub mismatch: Option<Mismatch>,
    /// The log ended in a truncated record (a recorder killed mid-write).
    pub truncated_log: bool,
}

/// The log's messages as the replayed leg needs them, by (episode, step).
struct Index {
    states: BTreeMap<(u64, u64), BodyState>,
    infos: HashMap<(u64, u64), StepInfo>,
    commands: HashMap<(u64, u64), LegCommand>,
    messages: HashMap<(u64, u64), NeighbourMessage>,
    /// Every neighbour message, by the step it was sent at.
    neighbours: HashMap<(u64, u64), Vec<NeighbourMessage>>,
    /// This leg's own transitions by step; the others' in sequence order.
    own_transitions: HashMap<(u64, u64), Transition>,
    transitions: Vec<Transition>,
    weights: HashMap<(u8, u64), Weights>,
}

impl Index {
    fn new(log: BusLog, leg: Leg) -> Index {
        let me = leg.index() as u8;
        let mut ix = Index {
            states: BTreeMap::new(),
            infos: HashMap::new(),
            commands: HashMap::new(),
            messages: HashMap::new(),
            neighbours: HashMap::new(),
            own_transitions: HashMap::new(),
            transitions: Vec::new(),
            weights: HashMap::new(),
        };
        for r in log.records {
            let key = (r.message.episode().unwrap_or(0), r.message.stamp().step);
            match r.message {
                Message::State(s) => {
                    ix.states.insert(key, s);
                }
                Message::Info(i) => {
                    ix.infos.insert(key, i);
                }
                Message::Command(c) if c.leg == me => {
                    ix.commands.insert(key, c);
                }
                Message::Command(_) => {}
                Message::Neighbour(n) => {
                    if n.leg == me {
                        ix.messages.insert(key, n);
                    }
                    ix.neighbours.entry(key).or_default().push(n);
                }
                Message::Transition(t) if t.leg == me => {
                    ix.own_transitions.insert(key, t);
                }
                Message::Transition(t) => ix.transitions.push(t),
                Message::Weights(w) => {
                    ix.weights.insert((w.group, w.valid_from), w);
                }
            }
        }
        ix.transitions.sort_by_key(|t| (t.seq, t.leg));
        ix
    }

    fn episodes(&self) -> Vec<u64> {
        let mut e: Vec<u64> = self.states.keys().map(|&(e, _)| e).collect();
        e.dedup();
        e
    }
}

fn bits(values: &[f32]) -> Vec<u32> {
    values.iter().map(|v| v.to_bits()).collect()
}

fn show(values: &[f32]) -> String {
    let shown: Vec<String> = values.iter().take(6).map(|v| format!("{v:e}")).collect();
    let more = if values.len() > 6 { ", …" } else { "" };
    format!("[{}{more}]", shown.join(", "))
}

/// The leg being replayed and where it is.
struct Replayer {
    leg: Leg,
    task: LegTask,
    inbox: NeighbourInbox,
    index: Index,
    report: Report,
    /// Transitions of the others offered so far.
    offered: usize,
    out: LegOutput,
}

impl Replayer {
    fn differs(
        &mut self,
        (episode, step): (u64, u64),
        what: &str,
        recorded: &[f32],
        replayed: &[f32],
    ) -> bool {
        if bits(recorded) == bits(replayed) {
            return false;
        }
        self.report.mismatch = Some(Mismatch {
            episode,
            step,
            what: what.to_string(),
            recorded: show(recorded),
            replayed: show(replayed),
        });
        true
    }

    fn missing(&self, (episode, step): (u64, u64), what: &str) -> ReplayError {
        run_error(format!(
            "the log has no {what} at episode {episode} step {step} (a recorder that fell \
             behind or was killed; see recording.json)"
        ))
    }

    /// Compares what a step gave with the log; false at the first difference.
    fn check(&mut self, key: (u64, u64)) -> Result<bool, ReplayError> {
        if let Some(c) = self.out.command {
            let Some(rec) = self.index.commands.get(&key).copied() else {
                return Err(self.missing(key, &format!("command of {}", self.leg)));
            };
            if self.differs(key, "command", &rec.command, &c.command) {
                return Ok(false);
            }
            self.report.commands += 1;
        }
        if let Some(m) = self.out.message {
            let Some(rec) = self.index.messages.get(&key).copied() else {
                return Err(self.missing(key, &format!("neighbour message of {}", self.leg)));
            };
            if self.differs(key, "neighbour message", &rec.values, &m.values) {
                return Ok(false);
            }
            self.report.neighbour_messages += 1;
        }
        if let Some(t) = self.out.transition {
            let Some(rec) = self.index.own_transitions.get(&key).copied() else {
                return Err(self.missing(key, &format!("transition of {}", self.leg)));
            };
            let flat =
                |t: &Transition| [&t.obs[..], &t.action[..], &t.next_obs[..], &[t.reward]].concat();
            if self.differs(key, "transition", &flat(&rec), &flat(&t)) {
                return Ok(false);
            }
            self.report.transitions += 1;
        }
        if self.out.weights
            && let Some(w) = self.task.weights()
        {
            let what = format!("weights of group {} from step {}", w.group, w.valid_from);
            let Some(rec) = self.index.weights.get(&(w.group, w.valid_from)) else {
                return Err(self.missing(key, &what));
            };
            let values = rec.values.clone();
            let len = w.len as usize;
            let replayed = w.values[..len].to_vec();
            if self.differs(key, &what, &values, &replayed) {
                return Ok(false);
            }
            self.report.weights += 1;
        }
        Ok(true)
    }

    fn task_error(key: (u64, u64), source: LegError) -> ReplayError {
        ReplayError::Task {
            episode: key.0,
            step: key.1,
            source,
        }
    }

    /// Acts on the state of `key`, as the process does; false at a difference.
    fn act(&mut self, key: (u64, u64), state: &BodyState) -> Result<bool, ReplayError> {
        loop {
            let input = LegInput::State {
                state,
                inbox: &self.inbox,
            };
            self.task
                .step(Monotonic::ZERO, &input, &mut self.out)
                .map_err(|e| Self::task_error(key, e))?;
            let (group, version) = match self.out.awaits {
                None => break,
                Some(Await::Switch(switch)) => {
                    // As the process does: the new policy's controller, from the hand-on.
                    let brain = self
                        .task
                        .prepare(&switch)
                        .map_err(|e| Self::task_error(key, e))?;
                    self.task.offer_switch(&switch, brain);
                    continue;
                }
                Some(Await::Snapshot) => {
                    (self.task.take_snapshot()).map_err(|e| Self::task_error(key, e))?;
                    continue;
                }
                Some(Await::Weights { group, version, .. }) => (group, version),
            };
            let what = format!("weights of group {group} from step {version}");
            let Some(w) = self.index.weights.get(&(group, version)) else {
                return Err(self.missing(key, &what));
            };
            let mut weights = Box::new(PolicyWeights {
                stamp: w.stamp,
                valid_from: w.valid_from,
                group: w.group,
                len: w.values.len() as u32,
                values: [0.0; MAX_PARAMS],
            });
            weights.values[..w.values.len()].copy_from_slice(&w.values);
            self.task.offer_weights(&weights);
        }
        if !self.check(key)? {
            return Ok(false);
        }
        // Whatever a member could have sent by now; the leader stores only what every run has.
        while let Some(t) = self.index.transitions.get(self.offered)
            && t.seq <= state.seq
        {
            self.task.offer_transition(t);
            self.offered += 1;
        }
        self.task
            .learn(state.seq)
            .map_err(|e| Self::task_error(key, e))?;
        Ok(true)
    }

    /// One step: the neighbours' messages of the step before, the state, the step's info.
    fn step(&mut self, key: (u64, u64), previous: Option<(u64, u64)>) -> Result<bool, ReplayError> {
        if let Some(p) = previous
            && let Some(messages) = self.index.neighbours.get(&p)
        {
            for m in messages {
                self.inbox.offer(m);
            }
        }
        let state = self.index.states[&key];
        if !self.act(key, &state)? {
            return Ok(false);
        }
        let Some(info) = self.index.infos.get(&key).copied() else {
            return Err(self.missing(key, "step info"));
        };
        self.task
            .step(Monotonic::ZERO, &LegInput::Info(&info), &mut self.out)
            .map_err(|e| Self::task_error(key, e))?;
        if let Some(persist) = self.out.persist {
            self.task
                .persist(&persist)
                .map_err(|e| Self::task_error(key, e))?;
        }
        self.report.steps += 1;
        self.check(key)
    }
}

/// The episodes to drive for `wanted` (all recorded when `None`), checked against what the
/// leg needs.
fn episodes_to_drive(
    config: &RunConfig,
    recorded: &[u64],
    wanted: Option<u64>,
) -> Result<Vec<u64>, ReplayError> {
    let Some(&last_recorded) = recorded.last() else {
        return Err(run_error("the bus log holds no episode"));
    };
    let last = wanted.unwrap_or(last_recorded);
    if !recorded.contains(&last) {
        return Err(run_error(format!(
            "episode {last} is not in the bus log (it holds {recorded:?})"
        )));
    }
    let learns = config.controller.kind == ControllerKind::Ddpg && !config.evaluating();
    if !learns {
        return Ok(match wanted {
            Some(e) => vec![e],
            None => recorded.to_vec(),
        });
    }
    if config.controller.resume.is_some() {
        return Err(run_error(
            "a resumed run's learners start from a checkpoint that later ones replaced: \
             replay the run it resumed",
        ));
    }
    let needed: Vec<u64> = (config.first_episode..=last).collect();
    if let Some(gap) = needed.iter().find(|e| !recorded.contains(e)) {
        return Err(run_error(format!(
            "a learning leg replays from the run's first episode, and episode {gap} is not in \
             the bus log: record it with `record = \"all\"`"
        )));
    }
    Ok(needed)
}

/// Replays `leg` of the run in `run` through `episode` (every recorded episode if `None`).
pub fn replay_leg(run: &Path, leg: Leg, episode: Option<u64>) -> Result<Report, ReplayError> {
    let config = RunConfig::load(&run.join(run_dir::CONFIG))?;
    if config.stepping.mode != SteppingMode::Lockstep {
        return Err(run_error(
            "replay re-drives lockstep runs; in real time what a leg saw depended on timing",
        ));
    }
    let path = run.join(run_dir::BUS_LOG);
    if !path.exists() {
        return Err(run_error(format!(
            "{} does not exist: the run recorded nothing (set `record` in its config)",
            path.display()
        )));
    }
    let log = bus_log::read(&path)?;
    let truncated_log = log.truncated.is_some();
    let index = Index::new(log, leg);
    let episodes = episodes_to_drive(&config, &index.episodes(), episode)?;
    // The leg writes checkpoints and policy hand-overs as it goes: into a scratch directory
    // holding the run's hand-overs, never into the run.
    let scratch = tempfile::tempdir().map_err(|e| run_error(format!("scratch directory: {e}")))?;
    copy_switches(run, scratch.path())?;
    let task = LegTask::new(leg, &config, Some(scratch.path()))
        .map_err(|e| Replayer::task_error((config.first_episode, 0), e))?;
    let knobs = config.latency.leg(leg);
    let mut r = Replayer {
        leg,
        task,
        inbox: NeighbourInbox::new(leg, &knobs, config.seed, config.control_dt()),
        index,
        report: Report {
            leg: leg.name().to_string(),
            episodes: episodes.clone(),
            truncated_log,
            ..Report::default()
        },
        offered: 0,
        out: LegOutput::default(),
    };
    let mut previous = None;
    for e in episodes {
        let steps: Vec<(u64, u64)> = r
            .index
            .states
            .range((e, 0)..=(e, u64::MAX))
            .map(|(k, _)| *k)
            .collect();
        for (i, key) in steps.iter().enumerate() {
            if key.1 != i as u64 {
                return Err(r.missing((e, i as u64), "body state"));
            }
            if !r.step(*key, previous)? {
                return Ok(r.report);
            }
            previous = Some(*key);
        }
    }
    Ok(r.report)
}

/// Copies the run's `switches/` (the networks handed on at policy switches) into `scratch`.
fn copy_switches(run: &Path, scratch: &Path) -> Result<(), ReplayError> {
    let from = run.join("switches");
    if !from.exists() {
        return Ok(());
    }
    let copy = |from: &Path, to: &Path| -> std::io::Result<()> {
        for dir in walk(from)? {
            let rel = dir.strip_prefix(from).expect("inside");
            let target = to.join(rel);
            if dir.is_dir() {
                std::fs::create_dir_all(&target)?;
            } else {
                std::fs::copy(&dir, &target)?;
            }
        }
        Ok(())
    };
    copy(&from, &scratch.join("switches"))
        .map_err(|e| run_error(format!("copying {}: {e}", from.display())))
}

/// Every path under `dir`, parents before children.
fn walk(dir: &Path) -> std::io::Result<Vec<std::path::PathBuf>> {
    let mut out = vec![dir.to_path_buf()];
    let mut i = 0;
    while i < out.len() {
        if out[i].is_dir() {
            let mut children: Vec<_> = std::fs::read_dir(&out[i])?
                .map(|e| e.map(|e| e.path()))
                .collect::<Result<_, _>>()?;
            children.sort();
            out.extend(children);
        }
        i += 1;
    }
    Ok(out)
}
