//! Our DTW against `tslearn.metrics.dtw` on random multivariate sequences of several lengths and
//! dimensions, unconstrained and with a Sakoe–Chiba band: equal within 1e-5 relative.

use awet_common::dtw::{dtw, Seq};
use awet_tests::python_json;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Random pairs, unconstrained and banded, compared with tslearn.
#[test]
fn dtw_matches_tslearn() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut cases = Vec::new();
    for &dim in &[1usize, 3, 10, 23] {
        for &(n, m) in &[(5usize, 5usize), (26, 25), (12, 30), (30, 9)] {
            for radius in [None, Some(3usize)] {
                let x: Vec<f64> = (0..n * dim).map(|_| rng.random_range(-2.0..2.0)).collect();
                let y: Vec<f64> = (0..m * dim).map(|_| rng.random_range(-2.0..2.0)).collect();
                cases.push((x, y, dim, radius));
            }
        }
    }
    let request: Vec<serde_json::Value> = cases
        .iter()
        .map(|(x, y, dim, r)| {
            serde_json::json!({
                "x": x.chunks(*dim).collect::<Vec<_>>(),
                "y": y.chunks(*dim).collect::<Vec<_>>(),
                "radius": r,
            })
        })
        .collect();
    let theirs: Vec<f64> =
        serde_json::from_value(python_json("tests/python/tslearn_dtw.py", &serde_json::Value::Array(request))).expect("distances");
    assert_eq!(theirs.len(), cases.len());
    for ((x, y, dim, r), t) in cases.iter().zip(&theirs) {
        let ours = dtw(Seq::new(x, *dim), Seq::new(y, *dim), *r);
        let rel = (ours - t).abs() / t.abs().max(1e-12);
        assert!(rel < 1e-5, "dim {dim}, lengths {} x {}, band {r:?}: ours {ours}, tslearn {t}", x.len() / dim, y.len() / dim);
    }
}
