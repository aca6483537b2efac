//! `launch [CONFIG]` (run through `scripts/launch`): validates a run configuration, creates the
//! run directory, starts sim-server, six leg-agents and the coordinator on one instance's bus,
//! watches them, and stops all of them cleanly when the run ends, when one of them dies, or on
//! Ctrl-C. Exit status: 0 when the run finished, 1 when a process failed, 2 for a bad config,
//! 130 when interrupted (the logs are written all the same).

use anyhow::{Context, Result, anyhow};
use clap::Parser;
use shared::bus::{Bus, validate_instance};
use shared::run_dir;
use shared::{Leg, RunConfig};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(
    name = "launch",
    version,
    about = "Start, watch and stop all processes of one hexapod run"
)]
struct Cli {
    /// Run configuration (TOML); see configs/ for examples.
    #[arg(default_value = "configs/stand-up.toml")]
    config: PathBuf,
    /// Instance name (letters, digits, '-', '_'): the bus services live under
    /// `hexapod/<instance>/`, so instances with different names run side by side.
    /// Default: the config's name and this process's id.
    #[arg(long)]
    instance: Option<String>,
    /// Validate the configuration, print it resolved, and exit without starting anything.
    #[arg(long)]
    check: bool,
    /// Directory that receives the run directory `<name>-<time>/`.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    /// Directory of the sim-server, leg-agent and coordinator binaries (default: this binary's).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Evaluate the policy a finished DDPG run saved (RUN_DIR/checkpoints), without noise or
    /// learning, with that run's configuration; the evaluation gets a run directory of its own
    /// (`<name>-eval-<time>`) whose steps.csv holds the torques and torso height per step.
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "config")]
    eval: Option<PathBuf>,
    /// Episodes of an evaluation.
    #[arg(long, default_value_t = 1, requires = "eval")]
    eval_episodes: u64,
    /// Go on with a DDPG run from its last checkpoint: networks, optimizers, replay buffer and
    /// episode count, in the same run directory (episodes.csv is appended to).
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["config", "eval"])]
    resume: Option<PathBuf>,
    /// With --resume: the total number of episodes to reach (default: the run's own).
    #[arg(long, requires = "resume")]
    episodes: Option<u64>,
}

/// How long the others get to stop after one process died or the user interrupted.
const STOP_GRACE: Duration = Duration::from_millis(800);
/// How long the others get to finish after the coordinator ended the run.
const FINISH_GRACE: Duration = Duration::from_secs(3);

/// How a run ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Outcome {
    Finished,
    Failed,
    Interrupted,
}

struct Process {
    name: String,
    child: Child,
    status: Option<ExitStatus>,
}

fn main() {
    shared::logging::init();
    let cli = Cli::parse();
    let config = match (&cli.eval, &cli.resume) {
        (Some(run), _) => evaluation_config(run, cli.eval_episodes),
        (None, Some(run)) => resume_config(run, cli.episodes),
        (None, None) => RunConfig::load(&cli.config).map_err(|e| e.to_string()),
    };
    // A run pointed at by --eval or --resume is checked whole before anything is written to it.
    let config = config.and_then(|c| check_checkpoints(&c).map(|()| c));
    let config = match config {
        Ok(c) => c,
        Err(e) => {
            eprintln!("launch: {e}");
            std::process::exit(2);
        }
    };
    if cli.check {
        shared::say!("{}: valid\n\n{}", cli.config.display(), config.to_toml());
        return;
    }
    match launch(&cli, &config) {
        Ok(Outcome::Finished) => {}
        Ok(Outcome::Failed) => std::process::exit(1),
        Ok(Outcome::Interrupted) => std::process::exit(130),
        Err(e) => {
            eprintln!("launch: {e:#}");
            std::process::exit(1);
        }
    }
}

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
fn check_checkpoints(config: &RunConfig) -> Result<(), String> {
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

/// The configuration of an evaluation of `run`: its own, evaluating its checkpoints.
fn evaluation_config(run: &Path, episodes: u64) -> Result<RunConfig, String> {
    let mut config = RunConfig::load(&run.join(run_dir::CONFIG))
        .map_err(|e| format!("{} is not a run directory: {e}", run.display()))?;
    if config.controller.kind != shared::run_config::ControllerKind::Ddpg {
        return Err(format!(
            "{} is not a DDPG run: nothing to evaluate",
            run.display()
        ));
    }
    if !run.join("checkpoints").is_dir() {
        return Err(format!("{} has no checkpoints/ to evaluate", run.display()));
    }
    take_checkpoint_policy(run, &mut config)?;
    config.name = format!("{}-eval", config.name);
    config.episodes = episodes;
    config.progress_every = 1;
    config.controller.evaluate = Some(
        run.canonicalize()
            .map_err(|e| format!("{}: {e}", run.display()))?,
    );
    config.validate().map_err(|e| e.to_string())?;
    Ok(config)
}

/// The configuration that continues `run` from its checkpoints up to `episodes` in all.
fn resume_config(run: &Path, episodes: Option<u64>) -> Result<RunConfig, String> {
    let mut config = RunConfig::load(&run.join(run_dir::CONFIG))
        .map_err(|e| format!("{} is not a run directory: {e}", run.display()))?;
    if config.controller.kind != shared::run_config::ControllerKind::Ddpg {
        return Err(format!(
            "{} is not a DDPG run: nothing to resume",
            run.display()
        ));
    }
    if !run.join("checkpoints").is_dir() {
        return Err(format!(
            "{} has no checkpoints/ to resume from",
            run.display()
        ));
    }
    take_checkpoint_policy(run, &mut config)?;
    let episodes_csv = run.join(run_dir::EPISODES);
    let log = std::fs::read_to_string(&episodes_csv)
        .map_err(|e| format!("{}: {e}", episodes_csv.display()))?;
    config.first_episode = log.lines().skip(1).filter(|l| !l.trim().is_empty()).count() as u64;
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

fn describe(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exited with status {code}"),
        (None, Some(signal)) => format!("was killed by signal {signal} ({})", signal_name(signal)),
        _ => "ended".into(),
    }
}

fn signal_name(signal: i32) -> &'static str {
    match signal {
        libc::SIGKILL => "SIGKILL",
        libc::SIGTERM => "SIGTERM",
        libc::SIGINT => "SIGINT",
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGABRT => "SIGABRT",
        _ => "signal",
    }
}

fn create_run_dir(runs: &Path, name: &str) -> Result<PathBuf> {
    shared::provenance::create_timestamped_dir(runs, name)
        .with_context(|| format!("creating a run directory in {}", runs.display()))
}

fn spawn(bin_dir: &Path, name: &str, program: &str, args: &[String]) -> Result<Process> {
    let path = bin_dir.join(program);
    let mut command = Command::new(&path);
    command.args(args);
    // SAFETY: prctl is async-signal-safe; it makes the child get SIGTERM if the launcher dies,
    // so no process outlives a launcher that was killed.
    unsafe {
        command.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let child = command
        .spawn()
        .with_context(|| format!("starting {name} ({})", path.display()))?;
    Ok(Process {
        name: name.to_string(),
        child,
        status: None,
    })
}

fn signal_all(processes: &[Process], signal: i32) {
    for p in processes.iter().filter(|p| p.status.is_none()) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(p.child.id() as i32, signal) };
    }
}

/// Waits up to `grace` for every process to end, then kills the rest.
fn reap(processes: &mut [Process], grace: Duration) {
    let start = Instant::now();
    loop {
        for p in processes.iter_mut().filter(|p| p.status.is_none()) {
            if let Ok(Some(s)) = p.child.try_wait() {
                p.status = Some(s);
            }
        }
        if processes.iter().all(|p| p.status.is_some()) {
            return;
        }
        if start.elapsed() > grace {
            signal_all(processes, libc::SIGKILL);
            for p in processes.iter_mut().filter(|p| p.status.is_none()) {
                p.status = p.child.wait().ok();
            }
            return;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn launch(cli: &Cli, config: &RunConfig) -> Result<Outcome> {
    let instance = cli
        .instance
        .clone()
        .unwrap_or_else(|| format!("{}-{}", config.name, std::process::id()));
    validate_instance(&instance)?;
    let bin_dir = match &cli.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .ok_or_else(|| anyhow!("cannot locate the binaries next to the launcher"))?
            .to_path_buf(),
    };
    // Whatever a killed run left in shared memory goes before this one starts.
    let bus = Bus::new(&instance, "launch")?;
    bus.cleanup_dead_nodes();
    if bus.ctl(false).is_ok() {
        anyhow::bail!(
            "instance `{instance}` is already running (its coordinator serves \
             hexapod/{instance}/ctl): choose another --instance"
        );
    }
    drop(bus);
    let run_dir = prepare_run_dir(cli, config)?;

    let terminate = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&terminate))?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&terminate))?;

    shared::say!("instance {instance}: run directory {}", run_dir.display());
    let launched = std::time::SystemTime::now();
    let mut processes = spawn_all(&bin_dir, &instance, &run_dir)?;
    let pids: serde_json::Map<String, serde_json::Value> = processes
        .iter()
        .map(|p| (p.name.clone(), serde_json::Value::from(p.child.id())))
        .collect();
    run_dir::write_json(&run_dir, run_dir::PROCESSES, &pids)?;
    let outcome = watch(&mut processes, &terminate)?;
    merge_latency(&run_dir)?;
    // Only this launch's summary: a resumed run's directory holds the one of the run before.
    let summary = run_dir.join(run_dir::SUMMARY);
    let written_now = std::fs::metadata(&summary)
        .and_then(|m| m.modified())
        .is_ok_and(|t| t >= launched);
    if written_now {
        print_summary(&run_dir)?;
    }
    shared::say!("run directory: {}", run_dir.display());
    Ok(outcome)
}

/// The run directory (a new one, or the resumed run's) with the resolved config and one more
/// line of `revision.txt`.
fn prepare_run_dir(cli: &Cli, config: &RunConfig) -> Result<PathBuf> {
    let run_dir = match &cli.resume {
        Some(run) => run.clone(),
        None => create_run_dir(&cli.runs_dir, &config.name)?,
    };
    std::fs::write(run_dir.join(run_dir::CONFIG), config.to_toml())?;
    // One line per launch of this run directory (a resumed run has several).
    let mut revision = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(run_dir.join(run_dir::REVISION))?;
    std::io::Write::write_all(
        &mut revision,
        (shared::provenance::git_revision() + "\n").as_bytes(),
    )?;
    Ok(run_dir)
}

/// Starts the eight processes of `instance` (stopping those started if one cannot be).
fn spawn_all(bin_dir: &Path, instance: &str, run_dir: &Path) -> Result<Vec<Process>> {
    let config_path = run_dir.join(run_dir::CONFIG);
    let common = |extra: &[&str]| -> Vec<String> {
        let mut args: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
        args.extend([
            "--instance".into(),
            instance.to_string(),
            "--config".into(),
            config_path.display().to_string(),
            "--run-dir".into(),
            run_dir.display().to_string(),
        ]);
        args
    };
    let mut processes = Vec::new();
    let started = (|| -> Result<()> {
        let sim = common(&["serve"]);
        processes.push(spawn(bin_dir, "sim-server", "sim-server", &sim)?);
        for leg in Leg::ALL {
            let name = format!("leg-agent {leg}");
            let args = common(&["--leg", leg.name()]);
            processes.push(spawn(bin_dir, &name, "leg-agent", &args)?);
        }
        let args = common(&["run"]);
        processes.push(spawn(bin_dir, "coordinator", "coordinator", &args)?);
        Ok(())
    })();
    if let Err(e) = started {
        signal_all(&processes, libc::SIGTERM);
        reap(&mut processes, STOP_GRACE);
        return Err(e);
    }
    Ok(processes)
}

/// Watches the processes until the run ends: the coordinator finished and the others
/// followed, one of them failed (the others are stopped), or the user interrupted.
fn watch(processes: &mut [Process], terminate: &AtomicBool) -> Result<Outcome> {
    let coordinator = processes.len() - 1;
    let mut finishing_since: Option<Instant> = None;
    loop {
        if terminate.load(Ordering::Relaxed) {
            eprintln!("launch: interrupted, stopping all processes");
            signal_all(processes, libc::SIGTERM);
            reap(processes, Duration::from_secs(2));
            return Ok(Outcome::Interrupted);
        }
        let mut failed = None;
        for (i, p) in processes.iter_mut().enumerate() {
            if p.status.is_some() {
                continue;
            }
            if let Some(status) = p.child.try_wait()? {
                p.status = Some(status);
                if status.success() {
                    finishing_since.get_or_insert(Instant::now());
                } else {
                    failed = Some(i);
                }
            }
        }
        if let Some(i) = failed {
            let p = &processes[i];
            let how = describe(p.status.expect("ended"));
            eprintln!(
                "launch: {} (pid {}) {how}; stopping the others",
                p.name,
                p.child.id()
            );
            signal_all(processes, libc::SIGTERM);
            reap(processes, STOP_GRACE);
            return Ok(Outcome::Failed);
        }
        if processes.iter().all(|p| p.status.is_some()) {
            let finished = processes[coordinator].status.is_some_and(|s| s.success());
            return Ok(if finished {
                Outcome::Finished
            } else {
                Outcome::Failed
            });
        }
        if let Some(since) = finishing_since
            && since.elapsed() > FINISH_GRACE
        {
            let waiting: Vec<&str> = processes
                .iter()
                .filter(|p| p.status.is_none())
                .map(|p| p.name.as_str())
                .collect();
            let waiting = waiting.join(", ");
            eprintln!("launch: the run ended but {waiting} did not stop; killing");
            reap(processes, Duration::ZERO);
            return Ok(Outcome::Failed);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Collects the per-process latency reports into `latency.json`.
fn merge_latency(run: &Path) -> Result<()> {
    let mut merged = serde_json::Map::new();
    let names =
        std::iter::once("sim".to_string()).chain(Leg::ALL.iter().map(|l| l.name().to_string()));
    for name in names {
        let path = run_dir::process_latency(run, &name);
        if let Ok(text) = std::fs::read_to_string(&path) {
            merged.insert(
                name,
                serde_json::from_str(&text)
                    .with_context(|| format!("reading {}", path.display()))?,
            );
            std::fs::remove_file(&path)?;
        }
    }
    // Processes that never got to write theirs leave an earlier launch's file as it was.
    if !merged.is_empty() {
        run_dir::write_json(run, run_dir::LATENCY, &merged)?;
    }
    Ok(())
}

fn print_summary(run: &Path) -> Result<()> {
    let s = run_dir::read_summary(run)?;
    shared::say!(
        "{}: {} episodes, {} steps in {:.1} s ({:.0} steps/s), mean return {:.2}, last final torso height {:.3} m",
        s.outcome,
        s.episodes,
        s.steps,
        s.wall_seconds,
        s.steps_per_second,
        s.mean_return,
        s.last_final_torso_height,
    );
    Ok(())
}
