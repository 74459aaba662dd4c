//! The networks' MLP shape (ReLU hidden layers, linear output) with a hand-written forward and
//! backward on flat `f32` buffers, for the update's hot path (`network.update = "dense"`).
//!
//! burn's autodiff records a graph per pass, allocates every intermediate and runs bias, ReLU
//! and their gradients as separate passes over memory. Here a layer's forward is one matrix
//! product (the `gemm` crate, which burn's flex backend also calls) and one pass that adds the
//! bias and applies ReLU; its backward is the two products `xᵀ·δ` and `δ·Wᵀ`, the bias's column
//! sum and the ReLU mask, into buffers kept from one update to the next ([`Trace`],
//! [`Grads`]). Layouts are burn's: a layer's weight is `[in, out]` row-major, its bias `[out]`,
//! so weights move between the two without reordering. The agent's test checks these
//! gradients against burn's autodiff on random batches.

/// One linear layer: `y = x·W + b`, `W` `[inp, out]` row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    pub inp: usize,
    pub out: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

/// An MLP: ReLU after every layer but the last.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseMlp {
    pub layers: Vec<Dense>,
}

/// What a forward pass keeps for its backward: every layer's input (the last layer's output
/// at the end), and the backward's deltas. Sized on first use and reused.
#[derive(Debug, Default)]
pub struct Trace {
    rows: usize,
    /// `acts[0]`: the input; `acts[i + 1]`: layer `i`'s output (after ReLU for hidden layers).
    acts: Vec<Vec<f32>>,
    /// `delta[i]`: the loss's gradient with respect to layer `i`'s pre-activation output.
    delta: Vec<Vec<f32>>,
}

/// One gradient (or Adam moment) per weight and bias, in layer order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Grads {
    pub layers: Vec<(Vec<f32>, Vec<f32>)>,
}

impl Grads {
    pub fn zeros_like(net: &DenseMlp) -> Self {
        Grads { layers: net.layers.iter().map(|l| (vec![0.0; l.w.len()], vec![0.0; l.b.len()])).collect() }
    }

    /// `self += other`, element by element.
    pub fn add(&mut self, other: &Grads) {
        for ((w, b), (ow, ob)) in self.layers.iter_mut().zip(&other.layers) {
            w.iter_mut().zip(ow).for_each(|(a, b)| *a += b);
            b.iter_mut().zip(ob).for_each(|(a, b)| *a += b);
        }
    }

    /// Every value, weights then bias per layer (tests).
    pub fn flat(&self) -> Vec<f32> {
        self.layers.iter().flat_map(|(w, b)| w.iter().chain(b).copied()).collect()
    }
}

impl Trace {
    /// The input buffer for a pass over `rows` rows of `net`'s input width, for the caller to
    /// fill (its values are whatever the last pass left).
    pub fn input(&mut self, net: &DenseMlp, rows: usize) -> &mut [f32] {
        self.shape_for(net, rows);
        &mut self.acts[0]
    }

    /// The input of the last pass, as [`Trace::input`] was filled for it.
    pub fn filled_input(&self) -> &[f32] {
        self.acts.first().map_or(&[], Vec::as_slice)
    }

    /// The last forward pass's output, `[rows, out]`.
    pub fn output(&self) -> &[f32] {
        self.acts.last().map_or(&[], Vec::as_slice)
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    fn shape_for(&mut self, net: &DenseMlp, rows: usize) {
        let n = net.layers.len();
        self.acts.resize_with(n + 1, Vec::new);
        self.delta.resize_with(n, Vec::new);
        self.acts[0].resize(rows * net.layers[0].inp, 0.0);
        for (i, l) in net.layers.iter().enumerate() {
            self.acts[i + 1].resize(rows * l.out, 0.0);
            self.delta[i].resize(rows * l.out, 0.0);
        }
        self.rows = rows;
    }
}

/// `dst[m×n] = lhs[m×k] · rhs[k×n]` (`+=` with `accumulate`), every matrix given as a slice
/// and its (row, column) strides. Bounds are checked against the slices before the call.
#[allow(clippy::too_many_arguments)]
fn matmul(m: usize, n: usize, k: usize, dst: &mut [f32], dst_s: (usize, usize), accumulate: bool, lhs: &[f32], lhs_s: (usize, usize), rhs: &[f32], rhs_s: (usize, usize)) {
    if m == 0 || n == 0 {
        return;
    }
    let last = |rows: usize, cols: usize, (rs, cs): (usize, usize)| (rows - 1) * rs + (cols - 1) * cs;
    assert!(last(m, n, dst_s) < dst.len(), "matmul: destination out of bounds");
    if k == 0 {
        if !accumulate {
            (0..m).for_each(|i| (0..n).for_each(|j| dst[i * dst_s.0 + j * dst_s.1] = 0.0));
        }
        return;
    }
    assert!(last(m, k, lhs_s) < lhs.len() && last(k, n, rhs_s) < rhs.len(), "matmul: operand out of bounds");
    // SAFETY: every index the product reads or writes is within the slices (checked above),
    // `dst` is borrowed mutably so it overlaps neither operand, and no parallelism is asked.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dst_s.1 as isize,
            dst_s.0 as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_s.1 as isize,
            lhs_s.0 as isize,
            rhs.as_ptr(),
            rhs_s.1 as isize,
            rhs_s.0 as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

impl DenseMlp {
    /// From layers as [`crate::nets::Mlp::export`] gives them: `([in, out], weight, bias)`.
    pub fn from_layers(layers: &[(Vec<usize>, Vec<f32>, Vec<f32>)]) -> Self {
        DenseMlp { layers: layers.iter().map(|(shape, w, b)| Dense { inp: shape[0], out: shape[1], w: w.clone(), b: b.clone() }).collect() }
    }

    /// The layers as [`crate::nets::Mlp::import`] takes them.
    pub fn export(&self) -> Vec<(Vec<usize>, Vec<f32>, Vec<f32>)> {
        self.layers.iter().map(|l| (vec![l.inp, l.out], l.w.clone(), l.b.clone())).collect()
    }

    pub fn input_dim(&self) -> usize {
        self.layers[0].inp
    }

    pub fn output_dim(&self) -> usize {
        self.layers.last().map_or(0, |l| l.out)
    }

    /// Forward over the rows of `t`'s input ([`Trace::input`]); the output is
    /// [`Trace::output`]. Keeps every layer's activations for [`DenseMlp::backward`].
    pub fn forward(&self, t: &mut Trace) {
        let rows = t.rows;
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            let (before, after) = t.acts.split_at_mut(i + 1);
            let (x, y) = (&before[i], &mut after[0]);
            matmul(rows, l.out, l.inp, y, (l.out, 1), false, x, (l.inp, 1), &l.w, (l.out, 1));
            // Bias and ReLU in one pass.
            for row in y.chunks_exact_mut(l.out) {
                if i < last {
                    // `v < 0`, not `max`: a NaN stays NaN, so a non-finite loss is still seen.
                    row.iter_mut().zip(&l.b).for_each(|(v, b)| {
                        let z = *v + b;
                        *v = if z < 0.0 { 0.0 } else { z };
                    });
                } else {
                    row.iter_mut().zip(&l.b).for_each(|(v, b)| *v += b);
                }
            }
        }
    }

    /// Backward of the last [`DenseMlp::forward`] on `t`, from `d_out`, the loss's gradient
    /// with respect to the output (`[rows, out]`). Writes the weights' and biases' gradients
    /// into `grads` (overwriting) when given, and the gradient with respect to input columns
    /// `cols` into `d_input` (`[rows, cols.len()]`) when given.
    pub fn backward(&self, t: &mut Trace, d_out: &[f32], grads: Option<&mut Grads>, mut d_input: Option<(std::ops::Range<usize>, &mut [f32])>) {
        let rows = t.rows;
        let n = self.layers.len();
        t.delta[n - 1].copy_from_slice(d_out);
        let mut grads = grads;
        for i in (0..n).rev() {
            let l = &self.layers[i];
            if let Some(g) = grads.as_deref_mut() {
                let (gw, gb) = &mut g.layers[i];
                // dW = xᵀ·δ: x is [rows, inp], so xᵀ has strides (1, inp).
                matmul(l.inp, l.out, rows, gw, (l.out, 1), false, &t.acts[i], (1, l.inp), &t.delta[i], (l.out, 1));
                gb.iter_mut().for_each(|v| *v = 0.0);
                for row in t.delta[i].chunks_exact(l.out) {
                    gb.iter_mut().zip(row).for_each(|(g, d)| *g += d);
                }
            }
            if i > 0 {
                // δ_{i−1} = (δ_i·Wᵀ) ⊙ [x > 0]: Wᵀ has strides (1, out).
                let (below, above) = t.delta.split_at_mut(i);
                let d = &mut below[i - 1];
                matmul(rows, l.inp, l.out, d, (l.inp, 1), false, &above[0], (l.out, 1), &l.w, (1, l.out));
                // A select, not a branch: it vectorizes, and the signs of x are a coin toss.
                d.iter_mut().zip(&t.acts[i]).for_each(|(d, &x)| *d = if x > 0.0 { *d } else { 0.0 });
            } else if let Some((cols, dx)) = d_input.as_mut().map(|(c, dx)| (c.clone(), &mut **dx)) {
                // Only the columns asked for: the rows `cols` of W.
                let w = &l.w[cols.start * l.out..cols.end * l.out];
                matmul(rows, cols.len(), l.out, dx, (cols.len(), 1), false, &t.delta[0], (l.out, 1), w, (1, l.out));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn net(rng: &mut impl Rng, sizes: &[usize]) -> DenseMlp {
        DenseMlp {
            layers: sizes
                .windows(2)
                .map(|s| Dense { inp: s[0], out: s[1], w: (0..s[0] * s[1]).map(|_| rng.random_range(-0.5..0.5)).collect(), b: (0..s[1]).map(|_| rng.random_range(-0.5..0.5)).collect() })
                .collect(),
        }
    }

    /// The output of a forward pass, by plain loops.
    fn reference_forward(net: &DenseMlp, x: &[f32], rows: usize) -> Vec<f32> {
        let mut h = x.to_vec();
        for (i, l) in net.layers.iter().enumerate() {
            let mut y = vec![0.0f32; rows * l.out];
            for r in 0..rows {
                for j in 0..l.out {
                    let mut s = l.b[j] as f64;
                    for k in 0..l.inp {
                        s += h[r * l.inp + k] as f64 * l.w[k * l.out + j] as f64;
                    }
                    y[r * l.out + j] = if i + 1 < net.layers.len() { s.max(0.0) as f32 } else { s as f32 };
                }
            }
            h = y;
        }
        h
    }

    /// Forward matches plain loops; backward matches central differences of
    /// `L = Σ c ⊙ output` in the weights, biases and input columns.
    #[test]
    fn forward_and_backward_match_plain_arithmetic() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let sizes = [7, 13, 11, 3];
        let mut mlp = net(&mut rng, &sizes);
        let rows = 9;
        let x: Vec<f32> = (0..rows * 7).map(|_| rng.random_range(-1.0..1.0)).collect();
        let c: Vec<f32> = (0..rows * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut t = Trace::default();
        t.input(&mlp, rows).copy_from_slice(&x);
        mlp.forward(&mut t);
        let want = reference_forward(&mlp, &x, rows);
        assert!(t.output().iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5), "forward differs");

        let mut g = Grads::zeros_like(&mlp);
        let mut dx = vec![0.0; rows * 2];
        mlp.backward(&mut t, &c, Some(&mut g), Some((4..6, &mut dx)));
        let loss = |m: &DenseMlp, x: &[f32]| reference_forward(m, x, rows).iter().zip(&c).map(|(o, c)| (o * c) as f64).sum::<f64>();
        let h = 1e-3f32;
        let mut checked = 0;
        // Central difference of the loss in one parameter, `param` picking it out of the net.
        let fd = |mlp: &mut DenseMlp, param: &dyn Fn(&mut DenseMlp) -> &mut f32| {
            let p0 = *param(mlp);
            *param(mlp) = p0 + h;
            let up = loss(mlp, &x);
            *param(mlp) = p0 - h;
            let down = loss(mlp, &x);
            *param(mlp) = p0;
            (up - down) / (2.0 * h as f64)
        };
        for li in 0..mlp.layers.len() {
            for wi in (0..mlp.layers[li].w.len()).step_by(7) {
                let d = fd(&mut mlp, &|m| &mut m.layers[li].w[wi]);
                assert!((d - g.layers[li].0[wi] as f64).abs() < 2e-3, "layer {li} weight {wi}: {d} vs {}", g.layers[li].0[wi]);
                checked += 1;
            }
            for bi in 0..mlp.layers[li].b.len() {
                let d = fd(&mut mlp, &|m| &mut m.layers[li].b[bi]);
                assert!((d - g.layers[li].1[bi] as f64).abs() < 2e-3, "layer {li} bias {bi}: {d} vs {}", g.layers[li].1[bi]);
            }
        }
        assert!(checked > 20);
        for r in 0..rows {
            for (ci, col) in (4..6).enumerate() {
                let mut xp = x.clone();
                xp[r * 7 + col] += h;
                let mut xm = x.clone();
                xm[r * 7 + col] -= h;
                let fd = (loss(&mlp, &xp) - loss(&mlp, &xm)) / (2.0 * h as f64);
                assert!((fd - dx[r * 2 + ci] as f64).abs() < 2e-3, "input row {r} col {col}: {fd} vs {}", dx[r * 2 + ci]);
            }
        }
        // A second backward overwrites: the same gradients again, not twice them.
        let first = g.clone();
        mlp.backward(&mut t, &c, Some(&mut g), None);
        assert_eq!(first, g);
    }
}
