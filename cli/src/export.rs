//! `awet export` and `awet act`.

use std::path::Path;

use anyhow::{anyhow, Context};
use awet_common::export;
use awet_common::mlp::MlpPolicy;
use awet_common::npy::{Array, Data};
use awet_common::tasks::{AnyEnv, Env, TaskName};

use crate::args::{ActArgs, ExportArgs, ExportFormat};
use crate::{usage, Failure};

/// `--task`, or the `task` of the `config.toml` in the policy file's directory.
fn task_of(policy: &Path, task: Option<TaskName>) -> Result<TaskName, Failure> {
    if let Some(t) = task {
        return Ok(t);
    }
    let config = policy.parent().unwrap_or(Path::new(".")).join("config.toml");
    let text = std::fs::read_to_string(&config)
        .map_err(|e| usage(anyhow!("no --task given and no run config beside the policy ({}: {e})", config.display())))?;
    #[derive(serde::Deserialize)]
    struct Run {
        task: String,
    }
    let run: Run = toml::from_str(&text).map_err(|e| usage(anyhow!("the run config {} has no readable `task`: {e}", config.display())))?;
    run.task.parse().map_err(|e| usage(anyhow!("the run config {}: {e}", config.display())))
}

fn load(path: &Path) -> Result<MlpPolicy, Failure> {
    MlpPolicy::load(path).map_err(|e| usage(anyhow!(e)))
}

pub fn export(a: ExportArgs) -> Result<(), Failure> {
    let task = task_of(&a.policy, a.task)?;
    let policy = load(&a.policy)?;
    let env = AnyEnv::new(task)?;
    let bytes = match a.format {
        ExportFormat::Onnx => export::onnx(&policy, env.spec()),
        ExportFormat::Safetensors => export::safetensors(&policy, env.spec()),
    }
    .map_err(|e| usage(anyhow!("policy file {}: {e}", a.policy.display())))?;
    std::fs::write(&a.out, bytes).with_context(|| format!("cannot write {}", a.out.display()))?;
    eprintln!("wrote the {task} policy {} as {:?} to {}", a.policy.display(), a.format, a.out.display());
    Ok(())
}

pub fn act(a: ActArgs) -> Result<(), Failure> {
    let task = task_of(&a.policy, a.task)?;
    let mut policy = load(&a.policy)?;
    let env = AnyEnv::new(task)?;
    let spec = env.spec();
    crate::commands::check_dims(&policy, &a.policy.display().to_string(), task)?;
    let bytes = std::fs::read(&a.obs).with_context(|| format!("cannot read {}", a.obs.display())).map_err(usage)?;
    let obs = Array::from_npy(&bytes).map_err(|e| usage(anyhow!("observations {}: {e}", a.obs.display())))?;
    let (Data::F64(values), &[n, d]) = (&obs.data, &obs.shape[..]) else {
        return Err(usage(anyhow!("observations {}: expected a float64 array [n, {}], got shape {:?}", a.obs.display(), spec.obs_dim, obs.shape)));
    };
    if d != spec.obs_dim || values.iter().any(|v| !v.is_finite()) {
        return Err(usage(anyhow!(
            "observations {}: expected finite values of shape [n, {}], got {:?}",
            a.obs.display(),
            spec.obs_dim,
            obs.shape
        )));
    }
    let act = spec.act_dim();
    let (mut normalized, mut actions) = (vec![0.0; act], vec![0.0; n * act]);
    for (row, out) in values.chunks(d.max(1)).zip(actions.chunks_mut(act)) {
        policy.forward(row, &mut normalized);
        spec.scale_action(&normalized, out);
    }
    std::fs::write(&a.out, Array::f64(vec![n, act], actions).to_npy()).with_context(|| format!("cannot write {}", a.out.display()))?;
    Ok(())
}
