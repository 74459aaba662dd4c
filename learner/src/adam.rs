//! Adam (Kingma & Ba 2015) as one pass over each parameter's memory.
//!
//! burn's `Adam` runs a chain of about a dozen element-wise tensor ops per parameter, each a
//! pass over the tensor and some an allocation. [`FusedAdam`] does the same arithmetic, in
//! the same order and in `f32`, in one loop over the parameter, its gradient and both moments,
//! in place where burn hands over the only reference to a buffer (the agent moves each network
//! into its optimizer step for that: `nets::Mlp::take`). It keeps burn's state type
//! (`AdamState`), so records and the optimizer machinery are unchanged, and its results are
//! bit for bit burn's (the test below compares them).
//!
//! burn's form of the step, with `t` the step count:
//!
//! ```text
//! m ← β1 m + (1 − β1) g          v ← β2 v + (1 − β2) g²       (m = (1 − β1) g, v = (1 − β2) g² at t = 1)
//! θ ← θ − lr · (m · √(1 − β2^t) / (1 − β1^t)) / (√v + ε √(1 − β2^t))
//! ```

use burn::optim::{AdamState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer};
use burn::tensor::{Device, Tensor, TensorData};

/// Adam with burn's defaults (β1 = 0.9, β2 = 0.999, ε = 1e-5), no weight decay.
#[derive(Debug, Clone, Copy)]
pub struct FusedAdam {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
}

impl Default for FusedAdam {
    fn default() -> Self {
        FusedAdam { beta_1: 0.9, beta_2: 0.999, epsilon: 1e-5 }
    }
}

impl FusedAdam {
    /// A module optimizer stepping every parameter with this Adam.
    pub fn init(self) -> ModuleOptimizer {
        ModuleOptimizer::from(self)
    }

    /// Step `time` (1 for the first) of parameter `p` with gradient `g` and moments `m`, `v`,
    /// in place: the arithmetic of [`Optimizer::step`] on plain slices (the dense update's).
    pub fn step_slices(&self, lr: LearningRate, time: usize, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        let (b1, b2) = (self.beta_1, self.beta_2);
        let (f1, f2) = (1.0 - b1, 1.0 - b2);
        let t = time as i32;
        let bias_correction2_sqrt = (1.0 - b2.powi(t)).sqrt();
        let combined_factor = bias_correction2_sqrt / (1.0 - b1.powi(t));
        let eps = self.epsilon * bias_correction2_sqrt;
        let lr = lr as f32;
        let first = time == 1;
        for (((p, &g), m), v) in p.iter_mut().zip(g.iter()).zip(m.iter_mut()).zip(v.iter_mut()) {
            let g2 = g * g;
            if first {
                *m = g * f1;
                *v = g2 * f2;
            } else {
                *m = *m * b1 + g * f1;
                *v = *v * b2 + g2 * f2;
            }
            let step = (*m * combined_factor) / (v.sqrt() + eps);
            *p -= step * lr;
        }
    }
}

fn slice(data: &mut TensorData) -> &mut [f32] {
    data.as_mut_slice::<f32>().expect("Adam steps f32 parameters")
}

impl Optimizer for FusedAdam {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let device = tensor.device();
        let shape = tensor.shape();
        let (time, moments) = match state {
            Some(s) => (s.momentum.time + 1, Some((s.momentum.moment_1.into_data(), s.momentum.moment_2.into_data()))),
            None => (1, None),
        };
        // `into_data` hands over the buffer without a copy when the tensor held the only reference.
        let mut theta = tensor.into_data();
        let g = grad.into_data();
        let (mut m, mut v) = match moments {
            Some(mv) => mv,
            None => (TensorData::zeros::<f32, _>(shape.clone()), TensorData::zeros::<f32, _>(shape.clone())),
        };
        let g = g.as_slice::<f32>().expect("Adam steps f32 gradients");
        self.step_slices(lr, time, slice(&mut theta), g, slice(&mut m), slice(&mut v));
        let tensor = |data: TensorData| Tensor::<D>::from_data(data, &device);
        let momentum = AdaptiveMomentumState::new(time, tensor(m), tensor(v));
        (tensor(theta), Some(AdamState::new(momentum)))
    }

    fn to_device<const D: usize>(mut state: Self::State<D>, device: &Device) -> Self::State<D> {
        state.momentum = state.momentum.to_device(device);
        state
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::optim::AdamConfig;
    use rand::{Rng, SeedableRng};

    fn random(rng: &mut impl Rng, n: usize, scale: f32) -> TensorData {
        TensorData::new((0..n).map(|_| rng.random_range(-scale..scale)).collect::<Vec<f32>>(), [n / 4, 4])
    }

    /// Ten steps of burn's Adam and of ours from the same parameter, on the same gradients
    /// (some tiny, some large), end on the same bits, parameter and both moments.
    #[test]
    fn fused_adam_gives_burns_adam_bit_for_bit() {
        let device = Device::flex();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let burns = AdamConfig::new().build();
        let ours = FusedAdam::default();
        let start = random(&mut rng, 4000, 1.0);
        let (mut a, mut b) = (Tensor::<2>::from_data(start.clone(), &device), Tensor::<2>::from_data(start, &device));
        let (mut sa, mut sb) = (None, None);
        for step in 0..10 {
            let g = random(&mut rng, 4000, if step % 3 == 0 { 1e-6 } else { 3.0 });
            let lr = 1e-3 * (1.0 + step as f64);
            (a, sa) = burns.step(lr, a, Tensor::from_data(g.clone(), &device), sa);
            (b, sb) = ours.step(lr, b, Tensor::from_data(g, &device), sb);
        }
        let bits = |t: Tensor<2>| t.into_data().as_slice::<f32>().expect("f32 values").iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let (sa, sb) = (sa.expect("a state after ten steps").momentum, sb.expect("a state after ten steps").momentum);
        assert_eq!(sa.time, sb.time);
        assert!(bits(a.clone()) == bits(b.clone()), "parameters differ");
        assert!(bits(sa.moment_1) == bits(sb.moment_1.clone()), "first moments differ");
        assert!(bits(sa.moment_2) == bits(sb.moment_2.clone()), "second moments differ");
        // And the comparison can fail: one more step of ours alone moves the parameter.
        let g = Tensor::from_data(random(&mut rng, 4000, 1.0), &device);
        let (c, _) = ours.step(1e-3, b, g, Some(AdamState::new(sb)));
        assert!(bits(a) != bits(c));
    }
}

/// Adam on one scalar (SAC's log α), with PyTorch's defaults (β = 0.9, 0.999; ε = 1e-8).
#[derive(Debug, Clone, Copy, Default, serde::Serialize, serde::Deserialize)]
pub struct ScalarAdam {
    m: f64,
    v: f64,
    t: i32,
}

impl ScalarAdam {
    /// The step to subtract for gradient `g`.
    pub fn step(&mut self, lr: f64, g: f64) -> f64 {
        self.t += 1;
        self.m = 0.9 * self.m + 0.1 * g;
        self.v = 0.999 * self.v + 0.001 * g * g;
        let (m, v) = (self.m / (1.0 - 0.9f64.powi(self.t)), self.v / (1.0 - 0.999f64.powi(self.t)));
        lr * m / (v.sqrt() + 1e-8)
    }
}
