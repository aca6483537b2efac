//! The latency knobs of a run (`[latency.*]` in the run config): delays, drops and a slower
//! control rate injected per leg, a model of the robot's servo bus, and where each process runs
//! and how it waits.
//!
//! ```toml
//! [latency]
//! bus = "one-bus"            # none | one-bus | bus-per-leg: the servo bus's own delays
//! bus_return_delay_us = 500  # the AX-12A's return delay (0..=510 µs; 500 as shipped)
//! bus_read_bytes = 2         # bytes read per servo: 2 (positions, the fit) or 8 (servo-bus)
//!
//! [latency.all]              # every leg; then tripod-a/tripod-b/left/right; then L1..R3
//! command_delay_steps = 1
//!
//! [latency.L1]
//! command_delay_random = "wifi"           # or { uniform_steps = [0, 4] }
//! command_drop = 0.05
//! observation_delay_steps = 2
//! neighbour_drop = 0.1
//! rate_divider = 2
//!
//! [latency.sim]              # processes: sim, coordinator, and the legs' sections
//! cpus = [0]
//! wait = "spin-then-block"
//! ```
//!
//! A more specific section overrides a less specific one key by key (`L1` over `tripod-a` over
//! `left` over `all`); the three ways of giving one delay (`_steps`, `_ms`, `_random`) count as
//! one key. Where each knob acts:
//! - **command** delay and drops: in the simulator, which stands for the servo bus. A command of
//!   step k delayed by d steps is applied at step k + d; a delay in ms is applied at the first
//!   physics step (1 ms) at or after it. A dropped command never arrives: the servo holds its
//!   last target or torque. When delays overtake each other the newest command wins.
//! - **observation** delay: in the leg, which acts at step k on the body state of step k − d
//!   (a delay in ms: the newest state at least that old, i.e. whole control steps rounded up).
//! - **neighbour** delay and drops: in the receiving leg, which sees a neighbour's message of
//!   step j at step j + 1 + d (instead of j + 1); a dropped message is never seen.
//! - **rate divider** n: the leg decides at steps 0, n, 2n, … of an episode and repeats its
//!   command in between.
//!
//! Every random draw is a pure function of the run's seed, the leg, the knob, the episode and
//! the step ([`draw`]): lockstep runs with the same seed and knobs are bit-identical, whatever
//! the timing of the processes.

use crate::config::ConfigError;
use crate::topology::{LEG_COUNT, Leg};
use crate::wait::WaitStrategy;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The Wi-Fi delay distribution of the random-delay RL literature: 1–6 steps of 20 ms.
pub const WIFI_DELAY_PROBABILITIES: [f64; 6] = [0.308, 0.593, 0.083, 0.0075, 0.0031, 0.0056];

/// The largest delay, in control steps, a knob may ask for.
pub const MAX_DELAY_STEPS: u32 = 64;

/// A random delay, in control steps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RandomDelay {
    /// 1–6 steps with [`WIFI_DELAY_PROBABILITIES`].
    Wifi,
    /// Uniform over `[low, high]` steps, both included.
    UniformSteps([u32; 2]),
}

/// One delay, resolved.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum Delay {
    #[default]
    None,
    Steps(u32),
    /// Milliseconds: commands act at physics-step resolution, observations and neighbour
    /// messages at whole control steps (rounded up).
    Ms(f32),
    Random(RandomDelay),
}

impl Delay {
    /// The delay of one message in physics steps (`substeps` per control step of `dt` s each),
    /// with `u` a uniform draw in [0, 1).
    pub fn physics_steps(self, u: f64, substeps: u32, dt: f64) -> u32 {
        match self {
            Delay::None => 0,
            Delay::Steps(d) => d * substeps,
            Delay::Ms(ms) => (f64::from(ms) / 1000.0 / dt - 1e-9).ceil().max(0.0) as u32,
            Delay::Random(r) => r.sample(u) * substeps,
        }
    }

    /// The delay in control steps (a delay in ms counts as the steps it spans, rounded up).
    pub fn steps(self, u: f64, control_dt: f64) -> u32 {
        match self {
            Delay::None => 0,
            Delay::Steps(d) => d,
            Delay::Ms(ms) => (f64::from(ms) / 1000.0 / control_dt - 1e-9).ceil().max(0.0) as u32,
            Delay::Random(r) => r.sample(u),
        }
    }

    /// The longest delay it can give, in control steps.
    pub fn max_steps(self, control_dt: f64) -> u32 {
        match self {
            Delay::Random(RandomDelay::Wifi) => WIFI_DELAY_PROBABILITIES.len() as u32,
            Delay::Random(RandomDelay::UniformSteps([_, high])) => high,
            other => other.steps(0.0, control_dt),
        }
    }

    pub fn is_random(self) -> bool {
        matches!(self, Delay::Random(_))
    }
}

impl RandomDelay {
    /// The delay for the uniform draw `u` in [0, 1).
    pub fn sample(self, u: f64) -> u32 {
        match self {
            RandomDelay::Wifi => {
                let mut acc = 0.0;
                for (i, p) in WIFI_DELAY_PROBABILITIES.iter().enumerate() {
                    acc += p;
                    if u < acc {
                        return i as u32 + 1;
                    }
                }
                WIFI_DELAY_PROBABILITIES.len() as u32
            }
            RandomDelay::UniformSteps([low, high]) => {
                let span = f64::from(high - low + 1);
                low + ((u * span) as u32).min(high - low)
            }
        }
    }
}

/// Which knob a random draw is for (one independent stream each).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    CommandDelay = 1,
    CommandDrop = 2,
    ObservationDelay = 3,
    /// Neighbour messages: the stream also takes the sender's index.
    NeighbourDelay = 4,
    NeighbourDrop = 5,
}

/// A uniform draw in [0, 1) that depends only on its arguments (SplitMix64 over them): the
/// same run seed, knob, leg, episode and step always give the same value.
pub fn draw(seed: u64, stream: Stream, leg: usize, sender: usize, episode: u64, step: u64) -> f64 {
    unit_draw(
        seed,
        &[stream as u64, leg as u64, sender as u64, episode, step],
    )
}

/// A uniform draw in [0, 1) that depends only on `seed` and `parts` (SplitMix64 over them):
/// the random sources that must not depend on the order of draws (latency knobs, terrain
/// cells, pushes) take theirs from here.
pub fn unit_draw(seed: u64, parts: &[u64]) -> f64 {
    let mut h = seed ^ 0x9e37_79b9_7f4a_7c15;
    for &v in parts {
        h = splitmix(h ^ v);
    }
    (h >> 11) as f64 / (1u64 << 53) as f64
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The servo bus of the robot, as delays on each leg's commands.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BusProfile {
    /// No bus: commands act at the next physics step.
    #[default]
    None,
    /// The real PhantomX: one half-duplex 1 Mbps Dynamixel bus for all 18 servos. The legs are
    /// served in turn (L1 L2 L3 R1 R2 R3), each read (3 positions) then written: the last leg's
    /// command lands last, on the oldest data.
    OneBus,
    /// A bus of its own for each leg, all served at once.
    BusPerLeg,
}

/// One AX-12A read transaction (request, return delay, status packet) at 1 Mbps, ms: fitted to
/// reading all 18 positions in ~12 ms with the factory return delay and in ~3.5 ms with none.
/// The factory setting is the register value 250, which the AX-12A counts in 2 µs: 500 µs
/// (`servo-bus`'s emulator measures 0.70 ms a read of 6 bytes at 500 µs, see docs/hardware.md).
/// Each byte read beyond the 2 of a position adds its wire time, 10 bits at 1 Mbps: `servo-bus`
/// reads 8 (position, speed, load, voltage, temperature), and with `bus_read_bytes = 8` this
/// matches its measured step within 4 % at both return delays (docs/hardware.md).
pub fn bus_read_ms(return_delay_us: f32, read_bytes: u32) -> f32 {
    let extra = read_bytes.saturating_sub(2) as f32 * 0.01;
    3.5 / 18.0 + (12.0 - 3.5) / 18.0 * return_delay_us / 500.0 + extra
}

/// Writing one leg's three targets with one SYNC_WRITE (17 bytes at 1 Mbps, 10 bits a byte), ms.
pub const BUS_LEG_WRITE_MS: f32 = 0.17;

impl BusProfile {
    /// How long after the step's state each leg's command reaches its servos, ms.
    pub fn command_delay_ms(self, return_delay_us: f32, read_bytes: u32) -> [f32; LEG_COUNT] {
        let leg_ms = 3.0 * bus_read_ms(return_delay_us, read_bytes) + BUS_LEG_WRITE_MS;
        match self {
            BusProfile::None => [0.0; LEG_COUNT],
            BusProfile::OneBus => std::array::from_fn(|i| leg_ms * (i + 1) as f32),
            BusProfile::BusPerLeg => [leg_ms; LEG_COUNT],
        }
    }
}

/// One `[latency.<section>]` table as written.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Knobs {
    /// The leg acts on the body state of this many steps before.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub observation_delay_steps: Option<u32>,
    /// The same in ms: the leg acts on the newest state at least this old (whole control
    /// steps, rounded up).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub observation_delay_ms: Option<f32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub observation_delay_random: Option<RandomDelay>,
    /// The leg's command of step k is applied at step k + this.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub command_delay_steps: Option<u32>,
    /// The leg's command is applied this many ms (of simulated time, or wall clock in real
    /// time) after the state it answers.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub command_delay_ms: Option<f32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub command_delay_random: Option<RandomDelay>,
    /// Probability that a command is lost (the servo holds its last one).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub command_drop: Option<f32>,
    /// Extra steps before the leg sees its neighbours' messages.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub neighbour_delay_steps: Option<u32>,
    /// The same in ms (whole control steps, rounded up).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub neighbour_delay_ms: Option<f32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub neighbour_delay_random: Option<RandomDelay>,
    /// Probability that a neighbour's message to this leg is lost.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub neighbour_drop: Option<f32>,
    /// The leg decides every this many steps and holds its command in between.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rate_divider: Option<u32>,
    /// CPUs the process may run on (sched_setaffinity).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cpus: Option<Vec<usize>>,
    /// How the process waits for its messages (overrides `stepping.wait`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wait: Option<WaitStrategy>,
}

fn is_two(v: &u32) -> bool {
    *v == 2
}

/// The `[latency]` table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LatencyConfig {
    pub bus: BusProfile,
    /// The servos' return delay, µs (0..=510; the AX-12A's factory setting, register value
    /// 250 in units of 2 µs, is 500).
    pub bus_return_delay_us: f32,
    /// Bytes read from each servo per step: 2 (positions alone, what the profile was fitted
    /// to) or what `servo-bus` reads, 8 (2..=8).
    #[serde(skip_serializing_if = "is_two")]
    pub bus_read_bytes: u32,
    /// `all`, `tripod-a` (L1 R2 L3), `tripod-b` (R1 L2 R3), `left`, `right`, `L1`…`R3`,
    /// `sim`, `coordinator`.
    #[serde(flatten)]
    pub sections: BTreeMap<String, Knobs>,
}

impl Default for LatencyConfig {
    fn default() -> Self {
        LatencyConfig {
            bus: BusProfile::None,
            bus_return_delay_us: 500.0,
            bus_read_bytes: 2,
            sections: BTreeMap::new(),
        }
    }
}

/// What a leg's knobs resolve to.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LegKnobs {
    pub observation_delay: Delay,
    /// Injected command delay (added to `bus_ms`).
    pub command_delay: Delay,
    pub command_drop: f32,
    pub neighbour_delay: Delay,
    pub neighbour_drop: f32,
    pub rate_divider: u32,
    /// The servo bus's delay of this leg's commands, ms.
    pub bus_ms: f32,
}

impl LegKnobs {
    /// True when nothing is injected (the leg runs as without a `[latency]` table).
    pub fn is_default(&self) -> bool {
        *self
            == LegKnobs {
                rate_divider: 1,
                ..LegKnobs::default()
            }
    }
}

/// Where a process runs and how it waits.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ProcessKnobs {
    pub cpus: Option<Vec<usize>>,
    pub wait: Option<WaitStrategy>,
}

const LEG_ONLY: &str = "only legs have delays, drops and a rate divider";

/// The sections that apply to a leg, least specific first.
fn leg_sections(leg: Leg) -> [&'static str; 4] {
    let tripod = ["tripod-a", "tripod-b"][leg.tripod()];
    let side = if leg.is_left() { "left" } else { "right" };
    ["all", side, tripod, leg.name()]
}

fn is_leg_section(name: &str) -> bool {
    matches!(name, "all" | "left" | "right" | "tripod-a" | "tripod-b")
        || Leg::ALL.iter().any(|l| l.name() == name)
}

impl Knobs {
    fn command_delay(&self) -> Option<Delay> {
        delay_of(
            self.command_delay_steps,
            self.command_delay_ms,
            self.command_delay_random,
        )
    }

    fn observation_delay(&self) -> Option<Delay> {
        delay_of(
            self.observation_delay_steps,
            self.observation_delay_ms,
            self.observation_delay_random,
        )
    }

    fn neighbour_delay(&self) -> Option<Delay> {
        delay_of(
            self.neighbour_delay_steps,
            self.neighbour_delay_ms,
            self.neighbour_delay_random,
        )
    }

    fn has_leg_knobs(&self) -> bool {
        self.command_delay().is_some()
            || self.observation_delay().is_some()
            || self.neighbour_delay().is_some()
            || self.command_drop.is_some()
            || self.neighbour_drop.is_some()
            || self.rate_divider.is_some()
    }

    fn validate(&self, field: &str, cpu_count: usize) -> Result<(), ConfigError> {
        let bad = |key: &str, why: String| ConfigError::invalid(format!("{field}.{key}"), why);
        self.validate_delays(&bad)?;
        for (key, p) in [
            ("command_drop", self.command_drop),
            ("neighbour_drop", self.neighbour_drop),
        ] {
            if let Some(p) = p
                && !(p.is_finite() && (0.0..1.0).contains(&p))
            {
                return Err(bad(
                    key,
                    format!("a probability in 0..1 is needed, got {p}"),
                ));
            }
        }
        if let Some(n) = self.rate_divider
            && !(1..=1000).contains(&n)
        {
            return Err(bad("rate_divider", format!("must be in 1..=1000, got {n}")));
        }
        if let Some(cpus) = &self.cpus {
            if cpus.is_empty() {
                return Err(bad("cpus", "give at least one CPU".into()));
            }
            if let Some(c) = cpus.iter().find(|&&c| c >= cpu_count) {
                return Err(bad(
                    "cpus",
                    format!("CPU {c} does not exist (this machine has CPUs 0..{cpu_count})"),
                ));
            }
        }
        Ok(())
    }

    /// Each delay given at most one way (`_steps`, `_ms` or `_random`), and within bounds.
    fn validate_delays(
        &self,
        bad: &dyn Fn(&str, String) -> ConfigError,
    ) -> Result<(), ConfigError> {
        let ways = |v: [bool; 3]| v.iter().filter(|&&b| b).count();
        let groups = [
            (
                "command_delay",
                ways([
                    self.command_delay_steps.is_some(),
                    self.command_delay_ms.is_some(),
                    self.command_delay_random.is_some(),
                ]),
                self.command_delay(),
            ),
            (
                "observation_delay",
                ways([
                    self.observation_delay_steps.is_some(),
                    self.observation_delay_ms.is_some(),
                    self.observation_delay_random.is_some(),
                ]),
                self.observation_delay(),
            ),
            (
                "neighbour_delay",
                ways([
                    self.neighbour_delay_steps.is_some(),
                    self.neighbour_delay_ms.is_some(),
                    self.neighbour_delay_random.is_some(),
                ]),
                self.neighbour_delay(),
            ),
        ];
        if let Some((key, _, _)) = groups.iter().find(|(_, n, _)| *n > 1) {
            return Err(bad(key, "give one of _steps, _ms or _random".into()));
        }
        for (key, _, d) in groups {
            if let Some(d) = d {
                check_delay(d).map_err(|why| bad(key, why.to_string()))?;
            }
        }
        Ok(())
    }
}

fn delay_of(steps: Option<u32>, ms: Option<f32>, random: Option<RandomDelay>) -> Option<Delay> {
    steps
        .map(Delay::Steps)
        .or(ms.map(Delay::Ms))
        .or(random.map(Delay::Random))
}

/// What is wrong with a delay.
#[derive(Debug, thiserror::Error)]
enum BadDelay {
    #[error("at most {MAX_DELAY_STEPS} steps, got {0}")]
    Steps(u32),
    #[error("must be in 0..=1000 ms, got {0}")]
    Ms(f32),
    #[error("uniform_steps needs low <= high <= {MAX_DELAY_STEPS}, got [{0}, {1}]")]
    Uniform(u32, u32),
}

fn check_delay(d: Delay) -> Result<(), BadDelay> {
    match d {
        Delay::Steps(s) if s > MAX_DELAY_STEPS => Err(BadDelay::Steps(s)),
        Delay::Ms(ms) if !(ms.is_finite() && (0.0..=1000.0).contains(&ms)) => Err(BadDelay::Ms(ms)),
        Delay::Random(RandomDelay::UniformSteps([low, high]))
            if low > high || high > MAX_DELAY_STEPS =>
        {
            Err(BadDelay::Uniform(low, high))
        }
        _ => Ok(()),
    }
}

impl LatencyConfig {
    /// Checks every section; the error names the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        // The machine's CPUs, not this process's share: a process placed on one CPU reads the
        // same config as the launcher.
        // SAFETY: sysconf has no preconditions.
        let cpus = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_CONF) }.max(1) as usize;
        if !(self.bus_return_delay_us.is_finite()
            && (0.0..=510.0).contains(&self.bus_return_delay_us))
        {
            return Err(ConfigError::invalid(
                "latency.bus_return_delay_us",
                format!(
                    "must be in 0..=510 µs (the AX-12A's range), got {}",
                    self.bus_return_delay_us
                ),
            ));
        }
        if !(2..=8).contains(&self.bus_read_bytes) {
            return Err(ConfigError::invalid(
                "latency.bus_read_bytes",
                "must be in 2..=8 (a position alone, up to what servo-bus reads)",
            ));
        }
        for (name, knobs) in &self.sections {
            let field = format!("latency.{name}");
            let process = matches!(name.as_str(), "sim" | "coordinator" | "recorder");
            if !process && !is_leg_section(name) {
                return Err(ConfigError::invalid(
                    field,
                    "unknown section: use all, left, right, tripod-a, tripod-b, L1..L3, R1..R3, \
                     sim, coordinator or recorder",
                ));
            }
            if process && knobs.has_leg_knobs() {
                return Err(ConfigError::invalid(field, LEG_ONLY));
            }
            if name == "recorder" && knobs.wait.is_some() {
                return Err(ConfigError::invalid(
                    format!("{field}.wait"),
                    "the recorder always blocks (it is off the critical path): only cpus",
                ));
            }
            knobs.validate(&field, cpus)?;
        }
        Ok(())
    }

    /// The knobs of `leg`: its sections merged key by key, most specific last.
    pub fn leg(&self, leg: Leg) -> LegKnobs {
        let mut k = LegKnobs {
            rate_divider: 1,
            bus_ms: (self.bus).command_delay_ms(self.bus_return_delay_us, self.bus_read_bytes)
                [leg.index()],
            ..LegKnobs::default()
        };
        for s in leg_sections(leg)
            .iter()
            .filter_map(|n| self.sections.get(*n))
        {
            k.observation_delay = s.observation_delay().unwrap_or(k.observation_delay);
            k.command_delay = s.command_delay().unwrap_or(k.command_delay);
            k.command_drop = s.command_drop.unwrap_or(k.command_drop);
            k.neighbour_delay = s.neighbour_delay().unwrap_or(k.neighbour_delay);
            k.neighbour_drop = s.neighbour_drop.unwrap_or(k.neighbour_drop);
            k.rate_divider = s.rate_divider.unwrap_or(k.rate_divider);
        }
        k
    }

    /// Every leg's knobs, in `Leg::ALL` order.
    pub fn legs(&self) -> [LegKnobs; LEG_COUNT] {
        Leg::ALL.map(|l| self.leg(l))
    }

    /// The placement and wait of a process: `sim`, `coordinator` or a leg's name (whose
    /// sections merge like its other knobs).
    pub fn process(&self, name: &str) -> ProcessKnobs {
        let sections: Vec<&str> = match Leg::ALL.iter().find(|l| l.name() == name) {
            Some(&leg) => leg_sections(leg).to_vec(),
            None => vec![name],
        };
        let mut p = ProcessKnobs::default();
        for s in sections.iter().filter_map(|n| self.sections.get(*n)) {
            p.cpus = s.cpus.clone().or(p.cpus);
            p.wait = s.wait.or(p.wait);
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RunConfig;
    use crate::config::parse_toml;
    use std::path::Path;

    fn parse(text: &str) -> Result<RunConfig, String> {
        parse_toml::<RunConfig>(text, Path::new("l.toml"))
            .and_then(|c| c.validate().map(|_| c))
            .map_err(|e| e.to_string())
    }

    #[test]
    fn sections_merge_from_all_to_the_leg() {
        let c = parse(
            "[latency.all]\ncommand_delay_steps = 1\nneighbour_drop = 0.5\n\
             [latency.tripod-a]\ncommand_delay_random = \"wifi\"\n\
             [latency.L1]\ncommand_delay_ms = 4.5\nrate_divider = 3\n\
             [latency.right]\nobservation_delay_random = { uniform_steps = [0, 4] }\n",
        )
        .unwrap();
        let l = &c.latency;
        assert_eq!(l.leg(Leg::L1).command_delay, Delay::Ms(4.5));
        assert_eq!(l.leg(Leg::L1).rate_divider, 3);
        assert_eq!(
            l.leg(Leg::L3).command_delay,
            Delay::Random(RandomDelay::Wifi)
        );
        assert_eq!(l.leg(Leg::L2).command_delay, Delay::Steps(1));
        assert_eq!(l.leg(Leg::R2).neighbour_drop, 0.5);
        assert_eq!(
            l.leg(Leg::R1).observation_delay,
            Delay::Random(RandomDelay::UniformSteps([0, 4]))
        );
        assert_eq!(l.leg(Leg::L2).observation_delay, Delay::None);
        let back: RunConfig = parse_toml(&c.to_toml(), Path::new("x")).unwrap();
        assert_eq!(back, c, "a resolved config round-trips");
        assert!(RunConfig::default().latency.leg(Leg::R3).is_default());
    }

    #[test]
    fn bad_knobs_name_the_key() {
        let cases = [
            ("[latency.L7]\ncommand_drop = 0.1", "latency.L7"),
            (
                "[latency.L1]\ncommand_drop = 1.0",
                "latency.L1.command_drop",
            ),
            ("[latency.L1]\ncommand_delay = 2", "command_delay"),
            (
                "[latency.all]\ncommand_delay_steps = 1\ncommand_delay_ms = 3.0",
                "latency.all.command_delay",
            ),
            (
                "[latency.R2]\ncommand_delay_random = { uniform_steps = [4, 2] }",
                "latency.R2.command_delay",
            ),
            ("[latency.L1]\nrate_divider = 0", "latency.L1.rate_divider"),
            ("[latency.sim]\ncommand_drop = 0.1", "latency.sim"),
            ("[latency.sim]\ncpus = [4096]", "latency.sim.cpus"),
            (
                "[latency.recorder]\nwait = \"yield\"",
                "latency.recorder.wait",
            ),
            ("[latency]\nbus = \"can\"", "can"),
            (
                "[latency]\nbus_return_delay_us = 900",
                "bus_return_delay_us",
            ),
            (
                "[latency.L1]\ncommand_delay_steps = 1000",
                "latency.L1.command_delay",
            ),
        ];
        for (text, expected) in cases {
            let e = parse(text).unwrap_err();
            assert!(e.contains(expected), "{text:?} gave {e}");
        }
    }

    #[test]
    fn process_knobs_come_from_their_sections() {
        let c = parse(
            "[latency.sim]\ncpus = [0]\nwait = \"yield\"\n\
             [latency.all]\nwait = \"spin-then-block\"\n[latency.R3]\ncpus = [0]\n",
        )
        .unwrap();
        let l = &c.latency;
        assert_eq!(l.process("sim").wait, Some(WaitStrategy::Yield));
        assert_eq!(l.process("R3").cpus, Some(vec![0]));
        assert_eq!(l.process("R3").wait, Some(WaitStrategy::SpinThenBlock));
        assert_eq!(l.process("coordinator"), ProcessKnobs::default());
    }

    #[test]
    fn random_delays_follow_their_distributions() {
        let n = 200_000;
        let mut counts = [0u32; 7];
        for step in 0..n {
            let u = draw(7, Stream::CommandDelay, 2, 0, 1, step);
            counts[RandomDelay::Wifi.sample(u) as usize] += 1;
        }
        for (i, p) in WIFI_DELAY_PROBABILITIES.iter().enumerate() {
            let f = f64::from(counts[i + 1]) / n as f64;
            assert!((f - p).abs() < 0.005, "{} steps: {f} against {p}", i + 1);
        }
        let uniform = RandomDelay::UniformSteps([2, 4]);
        let mut seen = [0u32; 5];
        for step in 0..30_000 {
            seen[uniform.sample(draw(1, Stream::ObservationDelay, 0, 0, 0, step)) as usize] += 1;
        }
        assert_eq!(&seen[..2], &[0, 0]);
        assert!(
            seen[2..].iter().all(|&c| (9_500..10_500).contains(&c)),
            "{seen:?}"
        );
        assert_eq!(
            draw(3, Stream::CommandDrop, 1, 0, 2, 9),
            draw(3, Stream::CommandDrop, 1, 0, 2, 9)
        );
        assert_ne!(
            draw(3, Stream::CommandDrop, 1, 0, 2, 9),
            draw(3, Stream::CommandDrop, 2, 0, 2, 9)
        );
    }

    #[test]
    fn the_bus_profiles_delay_the_legs_in_turn_or_at_once() {
        let one = BusProfile::OneBus.command_delay_ms(500.0, 2);
        let per_leg = BusProfile::BusPerLeg.command_delay_ms(500.0, 2);
        // 18 reads with the default return delay: ~12 ms, as measured on the robot.
        assert!(
            (one[5] - 12.0 - 6.0 * BUS_LEG_WRITE_MS).abs() < 0.01,
            "{one:?}"
        );
        assert!(one.windows(2).all(|w| w[1] > w[0]));
        assert!(per_leg.iter().all(|&d| (d - one[0]).abs() < 1e-6));
        let fast = BusProfile::BusPerLeg.command_delay_ms(0.0, 2);
        assert!(
            (fast[0] - (3.5 / 6.0 + BUS_LEG_WRITE_MS)).abs() < 0.01,
            "{fast:?}"
        );
        assert_eq!(Delay::Ms(2.5).physics_steps(0.0, 20, 0.001), 3);
        assert_eq!(Delay::Ms(2.0).physics_steps(0.0, 20, 0.001), 2);
        assert_eq!(Delay::Steps(2).physics_steps(0.0, 20, 0.001), 40);
        assert_eq!(Delay::Ms(25.0).steps(0.0, 0.02), 2);
        assert_eq!(Delay::Ms(20.0).steps(0.0, 0.02), 1);
        assert_eq!(Delay::Ms(0.0).steps(0.0, 0.02), 0);
    }
}
