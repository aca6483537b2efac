//! What the end-to-end tests share: building and locating the release binaries, test configs
//! derived from `configs/`, a launcher handle that stops every process of its instance when
//! dropped (also when the test fails), and readers for the run directory's files.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Once;
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

pub fn bin_dir() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace().join("target"));
    let target = if target.is_absolute() {
        target
    } else {
        workspace().join(target)
    };
    target.join("release")
}

/// The processes are release binaries; build them once per test run.
pub fn build_binaries() {
    static BUILD: Once = Once::new();
    BUILD.call_once(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let status = Command::new(cargo)
            // The same selection as `scripts/test` (`cargo test --release --workspace`): it
            // finds everything built (tests/tests/build.rs: every selection resolves the same
            // features).
            .args([
                "build",
                "--release",
                "--quiet",
                "--workspace",
                "--bins",
                "--tests",
            ])
            .current_dir(workspace())
            .status()
            .expect("run cargo build");
        assert!(status.success(), "building the binaries failed");
    });
}

pub fn instance(test: &str) -> String {
    format!("e2e-{test}-{}", std::process::id())
}

/// The stand-up config with `changes` (whole TOML lines, replacing keys of the same name in
/// the same table, or added to it).
pub fn config(dir: &Path, file: &str, base: &str, changes: &[(&str, &str)]) -> PathBuf {
    let text =
        std::fs::read_to_string(workspace().join("configs").join(base)).expect("read base config");
    let mut table = String::new();
    let mut out: Vec<String> = Vec::new();
    let mut pending: Vec<(&str, &str)> = changes.to_vec();
    let flush = |table: &str, out: &mut Vec<String>, pending: &mut Vec<(&str, &str)>| {
        pending.retain(|(t, line)| {
            if *t == table {
                out.push(line.to_string());
                false
            } else {
                true
            }
        });
    };
    for line in text.lines() {
        let trimmed = line.trim();
        if trimmed.starts_with('[') {
            flush(&table, &mut out, &mut pending);
            table = trimmed.trim_matches(|c| c == '[' || c == ']').to_string();
        }
        let key = trimmed.split('=').next().unwrap_or("").trim();
        if !key.is_empty()
            && pending
                .iter()
                .any(|(t, l)| *t == table && l.split('=').next().unwrap().trim() == key)
        {
            continue;
        }
        out.push(line.to_string());
    }
    flush(&table, &mut out, &mut pending);
    // Tables the base does not have, each once, with all of its lines.
    let mut tables: Vec<&str> = Vec::new();
    for (t, _) in &pending {
        if !tables.contains(t) {
            tables.push(t);
        }
    }
    for t in tables {
        out.push(format!("[{t}]"));
        out.extend(
            pending
                .iter()
                .filter(|(table, _)| *table == t)
                .map(|(_, line)| line.to_string()),
        );
    }
    let path = dir.join(file);
    std::fs::write(&path, out.join("\n") + "\n").unwrap();
    path
}

/// A scripted stand-up of 10 000 episodes in `dir`: a run that goes on until it is stopped.
pub fn endless_config(dir: &Path) -> PathBuf {
    config(
        dir,
        "long.toml",
        "stand-up-scripted.toml",
        &[("", "episodes = 10000")],
    )
}

/// A running launcher; dropping it stops every process of its instance.
pub struct Launch {
    pub child: Child,
    pub instance: String,
    pub stdout: Receiver<String>,
    pub stderr: Receiver<String>,
}

pub fn lines(stream: impl std::io::Read + Send + 'static) -> Receiver<String> {
    let (tx, rx) = channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

impl Launch {
    pub fn start(config: &Path, instance: &str, runs: &Path) -> Launch {
        Launch::start_with(&[config.as_os_str()], instance, runs)
    }

    /// `launch ARGS… --instance INSTANCE --runs-dir RUNS`.
    pub fn start_with(args: &[&std::ffi::OsStr], instance: &str, runs: &Path) -> Launch {
        Launch::start_in(&[], args, instance, runs)
    }

    /// The same, run through `wrapper` (e.g. `ip netns exec NS env VAR=…`), which must exec
    /// the launcher in its own process.
    pub fn start_in(
        wrapper: &[&str],
        args: &[&std::ffi::OsStr],
        instance: &str,
        runs: &Path,
    ) -> Launch {
        build_binaries();
        let launch = bin_dir().join("launch");
        let mut command = match wrapper.split_first() {
            Some((program, rest)) => {
                let mut c = Command::new(program);
                c.args(rest).arg(&launch);
                c
            }
            None => Command::new(&launch),
        };
        let mut child = command
            .args(args)
            .args(["--instance", instance, "--runs-dir"])
            .arg(runs)
            .current_dir(workspace())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start the launcher");
        let stdout = lines(child.stdout.take().unwrap());
        let stderr = lines(child.stderr.take().unwrap());
        Launch {
            child,
            instance: instance.to_string(),
            stdout,
            stderr,
        }
    }

    /// Waits for the launcher to exit; panics (and the guard cleans up) after `limit`.
    pub fn wait(&mut self, limit: Duration) -> (ExitStatus, String, String) {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                // Every line the launcher wrote: its readers end at the pipes' end (a process
                // left behind could hold a pipe open: then what came within 5 s).
                let out = drain(&self.stdout, Duration::from_secs(5));
                let err = drain(&self.stderr, Duration::from_secs(5));
                return (status, out.join("\n"), err.join("\n"));
            }
            assert!(
                start.elapsed() < limit,
                "launcher of {} still running after {limit:?}",
                self.instance
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Waits until the launcher prints a line containing `text` on stdout.
    pub fn wait_for_line(&self, text: &str, limit: Duration) -> String {
        let start = Instant::now();
        while start.elapsed() < limit {
            if let Ok(line) = self.stdout.recv_timeout(Duration::from_millis(100))
                && line.contains(text)
            {
                return line;
            }
        }
        panic!(
            "no line with {text:?} from {} within {limit:?}",
            self.instance
        );
    }
}

/// The lines of `lines` until its writer ends (its pipe closed), or those that came by `limit`.
fn drain(lines: &Receiver<String>, limit: Duration) -> Vec<String> {
    let deadline = Instant::now() + limit;
    let mut out = Vec::new();
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match lines.recv_timeout(left) {
            Ok(line) => out.push(line),
            Err(_) => return out,
        }
    }
}

/// Waits until `done()` holds, checking every 10 ms; panics after `limit`, naming `what` it
/// waited for.
pub fn poll_until(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        // A deadline for a hang, not a measure: only a wait that never ends reaches it.
        if start.elapsed() >= limit {
            panic!("waited {limit:?} for {what}");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Waits until no process of `instance` is left.
pub fn wait_until_gone(instance: &str, limit: Duration) {
    poll_until(
        &format!("every process of {instance} to end"),
        limit,
        || processes_of(instance).is_empty(),
    );
}

/// Waits until `path` exists.
pub fn wait_for_file(path: &Path, limit: Duration) {
    poll_until(&path.display().to_string(), limit, || path.exists());
}

/// Waits until `ctl status` of `instance` reports its run `steps` steps into the first
/// episode, or past it.
pub fn wait_for_step(instance: &str, steps: u64, limit: Duration) {
    poll_until(
        &format!("{instance} to run {steps} steps (ctl status)"),
        limit,
        || {
            let out = ctl(instance, &["status"]);
            let text = String::from_utf8_lossy(&out.stdout);
            // "episode E/N  step S  …"
            let mut words = text.split_whitespace();
            let episode = (words.nth(1)).and_then(|w| w.split('/').next()?.parse::<u64>().ok());
            let step = words.nth(1).and_then(|w| w.parse::<u64>().ok());
            matches!((episode, step), (Some(e), Some(s)) if e > 1 || s >= steps)
        },
    );
}

/// Pids of live processes whose command line names `instance`.
pub fn processes_of(instance: &str) -> Vec<u32> {
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        if let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) {
            let args: Vec<&[u8]> = cmdline.split(|b| *b == 0).collect();
            if args.contains(&instance.as_bytes()) {
                pids.push(pid);
            }
        }
    }
    pids
}

impl Drop for Launch {
    fn drop(&mut self) {
        // SAFETY: signalling our own child and processes found by their instance argument.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(3)
            && self.child.try_wait().ok().flatten().is_none()
        {
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        for pid in processes_of(&self.instance) {
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        }
    }
}

/// Kills every process of an instance when dropped (for tests that spawn `launch` themselves).
pub struct Cleanup(pub String);

impl Drop for Cleanup {
    fn drop(&mut self) {
        for pid in processes_of(&self.0) {
            // SAFETY: processes found by their instance argument.
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        }
    }
}

/// `coordinator ctl --instance INSTANCE ARGS…`, run to its end.
pub fn ctl(instance: &str, args: &[&str]) -> std::process::Output {
    Command::new(bin_dir().join("coordinator"))
        .args(["ctl", "--instance", instance])
        .args(args)
        .output()
        .unwrap()
}

pub fn only_run_dir(runs: &Path) -> PathBuf {
    let dirs: Vec<PathBuf> = std::fs::read_dir(runs)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    assert_eq!(
        dirs.len(),
        1,
        "expected one run directory in {}: {dirs:?}",
        runs.display()
    );
    dirs.into_iter().next().unwrap()
}

/// Launches `config` as `name`, waits for a successful end within `limit`, and returns the run
/// directory (the only one in `runs`).
pub fn run_to_end(config: &Path, name: &str, runs: &Path, limit: Duration) -> PathBuf {
    let mut run = Launch::start(config, name, runs);
    let (status, out, err) = run.wait(limit);
    assert!(status.success(), "{name} failed: {out}\n{err}");
    only_run_dir(runs)
}

pub fn csv(path: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    // Booleans (`walk.csv`'s `fell`) read as 1 and 0.
    let value = |v: &str| match v {
        "true" => 1.0,
        "false" => 0.0,
        v => v
            .parse()
            .unwrap_or_else(|e| panic!("{}: `{v}`: {e}", path.display())),
    };
    let rows = lines.map(|l| l.split(',').map(value).collect()).collect();
    (header, rows)
}
