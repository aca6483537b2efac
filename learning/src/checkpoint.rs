//! An agent's checkpoint: its networks as safetensors files, and with its training state the
//! optimizers, the replay buffer and the step and update counters. The file names:
//!
//! | file | DDPG | TD3 | CrossQ |
//! |---|---|---|---|
//! | `actor.safetensors`, `actor_optimizer.bin` | ✓ | ✓ | ✓ |
//! | `actor_target.safetensors` | ✓ | ✓ | |
//! | `critic.safetensors`, `critic_target.safetensors`, `critic_optimizer.bin` | the critic | the first twin | |
//! | `critic2.safetensors`, `critic2_target.safetensors`, `critic2_optimizer.bin` | | the second twin | |
//! | `crossq_critics.safetensors`, `crossq_critics_optimizer.bin` | | | both critics |
//! | `replay.bin`, `counters.json` | ✓ | ✓ | ✓ |
//!
//! So a DDPG agent reads a TD3 checkpoint's actor and first critic.
//!
//! A checkpoint folder is written whole beside the old one with a `manifest.json` of every
//! file's size and CRC-32 ([`write_manifest`]), then put in its place by renames
//! ([`replace_dir`]); loading checks the manifest ([`verified`]).

use crate::agent::{Agent, Critics};
use crate::params::adam;
use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use shared::run_dir;
use std::path::{Path, PathBuf};

/// A checkpoint that cannot be written or read, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {message}")]
    Io { path: String, message: String },
    #[error("checkpoint {path} does not fit this agent: {message}")]
    Mismatch { path: String, message: String },
    #[error("checkpoint {path}: {message}")]
    Corrupt { path: String, message: String },
}

fn io(path: &Path, e: impl std::fmt::Display) -> CheckpointError {
    CheckpointError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// `action` on `path` failed.
fn doing<'p>(
    action: &'static str,
    path: &'p Path,
) -> impl FnOnce(std::io::Error) -> CheckpointError + 'p {
    move |e| io(path, format!("{action}: {e}"))
}

const ACTOR: &str = "actor.safetensors";
const ACTOR_TARGET: &str = "actor_target.safetensors";
const CRITIC: &str = "critic.safetensors";
const CRITIC_TARGET: &str = "critic_target.safetensors";
const CRITIC2: &str = "critic2.safetensors";
const CRITIC2_TARGET: &str = "critic2_target.safetensors";
const CROSSQ_CRITICS: &str = "crossq_critics.safetensors";
const ACTOR_OPTIMIZER: &str = "actor_optimizer.bin";
const CRITIC_OPTIMIZER: &str = "critic_optimizer.bin";
const CRITIC2_OPTIMIZER: &str = "critic2_optimizer.bin";
const CROSSQ_OPTIMIZER: &str = "crossq_critics_optimizer.bin";
const REPLAY: &str = "replay.bin";
const COUNTERS: &str = "counters.json";

/// Environment steps and updates of a learner, saved with its checkpoint.
#[derive(serde::Serialize, serde::Deserialize)]
struct Counters {
    steps: u64,
    updates: u64,
}

impl Agent {
    /// Writes the networks and the training state into `dir` (see the module's table).
    pub fn save(&self, dir: &Path) -> Result<(), CheckpointError> {
        self.write(dir, true)
    }

    /// The networks of [`Agent::save`] only (what a policy switch hands on).
    pub fn save_networks(&self, dir: &Path) -> Result<(), CheckpointError> {
        self.write(dir, false)
    }

    /// Loads what [`Agent::save`] wrote. Shapes that do not fit this agent are refused.
    pub fn load(&mut self, dir: &Path) -> Result<(), CheckpointError> {
        self.read(dir, true)
    }

    /// Loads what [`Agent::save_networks`] wrote.
    pub fn load_networks(&mut self, dir: &Path) -> Result<(), CheckpointError> {
        self.read(dir, false)
    }

    /// [`Agent::load`] plus the replay buffer and the step and update counters: training goes
    /// on where the checkpoint left it.
    pub fn resume(&mut self, dir: &Path) -> Result<(), CheckpointError> {
        self.load(dir)?;
        let replay = dir.join(REPLAY);
        self.replay
            .load(&replay)
            .map_err(|message| CheckpointError::Mismatch {
                path: replay.display().to_string(),
                message: message.to_string(),
            })?;
        let counters = dir.join(COUNTERS);
        let text = std::fs::read_to_string(&counters).map_err(|e| io(&counters, e))?;
        let c: Counters = serde_json::from_str(&text).map_err(|e| io(&counters, e))?;
        self.steps = c.steps;
        self.updates = c.updates;
        Ok(())
    }

    fn write(&self, dir: &Path, with_state: bool) -> Result<(), CheckpointError> {
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        let at = |name: &str| dir.join(name);
        save_into(&self.core.actor, &at(ACTOR))?;
        match &self.critics {
            Critics::Ddpg(d) => {
                save_into(&d.critic, &at(CRITIC))?;
                save_into(&d.actor_target, &at(ACTOR_TARGET))?;
                save_into(&d.critic_target, &at(CRITIC_TARGET))?;
            }
            Critics::Td3(t) => {
                save_into(&t.q1, &at(CRITIC))?;
                save_into(&t.actor_target, &at(ACTOR_TARGET))?;
                save_into(&t.q1_target, &at(CRITIC_TARGET))?;
                save_into(&t.q2, &at(CRITIC2))?;
                save_into(&t.q2_target, &at(CRITIC2_TARGET))?;
            }
            Critics::CrossQ(c) => save_into(&c.critics, &at(CROSSQ_CRITICS))?,
        }
        if !with_state {
            return Ok(());
        }
        let replay = at(REPLAY);
        self.replay.save(&replay).map_err(|e| io(&replay, e))?;
        let counters = at(COUNTERS);
        let json = serde_json::to_string(&Counters {
            steps: self.steps,
            updates: self.updates,
        })
        .expect("counters serialize");
        std::fs::write(&counters, json).map_err(|e| io(&counters, e))?;
        save_optimizer(&self.core.actor_opt, &at(ACTOR_OPTIMIZER))?;
        match &self.critics {
            Critics::Ddpg(d) => save_optimizer(&d.critic_opt, &at(CRITIC_OPTIMIZER)),
            Critics::Td3(t) => {
                save_optimizer(&t.q1_opt, &at(CRITIC_OPTIMIZER))?;
                save_optimizer(&t.q2_opt, &at(CRITIC2_OPTIMIZER))
            }
            Critics::CrossQ(c) => save_optimizer(&c.opt, &at(CROSSQ_OPTIMIZER)),
        }
    }

    fn read(&mut self, dir: &Path, with_state: bool) -> Result<(), CheckpointError> {
        let at = |name: &str| dir.join(name);
        load_into(&mut self.core.actor, &at(ACTOR))?;
        match &mut self.critics {
            Critics::Ddpg(d) => {
                load_into(&mut d.critic, &at(CRITIC))?;
                load_into(&mut d.actor_target, &at(ACTOR_TARGET))?;
                load_into(&mut d.critic_target, &at(CRITIC_TARGET))?;
            }
            Critics::Td3(t) => {
                load_into(&mut t.q1, &at(CRITIC))?;
                load_into(&mut t.actor_target, &at(ACTOR_TARGET))?;
                load_into(&mut t.q1_target, &at(CRITIC_TARGET))?;
                load_into(&mut t.q2, &at(CRITIC2))?;
                load_into(&mut t.q2_target, &at(CRITIC2_TARGET))?;
            }
            Critics::CrossQ(c) => load_into(&mut c.critics, &at(CROSSQ_CRITICS))?,
        }
        self.refresh_policy();
        if !with_state {
            return Ok(());
        }
        let config = self.core.config.clone();
        self.core.actor_opt = load_optimizer(&config, &at(ACTOR_OPTIMIZER))?;
        match &mut self.critics {
            Critics::Ddpg(d) => d.critic_opt = load_optimizer(&config, &at(CRITIC_OPTIMIZER))?,
            Critics::Td3(t) => {
                t.q1_opt = load_optimizer(&config, &at(CRITIC_OPTIMIZER))?;
                t.q2_opt = load_optimizer(&config, &at(CRITIC2_OPTIMIZER))?;
            }
            Critics::CrossQ(c) => c.opt = load_optimizer(&config, &at(CROSSQ_OPTIMIZER))?,
        }
        Ok(())
    }
}

/// Writes a module's tensors to the safetensors file `path`, replacing the previous one.
fn save_into<M: Module + ModuleSnapshot>(module: &M, path: &Path) -> Result<(), CheckpointError> {
    let mut store = SafetensorsStore::from_file(path).overwrite(true);
    module
        .valid()
        .save_into(&mut store)
        .map_err(|e| io(path, e))
}

/// Loads a module's tensors from the safetensors file `path`; every tensor must fit.
fn load_into<M: Module + ModuleSnapshot>(
    module: &mut M,
    path: &Path,
) -> Result<(), CheckpointError> {
    if !path.is_file() {
        return Err(io(path, "missing"));
    }
    let mut store = SafetensorsStore::from_file(path);
    let result = module
        .load_from(&mut store)
        .map_err(|e| CheckpointError::Mismatch {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
    if !result.errors.is_empty() || !result.missing.is_empty() {
        return Err(CheckpointError::Mismatch {
            path: path.display().to_string(),
            message: format!("{result:?}"),
        });
    }
    Ok(())
}

fn save_optimizer(opt: &ModuleOptimizer, path: &Path) -> Result<(), CheckpointError> {
    opt.save(path).map_err(|e| io(path, format!("{e:?}")))
}

fn load_optimizer(
    config: &shared::ddpg_config::DdpgConfig,
    path: &Path,
) -> Result<ModuleOptimizer, CheckpointError> {
    adam(config)
        .init()
        .load(path)
        .map_err(|e| io(path, format!("{e:?}")))
}

/// The manifest of a checkpoint folder: every file's name, size and CRC-32.
pub const MANIFEST: &str = "manifest.json";

#[derive(serde::Serialize, serde::Deserialize)]
struct ManifestEntry {
    file: String,
    bytes: u64,
    crc32: u32,
}

/// Puts the networks in `networks` (what [`Learner::snapshot`] wrote for a greedy evaluation)
/// into the complete checkpoint `dir` in place of its own, keeping the rest of it (replay
/// buffer, optimizers, counters): a training that stopped at the walking bar saves the actors
/// that met it. Written whole beside `dir`, which it replaces only when complete.
pub fn adopt_networks(dir: &Path, networks: &Path) -> Result<(), CheckpointError> {
    let partial = run_dir::checkpoint_sibling(dir, ".partial");
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(doing("removing", &partial))?;
    }
    std::fs::create_dir_all(&partial).map_err(doing("creating", &partial))?;
    let copy = |from: &Path, keep: &dyn Fn(&str) -> bool| -> Result<(), CheckpointError> {
        for entry in std::fs::read_dir(from).map_err(doing("listing", from))? {
            let path = entry.map_err(doing("listing", from))?.path();
            let name = path.file_name().unwrap_or_default().to_string_lossy();
            if path.is_file() && keep(&name) {
                let to = partial.join(&*name);
                std::fs::copy(&path, &to).map_err(doing("copying", &path))?;
            }
        }
        Ok(())
    };
    copy(dir, &|name| name != MANIFEST)?;
    copy(networks, &|name| name.ends_with(".safetensors"))?;
    write_manifest(&partial)?;
    replace_dir(&partial, dir)
}

/// Lists every file of `dir` with its size and checksum in `manifest.json`, after making the
/// files durable; the manifest is written (and synced) last.
pub(crate) fn write_manifest(dir: &Path) -> Result<(), CheckpointError> {
    let mut entries = Vec::new();
    let listing = std::fs::read_dir(dir).map_err(doing("listing", dir))?;
    for entry in listing {
        let path = entry.map_err(doing("listing", dir))?.path();
        let bytes = std::fs::read(&path).map_err(doing("reading", &path))?;
        std::fs::File::open(&path)
            .and_then(|f| f.sync_all())
            .map_err(doing("syncing", &path))?;
        let file = path
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .to_string();
        let crc32 = crc32fast::hash(&bytes);
        entries.push(ManifestEntry {
            file,
            bytes: bytes.len() as u64,
            crc32,
        });
    }
    entries.sort_by(|a, b| a.file.cmp(&b.file));
    let path = dir.join(MANIFEST);
    let json = serde_json::to_string_pretty(&entries).expect("a manifest serializes");
    std::fs::write(&path, json).map_err(doing("writing", &path))?;
    std::fs::File::open(&path)
        .and_then(|f| f.sync_all())
        .map_err(doing("syncing", &path))
}

/// Puts the complete `partial` folder in the place of `dir`: `dir` moves to `<dir>.previous`,
/// `partial` to `dir`, then the previous one goes. A crash between the renames leaves
/// `<dir>.previous` complete, and loading falls back to it.
pub(crate) fn replace_dir(partial: &Path, dir: &Path) -> Result<(), CheckpointError> {
    let previous = run_dir::checkpoint_sibling(dir, ".previous");
    if previous.exists() && dir.exists() {
        std::fs::remove_dir_all(&previous).map_err(doing("removing", &previous))?;
    }
    if dir.exists() {
        std::fs::rename(dir, &previous).map_err(doing("moving aside", dir))?;
    }
    std::fs::rename(partial, dir).map_err(doing("renaming", partial))?;
    if previous.exists() {
        std::fs::remove_dir_all(&previous).map_err(doing("removing", &previous))?;
    }
    if let Some(parent) = dir.parent() {
        std::fs::File::open(parent)
            .and_then(|f| f.sync_all())
            .map_err(doing("syncing", parent))?;
    }
    Ok(())
}

/// `dir`, once every file its manifest lists is there with its size and checksum. A checkpoint
/// of an earlier version, without a manifest, is taken as it is.
pub(crate) fn verified(dir: &Path) -> Result<PathBuf, CheckpointError> {
    let corrupt = |path: &Path, message: String| CheckpointError::Corrupt {
        path: path.display().to_string(),
        message,
    };
    let manifest = dir.join(MANIFEST);
    let Ok(text) = std::fs::read_to_string(&manifest) else {
        return Ok(dir.to_path_buf());
    };
    let entries: Vec<ManifestEntry> =
        serde_json::from_str(&text).map_err(|e| corrupt(&manifest, e.to_string()))?;
    for e in entries {
        let path = dir.join(&e.file);
        let bytes = std::fs::read(&path).map_err(|err| corrupt(&path, err.to_string()))?;
        if bytes.len() as u64 != e.bytes || crc32fast::hash(&bytes) != e.crc32 {
            let message = "does not match the checkpoint's manifest (incomplete or corrupt)";
            return Err(corrupt(&path, message.into()));
        }
    }
    Ok(dir.to_path_buf())
}
