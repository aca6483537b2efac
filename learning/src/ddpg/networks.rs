//! Actor and critic MLPs (two hidden ReLU layers) in burn, and the actor's plain-array copy
//! that the control loop runs: a matrix-vector forward that allocates nothing.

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

/// The actor as plain arrays, for the control loop.
#[derive(Clone, Debug, PartialEq)]
pub struct Policy {
    layers: [Dense; 3],
    h1: Vec<f32>,
    h2: Vec<f32>,
}

impl Policy {
    /// A policy of the given shape with all weights zero (until a leader's weights arrive).
    pub fn zeros(obs_dim: usize, hidden: usize, act_dim: usize) -> Policy {
        let layer = |input: usize, output: usize| Dense {
            input,
            output,
            weight: vec![0.0; input * output],
            bias: vec![0.0; output],
        };
        Policy {
            layers: [
                layer(obs_dim, hidden),
                layer(hidden, hidden),
                layer(hidden, act_dim),
            ],
            h1: vec![0.0; hidden],
            h2: vec![0.0; hidden],
        }
    }

    pub fn from_actor(actor: &Actor) -> Policy {
        let layers = [dense(&actor.l1), dense(&actor.l2), dense(&actor.out)];
        Policy {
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

    /// Overwrites the weights from `values` (as produced by [`Policy::parameters`]).
    pub fn set_parameters(&mut self, values: &[f32]) -> Result<(), String> {
        if values.len() != self.num_parameters() {
            return Err(format!(
                "{} parameters for a policy of {}",
                values.len(),
                self.num_parameters()
            ));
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
