//! The coordinator's step, free of I/O and of clocks: for each `BodyState{k}` the reward of
//! the transition into k, whether the episode ends at k (time, tilt, a stop request), the
//! group, phase and policy of step k+1, and, under the centralized policy, the commands of step
//! k. The process (`run.rs`) receives the states, publishes what this returns, writes the logs,
//! and after an episode's end lets the centralized controller write what is due
//! ([`Coordinator::persist`]).

use crate::central::Central;
use crate::gait::{WalkMeasures, WalkMeter};
use crate::task::{self, Task};
use crate::tracking::TrackingMeter;
use anyhow::Result;
use shared::clock::Monotonic;
use shared::controller_config::assignment;
use shared::messages::{BodyState, Stamp, StepEnd, StepInfo};
use shared::run_config::{ControllerKind, PolicyKind};
use shared::run_dir::{StepRow, Tracking, TrackingRow};
use shared::velocity::{Scheduled, Velocity};
use shared::{JOINTS_PER_LEG, LEG_COUNT, RunConfig, Step};
use std::path::{Path, PathBuf};

/// An episode that ended at this step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeEnded {
    pub episode: u64,
    pub returns: [f32; LEG_COUNT],
    pub final_height: f32,
    /// The policy switch that takes effect with the next episode.
    pub switch: Option<(PolicyKind, PolicyKind)>,
    /// No episode follows: every episode has run, or a stop was requested.
    pub run_over: bool,
    /// A walk: what the episode achieved.
    pub walk: Option<WalkMeasures>,
    /// The steps of the greedy evaluation's snapshot taken at this end (0: none).
    pub snapshot: u32,
}

/// On the robot, a fall is one that the estimated height or tilt shows this many control steps
/// in a row (60 ms at 50 Hz): a real fall lasts, an estimate's dip does not.
pub const FALL_CONFIRM_STEPS: u32 = 3;

/// What one state gives.
#[derive(Clone, Copy, Debug, Default)]
pub struct CoordinatorStepped {
    pub info: StepInfo,
    /// The step's record for the logs (none at step 0, which ends no transition).
    pub record: Option<StepRow>,
    /// A steered walk's evaluation: the step's row of `tracking.csv`.
    pub tracking: Option<TrackingRow>,
    pub ended: Option<EpisodeEnded>,
}

/// The coordinator's step on one body state (the time it was received is not needed).
impl Step for Coordinator {
    type Input<'a> = BodyState;
    type Output = CoordinatorStepped;
    type Error = std::convert::Infallible;

    fn step(
        &mut self,
        _at: Monotonic,
        state: &BodyState,
        out: &mut CoordinatorStepped,
    ) -> Result<(), Self::Error> {
        *out = self.on_state(state);
        Ok(())
    }
}

pub struct Coordinator {
    config: RunConfig,
    task: Box<dyn Task>,
    run_dir: Option<PathBuf>,
    control_dt: f32,
    group: [u8; LEG_COUNT],
    phase: [f32; LEG_COUNT],
    /// The policy in force (DDPG runs), and a switch waiting for the episode boundary.
    policy: Option<PolicyKind>,
    pending: Option<PolicyKind>,
    stop_requested: bool,
    out_of_time: bool,
    central: Option<Central>,
    episode: Option<u64>,
    /// The last episode ended, and how: a state of it that comes after its end (the robot's
    /// next period, when the end was late) is told the same end and counts for nothing.
    ended: Option<(u64, StepEnd)>,
    /// Consecutive states that looked fallen (on the robot, a fall is confirmed by a few).
    falling: u32,
    previous: BodyState,
    returns: [f32; LEG_COUNT],
    /// The measures of the episode under way, for a task measured as a walk.
    meter: Option<WalkMeter>,
    /// A steered walk's evaluation (`[commands]`, `launch --eval`): the commands follow the
    /// evaluation schedule, and this measures how the walk tracks them.
    tracking: Option<TrackingMeter>,
    /// The last finished episode's tracking, for the run to take.
    tracked: Option<Tracking>,
    /// Episodes done, counting those of a resumed run.
    pub episodes_done: u64,
    /// Control steps of this launch.
    pub steps: u64,
    /// `[training]`: the control steps from which the next greedy evaluation's snapshot is
    /// due (at an episode's end), or None.
    next_snapshot: Option<u64>,
    /// A greedy evaluation met the walking bar and the run stops there (`stop_at`).
    bar_met: bool,
    /// A velocity commanded while running (`coordinator ctl command`), in place of the
    /// `[commands]` schedule from the next step on.
    velocity_override: Option<Velocity>,
    /// The velocity commanded at the state under way (said with the step info before it), and
    /// at the one before (the command of the transition into this state, for its reward).
    velocity: Velocity,
    previous_velocity: Velocity,
}

impl Coordinator {
    pub fn new(config: &RunConfig, run_dir: Option<&Path>) -> Result<Coordinator> {
        let (group, phase) = assignment(&config.controller);
        let learned = config.controller.kind == ControllerKind::Ddpg;
        let policy = learned.then_some(config.controller.policy);
        let central = match policy {
            Some(p) => Central::for_policy(config, p, run_dir, config.first_episode)?,
            None => None,
        };
        Ok(Coordinator {
            config: config.clone(),
            task: task::for_run(config),
            run_dir: run_dir.map(Path::to_path_buf),
            control_dt: config.control_dt() as f32,
            group,
            phase,
            policy,
            pending: None,
            stop_requested: false,
            out_of_time: false,
            central,
            episode: None,
            ended: None,
            falling: 0,
            previous: BodyState::default(),
            returns: [0.0; LEG_COUNT],
            meter: None,
            tracking: None,
            tracked: None,
            episodes_done: config.first_episode,
            steps: 0,
            next_snapshot: config
                .evaluates_while_training()
                .then_some(config.training.evaluate_every_steps),
            bar_met: false,
            velocity_override: None,
            velocity: [0.0; 3],
            previous_velocity: [0.0; 3],
        })
    }

    /// Commands `velocity` from the next step on, in place of the `[commands]` schedule.
    pub fn command_velocity(&mut self, velocity: Velocity) {
        self.velocity_override = Some(velocity);
    }

    /// The velocity commanded at the step that follows `state` (the next episode's first
    /// when `end` ends this one): the override, else the `[commands]` schedule, else zero.
    fn next_velocity(&self, state: &BodyState, end: StepEnd) -> Velocity {
        if let Some(v) = self.velocity_override {
            return v;
        }
        let Some(commands) = &self.config.commands else {
            return [0.0; 3];
        };
        let (episode, step) = match end.ends_episode() {
            true => (state.episode + 1, 0),
            false => (state.episode, state.stamp.step + 1),
        };
        let dt = f64::from(self.control_dt);
        match self.follows_schedule() {
            true => Scheduled::at(step, dt).velocity(),
            false => commands.at(self.config.seed, episode, step, dt),
        }
    }

    /// Whether the commands are the evaluation schedule's: an evaluation of a steered walk.
    fn follows_schedule(&self) -> bool {
        self.config.commands.is_some() && self.config.evaluating()
    }

    /// The tracking of the last finished episode of a steered walk's evaluation, once.
    pub fn take_tracking(&mut self) -> Option<Tracking> {
        self.tracked.take()
    }

    pub fn policy(&self) -> Option<PolicyKind> {
        self.policy
    }

    pub fn pending(&self) -> Option<PolicyKind> {
        self.pending
    }

    /// Asks for a switch at the next episode boundary; refused (false) in a scripted run.
    pub fn request_switch(&mut self, policy: PolicyKind) -> bool {
        if self.policy.is_none() {
            return false;
        }
        self.pending = Some(policy);
        true
    }

    /// Ends the current episode at the next step and the run with it.
    pub fn request_stop(&mut self) {
        self.stop_requested = true;
    }

    pub fn stop_requested(&self) -> bool {
        self.stop_requested
    }

    /// The `wall_budget_s` is spent: the run ends at the next step, as at `total_steps`.
    pub fn out_of_time(&mut self) {
        self.out_of_time = true;
    }

    /// A greedy evaluation met the walking bar (`training.stop_at = "walking-bar"`): the run
    /// ends with the episode under way.
    pub fn bar_met(&mut self) {
        self.bar_met = true;
    }

    /// At an episode's end (`end`): the steps of a greedy evaluation's snapshot if one is due
    /// (and when the next one is), else 0. None at the run's last episode: the launcher
    /// evaluates the checkpoint it saves.
    fn snapshot_at(&mut self, end: StepEnd) -> u32 {
        let every = self.config.training.evaluate_every_steps;
        match self.next_snapshot {
            Some(due) if end.ends_episode() && !self.last_episode() && self.steps >= due => {
                self.next_snapshot = Some((self.steps / every + 1) * every);
                u32::try_from(self.steps).unwrap_or(u32::MAX)
            }
            _ => 0,
        }
    }

    /// Whether the episode ending now is the run's last.
    fn last_episode(&self) -> bool {
        self.episodes_done + 1 >= self.config.episodes
            || self.stop_requested
            || self.budget_spent()
            || self.bar_met
    }

    /// Whether this launch has run its `total_steps` or `wall_budget_s` budget.
    fn budget_spent(&self) -> bool {
        self.out_of_time || (self.config.total_steps > 0 && self.steps >= self.config.total_steps)
    }

    /// Whether the task measures an episode as a walk (`walk.csv`).
    pub fn measures_walks(&self) -> bool {
        self.task.meter().is_some()
    }

    pub fn returns(&self) -> [f32; LEG_COUNT] {
        self.returns
    }

    /// The step of one state.
    /// `state` is the first of its episode.
    fn begin_episode(&mut self, state: &BodyState) {
        self.episode = Some(state.episode);
        self.falling = 0;
        self.returns = [0.0; LEG_COUNT];
        self.previous = *state;
        self.meter = self.task.meter();
        self.tracking = (self.follows_schedule() && self.meter.is_some()).then(|| {
            TrackingMeter::new(
                f64::from(self.control_dt),
                f64::from(self.config.controller.gait_period),
                self.config.task.goal_height,
            )
        });
    }

    /// Every leg's reward for the transition into `state` (none into an episode's first), added
    /// to the returns, and the step's log row.
    fn rewarded(&mut self, state: &BodyState) -> ([f32; LEG_COUNT], Option<StepRow>) {
        if state.stamp.step == 0 {
            return ([0.0; LEG_COUNT], None);
        }
        let commanded = &self.previous_velocity;
        let reward = self
            .task
            .reward(&self.previous, state, &self.phase, commanded);
        for (r, x) in self.returns.iter_mut().zip(reward) {
            *r += x;
        }
        self.steps += 1;
        (reward, Some(StepRow::new(state.stamp.step, reward, state)))
    }

    fn on_state(&mut self, state: &BodyState) -> CoordinatorStepped {
        if let Some((episode, end)) = self.ended
            && episode == state.episode
        {
            return self.after_end(state, end);
        }
        if self.episode != Some(state.episode) {
            self.begin_episode(state);
        }
        if let Some(meter) = &mut self.meter {
            meter.observe(state, self.config.task.goal_height, self.control_dt);
        }
        let tracking = self.tracking.as_mut().map(|t| t.observe(state));
        let step = state.stamp.step;
        let (reward, record) = self.rewarded(state);
        let end = self.end_of(state);
        let next_policy = match self.pending {
            Some(p) if end.ends_episode() && !self.stop_requested => p,
            _ => self.policy.unwrap_or_default(),
        };
        let command = self.central_commands(state, &reward, end);
        let policy = self.policy.unwrap_or_default();
        let snapshot = self.snapshot_at(end);
        let run_over = end.ends_episode() && self.last_episode();
        let velocity = self.next_velocity(state, end);
        let info = StepInfo {
            stamp: Stamp::unsent(step),
            episode: state.episode,
            reward,
            end: end.code(),
            group: self.group,
            phase: self.phase,
            policy: policy.code(),
            next_policy: next_policy.code(),
            run_over: u8::from(run_over),
            command,
            snapshot,
            velocity,
        };
        self.previous_velocity = self.velocity;
        self.velocity = velocity;
        self.previous = *state;
        let ended = if end.ends_episode() {
            self.ended = Some((state.episode, end));
            Some(self.end_episode(state, policy, next_policy, end.is_terminal(), snapshot))
        } else {
            None
        };
        CoordinatorStepped {
            info,
            record,
            tracking,
            ended,
        }
    }

    /// The centralized controller's commands for every leg (zero when the legs decide).
    fn central_commands(
        &mut self,
        state: &BodyState,
        reward: &[f32; LEG_COUNT],
        end: StepEnd,
    ) -> [[f32; JOINTS_PER_LEG]; LEG_COUNT] {
        let mut command = [[0.0f32; JOINTS_PER_LEG]; LEG_COUNT];
        if let Some(c) = &mut self.central {
            // Its reward is the legs' mean (all equal without a gait term).
            let mean = if self.config.task.gait_weight == 0.0 {
                reward[0]
            } else {
                reward.iter().sum::<f32>() / LEG_COUNT as f32
            };
            c.step(state, &self.velocity, mean, end, &mut command);
        }
        command
    }

    /// Whether the torso has fallen (the task's termination). On the robot its height and
    /// tilt are estimates from the servos (`BodyState::estimated`), whose error can dip below
    /// the bar for a step while the robot walks on: there a fall is one that lasts
    /// [`FALL_CONFIRM_STEPS`] steps. The simulator's exact state ends the episode at once.
    fn fallen(&mut self, state: &BodyState) -> bool {
        if !self.task.terminated(state) {
            self.falling = 0;
            return false;
        }
        self.falling += 1;
        let estimated = state.estimated & shared::messages::estimated::TORSO_HEIGHT_TILT != 0;
        !estimated || self.falling >= FALL_CONFIRM_STEPS
    }

    /// A state of an episode already ended: its end again, no reward, no record.
    fn after_end(&self, state: &BodyState, end: StepEnd) -> CoordinatorStepped {
        let policy = self.policy.unwrap_or_default();
        CoordinatorStepped {
            info: StepInfo {
                stamp: Stamp::unsent(state.stamp.step),
                episode: state.episode,
                reward: [0.0; LEG_COUNT],
                end: end.code(),
                group: self.group,
                phase: self.phase,
                policy: policy.code(),
                next_policy: policy.code(),
                // Said with the end itself; a late state changes nothing.
                run_over: 0,
                command: [[0.0; JOINTS_PER_LEG]; LEG_COUNT],
                snapshot: 0,
                velocity: [0.0; 3],
            },
            record: None,
            tracking: None,
            ended: None,
        }
    }

    fn end_of(&mut self, state: &BodyState) -> StepEnd {
        if self.fallen(state) {
            StepEnd::Terminal
        } else if state.stamp.step >= self.config.episode_steps {
            StepEnd::TimeUp
        } else if self.stop_requested || self.budget_spent() {
            StepEnd::Stopped
        } else {
            StepEnd::Running
        }
    }

    fn end_episode(
        &mut self,
        state: &BodyState,
        policy: PolicyKind,
        next: PolicyKind,
        terminal: bool,
        snapshot: u32,
    ) -> EpisodeEnded {
        let episode = state.episode;
        self.pending = None;
        let switch = (self.policy.is_some() && next != policy).then_some((policy, next));
        if switch.is_some() {
            self.policy = Some(next);
            self.group = next.groups();
        }
        let run_over = self.last_episode();
        self.episodes_done += 1;
        self.tracked = self.tracking.take().map(|t| t.finish(episode, terminal));
        EpisodeEnded {
            episode,
            returns: self.returns,
            final_height: state.torso_position[2],
            switch,
            run_over,
            walk: self.meter.as_ref().map(|m| m.finish(episode, terminal)),
            snapshot,
        }
    }

    /// After the step that ended an episode, before the controller learns again (the loop's
    /// I/O, between steps): the centralized controller writes the greedy evaluation's
    /// snapshot that is due and its checkpoint when one is due, and a switch's new centralized
    /// controller is made.
    pub fn persist(&mut self, ended: &EpisodeEnded) -> Result<()> {
        if let Some(c) = &mut self.central {
            if let Some(run) = &self.run_dir
                && ended.snapshot > 0
            {
                let snapshot = shared::run_dir::snapshot_dir(run, u64::from(ended.snapshot));
                c.snapshot(&snapshot.join("checkpoints"))?;
            }
            c.end_episode(ended.episode)?;
        }
        if let Some((_, next)) = ended.switch {
            let mut fresh = self.config.clone();
            fresh.controller.resume = None;
            fresh.controller.evaluate = None;
            let run_dir = self.run_dir.as_deref();
            self.central = Central::for_policy(&fresh, next, run_dir, ended.episode + 1)?;
        }
        Ok(())
    }

    /// After the step's info is out: the centralized controller learns.
    pub fn learn(&mut self) {
        if let Some(c) = &mut self.central {
            c.learn();
        }
    }

    /// The run is over: the centralized controller's checkpoint.
    pub fn finish(&mut self) -> Result<()> {
        match &mut self.central {
            Some(c) => c.save(),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::run_config::TaskKind;

    fn state(episode: u64, step: u64, height: f32) -> BodyState {
        BodyState {
            stamp: Stamp::unsent(step),
            episode,
            torso_position: [0.0, 0.0, height],
            torso_quaternion: [0.0, 0.0, 0.0, 1.0],
            ..BodyState::default()
        }
    }

    fn config(episodes: u64, steps: u64) -> RunConfig {
        RunConfig {
            episodes,
            episode_steps: steps,
            ..RunConfig::default()
        }
    }

    /// The step info carries the velocity of the next step: the `[commands]` schedule's (the
    /// next episode's first at an episode's end), a commanded one once `ctl command` gave it,
    /// zero without either.
    #[test]
    fn the_step_info_carries_the_next_steps_commanded_velocity() {
        let mut plain = Coordinator::new(&config(2, 10), None).unwrap();
        assert_eq!(plain.on_state(&state(0, 0, 0.1)).info.velocity, [0.0; 3]);
        let commands = shared::velocity::CommandsConfig {
            resample_s: 0.1, // five steps of 20 ms
            zero_share: 0.0,
            ..shared::velocity::CommandsConfig::default()
        };
        let run = RunConfig {
            commands: Some(commands.clone()),
            ..config(2, 10)
        };
        let dt = run.control_dt();
        let mut c = Coordinator::new(&run, None).unwrap();
        for step in 0..4 {
            let info = c.on_state(&state(0, step, 0.1)).info;
            assert_eq!(
                info.velocity,
                commands.at(run.seed, 0, step + 1, dt),
                "step {step}"
            );
        }
        assert_ne!(
            commands.at(run.seed, 0, 4, dt),
            commands.at(run.seed, 0, 5, dt)
        );
        let last = c.on_state(&state(0, 10, 0.1)).info;
        assert!(StepEnd::try_from(last.end).unwrap().ends_episode());
        assert_eq!(
            last.velocity,
            commands.at(run.seed, 1, 0, dt),
            "the next episode's"
        );
        c.command_velocity([0.3, 0.0, 0.5]);
        assert_eq!(c.on_state(&state(1, 0, 0.1)).info.velocity, [0.3, 0.0, 0.5]);
    }

    /// The centralized controller's greedy-evaluation snapshot is due at an episode's end:
    /// the step says so, and the loop's `persist` writes it.
    #[test]
    fn a_centralized_snapshot_is_written_after_the_step_not_in_it() {
        let run = tempfile::tempdir().unwrap();
        let mut config = config(3, 2);
        config.controller.kind = ControllerKind::Ddpg;
        config.controller.policy = PolicyKind::Centralized;
        config.controller.ddpg.warmup_steps = 0;
        config.training.evaluate_every_steps = 2;
        let mut c = Coordinator::new(&config, Some(run.path())).unwrap();
        for step in 0..2 {
            assert!(c.on_state(&state(0, step, 0.11)).ended.is_none());
        }
        let end = c.on_state(&state(0, 2, 0.11)).ended.expect("time is up");
        assert_eq!(end.snapshot, 2);
        let group = shared::run_dir::snapshot_dir(run.path(), 2).join("checkpoints/group-0");
        assert!(!group.exists(), "the step writes nothing");
        c.persist(&end).unwrap();
        assert!(group.join("complete").is_file());
    }

    #[test]
    fn rewards_the_transition_into_each_step_and_ends_the_episode_on_time() {
        let mut c = Coordinator::new(&config(2, 3), None).unwrap();
        let first = c.on_state(&state(0, 0, 0.02));
        assert_eq!(first.info.reward, [0.0; LEG_COUNT]);
        assert!(first.record.is_none() && first.ended.is_none());
        let at_goal = c.on_state(&state(0, 1, 0.11));
        assert_eq!(at_goal.info.reward, [0.5; LEG_COUNT]);
        assert_eq!(
            StepEnd::try_from(at_goal.info.end).unwrap(),
            StepEnd::Running
        );
        c.on_state(&state(0, 2, 0.11));
        let last = c.on_state(&state(0, 3, 0.0));
        assert_eq!(StepEnd::try_from(last.info.end).unwrap(), StepEnd::TimeUp);
        let ended = last.ended.expect("the episode ends at its last step");
        assert_eq!(ended.returns, [0.0; LEG_COUNT]); // 0.5 + 0.5 - 1
        assert!(!ended.run_over);
        assert_eq!(last.info.run_over, 0, "an episode follows");
        assert_eq!(c.steps, 3);
        // The next episode starts afresh; its end is the end of the run.
        c.on_state(&state(1, 0, 0.0));
        c.on_state(&state(1, 1, 0.0));
        c.on_state(&state(1, 2, 0.0));
        let last = c.on_state(&state(1, 3, 0.11));
        let end = last.ended.unwrap();
        assert_eq!(end.returns, [-1.5; LEG_COUNT]);
        assert!(end.run_over);
        assert_eq!(
            last.info.run_over, 1,
            "the simulator is told: no state follows"
        );
    }

    /// `[training]`: a snapshot at the first episode's end from every `evaluate_every_steps`
    /// on (none at the run's last, which the launcher evaluates as saved), and a met bar ends
    /// the run with the episode under way.
    #[test]
    fn greedy_snapshots_come_at_episode_ends_on_schedule_and_the_bar_ends_the_run() {
        let mut cfg = config(100, 4);
        cfg.controller.kind = ControllerKind::Ddpg;
        cfg.training.evaluate_every_steps = 6;
        let mut c = Coordinator::new(&cfg, None).unwrap();
        let mut snapshots = Vec::new();
        let episode = |c: &mut Coordinator, e: u64| {
            let mut last = None;
            for step in 0..=4 {
                last = Some(c.on_state(&state(e, step, 0.11)));
            }
            let last = last.unwrap();
            assert_eq!(last.ended.unwrap().snapshot, last.info.snapshot);
            last
        };
        for e in 0..5 {
            let s = episode(&mut c, e).info.snapshot;
            if s > 0 {
                snapshots.push(s);
            }
        }
        // Episodes end at 4, 8, 12, 16, 20 steps: due from 6, then from 12, 18.
        assert_eq!(snapshots, [8, 12, 20]);
        c.bar_met();
        let last = episode(&mut c, 5);
        let ended = last.ended.unwrap();
        assert!(ended.run_over, "the bar ends the run at the episode's end");
        assert_eq!(last.info.snapshot, 0, "none at the run's last episode");
        // Without [training], never a snapshot.
        let mut c = Coordinator::new(&config(3, 4), None).unwrap();
        for e in 0..3 {
            assert_eq!(episode(&mut c, e).info.snapshot, 0);
        }
    }

    /// On the robot (an estimated height), a dip below the fall height ends nothing until it
    /// lasts; in the simulator the first fallen state ends the episode.
    #[test]
    fn an_estimated_fall_must_last_to_end_the_episode() {
        let mut cfg = config(2, 100);
        cfg.task.kind = TaskKind::Walk;
        cfg.task.fall_height = 0.7;
        let mut c = Coordinator::new(&cfg, None).unwrap();
        let robot = |step, height| BodyState {
            estimated: shared::messages::estimated::ROBOT,
            ..state(0, step, height)
        };
        c.on_state(&robot(0, 0.11));
        let end = |s: &CoordinatorStepped| StepEnd::try_from(s.info.end).unwrap();
        assert_eq!(end(&c.on_state(&robot(1, 0.05))), StepEnd::Running);
        assert_eq!(end(&c.on_state(&robot(2, 0.11))), StepEnd::Running, "a dip");
        for step in 3..3 + FALL_CONFIRM_STEPS as u64 - 1 {
            assert_eq!(end(&c.on_state(&robot(step, 0.05))), StepEnd::Running);
        }
        let fell = c.on_state(&robot(2 + FALL_CONFIRM_STEPS as u64, 0.05));
        assert_eq!(end(&fell), StepEnd::Terminal, "a fall that lasts");
        // The simulator's exact state: at once.
        c.on_state(&state(1, 0, 0.11));
        assert_eq!(end(&c.on_state(&state(1, 1, 0.05))), StepEnd::Terminal);
    }

    /// The robot's next period can bring a state of an episode whose end was on its way: it
    /// is told the end again and ends nothing (no second end of the same episode, which would
    /// count it twice and end a two-episode run after one).
    #[test]
    fn a_state_after_its_episode_ended_ends_nothing_more() {
        let mut c = Coordinator::new(&config(2, 2), None).unwrap();
        for step in 0..2 {
            assert!(c.on_state(&state(0, step, 0.05)).ended.is_none());
        }
        let end = c.on_state(&state(0, 2, 0.05));
        assert!(end.ended.is_some_and(|e| !e.run_over));
        let late = c.on_state(&state(0, 3, 0.05));
        assert_eq!(StepEnd::try_from(late.info.end).unwrap(), StepEnd::TimeUp);
        assert!(late.ended.is_none() && late.record.is_none(), "{late:?}");
        assert_eq!((c.episodes_done, c.steps), (1, 2));
        // The next episode runs as usual.
        for step in 0..2 {
            assert!(c.on_state(&state(1, step, 0.05)).ended.is_none());
        }
        let last = c.on_state(&state(1, 2, 0.05));
        assert!(last.ended.is_some_and(|e| e.run_over));
        assert_eq!(c.episodes_done, 2);
    }

    #[test]
    fn a_tipped_torso_is_terminal_and_a_stop_ends_the_episode_at_once() {
        let mut cfg = config(5, 100);
        cfg.task.max_tilt_deg = 45.0;
        cfg.task.kind = TaskKind::StandUp;
        let mut c = Coordinator::new(&cfg, None).unwrap();
        c.on_state(&state(0, 0, 0.05));
        let mut tipped = state(0, 1, 0.05);
        let h = std::f32::consts::FRAC_1_SQRT_2;
        tipped.torso_quaternion = [h, 0.0, 0.0, h];
        let s = c.on_state(&tipped);
        assert_eq!(StepEnd::try_from(s.info.end).unwrap(), StepEnd::Terminal);
        assert!(!s.ended.unwrap().run_over);
        c.on_state(&state(1, 0, 0.05));
        c.request_stop();
        let s = c.on_state(&state(1, 1, 0.05));
        assert_eq!(StepEnd::try_from(s.info.end).unwrap(), StepEnd::Stopped);
        assert!(s.ended.unwrap().run_over);
    }

    #[test]
    fn a_switch_is_announced_on_the_last_step_and_taken_up_by_the_next_episode() {
        let mut cfg = config(3, 2);
        cfg.controller.kind = ControllerKind::Ddpg;
        let mut c = Coordinator::new(&cfg, None).unwrap();
        c.on_state(&state(0, 0, 0.05));
        assert!(c.request_switch(PolicyKind::Tripod));
        let mid = c.on_state(&state(0, 1, 0.05));
        assert_eq!(
            mid.info.next_policy,
            PolicyKind::SingleLeg.code(),
            "not before the end"
        );
        let last = c.on_state(&state(0, 2, 0.05));
        assert_eq!(last.info.policy, PolicyKind::SingleLeg.code());
        assert_eq!(last.info.next_policy, PolicyKind::Tripod.code());
        assert_eq!(
            last.ended.unwrap().switch,
            Some((PolicyKind::SingleLeg, PolicyKind::Tripod))
        );
        let next = c.on_state(&state(1, 0, 0.05));
        assert_eq!(next.info.policy, PolicyKind::Tripod.code());
        assert_eq!(next.info.group, PolicyKind::Tripod.groups());
        assert_eq!(c.pending(), None);
        // A scripted run refuses a switch.
        let mut scripted = Coordinator::new(&config(1, 2), None).unwrap();
        assert!(!scripted.request_switch(PolicyKind::Tripod));
    }
}
