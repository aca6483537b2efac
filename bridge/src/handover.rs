//! Policy switches across hosts. At a switch the old policy's leaders leave their networks in
//! `RUN_DIR/switches/episode-N/group-G/` (with a `complete` marker written last), and the new
//! policy's leaders take them from there. The new leader of a group may run on another host:
//! every bridge sends the hand-overs written on its host to the other parts, which write them
//! into their own run directory, marker last.

use anyhow::{Context, Result, anyhow};
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};
use zenoh::Wait;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::{Locality, Sample};

/// How often the run directory is looked at for new hand-overs.
const SCAN_EVERY: Duration = Duration::from_millis(20);
const MARKER: &str = "complete";

/// One group's networks, as handed on.
#[derive(Serialize, Deserialize)]
struct Handover {
    /// `episode-N/group-G`, under `switches/`.
    dir: String,
    files: Vec<(String, Vec<u8>)>,
}

pub struct Handovers {
    switches: PathBuf,
    /// Hand-overs sent or received, by `episode-N/group-G`.
    known: BTreeSet<String>,
    publisher: Publisher<'static>,
    _subscriber: Subscriber<()>,
    inbox: Receiver<Sample>,
    scanned: Instant,
}

impl Handovers {
    pub fn open(session: &zenoh::Session, instance: &str, run_dir: &Path) -> Result<Handovers> {
        let key = format!("hexapod/{instance}/handover");
        let publisher = session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow!("{key}: {e}"))?;
        let (tx, inbox) = std::sync::mpsc::channel();
        let subscriber = session
            .declare_subscriber(key.clone())
            .allowed_origin(Locality::Remote)
            .callback(move |s| {
                let _ = tx.send(s);
            })
            .wait()
            .map_err(|e| anyhow!("{key}: {e}"))?;
        Ok(Handovers {
            switches: run_dir.join("switches"),
            known: BTreeSet::new(),
            publisher,
            _subscriber: subscriber,
            inbox,
            scanned: Instant::now(),
        })
    }

    /// Writes the hand-overs that arrived, and sends the ones written here since the last look.
    pub fn exchange(&mut self) -> Result<()> {
        while let Ok(sample) = self.inbox.try_recv() {
            let h: Handover = postcard::from_bytes(&sample.payload().to_bytes())
                .map_err(|e| anyhow!("a hand-over that does not decode: {e}"))?;
            self.write(&h)?;
        }
        if self.scanned.elapsed() < SCAN_EVERY {
            return Ok(());
        }
        self.scanned = Instant::now();
        for dir in complete_dirs(&self.switches) {
            if self.known.contains(&dir) {
                continue;
            }
            let h = read(&self.switches, &dir)?;
            let bytes = postcard::to_allocvec(&h).map_err(|e| anyhow!("{dir}: {e}"))?;
            self.publisher
                .put(bytes)
                .wait()
                .map_err(|e| anyhow!("sending the hand-over {dir}: {e}"))?;
            tracing::debug!(%dir, "hand-over sent");
            self.known.insert(dir);
        }
        Ok(())
    }

    fn write(&mut self, h: &Handover) -> Result<()> {
        write(&self.switches, h)?;
        tracing::debug!(dir = %h.dir, "hand-over received");
        self.known.insert(h.dir.clone());
        Ok(())
    }
}

/// Writes a hand-over under `switches`, its marker last (a leader taking over waits for it).
fn write(switches: &Path, h: &Handover) -> Result<()> {
    let safe = |name: &str| !name.is_empty() && !name.contains("..") && !name.starts_with('/');
    if !safe(&h.dir) || h.files.iter().any(|(n, _)| !safe(n) || n.contains('/')) {
        return Err(anyhow!("a hand-over with a bad path: {}", h.dir));
    }
    let dir = switches.join(&h.dir);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let (marker, files): (Vec<_>, Vec<_>) = h.files.iter().partition(|(n, _)| n == MARKER);
    for (name, bytes) in files.into_iter().chain(marker) {
        let path = dir.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// `episode-N/group-G` of every complete hand-over under `switches`.
fn complete_dirs(switches: &Path) -> Vec<String> {
    let mut dirs = Vec::new();
    let Ok(episodes) = std::fs::read_dir(switches) else {
        return dirs;
    };
    for episode in episodes.flatten() {
        let Ok(groups) = std::fs::read_dir(episode.path()) else {
            continue;
        };
        for group in groups.flatten() {
            if group.path().join(MARKER).is_file() {
                dirs.push(format!(
                    "{}/{}",
                    episode.file_name().to_string_lossy(),
                    group.file_name().to_string_lossy()
                ));
            }
        }
    }
    dirs
}

fn read(switches: &Path, dir: &str) -> Result<Handover> {
    let mut files = Vec::new();
    let path = switches.join(dir);
    for entry in std::fs::read_dir(&path).with_context(|| format!("reading {}", path.display()))? {
        let entry = entry?;
        if entry.file_type()?.is_file() {
            let name = entry.file_name().to_string_lossy().into_owned();
            files.push((name, std::fs::read(entry.path())?));
        }
    }
    Ok(Handover {
        dir: dir.to_string(),
        files,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn complete_hand_overs_are_found_and_written_back_marker_last() {
        let tmp = tempfile::tempdir().unwrap();
        let switches = tmp.path().join("switches");
        let g0 = switches.join("episode-3/group-0");
        std::fs::create_dir_all(&g0).unwrap();
        std::fs::write(g0.join("actor.safetensors"), b"weights").unwrap();
        // A group still being written has no marker yet.
        std::fs::create_dir_all(switches.join("episode-3/group-1")).unwrap();
        assert!(complete_dirs(&switches).is_empty());
        std::fs::write(g0.join(MARKER), b"single-leg").unwrap();
        assert_eq!(complete_dirs(&switches), vec!["episode-3/group-0"]);

        let h = read(&switches, "episode-3/group-0").unwrap();
        let other = tempfile::tempdir().unwrap();
        let there = other.path().join("switches");
        write(&there, &h).unwrap();
        assert_eq!(
            std::fs::read(there.join("episode-3/group-0/actor.safetensors")).unwrap(),
            b"weights"
        );
        assert_eq!(complete_dirs(&there), vec!["episode-3/group-0"]);
        let bad = Handover {
            dir: "../../etc".into(),
            files: vec![],
        };
        assert!(write(&there, &bad).is_err());
    }
}
