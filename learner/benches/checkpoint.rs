//! What a trainer checkpoint costs on Reacher (obs 10, act 2, hidden [400, 300], the default
//! config): its size, the snapshot the training thread pays for (the agent's networks and
//! optimizer states, D_A and D_E copied into the checkpoint's tensors), the write the checkpoint
//! thread then does (serialize, write, fsync, rename, fsync of the folder) and a read back with
//! its checksum, for D_A holding 500 and 2000 kept 50-step episodes. The values are random (the
//! costs depend on the sizes only); the agent has taken 100 updates, so every optimizer state
//! exists. Run: `cargo bench -p awet-learner --bench checkpoint`; one JSON line per size, medians
//! over `REPEATS` (5) of each step.

use std::time::Instant;

use awet_common::demos::DemoSet;
use awet_learner::agent::Agent;
use awet_learner::buffer::{AgentBuffer, Batch, ExpertBuffer};
use awet_learner::checkpoint::{self, Checkpoint, Tensors};
use awet_learner::config::Config;
use rand::{Rng, SeedableRng};

const OBS: usize = 10;
const ACT: usize = 2;
const STEPS: usize = 50;

fn vals(n: usize, rng: &mut impl Rng) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

fn batch(n: usize, rng: &mut impl Rng) -> Batch {
    Batch {
        len: n,
        obs: vals(n * OBS, rng),
        act: vals(n * ACT, rng),
        rew: vals(n, rng).into_iter().map(|r| -r.abs()).collect(),
        next_obs: vals(n * OBS, rng),
        done: vec![0.0; n],
        q_e: vals(n, rng),
        ..Batch::default()
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg = Config::load(&root.join("deploy/configs/reacher.toml"), &[]).unwrap_or_else(|e| panic!("{e}"));
    let repeats: usize = std::env::var("REPEATS").ok().and_then(|v| v.parse().ok()).unwrap_or(5);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let demos = DemoSet::load(&root.join("demos/reacher.npz"), None).unwrap_or_else(|e| panic!("{e} (run deploy/main.sh reacher, or awet demos record)"));
    let d_e = ExpertBuffer::new(&demos, cfg.demos.count, cfg.online.gamma, cfg.online.q_e_tail, &mut rng);
    let mut agent = Agent::new(&cfg, OBS, ACT);
    let n = cfg.online.batch_size;
    for _ in 0..100 {
        let (a, e) = (batch(n, &mut rng), batch(n, &mut rng));
        agent.update(&a, &e);
    }
    let dir = tempfile::tempdir().expect("tempdir");
    for episodes in [500usize, 2000] {
        let mut d_a = AgentBuffer::new(OBS, ACT, cfg.online.buffer_size);
        for _ in 0..episodes * STEPS {
            let (o, a, no) = (vals(OBS, &mut rng), vals(ACT, &mut rng), vals(OBS, &mut rng));
            d_a.push(&o, &a, -rng.random_range(0.0f32..1.0), &no, false);
        }
        let folder = dir.path().join(format!("d{episodes}"));
        let (mut snap, mut write, mut read, mut bytes) = (Vec::new(), Vec::new(), Vec::new(), 0u64);
        for k in 0..repeats {
            let t0 = Instant::now();
            let mut tensors = Tensors::default();
            let agent_state = agent.save_state(&mut tensors).unwrap_or_else(|e| panic!("{e}"));
            let ring = d_a.save(&mut tensors);
            d_e.save(&mut tensors);
            let state = serde_json::json!({ "agent": agent_state, "d_a": ring });
            let c = Checkpoint { tensors, state };
            snap.push(t0.elapsed().as_secs_f64());
            let t1 = Instant::now();
            let (path, size) = c.write(&folder, k as u64).unwrap_or_else(|e| panic!("{e}"));
            write.push(t1.elapsed().as_secs_f64());
            bytes = size;
            let t2 = Instant::now();
            let (found, skipped) = checkpoint::newest(&folder);
            assert!(skipped.is_empty() && found.is_some_and(|(p, _)| p == path), "the checkpoint does not read back");
            read.push(t2.elapsed().as_secs_f64());
        }
        println!(
            "{}",
            serde_json::json!({
                "task": "reacher",
                "episodes_in_d_a": episodes,
                "transitions_in_d_a": d_a.len(),
                "megabytes": bytes as f64 / 1e6,
                "snapshot_ms": 1e3 * median(snap),
                "write_ms": 1e3 * median(write),
                "read_ms": 1e3 * median(read),
                "repeats": repeats,
            })
        );
    }
}
