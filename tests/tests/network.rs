//! A run split across two hosts: two network namespaces joined by a veth pair, the simulator,
//! the coordinator and R1–R3 in one, L1–L3 in the other, each part with its own launcher,
//! runtime directory and shared memory, and a bridge between them over Zenoh. Needs root (to
//! create namespaces) and iproute2: ignored otherwise; `scripts/test` runs them as root.

use e2e_tests::{Launch, config, instance, only_run_dir, processes_of, wait_until_gone};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

fn ip(args: &[&str]) {
    let out = Command::new("ip").args(args).output().expect("run ip");
    assert!(
        out.status.success(),
        "ip {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Two namespaces `<name>a` and `<name>b` joined by a veth pair, 10.77.`net`.1 and .2; deleted
/// (with the pair) when dropped, whatever happened.
struct Hosts {
    a: String,
    b: String,
    veth_a: String,
    net: u8,
}

impl Hosts {
    fn create(tag: &str, net: u8) -> Hosts {
        let name = format!("hx{}{tag}", std::process::id() % 100_000);
        let hosts = Hosts {
            a: format!("{name}a"),
            b: format!("{name}b"),
            veth_a: format!("{name}va"),
            net,
        };
        let veth_b = format!("{name}vb");
        ip(&["netns", "add", &hosts.a]);
        ip(&["netns", "add", &hosts.b]);
        ip(&[
            "link",
            "add",
            &hosts.veth_a,
            "type",
            "veth",
            "peer",
            "name",
            &veth_b,
        ]);
        ip(&["link", "set", &hosts.veth_a, "netns", &hosts.a]);
        ip(&["link", "set", &veth_b, "netns", &hosts.b]);
        for (ns, dev, host) in [(&hosts.a, &hosts.veth_a, 1), (&hosts.b, &veth_b, 2)] {
            let addr = format!("10.77.{net}.{host}/24");
            ip(&["-n", ns, "addr", "add", &addr, "dev", dev]);
            ip(&["-n", ns, "link", "set", dev, "up"]);
            ip(&["-n", ns, "link", "set", "lo", "up"]);
        }
        hosts
    }

    fn hub(&self) -> String {
        format!("tcp/10.77.{}.1:7447", self.net)
    }

    /// Cuts the link: host a's end goes down.
    fn cut(&self) {
        ip(&["-n", &self.a, "link", "set", &self.veth_a, "down"]);
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in [&self.a, &self.b] {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
    }
}

/// The stand-up `base` with `changes`, split: L1–L3 on part `host-b`, reaching `hub`.
fn placed(dir: &Path, base: &str, changes: &[(&str, &str)], hub: &str) -> PathBuf {
    let mut all = changes.to_vec();
    let connect = format!("connect = [\"{hub}\"]");
    let listen = format!("listen = \"{hub}\"");
    all.extend([
        ("placement", "host-b = [\"L1\", \"L2\", \"L3\"]"),
        ("network", connect.as_str()),
        ("network", listen.as_str()),
    ]);
    config(dir, "placed.toml", base, &all)
}

/// Both parts' launchers, each in its namespace with a runtime directory of its own (on one
/// machine the hosts would otherwise share /dev/shm and see each other's bus).
fn start_parts(hosts: &Hosts, cfg: &Path, name: &str, tmp: &Path) -> (Launch, Launch) {
    let start = |ns: &str, part: &str| {
        // Created by the launcher (private to the user).
        let runtime = tmp.join(format!("rt-{part}"));
        let env = format!("HEXAPOD_RUNTIME_DIR={}", runtime.display());
        let runs = tmp.join(format!("runs-{part}"));
        let args = [cfg.as_os_str(), "--part".as_ref(), part.as_ref()];
        Launch::start_in(
            &["ip", "netns", "exec", ns, "env", &env],
            &args,
            name,
            &runs,
        )
    };
    // The far part first: it waits for the coordinator's to listen.
    let b = start(&hosts.b, "host-b");
    let a = start(&hosts.a, "main");
    (a, b)
}

/// `coordinator ctl --instance NAME ARGS…` on host `ns` (its part's runtime directory).
fn ctl_on(ns: &str, part: &str, tmp: &Path, name: &str, args: &[&str]) -> String {
    let runtime = format!(
        "HEXAPOD_RUNTIME_DIR={}",
        tmp.join(format!("rt-{part}")).display()
    );
    let out = Command::new("ip")
        .args(["netns", "exec", ns, "env", &runtime])
        .arg(e2e_tests::bin_dir().join("coordinator"))
        .args(["ctl", "--instance", name])
        .args(args)
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "ctl {} on {part}: {said}{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    said
}

fn part_of(run: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(run.join("part.json")).expect("part.json");
    serde_json::from_str(&text).unwrap()
}

#[test]
#[ignore = "needs root and iproute2, for network namespaces (scripts/test runs it as root)"]
fn a_lockstep_training_split_across_two_hosts_learns_exactly_as_on_one() {
    let tmp = tempfile::tempdir().unwrap();
    let changes = [
        ("", "episodes = 3"),
        ("", "seed = 5"),
        ("controller", "policy = \"tripod\""),
        ("controller.ddpg", "warmup_steps = 100"),
    ];
    let one = config(tmp.path(), "one.toml", "stand-up.toml", &changes);
    let runs = tmp.path().join("runs-one");
    let single =
        e2e_tests::run_to_end(&one, &instance("one-host"), &runs, Duration::from_secs(120));

    let hosts = Hosts::create("t", 1);
    let cfg = placed(tmp.path(), "stand-up.toml", &changes, &hosts.hub());
    let name = instance("two-hosts");
    let (mut a, mut b) = start_parts(&hosts, &cfg, &name, tmp.path());
    let (status_a, out_a, err_a) = a.wait(Duration::from_secs(180));
    let (status_b, out_b, err_b) = b.wait(Duration::from_secs(30));
    assert!(status_a.success(), "main: {out_a}\n{err_a}");
    assert!(status_b.success(), "host-b: {out_b}\n{err_b}");
    let run_a = only_run_dir(&tmp.path().join("runs-main"));
    let run_b = only_run_dir(&tmp.path().join("runs-host-b"));
    assert_eq!(
        std::fs::read_to_string(run_a.join("episodes.csv")).unwrap(),
        std::fs::read_to_string(single.join("episodes.csv")).unwrap(),
        "the split run learned differently"
    );
    let (pa, pb) = (part_of(&run_a), part_of(&run_b));
    assert_eq!(pa["part"], "main");
    assert_eq!(
        pa["processes"],
        serde_json::json!(["sim", "R1", "R2", "R3", "coordinator"])
    );
    assert_eq!(pb["part"], "host-b");
    assert_eq!(pb["processes"], serde_json::json!(["L1", "L2", "L3"]));
    assert!(processes_of(&name).is_empty(), "processes left running");
}

#[test]
#[ignore = "needs root and iproute2, for network namespaces (scripts/test runs it as root)"]
fn a_cut_link_or_a_dead_far_process_is_named_by_both_parts_and_stops_everything() {
    let tmp = tempfile::tempdir().unwrap();
    let hosts = Hosts::create("c", 2);
    let cfg = placed(
        tmp.path(),
        "stand-up-scripted.toml",
        &[("", "episodes = 10000")],
        &hosts.hub(),
    );
    let name = instance("cut");
    let (mut a, mut b) = start_parts(&hosts, &cfg, &name, tmp.path());
    a.wait_for_line("episode 2/", Duration::from_secs(60));
    hosts.cut();
    // The lease (network.lease_ms, 1 s) names the lost part: both parts say which.
    let (status_a, _, err_a) = a.wait(Duration::from_secs(30));
    let (status_b, _, err_b) = b.wait(Duration::from_secs(30));
    assert!(!status_a.success() && !status_b.success());
    assert!(err_a.contains("lost part `host-b`"), "main said: {err_a}");
    assert!(err_b.contains("lost part `main`"), "host-b said: {err_b}");
    wait_until_gone(&name, Duration::from_secs(10));

    // With the link back, a far process that dies is named on its host, and its part by the
    // other.
    ip(&["-n", &hosts.a, "link", "set", &hosts.veth_a, "up"]);
    let (mut a, mut b) = start_parts(&hosts, &cfg, &name, tmp.path());
    a.wait_for_line("episode 2/", Duration::from_secs(60));
    let leg = leg_pid(&name, "L2");
    // SAFETY: a process of this test's instance.
    unsafe { libc::kill(leg as i32, libc::SIGKILL) };
    let (status_a, _, err_a) = a.wait(Duration::from_secs(15));
    let (status_b, _, err_b) = b.wait(Duration::from_secs(15));
    assert!(!status_a.success() && !status_b.success());
    assert!(err_b.contains("leg-agent L2"), "host-b said: {err_b}");
    assert!(err_a.contains("lost part `host-b`"), "main said: {err_a}");

    // After both faults the next launch of the instance on both hosts runs to its end.
    let short = placed(
        tmp.path(),
        "stand-up-scripted.toml",
        &[("", "episodes = 1")],
        &hosts.hub(),
    );
    let (mut a, mut b) = start_parts(&hosts, &short, &name, tmp.path());
    let (status_a, out_a, err_a) = a.wait(Duration::from_secs(60));
    let (status_b, _, err_b) = b.wait(Duration::from_secs(30));
    assert!(
        status_a.success(),
        "main after the faults: {out_a}\n{err_a}"
    );
    assert!(status_b.success(), "host-b after the faults: {err_b}");
}

/// The pid of `leg`'s leg-agent of `instance`.
fn leg_pid(instance: &str, leg: &str) -> u32 {
    processes_of(instance)
        .into_iter()
        .find(|pid| {
            let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
            let args: Vec<&[u8]> = cmdline.split(|b| *b == 0).collect();
            args.first().is_some_and(|a| a.ends_with(b"leg-agent"))
                && args.contains(&leg.as_bytes())
        })
        .unwrap_or_else(|| panic!("no leg-agent {leg} of {instance}"))
}

#[test]
#[ignore = "needs root and iproute2, for network namespaces (scripts/test runs it as root)"]
fn a_policy_switch_asked_on_the_far_host_hands_the_networks_across() {
    let tmp = tempfile::tempdir().unwrap();
    let hosts = Hosts::create("s", 3);
    // single-leg: L1 on host-b leads every leg. After the switch to tripod R1, at home, leads
    // one group and starts from the networks L1 handed on, written on host-b.
    let cfg = placed(
        tmp.path(),
        "stand-up.toml",
        &[
            ("", "episodes = 400"),
            ("", "episode_steps = 50"),
            ("", "progress_every = 1"),
            ("controller.ddpg", "warmup_steps = 100"),
        ],
        &hosts.hub(),
    );
    let name = instance("switch");
    let (mut a, mut b) = start_parts(&hosts, &cfg, &name, tmp.path());
    a.wait_for_line("episode 2/", Duration::from_secs(60));
    // The control client works from the far host (its bridge passes requests on).
    let status = ctl_on(&hosts.b, "host-b", tmp.path(), &name, &["status"]);
    assert!(status.contains("/400") && status.contains("L1"), "{status}");
    ctl_on(&hosts.b, "host-b", tmp.path(), &name, &["switch", "tripod"]);
    a.wait_for_line("policy single-leg -> tripod", Duration::from_secs(30));
    // Two episodes under the new policy (R1 took over, or it would have failed by now).
    for _ in 0..2 {
        a.wait_for_line("episode ", Duration::from_secs(60));
    }
    ctl_on(&hosts.a, "main", tmp.path(), &name, &["stop"]);
    let (status_a, out_a, err_a) = a.wait(Duration::from_secs(30));
    let (status_b, _, err_b) = b.wait(Duration::from_secs(30));
    assert!(status_a.success(), "main: {out_a}\n{err_a}");
    assert!(status_b.success(), "host-b: {err_b}");
    let run_a = only_run_dir(&tmp.path().join("runs-main"));
    let text = std::fs::read_to_string(run_a.join("switches.csv")).unwrap();
    let at: u64 = text
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    for runs in ["runs-main", "runs-host-b"] {
        let marker = format!("switches/episode-{at}/group-0/complete");
        let run = only_run_dir(&tmp.path().join(runs));
        assert!(run.join(&marker).is_file(), "{runs}: no {marker}");
    }
}
