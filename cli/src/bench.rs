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
