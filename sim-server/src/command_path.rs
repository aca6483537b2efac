//! The path of the legs' commands to the servos, with the run's latency knobs: the servo bus's
//! delay, injected delays (fixed or random), drops, and what each leg's servos hold meanwhile.
//! Free of I/O: the serve loop offers what arrives and asks, at every physics step, which
//! command each joint has; both stepping modes use it, counting time in physics steps since
//! the episode began.
//!
//! Measured per leg (see [`shared::latency::LegCommandReport`]): command age at apply in steps
//! and in time, deadline misses (the command answering step k had not acted when step k ended),
//! drops, commands overtaken by newer ones, and the rate of new commands.

use shared::clock::Monotonic;
use shared::delay_line::DelayLine;
use shared::latency::{LatencyStats, LegCommandReport, StepHistogram};
use shared::latency_knobs::{Delay, LegKnobs, Stream, draw};
use shared::{JOINTS_PER_LEG, LEG_COUNT, Leg, NUM_JOINTS, RunConfig};

/// One leg's counts.
struct LegStats {
    received: u64,
    dropped: u64,
    superseded: u64,
    applied: u64,
    changed: u64,
    deadline_misses: u64,
    age_steps: StepHistogram,
    /// Send (or, in lockstep, the answered state's sim time) → first physics step with it, ns.
    age: LatencyStats,
    /// The previous command's transport latency, ns, and |dᵢ − dᵢ₋₁|.
    last_latency_ns: Option<u64>,
    jitter: LatencyStats,
}

impl LegStats {
    fn new() -> LegStats {
        LegStats {
            received: 0,
            dropped: 0,
            superseded: 0,
            applied: 0,
            changed: 0,
            deadline_misses: 0,
            age_steps: StepHistogram::new(),
            age: LatencyStats::new(),
            last_latency_ns: None,
            jitter: LatencyStats::new(),
        }
    }
}

/// A leg's command as it arrived: the step it answers, its values, when its leg sent it and
/// how long it took to arrive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Arrival {
    pub episode: u64,
    pub step: u64,
    pub command: [f32; JOINTS_PER_LEG],
    pub sent: Monotonic,
    /// Send → receive, ns.
    pub latency_ns: u64,
}

/// A command on its way: the values and when its leg sent it.
#[derive(Clone, Copy)]
struct InFlight {
    command: [f32; JOINTS_PER_LEG],
    sent: Monotonic,
}

pub struct CommandPath {
    knobs: [LegKnobs; LEG_COUNT],
    seed: u64,
    substeps: u64,
    dt: f64,
    lines: [DelayLine<InFlight>; LEG_COUNT],
    applied: [f32; NUM_JOINTS],
    /// The step each leg's applied command answers (none yet in this episode).
    applied_origin: [Option<u64>; LEG_COUNT],
    stats: [LegStats; LEG_COUNT],
    /// Simulated seconds so far (for the achieved rate).
    sim_seconds: f64,
}

impl CommandPath {
    pub fn new(config: &RunConfig) -> CommandPath {
        let knobs = config.latency.legs();
        let control_dt = config.control_dt();
        let capacity = |k: &LegKnobs| {
            let ms = Delay::Ms(k.bus_ms).max_steps(control_dt);
            (k.command_delay.max_steps(control_dt) + ms) as usize + 2
        };
        CommandPath {
            lines: std::array::from_fn(|i| DelayLine::new(capacity(&knobs[i]))),
            knobs,
            seed: config.seed,
            substeps: config.sim.substeps() as u64,
            dt: config.sim.dt,
            applied: [0.0; NUM_JOINTS],
            applied_origin: [None; LEG_COUNT],
            stats: std::array::from_fn(|_| LegStats::new()),
            sim_seconds: 0.0,
        }
    }

    /// A new episode: nothing in flight, every servo holds `held` until its leg's first
    /// command acts.
    pub fn reset(&mut self, held: &[f32; NUM_JOINTS]) {
        self.lines.iter_mut().for_each(DelayLine::clear);
        self.applied = *held;
        self.applied_origin = [None; LEG_COUNT];
    }

    /// `leg`'s command arrived when the episode's physics step `now` was next: dropped, or
    /// queued until its delay has passed.
    pub fn offer(&mut self, leg: usize, arrival: &Arrival, now: u64) {
        let Arrival {
            episode,
            step,
            latency_ns,
            ..
        } = *arrival;
        let knobs = self.knobs[leg];
        let stats = &mut self.stats[leg];
        stats.received += 1;
        if let Some(last) = stats.last_latency_ns.replace(latency_ns) {
            stats.jitter.record(last.abs_diff(latency_ns));
        }
        if knobs.command_drop > 0.0
            && draw(self.seed, Stream::CommandDrop, leg, 0, episode, step)
                < f64::from(knobs.command_drop)
        {
            stats.dropped += 1;
            return;
        }
        let u = if knobs.command_delay.is_random() {
            draw(self.seed, Stream::CommandDelay, leg, 0, episode, step)
        } else {
            0.0
        };
        let substeps = self.substeps as u32;
        let delay = u64::from(knobs.command_delay.physics_steps(u, substeps, self.dt))
            + u64::from(Delay::Ms(knobs.bus_ms).physics_steps(0.0, substeps, self.dt));
        let value = InFlight {
            command: arrival.command,
            sent: arrival.sent,
        };
        self.lines[leg].push(step, now + delay, value);
    }

    /// Physics step `now` of the episode is next: every leg whose newest due command is new
    /// switches to it. `wall` is the wall clock (real time), or none in lockstep, where a
    /// command's age is counted in simulated time. True when any joint's command changed.
    pub fn at_physics_step(&mut self, now: u64, wall: Option<Monotonic>) -> bool {
        let mut changed = false;
        let step = now / self.substeps;
        for leg in 0..LEG_COUNT {
            let Some(due) = self.lines[leg].take_due(now) else {
                continue;
            };
            let stats = &mut self.stats[leg];
            stats.superseded += u64::from(due.superseded);
            stats.applied += 1;
            stats.age_steps.record(step.saturating_sub(due.origin));
            let age_ns = match wall {
                None => {
                    let physics = now.saturating_sub(due.origin * self.substeps);
                    (physics as f64 * self.dt * 1e9) as u64
                }
                Some(wall) => wall.since(due.value.sent),
            };
            stats.age.record(age_ns);
            let joints = &mut self.applied[leg * JOINTS_PER_LEG..(leg + 1) * JOINTS_PER_LEG];
            if joints != due.value.command {
                stats.changed += 1;
            }
            joints.copy_from_slice(&due.value.command);
            self.applied_origin[leg] = Some(due.origin);
            changed = true;
        }
        changed
    }

    /// Control step `step` is over (its physics done): a leg whose command answering it has
    /// not acted missed its deadline.
    pub fn end_control_step(&mut self, step: u64) {
        self.sim_seconds += self.dt * self.substeps as f64;
        for (origin, stats) in self.applied_origin.iter().zip(&mut self.stats) {
            if origin.is_none_or(|o| o < step) {
                stats.deadline_misses += 1;
            }
        }
    }

    /// What every joint is commanded now.
    pub fn applied(&self) -> &[f32; NUM_JOINTS] {
        &self.applied
    }

    /// The age in steps of each leg's applied command at control step `step`.
    pub fn ages(&self, step: u64) -> [u32; LEG_COUNT] {
        self.applied_origin
            .map(|o| o.map_or(u32::MAX, |o| step.saturating_sub(o) as u32))
    }

    /// Each leg's commands lost and deadlines missed so far (saturating).
    pub fn counters(&self) -> ([u32; LEG_COUNT], [u32; LEG_COUNT]) {
        let clip = |v: u64| v.min(u64::from(u32::MAX)) as u32;
        (
            std::array::from_fn(|i| clip(self.stats[i].dropped)),
            std::array::from_fn(|i| clip(self.stats[i].deadline_misses)),
        )
    }

    /// Each leg's figures, for `latency-sim.json`.
    pub fn report(&self) -> Vec<(Leg, LegCommandReport)> {
        Leg::ALL
            .iter()
            .zip(&self.stats)
            .map(|(&leg, s)| {
                let rate = if self.sim_seconds > 0.0 {
                    s.applied as f64 / self.sim_seconds
                } else {
                    0.0
                };
                let report = LegCommandReport {
                    received: s.received,
                    dropped: s.dropped,
                    superseded: s.superseded,
                    applied: s.applied,
                    changed: s.changed,
                    deadline_misses: s.deadline_misses,
                    command_age_steps: s.age_steps.summary(),
                    command_age: s.age.summary(),
                    command_jitter: s.jitter.summary(),
                    applied_rate_hz: rate,
                };
                (leg, report)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A command answering step `step` of episode 0, all joints at `value`, sent at 0.
    fn arrival(step: u64, value: f32, latency_ns: u64) -> Arrival {
        Arrival {
            episode: 0,
            step,
            command: [value; JOINTS_PER_LEG],
            sent: Monotonic::ZERO,
            latency_ns,
        }
    }
    use shared::config::parse_toml;
    use std::path::Path;

    fn path(latency: &str) -> CommandPath {
        let config: RunConfig = parse_toml(latency, Path::new("t.toml")).unwrap();
        config.validate().unwrap();
        CommandPath::new(&config)
    }

    /// Runs `steps` lockstep control steps in which leg `leg` sends its step number; returns
    /// the value its first joint held at the end of each step.
    fn drive(p: &mut CommandPath, steps: u64) -> Vec<f32> {
        p.reset(&[-1.0; NUM_JOINTS]);
        let s = p.substeps;
        (0..steps)
            .map(|k| {
                for leg in 0..LEG_COUNT {
                    p.offer(leg, &arrival(k, k as f32, 1000), k * s);
                }
                for i in 0..s {
                    p.at_physics_step(k * s + i, None);
                }
                p.end_control_step(k);
                p.applied()[0]
            })
            .collect()
    }

    #[test]
    fn a_delay_of_d_steps_applies_the_command_of_k_at_k_plus_d() {
        let mut p = path("[latency.L1]\ncommand_delay_steps = 2\n");
        let held = drive(&mut p, 6);
        assert_eq!(held, [-1.0, -1.0, 0.0, 1.0, 2.0, 3.0]);
        let report = p.report();
        let l1 = &report[0].1;
        assert_eq!((l1.command_age_steps.p50, l1.command_age_steps.max), (2, 2));
        assert_eq!(l1.deadline_misses, 6);
        let r3 = &report[5].1;
        assert_eq!((r3.command_age_steps.max, r3.deadline_misses), (0, 0));
        assert_eq!(p.ages(5), [2, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn a_delay_in_ms_acts_within_the_step_and_the_bus_adds_its_own() {
        let mut p = path("[latency]\nbus = \"one-bus\"\n[latency.L1]\ncommand_delay_ms = 3.0\n");
        p.reset(&[0.0; NUM_JOINTS]);
        p.offer(0, &arrival(0, 1.0, 0), 0);
        p.offer(5, &arrival(0, 1.0, 0), 0);
        // L1: 3 ms injected + 2.17 ms of bus: from physics step 6; R3, last on the bus, at
        // 6 × 2.17 = 13.02 ms: from step 14.
        let first = |p: &mut CommandPath, j: usize| {
            (0..20).find(|&i| {
                p.at_physics_step(i, None);
                p.applied()[j] == 1.0
            })
        };
        assert_eq!(first(&mut p, 0), Some(6));
        p.reset(&[0.0; NUM_JOINTS]);
        p.offer(5, &arrival(0, 1.0, 0), 0);
        assert_eq!(first(&mut p, 15), Some(14));
    }

    #[test]
    fn dropped_commands_are_counted_and_the_servo_holds_the_last_one() {
        let mut p = path("[latency.R1]\ncommand_drop = 0.5\n");
        p.reset(&[-1.0; NUM_JOINTS]);
        let mut last = -1.0;
        for k in 0..200u64 {
            for leg in 0..LEG_COUNT {
                p.offer(leg, &arrival(k, k as f32, 0), k * 20);
            }
            p.at_physics_step(k * 20, None);
            let r1 = p.applied()[9];
            assert!(r1 == k as f32 || r1 == last, "R1 holds {r1} at step {k}");
            last = r1;
            p.end_control_step(k);
        }
        let report = p.report();
        let r1 = &report[3].1;
        assert!((70..130).contains(&r1.dropped), "{r1:?}");
        assert_eq!(r1.applied + r1.dropped, 200);
        assert_eq!(r1.deadline_misses, r1.dropped);
        assert_eq!(report[0].1.dropped, 0);
    }

    #[test]
    fn random_delays_repeat_with_the_seed_and_the_newest_command_wins() {
        let a = drive(
            &mut path("[latency.all]\ncommand_delay_random = \"wifi\"\n"),
            300,
        );
        let b = drive(
            &mut path("[latency.all]\ncommand_delay_random = \"wifi\"\n"),
            300,
        );
        assert_eq!(a, b);
        assert!(a.windows(2).all(|w| w[1] >= w[0]), "never an older command");
        let c = drive(
            &mut path("seed = 9\n[latency.all]\ncommand_delay_random = \"wifi\"\n"),
            300,
        );
        assert_ne!(a, c);
    }
}
