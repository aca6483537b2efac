//! A run's bus log (`bus.log`, written by the recorder) as a rerun recording (`.rrd`): the torso
//! and every link as their URDF collision shapes, posed from each body state by forward
//! kinematics; the feet, coloured by contact, with their ground forces; the torso's path; and
//! time series of height, forward speed, per-leg reward and command latency, per-joint angle
//! and torque. Two timelines: `step` (the run's state count, across episodes) and `sim_time`.
//! A `[terrain]` heightfield is drawn as the mesh the simulator stood on (`world/ground`);
//! a faulty leg (`[faults.<leg>]`) in its fault's colour, a removed one not at all, and the
//! faults in words at `faults`.
//!
//! This crate is the only one that builds rerun (its SDK, `re_sdk`): the runtime's processes
//! never link it.

use re_sdk::RecordingStream;
use re_sdk_types::archetypes::{
    Arrows3D, Boxes3D, Capsules3D, Cylinders3D, Ellipsoids3D, LineStrips3D, Mesh3D, Points3D,
    Scalars, TextDocument, Transform3D,
};
use re_sdk_types::components::Color;
use re_sdk_types::datatypes::Quaternion;
use robot::RobotModel;
use robot::Shape;
use shared::bus_log;
use shared::messages::{BodyState, StepInfo};
use shared::scenario::{self, Fault, FaultMode};
use shared::topology::joint_names;
use shared::{Leg, RunConfig, run_dir};
use std::path::{Path, PathBuf};

/// The rerun SDK's version: `scripts/view` installs the viewer of the same one.
pub const RERUN_VERSION: &str = "0.36.3";
/// Metres of arrow per newton of foot force.
const FORCE_SCALE: f32 = 0.02;

#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error(transparent)]
    Log(#[from] bus_log::LogError),
    #[error(transparent)]
    Config(#[from] shared::ConfigError),
    #[error(transparent)]
    Model(#[from] robot::ModelError),
    #[error("rerun: {0}")]
    Rerun(String),
}

fn rerun_error(e: impl std::fmt::Display) -> ViewError {
    ViewError::Rerun(e.to_string())
}

/// What went into a recording.
#[derive(Clone, Debug, PartialEq)]
pub struct Written {
    pub path: PathBuf,
    pub episode: u64,
    /// Body states drawn (frames on the `step` timeline).
    pub frames: usize,
}

/// The robot model the run simulated.
pub fn model_of(run: &Path) -> Result<RobotModel, ViewError> {
    let config = RunConfig::load(&run.join(run_dir::CONFIG))?;
    Ok(RobotModel::load(config.sim.model.as_deref())?)
}

fn quaternion(q: robot::Rotation) -> Quaternion {
    Quaternion::from_xyzw(q.to_array())
}

/// Each link's fault (by link index): the fault of the leg it belongs to.
fn link_faults(
    model: &RobotModel,
    faults: &[Option<Fault>; shared::LEG_COUNT],
) -> Vec<Option<FaultMode>> {
    let mut out = vec![None; model.links.len()];
    for (j, joint) in model.joints.iter().enumerate() {
        out[joint.child] = faults[j / shared::JOINTS_PER_LEG].map(|f| f.mode);
    }
    out
}

/// Logs each link's collision shapes once, in the link's frame (a faulty leg's in its fault's
/// colour, a removed leg's not at all), then the ground.
fn log_shapes(
    rec: &RecordingStream,
    model: &RobotModel,
    config: &RunConfig,
    episode: u64,
) -> Result<(), ViewError> {
    let faults = config.faults()?;
    let by_link = link_faults(model, &faults);
    for (link, fault) in model.links.iter().zip(by_link) {
        let grey = match fault {
            Some(FaultMode::Removed) => continue,
            Some(mode) => {
                let (r, g, b) = mode.colour();
                Color::from_rgb(r, g, b)
            }
            None => Color::from_rgb(150, 160, 175),
        };
        for (i, c) in link.collisions.iter().enumerate() {
            let path = format!("robot/{}/shape_{i}", link.name);
            let at = c.origin.translation.to_array();
            let rot = quaternion(c.origin.rotation);
            let logged = match c.shape {
                Shape::Box { half_extents } => rec.log_static(
                    path,
                    &Boxes3D::from_centers_and_half_sizes([at], [half_extents.to_array()])
                        .with_quaternions([rot])
                        .with_colors([grey]),
                ),
                Shape::Sphere { radius } => rec.log_static(
                    path,
                    &Ellipsoids3D::from_centers_and_radii([at], [radius]).with_colors([grey]),
                ),
                Shape::Capsule {
                    radius,
                    half_length,
                } => {
                    // rerun's capsule runs from its origin along +Z; ours is centred.
                    let start = (c.origin * robot::Vector::new(0.0, 0.0, -half_length)).to_array();
                    rec.log_static(
                        path,
                        &Capsules3D::from_lengths_and_radii([2.0 * half_length], [radius])
                            .with_translations([start])
                            .with_quaternions([rot])
                            .with_colors([grey]),
                    )
                }
                Shape::Cylinder {
                    radius,
                    half_length,
                } => rec.log_static(
                    path,
                    &Cylinders3D::from_lengths_and_radii([2.0 * half_length], [radius])
                        .with_centers([at])
                        .with_quaternions([rot])
                        .with_colors([grey]),
                ),
            };
            logged.map_err(rerun_error)?;
        }
    }
    let described = scenario::describe(&faults);
    if !described.is_empty() {
        rec.log_static("faults", &TextDocument::new(format!("faults: {described}")))
            .map_err(rerun_error)?;
    }
    log_ground(rec, config.terrain.grid_of_episode(episode))
}

/// At most this many grid vertices per side of the terrain are drawn (a coarser grid beyond).
const MAX_DRAWN_VERTICES: usize = 400;

/// The ground: a flat plate, or the heightfield's mesh, coloured by height.
fn log_ground(rec: &RecordingStream, grid: Option<scenario::HeightGrid>) -> Result<(), ViewError> {
    let Some(grid) = grid else {
        return rec
            .log_static(
                "world/ground",
                &Boxes3D::from_centers_and_half_sizes([[0.0, 0.0, -0.001]], [[1.0, 1.0, 0.001]])
                    .with_colors([Color::from_rgb(90, 100, 90)]),
            )
            .map_err(rerun_error);
    };
    let stride = grid.n.div_ceil(MAX_DRAWN_VERTICES).max(1);
    let picked: Vec<usize> = (0..grid.n).step_by(stride).collect();
    let m = picked.len();
    let (lo, hi) = grid
        .heights
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    let span = (hi - lo).max(1e-6);
    let mut positions = Vec::with_capacity(m * m);
    let mut colours = Vec::with_capacity(m * m);
    for &iy in &picked {
        for &ix in &picked {
            let v = grid.vertex(ix, iy);
            let shade = (60.0 + 120.0 * (v[2] - lo) / span) as u8;
            positions.push(v);
            colours.push(Color::from_rgb(shade / 2 + 30, shade, shade / 2 + 20));
        }
    }
    let mut triangles = Vec::with_capacity(2 * (m - 1) * (m - 1));
    for y in 0..m - 1 {
        for x in 0..m - 1 {
            let i = (y * m + x) as u32;
            let (right, up) = (i + 1, i + m as u32);
            triangles.push([i, right, up]);
            triangles.push([right, up + 1, up]);
        }
    }
    rec.log_static(
        "world/ground",
        &Mesh3D::new(positions)
            .with_triangle_indices(triangles)
            .with_vertex_colors(colours),
    )
    .map_err(rerun_error)
}

/// The scene of one body state: link poses, feet, forces, the torso's path so far.
fn log_scene(
    rec: &RecordingStream,
    model: &RobotModel,
    s: &BodyState,
    path: &mut Vec<[f32; 3]>,
) -> Result<(), ViewError> {
    let poses = model.world_poses(s.torso_position, s.torso_quaternion, &s.joint_angle);
    for (link, pose) in model.links.iter().zip(&poses) {
        rec.log(
            format!("robot/{}", link.name),
            &Transform3D::from_translation_rotation(
                pose.translation.to_array(),
                quaternion(pose.rotation),
            ),
        )
        .map_err(rerun_error)?;
    }
    let feet = model
        .feet()
        .map(|(link, tip)| (poses[link] * tip).to_array());
    let colors = s.foot_contact.map(|c| {
        if c != 0 {
            Color::from_rgb(40, 200, 80)
        } else {
            Color::from_rgb(220, 60, 50)
        }
    });
    rec.log(
        "world/feet",
        &Points3D::new(feet).with_colors(colors).with_radii([0.006]),
    )
    .map_err(rerun_error)?;
    let forces = s.foot_force.map(|f| [0.0, 0.0, f * FORCE_SCALE]);
    rec.log(
        "world/foot_forces",
        &Arrows3D::from_vectors(forces).with_origins(feet),
    )
    .map_err(rerun_error)?;
    path.push(s.torso_position);
    rec.log("world/torso_path", &LineStrips3D::new([path.clone()]))
        .map_err(rerun_error)
}

fn scalar(rec: &RecordingStream, path: String, value: f32) -> Result<(), ViewError> {
    rec.log(path, &Scalars::single(f64::from(value)))
        .map_err(rerun_error)
}

/// The time series of one step.
fn log_series(
    rec: &RecordingStream,
    s: &BodyState,
    info: Option<&StepInfo>,
    names: &[String],
) -> Result<(), ViewError> {
    scalar(rec, "plots/torso_height".into(), s.torso_position[2])?;
    scalar(
        rec,
        "plots/forward_speed".into(),
        s.torso_linear_velocity[0],
    )?;
    for leg in Leg::ALL {
        let i = leg.index();
        if let Some(info) = info {
            scalar(rec, format!("plots/reward/{leg}"), info.reward[i])?;
        }
        if s.command_age_steps[i] != u32::MAX {
            let path = format!("plots/command_latency_us/{leg}");
            scalar(rec, path, s.command_latency_us[i])?;
        }
    }
    for (j, name) in names.iter().enumerate() {
        scalar(rec, format!("plots/joint_angle/{name}"), s.joint_angle[j])?;
        scalar(rec, format!("plots/joint_torque/{name}"), s.joint_torque[j])?;
    }
    Ok(())
}

/// Writes episode `wanted` (default: the last recorded) of the run in `run` to `out` (default:
/// `RUN/episode-N.rrd`).
pub fn write_rrd(
    run: &Path,
    wanted: Option<u64>,
    out: Option<&Path>,
) -> Result<Written, ViewError> {
    let episode = bus_log::read_episode(&run.join(run_dir::BUS_LOG), wanted)?;
    let config = RunConfig::load(&run.join(run_dir::CONFIG))?;
    let model = RobotModel::load(config.sim.model.as_deref())?;
    let path = out.map_or_else(
        || run.join(format!("episode-{}.rrd", episode.number)),
        Path::to_path_buf,
    );
    let rec = re_sdk::RecordingStreamBuilder::new("hexapod")
        .save(&path)
        .map_err(rerun_error)?;
    log_shapes(&rec, &model, &config, episode.number)?;
    let names: Vec<String> = joint_names().collect();
    let mut torso_path = Vec::with_capacity(episode.states.len());
    for s in &episode.states {
        rec.set_time_sequence("step", s.seq as i64);
        rec.set_duration_secs("sim_time", s.sim_time.secs());
        log_scene(&rec, &model, s, &mut torso_path)?;
        log_series(&rec, s, episode.infos.get(&s.stamp.step), &names)?;
    }
    rec.flush_blocking().map_err(rerun_error)?;
    Ok(Written {
        path,
        episode: episode.number,
        frames: episode.states.len(),
    })
}

/// Rows per entity path on the `step` timeline of the recording at `path` (0 for static
/// entities), read with rerun's own decoder: what `to-rrd` checks after writing.
pub fn rows_per_entity(
    path: &Path,
) -> Result<std::collections::BTreeMap<String, usize>, ViewError> {
    use re_log_encoding::DecoderApp;
    use re_sdk::log::{Chunk, LogMsg};
    let file = std::fs::File::open(path).map_err(rerun_error)?;
    let mut rows = std::collections::BTreeMap::new();
    for msg in DecoderApp::decode_lazy(std::io::BufReader::new(file)) {
        if let LogMsg::ArrowMsg(_, arrow) = msg.map_err(rerun_error)? {
            let chunk = Chunk::from_arrow_msg(&arrow).map_err(rerun_error)?;
            let on_step = chunk.timelines().keys().any(|t| t.as_str() == "step");
            let n = if on_step { chunk.num_rows() } else { 0 };
            *rows.entry(chunk.entity_path().to_string()).or_default() += n;
        }
    }
    Ok(rows)
}
