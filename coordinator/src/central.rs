//! A policy the coordinator decides (`centralized`): one DDPG controller for all 18 joints, run by the coordinator on
//! the full body state, with the same [`Learner`] as a leg group's leader. The legs relay its
//! commands (`StepInfo::command`), so the processes are the same as for the decentralized
//! policies and only who decides differs. It learns after the step's info is out.

use anyhow::{Context, Result};
use learning::{Learner, TransitionRef};
use shared::messages::{BodyState, StepEnd};
use shared::policy_io::{LowPass, MAX_CENTRAL_OBS, Posing};
use shared::run_config::PolicyKind;
use shared::velocity::Velocity;
use shared::{JOINTS_PER_LEG, LEG_COUNT, NUM_JOINTS, RunConfig};
use std::path::Path;

pub struct Central {
    learner: Learner,
    posing: Posing,
    /// `controller.action_filter`, on every leg's commands.
    filter: LowPass<NUM_JOINTS>,
    /// The previous step's features and action, while an episode runs.
    previous: Option<([f32; MAX_CENTRAL_OBS], [f32; NUM_JOINTS])>,
    /// `controller.observe = "robot"`: the state as the robot measures it.
    senses: Option<robot::estimate::Senses>,
}

impl Central {
    /// The controller of `policy` if the coordinator decides it (from `episode` on): fresh,
    /// or loaded to evaluate or resume. None for a policy the legs decide.
    pub fn for_policy(
        config: &RunConfig,
        policy: PolicyKind,
        run_dir: Option<&Path>,
        episode: u64,
    ) -> Result<Option<Central>> {
        if policy.legs_decide() {
            return Ok(None);
        }
        let learner = Learner::new(config, policy, 0, run_dir, episode)
            .with_context(|| format!("the {policy} controller"))?;
        Ok(Some(Central {
            learner,
            posing: Posing::new(config, policy),
            filter: LowPass::new(config.controller.action_filter),
            previous: None,
            senses: robot::estimate::Senses::for_run(config)?,
        }))
    }

    /// One step on `state`, commanded `velocity`: stores the transition that ended here
    /// (reward `reward`) and, unless the episode ends here, the commands of every leg for this
    /// step into `out`.
    pub fn step(
        &mut self,
        state: &BodyState,
        velocity: &Velocity,
        reward: f32,
        end: StepEnd,
        out: &mut [[f32; JOINTS_PER_LEG]; LEG_COUNT],
    ) {
        let mut seen = *state;
        if let Some(senses) = &mut self.senses {
            senses.measure(&mut seen);
        }
        let state = &seen;
        let mut x = [0.0f32; MAX_CENTRAL_OBS];
        let n = self.posing.central_features(state, velocity, &mut x);
        if let Some((obs, action)) = &self.previous {
            self.learner.store(TransitionRef {
                obs: &obs[..n],
                action,
                reward,
                next_obs: &x[..n],
                terminal: end.is_terminal(),
            });
        }
        if end.ends_episode() {
            self.previous = None;
            self.learner.agent().start_episode();
            self.filter.reset();
            return;
        }
        let mut action = [0.0f32; NUM_JOINTS];
        let explore = !self.learner.evaluating();
        self.learner.agent().act(&x[..n], &mut action, explore);
        self.posing.central_commands(state, &action, out);
        let mut flat = [0.0f32; NUM_JOINTS];
        flat.copy_from_slice(out.as_flattened());
        self.filter.apply(&mut flat);
        out.as_flattened_mut().copy_from_slice(&flat);
        self.previous = Some((x, action));
    }

    /// The updates of this step, once its commands are out.
    pub fn learn(&mut self) {
        self.learner.learn();
    }

    /// After episode `episode`: a checkpoint when one is due.
    pub fn end_episode(&mut self, episode: u64) -> Result<()> {
        Ok(self.learner.end_episode(episode)?)
    }

    pub fn save(&mut self) -> Result<()> {
        Ok(self.learner.save()?)
    }

    /// A greedy evaluation's snapshot of the controller (`[training]`).
    pub fn snapshot(&self, checkpoints: &Path) -> Result<()> {
        Ok(self.learner.snapshot(checkpoints)?)
    }
}
