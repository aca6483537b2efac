//! Telling a slow process from a hung one.
//!
//! On a machine busier than it has cores (a build beside a training), a lockstep step can take
//! seconds while every process is alive and working. Such a step is waited for; what ends a
//! run is a real fault:
//! - a process that exited, or that is stopped (SIGSTOP, a debugger): the launcher sees it
//!   from its children and from `/proc` (a stopped one within `stepping.timeout_ms`);
//! - a wait during which no process of the run made progress for `stepping.hang_timeout_s`.
//!   Progress is the step counter moving (the wait ends) or a process running code: in a
//!   second of the wait, its CPU time (the kernel's, all threads, learner included) grew by at
//!   least [`PROGRESS_SHARE`] of a core. A process that waits wakes ten times a second to look
//!   around and uses about 1 % of a core doing it; one that works at nice 0 beside two busy
//!   loops on two cores gets 20 % or more. (A process that spins while it waits, with
//!   `wait = "yield"` or `"spin-then-block"`, counts as working: under those opt-in strategies
//!   only exits and stops are seen.)
//!
//! The judgement is over the whole run because waits chain: a group's member waits for its
//! leader's weights, the leader for its learner, the simulator for the member. While anyone
//! works the chain moves. While a wait is slow, [`Patience`] says every
//! `stepping.slow_warning_s` who is waited for, since when, and what each process did.
//!
//! A process that waits for a peer of the same launch ([`Peer`]) waits on while the peer runs:
//! the simulator names a hang, the launcher a death. Where the peer cannot be seen (another
//! host, processes started by hand) silence ends the wait after twice `hang_timeout_s`, so that
//! the simulator names the cause first.

use crate::instance::{self, ProcessState};
use shared::run_config::SteppingConfig;
use std::time::{Duration, Instant};

/// Share of a core a process must use over a sample to count as making progress.
pub const PROGRESS_SHARE: f64 = 0.05;
/// How often a slow wait looks at the processes.
const SAMPLE_EVERY: Duration = Duration::from_secs(1);

/// What the kernel says of one process: its state and its CPU time so far, s.
pub type Sample = (ProcessState, f64);

/// The kernel's view of `pid` now.
pub fn sample(pid: u32) -> Sample {
    let state = instance::process_state(pid);
    let cpu = instance::process_usage(pid).map_or(0.0, |(ticks, _)| {
        ticks as f64 / instance::clock_ticks_per_second() as f64
    });
    (state, cpu)
}

struct Watched {
    name: String,
    pid: u32,
    /// CPU time at the start of the wait, s.
    cpu_at_start: f64,
    last: Sample,
}

/// What a wait should do now.
#[derive(Debug, PartialEq)]
pub enum Verdict {
    Wait,
    /// The wait is slow: a line for the user.
    Slow(String),
    /// Nothing made progress for `hang_timeout_s`: the error, naming who and the evidence.
    Hung(String),
}

/// One wait's bookkeeping; see the module's documentation.
pub struct Patience {
    slow_warning: Duration,
    hang_timeout: Duration,
    started: Instant,
    next_sample: Instant,
    last_sample: Instant,
    next_warning: Instant,
    last_progress: Instant,
    watched: Vec<Watched>,
}

impl Patience {
    pub fn new(stepping: &SteppingConfig, now: Instant) -> Patience {
        let slow_warning = Duration::from_secs_f64(stepping.slow_warning_s);
        Patience {
            slow_warning,
            hang_timeout: Duration::from_secs_f64(stepping.hang_timeout_s),
            started: now,
            next_sample: now + slow_warning.min(SAMPLE_EVERY),
            last_sample: now,
            next_warning: now + slow_warning,
            last_progress: now,
            watched: Vec::new(),
        }
    }

    /// Starts watching the processes `(name, pid)` not watched yet (the launcher records its
    /// processes once all have started, so a wait may learn of them late).
    pub fn watch(&mut self, processes: &[(String, u32)], sample: &mut impl FnMut(u32) -> Sample) {
        for (name, pid) in processes {
            if self.watched.iter().any(|w| w.pid == *pid) {
                continue;
            }
            let last = sample(*pid);
            self.watched.push(Watched {
                name: name.clone(),
                pid: *pid,
                cpu_at_start: last.1,
                last,
            });
        }
    }

    /// Whether the processes are being watched (a wait that knows none cannot tell progress).
    pub fn watching(&self) -> bool {
        !self.watched.is_empty()
    }

    /// After a wake with the wait not over: `waiting_for` names what is missing.
    pub fn check(
        &mut self,
        now: Instant,
        waiting_for: impl FnOnce() -> String,
        sample: &mut impl FnMut(u32) -> Sample,
    ) -> Verdict {
        if now >= self.next_sample {
            self.next_sample = now + SAMPLE_EVERY;
            let span = (now - self.last_sample).as_secs_f64().max(1e-3);
            self.last_sample = now;
            for w in &mut self.watched {
                let before = w.last.1;
                w.last = sample(w.pid);
                if (w.last.1 - before) / span >= PROGRESS_SHARE {
                    self.last_progress = now;
                }
            }
        }
        let waited = now - self.started;
        if now - self.last_progress >= self.hang_timeout {
            return Verdict::Hung(format!(
                "waiting for {} for {:.0} s, and no process of the run made progress for {:.0} s \
                 (stepping.hang_timeout_s): {}",
                waiting_for(),
                waited.as_secs_f64(),
                (now - self.last_progress).as_secs_f64(),
                self.evidence(waited)
            ));
        }
        if now >= self.next_warning {
            self.next_warning = now + self.slow_warning;
            return Verdict::Slow(format!(
                "still waiting for {} after {:.0} s: {}",
                waiting_for(),
                waited.as_secs_f64(),
                self.evidence(waited)
            ));
        }
        Verdict::Wait
    }

    fn evidence(&self, waited: Duration) -> String {
        if self.watched.is_empty() {
            return "no process of the run can be seen from here".into();
        }
        let parts: Vec<String> = self
            .watched
            .iter()
            .map(|w| {
                let state = match w.last.0 {
                    ProcessState::Running => "alive",
                    ProcessState::Stopped => "STOPPED",
                    ProcessState::Zombie => "exited",
                    ProcessState::Gone => "gone",
                };
                format!(
                    "{} {state}, {:.2} s CPU",
                    w.name,
                    (w.last.1 - w.cpu_at_start).max(0.0)
                )
            })
            .collect();
        format!(
            "in the {:.0} s of the wait {}",
            waited.as_secs_f64(),
            parts.join("; ")
        )
    }
}

/// One process's wait, judged over the processes of its launch: a [`Patience`] that watches
/// them as soon as the launcher has named them (it may do so after the wait began).
pub struct Watch<'a> {
    instance: &'a str,
    /// The process that waits, left out of the watched ones.
    me: &'a str,
    patience: Patience,
}

impl<'a> Watch<'a> {
    pub fn new(stepping: &SteppingConfig, instance: &'a str, me: &'a str) -> Watch<'a> {
        Watch {
            instance,
            me,
            patience: Patience::new(stepping, Instant::now()),
        }
    }

    /// After a wake with the wait not over: `waiting_for` names what is missing.
    pub fn check(&mut self, waiting_for: impl FnOnce() -> String) -> Verdict {
        let mut sample = sample;
        if !self.patience.watching() {
            let processes = run_processes(self.instance, self.me);
            self.patience.watch(&processes, &mut sample);
        }
        self.patience
            .check(Instant::now(), waiting_for, &mut sample)
    }
}

/// The processes of `instance` other than the launcher and `except` (name, pid), as its
/// launcher recorded them; empty when none is recorded (yet), or on another host.
pub fn run_processes(instance: &str, except: &str) -> Vec<(String, u32)> {
    instance::holders(instance)
        .unwrap_or_default()
        .into_iter()
        .filter(|(name, _)| name != "launch" && name != except)
        .collect()
}

/// A process of the same launch that this one waits for (see the module's documentation).
pub struct Peer {
    instance: String,
    name: String,
    patience: Duration,
}

impl Peer {
    /// `name` as the launcher names its processes: `sim-server`, `leg-agent L1`, `coordinator`.
    pub fn new(instance: &str, name: &str, stepping: &SteppingConfig) -> Peer {
        Peer {
            instance: instance.to_string(),
            name: name.to_string(),
            patience: Duration::from_secs_f64(2.0 * stepping.hang_timeout_s),
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// After `silent` without a message from the peer: why to stop waiting, if it is time.
    pub fn gone(&self, silent: Duration) -> Option<String> {
        let pid = instance::holders(&self.instance)
            .unwrap_or_default()
            .into_iter()
            .find(|(n, _)| *n == self.name)
            .map(|(_, pid)| pid);
        match pid.map(instance::process_state) {
            Some(ProcessState::Running | ProcessState::Stopped) => None,
            Some(_) => Some(format!(
                "nothing from {} for {:.0} s, and it is no longer running",
                self.name,
                silent.as_secs_f64()
            )),
            None if silent >= self.patience => Some(format!(
                "nothing from {} for {:.0} s (twice stepping.hang_timeout_s)",
                self.name,
                silent.as_secs_f64()
            )),
            None => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stepping(slow: f64, hang: f64) -> SteppingConfig {
        SteppingConfig {
            slow_warning_s: slow,
            hang_timeout_s: hang,
            ..SteppingConfig::default()
        }
    }

    fn procs() -> Vec<(String, u32)> {
        vec![("leg-agent L1".into(), 1), ("leg-agent L2".into(), 2)]
    }

    #[test]
    fn a_slow_wait_warns_and_is_waited_for_while_a_process_works() {
        let t0 = Instant::now();
        let mut p = Patience::new(&stepping(5.0, 60.0), t0);
        // L1 works slowly (10 % of a core); L2 waits and uses 1 % looking around.
        let mut sample = |_pid: u32| (ProcessState::Running, 0.0);
        p.watch(&procs(), &mut sample);
        let mut warnings = 0;
        for s in 1..=300u64 {
            let now = t0 + Duration::from_secs(s);
            let mut sample = |pid: u32| {
                let cpu = if pid == 1 { 0.1 } else { 0.01 } * s as f64;
                (ProcessState::Running, cpu)
            };
            match p.check(now, || "leg-agent L2 (command)".into(), &mut sample) {
                Verdict::Wait => {}
                Verdict::Slow(line) => {
                    warnings += 1;
                    assert!(line.contains("leg-agent L2 (command)"), "{line}");
                    assert!(line.contains("leg-agent L1 alive"), "{line}");
                }
                Verdict::Hung(e) => panic!("a working run was called hung at {s} s: {e}"),
            }
        }
        // One line every 5 s for 300 s.
        assert_eq!(warnings, 60);
    }

    #[test]
    fn a_wait_with_no_progress_anywhere_is_a_hang_named_with_its_evidence() {
        let t0 = Instant::now();
        let mut p = Patience::new(&stepping(5.0, 60.0), t0);
        // Looking around while waiting (1 % of a core) is not progress.
        let mut sample = |_pid: u32| (ProcessState::Running, 0.0);
        p.watch(&procs(), &mut sample);
        let mut hung_at = None;
        for s in 1..=120u64 {
            let now = t0 + Duration::from_secs(s);
            let mut sample = |_pid: u32| (ProcessState::Running, 0.01 * s as f64);
            if let Verdict::Hung(e) = p.check(now, || "leg-agent L1 (command)".into(), &mut sample)
            {
                assert!(e.contains("leg-agent L1 (command)"), "{e}");
                assert!(
                    e.contains("no process of the run made progress for 60 s"),
                    "{e}"
                );
                assert!(e.contains("leg-agent L2 alive, 0.60 s CPU"), "{e}");
                hung_at = Some(s);
                break;
            }
        }
        assert_eq!(hung_at, Some(60));
    }

    #[test]
    fn a_peer_that_cannot_be_seen_is_given_twice_the_hang_timeout() {
        let peer = Peer::new(
            "liveness-test-no-such-instance",
            "sim-server",
            &stepping(5.0, 3.0),
        );
        assert_eq!(peer.gone(Duration::from_secs(5)), None);
        let why = peer.gone(Duration::from_secs(6)).expect("given up");
        assert!(why.contains("nothing from sim-server for 6 s"), "{why}");
    }
}
