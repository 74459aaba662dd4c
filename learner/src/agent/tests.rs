//! The agent's unit tests.

use std::path::Path;

use rand::Rng;

use super::losses::scalar;
use super::*;
use crate::config::QNorm;

fn agent(algo: &str) -> Agent {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
    let o = [format!("algo=\"{algo}\""), "network.hidden=[16, 16]".to_owned()];
    let cfg = Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}"));
    Agent::new(&cfg, 10, 2)
}

fn batch(rng: &mut impl Rng, n: usize) -> Batch {
    let mut v = |k: usize| (0..k).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>();
    Batch { len: n, obs: v(n * 10), act: v(n * 2), rew: v(n), next_obs: v(n * 10), done: vec![0.0; n], q_e: v(n), ..Batch::default() }
}

#[test]
fn input_scale_fits_the_rows_and_folds_into_the_exported_policy() {
    let rows = [[1.0, 5.0, -2.0], [3.0, 5.0, 0.0], [2.0, 5.0, 2.0]];
    let scale = InputScale::fit(rows.iter().map(|r| &r[..]), 3);
    assert_eq!(scale.mean, vec![2.0, 5.0, 0.0]);
    // Population std; the constant dimension keeps scale 1.
    let want = [(2.0f32 / 3.0).sqrt(), 1.0, (8.0f32 / 3.0).sqrt()];
    assert!(scale.scale.iter().zip(want).all(|(s, w)| (s - w).abs() < 1e-6), "{:?}", scale.scale);

    let mut a = agent("td3");
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let b = batch(&mut rng, 5);
    let mean: Vec<f32> = (0..10).map(|i| 0.3 * i as f32 - 1.0).collect();
    let std: Vec<f32> = (0..10).map(|i| 0.05 + 0.4 * i as f32).collect();
    a.set_input_scale(InputScale { mean: mean.clone(), scale: std.clone() });
    let scaled: Vec<f32> = b.obs.iter().enumerate().map(|(k, v)| (v - mean[k % 10]) / std[k % 10]).collect();
    let net = a.actor.forward(matrix(&scaled, 5, 10, &a.device)).inner().into_data().try_to_vec::<f32>().expect("f32");
    let mut policy = a.policy();
    for (row, want) in b.obs.chunks(10).zip(net.chunks(2)) {
        let raw: Vec<f64> = row.iter().map(|&v| v as f64).collect();
        let mut got = [0.0; 2];
        policy.forward(&raw, &mut got);
        assert!(got.iter().zip(want).all(|(g, &w)| (g - w as f64).abs() < 1e-4), "{got:?} against {want:?}");
    }
}

fn run(algo: &str) -> (Vec<bool>, bool, [f64; 2]) {
    let mut a = agent(algo);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let sizes = a.batch_sizes();
    let before = a.critic2.mlp.export();
    let mut actor_steps = Vec::new();
    let mut last = UpdateMetrics::default();
    for _ in 0..4 {
        last = a.update(&batch(&mut rng, sizes.agent), &batch(&mut rng, sizes.expert));
        actor_steps.push(last.actor_loss.is_some());
    }
    a.burn_current();
    (actor_steps, a.critic2.mlp.export() != before, last.critic_loss)
}

/// DDPG: the actor on every update, critic 2 never trained, one loss reported twice; TD3:
/// the actor every `policy_delay` (2) updates and both critics trained.
#[test]
fn ddpg_has_one_critic_and_no_policy_delay() {
    let (actor, critic2_moved, loss) = run("ddpg");
    assert_eq!(actor, vec![true; 4]);
    assert!(!critic2_moved);
    assert_eq!(loss[0], loss[1]);
    let (actor, critic2_moved, loss) = run("td3");
    assert_eq!(actor, vec![false, true, false, true]);
    assert!(critic2_moved);
    assert_ne!(loss[0], loss[1]);
}

/// The twin critics trained on two threads give the numbers of one thread, bit for bit:
/// every update's metrics and the policy after them, for each base and preset.
#[test]
fn two_update_threads_give_the_numbers_of_one() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
    let settings: [&[&str]; 5] = [
        &["awet.enabled=false"],
        &["preset=\"paper\""],
        &["preset=\"reference\""],
        &["algo=\"sac\""],
        &["algo=\"ddpg\""],
    ];
    for setting in settings {
        let run = |threads: usize| {
            let o: Vec<String> = setting.iter().map(|s| s.to_string()).chain(["network.hidden=[16, 16]".to_owned()]).collect();
            let mut a = Agent::new(&Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}")), 10, 2);
            a.set_threads(threads);
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let sizes = a.batch_sizes();
            let metrics: Vec<String> = (0..6)
                .map(|_| {
                    let (b_a, b_e) = (batch(&mut rng, sizes.agent), batch(&mut rng, sizes.expert));
                    format!("{:?}", a.update(&b_a, &b_e))
                })
                .collect();
            (metrics, a.policy().layers.iter().map(|l| (l.weight.clone(), l.bias.clone())).collect::<Vec<_>>())
        };
        let (one, two) = (run(1), run(2));
        assert_ne!(one.0[0], one.0[5], "{setting:?}: the updates train");
        assert_eq!(one, two, "{setting:?}");
    }
}

/// The two shares of a deterministic actor step (first and second halves of each batch, odd
/// sizes included) give the loss and the gradients of the whole batches, for plain TD3,
/// AWET-TD3 with either preset and AWET-DDPG.
#[test]
fn actor_step_shares_add_up_to_the_whole_batches() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
    let settings: [&[&str]; 4] = [&["awet.enabled=false"], &["preset=\"paper\""], &["preset=\"reference\""], &["algo=\"ddpg\""]];
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for setting in settings {
        let o: Vec<String> = setting.iter().map(|s| s.to_string()).chain(["network.hidden=[16, 16]".to_owned()]).collect();
        let a = Agent::new(&Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}")), 10, 2);
        let (b_a, b_e) = (batch(&mut rng, 7), batch(&mut rng, 5));
        let n_e = if a.cfg.awet.enabled { 5 } else { 0 };
        let c2 = a.twin().then_some(&a.critic2);
        let whole = actor_loss_share(&a.actor, &a.critic1, c2, &a.actor_rows(&b_a, &b_e, 0..7, 0..n_e, 1.0), &a.cfg.awet, a.cfg.preset);
        let (whole_loss, whole_grads) = actor_share_grads(&a.actor, whole);
        let (loss, grads) = a.actor_step_shares(&b_a, &b_e, 1.0);
        assert!((loss - whole_loss).abs() <= 1e-5 * whole_loss.abs().max(1.0), "{setting:?}: {loss} vs {whole_loss}");
        let (g, w) = (a.actor.mlp.flat_grads(&grads), a.actor.mlp.flat_grads(&whole_grads));
        assert_eq!(g.len(), w.len());
        let scale = w.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "{setting:?}: the actor has a gradient");
        for (x, y) in g.iter().zip(&w) {
            assert!((x - y).abs() <= 1e-5 * scale, "{setting:?}: {x} vs {y}");
        }
    }
}

/// `awet.q_norm`'s factor multiplies the paper preset's critic terms of eq. 14 and nothing else:
/// the loss is linear in it, with behaviour cloning alone (`C_l L_BC`) at 0; the shares still
/// add up to the whole batches with a factor other than 1.
#[test]
fn q_scale_multiplies_only_the_critic_terms() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
    let o = ["preset=\"paper\"".to_owned(), "network.hidden=[16, 16]".to_owned()];
    let a = Agent::new(&Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}")), 10, 2);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let (b_a, b_e) = (batch(&mut rng, 9), batch(&mut rng, 6));
    let c2 = a.twin().then_some(&a.critic2);
    let loss = |s: f64| scalar(actor_loss_share(&a.actor, &a.critic1, c2, &a.actor_rows(&b_a, &b_e, 0..9, 0..6, s), &a.cfg.awet, a.cfg.preset));
    let (l0, l1, lq) = (loss(0.0), loss(1.0), loss(0.25));
    // At 0: C_l times the mean squared error of the policy on B_E.
    let mu = a.actor.forward(a.state_rows(&b_e.obs, 0..6, &a.device));
    let bc = scalar((mu - matrix(&b_e.act, 6, 2, &a.device)).square().sum().div_scalar(6.0)) * a.cfg.awet.c_l;
    assert!((l0 - bc).abs() <= 1e-6 * bc.abs().max(1.0), "{l0} vs {bc}");
    assert!((l1 - l0).abs() > 1e-3, "the critic terms count at 1: {l1} vs {l0}");
    let want = l0 + 0.25 * (l1 - l0);
    assert!((lq - want).abs() <= 1e-5 * want.abs().max(1.0), "{lq} vs {want}");
    let (shares, _) = a.actor_step_shares(&b_a, &b_e, 0.25);
    assert!((shares - lq).abs() <= 1e-5 * lq.abs().max(1.0), "{shares} vs {lq}");
    assert_eq!(QNorm::MeanAbs.factor(40.0), 1.0 / 40.0);
    assert_eq!(QNorm::None.factor(40.0), 1.0);
    assert!(QNorm::MeanAbs.factor(0.0).is_finite());
}

/// SAC: twin critics, the actor every update, a Gaussian head of twice the action size
/// whose exported policy is Gaussian, and a temperature that moves from its initial 1.0.
#[test]
fn sac_updates_actor_every_step_and_tunes_alpha() {
    let (actor, critic2_moved, loss) = run("sac");
    assert_eq!(actor, vec![true; 4]);
    assert!(critic2_moved);
    assert_ne!(loss[0], loss[1]);
    let mut a = agent("sac");
    let p = a.policy();
    assert!(p.head == awet_common::mlp::Head::TanhGaussian && p.act_dim() == 2 && p.layers.last().map(|l| l.output) == Some(4));
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let sizes = a.batch_sizes();
    let m = a.update(&batch(&mut rng, sizes.agent), &batch(&mut rng, sizes.expert));
    let alpha = m.alpha.expect("SAC reports α");
    assert!(alpha.is_finite() && alpha != 1.0, "{alpha}");
    assert_eq!(alpha, a.alpha());
}

/// The baselines' batch from D_A ∪ D_E: 5000 demonstrations beside 50 agent transitions give
/// 99 demonstration rows of 100, beside 45 000 give 10.
#[test]
fn union_batches_follow_buffer_sizes() {
    assert_eq!(union_split(100, 50, 5000), BatchSizes { agent: 1, expert: 99 });
    assert_eq!(union_split(100, 45_000, 5000), BatchSizes { agent: 90, expert: 10 });
    assert_eq!(union_split(100, 0, 5000), BatchSizes { agent: 0, expert: 100 });
}

fn rlfd_agent(method: &str, extra: &str) -> Agent {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
    let o = ["algo=\"ddpg\"".to_owned(), "awet.enabled=false".into(), format!("rlfd.method=\"{method}\""), "network.hidden=[16, 16]".into(), extra.to_owned()];
    Agent::new(&Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}")), 10, 2)
}

/// DDPGfD's actor loss is DDPG's plus λ_BC times the BC term: with λ_BC = 0 it is DDPG's on
/// the joined rows; AWAC trains the actor on every update with a finite loss.
#[test]
fn rlfd_losses() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (b_a, b_e) = (batch(&mut rng, 60), batch(&mut rng, 40));
    let l0 = rlfd_agent("ddpgfd", "rlfd.bc_weight=0.0").update(&b_a, &b_e).actor_loss.expect("actor");
    let l1 = rlfd_agent("ddpgfd", "rlfd.bc_weight=1.0").update(&b_a, &b_e).actor_loss.expect("actor");
    assert!(l1 > l0, "the BC term adds a positive amount: {l1} vs {l0}");
    let mut joined = Batch::default();
    joined.join(&b_a, &b_e);
    let plain = rlfd_agent("none", "seed=0").update(&joined, &Batch::default()).actor_loss.expect("actor");
    assert!((plain - l0).abs() < 1e-6, "{plain} vs {l0}");
    let mut awac = rlfd_agent("awac", "seed=0");
    for _ in 0..3 {
        let m = awac.update(&b_a, &b_e);
        assert!(m.actor_loss.is_some_and(f64::is_finite), "{m:?}");
    }
    // On SAC, AWAC has no temperature: α stays 0 and is not tuned.
    let mut awac_sac = rlfd_agent("awac", "algo=\"sac\"");
    let m = awac_sac.update(&b_a, &b_e);
    assert!(m.actor_loss.is_some_and(f64::is_finite) && m.alpha.is_none() && awac_sac.alpha() == 0.0, "{m:?}");
    // The unsquashed Gaussian: its policy goes out as such, and the same networks and batch give
    // the actor loss another value (the likelihood of the actions themselves, not through atanh).
    let mut gaussian = rlfd_agent("awac", "algo=\"sac\"");
    gaussian.cfg.rlfd.awac_policy = crate::config::AwacPolicy::Gaussian;
    let p = gaussian.policy();
    assert!(p.head == awet_common::mlp::Head::Gaussian && p.act_dim() == 2, "{:?}", p.head);
    let g = gaussian.update(&b_a, &b_e);
    assert!(g.actor_loss.is_some_and(f64::is_finite) && g.actor_loss != m.actor_loss && g.critic_loss != m.critic_loss, "{g:?} vs {m:?}");
}

/// `rlfd.awac_policy = "gaussian_std_parameter"`: log σ is one learned value per action
/// dimension, whatever the state (the last layer's weights into ℓ are zero from the start and
/// after every update, its bias into ℓ moves), and the mean is still a function of the state.
#[test]
fn awac_std_parameter_is_state_independent() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (b_a, b_e) = (batch(&mut rng, 60), batch(&mut rng, 40));
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
    let o = ["algo=\"sac\"", "awet.enabled=false", "rlfd.method=\"awac\"", "rlfd.awac_policy=\"gaussian_std_parameter\"", "network.hidden=[16, 16]"].map(str::to_owned);
    let mut a = Agent::new(&Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}")), 10, 2);
    let into_l = |p: &MlpPolicy| {
        let last = p.layers.last().expect("layers").clone();
        let w: Vec<f32> = (0..last.input).flat_map(|i| last.weight[i * last.output + 2..(i + 1) * last.output].to_vec()).collect();
        let m_rows_nonzero = (0..last.input).any(|i| last.weight[i * last.output..i * last.output + 2].iter().any(|&x| x != 0.0));
        (w, last.bias[2..].to_vec(), m_rows_nonzero)
    };
    let (w0, l0, m0) = into_l(&a.policy());
    assert!(w0.iter().all(|&x| x == 0.0) && m0, "ℓ's weights zero, the mean's not");
    for _ in 0..5 {
        let m = a.update(&b_a, &b_e);
        assert!(m.actor_loss.is_some_and(f64::is_finite), "{m:?}");
    }
    let p = a.policy();
    assert_eq!(p.head, awet_common::mlp::Head::Gaussian);
    let (w, l, m) = into_l(&p);
    assert!(w.iter().all(|&x| x == 0.0) && m, "still zero after the updates");
    assert_ne!(l, l0, "the state-independent log σ is learned");
}

/// DDPGfD with prioritised replay: the agent draws by priority, weights the critic's rows,
/// moves the priorities by the TD errors, and a checkpoint of it continues the same draws.
#[test]
fn ddpgfd_prioritized_replay() {
    use awet_common::demos::DemoSet;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let rows = 60;
    let mut v = |k: usize| (0..k).map(|_| rng.random_range(-1.0f64..1.0)).collect::<Vec<_>>();
    let demos = DemoSet {
        task: awet_common::tasks::TaskName::Reacher,
        obs_dim: 10,
        act_dim: 2,
        observations: v(rows * 10),
        next_observations: v(rows * 10),
        actions: v(rows * 2),
        rewards: v(rows),
        terminations: vec![false; rows],
        truncations: (0..rows).map(|i| i % 6 == 5).collect(),
        episode_lengths: vec![6; 10],
        episode_seeds: (0..10).collect(),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let d_e = ExpertBuffer::new(&demos, 10, 0.98, crate::config::QeTail::Eq1, &mut rng);
    let mut d_a = AgentBuffer::new(10, 2, 1000);
    let b = batch(&mut rng, 40);
    for i in 0..b.len {
        d_a.push(&b.obs[i * 10..(i + 1) * 10], &b.act[i * 2..(i + 1) * 2], b.rew[i], &b.next_obs[i * 10..(i + 1) * 10], false);
    }
    let mut a = rlfd_agent("ddpgfd", "rlfd.prioritized=true");
    let (mut b_a, mut b_e) = (Batch::default(), Batch::default());
    for _ in 0..3 {
        a.sample(&mut rng, &d_a, Some(&d_e), &mut b_a, &mut b_e);
        assert_eq!(b_a.len + b_e.len, 100);
        let m = a.update(&b_a, &b_e);
        assert!(m.critic_loss[0].is_finite() && m.actor_loss.is_some_and(f64::is_finite), "{m:?}");
    }
    let weights = a.per.as_ref().map(|p| p.weights.clone()).unwrap_or_default();
    assert!(weights.iter().any(|&w| w < 1.0) && weights.iter().all(|&w| w > 0.0 && w <= 1.0), "priorities moved apart: {weights:?}");
    let mut t = crate::checkpoint::Tensors::default();
    let s = a.save_state(&mut t).expect("save");
    let mut back = rlfd_agent("ddpgfd", "rlfd.prioritized=true");
    back.load_state(&t, &s).expect("load");
    let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(7), ChaCha8Rng::seed_from_u64(7));
    let (mut c_a, mut c_e) = (Batch::default(), Batch::default());
    a.sample(&mut r1, &d_a, Some(&d_e), &mut b_a, &mut b_e);
    back.sample(&mut r2, &d_a, Some(&d_e), &mut c_a, &mut c_e);
    assert_eq!((b_a.obs.clone(), b_e.obs.clone()), (c_a.obs.clone(), c_e.obs.clone()));
    assert_eq!(a.update(&b_a, &b_e).critic_loss, back.update(&c_a, &c_e).critic_loss);
    // The weights are in the critic loss: the same networks and rows without a draw of their
    // own (a restored agent has none, so it weights nothing) give another loss.
    let mut t = crate::checkpoint::Tensors::default();
    let s = a.save_state(&mut t).expect("save");
    let mut unweighted = rlfd_agent("ddpgfd", "rlfd.prioritized=true");
    unweighted.load_state(&t, &s).expect("load");
    a.sample(&mut r1, &d_a, Some(&d_e), &mut b_a, &mut b_e);
    let (lw, lu) = (a.update(&b_a, &b_e).critic_loss[0], unweighted.update(&b_a, &b_e).critic_loss[0]);
    assert!(lw.is_finite() && lu.is_finite() && lw != lu, "{lw} vs {lu}");
}

/// Freezing the critics for an actor step computes no critic gradient and leaves the
/// actor's gradient as it was (compared through one plain SGD step from the same weights).
#[test]
fn frozen_critics_keep_the_actor_gradient() {
    use burn::optim::SgdConfig;
    let mut a = agent("td3");
    let b = batch(&mut ChaCha8Rng::seed_from_u64(4), 20);
    let s = a.states(&b, false, &a.device.clone());
    let loss = |a: &Agent| a.critic1.forward(s.clone(), a.actor.forward(s.clone())).mean();
    let sgd_step = |a: &Agent, grads: GradientsParams| SgdConfig::new().init().step(0.1, a.actor.clone(), grads).mlp.export();
    let mut g = loss(&a).backward();
    let (live_actor, live_critic) = (GradientsParams::from_module(&mut g, &a.actor), GradientsParams::from_module(&mut g, &a.critic1));
    let kept = a.freeze_critics();
    let mut g = loss(&a).backward();
    let (frozen_actor, frozen_critic) = (GradientsParams::from_module(&mut g, &a.actor), GradientsParams::from_module(&mut g, &a.critic1));
    assert!(!live_critic.is_empty() && frozen_critic.is_empty(), "{} vs {}", live_critic.len(), frozen_critic.len());
    let (w_live, w_frozen) = (sgd_step(&a, live_actor), sgd_step(&a, frozen_actor));
    a.thaw(kept);
    assert_eq!(w_live, w_frozen);
    assert_ne!(w_live, a.actor.mlp.export(), "the step moved the actor");
    let mut g = loss(&a).backward();
    assert!(!GradientsParams::from_module(&mut g, &a.critic1).is_empty(), "thawed critics train again");
}

/// Adam on a scalar: the first step is lr · sign(g) (bias-corrected m/√v = g/|g|).
#[test]
fn scalar_adam_first_step() {
    let mut opt = ScalarAdam::default();
    assert!((opt.step(1e-3, 5.0) - 1e-3).abs() < 1e-9);
    assert!((ScalarAdam::default().step(1e-3, -0.2) + 1e-3).abs() < 1e-9);
}

/// A batch whose loss overflows (one value of 3.4e38, the size of the attack that once turned
/// the policy into NaN; in the expert rows' Q_E, since eq. 11 clips the agent rows' TD loss)
/// changes nothing: the update is skipped whole and says so, and the next
/// finite batch trains as usual. For each base and preset.
#[test]
fn a_non_finite_loss_skips_the_update_whole() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
    for o in [&["algo=\"td3\""][..], &["algo=\"td3\"", "preset=\"reference\""], &["algo=\"sac\""], &["algo=\"ddpg\""]] {
        let mut o: Vec<String> = o.iter().map(|s| s.to_string()).collect();
        o.push("network.hidden=[16, 16]".to_owned());
        let cfg = Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}"));
        let mut a = Agent::new(&cfg, 10, 2);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let sizes = a.batch_sizes();
        let (agent_rows, expert_rows) = (batch(&mut rng, sizes.agent), batch(&mut rng, sizes.expert));
        // Past the policy delay, so the skipped update would have trained the actor too.
        a.update(&agent_rows, &expert_rows);
        let mut poisoned = expert_rows.clone();
        poisoned.q_e[0] = 3.4e38;
        let critic1_of = |a: &mut Agent| {
            a.burn_current();
            a.critic1.mlp.export()
        };
        let (actor, critic1, updates) = (a.policy(), critic1_of(&mut a), a.updates());
        let m = a.update(&agent_rows, &poisoned);
        assert!(m.skipped, "{o:?}: {m:?}");
        assert_eq!((a.policy().layers, critic1_of(&mut a), a.updates()), (actor.layers.clone(), critic1.clone(), updates + 1), "{o:?}: the skipped update changed something");
        let m = a.update(&agent_rows, &expert_rows);
        assert!(!m.skipped && m.critic_loss.iter().all(|v| v.is_finite()), "{o:?}: {m:?}");
        assert_ne!(critic1_of(&mut a), critic1, "{o:?}: the next update trained nothing");
    }
}

/// The dense update (`network.update = "dense"`) against burn's autodiff: from the same
/// networks, input scaling and batches (the paper's [400, 300] networks, 100 rows), one
/// update of each path gives the same losses and advantage and the same gradient of every
/// weight and bias of the actor and both critics, to 1e-5 relative (each gradient read from
/// Adam's first moment after a first step, `m = (1 − β1) g`, taken at learning rate 0). For plain TD3, AWET-TD3 with
/// either preset, an active clip, the other advantages, q_norm, and DDPG; on states that
/// burn's updates have moved from the initial ones.
#[test]
fn dense_update_gradients_match_burns_autodiff() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
    let settings: [&[&str]; 9] = [
        &["awet.enabled=false"],
        &["preset=\"paper\""],
        &["preset=\"paper\"", "awet.c_clip=1e-6"],
        &["preset=\"paper\"", "awet.advantage=\"loss_ratio\"", "awet.q_norm=\"mean_abs\""],
        &["preset=\"paper\"", "awet.advantage=\"none\"", "awet.clip=false"],
        &["preset=\"reference\""],
        &["preset=\"reference\"", "awet.c_clip=1e-6", "awet.advantage=\"softmax\""],
        &["algo=\"ddpg\""],
        &["algo=\"ddpg\"", "awet.enabled=false"],
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let scale = InputScale { mean: (0..10).map(|i| 0.1 * i as f32 - 0.4).collect(), scale: (0..10).map(|i| 0.5 + 0.1 * i as f32).collect() };
    for setting in settings {
        let build = |update: &str| {
            let o: Vec<String> = setting.iter().map(|s| s.to_string()).chain([format!("network.update=\"{update}\"")]).collect();
            let mut a = Agent::new(&Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}")), 10, 2);
            a.set_input_scale(scale.clone());
            a
        };
        let (mut burn, mut dense) = (build("burn"), build("dense"));
        assert!(dense.dense_covers() && !burn.dense_covers());
        let sizes = burn.batch_sizes();
        let delay = if burn.cfg.algo == Algo::Td3 { burn.cfg.online.policy_delay as u64 } else { 1 };
        let lr = burn.cfg.network.lr;
        for round in 0..3 {
            // burn's updates move the networks on.
            burn.cfg.network.lr = lr;
            for _ in 0..5 {
                burn.update(&batch(&mut rng, sizes.agent), &batch(&mut rng, sizes.expert));
            }
            let (b_a, b_e) = (batch(&mut rng, sizes.agent), batch(&mut rng, sizes.expert));
            // Both from burn's state, with fresh optimizers, on an update that trains the actor,
            // at learning rate 0: Adam's first step, about lr · sign(g), would turn the rounding
            // of gradients near 0 into critics that differ by 2 lr before the actor's step.
            (burn.cfg.network.lr, dense.cfg.network.lr) = (0.0, 0.0);
            let mut t = crate::checkpoint::Tensors::default();
            let s = burn.save_state(&mut t).unwrap_or_else(|e| panic!("{e}"));
            let (t, s) = s.with_fresh_optimizers(&t, delay * (round + 1) - 1);
            burn.load_state(&t, &s).unwrap_or_else(|e| panic!("{e}"));
            dense.load_state(&t, &s).unwrap_or_else(|e| panic!("{e}"));
            let (mb, md) = (burn.update(&b_a, &b_e), dense.update(&b_a, &b_e));
            let close = |x: f64, y: f64| (x - y).abs() <= 1e-5 * x.abs().max(y.abs()).max(1e-3) || (x.is_nan() && y.is_nan());
            let pairs = [
                ("critic 1 loss", mb.critic_loss[0], md.critic_loss[0]),
                ("critic 2 loss", mb.critic_loss[1], md.critic_loss[1]),
                ("actor loss", mb.actor_loss.unwrap_or(f64::NAN), md.actor_loss.unwrap_or(f64::NAN)),
                ("mean Q of B_A", mb.q_agent, md.q_agent),
                ("mean Q of B_E", mb.q_expert, md.q_expert),
                ("A_A", mb.a_a, md.a_a),
            ];
            assert!(mb.actor_loss.is_some() && !mb.skipped && !md.skipped, "{setting:?}: {mb:?}");
            let moments = |a: &Agent| {
                let mut t = crate::checkpoint::Tensors::default();
                a.save_state(&mut t).unwrap_or_else(|e| panic!("{e}"));
                t.names_under("").filter(|n| n.ends_with("moment_1")).map(|n| (n.to_owned(), t.f32(n).expect("f32").1)).collect::<Vec<_>>()
            };
            let (gb, gd) = (moments(&burn), moments(&dense));
            assert_eq!(gb.iter().map(|g| &g.0).collect::<Vec<_>>(), gd.iter().map(|g| &g.0).collect::<Vec<_>>(), "{setting:?}: the same parameters stepped");
            let nets = if burn.twin() { 3 } else { 2 };
            assert_eq!(gb.len(), nets * 2 * 3, "{setting:?}: every weight and bias of the stepped networks ({:?})", gb.iter().map(|g| &g.0).collect::<Vec<_>>());
            for ((name, b), (_, d)) in gb.iter().zip(&gd) {
                let norm = b.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt();
                let diff = b.iter().zip(d).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>().sqrt();
                assert!(diff <= 1e-5 * norm || (norm == 0.0 && diff == 0.0), "{setting:?}, round {round}: {name}: |Δg| {diff:e} against |g| {norm:e}");
            }
            for (what, x, y) in pairs {
                assert!(close(x, y), "{setting:?}, round {round}: {what} {x} (burn) vs {y} (dense)");
            }
            // The clip, where active, leaves the critics only B_E's gradient; elsewhere every
            // gradient is non-zero.
            assert!(gb.iter().all(|(_, g)| g.iter().any(|v| *v != 0.0)), "{setting:?}: a zero gradient");
        }
    }
}

/// The dense update keeps its state where a checkpoint and the policy read it: a checkpoint
/// taken after dense updates restores into a new agent that goes on bit for bit, and the
/// exported policy is the dense actor's.
#[test]
fn dense_state_survives_a_checkpoint() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
    let o = ["network.hidden=[16, 16]".to_owned()];
    let cfg = Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}"));
    let mut a = Agent::new(&cfg, 10, 2);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let sizes = a.batch_sizes();
    let batches: Vec<(Batch, Batch)> = (0..8).map(|_| (batch(&mut rng, sizes.agent), batch(&mut rng, sizes.expert))).collect();
    let start = a.policy();
    for (b_a, b_e) in &batches[..5] {
        a.update(b_a, b_e);
    }
    assert!(a.dense.is_some());
    assert_ne!(a.policy().layers, start.layers, "the policy read is the trained one");
    let mut t = crate::checkpoint::Tensors::default();
    let s = a.save_state(&mut t).unwrap_or_else(|e| panic!("{e}"));
    let mut b = Agent::new(&cfg, 10, 2);
    b.load_state(&t, &s).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(a.policy().layers, b.policy().layers);
    let rest = |x: &mut Agent| batches[5..].iter().map(|(b_a, b_e)| format!("{:?}", x.update(b_a, b_e))).collect::<Vec<_>>();
    assert_eq!(rest(&mut a), rest(&mut b));
    assert_eq!(a.policy().layers, b.policy().layers);
    // Brought back into burn, the modules hold what the dense state held.
    let policy = a.policy();
    a.burn_current();
    assert!(a.dense.is_none());
    assert_eq!(a.policy().layers, policy.layers);
}

/// DDPGfD's n-step loss is added to the 1-step loss with weight λ1: rows whose n-step columns
/// repeat their 1-step transition (R = r, s_{t+k} = s', γ^k = γ) give (1 + λ1) times the
/// 1-step loss of an agent without it, from the same networks; and the n-step target is what
/// trains the critic (rows whose n-step return is shifted move the loss).
#[test]
fn ddpgfd_adds_the_n_step_loss() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml");
    let cfg = |n: usize| {
        let o = ["algo=\"ddpg\"".to_owned(), "awet.enabled=false".into(), "rlfd.method=\"ddpgfd\"".into(), "network.hidden=[16, 16]".into(), format!("rlfd.n_step={n}"), "rlfd.n_step_weight=0.5".into()];
        Config::load(&path, &o).unwrap_or_else(|e| panic!("{e}"))
    };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let plain = batch(&mut rng, 20);
    let mut with_n = plain.clone();
    let gamma = cfg(1).online.gamma as f32;
    with_n.rew_n = plain.rew.clone();
    with_n.next_obs_n = plain.next_obs.clone();
    with_n.disc_n = plain.done.iter().map(|d| gamma * (1.0 - d)).collect();
    let empty = Batch::default();
    let (mut one, mut n) = (Agent::new(&cfg(1), 10, 2), Agent::new(&cfg(3), 10, 2));
    let l1 = one.update(&plain, &empty).critic_loss[0];
    let ln = n.update(&with_n, &empty).critic_loss[0];
    assert!((ln - 1.5 * l1).abs() <= 1e-5 * l1.abs().max(1.0), "{ln} against 1.5 × {l1}");
    let mut shifted = with_n.clone();
    shifted.rew_n.iter_mut().for_each(|r| *r += 1.0);
    let ls = Agent::new(&cfg(3), 10, 2).update(&shifted, &empty).critic_loss[0];
    assert!((ls - ln).abs() > 1e-3, "a shifted n-step return leaves the loss at {ls}");
}
