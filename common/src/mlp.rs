//! A trained policy as plain weights: the forward pass of the actor MLP (ReLU hidden layers,
//! `tanh` output) in plain Rust, for rollouts and evaluation without the training framework,
//! and its `.npz` file (`layer{i}_weight` `[in, out]`, `layer{i}_bias` `[out]`, float64).
//!
//! A SAC policy is *Gaussian*: its last layer gives `[mean, log σ]` (twice the action size), the
//! deterministic action is `tanh(mean)` and [`MlpPolicy::sample`] draws `tanh(mean + σ ε)`.
//! Its file holds one more array, `gaussian` (`|b1`, `[1]`, true).

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use crate::npy::{read_npz, write_npz, Array, Data};
use crate::policy::Policy;
use crate::tasks::{AnyEnv, Env};

/// One dense layer: `y = x W + b`, `W` row-major `[input, output]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    pub input: usize,
    pub output: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

/// The deterministic policy μθ(s) ∈ [−1, 1]^act, or SAC's tanh-Gaussian one.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpPolicy {
    pub layers: Vec<Dense>,
    /// The last layer gives `[mean, log σ]`: see the module doc.
    pub gaussian: bool,
    scratch: [Vec<f32>; 2],
}

/// SAC's bounds on log σ (as Stable-Baselines3's `LOG_STD_MIN` and `LOG_STD_MAX`).
pub const LOG_STD_RANGE: (f64, f64) = (-20.0, 2.0);

impl MlpPolicy {
    /// From `(weight shape [in, out], weight, bias)` per layer.
    pub fn from_layers(layers: Vec<(Vec<usize>, Vec<f32>, Vec<f32>)>) -> Self {
        let layers = layers
            .into_iter()
            .map(|(shape, weight, bias)| Dense { input: shape[0], output: shape[1], weight, bias })
            .collect();
        Self::from_dense(layers)
    }

    /// From checked layers (each `weight` holds `input × output` values).
    pub fn from_dense(layers: Vec<Dense>) -> Self {
        MlpPolicy { layers, gaussian: false, scratch: [Vec::new(), Vec::new()] }
    }

    /// The same layers read as a Gaussian head (the last layer's output must be even).
    pub fn into_gaussian(mut self) -> Self {
        self.gaussian = true;
        self
    }

    pub fn obs_dim(&self) -> usize {
        self.layers.first().map_or(0, |l| l.input)
    }

    pub fn act_dim(&self) -> usize {
        let out = self.layers.last().map_or(0, |l| l.output);
        if self.gaussian { out / 2 } else { out }
    }

    /// μθ(obs), written into `out` (`[act_dim]`): `tanh` of the output (of the mean, for a
    /// Gaussian policy).
    pub fn forward(&mut self, obs: &[f64], out: &mut [f64]) {
        self.head(obs);
        for (o, &y) in out.iter_mut().zip(self.scratch[0].iter()) {
            *o = (y as f64).tanh();
        }
    }

    /// One action of a Gaussian policy, `tanh(mean + σ ε)` with `ε ~ N(0, I)` from `rng`;
    /// a deterministic policy gives [`MlpPolicy::forward`].
    pub fn sample(&mut self, obs: &[f64], rng: &mut impl rand::Rng, out: &mut [f64]) {
        if !self.gaussian {
            return self.forward(obs, out);
        }
        self.head(obs);
        let n = out.len();
        let (lo, hi) = LOG_STD_RANGE;
        for (j, o) in out.iter_mut().enumerate() {
            let (mean, log_std) = (self.scratch[0][j] as f64, (self.scratch[0][n + j] as f64).clamp(lo, hi));
            let eps: f64 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng);
            *o = (mean + log_std.exp() * eps).tanh();
        }
    }

    /// The last layer's output (before `tanh`), left in `scratch[0]`.
    fn head(&mut self, obs: &[f64]) {
        let [a, b] = &mut self.scratch;
        a.clear();
        a.extend(obs.iter().map(|&v| v as f32));
        let last = self.layers.len().saturating_sub(1);
        for (k, l) in self.layers.iter().enumerate() {
            b.clear();
            b.extend_from_slice(&l.bias);
            for (i, &x) in a.iter().enumerate() {
                if x != 0.0 {
                    let row = &l.weight[i * l.output..(i + 1) * l.output];
                    for (y, w) in b.iter_mut().zip(row) {
                        *y += x * w;
                    }
                }
            }
            if k < last {
                b.iter_mut().for_each(|y| *y = y.max(0.0));
            }
            std::mem::swap(a, b);
        }
    }

    /// Writes the policy as `.npz`.
    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        let mut arrays = Vec::new();
        let names: Vec<(String, String)> =
            (0..self.layers.len()).map(|i| (format!("layer{i}_weight"), format!("layer{i}_bias"))).collect();
        for (l, (w, b)) in self.layers.iter().zip(&names) {
            arrays.push((w.as_str(), Array::f64(vec![l.input, l.output], l.weight.iter().map(|&v| v as f64).collect())));
            arrays.push((b.as_str(), Array::f64(vec![l.output], l.bias.iter().map(|&v| v as f64).collect())));
        }
        if self.gaussian {
            arrays.push(("gaussian", Array::bool(vec![1], vec![true])));
        }
        let file = BufWriter::new(File::create(path)?);
        write_npz(file, &arrays).map_err(std::io::Error::other)
    }

    /// Reads a policy written by [`MlpPolicy::save`], checking the layers chain.
    pub fn load(path: &Path) -> Result<Self, String> {
        let err = |p: String| format!("policy file {}: {p}", path.display());
        let file = File::open(path).map_err(|e| err(format!("cannot open: {e}")))?;
        let members = read_npz(std::io::BufReader::new(file), 1 << 30).map_err(|e| err(format!("not a readable .npz: {e}")))?;
        let get = |name: &str| -> Result<Array, String> {
            match members.iter().find(|(n, _)| n == name) {
                Some((_, Ok(a))) => Ok(a.clone()),
                Some((_, Err(e))) => Err(err(format!("array '{name}': {e}"))),
                None => Err(err(format!("array '{name}' is missing"))),
            }
        };
        let mut layers = Vec::new();
        for i in 0.. {
            if !members.iter().any(|(n, _)| *n == format!("layer{i}_weight")) {
                break;
            }
            let (w, b) = (get(&format!("layer{i}_weight"))?, get(&format!("layer{i}_bias"))?);
            let (Data::F64(wv), Data::F64(bv)) = (&w.data, &b.data) else {
                return Err(err(format!("layer {i} must be float64")));
            };
            let [input, output] = w.shape[..] else { return Err(err(format!("layer {i} weight must be 2-d"))) };
            if b.shape != [output] {
                return Err(err(format!("layer {i} bias has shape {:?}, expected [{output}]", b.shape)));
            }
            if let Some(prev) = layers.last().map(|l: &(Vec<usize>, Vec<f32>, Vec<f32>)| l.0[1]) {
                if prev != input {
                    return Err(err(format!("layer {i} takes {input} inputs, the layer before gives {prev}")));
                }
            }
            if wv.iter().chain(bv).any(|v| !v.is_finite()) {
                return Err(err(format!("layer {i} has non-finite values")));
            }
            layers.push((vec![input, output], wv.iter().map(|&v| v as f32).collect(), bv.iter().map(|&v| v as f32).collect()));
        }
        if layers.is_empty() {
            return Err(err("it holds no layers".into()));
        }
        let gaussian = match members.iter().any(|(n, _)| n == "gaussian") {
            false => false,
            true => match get("gaussian")?.data {
                Data::Bool(v) if v.len() == 1 => v[0],
                _ => return Err(err("array 'gaussian' must hold one bool".into())),
            },
        };
        let out = layers.last().map_or(0, |l| l.0[1]);
        if gaussian && out % 2 != 0 {
            return Err(err(format!("a Gaussian policy's last layer must give [mean, log σ], an even size, not {out}")));
        }
        let policy = Self::from_layers(layers);
        Ok(if gaussian { policy.into_gaussian() } else { policy })
    }
}

impl Policy for MlpPolicy {
    fn act(&mut self, env: &AnyEnv, out: &mut [f64]) {
        self.forward(env.observation(), out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2-2-1 network by hand: relu(x W1 + b1) W2 + b2, then tanh; and a save/load round trip.
    #[test]
    fn forward_by_hand_and_round_trip() {
        let mut p = MlpPolicy::from_layers(vec![
            (vec![2, 2], vec![1.0, -1.0, 0.5, 2.0], vec![0.0, 0.1]),
            (vec![2, 1], vec![1.0, 1.0], vec![-0.2]),
        ]);
        let mut out = [0.0];
        p.forward(&[1.0, 2.0], &mut out);
        // h = relu([1 + 1, −1 + 4 + 0.1]) = [2, 3.1]; y = 2 + 3.1 − 0.2 = 4.9
        assert!((out[0] - (4.9f64).tanh()).abs() < 1e-6);
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("policy.npz");
        p.save(&path).expect("save");
        let mut q = MlpPolicy::load(&path).expect("load");
        let mut out2 = [0.0];
        q.forward(&[1.0, 2.0], &mut out2);
        assert_eq!(out, out2);
        assert!(!q.gaussian);
    }

    /// A Gaussian head [mean, log σ]: one action; `forward` is tanh(mean); `sample` with a tiny σ
    /// is that too, with a large σ it differs; the flag survives a save/load round trip.
    #[test]
    fn gaussian_head() {
        use rand::SeedableRng;
        let layers = |log_std: f32| vec![(vec![1, 2], vec![0.5, log_std], vec![0.0, 0.0])];
        let mut p = MlpPolicy::from_layers(layers(-1e3)).into_gaussian();
        assert_eq!(p.act_dim(), 1);
        let (mut det, mut s) = ([0.0], [0.0]);
        p.forward(&[1.0], &mut det);
        assert!((det[0] - 0.5f64.tanh()).abs() < 1e-7);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        p.sample(&[1.0], &mut rng, &mut s);
        assert!((s[0] - det[0]).abs() < 1e-6, "σ = e^-20 after the clamp: {s:?}");
        let mut wide = MlpPolicy::from_layers(layers(1.0)).into_gaussian();
        wide.sample(&[1.0], &mut rng, &mut s);
        assert!((s[0] - det[0]).abs() > 1e-3);
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("policy.npz");
        wide.save(&path).expect("save");
        let q = MlpPolicy::load(&path).expect("load");
        assert!(q.gaussian && q.act_dim() == 1);
    }
}
