//! Where a run's results come from: the git revision of the code, and time-stamped output
//! directories (`<name>-YYYYmmdd-HHMMSS`).

use std::path::{Path, PathBuf};
use std::process::Command;

/// `git rev-parse HEAD` of the working directory, with `-dirty` when tracked files differ.
pub fn git_revision() -> String {
    let run = |args: &[&str]| {
        Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match run(&["rev-parse", "HEAD"]) {
        Some(rev) => {
            let dirty = run(&["status", "--porcelain", "--untracked-files=no"])
                .is_some_and(|s| !s.is_empty());
            if dirty { format!("{rev}-dirty") } else { rev }
        }
        None => "unknown (not a git checkout)".into(),
    }
}

/// Creates `parent/<name>-YYYYmmdd-HHMMSS` (UTC); two in the same second get `-1`, `-2`, …
pub fn create_timestamped_dir(parent: &Path, name: &str) -> std::io::Result<PathBuf> {
    let time = humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string();
    let stamp: String = time.chars().filter(|c| c.is_ascii_digit()).collect();
    let base = format!("{name}-{}-{}", &stamp[..8], &stamp[8..14]);
    std::fs::create_dir_all(parent)?;
    for n in 0.. {
        let dir = parent.join(if n == 0 {
            base.clone()
        } else {
            format!("{base}-{n}")
        });
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
    unreachable!("an unbounded range always yields a free name")
}
