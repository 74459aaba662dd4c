//! `awet bench env`: environment steps per second per task under random actions, beside the
//! raw `mj_step` rate of the same model measured in the same run.

use std::time::Instant;

use anyhow::Context;
use awet_common::policy::{Policy, RandomPolicy};
use awet_common::tasks::{raw_mj_step_rate, AnyEnv, Env, TaskName, TRAIN_EPISODE_STEPS};
use serde::Serialize;

use crate::args::{BenchDtwArgs, BenchEnvArgs};
use crate::Failure;

#[derive(Debug, Serialize)]
struct Row {
    task: TaskName,
    env_steps_per_s: f64,
    /// Raw `mj_step` calls per second on the same model (none for Pendulum).
    mj_steps_per_s: Option<f64>,
    /// MuJoCo steps per env step.
    frame_skip: Option<usize>,
    /// Env step time over `frame_skip` raw `mj_step` times: the wrapper's overhead (1.0 = none).
    overhead: Option<f64>,
}

pub fn env(a: BenchEnvArgs) -> Result<(), Failure> {
    if !a.json {
        println!("{:<12} {:>14} {:>14} {:>6} {:>9}", "task", "env steps/s", "mj_step/s", "skip", "ratio");
    }
    for task in TaskName::ALL {
        let mut env = AnyEnv::new(task)?;
        let spec = env.spec().clone();
        let mut policy = RandomPolicy::default();
        let (mut normalized, mut action) = (vec![0.0; spec.act_dim()], vec![0.0; spec.act_dim()]);
        let start = Instant::now();
        for i in 0..a.steps {
            if i % TRAIN_EPISODE_STEPS == 0 {
                env.reset(i as u64).context("reset")?;
                policy.reset(i as u64);
            }
            policy.act(&env, &mut normalized);
            spec.scale_action(&normalized, &mut action);
            env.step(&action).with_context(|| format!("{task} became unstable under random actions"))?;
        }
        let env_rate = a.steps as f64 / start.elapsed().as_secs_f64();
        let raw = raw_mj_step_rate(task, a.steps * 5, 0)?;
        let row = Row {
            task,
            env_steps_per_s: env_rate,
            mj_steps_per_s: raw.map(|r| r.0),
            frame_skip: raw.map(|r| r.1),
            overhead: raw.map(|(rate, skip)| rate / (skip as f64 * env_rate)),
        };
        if a.json {
            println!("{}", serde_json::to_string(&row).context("encoding")?);
        } else {
            let opt = |v: Option<f64>, p: usize| v.map_or("-".into(), |v| format!("{v:.p$}"));
            println!(
                "{:<12} {:>14.0} {:>14} {:>6} {:>9}",
                task.as_str(),
                row.env_steps_per_s,
                opt(row.mj_steps_per_s, 0),
                row.frame_skip.map_or("-".into(), |s| s.to_string()),
                opt(row.overhead, 2)
            );
        }
    }
    Ok(())
}

/// `awet bench dtw`: the ET check's cost on real demonstrations. Each check compares the first
/// 26 observations of a demonstration (as a rollout) against the first 25 of the 100
/// demonstrations: exhaustively, and with early abandoning against S_th (eq. 6).
pub fn dtw(a: BenchDtwArgs) -> Result<(), Failure> {
    use awet_common::demos::DemoSet;
    use awet_common::dtw::{min_dtw, s_th, DtwScratch, Seq, ThresholdVariant};
    println!("{:<12} {:>5} {:>8} {:>16} {:>22}", "task", "dim", "S_th", "exhaustive (ms)", "early abandoning (ms)");
    for task in TaskName::ALL {
        let path = std::path::PathBuf::from(format!("demos/{task}.npz"));
        if !path.exists() {
            println!("{:<12} (no {}; record it with `awet demos record`)", task.as_str(), path.display());
            continue;
        }
        let set = DemoSet::load(&path, Some(task)).map_err(crate::usage)?;
        let d = set.obs_dim;
        let eps: Vec<&[f64]> = (0..set.episodes()).map(|e| &set.observations[e * 50 * d..(e * 50 + 26) * d]).collect();
        let prefixes: Vec<Seq<'_>> = eps.iter().map(|e| Seq::new(&e[..25 * d], d)).collect();
        let threshold = s_th(&prefixes, ThresholdVariant::Paper, None);
        let mut scratch = DtwScratch::default();
        let mut time = |stop: Option<f64>| {
            let start = Instant::now();
            for k in 0..a.checks {
                let rollout = Seq::new(eps[k % eps.len()], d);
                std::hint::black_box(min_dtw(rollout, &prefixes, None, stop, &mut scratch));
            }
            start.elapsed().as_secs_f64() * 1e3 / a.checks as f64
        };
        let (full, early) = (time(None), time(Some(threshold)));
        println!("{:<12} {:>5} {:>8.3} {:>16.3} {:>22.3}", task.as_str(), d, threshold, full, early);
    }
    Ok(())
}

/// Gymnasium's id of a task, for Stable-Baselines3's side of `awet bench train` (FetchReach's
/// Gymnasium-Robotics environment does not run on MuJoCo 3.17 in Python).
fn gym_id(task: TaskName) -> Option<&'static str> {
    match task {
        TaskName::Pendulum => Some("Pendulum-v1"),
        TaskName::Reacher => Some("Reacher-v5"),
        TaskName::Pusher => Some("Pusher-v5"),
        TaskName::FetchReach => None,
    }
}

/// `awet bench train`: one real run of the single-process trainer and where its time went
/// (`report.json`'s `timing`), beside Stable-Baselines3's TD3 `learn()` with our run's
/// hyper-parameters, in the same process tree one after the other, at the same thread count.
pub fn train(a: crate::args::BenchTrainArgs) -> Result<(), Failure> {
    use anyhow::anyhow;
    if !(1..=2).contains(&a.threads) {
        return Err(crate::usage(anyhow!("--threads {}: our update uses 1 or 2 threads", a.threads)));
    }
    if a.episodes == 0 {
        return Err(crate::usage(anyhow!("--episodes must be at least 1")));
    }
    let config = a.config.clone().unwrap_or_else(|| format!("deploy/configs/{}.toml", a.task).into());
    if !config.is_file() {
        return Err(crate::usage(anyhow!("{}: no such config (run from the repository root, or give --config)", config.display())));
    }
    // SB3's side is checked before our run, not after it.
    let sb3_python = a.sb3_python.clone().unwrap_or_else(|| ".venv-bench/bin/python".into());
    if !a.no_sb3 {
        if gym_id(a.task).is_none() {
            return Err(crate::usage(anyhow!("{}: no Gymnasium environment for Stable-Baselines3 to run here; use --no-sb3", a.task)));
        }
        if !sb3_python.exists() {
            return Err(crate::usage(anyhow!("{}: no such Python; make the venv with `bash deploy/bench-venv.sh` (or give --sb3-python, or --no-sb3)", sb3_python.display())));
        }
    }
    let dir = std::env::temp_dir().join(format!("awet-bench-train-{}", std::process::id()));
    let learner = std::env::current_exe().context("this binary's path")?.with_file_name("learner");
    let status = std::process::Command::new(&learner)
        .arg("--config")
        .arg(&config)
        .args(["--set", &format!("online.episodes={}", a.episodes), "--set", &format!("seed={}", a.seed)])
        .args(a.overrides.iter().flat_map(|o| ["--set", o.as_str()]))
        .args(["--update-threads", &a.threads.to_string()])
        .arg("--run-dir")
        .arg(&dir)
        .stdout(std::process::Stdio::null())
        .status()
        .with_context(|| format!("starting {}", learner.display()))?;
    if !status.success() {
        return Err(anyhow!("the learner failed ({status}); its run directory is {}", dir.display()).into());
    }
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).with_context(|| format!("{}/{name}", dir.display()));
    let report: serde_json::Value = serde_json::from_str(&read("report.json")?).context("report.json")?;
    let resolved: toml::Table = read("config.toml")?.parse().context("config.toml")?;
    let t = report.get("timing").cloned().ok_or_else(|| anyhow!("report.json has no timing (a learner older than this tool?)"))?;
    let f = |v: &serde_json::Value, k: &str| v.get(k).and_then(serde_json::Value::as_f64).unwrap_or(f64::NAN);
    let (env_steps, updates) = (f(&t, "env_steps"), f(&t, "updates"));
    let online_s = f(&t, "rollout_s") + f(&t, "dtw_s") + f(&t, "update_s") + f(&t, "checkpoint_s");
    let ours = serde_json::json!({
        "wall_s": f(&report, "wall_seconds"),
        "success_rate": f(&report, "success_rate"),
        "env_steps": env_steps,
        "updates": updates,
        "online_s": online_s,
        "env_steps_per_s": env_steps / online_s,
        "updates_per_s": updates / f(&t, "update_s"),
        "phases_s": t,
        "commit": report.get("commit"),
    });
    let sb3 = if a.no_sb3 {
        None
    } else {
        Some(sb3_learn(&a, &sb3_python, &resolved, env_steps as usize)?)
    };
    let out = serde_json::json!({ "task": a.task, "episodes": a.episodes, "seed": a.seed, "threads": a.threads, "overrides": a.overrides, "ours": ours, "sb3": sb3 });
    let _ = std::fs::remove_dir_all(&dir);
    if a.json {
        println!("{}", serde_json::to_string(&out).context("encoding")?);
        return Ok(());
    }
    println!("awet bench train: {}, {} kept episodes, seed {}, {} thread(s) {:?}", a.task, a.episodes, a.seed, a.threads, a.overrides);
    println!("{:<22} {:>9} {:>11} {:>14} {:>11}", "", "seconds", "env steps", "env steps/s", "updates/s");
    println!("{:<22} {:>9.1} {:>11.0} {:>14.0} {:>11.0}", "ours (online stage)", online_s, env_steps, f(&ours, "env_steps_per_s"), f(&ours, "updates_per_s"));
    if let Some(s) = &out["sb3"].as_object() {
        let s = serde_json::Value::Object((*s).clone());
        println!("{:<22} {:>9.1} {:>11.0} {:>14.0} {:>11.0}", "SB3 TD3 learn()", f(&s, "seconds"), f(&s, "steps"), f(&s, "steps") / f(&s, "seconds"), f(&s, "updates") / f(&s, "seconds"));
        println!("ratio (ours / SB3, env steps/s): {:.2}", f(&ours, "env_steps_per_s") / (f(&s, "steps") / f(&s, "seconds")));
    }
    let wall = f(&report, "wall_seconds");
    println!("\nour run: {wall:.1} s wall, final success {:.0}%", 100.0 * f(&report, "success_rate"));
    let phases = [("offline", "offline_s"), ("rollouts", "rollout_s"), ("DTW checks", "dtw_s"), ("updates", "update_s"), ("evaluation", "eval_s"), ("checkpoints", "checkpoint_s")];
    let mut counted = 0.0;
    for (name, key) in phases {
        let s = f(&t, key);
        counted += s;
        println!("  {name:<12} {s:>8.2} s  {:>5.1}%", 100.0 * s / wall);
    }
    println!("  {:<12} {:>8.2} s  {:>5.1}%", "the rest", wall - counted, 100.0 * (wall - counted) / wall);
    Ok(())
}

/// Stable-Baselines3's TD3 `learn()` for `steps` environment steps (or `--sb3-steps`) with the
/// resolved config's networks and hyper-parameters (learner/benches/sb3_td3_learn.py).
fn sb3_learn(a: &crate::args::BenchTrainArgs, python: &std::path::Path, cfg: &toml::Table, steps: usize) -> Result<serde_json::Value, Failure> {
    use anyhow::anyhow;
    let env = gym_id(a.task).ok_or_else(|| anyhow!("{}: no Gymnasium environment", a.task))?;
    let get = |table: &str, key: &str| cfg.get(table).and_then(|t| t.get(key)).cloned().ok_or_else(|| anyhow!("the run's config.toml has no {table}.{key}"));
    let num = |table: &str, key: &str| -> anyhow::Result<f64> {
        let v = get(table, key)?;
        v.as_float().or_else(|| v.as_integer().map(|i| i as f64)).ok_or_else(|| anyhow!("{table}.{key} is not a number"))
    };
    let hidden: Vec<i64> = get("network", "hidden")?.as_array().map(|v| v.iter().filter_map(toml::Value::as_integer).collect()).unwrap_or_default();
    let spec = serde_json::json!({
        "env": env,
        "steps": a.sb3_steps.unwrap_or(steps),
        "threads": a.threads,
        "seed": a.seed,
        "hidden": hidden,
        "lr": num("network", "lr")?,
        "batch_size": num("online", "batch_size")? as u64,
        "buffer_size": num("online", "buffer_size")? as u64,
        "episode_steps": num("online", "episode_steps")? as u64,
        "gamma": num("online", "gamma")?,
        "tau": num("online", "tau")?,
        "policy_delay": num("online", "policy_delay")? as u64,
        "target_noise": num("online", "target_noise")?,
        "target_noise_clip": num("online", "target_noise_clip")?,
        "exploration_sigma": num("online", "exploration_sigma")?,
    });
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../learner/benches/sb3_td3_learn.py");
    let out = std::process::Command::new(python).arg(&script).arg(spec.to_string()).output().with_context(|| format!("starting {}", python.display()))?;
    if !out.status.success() {
        return Err(anyhow!("Stable-Baselines3's run failed ({}): {}", out.status, String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("")).into());
    }
    let line = String::from_utf8_lossy(&out.stdout);
    Ok(serde_json::from_str(line.trim()).with_context(|| format!("Stable-Baselines3's output: {line}"))?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::args::BenchTrainArgs;

    fn args() -> BenchTrainArgs {
        BenchTrainArgs {
            task: TaskName::Reacher,
            episodes: 5,
            seed: 0,
            threads: 2,
            config: Some(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/reacher.toml")),
            overrides: Vec::new(),
            sb3_steps: None,
            sb3_python: None,
            no_sb3: true,
            json: true,
        }
    }

    fn usage_error(a: BenchTrainArgs) -> String {
        match train(a) {
            Err(Failure::Usage(e)) => format!("{e:#}"),
            Err(Failure::Other(e)) => panic!("not a usage error: {e:#}"),
            Ok(()) => panic!("accepted"),
        }
    }

    /// Bad arguments are refused before anything runs, naming what is wrong.
    #[test]
    fn bench_train_refuses_bad_arguments() {
        assert!(usage_error(BenchTrainArgs { threads: 3, ..args() }).contains("--threads 3"));
        assert!(usage_error(BenchTrainArgs { episodes: 0, ..args() }).contains("--episodes"));
        let missing = usage_error(BenchTrainArgs { config: Some("no/such/config.toml".into()), ..args() });
        assert!(missing.contains("no/such/config.toml"), "{missing}");
        // SB3's side, before our run: FetchReach has no Gymnasium environment here, and the
        // Python must exist.
        let fetch = usage_error(BenchTrainArgs { task: TaskName::FetchReach, no_sb3: false, ..args() });
        assert!(fetch.contains("--no-sb3"), "{fetch}");
        let python = usage_error(BenchTrainArgs { no_sb3: false, sb3_python: Some("no/such/python".into()), ..args() });
        assert!(python.contains("no/such/python"), "{python}");
    }
}
