//! `experiment experiments/walking-study.toml`: the walking study's evaluations, as many at
//! once as `--jobs` allows, into `<out>/<name>-<time>/<training>/<condition>/`; then its report
//! (`experiment::study::walking`). `experiment DIR` on a study directory runs what is missing.
//! [`run_evaluation`] runs every evaluation of both studies, the latency study's too.

use crate::{Cli, clock, eval_command, launch_and_follow};
use anyhow::{Context, Result, bail};
use experiment::study::walking::{self, PLAN, Plan, Sources, WalkingStudy};
use experiment::study::{Evaluation, Layout, inapplicable, instance_name};
use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A new study directory for the study file `cli.file`.
pub fn new_study(cli: &Cli) -> Result<(PathBuf, Plan)> {
    let study = WalkingStudy::load(&cli.file, cli.quick)?;
    let sources = if cli.trained.is_empty() {
        Sources::Newest(std::path::absolute(&cli.out)?)
    } else {
        let dirs = cli.trained.iter().map(std::path::absolute);
        Sources::Dirs(dirs.collect::<Result<_, _>>()?)
    };
    let mut plan = Plan::new(study, sources);
    if !cli.only.is_empty() {
        let trained = &plan.trained;
        if let Some(unknown) = (cli.only.iter()).find(|n| !trained.iter().any(|t| &t.name == *n)) {
            bail!("--only {unknown}: no finished training of that name");
        }
        plan.trained.retain(|t| cli.only.contains(&t.name));
        plan.sources = Sources::Dirs(Vec::new()); // no others join later
    }
    say_unreadable(&plan);
    let study = &plan.study;
    if plan.trained.is_empty() {
        let quick = if cli.quick { " --quick" } else { "" };
        bail!(
            "no finished training of `{}` in {} (train them first: scripts/experiment \
             experiments/{}.toml{quick}; or name their experiment directories with --trained DIR)",
            study.from,
            if cli.trained.is_empty() {
                cli.out.display().to_string()
            } else {
                "the --trained directories".into()
            },
            study.from
        );
    }
    let name = if cli.quick {
        format!("{}-quick", study.name)
    } else {
        study.name.clone()
    };
    let dir = shared::provenance::create_timestamped_dir(&cli.out, &name)
        .with_context(|| format!("creating the study directory in {}", cli.out.display()))?;
    std::fs::write(
        dir.join("revision.txt"),
        shared::provenance::git_revision() + "\n",
    )?;
    std::fs::copy(&cli.file, dir.join("experiment.toml"))?;
    std::fs::write(dir.join(PLAN), serde_json::to_string_pretty(&plan)?)?;
    Ok((dir, plan))
}

/// A study directory to continue, with the trainings of its sources that finished since.
pub fn continue_study(dir: &Path) -> Result<(PathBuf, Plan)> {
    let path = dir.join(PLAN);
    let text = std::fs::read_to_string(&path).with_context(|| path.display().to_string())?;
    let mut plan: Plan = serde_json::from_str(&text).with_context(|| path.display().to_string())?;
    say_unreadable(&plan);
    let added = plan.refresh();
    if !added.is_empty() {
        println!("joining the study, trained since: {}", added.join(", "));
        std::fs::write(&path, serde_json::to_string_pretty(&plan)?)?;
    }
    Ok((dir.to_path_buf(), plan))
}

/// One evaluation: a trained controller under a condition.
#[derive(Clone)]
struct Job {
    trained: usize,
    condition: usize,
}

/// The evaluations of `plan` in `dir` without a finished run (those a training's configuration
/// refuses aside: their rows say why).
fn unfinished(dir: &Path, plan: &Plan) -> Vec<Job> {
    let all = (0..plan.trained.len()).flat_map(|t| {
        (0..plan.study.conditions.len()).map(move |c| Job {
            trained: t,
            condition: c,
        })
    });
    all.filter(|j| {
        let (t, c) = (
            &plan.trained[j.trained],
            &plan.study.conditions[j.condition],
        );
        let runnable = inapplicable(t, c, walking::WORLD).is_none();
        runnable
            && !experiment::report::run_finished(&Layout::walking(dir).eval_dir(&t.name, &c.name))
    })
    .collect()
}

/// Names the evaluations a training's configuration refuses (they do not run; their rows say
/// why).
fn say_refused(plan: &Plan) {
    let refused: Vec<String> = (plan.trained.iter())
        .flat_map(|t| (plan.study.conditions.iter()).map(move |c| (t, c)))
        .filter_map(|(t, c)| {
            let why = inapplicable(t, c, walking::WORLD)?;
            Some(format!("{}/{}: {why}", t.name, c.name))
        })
        .collect();
    if !refused.is_empty() {
        println!(
            "{} evaluations not run, their training's configuration refuses them (study.md \
             lists them):\n  {}",
            refused.len(),
            refused.join("\n  ")
        );
    }
}

/// Warns of the experiment directories whose manifest cannot be read (their trainings do not
/// join the study).
fn say_unreadable(plan: &Plan) {
    for why in plan.unreadable_sources() {
        eprintln!("warning: not joining the study, its manifest cannot be read: {why}");
    }
}

/// Runs every evaluation of `plan` not finished yet, then the report; false when interrupted.
pub fn run(cli: &Cli, launch: &Path, dir: &Path, plan: &Plan) -> Result<bool> {
    let jobs = unfinished(dir, plan);
    let total = plan.trained.len() * plan.study.conditions.len();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let workers = cli.jobs.unwrap_or(cores / 2).clamp(1, jobs.len().max(1));
    println!(
        "study {}: {} controllers × {} conditions, {} evaluations to run, {workers} at once; \
         directory {}",
        plan.study.name,
        plan.trained.len(),
        plan.study.conditions.len(),
        jobs.len(),
        dir.display()
    );
    say_refused(plan);
    let interrupted = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, Arc::clone(&interrupted))?;
    }
    let start = Instant::now();
    let todo = jobs.len();
    let failures = evaluate_all(cli, launch, dir, plan, jobs, workers, &interrupted)?;
    let wall = start.elapsed();
    let mut clock_file =
        (std::fs::OpenOptions::new().create(true).append(true)).open(dir.join("wall-clock.txt"))?;
    writeln!(
        clock_file,
        "{:.0} s ({}) for {todo} of {total} evaluations, {workers} at once",
        wall.as_secs_f64(),
        clock(wall)
    )?;
    drop(clock_file);
    let table = walking::report(dir).context("writing the study's report")?;
    println!(
        "\n{table}\nevaluations in {}; report, figures and logs in {}",
        clock(wall),
        dir.display()
    );
    if interrupted.load(Ordering::Relaxed) {
        println!("interrupted: `experiment {}` runs the rest", dir.display());
        return Ok(false);
    }
    if !failures.is_empty() {
        bail!(
            "{} evaluation(s) failed: {}",
            failures.len(),
            failures.join(", ")
        );
    }
    Ok(true)
}

/// `workers` threads taking the next job until none is left; returns the failed ones' names.
fn evaluate_all(
    cli: &Cli,
    launch: &Path,
    dir: &Path,
    plan: &Plan,
    jobs: Vec<Job>,
    workers: usize,
    interrupted: &Arc<AtomicBool>,
) -> Result<Vec<String>> {
    let count = jobs.len();
    let queue = Mutex::new(jobs.into_iter().collect::<VecDeque<_>>());
    let done = Mutex::new((0usize, Vec::<String>::new()));
    let start = Instant::now();
    let progress_every = Duration::from_secs(cli.progress_every.max(1));
    std::thread::scope(|s| {
        for _ in 0..workers {
            s.spawn(|| {
                while !interrupted.load(Ordering::Relaxed) {
                    let Some(job) = queue.lock().expect("queue").pop_front() else {
                        break;
                    };
                    let name = format!(
                        "{}/{}",
                        plan.trained[job.trained].name, plan.study.conditions[job.condition].name
                    );
                    let result = evaluate(launch, dir, plan, &job, interrupted);
                    let mut d = done.lock().expect("progress");
                    d.0 += 1;
                    if let Err(e) = result {
                        println!("{name} FAILED: {e:#}");
                        d.1.push(name);
                    }
                }
            });
        }
        let mut last = Instant::now();
        while done.lock().expect("progress").0 < count && !interrupted.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(200));
            if last.elapsed() >= progress_every {
                last = Instant::now();
                let k = done.lock().expect("progress").0;
                let elapsed = start.elapsed().as_secs_f64();
                let eta = if k > 0 {
                    clock(Duration::from_secs_f64(
                        elapsed * (count - k) as f64 / k as f64,
                    ))
                } else {
                    "?".into()
                };
                println!(
                    "evaluations done {k}/{count}  elapsed {}  ETA {eta}",
                    clock(start.elapsed())
                );
            }
        }
    });
    Ok(done.into_inner().expect("progress").1)
}

/// The walking study's evaluation `job`, on a bus instance of its own.
fn evaluate(
    launch: &Path,
    dir: &Path,
    plan: &Plan,
    job: &Job,
    interrupted: &AtomicBool,
) -> Result<()> {
    let t = &plan.trained[job.trained];
    let c = &plan.study.conditions[job.condition];
    let eval = Layout::walking(dir).prepare(t, c, walking::WORLD)?;
    let instance = instance_name(&format!("ws{}-{}-{}", std::process::id(), t.name, c.name));
    run_evaluation(
        launch,
        &eval,
        plan.study.eval_episodes,
        &instance,
        interrupted,
    )
}

/// `launch --eval RUN --eval-with CONDITION.toml` (and `--eval-real-time` where the condition
/// is stepped in real time), `episodes` long, into the evaluation's directory: every
/// evaluation of a study, the latency study's and the walking study's.
pub fn run_evaluation(
    launch: &Path,
    eval: &Evaluation,
    episodes: u64,
    instance: &str,
    interrupted: &AtomicBool,
) -> Result<()> {
    let mut command = eval_command(launch, &eval.run, episodes, instance, &eval.out);
    command.arg("--eval-with").arg(&eval.overrides);
    if eval.real_time {
        command.arg("--eval-real-time");
    }
    launch_and_follow(command, &eval.log, || {}, interrupted)
}
