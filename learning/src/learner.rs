//! One learner for every controller that learns: a leg group's leader and the coordinator's
//! centralized controller alike. It owns the group's DDPG agent and everything around it that
//! is the same for both: the seed, resuming or evaluating a saved run, the updates of a step,
//! checkpoints with their `policy.txt`, the networks handed on at a policy switch, and the
//! training diagnostics in `learning-<group>.csv`.

use crate::agent::Agent;
use crate::checkpoint::{CheckpointError, replace_dir, verified, write_manifest};
use crate::networks::PlainActor;
use crate::replay::TransitionRef;
use shared::run_config::PolicyKind;
use shared::run_dir::{self, LearningRow};
use shared::{RunConfig, policy_io};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What can go wrong around a learner, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("{action} {path}: {source}")]
    Io {
        action: &'static str,
        path: String,
        source: std::io::Error,
    },
    #[error("{0} did not appear within 10 s")]
    HandOffMissing(String),
}

fn io<'p>(
    action: &'static str,
    path: &'p Path,
) -> impl FnOnce(std::io::Error) -> LearnerError + 'p {
    move |source| LearnerError::Io {
        action,
        path: path.display().to_string(),
        source,
    }
}

/// Updates averaged into one row of `learning-<group>.csv`.
const LOG_EVERY: u64 = 200;

/// The DDPG learner of one group of a policy.
pub struct Learner {
    agent: Agent,
    policy: PolicyKind,
    /// Its features and actions (a switch embeds the old policy's networks by their names).
    posing: policy_io::Posing,
    group: u8,
    updates_per_step: usize,
    checkpoint_every: u64,
    /// `<run>/checkpoints/group-<g>/`, when the run has a directory.
    checkpoint_dir: Option<PathBuf>,
    /// Evaluating a saved policy: no learning, no checkpoints.
    evaluating: bool,
    log: Option<LearningLog>,
    /// Control steps this learner has been asked to learn in (the diagnostics' steps/s).
    control_steps: u64,
}

impl Learner {
    /// The learner of `group` under `policy`, taking over from `episode` on: fresh (seeded
    /// from the run's seed, the group and the episode), or loaded from the run that
    /// `controller.resume` or `controller.evaluate` names.
    pub fn new(
        config: &RunConfig,
        policy: PolicyKind,
        group: u8,
        run_dir: Option<&Path>,
        episode: u64,
    ) -> Result<Learner, LearnerError> {
        let posing = policy_io::Posing::new(config, policy);
        let (obs_dim, act_dim) = posing.dims();
        // A switch's fresh networks get their own seed, from the episode they start at.
        let salt = episode
            .wrapping_sub(config.first_episode)
            .wrapping_mul(7919);
        let seed = config
            .seed
            .wrapping_add(1000 * u64::from(group))
            .wrapping_add(salt);
        let ddpg_config = config.controller.ddpg.clone();
        let mut agent = Agent::new(ddpg_config, obs_dim, act_dim, seed);
        let group_dir = |run: &Path| run_dir::checkpoint_dir(run, group);
        if let Some(source) = &config.controller.resume {
            agent.resume(&verified(&run_dir::complete_checkpoint_dir(source, group))?)?;
        }
        if let Some(source) = &config.controller.evaluate {
            // The networks alone: an evaluation neither learns nor needs the optimizers (a
            // greedy evaluation's snapshot, `[training]`, holds nothing else).
            agent.load_networks(&verified(&run_dir::complete_checkpoint_dir(source, group))?)?;
        }
        let evaluating = config.controller.evaluate.is_some();
        let log = match run_dir {
            Some(dir) if !evaluating => Some(LearningLog::open(dir, group)?),
            _ => None,
        };
        Ok(Learner {
            agent,
            policy,
            posing,
            group,
            updates_per_step: config.controller.ddpg.updates_per_step,
            checkpoint_every: config.controller.checkpoint_every,
            checkpoint_dir: run_dir.map(group_dir),
            evaluating,
            log,
            control_steps: 0,
        })
    }

    pub fn policy(&self) -> PolicyKind {
        self.policy
    }

    pub fn evaluating(&self) -> bool {
        self.evaluating
    }

    /// The control loop's copy of the actor.
    pub fn actor(&mut self) -> &mut PlainActor {
        self.agent.policy()
    }

    pub fn agent(&mut self) -> &mut Agent {
        &mut self.agent
    }

    /// Stores one transition of the group (nothing while evaluating).
    pub fn store(&mut self, t: TransitionRef<'_>) {
        if !self.evaluating {
            self.agent.store(t);
        }
    }

    /// Stores a transition as it travels on the bus.
    pub fn store_transition(&mut self, t: &shared::messages::Transition) {
        self.store(t.into());
    }

    /// The updates of one control step, once warm; a diagnostics row every `LOG_EVERY`.
    pub fn learn(&mut self) {
        self.control_steps += 1;
        if self.evaluating || !self.agent.warm() {
            return;
        }
        for _ in 0..self.updates_per_step {
            let stats = self.agent.update();
            let (_, updates) = self.agent.counters();
            if let Some(log) = &mut self.log {
                let steps = self.control_steps;
                log.add(
                    self.policy,
                    updates,
                    steps,
                    stats.critic_loss,
                    stats.actor_loss,
                );
            }
        }
    }

    /// After episode `episode` (0-based): a checkpoint when one is due.
    pub fn end_episode(&mut self, episode: u64) -> Result<(), LearnerError> {
        if let Some(log) = &mut self.log {
            log.flush()?;
        }
        let every = self.checkpoint_every;
        if every > 0 && (episode + 1).is_multiple_of(every) {
            self.save()?;
        }
        Ok(())
    }

    /// Writes the checkpoint (networks, optimizers, replay buffer, counters, `policy.txt`).
    pub fn save(&mut self) -> Result<(), LearnerError> {
        if let Some(log) = &mut self.log {
            log.flush()?;
        }
        let Some(dir) = &self.checkpoint_dir else {
            return Ok(());
        };
        if self.evaluating {
            return Ok(());
        }
        // Written whole beside the previous checkpoint, which it replaces only when complete.
        let partial = run_dir::checkpoint_sibling(dir, ".partial");
        if partial.exists() {
            std::fs::remove_dir_all(&partial).map_err(io("removing", &partial))?;
        }
        self.agent.save(&partial)?;
        let path = partial.join(run_dir::POLICY_FILE);
        std::fs::write(&path, self.policy.name()).map_err(io("writing", &path))?;
        write_manifest(&partial)?;
        replace_dir(&partial, dir)?;
        tracing::debug!(dir = %dir.display(), "checkpoint written");
        Ok(())
    }

    /// A switch follows: leaves the four networks in `<switch_dir>/group-<g>/` for the next
    /// policy's leaders, with a `complete` marker written last.
    pub fn hand_on(&self, switch_dir: &Path) -> Result<(), LearnerError> {
        let dir = switch_dir.join(format!("group-{}", self.group));
        self.agent.save_networks(&dir)?;
        let marker = dir.join("complete");
        std::fs::write(&marker, self.policy.name()).map_err(io("writing", &marker))
    }

    /// A greedy evaluation's snapshot (`[training]`): the four networks and `policy.txt` in
    /// `<checkpoints>/group-<g>/`, with a `complete` marker written last.
    pub fn snapshot(&self, checkpoints: &Path) -> Result<(), LearnerError> {
        let dir = checkpoints.join(format!("group-{}", self.group));
        self.agent.save_networks(&dir)?;
        let path = dir.join(run_dir::POLICY_FILE);
        std::fs::write(&path, self.policy.name()).map_err(io("writing", &path))?;
        let marker = dir.join("complete");
        std::fs::write(&marker, self.policy.name()).map_err(io("writing", &marker))
    }

    /// Starts from the networks that `old_policy`'s group `old_group` handed on in
    /// `switch_dir`, embedded by feature and action name (see [`Agent::embed_from`]). Waits
    /// (bounded) for them: in real time the old leader may still be writing.
    pub fn take_over(
        &mut self,
        switch_dir: &Path,
        old_policy: PolicyKind,
        old_group: u8,
    ) -> Result<(), LearnerError> {
        let from = switch_dir.join(format!("group-{old_group}"));
        await_file(&from.join("complete"))?;
        let before = policy_io::Posing {
            policy: old_policy.policy(),
            ..self.posing
        };
        let (o, a) = before.dims();
        let mut old = Agent::new(self.agent.config().clone(), o, a, 0);
        old.load_networks(&from)?;
        let inputs = policy_io::name_map(&before.feature_names(), &self.posing.feature_names());
        let actions = policy_io::name_map(&before.action_names(), &self.posing.action_names());
        self.agent.embed_from(&old, &inputs, &actions);
        Ok(())
    }
}

fn await_file(path: &Path) -> Result<(), LearnerError> {
    let start = Instant::now();
    while !path.exists() {
        if start.elapsed().as_secs() >= 10 {
            return Err(LearnerError::HandOffMissing(path.display().to_string()));
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    Ok(())
}

/// `learning-<group>.csv`: one row per `LOG_EVERY` updates, the means of that window.
struct LearningLog {
    file: csv::Writer<std::fs::File>,
    path: PathBuf,
    window: LearningRow,
    count: u64,
    since: Instant,
    /// Control steps at the start of the window.
    steps_at_start: u64,
}

impl LearningLog {
    fn open(run: &Path, group: u8) -> Result<LearningLog, LearnerError> {
        let path = run_dir::learning_csv(run, group);
        let new = !path.exists();
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io("opening", &path))?;
        let mut file = csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(file);
        if new {
            file.write_record(LearningRow::FIELDS)
                .map_err(std::io::Error::from)
                .and_then(|()| file.flush())
                .map_err(io("writing", &path))?;
        }
        Ok(LearningLog {
            file,
            path,
            window: LearningRow::default(),
            count: 0,
            since: Instant::now(),
            steps_at_start: 0,
        })
    }

    fn add(&mut self, policy: PolicyKind, update: u64, steps: u64, critic: f32, actor: f32) {
        if self.count == 0 {
            self.since = Instant::now();
            self.steps_at_start = steps;
        }
        self.count += 1;
        let w = &mut self.window;
        w.critic_loss += f64::from(critic);
        w.actor_loss += f64::from(actor);
        if self.count < LOG_EVERY {
            return;
        }
        let n = self.count as f64;
        let seconds = self.since.elapsed().as_secs_f64().max(1e-9);
        let row = LearningRow {
            update,
            policy,
            critic_loss: w.critic_loss / n,
            actor_loss: w.actor_loss / n,
            // The actor's loss is −Q(s, μ(s)) averaged over the batch.
            mean_q: -w.actor_loss / n,
            steps_per_second: (steps - self.steps_at_start) as f64 / seconds,
        };
        // A failed diagnostics write is reported at the next flush, not here in the hot loop.
        let _ = self.file.serialize(&row);
        self.window = LearningRow::default();
        self.count = 0;
    }

    fn flush(&mut self) -> Result<(), LearnerError> {
        self.file.flush().map_err(io("writing", &self.path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::{MANIFEST, adopt_networks};

    #[test]
    fn the_learning_log_header_names_the_row_s_fields_in_order() {
        let mut w = csv::Writer::from_writer(Vec::new());
        w.serialize(LearningRow::default()).unwrap();
        let text = String::from_utf8(w.into_inner().unwrap()).unwrap();
        assert_eq!(
            text.lines().next(),
            Some(LearningRow::FIELDS.join(",").as_str())
        );
    }

    fn config() -> RunConfig {
        let mut c = RunConfig::default();
        c.controller.ddpg.hidden = 8;
        c.controller.ddpg.batch_size = 4;
        c.controller.ddpg.buffer_capacity = 64;
        c.controller.ddpg.warmup_steps = 0;
        c
    }

    fn trained(run: &Path) -> Learner {
        let mut l = Learner::new(&config(), PolicyKind::SingleLeg, 0, Some(run), 0).unwrap();
        for k in 0..10 {
            let x = [0.1 * k as f32; 7];
            l.store(TransitionRef {
                obs: &x,
                action: &[0.5, -0.5],
                reward: 0.25,
                next_obs: &x,
                terminal: false,
            });
            l.learn();
        }
        l
    }

    /// A training stopped at the walking bar keeps its replay buffer but saves the actors of
    /// the snapshot that met the bar: the checkpoint then loads (verified) with those.
    #[test]
    fn a_checkpoint_adopts_a_snapshot_s_networks_and_still_verifies() {
        let run = tempfile::tempdir().unwrap();
        let mut early = trained(run.path());
        let snapshot = run.path().join("snap");
        early.snapshot(&snapshot).unwrap();
        let wanted: Vec<f32> = early.actor().parameters().collect();
        let mut later = early;
        for k in 0..10 {
            let x = [0.05 * k as f32; 7];
            later.store(TransitionRef {
                obs: &x,
                action: &[-0.5, 0.5],
                reward: 1.0,
                next_obs: &x,
                terminal: false,
            });
            later.learn();
        }
        later.save().unwrap();
        assert_ne!(later.actor().parameters().collect::<Vec<_>>(), wanted);
        let dir = run_dir::checkpoint_dir(run.path(), 0);
        adopt_networks(&dir, &snapshot.join("group-0")).unwrap();
        assert!(dir.join("replay.bin").is_file() && dir.join(MANIFEST).is_file());
        let mut resume = config();
        resume.controller.resume = Some(run.path().to_path_buf());
        let mut loaded = Learner::new(&resume, PolicyKind::SingleLeg, 0, None, 0).unwrap();
        assert_eq!(loaded.actor().parameters().collect::<Vec<_>>(), wanted);
    }

    #[test]
    fn a_checkpoint_replaces_the_previous_one_whole_and_is_verified_when_loaded() {
        let run = tempfile::tempdir().unwrap();
        let mut learner = trained(run.path());
        learner.save().unwrap();
        learner.save().unwrap();
        let dir = run_dir::checkpoint_dir(run.path(), 0);
        assert!(dir.join(MANIFEST).is_file() && dir.join("replay.bin").is_file());
        for suffix in [".partial", ".previous"] {
            assert!(
                !run_dir::checkpoint_sibling(&dir, suffix).exists(),
                "{suffix} left"
            );
        }
        let mut resume = config();
        resume.controller.resume = Some(run.path().to_path_buf());
        Learner::new(&resume, PolicyKind::SingleLeg, 0, None, 0).unwrap();

        // Killed between the two renames: the previous checkpoint is complete and is used.
        std::fs::rename(&dir, run_dir::checkpoint_sibling(&dir, ".previous")).unwrap();
        Learner::new(&resume, PolicyKind::SingleLeg, 0, None, 0).unwrap();
        std::fs::rename(run_dir::checkpoint_sibling(&dir, ".previous"), &dir).unwrap();

        // One flipped bit in the critic: refused, naming the file.
        let critic = dir.join("critic.safetensors");
        let mut bytes = std::fs::read(&critic).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        std::fs::write(&critic, bytes).unwrap();
        let e = Learner::new(&resume, PolicyKind::SingleLeg, 0, None, 0)
            .err()
            .expect("a corrupt checkpoint is refused")
            .to_string();
        assert!(
            e.contains("critic.safetensors") && e.contains("manifest"),
            "{e}"
        );
    }
}
