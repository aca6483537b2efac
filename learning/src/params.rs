//! What the learners do to a burn module's parameters as a whole: read them flat, replace
//! them, move targets towards online networks, take their gradients, and move an MLP's weights
//! to new inputs and outputs (a policy switch).

use burn::module::{ModuleMapper, ModuleVisitor, Param};
use burn::optim::AdamConfig;
use burn::prelude::*;
use shared::ddpg_config::DdpgConfig;

/// Collects the float parameters of a module as data (shape and values), in visiting order.
pub(crate) struct Collect(pub Vec<TensorData>);
impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.val().into_data());
    }
}

/// `target ← tau · online + (1 − tau) · target`, parameter by parameter in visiting order.
/// The targets live on the plain (non-autodiff) device, so no graph ever grows on them.
struct SoftUpdate {
    online: std::vec::IntoIter<TensorData>,
    tau: f32,
}
impl ModuleMapper for SoftUpdate {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let online = self
            .online
            .next()
            .expect("target and online networks have the same parameters");
        let tau = self.tau;
        param.map(|t| {
            let online = Tensor::<D>::from_data(online, &t.device());
            t.mul_scalar(1.0 - tau).add(online.mul_scalar(tau))
        })
    }
}

/// `target` moved `tau` of the way to `online` (Polyak averaging).
pub(crate) fn soft_update<M: Module>(target: M, online: &M, tau: f32) -> M {
    let mut collect = Collect(Vec::new());
    online.visit(&mut collect);
    target.map(&mut SoftUpdate {
        online: collect.0.into_iter(),
        tau,
    })
}

/// Every float parameter of `module`, flattened in visiting order.
pub(crate) fn parameters_of<M: Module>(module: &M) -> Vec<f32> {
    let mut c = Collect(Vec::new());
    module.visit(&mut c);
    c.0.into_iter()
        .flat_map(|d| d.try_to_vec::<f32>().expect("f32 parameters"))
        .collect()
}

/// The gradient of every float parameter of `module`, flattened in visiting order (the
/// gradient checks).
#[cfg(test)]
pub(crate) fn gradient_of<M: Module>(module: &M, grads: &burn::tensor::Gradients) -> Vec<f32> {
    struct Grad<'a>(&'a burn::tensor::Gradients, Vec<f32>);
    impl ModuleVisitor for Grad<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let g = param
                .val()
                .grad(self.0)
                .expect("every parameter has a gradient");
            self.1
                .extend(g.into_data().try_to_vec::<f32>().expect("f32 gradient"));
        }
    }
    let mut g = Grad(grads, Vec::new());
    module.visit(&mut g);
    g.1
}

/// `module` with its float parameters replaced by `values` (flattened in visiting order);
/// `grad`: the parameters take part in autodiff (online networks, not targets).
fn replace_parameters<M: Module>(module: M, values: &[f32], grad: bool) -> M {
    struct Set<'a>(&'a [f32], usize, bool);
    impl ModuleMapper for Set<'_> {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (values, start, grad) = (self.0, self.1, self.2);
            let t = param.val();
            let n = t.shape().num_elements();
            self.1 += n;
            let data = TensorData::new(values[start..start + n].to_vec(), t.shape());
            let device = t.device();
            param.map(|_| {
                let t = Tensor::from_data(data, &device);
                if grad { t.require_grad() } else { t }
            })
        }
    }
    module.map(&mut Set(values, 0, grad))
}

/// An online network with `values` as its parameters.
pub(crate) fn set_parameters<M: Module>(module: M, values: &[f32]) -> M {
    replace_parameters(module, values, true)
}

/// A target network (no autodiff) with `values` as its parameters.
pub(crate) fn set_plain_parameters<M: Module>(module: M, values: &[f32]) -> M {
    replace_parameters(module, values, false)
}

/// Adam as the config says (ε, β₁).
pub(crate) fn adam(config: &DdpgConfig) -> AdamConfig {
    AdamConfig::new()
        .with_epsilon(config.adam_epsilon)
        .with_beta_1(config.adam_beta1)
}

/// A two-hidden-layer MLP's flattened parameters (`l1.w, l1.b, l2.w, l2.b, out.w, out.b`,
/// weights `[input][output]` as burn stores them) moved to new inputs and outputs:
/// `inputs[i] = Some(j)` takes old input j's weights for new input i, `None` zero weights;
/// `outputs` likewise (a new output gets zero weights and bias). Hidden layers are kept.
pub(crate) fn embed_mlp(
    old: &[f32],
    old_in: usize,
    hidden: usize,
    old_out: usize,
    inputs: &[Option<usize>],
    outputs: &[Option<usize>],
) -> Vec<f32> {
    let l1 = old_in * hidden + hidden;
    let l2 = hidden * hidden + hidden;
    assert_eq!(old.len(), l1 + l2 + hidden * old_out + old_out);
    let mut new = Vec::with_capacity(inputs.len() * hidden + l2 + (hidden + 1) * outputs.len());
    for i in inputs {
        match i {
            Some(j) => new.extend_from_slice(&old[j * hidden..(j + 1) * hidden]),
            None => new.extend(std::iter::repeat_n(0.0, hidden)),
        }
    }
    new.extend_from_slice(&old[old_in * hidden..l1 + l2]);
    let out = &old[l1 + l2..];
    for h in 0..hidden {
        let row = &out[h * old_out..(h + 1) * old_out];
        new.extend(outputs.iter().map(|o| o.map_or(0.0, |k| row[k])));
    }
    let bias = &out[hidden * old_out..];
    new.extend(outputs.iter().map(|o| o.map_or(0.0, |k| bias[k])));
    new
}
