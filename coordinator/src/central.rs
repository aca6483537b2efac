//! The `centralized` policy: one DDPG controller for all 18 joints, run by the coordinator on
//! the full body state. The legs relay its commands (`StepInfo::command`), so the processes
//! and the message path are the same as for the decentralized policies and only who decides
//! differs. Like a leg leader, it learns after it has sent the step's commands, overlapping
//! the physics step.

use anyhow::{Context, Result};
use shared::ddpg::Ddpg;
use shared::messages::BodyState;
use shared::policy_io::{CENTRAL_OBS, central_commands, central_features, dims};
use shared::run_config::PolicyKind;
use shared::{Actuation, JOINTS_PER_LEG, LEG_COUNT, NUM_JOINTS, RunConfig};
use std::path::{Path, PathBuf};

pub struct Central {
    learner: Ddpg,
    actuation: Actuation,
    stall: f32,
    goal_height: f32,
    updates_per_step: usize,
    /// The previous step's features and action, while an episode runs.
    previous: Option<([f32; CENTRAL_OBS], [f32; NUM_JOINTS])>,
    checkpoint_dir: PathBuf,
    checkpoint_every: u64,
    evaluating: bool,
}

impl Central {
    /// The controller of a run (from `episode` on): fresh, or loaded to evaluate or resume.
    pub fn new(config: &RunConfig, run_dir: &Path, episode: u64) -> Result<Central> {
        let (obs_dim, act_dim) = dims(PolicyKind::Centralized);
        let salt = episode
            .wrapping_sub(config.first_episode)
            .wrapping_mul(7919);
        let mut learner = Ddpg::new(
            config.controller.ddpg.clone(),
            obs_dim,
            act_dim,
            config.seed.wrapping_add(salt),
        );
        let group_dir = |run: &Path| run.join("checkpoints").join("group-0");
        if let Some(source) = &config.controller.resume {
            learner.resume(&group_dir(source)).with_context(|| {
                format!(
                    "resuming the centralized controller from {}",
                    source.display()
                )
            })?;
        }
        if let Some(source) = &config.controller.evaluate {
            learner
                .load(&group_dir(source))
                .context("loading the centralized controller to evaluate")?;
        }
        Ok(Central {
            learner,
            actuation: config.sim.actuation,
            stall: config.sim.servo.stall_torque,
            goal_height: config.task.goal_height,
            updates_per_step: config.controller.ddpg.updates_per_step,
            previous: None,
            checkpoint_dir: group_dir(run_dir),
            checkpoint_every: config.controller.checkpoint_every,
            evaluating: config.controller.evaluate.is_some(),
        })
    }

    /// One step: stores the transition that ended here (reward `reward`) and, unless the
    /// episode ends here, the commands of every leg for this step into `out`.
    pub fn step(
        &mut self,
        state: &BodyState,
        reward: f32,
        done: bool,
        terminal: bool,
        out: &mut [[f32; JOINTS_PER_LEG]; LEG_COUNT],
    ) {
        let mut x = [0.0f32; CENTRAL_OBS];
        central_features(state, self.goal_height, &mut x);
        if let Some((obs, action)) = &self.previous
            && !self.evaluating
        {
            self.learner.store(obs, action, reward, &x, terminal);
        }
        if done {
            self.previous = None;
            self.learner.start_episode();
            return;
        }
        let mut action = [0.0f32; NUM_JOINTS];
        self.learner.act(&x, &mut action, !self.evaluating);
        central_commands(self.actuation, self.stall, state, &action, out);
        self.previous = Some((x, action));
    }

    /// The updates of this step, once its commands are out.
    pub fn learn(&mut self) {
        if self.evaluating || !self.learner.warm() {
            return;
        }
        for _ in 0..self.updates_per_step {
            self.learner.update();
        }
    }

    /// After episode `episode`: a checkpoint when one is due.
    pub fn end_episode(&mut self, episode: u64) -> Result<()> {
        let every = self.checkpoint_every;
        if every > 0 && (episode + 1).is_multiple_of(every) {
            self.save()?;
        }
        Ok(())
    }

    pub fn save(&self) -> Result<()> {
        if self.evaluating {
            return Ok(());
        }
        self.learner.save(&self.checkpoint_dir)?;
        std::fs::write(
            self.checkpoint_dir.join("policy.txt"),
            PolicyKind::Centralized.name(),
        )?;
        Ok(())
    }
}
