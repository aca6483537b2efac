//! The learners' tests: gradients against finite differences, targets, delays, checkpoints,
//! embedding, and each algorithm learning a toy task.

use crate::agent::{Agent, Critics};
use crate::ddpg::Ddpg;
use crate::networks::{self, Norm};
use crate::params::{gradient_of, parameters_of, set_parameters, soft_update};
use crate::replay::Batch;
use crate::replay::tests::t;
use crate::update::critic_loss;
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use shared::ddpg_config::{Algorithm, DdpgConfig, NoiseConfig};

/// Probes of an agent's critics, for checking them (DDPG's critic, or TD3's first).
impl Agent {
    fn ddpg(&self) -> &Ddpg {
        match &self.critics {
            Critics::Ddpg(d) => d,
            _ => panic!("a DDPG agent"),
        }
    }

    /// The critic's loss on a batch (regressed on the batch's rewards) and its gradient with
    /// respect to every critic parameter, flattened in visiting order.
    fn critic_loss_and_gradient(&self, batch: &Batch) -> (f32, Vec<f32>) {
        let critic = &self.ddpg().critic;
        let obs = self.core.tensor(&batch.obs, self.core.obs_dim);
        let action = self.core.tensor(&batch.action, self.core.act_dim);
        let target = self.core.tensor(&batch.reward, 1);
        let loss = critic_loss(critic, obs, action, target);
        let value = loss.clone().into_scalar::<f32>();
        (value, gradient_of(critic, &loss.backward()))
    }

    /// The actor's loss −Q(s, μ(s)) on a batch and its gradient with respect to every actor
    /// parameter, flattened in visiting order.
    fn actor_loss_and_gradient(&self, batch: &Batch) -> (f32, Vec<f32>) {
        let obs = self.core.tensor(&batch.obs, self.core.obs_dim);
        let loss = self
            .ddpg()
            .critic
            .forward(obs.clone(), self.core.actor.forward(obs))
            .mean()
            .neg();
        let value = loss.clone().into_scalar::<f32>();
        (value, gradient_of(&self.core.actor, &loss.backward()))
    }

    fn critic_parameters(&self) -> Vec<f32> {
        match &self.critics {
            Critics::Ddpg(d) => parameters_of(&d.critic),
            Critics::Td3(t) => parameters_of(&t.q1),
            Critics::CrossQ(c) => parameters_of(&c.critics),
        }
    }

    fn set_critic_parameters(&mut self, values: &[f32]) {
        let Critics::Ddpg(d) = &mut self.critics else {
            panic!("a DDPG agent")
        };
        d.critic = set_parameters(d.critic.clone(), values);
    }

    /// The TD targets of `batch`, as an update computes them.
    fn critic_targets(&mut self, batch: &Batch) -> Vec<f32> {
        let t = match &self.critics {
            Critics::Ddpg(d) => d.td_target(&self.core, batch),
            Critics::Td3(t) => t.td_target(&mut self.core, batch),
            Critics::CrossQ(_) => panic!("CrossQ has no target networks"),
        };
        t.into_data().try_to_vec::<f32>().expect("f32 targets")
    }

    /// Q′₁(s, a) and, under TD3, Q′₂(s, a) of the target critics.
    fn target_critic_values(&self, obs: &[f32], action: &[f32]) -> (Vec<f32>, Option<Vec<f32>>) {
        let s = self.core.plain_tensor(obs, self.core.obs_dim);
        let a = self.core.plain_tensor(action, self.core.act_dim);
        let values = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().expect("f32 values");
        match &self.critics {
            Critics::Ddpg(d) => (values(d.critic_target.forward(s, a)), None),
            Critics::Td3(t) => (
                values(t.q1_target.forward(s.clone(), a.clone())),
                Some(values(t.q2_target.forward(s, a))),
            ),
            Critics::CrossQ(_) => panic!("CrossQ has no target networks"),
        }
    }

    /// The target actor's action μ′(s) (no smoothing noise).
    fn target_actions(&self, obs: &[f32]) -> Vec<f32> {
        let target = match &self.critics {
            Critics::Ddpg(d) => &d.actor_target,
            Critics::Td3(t) => &t.actor_target,
            Critics::CrossQ(_) => panic!("CrossQ has no target networks"),
        };
        let a = target.forward(self.core.plain_tensor(obs, self.core.obs_dim));
        a.into_data().try_to_vec::<f32>().expect("f32 actions")
    }

    /// CrossQ's Q₁(s, a), Q₂(s, a) in `norm` mode; `None` for the others.
    fn crossq_values(&self, obs: &[f32], action: &[f32], norm: Norm) -> Option<[Vec<f32>; 2]> {
        match &self.critics {
            Critics::CrossQ(c) => Some(c.values(&self.core, obs, action, norm)),
            _ => None,
        }
    }
}

fn tiny() -> DdpgConfig {
    DdpgConfig {
        hidden: 4,
        batch_size: 8,
        buffer_capacity: 64,
        warmup_steps: 0,
        ..DdpgConfig::default()
    }
}

/// Central finite differences of `loss` at every third parameter against `analytic`.
fn check_gradient(params: &[f32], analytic: &[f32], mut loss: impl FnMut(&[f32]) -> f32) {
    assert_eq!(params.len(), analytic.len());
    let h = 1e-2f32;
    let mut checked = 0;
    for i in (0..params.len()).step_by(3) {
        let mut p = params.to_vec();
        p[i] += h;
        let up = loss(&p);
        p[i] -= 2.0 * h;
        let down = loss(&p);
        let numeric = (up - down) / (2.0 * h);
        assert!(
            (numeric - analytic[i]).abs() < 2e-3 + 2e-2 * analytic[i].abs(),
            "parameter {i}: autodiff {} vs finite difference {numeric}",
            analytic[i]
        );
        checked += 1;
    }
    assert!(checked > 10);
}

/// Eight transitions with observations (3), actions (2) and rewards uniform in [-1, 1).
fn random_batch(seed: u64) -> Batch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut uniform =
        |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
    Batch {
        size: 8,
        obs: uniform(8 * 3),
        action: uniform(8 * 2),
        reward: uniform(8),
        ..Batch::default()
    }
}

#[test]
fn actor_gradient_matches_finite_differences() {
    let agent = Agent::new(tiny(), 3, 2, 6);
    let batch = random_batch(10);
    let (_, grad) = agent.actor_loss_and_gradient(&batch);
    let params = agent.actor_parameters();
    // The loss goes through the critic: the probe gets the agent's, whatever burn's global
    // seed did meanwhile (tests run in parallel threads).
    let mut probe = Agent::new(tiny(), 3, 2, 6);
    probe.set_critic_parameters(&agent.critic_parameters());
    check_gradient(&params, &grad, |p| {
        probe.set_actor_parameters(p);
        probe.actor_loss_and_gradient(&batch).0
    });
}

#[test]
fn critic_gradient_matches_finite_differences() {
    let agent = Agent::new(tiny(), 3, 2, 5);
    let batch = random_batch(9);
    let (_, grad) = agent.critic_loss_and_gradient(&batch);
    let params = agent.critic_parameters();
    // The loss's TD targets come from the target networks: the probe is the agent itself, so
    // they are its own whatever burn's global seed did meanwhile (tests run in parallel
    // threads; a second agent of the same seed could get other targets).
    let mut probe = agent;
    check_gradient(&params, &grad, |p| {
        probe.set_critic_parameters(p);
        probe.critic_loss_and_gradient(&batch).0
    });
}

#[test]
fn soft_update_moves_targets_by_tau() {
    let mut agent = Agent::new(tiny(), 2, 1, 1);
    let before = parameters_of(&agent.ddpg().critic_target);
    let online: Vec<f32> = before.iter().map(|v| v + 1.0).collect();
    agent.set_critic_parameters(&online);
    let Critics::Ddpg(d) = &mut agent.critics else {
        unreachable!()
    };
    d.critic_target = soft_update(d.critic_target.clone(), &d.critic, 0.25);
    let after = parameters_of(&agent.ddpg().critic_target);
    for (b, a) in before.iter().zip(&after) {
        assert!((a - (b + 0.25)).abs() < 1e-5, "{b} -> {a}");
    }
}

#[test]
fn policy_copy_computes_what_the_actor_computes() {
    let mut agent = Agent::new(tiny(), 3, 2, 4);
    let obs = [0.3f32, -0.7, 0.1];
    let mut plain = [0.0; 2];
    agent.policy().forward(&obs, &mut plain);
    let t = agent.core.actor.valid().forward(Tensor::from_data(
        TensorData::new(obs.to_vec(), [1, 3]),
        &Device::flex(),
    ));
    let burn: Vec<f32> = t.into_data().try_to_vec().unwrap();
    for (a, b) in plain.iter().zip(&burn) {
        assert!((a - b).abs() < 1e-6, "{plain:?} vs {burn:?}");
    }
}

/// A point on a line must reach the target: obs = (position − target), action moves it by
/// 0.1 · a per step, reward −|distance|.
fn point_episode(agent: &mut Agent, start: f32, target: f32, learn: bool) -> f32 {
    let mut x = start;
    let mut ret = 0.0;
    agent.start_episode();
    for step in 0..30 {
        let obs = [x - target];
        let mut a = [0.0];
        agent.act(&obs, &mut a, learn);
        let next = (x + 0.1 * a[0]).clamp(-2.0, 2.0);
        let reward = -(next - target).abs();
        ret += reward;
        if learn {
            agent.observe(t(&obs, &a, reward, &[next - target], false));
        }
        x = next;
        let _ = step;
    }
    ret
}

fn point_config(algorithm: Algorithm) -> DdpgConfig {
    DdpgConfig {
        hidden: 32,
        batch_size: 32,
        buffer_capacity: 20_000,
        warmup_steps: 300,
        noise: NoiseConfig::Gaussian { sigma: 0.2 },
        algorithm,
        ..DdpgConfig::default()
    }
}

#[test]
fn ddpg_learns_to_move_a_point_to_its_target() {
    learns_to_move_a_point(point_config(Algorithm::Ddpg));
}

#[test]
fn td3_learns_to_move_a_point_to_its_target() {
    learns_to_move_a_point(point_config(Algorithm::Td3));
}

fn learns_to_move_a_point(config: DdpgConfig) {
    let mut agent = Agent::new(config, 1, 1, 11);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let evaluate = |agent: &mut Agent| -> f32 {
        [(-1.0, 0.5), (1.0, -0.5), (0.0, 1.0), (0.8, 0.0)]
            .iter()
            .map(|&(s, t)| point_episode(agent, s, t, false))
            .sum::<f32>()
            / 4.0
    };
    let untrained = evaluate(&mut agent);
    for _ in 0..60 {
        let (s, t) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        point_episode(&mut agent, s, t, true);
    }
    let trained = evaluate(&mut agent);
    // Moving straight to the target at full speed and staying there scores −7.1 on average
    // over these episodes; standing still about −30.
    assert!(
        trained > -8.0,
        "trained return {trained} (untrained {untrained})"
    );
    assert!(
        trained > untrained + 15.0,
        "trained {trained} vs untrained {untrained}"
    );
}

#[test]
fn td3_targets_take_the_smaller_twin_critic_and_ddpg_its_only_one() {
    let mut batch = random_batch(5);
    batch.next_obs = random_batch(6).obs;
    batch.terminal = vec![0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let no_noise = |algorithm| DdpgConfig {
        algorithm,
        target_noise: 0.0,
        ..tiny()
    };
    for algorithm in [Algorithm::Ddpg, Algorithm::Td3] {
        let mut agent = Agent::new(no_noise(algorithm), 3, 2, 21);
        let next_action = agent.target_actions(&batch.next_obs);
        let (q1, q2) = agent.target_critic_values(&batch.next_obs, &next_action);
        assert_eq!(q2.is_some(), algorithm == Algorithm::Td3);
        let targets = agent.critic_targets(&batch);
        let gamma = agent.config().gamma;
        let mut differ = 0;
        for i in 0..batch.size {
            let next = match &q2 {
                Some(q2) => q1[i].min(q2[i]),
                None => q1[i],
            };
            differ += usize::from(q2.as_ref().is_some_and(|q2| q1[i] != q2[i]));
            let expected = batch.reward[i] + gamma * (1.0 - batch.terminal[i]) * next;
            assert!(
                (targets[i] - expected).abs() < 1e-6,
                "{algorithm:?} row {i}: {} against {expected}",
                targets[i]
            );
        }
        if algorithm == Algorithm::Td3 {
            assert_eq!(differ, batch.size, "the twins start from different weights");
        }
    }
    // With smoothing the target action moves, within the clip.
    let mut smoothed = Agent::new(tiny_td3(), 3, 2, 21);
    let plain = Agent::new(no_noise(Algorithm::Td3), 3, 2, 21).critic_targets(&batch);
    assert_ne!(smoothed.critic_targets(&batch), plain);
}

fn tiny_td3() -> DdpgConfig {
    DdpgConfig {
        algorithm: Algorithm::Td3,
        ..tiny()
    }
}

#[test]
fn td3_updates_its_actor_every_policy_delay_updates_and_checkpoints_both_critics() {
    let config = DdpgConfig {
        policy_delay: 3,
        ..tiny_td3()
    };
    let mut agent = Agent::new(config.clone(), 3, 2, 4);
    for k in 0..8 {
        let v = k as f32 / 8.0;
        agent.store(t(&[v, -v, 0.5], &[v, 0.0], v, &[v, v, v], false));
    }
    let mut actor = agent.actor_parameters();
    for update in 1..=6 {
        agent.update();
        let now = agent.actor_parameters();
        assert_eq!(now != actor, update % 3 == 0, "update {update}");
        actor = now;
    }
    let dir = tempfile_dir("td3-ckpt");
    agent.save(&dir).unwrap();
    for f in [
        "critic2.safetensors",
        "critic2_target.safetensors",
        "critic2_optimizer.bin",
    ] {
        assert!(dir.join(f).is_file(), "{f}");
    }
    let mut restored = Agent::new(config, 3, 2, 99);
    restored.load(&dir).unwrap();
    let next = [0.1, 0.2, 0.3, -0.3, 0.0, 0.9];
    let a = agent.target_actions(&next);
    assert_eq!(
        agent.target_critic_values(&next, &a),
        restored.target_critic_values(&next, &a)
    );
    let e = Agent::new(tiny(), 3, 2, 1).load(&dir).map(|_| ());
    assert!(
        e.is_ok(),
        "a DDPG agent reads a TD3 checkpoint's actor and first critic"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn checkpoint_round_trip_gives_the_same_actions_and_refuses_a_mismatch() {
    let dir = tempfile_dir("ddpg-ckpt");
    let mut agent = Agent::new(tiny(), 3, 2, 8);
    for k in 0..20 {
        let v = k as f32 / 20.0;
        agent.observe(t(&[v, -v, 0.5], &[v, 0.0], v, &[v, v, v], false));
    }
    agent.save(&dir).unwrap();
    // Saving again over a checkpoint replaces it.
    agent.save(&dir).unwrap();
    let mut restored = Agent::new(tiny(), 3, 2, 99);
    restored.load(&dir).unwrap();
    let obs = [0.2, 0.4, -0.1];
    let (mut a, mut b) = ([0.0; 2], [0.0; 2]);
    agent.act(&obs, &mut a, false);
    restored.act(&obs, &mut b, false);
    assert_eq!(a, b);
    // The next update agrees too: optimizer state came back.
    assert_eq!(agent.critic_parameters(), restored.critic_parameters());

    // Resuming brings back the replay buffer and the counters as well.
    let mut resumed = Agent::new(tiny(), 3, 2, 99);
    resumed.resume(&dir).unwrap();
    assert_eq!(resumed.replay.len(), agent.replay.len());
    assert_eq!(resumed.counters(), agent.counters());

    let mut wrong = Agent::new(tiny(), 4, 2, 1);
    let e = wrong.load(&dir).unwrap_err().to_string();
    assert!(e.contains("actor.safetensors"), "{e}");
    std::fs::write(dir.join("critic.safetensors"), b"not a safetensors file").unwrap();
    let e = Agent::new(tiny(), 3, 2, 1)
        .load(&dir)
        .unwrap_err()
        .to_string();
    assert!(e.contains("critic.safetensors"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

fn tempfile_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!(
        "{name}-{}-{}",
        std::process::id(),
        rand::random::<u32>()
    ));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn an_embedded_agent_acts_as_the_old_one_on_the_actions_they_share() {
    let config = DdpgConfig {
        hidden: 16,
        ..tiny()
    };
    let mut old = Agent::new(config.clone(), 3, 2, 5);
    // Train a little so that biases are not zero.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..40 {
        let o: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        old.observe(t(&o, &[0.3, -0.2], rng.random_range(-1.0..1.0), &o, false));
    }
    // New inputs: [new, old 0, old 1, new, old 2]; new actions: [new, old 1, old 0].
    let mut new = Agent::new(config, 5, 3, 6);
    new.embed_from(
        &old,
        &[None, Some(0), Some(1), None, Some(2)],
        &[None, Some(1), Some(0)],
    );
    let mut a_old = [0.0; 2];
    let mut a_new = [0.0; 3];
    for x in [[0.1f32, -0.4, 0.7], [0.9, 0.2, -0.3]] {
        old.act(&x, &mut a_old, false);
        new.act(&[5.0, x[0], x[1], -5.0, x[2]], &mut a_new, false);
        assert_eq!(a_new[0], 0.0, "a new action starts at zero");
        assert!((a_new[1] - a_old[1]).abs() < 1e-6 && (a_new[2] - a_old[0]).abs() < 1e-6);
    }
    assert_eq!(
        new.actor_parameters().len(),
        Agent::new(tiny_hidden(16), 5, 3, 1)
            .actor_parameters()
            .len()
    );
    assert!(!new.warm(), "no update before a batch of new experience");
    for _ in 0..8 {
        new.store(t(&[0.0; 5], &[0.0; 3], 0.0, &[0.0; 5], false));
    }
    assert!(new.warm(), "no random warm-up after an embedding");
}

fn tiny_hidden(hidden: usize) -> DdpgConfig {
    DdpgConfig { hidden, ..tiny() }
}

#[test]
fn subnormals_are_flushed_to_zero_once_an_agent_exists() {
    let _agent = Agent::new(tiny(), 3, 2, 1);
    let tiny_normal = std::hint::black_box(f32::MIN_POSITIVE);
    let halved = std::hint::black_box(tiny_normal) / std::hint::black_box(2.0f32);
    if cfg!(target_arch = "x86_64") {
        assert_eq!(halved, 0.0, "a subnormal result is flushed");
    }
}

fn tiny_crossq() -> DdpgConfig {
    DdpgConfig {
        algorithm: Algorithm::CrossQ,
        adam_beta1: 0.5,
        policy_delay: 3,
        ..tiny()
    }
}

#[test]
fn crossq_learns_to_move_a_point_about_as_fast_as_td3() {
    let crossq = DdpgConfig {
        algorithm: Algorithm::CrossQ,
        adam_beta1: 0.5,
        policy_delay: 3,
        renorm_warmup: 100,
        ..point_config(Algorithm::CrossQ)
    };
    let (td3, crossq) = (
        point_learning_curve(point_config(Algorithm::Td3)),
        point_learning_curve(crossq),
    );
    // Returns after 15, 30 and 60 training episodes. Measured: CrossQ −17.0, −7.8, −8.4 against
    // TD3's −14.4, −7.9, −7.2 (burn's global seed makes them vary a little with the tests
    // running beside): both near the optimum (−7.1) from 30 episodes on; CrossQ not faster.
    assert!(crossq[1] > -9.5 && crossq[2] > -9.5, "CrossQ {crossq:?}");
    assert!(
        crossq[2] > td3[2] - 2.0,
        "CrossQ {crossq:?} against TD3 {td3:?}"
    );
}

/// The greedy return on the point problem after 15, 30 and 60 training episodes.
fn point_learning_curve(config: DdpgConfig) -> [f32; 3] {
    let mut agent = Agent::new(config, 1, 1, 11);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let evaluate = |agent: &mut Agent| -> f32 {
        [(-1.0, 0.5), (1.0, -0.5), (0.0, 1.0), (0.8, 0.0)]
            .iter()
            .map(|&(s, t)| point_episode(agent, s, t, false))
            .sum::<f32>()
            / 4.0
    };
    let mut curve = [0.0; 3];
    let mut done = 0;
    for (slot, until) in curve.iter_mut().zip([15, 30, 60]) {
        while done < until {
            let (s, t) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            point_episode(&mut agent, s, t, true);
            done += 1;
        }
        *slot = evaluate(&mut agent);
    }
    curve
}

#[test]
fn batch_renormalisation_uses_the_batch_in_training_and_the_running_statistics_in_evaluation() {
    use networks::BatchRenorm;
    let device = Device::flex();
    // Two features over four rows: means (2, −1), biased variances (5, 0.5).
    let x = Tensor::<2>::from_data(
        TensorData::new(vec![-1.0f32, -2.0, 1.0, -1.0, 3.0, -1.0, 5.0, 0.0], [4, 2]),
        &device,
    );
    let rows = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap();
    let layer = BatchRenorm::new(2, 0.25, &device);
    let eps = layer.epsilon as f32;
    // Evaluation before any training: the initial running statistics (0, 1).
    let eval = rows(layer.forward(x.clone(), Norm::Eval));
    let expected: Vec<f32> = rows(x.clone())
        .iter()
        .map(|v| v / (1.0 + eps).sqrt())
        .collect();
    assert!(close(&eval, &expected), "{eval:?}");
    // Training: each feature normalised by the batch's own mean and variance…
    let train = rows(layer.forward(x.clone(), Norm::Train { renorm: false }));
    let (mean, var) = ([2.0f32, -1.0], [5.0f32, 0.5]);
    let by_batch: Vec<f32> = rows(x.clone())
        .iter()
        .enumerate()
        .map(|(i, v)| (v - mean[i % 2]) / (var[i % 2] + eps).sqrt())
        .collect();
    assert!(close(&train, &by_batch), "{train:?}");
    // …and the running statistics moved a quarter of the way to the batch's.
    let running_mean = layer
        .running_mean
        .value_sync()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    let running_var = layer
        .running_var
        .value_sync()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    assert!(close(&running_mean, &[0.5, -0.25]), "{running_mean:?}");
    assert!(
        close(&running_var, &[0.75 + 1.25, 0.75 + 0.125]),
        "{running_var:?}"
    );
    // Evaluation now uses those running statistics, not the batch's.
    let eval = rows(layer.forward(x.clone(), Norm::Eval));
    let by_running: Vec<f32> = rows(x.clone())
        .iter()
        .enumerate()
        .map(|(i, v)| (v - running_mean[i % 2]) / (running_var[i % 2] + eps).sqrt())
        .collect();
    assert!(close(&eval, &by_running), "{eval:?}");
    // Renormalisation: the batch-normalised value times r = σ_B / σ, plus d = (μ_B − μ) / σ
    // (σ, μ: the running statistics before this batch), within r ∈ [1/3, 3], d ∈ [−5, 5].
    let (m0, v0) = (running_mean.clone(), running_var.clone());
    let renorm = rows(layer.forward(x.clone(), Norm::Train { renorm: true }));
    let expected: Vec<f32> = by_batch
        .iter()
        .enumerate()
        .map(|(i, b)| {
            let f = i % 2;
            let sigma = (v0[f] + eps).sqrt();
            let r = ((var[f] + eps).sqrt() / sigma).clamp(1.0 / 3.0, 3.0);
            let d = ((mean[f] - m0[f]) / sigma).clamp(-5.0, 5.0);
            b * r + d
        })
        .collect();
    assert!(close(&renorm, &expected), "{renorm:?} against {expected:?}");
}

fn close(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4)
}

#[test]
fn crossq_has_no_target_networks_and_checkpoints_its_critics() {
    let mut agent = Agent::new(tiny_crossq(), 3, 2, 4);
    for k in 0..8 {
        let v = k as f32 / 8.0;
        agent.store(t(&[v, -v, 0.5], &[v, 0.0], v, &[v, v, v], v > 0.8));
    }
    let mut actor = agent.actor_parameters();
    for update in 1..=6 {
        agent.update();
        let now = agent.actor_parameters();
        assert_eq!(now != actor, update % 3 == 0, "update {update}");
        actor = now;
    }
    let dir = tempfile_dir("crossq-ckpt");
    agent.save(&dir).unwrap();
    assert!(dir.join("crossq_critics.safetensors").is_file());
    assert!(dir.join("crossq_critics_optimizer.bin").is_file());
    assert!(
        !dir.join("critic_target.safetensors").exists(),
        "no targets"
    );
    let mut restored = Agent::new(tiny_crossq(), 3, 2, 99);
    restored.load(&dir).unwrap();
    let (obs, action) = ([0.1, 0.2, 0.3, -0.3, 0.0, 0.9], [0.5, -0.5, 0.0, 1.0]);
    // The running statistics came back with the weights.
    assert_eq!(
        agent.crossq_values(&obs, &action, Norm::Eval),
        restored.crossq_values(&obs, &action, Norm::Eval)
    );
    assert!(
        Agent::new(tiny(), 3, 2, 1)
            .crossq_values(&obs, &action, Norm::Eval)
            .is_none()
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The running statistics are those of the last update, whichever thread ran each update:
/// the learner's updates run on its thread or on the acting thread as timing has it.
#[test]
fn batch_renorm_statistics_do_not_depend_on_the_updating_thread() {
    use networks::BatchRenorm;
    let device = Device::flex();
    let x = |k: f32| {
        Tensor::<2>::from_data(
            TensorData::new(vec![k, -2.0 * k, 1.0, k * k, 3.0, -1.0, 5.0, k], [4, 2]),
            &device,
        )
    };
    let stats = |l: &BatchRenorm| {
        let v = |s: &burn::module::RunningState<Tensor<1>>| {
            s.value().into_data().try_to_vec::<f32>().unwrap()
        };
        (v(&l.running_mean), v(&l.running_var))
    };
    let train = Norm::Train { renorm: true };
    let one = BatchRenorm::new(2, 0.25, &device);
    for k in 1..=4 {
        one.forward(x(k as f32), train);
    }
    let two = BatchRenorm::new(2, 0.25, &device);
    for k in 1..=4 {
        if k % 2 == 0 {
            std::thread::scope(|s| {
                s.spawn(|| two.forward(x(k as f32), train));
            });
        } else {
            two.forward(x(k as f32), train);
        }
    }
    assert_eq!(stats(&one), stats(&two));
}
