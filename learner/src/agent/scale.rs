//! The networks' fixed input scaling (`network.obs_norm = "demos"`).

/// `(s − mean) / scale` per observation dimension, applied to every network input.
#[derive(Debug, Clone, PartialEq)]
pub struct InputScale {
    pub mean: Vec<f32>,
    pub scale: Vec<f32>,
}

impl InputScale {
    /// Mean and standard deviation of each dimension of `rows` (`dim` values per row); a
    /// dimension that does not vary keeps scale 1.
    pub fn fit<'a>(rows: impl Iterator<Item = &'a [f64]>, dim: usize) -> Self {
        let (mut n, mut sum, mut sq) = (0usize, vec![0.0f64; dim], vec![0.0f64; dim]);
        for row in rows {
            n += 1;
            for (i, &v) in row.iter().enumerate().take(dim) {
                sum[i] += v;
                sq[i] += v * v;
            }
        }
        let n = n.max(1) as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let scale = sq.iter().zip(&mean).map(|(q, m)| (q / n - m * m).max(0.0).sqrt()).map(|sd| if sd > 1e-6 { sd as f32 } else { 1.0 });
        InputScale { mean: mean.iter().map(|&m| m as f32).collect(), scale: scale.collect() }
    }

    /// The rows scaled.
    pub(super) fn apply(&self, rows: &[f32]) -> Vec<f32> {
        let d = self.mean.len();
        rows.iter().enumerate().map(|(k, v)| (v - self.mean[k % d]) / self.scale[k % d]).collect()
    }

    /// A first layer (`[in, out]` weight, bias) that takes raw observations and computes what
    /// `layer` computes on scaled ones: `W' = W / scale` by input row, `b' = b − Σ_i W'_i mean_i`.
    pub(super) fn fold(&self, (shape, mut w, mut b): (Vec<usize>, Vec<f32>, Vec<f32>)) -> (Vec<usize>, Vec<f32>, Vec<f32>) {
        let out = shape.get(1).copied().unwrap_or(0);
        for (i, (m, sc)) in self.mean.iter().zip(&self.scale).enumerate() {
            for j in 0..out {
                w[i * out + j] /= sc;
                b[j] -= w[i * out + j] * m;
            }
        }
        (shape, w, b)
    }
}
