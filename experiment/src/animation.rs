//! An episode of a recorded run as an animated GIF, drawn by the project itself: every link's
//! collision shapes posed by forward kinematics from the logged body states, projected by a
//! camera that follows the torso, painted far to near, with shadows, a ground grid that shows
//! the robot's motion, and the feet coloured by contact. On a `[terrain]` heightfield the grid
//! follows the ground's heights; a faulty leg (`[faults.<leg>]`) is drawn in its fault's
//! colour (a removed one not at all) and named in the caption.

use crate::plots::{FONT, register_font};
use plotters::coord::Shift;
use plotters::prelude::*;
use robot::RobotModel;
use robot::{Pose, Shape, Vector};
use shared::bus_log::{self, LogError};
use shared::messages::BodyState;
use shared::scenario::{FaultMode, HeightGrid};
use shared::{RunConfig, run_dir};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum AnimationError {
    #[error(transparent)]
    Log(#[from] LogError),
    #[error(transparent)]
    Config(#[from] shared::ConfigError),
    #[error(transparent)]
    Model(#[from] robot::ModelError),
    #[error("drawing {path}: {message}")]
    Draw { path: PathBuf, message: String },
}

/// How the animation looks.
#[derive(Clone, Debug)]
pub struct Options {
    pub width: u32,
    pub height: u32,
    /// Draw every n-th control step (each frame lasts n control periods: real time).
    pub every: usize,
    /// Camera azimuth and elevation, degrees.
    pub azimuth: f32,
    pub elevation: f32,
    /// Pixels per metre in a 480-pixel-wide image (it scales with the width).
    pub scale: f32,
    /// Draw only the first this many control steps of the episode (None: all of it)...
    pub steps: Option<usize>,
    /// ...from this control step on (0: the first), e.g. a turn of a steered walk.
    pub from: usize,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            width: 480,
            height: 300,
            every: 2,
            azimuth: -125.0,
            elevation: 22.0,
            scale: 620.0,
            steps: None,
            from: 0,
        }
    }
}

/// What was drawn.
#[derive(Clone, Debug, PartialEq)]
pub struct Animated {
    pub path: PathBuf,
    pub episode: u64,
    pub frames: usize,
}

/// An orthographic camera looking at `target` from the direction (azimuth, elevation).
struct Camera {
    target: Vector,
    right: Vector,
    up: Vector,
    forward: Vector,
    scale: f32,
    centre: (f32, f32),
    /// Height of the ground the shadows fall on, m.
    ground_z: f32,
}

impl Camera {
    fn new(o: &Options, target: Vector) -> Camera {
        let (a, e) = (o.azimuth.to_radians(), o.elevation.to_radians());
        let towards_camera = Vector::new(e.cos() * a.cos(), e.cos() * a.sin(), e.sin());
        let forward = -towards_camera;
        let right = forward.cross(Vector::Z).normalize();
        Camera {
            target,
            right,
            up: right.cross(forward),
            forward,
            scale: o.scale * o.width as f32 / 480.0,
            centre: (o.width as f32 / 2.0, o.height as f32 * 0.62),
            ground_z: 0.0,
        }
    }

    /// Image position of a world point, in pixels.
    fn point(&self, p: Vector) -> (f32, f32) {
        let r = p - self.target;
        (
            self.centre.0 + self.scale * r.dot(self.right),
            self.centre.1 - self.scale * r.dot(self.up),
        )
    }

    /// Pixel position and depth (larger: farther) of a world point.
    fn project(&self, p: Vector) -> ((i32, i32), f32) {
        let (x, y) = self.point(p);
        let depth = (p - self.target).dot(self.forward);
        ((x.round() as i32, y.round() as i32), depth)
    }
}

/// Something to paint, at a depth.
enum Item {
    Polygon(Vec<(i32, i32)>, RGBColor),
    Segment((i32, i32), (i32, i32), u32, RGBColor),
    Disc((i32, i32), i32, RGBColor),
}

fn shade(base: (u8, u8, u8), light: f32) -> RGBColor {
    let k = 0.55 + 0.45 * light.clamp(0.0, 1.0);
    let c = |v: u8| (f32::from(v) * k) as u8;
    RGBColor(c(base.0), c(base.1), c(base.2))
}

const LIGHT: Vector = Vector::new(-0.3, -0.4, 0.87);
const LINK: (u8, u8, u8) = (70, 110, 170);
const TORSO: (u8, u8, u8) = (60, 70, 90);
const SHADOW: RGBColor = RGBColor(196, 198, 190);

/// The items of a box of half extents `h` at `pose`: its faces towards the camera, and its
/// shadow.
fn box_items(
    cam: &Camera,
    pose: Pose,
    h: Vector,
    base: (u8, u8, u8),
    items: &mut Vec<(f32, Item)>,
    shadows: &mut Vec<Item>,
) {
    let ground = |p: Vector| cam.project(Vector::new(p.x, p.y, cam.ground_z)).0;
    let corner = |i: usize| {
        let s = |bit: usize| if i & bit != 0 { 1.0 } else { -1.0 };
        pose * Vector::new(s(1) * h.x, s(2) * h.y, s(4) * h.z)
    };
    // Each face: its corners in order, and its outward normal in the box frame.
    let faces: [([usize; 4], Vector); 6] = [
        ([0, 2, 6, 4], -Vector::X),
        ([1, 3, 7, 5], Vector::X),
        ([0, 1, 5, 4], -Vector::Y),
        ([2, 3, 7, 6], Vector::Y),
        ([0, 1, 3, 2], -Vector::Z),
        ([4, 5, 7, 6], Vector::Z),
    ];
    for (corners, normal) in faces {
        let n = pose.rotation * normal;
        if n.dot(cam.forward) >= 0.0 {
            continue; // facing away
        }
        let pts: Vec<Vector> = corners.iter().map(|&i| corner(i)).collect();
        let depth = pts.iter().map(|&p| cam.project(p).1).sum::<f32>() / 4.0;
        let poly = pts.iter().map(|&p| cam.project(p).0).collect();
        items.push((depth, Item::Polygon(poly, shade(base, n.dot(LIGHT)))));
    }
    let shadow = [0, 1, 3, 2].map(|i| ground(corner(i))).to_vec();
    shadows.push(Item::Polygon(shadow, SHADOW));
}

/// The items of one collision shape of a link at `pose`, and its shadow on the ground.
fn shape_items(
    cam: &Camera,
    pose: Pose,
    shape: &Shape,
    base: (u8, u8, u8),
    items: &mut Vec<(f32, Item)>,
    shadows: &mut Vec<Item>,
) {
    let ground = |p: Vector| cam.project(Vector::new(p.x, p.y, cam.ground_z)).0;
    let px = |m: f32| ((m * cam.scale).round() as u32).max(1);
    match *shape {
        Shape::Box { half_extents: h } => box_items(cam, pose, h, base, items, shadows),
        Shape::Capsule {
            radius,
            half_length,
        }
        | Shape::Cylinder {
            radius,
            half_length,
        } => {
            let a = pose * Vector::new(0.0, 0.0, -half_length);
            let b = pose * Vector::new(0.0, 0.0, half_length);
            let ((pa, da), (pb, db)) = (cam.project(a), cam.project(b));
            let axis = (b - a).normalize_or_zero();
            let light = 1.0 - axis.dot(LIGHT).abs();
            let colour = shade(base, light);
            items.push((
                0.5 * (da + db),
                Item::Segment(pa, pb, px(2.0 * radius), colour),
            ));
            shadows.push(Item::Segment(
                ground(a),
                ground(b),
                px(2.0 * radius),
                SHADOW,
            ));
        }
        Shape::Sphere { radius } => {
            let c = pose.translation;
            let (p, d) = cam.project(c);
            items.push((d, Item::Disc(p, px(radius) as i32, shade(base, 1.0))));
            shadows.push(Item::Disc(ground(c), px(radius) as i32, SHADOW));
        }
    }
}

fn paint<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    item: &Item,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    match item {
        Item::Polygon(points, c) => area.draw(&Polygon::new(points.clone(), c.filled())),
        Item::Segment(a, b, w, c) => {
            area.draw(&PathElement::new(vec![*a, *b], c.stroke_width(*w)))?;
            // Round ends, as a capsule has.
            let r = (*w / 2) as i32;
            area.draw(&Circle::new(*a, r, c.filled()))?;
            area.draw(&Circle::new(*b, r, c.filled()))
        }
        Item::Disc(p, r, c) => area.draw(&Circle::new(*p, *r, c.filled())),
    }
}

/// The part of the segment a–b inside the `w` × `h` image (Liang–Barsky): the bitmap backend
/// clamps each end on its own, which would bend a line that leaves the image.
fn clip(a: (f32, f32), b: (f32, f32), (w, h): (f32, f32)) -> Option<[(i32, i32); 2]> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f32, 1.0f32);
    for (p, q) in [(-dx, a.0), (dx, w - a.0), (-dy, a.1), (dy, h - a.1)] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
            continue;
        }
        let t = q / p;
        if p < 0.0 {
            t0 = t0.max(t);
        } else {
            t1 = t1.min(t);
        }
        if t0 > t1 {
            return None;
        }
    }
    let at = |t: f32| ((a.0 + t * dx).round() as i32, (a.1 + t * dy).round() as i32);
    Some([at(t0), at(t1)])
}

/// Grid lines every 5 cm around the camera's target, on the ground (following a heightfield's
/// heights, drawn bilinear).
fn grid<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    cam: &Camera,
    terrain: Option<&HeightGrid>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let step = 0.05;
    let reach = 0.6;
    let (cx, cy) = (
        (cam.target.x / step).round() * step,
        (cam.target.y / step).round() * step,
    );
    let n = (reach / step) as i32;
    let line = RGBColor(215, 218, 208).stroke_width(1);
    let (w, h) = area.dim_in_pixel();
    let z = |x: f32, y: f32| terrain.map_or(0.0, |g| g.height_at(x, y));
    let p = |x: f32, y: f32| cam.point(Vector::new(x, y, z(x, y)));
    for i in -n..=n {
        let o = i as f32 * step;
        // Each line in 5 cm pieces, so that it bends with the ground.
        for k in -n..n {
            let (t0, t1) = (k as f32 * step, (k + 1) as f32 * step);
            let pieces = [
                (p(cx + o, cy + t0), p(cx + o, cy + t1)),
                (p(cx + t0, cy + o), p(cx + t1, cy + o)),
            ];
            for (a, b) in pieces {
                if let Some(ends) = clip(a, b, (w as f32, h as f32)) {
                    area.draw(&PathElement::new(ends.to_vec(), line))?;
                }
            }
        }
    }
    Ok(())
}

/// What a frame draws besides the robot's state: the ground and each link's fault.
struct Scene {
    terrain: Option<HeightGrid>,
    link_faults: Vec<Option<FaultMode>>,
}

impl Scene {
    fn of(
        config: &RunConfig,
        model: &RobotModel,
        episode: u64,
    ) -> Result<Scene, shared::ConfigError> {
        let faults = config.faults()?;
        let mut link_faults = vec![None; model.links.len()];
        for (j, joint) in model.joints.iter().enumerate() {
            link_faults[joint.child] = faults[j / shared::JOINTS_PER_LEG].map(|f| f.mode);
        }
        Ok(Scene {
            terrain: config.terrain.grid_of_episode(episode),
            link_faults,
        })
    }
}

/// One frame: the ground, the shadows, the robot far to near, the feet, a caption.
fn frame<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    model: &RobotModel,
    scene: &Scene,
    s: &BodyState,
    o: &Options,
    caption: &str,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    area.fill(&RGBColor(244, 245, 240))?;
    let [tx, ty, _] = s.torso_position;
    let ground_z = scene.terrain.as_ref().map_or(0.0, |g| g.height_at(tx, ty));
    let target = Vector::new(tx, ty, ground_z + 0.05);
    let mut cam = Camera::new(o, target);
    cam.ground_z = ground_z;
    grid(area, &cam, scene.terrain.as_ref())?;
    let poses = model.world_poses(s.torso_position, s.torso_quaternion, &s.joint_angle);
    let mut items = Vec::new();
    let mut shadows = Vec::new();
    for (i, (link, pose)) in model.links.iter().zip(&poses).enumerate() {
        let base = match scene.link_faults[i] {
            Some(FaultMode::Removed) => continue,
            Some(mode) => mode.colour(),
            None if i == 0 => TORSO,
            None => LINK,
        };
        for c in &link.collisions {
            let at = *pose * c.origin;
            shape_items(&cam, at, &c.shape, base, &mut items, &mut shadows);
        }
    }
    for (leg, (link, tip)) in model.feet().iter().enumerate() {
        if scene.link_faults[*link] == Some(FaultMode::Removed) {
            continue;
        }
        let (p, d) = cam.project(poses[*link] * *tip);
        let colour = if s.foot_contact[leg] != 0 {
            RGBColor(40, 170, 70)
        } else {
            RGBColor(210, 60, 50)
        };
        items.push((d - 0.01, Item::Disc(p, 4, colour)));
    }
    for shadow in &shadows {
        paint(area, shadow)?;
    }
    items.sort_by(|a, b| b.0.total_cmp(&a.0));
    for (_, item) in &items {
        paint(area, item)?;
    }
    let text = format!(
        "{caption}  t {:.2} s  height {:.3} m  vx {:+.2} m/s",
        s.sim_time.secs(),
        s.torso_position[2],
        s.torso_linear_velocity[0]
    );
    area.draw(&Text::new(
        text,
        (8, 8),
        (FONT, 13).into_font().color(&BLACK),
    ))
}

/// Draws episode `wanted` (default: the last recorded) of the run in `run` as a GIF at `out`
/// (default: `RUN/episode-N.gif`).
pub fn animate(
    run: &Path,
    wanted: Option<u64>,
    out: Option<&Path>,
    o: &Options,
) -> Result<Animated, AnimationError> {
    register_font();
    let config = RunConfig::load(&run.join(run_dir::CONFIG))?;
    let model = RobotModel::load(config.sim.model.as_deref())?;
    let episode = bus_log::read_episode(&run.join(run_dir::BUS_LOG), wanted)?;
    let out = &out.map_or_else(
        || run.join(format!("episode-{}.gif", episode.number)),
        Path::to_path_buf,
    );
    let draw_error = |e: &dyn std::fmt::Display| AnimationError::Draw {
        path: out.to_path_buf(),
        message: e.to_string(),
    };
    if o.from >= episode.states.len() {
        return Err(AnimationError::Draw {
            path: out.to_path_buf(),
            message: format!(
                "--from {}: the episode has {} states",
                o.from,
                episode.states.len()
            ),
        });
    }
    let every = o.every.max(1);
    let delay_ms = (config.control_dt() * 1e3 * every as f64).round() as u32;
    let root = BitMapBackend::gif(out, (o.width, o.height), delay_ms)
        .map_err(|e| draw_error(&e))?
        .into_drawing_area();
    let scene = Scene::of(&config, &model, episode.number)?;
    let faults = shared::scenario::describe(&config.faults()?);
    let caption = if faults.is_empty() {
        format!("{} · episode {}", config.name, episode.number)
    } else {
        format!("{} · episode {} · {faults}", config.name, episode.number)
    };
    let mut frames = 0;
    let shown = o.steps.unwrap_or(usize::MAX).saturating_add(1);
    for s in episode
        .states
        .iter()
        .skip(o.from)
        .take(shown)
        .step_by(every)
    {
        frame(&root, &model, &scene, s, o, &caption).map_err(|e| draw_error(&e))?;
        root.present().map_err(|e| draw_error(&e))?;
        frames += 1;
    }
    Ok(Animated {
        path: out.to_path_buf(),
        episode: episode.number,
        frames,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_are_clipped_to_the_image_not_bent() {
        let size = (100.0, 50.0);
        assert_eq!(
            clip((10.0, 10.0), (20.0, 30.0), size),
            Some([(10, 10), (20, 30)])
        );
        // From far left to far right through the middle: cut at both edges, still horizontal.
        assert_eq!(
            clip((-500.0, 25.0), (600.0, 25.0), size),
            Some([(0, 25), (100, 25)])
        );
        // A diagonal leaving the top: it ends where it crosses y = 0, on its own line.
        assert_eq!(
            clip((0.0, 40.0), (80.0, -40.0), size),
            Some([(0, 40), (40, 0)])
        );
        assert_eq!(clip((-10.0, -10.0), (-1.0, 60.0), size), None);
    }

    /// The RGB pixels of one frame of the standing robot under `config`.
    fn drawn(config: &RunConfig) -> Vec<u8> {
        register_font();
        let model = RobotModel::phantomx().unwrap();
        let scene = Scene::of(config, &model, 0).unwrap();
        let s = BodyState {
            torso_position: [0.0, 0.0, 0.11],
            torso_quaternion: [0.0, 0.0, 0.0, 1.0],
            ..BodyState::default()
        };
        let o = Options::default();
        let mut buf = vec![0u8; (o.width * o.height * 3) as usize];
        {
            let area =
                BitMapBackend::with_buffer(&mut buf, (o.width, o.height)).into_drawing_area();
            frame(&area, &model, &scene, &s, &o, "test").unwrap();
            area.present().unwrap();
        }
        buf
    }

    /// Pixels in a limp leg's orange (shaded).
    fn orange(buf: &[u8]) -> usize {
        (buf.chunks(3))
            .filter(|p| {
                let (r, g, b) = (f32::from(p[0]), f32::from(p[1]), f32::from(p[2]));
                r > 1.4 * g && g > 2.0 * b
            })
            .count()
    }

    #[test]
    fn a_limp_leg_is_drawn_in_its_colour_and_rough_ground_bends_the_grid() {
        use shared::scenario::{FaultConfig, FaultMode, TerrainKind};
        let sound = RunConfig::default();
        let mut limp = sound.clone();
        let fault = FaultConfig {
            mode: FaultMode::Limp,
            torque_scale: None,
            at_step: 0,
        };
        limp.faults.insert("L1".into(), fault);
        assert_eq!(orange(&drawn(&sound)), 0);
        assert!(orange(&drawn(&limp)) > 20, "the limp leg is orange");
        let mut rough = sound.clone();
        rough.terrain.kind = TerrainKind::Heightfield;
        rough.terrain.amplitude_m = 0.03;
        assert_ne!(drawn(&rough), drawn(&sound), "the grid follows the heights");
    }

    #[test]
    fn the_camera_puts_the_target_at_the_centre_and_height_up() {
        let o = Options::default();
        let cam = Camera::new(&o, Vector::new(1.0, 2.0, 0.05));
        let ((x, y), depth) = cam.project(Vector::new(1.0, 2.0, 0.05));
        assert_eq!((x, y), (240, 186));
        assert!(depth.abs() < 1e-6);
        let ((_, y_up), _) = cam.project(Vector::new(1.0, 2.0, 0.15));
        assert!(y_up < y, "higher points are higher in the image");
    }
}
