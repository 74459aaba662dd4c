//! A trained policy as plain weights: the forward pass of the actor MLP (ReLU hidden layers,
//! `tanh` output) in plain Rust, for rollouts and evaluation without the training framework,
//! and its `.npz` file (`layer{i}_weight` `[in, out]`, `layer{i}_bias` `[out]`, float64).
//!
//! A stochastic policy's last layer gives `[m, ℓ]` (twice the action size) and its deterministic
//! action is `tanh(m)`; [`Head`] says how [`MlpPolicy::sample`] draws from it: SAC's
//! `tanh(m + σ ε)` with `log σ = ℓ` (clamped), or AWAC's references' `clip(tanh(m) + σ ε, −1, 1)`
//! with `log σ` bounded by a sigmoid of `ℓ`. Its file holds one more array, `gaussian` (`|b1`,
//! `[1]`, true), and for the second form another, `unsquashed` (the same).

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

/// What a policy's last layer gives and how the policy acts on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Head {
    /// `y` (the action size): μθ(s) = tanh(y), the policy of DDPG and TD3.
    #[default]
    Deterministic,
    /// SAC's: `y = [m, log σ]`, log σ clamped to [`LOG_STD_RANGE`]; samples `tanh(m + σ ε)`.
    TanhGaussian,
    /// The Gaussian of AWAC's reference implementations (rlkit's `GaussianPolicy`, d3rlpy's
    /// non-squashed normal policy): `y = [m, ℓ]`, mean `tanh(m)`, `log σ` = [`gaussian_log_std`]`(ℓ)`;
    /// samples `clip(tanh(m) + σ ε, −1, 1)`. Its likelihood is of the action itself, not of an
    /// `atanh` of it.
    Gaussian,
}

impl Head {
    /// The last layer gives `[m, ℓ]`, twice the action size.
    pub fn is_stochastic(self) -> bool {
        self != Head::Deterministic
    }

    /// The head as the wire's two flags, `(gaussian, unsquashed)`.
    pub fn flags(self) -> (bool, bool) {
        (self.is_stochastic(), self == Head::Gaussian)
    }

    /// The head of the wire's two flags; `None` for `unsquashed` without `gaussian`.
    pub fn from_flags(gaussian: bool, unsquashed: bool) -> Option<Head> {
        match (gaussian, unsquashed) {
            (false, false) => Some(Head::Deterministic),
            (true, false) => Some(Head::TanhGaussian),
            (true, true) => Some(Head::Gaussian),
            (false, true) => None,
        }
    }
}

/// The deterministic policy μθ(s) ∈ [−1, 1]^act, or a Gaussian one ([`Head`]).
#[derive(Debug, Clone, PartialEq)]
pub struct MlpPolicy {
    pub layers: Vec<Dense>,
    pub head: Head,
    scratch: [Vec<f32>; 2],
}

/// SAC's bounds on log σ (as Stable-Baselines3's `LOG_STD_MIN` and `LOG_STD_MAX`).
pub const LOG_STD_RANGE: (f64, f64) = (-20.0, 2.0);

/// [`Head::Gaussian`]'s bounds on log σ (rlkit's AWAC `min_log_std`, `max_log_std`; d3rlpy's).
pub const GAUSSIAN_LOG_STD_RANGE: (f64, f64) = (-6.0, 0.0);

/// [`Head::Gaussian`]'s `log σ = lo + (hi − lo) · sigmoid(ℓ)` within [`GAUSSIAN_LOG_STD_RANGE`].
pub fn gaussian_log_std(l: f64) -> f64 {
    let (lo, hi) = GAUSSIAN_LOG_STD_RANGE;
    lo + (hi - lo) / (1.0 + (-l).exp())
}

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
        MlpPolicy { layers, head: Head::Deterministic, scratch: [Vec::new(), Vec::new()] }
    }

    /// The same layers read with `head` (a stochastic one needs an even last layer).
    pub fn with_head(mut self, head: Head) -> Self {
        self.head = head;
        self
    }

    pub fn obs_dim(&self) -> usize {
        self.layers.first().map_or(0, |l| l.input)
    }

    pub fn act_dim(&self) -> usize {
        let out = self.layers.last().map_or(0, |l| l.output);
        if self.head.is_stochastic() { out / 2 } else { out }
    }

    /// μθ(obs), written into `out` (`[act_dim]`): `tanh` of the output (of the mean, for a
    /// Gaussian policy).
    pub fn forward(&mut self, obs: &[f64], out: &mut [f64]) {
        self.head(obs);
        for (o, &y) in out.iter_mut().zip(self.scratch[0].iter()) {
            *o = (y as f64).tanh();
        }
    }

    /// One action of a Gaussian policy with `ε ~ N(0, I)` from `rng`, as its [`Head`] draws
    /// it; a deterministic policy gives [`MlpPolicy::forward`].
    pub fn sample(&mut self, obs: &[f64], rng: &mut impl rand::Rng, out: &mut [f64]) {
        if !self.head.is_stochastic() {
            return self.forward(obs, out);
        }
        self.head(obs);
        let n = out.len();
        let (lo, hi) = LOG_STD_RANGE;
        for (j, o) in out.iter_mut().enumerate() {
            let (m, l) = (self.scratch[0][j] as f64, self.scratch[0][n + j] as f64);
            let eps: f64 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng);
            *o = match self.head {
                Head::Gaussian => (m.tanh() + gaussian_log_std(l).exp() * eps).clamp(-1.0, 1.0),
                _ => (m + l.clamp(lo, hi).exp() * eps).tanh(),
            };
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
        if self.head.is_stochastic() {
            arrays.push(("gaussian", Array::bool(vec![1], vec![true])));
        }
        if self.head == Head::Gaussian {
            arrays.push(("unsquashed", Array::bool(vec![1], vec![true])));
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
        let flag = |name: &str| -> Result<bool, String> {
            match members.iter().any(|(n, _)| n == name) {
                false => Ok(false),
                true => match get(name)?.data {
                    Data::Bool(v) if v.len() == 1 => Ok(v[0]),
                    _ => Err(err(format!("array '{name}' must hold one bool"))),
                },
            }
        };
        let head = match (flag("gaussian")?, flag("unsquashed")?) {
            (false, false) => Head::Deterministic,
            (true, false) => Head::TanhGaussian,
            (true, true) => Head::Gaussian,
            (false, true) => return Err(err("array 'unsquashed' is set but 'gaussian' is not: only a Gaussian policy can be unsquashed".into())),
        };
        let out = layers.last().map_or(0, |l| l.0[1]);
        if head.is_stochastic() && out % 2 != 0 {
            return Err(err(format!("a Gaussian policy's last layer must give [mean, log σ], an even size, not {out}")));
        }
        Ok(Self::from_layers(layers).with_head(head))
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
        assert_eq!(q.head, Head::Deterministic);
    }

    /// A Gaussian head [mean, log σ]: one action; `forward` is tanh(mean); `sample` with a tiny σ
    /// is that too, with a large σ it differs; the flag survives a save/load round trip.
    #[test]
    fn gaussian_head() {
        use rand::SeedableRng;
        let layers = |log_std: f32| vec![(vec![1, 2], vec![0.5, log_std], vec![0.0, 0.0])];
        let mut p = MlpPolicy::from_layers(layers(-1e3)).with_head(Head::TanhGaussian);
        assert_eq!(p.act_dim(), 1);
        let (mut det, mut s) = ([0.0], [0.0]);
        p.forward(&[1.0], &mut det);
        assert!((det[0] - 0.5f64.tanh()).abs() < 1e-7);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        p.sample(&[1.0], &mut rng, &mut s);
        assert!((s[0] - det[0]).abs() < 1e-6, "σ = e^-20 after the clamp: {s:?}");
        let mut wide = MlpPolicy::from_layers(layers(1.0)).with_head(Head::TanhGaussian);
        wide.sample(&[1.0], &mut rng, &mut s);
        assert!((s[0] - det[0]).abs() > 1e-3);
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("policy.npz");
        wide.save(&path).expect("save");
        let q = MlpPolicy::load(&path).expect("load");
        assert!(q.head == Head::TanhGaussian && q.act_dim() == 1);
    }

    /// The unsquashed Gaussian: σ from a sigmoid of ℓ within [e⁻⁶, 1], samples clipped to
    /// ±1 (not squashed), the mean tanh(m); its file keeps the form, and a file that says
    /// `unsquashed` without `gaussian` is refused.
    #[test]
    fn unsquashed_gaussian_head() {
        use rand::SeedableRng;
        assert!((gaussian_log_std(0.0) + 3.0).abs() < 1e-12 && (gaussian_log_std(-1e3) + 6.0).abs() < 1e-12 && gaussian_log_std(1e3).abs() < 1e-12);
        let mut p = MlpPolicy::from_layers(vec![(vec![1, 2], vec![0.5, 0.0], vec![0.0, 1e3])]).with_head(Head::Gaussian);
        let (mut det, mut s) = ([0.0], [0.0]);
        p.forward(&[1.0], &mut det);
        assert!((det[0] - 0.5f64.tanh()).abs() < 1e-7);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let draws: Vec<f64> = (0..2000).map(|_| {
            p.sample(&[1.0], &mut rng, &mut s);
            s[0]
        }).collect();
        // σ = e⁰ = 1 around tanh(0.5) = 0.46: about 30% of draws land past +1 and are clipped to it.
        let at_one = draws.iter().filter(|&&a| a == 1.0).count() as f64 / draws.len() as f64;
        assert!(draws.iter().all(|a| (-1.0..=1.0).contains(a)) && (0.2..0.4).contains(&at_one), "{at_one}");
        let mut narrow = MlpPolicy::from_layers(vec![(vec![1, 2], vec![0.5, 0.0], vec![0.0, -1e3])]).with_head(Head::Gaussian);
        narrow.sample(&[1.0], &mut rng, &mut s);
        assert!((s[0] - det[0]).abs() < 0.02, "σ = e⁻⁶ at most 0.0025: {s:?}");
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("policy.npz");
        p.save(&path).expect("save");
        assert_eq!(MlpPolicy::load(&path).expect("load").head, Head::Gaussian);
        let bad = dir.path().join("bad.npz");
        let arrays = [
            ("layer0_weight", Array::f64(vec![1, 2], vec![0.5, 0.0])),
            ("layer0_bias", Array::f64(vec![2], vec![0.0, 0.0])),
            ("unsquashed", Array::bool(vec![1], vec![true])),
        ];
        write_npz(File::create(&bad).expect("create"), &arrays).expect("write");
        let e = MlpPolicy::load(&bad).expect_err("unsquashed without gaussian");
        assert!(e.contains("'unsquashed'") && e.contains("bad.npz"), "{e}");
    }
}
