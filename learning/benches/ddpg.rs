//! `cargo bench -p learning --bench ddpg`: µs per DDPG update (batch 64 and 256, hidden 64; and
//! the centralized controller's shape), per update of DDPG, TD3 and CrossQ at the same width
//! in the walk's shape (a tripod leg: 19 features, 3 actions, batch 128, hidden 64), and per
//! actor forward of the control loop's policy, one thread. Prints a table and writes
//! `target/ddpg-bench.json`.
#![allow(clippy::too_many_lines)]

use learning::{Agent, DdpgConfig, TransitionRef};
use shared::ddpg_config::Algorithm;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median µs of one update of an agent of `config` with `obs_dim` features and `act_dim`
/// actions, on a buffer of 2 000 transitions, after 20 updates of warm-up (7 runs of 100).
fn update_us(config: DdpgConfig, obs_dim: usize, act_dim: usize) -> f64 {
    let mut agent = Agent::new(config, obs_dim, act_dim, 1);
    let obs: Vec<f32> = (0..obs_dim).map(|i| i as f32 / obs_dim as f32).collect();
    for k in 0..2000 {
        let a: Vec<f32> = (0..act_dim).map(|j| ((k + j) % 7) as f32 / 7.0).collect();
        agent.replay.push(TransitionRef {
            obs: &obs,
            action: &a,
            reward: 0.1,
            next_obs: &obs,
            terminal: false,
        });
    }
    for _ in 0..20 {
        agent.update();
    }
    let reps: Vec<f64> = (0..7)
        .map(|_| {
            let n = 100;
            let start = Instant::now();
            for _ in 0..n {
                agent.update();
            }
            start.elapsed().as_secs_f64() * 1e6 / n as f64
        })
        .collect();
    median(reps)
}

fn main() {
    let (obs_dim, act_dim) = (16, 3);
    let mut results = Vec::new();
    // The per-leg shapes, and the centralized controller's (39 observations, 18 actions).
    for (obs_dim, act_dim, batch) in [(16, 3, 64usize), (16, 3, 256), (39, 18, 64)] {
        let config = DdpgConfig {
            hidden: 64,
            batch_size: batch,
            buffer_capacity: 10_000,
            warmup_steps: 0,
            ..DdpgConfig::default()
        };
        results.push((
            format!("update, obs {obs_dim}, act {act_dim}, batch {batch}"),
            update_us(config, obs_dim, act_dim),
        ));
    }
    // The learners side by side at one width: what an update costs each (TD3 and CrossQ update
    // the actor every other critic update, so theirs is an average).
    for algorithm in [Algorithm::Ddpg, Algorithm::Td3, Algorithm::CrossQ] {
        let config = DdpgConfig {
            algorithm,
            hidden: 64,
            batch_size: 128,
            buffer_capacity: 10_000,
            warmup_steps: 0,
            ..DdpgConfig::default()
        };
        results.push((
            format!("update, {algorithm:?}, obs 19, act 3, batch 128, hidden 64"),
            update_us(config, 19, 3),
        ));
    }
    let mut agent = Agent::new(DdpgConfig::default(), obs_dim, act_dim, 1);
    let obs = vec![0.1f32; obs_dim];
    let mut action = [0.0f32; 3];
    let reps: Vec<f64> = (0..7)
        .map(|_| {
            let n = 100_000;
            let start = Instant::now();
            for _ in 0..n {
                agent.act(std::hint::black_box(&obs), &mut action, false);
            }
            start.elapsed().as_secs_f64() * 1e6 / n as f64
        })
        .collect();
    results.push(("actor forward (control loop)".into(), median(reps)));

    println!(
        "DDPG, hidden 64 × 2, one thread (median of 7); forward: obs {obs_dim}, act {act_dim}"
    );
    for (name, us) in &results {
        println!("{name:<40} {us:>9.2} µs");
    }
    let json: serde_json::Value = results
        .iter()
        .map(|(n, us)| (n.clone(), serde_json::json!(us)))
        .collect::<serde_json::Map<_, _>>()
        .into();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/ddpg-bench.json");
    std::fs::write(&path, serde_json::to_string_pretty(&json).unwrap()).unwrap();
    println!("written {}", path.display());
}
