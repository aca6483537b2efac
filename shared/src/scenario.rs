//! What the robot meets beyond flat ground and six sound legs: rough ground (`[terrain]`), a
//! lost or weak leg (`[faults.<leg>]`) and pushes on the torso (`[perturbation]`).
//!
//! ```toml
//! [terrain]
//! kind = "heightfield"   # flat (the default: rapier's half-space) | heightfield
//! amplitude_m = 0.02     # each grid vertex at a height uniform in [-0.02, 0.02] m
//! cell_m = 0.1           # grid spacing
//! steps_m = 0.01         # and squares of step_size_m raised by 1 cm, one in two (0: none)
//! seed = 7               # the same seed, the same ground in every episode and run
//!
//! [faults.L1]
//! mode = "limp"          # limp | locked | weak (with torque_scale) | removed
//! at_step = 100          # control step of each episode it starts at (0: from the start)
//!
//! [perturbation]
//! push_n = 5             # a sideways push on the torso of 5 N ...
//! push_every_s = 2       # ... every 2 s of each episode ...
//! push_duration_s = 0.1  # ... for 0.1 s, to the left or right as the run's seed draws
//! ```
//!
//! Only the physics changes: a faulty leg's process keeps running, sensing and learning. With
//! none of the three tables a run is bit-identical to one before they existed. The heights,
//! the faults and the push schedule are pure functions of the configuration, so the viewer and
//! `scripts/animate` draw the same ground and mark the same leg as the simulator used.

use crate::config::{ConfigError, ensure};
use crate::latency_knobs::unit_draw;
use crate::topology::{LEG_COUNT, Leg};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The ground.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum TerrainKind {
    /// A flat, infinite ground at height 0.
    #[default]
    Flat,
    /// A rapier heightfield of random heights (and steps), `size_m` square around the start.
    Heightfield,
}

/// `[terrain]`: the ground the robot stands and walks on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TerrainConfig {
    pub kind: TerrainKind,
    /// Heightfield: each vertex of the grid stands at a height uniform in
    /// `[-amplitude_m, amplitude_m]`, m; the ground between vertices is flat triangles.
    pub amplitude_m: f32,
    /// Heightfield: the grid's spacing, m.
    pub cell_m: f32,
    /// Heightfield: random steps of this height, m (0: none): each square of `step_size_m`
    /// is raised by `steps_m` or not, one chance in two. Their edges slope over one cell.
    pub steps_m: f32,
    /// Heightfield: the side of a step's square, m.
    pub step_size_m: f32,
    /// Heightfield: the side of the square field, centred on the start, m. Beyond it there is no
    /// ground: at the default, 24 m, a 20 s episode would need 0.6 m/s to reach its edge.
    pub size_m: f32,
    /// Heightfield: the seed of the heights.
    pub seed: u64,
    /// Heightfield: a new ground every episode (for training under randomisation): episode e's
    /// heights from seed + e, its amplitude and steps scaled by a factor uniform in [0, 1]
    /// drawn from the seed and e. false: the same ground in every episode.
    pub per_episode: bool,
}

impl Default for TerrainConfig {
    fn default() -> Self {
        TerrainConfig {
            kind: TerrainKind::Flat,
            amplitude_m: 0.0,
            cell_m: 0.1,
            steps_m: 0.0,
            step_size_m: 0.3,
            size_m: 24.0,
            seed: 1,
            per_episode: false,
        }
    }
}

/// At most this many grid vertices per side (4000² heights are 64 MB).
const MAX_VERTICES_PER_SIDE: f32 = 4000.0;

impl TerrainConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let finite_in = |v: f32, lo: f32, hi: f32| v.is_finite() && (lo..=hi).contains(&v);
        ensure(
            finite_in(self.amplitude_m, 0.0, 0.2),
            "terrain.amplitude_m",
            format!("must be in 0..=0.2 m, got {}", self.amplitude_m),
        )?;
        ensure(
            finite_in(self.steps_m, 0.0, 0.2),
            "terrain.steps_m",
            format!("must be in 0..=0.2 m, got {}", self.steps_m),
        )?;
        ensure(
            finite_in(self.cell_m, 0.01, 1.0),
            "terrain.cell_m",
            format!("must be in 0.01..=1 m, got {}", self.cell_m),
        )?;
        ensure(
            finite_in(self.size_m, 1.0, 400.0),
            "terrain.size_m",
            format!("must be in 1..=400 m, got {}", self.size_m),
        )?;
        ensure(
            self.size_m / self.cell_m <= MAX_VERTICES_PER_SIDE,
            "terrain.cell_m",
            format!(
                "{} m cells over {} m are more than {MAX_VERTICES_PER_SIDE} per side",
                self.cell_m, self.size_m
            ),
        )?;
        ensure(
            finite_in(self.step_size_m, self.cell_m, self.size_m),
            "terrain.step_size_m",
            format!(
                "must be in cell_m..=size_m ({}..={} m), got {}",
                self.cell_m, self.size_m, self.step_size_m
            ),
        )
    }

    /// The heights of a heightfield (None: flat ground); with `per_episode`, episode 0's.
    pub fn grid(&self) -> Option<HeightGrid> {
        self.grid_of_episode(0)
    }

    /// The heights of episode `episode` (None: flat ground).
    pub fn grid_of_episode(&self, episode: u64) -> Option<HeightGrid> {
        if self.kind != TerrainKind::Heightfield {
            return None;
        }
        if !self.per_episode {
            return Some(HeightGrid::generate(self));
        }
        let scale = unit_draw(self.seed, &[4, episode]) as f32;
        Some(HeightGrid::generate(&TerrainConfig {
            seed: self.seed.wrapping_add(episode),
            amplitude_m: self.amplitude_m * scale,
            steps_m: self.steps_m * scale,
            ..self.clone()
        }))
    }
}

/// A square grid of ground heights around the origin: vertex `(ix, iy)` is at
/// `(origin + ix·cell, origin + iy·cell)`, and the ground between four vertices is two flat
/// triangles.
#[derive(Clone, Debug, PartialEq)]
pub struct HeightGrid {
    pub cell_m: f32,
    /// Vertices per side.
    pub n: usize,
    /// Height of vertex `(ix, iy)` at `iy * n + ix`, m.
    pub heights: Vec<f32>,
}

impl HeightGrid {
    /// The heights `config` describes.
    pub fn generate(config: &TerrainConfig) -> HeightGrid {
        let cells = (config.size_m / config.cell_m).round().max(1.0) as usize;
        let n = cells + 1;
        let origin = -(cells as f32) * config.cell_m / 2.0;
        let mut heights = Vec::with_capacity(n * n);
        for iy in 0..n {
            for ix in 0..n {
                let noise = 2.0 * unit_draw(config.seed, &[1, ix as u64, iy as u64]) - 1.0;
                let mut h = config.amplitude_m * noise as f32;
                if config.steps_m > 0.0 {
                    // (a vertex on a square's edge belongs to the square it starts)
                    let block = |i: usize| {
                        ((origin + i as f32 * config.cell_m) / config.step_size_m + 1e-4).floor()
                            as i64
                    };
                    let (bx, by) = (block(ix) as u64, block(iy) as u64);
                    if unit_draw(config.seed, &[2, bx, by]) < 0.5 {
                        h += config.steps_m;
                    }
                }
                heights.push(h);
            }
        }
        HeightGrid {
            cell_m: config.cell_m,
            n,
            heights,
        }
    }

    /// A grid of `n` × `n` vertices (n ≥ 2) with the given heights (`iy * n + ix`); panics
    /// otherwise (for tests and tools that build a ground by hand).
    pub fn from_heights(n: usize, cell_m: f32, heights: Vec<f32>) -> HeightGrid {
        assert!(n >= 2, "a grid needs two vertices a side, got {n}");
        assert_eq!(heights.len(), n * n, "a grid of {n} × {n} heights");
        HeightGrid { cell_m, n, heights }
    }

    /// Coordinate of the first vertex along x and y, m.
    pub fn origin(&self) -> f32 {
        -((self.n - 1) as f32) * self.cell_m / 2.0
    }

    /// The side of the field, m.
    pub fn size(&self) -> f32 {
        (self.n - 1) as f32 * self.cell_m
    }

    pub fn height(&self, ix: usize, iy: usize) -> f32 {
        self.heights[iy * self.n + ix]
    }

    /// Position of vertex `(ix, iy)`.
    pub fn vertex(&self, ix: usize, iy: usize) -> [f32; 3] {
        let o = self.origin();
        [
            o + ix as f32 * self.cell_m,
            o + iy as f32 * self.cell_m,
            self.height(ix, iy),
        ]
    }

    /// The cell `(ix, iy)` whose square holds `(x, y)`, if inside the field.
    pub fn cell_at(&self, x: f32, y: f32) -> Option<(usize, usize)> {
        let f = |v: f32| ((v - self.origin()) / self.cell_m).floor();
        let (fx, fy) = (f(x), f(y));
        let cells = (self.n - 1) as f32;
        (fx >= 0.0 && fy >= 0.0 && fx < cells && fy < cells).then_some((fx as usize, fy as usize))
    }

    /// The ground's height at `(x, y)`, bilinear between the four vertices around it (the
    /// simulator's two triangles per cell differ from it by less than the cell's unevenness);
    /// 0 outside the field. For drawing.
    pub fn height_at(&self, x: f32, y: f32) -> f32 {
        let Some((ix, iy)) = self.cell_at(x, y) else {
            return 0.0;
        };
        let [x0, y0, _] = self.vertex(ix, iy);
        let (u, v) = ((x - x0) / self.cell_m, (y - y0) / self.cell_m);
        let h = |dx: usize, dy: usize| self.height(ix + dx, iy + dy);
        (1.0 - v) * ((1.0 - u) * h(0, 0) + u * h(1, 0)) + v * ((1.0 - u) * h(0, 1) + u * h(1, 1))
    }

    /// The highest ground in the rectangle `[x0, x1] × [y0, y1]` (over the vertices of every
    /// cell it touches, so never below the ground there), m; 0 outside the field.
    pub fn highest_in(&self, [x0, y0]: [f32; 2], [x1, y1]: [f32; 2]) -> f32 {
        let index =
            |v: f32| (((v - self.origin()) / self.cell_m).max(0.0) as usize).min(self.n - 1);
        let (ix0, ix1) = (index(x0), (index(x1) + 1).min(self.n - 1));
        let (iy0, iy1) = (index(y0), (index(y1) + 1).min(self.n - 1));
        let mut top = f32::NEG_INFINITY;
        for iy in iy0..=iy1 {
            for ix in ix0..=ix1 {
                top = top.max(self.height(ix, iy));
            }
        }
        if top.is_finite() { top } else { 0.0 }
    }
}

/// What is wrong with a leg.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FaultMode {
    /// Its servos' torque off: the joints swing free (gearbox friction aside).
    Limp,
    /// Held rigid at the angles it has when the fault starts.
    Locked,
    /// Its servos give `torque_scale` of their stall torque.
    Weak,
    /// The leg's links are gone (its joints read 0, its foot never touches).
    Removed,
}

impl FaultMode {
    /// The colour the viewer and `scripts/animate` draw a leg with this fault in (RGB).
    pub const fn colour(self) -> (u8, u8, u8) {
        match self {
            FaultMode::Limp => (235, 140, 40),
            FaultMode::Locked => (70, 110, 220),
            FaultMode::Weak => (225, 200, 50),
            FaultMode::Removed => (0, 0, 0),
        }
    }

    pub const fn name(self) -> &'static str {
        match self {
            FaultMode::Limp => "limp",
            FaultMode::Locked => "locked",
            FaultMode::Weak => "weak",
            FaultMode::Removed => "removed",
        }
    }
}

/// `[faults.<leg>]`: a fault of one leg (`L1` … `R3`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultConfig {
    pub mode: FaultMode,
    /// `weak`: the share of the stall torque left, in (0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub torque_scale: Option<f32>,
    /// The control step of each episode at which the fault starts (0: from the start).
    #[serde(default)]
    pub at_step: u64,
}

/// A leg's fault, resolved.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fault {
    pub mode: FaultMode,
    /// 1 but for `weak`.
    pub torque_scale: f32,
    pub at_step: u64,
}

/// The faults of a run, each leg's from its `[faults.<leg>]` (validated).
pub fn resolve_faults(
    faults: &BTreeMap<String, FaultConfig>,
    episode_steps: u64,
) -> Result<[Option<Fault>; LEG_COUNT], ConfigError> {
    let mut out = [None; LEG_COUNT];
    for (name, f) in faults {
        let field = |key: &str| format!("faults.{name}.{key}");
        let leg: Leg = name.parse().map_err(|_| {
            ConfigError::invalid(
                format!("faults.{name}"),
                "no such leg: faults are given per leg, L1 L2 L3 R1 R2 R3",
            )
        })?;
        let torque_scale = match (f.mode, f.torque_scale) {
            (FaultMode::Weak, Some(s)) if s.is_finite() && s > 0.0 && s <= 1.0 => s,
            (FaultMode::Weak, Some(s)) => {
                return Err(ConfigError::invalid(
                    field("torque_scale"),
                    format!("must be in (0, 1], got {s}"),
                ));
            }
            (FaultMode::Weak, None) => {
                return Err(ConfigError::invalid(
                    field("torque_scale"),
                    "a weak leg needs its torque_scale, in (0, 1]",
                ));
            }
            (mode, Some(_)) => {
                return Err(ConfigError::invalid(
                    field("torque_scale"),
                    format!("only a weak leg has one, not a {} one", mode.name()),
                ));
            }
            (_, None) => 1.0,
        };
        ensure(
            f.at_step < episode_steps,
            &field("at_step"),
            format!(
                "must be below episode_steps ({episode_steps}), or the fault never starts; got {}",
                f.at_step
            ),
        )?;
        out[leg.index()] = Some(Fault {
            mode: f.mode,
            torque_scale,
            at_step: f.at_step,
        });
    }
    Ok(out)
}

/// `[random_faults]`: training with faults that come at random, so that a controller meets a
/// lost leg: in a share of the episodes one leg, drawn at random, fails in one of `modes` at a
/// control step drawn from `from_step`. Drawn from the run's seed and the episode alone (a
/// lockstep run stays deterministic). Training only: an evaluation is of the faults it names.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomFaults {
    /// Share of the episodes with a fault, in (0, 1].
    pub share: f64,
    /// The modes drawn among (`limp`, `locked`, `removed`; not `weak`).
    pub modes: Vec<FaultMode>,
    /// The control step the fault starts at: uniform in `[first, last]`.
    pub from_step: [u64; 2],
}

impl Default for RandomFaults {
    fn default() -> Self {
        RandomFaults {
            share: 0.25,
            modes: vec![FaultMode::Limp],
            from_step: [0, 0],
        }
    }
}

impl RandomFaults {
    /// Checks every key; the error names the first bad one.
    pub fn validate(&self, episode_steps: u64) -> Result<(), ConfigError> {
        ensure(
            self.share.is_finite() && self.share > 0.0 && self.share <= 1.0,
            "random_faults.share",
            "must be in (0, 1]",
        )?;
        ensure(
            !self.modes.is_empty() && !self.modes.contains(&FaultMode::Weak),
            "random_faults.modes",
            "give one or more of limp, locked, removed (a weak leg needs its own torque_scale: \
             use [faults.<leg>])",
        )?;
        let [first, last] = self.from_step;
        ensure(
            first <= last && last < episode_steps,
            "random_faults.from_step",
            format!("must be [first, last] with first <= last < episode_steps ({episode_steps})"),
        )
    }

    /// The faults of `episode` of a run seeded `seed`: none, or one leg's.
    pub fn of_episode(&self, seed: u64, episode: u64) -> [Option<Fault>; LEG_COUNT] {
        use rand::{Rng, SeedableRng};
        let mixed = seed ^ episode.wrapping_add(1).wrapping_mul(0xD1B5_4A32_D192_ED03);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(mixed);
        let mut out = [None; LEG_COUNT];
        if rng.random_bool(self.share) {
            let leg = rng.random_range(0..LEG_COUNT);
            out[leg] = Some(Fault {
                mode: self.modes[rng.random_range(0..self.modes.len())],
                torque_scale: 1.0,
                at_step: rng.random_range(self.from_step[0]..=self.from_step[1]),
            });
        }
        out
    }
}

/// The faults in words, e.g. `L1 limp, R2 weak (40 %) from step 100`; empty for none.
pub fn describe(faults: &[Option<Fault>; LEG_COUNT]) -> String {
    let words: Vec<String> = (Leg::ALL.iter().zip(faults))
        .filter_map(|(leg, f)| {
            let f = f.as_ref()?;
            let scale = if f.mode == FaultMode::Weak {
                format!(" ({:.0} %)", 100.0 * f.torque_scale)
            } else {
                String::new()
            };
            let from = if f.at_step > 0 {
                format!(" from step {}", f.at_step)
            } else {
                String::new()
            };
            Some(format!("{leg} {}{scale}{from}", f.mode.name()))
        })
        .collect();
    words.join(", ")
}

/// `[perturbation]`: sideways pushes on the torso.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerturbationConfig {
    /// The push's force, N (0: no pushes). It acts at the torso's centre of mass, horizontal
    /// and across the torso's heading; whether to the left or the right is drawn for each push
    /// from the run's seed.
    pub push_n: f32,
    /// A push starts every this many seconds of an episode (the first after as many).
    pub push_every_s: f32,
    /// How long each push lasts, s.
    pub push_duration_s: f32,
}

impl Default for PerturbationConfig {
    fn default() -> Self {
        PerturbationConfig {
            push_n: 0.0,
            push_every_s: 2.0,
            push_duration_s: 0.1,
        }
    }
}

impl PerturbationConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        ensure(
            self.push_n.is_finite() && (0.0..=200.0).contains(&self.push_n),
            "perturbation.push_n",
            format!("must be in 0..=200 N, got {}", self.push_n),
        )?;
        ensure(
            self.push_duration_s.is_finite() && self.push_duration_s > 0.0,
            "perturbation.push_duration_s",
            format!("must be positive, got {}", self.push_duration_s),
        )?;
        ensure(
            self.push_every_s.is_finite() && self.push_every_s > self.push_duration_s,
            "perturbation.push_every_s",
            format!(
                "must be longer than push_duration_s ({} s), got {}",
                self.push_duration_s, self.push_every_s
            ),
        )
    }

    pub fn active(&self) -> bool {
        self.push_n > 0.0
    }

    /// The sideways force on the torso at `time_s` of episode `episode`, N: positive to the
    /// torso's left, negative to its right, 0 between pushes.
    pub fn force_at(&self, seed: u64, episode: u64, time_s: f64) -> f32 {
        if !self.active() {
            return 0.0;
        }
        let every = f64::from(self.push_every_s);
        let k = (time_s / every).floor();
        let into = time_s - k * every;
        // (1 µs: a physics step that starts where a push ends is not in it)
        if k < 1.0 || into + 1e-6 >= f64::from(self.push_duration_s) {
            return 0.0;
        }
        let left = unit_draw(seed, &[3, episode, k as u64]) < 0.5;
        if left { self.push_n } else { -self.push_n }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn heightfield() -> TerrainConfig {
        TerrainConfig {
            kind: TerrainKind::Heightfield,
            amplitude_m: 0.02,
            size_m: 4.0,
            ..TerrainConfig::default()
        }
    }

    #[test]
    fn heights_stay_within_the_amplitude_and_depend_only_on_the_seed() {
        let g = heightfield().grid().unwrap();
        assert_eq!(g.n, 41);
        assert!((g.origin() + 2.0).abs() < 1e-6);
        assert!(g.heights.iter().all(|h| h.abs() <= 0.02));
        let spread = g.heights.iter().fold(0f32, |m, h| m.max(h.abs()));
        assert!(spread > 0.015, "the heights use the amplitude: {spread}");
        assert_eq!(g, heightfield().grid().unwrap());
        let other = TerrainConfig {
            seed: 2,
            ..heightfield()
        };
        assert_ne!(g, other.grid().unwrap());
        assert_eq!(TerrainConfig::default().grid(), None);
        assert_eq!(heightfield().grid_of_episode(5), heightfield().grid());
        let varied = TerrainConfig {
            per_episode: true,
            ..heightfield()
        };
        let (a, b) = (
            varied.grid_of_episode(1).unwrap(),
            varied.grid_of_episode(2).unwrap(),
        );
        assert_ne!(a, b, "a new ground every episode");
        assert_eq!(a, varied.grid_of_episode(1).unwrap());
        assert!(a.heights.iter().chain(&b.heights).all(|h| h.abs() <= 0.02));
    }

    #[test]
    fn steps_raise_whole_squares_by_their_height() {
        let config = TerrainConfig {
            amplitude_m: 0.0,
            steps_m: 0.03,
            step_size_m: 0.5,
            ..heightfield()
        };
        let g = config.grid().unwrap();
        assert!(g.heights.iter().all(|&h| h == 0.0 || h == 0.03));
        let raised = g.heights.iter().filter(|&&h| h > 0.0).count();
        assert!(raised > g.heights.len() / 4 && raised < 3 * g.heights.len() / 4);
        // Within one square (vertices 0.0, 0.1, … 0.4 m from its corner) one height.
        let corner = ((0.0 - g.origin()) / g.cell_m).round() as usize;
        let h = g.height(corner, corner);
        for d in 0..5 {
            assert_eq!(g.height(corner + d, corner + 4 - d), h);
        }
    }

    #[test]
    fn the_highest_ground_under_a_rectangle_covers_its_cells() {
        let mut heights = vec![0.0; 25];
        heights[2 * 5 + 3] = 0.05; // vertex (3, 2) at (0.1, 0.0)
        let g = HeightGrid::from_heights(5, 0.1, heights);
        let [x, y, z] = g.vertex(3, 2);
        assert!((x - 0.1).abs() < 1e-6 && y.abs() < 1e-6 && z == 0.05);
        assert_eq!(g.cell_at(0.05, 0.01), Some((2, 2)));
        assert_eq!(g.cell_at(0.3, 0.0), None);
        assert_eq!(g.highest_in([0.02, 0.02], [0.04, 0.04]), 0.05);
        assert_eq!(g.highest_in([-0.2, -0.2], [-0.15, -0.15]), 0.0);
        assert!((g.height_at(0.1, 0.0) - 0.05).abs() < 1e-6);
        assert!((g.height_at(0.05, 0.0) - 0.025).abs() < 1e-6);
        assert_eq!(g.height_at(5.0, 0.0), 0.0);
    }

    #[test]
    fn bad_terrain_values_are_refused_with_their_key() {
        for (config, key) in [
            (
                TerrainConfig {
                    amplitude_m: -0.01,
                    ..heightfield()
                },
                "terrain.amplitude_m",
            ),
            (
                TerrainConfig {
                    steps_m: f32::NAN,
                    ..heightfield()
                },
                "terrain.steps_m",
            ),
            (
                TerrainConfig {
                    cell_m: 0.001,
                    ..heightfield()
                },
                "terrain.cell_m",
            ),
        ] {
            let err = config.validate().unwrap_err().to_string();
            assert!(err.contains(key), "{err}");
        }
        heightfield().validate().unwrap();
    }

    #[test]
    fn faults_name_their_leg_mode_and_scale() {
        let weak = FaultConfig {
            mode: FaultMode::Weak,
            torque_scale: Some(0.5),
            at_step: 10,
        };
        let limp = FaultConfig {
            mode: FaultMode::Limp,
            torque_scale: None,
            at_step: 0,
        };
        let map = |entries: &[(&str, FaultConfig)]| {
            entries
                .iter()
                .map(|(k, v)| (k.to_string(), *v))
                .collect::<BTreeMap<_, _>>()
        };
        let faults = resolve_faults(&map(&[("L1", limp), ("R2", weak)]), 100).unwrap();
        assert_eq!(faults[0].unwrap().mode, FaultMode::Limp);
        assert_eq!(faults[0].unwrap().torque_scale, 1.0);
        assert_eq!(faults[Leg::R2.index()].unwrap().torque_scale, 0.5);
        assert_eq!(faults.iter().flatten().count(), 2);
        assert_eq!(describe(&faults), "L1 limp, R2 weak (50 %) from step 10");
        for (entries, key) in [
            (map(&[("L4", limp)]), "faults.L4"),
            (
                map(&[(
                    "L1",
                    FaultConfig {
                        torque_scale: None,
                        ..weak
                    },
                )]),
                "faults.L1.torque_scale",
            ),
            (
                map(&[(
                    "L1",
                    FaultConfig {
                        torque_scale: Some(1.5),
                        ..weak
                    },
                )]),
                "faults.L1.torque_scale",
            ),
            (
                map(&[(
                    "L1",
                    FaultConfig {
                        torque_scale: Some(0.5),
                        ..limp
                    },
                )]),
                "faults.L1.torque_scale",
            ),
            (
                map(&[(
                    "L1",
                    FaultConfig {
                        at_step: 100,
                        ..limp
                    },
                )]),
                "faults.L1.at_step",
            ),
        ] {
            let err = resolve_faults(&entries, 100).unwrap_err().to_string();
            assert!(err.contains(key), "{err}");
        }
        let unknown: Result<FaultConfig, _> = toml::from_str("mode = \"broken\"");
        let err = unknown.unwrap_err().to_string();
        assert!(err.contains("broken") && err.contains("limp"), "{err}");
    }

    #[test]
    fn pushes_come_every_period_for_their_duration_from_either_side() {
        let p = PerturbationConfig {
            push_n: 5.0,
            push_every_s: 2.0,
            push_duration_s: 0.1,
        };
        p.validate().unwrap();
        assert_eq!(p.force_at(1, 0, 0.05), 0.0, "no push at the start");
        assert_eq!(p.force_at(1, 0, 2.05).abs(), 5.0);
        assert_eq!(p.force_at(1, 0, 2.1), 0.0);
        assert_eq!(p.force_at(1, 0, 4.0).abs(), 5.0);
        let sides: Vec<f32> = (0..40).map(|e| p.force_at(1, e, 2.0)).collect();
        assert!(sides.contains(&5.0) && sides.contains(&-5.0));
        assert_eq!(
            sides,
            (0..40).map(|e| p.force_at(1, e, 2.0)).collect::<Vec<_>>()
        );
        let none = PerturbationConfig::default();
        assert_eq!(none.force_at(1, 0, 2.0), 0.0);
        let bad = PerturbationConfig {
            push_every_s: 0.05,
            ..p
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("push_every_s")
        );
    }
}
