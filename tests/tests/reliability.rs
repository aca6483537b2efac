//! What a crash, a hang or another user does to a run: kills during start-up, stopped
//! processes, a killed launcher, and a second local user. Each test launches the real
//! processes under its own instance names and stops all of them when it ends.

use bus::instance::{self, ProcessState};
use e2e_tests::*;
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

/// The pids named in a run directory's `processes.json`, once the launcher has written it.
fn pids_of_run(runs: &Path) -> Option<serde_json::Map<String, serde_json::Value>> {
    let dir = std::fs::read_dir(runs).ok()?.flatten().next()?.path();
    let text = std::fs::read_to_string(dir.join("processes.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// A small deterministic generator for the trials' kill times and victims.
struct Lcg(u64);

impl Lcg {
    fn below(&mut self, n: u64) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 33) % n
    }
}

#[test]
fn a_process_killed_during_start_up_never_wedges_the_next_launch() {
    let tmp = tempfile::tempdir().unwrap();
    let short = config(
        tmp.path(),
        "short.toml",
        "stand-up-scripted.toml",
        &[("", "episodes = 1"), ("", "episode_steps = 20")],
    );
    let name = instance("startup-kill");
    let _cleanup = Cleanup(name.clone());
    let mut rng = Lcg(20261214);
    let mut killed = Vec::new();
    for trial in 0..20 {
        let runs = tmp.path().join(format!("killed-{trial}"));
        let mut run = Launch::start(&short, &name, &runs);
        let delay = Duration::from_millis(20 + rng.below(181));
        std::thread::sleep(delay);
        // The launcher or any process it has started by now (on a busy machine the launcher
        // itself may not have been exec'd yet: wait for it).
        let mut candidates = processes_of(&name);
        let asked = std::time::Instant::now();
        while candidates.is_empty() && asked.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(5));
            candidates = processes_of(&name);
        }
        assert!(
            !candidates.is_empty(),
            "trial {trial}: the launcher never started"
        );
        candidates.sort_unstable();
        let victim = candidates[rng.below(candidates.len() as u64) as usize];
        // SAFETY: a process of this test's instance.
        unsafe { libc::kill(victim as i32, libc::SIGKILL) };
        let _ = run.wait(Duration::from_secs(20));
        drop(run);
        if let Ok(token) = instance::token(&instance::runtime_dir().unwrap(), &name) {
            killed.push(token);
        }

        let mut again = Launch::start(&short, &name, &tmp.path().join(format!("next-{trial}")));
        let (status, out, err) = again.wait(Duration::from_secs(30));
        assert!(
            status.success(),
            "trial {trial}: killed pid {victim} after {delay:?}; the next launch failed:\n{out}\n{err}"
        );
        assert!(out.contains("all 8 processes ready"), "{out}");
    }
    let dir = instance::runtime_dir().unwrap();
    assert!(
        instance::token(&dir, &name).is_err(),
        "the instance's files outlived its last launch"
    );
    assert!(!instance::is_running(&name).unwrap());
    // Nothing of a killed launch is left either, node directories included.
    for token in &killed {
        let left = instance::files_of(&dir, token);
        assert!(left.is_empty(), "token {token}: {left:?}");
    }
}

#[test]
fn a_stopped_process_is_named_as_the_one_that_hung_whichever_it_is() {
    let tmp = tempfile::tempdir().unwrap();
    let long = config(
        tmp.path(),
        "long.toml",
        "stand-up-scripted.toml",
        &[("", "episodes = 10000"), ("stepping", "timeout_ms = 500")],
    );
    for who in ["sim-server", "coordinator", "leg-agent R2"] {
        let name = instance(&format!("hang-{}", who.replace(' ', "-")));
        let runs = tmp.path().join(&name);
        let mut run = Launch::start(&long, &name, &runs);
        run.wait_for_line("episode 1/", Duration::from_secs(30));
        let pid = pids_of_run(&runs).unwrap()[who].as_u64().unwrap() as u32;
        // SAFETY: a process of this test's instance.
        unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
        poll_until(
            &format!("{who} to be stopped"),
            Duration::from_secs(10),
            || instance::process_state(pid) == ProcessState::Stopped,
        );
        let (status, _, err) = run.wait(Duration::from_secs(10));
        assert_eq!(status.code(), Some(1), "{who}: {err}");
        assert!(
            err.contains(&format!("{who} (pid {pid}) hung")),
            "{who} stopped, but the launcher said:\n{err}"
        );
        wait_until_gone(&name, Duration::from_secs(10));
    }
}

#[test]
fn a_killed_launcher_leaves_merged_latencies_and_a_clean_instance() {
    let tmp = tempfile::tempdir().unwrap();
    let long = endless_config(tmp.path());
    let name = instance("launcher-kill");
    let runs = tmp.path().join("runs");
    let mut run = Launch::start(&long, &name, &runs);
    run.wait_for_line("episode 2/", Duration::from_secs(30));
    run.child.kill().unwrap();
    run.child.wait().unwrap();
    // Its processes follow it (they get SIGTERM when their parent dies) and write their logs.
    wait_until_gone(&name, Duration::from_secs(5));
    let dir = only_run_dir(&runs);
    let latency: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("latency.json")).unwrap()).unwrap();
    for process in ["sim", "L1", "L2", "L3", "R1", "R2", "R3"] {
        assert!(
            latency.get(process).is_some(),
            "{process} missing: {latency}"
        );
    }

    let short = config(
        tmp.path(),
        "short.toml",
        "stand-up-scripted.toml",
        &[("", "episodes = 1")],
    );
    let mut again = Launch::start(&short, &name, &tmp.path().join("again"));
    let (status, out, err) = again.wait(Duration::from_secs(30));
    assert!(status.success(), "{out}\n{err}");
}

/// `sh -c script` as the unprivileged user `nobody` (uid 65534).
fn as_nobody(script: &str) -> std::process::Output {
    let mut command = Command::new("sh");
    command.args(["-c", script]);
    // SAFETY: setgroups, setgid and setuid are async-signal-safe.
    unsafe {
        command.pre_exec(|| {
            if libc::setgroups(0, std::ptr::null()) != 0
                || libc::setgid(65534) != 0
                || libc::setuid(65534) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    command.output().unwrap()
}

#[test]
#[ignore = "needs root, to act as a second user (scripts/test runs it as root)"]
fn another_user_can_neither_read_nor_break_nor_squat_a_run() {
    let tmp = tempfile::tempdir().unwrap();
    let long = endless_config(tmp.path());
    let name = instance("other-user");
    let run = Launch::start(&long, &name, &tmp.path().join("runs"));
    run.wait_for_line("episode 1/", Duration::from_secs(30));
    let dir = instance::runtime_dir().unwrap();
    let token = instance::token(&dir, &name).unwrap();
    let files = instance::files_of(&dir, &token);
    let shared_memory: Vec<_> = files
        .iter()
        .filter(|f| f.starts_with(instance::SHM_DIR))
        .collect();
    assert!(shared_memory.len() > 10, "{files:?}");

    // Read: neither the runtime directory (service names, the token) nor the shared memory.
    let listing = as_nobody(&format!("ls {}", dir.display()));
    assert!(
        !listing.status.success(),
        "nobody listed the runtime directory"
    );
    for f in &shared_memory {
        let read = as_nobody(&format!("cat {} > /dev/null", f.display()));
        assert!(!read.status.success(), "nobody read {}", f.display());
        // Break: no file of the run can be written, truncated or removed.
        let write = as_nobody(&format!(
            "echo x > {0} || truncate -s 0 {0} || rm -f {0}",
            f.display()
        ));
        assert!(!write.status.success(), "nobody changed {}", f.display());
        assert!(f.exists(), "{} was removed", f.display());
    }
    let status = ctl(&name, &["status"]);
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );

    // Squat: a runtime directory another user made first is refused, naming it.
    let enter = std::os::unix::fs::PermissionsExt::from_mode(0o755);
    std::fs::set_permissions(tmp.path(), enter).unwrap();
    let squat = tmp.path().join("squat");
    std::fs::create_dir(&squat).unwrap();
    std::fs::set_permissions(&squat, std::os::unix::fs::PermissionsExt::from_mode(0o777)).unwrap();
    let planted = squat.join("rt");
    let made = as_nobody(&format!("mkdir -m 700 {}", planted.display()));
    assert!(made.status.success());
    build_binaries();
    let out = Command::new(bin_dir().join("launch"))
        .arg(&long)
        .args(["--instance", &instance("squatted"), "--runs-dir"])
        .arg(tmp.path().join("squatted-runs"))
        .env(instance::RUNTIME_DIR_VAR, &planted)
        .current_dir(workspace())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&planted.display().to_string()) && err.contains("owned by uid 65534"),
        "{err}"
    );
    assert!(processes_of(&instance("squatted")).is_empty());
}

/// Busy loops at nice 0 (as a build beside a training), killed when dropped.
struct Load(Vec<std::process::Child>);

impl Load {
    fn start(n: usize) -> Load {
        Load(
            (0..n)
                .map(|_| {
                    Command::new("sh")
                        .args(["-c", "while :; do :; done"])
                        .spawn()
                        .unwrap()
                })
                .collect(),
        )
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Every file of a finished DDPG run that must not depend on timing: the episodes and the
/// weights each leg acted with.
fn learned(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files = vec!["episodes.csv".to_string()];
    files.extend(["L1", "L2", "L3", "R1", "R2", "R3"].map(|l| format!("policy-{l}.json")));
    files
        .into_iter()
        .map(|f| {
            let bytes = std::fs::read(dir.join(&f)).unwrap();
            (f, bytes)
        })
        .collect()
}

#[test]
fn a_training_beside_two_busy_loops_finishes_and_learns_what_it_learns_alone() {
    let tmp = tempfile::tempdir().unwrap();
    // Tripod: at every weight-sync step the members wait for their leader's snapshot, which
    // waits for the leader's learner thread (nice 19).
    let cfg = config(
        tmp.path(),
        "tripod.toml",
        "stand-up.toml",
        &[
            ("", "episodes = 4"),
            ("controller", "policy = \"tripod\""),
            ("controller.ddpg", "warmup_steps = 100"),
        ],
    );
    let mut runs = Vec::new();
    for loaded in [false, true] {
        let _load = loaded.then(|| Load::start(2));
        let name = instance(&format!("load-{loaded}"));
        let dir = run_to_end(
            &cfg,
            &name,
            &tmp.path().join(format!("runs-{loaded}")),
            Duration::from_secs(300),
        );
        runs.push(learned(&dir));
    }
    for ((file, alone), (_, loaded)) in runs[0].iter().zip(&runs[1]) {
        assert!(alone == loaded, "{file} differs under load");
    }
}

#[test]
fn a_launch_killed_as_a_whole_leaves_no_file_once_another_launch_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let name = instance("group-kill");
    let _cleanup = Cleanup(name.clone());
    let run = Launch::start(&endless_config(tmp.path()), &name, &tmp.path().join("runs"));
    run.wait_for_line("episode 1/", Duration::from_secs(30));
    let dir = instance::runtime_dir().unwrap();
    let token = instance::token(&dir, &name).unwrap();
    let files = instance::files_of(&dir, &token);
    assert!(files.len() > 50, "{files:?}");
    // As `kill -9 -PGID` or the OOM killer: all at once, nobody gets to clean up.
    let pids = processes_of(&name);
    assert!(pids.len() >= 9, "{pids:?}");
    for sig in [libc::SIGSTOP, libc::SIGKILL] {
        for &pid in &pids {
            // SAFETY: processes of this test's instance.
            unsafe { libc::kill(pid as i32, sig) };
        }
    }
    wait_until_gone(&name, Duration::from_secs(5));
    drop(run);
    let left = instance::files_of(&dir, &token).len();
    assert!(
        left > 50,
        "a whole-group kill left {left} files, expected all of them"
    );

    let short = config(
        tmp.path(),
        "short.toml",
        "stand-up-scripted.toml",
        &[("", "episodes = 1"), ("", "episode_steps = 20")],
    );
    let other = instance("after-group-kill");
    let mut next = Launch::start(&short, &other, &tmp.path().join("next"));
    let (status, out, err) = next.wait(Duration::from_secs(30));
    assert!(status.success(), "{out}\n{err}");
    assert!(out.contains("clean: removed"), "{out}");
    let left = instance::files_of(&dir, &token);
    assert!(
        left.is_empty(),
        "{} files of the killed launch left: {left:?}",
        left.len()
    );
    assert!(instance::token(&dir, &name).is_err(), "its token is left");
    assert!(
        !dir.join(format!("{name}.lock")).exists(),
        "its lock is left"
    );
}

#[test]
fn a_step_held_up_for_seconds_is_waited_for_and_said_then_the_run_finishes() {
    let tmp = tempfile::tempdir().unwrap();
    // The launcher names a stopped process after `timeout_ms`; here it is held up for 7 s,
    // longer than the legs and the coordinator wait before they look whether the simulator
    // still runs (5 s), and the run must go on.
    let cfg = config(
        tmp.path(),
        "slow.toml",
        "stand-up-scripted.toml",
        &[
            ("", "episodes = 20"),
            ("stepping", "timeout_ms = 30000"),
            ("stepping", "slow_warning_s = 2.0"),
        ],
    );
    let name = instance("held-up");
    let runs = tmp.path().join("runs");
    let mut run = Launch::start(&cfg, &name, &runs);
    run.wait_for_line("episode 1/", Duration::from_secs(30));
    let pid = pids_of_run(&runs).unwrap()["leg-agent L2"]
        .as_u64()
        .unwrap() as u32;
    // SAFETY: a process of this test's instance.
    unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_secs(7));
    unsafe { libc::kill(pid as i32, libc::SIGCONT) };
    let (status, out, err) = run.wait(Duration::from_secs(60));
    assert!(status.success(), "{out}\n{err}");
    let said: Vec<&str> = err
        .lines()
        .filter(|l| l.contains("sim-server: lockstep still waiting for leg-agent L2 (command)"))
        .collect();
    assert!(said.len() >= 2, "{err}");
    assert!(said[0].contains("leg-agent L2 STOPPED"), "{}", said[0]);
}
