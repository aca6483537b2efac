//! `experiment FILE [--quick]`: runs every training of an experiment file, as many at once as
//! `--jobs` allows (each a full set of processes under its own instance name), evaluates each
//! trained controller greedily, then writes the table (ours beside the paper's) and the figures
//! into the experiment directory. A walking study file (`from = "walk"`, no trainings) instead
//! evaluates an experiment's trained controllers under its conditions (see `study.rs`).

mod study;

use anyhow::{Context, Result, bail};
use clap::Parser;
use experiment::report::{self, Manifest, ManifestTraining};
use experiment::spec::{Experiment, Training};
use experiment::study::latency::{self, LatencyStudy};
use experiment::study::{Layout, Trained, inapplicable, instance_name};
use shared::run_dir;
use std::collections::{HashSet, VecDeque};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(
    name = "experiment",
    version,
    about = "Run a set of trainings (e.g. the paper's Table I) and report them with figures; or \
             evaluate trained ones under a study's conditions (experiments/walking-study.toml)"
)]
pub struct Cli {
    /// Experiment file (TOML), e.g. experiments/table1.toml; or an experiment directory to
    /// continue: its trainings that did not finish (interrupted, failed) run again from the
    /// start, the finished ones are kept (with the `[study]` evaluations they lack run), and the
    /// report is redone. A walking study file
    /// (experiments/walking-study.toml) or directory: its evaluations, likewise.
    file: PathBuf,
    /// Use the file's [quick] preset (fewer, shorter episodes) to try the experiment in minutes.
    #[arg(long)]
    quick: bool,
    /// Run every training for this many episodes instead of the file's (the experiment
    /// directory's name gets `-e<N>`), e.g. a shorter version of a long protocol.
    #[arg(long, conflicts_with = "quick")]
    episodes: Option<u64>,
    /// Trainings run at once (default: one per two cores, since a training keeps two cores
    /// busy: the physics and the learner run in parallel).
    #[arg(long)]
    jobs: Option<usize>,
    /// Directory that receives the experiment directory `<name>-<time>/`.
    #[arg(long, default_value = "runs/experiments")]
    out: PathBuf,
    /// Directory of the launch, sim-server, leg-agent and coordinator binaries
    /// (default: this binary's).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Seconds between progress lines.
    #[arg(long, default_value_t = 10)]
    progress_every: u64,
    /// Run only these trainings of the file (names, comma-separated or repeated), e.g. the
    /// seeds one sitting did not reach; the report covers these alone.
    #[arg(long, value_delimiter = ',', value_name = "NAME")]
    only: Vec<String>,
    /// A walking study: the experiment directories whose trained controllers it evaluates
    /// (repeatable; where a training is in several, the newest directory's). Default: every
    /// `<from>-<time>` directory in --out (`<from>-quick-<time>` with --quick). An experiment:
    /// where to find the earlier training a stage starts `from` if this one does not run it.
    #[arg(long, value_name = "DIR")]
    trained: Vec<PathBuf>,
}

/// What a worker reports.
enum Event {
    Started(usize),
    /// A training has run this many control steps.
    Steps(usize, u64),
    Evaluating(usize),
    Finished(usize, Result<(), String>),
}

fn main() {
    let cli = Cli::parse();
    let is_study = cli.file.join(experiment::study::walking::PLAN).is_file()
        || experiment::study::walking::is_study_file(&cli.file);
    if is_study {
        let result = launch_path(&cli).and_then(|launch| {
            let (dir, plan) = if cli.file.is_dir() {
                study::continue_study(&cli.file)?
            } else {
                study::new_study(&cli)?
            };
            study::run(&cli, &launch, &dir, &plan)
        });
        exit_with(result);
    }
    let plan = if cli.file.join("manifest.json").is_file() {
        continue_plan(&cli.file)
    } else {
        match Experiment::load(&cli.file, cli.quick) {
            Ok(_) if cli.episodes == Some(0) => {
                eprintln!("experiment: --episodes must be at least 1");
                std::process::exit(2);
            }
            Ok(mut e) => {
                if let Some(n) = cli.episodes {
                    e.name = format!("{}-e{n}", e.name);
                    e.trainings.iter_mut().for_each(|t| t.config.episodes = n);
                }
                if let Err(unknown) = keep_only(&mut e.trainings, &cli.only) {
                    eprintln!(
                        "experiment: --only {unknown}: no such training in {} (it has {})",
                        cli.file.display(),
                        e.trainings
                            .iter()
                            .map(|t| t.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    );
                    std::process::exit(2);
                }
                new_plan(&cli, e)
            }
            Err(e) => {
                eprintln!("experiment: {e}");
                std::process::exit(2);
            }
        }
    };
    exit_with(plan.and_then(|plan| run(&cli, plan)));
}

/// Exits 0 when done, 130 when interrupted, 1 with the error.
fn exit_with(result: Result<bool>) -> ! {
    match result {
        Ok(true) => std::process::exit(0),
        Ok(false) => std::process::exit(130),
        Err(e) => {
            eprintln!("experiment: {e:#}");
            std::process::exit(1);
        }
    }
}

/// The launcher: in --bin-dir, or beside this binary.
fn launch_path(cli: &Cli) -> Result<PathBuf> {
    let bin_dir = match &cli.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .context("the binary's directory")?
            .to_path_buf(),
    };
    let launch = bin_dir.join("launch");
    if !launch.is_file() {
        bail!("no launch binary in {}", bin_dir.display());
    }
    Ok(launch)
}

/// Keeps the trainings named in `only` (all of them when it is empty); the first name that
/// names none is the error.
fn keep_only(trainings: &mut Vec<Training>, only: &[String]) -> Result<(), String> {
    if let Some(unknown) = only
        .iter()
        .find(|n| !trainings.iter().any(|t| &t.name == *n))
    {
        return Err(unknown.clone());
    }
    if !only.is_empty() {
        trainings.retain(|t| only.contains(&t.name));
    }
    Ok(())
}

/// What to run: the experiment directory, its trainings, and which of them still need a run.
struct TrainingPlan {
    dir: PathBuf,
    name: String,
    eval_episodes: u64,
    eval_nominal: bool,
    trainings: Vec<Training>,
    todo: Vec<usize>,
    study: Option<LatencyStudy>,
}

/// What follows each training: its greedy evaluation, and the study's conditions.
#[derive(Clone)]
struct Evaluations {
    episodes: u64,
    /// In the nominal world (`eval_nominal`).
    nominal: bool,
    study: Option<LatencyStudy>,
}

/// A new experiment directory for `experiment`, with every training to run.
fn new_plan(cli: &Cli, experiment: Experiment) -> Result<TrainingPlan> {
    let name = if cli.quick {
        format!("{}-quick", experiment.name)
    } else {
        experiment.name.clone()
    };
    let dir = shared::provenance::create_timestamped_dir(&cli.out, &name)
        .with_context(|| format!("creating the experiment directory in {}", cli.out.display()))?;
    std::fs::write(
        dir.join("revision.txt"),
        shared::provenance::git_revision() + "\n",
    )?;
    std::fs::copy(&cli.file, dir.join("experiment.toml"))?;
    let manifest = Manifest {
        name: experiment.name.clone(),
        quick: cli.quick,
        trainings: experiment
            .trainings
            .iter()
            .map(|t| ManifestTraining {
                name: t.name.clone(),
                policy: t.policy,
                seed: t.seed,
                paper: t.paper.map(|p| (p.mean, p.sd)),
                from: t.from.clone(),
            })
            .collect(),
        eval_episodes: experiment.eval_episodes,
        eval_nominal: experiment.eval_nominal,
        study: experiment.study.clone(),
    };
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::to_string_pretty(&manifest)?,
    )?;
    for t in &experiment.trainings {
        let tdir = dir.join(&t.name);
        std::fs::create_dir_all(&tdir)?;
        std::fs::write(tdir.join("config.toml"), toml::to_string(&t.config)?)?;
    }
    Ok(TrainingPlan {
        dir,
        name,
        eval_episodes: experiment.eval_episodes,
        eval_nominal: experiment.eval_nominal,
        todo: (0..experiment.trainings.len()).collect(),
        trainings: experiment.trainings,
        study: experiment.study,
    })
}

/// Whether the finished training `t` of the experiment in `dir` has latency-study
/// evaluations left to run (interrupted, failed, or never begun).
fn study_left(dir: &Path, t: &ManifestTraining, study: Option<&LatencyStudy>) -> bool {
    let Some(study) = study else {
        return false;
    };
    let trained = Trained {
        name: t.name.clone(),
        policy: t.policy,
        seed: t.seed,
        run: report::find_run(&dir.join(&t.name)).unwrap_or_default(),
    };
    let layout = Layout::latency(dir);
    (study.conditions.iter()).any(|c| {
        inapplicable(&trained, c, latency::WORLD).is_none()
            && !report::run_finished(&layout.eval_dir(&t.name, &c.name))
    })
}

/// An existing experiment directory: the trainings without a finished run (and evaluation)
/// run again, what an unfinished one left moved to `<training>.unfinished-<n>/`; a finished
/// one whose latency study is not complete runs the evaluations it lacks.
fn continue_plan(dir: &Path) -> Result<TrainingPlan> {
    let path = dir.join("manifest.json");
    let manifest: Manifest = serde_json::from_str(
        &std::fs::read_to_string(&path).with_context(|| path.display().to_string())?,
    )
    .with_context(|| path.display().to_string())?;
    let mut trainings = Vec::new();
    let mut todo = Vec::new();
    for (i, t) in manifest.trainings.iter().enumerate() {
        let tdir = dir.join(&t.name);
        let config_path = tdir.join("config.toml");
        let config = shared::RunConfig::load(&config_path)
            .with_context(|| format!("training `{}`", t.name))?;
        if !report::training_finished(&tdir) {
            if std::fs::read_dir(&tdir)?
                .flatten()
                .any(|e| e.path().is_dir())
            {
                let aside = (1..)
                    .map(|n| dir.join(format!("{}.unfinished-{n}", t.name)))
                    .find(|p| !p.exists())
                    .expect("an unbounded range has a free name");
                std::fs::rename(&tdir, &aside)?;
                std::fs::create_dir_all(&tdir)?;
                std::fs::copy(aside.join("config.toml"), &config_path)?;
            }
            todo.push(i);
        } else if study_left(dir, t, manifest.study.as_ref()) {
            todo.push(i); // finished, and its study's evaluations run now
        }
        trainings.push(Training {
            name: t.name.clone(),
            policy: t.policy,
            seed: t.seed,
            paper: t.paper(),
            config,
            from: t.from.clone(),
        });
    }
    let quick = if manifest.quick { "-quick" } else { "" };
    Ok(TrainingPlan {
        dir: dir.to_path_buf(),
        name: format!("{}{quick}", manifest.name),
        eval_episodes: manifest.eval_episodes,
        eval_nominal: manifest.eval_nominal,
        trainings,
        todo,
        study: manifest.study,
    })
}

fn run(cli: &Cli, plan: TrainingPlan) -> Result<bool> {
    let launch = launch_path(cli)?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let jobs = cli
        .jobs
        .unwrap_or(cores / 2)
        .clamp(1, plan.todo.len().max(1));
    let total = plan.trainings.len();
    println!(
        "experiment {}: {total} trainings, {} to run, {jobs} at once; directory {}",
        plan.name,
        plan.todo.len(),
        plan.dir.display()
    );
    let interrupted = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, Arc::clone(&interrupted))?;
    }
    let (rx, workers) = start_workers(&plan, jobs, &launch, &cli.trained, &interrupted);
    let mut board = Board::new(&plan.trainings, &plan.todo);
    let mut last_print = Instant::now();
    loop {
        match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(event) => board.handle(event),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        }
        if last_print.elapsed() >= Duration::from_secs(cli.progress_every.max(1)) {
            last_print = Instant::now();
            println!("{}", board.line());
        }
    }
    for w in workers {
        let _ = w.join();
    }
    finish(&plan, jobs, &board, interrupted.load(Ordering::Relaxed))
}

/// `jobs` threads, each taking the next training of the plan and running it to its end.
fn start_workers(
    plan: &TrainingPlan,
    jobs: usize,
    launch: &Path,
    trained: &[PathBuf],
    interrupted: &Arc<AtomicBool>,
) -> (Receiver<Event>, Vec<JoinHandle<()>>) {
    let queue = Arc::new(Mutex::new(
        plan.todo.iter().copied().collect::<VecDeque<_>>(),
    ));
    let (tx, rx) = channel();
    let trainings = Arc::new(plan.trainings.clone());
    let stages = Arc::new(Stages {
        names: plan.trainings.iter().map(|t| t.name.clone()).collect(),
        todo: plan.todo.iter().copied().collect(),
        done: Mutex::new(HashSet::new()),
        elsewhere: trained.to_vec(),
    });
    let workers = (0..jobs)
        .map(|_| {
            let (queue, tx, trainings, interrupted, stages) = (
                Arc::clone(&queue),
                tx.clone(),
                Arc::clone(&trainings),
                Arc::clone(interrupted),
                Arc::clone(&stages),
            );
            let evaluations = Evaluations {
                episodes: plan.eval_episodes,
                nominal: plan.eval_nominal,
                study: plan.study.clone(),
            };
            let (launch, dir) = (launch.to_path_buf(), plan.dir.clone());
            std::thread::spawn(move || {
                while !interrupted.load(Ordering::Relaxed) {
                    let Some(i) = queue.lock().expect("queue").pop_front() else {
                        break;
                    };
                    let training = &trainings[i];
                    let result = stages
                        .start_from(training, &dir, &interrupted)
                        .and_then(|()| {
                            train_and_evaluate(
                                i,
                                training,
                                &launch,
                                &dir,
                                &evaluations,
                                &tx,
                                &interrupted,
                            )
                        });
                    stages.done.lock().expect("stages").insert(i);
                    let _ = tx.send(Event::Finished(i, result.map_err(|e| format!("{e:#}"))));
                }
            })
        })
        .collect();
    (rx, workers)
}

/// The trainings of a sitting, for a curriculum's stages (`from`): which are still to run
/// and which have ended (finished or failed).
struct Stages {
    names: Vec<String>,
    todo: HashSet<usize>,
    done: Mutex<HashSet<usize>>,
    /// Experiment directories to find an earlier training in when this one has not run it
    /// (`--trained`), the last given first.
    elsewhere: Vec<PathBuf>,
}

impl Stages {
    /// A stage of a curriculum waits for the training it starts `from` to end (if this
    /// sitting runs it), then its config resumes from that one's run.
    fn start_from(&self, training: &Training, dir: &Path, interrupted: &AtomicBool) -> Result<()> {
        let Some(from) = &training.from else {
            return Ok(());
        };
        if let Some(source) = self.names.iter().position(|n| n == from) {
            while self.todo.contains(&source)
                && !self.done.lock().expect("stages").contains(&source)
            {
                if interrupted.load(Ordering::Relaxed) {
                    bail!("interrupted");
                }
                std::thread::sleep(Duration::from_millis(500));
            }
        }
        let finished = |d: &Path| {
            let source = d.join(from);
            report::find_run(&source).filter(|_| report::training_finished(&source))
        };
        let run = std::iter::once(dir)
            .chain(self.elsewhere.iter().rev().map(PathBuf::as_path))
            .find_map(finished)
            .with_context(|| {
                format!(
                    "`{}` starts from `{from}`, which has no finished training in {} (run it \
                     first: --only {from}, or name the experiment directory that has it: \
                     --trained DIR)",
                    training.name,
                    dir.display()
                )
            })?;
        let path = dir.join(&training.name).join("config.toml");
        let mut config = shared::RunConfig::load(&path)?;
        config.controller.resume = Some(run.canonicalize()?);
        std::fs::write(&path, toml::to_string(&config)?)?;
        Ok(())
    }
}

/// What the progress line shows: each training's state and control steps done (of its step
/// budget, or of its episodes × episode steps).
struct Board<'a> {
    trainings: &'a [Training],
    episodes: Vec<u64>,
    done: Vec<u64>,
    state: Vec<&'static str>,
    finished: usize,
    /// Steps of trainings finished before this session (an experiment continued).
    already_done: u64,
    failures: Vec<String>,
    start: Instant,
}

impl<'a> Board<'a> {
    fn new(trainings: &'a [Training], todo: &[usize]) -> Board<'a> {
        let episodes: Vec<u64> = trainings
            .iter()
            .map(|t| match t.config.total_steps {
                0 => t.config.episodes * t.config.episode_steps,
                budget => budget.min(t.config.episodes * t.config.episode_steps),
            })
            .collect();
        let mut done = episodes.clone();
        let mut state = vec!["done"; trainings.len()];
        for &i in todo {
            done[i] = 0;
            state[i] = "waiting";
        }
        Board {
            trainings,
            already_done: done.iter().sum(),
            finished: trainings.len() - todo.len(),
            episodes,
            done,
            state,
            failures: Vec::new(),
            start: Instant::now(),
        }
    }

    fn handle(&mut self, event: Event) {
        let total = self.trainings.len();
        match event {
            Event::Started(i) => self.state[i] = "training",
            Event::Steps(i, k) => self.done[i] = k,
            Event::Evaluating(i) => self.state[i] = "evaluating",
            Event::Finished(i, result) => {
                self.finished += 1;
                let finished = self.finished;
                self.state[i] = "done";
                self.done[i] = self.episodes[i];
                let name = &self.trainings[i].name;
                match result {
                    Ok(()) => println!(
                        "[{finished}/{total}] {name} finished after {}",
                        clock(self.start.elapsed())
                    ),
                    Err(e) => {
                        self.state[i] = "failed";
                        println!("[{finished}/{total}] {name} FAILED: {e}");
                        self.failures.push(name.clone());
                    }
                }
            }
        }
    }

    fn line(&self) -> String {
        let all: u64 = self.episodes.iter().sum();
        let so_far: u64 = self.done.iter().sum();
        let elapsed = self.start.elapsed().as_secs_f64();
        // The rate of this session: trainings finished before a continue do not count.
        let this_session = so_far - self.already_done;
        let eta = if this_session > 0 {
            let left = elapsed * (all - so_far) as f64 / this_session as f64;
            clock(Duration::from_secs_f64(left))
        } else {
            "?".into()
        };
        let running: Vec<String> = (0..self.trainings.len())
            .filter(|&i| matches!(self.state[i], "training" | "evaluating"))
            .map(|i| {
                let evaluating = if self.state[i] == "evaluating" {
                    " (evaluating)"
                } else {
                    ""
                };
                let name = &self.trainings[i].name;
                format!("{name} {}/{}{evaluating}", self.done[i], self.episodes[i])
            })
            .collect();
        format!(
            "trainings done {}/{}  steps {so_far}/{all}  elapsed {}  ETA {eta}  running: {}",
            self.finished,
            self.trainings.len(),
            clock(self.start.elapsed()),
            running.join(", ")
        )
    }
}

/// The report, the wall clock, and the exit: false when interrupted, an error on failures.
fn finish(plan: &TrainingPlan, jobs: usize, board: &Board, interrupted: bool) -> Result<bool> {
    let wall = board.start.elapsed();
    let mut table = report::report_experiment(&plan.dir).context("writing the report")?;
    if let Some(study) = experiment::report::latency_study(&plan.dir).context("the study")? {
        table = format!("{table}\n\nLatency study (mean reward per step):\n\n{study}");
    }
    let mut clock_file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(plan.dir.join("wall-clock.txt"))?;
    writeln!(
        clock_file,
        "{:.0} s ({}) for {} trainings, {jobs} at once",
        wall.as_secs_f64(),
        clock(wall),
        plan.todo.len()
    )?;
    println!("\n{table}");
    println!(
        "{} of {} trainings in {}; table, figures and logs in {}",
        board.finished - board.failures.len(),
        plan.trainings.len(),
        clock(wall),
        plan.dir.display()
    );
    if interrupted {
        println!("interrupted: the table covers the trainings that finished");
        return Ok(false);
    }
    if !board.failures.is_empty() {
        let failures = &board.failures;
        bail!(
            "{} training(s) failed: {}",
            failures.len(),
            failures.join(", ")
        );
    }
    Ok(true)
}

pub fn clock(d: Duration) -> String {
    let s = d.as_secs();
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// Runs `launch` to its end with its output in `log` (and `<log>.stderr.log`), calling `tick`
/// every 50 ms; stops it on interruption.
pub fn launch_and_follow(
    mut command: Command,
    log: &Path,
    mut tick: impl FnMut(),
    interrupted: &AtomicBool,
) -> Result<()> {
    let err_log = log.with_extension("stderr.log");
    let stderr = std::fs::File::create(&err_log).with_context(|| err_log.display().to_string())?;
    let stdout = std::fs::File::create(log).with_context(|| log.display().to_string())?;
    let mut child: Child = command
        .stdout(stdout)
        .stderr(stderr)
        .spawn()
        .context("starting launch")?;
    let mut signalled = false;
    loop {
        tick();
        if let Some(status) = child.try_wait()? {
            tick();
            if !status.success() {
                bail!("launch {status}; see {}", err_log.display());
            }
            return Ok(());
        }
        if interrupted.load(Ordering::Relaxed) && !signalled {
            // The launcher stops its processes and flushes the logs on SIGINT.
            unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
            signalled = true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn train_and_evaluate(
    i: usize,
    training: &Training,
    launch: &Path,
    dir: &Path,
    evaluations: &Evaluations,
    tx: &Sender<Event>,
    interrupted: &AtomicBool,
) -> Result<()> {
    let tdir = dir.join(&training.name);
    let exp = dir
        .file_name()
        .map(|n| n.to_string_lossy().len())
        .unwrap_or_default();
    let instance = |what: &str| {
        instance_name(&format!(
            "x{}-{}-{what}-{exp}",
            std::process::id(),
            training.name
        ))
    };
    let _ = tx.send(Event::Started(i));
    // A training that finished before (an experiment continued for its study's evaluations)
    // is not run again.
    let run = match report::training_finished(&tdir) {
        true => report::find_run(&tdir).context("the training left no run directory")?,
        false => train(i, launch, &tdir, evaluations, tx, &instance, interrupted)?,
    };
    let Some(study) = &evaluations.study else {
        return Ok(());
    };
    let trained = Trained {
        name: training.name.clone(),
        policy: training.policy,
        seed: training.seed,
        run,
    };
    run_study(study, &trained, launch, dir, &instance, interrupted)
}

/// The training `i` in `tdir` and its greedy evaluation; its run directory.
fn train(
    i: usize,
    launch: &Path,
    tdir: &Path,
    evaluations: &Evaluations,
    tx: &Sender<Event>,
    instance: &dyn Fn(&str) -> String,
    interrupted: &AtomicBool,
) -> Result<PathBuf> {
    let tdir = tdir.to_path_buf();
    let mut train = Command::new(launch);
    train
        .arg(tdir.join("config.toml"))
        .args(["--instance", &instance("train"), "--runs-dir"])
        .arg(&tdir);
    // Progress comes from the run's `progress.json`, rewritten after every episode.
    let mut seen = 0;
    let follow = || {
        let done = report::find_run(&tdir)
            .and_then(|run| run_dir::read_progress(&run))
            .map_or(0, |p| p.steps);
        if done != seen {
            seen = done;
            let _ = tx.send(Event::Steps(i, done));
        }
    };
    launch_and_follow(train, &tdir.join("train.log"), follow, interrupted)?;
    if interrupted.load(Ordering::Relaxed) {
        bail!("interrupted");
    }
    let run = report::find_run(&tdir).context("the training left no run directory")?;
    let _ = tx.send(Event::Evaluating(i));
    let eval = evaluation(launch, &run, &tdir, evaluations, &instance("eval"))?;
    launch_and_follow(eval, &tdir.join("eval.log"), || {}, interrupted)?;
    Ok(run)
}

/// `launch --eval RUN`: the greedy evaluation, `episodes` long, of the training in `run` into
/// `runs_dir`, on bus instance `instance`; the one command of every evaluation an experiment or
/// a study runs (a condition adds `--eval-with`).
pub fn eval_command(
    launch: &Path,
    run: &Path,
    episodes: u64,
    instance: &str,
    runs_dir: &Path,
) -> Command {
    let mut eval = Command::new(launch);
    eval.arg("--eval")
        .arg(run)
        .args(["--eval-episodes", &episodes.to_string()])
        .args(["--instance", instance, "--runs-dir"])
        .arg(runs_dir);
    eval
}

/// The greedy evaluation of the training in `run` into `tdir/eval` (in the nominal world with
/// `eval_nominal`: its tables written to `tdir/nominal.toml`).
fn evaluation(
    launch: &Path,
    run: &Path,
    tdir: &Path,
    evaluations: &Evaluations,
    instance: &str,
) -> Result<Command> {
    let mut eval = eval_command(
        launch,
        run,
        evaluations.episodes,
        instance,
        &tdir.join("eval"),
    );
    if evaluations.nominal {
        let nominal = tdir.join("nominal.toml");
        std::fs::write(&nominal, experiment::study::nominal_toml()?)?;
        eval.arg("--eval-with").arg(&nominal);
    }
    Ok(eval)
}

/// The latency study: the controller trained in `run` evaluated again under each condition,
/// into `<training>/study/<condition>/`.
fn run_study(
    study: &LatencyStudy,
    trained: &Trained,
    launch: &Path,
    dir: &Path,
    instance: &dyn Fn(&str) -> String,
    interrupted: &AtomicBool,
) -> Result<()> {
    let layout = Layout::latency(dir);
    for c in &study.conditions {
        if interrupted.load(Ordering::Relaxed) {
            bail!("interrupted");
        }
        if let Some(why) = inapplicable(trained, c, latency::WORLD) {
            println!("{} under {}: not run, {why}", trained.name, c.name);
            continue;
        }
        if report::run_finished(&layout.eval_dir(&trained.name, &c.name)) {
            continue; // an experiment continued: this one ran before
        }
        let eval = layout.prepare(trained, c, latency::WORLD)?;
        let instance = instance(&format!("s-{}", c.name));
        study::run_evaluation(launch, &eval, study.eval_episodes, &instance, interrupted)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn training(name: &str) -> Training {
        Training {
            name: name.into(),
            policy: shared::run_config::PolicyKind::Tripod,
            seed: 1,
            paper: None,
            config: shared::RunConfig::default(),
            from: None,
        }
    }

    #[test]
    fn only_keeps_the_named_trainings_in_file_order_and_refuses_an_unknown_name() {
        let names = |ts: &[Training]| ts.iter().map(|t| t.name.clone()).collect::<Vec<_>>();
        let mut all = vec![training("a-1"), training("b-1"), training("b-2")];
        keep_only(&mut all, &[]).unwrap();
        assert_eq!(names(&all), ["a-1", "b-1", "b-2"]);
        keep_only(&mut all, &["b-2".into(), "a-1".into()]).unwrap();
        assert_eq!(names(&all), ["a-1", "b-2"]);
        assert_eq!(keep_only(&mut all, &["c".into()]), Err("c".into()));
        assert_eq!(names(&all), ["a-1", "b-2"]);
    }
}
