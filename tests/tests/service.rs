//! The distributed service, as real processes and in process (threads of this test): a learner
//! and two actors over gRPC, shared memory and both, on Pendulum and Reacher; bad rollouts; an actor killed and restarted; an actor that starts before its learner;
//! lockstep; SIGINT and SIGTERM. Each run checks that every kept rollout arrived exactly once (actor and learner
//! counts agree), that discarded ones never reached D_A, that policy versions advanced and that
//! status reports it all.

use std::path::Path;
use std::time::Duration;

use awet_proto::v1 as pb;
use awet_proto::v1::learner_client::LearnerClient;
use awet_tests::inproc;
use awet_tests::procs::{actor, learner, read_json, Proc};
use serde_json::Value;

const T: u64 = 50;
const LIMIT: Duration = Duration::from_secs(600);

/// Short runs: a small offline stage and few, short evaluations.
fn quick(budget: u64) -> Vec<String> {
    [
        format!("online.episodes={budget}"),
        "offline.critic_steps=100".into(),
        "offline.actor_steps=100".into(),
        format!("eval.every={}", budget / 2),
        "eval.episodes=5".into(),
        "service.weights_every=25".into(),
        "service.max_ahead_steps=200".into(),
        // Every rollout is replayed at the learner: an honest actor's must match, bit for bit.
        "trust.verify_fraction_loopback=1.0".into(),
        "trust.verify_tolerance=0.0".into(),
    ]
    .to_vec()
}

fn refs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn summary(out: &str) -> Value {
    let line = out.lines().last().unwrap_or_else(|| panic!("actor printed no summary: {out:?}"));
    serde_json::from_str(line).unwrap_or_else(|e| panic!("actor summary {line}: {e}"))
}

fn u(v: &Value, k: &str) -> u64 {
    v[k].as_u64().unwrap_or_else(|| panic!("{k} missing in {v}"))
}

/// The run's checks against the actors' own summaries.
fn check_run(run_dir: &Path, budget: u64, summaries: &[Value]) -> Value {
    let status = read_json(&run_dir.join("status.json"));
    let report = read_json(&run_dir.join("report.json"));
    assert_eq!(status["phase"], "done", "{status}");
    assert_eq!(u(&status, "episodes_kept"), budget, "{status}");
    assert_eq!(u(&report, "episodes"), budget, "{report}");
    // Exactly the kept steps are in D_A: discarded episodes never got there.
    assert_eq!(u(&status, "agent_buffer"), budget * T, "{status}");
    assert_eq!(u(&status, "updates"), budget * T, "one update per kept step: {status}");
    assert_eq!(u(&status, "rejected"), 0, "{status}");
    assert_eq!(u(&status, "replay_mismatches"), 0, "{status}");
    assert!(u(&status, "replayed") >= budget, "every rollout is replayed: {status}");
    let actors = status["actors"].as_array().expect("actors");
    let kept_sum: u64 = actors.iter().map(|a| u(a, "kept")).sum();
    assert_eq!(kept_sum, budget, "{status}");
    for s in summaries {
        let id = u(s, "id");
        let a = actors.iter().find(|a| u(a, "id") == id).unwrap_or_else(|| panic!("actor {id} not in status {status}"));
        // Every shipped rollout arrived once: stored, or refused because the budget was full.
        assert_eq!(u(s, "kept"), u(a, "kept") + u(a, "late"), "actor {id}: {s} vs {a}");
        assert_eq!(u(s, "discarded"), u(a, "discarded"), "actor {id}: {s} vs {a}");
        assert!(s["finished"].as_bool().unwrap_or(false), "actor {id} did not see the end: {s}");
    }
    assert!(u(&status, "policy_version") >= budget, "a new policy at least every kept episode: {status}");
    let lines = std::fs::read_to_string(run_dir.join("metrics.jsonl")).expect("metrics");
    assert_eq!(lines.lines().count() as u64, budget, "one metrics line per kept episode");
    for f in ["policy.npz", "policy.onnx", "curves.svg"] {
        assert!(run_dir.join(f).exists(), "{f} missing");
    }
    // The learning curve: after the offline stage (every run here has demonstrations), the
    // periodic evaluations in order, the final one at the budget.
    let evals = std::fs::read_to_string(run_dir.join("eval.jsonl")).expect("eval.jsonl");
    let kept: Vec<u64> = evals.lines().map(|l| u(&serde_json::from_str(l).expect("an eval line"), "episodes_kept")).collect();
    assert_eq!(kept.first(), Some(&0), "{evals}");
    assert_eq!(kept.last(), Some(&budget), "{evals}");
    assert!(kept.windows(2).all(|w| w[0] < w[1]), "{evals}");
    status
}

/// How the learner and the actors run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// The `learner` and `actor` binaries.
    Processes,
    /// Threads of the test process (the same library code the binaries call).
    InProcess,
}

fn run_actors(mode: Mode, config: &str, budget: u64, extra: &[&str], transports: &[&str]) -> (Value, Vec<Value>) {
    let dir = tempfile::tempdir().expect("tempdir");
    let run_dir = dir.path().join("run");
    let mut o = quick(budget);
    o.extend(extra.iter().map(|s| s.to_string()));
    let summaries: Vec<Value> = match mode {
        Mode::Processes => {
            let (l, url) = learner(config, &run_dir, &refs(&o));
            let actors: Vec<Proc> = transports.iter().enumerate().map(|(i, t)| actor(i as u32, &url, t)).collect();
            let (ok, _) = l.finish(LIMIT);
            assert!(ok, "learner failed");
            actors
                .into_iter()
                .map(|a| {
                    let (ok, out) = a.finish(Duration::from_secs(30));
                    assert!(ok, "actor failed");
                    summary(&out)
                })
                .collect()
        }
        Mode::InProcess => {
            let l = inproc::learner(config, &run_dir, &refs(&o));
            let actors: Vec<_> = transports.iter().enumerate().map(|(i, t)| inproc::actor(i as u32, &l.url, t)).collect();
            l.finish(LIMIT).unwrap_or_else(|e| panic!("learner failed: {e}"));
            actors
                .into_iter()
                .map(|a| {
                    let s = inproc::join_within(a, Duration::from_secs(30), "actor").unwrap_or_else(|e| panic!("actor failed: {e}"));
                    serde_json::to_value(&s).expect("summary")
                })
                .collect()
        }
    };
    for s in &summaries {
        assert!(u(s, "versions_seen") >= 2, "the actor's policy never advanced: {s}");
    }
    let status = check_run(&run_dir, budget, &summaries);
    (status, summaries)
}

/// A learner and two actors on `task`: Pendulum with the default preset, Reacher with the
/// reference preset (its ET discards episodes at the actors).
fn two_actors(mode: Mode, task: &str, transports: [&str; 2]) {
    let (config, extra) = match task {
        "pendulum" => ("deploy/configs/pendulum.toml", vec!["service.listen=\"127.0.0.1:0\""]),
        "reacher" => ("deploy/configs/reacher.toml", vec!["preset=reference"]),
        other => panic!("no test setting for {other}"),
    };
    let (status, summaries) = run_actors(mode, config, 12, &extra, &transports);
    // The check ran at the actors: every discard is theirs and none reached D_A (checked above).
    let discarded: u64 = summaries.iter().map(|s| u(s, "discarded")).sum();
    assert_eq!(discarded, u(&status, "episodes_discarded"));
}

/// Each transport alone and both mixed, on both tasks, in both modes.
macro_rules! two_actor_tests {
    ($($name:ident: $mode:ident, $task:literal, [$a:literal, $b:literal];)*) => {
        $(
            #[test]
            fn $name() {
                two_actors(Mode::$mode, $task, [$a, $b]);
            }
        )*
    };
}

two_actor_tests! {
    processes_pendulum_grpc_and_shm: Processes, "pendulum", ["grpc", "shm"];
    processes_pendulum_two_shm: Processes, "pendulum", ["shm", "shm"];
    processes_pendulum_two_grpc: Processes, "pendulum", ["grpc", "grpc"];
    processes_reacher_grpc_and_shm: Processes, "reacher", ["grpc", "shm"];
    processes_reacher_two_shm: Processes, "reacher", ["shm", "shm"];
    processes_reacher_two_grpc: Processes, "reacher", ["grpc", "grpc"];
    in_process_pendulum_grpc_and_shm: InProcess, "pendulum", ["grpc", "shm"];
    in_process_pendulum_two_shm: InProcess, "pendulum", ["shm", "shm"];
    in_process_pendulum_two_grpc: InProcess, "pendulum", ["grpc", "grpc"];
    in_process_reacher_grpc_and_shm: InProcess, "reacher", ["grpc", "shm"];
    in_process_reacher_two_shm: InProcess, "reacher", ["shm", "shm"];
    in_process_reacher_two_grpc: InProcess, "reacher", ["grpc", "grpc"];
}

/// SAC's Gaussian policy reaches actors over both transports (each samples it to explore), and
/// the run keeps every count straight as with the deterministic bases.
/// Eight shared-memory and eight gRPC actors under backpressure: every actor's share of the
/// stored rollouts is within 2× of the mean (one rollout service per shm actor, read in turn;
/// with one service for all, its first publisher's queue was always read first and two of three
/// shm actors stored nothing), and every actor sees the end (none quits held back).
#[test]
fn in_process_sixteen_actors_share_the_learner_fairly() {
    let budget = 96;
    let transports = ["shm", "grpc"].repeat(8);
    let (status, _) = run_actors(Mode::InProcess, "deploy/configs/pendulum.toml", budget, &[], &transports);
    // What the learner stored of each actor (ids 0-5, in the order of `transports`).
    let actors = status["actors"].as_array().expect("actors");
    let kept: Vec<u64> = (0..transports.len() as u64).map(|id| actors.iter().find(|a| u(a, "id") == id).map_or(0, |a| u(a, "kept"))).collect();
    assert_eq!(kept.iter().sum::<u64>(), budget);
    let mean = budget as f64 / transports.len() as f64;
    eprintln!("kept per actor ({transports:?}): {kept:?}");
    for (k, t) in kept.iter().zip(&transports) {
        assert!((*k as f64) >= mean / 2.0 && (*k as f64) <= 2.0 * mean, "a {t} actor stored {k} of {budget} (mean {mean}): {kept:?}");
    }
}

#[test]
fn in_process_pendulum_sac_grpc_and_shm() {
    let extra = ["algo=\"sac\""];
    run_actors(Mode::InProcess, "deploy/configs/pendulum.toml", 8, &extra, &["grpc", "shm"]);
}

#[test]
fn lockstep_actor_has_no_policy_lag() {
    let (status, _) = run_actors(Mode::Processes, "deploy/configs/pendulum.toml", 8, &["service.lockstep=true"], &["grpc"]);
    assert_eq!(u(&status, "max_lag"), 0, "{status}");
}

#[test]
fn killed_actor_rejoins_and_leaves_no_partial_data() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run_dir = dir.path().join("run");
    let budget = 16;
    // The killed actor cannot present its session key: its id is free once the session has
    // been silent for trust.session_timeout_s (the new one waits until then).
    let mut overrides = quick(budget);
    overrides.push("trust.session_timeout_s=2".into());
    let (l, url) = learner("deploy/configs/pendulum.toml", &run_dir, &refs(&overrides));
    let shm = actor(1, &url, "shm");
    let first = actor(0, &url, "grpc");
    first.wait_for_line("registered", Duration::from_secs(120));
    std::thread::sleep(Duration::from_secs(3));
    first.kill();
    std::thread::sleep(Duration::from_secs(1));
    let second = actor(0, &url, "grpc");
    let (ok, _) = l.finish(LIMIT);
    assert!(ok, "learner failed");
    let (ok, out) = second.finish(Duration::from_secs(30));
    assert!(ok);
    let restarted = summary(&out);
    let (ok, out) = shm.finish(Duration::from_secs(30));
    assert!(ok);
    let shm = summary(&out);
    // Actor 0's two lives together: what the killed one shipped was stored whole or not at all;
    // the status holds whole episodes only (D_A = kept × T, checked in check_run).
    let status = read_json(&run_dir.join("status.json"));
    let a0 = status["actors"].as_array().expect("actors").iter().find(|a| u(a, "id") == 0).cloned().expect("actor 0");
    assert!(u(&a0, "kept") + u(&a0, "late") >= u(&restarted, "kept"), "{a0} vs {restarted}");
    check_run(&run_dir, budget, &[shm]);
}

#[test]
fn actor_waits_for_a_learner_that_is_not_up_yet() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run_dir = dir.path().join("run");
    // A port chosen before the learner starts, since the actor must know it first.
    let port = awet_tests::procs::free_port();
    let url = format!("http://127.0.0.1:{port}");
    let early = actor(0, &url, "grpc");
    std::thread::sleep(Duration::from_secs(2));
    let mut o = quick(8);
    o.push(format!("service.listen=\"127.0.0.1:{port}\""));
    let root = awet_tests::repo_root();
    let mut cmd = std::process::Command::new(awet_tests::procs::bin("learner"));
    cmd.current_dir(&root).arg("--config").arg(root.join("deploy/configs/pendulum.toml")).arg("--run-dir").arg(&run_dir).args(["--set", "actors.local=0"]);
    for s in &o {
        cmd.arg("--set").arg(s);
    }
    let l = Proc::spawn("learner", cmd);
    let (ok, _) = l.finish(LIMIT);
    assert!(ok, "learner failed");
    let (ok, out) = early.finish(Duration::from_secs(30));
    assert!(ok, "the early actor failed");
    check_run(&run_dir, 8, &[summary(&out)]);
}

/// Bad rollouts get a clear gRPC status, are counted, and leave D_A untouched; a real actor
/// then finishes the run.
#[test]
fn bad_rollouts_are_rejected_and_the_run_goes_on() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run_dir = dir.path().join("run");
    let budget = 8;
    let (l, url) = learner("deploy/configs/pendulum.toml", &run_dir, &refs(&quick(budget)));
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    let (obs_dim, act_dim) = (3usize, 1usize);
    let good = |actor_id: u32, episode: u64| pb::Rollout {
        actor_id,
        episode,
        episode_seed: 1,
        policy_version: 0,
        kept: true,
        dtw: Some(1.0),
        episode_return: -0.1 * T as f64,
        observations: vec![0.1; T as usize * obs_dim],
        actions: vec![0.0; T as usize * act_dim],
        rewards: vec![-0.1; T as usize],
        next_observations: vec![0.1; T as usize * obs_dim],
        discarded_since_last: 0,
    };
    let mut bad: Vec<(&str, pb::Rollout, tonic::Code)> = Vec::new();
    let mut r = good(7, 0);
    r.observations.pop();
    bad.push(("wrong dimensions", r, tonic::Code::InvalidArgument));
    let mut r = good(7, 1);
    r.rewards[3] = f32::NAN;
    bad.push(("non-finite value", r, tonic::Code::InvalidArgument));
    let mut r = good(7, 2);
    r.rewards.truncate(10);
    r.observations.truncate(10 * obs_dim);
    r.next_observations.truncate(10 * obs_dim);
    r.actions.truncate(10 * act_dim);
    bad.push(("wrong length", r, tonic::Code::InvalidArgument));
    // Finite but far outside anything the task holds (D_E's range, widened by trust.obs_margin).
    let mut r = good(7, 0);
    r.observations[4] = 3.4e38;
    bad.push(("an observation of 3.4e38", r, tonic::Code::InvalidArgument));
    let mut r = good(7, 0);
    r.next_observations = vec![-1e30; T as usize * obs_dim];
    bad.push(("next observations of -1e30", r, tonic::Code::InvalidArgument));
    let mut r = good(7, 3);
    r.policy_version = 1_000_000;
    bad.push(("future policy version", r, tonic::Code::InvalidArgument));
    bad.push(("unknown actor", good(99, 0), tonic::Code::FailedPrecondition));
    let mut r = good(7, 4);
    r.observations = vec![0.0; 3_000_000];
    bad.push(("absurd size", r, tonic::Code::InvalidArgument));
    rt.block_on(async {
        let mut client = loop {
            if let Ok(c) = LearnerClient::connect(url.clone()).await {
                break c.max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20);
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        let session = loop {
            match client.register(pb::RegisterRequest { actor_id: 7, transport: "grpc".into(), previous_session: Vec::new() }).await {
                Ok(reply) => break reply.into_inner().session,
                Err(s) if s.code() == tonic::Code::Unavailable => tokio::time::sleep(Duration::from_millis(200)).await,
                Err(s) => panic!("register: {s}"),
            }
        };
        for (what, rollout, code) in bad {
            let msg = pb::ActorMessage { kind: Some(pb::actor_message::Kind::Rollout(rollout)), session: session.clone() };
            let result = client.submit_rollouts(tokio_stream::iter(vec![msg])).await;
            let status = match result {
                Ok(resp) => {
                    let mut acks = resp.into_inner();
                    match acks.message().await {
                        Err(s) => s,
                        Ok(a) => panic!("{what}: accepted ({a:?})"),
                    }
                }
                Err(s) => s,
            };
            assert!(
                status.code() == code || (what == "absurd size" && status.code() == tonic::Code::OutOfRange) || (what == "absurd size" && status.code() == tonic::Code::ResourceExhausted),
                "{what}: got {:?} {}",
                status.code(),
                status.message()
            );
            assert!(!status.message().is_empty(), "{what}: the status says why");
        }
        // A discard report resent after a broken connection (same episodes) counts once.
        for _ in 0..2 {
            let msg = pb::ActorMessage { kind: Some(pb::actor_message::Kind::Discarded(pb::Discarded { actor_id: 7, count: 3, last: false, through_episode: 5 })), session: session.clone() };
            let resp = client.submit_rollouts(tokio_stream::iter(vec![msg])).await.expect("discard report");
            let ack = resp.into_inner().message().await.expect("ack").expect("one ack");
            assert!(ack.accepted, "{ack:?}");
        }
        let s = client.status(pb::StatusRequest {}).await.expect("status").into_inner();
        assert_eq!(s.episodes_discarded, 3, "a resent discard report is not counted twice");
        assert_eq!(s.agent_buffer, 0, "D_A untouched");
        assert_eq!(s.episodes_kept, 0);
        assert!(s.rejected >= 5, "rejections counted: {}", s.rejected);
    });
    let a = actor(0, &url, "grpc");
    let (ok, _) = l.finish(LIMIT);
    assert!(ok, "learner failed after bad input");
    let (ok, out) = a.finish(Duration::from_secs(30));
    assert!(ok);
    let status = read_json(&run_dir.join("status.json"));
    assert_eq!(u(&status, "episodes_kept"), budget);
    assert_eq!(u(&status, "agent_buffer"), budget * T);
    let s = summary(&out);
    assert!(u(&s, "kept") >= budget);
}

/// Lines in the run's `metrics.jsonl` (one per kept episode).
fn metrics_lines(run_dir: &Path) -> usize {
    std::fs::read_to_string(run_dir.join("metrics.jsonl")).map_or(0, |t| t.lines().count())
}

/// The learner's kept-episode count, from a status query.
fn kept_now(url: &str) -> u64 {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    rt.block_on(async {
        let mut client = LearnerClient::connect(url.to_owned()).await.expect("connect");
        client.status(pb::StatusRequest {}).await.expect("status").into_inner().episodes_kept
    })
}

/// Polls (every 100 ms, for at most `timeout`) until the learner has kept `n` episodes.
fn wait_for_kept(url: &str, n: u64, timeout: Duration, learner: &Proc) {
    let start = std::time::Instant::now();
    while kept_now(url) < n {
        assert!(start.elapsed() < timeout, "{n} kept episodes not reached within {timeout:?}; learner:\n{}", learner.log());
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// SIGINT to one actor stops it cleanly while the run goes on: it says goodbye and exits 0.
/// SIGTERM to the learner then stops the learner and the other actor promptly (about 3 s on a
/// quiet machine; the bound here is 15 s, since a loaded CI machine ran 3× slower): both exit 0,
/// every shipped rollout is accounted for, both goodbyes are counted, the policy is written and
/// no final evaluation is made (so no `report.json`).
#[test]
fn sigint_and_sigterm_stop_actors_and_the_learner_cleanly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run_dir = dir.path().join("run");
    // A budget the run never reaches.
    let (l, url) = learner("deploy/configs/pendulum.toml", &run_dir, &refs(&quick(100_000)));
    let grpc = actor(0, &url, "grpc");
    let shm = actor(1, &url, "shm");
    wait_for_kept(&url, 4, LIMIT, &l);
    grpc.signal("INT");
    let (ok, out) = grpc.finish(Duration::from_secs(30));
    assert!(ok, "the actor stopped by SIGINT exited with an error");
    let first = summary(&out);
    assert!(first["stopped"].as_bool().unwrap_or(false), "{first}");
    // The run goes on with the other actor.
    let n = kept_now(&url);
    wait_for_kept(&url, n + 2, LIMIT, &l);
    let t0 = std::time::Instant::now();
    l.signal("TERM");
    let (ok, _) = l.finish(Duration::from_secs(15));
    assert!(ok, "the learner stopped by SIGTERM exited with an error");
    let (ok, out) = shm.finish(Duration::from_secs(15));
    assert!(ok, "the other actor exited with an error");
    assert!(t0.elapsed() < Duration::from_secs(15), "stopping took {:?}", t0.elapsed());
    let second = summary(&out);
    assert!(second["finished"].as_bool().unwrap_or(false), "the learner's end reached the actor: {second}");

    let status = read_json(&run_dir.join("status.json"));
    assert_eq!(status["phase"], "stopped", "{status}");
    let actors = status["actors"].as_array().expect("actors");
    for s in [&first, &second] {
        let id = u(s, "id");
        let a = actors.iter().find(|a| u(a, "id") == id).unwrap_or_else(|| panic!("actor {id} not in {status}"));
        assert_eq!(a["stopped"], true, "actor {id}'s goodbye was not counted: {a}");
        assert_eq!(u(s, "kept"), u(a, "kept") + u(a, "late"), "actor {id}: {s} vs {a}");
        assert_eq!(u(s, "discarded"), u(a, "discarded"), "actor {id}: {s} vs {a}");
    }
    let kept = u(&status, "episodes_kept");
    assert_eq!(metrics_lines(&run_dir) as u64, kept, "one metrics line per kept episode: {status}");
    assert_eq!(u(&status, "agent_buffer"), kept * T, "{status}");
    assert!(run_dir.join("policy.npz").exists(), "the policy was not written");
    // No final evaluation: the report says the run was interrupted, and a checkpoint is there
    // to resume it from.
    assert_eq!(read_json(&run_dir.join("report.json"))["status"], "interrupted");
    assert!(awet_learner::checkpoint::list(&awet_learner::checkpoint::folder(&run_dir)).last().is_some(), "no checkpoint after the stop");
}

/// `--log-format json`: every line the learner writes to stderr is one JSON object with a level,
/// a message and the open spans (the run's task and seed, the phase).
#[test]
fn json_logs_are_one_object_per_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let root = awet_tests::repo_root();
    let mut cmd = std::process::Command::new(awet_tests::procs::bin("learner"));
    cmd.current_dir(&root).arg("--config").arg(root.join("deploy/configs/pendulum.toml")).arg("--run-dir").arg(dir.path().join("run")).args(["--log-format", "json"]);
    for s in ["online.episodes=1", "offline.critic_steps=10", "offline.actor_steps=10", "eval.episodes=2"] {
        cmd.arg("--set").arg(s);
    }
    cmd.arg("--set").arg(format!("demos.path=\"{}\"", dir.path().join("demos.npz").display()));
    let l = Proc::spawn("learner", cmd);
    let stderr = l.stderr.clone();
    let (ok, _) = l.finish(LIMIT);
    assert!(ok, "the learner failed");
    let lines: Vec<String> = stderr.lock().expect("lines").clone();
    assert!(lines.len() >= 3, "{lines:?}");
    let mut phases = std::collections::BTreeSet::new();
    for line in &lines {
        let v: Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("not JSON ({e}): {line}"));
        assert!(v["level"].is_string() && v["fields"]["message"].is_string(), "{v}");
        assert_eq!(v["spans"][0]["name"], "run", "{v}");
        assert_eq!(v["spans"][0]["task"], "pendulum", "{v}");
        if let Some(p) = v["spans"][1]["name"].as_str() {
            phases.insert(p.to_owned());
        }
    }
    assert_eq!(phases.into_iter().collect::<Vec<_>>(), ["offline", "online"]);
}

/// A learner whose actors are all gone says so: after `service.idle_warn_s` without a message it
/// logs a warning once, and status shows the silence; an actor that comes then ends the run.
#[test]
fn a_learner_without_actors_says_so() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run_dir = dir.path().join("run");
    let mut overrides = quick(4);
    overrides.push("service.idle_warn_s=1".into());
    let (l, url) = learner("deploy/configs/pendulum.toml", &run_dir, &refs(&overrides));
    let line = l.wait_for_line("no actor has sent anything", LIMIT);
    assert!(line.contains("WARN") && line.contains("0 of 4 episodes kept"), "{line}");
    let status = std::process::Command::new(awet_tests::procs::bin("awet")).args(["status", "--json", "--learner", &url]).output().expect("awet status");
    let s: Value = serde_json::from_slice(&status.stdout).expect("status JSON");
    assert!(s["idle_seconds"].as_f64().is_some_and(|x| x >= 1.0), "{s}");
    let a = actor(0, &url, "grpc");
    let (ok, _) = l.finish(LIMIT);
    assert!(ok, "the learner failed");
    assert!(a.finish(Duration::from_secs(30)).0, "the actor failed");
    assert_eq!(u(&read_json(&run_dir.join("status.json")), "episodes_kept"), 4);
}

/// `VmRSS` (kB) and `Threads` of a process, from `/proc`.
fn rss_and_threads(pid: u32) -> (u64, u64) {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |name: &str| text.lines().find_map(|l| l.strip_prefix(name)).and_then(|v| v.split_whitespace().next()?.parse().ok()).unwrap_or(0);
    (field("VmRSS:"), field("Threads:"))
}

/// A live learner process fuzzed over gRPC: 10 000 messages, each on its own rollout stream,
/// from a registered actor's session: its valid rollouts and discard reports with bytes
/// overwritten, cut short or inserted, and random bytes. Every message is answered, with an ack
/// or a status that says why (never an end of stream without an answer, never `INTERNAL`,
/// `UNKNOWN` or `UNAVAILABLE`); the process stays up, its memory and threads bounded; the
/// policy it publishes is finite; and it stops cleanly on SIGINT.
#[test]
fn a_live_learner_answers_every_fuzzed_grpc_message() {
    use rand::{Rng, SeedableRng};

    const MESSAGES: usize = 10_000;
    let dir = tempfile::tempdir().expect("tempdir");
    let run_dir = dir.path().join("run");
    // A budget no fuzzed run can fill, and few updates per stored step (the fuzz is about the
    // edge, not training).
    let mut overrides = quick(1000);
    overrides.push("online.updates_per_step=0.02".into());
    let (l, url) = learner("deploy/configs/pendulum.toml", &run_dir, &refs(&overrides));
    let pid = l.child.id();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    let (codes, before, after) = rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(url.clone()).expect("url").connect().await.expect("connect");
        let mut client = LearnerClient::new(channel.clone());
        let session = loop {
            match client.register(pb::RegisterRequest { actor_id: 7, transport: "grpc".into(), previous_session: Vec::new() }).await {
                Ok(reply) => break reply.into_inner().session,
                Err(s) if s.code() == tonic::Code::Unavailable => tokio::time::sleep(Duration::from_millis(200)).await,
                Err(s) => panic!("register: {s}"),
            }
        };
        let rollout = |episode: u64| pb::Rollout {
            actor_id: 7,
            episode,
            episode_seed: episode,
            policy_version: 0,
            kept: true,
            dtw: Some(1.0),
            episode_return: -0.1 * T as f64,
            observations: vec![0.1; T as usize * 3],
            actions: vec![0.0; T as usize],
            rewards: vec![-0.1; T as usize],
            next_observations: vec![0.1; T as usize * 3],
            discarded_since_last: 0,
        };
        let seal = |kind| prost::Message::encode_to_vec(&pb::ActorMessage { kind: Some(kind), session: session.clone() });
        let valid = [
            seal(pb::actor_message::Kind::Rollout(rollout(0))),
            seal(pb::actor_message::Kind::Rollout(rollout(1))),
            seal(pb::actor_message::Kind::Discarded(pb::Discarded { actor_id: 7, count: 2, last: false, through_episode: 3 })),
        ];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(25);
        let before = rss_and_threads(pid);
        let mut codes = std::collections::BTreeMap::<String, u64>::new();
        for i in 0..MESSAGES {
            let bytes = if i % 5 == 0 {
                (0..rng.random_range(0..256)).map(|_| rng.random::<u8>()).collect()
            } else {
                let mut b = valid[i % valid.len()].clone();
                for _ in 0..rng.random_range(1..=8) {
                    let at = rng.random_range(0..b.len());
                    b[at] = rng.random();
                }
                match rng.random_range(0..4) {
                    0 => b.truncate(rng.random_range(0..b.len())),
                    1 => {
                        let at = rng.random_range(0..=b.len());
                        b.splice(at..at, (0..rng.random_range(1..8)).map(|_| rng.random::<u8>()));
                    }
                    _ => {}
                }
                b
            };
            let answer = awet_tests::raw::submit_raw(channel.clone(), bytes).await;
            let code = match answer {
                Ok(Some(_)) => "ack".to_owned(),
                Ok(None) => panic!("message {i}: the stream ended without an answer"),
                Err(s) => {
                    assert!(!matches!(s.code(), tonic::Code::Internal | tonic::Code::Unknown | tonic::Code::Unavailable | tonic::Code::Ok), "message {i}: {:?} {}", s.code(), s.message());
                    assert!(!s.message().is_empty(), "message {i}: {:?} without a reason", s.code());
                    format!("{:?}", s.code())
                }
            };
            *codes.entry(code).or_default() += 1;
        }
        let after = rss_and_threads(pid);
        // The policy it publishes is finite.
        let mut weights = client.subscribe_weights(pb::WeightsRequest { actor_id: 7 }).await.expect("weights").into_inner();
        let w = weights.message().await.expect("weights message").expect("one");
        assert!(w.layers.iter().all(|l| l.weight.iter().chain(&l.bias).all(|v| v.is_finite())), "a non-finite weight");
        (codes, before, after)
    });
    eprintln!("answers to {MESSAGES} fuzzed messages: {codes:?}; RSS {} → {} kB, threads {} → {}", before.0, after.0, before.1, after.1);
    assert_eq!(codes.values().sum::<u64>(), MESSAGES as u64);
    assert!(codes.get("InvalidArgument").copied().unwrap_or(0) > 0, "no message was refused: {codes:?}");
    assert!(after.0 < before.0 + 100 * 1024, "RSS grew from {} to {} kB", before.0, after.0);
    assert!(after.1 <= before.1 + 8, "threads grew from {} to {}", before.1, after.1);
    l.signal("INT");
    let (ok, _) = l.finish(LIMIT);
    assert!(ok, "the learner did not stop cleanly after the fuzz");
    assert_eq!(read_json(&run_dir.join("report.json"))["status"], "interrupted");
}
