//! What replay verification (`trust.verify_fraction`) costs per verified rollout, and what it
//! catches, on each task's config as it stands: after a short offline stage (the real one, 200
//! critic and 200 actor steps, so the policy and S_th are the learner's kind), episodes are
//! rolled out as an actor rolls them out (each from its own seeds, with the ET check), and each
//! kept one is replayed by the learner's [`Replay`]: as sent (it must match), and tampered four
//! ways (a reward and the return with it, one observation, the reset seed, and an episode rolled
//! out with other weights than the version it claims), each of which must be caught.
//!
//! Run: `cargo bench -p awet-learner --bench replay` (`EPISODES`, default 40 kept per task;
//! `TASKS`, default all four). One JSON line per task: the median and 90th percentile of a
//! replay's wall time beside the median of the actor's own rollout of the same episodes, and the
//! detection counts.

use std::time::Instant;

use awet_common::protocol::{Rollout, RolloutId, SessionKey, Weights};
use awet_common::rollout::{Episode, RolloutScratch};
use awet_common::shutdown::Shutdown;
use awet_common::tasks::{AnyEnv, Env};
use awet_learner::agent::Agent;
use awet_learner::config::Config;
use awet_learner::offline::{early_termination, offline_stage};
use awet_learner::service::{assignment, Replay};
use rand::SeedableRng;

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    std::env::set_current_dir(&root).expect("the repository root");
    let kept_wanted: usize = std::env::var("EPISODES").ok().and_then(|v| v.parse().ok()).unwrap_or(40);
    let tasks = std::env::var("TASKS").unwrap_or_else(|_| "pendulum,reacher,fetch_reach,pusher".into());
    for task in tasks.split(',') {
        let overrides = ["offline.critic_steps=200", "offline.actor_steps=200", "trust.verify_fraction_loopback=1.0"].map(str::to_owned);
        let cfg = Config::load(&root.join(format!("deploy/configs/{task}.toml")), &overrides).unwrap_or_else(|e| panic!("{e}"));
        let env = AnyEnv::new(cfg.task).unwrap_or_else(|e| panic!("{e}"));
        let (obs_dim, act_dim) = (env.spec().obs_dim, env.spec().act_dim());
        let mut agent = Agent::new(&cfg, obs_dim, act_dim);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
        let offline = offline_stage(&cfg, &mut agent, &mut rng, &Shutdown::new(), &mut |_| {}).unwrap_or_else(|e| panic!("{e}"));
        let et = early_termination(&cfg, offline.expert.as_ref(), offline.threshold, obs_dim);
        let assigned = awet_common::protocol::Assignment { early_termination: et, session: SessionKey(1), ..assignment(&cfg, obs_dim, act_dim) };
        let replay = Replay::new(&cfg.trust);
        replay.open(&assigned);
        let policy = agent.policy();
        replay.record(&std::sync::Arc::new(Weights { version: 0, updates: 0, done: false, policy: policy.clone() }));
        let mut other = policy.clone();
        for v in &mut other.layers[0].weight {
            *v += 0.05;
        }
        let spec = assigned.rollout_spec();
        let mut env = AnyEnv::new(cfg.task).unwrap_or_else(|e| panic!("{e}"));
        let roll = |env: &mut AnyEnv, p: &awet_common::mlp::MlpPolicy, episode: u64| {
            let seeds = assigned.episode_seeds(0, episode);
            let mut ep = Episode::default();
            let t0 = Instant::now();
            seeds.roll_out(env, &mut p.clone(), &spec, &mut RolloutScratch::default(), &mut ep).unwrap_or_else(|e| panic!("{e}"));
            let seconds = t0.elapsed().as_secs_f64();
            let id = RolloutId { actor: 0, episode, episode_seed: seeds.reset, policy_version: 0, discarded_since_last: 0 };
            (ep.kept.then(|| Rollout::from_episode(id, &ep)), seconds)
        };
        let (mut rollout_s, mut replay_s, mut discarded) = (Vec::new(), Vec::new(), 0);
        let (mut false_alarms, mut caught, mut tried) = (0, [0usize; 4], [0usize; 4]);
        let mut episode = 0u64;
        while replay_s.len() < kept_wanted && episode < 50 * kept_wanted as u64 {
            let (sent, seconds) = roll(&mut env, &policy, episode);
            episode += 1;
            let Some(r) = sent else {
                discarded += 1;
                continue;
            };
            rollout_s.push(seconds);
            let v = replay.verify(&r);
            replay_s.push(v.seconds);
            false_alarms += v.result.is_err() as usize;
            let mut forged = Vec::new();
            let mut f = r.clone();
            let t = f.steps / 2;
            f.rew[t] -= 0.01;
            f.episode_return -= 0.01;
            forged.push(Some(f));
            let mut f = r.clone();
            f.obs[t * obs_dim] += 0.01;
            forged.push(Some(f));
            let mut f = r.clone();
            f.episode_seed ^= 1;
            forged.push(Some(f));
            // Another policy's episode with the same index (kept by the ET check, or not sent).
            forged.push(roll(&mut env, &other, r.episode).0);
            for (k, f) in forged.into_iter().enumerate() {
                if let Some(f) = f {
                    tried[k] += 1;
                    caught[k] += replay.verify(&f).result.is_err() as usize;
                }
            }
        }
        let line = serde_json::json!({
            "task": task,
            "steps": cfg.online.episode_steps,
            "et": spec.early_termination.is_some(),
            "kept": replay_s.len(),
            "discarded": discarded,
            "replay_ms_median": 1e3 * quantile(&replay_s, 0.5),
            "replay_ms_p90": 1e3 * quantile(&replay_s, 0.9),
            "actor_rollout_ms_median": 1e3 * quantile(&rollout_s, 0.5),
            "honest_rejected": false_alarms,
            "caught": { "reward": [caught[0], tried[0]], "observation": [caught[1], tried[1]], "seed": [caught[2], tried[2]], "other_policy": [caught[3], tried[3]] },
        });
        println!("{line}");
    }
}
