//! Where an instance's shared memory lives, who holds it, and how what a crash left is removed.
//!
//! Every file iceoryx2 creates for this project is private to the user who runs it:
//!
//! ```text
//! $HEXAPOD_RUNTIME_DIR, default /tmp/hexapod-<uid>/   mode 0700, owned by the user (checked)
//!   <instance>.lock    flock(2) held by the launcher and, inherited, by its eight processes
//!   <instance>.token   this launch's random token
//!   services/ nodes/ hx.<token>.*   iceoryx2's service, node and event files
//! /dev/shm/hx.<token>.*             iceoryx2's shared memory (mode 0600)
//! ```
//!
//! A launch takes the instance with [`InstanceLock::acquire`]: it waits (bounded) until no process
//! of an earlier launch of the instance is left, removes every file that launch left, whatever
//! killed it and whenever, and draws a new token, so nothing of the old launch can be opened by
//! mistake and nobody can create a file under a name the new launch will use before it does.
//! Dropping the lock removes the instance's files again.

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Environment variable that moves the per-user runtime directory.
pub const RUNTIME_DIR_VAR: &str = "HEXAPOD_RUNTIME_DIR";
/// Where POSIX shared memory objects appear as files on Linux.
pub const SHM_DIR: &str = "/dev/shm";
/// Longest runtime directory path: iceoryx2's event sockets live in it and a Unix socket's path
/// has at most 107 bytes (`<dir>/hx.<16 hex>.<30 digits>.event`).
const MAX_RUNTIME_DIR: usize = 50;

#[derive(Debug, thiserror::Error)]
pub enum InstanceError {
    #[error(
        "{path} is not private to this user ({reason}): another user may have created it. \
         Remove it, or set {RUNTIME_DIR_VAR} to a directory of your own"
    )]
    NotPrivate { path: PathBuf, reason: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "instance `{instance}` is already running: held by {holders} (waited {waited:.1?}); \
         choose another --instance, or stop them (kill {pids})"
    )]
    InUse {
        instance: String,
        holders: String,
        pids: String,
        waited: Duration,
    },
    #[error("instance `{instance}` is not running (no launch holds {path})")]
    NotRunning { instance: String, path: PathBuf },
    #[error("{RUNTIME_DIR_VAR}={path} is longer than {MAX_RUNTIME_DIR} bytes (Unix socket paths)")]
    TooLong { path: PathBuf },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> InstanceError + '_ {
    move |source| InstanceError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The user's runtime directory, created with mode 0700 if missing and refused if it is not a
/// directory owned by this user that nobody else can enter.
pub fn runtime_dir() -> Result<PathBuf, InstanceError> {
    // SAFETY: geteuid never fails.
    let uid = unsafe { libc::geteuid() };
    let dir = std::env::var_os(RUNTIME_DIR_VAR)
        .map(PathBuf::from)
        .unwrap_or_else(|| std::env::temp_dir().join(format!("hexapod-{uid}")));
    if dir.as_os_str().len() > MAX_RUNTIME_DIR {
        return Err(InstanceError::TooLong { path: dir });
    }
    match std::fs::DirBuilder::new().mode(0o700).create(&dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(io(&dir)(e)),
    }
    let meta = std::fs::symlink_metadata(&dir).map_err(io(&dir))?;
    let not_private = |reason: String| InstanceError::NotPrivate {
        path: dir.clone(),
        reason,
    };
    if !meta.is_dir() {
        return Err(not_private("not a directory".into()));
    }
    if meta.uid() != uid {
        return Err(not_private(format!("owned by uid {}", meta.uid())));
    }
    if meta.permissions().mode() & 0o077 != 0 {
        return Err(not_private(format!(
            "mode {:o}",
            meta.permissions().mode() & 0o777
        )));
    }
    Ok(dir)
}

/// File name prefix of every iceoryx2 file of one launch.
pub fn prefix(token: &str) -> String {
    format!("hx.{token}.")
}

fn token_path(dir: &Path, instance: &str) -> PathBuf {
    dir.join(format!("{instance}.token"))
}

fn lock_path(dir: &Path, instance: &str) -> PathBuf {
    dir.join(format!("{instance}.lock"))
}

/// The token of the running launch of `instance`, if it has one.
pub fn token(dir: &Path, instance: &str) -> Result<String, InstanceError> {
    let path = token_path(dir, instance);
    match std::fs::read_to_string(&path) {
        Ok(t) => Ok(t.trim().to_string()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(InstanceError::NotRunning {
            instance: instance.to_string(),
            path,
        }),
        Err(e) => Err(io(&path)(e)),
    }
}

/// Whether some process holds the lock of `instance` (a launch of it is running or stopping).
pub fn is_running(instance: &str) -> Result<bool, InstanceError> {
    let dir = runtime_dir()?;
    let path = lock_path(&dir, instance);
    let file = match File::open(&path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(e) => return Err(io(&path)(e)),
    };
    // SAFETY: flock on a descriptor we own; released when `file` closes.
    let free = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_SH | libc::LOCK_NB) } == 0;
    Ok(!free)
}

/// Who holds `instance`, as its launcher recorded them: (name, pid) of the launcher and of each
/// of its processes. Empty when the instance is not running.
pub fn holders(instance: &str) -> Result<Vec<(String, u32)>, InstanceError> {
    let path = lock_path(&runtime_dir()?, instance);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(&path)(e)),
    };
    Ok(text
        .lines()
        .filter_map(|l| {
            let (pid, name) = l.split_once(' ')?;
            Some((name.to_string(), pid.parse().ok()?))
        })
        .collect())
}

/// CPU time (user + system, in clock ticks) and resident memory (bytes) of a process, from
/// `/proc/<pid>/stat`; none once it is gone.
pub fn process_usage(pid: u32) -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // After `pid (comm)`: state is field 3, utime 14, stime 15, rss (pages) 24.
    let fields: Vec<&str> = stat[stat.rfind(')')? + 1..].split_whitespace().collect();
    let field = |n: usize| fields.get(n - 3)?.parse::<u64>().ok();
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(1) as u64;
    Some((field(14)? + field(15)?, field(24)? * page))
}

/// Clock ticks per second of [`process_usage`]'s CPU time.
pub fn clock_ticks_per_second() -> u64 {
    // SAFETY: sysconf has no preconditions.
    unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as u64
}

/// What the kernel says a process is doing (`/proc/<pid>/stat`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProcessState {
    Running,
    /// Stopped by a signal (SIGSTOP, SIGTSTP) or a debugger: it runs no code.
    Stopped,
    Zombie,
    Gone,
}

pub fn process_state(pid: u32) -> ProcessState {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return ProcessState::Gone;
    };
    // `pid (comm) S ...`: comm may hold spaces and parentheses, the state follows the last ')'.
    let state = stat
        .rfind(')')
        .and_then(|i| stat[i + 1..].trim_start().chars().next());
    match state {
        Some('T' | 't') => ProcessState::Stopped,
        Some('Z' | 'X') => ProcessState::Zombie,
        Some(_) => ProcessState::Running,
        None => ProcessState::Gone,
    }
}

/// What taking an instance's lock file without waiting gave.
enum Lock {
    /// Held by this process: the file at the path, locked.
    Held(File),
    /// Another process holds it (the file, to read who from).
    Busy(File),
    /// Its last holder removed the file as we opened it: a lock on a removed file holds
    /// nothing, so take the one on the path again.
    Removed,
}

/// Opens (creating it, mode 0600) and locks `path` without waiting.
fn try_lock(path: &Path) -> Result<Lock, InstanceError> {
    let file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .mode(0o600)
        .open(path)
        .map_err(io(path))?;
    // SAFETY: flock on a descriptor we own.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        return Ok(Lock::Busy(file));
    }
    let same =
        std::fs::metadata(path).is_ok_and(|m| file.metadata().is_ok_and(|f| f.ino() == m.ino()));
    Ok(if same {
        Lock::Held(file)
    } else {
        Lock::Removed
    })
}

/// Exclusive hold of one instance for one launch; see the module's documentation.
pub struct InstanceLock {
    file: File,
    dir: PathBuf,
    instance: String,
}

impl InstanceLock {
    /// Takes `instance`: waits up to `wait` for the processes of an earlier launch to end, then
    /// removes what they left and draws a new token.
    pub fn acquire(instance: &str, wait: Duration) -> Result<InstanceLock, InstanceError> {
        let dir = runtime_dir()?;
        let path = lock_path(&dir, instance);
        let start = Instant::now();
        let file = loop {
            match try_lock(&path)? {
                Lock::Held(file) => break file,
                Lock::Busy(mut file) if start.elapsed() >= wait => {
                    return Err(in_use(instance, &mut file, start.elapsed()));
                }
                Lock::Busy(_) => std::thread::sleep(Duration::from_millis(20)),
                Lock::Removed => {}
            }
        };
        wipe(&dir, instance)?;
        let token = new_token().map_err(io(Path::new("/dev/urandom")))?;
        let tmp = dir.join(format!("{instance}.token.new"));
        std::fs::write(&tmp, &token).map_err(io(&tmp))?;
        let target = token_path(&dir, instance);
        std::fs::rename(&tmp, &target).map_err(io(&target))?;
        let lock = InstanceLock {
            file,
            dir,
            instance: instance.to_string(),
        };
        lock.record_holders(&[("launch".to_string(), std::process::id())])?;
        Ok(lock)
    }

    /// Writes who holds the instance (for the message a later launch gives if they linger).
    pub fn record_holders(&self, holders: &[(String, u32)]) -> Result<(), InstanceError> {
        let path = lock_path(&self.dir, &self.instance);
        let mut text = String::new();
        for (name, pid) in holders {
            text.push_str(&format!("{pid} {name}\n"));
        }
        let mut f = &self.file;
        f.set_len(0).map_err(io(&path))?;
        std::io::Seek::rewind(&mut f).map_err(io(&path))?;
        f.write_all(text.as_bytes()).map_err(io(&path))
    }

    /// Lets processes spawned from now on inherit the lock, so that the instance stays held
    /// until the last of them has ended, even if the launcher is killed.
    pub fn inherit(&self) -> Result<(), InstanceError> {
        // SAFETY: fcntl on a descriptor we own; clears only FD_CLOEXEC.
        if unsafe { libc::fcntl(self.file.as_raw_fd(), libc::F_SETFD, 0) } != 0 {
            return Err(io(&lock_path(&self.dir, &self.instance))(
                std::io::Error::last_os_error(),
            ));
        }
        Ok(())
    }
}

impl Drop for InstanceLock {
    fn drop(&mut self) {
        if let Err(e) = wipe(&self.dir, &self.instance) {
            tracing::warn!("removing the files of instance `{}`: {e}", self.instance);
        }
        // Removed while still held (see `acquire`); the lock goes when the file closes.
        let _ = std::fs::remove_file(lock_path(&self.dir, &self.instance));
    }
}

fn in_use(instance: &str, file: &mut File, waited: Duration) -> InstanceError {
    let mut text = String::new();
    let _ = std::io::Seek::rewind(file).and_then(|_| file.read_to_string(&mut text));
    let mut holders = Vec::new();
    let mut pids = Vec::new();
    for line in text.lines() {
        let Some((pid, name)) = line.split_once(' ') else {
            continue;
        };
        let Ok(pid) = pid.parse::<u32>() else {
            continue;
        };
        match process_state(pid) {
            ProcessState::Gone | ProcessState::Zombie => {}
            state => {
                let stopped = if state == ProcessState::Stopped {
                    ", stopped"
                } else {
                    ""
                };
                holders.push(format!("{name} (pid {pid}{stopped})"));
                pids.push(pid.to_string());
            }
        }
    }
    if holders.is_empty() {
        holders.push("processes of an earlier launch".into());
        pids.push("their pids: fuser <runtime dir>/<instance>.lock".into());
    }
    InstanceError::InUse {
        instance: instance.to_string(),
        holders: holders.join(", "),
        pids: pids.join(" "),
        waited,
    }
}

fn new_token() -> std::io::Result<String> {
    let mut bytes = [0u8; 8];
    File::open("/dev/urandom")?.read_exact(&mut bytes)?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// The directories a launch's files are in: the runtime directory, iceoryx2's two below it, and
/// the shared-memory directory. iceoryx2 keeps each node's files in a directory of its own
/// under `nodes/`.
fn launch_dirs(dir: &Path) -> [PathBuf; 4] {
    [
        dir.to_path_buf(),
        dir.join("services"),
        dir.join(NODES),
        PathBuf::from(SHM_DIR),
    ]
}

const NODES: &str = "nodes";

/// Removes every file of the last launch of `instance` (the caller holds its lock), its token
/// file included; how many.
fn wipe(dir: &Path, instance: &str) -> Result<usize, InstanceError> {
    let token = match token(dir, instance) {
        Ok(t) => t,
        Err(InstanceError::NotRunning { .. }) => return Ok(0),
        Err(e) => return Err(e),
    };
    let mut removed = 0;
    for path in files_of(dir, &token) {
        match std::fs::remove_file(&path) {
            Ok(()) => removed += 1,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(io(&path)(e)),
        }
        // A node's directory goes with its last file.
        if let Some(parent) = path.parent()
            && parent.parent() == Some(&dir.join(NODES))
        {
            let _ = std::fs::remove_dir(parent);
        }
    }
    let path = token_path(dir, instance);
    std::fs::remove_file(&path).map_err(io(&path))?;
    Ok(removed + 1)
}

/// What [`sweep`] removed.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct Swept {
    /// The dead instances, by name.
    pub instances: Vec<String>,
    /// Their files removed (shared memory, iceoryx2's files, tokens and locks).
    pub files: usize,
}

/// Removes every file of every instance in this user's runtime directory whose lock nobody
/// holds: launches killed as a whole (SIGKILL of the process group, the OOM killer) leave
/// them. Each instance's lock is taken (without waiting) before anything of it is removed, so
/// a launch running or starting at the same moment keeps its files. Only the user's own
/// runtime directory (and the shared memory of its tokens) is touched.
pub fn sweep() -> Result<Swept, InstanceError> {
    let dir = runtime_dir()?;
    let entries = std::fs::read_dir(&dir).map_err(io(&dir))?;
    let mut names: Vec<String> = entries
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let instance = name
                .strip_suffix(".lock")
                .or_else(|| name.strip_suffix(".token"))?;
            Some(instance.to_string())
        })
        .collect();
    names.sort();
    names.dedup();
    let mut swept = Swept::default();
    for instance in names {
        let path = lock_path(&dir, &instance);
        let existed = path.exists();
        // Busy: running, or being taken by a launch right now. Removed: its last holder
        // removed it as we opened it, and with it everything else.
        let Lock::Held(_file) = try_lock(&path)? else {
            continue;
        };
        let removed = wipe(&dir, &instance)? + usize::from(existed);
        // Removed while held, as a launch's own lock is (see `acquire`).
        std::fs::remove_file(&path).map_err(io(&path))?;
        if removed > 0 {
            swept.files += removed;
            swept.instances.push(instance);
        }
    }
    Ok(swept)
}

/// Makes a file iceoryx2 created readable and writable by this user only (its global management
/// segment is created for every user).
pub fn make_private(path: &Path) -> Result<(), InstanceError> {
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).map_err(io(path))
}

/// Every file of the launch with `token`, in the runtime and shared-memory directories (node
/// directories included).
pub fn files_of(dir: &Path, token: &str) -> Vec<PathBuf> {
    let prefix = prefix(token);
    let mut files = Vec::new();
    let mut add = |d: &Path| {
        if let Ok(entries) = std::fs::read_dir(d) {
            files.extend(
                entries
                    .flatten()
                    .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
                    .map(|e| e.path()),
            );
        }
    };
    for d in launch_dirs(dir) {
        add(&d);
    }
    if let Ok(nodes) = std::fs::read_dir(dir.join(NODES)) {
        for node in nodes.flatten().filter(|e| e.path().is_dir()) {
            add(&node.path());
        }
    }
    files
}

#[cfg(test)]
mod tests {
    use super::*;

    fn name(test: &str) -> String {
        format!("unit-{test}-{}", std::process::id())
    }

    #[test]
    fn a_second_acquire_waits_then_names_the_holder() {
        let instance = name("held");
        let held = InstanceLock::acquire(&instance, Duration::ZERO).unwrap();
        assert!(is_running(&instance).unwrap());
        let e = InstanceLock::acquire(&instance, Duration::from_millis(50))
            .err()
            .expect("refused")
            .to_string();
        assert!(
            e.contains(&format!("launch (pid {})", std::process::id())),
            "{e}"
        );
        drop(held);
        assert!(!is_running(&instance).unwrap());
        InstanceLock::acquire(&instance, Duration::ZERO).unwrap();
    }

    #[test]
    fn a_sweep_removes_dead_instances_node_directories_included_and_keeps_running_ones() {
        let dir = runtime_dir().unwrap();
        // A launch killed as a whole: its token, a lock nobody holds, and its files.
        let dead = name("dead");
        let old = "a1b2c3d4e5f60718";
        std::fs::write(token_path(&dir, &dead), old).unwrap();
        std::fs::write(lock_path(&dir, &dead), "1 launch\n").unwrap();
        let node = dir.join(NODES).join(format!("77{}", std::process::id()));
        std::fs::create_dir_all(&node).unwrap();
        let left = [
            node.join(format!("{}node.details", prefix(old))),
            dir.join(format!("{}1.event", prefix(old))),
            PathBuf::from(SHM_DIR).join(format!("{}x.data", prefix(old))),
        ];
        for f in &left {
            std::fs::write(f, b"").unwrap();
        }
        // A running one.
        let live = name("live");
        let held = InstanceLock::acquire(&live, Duration::ZERO).unwrap();
        let kept =
            PathBuf::from(SHM_DIR).join(format!("{}x.data", prefix(&token(&dir, &live).unwrap())));
        std::fs::write(&kept, b"").unwrap();

        let swept = sweep().unwrap();
        assert!(swept.instances.contains(&dead), "{swept:?}");
        assert!(!swept.instances.contains(&live), "{swept:?}");
        // Three files, the token and the lock (other tests' dead instances may add to it).
        assert!(swept.files >= 5, "{swept:?}");
        for f in &left {
            assert!(!f.exists(), "{} left", f.display());
        }
        assert!(!node.exists(), "the node directory was left");
        assert!(!token_path(&dir, &dead).exists() && !lock_path(&dir, &dead).exists());
        assert!(kept.exists(), "a running launch's file was removed");
        assert!(is_running(&live).unwrap());
        drop(held);
        assert!(!kept.exists(), "the launch's own files go when it ends");
    }

    #[test]
    fn acquiring_removes_what_a_crashed_launch_left_and_draws_a_new_token() {
        let instance = name("wipe");
        let dir = runtime_dir().unwrap();
        // What a killed launch leaves: its token and files, and a lock nobody holds.
        let old = "00112233deadbeef";
        std::fs::write(token_path(&dir, &instance), old).unwrap();
        let left = [
            dir.join(format!("{}1.event", prefix(old))),
            PathBuf::from(SHM_DIR).join(format!("{}x.data", prefix(old))),
        ];
        for f in &left {
            std::fs::write(f, b"").unwrap();
        }
        let other = PathBuf::from(SHM_DIR).join(format!("{}x.data", prefix("0011223344556677")));
        std::fs::write(&other, b"").unwrap();

        let lock = InstanceLock::acquire(&instance, Duration::ZERO).unwrap();
        for f in &left {
            assert!(!f.exists(), "{} left", f.display());
        }
        assert!(other.exists(), "another launch's file was removed");
        let new = token(&dir, &instance).unwrap();
        assert_ne!(new, old);
        let mine = PathBuf::from(SHM_DIR).join(format!("{}y.data", prefix(&new)));
        std::fs::write(&mine, b"").unwrap();
        drop(lock);
        assert!(!mine.exists(), "the launch's own files outlived its lock");
        assert!(token(&dir, &instance).is_err());
        std::fs::remove_file(other).unwrap();
    }

    #[test]
    fn the_state_of_a_stopped_process_is_read_from_proc() {
        assert_eq!(process_state(std::process::id()), ProcessState::Running);
        let mut child = std::process::Command::new("sleep")
            .arg("5")
            .spawn()
            .unwrap();
        unsafe { libc::kill(child.id() as i32, libc::SIGSTOP) };
        let start = Instant::now();
        while process_state(child.id()) != ProcessState::Stopped {
            assert!(
                start.elapsed() < Duration::from_secs(2),
                "never seen stopped"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        child.kill().unwrap();
        child.wait().unwrap();
        assert_eq!(process_state(child.id()), ProcessState::Gone);
    }
}
