//! `coordinator run`: the process around the coordinator's step ([`Coordinator`]). Waits until
//! every process is ready, starts the run, and for each body state publishes the step's info
//! (in parallel with the legs, which act on the same state), then logs, answers the control
//! client, and stops everyone at the end.

use crate::run_log::RunLog;
use crate::step::{Coordinator, CoordinatorStepped, EpisodeEnded};
use anyhow::{Result, bail};
use bus::liveness::Peer;
use bus::{Bus, Receiver, Sender, Wake, wait_until};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shared::clock::Monotonic;
use shared::latency::LatencyStats;
use shared::messages::{
    BodyState, Control, ControlCommand, CtlKind, CtlReply, CtlRequest, Process, Stamp, StepInfo,
};
use shared::run_config::PolicyKind;
use shared::run_dir::{self, Outcome, Progress, Summary, Switch, WalkMeasures};
use shared::{LEG_COUNT, Leg, RunConfig, Step};
use std::path::Path;
use std::time::{Duration, Instant};

/// How long the processes have to open their ports at start-up (on one host; a run split
/// across hosts gives the others `network.join_timeout_s` to join).
const READY_TIMEOUT: Duration = Duration::from_secs(30);
/// With no body state for this long, the coordinator looks whether the simulator still runs
/// (`bus::liveness::Peer`): a slow step is waited for, a dead simulator is not.
const IDLE_LIMIT: Duration = Duration::from_secs(5);

type CtlServer = iceoryx2::port::server::Server<ipc::Service, CtlRequest, (), CtlReply, ()>;

/// Every port of the coordinator.
struct Ports {
    states: Receiver<BodyState>,
    info_tx: Sender<StepInfo>,
    control_tx: Sender<Control>,
    ready_rx: Subscriber<ipc::Service, shared::messages::Ready, ()>,
    ctl: CtlServer,
    /// Whether the recorder runs (`record`): the barrier waits for it too.
    recording: bool,
    /// How long the readiness barrier waits for every process.
    ready_timeout: Duration,
}

/// What the coordinator's loop handles.
// One event is moved per step; boxing the state would allocate on the hot path.
#[allow(clippy::large_enum_variant)]
enum Event {
    State(BodyState),
    /// Nothing within a wait round (the control client is served all the same).
    Idle,
    /// SIGINT or SIGTERM.
    Terminate,
}

/// What the control client can see.
struct Status {
    reply: CtlReply,
    window: Window,
    started: Instant,
    late_after: u64,
    rate_divider: [u32; LEG_COUNT],
    /// The torso's velocity for `ctl status` and `ctl drive`.
    measured: shared::velocity::MeasuredVelocity,
    /// A command with a lease (`ctl drive`): when it runs out unless sent again.
    lease: Option<Instant>,
}

/// The figures of the last second or so (`ctl status`, `ctl top`); the reply holds the last
/// full window's.
struct Window {
    started: Instant,
    steps: u64,
    command: [LatencyStats; LEG_COUNT],
    state: LatencyStats,
    step_time: LatencyStats,
}

const WINDOW: Duration = Duration::from_secs(1);

impl Window {
    fn new() -> Window {
        Window {
            started: Instant::now(),
            steps: 0,
            command: std::array::from_fn(|_| LatencyStats::new()),
            state: LatencyStats::new(),
            step_time: LatencyStats::new(),
        }
    }
}

fn triple(s: shared::latency::LatencySummary) -> [f32; 3] {
    [s.p50_us as f32, s.p99_us as f32, s.max_us as f32]
}

impl Ports {
    fn open(bus: &Bus, recording: bool, ready_timeout: Duration) -> Result<Ports> {
        Ok(Ports {
            states: Receiver::new(&bus.body_state()?)?,
            info_tx: Sender::new(&bus.step_info()?)?,
            control_tx: Sender::new(&bus.control()?)?,
            ready_rx: bus.ready()?.subscriber()?,
            ctl: bus.ctl(true)?.server_builder().create()?,
            recording,
            ready_timeout,
        })
    }

    fn control(&self, command: ControlCommand) -> Result<()> {
        let stamp = Stamp {
            step: 0,
            sent: Monotonic::now(),
        };
        let command = command.code();
        Ok(self.control_tx.send(Control { stamp, command })?)
    }

    /// Answers the control client's requests.
    fn serve_ctl(&self, status: &mut Status, coordinator: &mut Coordinator) -> Result<()> {
        if let Some(until) = status.lease
            && Instant::now() >= until
        {
            // The teleop's dead-man: no command again within its lease.
            status.lease = None;
            coordinator.command_velocity([0.0; 3]);
            shared::say!(
                "the control client's command was not renewed within its lease: stopping the walk"
            );
        }
        while let Some(request) = self.ctl.receive()? {
            let mut reply = status.reply;
            match CtlKind::try_from(request.kind) {
                Ok(CtlKind::Stop) => {
                    coordinator.request_stop();
                    tracing::info!("stop requested by the control client");
                }
                Ok(CtlKind::Switch) => match PolicyKind::try_from(request.policy) {
                    Ok(p) if coordinator.request_switch(p) => {
                        tracing::info!(policy = %p, "policy switch requested for the next episode");
                    }
                    _ => reply.refused = 1,
                },
                Ok(CtlKind::Command) if request.velocity.iter().all(|v| v.is_finite()) => {
                    coordinator.command_velocity(request.velocity);
                    let lease = u64::from(request.lease_ms);
                    status.lease =
                        (lease > 0).then(|| Instant::now() + Duration::from_millis(lease));
                    let [vx, vy, wz] = request.velocity;
                    if status.reply.velocity != request.velocity {
                        tracing::info!(vx, vy, wz, "velocity commanded by the control client");
                    }
                }
                Ok(CtlKind::Command) => reply.refused = 1,
                Ok(CtlKind::Status) => {}
                Err(e) => {
                    tracing::warn!("control client: {e}");
                    reply.refused = 1;
                }
            }
            reply.policy = PolicyKind::encode(coordinator.policy());
            reply.pending_policy = PolicyKind::encode(coordinator.pending());
            let seconds = status.started.elapsed().as_secs_f32().max(1e-3);
            reply.steps_per_second = coordinator.steps as f32 / seconds;
            reply.stopping = u8::from(coordinator.stop_requested());
            request.send_copy(reply)?;
        }
        Ok(())
    }

    /// The readiness barrier: the simulator and the six legs. False when stopped before it.
    fn await_ready(
        &self,
        waitset: &WaitSet<ipc::Service>,
        status: &mut Status,
        coordinator: &mut Coordinator,
    ) -> Result<bool> {
        let started = Instant::now();
        // The simulator, the legs, and the recorder (ready from the start if there is none).
        let mut ready = [false; 2 + LEG_COUNT];
        ready[1 + LEG_COUNT] = !self.recording;
        while !ready.iter().all(|&r| r) {
            while let Some(r) = self.ready_rx.receive()? {
                match Process::try_from(r.process)? {
                    Process::Sim => ready[0] = true,
                    Process::Leg(leg) => ready[1 + leg.index()] = true,
                    Process::Recorder => ready[1 + LEG_COUNT] = true,
                    Process::Coordinator => {}
                }
            }
            self.serve_ctl(status, coordinator)?;
            if coordinator.stop_requested() {
                return Ok(false);
            }
            if started.elapsed() > self.ready_timeout {
                let missing: Vec<String> = std::iter::once(Process::Sim)
                    .chain(Leg::ALL.map(Process::Leg))
                    .chain(std::iter::once(Process::Recorder))
                    .zip(ready)
                    .filter(|(_, r)| !r)
                    .map(|(p, _)| p.name())
                    .collect();
                let limit = self.ready_timeout.as_secs();
                bail!("not ready after {limit} s: {}", missing.join(", "));
            }
            let wake = waitset.wait_and_process_once_with_timeout(
                |_| CallbackProgression::Continue,
                Duration::from_millis(20),
            )?;
            if bus::terminated(wake) {
                return Ok(false);
            }
        }
        shared::say!(
            "all {} processes ready after {:.0} ms",
            shared::messages::PROCESSES + usize::from(self.recording),
            started.elapsed().as_secs_f64() * 1e3
        );
        Ok(true)
    }

    /// The next body state not handled yet, or why there is none.
    fn next_event(
        &self,
        waitset: &WaitSet<ipc::Service>,
        config: &RunConfig,
        handled: Option<(u64, u64)>,
    ) -> Result<Event> {
        let mut current = None;
        let wake = wait_until(
            waitset,
            config.wait_of("coordinator"),
            Duration::from_micros(config.stepping.spin_us),
            Duration::from_millis(100),
            || {
                while let Some(s) = self.states.receive()? {
                    current = Some(s);
                }
                Ok::<_, anyhow::Error>(
                    current.is_some_and(|s: BodyState| Some((s.episode, s.stamp.step)) != handled),
                )
            },
            || self.states.drain(),
        )?;
        Ok(match (wake, current) {
            (Wake::Terminate, _) => Event::Terminate,
            (Wake::Ready, Some(state)) => Event::State(state),
            _ => Event::Idle,
        })
    }
}

/// The process in the simulator's place: `servo-bus` on the robot.
fn sim_process(config: &RunConfig) -> &'static str {
    if config.hardware.is_some() {
        "servo-bus"
    } else {
        "sim-server"
    }
}

pub fn run(instance: &str, config: &RunConfig, run_dir: &Path) -> Result<()> {
    let bus = Bus::new(instance, "coordinator")?;
    let ready_timeout = if config.is_placed() {
        Duration::from_secs_f64(config.network.join_timeout_s)
    } else {
        READY_TIMEOUT
    };
    let ports = Ports::open(&bus, config.records(), ready_timeout)?;
    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _state_guard = ports.states.attach(&waitset)?;
    let mut coordinator = Coordinator::new(config, Some(run_dir))?;
    let mut log = RunLog::create(
        run_dir,
        config.episode_steps as usize,
        config.first_episode > 0,
        coordinator.measures_walks(),
    )?;
    let mut status = Status {
        reply: CtlReply {
            episodes: config.episodes,
            ..CtlReply::default()
        },
        window: Window::new(),
        started: Instant::now(),
        late_after: config.stepping.late_after_steps,
        rate_divider: config.latency.legs().map(|k| k.rate_divider),
        measured: shared::velocity::MeasuredVelocity::default(),
        lease: None,
    };
    if !ports.await_ready(&waitset, &mut status, &mut coordinator)? {
        return ports.control(ControlCommand::Stop);
    }
    shared::say!(
        "running {} episodes of {} steps",
        config.episodes,
        config.episode_steps
    );
    ports.control(ControlCommand::Start)?;
    status.started = Instant::now();
    let mut episodes = Episodes {
        started: status.started,
        return_sum: 0.0,
        last_final_height: 0.0,
        switches: Vec::new(),
        walks: Vec::new(),
        trackings: Vec::new(),
    };
    let shell = Shell {
        ports: &ports,
        waitset: &waitset,
        config,
        run_dir,
        sim: Peer::new(instance, sim_process(config), &config.stepping),
    };
    let result = shell.run_steps(&mut coordinator, &mut status, &mut log, &mut episodes);
    ports.control(ControlCommand::Stop)?;
    let outcome = result?;
    coordinator.finish()?;
    episodes.write_summary(outcome, &coordinator, config, run_dir)
}

/// What the loop over the steps works with.
struct Shell<'a> {
    ports: &'a Ports,
    waitset: &'a WaitSet<ipc::Service>,
    config: &'a RunConfig,
    run_dir: &'a Path,
    sim: Peer,
}

impl Shell<'_> {
    /// The coordinator's step on `state`: its info published, then what an episode's end
    /// writes, then the centralized controller's updates.
    fn step(
        &self,
        coordinator: &mut Coordinator,
        state: &BodyState,
        stepped: &mut CoordinatorStepped,
        status: &mut Status,
    ) -> Result<()> {
        let received = Monotonic::now();
        status.record_state(state, received);
        coordinator.step(received, state, stepped)?;
        stepped.info.stamp.sent = Monotonic::now();
        self.ports.info_tx.send(stepped.info)?;
        status.record_step(stepped.info.stamp.sent.since(received));
        if let Some(ended) = &stepped.ended {
            coordinator.persist(ended)?;
        }
        coordinator.learn();
        status.show(&stepped.info, coordinator);
        Ok(())
    }

    /// The loop over body states: publishes each step's info, then learns and logs.
    fn run_steps(
        &self,
        coordinator: &mut Coordinator,
        status: &mut Status,
        log: &mut RunLog,
        episodes: &mut Episodes,
    ) -> Result<Outcome> {
        let mut handled = None;
        let mut idle_since = Instant::now();
        let wall_budget = (self.config.wall_budget_s > 0.0)
            .then(|| Duration::from_secs_f64(self.config.wall_budget_s));
        let mut first_state: Option<Instant> = None;
        // `training.stop_at = "walking-bar"`: the launcher writes bar.json when a greedy
        // evaluation met the bar; looked for every 50 states (a stat, no allocation).
        let bar = (self.config.evaluates_while_training()
            && self.config.training.stop_at == shared::run_config::StopAt::WalkingBar)
            .then(|| self.run_dir.join(run_dir::BAR));
        let mut states: u64 = 0;
        let mut stepped = CoordinatorStepped::default();
        loop {
            let event = self.ports.next_event(self.waitset, self.config, handled)?;
            self.ports.serve_ctl(status, coordinator)?;
            let state = match event {
                Event::Terminate => return Ok(Outcome::Interrupted),
                Event::Idle if idle_since.elapsed() > IDLE_LIMIT => {
                    if let Some(why) = self.sim.gone(idle_since.elapsed()) {
                        bail!("no body state: {why}");
                    }
                    continue;
                }
                Event::Idle => continue,
                Event::State(state) => state,
            };
            idle_since = Instant::now();
            if let Some(budget) = wall_budget
                && first_state.get_or_insert(idle_since).elapsed() >= budget
            {
                coordinator.out_of_time();
            }
            states += 1;
            if let Some(bar) = &bar
                && states.is_multiple_of(50)
                && bar.exists()
            {
                coordinator.bar_met();
            }
            handled = Some((state.episode, state.stamp.step));
            self.step(coordinator, &state, &mut stepped, status)?;
            if let Some(record) = stepped.record {
                log.record_step(record);
            }
            if let Some(row) = stepped.tracking {
                log.record_tracking(row);
            }
            let Some(ended) = &stepped.ended else {
                continue;
            };
            episodes.end(ended, coordinator, self.config, log, self.run_dir)?;
            if ended.run_over {
                return Ok(if coordinator.stop_requested() {
                    Outcome::Stopped
                } else {
                    Outcome::Finished
                });
            }
        }
    }
}

impl Status {
    /// A state arrived at `received` (ns): its latencies and the sim's per-leg counters.
    fn record_state(&mut self, state: &BodyState, received: Monotonic) {
        let w = &mut self.window;
        for (stats, &us) in w.command.iter_mut().zip(&state.command_latency_us) {
            if us > 0.0 {
                stats.record((us * 1000.0) as u64);
            }
        }
        w.state.record(received.since(state.stamp.sent));
        w.steps += 1;
        let (yaw, yaw_rate) = (state.torso_rpy[2], state.torso_angular_velocity[2]);
        self.measured
            .observe(state.torso_linear_velocity, yaw, yaw_rate);
        let r = &mut self.reply;
        r.measured = self.measured.velocity;
        for leg in 0..LEG_COUNT {
            r.command_drops[leg] = u64::from(state.command_drops[leg]);
            r.deadline_misses[leg] = u64::from(state.deadline_misses[leg]);
            let age = state.command_age_steps[leg];
            if age != u32::MAX && u64::from(age) > self.late_after {
                r.late_steps[leg] += 1;
            }
        }
    }

    /// The coordinator's step took `ns`; a full window goes into the reply.
    fn record_step(&mut self, ns: u64) {
        self.window.step_time.record(ns);
        let elapsed = self.window.started.elapsed();
        if elapsed < WINDOW {
            return;
        }
        let (w, r) = (&mut self.window, &mut self.reply);
        let seconds = elapsed.as_secs_f32();
        r.window_s = seconds;
        r.window_steps_per_second = w.steps as f32 / seconds;
        for leg in 0..LEG_COUNT {
            let s = w.command[leg].summary();
            r.latency_p50_us[leg] = s.p50_us as f32;
            r.latency_p99_us[leg] = s.p99_us as f32;
            r.latency_max_us[leg] = s.max_us as f32;
            r.leg_rate_hz[leg] = r.window_steps_per_second / self.rate_divider[leg] as f32;
        }
        r.state_latency_us = triple(w.state.summary());
        r.coordinator_step_us = triple(w.step_time.summary());
        // Reset in place: the histograms are allocated once.
        w.command.iter_mut().for_each(LatencyStats::reset);
        w.state.reset();
        w.step_time.reset();
        (w.started, w.steps) = (Instant::now(), 0);
    }

    fn show(&mut self, info: &StepInfo, coordinator: &Coordinator) {
        let reply = &mut self.reply;
        (reply.episode, reply.step) = (info.episode, info.stamp.step);
        reply.last_reward = info.reward;
        reply.episode_return = coordinator.returns();
        reply.velocity = info.velocity;
    }
}

/// The run's totals, and what is written at each episode's end.
struct Episodes {
    started: Instant,
    return_sum: f64,
    last_final_height: f32,
    switches: Vec<Switch>,
    /// A walk: every episode's measures.
    walks: Vec<WalkMeasures>,
    /// A steered walk's evaluation: every episode's tracking.
    trackings: Vec<shared::run_dir::Tracking>,
}

impl Episodes {
    fn end(
        &mut self,
        ended: &EpisodeEnded,
        coordinator: &mut Coordinator,
        config: &RunConfig,
        log: &mut RunLog,
        run_dir: &Path,
    ) -> Result<()> {
        self.last_final_height = ended.final_height;
        log.end_episode(ended.episode, &ended.returns, ended.final_height)?;
        if let Some((from, to)) = ended.switch {
            // The switch: every leg sees the new policy in the next episode's first step.
            let episode = ended.episode + 1;
            shared::say!(
                "policy {from} -> {to} from episode {episode} (0-based, as in episodes.csv)"
            );
            log.record_switch(episode, from, to)?;
            self.switches.push(Switch { episode, from, to });
        }
        if ended.snapshot > 0 {
            self.snapshot_taken(ended, run_dir)?;
        }
        let mean = ended.returns.iter().sum::<f32>() / LEG_COUNT as f32;
        self.return_sum += f64::from(mean);
        let tracked = self.take_tracking(coordinator);
        let walked = match ended.walk {
            Some(mut w) => {
                w.wall_s = self.started.elapsed().as_secs_f64();
                log.record_walk(&w)?;
                self.walks.push(w);
                format!("  {:.3} m/s", w.speed_m_s)
            }
            None => String::new(),
        };
        let done = coordinator.episodes_done;
        let speed = coordinator.steps as f64 / self.started.elapsed().as_secs_f64().max(1e-3);
        let progress = Progress {
            episodes_done: done,
            episodes: config.episodes,
            steps: coordinator.steps,
            steps_per_second: speed,
            last_return: mean,
        };
        run_dir::write_json(run_dir, run_dir::PROGRESS, &progress)?;
        if done.is_multiple_of(config.progress_every.max(1)) || done == config.episodes {
            let episode = format!(
                "return {mean:.2}  final torso height {:.3} m{walked}{tracked}",
                ended.final_height
            );
            let greedy = if config.evaluates_while_training() {
                greedy_so_far(run_dir)
            } else {
                String::new()
            };
            match config.total_steps {
                // A step budget: how far along it, how fast, and how long is left.
                total if total > 0 => shared::say!(
                    "steps {}/{total}  {speed:.0} steps/s  {} left{greedy}  episode {done}  {episode}",
                    coordinator.steps,
                    time_left(total.saturating_sub(coordinator.steps), speed)
                ),
                _ => shared::say!(
                    "episode {done}/{}  {episode}  {speed:.0} steps/s",
                    config.episodes
                ),
            }
        }
        Ok(())
    }

    /// A steered walk's evaluation: the episode's tracking, kept for the summary, and its
    /// progress line's part.
    fn take_tracking(&mut self, coordinator: &mut Coordinator) -> String {
        let Some(t) = coordinator.take_tracking() else {
            return String::new();
        };
        let line = format!(
            "  error_vel_xy {:.3} m/s, error_vel_yaw {:.3} rad/s",
            t.error_vel_xy, t.error_vel_yaw
        );
        self.trackings.push(t);
        line
    }

    /// A greedy evaluation's snapshot at this episode's end: the networks are the leaders' to
    /// write (each with its `complete` marker); this says when it was taken.
    fn snapshot_taken(&self, ended: &EpisodeEnded, run: &Path) -> Result<()> {
        let dir = run_dir::snapshot_dir(run, u64::from(ended.snapshot));
        std::fs::create_dir_all(&dir)?;
        let snapshot = run_dir::Snapshot {
            steps: u64::from(ended.snapshot),
            wall_s: self.started.elapsed().as_secs_f64(),
            episode: ended.episode,
        };
        Ok(run_dir::write_json(&dir, run_dir::SNAPSHOT, &snapshot)?)
    }

    fn write_summary(
        self,
        outcome: Outcome,
        coordinator: &Coordinator,
        config: &RunConfig,
        run_dir: &Path,
    ) -> Result<()> {
        let wall = self.started.elapsed().as_secs_f64();
        // A resumed run's summary counts the whole run: the launches before this one too.
        let before = match config.first_episode {
            0 => None,
            _ => run_dir::read_summary(run_dir).ok(),
        };
        let (earlier_steps, earlier_wall, earlier_return_sum, mut switches) = match before {
            Some(b) => {
                let sum = b.mean_return * config.first_episode as f64;
                (b.steps, b.wall_seconds, sum, b.switches)
            }
            None => (0, 0.0, 0.0, Vec::new()),
        };
        switches.extend(self.switches);
        let episodes = coordinator.episodes_done;
        let summary = Summary {
            outcome,
            episodes,
            steps: earlier_steps + coordinator.steps,
            wall_seconds: earlier_wall + wall,
            steps_per_second: coordinator.steps as f64 / wall.max(1e-9),
            first_episode: config.first_episode,
            mean_return: if episodes > 0 {
                (earlier_return_sum + self.return_sum) / episodes as f64
            } else {
                0.0
            },
            last_final_torso_height: self.last_final_height,
            policy: coordinator.policy().map(|p| p.name().to_string()),
            switches,
            walk: crate::gait::combine(&self.walks),
            // The launcher's to fill in, after its last greedy evaluation.
            steps_to_bar: None,
            time_to_bar_s: None,
            greedy: None,
            tracking: crate::tracking::combine(&self.trackings),
        };
        Ok(run_dir::write_json(run_dir, run_dir::SUMMARY, &summary)?)
    }
}

/// The last greedy evaluation's walk against the bar, for the progress line ("" before the
/// first).
fn greedy_so_far(run: &Path) -> String {
    match run_dir::read_json::<run_dir::Greedy>(run, run_dir::GREEDY) {
        Ok(g) => format!(
            "  greedy {:.3} m/s at {} steps ({} the walking bar)",
            g.speed_m_s,
            g.steps,
            if g.meets_bar { "meets" } else { "misses" },
        ),
        Err(_) => String::new(),
    }
}

/// `steps` more at `per_second` as minutes and seconds ("4 min 05 s"; "?" before any step).
fn time_left(steps: u64, per_second: f64) -> String {
    if per_second <= 0.0 {
        return "?".into();
    }
    let s = (steps as f64 / per_second).round() as u64;
    format!("{} min {:02} s", s / 60, s % 60)
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_time_left_is_the_steps_left_at_the_rate_so_far() {
        assert_eq!(super::time_left(245_000, 1000.0), "4 min 05 s");
        assert_eq!(super::time_left(0, 700.0), "0 min 00 s");
        assert_eq!(super::time_left(10, 0.0), "?");
    }
}
