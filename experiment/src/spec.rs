//! An experiment file: a set of trainings on one base configuration, each with its policy and
//! seed (and the paper's figures for it, where the paper has them).

use serde::Deserialize;
use shared::RunConfig;
use shared::run_config::PolicyKind;
use std::collections::HashSet;
use std::path::{Path, PathBuf};

pub use crate::error::{Invalid, SpecError};

/// The paper's row for a training: mean and SD of the per-step reward over the training.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperRow {
    pub mean: f64,
    pub sd: f64,
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrainingFile {
    name: String,
    policy: String,
    seed: u64,
    paper: Option<PaperRow>,
    /// Latency knobs of this training (replacing the base's), e.g. a randomised delay to train
    /// robust controllers: `latency = { all = { command_delay_random = { uniform_steps = [0, 4] } } }`.
    latency: Option<shared::latency_knobs::LatencyConfig>,
    /// The ground of this training (replacing the base's), e.g. a new heightfield every episode:
    /// `terrain = { kind = "heightfield", amplitude_m = 0.02, per_episode = true }`.
    terrain: Option<shared::scenario::TerrainConfig>,
    /// Pushes on the torso during this training (replacing the base's).
    perturbation: Option<shared::scenario::PerturbationConfig>,
    /// `[commands]` keys of this training, replacing the base's one by one (a base without the
    /// table gets it), e.g. a curriculum's first stage that walks forward only:
    /// `commands = { vx = [0.1, 0.4], vy = [0.0, 0.0], wz = [0.0, 0.0] }`.
    commands: Option<toml::Table>,
    /// Faults at random during this training (replacing the base's), e.g. a leg limp in a
    /// quarter of the episodes from a step in the first half:
    /// `random_faults = { share = 0.25, modes = ["limp"], from_step = [0, 500] }`.
    random_faults: Option<shared::scenario::RandomFaults>,
    /// The learner of this training (replacing the base's `controller.ddpg.algorithm`): `ddpg`,
    /// `td3` or `crossq` (an ablation of learners on one policy).
    algorithm: Option<shared::ddpg_config::Algorithm>,
    /// `[controller.ddpg]` keys of this training, replacing the base's one by one, e.g.
    /// `ddpg = { adam_beta1 = 0.5, critic_hidden = 128 }`.
    ddpg: Option<toml::Table>,
    /// A curriculum's next stage: this training starts from the networks, optimizers and
    /// replay buffer that an earlier training of the file (of the same policy) ended with
    /// (`controller.resume`), and runs once that one has finished.
    from: Option<String>,
    /// This training's step budget (replacing the file's `total_steps`), e.g. a shorter
    /// stage of a curriculum; under `--quick` the `[quick]` budget holds where it is smaller.
    total_steps: Option<u64>,
    /// When this training ends (replacing the base's `training.stop_at`, which the file's
    /// `stop_at_bar` keeps): `budget`, e.g. a curriculum's stage that starts from a walk
    /// already at the bar and must run its whole budget, or `walking-bar`.
    stop_at: Option<shared::run_config::StopAt>,
    /// The steps this training runs before the walking bar may end it (replacing the base's
    /// `training.stop_after_steps`): a stage from a walk already at the bar.
    stop_after_steps: Option<u64>,
}

/// Episode counts of the `--quick` preset.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Quick {
    pub episodes: u64,
    pub episode_steps: u64,
    /// A step budget for each training (replacing the experiment's).
    pub total_steps: Option<u64>,
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct ExperimentFile {
    name: String,
    /// The run configuration every training starts from, relative to the experiment file.
    base: PathBuf,
    episodes: u64,
    episode_steps: u64,
    /// Control steps each training may run in all (replacing the base's `total_steps`; 0: no
    /// budget). Equal budgets make trainings of different policies comparable.
    total_steps: Option<u64>,
    /// Wall-clock seconds each training may run (replacing the base's `wall_budget_s`): for
    /// comparing learners at equal time. Not reproducible step for step.
    wall_budget_s: Option<f64>,
    /// Greedy evaluation episodes after each training (Fig. 4, final height error).
    #[serde(default = "one")]
    eval_episodes: u64,
    /// Keep the base's `[training]` (greedy evaluations while training, and its `stop_at`):
    /// a training may then end at the walking bar. False (the default): the base's
    /// `[training]` is set aside and every training runs its whole budget, as the figures
    /// made before it existed did.
    #[serde(default)]
    stop_at_bar: bool,
    /// The greedy evaluation after each training, and those along it (`stop_at_bar`), in the
    /// nominal world (flat ground, no delay, no fault, no push), not under the training's own
    /// latency, ground and pushes: for trainings under randomisation. False (the default):
    /// under the training's own.
    #[serde(default)]
    eval_nominal: bool,
    quick: Option<Quick>,
    #[serde(default)]
    training: Vec<TrainingFile>,
    study: Option<crate::study::latency::LatencyStudyFile>,
}

fn one() -> u64 {
    1
}

/// A curriculum's stage (`from`) starts from an earlier training of its own policy.
fn check_stage(training: &Training, earlier: &[Training]) -> Result<(), Invalid> {
    let Some(from) = &training.from else {
        return Ok(());
    };
    match earlier.iter().find(|e| &e.name == from) {
        None => Err(format!("from = \"{from}\": no earlier training of that name").into()),
        Some(e) if e.policy != training.policy => Err(format!(
            "from = \"{from}\": that one trains {}, this one {} (its networks would not fit)",
            e.policy.name(),
            training.policy.name()
        )
        .into()),
        Some(_) => Ok(()),
    }
}

/// Names become directory and instance names: letters, digits, `-` and `_`.
fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// One training of an experiment, resolved.
#[derive(Clone, Debug, PartialEq)]
pub struct Training {
    pub name: String,
    pub policy: PolicyKind,
    pub seed: u64,
    pub paper: Option<PaperRow>,
    /// The configuration it runs: the base with this training's policy, seed and episodes.
    pub config: RunConfig,
    /// The earlier training of the experiment it starts from (a curriculum's stage).
    pub from: Option<String>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Experiment {
    pub name: String,
    pub eval_episodes: u64,
    /// The evaluations after the trainings are in the nominal world (`eval_nominal`).
    pub eval_nominal: bool,
    pub trainings: Vec<Training>,
    pub study: Option<crate::study::latency::LatencyStudy>,
}

/// What every training of an experiment runs for: the file's counts, or its `[quick]` ones.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Counts {
    episodes: u64,
    episode_steps: u64,
    /// A step budget replacing the base's.
    total_steps: Option<u64>,
    /// A wall-clock budget replacing the base's.
    wall_budget_s: Option<f64>,
    quick: bool,
}

impl TrainingFile {
    /// The training's run configuration: the base with this entry's name, seed and policy.
    fn resolve(&self, base: &RunConfig, counts: Counts) -> Result<Training, Invalid> {
        if !valid_name(&self.name) {
            return Err("a name of letters, digits, - and _ is needed".into());
        }
        let policy: PolicyKind = self
            .policy
            .parse()
            .map_err(|e: shared::config::UnknownName| e.to_string())?;
        let mut config = base.clone();
        config.name = self.name.clone();
        config.seed = self.seed;
        config.episodes = counts.episodes;
        config.episode_steps = counts.episode_steps;
        config.progress_every = 1;
        config.controller.policy = policy;
        if let Some(budget) = counts.total_steps {
            config.total_steps = budget;
        }
        if let Some(seconds) = counts.wall_budget_s {
            config.wall_budget_s = seconds;
        }
        self.replace_tables(&mut config)?;
        if let Some(stop_at) = self.stop_at {
            config.training.stop_at = stop_at;
        }
        if let Some(steps) = self.stop_after_steps {
            config.training.stop_after_steps = steps;
        }
        if let Some(steps) = self.total_steps {
            // Under --quick the [quick] budget holds where it is the smaller.
            config.total_steps = match counts.total_steps {
                Some(quick_budget) if counts.quick => steps.min(quick_budget),
                _ => steps,
            };
        }
        config.validate().map_err(|e| e.to_string())?;
        Ok(Training {
            name: self.name.clone(),
            policy,
            seed: self.seed,
            paper: self.paper,
            config,
            from: self.from.clone(),
        })
    }

    /// The learner, `[controller.ddpg]` keys, tables and `[commands]` keys this training
    /// replaces in the base's configuration.
    fn replace_tables(&self, config: &mut RunConfig) -> Result<(), Invalid> {
        if let Some(algorithm) = self.algorithm {
            config.controller.ddpg.algorithm = algorithm;
        }
        if let Some(keys) = &self.ddpg {
            let mut table =
                toml::Table::try_from(&config.controller.ddpg).map_err(|e| format!("ddpg: {e}"))?;
            table.extend(keys.clone());
            config.controller.ddpg = table.try_into().map_err(|e| format!("ddpg: {e}"))?;
        }
        // The tables this training replaces, by the rule an evaluation's do.
        shared::run_config::Overrides {
            latency: self.latency.clone(),
            terrain: self.terrain.clone(),
            perturbation: self.perturbation.clone(),
            ..Default::default()
        }
        .apply(config);
        if let Some(random) = &self.random_faults {
            config.random_faults = Some(random.clone());
        }
        if let Some(keys) = &self.commands {
            let base = config.commands.clone().unwrap_or_default();
            let mut table = toml::Table::try_from(&base).map_err(|e| format!("commands: {e}"))?;
            table.extend(keys.clone());
            config.commands = Some(table.try_into().map_err(|e| format!("commands: {e}"))?);
        }
        Ok(())
    }
}

impl ExperimentFile {
    /// Episodes, steps per episode and budgets of every training (with `quick`, the
    /// `[quick]` preset's), checked; an error names the entry.
    fn counts(&self, quick: bool) -> Result<Counts, (&'static str, String)> {
        let (episodes, episode_steps, budget) = match (quick, self.quick) {
            (false, _) => (self.episodes, self.episode_steps, self.total_steps),
            (true, Some(q)) => (
                q.episodes,
                q.episode_steps,
                q.total_steps.or(self.total_steps),
            ),
            (true, None) => return Err(("quick", "no [quick] preset in this file".into())),
        };
        let entry = if quick { "quick" } else { "episodes" };
        if episodes == 0 || episode_steps == 0 {
            return Err((
                entry,
                "episodes and episode_steps must be at least 1".into(),
            ));
        }
        if self.eval_episodes == 0 {
            return Err(("eval_episodes", "must be at least 1".into()));
        }
        if self.training.is_empty() {
            return Err(("training", "no [[training]] entries".into()));
        }
        Ok(Counts {
            episodes,
            episode_steps,
            total_steps: budget,
            wall_budget_s: self.wall_budget_s,
            quick,
        })
    }
}

/// The base run config of the trainings: a DDPG one.
fn load_base(path: &Path) -> Result<RunConfig, Invalid> {
    let base = RunConfig::load(path).map_err(|e| format!("{}: {e}", path.display()))?;
    if base.controller.kind != shared::run_config::ControllerKind::Ddpg {
        return Err(Invalid(format!(
            "{} is not a DDPG configuration",
            path.display()
        )));
    }
    Ok(base)
}

impl Experiment {
    /// Reads and checks an experiment file; with `quick`, its `[quick]` episode counts.
    pub fn load(path: &Path, quick: bool) -> Result<Experiment, SpecError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| SpecError::Read {
            path: p.clone(),
            message: e.to_string(),
        })?;
        let file: ExperimentFile = toml::from_str(&text).map_err(|e| SpecError::Read {
            path: p.clone(),
            message: e.to_string(),
        })?;
        let invalid = |entry: &str, message: String| SpecError::Invalid {
            path: p.clone(),
            entry: entry.to_string(),
            message,
        };
        if !valid_name(&file.name) {
            return Err(invalid(
                "name",
                format!("`{}`: use letters, digits, - and _", file.name),
            ));
        }
        let counts = file.counts(quick).map_err(|(e, m)| invalid(e, m))?;
        let base_path = path.parent().unwrap_or(Path::new(".")).join(&file.base);
        let mut base = load_base(&base_path).map_err(|m| invalid("base", m.0))?;
        if !file.stop_at_bar {
            base.training = shared::run_config::TrainingConfig::default();
        }
        // The greedy evaluations along a training are where the one after it is.
        base.training.evaluate_nominal = file.eval_nominal;
        let mut names = HashSet::new();
        let mut trainings = Vec::new();
        for (i, t) in file.training.iter().enumerate() {
            let entry = format!("training[{i}] `{}`", t.name);
            if !names.insert(t.name.clone()) {
                return Err(invalid(&entry, "duplicate name".into()));
            }
            let training =
                (t.resolve(&base, counts)).map_err(|message| invalid(&entry, message.0))?;
            check_stage(&training, &trainings).map_err(|m| invalid(&entry, m.0))?;
            trainings.push(training);
        }
        let study = file
            .study
            .as_ref()
            .map(crate::study::latency::LatencyStudyFile::resolve)
            .transpose()
            .map_err(|m| invalid("study", m.0))?;
        Ok(Experiment {
            name: file.name,
            eval_episodes: file.eval_episodes,
            eval_nominal: file.eval_nominal,
            trainings,
            study,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, trainings: &str) -> PathBuf {
        let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/stand-up.toml");
        let text = format!(
            "name = \"t\"\nbase = \"{}\"\nepisodes = 3\nepisode_steps = 20\n\
             [quick]\nepisodes = 1\nepisode_steps = 5\n{trainings}",
            base.display()
        );
        let path = dir.join("e.toml");
        std::fs::write(&path, text).unwrap();
        path
    }

    #[test]
    fn a_good_file_resolves_each_training() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(
            dir.path(),
            "[[training]]\nname = \"a\"\npolicy = \"tripod\"\nseed = 4\n\
             paper = { mean = 0.1, sd = 0.2 }\n",
        );
        let e = Experiment::load(&path, false).unwrap();
        let t = &e.trainings[0];
        assert_eq!(
            (t.policy, t.config.seed, t.config.episodes),
            (PolicyKind::Tripod, 4, 3)
        );
        assert_eq!(t.paper.unwrap().sd, 0.2);
        let q = Experiment::load(&path, true).unwrap();
        assert_eq!(q.trainings[0].config.episode_steps, 5);
    }

    #[test]
    fn a_training_may_replace_the_learner_its_keys_and_the_step_budget() {
        let dir = tempfile::tempdir().unwrap();
        let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/walk-ablation.toml");
        let e = Experiment::load(&base, false).unwrap();
        let learners: Vec<_> = e
            .trainings
            .iter()
            .map(|t| t.config.controller.ddpg.algorithm)
            .collect();
        use shared::ddpg_config::Algorithm;
        assert_eq!(
            learners,
            [Algorithm::Ddpg, Algorithm::Td3, Algorithm::CrossQ]
        );
        let crossq = &e.trainings[2].config.controller.ddpg;
        assert_eq!((crossq.adam_beta1, crossq.policy_delay), (0.5, 3));
        assert_eq!(e.trainings[1].config.controller.ddpg.adam_beta1, 0.9);
        assert!(e.trainings.iter().all(|t| t.config.total_steps == 300_000));
        let quick = Experiment::load(&base, true).unwrap();
        assert_eq!(quick.trainings[0].config.total_steps, 20_000);
        let bad = write(
            dir.path(),
            "[[training]]\nname = \"a\"\npolicy = \"tripod\"\nseed = 1\n\
             ddpg = { hidden_units = 3 }\n",
        );
        let err = Experiment::load(&bad, false).unwrap_err().to_string();
        assert!(err.contains("hidden_units"), "{err}");
    }

    /// A training's `commands` keys replace the base's one by one: the steering curriculum's
    /// first stage walks forward only, with the base's reward; its second has the full ranges.
    #[test]
    fn a_trainings_commands_replace_the_bases_key_by_key() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/walk-steer.toml");
        let e = Experiment::load(&file, false).unwrap();
        let of = |name: &str| {
            let t = e.trainings.iter().find(|t| t.name == name).unwrap();
            t.config.commands.clone().unwrap()
        };
        let (forward, steer) = (of("tripod-1"), of("tripod-1-steer"));
        assert_eq!(
            (forward.vx, forward.vy, forward.wz),
            ([0.1, 0.4], [0.0; 2], [0.0; 2])
        );
        assert_eq!(forward.tracking_sigma, 0.3, "the base's, kept");
        assert_eq!(
            (steer.vx, steer.vy, steer.wz),
            ([-0.1, 0.4], [-0.15, 0.15], [-1.0, 1.0])
        );
        let total: u64 = ["tripod-1", "tripod-1-steer"]
            .iter()
            .map(|n| {
                e.trainings
                    .iter()
                    .find(|t| t.name == *n)
                    .unwrap()
                    .config
                    .total_steps
            })
            .sum();
        assert_eq!(total, 1_000_000, "the bar's budget");
    }

    /// A curriculum: a stage names the earlier training it starts from, of its own policy,
    /// and may have a budget of its own and faults at random.
    #[test]
    fn a_stage_starts_from_an_earlier_training_of_its_policy() {
        let dir = tempfile::tempdir().unwrap();
        let stage = |from: &str, policy: &str| {
            format!(
                "[[training]]\nname = \"a\"\npolicy = \"tripod\"\nseed = 1\n\
                 [[training]]\nname = \"b\"\npolicy = \"{policy}\"\nseed = 1\nfrom = \"{from}\"\n\
                 total_steps = 77\nstop_at = \"budget\"\n\
                 random_faults = {{ share = 0.5, modes = [\"limp\"], from_step = [0, 9] }}\n"
            )
        };
        let e = Experiment::load(&write(dir.path(), &stage("a", "tripod")), false).unwrap();
        let b = &e.trainings[1];
        assert_eq!(b.from.as_deref(), Some("a"));
        assert_eq!(b.config.total_steps, 77);
        assert_eq!(b.config.random_faults.as_ref().unwrap().share, 0.5);
        assert_eq!(e.trainings[0].from, None);
        // The stage runs its budget where the file's base would stop at the bar.
        use shared::run_config::StopAt;
        assert_eq!(b.config.training.stop_at, StopAt::Budget);
        let robust = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/walk-robust.toml");
        let robust = Experiment::load(&robust, false).unwrap();
        let stop = |name: &str| {
            let t = robust.trainings.iter().find(|t| t.name == name).unwrap();
            t.config.training.stop_at
        };
        assert_eq!(stop("tripod-3"), StopAt::WalkingBar);
        assert!(
            robust
                .trainings
                .iter()
                .all(|t| t.config.training.evaluate_nominal)
        );
        assert_eq!(stop("tripod-3-faults-slow"), StopAt::Budget);
        let t = robust
            .trainings
            .iter()
            .find(|t| t.name == "tripod-2-faults-slow")
            .unwrap();
        assert_eq!(
            (
                t.config.training.stop_at,
                t.config.training.stop_after_steps
            ),
            (StopAt::WalkingBar, 100_000)
        );
        let err = Experiment::load(&write(dir.path(), &stage("c", "tripod")), false)
            .unwrap_err()
            .to_string();
        assert!(err.contains("no earlier training"), "{err}");
        let err = Experiment::load(&write(dir.path(), &stage("a", "centralized")), false)
            .unwrap_err()
            .to_string();
        assert!(err.contains("would not fit"), "{err}");
    }

    #[test]
    fn a_study_resolves_into_conditions() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(
            dir.path(),
            "[[training]]\nname = \"a\"\npolicy = \"tripod\"\nseed = 1\n\
             latency = { all = { command_delay_random = { uniform_steps = [0, 4] } } }\n\
             [study]\ndelays = [0, 2]\nscopes = [\"L1\", \"all\"]\n\
             profiles = [\"wifi\", \"one-bus\"]\nreal_time = [\"none\", \"one-bus\"]\n",
        );
        let e = Experiment::load(&path, false).unwrap();
        let names: Vec<_> = e
            .study
            .unwrap()
            .conditions
            .iter()
            .map(|c| c.name.clone())
            .collect();
        assert_eq!(
            names,
            [
                "none",
                "L1-d2",
                "all-d2",
                "wifi",
                "one-bus",
                "rt-none",
                "rt-one-bus"
            ]
        );
        assert_eq!(
            e.trainings[0]
                .config
                .latency
                .leg(shared::Leg::R3)
                .command_delay,
            shared::latency_knobs::Delay::Random(shared::latency_knobs::RandomDelay::UniformSteps(
                [0, 4]
            ))
        );
        let bad = write(
            dir.path(),
            "[[training]]\nname = \"a\"\npolicy = \"tripod\"\nseed = 1\n\
             [study]\nprofiles = [\"can-bus\"]\n",
        );
        let err = Experiment::load(&bad, false).unwrap_err().to_string();
        assert!(err.contains("study: unknown profile `can-bus`"), "{err}");
    }

    #[test]
    fn bad_files_name_the_entry() {
        let dir = tempfile::tempdir().unwrap();
        let cases = [
            (
                "[[training]]\nname = \"a\"\npolicy = \"octopod\"\nseed = 1\n",
                "`a`: unknown policy `octopod`",
            ),
            (
                "[[training]]\nname = \"a\"\npolicy = \"tripod\"\nseed = 1\n\
                 [[training]]\nname = \"a\"\npolicy = \"tripod\"\nseed = 2\n",
                "training[1] `a`: duplicate name",
            ),
            ("", "training: no [[training]]"),
        ];
        for (trainings, expected) in cases {
            let err = Experiment::load(&write(dir.path(), trainings), false)
                .unwrap_err()
                .to_string();
            assert!(err.contains(expected), "{err}");
        }
        let zero = write(
            dir.path(),
            "[[training]]\nname = \"a\"\npolicy = \"tripod\"\nseed = 1\n",
        );
        let text = std::fs::read_to_string(&zero)
            .unwrap()
            .replace("episodes = 3", "episodes = 0");
        std::fs::write(&zero, text).unwrap();
        let err = Experiment::load(&zero, false).unwrap_err().to_string();
        assert!(
            err.contains("episodes: episodes and episode_steps must be"),
            "{err}"
        );
    }
}
