//! Checkpoints and `--resume` of the single-process trainer, with real learner processes on a
//! 20-episode Reacher run (a checkpoint every 3 kept episodes):
//! - killed with SIGKILL twice, each time at a random moment between checkpoints, and resumed
//!   each time (the second time with its newest checkpoint torn): it ends bit for bit where the
//!   uninterrupted run ends;
//! - stopped with SIGTERM: it exits 0 with a checkpoint, the policy so far and
//!   `"status": "interrupted"`; a resume with a changed config is refused naming the field, and
//!   one with a safe change goes on and ends bit for bit as the uninterrupted run;
//! - a run directory that holds a run is refused without `--resume`, naming the flag;
//! - DDPGfD with n-step returns and prioritised replay, killed and resumed, ends bit for bit.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use awet_learner::checkpoint;
use awet_tests::procs::{bin, read_json, Proc};
use awet_tests::{fingerprint_run, repo_root};
use rand::{Rng, SeedableRng};

const RUN: [&str; 4] = ["online.episodes=20", "eval.every=10", "eval.episodes=10", "checkpoint.every=3"];

/// A folder of this test binary's own under the target directory.
fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("resume").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

fn learner(run_dir: &Path, demos: &Path, resume: bool, extra: &[&str]) -> Proc {
    let root = repo_root();
    let mut cmd = Command::new(bin("learner"));
    cmd.current_dir(&root).arg("--config").arg(root.join("deploy/configs/reacher.toml")).arg("--run-dir").arg(run_dir);
    for o in RUN.iter().chain(extra) {
        cmd.arg("--set").arg(o);
    }
    cmd.arg("--set").arg(format!("demos.path=\"{}\"", demos.display()));
    if resume {
        cmd.arg("--resume");
    }
    Proc::spawn("learner", cmd)
}

/// The demonstrations (recorded by the first run) and the uninterrupted run's fingerprint.
fn reference() -> &'static (PathBuf, String) {
    static REFERENCE: OnceLock<(PathBuf, String)> = OnceLock::new();
    REFERENCE.get_or_init(|| {
        let dir = scratch("reference");
        let demos = dir.join("reacher.npz");
        let run = dir.join("run");
        let (ok, _) = learner(&run, &demos, false, &[]).finish(Duration::from_secs(600));
        assert!(ok, "the uninterrupted run failed");
        (demos, fingerprint_run(&run))
    })
}

/// The newest checkpoint's number in `run`.
fn newest(run: &Path) -> Option<u64> {
    checkpoint::list(&checkpoint::folder(run)).last().map(|(k, _)| *k)
}

/// Waits until `run` has a checkpoint numbered `at_least` or more, then a random moment of up to
/// 1.5 s more (somewhere between two checkpoints); false if `p` ended first.
fn wait_then_pause(p: &mut Proc, run: &Path, at_least: u64, rng: &mut impl Rng) -> bool {
    let t0 = Instant::now();
    while newest(run).is_none_or(|k| k < at_least) {
        if p.child.try_wait().expect("wait").is_some() {
            return false;
        }
        assert!(t0.elapsed() < Duration::from_secs(300), "no checkpoint {at_least} within 300 s:\n{}", p.log());
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(rng.random_range(0..1500)));
    p.child.try_wait().expect("wait").is_none()
}

fn rng() -> rand_chacha::ChaCha8Rng {
    let seed = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    eprintln!("kill moments drawn from seed {seed}");
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

#[test]
fn a_run_killed_twice_and_resumed_ends_bit_for_bit_as_the_uninterrupted_run() {
    let (demos, want) = reference();
    let dir = scratch("killed");
    let run = dir.join("run");
    let mut rng = rng();
    let mut p = learner(&run, demos, false, &[]);
    // First kill: past checkpoint 3. Second: past the checkpoint after the one resumed from,
    // with the newest checkpoint then torn (its last bytes cut), so the one before it is used.
    for k in 0..2 {
        let at_least = newest(&run).map_or(3, |n| n + 3);
        if wait_then_pause(&mut p, &run, at_least, &mut rng) {
            let before = newest(&run);
            p.kill();
            eprintln!("killed after checkpoint {before:?}");
            if k == 1 {
                let (_, path) = checkpoint::list(&checkpoint::folder(&run)).pop().expect("a checkpoint");
                let len = std::fs::metadata(&path).expect("checkpoint").len();
                std::fs::File::options().write(true).open(&path).and_then(|f| f.set_len(len / 2)).expect("tear the checkpoint");
            }
        } else {
            panic!("the run ended (or failed) before kill {}:\n{}", k + 1, p.log());
        }
        p = learner(&run, demos, true, &[]);
        p.wait_for_line("resumed from", Duration::from_secs(120));
        if k == 1 {
            let line = p.wait_for_line("skipped", Duration::from_secs(5));
            assert!(line.contains("checkpoint-") && (line.contains("not a readable") || line.contains("checksum")), "{line}");
        }
    }
    let (ok, _) = p.finish(Duration::from_secs(600));
    assert!(ok, "the resumed run failed");
    assert_eq!(read_json(&run.join("report.json"))["status"], "done");
    assert_eq!(&fingerprint_run(&run), want, "the resumed run's output differs from the uninterrupted run's");
}

#[test]
fn sigterm_writes_a_checkpoint_and_the_resumed_run_ends_bit_for_bit() {
    let (demos, want) = reference();
    let dir = scratch("sigterm");
    let run = dir.join("run");
    let mut rng = rng();
    let mut p = learner(&run, demos, false, &[]);
    assert!(wait_then_pause(&mut p, &run, 3, &mut rng), "the run ended before the signal");
    p.signal("TERM");
    let t0 = Instant::now();
    let (ok, _) = p.finish(Duration::from_secs(10));
    assert!(ok, "SIGTERM: the learner did not exit 0");
    eprintln!("stopped in {:.2} s", t0.elapsed().as_secs_f64());
    let report = read_json(&run.join("report.json"));
    assert_eq!(report["status"], "interrupted");
    assert!(run.join("policy.npz").exists(), "no policy after SIGTERM");
    let stopped_at = newest(&run).expect("a checkpoint on SIGTERM");
    assert_eq!(stopped_at, report["episodes"].as_u64().expect("episodes"), "the last checkpoint is not where the run stopped");

    // A changed config is refused, naming the field, and changes nothing.
    let metrics = std::fs::read(run.join("metrics.jsonl")).expect("metrics");
    let refused = learner(&run, demos, true, &["online.gamma=0.9"]);
    let status = wait_exit(refused);
    assert_eq!(status.0, Some(64), "a changed config: {}", status.1);
    assert!(status.1.contains("online.gamma") && status.1.contains("cannot resume"), "{}", status.1);
    assert_eq!(std::fs::read(run.join("metrics.jsonl")).expect("metrics"), metrics, "the refusal touched the run");

    // Without --resume the directory is refused, naming the flag.
    let (code, log) = wait_exit(learner(&run, demos, false, &[]));
    assert_eq!(code, Some(64), "{log}");
    assert!(log.contains("--resume") && log.contains("holds a run"), "{log}");

    // A safe change (the evaluation's size here, set back to the same) and the run goes on.
    let p = learner(&run, demos, true, &["eval.episodes=10"]);
    let (ok, _) = p.finish(Duration::from_secs(600));
    assert!(ok, "the resumed run failed");
    assert_eq!(read_json(&run.join("report.json"))["status"], "done");
    assert_eq!(&fingerprint_run(&run), want, "the resumed run's output differs from the uninterrupted run's");
}

/// DDPGfD with everything it checkpoints beyond the bases' state: the n-step columns of D_A and
/// D_E and the prioritised replay's priorities. Killed once between checkpoints and resumed,
/// it ends bit for bit as its uninterrupted run.
#[test]
fn ddpgfd_with_n_step_and_prioritized_replay_resumes_bit_for_bit() {
    const DDPGFD: [&str; 6] = ["algo=\"ddpg\"", "awet.enabled=false", "rlfd.method=\"ddpgfd\"", "rlfd.n_step=5", "rlfd.prioritized=true", "rlfd.per.alpha=0.6"];
    let (demos, _) = reference();
    let dir = scratch("ddpgfd");
    let (whole, run) = (dir.join("whole"), dir.join("run"));
    let (ok, _) = learner(&whole, demos, false, &DDPGFD).finish(Duration::from_secs(600));
    assert!(ok, "the uninterrupted DDPGfD run failed");
    let mut rng = rng();
    let mut p = learner(&run, demos, false, &DDPGFD);
    assert!(wait_then_pause(&mut p, &run, 6, &mut rng), "the run ended before the kill");
    p.signal("KILL");
    let _ = p.finish(Duration::from_secs(10));
    let (ok, _) = learner(&run, demos, true, &DDPGFD).finish(Duration::from_secs(600));
    assert!(ok, "the resumed DDPGfD run failed");
    assert_eq!(fingerprint_run(&run), fingerprint_run(&whole), "the resumed run's output differs from the uninterrupted run's");
}

/// Waits (at most 120 s) for `p` to exit; its exit code and log.
fn wait_exit(mut p: Proc) -> (Option<i32>, String) {
    let t0 = Instant::now();
    loop {
        if let Some(s) = p.child.try_wait().expect("wait") {
            std::thread::sleep(Duration::from_millis(100));
            return (s.code(), p.log());
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "still running after 120 s:\n{}", p.log());
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The service across two learner crashes: a learner with a shared-memory actor and a gRPC actor
/// is killed (SIGKILL) twice between checkpoints and resumed on the same address; the actors are
/// never restarted. The run finishes its budget, no (actor, episode) is stored twice, and the
/// episodes missing from each actor's stored sequence are exactly what the learner counts as run
/// after the checkpoint it resumed from (`lost_after_checkpoint`; ET is off, so no episode is
/// discarded).
#[test]
fn a_service_learner_killed_twice_is_resumed_and_its_actors_go_on() {
    let dir = scratch("service");
    let run = dir.join("run");
    let port = awet_tests::procs::free_port();
    let root = repo_root();
    let start = |resume: bool| {
        let mut cmd = Command::new(bin("learner"));
        cmd.current_dir(&root).arg("--config").arg(root.join("deploy/configs/pendulum.toml")).arg("--run-dir").arg(&run).arg("--listen").arg(format!("127.0.0.1:{port}"));
        for s in ["actors.local=0", "online.episodes=40", "offline.critic_steps=100", "offline.actor_steps=100", "eval.every=10", "eval.episodes=5", "checkpoint.every=5", "service.max_ahead_steps=200", "awet.early_termination=false"] {
            cmd.arg("--set").arg(s);
        }
        cmd.arg("--set").arg(format!("demos.path=\"{}\"", dir.join("demos.npz").display()));
        if resume {
            cmd.arg("--resume");
        }
        Proc::spawn("learner", cmd)
    };
    let mut rng = rng();
    let mut learner = start(false);
    let url = format!("http://127.0.0.1:{port}");
    let actors = [awet_tests::procs::actor(0, &url, "shm"), awet_tests::procs::actor(1, &url, "grpc")];
    for k in 0..2 {
        let at_least = newest(&run).map_or(10, |n| n + 5);
        assert!(wait_then_pause(&mut learner, &run, at_least, &mut rng), "the run ended before kill {}:\n{}", k + 1, learner.log());
        learner.kill();
        learner = start(true);
        learner.wait_for_line("resumed from", Duration::from_secs(60));
    }
    let (ok, _) = learner.finish(Duration::from_secs(300));
    assert!(ok, "the resumed learner failed");
    for a in actors {
        let (ok, out) = a.finish(Duration::from_secs(60));
        assert!(ok && out.contains("\"finished\":true"), "an actor did not finish: {out}");
    }
    let report = read_json(&run.join("report.json"));
    assert_eq!((report["status"].as_str(), report["episodes"].as_u64()), (Some("done"), Some(40)), "{report}");
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl")).expect("metrics").lines().map(|l| serde_json::from_str(l).expect("a line")).collect();
    assert_eq!(lines.len(), 40, "one metrics line per kept episode");
    let mut stored = std::collections::BTreeMap::<u64, Vec<u64>>::new();
    for l in &lines {
        stored.entry(l["actor"].as_u64().expect("actor")).or_default().push(l["episode"].as_u64().expect("episode"));
    }
    let mut missing = 0;
    for (actor, eps) in &mut stored {
        eps.sort_unstable();
        let n = eps.len();
        eps.dedup();
        assert_eq!(eps.len(), n, "actor {actor}: an episode stored twice: {eps:?}");
        missing += eps.last().map_or(0, |&m| m + 1) - n as u64;
    }
    assert_eq!(Some(missing), report["lost_after_checkpoint"].as_u64().or(Some(0)), "episodes missing from the actors' sequences: {stored:?}");
    // Every evaluation asked for is logged once, the ones in flight at a checkpoint too.
    let evals: Vec<u64> = std::fs::read_to_string(run.join("eval.jsonl")).expect("eval.jsonl").lines().map(|l| serde_json::from_str::<serde_json::Value>(l).expect("a line")["episodes_kept"].as_u64().expect("episodes_kept")).collect();
    assert_eq!(evals, [0, 10, 20, 30, 40], "eval.jsonl");
}
