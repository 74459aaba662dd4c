//! Our four tasks against Gymnasium's `Pendulum-v1`, `Reacher-v5`, `Pusher-v5` and
//! `FetchReachDense-v4`: same state, same random actions, observations equal within 1e-6.

use awet_common::replay::replay;
use awet_common::tasks::{AnyEnv, Env, TaskName};
use awet_tests::{gymnasium_replay, Case};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const STEPS: usize = 60;
const TOLERANCE: f64 = 1e-6;

/// Random actions over the task's whole action range.
fn random_actions(env: &AnyEnv, rng: &mut ChaCha8Rng, n: usize) -> Vec<Vec<f64>> {
    let spec = env.spec();
    (0..n)
        .map(|_| (0..spec.act_dim()).map(|i| rng.random_range(spec.action_low[i]..=spec.action_high[i])).collect())
        .collect()
}

/// Three seeds, each from its reset state and from a state 20 random steps later.
fn check(task: TaskName) {
    let mut env = AnyEnv::new(task).expect("make the task (run deploy/setup.sh)");
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let mut cases = Vec::new();
    for seed in 0..3 {
        env.reset(seed).expect("reset");
        cases.push(Case { state: env.state(), actions: random_actions(&env, &mut rng, STEPS) });
        for a in random_actions(&env, &mut rng, 20) {
            env.step(&a).expect("step");
        }
        cases.push(Case { state: env.state(), actions: random_actions(&env, &mut rng, STEPS) });
    }
    let theirs = gymnasium_replay(task, &cases);
    assert_eq!(theirs.len(), cases.len());
    let mut worst = 0.0f64;
    for (k, (case, gym)) in cases.iter().zip(&theirs).enumerate() {
        let (initial, steps) = replay(&mut env, &case.state, &case.actions).expect("replay");
        let ours: Vec<&Vec<f64>> = std::iter::once(&initial).chain(steps.iter().map(|s| &s.obs)).collect();
        assert_eq!(ours.len(), gym.len(), "{task} case {k}: step count");
        for (t, (o, g)) in ours.iter().zip(gym).enumerate() {
            assert_eq!(o.len(), g.len(), "{task} case {k} step {t}: observation length");
            for (i, (a, b)) in o.iter().zip(g).enumerate() {
                let err = (a - b).abs();
                worst = worst.max(err);
                assert!(err <= TOLERANCE, "{task} case {k} step {t} obs[{i}]: ours {a}, Gymnasium {b}");
            }
        }
    }
    eprintln!("{task}: {} cases x {STEPS} steps, worst |ours - Gymnasium| = {worst:.3e}", cases.len());
}

/// Pendulum matches `Pendulum-v1` (whose observations are float32).
#[test]
fn pendulum_matches_gymnasium() {
    check(TaskName::Pendulum);
}

/// Reacher matches `Reacher-v5`.
#[test]
fn reacher_matches_gymnasium() {
    check(TaskName::Reacher);
}

/// Pusher matches `gym.make("Pusher-v5", xml_file=<our model file>)`.
#[test]
fn pusher_matches_gymnasium() {
    check(TaskName::Pusher);
}

/// Our Pusher model is the wheel's `pusher_v5.xml` with one attribute changed (spec §6): the
/// object's cylinder geom at `density="12.73"`. Every other line, and every other attribute of
/// that line, is the wheel's.
#[test]
fn pusher_model_differs_in_the_object_density_alone() {
    let dir = awet_common::tasks::assets_dir();
    let read = |rel: &str| {
        std::fs::read_to_string(dir.join(rel)).unwrap_or_else(|e| panic!("read {rel} (run deploy/setup.sh): {e}"))
    };
    let (theirs, ours) = (read("gymnasium/pusher_v5.xml"), read(awet_common::tasks::PUSHER_MODEL_FILE));
    let (theirs, ours): (Vec<&str>, Vec<&str>) = (theirs.lines().collect(), ours.lines().collect());
    assert_eq!(theirs.len(), ours.len(), "line count");
    let changed: Vec<usize> = (0..theirs.len()).filter(|&i| theirs[i] != ours[i]).collect();
    assert_eq!(changed.len(), 1, "lines that differ: {changed:?}");
    let (a, b) = (theirs[changed[0]], ours[changed[0]]);
    // The object's cylinder, inside `<body name="object" ...>`, and nothing but its density.
    let body = theirs[..changed[0]].iter().rev().find(|l| l.contains("<body")).expect("enclosing body");
    assert!(body.contains(r#"name="object""#), "the changed line is in {body}");
    assert!(a.contains(r#"type="cylinder""#), "{a}");
    assert_eq!(a.replace(r#"density="0.01""#, r#"density="12.73""#), b, "only the density differs");
    assert_ne!(a, b);
}

/// FetchReach matches `FetchReachDense-v4` (observation then desired goal).
#[test]
fn fetch_reach_matches_gymnasium() {
    check(TaskName::FetchReach);
}
