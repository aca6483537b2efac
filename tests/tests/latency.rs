//! End-to-end tests of the latency knobs (`[latency.*]`): each launches the real launcher on an
//! instance named for the test; a guard stops every process of the test when it ends.
#![allow(clippy::too_many_lines)]

use e2e_tests::*;
use serde_json::Value;
use std::path::Path;
use std::time::Duration;

const LEGS: [&str; 6] = ["L1", "L2", "L3", "R1", "R2", "R3"];

fn latency_of(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("latency.json")).unwrap()).unwrap()
}

fn sim_leg<'a>(latency: &'a Value, leg: &str) -> &'a Value {
    &latency["sim"]["legs"][leg]
}

fn count(v: &Value, key: &str) -> u64 {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("no `{key}` in {v}"))
}

#[test]
fn lockstep_delays_drops_and_rate_dividers_act_on_their_leg_only() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "knobs.toml",
        "stand-up-scripted.toml",
        &[
            ("", "episodes = 2"),
            ("latency.L1", "command_delay_steps = 3"),
            ("latency.R2", "command_drop = 0.2"),
            ("latency.L3", "rate_divider = 4"),
        ],
    );
    let runs = tmp.path().join("runs");
    let dir = run_to_end(&cfg, &instance("knobs"), &runs, Duration::from_secs(60));
    let latency = latency_of(&dir);
    // 2 episodes of 150 steps: 300 commands applied per leg.
    for leg in LEGS {
        let l = sim_leg(&latency, leg);
        let age = &l["command_age_steps"];
        let expected = if leg == "L1" { 3 } else { 0 };
        assert_eq!(
            (count(age, "p50"), count(age, "max")),
            (expected, expected),
            "{leg}: {l}"
        );
        let misses = count(l, "deadline_misses");
        let dropped = count(l, "dropped");
        match leg {
            "L1" => assert_eq!(misses, 300, "{l}"),
            "R2" => {
                assert!((30..90).contains(&dropped), "{l}");
                assert_eq!(count(l, "applied") + dropped, count(l, "received"), "{l}");
                assert_eq!(misses, dropped, "a lost command misses its step: {l}");
            }
            _ => assert_eq!((misses, dropped), (0, 0), "{leg}: {l}"),
        }
    }
    // L3 decides at steps 0, 4, 8, … of each episode: 38 + 38 decisions, and its servos'
    // targets change at most that often.
    let l3 = &latency["L3"];
    assert_eq!(count(l3, "decisions"), 2 * 38, "{l3}");
    assert!(count(sim_leg(&latency, "L3"), "changed") <= 2 * 38);
    let (l2, l3) = (sim_leg(&latency, "L2"), sim_leg(&latency, "L3"));
    assert!(
        count(l2, "changed") > 2 * count(l3, "changed"),
        "{l2}\n{l3}"
    );
}

#[test]
fn random_knobs_repeat_bit_for_bit_with_the_same_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let knobs = [
        ("", "episodes = 2"),
        ("controller", "policy = \"independent\""),
        ("controller.ddpg", "warmup_steps = 100"),
        ("latency.all", "command_delay_random = \"wifi\""),
        (
            "latency.tripod-a",
            "observation_delay_random = { uniform_steps = [0, 2] }",
        ),
        ("latency.L2", "neighbour_drop = 0.3"),
        ("latency.R1", "neighbour_delay_random = \"wifi\""),
        ("latency.R3", "command_drop = 0.1"),
    ];
    let mut logs = Vec::new();
    for (i, seed) in [1, 1, 2].iter().enumerate() {
        let mut changes = knobs.to_vec();
        let seed_line = format!("seed = {seed}");
        changes.push(("", &seed_line));
        let cfg = config(tmp.path(), &format!("r{i}.toml"), "stand-up.toml", &changes);
        let runs = tmp.path().join(format!("runs{i}"));
        let dir = run_to_end(
            &cfg,
            &instance(&format!("rnd{i}")),
            &runs,
            Duration::from_secs(120),
        );
        let latency = latency_of(&dir);
        let ages: Vec<Value> = LEGS
            .iter()
            .map(|l| sim_leg(&latency, l)["command_age_steps"].clone())
            .collect();
        assert!(count(&latency["L2"], "neighbour_drops") > 0, "{latency}");
        logs.push((std::fs::read(dir.join("steps.csv")).unwrap(), ages));
    }
    assert!(
        logs[0] == logs[1],
        "the same seed and knobs gave another run"
    );
    assert!(logs[0].0 != logs[2].0, "another seed gave the same run");
    let wifi = &logs[0].1[0];
    assert!(count(wifi, "p50") >= 1 && count(wifi, "max") <= 6, "{wifi}");
}

#[test]
fn in_real_time_a_delay_above_the_control_period_makes_that_leg_miss_its_deadlines() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = config(
        tmp.path(),
        "rt.toml",
        "stand-up-scripted.toml",
        &[
            ("", "episodes = 1"),
            ("", "episode_steps = 100"),
            ("stepping", "mode = \"real-time\""),
            ("latency.R2", "command_delay_ms = 30.0"),
        ],
    );
    let runs = tmp.path().join("runs");
    let dir = run_to_end(&cfg, &instance("rtlate"), &runs, Duration::from_secs(60));
    let latency = latency_of(&dir);
    let steps = 100;
    for leg in LEGS {
        let l = sim_leg(&latency, leg);
        let misses = count(l, "deadline_misses");
        if leg == "R2" {
            // 30 ms is a floor under any load: past every 20-ms deadline, applied a step or
            // more after the state it answers.
            assert!(misses >= steps - 2, "{leg}: {l}");
            assert!(count(&l["command_age_steps"], "p50") >= 1, "{l}");
        } else {
            // The others' commands are applied (how late, on this machine, is the study's).
            assert!(count(l, "applied") > 0, "{leg}: {l}");
        }
    }
}

/// The CPUs a process may run on, as the kernel lists them (`0-1`, `1`).
fn allowed_cpus(pid: u64) -> String {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .unwrap()
        .trim()
        .to_string()
}

#[test]
fn ctl_top_once_json_reports_all_eight_processes_placed_as_configured() {
    let tmp = tempfile::tempdir().unwrap();
    let last_cpu = std::thread::available_parallelism().map_or(1, usize::from) - 1;
    let cpus = format!("cpus = [{last_cpu}]");
    let cfg = config(
        tmp.path(),
        "top.toml",
        "stand-up-scripted.toml",
        &[
            ("", "episodes = 10000"),
            ("latency.sim", "cpus = [0]"),
            ("latency.R3", &cpus),
        ],
    );
    let name = instance("top");
    let run = Launch::start(&cfg, &name, &tmp.path().join("runs"));
    run.wait_for_line("all 8 processes ready", Duration::from_secs(30));
    // Past the coordinator's first window: a snapshot with every process's rate in it.
    let mut snapshot = Value::Null;
    poll_until(
        "a `ctl top` snapshot with a rate for every process",
        Duration::from_secs(30),
        || {
            let out = ctl(&name, &["top", "--once", "--json", "--interval-ms", "300"]);
            assert!(
                out.status.success(),
                "{}",
                String::from_utf8_lossy(&out.stderr)
            );
            snapshot = serde_json::from_slice(&out.stdout).unwrap();
            (snapshot["processes"].as_array()).is_some_and(|ps| {
                ps.len() == 8
                    && ps
                        .iter()
                        .all(|p| p["rate_hz"].as_f64().is_some_and(|r| r > 0.0))
            })
        },
    );
    let processes = snapshot["processes"].as_array().unwrap();
    let names: Vec<&str> = processes
        .iter()
        .map(|p| p["name"].as_str().unwrap())
        .collect();
    let mut expected = vec!["sim-server".to_string(), "coordinator".to_string()];
    expected.extend(LEGS.iter().map(|l| format!("leg-agent {l}")));
    for e in &expected {
        assert!(names.contains(&e.as_str()), "{e} missing in {names:?}");
    }
    assert_eq!(processes.len(), 8, "{names:?}");
    for p in processes {
        assert!(p["rss_mib"].as_f64().unwrap() > 1.0, "{p}");
        assert!(p["cpu_percent"].as_f64().unwrap() >= 0.0, "{p}");
        assert!(
            p["rate_hz"].as_f64().unwrap() > 0.0,
            "a scripted run steps: {p}"
        );
    }
    let sim = processes
        .iter()
        .find(|p| p["name"] == "sim-server")
        .unwrap();
    assert!(
        sim["cpu_percent"].as_f64().unwrap() > 0.0,
        "the sim works: {sim}"
    );
    let pid = |name: &str| {
        let p = processes.iter().find(|p| p["name"] == name).unwrap();
        p["pid"].as_u64().unwrap()
    };
    assert_eq!(allowed_cpus(pid("sim-server")), "0");
    assert_eq!(allowed_cpus(pid("leg-agent R3")), last_cpu.to_string());
    let table = ctl(&name, &["top", "--once", "--interval-ms", "100"]);
    let text = String::from_utf8_lossy(&table.stdout);
    assert!(
        text.contains("leg-agent R3") && text.contains("p99 µs"),
        "{text}"
    );
}
