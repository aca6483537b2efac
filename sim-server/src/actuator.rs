//! The AX-12A servo as an actuator model: a DC motor behind a 254:1 gearbox.
//!
//! The motor gives at most the stall torque at rest, falling linearly to zero at the no-load
//! speed when it drives the joint in the direction it turns (the back-EMF line). When the
//! command opposes the motion (braking) the full stall torque is available. On top, the
//! gearbox dissipates a viscous torque `-damping · ω` whenever the servo is powered.
//!
//! [`Servo::drive`] splits that torque for the solver: what depends on the joint's speed (the
//! torque-speed line when the motor is at its limit, the gearbox damping) is a damping towards a
//! target velocity that the physics solver evaluates at the end of the step (implicitly), and
//! only the rest is a torque computed from the last step's speed. An explicit clamp on a lagging
//! speed overshoots the limit and chatters at it with a two-step period.

use shared::ServoConfig;

/// The servo parameters of one joint, from [`ServoConfig`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Servo {
    pub stall_torque: f32,
    pub no_load_speed: f32,
    pub damping: f32,
    pub kp: f32,
    pub kd: f32,
}

impl From<&ServoConfig> for Servo {
    fn from(c: &ServoConfig) -> Self {
        Servo {
            stall_torque: c.stall_torque,
            no_load_speed: c.no_load_speed,
            damping: c.damping,
            kp: c.kp,
            kd: c.kd,
        }
    }
}

impl Servo {
    /// The largest motor torque magnitude available for a torque of sign `tau` at joint speed `omega`.
    pub fn available(&self, tau: f32, omega: f32) -> f32 {
        if tau * omega > 0.0 {
            self.stall_torque * (1.0 - omega.abs() / self.no_load_speed).max(0.0)
        } else {
            self.stall_torque
        }
    }

    /// The motor torque for a commanded torque, clamped by the torque-speed limit.
    pub fn motor_torque(&self, tau: f32, omega: f32) -> f32 {
        let max = self.available(tau, omega);
        tau.clamp(-max, max)
    }

    /// The torque on the joint for a commanded motor torque: limited motor torque plus gearbox damping.
    pub fn joint_torque(&self, tau: f32, omega: f32) -> f32 {
        self.motor_torque(tau, omega) - self.damping * omega
    }

    /// The position loop's torque command towards `target` (before the torque-speed limit).
    pub fn position_command(&self, target: f32, angle: f32, omega: f32) -> f32 {
        self.kp * (target - angle) - self.kd * omega
    }
}

/// A joint torque as the solver takes it: `explicit + damping · (target_velocity − ω)`, with ω the
/// joint speed at the end of the step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Drive {
    pub explicit: f32,
    /// N·m·s/rad, ≥ 0.
    pub damping: f32,
    pub target_velocity: f32,
}

impl Drive {
    /// The torque on the joint at speed `omega`.
    pub fn torque(&self, omega: f32) -> f32 {
        self.explicit + self.damping * (self.target_velocity - omega)
    }
}

impl Servo {
    /// The joint torque for a commanded motor torque `tau` at the last step's speed `omega`,
    /// with its speed-dependent parts left to the solver. When the command drives the joint
    /// beyond the motor's torque-speed line, the motor gives the line itself,
    /// `stall · (1 − ω/ω₀)` = `(stall/ω₀) · (±ω₀ − ω)`: a damping towards ±ω₀ (beyond ω₀ it brakes,
    /// as a DC motor on its supply does). Braking and within the line, the command is explicit.
    pub fn drive(&self, tau: f32, omega: f32) -> Drive {
        let available = self.available(tau, omega);
        if tau * omega > 0.0 && tau.abs() > available {
            let line = self.stall_torque / self.no_load_speed;
            let damping = line + self.damping;
            Drive {
                explicit: 0.0,
                damping,
                target_velocity: line * tau.signum() * self.no_load_speed / damping,
            }
        } else {
            Drive {
                explicit: tau.clamp(-available, available),
                damping: self.damping,
                target_velocity: 0.0,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn servo() -> Servo {
        Servo::from(&ServoConfig::default())
    }

    #[test]
    fn stall_torque_at_rest_and_none_at_no_load_speed() {
        let s = servo();
        assert_eq!(s.motor_torque(5.0, 0.0), 1.5);
        assert_eq!(s.motor_torque(-5.0, 0.0), -1.5);
        assert!(s.motor_torque(1.5, 6.2).abs() < 1e-6);
        assert!(s.motor_torque(-1.5, -7.0).abs() < 1e-6);
        // Half speed, half torque.
        assert!((s.motor_torque(1.5, 3.1) - 0.75).abs() < 1e-6);
    }

    #[test]
    fn braking_gets_full_torque_and_damping_opposes_motion() {
        let s = servo();
        assert_eq!(s.motor_torque(-1.5, 6.0), -1.5);
        assert!((s.joint_torque(0.0, 2.0) + 0.04).abs() < 1e-6);
        assert!(s.joint_torque(0.0, -2.0) > 0.0);
    }

    #[test]
    fn the_drive_gives_the_explicit_torque_at_the_speed_it_was_computed_for() {
        let s = servo();
        for (tau, omega) in [
            (1.0, 0.0),
            (5.0, 3.0),
            (-5.0, -5.5),
            (-1.5, 6.0),
            (0.3, 2.0),
        ] {
            let d = s.drive(tau, omega);
            assert!(
                (d.torque(omega) - s.joint_torque(tau, omega)).abs() < 1e-5,
                "tau {tau} omega {omega}: {} vs {}",
                d.torque(omega),
                s.joint_torque(tau, omega)
            );
            assert!(d.damping >= s.damping);
        }
        // At the limit the torque falls along the motor's line as the joint speeds up.
        let d = s.drive(5.0, 3.0);
        assert!(d.torque(4.0) < d.torque(3.0));
        assert!((d.torque(6.2) + s.damping * 6.2).abs() < 1e-5);
    }

    #[test]
    fn position_loop_pulls_towards_target() {
        let s = servo();
        assert!(s.position_command(0.5, 0.0, 0.0) > 0.0);
        assert!(s.position_command(0.0, 0.5, 0.0) < 0.0);
        assert!(s.position_command(0.0, 0.0, 1.0) < 0.0);
    }
}
