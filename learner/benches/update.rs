//! Time per update of AWET-TD3 (both presets) and plain TD3 at batch 100 with Reacher-sized
//! networks (obs 10, act 2, hidden [400, 300]), on random data, on the dense update (the
//! default) and on burn's autodiff (variants `…_burn`). Run: `cargo bench -p awet-learner
//! --bench update` (or `deploy/bench-update.sh`, which adds Stable-Baselines3 in the same run).
//! Prints one JSON line per variant and thread count (1, then 2: the twin critics and the halves
//! of the actor's passes side by side) with the median and least milliseconds per update over
//! blocks of 20 (the two thread counts take turns block by block) and the matrix-multiply FLOPs
//! each update needs. `UPDATES=N` sets the updates timed per variant and thread count (300),
//! `VARIANTS=td3,…` picks variants. Last, `gemm_400x300` times the three matrix products of the
//! networks' largest layer at batch 100 on one thread (forward, input gradient, weight gradient;
//! the layer is about 96% of an update's FLOPs): the rate that sets the floor of an update, its
//! FLOPs over that rate.

use std::time::Instant;

use awet_learner::agent::Agent;
use awet_learner::buffer::Batch;
use awet_learner::config::{Config, Preset, UpdatePath};
use awet_learner::nets::matrix;
use burn::tensor::Device;
use rand::{Rng, SeedableRng};

const OBS: usize = 10;
const ACT: usize = 2;

fn batch(rng: &mut impl Rng, n: usize) -> Batch {
    let mut v = |k: usize| (0..k).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>();
    Batch { len: n, obs: v(n * OBS), act: v(n * ACT), rew: v(n), next_obs: v(n * OBS), done: vec![0.0; n], q_e: v(n), ..Batch::default() }
}

/// Multiply–accumulate FLOPs (2 per MAC) of the matrix products of one update, averaged over
/// the policy delay: forward passes cost 1×, backward passes 2× (weights and inputs).
fn flops(cfg: &Config, n_a: usize, n_e: usize) -> f64 {
    let h = &cfg.network.hidden;
    let macs = |input: usize, output: usize| -> f64 {
        let sizes: Vec<usize> = std::iter::once(input).chain(h.iter().copied()).chain([output]).collect();
        sizes.windows(2).map(|w| (w[0] * w[1]) as f64).sum()
    };
    let (actor, critic) = (macs(OBS, ACT), macs(OBS + ACT, 1));
    let (na, ne) = (n_a as f64, n_e as f64);
    // Target: actor' and both critics' forward on B_A.
    let target = na * (actor + 2.0 * critic);
    // Critics: forward + backward on B_A (and B_E).
    let critics = 2.0 * 3.0 * critic * (na + ne);
    // Actor step (every policy_delay): actor fwd+bwd, critics fwd + input-backward only (their
    // weights are frozen for it).
    let critics_in_actor = if cfg.awet.enabled && cfg.preset == Preset::Paper { 2.0 } else { 1.0 };
    let actor_step = (na + ne) * (3.0 * actor + critics_in_actor * 2.0 * critic);
    2.0 * (target + critics + actor_step / cfg.online.policy_delay as f64)
}

/// Blocks of updates timed per agent; the agents take turns block by block, so a slow spell of
/// the machine falls on both thread counts alike.
const BLOCK: usize = 20;

fn main() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let base = Config::load(&root.join("deploy/configs/reacher.toml"), &[]).unwrap_or_else(|e| panic!("{e}"));
    let updates: usize = std::env::var("UPDATES").ok().and_then(|v| v.parse().ok()).unwrap_or(300);
    let blocks = updates.div_ceil(BLOCK).max(1);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    // Each on the dense update (the default) and on burn's autodiff (`_burn`).
    let variants = [
        ("td3", false, Preset::Paper, UpdatePath::Dense),
        ("awet_td3_paper", true, Preset::Paper, UpdatePath::Dense),
        ("awet_td3_reference", true, Preset::Reference, UpdatePath::Dense),
        ("td3_burn", false, Preset::Paper, UpdatePath::Burn),
        ("awet_td3_paper_burn", true, Preset::Paper, UpdatePath::Burn),
        ("awet_td3_reference_burn", true, Preset::Reference, UpdatePath::Burn),
    ];
    // VARIANTS=td3,… runs only those (deploy/bench-update.sh's paired rounds).
    let only = std::env::var("VARIANTS").ok();
    let wanted = |name: &str| only.as_deref().is_none_or(|list| list.split(',').any(|v| v == name));
    for (name, awet, preset, path) in variants.into_iter().filter(|v| wanted(v.0)) {
        let mut cfg = base.clone();
        cfg.awet.enabled = awet;
        cfg.preset = preset;
        cfg.network.update = path;
        let mut agents: Vec<Agent> = [1, 2]
            .into_iter()
            .map(|threads| {
                let mut agent = Agent::new(&cfg, OBS, ACT);
                agent.set_threads(threads);
                agent
            })
            .collect();
        let sizes = agents[0].batch_sizes();
        let (a, e) = (batch(&mut rng, sizes.agent), batch(&mut rng, sizes.expert.max(1)));
        for agent in &mut agents {
            for _ in 0..BLOCK {
                agent.update(&a, &e);
            }
        }
        let mut ms: Vec<Vec<f64>> = vec![Vec::new(); agents.len()];
        for _ in 0..blocks {
            for (agent, ms) in agents.iter_mut().zip(&mut ms) {
                let t = Instant::now();
                for _ in 0..BLOCK {
                    agent.update(&a, &e);
                }
                ms.push(t.elapsed().as_secs_f64() * 1e3 / BLOCK as f64);
            }
        }
        let f = flops(&cfg, sizes.agent, if awet { sizes.expert } else { 0 });
        for (threads, ms) in [1, 2].into_iter().zip(&mut ms) {
            ms.sort_by(f64::total_cmp);
            let median = ms[ms.len() / 2];
            println!(
                "{{\"variant\": \"{name}\", \"threads\": {threads}, \"ms_per_update\": {median:.3}, \"min_ms\": {:.3}, \"batch_agent\": {}, \"batch_expert\": {}, \"mflop_per_update\": {:.1}, \"gflops\": {:.2}}}",
                ms[0],
                sizes.agent,
                if awet { sizes.expert } else { 0 },
                f / 1e6,
                f / (median * 1e-3) / 1e9
            );
        }
    }
    if wanted("gemm_400x300") {
        gemm_rate(&mut rng, updates);
    }
}

/// Median time of the 400 × 300 layer's three products at batch 100 (`x·W`, `dY·Wᵀ`, `xᵀ·dY`),
/// blocks of 20 rounds, on this thread: the matrix-multiply rate the update's FLOPs meet.
fn gemm_rate(rng: &mut impl Rng, rounds: usize) {
    let dev = Device::flex();
    let mut v = |k: usize| (0..k).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>();
    let (x, w, dy) = (matrix(&v(100 * 400), 100, 400, &dev), matrix(&v(400 * 300), 400, 300, &dev), matrix(&v(100 * 300), 100, 300, &dev));
    let round = || {
        let y = x.clone().matmul(w.clone());
        let dx = dy.clone().matmul(w.clone().transpose());
        let dw = x.clone().transpose().matmul(dy.clone());
        (y.into_data(), dx.into_data(), dw.into_data())
    };
    for _ in 0..BLOCK {
        round();
    }
    let mut ms: Vec<f64> = (0..rounds.div_ceil(BLOCK).max(1))
        .map(|_| {
            let t = Instant::now();
            for _ in 0..BLOCK {
                round();
            }
            t.elapsed().as_secs_f64() * 1e3 / (3 * BLOCK) as f64
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    let flop = 2.0 * 100.0 * 400.0 * 300.0;
    println!("{{\"variant\": \"gemm_400x300\", \"threads\": 1, \"ms_per_product\": {:.4}, \"mflop_per_product\": {:.1}, \"gflops\": {:.2}}}", ms[ms.len() / 2], flop / 1e6, flop / (ms[ms.len() / 2] * 1e-3) / 1e9);
}
