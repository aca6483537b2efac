//! `coordinator ctl --instance NAME drive`: a keyboard teleop of a steered walk (a run with
//! `[commands]`). Each key changes the commanded body velocity by a step, within limits; the
//! command goes to the coordinator at every refresh with a lease, so that the walk stops if
//! this client dies or hangs (the coordinator's dead-man, beside servo-bus's on the robot).
//! The line shows the commanded velocity and the torso's measured one (`CtlReply::measured`).
//!
//! The keys are the bytes of standard input: in a terminal it is put in raw mode (termios: no
//! line buffering, no echo, Ctrl-C a key) and restored on the way out, and the arrows are their
//! escape sequences; without a terminal (a pipe, a test) each character is a key, and every
//! change is a line of its own.

use crate::ctl::{Client, Request};
use anyhow::Result;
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
}

/// Turns the bytes of standard input into keys: characters, Ctrl-C, Esc, and the arrows'
/// escape sequences (`ESC [ A` … `ESC [ D`, or `ESC O A` … in application mode), which may
/// come split over reads.
#[derive(Default)]
pub struct KeyReader {
    /// The bytes of an escape sequence begun.
    pending: Vec<u8>,
}

impl KeyReader {
    /// The keys of `bytes` so far; `idle`: no more came within a refresh, so an escape
    /// sequence left begun was the Esc key alone.
    pub fn keys(&mut self, bytes: &[u8], idle: bool, keys: &mut Vec<Key>) {
        for &b in bytes {
            match (self.pending.as_slice(), b) {
                ([], 0x1b) => self.pending.push(b),
                ([], 0x03) => keys.push(Key::Quit),
                ([], _) => keys.push(Key::of_char(char::from(b))),
                ([0x1b], b'[' | b'O') => self.pending.push(b),
                ([0x1b], _) => {
                    // Esc, then another key.
                    self.pending.clear();
                    keys.push(Key::Quit);
                    keys.push(Key::of_char(char::from(b)));
                }
                (_, _) => {
                    self.pending.clear();
                    keys.push(match b {
                        b'A' => Key::Change([1, 0, 0]),
                        b'B' => Key::Change([-1, 0, 0]),
                        b'D' => Key::Change([0, 0, 1]),
                        b'C' => Key::Change([0, 0, -1]),
                        _ => Key::Ignored,
                    });
                }
            }
        }
        if idle && self.pending == [0x1b] {
            self.pending.clear();
            keys.push(Key::Quit);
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

/// The terminal's settings before raw mode, put back when dropped.
struct RawMode(libc::termios);

impl RawMode {
    /// Raw mode on standard input: bytes as they are typed, no echo, Ctrl-C a byte.
    fn enter() -> std::io::Result<RawMode> {
        // SAFETY: tcgetattr fills the termios it is given; fd 0 is standard input.
        let mut saved: libc::termios = unsafe { std::mem::zeroed() };
        if unsafe { libc::tcgetattr(libc::STDIN_FILENO, &raw mut saved) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        let mut raw = saved;
        raw.c_lflag &= !(libc::ICANON | libc::ECHO | libc::ISIG | libc::IEXTEN);
        raw.c_iflag &= !(libc::IXON | libc::ICRNL);
        raw.c_cc[libc::VMIN] = 1;
        raw.c_cc[libc::VTIME] = 0;
        // SAFETY: a termios read above and changed in its flags only.
        if unsafe { libc::tcsetattr(libc::STDIN_FILENO, libc::TCSANOW, &raw const raw) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(RawMode(saved))
    }
}

impl Drop for RawMode {
    fn drop(&mut self) {
        // SAFETY: the settings tcgetattr gave, put back.
        unsafe { libc::tcsetattr(libc::STDIN_FILENO, libc::TCSANOW, &raw const self.0) };
    }
}

/// Standard input's bytes, read on a thread of their own (an empty read: its end).
fn input() -> Receiver<Vec<u8>> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let mut stdin = std::io::stdin().lock();
        let mut buf = [0u8; 64];
        loop {
            let n = stdin.read(&mut buf).unwrap_or(0);
            if tx.send(buf[..n].to_vec()).is_err() || n == 0 {
                return;
            }
        }
    });
    rx
}

/// The keys of what standard input sent within `wait` (a timeout ends an Esc begun; the end of
/// the input is Quit), into `keys`.
fn next_keys(
    bytes: &Receiver<Vec<u8>>,
    reader: &mut KeyReader,
    wait: Duration,
    keys: &mut Vec<Key>,
) {
    keys.clear();
    match bytes.recv_timeout(wait) {
        Ok(b) if b.is_empty() => keys.push(Key::Quit),
        Ok(b) => reader.keys(&b, false, keys),
        Err(RecvTimeoutError::Timeout) => reader.keys(&[], true, keys),
        Err(RecvTimeoutError::Disconnected) => keys.push(Key::Quit),
    }
}

/// The live line: the command, the torso's measured velocity, the episode and step.
fn status_line(command: Velocity, reply: &shared::messages::CtlReply) -> String {
    let [cx, cy, cw] = command;
    let [mx, my, mw] = reply.measured;
    format!(
        "commanded vx {cx:+.2} vy {cy:+.2} m/s wz {cw:+.2} rad/s   measured vx {mx:+.2} \
         vy {my:+.2} m/s wz {mw:+.2} rad/s   episode {} step {}",
        reply.episode + 1,
        reply.step
    )
}

pub fn drive(instance: &str, options: &DriveOptions) -> Result<()> {
    options.validate()?;
    let client = Client::connect(instance)?;
    let terminal = std::io::stdin().is_terminal() && std::io::stdout().is_terminal();
    let _raw = match terminal {
        true => {
            Some(RawMode::enter().map_err(|e| anyhow::anyhow!("the terminal's raw mode: {e}"))?)
        }
        false => None,
    };
    let bytes = input();
    let mut reader = KeyReader::default();
    let mut keys = Vec::with_capacity(16);
    let refresh = Duration::from_millis(options.refresh_ms);
    let lease = options.lease_ms;
    let mut command: Velocity = [0.0; 3];
    let mut out = std::io::stdout();
    let newline = if terminal { "\r\n" } else { "\n" };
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
            next_keys(&bytes, &mut reader, wait, &mut keys);
            let before = command;
            for &key in &keys {
                match options.apply(command, key) {
                    Some(next) => command = next,
                    None => return Ok(()),
                }
            }
            let changed = command != before;
            if !changed && Instant::now() < next_refresh {
                continue;
            }
            next_refresh = Instant::now() + refresh;
            let reply = client.ask(Request::Command(command, lease))?;
            anyhow::ensure!(
                reply.refused == 0,
                "instance `{instance}` refused the command"
            );
            let line = status_line(command, &reply);
            if terminal {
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
    }

    #[test]
    fn the_arrows_escape_and_ctrl_c_are_read_from_the_bytes_even_split_over_reads() {
        let mut r = KeyReader::default();
        let mut keys = Vec::new();
        r.keys(b"w\x1b[A\x1b[", false, &mut keys);
        r.keys(b"Dx", false, &mut keys);
        assert_eq!(
            keys,
            [
                Key::of_char('w'),
                Key::of_char('w'),
                Key::of_char('a'),
                Key::Quit
            ]
        );
        keys.clear();
        r.keys(b"\x1bOB\x03", false, &mut keys);
        assert_eq!(
            keys,
            [Key::of_char('s'), Key::Quit],
            "application mode, Ctrl-C"
        );
        keys.clear();
        r.keys(b"\x1b", false, &mut keys);
        assert!(keys.is_empty(), "an escape sequence may follow");
        r.keys(&[], true, &mut keys);
        assert_eq!(keys, [Key::Quit], "Esc alone");
    }

    #[test]
    fn bad_drive_flags_are_refused_naming_the_flag() {
        let o = Cli::parse_from(["drive", "--step-vx", "0"]).drive;
        assert!(o.validate().unwrap_err().to_string().contains("--step-vx"));
        let o = Cli::parse_from(["drive", "--lease-ms", "100", "--refresh-ms", "100"]).drive;
        assert!(o.validate().unwrap_err().to_string().contains("--lease-ms"));
    }
}
