//! Minari datasets, written and read in Rust: `awet demos export --format minari` and `awet
//! demos import --minari`.
//!
//! The layout is Minari 0.5's `arrow` storage, as its `DataCollector` writes it: under the
//! datasets root (`MINARI_DATASETS_PATH`), `NAMESPACE/…/NAME-vN/data/` holds `metadata.json`
//! (spaces, env spec, counts) and one folder per episode, `data/<id>/`, with `metadata.json`
//! (`id`, `total_steps`, `seed`) and `part-0.arrow`, an Arrow IPC file of one record batch of
//! `steps + 1` rows: `observations` (fixed-size lists, the episode's `steps + 1` observations),
//! `actions` (in the environment's units; the last row is padding), `rewards`, `terminations`,
//! `truncations` (the last row padding). Each namespace folder holds `namespace_metadata.json`.
//!
//! Our demonstrations store normalized actions; the dataset holds them in the task's units (as
//! the Gymnasium environment takes them). FetchReach's observation is Gymnasium's Dict
//! (`observation`, `achieved_goal`, `desired_goal`), stored as a struct of fixed-size lists as
//! Minari does; ours is `observation` then `desired_goal`.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, bail, Context};
use arrow_array::{Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use awet_common::demos::DemoSet;
use awet_common::tasks::{EnvSpec, TaskName};

/// The Minari version whose layout this writes (and whose datasets it reads).
pub const MINARI_VERSION: &str = "0.5.4";

/// A Gymnasium Box space as Minari serializes it.
#[derive(Debug, Clone, PartialEq)]
struct BoxSpace {
    dtype: &'static str,
    low: Vec<f64>,
    high: Vec<f64>,
}

impl BoxSpace {
    /// `json.dumps` of Minari's `serialize_space` (Python writes ±inf as `Infinity`).
    fn json(&self) -> String {
        let num = |v: f64| if v == f64::INFINITY { "Infinity".to_owned() } else if v == f64::NEG_INFINITY { "-Infinity".to_owned() } else { format!("{v:?}") };
        let list = |v: &[f64]| v.iter().map(|&x| num(x)).collect::<Vec<_>>().join(", ");
        format!(
            r#"{{"type": "Box", "dtype": "{}", "shape": [{}], "low": [{}], "high": [{}]}}"#,
            self.dtype,
            self.low.len(),
            list(&self.low),
            list(&self.high)
        )
    }

    /// Reads Minari's serialization (a JSON string whose infinities are `Infinity`).
    fn parse(text: &str, what: &str) -> anyhow::Result<BoxSpace> {
        BoxSpace::from_value(&space_value(text, what)?, what)
    }

    /// A Box space from a [`space_value`].
    fn from_value(v: &serde_json::Value, what: &str) -> anyhow::Result<BoxSpace> {
        if v["type"] != "Box" {
            bail!("{what} is a {} space; only Box spaces are read", v["type"]);
        }
        let dtype = match v["dtype"].as_str() {
            Some("float32") => "float32",
            Some("float64") => "float64",
            other => bail!("{what} has dtype {other:?}; float32 or float64 are read"),
        };
        let nums = |k: &str| -> anyhow::Result<Vec<f64>> {
            let num = |x: &serde_json::Value| match x.as_str() {
                Some("inf") => Some(f64::INFINITY),
                Some("-inf") => Some(f64::NEG_INFINITY),
                _ => x.as_f64(),
            };
            v[k].as_array().ok_or_else(|| anyhow!("{what} has no {k}"))?.iter().map(|x| num(x).ok_or_else(|| anyhow!("{what}: {k} holds {x}"))).collect()
        };
        let shape: Vec<u64> = v["shape"].as_array().map(|s| s.iter().filter_map(|d| d.as_u64()).collect()).unwrap_or_default();
        let (low, high) = (nums("low")?, nums("high")?);
        if shape.len() != 1 || low.len() as u64 != shape[0] || high.len() != low.len() {
            bail!("{what} has shape {:?} and {} bounds; a 1-d Box is read", v["shape"], low.len());
        }
        Ok(BoxSpace { dtype, low, high })
    }
}

/// The task's Gymnasium spaces and (where its Gymnasium id makes the same environment) env spec.
fn spaces(spec: &EnvSpec) -> anyhow::Result<(BoxSpace, BoxSpace, Option<&'static str>)> {
    let n = spec.obs_dim;
    let act = BoxSpace { dtype: "float32", low: spec.action_low.clone(), high: spec.action_high.clone() };
    Ok(match spec.task {
        TaskName::Pendulum => (
            BoxSpace { dtype: "float32", low: vec![-1.0, -1.0, -8.0], high: vec![1.0, 1.0, 8.0] },
            act,
            Some(r#"{"id": "Pendulum-v1", "entry_point": "gymnasium.envs.classic_control.pendulum:PendulumEnv", "reward_threshold": null, "nondeterministic": false, "max_episode_steps": 200, "order_enforce": true, "disable_env_checker": false, "kwargs": {}, "additional_wrappers": [], "vector_entry_point": null}"#),
        ),
        TaskName::Reacher => (
            BoxSpace { dtype: "float64", low: vec![f64::NEG_INFINITY; n], high: vec![f64::INFINITY; n] },
            act,
            Some(r#"{"id": "Reacher-v5", "entry_point": "gymnasium.envs.mujoco.reacher_v5:ReacherEnv", "reward_threshold": -3.75, "nondeterministic": false, "max_episode_steps": 50, "order_enforce": true, "disable_env_checker": false, "kwargs": {}, "additional_wrappers": [], "vector_entry_point": null}"#),
        ),
        // Our Pusher runs Gymnasium's Pusher-v5 on our model file (spec §6): `gym.make("Pusher-v5")`
        // alone would be another model, so no env spec is written.
        TaskName::Pusher => (BoxSpace { dtype: "float64", low: vec![f64::NEG_INFINITY; n], high: vec![f64::INFINITY; n] }, act, None),
        TaskName::FetchReach => (
            BoxSpace { dtype: "float64", low: vec![f64::NEG_INFINITY; n], high: vec![f64::INFINITY; n] },
            act,
            Some(r#"{"id": "FetchReachDense-v4", "entry_point": "gymnasium_robotics.envs.fetch.reach:MujocoFetchReachEnv", "reward_threshold": null, "nondeterministic": false, "max_episode_steps": 50, "order_enforce": true, "disable_env_checker": false, "kwargs": {"reward_type": "dense"}, "additional_wrappers": [], "vector_entry_point": null}"#),
        ),
    })
}

/// FetchReach's observation in Gymnasium is a Dict: `observation` (our first 10 values),
/// `achieved_goal` (the gripper's position, the observation's first 3) and `desired_goal` (our
/// last 3). `Some((observation, goal))` sizes for it.
fn goal_layout(task: TaskName) -> Option<(usize, usize)> {
    (task == TaskName::FetchReach).then_some((10, 3))
}

/// The Dict space of FetchReach's observation, as Minari serializes it.
fn goal_space_json(obs: usize, goal: usize) -> String {
    let b = |n: usize| BoxSpace { dtype: "float64", low: vec![f64::NEG_INFINITY; n], high: vec![f64::INFINITY; n] }.json();
    format!(r#"{{"type": "Dict", "subspaces": {{"achieved_goal": {}, "desired_goal": {}, "observation": {}}}}}"#, b(goal), b(goal), b(obs))
}

/// The three fields of the goal Dict, as Arrow fields.
fn goal_fields(obs: usize, goal: usize) -> arrow_schema::Fields {
    let f = |name: &str, n: usize| Field::new(name, DataType::FixedSizeList(item("float64"), n as i32), true);
    vec![f("observation", obs), f("achieved_goal", goal), f("desired_goal", goal)].into()
}

fn item(dtype: &str) -> Arc<Field> {
    Arc::new(Field::new("item", if dtype == "float32" { DataType::Float32 } else { DataType::Float64 }, true))
}

/// `[rows, width]` values as a fixed-size list column of `dtype`.
fn list_column(values: &[f64], width: usize, dtype: &str) -> anyhow::Result<ArrayRef> {
    let inner: ArrayRef = if dtype == "float32" {
        Arc::new(Float32Array::from(values.iter().map(|&v| v as f32).collect::<Vec<_>>()))
    } else {
        Arc::new(Float64Array::from(values.to_vec()))
    };
    Ok(Arc::new(FixedSizeListArray::try_new(item(dtype), width as i32, inner, None)?))
}

/// The observations column: fixed-size lists, or FetchReach's Dict as a struct of them.
fn observation_column(obs: &[f64], width: usize, dtype: &str, goal: Option<(usize, usize)>) -> anyhow::Result<ArrayRef> {
    let Some((m, g)) = goal else { return list_column(obs, width, dtype) };
    let part = |from: usize, n: usize| -> Vec<f64> { obs.chunks(width).flat_map(|row| row[from..from + n].iter().copied()).collect() };
    let columns = vec![list_column(&part(0, m), m, "float64")?, list_column(&part(0, g), g, "float64")?, list_column(&part(m, g), g, "float64")?];
    Ok(Arc::new(arrow_array::StructArray::try_new(goal_fields(m, g), columns, None)?))
}

/// Writes `set` as the dataset `dataset_id` under the datasets root `root`; returns its folder.
pub fn export(set: &DemoSet, spec: &EnvSpec, root: &Path, dataset_id: &str) -> anyhow::Result<PathBuf> {
    let (obs_space, act_space, env_spec) = spaces(spec)?;
    check_id(dataset_id)?;
    let dataset = root.join(dataset_id);
    let data = dataset.join("data");
    if data.join("metadata.json").exists() {
        bail!("a dataset is already at {}: remove it or give another --dataset-id", dataset.display());
    }
    std::fs::create_dir_all(&data).with_context(|| format!("creating {}", data.display()))?;
    // Each namespace folder between the root and the dataset holds namespace_metadata.json.
    let parts: Vec<&str> = dataset_id.split('/').collect();
    for k in 1..parts.len() {
        let ns = root.join(parts[..k].join("/")).join("namespace_metadata.json");
        if !ns.exists() {
            std::fs::write(&ns, "{}").with_context(|| format!("writing {}", ns.display()))?;
        }
    }
    let (o, a) = (set.obs_dim, set.act_dim);
    let schema = Arc::new(Schema::new(vec![
        match goal_layout(spec.task) {
            Some((m, g)) => Field::new("observations", DataType::Struct(goal_fields(m, g)), true),
            None => Field::new("observations", DataType::FixedSizeList(item(obs_space.dtype), o as i32), true),
        },
        Field::new("actions", DataType::FixedSizeList(item(act_space.dtype), a as i32), true),
        Field::new("rewards", DataType::Float64, true),
        Field::new("terminations", DataType::Boolean, true),
        Field::new("truncations", DataType::Boolean, true),
    ]));
    let mut start = 0;
    let mut unit = vec![0.0; a];
    for (ep, (&len, &seed)) in set.episode_lengths.iter().zip(&set.episode_seeds).enumerate() {
        let end = start + len;
        // steps + 1 observations: the episode's, then the last next observation.
        let mut obs = set.observations[start * o..end * o].to_vec();
        obs.extend_from_slice(&set.next_observations[(end - 1) * o..end * o]);
        let mut act = Vec::with_capacity((len + 1) * a);
        for t in start..end {
            spec.scale_action(&set.actions[t * a..(t + 1) * a], &mut unit);
            act.extend_from_slice(&unit);
        }
        act.extend(std::iter::repeat_n(0.0, a));
        let mut rewards = set.rewards[start..end].to_vec();
        rewards.push(0.0);
        let flags = |v: &[bool]| BooleanArray::from(v[start..end].iter().copied().chain([false]).collect::<Vec<_>>());
        let batch = RecordBatch::try_new(
            Arc::clone(&schema),
            vec![
                observation_column(&obs, o, obs_space.dtype, goal_layout(spec.task))?,
                list_column(&act, a, act_space.dtype)?,
                Arc::new(Float64Array::from(rewards)),
                Arc::new(flags(&set.terminations)),
                Arc::new(flags(&set.truncations)),
            ],
        )?;
        let dir = data.join(ep.to_string());
        std::fs::create_dir_all(&dir)?;
        let file = File::create(dir.join("part-0.arrow")).with_context(|| format!("writing {}", dir.display()))?;
        let mut w = arrow_ipc::writer::FileWriter::try_new(file, &schema)?;
        w.write(&batch)?;
        w.finish()?;
        let r = &set.rewards[start..end];
        let sum: f64 = r.iter().sum();
        let mean = sum / len as f64;
        let std = (r.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / len as f64).sqrt();
        let meta = serde_json::json!({
            "id": ep, "total_steps": len, "seed": seed,
            "rewards_sum": sum, "rewards_mean": mean, "rewards_std": std,
            "rewards_max": r.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            "rewards_min": r.iter().copied().fold(f64::INFINITY, f64::min),
        });
        std::fs::write(dir.join("metadata.json"), meta.to_string())?;
        start = end;
    }
    let size_mb = dir_bytes(&data) as f64 / 1e6;
    let mut meta = format!(
        r#"{{"total_episodes": {}, "total_steps": {}, "data_format": "arrow", "jpeg_encoding": true, "observation_space": {}, "action_space": {}"#,
        set.episodes(),
        set.steps(),
        serde_json::to_string(&match goal_layout(spec.task) {
            Some((m, g)) => goal_space_json(m, g),
            None => obs_space.json(),
        })?,
        serde_json::to_string(&act_space.json())?
    );
    if let Some(e) = env_spec {
        meta.push_str(&format!(r#", "env_spec": {}"#, serde_json::to_string(e)?));
    }
    meta.push_str(&format!(
        r#", "dataset_size": {size_mb:.4}, "dataset_id": {}, "algorithm_name": "awet scripted expert ({})", "minari_version": "{MINARI_VERSION}"}}"#,
        serde_json::to_string(dataset_id)?,
        spec.task
    ));
    std::fs::write(data.join("metadata.json"), meta)?;
    Ok(dataset)
}

fn check_id(id: &str) -> anyhow::Result<()> {
    let ok = !id.is_empty()
        && id.split('/').all(|p| !p.is_empty() && p != "." && p != ".." && p.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)))
        && id.rsplit('/').next().is_some_and(|name| name.rsplit_once("-v").is_some_and(|(_, v)| !v.is_empty() && v.chars().all(|c| c.is_ascii_digit())));
    if ok { Ok(()) } else { bail!("--dataset-id '{id}' is not a Minari id: NAMESPACE/.../NAME-vN, letters, digits, '-', '_', '.'") }
}

fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => dir_bytes(&e.path()),
            _ => e.metadata().map_or(0, |m| m.len()),
        })
        .sum()
}

/// A float column (of f32 or f64) as f64 values.
fn floats(a: &dyn Array, what: &str) -> anyhow::Result<Vec<f64>> {
    if let Some(v) = a.as_any().downcast_ref::<Float64Array>() {
        return Ok(v.iter().map(|x| x.unwrap_or(f64::NAN)).collect());
    }
    if let Some(v) = a.as_any().downcast_ref::<Float32Array>() {
        return Ok(v.iter().map(|x| x.map_or(f64::NAN, f64::from)).collect());
    }
    bail!("{what} holds {}, not float32 or float64", a.data_type())
}

/// A fixed-size list column of width `width`, flattened (row-major).
fn list(batch: &RecordBatch, name: &str, width: usize) -> anyhow::Result<Vec<f64>> {
    let col = batch.column_by_name(name).ok_or_else(|| anyhow!("no '{name}' column"))?;
    let l = col.as_any().downcast_ref::<FixedSizeListArray>().ok_or_else(|| anyhow!("'{name}' is {}, not a fixed-size list", col.data_type()))?;
    if l.value_length() as usize != width {
        bail!("'{name}' rows have {} values, the task has {width}", l.value_length());
    }
    if l.null_count() > 0 {
        bail!("'{name}' has missing rows");
    }
    let values = l.values().slice(l.offset() * width, l.len() * width);
    floats(values.as_ref(), name)
}

/// A serialized space as JSON. Python's json writes ±inf as bare `Infinity`, which JSON has
/// not: they are read as the strings `"inf"` and `"-inf"`.
fn space_value(text: &str, what: &str) -> anyhow::Result<serde_json::Value> {
    let fixed = text.replace("-Infinity", "\"-inf\"").replace("Infinity", "\"inf\"");
    serde_json::from_str(&fixed).with_context(|| format!("{what} is not a serialized space"))
}

/// FetchReach's observation space must be the Dict of [`goal_space_json`] (any key order).
fn check_goal_space(text: &str, m: usize, g: usize) -> anyhow::Result<()> {
    let v = space_value(text, "observation_space")?;
    if v["type"] != "Dict" {
        bail!("the observation space is a {} space; FetchReach's is a Dict (observation, achieved_goal, desired_goal)", v["type"]);
    }
    for (key, n) in [("observation", m), ("achieved_goal", g), ("desired_goal", g)] {
        let b = BoxSpace::from_value(&v["subspaces"][key], &format!("observation_space.{key}"))?;
        if b.low.len() != n {
            bail!("observation_space.{key} has {} dimensions; FetchReach's has {n}", b.low.len());
        }
    }
    Ok(())
}

/// The observations column as `[rows, width]` values: fixed-size lists, or FetchReach's Dict
/// (`observation` then `desired_goal`; `achieved_goal` must be the observation's first values).
fn observations(batch: &RecordBatch, width: usize, goal: Option<(usize, usize)>) -> anyhow::Result<Vec<f64>> {
    let Some((m, g)) = goal else { return list(batch, "observations", width) };
    let col = batch.column_by_name("observations").ok_or_else(|| anyhow!("no 'observations' column"))?;
    let st = col.as_any().downcast_ref::<arrow_array::StructArray>().ok_or_else(|| anyhow!("'observations' is {}, not a Dict (struct)", col.data_type()))?;
    let field = |name: &str, n: usize| -> anyhow::Result<Vec<f64>> {
        let c = st.column_by_name(name).ok_or_else(|| anyhow!("'observations' has no '{name}'"))?;
        let one = RecordBatch::try_from_iter([(name, Arc::clone(c))])?;
        list(&one, name, n).map_err(|e| e.context(format!("observations.{name}")))
    };
    let (observation, achieved, desired) = (field("observation", m)?, field("achieved_goal", g)?, field("desired_goal", g)?);
    let rows = st.len();
    let mut out = Vec::with_capacity(rows * width);
    for r in 0..rows {
        let row = &observation[r * m..(r + 1) * m];
        if achieved[r * g..(r + 1) * g].iter().zip(row).any(|(x, y)| (x - y).abs() > 1e-9) {
            bail!("row {r}: achieved_goal {:?} is not the gripper position the observation starts with ({:?})", &achieved[r * g..(r + 1) * g], &row[..g]);
        }
        out.extend_from_slice(row);
        out.extend_from_slice(&desired[r * g..(r + 1) * g]);
    }
    Ok(out)
}

fn bools(batch: &RecordBatch, name: &str) -> anyhow::Result<Vec<bool>> {
    let col = batch.column_by_name(name).ok_or_else(|| anyhow!("no '{name}' column"))?;
    let b = col.as_any().downcast_ref::<BooleanArray>().ok_or_else(|| anyhow!("'{name}' is {}, not bool", col.data_type()))?;
    Ok(b.iter().map(|x| x.unwrap_or(false)).collect())
}

/// The dataset's `data` folder: `dir` itself or `dir/data`.
fn data_dir(dir: &Path) -> anyhow::Result<PathBuf> {
    for d in [dir.join("data"), dir.to_owned()] {
        if d.join("metadata.json").is_file() {
            return Ok(d);
        }
    }
    bail!("{} is not a Minari dataset: no metadata.json in it or in its data/ folder", dir.display())
}

/// Reads the Minari dataset in `dir` (the dataset's folder or its `data/`) as demonstrations of
/// `task`, checking its spaces against the task's and every value.
pub fn import(dir: &Path, spec: &EnvSpec) -> anyhow::Result<DemoSet> {
    let data = data_dir(dir)?;
    let text = std::fs::read_to_string(data.join("metadata.json")).context("metadata.json")?;
    let meta: serde_json::Value = serde_json::from_str(&text).context("metadata.json is not JSON")?;
    match meta["data_format"].as_str() {
        Some("arrow") => {}
        other => bail!("data_format is {other:?}; this reads Minari's 'arrow' storage (hdf5 needs libhdf5, parquet is not read yet)"),
    }
    let space = |k: &str| -> anyhow::Result<BoxSpace> { BoxSpace::parse(meta[k].as_str().ok_or_else(|| anyhow!("metadata.json has no {k}"))?, k) };
    let act_space = space("action_space")?;
    let (o, a) = (spec.obs_dim, spec.act_dim());
    let obs_text = meta["observation_space"].as_str().ok_or_else(|| anyhow!("metadata.json has no observation_space"))?;
    match goal_layout(spec.task) {
        Some((m, g)) => check_goal_space(obs_text, m, g)?,
        None => {
            let obs_space = BoxSpace::parse(obs_text, "observation_space")?;
            if obs_space.low.len() != o {
                bail!("the observation space has {} dimensions; {} has {o}", obs_space.low.len(), spec.task);
            }
        }
    }
    if act_space.low.len() != a {
        bail!("the action space has {} dimensions; {} has {a}", act_space.low.len(), spec.task);
    }
    let close = |x: &[f64], y: &[f64]| x.iter().zip(y).all(|(p, q)| (p - q).abs() <= 1e-6 * q.abs().max(1.0));
    if !close(&act_space.low, &spec.action_low) || !close(&act_space.high, &spec.action_high) {
        bail!("the action space spans {:?}..{:?}; {} takes {:?}..{:?}", act_space.low, act_space.high, spec.task, spec.action_low, spec.action_high);
    }
    let episodes = meta["total_episodes"].as_u64().ok_or_else(|| anyhow!("metadata.json has no total_episodes"))?;
    if episodes == 0 {
        bail!("the dataset holds no episodes");
    }
    let mut set = DemoSet {
        task: spec.task,
        obs_dim: o,
        act_dim: a,
        observations: Vec::new(),
        next_observations: Vec::new(),
        actions: Vec::new(),
        rewards: Vec::new(),
        terminations: Vec::new(),
        truncations: Vec::new(),
        episode_lengths: Vec::new(),
        episode_seeds: Vec::new(),
    };
    let mut normalized = vec![0.0; a];
    for ep in 0..episodes {
        let dir = data.join(ep.to_string());
        let at = |e: anyhow::Error| e.context(format!("episode {ep} ({})", dir.display()));
        let (mut obs, mut act, mut rew, mut term, mut trunc) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut rows = 0;
        // The episode's rows, over however many record batches and files hold them.
        for batch in read_episode(&dir).map_err(at)? {
            rows += batch.num_rows();
            obs.extend(observations(&batch, o, goal_layout(spec.task)).map_err(at)?);
            act.extend(list(&batch, "actions", a).map_err(at)?);
            let r = batch.column_by_name("rewards").ok_or_else(|| at(anyhow!("no 'rewards' column")))?;
            rew.extend(floats(r.as_ref(), "rewards").map_err(at)?);
            term.extend(bools(&batch, "terminations").map_err(at)?);
            trunc.extend(bools(&batch, "truncations").map_err(at)?);
        }
        if rows < 2 {
            return Err(at(anyhow!("{rows} rows: an episode has its steps and one more observation")));
        }
        let n = rows - 1;
        if let Some(i) = obs.iter().chain(&act[..n * a]).chain(&rew[..n]).position(|v| !v.is_finite()) {
            return Err(at(anyhow!("a missing or non-finite value (flat index {i} of observations, actions, rewards)")));
        }
        if let Some(t) = rew[..n].iter().position(|&r| r > 0.0) {
            return Err(at(anyhow!("step {t} has reward {}; every task's reward is <= 0", rew[t])));
        }
        for t in 0..n {
            let u = &act[t * a..(t + 1) * a];
            if u.iter().zip(spec.action_low.iter().zip(&spec.action_high)).any(|(&x, (&lo, &hi))| x < lo - 1e-6 || x > hi + 1e-6) {
                return Err(at(anyhow!("step {t}'s action {u:?} is outside the action space")));
            }
            spec.normalize_action(u, &mut normalized);
            set.actions.extend_from_slice(&normalized);
        }
        set.observations.extend_from_slice(&obs[..n * o]);
        set.next_observations.extend_from_slice(&obs[o..]);
        set.rewards.extend_from_slice(&rew[..n]);
        set.terminations.extend_from_slice(&term[..n]);
        set.truncations.extend_from_slice(&trunc[..n]);
        set.episode_lengths.push(n);
        let seed = std::fs::read_to_string(dir.join("metadata.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|m| m["seed"].as_u64().or_else(|| m["seed"].as_i64().map(|s| s as u64)));
        set.episode_seeds.push(seed.unwrap_or(0));
    }
    Ok(set)
}

/// Every record batch of the Arrow IPC files in an episode's folder (all files but
/// `metadata.json` and names starting with `_` or `.`, as pyarrow's dataset reads it).
fn read_episode(dir: &Path) -> anyhow::Result<Vec<RecordBatch>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| "cannot read the episode's folder".to_owned())?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n != "metadata.json" && !n.starts_with('_') && !n.starts_with('.')))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("no data file");
    }
    let mut out = Vec::new();
    for f in files {
        let file = File::open(&f).with_context(|| format!("{}", f.display()))?;
        let reader = arrow_ipc::reader::FileReader::try_new(file, None).with_context(|| format!("{} is not an Arrow IPC file", f.display()))?;
        for b in reader {
            out.push(b.with_context(|| format!("{}", f.display()))?);
        }
    }
    Ok(out)
}

/// `awet demos export --format minari`.
pub fn export_cmd(a: crate::args::DemosExportArgs) -> Result<(), crate::Failure> {
    let crate::args::DemosFormat::Minari = a.format;
    let set = DemoSet::load(&a.demos, None).map_err(crate::usage)?;
    let env = awet_common::tasks::AnyEnv::new(set.task)?;
    let id = a.dataset_id.unwrap_or_else(|| format!("awet/{}/expert-v0", set.task));
    let dir = export(&set, awet_common::tasks::Env::spec(&env), &a.out, &id).map_err(crate::usage)?;
    eprintln!("wrote {} episodes ({} steps) of {} as the Minari dataset {id} in {}", set.episodes(), set.steps(), set.task, dir.display());
    Ok(())
}

/// `awet demos import --minari`.
pub fn import_cmd(a: crate::args::DemosImportArgs) -> Result<(), crate::Failure> {
    if a.out.exists() {
        return Err(crate::usage(anyhow!("{} exists: give another --out (it is not overwritten)", a.out.display())));
    }
    let env = awet_common::tasks::AnyEnv::new(a.task)?;
    let set = import(&a.minari, awet_common::tasks::Env::spec(&env)).map_err(|e| crate::usage(e.context(format!("Minari dataset {}", a.minari.display()))))?;
    set.save(&a.out)?;
    // What was written is what the learner will read.
    DemoSet::load(&a.out, Some(a.task)).map_err(crate::usage)?;
    eprintln!("wrote {} episodes ({} steps) of {} from {} to {}", set.episodes(), set.steps(), a.task, a.minari.display(), a.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Minari's serialization round-trips, infinities included.
    #[test]
    fn box_spaces_round_trip() {
        let b = BoxSpace { dtype: "float64", low: vec![f64::NEG_INFINITY, -8.0], high: vec![f64::INFINITY, 8.0] };
        let s = b.json();
        assert_eq!(s, r#"{"type": "Box", "dtype": "float64", "shape": [2], "low": [-Infinity, -8.0], "high": [Infinity, 8.0]}"#);
        assert_eq!(BoxSpace::parse(&s, "x").expect("parse"), b);
        assert!(BoxSpace::parse(r#"{"type": "Discrete", "n": 3}"#, "x").is_err());
    }

    #[test]
    fn dataset_ids_are_checked() {
        assert!(check_id("awet/reacher/expert-v0").is_ok());
        for bad in ["", "../x-v0", "awet//x-v0", "awet/x", "awet/x-v", "a b-v0"] {
            assert!(check_id(bad).is_err(), "{bad}");
        }
    }
}
