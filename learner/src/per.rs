//! Prioritised replay for DDPGfD (Večerík et al. 2017, after Schaul et al. 2016): one
//! distribution over D_E's rows and D_A's slots together, each row drawn with probability
//! `P(i) = p_i^α / Σ_k p_k^α`, its critic loss weighted by `w_i = (N · P(i))^−β / max_batch w`,
//! and its priority set after the update to
//!
//! ```text
//! p_i = δ_i² + ε + ε_D · [i is a demonstration]
//! ```
//!
//! with δ_i the row's TD error. Rows not yet drawn (the demonstrations at the start, each new
//! D_A slot) get the largest priority seen so far. Večerík et al.'s priority also adds
//! `λ3 |∇_a Q|²`, the actor loss's gradient at the row; that term is not implemented.
//!
//! Leaves `0..n_E` are D_E's rows, `n_E..n_E + capacity` D_A's slots (ring indices).

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::buffer::{AgentBuffer, Batch, ExpertBuffer};
use crate::checkpoint::{CheckpointError, Tensors};

/// The replay's constants: `rlfd.per_alpha`, `rlfd.per_beta`, `rlfd.per_eps`, `rlfd.per_eps_demo`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PerParams {
    pub alpha: f64,
    pub beta: f64,
    pub eps: f64,
    pub eps_demo: f64,
}

/// A sum tree over `leaves` priorities (stored as `p^α`), a power of two wide.
#[derive(Debug, Clone, PartialEq)]
struct SumTree {
    width: usize,
    /// `[1, 2 width)`: node `k`'s children are `2k` and `2k + 1`; leaf `i` is `width + i`.
    nodes: Vec<f64>,
}

impl SumTree {
    fn new(leaves: usize) -> Self {
        let width = leaves.max(1).next_power_of_two();
        SumTree { width, nodes: vec![0.0; 2 * width] }
    }

    fn set(&mut self, i: usize, v: f64) {
        let mut k = self.width + i;
        self.nodes[k] = v;
        while k > 1 {
            k /= 2;
            self.nodes[k] = self.nodes[2 * k] + self.nodes[2 * k + 1];
        }
    }

    fn get(&self, i: usize) -> f64 {
        self.nodes[self.width + i]
    }

    fn total(&self) -> f64 {
        self.nodes[1]
    }

    /// The leaf where the running sum passes `u` (in `[0, total)`), among those with mass.
    fn find(&self, mut u: f64) -> usize {
        let mut k = 1;
        while k < self.width {
            let left = self.nodes[2 * k];
            if u < left || self.nodes[2 * k + 1] <= 0.0 {
                k *= 2;
            } else {
                u -= left;
                k = 2 * k + 1;
            }
        }
        k - self.width
    }
}

/// What a checkpoint keeps besides the leaves (`per/priorities`, f64).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PerState {
    n_expert: usize,
    capacity: usize,
    max_priority: f64,
    /// D_A's write position and length when its slots were last synced.
    seen_head: usize,
    seen_len: usize,
}

/// The prioritised replay's state: the tree, the rows of the last batch and their weights.
#[derive(Debug, Clone)]
pub struct Prioritized {
    params: PerParams,
    n_expert: usize,
    capacity: usize,
    tree: SumTree,
    state: PerState,
    /// Leaves of the last batch, its D_A rows first, then its D_E rows (the order of the
    /// joined batch the update sees).
    drawn: Vec<usize>,
    /// Their importance-sampling weights, in the same order.
    pub weights: Vec<f32>,
    scratch: Vec<usize>,
}

impl Prioritized {
    /// Every demonstration at priority 1 (the largest so far), D_A empty.
    pub fn new(params: PerParams, n_expert: usize, capacity: usize) -> Self {
        let mut tree = SumTree::new(n_expert + capacity);
        for i in 0..n_expert {
            tree.set(i, 1.0);
        }
        let state = PerState { n_expert, capacity, max_priority: 1.0, seen_head: 0, seen_len: 0 };
        Prioritized { params, n_expert, capacity, tree, state, drawn: Vec::new(), weights: Vec::new(), scratch: Vec::new() }
    }

    /// Gives D_A's slots written since the last call the largest priority so far (fewer than
    /// D_A's capacity are written between two batches: a rollout is at most T steps).
    fn sync(&mut self, d_a: &AgentBuffer) {
        let (head, len) = d_a.position();
        let cap = self.capacity;
        let new = (head + cap - self.state.seen_head) % cap;
        let top = self.state.max_priority.powf(self.params.alpha);
        for k in 0..new {
            self.tree.set(self.n_expert + (head + cap - 1 - k) % cap, top);
        }
        (self.state.seen_head, self.state.seen_len) = (head, len);
    }

    /// Draws `n` rows of D_A ∪ D_E by priority (one from each of `n` equal slices of the total
    /// mass) into `batch_a` and `batch_e`, and their weights into [`Prioritized::weights`].
    pub fn sample(&mut self, rng: &mut impl Rng, n: usize, d_a: &AgentBuffer, d_e: &ExpertBuffer, batch_a: &mut Batch, batch_e: &mut Batch) {
        self.sync(d_a);
        let total = self.tree.total();
        let slice = total / n as f64;
        self.scratch.clear();
        for k in 0..n {
            let u = (k as f64 + rng.random::<f64>()) * slice;
            self.scratch.push(self.tree.find(u.min(total * (1.0 - 1e-12))));
        }
        // D_A's rows first, as the joined batch has them.
        self.drawn.clear();
        self.drawn.extend(self.scratch.iter().copied().filter(|&l| l >= self.n_expert));
        let agent_rows: Vec<usize> = self.drawn.iter().map(|&l| l - self.n_expert).collect();
        self.drawn.extend(self.scratch.iter().copied().filter(|&l| l < self.n_expert));
        let expert_rows: Vec<usize> = self.drawn[agent_rows.len()..].to_vec();
        d_a.gather(&agent_rows, batch_a);
        d_e.gather(&expert_rows, batch_e);
        let rows = (self.n_expert + d_a.len()) as f64;
        let w: Vec<f64> = self.drawn.iter().map(|&l| (rows * self.tree.get(l) / total).powf(-self.params.beta)).collect();
        let top = w.iter().copied().fold(0.0f64, f64::max);
        self.weights.clear();
        self.weights.extend(w.iter().map(|v| (v / top) as f32));
    }

    /// Sets the last batch's priorities from its TD errors (in its order).
    pub fn update(&mut self, td: &[f32]) {
        for (&leaf, &d) in self.drawn.iter().zip(td) {
            let demo = if leaf < self.n_expert { self.params.eps_demo } else { 0.0 };
            let p = (d as f64) * (d as f64) + self.params.eps + demo;
            if p.is_finite() {
                self.state.max_priority = self.state.max_priority.max(p);
                self.tree.set(leaf, p.powf(self.params.alpha));
            }
        }
    }

    pub fn save(&self, t: &mut Tensors) -> PerState {
        let leaves: Vec<f64> = (0..self.n_expert + self.capacity).map(|i| self.tree.get(i)).collect();
        t.put_f64("per/priorities", &[leaves.len()], &leaves);
        self.state.clone()
    }

    /// The replay [`Prioritized::save`] wrote.
    pub fn restore(params: PerParams, t: &Tensors, s: &PerState) -> Result<Self, CheckpointError> {
        let (_, leaves) = t.f64("per/priorities")?;
        let rows = s.n_expert.checked_add(s.capacity).filter(|&n| n == leaves.len());
        if rows.is_none() {
            return Err(CheckpointError::field("per/priorities", format!("{} values, expected {} demonstrations and {} slots", leaves.len(), s.n_expert, s.capacity)));
        }
        if let Some(bad) = leaves.iter().find(|v| !v.is_finite() || **v < 0.0) {
            return Err(CheckpointError::field("per/priorities", format!("holds {bad}")));
        }
        if !(s.max_priority.is_finite() && s.max_priority > 0.0) || s.seen_head >= s.capacity.max(1) || s.seen_len > s.capacity {
            return Err(CheckpointError::field("per", format!("inconsistent state {s:?}")));
        }
        let mut per = Prioritized::new(params, s.n_expert, s.capacity);
        for (i, &v) in leaves.iter().enumerate() {
            per.tree.set(i, v);
        }
        per.state = s.clone();
        Ok(per)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use awet_common::demos::DemoSet;
    use awet_common::tasks::TaskName;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const PARAMS: PerParams = PerParams { alpha: 1.0, beta: 1.0, eps: 1e-6, eps_demo: 0.0 };

    /// D_E of two one-step demonstrations with observations 100 and 101; D_A of `n` one-step
    /// transitions with observations 0, 1, … (capacity 4).
    fn buffers(n: usize) -> (ExpertBuffer, AgentBuffer) {
        let demos = DemoSet {
            task: TaskName::Pendulum,
            obs_dim: 1,
            act_dim: 1,
            observations: vec![100.0, 101.0],
            next_observations: vec![100.0, 101.0],
            actions: vec![0.0, 0.0],
            rewards: vec![0.0, 0.0],
            terminations: vec![false, false],
            truncations: vec![true, true],
            episode_lengths: vec![1, 1],
            episode_seeds: vec![0, 1],
        };
        let d_e = ExpertBuffer::new(&demos, 2, 0.9, crate::config::QeTail::Eq1, &mut ChaCha8Rng::seed_from_u64(0));
        let mut d_a = AgentBuffer::new(1, 1, 4);
        for i in 0..n {
            d_a.push(&[i as f32], &[0.0], 0.0, &[i as f32], false);
        }
        (d_e, d_a)
    }

    /// Observations of a draw, D_A's rows then D_E's.
    fn draw(per: &mut Prioritized, rng: &mut ChaCha8Rng, n: usize, d_a: &AgentBuffer, d_e: &ExpertBuffer) -> Vec<f32> {
        let (mut a, mut e) = (Batch::default(), Batch::default());
        per.sample(rng, n, d_a, d_e, &mut a, &mut e);
        a.obs.iter().chain(&e.obs).copied().collect()
    }

    #[test]
    fn sum_tree_finds_by_mass() {
        let mut t = SumTree::new(3);
        for (i, p) in [1.0, 0.0, 3.0].into_iter().enumerate() {
            t.set(i, p);
        }
        assert_eq!((t.total(), t.width), (4.0, 4));
        assert_eq!([0.5, 0.99, 1.0, 3.9].map(|u| t.find(u)), [0, 0, 2, 2], "a leaf without mass is never found");
    }

    /// New rows start at the largest priority; after an update a row is drawn in proportion to
    /// δ² + ε (α = 1), and its weight is (N P)^−β over the batch's largest.
    #[test]
    fn draws_follow_priorities_and_weights_correct_them() {
        let (d_e, mut d_a) = buffers(2);
        let mut per = Prioritized::new(PARAMS, d_e.len(), d_a.capacity());
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        // Four rows at priority 1: one per slice of the mass, each exactly once.
        let mut first = draw(&mut per, &mut rng, 4, &d_a, &d_e);
        first.sort_by(f32::total_cmp);
        assert_eq!(first, [0.0, 1.0, 100.0, 101.0]);
        assert!(per.weights.iter().all(|&w| w == 1.0), "{:?}", per.weights);
        // δ = 3 on D_A's row 1, 0 elsewhere: priorities 9, ε, ε, ε.
        let td: Vec<f32> = per.drawn.iter().map(|&l| if l == 2 + 1 { 3.0 } else { 0.0 }).collect();
        per.update(&td);
        let many: Vec<f32> = (0..200).flat_map(|_| draw(&mut per, &mut rng, 4, &d_a, &d_e)).collect();
        assert!(many.iter().all(|&o| o == 1.0), "all mass on the one row: {:?}", &many[..8]);
        // A new D_A row comes in at the largest priority so far (9): half the mass.
        d_a.push(&[2.0], &[0.0], 0.0, &[2.0], false);
        let obs = draw(&mut per, &mut rng, 2, &d_a, &d_e);
        assert_eq!(obs, [1.0, 2.0], "one draw per half of the mass");
        assert_eq!(per.weights, [1.0, 1.0]);
        // ε_D: a demonstration's priority gains it.
        let mut demo = Prioritized::new(PerParams { eps_demo: 1.0, ..PARAMS }, d_e.len(), d_a.capacity());
        let _ = draw(&mut demo, &mut rng, 5, &d_a, &d_e);
        demo.update(&[0.0; 5]);
        let p: Vec<f64> = (0..5).map(|i| demo.tree.get(i)).collect();
        assert!((p[0] - (1.0 + 1e-6)).abs() < 1e-12 && (p[2] - 1e-6).abs() < 1e-12, "{p:?}");
        // Unequal priorities: weights (N P)^−1 over the largest.
        let mut w = Prioritized::new(PARAMS, d_e.len(), d_a.capacity());
        let _ = draw(&mut w, &mut rng, 5, &d_a, &d_e);
        let td: Vec<f32> = w.drawn.iter().map(|&l| if l == 0 { 1.0 } else { 0.5 }).collect();
        w.update(&td);
        let _ = draw(&mut w, &mut rng, 5, &d_a, &d_e);
        let at = |leaf: usize| w.weights[w.drawn.iter().position(|&l| l == leaf).expect("drawn")];
        assert!((at(2) - 1.0).abs() < 1e-6 && (at(0) as f64 - (0.25 + 1e-6) / (1.0 + 1e-6)).abs() < 1e-5, "{:?} {:?}", w.drawn, w.weights);
    }

    /// A checkpoint's replay restores to the same draws; a broken one is refused, naming it.
    #[test]
    fn restores_and_refuses_broken_state() {
        let (d_e, d_a) = buffers(3);
        let mut per = Prioritized::new(PARAMS, d_e.len(), d_a.capacity());
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let _ = draw(&mut per, &mut rng, 3, &d_a, &d_e);
        per.update(&[0.1, 2.0, 0.3]);
        let mut t = Tensors::default();
        let s = per.save(&mut t);
        let mut back = Prioritized::restore(PARAMS, &t, &s).expect("restore");
        let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(3), ChaCha8Rng::seed_from_u64(3));
        assert_eq!(draw(&mut per, &mut r1, 4, &d_a, &d_e), draw(&mut back, &mut r2, 4, &d_a, &d_e));
        assert_eq!(per.weights, back.weights);
        let mut bad = Tensors::default();
        bad.put_f64("per/priorities", &[6], &[1.0, -1.0, 0.0, 0.0, 0.0, 0.0]);
        let e = Prioritized::restore(PARAMS, &bad, &s).expect_err("negative").to_string();
        assert!(e.contains("per/priorities"), "{e}");
        bad.put_f64("per/priorities", &[5], &[1.0; 5]);
        assert!(Prioritized::restore(PARAMS, &bad, &s).is_err(), "wrong length");
        let broken = PerState { seen_head: 9, ..s };
        assert!(Prioritized::restore(PARAMS, &t, &broken).is_err(), "a head past the ring");
    }
}
