//! A training's greedy evaluations (`[training]`): each snapshot the leaders write to
//! `<run>/evals/steps-<S>/` is evaluated by a launch of its own (`launch --eval`, no
//! exploration, no learning, its own instance) while the training goes on; each result is a row
//! of `greedy.csv` and the newest is `greedy.json`. The first that meets the walking bar (from
//! `training.stop_after_steps`) is also `bar.json`, which ends the run when `training.stop_at =
//! "walking-bar"`. After the training,
//! the checkpoint it saved is evaluated the same way, so that the run's last line is its greedy
//! walk. They run under the training's own latency, ground and pushes, or, with
//! `training.evaluate_nominal`, in the nominal world where the walking bar is defined.

use anyhow::{Context, Result};
use shared::RunConfig;
use shared::run_dir::{self, Greedy, Snapshot, Summary};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// How often the launcher looks for a new snapshot.
const POLL: Duration = Duration::from_millis(200);
/// An evaluation that runs this long is stopped (its episodes are the run's, without learning).
const EVAL_LIMIT: Duration = Duration::from_secs(600);

/// An evaluation under way.
struct Running {
    snapshot: Snapshot,
    dir: PathBuf,
    child: Child,
    /// When the snapshot was seen complete (its wall clock is the training's at that moment).
    seen: Instant,
}

pub struct GreedyEvaluations {
    run: PathBuf,
    launcher: PathBuf,
    instance: String,
    episodes: u64,
    /// Snapshot steps evaluated or passed over.
    done: std::collections::BTreeSet<u64>,
    running: Option<Running>,
    polled: Instant,
    /// The newest evaluation, and the first to meet the bar.
    pub last: Option<(Greedy, Summary)>,
    pub bar: Option<(Greedy, Summary)>,
    /// `stop_at = "walking-bar"`: the training ends after the first evaluation at the bar
    /// (of a snapshot of `stop_after_steps` or more).
    stops_at_bar: bool,
    stop_after_steps: u64,
    /// `evaluate_nominal`: the tables of the nominal world, for `--eval-with`.
    nominal: Option<PathBuf>,
}

impl GreedyEvaluations {
    /// For a training with `[training] evaluate_every_steps`; None otherwise.
    pub fn for_run(config: &RunConfig, run: &Path, instance: &str) -> Result<Option<Self>> {
        if !config.evaluates_while_training() {
            return Ok(None);
        }
        // A launch of its own per evaluation, on a bus of its own.
        let mut instance = format!("{instance}-greedy");
        instance.truncate(64);
        let nominal = if config.training.evaluate_nominal {
            let path = run.join("evals").join("nominal.toml");
            let tables = shared::run_config::Overrides::default().nominal();
            std::fs::create_dir_all(run.join("evals"))?;
            std::fs::write(&path, toml::to_string(&tables)?)
                .with_context(|| format!("writing {}", path.display()))?;
            Some(path)
        } else {
            None
        };
        Ok(Some(GreedyEvaluations {
            run: run.to_path_buf(),
            launcher: std::env::current_exe().context("locating the launcher")?,
            instance,
            episodes: config.training.evaluate_episodes,
            done: Default::default(),
            running: None,
            polled: Instant::now(),
            last: None,
            bar: None,
            stops_at_bar: config.training.stop_at == shared::run_config::StopAt::WalkingBar,
            stop_after_steps: config.training.stop_after_steps,
            nominal,
        }))
    }

    /// From the launcher's watch loop: collects a finished evaluation, starts the next.
    pub fn poll(&mut self) -> Result<()> {
        if self.polled.elapsed() < POLL {
            return Ok(());
        }
        self.polled = Instant::now();
        if let Some(r) = &mut self.running {
            let over = r.seen.elapsed() > EVAL_LIMIT;
            if over {
                let _ = r.child.kill();
            }
            if let Some(status) = r.child.try_wait()? {
                let r = self.running.take().expect("running");
                self.collect(&r, status.success())?;
            } else {
                return Ok(());
            }
        }
        // The newest complete snapshot; older ones not yet evaluated are passed over (the
        // evaluations keep up with the training rather than fall behind it).
        let ready = self.ready_snapshots()?;
        let Some(&(steps, _)) = ready.last() else {
            return Ok(());
        };
        for (s, _) in &ready {
            self.done.insert(*s);
        }
        let (_, snapshot) = ready.last().copied().expect("one");
        self.start(snapshot, run_dir::snapshot_dir(&self.run, steps))
    }

    /// The snapshots whose every network is in, not yet evaluated, oldest first.
    fn ready_snapshots(&self) -> Result<Vec<(u64, Snapshot)>> {
        let evals = self.run.join(run_dir::EVALS);
        let Ok(entries) = std::fs::read_dir(&evals) else {
            return Ok(Vec::new());
        };
        let mut ready = Vec::new();
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().to_string();
            let Some(steps) = name.strip_prefix("steps-").and_then(|s| s.parse().ok()) else {
                continue;
            };
            if self.done.contains(&steps) {
                continue;
            }
            let dir = entry.path();
            let Ok(snapshot) = run_dir::read_json::<Snapshot>(&dir, run_dir::SNAPSHOT) else {
                continue;
            };
            if complete(&dir) {
                ready.push((steps, snapshot));
            }
        }
        ready.sort_by_key(|(s, _)| *s);
        Ok(ready)
    }

    /// Starts `launch --eval DIR` with its runs in `dir` and its output in `dir/eval.log`.
    fn start(&mut self, snapshot: Snapshot, dir: PathBuf) -> Result<()> {
        if !dir.join(run_dir::CONFIG).exists() {
            std::fs::copy(self.run.join(run_dir::CONFIG), dir.join(run_dir::CONFIG))
                .with_context(|| format!("copying the run's config into {}", dir.display()))?;
        }
        let child = self
            .evaluation(&dir, &dir)?
            .spawn()
            .context("starting a greedy evaluation")?;
        self.running = Some(Running {
            snapshot,
            dir,
            child,
            seen: Instant::now(),
        });
        Ok(())
    }

    /// `launch --eval RUN` into `runs`, its output in `runs/eval.log`.
    fn evaluation(&self, run: &Path, runs: &Path) -> Result<Command> {
        let log = std::fs::File::create(runs.join("eval.log"))?;
        let mut command = Command::new(&self.launcher);
        command
            .arg("--eval")
            .arg(run)
            .args(["--eval-episodes", &self.episodes.to_string()])
            .args(["--instance", &self.instance])
            .arg("--runs-dir")
            .arg(runs)
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log);
        if let Some(nominal) = &self.nominal {
            command.arg("--eval-with").arg(nominal);
        }
        Ok(command)
    }

    /// A finished evaluation: its row, and the bar if it met it.
    fn collect(&mut self, r: &Running, ok: bool) -> Result<()> {
        self.collect_from(r.snapshot, &r.dir, r.seen, ok, "")
    }

    fn collect_from(
        &mut self,
        snapshot: Snapshot,
        dir: &Path,
        seen: Instant,
        ok: bool,
        what: &str,
    ) -> Result<()> {
        let evaluated_wall_s = snapshot.wall_s + seen.elapsed().as_secs_f64();
        let found = ok.then(|| eval_run(dir)).flatten();
        let Some((eval, summary)) = found else {
            shared::say!(
                "greedy evaluation at {} steps failed: see {}",
                snapshot.steps,
                dir.join("eval.log").display()
            );
            return Ok(());
        };
        let Some(walk) = summary.walk else {
            return Ok(());
        };
        let miss = walk.shortfalls();
        let greedy = Greedy {
            steps: snapshot.steps,
            snapshot_wall_s: snapshot.wall_s,
            evaluated_wall_s,
            speed_m_s: walk.speed_m_s,
            meets_bar: miss.is_empty(),
            shortfalls: miss.join("; "),
            run: eval.display().to_string(),
        };
        shared::say!(
            "greedy evaluation at {} steps{what}: {:.3} m/s, {}",
            greedy.steps,
            greedy.speed_m_s,
            if greedy.meets_bar {
                "meets the walking bar".to_string()
            } else {
                format!("below the walking bar: {}", greedy.shortfalls)
            }
        );
        self.record(&greedy)?;
        if greedy.meets_bar && self.bar.is_none() && greedy.steps >= self.stop_after_steps {
            run_dir::write_json(&self.run, run_dir::BAR, &greedy)?;
            self.bar = Some((greedy.clone(), summary.clone()));
        }
        self.last = Some((greedy, summary));
        Ok(())
    }

    fn record(&self, greedy: &Greedy) -> Result<()> {
        let path = self.run.join(run_dir::GREEDY_CSV);
        let new = !path.exists();
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)?;
        let mut out = csv::WriterBuilder::new().has_headers(new).from_writer(file);
        out.serialize(greedy)?;
        out.flush()?;
        Ok(run_dir::write_json(&self.run, run_dir::GREEDY, greedy)?)
    }

    /// After the training: the evaluation under way ends (or is stopped, `interrupted`), then
    /// the checkpoint the run saved is evaluated, and `summary.json` gets the greedy walk and
    /// the steps and time to the bar.
    pub fn finish(&mut self, interrupted: bool) -> Result<()> {
        if let Some(mut r) = self.running.take() {
            if interrupted {
                // SAFETY: signalling our own child, which stops its processes on SIGINT.
                unsafe { libc::kill(r.child.id() as i32, libc::SIGINT) };
            }
            let status = r.child.wait()?;
            if !interrupted {
                self.collect(&r, status.success())?;
            }
        }
        if interrupted {
            return Ok(());
        }
        let Ok(mut summary) = run_dir::read_summary(&self.run) else {
            return Ok(());
        };
        let adopted = match &self.bar {
            Some((bar, _)) if self.stops_at_bar => {
                self.adopt(bar.steps)?;
                Some(bar.steps)
            }
            _ => None,
        };
        if self.run.join("checkpoints").is_dir() {
            let dir = self.run.join(run_dir::EVALS).join("final");
            std::fs::create_dir_all(&dir)?;
            let snapshot = Snapshot {
                // The steps of the actors it holds.
                steps: adopted.unwrap_or(summary.steps),
                wall_s: summary.wall_seconds,
                episode: summary.episodes,
            };
            // The run's own directory: its config and checkpoints as they are.
            let seen = Instant::now();
            let status = self
                .evaluation(&self.run, &dir)?
                .status()
                .context("starting the final greedy evaluation")?;
            let what = " (the checkpoint the training saved)";
            self.collect_from(snapshot, &dir, seen, status.success(), what)?;
        }
        summary.steps_to_bar = self.bar.as_ref().map(|(b, _)| b.steps);
        summary.time_to_bar_s = self.bar.as_ref().map(|(b, _)| b.evaluated_wall_s);
        summary.greedy = self.last.as_ref().map(|(g, _)| g.clone());
        Ok(run_dir::write_json(&self.run, run_dir::SUMMARY, &summary)?)
    }

    /// The training stopped at the bar, an episode or so after the snapshot that met it: the
    /// checkpoint it saved takes that snapshot's networks (its replay buffer and optimizers
    /// stay), so that what the run saved is the walk that met the bar.
    fn adopt(&self, steps: u64) -> Result<()> {
        let snapshot = run_dir::snapshot_dir(&self.run, steps).join("checkpoints");
        let entries = std::fs::read_dir(&snapshot)
            .with_context(|| format!("reading {}", snapshot.display()))?;
        for entry in entries.flatten() {
            let name = entry.file_name();
            let saved = self.run.join("checkpoints").join(&name);
            if saved.is_dir() {
                learning::checkpoint::adopt_networks(&saved, &entry.path()).with_context(|| {
                    format!("putting the walk at the bar into {}", saved.display())
                })?;
            }
        }
        shared::say!(
            "the checkpoint holds the actors that met the bar (the snapshot at {steps} steps)"
        );
        Ok(())
    }

    /// The walk the run's last line reports (the saved checkpoint's), and where it is.
    pub fn walk_to_report(&self) -> Option<(&Greedy, &Summary, PathBuf)> {
        self.last.as_ref().map(|(g, s)| (g, s, self.run.clone()))
    }
}

/// Whether every group of the snapshot in `dir` has written its networks (`complete`).
fn complete(dir: &Path) -> bool {
    let checkpoints = dir.join("checkpoints");
    let Ok(policy) = std::fs::read_to_string(checkpoints.join("group-0").join("complete")) else {
        return false;
    };
    let Ok(policy) = policy.trim().parse::<shared::run_config::PolicyKind>() else {
        return false;
    };
    let groups = policy.groups();
    (0..=*groups.iter().max().unwrap_or(&0)).all(|g| {
        checkpoints
            .join(format!("group-{g}"))
            .join("complete")
            .exists()
    })
}

/// The evaluation's run directory in `dir` and its summary.
fn eval_run(dir: &Path) -> Option<(PathBuf, Summary)> {
    let entries = std::fs::read_dir(dir).ok()?;
    let mut runs: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join(run_dir::SUMMARY).exists())
        .collect();
    runs.sort();
    let run = runs.pop()?;
    let summary = run_dir::read_summary(&run).ok()?;
    Some((run, summary))
}
