//! `launch [CONFIG]` (run through `scripts/launch`): validates a run configuration, creates the
//! run directory, starts sim-server, six leg-agents, the coordinator (and the recorder, when
//! the config says `record`) on one instance's bus,
//! watches them, and stops all of them cleanly when the run ends, when one of them dies or hangs,
//! or on Ctrl-C. Exit status: 0 when the run finished, 1 when a process failed, 2 for a bad
//! config, 130 when interrupted (the logs are written all the same).

mod greedy;
mod preflight;
mod supervise;

use anyhow::{Context, Result, anyhow};
use bus::instance::InstanceLock;
use bus::validate_instance;
use clap::Parser;
use shared::RunConfig;
use shared::messages::Process;
use shared::placement;
use shared::run_dir;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use supervise::{Outcome, Supervisor};

/// How long a launch waits for the processes of an earlier launch of its instance to end.
const INSTANCE_WAIT: Duration = Duration::from_secs(3);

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
    /// Validate the configuration, print it resolved, and exit without starting anything. On
    /// the robot (`[hardware]`) also the dry run: every servo pinged and its model, firmware,
    /// voltage and temperature printed, torque off.
    #[arg(long)]
    check: bool,
    /// Only remove what dead launches left (every launch does this first): the shared memory,
    /// iceoryx2 files, tokens and locks of every instance of this user that no process holds.
    /// Prints what went and exits.
    #[arg(long, conflicts_with_all = ["check", "eval", "resume"])]
    clean: bool,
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
    /// Evaluate under other conditions: a TOML file whose `[latency]` (docs/latency.md,
    /// "Latency per leg"), `[terrain]`, `[faults.<leg>]` and `[perturbation]` tables
    /// (docs/walking-study.md) and `[hardware]` (the real robot, docs/hardware.md) replace the
    /// evaluated run's; the tables it leaves out stay as the run had them. `--eval-latency` is
    /// its former name.
    #[arg(long, value_name = "FILE", requires = "eval", alias = "eval-latency")]
    eval_with: Option<PathBuf>,
    /// Evaluate in real time (`stepping.mode = "real-time"`) instead of the run's stepping.
    #[arg(long, requires = "eval")]
    eval_real_time: bool,
    /// Go on with a DDPG run from its last checkpoint: networks, optimizers, replay buffer and
    /// episode count, in the same run directory (episodes.csv is appended to).
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["config", "eval"])]
    resume: Option<PathBuf>,
    /// With --resume: the total number of episodes to reach (default: the run's own).
    #[arg(long, requires = "resume")]
    episodes: Option<u64>,
    /// Record the bus to RUN_DIR/bus.log (a ninth process, `recorder`), overriding the
    /// config's `record`: off, all, evaluation (only `--eval` runs) or every-N (episodes
    /// numbered 0, N, 2N, …).
    #[arg(long, value_name = "MODE")]
    record: Option<shared::run_config::RecordMode>,
    /// With a `[placement]` in the config: the part this host runs (its processes and a
    /// `bridge` that joins the other parts over Zenoh). The coordinator's part listens
    /// (`network.listen`), the others connect to it (`network.connect`). Default: main.
    #[arg(long, value_name = "NAME")]
    part: Option<String>,
    /// The Zenoh endpoint the coordinator's part listens on, instead of `network.listen`
    /// (e.g. tcp/10.0.0.1:7447).
    #[arg(long, value_name = "ENDPOINT")]
    listen: Option<String>,
    /// A Zenoh endpoint of the coordinator's part, for the other parts, instead of
    /// `network.connect` (e.g. tcp/10.0.0.1:7447); repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
}

fn main() {
    shared::logging::init();
    let cli = Cli::parse();
    if cli.clean {
        match sweep(true) {
            Ok(()) => return,
            Err(e) => {
                eprintln!("launch: {e:#}");
                std::process::exit(1);
            }
        }
    }
    let config = run_config(&cli);
    // Everything the processes will load is checked before anything is written or started.
    let bin_dir = bin_dir(&cli);
    let config = config.and_then(|c| {
        preflight::check_checkpoints(&c)?;
        let bin_dir = bin_dir.as_ref().map_err(|e| e.to_string())?;
        preflight::check_model(&c, bin_dir)?;
        preflight::check_part(&c, cli.part.as_deref(), bin_dir)?;
        Ok(c)
    });
    let config = match config {
        Ok(c) => c,
        Err(e) => {
            eprintln!("launch: {e}");
            std::process::exit(2);
        }
    };
    if cli.check {
        shared::say!("{}: valid\n\n{}", cli.config.display(), config.to_toml());
        if config.hardware.is_some() {
            let dry = bin_dir
                .as_ref()
                .map_err(|e| e.to_string())
                .and_then(|d| preflight::check_robot(&config, d));
            match dry {
                Ok(table) => print!("{table}"),
                Err(e) => {
                    eprintln!("launch: {e}");
                    std::process::exit(2);
                }
            }
        }
        return;
    }
    let outcome = bin_dir.and_then(|bin_dir| launch(&cli, &config, &bin_dir));
    match outcome {
        Ok(Outcome::Finished) => {}
        Ok(Outcome::Failed) => std::process::exit(1),
        Ok(Outcome::Interrupted) => std::process::exit(130),
        Err(e) => {
            eprintln!("launch: {e:#}");
            std::process::exit(1);
        }
    }
}

/// The run's config: the config file's, or that of the run to evaluate or resume, with the
/// command line's overrides; checked.
fn run_config(cli: &Cli) -> Result<RunConfig, String> {
    let mut c = match (&cli.eval, &cli.resume) {
        (Some(run), _) => {
            let mut c = preflight::evaluation_config(run, cli.eval_episodes)?;
            preflight::evaluate_under(&mut c, cli.eval_with.as_deref(), cli.eval_real_time)?;
            c
        }
        (None, Some(run)) => preflight::resume_config(run, cli.episodes)?,
        (None, None) => RunConfig::load(&cli.config).map_err(|e| e.to_string())?,
    };
    if let Some(mode) = cli.record {
        c.record = mode;
    }
    if let Some(listen) = &cli.listen {
        c.network.listen = listen.clone();
    }
    if !cli.connect.is_empty() {
        c.network.connect = cli.connect.clone();
    }
    c.validate().map_err(|e| e.to_string())?;
    Ok(c)
}

/// Removes the files of dead instances of this user (see `bus::instance::sweep`) and says
/// what went (`always`: also when nothing did).
fn sweep(always: bool) -> Result<()> {
    let swept = bus::instance::sweep().context("removing what dead launches left")?;
    let dir = bus::instance::runtime_dir()?;
    if swept.instances.is_empty() {
        if always {
            shared::say!("clean: no dead instance in {}", dir.display());
        }
    } else {
        shared::say!(
            "clean: removed {} files of {} dead instances ({}) from {} and {}",
            swept.files,
            swept.instances.len(),
            swept.instances.join(", "),
            dir.display(),
            bus::instance::SHM_DIR,
        );
    }
    Ok(())
}

/// The directory of the sim-server, leg-agent and coordinator binaries.
fn bin_dir(cli: &Cli) -> Result<PathBuf> {
    match &cli.bin_dir {
        Some(d) => Ok(d.clone()),
        None => Ok(std::env::current_exe()?
            .parent()
            .ok_or_else(|| anyhow!("cannot locate the binaries next to the launcher"))?
            .to_path_buf()),
    }
}

fn create_run_dir(runs: &Path, name: &str) -> Result<PathBuf> {
    shared::provenance::create_timestamped_dir(runs, name)
        .with_context(|| format!("creating a run directory in {}", runs.display()))
}

fn launch(cli: &Cli, config: &RunConfig, bin_dir: &Path) -> Result<Outcome> {
    // Every part of a placed run must name the same instance: by default the config's name.
    let instance = cli.instance.clone().unwrap_or_else(|| {
        if config.is_placed() {
            config.name.clone()
        } else {
            format!("{}-{}", config.name, std::process::id())
        }
    });
    validate_instance(&instance)?;
    sweep(false)?;
    // Held by this launch and its processes: whatever an earlier launch of the instance left
    // goes first, and a running one is named.
    let lock = InstanceLock::acquire(&instance, INSTANCE_WAIT)?;
    let run_dir = prepare_run_dir(cli, config)?;

    let terminate = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&terminate))?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&terminate))?;

    shared::say!("instance {instance}: run directory {}", run_dir.display());
    let launched = std::time::SystemTime::now();
    lock.inherit()?;
    let hung_after = Duration::from_millis(config.stepping.timeout_ms);
    let (roles, bridge) = share(cli, config, &instance, &run_dir)?;
    let mut processes = Supervisor::start(supervise::Launch {
        bin_dir,
        instance: &instance,
        run_dir: &run_dir,
        hung_after,
        latency: &config.latency,
        robot: config.hardware.is_some(),
        roles: &roles,
        bridge,
    })?;
    let pids = processes.pids();
    let launcher = ("launch".to_string(), std::process::id());
    lock.record_holders(&[&[launcher][..], &pids].concat())?;
    let pids: serde_json::Map<String, serde_json::Value> = pids
        .into_iter()
        .map(|(name, pid)| (name, serde_json::Value::from(pid)))
        .collect();
    run_dir::write_json(&run_dir, run_dir::PROCESSES, &pids)?;
    let mut greedy = greedy::GreedyEvaluations::for_run(config, &run_dir, &instance)?;
    let outcome = processes.watch(&terminate, &mut || match &mut greedy {
        Some(g) => g.poll(),
        None => Ok(()),
    })?;
    drop(lock);
    run_dir::merge_latency(&run_dir, true)?;
    // Only this launch's summary: a resumed run's directory holds the one of the run before.
    let summary = run_dir.join(run_dir::SUMMARY);
    let written_now = std::fs::metadata(&summary)
        .and_then(|m| m.modified())
        .is_ok_and(|t| t >= launched);
    if let Some(g) = &mut greedy
        && written_now
        && outcome != Outcome::Failed
    {
        g.finish(outcome == Outcome::Interrupted || terminate.load(Ordering::Relaxed))?;
    }
    shared::say!("run directory: {}", run_dir.display());
    if written_now {
        // The walk's line last: it is what a user reads the run by.
        let greedy_walk = greedy.as_ref().and_then(|g| g.walk_to_report());
        print_summary(&run_dir, config.evaluating(), greedy_walk)?;
    }
    Ok(outcome)
}

/// The processes this host runs and, for a placed run, the bridge's arguments (its part is
/// written to the run directory's `part.json`).
fn share(
    cli: &Cli,
    config: &RunConfig,
    instance: &str,
    run_dir: &Path,
) -> Result<(Vec<Process>, Option<Vec<String>>)> {
    if !config.is_placed() {
        return Ok((Process::all(config.records()), None));
    }
    let name = cli.part.as_deref().unwrap_or(placement::MAIN_PART);
    let part = placement::part(&config.placement, name, config.records())?;
    let network = &config.network;
    let endpoints = if part.hub {
        vec![network.listen.clone()]
    } else {
        network.connect.clone()
    };
    let record = serde_json::json!({
        "part": part.name,
        "instance": instance,
        "processes": part.roles.iter().map(|r| r.short_name()).collect::<Vec<_>>(),
        "parts": part.parts,
        "hub": part.hub,
        if part.hub { "listen" } else { "connect" }: endpoints,
        "exports": part.exports.iter().map(|t| t.name()).collect::<Vec<_>>(),
        "imports": part.imports.iter().map(|t| t.name()).collect::<Vec<_>>(),
    });
    run_dir::write_json(run_dir, run_dir::PART, &record)?;
    shared::say!(
        "part {} of {}: {} ({})",
        part.name,
        part.parts.join(", "),
        record["processes"]
            .as_array()
            .map(|a| a
                .iter()
                .filter_map(|v| v.as_str())
                .collect::<Vec<_>>()
                .join(" "))
            .unwrap_or_default(),
        if part.hub {
            format!("listening on {}", network.listen)
        } else {
            format!("connecting to {}", network.connect.join(", "))
        }
    );
    let mut args = vec!["--part".to_string(), part.name.clone()];
    for e in &network.connect {
        args.extend(["--connect".to_string(), e.clone()]);
    }
    args.extend(["--listen".to_string(), network.listen.clone()]);
    Ok((part.roles, Some(args)))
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

/// The run's summary; its walk as the greedy walk of an evaluation (`evaluating`) or of the
/// training's last greedy evaluation (`greedy`), or else as the training episodes' walk, with
/// their exploration noise, which is not what the run learned.
fn print_summary(
    run: &Path,
    evaluating: bool,
    greedy: Option<(&run_dir::Greedy, &run_dir::Summary, PathBuf)>,
) -> Result<()> {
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
    match (s.steps_to_bar, s.time_to_bar_s) {
        (Some(steps), Some(t)) => shared::say!(
            "walking bar: met by the greedy walk of the snapshot at {steps} steps, known after \
             {t:.0} s"
        ),
        _ if greedy.is_some() => shared::say!("walking bar: no greedy evaluation met it"),
        _ => {}
    }
    let (walk, what) = match &greedy {
        Some((g, eval, networks)) => (
            eval.walk,
            format!(
                "greedy walk of the actors at {} steps (scripts/launch --eval {})",
                g.steps,
                networks.display()
            ),
        ),
        None if evaluating => (s.walk, "greedy walk".to_string()),
        None => (
            s.walk,
            "training walk (with exploration noise; the greedy walk: scripts/launch --eval \
             RUN_DIR)"
                .to_string(),
        ),
    };
    if let Some(w) = &walk {
        print_walk(w, &what);
    }
    if let Some(t) = &s.tracking {
        print_tracking(t);
    }
    Ok(())
}

/// A walk's measures against the walking bar, as `what` walked.
fn print_walk(w: &run_dir::WalkMeasures, what: &str) {
    let miss = w.shortfalls();
    shared::say!(
        "{what}: {:.3} m/s over {:.2} m, lateral drift {:.1} %, torso up {:.1} % of steps, \
         max roll {:.1}° pitch {:.1}°, {}, swing {:.0}–{:.0} %, cost of transport {:.2}; {}",
        w.speed_m_s,
        w.distance_m,
        100.0 * w.lateral_drift_fraction,
        100.0 * w.height_ok_fraction,
        w.max_roll_deg,
        w.max_pitch_deg,
        if w.fell { "fell" } else { "no fall" },
        100.0 * w.swing_fraction_min,
        100.0 * w.swing_fraction_max,
        w.cost_of_transport,
        if miss.is_empty() {
            "meets the walking bar".to_string()
        } else {
            format!("below the walking bar: {}", miss.join(", "))
        }
    );
}

/// A steered walk's evaluation: each segment of the schedule, the means and the steering bar.
fn print_tracking(t: &run_dir::Tracking) {
    shared::say!(
        "segment          command (vx, vy, wz)   measured (vx, vy, wz)   error xy  error yaw"
    );
    for s in &t.segments {
        match s.steps {
            0 => shared::say!("{:<16} not reached", s.name),
            _ => shared::say!(
                "{:<16} {:>5.2} {:>5.2} {:>5.2}      {:>6.3} {:>6.3} {:>6.3}    {:>6.3}    {:>6.3}",
                s.name,
                s.command_vx,
                s.command_vy,
                s.command_wz,
                s.vx,
                s.vy,
                s.wz,
                s.error_vel_xy,
                s.error_vel_yaw
            ),
        }
    }
    let miss = t.shortfalls();
    shared::say!(
        "tracking: error_vel_xy {:.3} m/s, error_vel_yaw {:.3} rad/s, {:.1} cm standing still, {} of {} segments, {}; {}",
        t.error_vel_xy,
        t.error_vel_yaw,
        100.0 * t.still_m,
        t.segments_reached,
        t.segments.len(),
        if t.fell { "fell" } else { "no fall" },
        if miss.is_empty() {
            "meets the steering bar".to_string()
        } else {
            format!("below the steering bar: {}", miss.join(", "))
        }
    );
}
