//! `coordinator ctl --instance NAME drive`: a keyboard teleop of a steered walk (a run with
//! `[commands]`). Each key changes the commanded body velocity by a step, within limits; the
//! command goes to the coordinator at every refresh with a lease, so that the walk stops if
//! this client dies or hangs (the coordinator's dead-man, beside servo-bus's on the robot).
//! The line shows the commanded velocity and the torso's measured one (`CtlReply::measured`).
//!
//! In a terminal the keys are read raw (crossterm); without one (a pipe, a test) from standard
//! input, one character per key, and every change is a line of its own.

use crate::ctl::{Client, Request};
use anyhow::{Context, Result};
use crossterm::event::{self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use shared::velocity::Velocity;
use std::io::{IsTerminal, Read, Write};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

/// `ctl drive`'s flags.
#[derive(clap::Args, Clone, Debug)]
pub struct DriveOptions {
    /// Change of the forward speed per key, m/s.
    #[arg(long, default_value_t = 0.05)]
    pub step_vx: f32,
    /// Change of the sideways speed per key, m/s.
    #[arg(long, default_value_t = 0.05)]
    pub step_vy: f32,
    /// Change of the yaw rate per key, rad/s.
    #[arg(long, default_value_t = 0.25)]
    pub step_wz: f32,
    /// Largest forward speed, m/s (backward: a quarter of it, as `[commands] vx`'s default).
    #[arg(long, default_value_t = 0.4)]
    pub max_vx: f32,
    /// Largest sideways speed either way, m/s.
    #[arg(long, default_value_t = 0.15)]
    pub max_vy: f32,
    /// Largest yaw rate either way, rad/s.
    #[arg(long, default_value_t = 1.0)]
    pub max_wz: f32,
    /// Refresh period: the command is sent again and the line redrawn, ms.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(10..=1000))]
    pub refresh_ms: u64,
    /// How long the command holds without a refresh before the coordinator stops the walk, ms
    /// (at least two refreshes).
    #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u32).range(20..=10_000))]
    pub lease_ms: u32,
}

/// What a key does.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Key {
    /// Add steps to `[vx, vy, wz]`.
    Change([i8; 3]),
    Stop,
    Quit,
    Ignored,
}

impl Key {
    pub fn of_char(c: char) -> Key {
        match c.to_ascii_lowercase() {
            'w' => Key::Change([1, 0, 0]),
            's' => Key::Change([-1, 0, 0]),
            'a' => Key::Change([0, 0, 1]),
            'd' => Key::Change([0, 0, -1]),
            'q' => Key::Change([0, 1, 0]),
            'e' => Key::Change([0, -1, 0]),
            ' ' => Key::Stop,
            'x' => Key::Quit,
            _ => Key::Ignored,
        }
    }

    fn of_event(k: KeyEvent) -> Key {
        if k.kind == KeyEventKind::Release {
            return Key::Ignored;
        }
        match k.code {
            KeyCode::Char('c') if k.modifiers.contains(KeyModifiers::CONTROL) => Key::Quit,
            KeyCode::Up => Key::Change([1, 0, 0]),
            KeyCode::Down => Key::Change([-1, 0, 0]),
            KeyCode::Left => Key::Change([0, 0, 1]),
            KeyCode::Right => Key::Change([0, 0, -1]),
            KeyCode::Esc => Key::Quit,
            KeyCode::Char(c) => Key::of_char(c),
            _ => Key::Ignored,
        }
    }
}

impl DriveOptions {
    /// The command after `key` (None: quit).
    pub fn apply(&self, command: Velocity, key: Key) -> Option<Velocity> {
        let steps = [self.step_vx, self.step_vy, self.step_wz];
        let limits = [
            (-0.25 * self.max_vx, self.max_vx),
            (-self.max_vy, self.max_vy),
            (-self.max_wz, self.max_wz),
        ];
        match key {
            Key::Quit => None,
            Key::Stop => Some([0.0; 3]),
            Key::Ignored => Some(command),
            Key::Change(by) => Some(std::array::from_fn(|i| {
                let v = command[i] + f32::from(by[i]) * steps[i];
                // Rounded to the step, so that steps up and down come back to exactly 0.
                let v = (v / steps[i]).round() * steps[i];
                v.clamp(limits[i].0, limits[i].1)
            })),
        }
    }

    fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("--step-vx", self.step_vx),
            ("--step-vy", self.step_vy),
            ("--step-wz", self.step_wz),
            ("--max-vx", self.max_vx),
            ("--max-vy", self.max_vy),
            ("--max-wz", self.max_wz),
        ] {
            anyhow::ensure!(
                v.is_finite() && v > 0.0,
                "{name} must be a number above 0; got {v}"
            );
        }
        anyhow::ensure!(
            u64::from(self.lease_ms) >= 2 * self.refresh_ms,
            "--lease-ms {} must be at least two refreshes (--refresh-ms {})",
            self.lease_ms,
            self.refresh_ms
        );
        Ok(())
    }
}

/// Where the keys come from.
enum Keys {
    /// A terminal in raw mode (restored on drop).
    Terminal,
    /// Standard input, a character per key, read on a thread of its own (`None`: its end).
    Piped(Receiver<Option<char>>),
}

impl Keys {
    fn open() -> Result<Keys> {
        if std::io::stdin().is_terminal() && std::io::stdout().is_terminal() {
            crossterm::terminal::enable_raw_mode().context("the terminal's raw mode")?;
            return Ok(Keys::Terminal);
        }
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut stdin = std::io::stdin().lock();
            let mut byte = [0u8; 1];
            while let Ok(1) = stdin.read(&mut byte) {
                if tx.send(Some(char::from(byte[0]))).is_err() {
                    return;
                }
            }
            let _ = tx.send(None);
        });
        Ok(Keys::Piped(rx))
    }

    /// The next key within `wait` (Ignored: none came).
    fn next(&self, wait: Duration) -> Result<Key> {
        match self {
            Keys::Terminal => {
                if !event::poll(wait)? {
                    return Ok(Key::Ignored);
                }
                Ok(match event::read()? {
                    Event::Key(k) => Key::of_event(k),
                    _ => Key::Ignored,
                })
            }
            Keys::Piped(rx) => match rx.recv_timeout(wait) {
                Ok(Some(c)) => Ok(Key::of_char(c)),
                Ok(None) | Err(RecvTimeoutError::Disconnected) => Ok(Key::Quit),
                Err(RecvTimeoutError::Timeout) => Ok(Key::Ignored),
            },
        }
    }

    fn terminal(&self) -> bool {
        matches!(self, Keys::Terminal)
    }
}

impl Drop for Keys {
    fn drop(&mut self) {
        if self.terminal() {
            let _ = crossterm::terminal::disable_raw_mode();
        }
    }
}

pub fn drive(instance: &str, options: &DriveOptions) -> Result<()> {
    options.validate()?;
    let client = Client::connect(instance)?;
    let keys = Keys::open()?;
    let refresh = Duration::from_millis(options.refresh_ms);
    let lease = options.lease_ms;
    let mut command: Velocity = [0.0; 3];
    let mut out = std::io::stdout();
    let newline = if keys.terminal() { "\r\n" } else { "\n" };
    write!(
        out,
        "driving `{instance}`: W/S or up/down forward, A/D or left/right turn, Q/E sideways, \
         space stops, X or Esc quits{newline}"
    )?;
    out.flush()?;
    let result = (|| -> Result<()> {
        let mut next_refresh = Instant::now();
        loop {
            let wait = next_refresh.saturating_duration_since(Instant::now());
            let key = keys.next(wait)?;
            let Some(next) = options.apply(command, key) else {
                return Ok(());
            };
            let changed = next != command;
            command = next;
            if !changed && Instant::now() < next_refresh {
                continue;
            }
            next_refresh = Instant::now() + refresh;
            let reply = client.ask(Request::Command(command, lease))?;
            anyhow::ensure!(
                reply.refused == 0,
                "instance `{instance}` refused the command"
            );
            let [cx, cy, cw] = command;
            let [mx, my, mw] = reply.measured;
            let line = format!(
                "commanded vx {cx:+.2} vy {cy:+.2} m/s wz {cw:+.2} rad/s   measured vx {mx:+.2} \
                 vy {my:+.2} m/s wz {mw:+.2} rad/s   episode {} step {}",
                reply.episode + 1,
                reply.step
            );
            if keys.terminal() {
                write!(out, "\r{line}\x1b[K")?;
            } else if changed {
                writeln!(out, "{line}")?;
            }
            out.flush()?;
        }
    })();
    // Leaving stops the walk: a zero command, until replaced.
    let stopped = client.ask(Request::Command([0.0; 3], 0));
    write!(out, "{newline}stopped{newline}")?;
    result.and(stopped.map(|_| ()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        drive: DriveOptions,
    }

    #[test]
    fn keys_change_the_command_by_steps_within_limits_and_space_stops() {
        let o = Cli::parse_from(["drive"]).drive;
        o.validate().unwrap();
        let mut c = [0.0; 3];
        for key in "wwwa".chars() {
            c = o.apply(c, Key::of_char(key)).unwrap();
        }
        assert_eq!(c, [0.15, 0.0, 0.25]);
        for _ in 0..20 {
            c = o.apply(c, Key::of_char('W')).unwrap();
            c = o.apply(c, Key::of_char('e')).unwrap();
        }
        assert_eq!(c, [0.4, -0.15, 0.25], "held at the limits");
        for _ in 0..8 {
            c = o.apply(c, Key::of_char('s')).unwrap();
        }
        assert_eq!(c[0], 0.0, "steps down come back to exactly 0");
        for _ in 0..8 {
            c = o.apply(c, Key::of_char('s')).unwrap();
        }
        assert_eq!(c[0], -0.1, "backward at most a quarter of forward");
        assert_eq!(o.apply(c, Key::of_char(' ')), Some([0.0; 3]));
        assert_eq!(o.apply(c, Key::of_char('?')), Some(c));
        assert_eq!(o.apply(c, Key::of_char('x')), None);
        let arrow = |code| Key::of_event(KeyEvent::new(code, KeyModifiers::NONE));
        assert_eq!(arrow(KeyCode::Left), Key::of_char('a'));
        assert_eq!(arrow(KeyCode::Esc), Key::Quit);
        let ctrl_c = KeyEvent::new(KeyCode::Char('c'), KeyModifiers::CONTROL);
        assert_eq!(Key::of_event(ctrl_c), Key::Quit);
    }

    #[test]
    fn bad_drive_flags_are_refused_naming_the_flag() {
        let o = Cli::parse_from(["drive", "--step-vx", "0"]).drive;
        assert!(o.validate().unwrap_err().to_string().contains("--step-vx"));
        let o = Cli::parse_from(["drive", "--lease-ms", "100", "--refresh-ms", "100"]).drive;
        assert!(o.validate().unwrap_err().to_string().contains("--lease-ms"));
    }
}
