//! The configuration of a whole run, read from one TOML file (`configs/*.toml`) by the launcher
//! and handed, resolved, to every process. Unknown keys and bad values are refused with the
//! field named, before any process starts.

use crate::config::{ConfigError, InitialPose, SimConfig, ensure};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The task the coordinator rewards.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TaskKind {
    /// Bring the torso from the ground to the goal height and hold it there (the paper's task).
    #[default]
    StandUp,
    /// Walk along +X (the initial heading): forward speed, less sideways drift and power,
    /// plus terms for torso height and uprightness; a fall ends the episode (see
    /// [`TaskConfig`]).
    Walk,
}

/// Task settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskConfig {
    pub kind: TaskKind,
    /// Goal torso height, m (the `standing` pose stands at 0.112 m).
    pub goal_height: f32,
    /// Walk: forward speed, m/s, that earns a reward of 1 per step.
    pub reference_speed: f32,
    /// Walk: weight of the torso-height term (height over the goal, at most 1).
    pub height_weight: f32,
    /// Walk: weight of the uprightness term (cosine of the torso's tilt).
    pub upright_weight: f32,
    /// Walk: penalty per `reference_speed` of sideways speed.
    pub lateral_weight: f32,
    /// Walk: penalty for the servos' mechanical power Σ|τ·ω|, as a fraction of 18 servos at
    /// stall torque and no-load speed.
    pub energy_weight: f32,
    /// Walk: the torso below this fraction of the goal height is a fall: the episode ends
    /// (terminal) with `fall_penalty` taken off that step's reward (0: never).
    pub fall_height: f32,
    pub fall_penalty: f32,
    /// End the episode early when the torso tilts more than this, degrees (0: never).
    pub max_tilt_deg: f32,
    /// Walk: the speed term is a band: 1 for a forward speed in [v, 2v] (v =
    /// `reference_speed`), falling linearly outside it (0 at standstill and at 3v, negative
    /// backwards). false: forward speed / v.
    pub speed_band: bool,
    /// Walk: penalty per rad/s of yaw rate.
    pub yaw_weight: f32,
    /// Walk: penalty per rad of yaw away from the initial heading.
    pub heading_weight: f32,
    /// Walk: penalty times roll² + pitch² (rad²).
    pub tilt_weight: f32,
    /// Walk: the reward is clipped at 0 from below (before the fall penalty), so that staying
    /// up is never worse than falling.
    pub clip_reward: bool,
    /// Walk, per leg: this much more for each step in which the leg's foot does what its gait
    /// phase says: off the ground in the first `swing_share` of its cycle (period
    /// `controller.gait_period`, offset the leg's phase), on the ground in the rest. Each leg
    /// is rewarded for its own foot; the centralized controller gets the legs' mean.
    pub gait_weight: f32,
    pub swing_share: f32,
}

impl TaskConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        positive("task.goal_height", self.goal_height)?;
        positive("task.reference_speed", self.reference_speed)?;
        for (field, v) in [
            ("task.height_weight", self.height_weight),
            ("task.upright_weight", self.upright_weight),
            ("task.lateral_weight", self.lateral_weight),
            ("task.energy_weight", self.energy_weight),
            ("task.fall_penalty", self.fall_penalty),
            ("task.yaw_weight", self.yaw_weight),
            ("task.heading_weight", self.heading_weight),
            ("task.tilt_weight", self.tilt_weight),
            ("task.gait_weight", self.gait_weight),
        ] {
            if !(v.is_finite() && (0.0..=100.0).contains(&v)) {
                return Err(ConfigError::invalid(field, "must be in 0..=100"));
            }
        }
        if !(self.fall_height.is_finite() && (0.0..1.0).contains(&self.fall_height)) {
            return Err(ConfigError::invalid(
                "task.fall_height",
                "must be in 0..1 (a fraction of the goal height; 0: no fall)",
            ));
        }
        if !(self.swing_share.is_finite() && self.swing_share > 0.0 && self.swing_share < 1.0) {
            return Err(ConfigError::invalid(
                "task.swing_share",
                "must be in (0, 1): the share of a gait cycle a foot swings",
            ));
        }
        if !(self.max_tilt_deg.is_finite() && (0.0..=180.0).contains(&self.max_tilt_deg)) {
            return Err(ConfigError::invalid(
                "task.max_tilt_deg",
                "must be in 0..=180",
            ));
        }
        Ok(())
    }
}

impl Default for TaskConfig {
    fn default() -> Self {
        TaskConfig {
            kind: TaskKind::StandUp,
            goal_height: 0.11,
            reference_speed: 0.1,
            height_weight: 0.1,
            upright_weight: 0.1,
            lateral_weight: 0.5,
            energy_weight: 0.1,
            fall_height: 0.5,
            fall_penalty: 1.0,
            max_tilt_deg: 0.0,
            speed_band: false,
            yaw_weight: 0.0,
            heading_weight: 0.0,
            tilt_weight: 0.0,
            clip_reward: false,
            gait_weight: 0.0,
            swing_share: 0.5,
        }
    }
}

pub use crate::controller_config::{ControllerConfig, ControllerKind, LearnerMode, Observe};
pub use crate::policy::PolicyKind;

/// The tables an evaluation replaces in a trained run's config: a `launch --eval-with FILE`
/// and each condition of a study. Those it leaves out stay as the run had them;
/// [`Overrides::nominal`] gives every table, the ones left out at their nominal values.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Overrides {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latency: Option<crate::latency_knobs::LatencyConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub terrain: Option<crate::scenario::TerrainConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub faults: Option<std::collections::BTreeMap<String, crate::scenario::FaultConfig>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perturbation: Option<crate::scenario::PerturbationConfig>,
    /// The real robot: a trained controller evaluated on it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hardware: Option<crate::hardware::HardwareConfig>,
}

impl Overrides {
    /// These tables, and the simulated ones left out at their nominal values: flat ground, no
    /// delay, no fault, no push (the world every condition of a study is measured in but for
    /// what it names, whatever the controller was trained under).
    pub fn nominal(self) -> Overrides {
        Overrides {
            latency: Some(self.latency.unwrap_or_default()),
            terrain: Some(self.terrain.unwrap_or_default()),
            faults: Some(self.faults.unwrap_or_default()),
            perturbation: Some(self.perturbation.unwrap_or_default()),
            hardware: self.hardware,
        }
    }

    /// Replaces `config`'s tables with those given (not checked: validate after).
    pub fn apply(&self, config: &mut RunConfig) {
        if let Some(latency) = &self.latency {
            config.latency = latency.clone();
        }
        if let Some(terrain) = &self.terrain {
            config.terrain = terrain.clone();
        }
        if let Some(faults) = &self.faults {
            config.faults = faults.clone();
        }
        if let Some(perturbation) = &self.perturbation {
            config.perturbation = perturbation.clone();
        }
        if let Some(hardware) = &self.hardware {
            config.hardware = Some(hardware.clone());
        }
    }
}

/// How the simulator advances.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SteppingMode {
    /// Each control step waits for all six legs' commands (deterministic).
    #[default]
    Lockstep,
    /// The simulator advances on a wall-clock timer with each leg's latest command.
    RealTime,
}

pub use crate::wait::WaitStrategy;

/// Stepping and transport settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SteppingConfig {
    pub mode: SteppingMode,
    pub wait: WaitStrategy,
    /// Spin budget of `spin-then-block` and `yield`, µs.
    pub spin_us: u64,
    /// A process stopped (SIGSTOP, a debugger) this long has hung the run, ms: the launcher
    /// names it and stops the others. A placed run's `network.lease_ms` is below it.
    pub timeout_ms: u64,
    /// While a lockstep step is slow, the simulator says every this many seconds who it waits
    /// for, since when, and what each process did meanwhile.
    pub slow_warning_s: f64,
    /// A wait during which no process of the run made progress (ran code) for this long is a
    /// hang, s: the run fails, naming who was waited for and the evidence.
    pub hang_timeout_s: f64,
    /// Real-time: a leg's latest command older than this many steps is counted as late.
    pub late_after_steps: u64,
}

impl Default for SteppingConfig {
    fn default() -> Self {
        SteppingConfig {
            mode: SteppingMode::Lockstep,
            wait: WaitStrategy::Block,
            spin_us: 50,
            timeout_ms: 2000,
            slow_warning_s: 5.0,
            hang_timeout_s: 60.0,
            late_after_steps: 1,
        }
    }
}

/// How episodes start.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EpisodeConfig {
    pub initial_pose: InitialPose,
    /// Uniform random offset of every joint angle at reset, rad.
    pub perturbation: f32,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        EpisodeConfig {
            initial_pose: InitialPose::Lying,
            perturbation: 0.0,
        }
    }
}

/// Which episodes the recorder writes to the run's bus log (`record`): none (no recorder
/// process runs), all, every n-th (episode numbers divisible by n), or the episodes of an
/// evaluation (`launch --eval`; a training with this setting records nothing).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum RecordMode {
    #[default]
    Off,
    All,
    Every(u64),
    Evaluation,
}

impl RecordMode {
    /// Whether a run with this setting records anything (`evaluating`: it is a `launch --eval`).
    pub fn records(self, evaluating: bool) -> bool {
        match self {
            RecordMode::Off => false,
            RecordMode::Evaluation => evaluating,
            RecordMode::All | RecordMode::Every(_) => true,
        }
    }

    /// Whether episode `episode` is written.
    pub fn records_episode(self, episode: u64, evaluating: bool) -> bool {
        match self {
            RecordMode::Every(n) => episode.is_multiple_of(n),
            m => m.records(evaluating),
        }
    }
}

impl std::fmt::Display for RecordMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RecordMode::Off => f.write_str("off"),
            RecordMode::All => f.write_str("all"),
            RecordMode::Every(n) => write!(f, "every-{n}"),
            RecordMode::Evaluation => f.write_str("evaluation"),
        }
    }
}

impl std::str::FromStr for RecordMode {
    type Err = crate::config::UnknownName;
    fn from_str(s: &str) -> Result<RecordMode, Self::Err> {
        let unknown = || crate::config::UnknownName {
            what: "record mode",
            given: s.to_string(),
            choices: "off, all, evaluation, every-N with a whole N >= 1".into(),
        };
        let every = |n: &str| match n.parse::<u64>() {
            Ok(n) if n > 0 => Ok(RecordMode::Every(n)),
            _ => Err(unknown()),
        };
        match s {
            "off" => Ok(RecordMode::Off),
            "all" => Ok(RecordMode::All),
            "evaluation" => Ok(RecordMode::Evaluation),
            _ => match s.strip_prefix("every-") {
                Some(n) => every(n),
                None => Err(unknown()),
            },
        }
    }
}

impl Serialize for RecordMode {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for RecordMode {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<RecordMode, D::Error> {
        let text = String::deserialize(d)?;
        text.parse().map_err(serde::de::Error::custom)
    }
}

/// When a training ends before its budget.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum StopAt {
    /// Only at its budget (`episodes`, `total_steps`, `wall_budget_s`).
    #[default]
    Budget,
    /// At the first episode's end after a greedy evaluation met the walking bar
    /// (`WalkMeasures::shortfalls` empty).
    WalkingBar,
}

/// `[training]`: greedy evaluations during a DDPG training, and where it may stop.
///
/// Every `evaluate_every_steps` control steps, at the next episode's end, the leaders (and the
/// centralized controller) write their actors' networks to `<run>/evals/steps-<S>/`; the
/// launcher evaluates each such snapshot greedily in an instance of its own (`launch --eval`,
/// no exploration, no learning) while the training goes on. The training itself is the same
/// with or without them: a lockstep run with the same seed takes the same steps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingConfig {
    /// Control steps between greedy evaluations (0: none).
    pub evaluate_every_steps: u64,
    /// Episodes of each greedy evaluation.
    pub evaluate_episodes: u64,
    /// `budget` or `walking-bar` (needs `evaluate_every_steps` and the walk task).
    pub stop_at: StopAt,
    /// The greedy evaluations in the nominal world (flat ground, no delay, no fault, no push:
    /// [`Overrides::nominal`]) where the walking bar is defined, not under the training's own
    /// latency, ground and pushes: for trainings under randomisation.
    pub evaluate_nominal: bool,
    /// `walking-bar`: only a snapshot of at least this many control steps of this run ends
    /// it (earlier ones that meet the bar are reported, and the training goes on): a
    /// curriculum's stage that starts from a walk at the bar trains this long under its
    /// conditions before the bar may end it.
    pub stop_after_steps: u64,
}

impl Default for TrainingConfig {
    fn default() -> Self {
        TrainingConfig {
            evaluate_every_steps: 0,
            evaluate_episodes: 1,
            stop_at: StopAt::Budget,
            evaluate_nominal: false,
            stop_after_steps: 0,
        }
    }
}

/// Everything a run needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Run name: the run directory is `runs/<name>-<time>/`.
    pub name: String,
    /// Seed of every random source of the run.
    pub seed: u64,
    /// Episodes to run.
    pub episodes: u64,
    /// Control steps per episode.
    pub episode_steps: u64,
    /// The run ends once this launch has run this many control steps (0: no budget;
    /// `episodes` still ends it; a resumed run gets the budget again). The episode under way
    /// stops there, as a time-out (not terminal).
    pub total_steps: u64,
    /// The run ends at the first step after this many seconds of wall clock since the run's
    /// first state (0: no limit), as `total_steps` does. Wall clock depends on the machine:
    /// a run with this limit is not reproducible step for step; it is for comparing learners
    /// at equal time.
    pub wall_budget_s: f64,
    /// Print a progress line every this many episodes (0: only at the end).
    pub progress_every: u64,
    /// Number of the first episode: a resumed run continues the count (set by
    /// `launch --resume`); `episodes` is the total, counting those already run.
    pub first_episode: u64,
    /// Which episodes the recorder writes to `bus.log` ([`RecordMode`]: `off`, `all`,
    /// `every-N`, `evaluation`).
    pub record: RecordMode,
    pub task: TaskConfig,
    pub controller: ControllerConfig,
    /// Greedy evaluations during the training, and stopping at the walking bar.
    pub training: TrainingConfig,
    pub stepping: SteppingConfig,
    pub episode: EpisodeConfig,
    pub sim: SimConfig,
    /// Delays, drops and rates injected per leg, the servo bus model, and where each process
    /// runs (see [`crate::latency_knobs`]).
    pub latency: crate::latency_knobs::LatencyConfig,
    /// Which host runs which process (part name → processes); empty: all on one host. See
    /// [`crate::placement`].
    pub placement: crate::placement::Placement,
    /// How the parts of a placed run reach each other.
    pub network: crate::placement::NetworkConfig,
    /// The ground: flat (the default) or a heightfield (see [`crate::scenario`]).
    pub terrain: crate::scenario::TerrainConfig,
    /// Per leg (`[faults.L1]` …): a limp, locked, weak or removed leg.
    pub faults: std::collections::BTreeMap<String, crate::scenario::FaultConfig>,
    /// Training with faults at random (`[random_faults]`): one leg in a share of the episodes.
    pub random_faults: Option<crate::scenario::RandomFaults>,
    /// Sideways pushes on the torso.
    pub perturbation: crate::scenario::PerturbationConfig,
    /// Velocity commands (`[commands]`, see [`crate::velocity`]): without the table, none
    /// (every `StepInfo::velocity` is zero).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub commands: Option<crate::velocity::CommandsConfig>,
    /// The real robot (see [`crate::hardware`]): with it, `servo-bus` drives the servos in
    /// `sim-server`'s place.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hardware: Option<crate::hardware::HardwareConfig>,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            name: "run".into(),
            seed: 1,
            episodes: 3,
            episode_steps: 150,
            total_steps: 0,
            wall_budget_s: 0.0,
            progress_every: 1,
            first_episode: 0,
            record: RecordMode::Off,
            task: TaskConfig::default(),
            controller: ControllerConfig::default(),
            training: TrainingConfig::default(),
            stepping: SteppingConfig::default(),
            episode: EpisodeConfig::default(),
            sim: SimConfig::default(),
            latency: crate::latency_knobs::LatencyConfig::default(),
            placement: crate::placement::Placement::new(),
            network: crate::placement::NetworkConfig::default(),
            terrain: crate::scenario::TerrainConfig::default(),
            faults: std::collections::BTreeMap::new(),
            random_faults: None,
            perturbation: crate::scenario::PerturbationConfig::default(),
            commands: None,
            hardware: None,
        }
    }
}

fn positive(field: &str, v: f32) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::invalid(
            field,
            format!("must be a positive number, got {v}"),
        ))
    }
}

impl RunConfig {
    /// Reads, parses and validates a run configuration file.
    pub fn load(path: &Path) -> Result<RunConfig, ConfigError> {
        let config: RunConfig = crate::config::load_toml(path)?;
        config.validate()?;
        Ok(config)
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_run()?;
        self.task.validate()?;
        self.validate_controller()?;
        self.validate_stepping()?;
        ensure(
            self.episode.perturbation.is_finite()
                && (0.0..=1.0).contains(&self.episode.perturbation),
            "episode.perturbation",
            "must be in 0..=1 rad",
        )?;
        self.sim.validate("sim.")?;
        self.latency.validate()?;
        self.terrain.validate()?;
        self.faults()?;
        if let Some(r) = &self.random_faults {
            r.validate(self.episode_steps)?;
            ensure(
                self.faults.is_empty(),
                "random_faults",
                "a run has [faults.<leg>] or [random_faults], not both",
            )?;
        }
        self.perturbation.validate()?;
        self.validate_hardware()?;
        self.validate_network()
    }

    /// `[hardware]`: its keys, and nothing of the run that only the simulator can do.
    fn validate_hardware(&self) -> Result<(), ConfigError> {
        let Some(h) = &self.hardware else {
            return Ok(());
        };
        h.validate()?;
        ensure(
            self.sim.actuation == crate::Actuation::Position,
            "sim.actuation",
            "the AX-12A takes goal positions: a run on [hardware] needs actuation = \"position\"",
        )?;
        let sim_only = [
            (
                "terrain",
                self.terrain != crate::scenario::TerrainConfig::default(),
            ),
            ("faults", !self.faults.is_empty()),
            ("random_faults", self.random_faults.is_some()),
            ("perturbation", self.perturbation != Default::default()),
            ("sim.fixed_torso", self.sim.fixed_torso),
            (
                "training.evaluate_every_steps",
                self.training.evaluate_every_steps > 0,
            ),
        ];
        for (key, given) in sim_only {
            ensure(
                !given,
                key,
                "is the simulator's: a run on [hardware] meets the real ground, legs and pushes",
            )?;
        }
        ensure(
            !self.controller.imu || h.imu_id.is_some(),
            "hardware.imu_id",
            "the controllers act on an IMU (controller.imu = true): say its id on the bus",
        )
    }

    /// Each leg's fault (`[faults.<leg>]`), validated.
    pub fn faults(
        &self,
    ) -> Result<[Option<crate::scenario::Fault>; crate::LEG_COUNT], ConfigError> {
        crate::scenario::resolve_faults(&self.faults, self.episode_steps)
    }

    /// The run's name, episodes and budgets.
    fn validate_run(&self) -> Result<(), ConfigError> {
        if let Some(c) = &self.commands {
            c.validate()?;
        }
        let name_ok = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
        ensure(
            !self.name.is_empty() && self.name.chars().all(name_ok),
            "name",
            "use letters, digits, '-' and '_'",
        )?;
        ensure(self.episodes > 0, "episodes", "must be at least 1")?;
        ensure(
            self.first_episode < self.episodes,
            "first_episode",
            format!(
                "{} of {} episodes are done already: nothing to run",
                self.first_episode, self.episodes
            ),
        )?;
        ensure(
            self.progress_every > 0,
            "progress_every",
            "must be at least 1",
        )?;
        ensure(
            self.episode_steps > 0,
            "episode_steps",
            "must be at least 1",
        )?;
        ensure(
            self.wall_budget_s.is_finite() && self.wall_budget_s >= 0.0,
            "wall_budget_s",
            "must be 0 (no limit) or a positive number of seconds",
        )?;
        self.validate_training()
    }

    fn validate_training(&self) -> Result<(), ConfigError> {
        let t = &self.training;
        ensure(
            (1..=100).contains(&t.evaluate_episodes),
            "training.evaluate_episodes",
            "must be in 1..=100",
        )?;
        if t.evaluate_every_steps > 0 {
            ensure(
                self.controller.kind == ControllerKind::Ddpg,
                "training.evaluate_every_steps",
                "evaluates a learned controller: needs controller.kind = \"ddpg\"",
            )?;
            ensure(
                self.placement.is_empty(),
                "training.evaluate_every_steps",
                "the greedy evaluations run on the launching host: not in a run with [placement]",
            )?;
        }
        ensure(
            t.stop_after_steps == 0 || t.stop_at == StopAt::WalkingBar,
            "training.stop_after_steps",
            "delays the walking bar's stop: only with training.stop_at = \"walking-bar\"",
        )?;
        if t.stop_at == StopAt::WalkingBar {
            ensure(
                t.evaluate_every_steps > 0,
                "training.stop_at",
                "\"walking-bar\" is judged by the greedy evaluations: set \
                 training.evaluate_every_steps too",
            )?;
            ensure(
                self.task.kind == TaskKind::Walk,
                "training.stop_at",
                "\"walking-bar\" needs task.kind = \"walk\"",
            )?;
        }
        Ok(())
    }

    /// Whether this run is a training that takes greedy evaluations as it goes.
    pub fn evaluates_while_training(&self) -> bool {
        self.training.evaluate_every_steps > 0 && !self.evaluating()
    }

    fn validate_controller(&self) -> Result<(), ConfigError> {
        let c = &self.controller;
        positive("controller.rise_time", c.rise_time)?;
        positive("controller.gait_period", c.gait_period)?;
        ensure(
            c.stride.is_finite() && c.lift.is_finite(),
            "controller.stride",
            "stride and lift must be finite",
        )?;
        ensure(
            c.sync_every > 0,
            "controller.sync_every",
            "must be at least 1",
        )?;
        ensure(
            !(self.task.gait_weight > 0.0 && c.kind == ControllerKind::Ddpg && !c.phase_clock),
            "task.gait_weight",
            "rewards feet for following their gait phase: it needs controller.phase_clock = true",
        )?;
        ensure(
            !c.imu || c.observe == Observe::Robot,
            "controller.imu",
            "is an IMU among the robot's senses: it needs controller.observe = \"robot\"",
        )?;
        let robot = if c.observe == Observe::Robot {
            Observe::ROBOT_LEG_FEATURES
        } else {
            0
        };
        let clock = if c.phase_clock { 2 } else { 0 } + usize::from(c.heading) + robot;
        c.ddpg.validate("controller.ddpg.", clock)?;
        ensure(
            c.action_range
                .iter()
                .all(|r| r.is_finite() && *r > 0.0 && *r <= 3.0),
            "controller.action_range",
            "each joint's range must be in (0, 3] rad",
        )?;
        ensure(
            c.action_filter.is_finite() && (0.0..1.0).contains(&c.action_filter),
            "controller.action_filter",
            "must be in [0, 1) (0: no filter)",
        )
    }

    fn validate_stepping(&self) -> Result<(), ConfigError> {
        let s = &self.stepping;
        ensure(
            s.timeout_ms > 0,
            "stepping.timeout_ms",
            "must be at least 1",
        )?;
        for (key, value) in [
            ("stepping.slow_warning_s", s.slow_warning_s),
            ("stepping.hang_timeout_s", s.hang_timeout_s),
        ] {
            ensure(
                value.is_finite() && value > 0.0 && value <= 86_400.0,
                key,
                "must be a positive number of seconds, at most 86400 (a day)",
            )?;
        }
        ensure(
            s.spin_us <= 1_000_000,
            "stepping.spin_us",
            "must be at most 1000000 (1 s)",
        )
    }

    fn validate_network(&self) -> Result<(), ConfigError> {
        crate::placement::validate(&self.placement)?;
        let n = &self.network;
        if !(n.join_timeout_s.is_finite() && n.join_timeout_s > 0.0) {
            return Err(ConfigError::invalid(
                "network.join_timeout_s",
                "must be a positive number of seconds",
            ));
        }
        if n.lease_ms == 0 || (self.is_placed() && n.lease_ms >= self.stepping.timeout_ms) {
            return Err(ConfigError::invalid(
                "network.lease_ms",
                format!(
                    "must be at least 1 and below stepping.timeout_ms ({} ms), so that a lost \
                     host is named before a missing command is",
                    self.stepping.timeout_ms
                ),
            ));
        }
        Ok(())
    }

    /// Whether the run is split across hosts (`[placement]`).
    pub fn is_placed(&self) -> bool {
        self.placement.values().any(|names| !names.is_empty())
    }

    /// How the process `name` (`sim`, `coordinator` or a leg) waits: its `[latency.*]` section's
    /// `wait`, else `stepping.wait`.
    pub fn wait_of(&self, name: &str) -> WaitStrategy {
        self.latency
            .process(name)
            .wait
            .unwrap_or(self.stepping.wait)
    }

    /// The resolved configuration as TOML (written into every run directory).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a run config always serializes")
    }

    /// Whether this run is an evaluation of a saved policy (`launch --eval`).
    pub fn evaluating(&self) -> bool {
        self.controller.evaluate.is_some()
    }

    /// Whether the recorder runs.
    pub fn records(&self) -> bool {
        self.record.records(self.evaluating())
    }

    /// Seconds of simulated time per control step.
    pub fn control_dt(&self) -> f64 {
        self.sim.dt * self.sim.substeps() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `--eval-with`'s tables replace the run's, the rest stay; a study's are all given, the
    /// ones a condition leaves out at their nominal values.
    #[test]
    fn overrides_replace_what_they_give_and_nominal_gives_the_rest_as_nominal() {
        let mut trained = RunConfig::default();
        trained.terrain.amplitude_m = 0.02;
        trained.perturbation.push_n = 5.0;
        let faults: std::collections::BTreeMap<String, crate::scenario::FaultConfig> =
            toml::from_str("[L1]\nmode = \"limp\"").unwrap();
        let limp = Overrides {
            faults: Some(faults.clone()),
            ..Overrides::default()
        };
        let mut c = trained.clone();
        limp.apply(&mut c);
        assert_eq!(c.faults, faults);
        assert_eq!(c.terrain, trained.terrain, "left as the run had it");
        let mut c = trained.clone();
        limp.nominal().apply(&mut c);
        assert_eq!(c.faults, faults);
        assert_eq!(c.terrain, crate::scenario::TerrainConfig::default());
        assert_eq!(
            c.perturbation,
            crate::scenario::PerturbationConfig::default()
        );
    }
    use crate::config::parse_toml;

    #[test]
    fn defaults_validate_and_round_trip() {
        let c = RunConfig::default();
        c.validate().unwrap();
        let back: RunConfig = parse_toml(&c.to_toml(), Path::new("x")).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn errors_name_the_field() {
        let cases = [
            ("episodes = 0", "episodes"),
            ("[task]\nkind = \"fly\"", "fly"),
            ("[controller]\nkind = \"ddpq\"", "ddpq"),
            ("[sim]\ndt = 0.5", "sim.dt"),
            ("[stepping]\nwait = \"spin\"", "spin"),
            ("[stepping]\ntimeout = 3", "timeout"),
            ("name = \"a b\"", "name"),
            ("progress_every = 0", "progress_every"),
            // What used to pass the check and fail (or simulate nonsense) later.
            ("[controller.ddpg]\nhidden = 86", "controller.ddpg.hidden"),
            (
                "[training]\nstop_after_steps = 5000",
                "training.stop_after_steps",
            ),
            (
                "[controller.ddpg]\nactor_lr = 1e30",
                "controller.ddpg.actor_lr",
            ),
            (
                "[controller.ddpg]\nupdates_per_step = 0",
                "updates_per_step",
            ),
            ("[sim]\ngravity = 1e6", "sim.gravity"),
            ("[controller.ddpg]\nalgorithm = \"sac\"", "sac"),
            (
                "[controller.ddpg]\npolicy_delay = 0",
                "controller.ddpg.policy_delay",
            ),
            (
                "[controller.ddpg]\ntarget_noise = -1",
                "controller.ddpg.target_noise",
            ),
            ("[sim.servo]\nkp = 1e30", "sim.servo.kp"),
            ("record = \"every-0\"", "every-N"),
            (
                "[controller]\naction_range = [0.4, 0.0, 0.4]",
                "controller.action_range",
            ),
            (
                "[controller]\naction_filter = 1.0",
                "controller.action_filter",
            ),
            ("[task]\nswing_share = 1.5", "task.swing_share"),
            (
                "[task]\nkind = \"walk\"\ngait_weight = 0.3\n[controller]\nkind = \"ddpg\"",
                "controller.phase_clock",
            ),
            ("[task]\nheading_weight = -1", "task.heading_weight"),
            (
                "[controller.ddpg]\ncritic_hidden = 10000",
                "controller.ddpg.critic_hidden",
            ),
            (
                "[controller.ddpg]\nadam_beta1 = 1.0",
                "controller.ddpg.adam_beta1",
            ),
            (
                "[controller.ddpg]\nalgorithm = \"crossq\"\nnorm_momentum = 0",
                "controller.ddpg.norm_momentum",
            ),
            (
                "[controller]\nphase_clock = true\nheading = true\n[controller.ddpg]\nhidden = 78",
                "1..=77",
            ),
            ("[controller]\nimu = true", "controller.imu"),
            ("[random_faults]\nshare = 0", "random_faults.share"),
            ("[random_faults]\nmodes = [\"weak\"]", "random_faults.modes"),
            (
                "[random_faults]\nfrom_step = [9, 3]",
                "random_faults.from_step",
            ),
            ("[random_faults]\n[faults.L1]\nmode = \"limp\"", "not both"),
            (
                "[controller]\nkind = \"ddpg\"\nobserve = \"robot\"\nimu = true\n[sim]\nactuation = \"position\"\n[hardware]\nport = \"/dev/null\"",
                "hardware.imu_id",
            ),
            (
                "[hardware]\nport = \"/dev/null\"\nimu_id = 7",
                "hardware.imu_id",
            ),
            ("record = \"some\"", "unknown record mode"),
            ("[faults.L1]\nmode = \"broken\"", "broken"),
            ("[faults.L9]\nmode = \"limp\"", "faults.L9"),
            ("[faults.R2]\nmode = \"weak\"", "faults.R2.torque_scale"),
            (
                "[faults.L1]\nmode = \"limp\"\nat_step = 150",
                "faults.L1.at_step",
            ),
            (
                "[terrain]\nkind = \"heightfield\"\namplitude_m = -0.01",
                "terrain.amplitude_m",
            ),
            ("[terrain]\nkind = \"hills\"", "hills"),
            ("[perturbation]\npush_n = -2", "perturbation.push_n"),
        ];
        for (text, field) in cases {
            let e = parse_toml::<RunConfig>(text, Path::new("bad.toml"))
                .and_then(|c| c.validate().map(|_| c))
                .unwrap_err()
                .to_string();
            assert!(e.contains(field), "{text:?} gave {e}");
        }
    }

    #[test]
    fn record_modes_parse_round_trip_and_choose_episodes() {
        for text in ["off", "all", "evaluation", "every-5"] {
            let c: RunConfig = parse_toml(&format!("record = \"{text}\""), Path::new("x")).unwrap();
            assert_eq!(c.record.to_string(), text);
            let back: RunConfig = parse_toml(&c.to_toml(), Path::new("x")).unwrap();
            assert_eq!(back.record, c.record);
        }
        let every = RecordMode::Every(5);
        let chosen: Vec<u64> = (0..12)
            .filter(|&e| every.records_episode(e, false))
            .collect();
        assert_eq!(chosen, [0, 5, 10]);
        assert!(!RecordMode::Evaluation.records(false));
        assert!(RecordMode::Evaluation.records_episode(3, true));
        assert!(!RecordMode::Off.records(true));
    }

    #[test]
    fn the_widest_allowed_actor_fits_the_bus() {
        let widest = crate::ddpg_config::max_hidden(0);
        let mut c = RunConfig::default();
        c.controller.ddpg.hidden = widest;
        c.validate().unwrap();
        c.controller.ddpg.hidden = widest + 1;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains(&format!("1..={widest}")), "{e}");
        assert_eq!(
            widest, 78,
            "independent: 21 inputs, 3 actions, 8192 parameters"
        );
    }
}
