//! The run directory (`runs/<name>-<time>/`): every file's name and the schema of the ones
//! that other programs read back (the launcher, the experiment runner, the tests). Writers
//! and readers go through this module, so the layout is defined once.
//!
//! | file | written by | schema |
//! |---|---|---|
//! | `config.toml`, `revision.txt` | launch | [`RunConfig`](crate::RunConfig), the git revision |
//! | `processes.json` | launch | process name → pid |
//! | `episodes.csv` | coordinator, a row per episode | [`EpisodeRow`] |
//! | `switches.csv` | coordinator, a row per policy switch | [`Switch`] |
//! | `steps.csv`, `rewards.csv` | coordinator | CSV with a header |
//! | `walk.csv` | coordinator, a row per episode of a walk | [`WalkMeasures`] |
//! | `progress.json` | coordinator, after every episode | [`Progress`] |
//! | `summary.json` | coordinator, at the end | [`Summary`] |
//! | `latency.json` | each process, merging every `latency-<process>.json` present (the launcher removes those at the end) | [`RunLatencyReport`](crate::latency::RunLatencyReport) |
//! | `checkpoints/group-<g>/` | each learner | networks, optimizers, replay, `policy.txt` |
//! | `learning-<g>.csv` | each learner | [`LearningRow`] |
//! | `policy-<leg>.json` | each leg | [`PolicyHash`] |
//! | `bus.log`, `recording.json` | the recorder (`record`) | [`crate::bus_log`], its counts |

use crate::messages::BodyState;
use crate::policy::PolicyKind;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const CONFIG: &str = "config.toml";
pub const REVISION: &str = "revision.txt";
pub const PROCESSES: &str = "processes.json";
pub const EPISODES: &str = "episodes.csv";
pub const STEPS: &str = "steps.csv";
pub const REWARDS: &str = "rewards.csv";
pub const SWITCHES: &str = "switches.csv";
pub const PROGRESS: &str = "progress.json";
pub const SUMMARY: &str = "summary.json";
/// The walk's measures per episode (walk task).
pub const WALK: &str = "walk.csv";
/// A steered walk's evaluation: the command and the measured velocity per step.
pub const TRACKING: &str = "tracking.csv";
pub const LATENCY: &str = "latency.json";
/// The recorder's log of the bus (`record`), and its summary.
pub const BUS_LOG: &str = "bus.log";
pub const RECORDING: &str = "recording.json";
/// Which part of a run split across hosts this host ran (`[placement]`).
pub const PART: &str = "part.json";
/// The policy a checkpoint holds, in its folder.
pub const POLICY_FILE: &str = "policy.txt";
/// `<run>/evals/`: the snapshots of a training's greedy evaluations (`[training]`).
pub const EVALS: &str = "evals";
/// In a snapshot: when it was taken ([`Snapshot`]), written once every network is in.
pub const SNAPSHOT: &str = "snapshot.json";
/// `<run>/greedy.csv`: a row per greedy evaluation of the training ([`Greedy`]), and
/// `greedy.json`, the last one.
pub const GREEDY_CSV: &str = "greedy.csv";
pub const GREEDY: &str = "greedy.json";
/// `<run>/bar.json`: the first greedy evaluation that met the walking bar ([`Greedy`]); with
/// `training.stop_at = "walking-bar"` the coordinator ends the run when it appears.
pub const BAR: &str = "bar.json";

/// How a run ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    /// Every episode ran.
    Finished,
    /// The control client asked it to stop.
    Stopped,
    /// SIGINT or SIGTERM.
    Interrupted,
}

impl Outcome {
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Finished => "finished",
            Outcome::Stopped => "stopped",
            Outcome::Interrupted => "interrupted",
        }
    }
}

impl std::fmt::Display for Outcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A policy switch: from episode `episode` (0-based) on, `to` instead of `from`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Switch {
    pub episode: u64,
    pub from: PolicyKind,
    pub to: PolicyKind,
}

/// `summary.json`: what the coordinator says of a run when it ends.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub outcome: Outcome,
    /// Episodes done, counting those of the launches it resumed.
    pub episodes: u64,
    /// Control steps of the whole run (every launch of it).
    pub steps: u64,
    /// Wall-clock seconds of the whole run.
    pub wall_seconds: f64,
    /// Control steps per second of this launch.
    pub steps_per_second: f64,
    /// The first episode of this launch (0 unless resumed).
    pub first_episode: u64,
    /// Mean over every episode of the run of the mean return of the legs.
    pub mean_return: f64,
    pub last_final_torso_height: f32,
    /// The policy in force at the end (a DDPG run), or `None` (scripted).
    pub policy: Option<String>,
    pub switches: Vec<Switch>,
    /// A walk: the measures of this launch's episodes together.
    #[serde(default)]
    pub walk: Option<WalkMeasures>,
    /// A training with greedy evaluations (`[training]`): the control steps of the first
    /// snapshot whose greedy walk met the walking bar, and the run's wall clock when its
    /// evaluation had said so (None: none did).
    #[serde(default)]
    pub steps_to_bar: Option<u64>,
    #[serde(default)]
    pub time_to_bar_s: Option<f64>,
    /// The last greedy evaluation of the training.
    #[serde(default)]
    pub greedy: Option<Greedy>,
    /// A steered walk's evaluation (`[commands]`, `launch --eval`): how the walk tracked the
    /// evaluation schedule (`shared::velocity::SCHEDULE`).
    #[serde(default)]
    pub tracking: Option<Tracking>,
}

/// How a steered walk tracked the evaluation schedule: per segment and as means over the
/// segments it reached. The measured velocity is the torso's over the last gait period (a
/// whole cycle, so that the sway within it does not count as error), in its heading frame.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Tracking {
    /// Mean over the segments of their mean ‖(c_x, c_y) − (v_x, v_y)‖, m/s.
    pub error_vel_xy: f64,
    /// Mean over the segments of their mean |c_ω − ω|, rad/s.
    pub error_vel_yaw: f64,
    /// How far the torso moved in the measured 4 s of the `stand` segment, m.
    pub still_m: f64,
    /// The walk fell before the schedule's end (the segments after it have 0 steps).
    pub fell: bool,
    /// Segments reached, of all.
    pub segments_reached: usize,
    pub segments: Vec<SegmentTracking>,
    /// The walk of the `forward-0.3` segment, for the walking bar.
    pub walk: Option<WalkMeasures>,
}

/// One segment of the evaluation schedule: the command and what the torso did.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SegmentTracking {
    pub name: String,
    /// The command (m/s, m/s, rad/s).
    pub command_vx: f32,
    pub command_vy: f32,
    pub command_wz: f32,
    /// Control steps measured (0: not reached).
    pub steps: u64,
    /// The measured velocity's means.
    pub vx: f64,
    pub vy: f64,
    pub wz: f64,
    pub error_vel_xy: f64,
    pub error_vel_yaw: f64,
    /// The torso's horizontal displacement over the measured part, m.
    pub displacement_m: f64,
}

/// Where a steered walk's evaluation falls short of the steering bar (empty: met): mean
/// `error_vel_xy` ≤ 0.05 m/s, mean `error_vel_yaw` ≤ 0.15 rad/s, ≤ 2 cm in the 4 s of
/// standing still, no fall over the whole schedule, and the walking bar at 0.3 m/s.
impl Tracking {
    pub fn shortfalls(&self) -> Vec<String> {
        let mut miss = Vec::new();
        if self.error_vel_xy > 0.05 {
            miss.push(format!("error_vel_xy {:.3} m/s > 0.05", self.error_vel_xy));
        }
        if self.error_vel_yaw > 0.15 {
            miss.push(format!(
                "error_vel_yaw {:.3} rad/s > 0.15",
                self.error_vel_yaw
            ));
        }
        if self.still_m > 0.02 {
            miss.push(format!(
                "moved {:.1} cm standing still > 2",
                100.0 * self.still_m
            ));
        }
        if self.fell {
            miss.push(format!(
                "fell ({} of {} segments reached)",
                self.segments_reached,
                self.segments.len()
            ));
        } else if self.segments_reached < self.segments.len() {
            miss.push(format!(
                "{} of {} segments reached",
                self.segments_reached,
                self.segments.len()
            ));
        }
        match &self.walk {
            Some(w) => miss.extend(
                w.shortfalls()
                    .into_iter()
                    .map(|m| format!("at 0.3 m/s: {m}")),
            ),
            None => miss.push("no walk at 0.3 m/s".into()),
        }
        miss
    }
}

/// A row of `tracking.csv` (a steered walk's evaluation): the command and the measured
/// velocity at every control step, for the plot of commanded against measured.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrackingRow {
    pub episode: u64,
    pub step: u64,
    pub t_s: f64,
    /// The segment's index in the schedule (−1: the walk-in or after the end).
    pub segment: i32,
    pub measured: bool,
    pub command_vx: f32,
    pub command_vy: f32,
    pub command_wz: f32,
    /// The velocity over the last gait period (0 before one has passed).
    pub vx: f32,
    pub vy: f32,
    pub wz: f32,
    pub x_m: f32,
    pub y_m: f32,
    pub yaw_rad: f32,
}

/// A snapshot of a training's actors for a greedy evaluation (`<run>/evals/steps-<S>/`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    /// The run's control steps and wall-clock seconds when it was taken (at an episode's end).
    pub steps: u64,
    pub wall_s: f64,
    pub episode: u64,
}

/// One greedy evaluation of a training's snapshot.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Greedy {
    /// The snapshot's control steps and wall clock.
    pub steps: u64,
    pub snapshot_wall_s: f64,
    /// The training's wall clock when the evaluation had finished.
    pub evaluated_wall_s: f64,
    pub speed_m_s: f64,
    pub meets_bar: bool,
    /// Where it missed the bar ("; "-joined `WalkMeasures::shortfalls`, empty when met).
    pub shortfalls: String,
    /// The evaluation's run directory.
    pub run: String,
}

/// Where the snapshot of the training's step `steps` goes.
pub fn snapshot_dir(run: &Path, steps: u64) -> PathBuf {
    run.join(EVALS).join(format!("steps-{steps}"))
}

/// A walking torso counts as up at or above this fraction of the goal height.
pub const HEIGHT_OK: f32 = 0.8;

/// What an episode of walking achieved (`walk.csv`, a row per episode; `summary.json`'s
/// `walk` combines the episodes of the launch). Measured by the coordinator (`gait.rs`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct WalkMeasures {
    pub episode: u64,
    /// Control steps measured (transitions).
    pub steps: u64,
    pub seconds: f64,
    /// Along the initial heading, m, and its mean speed, m/s.
    pub distance_m: f64,
    pub speed_m_s: f64,
    /// Across the initial heading at the end, m, and |lateral| / |distance|.
    pub lateral_m: f64,
    pub lateral_drift_fraction: f64,
    /// Steps with the torso at or above `HEIGHT_OK` of the goal height, of all steps.
    pub height_ok_fraction: f64,
    pub max_roll_deg: f64,
    pub max_pitch_deg: f64,
    /// The episode ended in a fall (terminal).
    pub fell: bool,
    /// Each leg's share of steps with its foot off the ground, and the extremes.
    #[serde(rename = "swing_fraction_L1")]
    pub swing_l1: f64,
    #[serde(rename = "swing_fraction_L2")]
    pub swing_l2: f64,
    #[serde(rename = "swing_fraction_L3")]
    pub swing_l3: f64,
    #[serde(rename = "swing_fraction_R1")]
    pub swing_r1: f64,
    #[serde(rename = "swing_fraction_R2")]
    pub swing_r2: f64,
    #[serde(rename = "swing_fraction_R3")]
    pub swing_r3: f64,
    pub swing_fraction_min: f64,
    pub swing_fraction_max: f64,
    /// Σ|τ·ω|·dt over the 18 joints, J, and energy / (m g distance).
    pub energy_j: f64,
    pub cost_of_transport: f64,
    /// Wall-clock seconds from the launch's start to the episode's end (the one column that
    /// differs between two runs of the same seed).
    pub wall_s: f64,
}

/// What a learned walk must achieve in a greedy evaluation: a mean forward speed of at least
/// 0.25 m/s, lateral drift at most 10 % of the distance, the torso up (`HEIGHT_OK`) in at least
/// 95 % of the steps, |roll| and |pitch| within 20°, no fall, and every foot in swing for 20–60 %
/// of the time.
pub const WALK_BAR_SPEED: f64 = 0.25;

impl WalkMeasures {
    /// Where these measures miss the walking bar (empty: the bar is met).
    pub fn shortfalls(&self) -> Vec<String> {
        let mut miss = Vec::new();
        let mut check = |ok: bool, what: String| {
            if !ok {
                miss.push(what);
            }
        };
        check(
            self.speed_m_s >= WALK_BAR_SPEED,
            format!("speed {:.3} m/s < {WALK_BAR_SPEED}", self.speed_m_s),
        );
        check(
            self.lateral_drift_fraction <= 0.10,
            format!(
                "lateral drift {:.0} % > 10 %",
                100.0 * self.lateral_drift_fraction
            ),
        );
        check(
            self.height_ok_fraction >= 0.95,
            format!("torso up {:.0} % < 95 %", 100.0 * self.height_ok_fraction),
        );
        check(
            self.max_roll_deg <= 20.0 && self.max_pitch_deg <= 20.0,
            format!(
                "tilt {:.0}° roll / {:.0}° pitch > 20°",
                self.max_roll_deg, self.max_pitch_deg
            ),
        );
        check(!self.fell, "fell".into());
        check(
            self.swing_fraction_min >= 0.2 && self.swing_fraction_max <= 0.6,
            format!(
                "swing {:.0}–{:.0} % outside 20–60 %",
                100.0 * self.swing_fraction_min,
                100.0 * self.swing_fraction_max
            ),
        );
        miss
    }

    /// Each leg's swing fraction, L1…R3.
    pub fn swing_fraction(&self) -> [f64; crate::LEG_COUNT] {
        [
            self.swing_l1,
            self.swing_l2,
            self.swing_l3,
            self.swing_r1,
            self.swing_r2,
            self.swing_r3,
        ]
    }

    /// Sets each leg's swing fraction (L1…R3) and the extremes.
    pub fn set_swing_fraction(&mut self, s: [f64; crate::LEG_COUNT]) {
        [
            self.swing_l1,
            self.swing_l2,
            self.swing_l3,
            self.swing_r1,
            self.swing_r2,
            self.swing_r3,
        ] = s;
        self.swing_fraction_min = s.iter().copied().fold(f64::INFINITY, f64::min);
        self.swing_fraction_max = s.iter().copied().fold(0.0, f64::max);
    }
}

/// `progress.json`: rewritten after every episode, for programs that follow a run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Episodes done, counting those of the runs it resumed.
    pub episodes_done: u64,
    pub episodes: u64,
    pub steps: u64,
    pub steps_per_second: f64,
    /// Mean return of the legs in the last episode.
    pub last_return: f32,
}

/// `policy-<leg>.json`: a hash of the weights a leg acted with at the end (equal in a group).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyHash {
    pub leg: String,
    pub leader: bool,
    pub parameters: usize,
    pub fnv1a: String,
}

/// A row of `episodes.csv`: one finished episode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRow {
    pub episode: u64,
    /// Control steps of the episode.
    pub steps: u64,
    /// Every leg's return (L1…R3).
    #[serde(rename = "return_L1")]
    pub return_l1: f32,
    #[serde(rename = "return_L2")]
    pub return_l2: f32,
    #[serde(rename = "return_L3")]
    pub return_l3: f32,
    #[serde(rename = "return_R1")]
    pub return_r1: f32,
    #[serde(rename = "return_R2")]
    pub return_r2: f32,
    #[serde(rename = "return_R3")]
    pub return_r3: f32,
    /// The mean of the legs' returns.
    pub mean_return: f32,
    /// Torso height at the episode's last state, m.
    pub final_torso_height: f32,
}

impl EpisodeRow {
    /// The header: the field names, in order (a log with no row yet still says what it holds).
    pub const FIELDS: [&str; 10] = [
        "episode",
        "steps",
        "return_L1",
        "return_L2",
        "return_L3",
        "return_R1",
        "return_R2",
        "return_R3",
        "mean_return",
        "final_torso_height",
    ];

    pub fn new(
        episode: u64,
        steps: u64,
        returns: [f32; crate::LEG_COUNT],
        final_torso_height: f32,
    ) -> EpisodeRow {
        let [
            return_l1,
            return_l2,
            return_l3,
            return_r1,
            return_r2,
            return_r3,
        ] = returns;
        EpisodeRow {
            episode,
            steps,
            return_l1,
            return_l2,
            return_l3,
            return_r1,
            return_r2,
            return_r3,
            mean_return: returns.iter().sum::<f32>() / crate::LEG_COUNT as f32,
            final_torso_height,
        }
    }

    /// Every leg's return, L1…R3.
    pub fn returns(&self) -> [f32; crate::LEG_COUNT] {
        [
            self.return_l1,
            self.return_l2,
            self.return_l3,
            self.return_r1,
            self.return_r2,
            self.return_r3,
        ]
    }

    /// Every row of the `episodes.csv` at `path`.
    pub fn read_all(path: &Path) -> Result<Vec<EpisodeRow>, RunDirError> {
        let error = |e: csv::Error| RunDirError {
            path: path.display().to_string(),
            message: e.to_string(),
        };
        csv::Reader::from_path(path)
            .map_err(error)?
            .deserialize()
            .collect::<Result<_, _>>()
            .map_err(error)
    }
}

/// A row of `steps.csv`: one control step of the run's last finished episode. The csv crate
/// writes each array as one column per value but names no columns of arrays:
/// [`StepRow::header`] does (`reward_L1` … `reward_R3`, `torque_L1_coxa` … `torque_R3_tibia`,
/// `contact_L1` … `contact_R3`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepRow {
    pub step: u64,
    /// Each leg's reward for the transition into this step.
    pub reward: [f32; crate::LEG_COUNT],
    pub torso_height: f32,
    /// Joint torques, N·m, in the URDF's joint order.
    pub torque: [f32; crate::NUM_JOINTS],
    /// The torso's position in the ground plane, m, and its velocity along +X, m/s.
    pub torso_x: f32,
    pub torso_y: f32,
    pub forward_velocity: f32,
    /// 1 where a foot touches the ground (L1…R3): the footfall diagram.
    pub contact: [u8; crate::LEG_COUNT],
}

impl StepRow {
    pub fn new(step: u64, reward: [f32; crate::LEG_COUNT], state: &BodyState) -> StepRow {
        StepRow {
            step,
            reward,
            torso_height: state.torso_position[2],
            torque: state.joint_torque,
            torso_x: state.torso_position[0],
            torso_y: state.torso_position[1],
            forward_velocity: state.torso_linear_velocity[0],
            contact: state.foot_contact,
        }
    }

    /// The column names, in the order of the fields and their values.
    pub fn header() -> Vec<String> {
        let legs = |prefix: &str| crate::Leg::ALL.map(|l| format!("{prefix}_{l}"));
        let mut h = vec!["step".to_string()];
        h.extend(legs("reward"));
        h.push("torso_height".into());
        h.extend(crate::topology::joint_names().map(|n| format!("torque_{n}")));
        h.extend(["torso_x", "torso_y", "forward_velocity"].map(String::from));
        h.extend(legs("contact"));
        h
    }

    /// Writes `rows` to a new `steps.csv` at `path`.
    pub fn write_all(path: &Path, rows: &[StepRow]) -> Result<(), RunDirError> {
        let e = |e: csv::Error| error(path, e);
        let mut w = csv::WriterBuilder::new()
            .has_headers(false)
            .from_path(path)
            .map_err(e)?;
        w.write_record(StepRow::header()).map_err(e)?;
        for row in rows {
            w.serialize(row).map_err(e)?;
        }
        w.flush().map_err(|x| error(path, x))
    }

    /// Every row of the `steps.csv` at `path`, whose header must be [`StepRow::header`].
    pub fn read_all(path: &Path) -> Result<Vec<StepRow>, RunDirError> {
        let mut r = csv::Reader::from_path(path).map_err(|e| error(path, e))?;
        let header = r.headers().map_err(|e| error(path, e))?;
        if header
            .iter()
            .ne(StepRow::header().iter().map(String::as_str))
        {
            return Err(error(path, "not the header of a steps.csv (an older run?)"));
        }
        r.records()
            .map(|record| record.and_then(|rec| rec.deserialize(None)))
            .collect::<Result<_, _>>()
            .map_err(|e| error(path, e))
    }
}

/// A row of `rewards.csv`: an episode's reward at each step, the mean over the legs (Fig. 3's
/// heatmap). The header names the steps `r1` … `r<episode_steps>`; an episode that ended early
/// has a shorter row.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RewardsRow {
    pub episode: u64,
    pub reward: Vec<f32>,
}

impl RewardsRow {
    pub fn header(episode_steps: usize) -> Vec<String> {
        let steps = (1..=episode_steps).map(|k| format!("r{k}"));
        std::iter::once("episode".to_string())
            .chain(steps)
            .collect()
    }

    /// Every row of the `rewards.csv` at `path`.
    pub fn read_all(path: &Path) -> Result<Vec<RewardsRow>, RunDirError> {
        csv::ReaderBuilder::new()
            .flexible(true)
            .from_path(path)
            .map_err(|e| error(path, e))?
            .records()
            .map(|record| record.and_then(|rec| rec.deserialize(None)))
            .collect::<Result<_, _>>()
            .map_err(|e| error(path, e))
    }
}

/// A row of `learning-<g>.csv`: means over a window of updates.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LearningRow {
    /// Updates done at the end of the window.
    pub update: u64,
    pub policy: PolicyKind,
    pub critic_loss: f64,
    pub actor_loss: f64,
    /// Mean of Q(s, μ(s)) over the window's batches.
    pub mean_q: f64,
    /// Control steps per second of wall clock over the window.
    pub steps_per_second: f64,
}

impl LearningRow {
    /// The header: the field names, in order (a log with no row yet still says what it holds).
    pub const FIELDS: [&str; 6] = [
        "update",
        "policy",
        "critic_loss",
        "actor_loss",
        "mean_q",
        "steps_per_second",
    ];
}

/// A file of the run directory that cannot be read or written, naming it.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct RunDirError {
    pub path: String,
    pub message: String,
}

fn error(path: &Path, e: impl std::fmt::Display) -> RunDirError {
    RunDirError {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// `<run>/checkpoints/group-<g>/`.
pub fn checkpoint_dir(run: &Path, group: u8) -> PathBuf {
    run.join("checkpoints").join(format!("group-{group}"))
}

/// The checkpoint folder `dir` with a suffix: `group-0.partial` (being written) or
/// `group-0.previous` (the one it replaces, for the moment between two renames).
pub fn checkpoint_sibling(dir: &Path, suffix: &str) -> PathBuf {
    let mut name = dir.file_name().unwrap_or_default().to_os_string();
    name.push(suffix);
    dir.with_file_name(name)
}

/// Where group `group`'s complete checkpoint of `run` is: its folder, or, after a crash
/// between the two renames that replace a checkpoint, the previous one.
pub fn complete_checkpoint_dir(run: &Path, group: u8) -> PathBuf {
    let dir = checkpoint_dir(run, group);
    let previous = checkpoint_sibling(&dir, ".previous");
    if !dir.exists() && previous.is_dir() {
        previous
    } else {
        dir
    }
}

/// Where the leaders of the policy in force until `episode` leave their networks for the
/// next policy: `<run>/switches/episode-<episode>/`.
pub fn switch_dir(run: &Path, episode: u64) -> PathBuf {
    run.join("switches").join(format!("episode-{episode}"))
}

/// `<run>/learning-<g>.csv`.
pub fn learning_csv(run: &Path, group: u8) -> PathBuf {
    run.join(format!("learning-{group}.csv"))
}

/// `<run>/latency-<process>.json`, each process's own report before the launcher merges them.
pub fn process_latency(run: &Path, process: &str) -> PathBuf {
    run.join(format!("latency-{process}.json"))
}

/// Writes `process`'s latency report and merges every report present into `latency.json`, so
/// that the merged file is complete whatever ends the run, a killed launcher included.
pub fn write_process_latency<T: Serialize>(
    run: &Path,
    process: &str,
    report: &T,
) -> Result<(), RunDirError> {
    let path = process_latency(run, process);
    let text = serde_json::to_string_pretty(report).map_err(|e| error(&path, e))?;
    let _lock = lock(run)?;
    std::fs::write(&path, text).map_err(|e| error(&path, e))?;
    merge_locked(run, false)
}

/// An exclusive lock on the run directory, held until the returned file closes.
fn lock(run: &Path) -> Result<std::fs::File, RunDirError> {
    let dir = std::fs::File::open(run).map_err(|e| error(run, e))?;
    // SAFETY: flock on a descriptor we own.
    if unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&dir), libc::LOCK_EX) } != 0 {
        return Err(error(run, std::io::Error::last_os_error()));
    }
    Ok(dir)
}

/// Collects the per-process latency reports (`latency-sim.json`, `latency-L1.json`, …) into
/// `latency.json` under a lock on the run directory; `remove_reports` then deletes them (the
/// launcher does at the end of a run). A process that wrote no report this launch leaves an
/// earlier launch's `latency.json` as it was.
pub fn merge_latency(run: &Path, remove_reports: bool) -> Result<(), RunDirError> {
    let _lock = lock(run)?;
    merge_locked(run, remove_reports)
}

fn merge_locked(run: &Path, remove_reports: bool) -> Result<(), RunDirError> {
    let mut merged = crate::latency::RunLatencyReport::default();
    let mut reports = Vec::new();
    let sim = process_latency(run, "sim");
    if let Some(report) = read_report(&sim)? {
        merged.sim = report;
        reports.push(sim);
    }
    for leg in crate::Leg::ALL {
        let path = process_latency(run, leg.name());
        if let Some(report) = read_report(&path)? {
            merged.legs.insert(leg.name().to_string(), report);
            reports.push(path);
        }
    }
    if !reports.is_empty() {
        write_json(run, LATENCY, &merged)?;
    }
    if remove_reports {
        for path in reports {
            std::fs::remove_file(&path).map_err(|e| error(&path, e))?;
        }
    }
    Ok(())
}

/// A process's latency report at `path`, if it wrote one.
fn read_report<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Option<T>, RunDirError> {
    match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| error(path, e)),
        Err(_) => Ok(None),
    }
}

/// `<run>/policy-<leg>.json`.
pub fn policy_hash(run: &Path, leg: &str) -> PathBuf {
    run.join(format!("policy-{leg}.json"))
}

/// Writes `value` as pretty JSON to `<run>/<name>`, through a temporary file and a rename, so
/// a reader never sees half a file.
pub fn write_json<T: Serialize>(run: &Path, name: &str, value: &T) -> Result<(), RunDirError> {
    let path = run.join(name);
    let text = serde_json::to_string_pretty(value).map_err(|e| error(&path, e))?;
    let tmp = run.join(format!(".{name}.tmp"));
    std::fs::write(&tmp, text).map_err(|e| error(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| error(&path, e))
}

/// Reads `<run>/<name>` as JSON of type `T`.
pub fn read_json<T: for<'de> Deserialize<'de>>(run: &Path, name: &str) -> Result<T, RunDirError> {
    let path = run.join(name);
    let text = std::fs::read_to_string(&path).map_err(|e| error(&path, e))?;
    serde_json::from_str(&text).map_err(|e| error(&path, e))
}

/// The run directory under `dir` (the newest subdirectory with an `episodes.csv`), if any: where
/// a launch with `--runs-dir dir` wrote its run.
pub fn find_run(dir: &Path) -> Option<PathBuf> {
    let mut runs: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join(EPISODES).is_file())
        .collect();
    runs.sort();
    runs.pop()
}

/// The run's `summary.json`.
pub fn read_summary(run: &Path) -> Result<Summary, RunDirError> {
    read_json(run, SUMMARY)
}

/// The run's `progress.json`, if the first episode has ended.
pub fn read_progress(run: &Path) -> Option<Progress> {
    read_json(run, PROGRESS).ok()
}

/// The policy of the checkpoints in `<run>/checkpoints/group-0/`, if there are any.
pub fn checkpoint_policy(run: &Path) -> Option<Result<String, RunDirError>> {
    let path = complete_checkpoint_dir(run, 0).join(POLICY_FILE);
    path.exists().then(|| {
        std::fs::read_to_string(&path)
            .map(|s| s.trim().to_string())
            .map_err(|e| error(&path, e))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_and_rewards_rows_read_back_as_written_under_their_named_columns() {
        let dir = tempfile::tempdir().unwrap();
        let state = BodyState {
            torso_position: [0.5, -0.25, 0.11],
            joint_torque: std::array::from_fn(|i| i as f32 * 0.25 - 2.0),
            foot_contact: [1, 0, 1, 0, 1, 0],
            ..BodyState::default()
        };
        let rows = [
            StepRow::new(0, [0.5; 6], &state),
            StepRow::new(1, std::array::from_fn(|i| i as f32), &state),
        ];
        let path = dir.path().join(STEPS);
        StepRow::write_all(&path, &rows).unwrap();
        assert_eq!(StepRow::read_all(&path).unwrap(), rows);
        let text = std::fs::read_to_string(&path).unwrap();
        let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
        let first: Vec<&str> = text.lines().nth(1).unwrap().split(',').collect();
        assert_eq!(header.len(), first.len(), "a name per value");
        let at = |name: &str| first[header.iter().position(|h| *h == name).unwrap()];
        assert_eq!(at("torque_L1_femur"), "-1.75");
        assert_eq!(at("contact_L2"), "0");
        assert_eq!(at("torso_y"), "-0.25");

        let path = dir.path().join(REWARDS);
        let mut w = csv::WriterBuilder::new()
            .flexible(true)
            .has_headers(false)
            .from_path(&path)
            .unwrap();
        w.write_record(RewardsRow::header(3)).unwrap();
        let rewards = [
            RewardsRow {
                episode: 0,
                reward: vec![0.1, 0.2, 0.3],
            },
            RewardsRow {
                episode: 1,
                reward: vec![0.4],
            },
        ];
        for r in &rewards {
            w.serialize(r).unwrap();
        }
        w.flush().unwrap();
        assert_eq!(RewardsRow::read_all(&path).unwrap(), rewards);
    }

    #[test]
    fn the_processes_latency_reports_merge_into_one_typed_file() {
        use crate::latency::{LegReport, RunLatencyReport, SimLatencyReport};
        let dir = tempfile::tempdir().unwrap();
        let sim = SimLatencyReport {
            rejected_commands: 3,
            ..SimLatencyReport::default()
        };
        write_process_latency(dir.path(), "sim", &sim).unwrap();
        let leg = LegReport {
            leg: "L2".into(),
            decisions: 7,
            ..LegReport::default()
        };
        write_process_latency(dir.path(), "L2", &leg).unwrap();
        let merged: RunLatencyReport = read_json(dir.path(), LATENCY).unwrap();
        assert_eq!(merged.sim, sim);
        assert_eq!(merged.legs.len(), 1);
        assert_eq!(merged.legs["L2"], leg);
        merge_latency(dir.path(), true).unwrap();
        assert!(
            !process_latency(dir.path(), "sim").exists(),
            "reports removed"
        );
        assert_eq!(
            read_json::<RunLatencyReport>(dir.path(), LATENCY).unwrap(),
            merged
        );
        // A report that is not one is an error naming its file.
        std::fs::write(process_latency(dir.path(), "R1"), "[1, 2]").unwrap();
        let e = merge_latency(dir.path(), false).unwrap_err();
        assert!(e.path.ends_with("latency-R1.json"), "{e}");
    }

    #[test]
    fn episode_rows_round_trip_under_their_header() {
        let row = EpisodeRow::new(3, 300, [1.0, 2.0, 3.0, 4.0, 5.0, 6.5], 0.11);
        assert_eq!(row.mean_return, 21.5 / 6.0);
        assert_eq!(row.returns(), [1.0, 2.0, 3.0, 4.0, 5.0, 6.5]);
        let mut w = csv::Writer::from_writer(Vec::new());
        w.serialize(row).unwrap();
        let text = String::from_utf8(w.into_inner().unwrap()).unwrap();
        assert_eq!(text.lines().next().unwrap(), EpisodeRow::FIELDS.join(","));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(EPISODES);
        std::fs::write(&path, &text).unwrap();
        assert_eq!(EpisodeRow::read_all(&path).unwrap(), [row]);
        std::fs::write(&path, "episode,steps\n1,x\n").unwrap();
        assert!(EpisodeRow::read_all(&path).is_err());
    }

    #[test]
    fn the_walking_bar_names_each_measure_it_misses() {
        let mut w = WalkMeasures {
            speed_m_s: 0.3,
            lateral_drift_fraction: 0.05,
            height_ok_fraction: 0.99,
            max_roll_deg: 5.0,
            max_pitch_deg: 4.0,
            ..WalkMeasures::default()
        };
        w.set_swing_fraction([0.3, 0.4, 0.25, 0.3, 0.5, 0.35]);
        assert_eq!((w.swing_fraction_min, w.swing_fraction_max), (0.25, 0.5));
        assert!(w.shortfalls().is_empty(), "{:?}", w.shortfalls());
        w.speed_m_s = 0.2;
        w.fell = true;
        w.set_swing_fraction([0.3, 0.4, 0.1, 0.3, 0.5, 0.35]);
        let miss = w.shortfalls();
        assert_eq!(miss.len(), 3, "{miss:?}");
        assert!(miss[0].starts_with("speed 0.200"), "{miss:?}");
        assert_eq!(miss[1], "fell");
        assert!(miss[2].starts_with("swing 10–50 %"), "{miss:?}");
        // A summary written before walks were measured still reads.
        let old: Summary = serde_json::from_str(
            r#"{"outcome":"finished","episodes":1,"steps":2,"wall_seconds":1.0,
                "steps_per_second":2.0,"first_episode":0,"mean_return":0.0,
                "last_final_torso_height":0.1,"policy":null,"switches":[]}"#,
        )
        .unwrap();
        assert_eq!(old.walk, None);
    }

    #[test]
    fn summary_round_trips_and_names_the_outcome_in_kebab_case() {
        let dir = tempfile::tempdir().unwrap();
        let s = Summary {
            outcome: Outcome::Interrupted,
            episodes: 3,
            steps: 450,
            wall_seconds: 1.5,
            steps_per_second: 300.0,
            first_episode: 0,
            mean_return: 12.5,
            last_final_torso_height: 0.11,
            policy: Some("tripod".into()),
            switches: vec![Switch {
                episode: 2,
                from: PolicyKind::SingleLeg,
                to: PolicyKind::Tripod,
            }],
            walk: Some(WalkMeasures {
                speed_m_s: 0.3,
                swing_l1: 0.25,
                ..WalkMeasures::default()
            }),
            steps_to_bar: Some(400),
            time_to_bar_s: Some(1.25),
            greedy: Some(Greedy {
                steps: 400,
                snapshot_wall_s: 1.0,
                evaluated_wall_s: 1.25,
                speed_m_s: 0.31,
                meets_bar: true,
                shortfalls: String::new(),
                run: "evals/steps-400/x-eval".into(),
            }),
            tracking: Some(Tracking {
                error_vel_xy: 0.04,
                segments_reached: 1,
                segments: vec![SegmentTracking {
                    name: "stand".into(),
                    steps: 200,
                    ..SegmentTracking::default()
                }],
                ..Tracking::default()
            }),
        };
        write_json(dir.path(), SUMMARY, &s).unwrap();
        let text = std::fs::read_to_string(dir.path().join(SUMMARY)).unwrap();
        assert!(text.contains("\"outcome\": \"interrupted\""), "{text}");
        assert_eq!(read_summary(dir.path()).unwrap(), s);
        assert!(!dir.path().join(".summary.json.tmp").exists());
    }

    #[test]
    fn a_bad_summary_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(SUMMARY), "{\"outcome\": \"exploded\"}").unwrap();
        let e = read_summary(dir.path()).unwrap_err().to_string();
        assert!(e.contains("summary.json"), "{e}");
        assert!(read_progress(dir.path()).is_none());
    }
}
