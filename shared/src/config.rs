//! Configuration of a run. Every field has a documented default; `validate` names the field
//! that is wrong, so a bad config fails before any process starts.

use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// A configuration value that cannot be used, with the dotted path of the field.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config field `{field}`: {reason}")]
    Invalid { field: String, reason: String },
    #[error("cannot read config {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config {path}: {message}")]
    Parse { path: PathBuf, message: String },
}

impl ConfigError {
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ConfigError::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// A name (on the command line, in a config) that names nothing known.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} `{given}` (one of {choices})")]
pub struct UnknownName {
    pub what: &'static str,
    pub given: String,
    pub choices: String,
}

/// `Ok` if `ok`, else the [`ConfigError::Invalid`] of `field` for `reason`.
pub fn ensure(ok: bool, field: &str, reason: impl Into<String>) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::invalid(field, reason))
    }
}

/// How joint commands are turned into torques.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Actuation {
    /// The command is a joint torque in N·m (the paper's setting).
    #[default]
    Torque,
    /// The command is a target angle in rad, tracked by the servo's PD loop at the physics rate.
    Position,
}

/// The pose an episode starts from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum InitialPose {
    /// Torso on the ground, legs spread with the feet on the ground: the paper's stand-up start.
    #[default]
    Lying,
    /// Torso at standing height on the six feet.
    Standing,
}

impl InitialPose {
    pub const ALL: [InitialPose; 2] = [InitialPose::Lying, InitialPose::Standing];

    pub const fn name(self) -> &'static str {
        match self {
            InitialPose::Lying => "lying",
            InitialPose::Standing => "standing",
        }
    }
}

impl std::fmt::Display for InitialPose {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for InitialPose {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        InitialPose::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("unknown pose {s:?}: expected lying or standing"))
    }
}

/// Which links of the robot collide with the ground.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Contact {
    /// The torso and the feet (each leg's last link): all that touches the ground when lying,
    /// standing or walking, at 2–5 µs less per physics step.
    #[default]
    TorsoAndFeet,
    /// Every link that has a collision shape in the URDF.
    AllLinks,
}

/// The AX-12A servo model shared by all 18 joints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServoConfig {
    /// Stall torque in N·m: the most the servo gives at rest (AX-12A at 12 V: 1.5).
    pub stall_torque: f32,
    /// No-load speed in rad/s: the speed at which the motor gives no torque (59 rpm = 6.2).
    pub no_load_speed: f32,
    /// Reflected inertia of the motor's rotor through the gearbox (rotor inertia × gear ratio²),
    /// kg·m², added to each joint's child link about the joint axis. It sets the servo's
    /// mechanical time constant `(armature + link inertia) · no_load_speed / stall_torque`,
    /// which must exceed the physics step for the torque-speed limit to be resolved (the
    /// tibia alone gives 0.7 ms). The default, 2e-4, makes it 1.5 ms for the tibia. On the link
    /// it also adds to the parent's rotation about the axis, which a rotor on the joint
    /// coordinate would not (see docs/simulator.md, *Physics fidelity*).
    pub armature: f32,
    /// Viscous damping of the gearbox in N·m·s/rad, applied whenever the joint is powered.
    pub damping: f32,
    /// Proportional gain of the position-mode servo loop, N·m/rad.
    pub kp: f32,
    /// Derivative gain of the position-mode servo loop, N·m·s/rad.
    pub kd: f32,
}

impl Default for ServoConfig {
    fn default() -> Self {
        ServoConfig {
            stall_torque: 1.5,
            no_load_speed: 6.2,
            armature: 2e-4,
            damping: 0.02,
            kp: 6.0,
            kd: 0.15,
        }
    }
}

/// The physics server's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// URDF of the robot; empty means the PhantomX model built into `sim-server`.
    pub model: Option<PathBuf>,
    /// Physics time step in seconds.
    pub dt: f64,
    /// Control rate in Hz: commands are held for `1 / (control_hz · dt)` physics steps.
    pub control_hz: f64,
    /// Solver substeps per physics step (rapier's `num_solver_iterations`).
    pub solver_iterations: usize,
    /// Gauss-Seidel passes over the constraints in each substep (rapier's
    /// `num_internal_pgs_iterations`). The light leg links under the heavy torso need more than
    /// one for joint limits to hold under load; see the physics performance table in docs/simulator.md.
    pub pgs_iterations: usize,
    /// Unbiased relaxation passes after each substep (rapier's
    /// `num_internal_stabilization_iterations`); 0 skips them.
    pub stabilization_iterations: usize,
    /// Which links collide with the ground: `torso-and-feet` or `all-links`.
    pub contact: Contact,
    /// Natural frequency of the ground contact's softness, Hz (rapier scales it by the mass the
    /// contact moves): higher is firmer. At 200 Hz a standing foot rests about 0.1 mm deep.
    pub contact_frequency: f32,
    /// Damping ratio of the ground contact's softness.
    pub contact_damping_ratio: f32,
    /// Interpretation of joint commands: `torque` or `position`.
    pub actuation: Actuation,
    /// Friction coefficient of feet and body on the ground.
    pub friction: f32,
    /// Gravity in m/s² (downward).
    pub gravity: f32,
    /// Pin the torso in space, high enough that no leg reaches the ground (a test stand for
    /// single-leg experiments and tests).
    pub fixed_torso: bool,
    /// The servo model.
    pub servo: ServoConfig,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            model: None,
            dt: 1e-3,
            control_hz: 50.0,
            solver_iterations: 2,
            pgs_iterations: 3,
            stabilization_iterations: 0,
            contact: Contact::TorsoAndFeet,
            contact_frequency: 200.0,
            contact_damping_ratio: 10.0,
            actuation: Actuation::Torque,
            friction: 1.0,
            gravity: 9.81,
            fixed_torso: false,
            servo: ServoConfig::default(),
        }
    }
}

impl SimConfig {
    /// Physics steps per control period.
    pub fn substeps(&self) -> usize {
        (1.0 / (self.control_hz * self.dt)).round().max(1.0) as usize
    }

    /// Checks every field; the error names the first bad one (`prefix` is prepended, e.g. `"sim."`).
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        let f = |name: &str| format!("{prefix}{name}");
        ensure(
            self.dt.is_finite() && self.dt > 0.0 && self.dt <= 0.01,
            &f("dt"),
            format!("must be in (0, 0.01] s, got {}", self.dt),
        )?;
        ensure(
            self.control_hz.is_finite() && self.control_hz > 0.0,
            &f("control_hz"),
            format!("must be positive, got {}", self.control_hz),
        )?;
        let ratio = 1.0 / (self.control_hz * self.dt);
        ensure(
            ratio >= 1.0 - 1e-9 && (ratio - ratio.round()).abs() <= 1e-6,
            &f("control_hz"),
            format!(
                "the control period 1/{} s must be a whole number of physics steps of {} s",
                self.control_hz, self.dt
            ),
        )?;
        for (name, n) in [
            ("solver_iterations", self.solver_iterations),
            ("pgs_iterations", self.pgs_iterations),
        ] {
            ensure((1..=64).contains(&n), &f(name), "must be in 1..=64")?;
        }
        for (name, v, lo, hi) in self.physical_ranges() {
            ensure(
                v.is_finite() && (lo..=hi).contains(&v),
                &f(name),
                format!("must be in [{lo}, {hi}], got {v}"),
            )?;
        }
        Ok(())
    }

    /// Physically meaningful ranges (name, value, low, high): beyond them a run would not
    /// fail, it would simulate nonsense (a gravity of 1e6 m/s² sends the torso 400 m into the
    /// ground).
    fn physical_ranges(&self) -> [(&'static str, f32, f32, f32); 10] {
        let s = &self.servo;
        [
            ("friction", self.friction, 0.0, 10.0),
            ("contact_frequency", self.contact_frequency, 1.0, 2000.0),
            (
                "contact_damping_ratio",
                self.contact_damping_ratio,
                0.01,
                100.0,
            ),
            ("gravity", self.gravity, 0.0, 100.0),
            ("servo.stall_torque", s.stall_torque, 1e-3, 100.0),
            ("servo.no_load_speed", s.no_load_speed, 1e-3, 100.0),
            ("servo.armature", s.armature, 0.0, 1.0),
            ("servo.damping", s.damping, 0.0, 100.0),
            ("servo.kp", s.kp, 0.0, 1000.0),
            ("servo.kd", s.kd, 0.0, 100.0),
        ]
    }
}

/// Parses a TOML document into `T`, turning serde's message (which names the unknown or
/// mistyped key) into a [`ConfigError`] that names the file.
pub fn parse_toml<T: for<'de> Deserialize<'de>>(
    text: &str,
    path: &std::path::Path,
) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::Parse {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Reads and parses a TOML file into `T`.
pub fn load_toml<T: for<'de> Deserialize<'de>>(path: &std::path::Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    parse_toml(&text, path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn defaults_are_valid() {
        let c = SimConfig::default();
        c.validate("sim.").unwrap();
        assert_eq!(c.substeps(), 20);
    }

    #[test]
    fn bad_values_name_their_field() {
        let c = SimConfig {
            control_hz: 300.0,
            ..SimConfig::default()
        };
        let e = c.validate("sim.").unwrap_err().to_string();
        assert!(e.contains("sim.control_hz"), "{e}");
        let mut c = SimConfig::default();
        c.servo.kp = -1.0;
        let e = c.validate("").unwrap_err().to_string();
        assert!(e.contains("servo.kp"), "{e}");
    }

    #[test]
    fn unknown_keys_are_refused() {
        let e = parse_toml::<SimConfig>("dt = 0.001\nsolver_iters = 3\n", Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("solver_iters"), "{e}");
        let c: SimConfig = parse_toml(
            "actuation = \"position\"\n[servo]\nkp = 3.0\n",
            Path::new("x.toml"),
        )
        .unwrap();
        assert_eq!(c.actuation, Actuation::Position);
        assert_eq!(c.servo.kp, 3.0);
        assert_eq!(c.servo.kd, ServoConfig::default().kd);
    }
}
