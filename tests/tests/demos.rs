//! Demonstration files: recorded by the experts, loaded back, read by `numpy.load`, and bad
//! files refused with the file and the problem named.

use std::path::Path;
use std::process::Command;

use awet_common::demos::{record, DemoSet, Labels};
use awet_common::experts::expert_for;
use awet_common::tasks::{AnyEnv, TaskName};
use awet_tests::test_python;

fn recorded(task: TaskName, n: usize) -> DemoSet {
    let mut env = AnyEnv::new(task).expect("make the task");
    record(&mut env, expert_for(task).as_mut(), n, 3, 0.0, Labels::Executed, |_, _| {}).expect("record")
}

/// Pusher, on the restored model (spec §6), records successful 50-step demonstrations: each one's
/// mean distance over its last 10 steps is within 0.08 (rewards are −distance).
#[test]
fn pusher_records_successful_demonstrations() {
    let mut attempts = 0;
    let mut env = AnyEnv::new(TaskName::Pusher).expect("make the task");
    let set = record(&mut env, expert_for(TaskName::Pusher).as_mut(), 10, 0, 0.0, Labels::Executed, |_, a| attempts = a)
        .expect("record 10 Pusher demonstrations");
    assert_eq!((set.episodes(), set.steps()), (10, 500));
    for (k, episode) in set.rewards.chunks(50).enumerate() {
        let mean: f64 = episode[40..].iter().map(|r| -r).sum::<f64>() / 10.0;
        assert!(mean <= 0.08, "demonstration {k}: mean distance over the last 10 steps {mean}");
    }
    eprintln!("pusher: 10 demonstrations in {attempts} attempts");
}

/// Files round-trip exactly, and numpy reads the same arrays with its own loader.
#[test]
fn recorded_files_load_back_and_numpy_reads_them() {
    let dir = tempfile::tempdir().expect("tempdir");
    for task in [TaskName::Pendulum, TaskName::Reacher, TaskName::FetchReach] {
        let set = recorded(task, 3);
        assert_eq!((set.episodes(), set.steps()), (3, 150));
        assert!(set.truncations.iter().filter(|&&t| t).count() == 3 && !set.terminations.iter().any(|&d| d));
        let path = dir.path().join(format!("{task}.npz"));
        set.save(&path).expect("save");
        assert_eq!(DemoSet::load(&path, Some(task)).expect("load"), set);

        let script = "import sys, numpy as np\n\
            d = np.load(sys.argv[1])\n\
            print(str(d['task']), int(d['format_version']), d['observations'].shape[0], d['observations'].shape[1], \
                  d['actions'].shape[1], int(d['episode_lengths'].sum()), repr(float(d['rewards'].sum())))";
        let out = Command::new(test_python()).args(["-c", script]).arg(&path).output().expect("python");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let (obs_dim, act_dim) = awet_common::tasks::dims(task);
        let want = format!(
            "{task} 1 150 {obs_dim} {act_dim} 150 {:?}",
            set.rewards.iter().sum::<f64>()
        );
        let got = String::from_utf8_lossy(&out.stdout).trim().to_owned();
        assert_eq!(got.rsplit_once(' ').map(|g| g.0), want.rsplit_once(' ').map(|w| w.0));
        let (gs, ws): (f64, f64) = (
            got.rsplit(' ').next().and_then(|v| v.parse().ok()).expect("sum"),
            set.rewards.iter().sum(),
        );
        assert!((gs - ws).abs() < 1e-9 * ws.abs().max(1.0), "numpy sum {gs}, ours {ws}");
    }
}

fn error_of(path: &Path, task: Option<TaskName>) -> String {
    DemoSet::load(path, task).err().map(|e| e.to_string()).expect("loading must fail")
}

/// Empty, truncated, wrong-task, non-finite and inconsistent files are errors naming the file.
#[test]
fn bad_files_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().expect("tempdir");
    let good = recorded(TaskName::Pendulum, 2);
    let path = dir.path().join("good.npz");
    good.save(&path).expect("save");
    let bytes = std::fs::read(&path).expect("read");
    let name = path.display().to_string();

    let empty = dir.path().join("empty.npz");
    std::fs::write(&empty, b"").expect("write");
    assert_eq!(error_of(&empty, None), format!("demo file {}: the file is empty", empty.display()));

    let truncated = dir.path().join("truncated.npz");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).expect("write");
    let e = error_of(&truncated, None);
    assert!(e.starts_with(&format!("demo file {}: not a readable .npz", truncated.display())), "{e}");

    assert_eq!(
        error_of(&path, Some(TaskName::Reacher)),
        format!("demo file {name}: it holds demonstrations for 'pendulum', not 'reacher'")
    );

    let missing = dir.path().join("missing.npz");
    assert!(error_of(&missing, None).starts_with(&format!("demo file {}: cannot open", missing.display())));

    let mut nan = good.clone();
    nan.observations[7] = f64::NAN;
    let p = dir.path().join("nan.npz");
    nan.save(&p).expect("save");
    assert!(error_of(&p, None).ends_with("array 'observations' has a non-finite value at flat index 7"));

    let mut short = good.clone();
    short.episode_lengths[1] = 49;
    let p = dir.path().join("lengths.npz");
    short.save(&p).expect("save");
    assert!(error_of(&p, None).ends_with("episode_lengths sum to 99, but there are 100 transitions"));

    let mut wide = good.clone();
    wide.obs_dim = 4;
    wide.observations = vec![0.0; 400];
    wide.next_observations = vec![0.0; 400];
    let p = dir.path().join("shape.npz");
    wide.save(&p).expect("save");
    assert!(error_of(&p, None).ends_with("array 'observations' has shape [100, 4], expected [100, 3]"));
}

/// Recording with action noise is seeded (the same file twice), stores the executed actions
/// (each step's stored action differs from the unperturbed expert's on the same state) or, with
/// clean labels, the expert's own on the same noisy states, and keeps only successful episodes.
#[test]
fn noisy_recording_is_seeded_and_stores_the_labels_asked_for() {
    let noisy = |noise: f64, labels: Labels| {
        let mut env = AnyEnv::new(TaskName::Reacher).expect("make the task");
        record(&mut env, expert_for(TaskName::Reacher).as_mut(), 3, 3, noise, labels, |_, _| {}).expect("record")
    };
    let (a, b, clean) = (noisy(0.1, Labels::Executed), noisy(0.1, Labels::Executed), noisy(0.0, Labels::Executed));
    assert_eq!(a, b);
    assert_eq!(a.episodes(), 3);
    // An episode seed kept in both: the same first state, a different first action.
    let (i, j) = (0..3)
        .find_map(|i| clean.episode_seeds.iter().position(|&s| s == a.episode_seeds[i]).map(|j| (i, j)))
        .expect("an episode seed kept with and without noise");
    let (obs, act) = (|k: usize| k * 50 * 10..k * 50 * 10 + 10, |k: usize| k * 50 * 2..k * 50 * 2 + 2);
    assert_eq!(a.observations[obs(i)], clean.observations[obs(j)]);
    assert!(a.actions[act(i)] != clean.actions[act(j)], "{:?} vs {:?}", &a.actions[act(i)], &clean.actions[act(j)]);
    assert!(a.actions.iter().all(|x| (-1.0..=1.0).contains(x)));
    // DART's labels: the same noisy states, each labelled with the expert's own action there
    // (the first, on the shared first state, is the unperturbed expert's).
    let dart = noisy(0.1, Labels::Clean);
    assert_eq!((&dart.observations, &dart.next_observations, &dart.rewards), (&a.observations, &a.next_observations, &a.rewards));
    assert_eq!(dart.actions[act(i)], clean.actions[act(j)]);
    assert!(dart.actions != a.actions);
    let mut env = AnyEnv::new(TaskName::Reacher).expect("make the task");
    assert!(record(&mut env, expert_for(TaskName::Reacher).as_mut(), 1, 3, f64::NAN, Labels::Executed, |_, _| {}).is_err());
}
