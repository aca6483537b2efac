//! Actor and critic MLPs (two hidden ReLU layers) in burn, and the actor's plain-array copy
//! that the control loop runs: a matrix-vector forward that allocates nothing.

use burn::module::{Param, RunningState};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

/// μ(s): observation → action in [-1, 1].
#[derive(Module, Debug)]
pub struct Actor {
    pub l1: Linear,
    pub l2: Linear,
    pub out: Linear,
}

impl Actor {
    pub fn new(obs_dim: usize, act_dim: usize, hidden: usize, device: &Device) -> Actor {
        Actor {
            l1: LinearConfig::new(obs_dim, hidden).init(device),
            l2: LinearConfig::new(hidden, hidden).init(device),
            out: LinearConfig::new(hidden, act_dim).init(device),
        }
    }

    pub fn forward(&self, obs: Tensor<2>) -> Tensor<2> {
        let x = relu(self.l1.forward(obs));
        let x = relu(self.l2.forward(x));
        self.out.forward(x).tanh()
    }
}

/// Q(s, a): observation and action → value.
#[derive(Module, Debug)]
pub struct Critic {
    pub l1: Linear,
    pub l2: Linear,
    pub out: Linear,
}

impl Critic {
    pub fn new(obs_dim: usize, act_dim: usize, hidden: usize, device: &Device) -> Critic {
        Critic {
            l1: LinearConfig::new(obs_dim + act_dim, hidden).init(device),
            l2: LinearConfig::new(hidden, hidden).init(device),
            out: LinearConfig::new(hidden, 1).init(device),
        }
    }

    pub fn forward(&self, obs: Tensor<2>, action: Tensor<2>) -> Tensor<2> {
        let x = relu(self.l1.forward(Tensor::cat(vec![obs, action], 1)));
        let x = relu(self.l2.forward(x));
        self.out.forward(x)
    }
}

/// How a batch-renormalised layer normalises its input.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Norm {
    /// Training: by the batch's own statistics (which also move the running ones); with
    /// `renorm`, corrected towards the running statistics (Ioffe 2017: `r`, `d`).
    Train { renorm: bool },
    /// Evaluation: by the running statistics alone.
    Eval,
}

/// Batch renormalisation (Ioffe 2017) of a `[batch, features]` input, CrossQ's critic layer.
/// burn's `BatchNorm` is the `renorm: false` case; renormalisation adds the correction of
/// the batch statistics towards the running ones, clipped to `r ∈ [1/r_max, r_max]` and
/// `d ∈ [−d_max, d_max]`, treated as constants in the gradient.
#[derive(Module, Debug)]
pub struct BatchRenorm {
    pub gamma: Param<Tensor<1>>,
    pub beta: Param<Tensor<1>>,
    pub running_mean: RunningState<Tensor<1>>,
    pub running_var: RunningState<Tensor<1>>,
    /// Weight of a batch's statistics in the running ones.
    pub momentum: f64,
    pub epsilon: f64,
    pub r_max: f64,
    pub d_max: f64,
}

impl BatchRenorm {
    pub fn new(features: usize, momentum: f64, device: &Device) -> BatchRenorm {
        BatchRenorm {
            gamma: Param::from_tensor(Tensor::ones([features], device)),
            beta: Param::from_tensor(Tensor::zeros([features], device)),
            running_mean: RunningState::new(Tensor::zeros([features], device)),
            running_var: RunningState::new(Tensor::ones([features], device)),
            momentum,
            epsilon: 1e-3,
            r_max: 3.0,
            d_max: 5.0,
        }
    }

    pub fn forward(&self, x: Tensor<2>, norm: Norm) -> Tensor<2> {
        let device = x.device();
        let gamma = self.gamma.val().unsqueeze::<2>();
        let beta = self.beta.val().unsqueeze::<2>();
        let running_mean = self
            .running_mean
            .value_sync()
            .to_device(&device)
            .unsqueeze::<2>();
        let running_std = self
            .running_var
            .value_sync()
            .to_device(&device)
            .add_scalar(self.epsilon)
            .sqrt()
            .unsqueeze::<2>();
        let normalised = match norm {
            Norm::Eval => x.sub(running_mean).div(running_std),
            Norm::Train { renorm } => {
                let (var, mean) = x.clone().var_mean_bias(0);
                let std = var.clone().add_scalar(self.epsilon).sqrt();
                let mut x = x.sub(mean.clone()).div(std.clone());
                if renorm {
                    let r = std
                        .clone()
                        .detach()
                        .div(running_std.clone())
                        .clamp(1.0 / self.r_max, self.r_max);
                    let d = mean
                        .clone()
                        .detach()
                        .sub(running_mean.clone())
                        .div(running_std)
                        .clamp(-self.d_max, self.d_max);
                    x = x.mul(r).add(d);
                }
                let m = self.momentum;
                let update = |running: &RunningState<Tensor<1>>, batch: Tensor<2>| {
                    let old = running.value_sync().to_device(&device);
                    let batch = batch.detach().squeeze_dim::<1>(0);
                    running.update(old.mul_scalar(1.0 - m).add(batch.mul_scalar(m)).detach());
                    // burn keeps an update per thread until the next read from the same
                    // thread, and a read averages every thread's: with the updates run by the
                    // learner thread or by the acting thread as timing has it (see
                    // `worker.rs`), that mixed stale statistics in, differently run to run.
                    // Reading back here, on the updating thread, makes this update the value.
                    running.value_sync();
                };
                update(&self.running_mean, mean);
                update(&self.running_var, var);
                x
            }
        };
        normalised.mul(gamma).add(beta)
    }
}

/// CrossQ's critic Q(s, a) (Bhatt et al. 2024): batch renormalisation on its input and after
/// each hidden layer, no target network. Trained on the batch of (s, a) and (s', a') at once,
/// so that both are normalised by the same statistics.
#[derive(Module, Debug)]
pub struct NormCritic {
    pub n0: BatchRenorm,
    pub l1: Linear,
    pub n1: BatchRenorm,
    pub l2: Linear,
    pub n2: BatchRenorm,
    pub out: Linear,
}

impl NormCritic {
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        hidden: usize,
        momentum: f64,
        device: &Device,
    ) -> NormCritic {
        NormCritic {
            n0: BatchRenorm::new(obs_dim + act_dim, momentum, device),
            l1: LinearConfig::new(obs_dim + act_dim, hidden).init(device),
            n1: BatchRenorm::new(hidden, momentum, device),
            l2: LinearConfig::new(hidden, hidden).init(device),
            n2: BatchRenorm::new(hidden, momentum, device),
            out: LinearConfig::new(hidden, 1).init(device),
        }
    }

    pub fn forward(&self, obs: Tensor<2>, action: Tensor<2>, norm: Norm) -> Tensor<2> {
        let x = self.n0.forward(Tensor::cat(vec![obs, action], 1), norm);
        let x = self.n1.forward(relu(self.l1.forward(x)), norm);
        let x = self.n2.forward(relu(self.l2.forward(x)), norm);
        self.out.forward(x)
    }
}

/// CrossQ's two critics, trained by one optimizer on the sum of their losses.
#[derive(Module, Debug)]
pub struct TwinNormCritic {
    pub q1: NormCritic,
    pub q2: NormCritic,
}

/// One dense layer as plain arrays: `weight` row-major `[input][output]` (burn's layout).
#[derive(Clone, Debug, PartialEq)]
struct Dense {
    input: usize,
    output: usize,
    weight: Vec<f32>,
    bias: Vec<f32>,
}

fn dense(linear: &Linear) -> Dense {
    let [input, output] = linear.weight.val().dims();
    Dense {
        input,
        output,
        weight: linear
            .weight
            .val()
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32 weights"),
        bias: linear
            .bias
            .as_ref()
            .map(|b| b.val().into_data().try_to_vec::<f32>().expect("f32 bias"))
            .unwrap_or_else(|| vec![0.0; output]),
    }
}

impl Dense {
    fn forward(&self, x: &[f32], y: &mut [f32]) {
        y.copy_from_slice(&self.bias);
        for (i, xi) in x.iter().enumerate() {
            let row = &self.weight[i * self.output..(i + 1) * self.output];
            for (yj, w) in y.iter_mut().zip(row) {
                *yj += xi * w;
            }
        }
    }
}

/// Weights that do not fit a policy: `given` values for `expected` parameters.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{given} parameters for a policy of {expected}")]
pub struct ParameterCount {
    pub given: usize,
    pub expected: usize,
}

/// The actor as plain arrays, for the control loop.
#[derive(Clone, Debug, PartialEq)]
pub struct PlainActor {
    layers: [Dense; 3],
    h1: Vec<f32>,
    h2: Vec<f32>,
}

impl PlainActor {
    /// A policy of the given shape with all weights zero (until a leader's weights arrive).
    pub fn zeros(obs_dim: usize, hidden: usize, act_dim: usize) -> PlainActor {
        let layer = |input: usize, output: usize| Dense {
            input,
            output,
            weight: vec![0.0; input * output],
            bias: vec![0.0; output],
        };
        PlainActor {
            layers: [
                layer(obs_dim, hidden),
                layer(hidden, hidden),
                layer(hidden, act_dim),
            ],
            h1: vec![0.0; hidden],
            h2: vec![0.0; hidden],
        }
    }

    pub fn from_actor(actor: &Actor) -> PlainActor {
        let layers = [dense(&actor.l1), dense(&actor.l2), dense(&actor.out)];
        PlainActor {
            h1: vec![0.0; layers[0].output],
            h2: vec![0.0; layers[1].output],
            layers,
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.layers[0].input
    }

    pub fn act_dim(&self) -> usize {
        self.layers[2].output
    }

    /// μ(obs) into `action`, without allocating.
    pub fn forward(&mut self, obs: &[f32], action: &mut [f32]) {
        let [l1, l2, out] = &self.layers;
        l1.forward(obs, &mut self.h1);
        self.h1.iter_mut().for_each(|v| *v = v.max(0.0));
        l2.forward(&self.h1, &mut self.h2);
        self.h2.iter_mut().for_each(|v| *v = v.max(0.0));
        out.forward(&self.h2, action);
        action.iter_mut().for_each(|v| *v = v.tanh());
    }

    /// All weights and biases in layer order (what group members receive from their leader).
    pub fn parameters(&self) -> impl Iterator<Item = f32> + '_ {
        self.layers
            .iter()
            .flat_map(|l| l.weight.iter().chain(&l.bias).copied())
    }

    pub fn num_parameters(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.weight.len() + l.bias.len())
            .sum()
    }

    /// Overwrites the weights from `values` (as produced by [`PlainActor::parameters`]).
    pub fn set_parameters(&mut self, values: &[f32]) -> Result<(), ParameterCount> {
        if values.len() != self.num_parameters() {
            return Err(ParameterCount {
                given: values.len(),
                expected: self.num_parameters(),
            });
        }
        let mut k = 0;
        for l in &mut self.layers {
            for v in l.weight.iter_mut().chain(l.bias.iter_mut()) {
                *v = values[k];
                k += 1;
            }
        }
        Ok(())
    }
}
