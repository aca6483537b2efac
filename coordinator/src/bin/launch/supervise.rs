//! The launcher's processes: starting them, watching them, naming the one that failed or hung,
//! and stopping all of them.

use anyhow::{Context, Result};
use bus::instance::{ProcessState, process_state};
use shared::latency_knobs::LatencyConfig;
use shared::messages;
use shared::run_dir;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime};

/// How long the others get to stop after one process died or the user interrupted.
const STOP_GRACE: Duration = Duration::from_millis(800);
/// How long the others get to stop after a Ctrl-C.
const INTERRUPT_GRACE: Duration = Duration::from_secs(2);
/// How long the others get to finish after the coordinator ended the run.
const FINISH_GRACE: Duration = Duration::from_secs(3);
/// How long stopping waits for a checkpoint being written, beyond the grace.
const CHECKPOINT_WAIT: Duration = Duration::from_secs(120);

/// How a run ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    Finished,
    Failed,
    Interrupted,
}

pub struct Process {
    pub name: String,
    pub child: Child,
    status: Option<ExitStatus>,
    stopped_since: Option<Instant>,
}

/// The processes of one launch, and what the launcher needs to stop them well.
pub struct Supervisor {
    pub processes: Vec<Process>,
    run_dir: PathBuf,
    launched: SystemTime,
    /// A process stopped (SIGSTOP, a debugger) this long has hung the run.
    hung_after: Duration,
}

pub fn describe(status: ExitStatus) -> String {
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

/// Starts `program` as the process `name`, on the CPUs `cpus` if given.
fn spawn(
    bin_dir: &Path,
    name: &str,
    program: &str,
    args: &[String],
    cpus: Option<&[usize]>,
) -> Result<Process> {
    let path = bin_dir.join(program);
    let mut command = Command::new(&path);
    command.args(args);
    let launcher = std::process::id() as i32;
    let affinity = cpus.map(|cpus| {
        // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET writes within it.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        for &c in cpus {
            unsafe { libc::CPU_SET(c, &mut set) };
        }
        set
    });
    // SAFETY: prctl, getppid and sched_setaffinity are async-signal-safe. The child gets
    // SIGTERM if the launcher dies, so no process outlives a killed launcher; one whose
    // launcher died before the prctl took effect sees another parent and does not start.
    unsafe {
        command.pre_exec(move || {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            if libc::getppid() != launcher {
                libc::_exit(1);
            }
            if let Some(set) = &affinity
                && libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), set) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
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
        stopped_since: None,
    })
}

/// How a process is started: its name, program, arguments before the common ones, and the
/// `[latency]` section of its knobs.
type Start = (String, &'static str, Vec<String>, &'static str);

fn start_of(role: messages::Process, robot: bool) -> Start {
    match role {
        // On the robot (`[hardware]`), the servo bus takes the simulator's place.
        messages::Process::Sim if robot => {
            ("servo-bus".into(), "servo-bus", vec!["serve".into()], "sim")
        }
        messages::Process::Sim => (
            "sim-server".into(),
            "sim-server",
            vec!["serve".into()],
            "sim",
        ),
        messages::Process::Leg(leg) => (
            format!("leg-agent {leg}"),
            "leg-agent",
            vec!["--leg".into(), leg.name().into()],
            leg.name(),
        ),
        messages::Process::Recorder => ("recorder".into(), "recorder", vec![], "recorder"),
        messages::Process::Coordinator => (
            "coordinator".into(),
            "coordinator",
            vec!["run".into()],
            "coordinator",
        ),
    }
}

/// What [`Supervisor::start`] starts.
pub struct Launch<'a> {
    /// Where the binaries are.
    pub bin_dir: &'a Path,
    pub instance: &'a str,
    pub run_dir: &'a Path,
    /// A process stopped this long has hung the run.
    pub hung_after: Duration,
    /// The run's latency knobs (their `cpus` pin each process).
    pub latency: &'a LatencyConfig,
    /// The run is on the robot: servo-bus takes the simulator's place.
    pub robot: bool,
    /// The processes of this host: all eight (and the recorder if the run records), or one
    /// host's share of a placed run.
    pub roles: &'a [messages::Process],
    /// The bridge's arguments when the run is placed.
    pub bridge: Option<Vec<String>>,
}

impl Supervisor {
    /// Starts the processes of `launch`, plus the bridge when the run is placed. Those started
    /// are stopped if one cannot be. The last process is the one whose exit is the run's: the
    /// coordinator, or the bridge of a part without it.
    pub fn start(launch: Launch<'_>) -> Result<Supervisor> {
        let Launch {
            bin_dir,
            instance,
            run_dir,
            hung_after,
            latency,
            robot,
            roles,
            bridge,
        } = launch;
        let process = shared::process_args::ProcessArgs {
            instance: instance.to_string(),
            config: run_dir.join(run_dir::CONFIG),
            run_dir: run_dir.to_path_buf(),
        };
        let common =
            |extra: &[String]| -> Vec<String> { [extra.to_vec(), process.to_args()].concat() };
        let mut s = Supervisor {
            processes: Vec::new(),
            run_dir: run_dir.to_path_buf(),
            launched: SystemTime::now(),
            hung_after,
        };
        let hub = roles.contains(&messages::Process::Coordinator);
        let mut order: Vec<Start> = roles.iter().map(|&role| start_of(role, robot)).collect();
        if let Some(args) = bridge {
            // The coordinator's bridge starts first (it listens); another part's comes last.
            let at = if hub { 0 } else { order.len() };
            order.insert(at, ("bridge".into(), "bridge", args, "bridge"));
        }
        let started = (|| -> Result<()> {
            for (name, program, extra, knobs) in &order {
                let at = latency.process(knobs).cpus;
                let p = spawn(bin_dir, name, program, &common(extra), at.as_deref())?;
                s.processes.push(p);
            }
            Ok(())
        })();
        if let Err(e) = started {
            s.stop(STOP_GRACE);
            return Err(e);
        }
        Ok(s)
    }

    /// Name and pid of every process.
    pub fn pids(&self) -> Vec<(String, u32)> {
        self.processes
            .iter()
            .map(|p| (p.name.clone(), p.child.id()))
            .collect()
    }

    fn signal_all(&self, signal: i32) {
        for p in self.processes.iter().filter(|p| p.status.is_none()) {
            // SAFETY: kill(2) on our own child's pid.
            unsafe { libc::kill(p.child.id() as i32, signal) };
        }
    }

    /// Asks every process to stop (a stopped one is continued so that it can), waits up to
    /// `grace` (longer while a checkpoint is being written), then kills the rest.
    fn stop(&mut self, grace: Duration) {
        self.signal_all(libc::SIGTERM);
        self.signal_all(libc::SIGCONT);
        let start = Instant::now();
        // A checkpoint being written holds the kill off (up to CHECKPOINT_WAIT), and its writer
        // gets the whole grace again once it is written, to exit.
        let mut deadline = start + grace;
        let last = start + grace + CHECKPOINT_WAIT;
        let mut said = false;
        loop {
            self.poll_exits();
            if self.processes.iter().all(|p| p.status.is_some()) {
                return;
            }
            let writing = self.checkpoints_being_written();
            let now = Instant::now();
            if !writing.is_empty() {
                deadline = deadline.max(now + grace).min(last);
            }
            if !writing.is_empty() && !said && now > start + grace {
                eprintln!(
                    "launch: waiting for {} to be written (at most {:?} more)",
                    writing.join(", "),
                    CHECKPOINT_WAIT
                );
                said = true;
            }
            if now > deadline {
                self.signal_all(libc::SIGKILL);
                for p in self.processes.iter_mut().filter(|p| p.status.is_none()) {
                    p.status = p.child.wait().ok();
                }
                return;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// The checkpoints this launch's learners are writing now (`group-<g>.partial/`).
    fn checkpoints_being_written(&self) -> Vec<String> {
        let Ok(entries) = std::fs::read_dir(self.run_dir.join("checkpoints")) else {
            return Vec::new();
        };
        entries
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().ends_with(".partial"))
            .filter(|e| {
                e.metadata()
                    .and_then(|m| m.modified())
                    .is_ok_and(|t| t >= self.launched)
            })
            .map(|e| format!("checkpoints/{}", e.file_name().to_string_lossy()))
            .collect()
    }

    fn poll_exits(&mut self) {
        for p in self.processes.iter_mut().filter(|p| p.status.is_none()) {
            if let Ok(Some(s)) = p.child.try_wait() {
                p.status = Some(s);
            }
        }
    }

    /// The process that has been stopped longest, if any, and for how long.
    fn longest_stopped(&mut self) -> Option<(usize, Duration)> {
        let now = Instant::now();
        for p in self.processes.iter_mut().filter(|p| p.status.is_none()) {
            if process_state(p.child.id()) == ProcessState::Stopped {
                p.stopped_since.get_or_insert(now);
            } else {
                p.stopped_since = None;
            }
        }
        self.processes
            .iter()
            .enumerate()
            .filter_map(|(i, p)| p.stopped_since.map(|t| (i, now - t)))
            .max_by_key(|&(_, d)| d)
    }

    /// Names a process that stopped running code as the cause of the run's end.
    fn report_hung(&self, i: usize, stopped: Duration, other: Option<usize>) {
        let p = &self.processes[i];
        let because = match other {
            Some(o) => format!(
                " ({} {} waiting for it)",
                self.processes[o].name,
                describe(self.processes[o].status.expect("ended"))
            ),
            None => String::new(),
        };
        eprintln!(
            "launch: {} (pid {}) hung: it is stopped (SIGSTOP or a debugger) and has run no \
             code for {:.1} s{because}; stopping all processes",
            p.name,
            p.child.id(),
            stopped.as_secs_f64()
        );
    }

    /// Watches the processes until the run ends: the coordinator finished and the others
    /// followed, one of them failed or hung (the others are stopped), or the user interrupted.
    /// Watches the processes until the run ends; `tick` runs between looks (the greedy
    /// evaluations of a training).
    pub fn watch(
        &mut self,
        terminate: &AtomicBool,
        tick: &mut dyn FnMut() -> Result<()>,
    ) -> Result<Outcome> {
        let coordinator = self.processes.len() - 1;
        let mut finishing_since: Option<Instant> = None;
        loop {
            tick()?;
            if terminate.load(Ordering::Relaxed) {
                eprintln!("launch: interrupted, stopping all processes");
                self.stop(INTERRUPT_GRACE);
                return Ok(Outcome::Interrupted);
            }
            let failed = self.newly_failed(&mut finishing_since)?;
            let stopped = self.longest_stopped();
            // A stopped process is what the others complain about: it is named, not them.
            if let Some((i, d)) = stopped
                && (failed.is_some() || d >= self.hung_after)
            {
                self.report_hung(i, d, failed);
                self.stop(STOP_GRACE);
                return Ok(Outcome::Failed);
            }
            if let Some(i) = failed {
                let p = &self.processes[i];
                let how = describe(p.status.expect("ended"));
                eprintln!(
                    "launch: {} (pid {}) {how}; stopping the others",
                    p.name,
                    p.child.id()
                );
                self.stop(STOP_GRACE);
                return Ok(Outcome::Failed);
            }
            if self.processes.iter().all(|p| p.status.is_some()) {
                let finished = self.processes[coordinator]
                    .status
                    .is_some_and(|s| s.success());
                return Ok(if finished {
                    Outcome::Finished
                } else {
                    Outcome::Failed
                });
            }
            if let Some(since) = finishing_since
                && since.elapsed() > FINISH_GRACE
            {
                return Ok(self.lingering());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Collects exits; returns a process that failed, and notes when the first one finished.
    fn newly_failed(&mut self, finishing_since: &mut Option<Instant>) -> Result<Option<usize>> {
        let mut failed = None;
        for (i, p) in self.processes.iter_mut().enumerate() {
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
        Ok(failed)
    }

    /// The run ended but some processes did not stop: they are killed.
    fn lingering(&mut self) -> Outcome {
        let waiting: Vec<&str> = self
            .processes
            .iter()
            .filter(|p| p.status.is_none())
            .map(|p| p.name.as_str())
            .collect();
        eprintln!(
            "launch: the run ended but {} did not stop; killing",
            waiting.join(", ")
        );
        self.stop(Duration::ZERO);
        Outcome::Failed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A process that, like a leader asked to stop, writes its checkpoint for `secs` first.
    fn writing_checkpoint(run: &Path, secs: f64) -> Process {
        let partial = run.join("checkpoints/group-0.partial");
        let script = format!(
            "trap '' TERM; mkdir -p {0}; sleep {secs}; rmdir {0}",
            partial.display()
        );
        Process {
            name: "leg-agent L1".into(),
            child: Command::new("sh").args(["-c", &script]).spawn().unwrap(),
            status: None,
            stopped_since: None,
        }
    }

    #[test]
    fn stopping_waits_for_a_checkpoint_being_written_then_kills_what_is_left() {
        let run = tempfile::tempdir().unwrap();
        let mut s = Supervisor {
            processes: vec![writing_checkpoint(run.path(), 2.0)],
            run_dir: run.path().to_path_buf(),
            launched: SystemTime::now() - Duration::from_secs(1),
            hung_after: Duration::from_secs(2),
        };
        // The checkpoint is being written (its marker exists, after the trap is set).
        let partial = run.path().join("checkpoints/group-0.partial");
        wait_for(&partial);
        // The writing (2 s) outlasts the grace (1 s); the grace is left for exiting after it. A
        // writer killed at the grace would not have exited 0, nor removed its marker.
        s.stop(Duration::from_secs(1));
        let status = s.processes[0].status.expect("ended");
        assert_eq!(status.code(), Some(0), "killed while writing: {status:?}");
        assert!(!partial.exists(), "the checkpoint was written to its end");

        // Without a checkpoint being written, the grace is all it gets.
        let ready = run.path().join("ignoring-term");
        let mut s = Supervisor {
            processes: vec![Process {
                name: "sim-server".into(),
                child: Command::new("sh")
                    .args([
                        "-c",
                        &format!("trap '' TERM; touch {}; sleep 5", ready.display()),
                    ])
                    .spawn()
                    .unwrap(),
                status: None,
                stopped_since: None,
            }],
            run_dir: run.path().to_path_buf(),
            launched: SystemTime::now(),
            hung_after: Duration::from_secs(2),
        };
        wait_for(&ready);
        // SIGTERM is ignored: only the SIGKILL after the grace ends it (before its `sleep 5`).
        s.stop(Duration::from_millis(100));
        assert_eq!(s.processes[0].status.unwrap().signal(), Some(libc::SIGKILL));
    }

    /// Waits for a file a test's child makes, under a deadline.
    fn wait_for(path: &Path) {
        let start = Instant::now();
        while !path.exists() {
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "no {}",
                path.display()
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}
