//! What the launcher checks before it writes anything or starts any process: the configuration
//! of a new, evaluated or resumed run, the checkpoints it will load, the robot model.

use shared::RunConfig;
use shared::run_dir;
use std::path::Path;

/// The policy the checkpoints of `run` hold: a run that switched policy ends under another
/// policy than its `config.toml` names.
fn take_checkpoint_policy(run: &Path, config: &mut RunConfig) -> Result<(), String> {
    if let Some(name) = run_dir::checkpoint_policy(run) {
        let name = name.map_err(|e| e.to_string())?;
        config.controller.policy = name
            .parse()
            .map_err(|e| format!("{}: {e}", run_dir::checkpoint_dir(run, 0).display()))?;
    }
    Ok(())
}

/// Loads every group's checkpoint that `--eval` or `--resume` will use, as its learner will:
/// a missing, mismatched or corrupt one is refused here, naming the file, before any process
/// starts or any file is written.
pub fn check_checkpoints(config: &RunConfig) -> Result<(), String> {
    if config.controller.evaluate.is_none() && config.controller.resume.is_none() {
        return Ok(());
    }
    let policy = config.controller.policy;
    let mut groups = policy.groups().to_vec();
    groups.sort_unstable();
    groups.dedup();
    for group in groups {
        learning::Learner::new(config, policy, group, None, config.first_episode)
            .map_err(|e| format!("checkpoint of group {group}: {e}"))?;
    }
    Ok(())
}

/// The configuration of the DDPG run in `run`, with the policy its checkpoints hold; `verb`
/// and `from` say what the caller wants of it, for the errors.
fn ddpg_run_config(run: &Path, verb: &str, from: &str) -> Result<RunConfig, String> {
    let mut config = RunConfig::load(&run.join(run_dir::CONFIG))
        .map_err(|e| format!("{} is not a run directory: {e}", run.display()))?;
    if config.controller.kind != shared::run_config::ControllerKind::Ddpg {
        return Err(format!(
            "{} is not a DDPG run: nothing to {verb}",
            run.display()
        ));
    }
    if !run.join("checkpoints").is_dir() {
        return Err(format!("{} has no checkpoints/ {from}", run.display()));
    }
    take_checkpoint_policy(run, &mut config)?;
    Ok(config)
}

/// The configuration of an evaluation of `run`: its own, evaluating its checkpoints.
pub fn evaluation_config(run: &Path, episodes: u64) -> Result<RunConfig, String> {
    let mut config = ddpg_run_config(run, "evaluate", "to evaluate")?;
    config.name = format!("{}-eval", config.name);
    // Faults at random and greedy evaluations along the way are the training's: an
    // evaluation is of the faults it names, and is itself the greedy walk.
    config.random_faults = None;
    config.training = shared::run_config::TrainingConfig::default();
    config.episodes = episodes;
    config.total_steps = 0;
    config.wall_budget_s = 0.0;
    config.progress_every = 1;
    if config.commands.is_some() {
        // A steered walk walks the evaluation schedule, the whole of it in every episode.
        let schedule = shared::velocity::Scheduled::steps(config.control_dt());
        config.episode_steps = config.episode_steps.max(schedule);
    }
    config.controller.evaluate = Some(
        run.canonicalize()
            .map_err(|e| format!("{}: {e}", run.display()))?,
    );
    config.validate().map_err(|e| e.to_string())?;
    Ok(config)
}

/// An evaluation under the latency knobs of `latency` (a TOML file with `[latency]` tables)
/// and, with `real_time`, on the wall clock.
pub fn evaluate_under(
    config: &mut RunConfig,
    conditions: Option<&Path>,
    real_time: bool,
) -> Result<(), String> {
    if let Some(path) = conditions {
        let c: shared::run_config::Overrides =
            shared::config::load_toml(path).map_err(|e| e.to_string())?;
        c.apply(config);
    }
    if real_time {
        config.stepping.mode = shared::run_config::SteppingMode::RealTime;
    }
    config
        .validate()
        .map_err(|e| format!("{}: {e}", conditions.unwrap_or(Path::new("")).display()))
}

/// The configuration that continues `run` from its checkpoints up to `episodes` in all.
pub fn resume_config(run: &Path, episodes: Option<u64>) -> Result<RunConfig, String> {
    let mut config = ddpg_run_config(run, "resume", "to resume from")?;
    let episodes_csv = run.join(run_dir::EPISODES);
    let done = run_dir::EpisodeRow::read_all(&episodes_csv).map_err(|e| e.to_string())?;
    config.first_episode = done.len() as u64;
    if let Some(n) = episodes {
        config.episodes = n;
    }
    config.controller.resume = Some(
        run.canonicalize()
            .map_err(|e| format!("{}: {e}", run.display()))?,
    );
    config.controller.evaluate = None;
    config.validate().map_err(|e| e.to_string())?;
    Ok(config)
}

/// Checks the robot model a run names (`sim.model`) with `sim-server check-model`, the check the
/// simulator itself makes, so that a bad URDF is refused before any process starts.
pub fn check_model(config: &RunConfig, bin_dir: &Path) -> Result<(), String> {
    let Some(model) = &config.sim.model else {
        return Ok(());
    };
    let program = bin_dir.join("sim-server");
    let out = std::process::Command::new(&program)
        .arg("check-model")
        .arg("--model")
        .arg(model)
        .env("RUST_LOG", "error")
        .output()
        .map_err(|e| format!("starting {}: {e}", program.display()))?;
    if out.status.success() {
        return Ok(());
    }
    let err = String::from_utf8_lossy(&out.stderr);
    let err = err.trim().trim_start_matches("Error: ");
    Err(format!("sim.model = {}: {err}", model.display()))
}

/// `launch --check` of a run on the robot: the dry run of `servo-bus check` (every servo
/// pinged, its model, firmware, voltage and temperature printed; torque stays off).
pub fn check_robot(config: &RunConfig, bin_dir: &Path) -> Result<String, String> {
    let program = bin_dir.join("servo-bus");
    let path = std::env::temp_dir().join(format!("launch-check-{}.toml", std::process::id()));
    std::fs::write(&path, config.to_toml()).map_err(|e| format!("{}: {e}", path.display()))?;
    let out = std::process::Command::new(&program)
        .arg("check")
        .arg("--config")
        .arg(&path)
        .env("RUST_LOG", "error")
        .env("RUST_BACKTRACE", "0")
        .output();
    let _ = std::fs::remove_file(&path);
    let out = out.map_err(|e| format!("starting {}: {e}", program.display()))?;
    if out.status.success() {
        return Ok(String::from_utf8_lossy(&out.stdout).into_owned());
    }
    let err = String::from_utf8_lossy(&out.stderr);
    Err(format!(
        "the dry run on the robot: {}",
        err.trim().trim_start_matches("Error: ")
    ))
}

/// Checks `launch --part` against the config's placement, and that the bridge is built.
pub fn check_part(config: &RunConfig, part: Option<&str>, bin_dir: &Path) -> Result<(), String> {
    if !config.is_placed() {
        return match part {
            Some(p) => Err(format!(
                "--part {p}: the config has no [placement], so the run has no parts"
            )),
            None => Ok(()),
        };
    }
    let name = part.unwrap_or(shared::placement::MAIN_PART);
    let part = shared::placement::part(&config.placement, name, config.records())
        .map_err(|e| e.to_string())?;
    if !part.hub && config.network.connect.is_empty() {
        return Err(format!(
            "part `{name}` connects to the coordinator's part: give its address with \
             network.connect in the config or --connect tcp/HOST:7447"
        ));
    }
    let bridge = bin_dir.join("bridge");
    if !bridge.is_file() {
        return Err(format!(
            "a placed run needs the bridge, and {} is not built: cargo build --release -p bridge \
             (scripts/launch builds it when given --part)",
            bridge.display()
        ));
    }
    Ok(())
}
