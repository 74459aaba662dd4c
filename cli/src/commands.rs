//! `awet env replay`, `awet eval`, `awet demos record | check`.

use std::io::Write;

use anyhow::Context;
use awet_common::demos::{self, DemoSet};
use awet_common::eval::evaluate;
use awet_common::experts::expert_for;
use awet_common::mlp::MlpPolicy;
use awet_common::policy::{Policy, RandomPolicy};
use awet_common::replay::replay as replay_steps;
use awet_common::tasks::{AnyEnv, PhysState};
use indicatif::{ProgressBar, ProgressStyle};

use crate::args::{CheckArgs, EvalArgs, RecordArgs, ReplayArgs};
use crate::{usage, Failure};

fn read_json<T: serde::de::DeserializeOwned>(path: &std::path::Path, what: &str) -> Result<T, Failure> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the {what} file {}", path.display()))
        .map_err(usage)?;
    serde_json::from_str(&text)
        .with_context(|| format!("the {what} file {} is not valid", path.display()))
        .map_err(usage)
}

pub fn replay(a: ReplayArgs) -> Result<(), Failure> {
    let state: PhysState = read_json(&a.state, "state")?;
    let actions: Vec<Vec<f64>> = read_json(&a.actions, "actions")?;
    let mut env = AnyEnv::new(a.task)?;
    let (_, steps) = replay_steps(&mut env, &state, &actions)
        .with_context(|| format!("replay of {} on {}", a.actions.display(), a.task))
        .map_err(usage)?;
    let mut out = std::io::stdout().lock();
    for s in steps {
        let line = serde_json::to_string(&s).context("encoding a step")?;
        writeln!(out, "{line}").context("writing to stdout")?;
    }
    Ok(())
}

fn policy_named(name: &str, a: &EvalArgs) -> Result<Box<dyn Policy + Send>, Failure> {
    match name {
        "expert" => Ok(expert_for(a.task)),
        "random" => Ok(Box::new(RandomPolicy::default())),
        path if path.ends_with(".npz") => {
            let p = MlpPolicy::load(std::path::Path::new(path)).map_err(|e| usage(anyhow::anyhow!(e)))?;
            check_dims(&p, path, a.task)?;
            Ok(Box::new(p))
        }
        other => Err(usage(anyhow::anyhow!(
            "unknown --policy '{other}': expected 'expert', 'random' or a policy file (.npz, as the learner writes)"
        ))),
    }
}

/// The policy read from `path` maps the task's observations to its actions.
pub fn check_dims(p: &MlpPolicy, path: &str, task: awet_common::tasks::TaskName) -> Result<(), Failure> {
    let (obs, act) = awet_common::tasks::dims(task);
    if (p.obs_dim(), p.act_dim()) != (obs, act) {
        return Err(usage(anyhow::anyhow!("policy file {path} maps {} observations to {} actions; {task} has {obs} and {act}", p.obs_dim(), p.act_dim())));
    }
    Ok(())
}

pub fn eval(a: EvalArgs) -> Result<(), Failure> {
    let mut policy = policy_named(&a.policy, &a)?;
    let mut env = AnyEnv::new(a.task)?;
    let report = evaluate(&mut env, policy.as_mut(), a.episodes as usize, a.seed);
    if a.json {
        println!("{}", serde_json::to_string(&report).context("encoding the report")?);
    } else {
        println!("task                 {}", a.task);
        println!("policy               {}", a.policy);
        println!("episodes             {} (seed {}, 100 steps each)", report.episodes, a.seed);
        println!("success rate         {:.1}%", 100.0 * report.success_rate);
        println!("mean return          {:.3}", report.mean_return);
        println!("mean final distance  {:.4}", report.mean_final_distance);
        if report.failed_episodes > 0 {
            println!("simulator failures   {}", report.failed_episodes);
        }
    }
    Ok(())
}

pub fn record(a: RecordArgs) -> Result<(), Failure> {
    let mut env = AnyEnv::new(a.task)?;
    let mut expert = expert_for(a.task);
    let bar = ProgressBar::new(a.episodes);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} kept ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message(format!("recording {} demos", a.task));
    let mut tried = 0;
    let set = demos::record(&mut env, expert.as_mut(), a.episodes as usize, a.seed, a.noise, a.labels, |kept, attempts| {
        bar.set_position(kept as u64);
        tried = attempts;
    })
    .with_context(|| format!("recording {} demos for {}", a.episodes, a.task))?;
    bar.finish_and_clear();
    set.save(&a.out)?;
    let mean_return = set.rewards.iter().sum::<f64>() / set.episodes() as f64;
    eprintln!(
        "wrote {} demos ({} steps, mean return {mean_return:.3}) of {} to {}; {} of {tried} attempts succeeded",
        set.episodes(),
        set.steps(),
        a.task,
        a.out.display(),
        set.episodes()
    );
    Ok(())
}

pub fn check(a: CheckArgs) -> Result<(), Failure> {
    let set = DemoSet::load(&a.file, a.task).map_err(usage)?;
    let mean_return = set.rewards.iter().sum::<f64>() / set.episodes() as f64;
    println!(
        "{}: {} demos of {}, {} steps, obs_dim {}, act_dim {}, mean return {mean_return:.3}",
        a.file.display(),
        set.episodes(),
        set.task,
        set.steps(),
        set.obs_dim,
        set.act_dim
    );
    Ok(())
}
