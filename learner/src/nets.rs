//! The networks (spec §5): MLPs with ReLU hidden layers, a `tanh` policy and a Q(s, a) critic,
//! in burn. Trained copies live on an autodiff device; target copies on the plain device, so
//! target computations record no graph.

use burn::module::{Module, Param, ParamId};
use burn::optim::GradientsParams;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};

/// A multi-layer perceptron: ReLU between layers, none after the last.
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    pub fn new(input: usize, hidden: &[usize], output: usize, device: &Device) -> Self {
        let sizes: Vec<usize> = std::iter::once(input).chain(hidden.iter().copied()).chain([output]).collect();
        let layers: Vec<Linear> = sizes.windows(2).map(|w| LinearConfig::new(w[0], w[1]).init(device)).collect();
        // burn draws a parameter lazily, on first use, from the backend's one RNG: draw them all
        // now, so the weights come from the seed set just before (see `Agent::new`).
        for l in &layers {
            let _ = l.weight.val();
            if let Some(b) = &l.bias {
                let _ = b.val();
            }
        }
        Mlp { layers }
    }

    /// # Shapes
    /// `x`: `[batch, input]` → `[batch, output]`
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        self.layers.iter().enumerate().fold(x, |h, (i, l)| {
            let h = l.forward(h);
            if i < last { relu(h) } else { h }
        })
    }

    /// Moves the layers out and leaves this network empty: an optimizer step that takes the
    /// network by value then holds the only reference to each parameter and updates it in place
    /// (a clone would share them, and every parameter would be copied).
    pub fn take(&mut self) -> Mlp {
        Mlp { layers: std::mem::take(&mut self.layers) }
    }

    /// Adds `other`'s gradient of every weight and bias of this network to `grads`'
    /// (`grads + other`, in that order).
    pub fn add_grads(&self, grads: &mut GradientsParams, mut other: GradientsParams) {
        for l in &self.layers {
            add_grad::<2>(grads, &mut other, l.weight.id);
            if let Some(b) = &l.bias {
                add_grad::<1>(grads, &mut other, b.id);
            }
        }
    }

    /// Every weight's and bias's gradient in `grads`, flattened in layer order (tests).
    #[cfg(test)]
    pub fn flat_grads(&self, grads: &GradientsParams) -> Vec<f32> {
        let values = |t: Option<Tensor<1>>| t.map(|t| t.into_data().try_to_vec::<f32>().unwrap_or_default()).unwrap_or_default();
        self.layers
            .iter()
            .flat_map(|l| {
                let w = values(grads.get::<2>(l.weight.id).map(|t| t.flatten(0, 1)));
                w.into_iter().chain(values(l.bias.as_ref().and_then(|b| grads.get::<1>(b.id))))
            })
            .collect()
    }

    /// Sum of the squares of every weight and bias (the L2 term of eq. 2 and eq. 5).
    pub fn l2(&self) -> Tensor<1> {
        let mut terms = Vec::with_capacity(2 * self.layers.len());
        for l in &self.layers {
            terms.push(l.weight.val().square().sum());
            if let Some(b) = &l.bias {
                terms.push(b.val().square().sum());
            }
        }
        Tensor::cat(terms, 0).sum()
    }

    /// Polyak averaging toward `source`: `φ' ← (1 − τ) φ' + τ φ` (this is the target).
    pub fn soft_update(&mut self, source: &Mlp, tau: f64) {
        self.layers = std::mem::take(&mut self.layers)
            .into_iter()
            .zip(&source.layers)
            .map(|(t, s)| Linear {
                weight: lerp(t.weight, &s.weight, tau),
                bias: match (t.bias, &s.bias) {
                    (Some(tb), Some(sb)) => Some(lerp(tb, sb, tau)),
                    (tb, _) => tb,
                },
            })
            .collect();
    }

    /// Sets the last layer's weights into outputs `from..` to zero: those outputs are their
    /// biases alone, whatever the input (a state-independent log σ,
    /// `rlfd.awac_policy = "gaussian_std_parameter"`).
    pub fn zero_last_weights_from(&mut self, from: usize) {
        let Some(last) = self.layers.last_mut() else { return };
        let dims = last.weight.val().dims();
        let mut w = last.weight.val().inner().into_data().try_to_vec::<f32>().unwrap_or_default();
        for (i, x) in w.iter_mut().enumerate() {
            if i % dims[1] >= from {
                *x = 0.0;
            }
        }
        last.weight = set(last.weight.clone(), TensorData::new(w, dims));
    }

    /// A copy on `device` with no autodiff (for targets).
    pub fn plain_copy(&self, device: &Device) -> Self {
        self.valid().to_device(device)
    }

    /// Every layer's weight `[in, out]` and bias `[out]` as f32 vectors, for saving.
    pub fn export(&self) -> Vec<(Vec<usize>, Vec<f32>, Vec<f32>)> {
        self.layers
            .iter()
            .map(|l| {
                let w = l.weight.val().inner().into_data();
                let shape = w.shape().to_vec();
                let b = l.bias.as_ref().map(|b| b.val().inner().into_data());
                (
                    shape,
                    w.try_to_vec::<f32>().unwrap_or_default(),
                    b.and_then(|b| b.try_to_vec::<f32>().ok()).unwrap_or_default(),
                )
            })
            .collect()
    }
}

impl Mlp {
    /// Every weight's and bias's id, named `LAYER/weight` and `LAYER/bias`.
    pub fn param_ids(&self) -> Vec<(String, ParamId)> {
        let mut out = Vec::with_capacity(2 * self.layers.len());
        for (i, l) in self.layers.iter().enumerate() {
            out.push((format!("{i}/weight"), l.weight.id));
            if let Some(b) = &l.bias {
                out.push((format!("{i}/bias"), b.id));
            }
        }
        out
    }

    /// Sets every layer's weight and bias to `layers` (as [`Mlp::export`] gives them), keeping
    /// each parameter's id, device and gradient requirement. Shapes must match.
    pub fn import(&mut self, layers: &[(Vec<usize>, Vec<f32>, Vec<f32>)]) -> Result<(), String> {
        if layers.len() != self.layers.len() {
            return Err(format!("{} layers, the network has {}", layers.len(), self.layers.len()));
        }
        for (i, (l, (shape, w, b))) in self.layers.iter_mut().zip(layers).enumerate() {
            let dims = l.weight.val().dims();
            if shape.as_slice() != dims || w.len() != dims[0] * dims[1] {
                return Err(format!("layer {i}: weight {shape:?} ({} values), the network's is {dims:?}", w.len()));
            }
            l.weight = set(l.weight.clone(), TensorData::new(w.clone(), dims));
            if let Some(bias) = l.bias.take() {
                if b.len() != dims[1] {
                    return Err(format!("layer {i}: bias of {} values, the network's has {}", b.len(), dims[1]));
                }
                l.bias = Some(set(bias, TensorData::new(b.clone(), [dims[1]])));
            }
        }
        Ok(())
    }
}

fn set<const D: usize>(p: Param<Tensor<D>>, data: TensorData) -> Param<Tensor<D>> {
    p.map(|t| {
        let grad = t.is_require_grad();
        Tensor::from_data(data, &t.device()).set_require_grad(grad)
    })
}

fn add_grad<const D: usize>(grads: &mut GradientsParams, other: &mut GradientsParams, id: ParamId) {
    match (grads.remove::<D>(id), other.remove::<D>(id)) {
        (Some(a), Some(b)) => grads.register(id, a + b),
        (Some(g), None) | (None, Some(g)) => grads.register(id, g),
        (None, None) => {}
    }
}

fn lerp<const D: usize>(target: Param<Tensor<D>>, source: &Param<Tensor<D>>, tau: f64) -> Param<Tensor<D>> {
    let s = source.val().inner().detach();
    target.map(|t| crate::awet::polyak(t, s, tau))
}

/// The deterministic policy μθ(s) ∈ [−1, 1]^act (normalized actions).
#[derive(Module, Debug)]
pub struct Actor {
    pub mlp: Mlp,
}

impl Actor {
    pub fn new(obs: usize, act: usize, hidden: &[usize], device: &Device) -> Self {
        Actor { mlp: Mlp::new(obs, hidden, act, device) }
    }

    /// # Shapes
    /// `s`: `[batch, obs]` → `[batch, act]`
    pub fn forward(&self, s: Tensor<2>) -> Tensor<2> {
        self.mlp.forward(s).tanh()
    }

    /// See [`Mlp::take`].
    pub fn take(&mut self) -> Actor {
        Actor { mlp: self.mlp.take() }
    }
}

/// The critic Q_φ(s, a).
#[derive(Module, Debug)]
pub struct Critic {
    pub mlp: Mlp,
}

impl Critic {
    pub fn new(obs: usize, act: usize, hidden: &[usize], device: &Device) -> Self {
        Critic { mlp: Mlp::new(obs + act, hidden, 1, device) }
    }

    /// # Shapes
    /// `s`: `[batch, obs]`, `a`: `[batch, act]` → `[batch, 1]`
    pub fn forward(&self, s: Tensor<2>, a: Tensor<2>) -> Tensor<2> {
        self.mlp.forward(Tensor::cat(vec![s, a], 1))
    }

    /// See [`Mlp::take`].
    pub fn take(&mut self) -> Critic {
        Critic { mlp: self.mlp.take() }
    }
}

/// A `[rows, cols]` tensor from row-major f32 values.
pub fn matrix(values: &[f32], rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(values.to_vec(), [rows, cols]), device)
}
