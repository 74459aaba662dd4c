//! The two replay buffers: D_E, the expert demonstrations with their Monte-Carlo returns Q_E
//! (eq. 1), and D_A, a ring of the agent's kept transitions. Both sample uniformly, seeded, into
//! a reused [`Batch`] of contiguous rows, so sampling allocates nothing.

use awet_common::demos::DemoSet;
use awet_common::rollout::Episode;
use rand::Rng;

use crate::checkpoint::{CheckpointError, Tensors};

use crate::awet::mc_returns;
use crate::config::QeTail;

/// A batch of transitions, row-major, reused between updates.
#[derive(Debug, Clone, Default)]
pub struct Batch {
    pub len: usize,
    /// `[len, obs_dim]`
    pub obs: Vec<f32>,
    /// `[len, act_dim]`, normalized
    pub act: Vec<f32>,
    /// `[len]`
    pub rew: Vec<f32>,
    /// `[len, obs_dim]`
    pub next_obs: Vec<f32>,
    /// `[len]`: 1 where the MDP terminated
    pub done: Vec<f32>,
    /// `[len]`: Monte-Carlo return (expert batches only)
    pub q_e: Vec<f32>,
    /// `[len]`: the n-step return `Σ_{i<k} γ^i r_{t+i}` ([`NStep`]; empty without it)
    pub rew_n: Vec<f32>,
    /// `[len, obs_dim]`: the observation after those k steps
    pub next_obs_n: Vec<f32>,
    /// `[len]`: `γ^k`, or 0 where the episode terminated within the k steps
    pub disc_n: Vec<f32>,
}

impl Batch {
    /// `a`'s rows then `b`'s, into this batch's storage.
    pub fn join(&mut self, a: &Batch, b: &Batch) {
        fn cat(out: &mut Vec<f32>, a: &[f32], b: &[f32]) {
            out.clear();
            out.extend_from_slice(a);
            out.extend_from_slice(b);
        }
        self.len = a.len + b.len;
        cat(&mut self.obs, &a.obs, &b.obs);
        cat(&mut self.act, &a.act, &b.act);
        cat(&mut self.rew, &a.rew, &b.rew);
        cat(&mut self.next_obs, &a.next_obs, &b.next_obs);
        cat(&mut self.done, &a.done, &b.done);
        cat(&mut self.q_e, &a.q_e, &b.q_e);
        cat(&mut self.rew_n, &a.rew_n, &b.rew_n);
        cat(&mut self.next_obs_n, &a.next_obs_n, &b.next_obs_n);
        cat(&mut self.disc_n, &a.disc_n, &b.disc_n);
    }

    /// Whether the rows carry n-step returns ([`NStep`]).
    pub fn has_n_step(&self) -> bool {
        self.len > 0 && self.disc_n.len() == self.len
    }
}

/// DDPGfD's n-step returns (Večerík et al. 2017), stored beside each transition: from row t of
/// an episode, `k = min(n, steps left)` steps, cut at a terminal step within them; the return
/// `R = Σ_{i<k} γ^i r_{t+i}` (summed in f64), the observation after the k-th step, and the
/// factor `γ^k` of the bootstrap there (0 when the episode terminated).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NStep {
    pub n: usize,
    pub gamma: f64,
}

impl NStep {
    /// The config's n-step returns: `rlfd.n_step` over 1 (DDPGfD), with `online.gamma`.
    pub fn of(cfg: &crate::config::Config) -> Option<NStep> {
        (cfg.rlfd.n_step > 1).then_some(NStep { n: cfg.rlfd.n_step, gamma: cfg.online.gamma })
    }

    /// Row `t`'s `(R, index of its last step, γ^k or 0)` in an episode of `steps` rows whose
    /// rewards are `rew` and whose step `j` is terminal where `done(j)`.
    fn row<T: Scalar>(&self, t: usize, steps: usize, rew: &[T], done: impl Fn(usize) -> bool) -> (f32, usize, f32) {
        let (mut ret, mut disc, mut j) = (0.0f64, 1.0f64, t);
        loop {
            ret += disc * rew[j].to_f32() as f64;
            disc *= self.gamma;
            if done(j) {
                return (ret as f32, j, 0.0);
            }
            if j + 1 == steps || j + 1 - t == self.n {
                return (ret as f32, j, disc as f32);
            }
            j += 1;
        }
    }
}

/// An element of the rows D_A stores (as f32): f64 from the trainer's episodes, f32 off the wire.
pub trait Scalar: Copy {
    fn to_f32(self) -> f32;
}

impl Scalar for f32 {
    fn to_f32(self) -> f32 {
        self
    }
}

impl Scalar for f64 {
    fn to_f32(self) -> f32 {
        self as f32
    }
}

/// One rollout's rows, row-major: `obs` and `next_obs` `[steps, obs_dim]`, `act`
/// `[steps, act_dim]`, `rew` `[steps]`.
#[derive(Debug, Clone, Copy)]
pub struct Rows<'a, T> {
    pub steps: usize,
    pub obs: &'a [T],
    pub act: &'a [T],
    pub rew: &'a [T],
    pub next_obs: &'a [T],
}

/// Transitions stored column by column.
#[derive(Debug, Clone)]
struct Store {
    obs_dim: usize,
    act_dim: usize,
    obs: Vec<f32>,
    act: Vec<f32>,
    rew: Vec<f32>,
    next_obs: Vec<f32>,
    done: Vec<f32>,
    q_e: Vec<f32>,
    /// [`NStep`]'s columns (empty without it).
    rew_n: Vec<f32>,
    next_obs_n: Vec<f32>,
    disc_n: Vec<f32>,
}

impl Store {
    fn with_capacity(obs_dim: usize, act_dim: usize, n: usize) -> Self {
        Store {
            obs_dim,
            act_dim,
            obs: Vec::with_capacity(n * obs_dim),
            act: Vec::with_capacity(n * act_dim),
            rew: Vec::with_capacity(n),
            next_obs: Vec::with_capacity(n * obs_dim),
            done: Vec::with_capacity(n),
            q_e: Vec::with_capacity(n),
            rew_n: Vec::new(),
            next_obs_n: Vec::new(),
            disc_n: Vec::new(),
        }
    }

    fn has_n_step(&self) -> bool {
        !self.disc_n.is_empty()
    }

    /// [`NStep`]'s columns for `rows` rows, zeroed.
    fn alloc_n_step(&mut self, rows: usize) {
        (self.rew_n, self.next_obs_n, self.disc_n) = (vec![0.0; rows], vec![0.0; rows * self.obs_dim], vec![0.0; rows]);
    }

    /// Writes row `i`'s n-step columns.
    fn put_n_step<T: Scalar>(&mut self, i: usize, ret: f32, next_obs: &[T], disc: f32) {
        let o = self.obs_dim;
        self.rew_n[i] = ret;
        for (d, s) in self.next_obs_n[i * o..(i + 1) * o].iter_mut().zip(next_obs) {
            *d = s.to_f32();
        }
        self.disc_n[i] = disc;
    }

    fn copy_row(&self, i: usize, out: &mut Batch, k: usize) {
        let (o, a) = (self.obs_dim, self.act_dim);
        out.obs[k * o..(k + 1) * o].copy_from_slice(&self.obs[i * o..(i + 1) * o]);
        out.next_obs[k * o..(k + 1) * o].copy_from_slice(&self.next_obs[i * o..(i + 1) * o]);
        out.act[k * a..(k + 1) * a].copy_from_slice(&self.act[i * a..(i + 1) * a]);
        out.rew[k] = self.rew[i];
        out.done[k] = self.done[i];
        out.q_e[k] = self.q_e.get(i).copied().unwrap_or(0.0);
        if self.has_n_step() {
            out.rew_n[k] = self.rew_n[i];
            out.next_obs_n[k * o..(k + 1) * o].copy_from_slice(&self.next_obs_n[i * o..(i + 1) * o]);
            out.disc_n[k] = self.disc_n[i];
        }
    }

    fn sample_into(&self, len: usize, rng: &mut impl Rng, n: usize, out: &mut Batch) {
        self.resize(n, out);
        for k in 0..n {
            self.copy_row(rng.random_range(0..len), out, k);
        }
    }

    /// Rows `rows` (store indices), in order.
    fn gather(&self, rows: &[usize], out: &mut Batch) {
        self.resize(rows.len(), out);
        for (k, &i) in rows.iter().enumerate() {
            self.copy_row(i, out, k);
        }
    }

    fn resize(&self, n: usize, out: &mut Batch) {
        out.len = n;
        out.obs.resize(n * self.obs_dim, 0.0);
        out.next_obs.resize(n * self.obs_dim, 0.0);
        out.act.resize(n * self.act_dim, 0.0);
        out.rew.resize(n, 0.0);
        out.done.resize(n, 0.0);
        out.q_e.resize(n, 0.0);
        let m = if self.has_n_step() { n } else { 0 };
        out.rew_n.resize(m, 0.0);
        out.next_obs_n.resize(m * self.obs_dim, 0.0);
        out.disc_n.resize(m, 0.0);
    }
}

/// D_E: the expert transitions and their Monte-Carlo returns.
#[derive(Debug, Clone)]
pub struct ExpertBuffer {
    store: Store,
    /// Observations of each episode, `[episode][T, obs_dim]` (f64, for the DTW check).
    pub episodes: Vec<Vec<f64>>,
}

impl ExpertBuffer {
    /// Builds D_E from `count` episodes of `demos`, chosen at random with `rng` (not the first
    /// `count`, which the reference code always takes), with Q_E by eq. 1 and `tail` after the
    /// last step.
    pub fn new(demos: &DemoSet, count: usize, gamma: f64, tail: QeTail, rng: &mut impl Rng) -> Self {
        let starts: Vec<usize> = demos
            .episode_lengths
            .iter()
            .scan(0, |acc, &l| {
                let s = *acc;
                *acc += l;
                Some(s)
            })
            .collect();
        let mut chosen: Vec<usize> = (0..demos.episodes()).collect();
        // Partial Fisher–Yates: the first `count` are a uniform subset.
        let count = count.min(chosen.len());
        for i in 0..count {
            let j = rng.random_range(i..chosen.len());
            chosen.swap(i, j);
        }
        chosen.truncate(count);
        chosen.sort_unstable();
        let total: usize = chosen.iter().map(|&e| demos.episode_lengths[e]).sum();
        let (od, ad) = (demos.obs_dim, demos.act_dim);
        let mut store = Store::with_capacity(od, ad, total);
        let mut episodes = Vec::with_capacity(count);
        for &e in &chosen {
            let (s, l) = (starts[e], demos.episode_lengths[e]);
            let rew = &demos.rewards[s..s + l];
            let done: Vec<bool> = demos.terminations[s..s + l].to_vec();
            let q = mc_returns(rew, &done, gamma, tail.after(rew, gamma));
            store.obs.extend(demos.observations[s * od..(s + l) * od].iter().map(|&v| v as f32));
            store.next_obs.extend(demos.next_observations[s * od..(s + l) * od].iter().map(|&v| v as f32));
            store.act.extend(demos.actions[s * ad..(s + l) * ad].iter().map(|&v| v as f32));
            store.rew.extend(rew.iter().map(|&v| v as f32));
            store.done.extend(done.iter().map(|&d| d as u8 as f32));
            store.q_e.extend(q.iter().map(|&v| v as f32));
            episodes.push(demos.observations[s * od..(s + l) * od].to_vec());
        }
        ExpertBuffer { store, episodes }
    }

    /// D_E with [`NStep`]'s columns, each demonstration's rows as one episode.
    pub fn with_n_step(mut self, ns: NStep) -> Self {
        let o = self.store.obs_dim;
        self.store.alloc_n_step(self.len());
        let mut start = 0;
        for ep in &self.episodes {
            let steps = ep.len() / o.max(1);
            let st = &mut self.store;
            for t in 0..steps {
                let (ret, last, disc) = ns.row(t, steps, &st.rew[start..start + steps], |j| st.done[start + j] != 0.0);
                let (i, l) = (start + t, start + last);
                (st.rew_n[i], st.disc_n[i]) = (ret, disc);
                st.next_obs_n[i * o..(i + 1) * o].copy_from_slice(&st.next_obs[l * o..(l + 1) * o]);
            }
            start += steps;
        }
        self
    }

    /// D_E as `cfg` asks: `demos.count` episodes of `demos` with Q_E by `online.gamma` and
    /// `online.q_e_tail`, and [`NStep`]'s columns where `rlfd.n_step` is over 1.
    pub fn for_config(cfg: &crate::config::Config, demos: &DemoSet, rng: &mut impl Rng) -> Self {
        let d_e = ExpertBuffer::new(demos, cfg.demos.count, cfg.online.gamma, cfg.online.q_e_tail, rng);
        match NStep::of(cfg) {
            Some(ns) => d_e.with_n_step(ns),
            None => d_e,
        }
    }

    pub fn len(&self) -> usize {
        self.store.rew.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Length of one observation row.
    pub fn obs_dim(&self) -> usize {
        self.store.obs_dim
    }

    pub fn sample_into(&self, rng: &mut impl Rng, n: usize, out: &mut Batch) {
        self.store.sample_into(self.len(), rng, n, out);
    }

    /// Rows `rows` of D_E, in order (prioritised replay).
    pub fn gather(&self, rows: &[usize], out: &mut Batch) {
        self.store.gather(rows, out);
    }

    /// Mean Monte-Carlo return over D_E.
    pub fn mean_q_e(&self) -> f64 {
        self.store.q_e.iter().map(|&v| v as f64).sum::<f64>() / self.len().max(1) as f64
    }
}

/// D_A: a ring buffer of the agent's kept transitions.
#[derive(Debug, Clone)]
pub struct AgentBuffer {
    store: Store,
    capacity: usize,
    /// Next slot to write.
    head: usize,
    len: usize,
    n_step: Option<NStep>,
}

impl AgentBuffer {
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        let mut store = Store::with_capacity(obs_dim, act_dim, capacity);
        store.obs.resize(capacity * obs_dim, 0.0);
        store.next_obs.resize(capacity * obs_dim, 0.0);
        store.act.resize(capacity * act_dim, 0.0);
        store.rew.resize(capacity, 0.0);
        store.done.resize(capacity, 0.0);
        AgentBuffer { store, capacity, head: 0, len: 0, n_step: None }
    }

    /// D_A as `cfg` asks: `online.buffer_size` transitions, with [`NStep`]'s columns where
    /// `rlfd.n_step` is over 1.
    pub fn for_config(cfg: &crate::config::Config, obs_dim: usize, act_dim: usize) -> Self {
        let d_a = AgentBuffer::new(obs_dim, act_dim, cfg.online.buffer_size);
        match NStep::of(cfg) {
            Some(ns) => d_a.with_n_step(ns),
            None => d_a,
        }
    }

    /// D_A with [`NStep`]'s columns, written by [`AgentBuffer::push_rollout`].
    pub fn with_n_step(mut self, ns: NStep) -> Self {
        self.store.alloc_n_step(self.capacity);
        self.n_step = Some(ns);
        self
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Appends one transition, overwriting the oldest when full; with [`NStep`]'s columns, the
    /// transition alone gives its 1-step return ([`AgentBuffer::push_rollout`] writes n steps).
    pub fn push<T: Scalar>(&mut self, obs: &[T], act: &[T], rew: T, next_obs: &[T], done: bool) {
        let slot = self.write(obs, act, rew, next_obs, done);
        if let Some(ns) = self.n_step {
            let disc = if done { 0.0 } else { ns.gamma as f32 };
            self.store.put_n_step(slot, rew.to_f32(), next_obs, disc);
        }
    }

    /// Writes one transition's 1-step columns at the head and moves it on; returns the slot.
    fn write<T: Scalar>(&mut self, obs: &[T], act: &[T], rew: T, next_obs: &[T], done: bool) -> usize {
        let (o, a, i) = (self.store.obs_dim, self.store.act_dim, self.head);
        for (d, s) in self.store.obs[i * o..(i + 1) * o].iter_mut().zip(obs) {
            *d = s.to_f32();
        }
        for (d, s) in self.store.next_obs[i * o..(i + 1) * o].iter_mut().zip(next_obs) {
            *d = s.to_f32();
        }
        for (d, s) in self.store.act[i * a..(i + 1) * a].iter_mut().zip(act) {
            *d = s.to_f32();
        }
        self.store.rew[i] = rew.to_f32();
        self.store.done[i] = done as u8 as f32;
        self.head = (self.head + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        i
    }

    /// Appends every transition of a kept rollout, the trainer's (f64) or one off the wire
    /// (f32); `last_done` marks its last step terminal (`online.time_limit = "terminal"`: the
    /// tasks only truncate, at T).
    pub fn push_rollout<T: Scalar>(&mut self, r: Rows<'_, T>, last_done: bool) {
        let (o, a) = (self.store.obs_dim, self.store.act_dim);
        for t in 0..r.steps {
            let done = last_done && t + 1 == r.steps;
            let slot = self.write(&r.obs[t * o..(t + 1) * o], &r.act[t * a..(t + 1) * a], r.rew[t], &r.next_obs[t * o..(t + 1) * o], done);
            if let Some(ns) = self.n_step {
                let (ret, last, disc) = ns.row(t, r.steps, r.rew, |j| last_done && j + 1 == r.steps);
                self.store.put_n_step(slot, ret, &r.next_obs[last * o..(last + 1) * o], disc);
            }
        }
    }

    /// [`AgentBuffer::push_rollout`] of an episode the trainer rolled out.
    pub fn push_episode(&mut self, ep: &Episode, last_done: bool) {
        self.push_rollout(Rows { steps: ep.steps, obs: &ep.obs, act: &ep.act, rew: &ep.rew, next_obs: &ep.next_obs }, last_done);
    }

    pub fn sample_into(&self, rng: &mut impl Rng, n: usize, out: &mut Batch) {
        self.store.sample_into(self.len, rng, n, out);
    }

    /// Slots `slots` of the ring (each below [`AgentBuffer::capacity`] and written), in order
    /// (prioritised replay).
    pub fn gather(&self, slots: &[usize], out: &mut Batch) {
        self.store.gather(slots, out);
    }

    /// The next slot to write and the transitions held.
    pub fn position(&self) -> (usize, usize) {
        (self.head, self.len)
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Transition `i` in the order stored (0: the oldest still held): obs, action, reward,
    /// next obs, done.
    pub fn transition(&self, i: usize) -> Option<(&[f32], &[f32], f32, &[f32], bool)> {
        if i >= self.len {
            return None;
        }
        let j = (self.head + self.capacity - self.len + i) % self.capacity;
        let (o, a, s) = (self.store.obs_dim, self.store.act_dim, &self.store);
        Some((&s.obs[j * o..(j + 1) * o], &s.act[j * a..(j + 1) * a], s.rew[j], &s.next_obs[j * o..(j + 1) * o], s.done[j] != 0.0))
    }
}

impl Store {
    /// The first `rows` rows, as tensors named `PREFIX/obs` etc.
    fn save(&self, t: &mut Tensors, prefix: &str, rows: usize) {
        let (o, a) = (self.obs_dim, self.act_dim);
        t.put_f32(format!("{prefix}/obs"), &[rows, o], &self.obs[..rows * o]);
        t.put_f32(format!("{prefix}/act"), &[rows, a], &self.act[..rows * a]);
        t.put_f32(format!("{prefix}/rew"), &[rows], &self.rew[..rows]);
        t.put_f32(format!("{prefix}/next_obs"), &[rows, o], &self.next_obs[..rows * o]);
        t.put_f32(format!("{prefix}/done"), &[rows], &self.done[..rows]);
        if !self.q_e.is_empty() {
            t.put_f32(format!("{prefix}/q_e"), &[rows], &self.q_e[..rows]);
        }
        if self.has_n_step() {
            t.put_f32(format!("{prefix}/rew_n"), &[rows], &self.rew_n[..rows]);
            t.put_f32(format!("{prefix}/next_obs_n"), &[rows, o], &self.next_obs_n[..rows * o]);
            t.put_f32(format!("{prefix}/disc_n"), &[rows], &self.disc_n[..rows]);
        }
    }

    /// `rows` rows of what [`Store::save`] wrote into the start of this store's columns
    /// (which must hold that many), checking every length.
    /// With `n_step`, [`NStep`]'s columns too.
    fn load(&mut self, t: &Tensors, prefix: &str, rows: usize, q_e: bool, n_step: bool) -> Result<(), CheckpointError> {
        let (o, a) = (self.obs_dim, self.act_dim);
        let fill = |name: &str, dst: &mut Vec<f32>, width: usize| -> Result<(), CheckpointError> {
            let v = t.f32_len(&format!("{prefix}/{name}"), rows * width)?;
            if dst.len() < v.len() {
                dst.resize(v.len(), 0.0);
            }
            dst[..v.len()].copy_from_slice(&v);
            Ok(())
        };
        fill("obs", &mut self.obs, o)?;
        fill("act", &mut self.act, a)?;
        fill("rew", &mut self.rew, 1)?;
        fill("next_obs", &mut self.next_obs, o)?;
        fill("done", &mut self.done, 1)?;
        if q_e {
            fill("q_e", &mut self.q_e, 1)?;
        }
        if n_step {
            fill("rew_n", &mut self.rew_n, 1)?;
            fill("next_obs_n", &mut self.next_obs_n, o)?;
            fill("disc_n", &mut self.disc_n, 1)?;
        }
        Ok(())
    }
}

/// Where D_A's ring stands, for a checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RingState {
    pub head: usize,
    pub len: usize,
}

impl AgentBuffer {
    pub fn obs_dim(&self) -> usize {
        self.store.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.store.act_dim
    }

    /// D_A's rows held (tensors `d_a/*`) and where its ring stands.
    pub fn save(&self, t: &mut Tensors) -> RingState {
        // Rows past `len` have never been written: only a full ring is stored whole.
        self.store.save(t, "d_a", self.len);
        RingState { head: self.head, len: self.len }
    }

    /// D_A as [`AgentBuffer::save`] left it, into this empty buffer of the same shape.
    pub fn load(&mut self, t: &Tensors, ring: RingState) -> Result<(), CheckpointError> {
        if ring.len > self.capacity || ring.head >= self.capacity.max(1) || (ring.len < self.capacity && ring.head != ring.len) {
            return Err(CheckpointError::field("d_a", format!("head {} and length {} do not fit a ring of {}", ring.head, ring.len, self.capacity)));
        }
        self.store.load(t, "d_a", ring.len, false, self.n_step.is_some())?;
        (self.head, self.len) = (ring.head, ring.len);
        Ok(())
    }
}

impl ExpertBuffer {
    /// D_E whole: its transitions (tensors `d_e/*`) and each episode's observations (f64,
    /// `d_e/episodes/K`).
    pub fn save(&self, t: &mut Tensors) {
        self.store.save(t, "d_e", self.len());
        for (k, ep) in self.episodes.iter().enumerate() {
            t.put_f64(format!("d_e/episodes/{k:04}"), &[ep.len() / self.obs_dim().max(1), self.obs_dim()], ep);
        }
    }

    /// D_E as [`ExpertBuffer::save`] wrote it; with `n_step`, its n-step columns too.
    pub fn load(t: &Tensors, obs_dim: usize, act_dim: usize, n_step: bool) -> Result<Self, CheckpointError> {
        let (shape, _) = t.f32("d_e/rew")?;
        let rows = shape.first().copied().unwrap_or(0);
        let mut store = Store::with_capacity(obs_dim, act_dim, rows);
        store.load(t, "d_e", rows, true, n_step)?;
        let episodes = t.names_under("d_e/episodes/").map(|name| t.f64(name).map(|(_, v)| v)).collect::<Result<Vec<_>, _>>()?;
        Ok(ExpertBuffer { store, episodes })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// The ring keeps the newest `capacity` transitions.
    #[test]
    fn ring_overwrites_oldest() {
        let mut b = AgentBuffer::new(1, 1, 3);
        for i in 0..5 {
            b.push(&[i as f64], &[0.0], -(i as f64), &[0.0], false);
        }
        assert_eq!(b.len(), 3);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut batch = Batch::default();
        b.sample_into(&mut rng, 200, &mut batch);
        let mut seen: Vec<i64> = batch.obs.iter().map(|&v| v as i64).collect();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen, vec![2, 3, 4]);
        assert!(batch.rew.iter().zip(&batch.obs).all(|(r, o)| *r == -*o));
    }

    /// `online.time_limit`: only an episode's last step is stored terminal, and only when asked.
    #[test]
    fn push_episode_marks_only_the_last_step_terminal() {
        let steps = 4;
        let ep = Episode {
            steps,
            obs: (0..steps).map(|t| t as f64).collect(),
            act: vec![0.0; steps],
            rew: vec![-1.0; steps],
            next_obs: (1..=steps).map(|t| t as f64).collect(),
            episode_return: -(steps as f64),
            dtw: None,
            kept: true,
            failed: false,
        };
        for last_done in [false, true] {
            let mut b = AgentBuffer::new(1, 1, 10);
            b.push_episode(&ep, last_done);
            assert_eq!(b.store.done[..steps], [0.0, 0.0, 0.0, if last_done { 1.0 } else { 0.0 }]);
        }
    }

    /// A rollout off the wire (f32 rows) is stored as the trainer's episode (f64) is.
    #[test]
    fn wire_rows_are_stored_as_episodes_are() {
        let (steps, o, a) = (3, 2, 1);
        let f = |n: usize, k: f64| (0..n).map(|i| k + 0.25 * i as f64).collect::<Vec<f64>>();
        let ep = Episode {
            steps,
            obs: f(steps * o, 1.0),
            act: f(steps * a, -0.5),
            rew: f(steps, -2.0),
            next_obs: f(steps * o, 1.5),
            episode_return: 0.0,
            dtw: None,
            kept: true,
            failed: false,
        };
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        let (obs, act, rew, next_obs) = (f32s(&ep.obs), f32s(&ep.act), f32s(&ep.rew), f32s(&ep.next_obs));
        let (mut from_ep, mut from_wire) = (AgentBuffer::new(o, a, 10), AgentBuffer::new(o, a, 10));
        from_ep.push_episode(&ep, true);
        from_wire.push_rollout(Rows { steps, obs: &obs, act: &act, rew: &rew, next_obs: &next_obs }, true);
        assert_eq!(from_wire.len(), steps);
        let (x, y) = (&from_ep.store, &from_wire.store);
        assert_eq!((&x.obs, &x.act, &x.rew, &x.next_obs, &x.done), (&y.obs, &y.act, &y.rew, &y.next_obs, &y.done));
        assert_eq!(y.obs[..steps * o], obs[..]);
        assert_eq!(y.done[..steps], [0.0, 0.0, 1.0]);
    }

    impl ExpertBuffer {
        fn without_n_step(mut self) -> Self {
            (self.store.rew_n, self.store.next_obs_n, self.store.disc_n) = (Vec::new(), Vec::new(), Vec::new());
            self
        }
    }

    /// n-step returns by hand: rewards 1, 2, 3, 4, γ = 0.5, n = 2. Each row sums its next two
    /// rewards, bootstraps from the observation after them with γ² (0 past the terminal last
    /// step), and rows near the end take what is left; the ring's rows, a batch sampled from
    /// them and D_E's rows (two episodes, never summed across their boundary) agree.
    #[test]
    fn n_step_returns_by_hand() {
        let ns = NStep { n: 2, gamma: 0.5 };
        let (rew, next_obs) = ([1.0f32, 2.0, 3.0, 4.0], [10.0f32, 20.0, 30.0, 40.0]);
        let rows = Rows { steps: 4, obs: &[0.0f32, 10.0, 20.0, 30.0], act: &[0.0f32; 4], rew: &rew, next_obs: &next_obs };
        for (last_done, want_disc) in [(true, [0.25, 0.25, 0.0, 0.0]), (false, [0.25, 0.25, 0.25, 0.5])] {
            let mut b = AgentBuffer::new(1, 1, 10).with_n_step(ns);
            b.push_rollout(rows, last_done);
            assert_eq!(b.store.rew_n[..4], [2.0, 3.5, 5.0, 4.0]);
            assert_eq!(b.store.next_obs_n[..4], [20.0, 30.0, 40.0, 40.0]);
            assert_eq!(b.store.disc_n[..4], want_disc);
            let mut batch = Batch::default();
            b.sample_into(&mut rand_chacha::ChaCha8Rng::seed_from_u64(0), 50, &mut batch);
            assert!(batch.has_n_step());
            for k in 0..50 {
                let t = (batch.obs[k] / 10.0) as usize;
                assert_eq!((batch.rew_n[k], batch.next_obs_n[k], batch.disc_n[k]), (b.store.rew_n[t], b.store.next_obs_n[t], b.store.disc_n[t]));
            }
        }
        // A transition pushed alone carries its 1-step return; without NStep, batches carry none.
        let mut b = AgentBuffer::new(1, 1, 4).with_n_step(ns);
        b.push(&[0.0f32], &[0.0], 3.0, &[7.0], false);
        assert_eq!((b.store.rew_n[0], b.store.next_obs_n[0], b.store.disc_n[0]), (3.0, 7.0, 0.5));
        let mut plain = AgentBuffer::new(1, 1, 4);
        plain.push_rollout(rows, true);
        let mut batch = Batch::default();
        plain.sample_into(&mut rand_chacha::ChaCha8Rng::seed_from_u64(0), 8, &mut batch);
        assert!(!batch.has_n_step() && batch.rew_n.is_empty());

        // D_E: episodes of 3 and 2 steps, the second's last step terminal.
        let mut store = Store::with_capacity(1, 1, 5);
        store.obs = vec![0.0, 1.0, 2.0, 5.0, 6.0];
        store.next_obs = vec![1.0, 2.0, 3.0, 6.0, 7.0];
        store.act = vec![0.0; 5];
        store.rew = vec![1.0, 2.0, 3.0, 4.0, 5.0];
        store.done = vec![0.0, 0.0, 0.0, 0.0, 1.0];
        store.q_e = vec![0.0; 5];
        let d_e = ExpertBuffer { store, episodes: vec![vec![0.0, 1.0, 2.0], vec![5.0, 6.0]] }.with_n_step(ns);
        assert_eq!(d_e.store.rew_n, [2.0, 3.5, 3.0, 6.5, 5.0]);
        assert_eq!(d_e.store.next_obs_n, [2.0, 3.0, 3.0, 7.0, 7.0]);
        assert_eq!(d_e.store.disc_n, [0.25, 0.25, 0.5, 0.0, 0.0]);
    }

    /// The n-step columns survive a checkpoint, and a buffer that needs them refuses one
    /// without them (naming the tensor) rather than training on zeros.
    #[test]
    fn n_step_columns_round_trip_a_checkpoint() {
        let ns = NStep { n: 3, gamma: 0.9 };
        let rows = Rows { steps: 4, obs: &[0.0f32, 1.0, 2.0, 3.0], act: &[0.5f32; 4], rew: &[-1.0f32, -2.0, -3.0, -4.0], next_obs: &[1.0f32, 2.0, 3.0, 4.0] };
        let mut b = AgentBuffer::new(1, 1, 6).with_n_step(ns);
        b.push_rollout(rows, false);
        let mut t = Tensors::default();
        let ring = b.save(&mut t);
        let mut back = AgentBuffer::new(1, 1, 6).with_n_step(ns);
        back.load(&t, ring).expect("load");
        let (x, y) = (&b.store, &back.store);
        assert_eq!((&x.rew_n[..4], &x.next_obs_n[..4], &x.disc_n[..4]), (&y.rew_n[..4], &y.next_obs_n[..4], &y.disc_n[..4]));
        let mut t1 = Tensors::default();
        let mut one = AgentBuffer::new(1, 1, 6);
        one.push_rollout(rows, false);
        let ring = one.save(&mut t1);
        let err = AgentBuffer::new(1, 1, 6).with_n_step(ns).load(&t1, ring).expect_err("no n-step columns");
        assert!(err.to_string().contains("d_a/rew_n"), "{err}");
        // D_E the same way.
        let mut store = Store::with_capacity(1, 1, 3);
        (store.obs, store.next_obs, store.act) = (vec![0.0, 1.0, 2.0], vec![1.0, 2.0, 3.0], vec![0.0; 3]);
        (store.rew, store.done, store.q_e) = (vec![-1.0, -2.0, -3.0], vec![0.0; 3], vec![0.0; 3]);
        let d_e = ExpertBuffer { store, episodes: vec![vec![0.0, 1.0, 2.0]] }.with_n_step(ns);
        let mut t = Tensors::default();
        d_e.save(&mut t);
        let back = ExpertBuffer::load(&t, 1, 1, true).expect("load");
        assert_eq!((&back.store.rew_n, &back.store.next_obs_n, &back.store.disc_n), (&d_e.store.rew_n, &d_e.store.next_obs_n, &d_e.store.disc_n));
        let mut t2 = Tensors::default();
        ExpertBuffer { store: d_e.store.clone(), episodes: d_e.episodes.clone() }.without_n_step().save(&mut t2);
        let err = ExpertBuffer::load(&t2, 1, 1, true).expect_err("no n-step columns");
        assert!(err.to_string().contains("d_e/rew_n"), "{err}");
    }
}
