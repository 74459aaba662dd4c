//! Dynamic time warping for AWET's early-termination check (spec §3).
//!
//! ```text
//! DTW(x, y) = sqrt( min over warping paths π of  Σ_{(i,j) ∈ π} ‖x_i − y_j‖² )
//! ```
//! (tslearn's `dtw`: squared Euclidean distances summed along the path, square-rooted once at
//! the end), unconstrained unless a Sakoe–Chiba band is given. Sequences are row-major
//! `[len, dim]` slices.

/// Sequences the ET check compares: row-major `[len, dim]`.
#[derive(Debug, Clone, Copy)]
pub struct Seq<'a> {
    pub data: &'a [f64],
    pub dim: usize,
}

impl<'a> Seq<'a> {
    pub fn new(data: &'a [f64], dim: usize) -> Self {
        debug_assert!(dim > 0 && data.len() % dim == 0);
        Seq { data, dim }
    }
    pub fn len(&self) -> usize {
        self.data.len() / self.dim
    }
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
    fn row(&self, i: usize) -> &'a [f64] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

/// Reusable rows, so repeated checks allocate nothing.
#[derive(Debug, Default, Clone)]
pub struct DtwScratch {
    prev: Vec<f64>,
    curr: Vec<f64>,
}

/// Exact DTW distance (tslearn's definition). `band`: Sakoe–Chiba radius in steps, `None` for
/// unconstrained.
pub fn dtw(x: Seq<'_>, y: Seq<'_>, band: Option<usize>) -> f64 {
    dtw_bounded(x, y, band, f64::INFINITY, &mut DtwScratch::default()).unwrap_or(f64::INFINITY)
}

/// DTW with early abandoning: `None` as soon as every path is known to exceed `bound` (the
/// answer is then larger than `bound`); otherwise the exact distance.
pub fn dtw_bounded(
    x: Seq<'_>,
    y: Seq<'_>,
    band: Option<usize>,
    bound: f64,
    scratch: &mut DtwScratch,
) -> Option<f64> {
    assert_eq!(x.dim, y.dim, "DTW needs sequences of the same dimension");
    let (n, m) = (x.len(), y.len());
    if n == 0 || m == 0 {
        return None;
    }
    let bound_sq = bound * bound;
    let (prev, curr) = (&mut scratch.prev, &mut scratch.curr);
    prev.clear();
    prev.resize(m + 1, f64::INFINITY);
    curr.clear();
    curr.resize(m + 1, f64::INFINITY);
    prev[0] = 0.0;
    for i in 0..n {
        curr.fill(f64::INFINITY);
        let (lo, hi) = match band {
            None => (0, m),
            // tslearn's `sakoe_chiba_mask`: the band widens by the length difference.
            Some(r) if n <= m => (i.saturating_sub(r), (i + (m - n) + r + 1).min(m)),
            Some(r) => ((i + r).saturating_sub(n - m + 2 * r).min(m), (i + r + 1).min(m)),
        };
        let xi = x.row(i);
        let mut row_min = f64::INFINITY;
        for j in lo..hi {
            let yj = y.row(j);
            let cost: f64 = xi.iter().zip(yj).map(|(a, b)| (a - b) * (a - b)).sum();
            let best = prev[j].min(prev[j + 1]).min(curr[j]);
            let v = cost + best;
            curr[j + 1] = v;
            row_min = row_min.min(v);
        }
        if row_min > bound_sq {
            return None;
        }
        std::mem::swap(prev, curr);
        // Only the first row may start from the origin.
        prev[0] = f64::INFINITY;
    }
    let d = prev[m];
    if d.is_finite() { Some(d.sqrt()) } else { None }
}

/// How the similarity threshold `S_th` is computed from the expert prefixes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ThresholdVariant {
    /// Eq. 6: the mean DTW over all unordered pairs of distinct experts.
    Paper,
    /// The reference code's loop: `2 Σ_{i=0}^{M−2} Σ_{j=0}^{i} DTW(τ_i, τ_j) / (M² − M)` (includes
    /// the zero self-pairs, leaves out every pair with the last expert).
    Reference,
}

/// The similarity threshold over the expert prefixes.
///
/// ```text
/// paper (eq. 6): S_th = Σ_{i<j} DTW(τ_i, τ_j) / ((M² − M) / 2)
/// reference:     S_th = 2 Σ_{i=0}^{M−2} Σ_{j=0}^{i} DTW(τ_i, τ_j) / (M² − M)
/// ```
pub fn s_th(experts: &[Seq<'_>], variant: ThresholdVariant, band: Option<usize>) -> f64 {
    let m = experts.len();
    if m < 2 {
        return 0.0;
    }
    let pairs = (m * m - m) as f64;
    let mut sum = 0.0;
    match variant {
        ThresholdVariant::Paper => {
            for i in 0..m {
                for j in i + 1..m {
                    sum += dtw(experts[i], experts[j], band);
                }
            }
            sum / (pairs / 2.0)
        }
        ThresholdVariant::Reference => {
            for i in 0..m - 1 {
                for j in 0..=i {
                    sum += dtw(experts[i], experts[j], band);
                }
            }
            2.0 * sum / pairs
        }
    }
}

/// The half-episode check: `S = min over experts of DTW(rollout, prefix)`, abandoning each
/// expert as soon as it cannot beat the best so far (or, when `stop_below` is given, stopping as
/// soon as one expert is within it — enough to decide "keep"). Returns `S` (exact when no early
/// stop happened; otherwise an upper bound that is at most `stop_below`).
pub fn min_dtw(
    rollout: Seq<'_>,
    experts: &[Seq<'_>],
    band: Option<usize>,
    stop_below: Option<f64>,
    scratch: &mut DtwScratch,
) -> f64 {
    let mut best = f64::INFINITY;
    for e in experts {
        if let Some(d) = dtw_bounded(rollout, *e, band, best, scratch) {
            best = best.min(d);
            if stop_below.is_some_and(|s| best <= s) {
                break;
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A hand-computed 1-d case: x = [0, 1, 2], y = [0, 2]; cost matrix of squared distances
    /// [[0, 4], [1, 1], [4, 0]], best path (0,0) (1,0) (2,1) or (0,0) (1,1) (2,1): 0 + 1 + 0 = 1.
    #[test]
    fn hand_computed_1d() {
        let x = [0.0, 1.0, 2.0];
        let y = [0.0, 2.0];
        assert_eq!(dtw(Seq::new(&x, 1), Seq::new(&y, 1), None), 1.0);
    }

    /// A hand-computed 2-d case: the accumulated matrix of x = [(0,0), (1,1)], y = [(0,1), (1,1),
    /// (2,2)] with squared costs [[1, 2, 8], [1, 0, 2]] is [[1, 3, 11], [2, 1, 3]]: DTW = √3.
    #[test]
    fn hand_computed_2d() {
        let x = [0.0, 0.0, 1.0, 1.0];
        let y = [0.0, 1.0, 1.0, 1.0, 2.0, 2.0];
        let d = dtw(Seq::new(&x, 2), Seq::new(&y, 2), None);
        assert!((d - 3f64.sqrt()).abs() < 1e-15, "{d}");
    }

    /// Identical sequences are at distance 0; DTW is symmetric.
    #[test]
    fn identity_and_symmetry() {
        let x = [0.3, -1.0, 2.0, 0.5, 0.1, 0.0];
        let y = [1.0, 0.0, -2.0, 0.4];
        assert_eq!(dtw(Seq::new(&x, 2), Seq::new(&x, 2), None), 0.0);
        let (a, b) = (dtw(Seq::new(&x, 2), Seq::new(&y, 2), None), dtw(Seq::new(&y, 2), Seq::new(&x, 2), None));
        assert!((a - b).abs() < 1e-15);
    }

    /// Early abandoning returns None exactly when the distance exceeds the bound.
    #[test]
    fn bounded_agrees_with_exact() {
        let x = [0.0, 1.0, 2.0, 3.0, 2.0];
        let y = [0.0, 0.5, 2.5, 2.5];
        let exact = dtw(Seq::new(&x, 1), Seq::new(&y, 1), None);
        let mut s = DtwScratch::default();
        assert_eq!(dtw_bounded(Seq::new(&x, 1), Seq::new(&y, 1), None, exact + 1e-9, &mut s), Some(exact));
        assert_eq!(dtw_bounded(Seq::new(&x, 1), Seq::new(&y, 1), None, exact * 0.5, &mut s), None);
    }

    /// Both threshold variants on three 1-d experts with pairwise distances d01 = 1, d02 = 2,
    /// d12 = 1: paper = (1 + 2 + 1) / 3; reference = 2 (d00 + d10 + d11) / 6 = 2 / 6.
    #[test]
    fn thresholds_by_hand() {
        let e = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]];
        let seqs: Vec<Seq<'_>> = e.iter().map(|s| Seq::new(s, 1)).collect();
        assert_eq!(dtw(seqs[0], seqs[1], None), 1.0);
        assert_eq!(dtw(seqs[0], seqs[2], None), 2f64.sqrt());
        let paper = s_th(&seqs, ThresholdVariant::Paper, None);
        assert!((paper - (1.0 + 2f64.sqrt() + 1.0) / 3.0).abs() < 1e-15, "{paper}");
        let reference = s_th(&seqs, ThresholdVariant::Reference, None);
        assert!((reference - 2.0 * 1.0 / 6.0).abs() < 1e-15, "{reference}");
    }

    /// The minimum over experts equals the exact minimum of the individual distances.
    #[test]
    fn min_over_experts() {
        let r = [0.0, 1.0, 2.0];
        let e1 = [5.0, 5.0];
        let e2 = [0.0, 2.0];
        let e3 = [0.0, 1.0, 2.5];
        let experts = [Seq::new(&e1, 1), Seq::new(&e2, 1), Seq::new(&e3, 1)];
        let mut s = DtwScratch::default();
        let best = min_dtw(Seq::new(&r, 1), &experts, None, None, &mut s);
        assert_eq!(best, 0.5);
    }
}
