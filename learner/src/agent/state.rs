//! The agent's part of a checkpoint: the six networks, the three Adam states (moments and step
//! counts), SAC's log α and its optimizer, the update count, the input scaling and the agent's
//! RNG (target smoothing and SAC's noise), and DDPGfD's replay priorities. Tensors are named `NET/LAYER/weight|bias` and
//! `NET_opt/LAYER/weight|bias/FIELD`; a restored agent continues bit for bit.

use std::collections::BTreeMap;

use burn::module::ParamId;
use burn::optim::{ModuleOptimizer, OptimizerRecord};
use burn::tensor::{Bytes, DType, Shape};
use burn_pack::{Reader, Scalar, Writer};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::dense_update::{DenseState, Moments};
use super::{Agent, InputScale};
use crate::adam::ScalarAdam;
use crate::checkpoint::{CheckpointError, Tensors};
use crate::dense::DenseMlp;
use crate::nets::Mlp;
use crate::per::{PerState, Prioritized};

/// An RNG stream's position (ChaCha8: seed, stream, word position).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RngState {
    seed: [u8; 32],
    stream: u64,
    /// A u128, as a decimal string (JSON numbers stop at 2⁶⁴).
    word_pos: String,
}

impl RngState {
    pub fn of(rng: &ChaCha8Rng) -> Self {
        RngState { seed: rng.get_seed(), stream: rng.get_stream(), word_pos: rng.get_word_pos().to_string() }
    }

    pub fn restore(&self, field: &str) -> Result<ChaCha8Rng, CheckpointError> {
        use rand::SeedableRng;
        let pos: u128 = self.word_pos.parse().map_err(|e| CheckpointError::field(format!("{field}.word_pos"), format!("{e}")))?;
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(pos);
        Ok(rng)
    }
}

/// What the agent keeps besides tensors.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AgentState {
    updates: u64,
    rng: RngState,
    log_alpha: f64,
    alpha_opt: ScalarAdam,
    obs_norm: Option<(Vec<f32>, Vec<f32>)>,
    /// Each optimizer's scalar entries (step counts), by parameter name.
    optimizers: BTreeMap<String, BTreeMap<String, Scalar>>,
    /// DDPGfD's prioritised replay, once it has drawn (its priorities: `per/priorities`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    per: Option<PerState>,
}

const NETS: [&str; 6] = ["actor", "actor_target", "critic1", "critic2", "critic1_target", "critic2_target"];

impl Agent {
    fn net(&self, name: &str) -> &Mlp {
        match name {
            "actor" => &self.actor.mlp,
            "actor_target" => &self.actor_target.mlp,
            "critic1" => &self.critic1.mlp,
            "critic2" => &self.critic2.mlp,
            "critic1_target" => &self.critic1_target.mlp,
            _ => &self.critic2_target.mlp,
        }
    }

    fn net_mut(&mut self, name: &str) -> &mut Mlp {
        match name {
            "actor" => &mut self.actor.mlp,
            "actor_target" => &mut self.actor_target.mlp,
            "critic1" => &mut self.critic1.mlp,
            "critic2" => &mut self.critic2.mlp,
            "critic1_target" => &mut self.critic1_target.mlp,
            _ => &mut self.critic2_target.mlp,
        }
    }

    /// The trained networks and their optimizers.
    fn optimized(&self) -> [(&'static str, &ModuleOptimizer); 3] {
        [("actor", &self.actor_opt), ("critic1", &self.critic1_opt), ("critic2", &self.critic2_opt)]
    }

    /// Adds this agent's tensors to `t` and returns the rest of its state.
    pub fn save_state(&self, t: &mut Tensors) -> Result<AgentState, CheckpointError> {
        let mut s = self.save_burn_state(t)?;
        if let Some(d) = &self.dense {
            write_dense(d, t, &mut s);
        }
        s.per = self.per.as_ref().map(|p| p.save(t));
        Ok(s)
    }

    /// The dense update's state from the burn modules and optimizers (see
    /// [`super::dense_update`]).
    pub(super) fn dense_from_burn(&self) -> DenseState {
        let mut t = Tensors::default();
        let s = self.save_burn_state(&mut t).unwrap_or_else(|e| panic!("the agent's own state cannot be read back: {e}"));
        read_dense(&t, &s).unwrap_or_else(|e| panic!("the agent's own state cannot be read back: {e}"))
    }

    /// Brings the burn modules and optimizers up to date with the dense update's state and
    /// drops it: before anything reads or trains the burn modules.
    pub(super) fn burn_current(&mut self) {
        let Some(d) = self.dense.take() else { return };
        let mut t = Tensors::default();
        let result = self.save_burn_state(&mut t).and_then(|mut s| {
            write_dense(&d, &mut t, &mut s);
            self.load_burn_state(&t, &s)
        });
        result.unwrap_or_else(|e| panic!("the dense update's state cannot be written to the burn modules: {e}"));
    }

    fn save_burn_state(&self, t: &mut Tensors) -> Result<AgentState, CheckpointError> {
        for name in NETS {
            for (i, (shape, w, b)) in self.net(name).export().iter().enumerate() {
                t.put_f32(format!("{name}/{i}/weight"), shape, w);
                if !b.is_empty() {
                    t.put_f32(format!("{name}/{i}/bias"), &[b.len()], b);
                }
            }
        }
        let mut optimizers = BTreeMap::new();
        for (net, opt) in self.optimized() {
            let names: BTreeMap<u64, String> = self.net(net).param_ids().into_iter().map(|(n, id)| (id.val(), n)).collect();
            let field = format!("{net}_opt");
            let pack_error = |e: String| CheckpointError::field(&field, e);
            let bytes = opt.to_record().into_bytes().map_err(|e| pack_error(e.to_string()))?;
            let reader = Reader::from_bytes(bytes).map_err(|e| pack_error(e.to_string()))?;
            // Entries are named `ID.FIELD`: the id becomes the parameter's name.
            let rename = |key: &str| -> Result<String, CheckpointError> {
                let (id, rest) = key.split_once('.').ok_or_else(|| pack_error(format!("entry {key}")))?;
                let id: u64 = id.parse().map_err(|_| pack_error(format!("entry {key}")))?;
                let name = names.get(&id).ok_or_else(|| pack_error(format!("state for a parameter the network does not have ({key})")))?;
                Ok(format!("{name}/{rest}"))
            };
            let scalars = reader.scalars().iter().map(|(k, v)| Ok((rename(k)?, *v))).collect::<Result<BTreeMap<_, _>, CheckpointError>>()?;
            optimizers.insert(field.clone(), scalars);
            for tensor in reader.into_tensors().map_err(|e| pack_error(e.to_string()))? {
                let (key, dtype, shape, _, bytes) = tensor.into_parts().map_err(|e| pack_error(e.to_string()))?;
                if dtype != DType::F32 {
                    return Err(pack_error(format!("{key} is {dtype:?}, expected F32")));
                }
                let values: Vec<f32> = bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
                t.put_f32(format!("{field}/{}", rename(&key)?), &shape.to_vec(), &values);
            }
        }
        Ok(AgentState {
            updates: self.updates,
            rng: RngState::of(&self.rng),
            log_alpha: self.log_alpha,
            alpha_opt: self.alpha_opt,
            obs_norm: self.obs_norm.as_ref().map(|n| (n.mean.clone(), n.scale.clone())),
            optimizers,
            per: None,
        })
    }

    /// Restores what [`Agent::save_state`] saved into this agent, built from the same config.
    pub fn load_state(&mut self, t: &Tensors, s: &AgentState) -> Result<(), CheckpointError> {
        // The dense state, if any, is rebuilt from the restored modules on the next update.
        self.dense = None;
        self.per = match &s.per {
            Some(p) => Some(Prioritized::restore(self.per_params(), t, p)?),
            None => None,
        };
        self.load_burn_state(t, s)
    }

    fn load_burn_state(&mut self, t: &Tensors, s: &AgentState) -> Result<(), CheckpointError> {
        for name in NETS {
            let n_layers = self.net(name).export().len();
            let mut layers = Vec::with_capacity(n_layers);
            for i in 0..n_layers {
                let (shape, w) = t.f32(&format!("{name}/{i}/weight"))?;
                let b = if t.names_under(&format!("{name}/{i}/bias")).next().is_some() { t.f32(&format!("{name}/{i}/bias"))?.1 } else { Vec::new() };
                layers.push((shape, w, b));
            }
            self.net_mut(name).import(&layers).map_err(|e| CheckpointError::field(name, e))?;
        }
        for net in ["actor", "critic1", "critic2"] {
            let field = format!("{net}_opt");
            let pack_error = |e: String| CheckpointError::field(&field, e);
            let ids: BTreeMap<String, ParamId> = self.net(net).param_ids().into_iter().collect();
            let rename = |key: &str| -> Result<(u64, String), CheckpointError> {
                // `LAYER/weight/FIELD` → `ID.FIELD`.
                let mut parts = key.splitn(3, '/');
                let (layer, kind, rest) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""), parts.next().unwrap_or(""));
                let id = ids.get(&format!("{layer}/{kind}")).ok_or_else(|| pack_error(format!("state for a parameter the network does not have ({key})")))?;
                Ok((id.val(), format!("{}.{rest}", id.val())))
            };
            let mut tensors = Vec::new();
            let prefix = format!("{field}/");
            for name in t.names_under(&prefix) {
                let (shape, values) = t.f32(name)?;
                let (id, key) = rename(&name[prefix.len()..])?;
                let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
                tensors.push(burn_pack::Tensor::new(key, DType::F32, Shape::from(shape), Some(id), Bytes::from_bytes_vec(bytes)));
            }
            let mut writer = Writer::new(tensors);
            for (k, v) in s.optimizers.get(&field).into_iter().flatten() {
                writer = writer.with_scalar(&rename(k)?.1, *v);
            }
            let bytes = writer.into_bytes().map_err(|e| pack_error(e.to_string()))?;
            let record = OptimizerRecord::from_bytes(bytes).map_err(|e| pack_error(e.to_string()))?;
            let opt = match net {
                "actor" => &mut self.actor_opt,
                "critic1" => &mut self.critic1_opt,
                _ => &mut self.critic2_opt,
            };
            *opt = opt.clone().load_record(record);
        }
        self.updates = s.updates;
        self.rng = s.rng.restore("agent.rng")?;
        self.log_alpha = s.log_alpha;
        self.alpha_opt = s.alpha_opt;
        self.obs_norm = s.obs_norm.clone().map(|(mean, scale)| InputScale { mean, scale });
        Ok(())
    }
}

/// The dense update's networks in checkpoint order ([`NETS`]).
fn dense_nets(d: &DenseState) -> [&DenseMlp; 6] {
    [&d.actor, &d.actor_target, &d.critics[0], &d.critics[1], &d.critic_targets[0], &d.critic_targets[1]]
}

/// burn's Adam state, as the checkpoint names it: `NET_opt/LAYER/KIND/FIELD`.
const MOMENT_1: &str = "momentum.moment_1";
const MOMENT_2: &str = "momentum.moment_2";
const TIME: &str = "momentum.time";

/// Writes the dense state over what [`Agent::save_burn_state`] wrote, in the same names.
fn write_dense(d: &DenseState, t: &mut Tensors, s: &mut AgentState) {
    for (name, net) in NETS.iter().zip(dense_nets(d)) {
        for (i, (shape, w, b)) in net.export().iter().enumerate() {
            t.put_f32(format!("{name}/{i}/weight"), shape, w);
            t.put_f32(format!("{name}/{i}/bias"), &[b.len()], b);
        }
    }
    for (net, m) in [("actor", &d.actor_opt), ("critic1", &d.critic_opts[0]), ("critic2", &d.critic_opts[1])] {
        let field = format!("{net}_opt");
        let scalars = s.optimizers.entry(field.clone()).or_default();
        for (i, (((mw, mb), (vw, vb)), &(tw, tb))) in m.m.layers.iter().zip(&m.v.layers).zip(&m.time).enumerate() {
            for (kind, m1, m2, time, len) in [("weight", mw, vw, tw, mw.len()), ("bias", mb, vb, tb, mb.len())] {
                let key = format!("{i}/{kind}");
                if time == 0 {
                    continue;
                }
                // A weight is `[in, out]`, and its layer's bias has `out` values.
                let shape = if kind == "bias" { vec![len] } else { vec![len / mb.len(), mb.len()] };
                t.put_f32(format!("{field}/{key}/{MOMENT_1}"), &shape, m1);
                t.put_f32(format!("{field}/{key}/{MOMENT_2}"), &shape, m2);
                scalars.insert(format!("{key}/{TIME}"), Scalar::from(time));
            }
        }
    }
}

fn read_dense(t: &Tensors, s: &AgentState) -> Result<DenseState, CheckpointError> {
    let net = |name: &str| -> Result<DenseMlp, CheckpointError> {
        let mut layers = Vec::new();
        for i in 0.. {
            let weight = format!("{name}/{i}/weight");
            if t.names_under(&weight).next().is_none() {
                break;
            }
            let (shape, w) = t.f32(&weight)?;
            let (_, b) = t.f32(&format!("{name}/{i}/bias"))?;
            layers.push((shape, w, b));
        }
        Ok(DenseMlp::from_layers(&layers))
    };
    let moments = |name: &str, net: &DenseMlp| -> Result<Moments, CheckpointError> {
        let field = format!("{name}_opt");
        let mut m = Moments::zeros(net);
        let scalars = s.optimizers.get(&field);
        for (i, l) in net.layers.iter().enumerate() {
            for (kind, len) in [("weight", l.w.len()), ("bias", l.b.len())] {
                let key = format!("{i}/{kind}");
                let Some(time) = scalars.and_then(|sc| sc.get(&format!("{key}/{TIME}"))) else { continue };
                let time = usize::try_from(*time).map_err(|_| CheckpointError::field(format!("{field}/{key}/{TIME}"), "not a step count"))?;
                let m1 = t.f32_len(&format!("{field}/{key}/{MOMENT_1}"), len)?;
                let m2 = t.f32_len(&format!("{field}/{key}/{MOMENT_2}"), len)?;
                let (dm, dv, dt) = (&mut m.m.layers[i], &mut m.v.layers[i], &mut m.time[i]);
                if kind == "weight" {
                    (dm.0, dv.0, dt.0) = (m1, m2, time);
                } else {
                    (dm.1, dv.1, dt.1) = (m1, m2, time);
                }
            }
        }
        Ok(m)
    };
    let [actor, actor_target, c1, c2, t1, t2] = [NETS[0], NETS[1], NETS[2], NETS[3], NETS[4], NETS[5]].map(net);
    let (actor, c1, c2) = (actor?, c1?, c2?);
    let (actor_opt, o1, o2) = (moments("actor", &actor)?, moments("critic1", &c1)?, moments("critic2", &c2)?);
    Ok(DenseState::new(actor, actor_target?, [c1, c2], [t1?, t2?], actor_opt, [o1, o2]))
}

#[cfg(test)]
impl AgentState {
    /// This state (and its tensors `t`) with no optimizer state, as before any step, and the
    /// update count set to `updates` (tests).
    pub(super) fn with_fresh_optimizers(&self, t: &Tensors, updates: u64) -> (Tensors, AgentState) {
        let mut kept = Tensors::default();
        for name in t.names_under("").filter(|n| !n.contains("_opt/")) {
            let (shape, values) = t.f32(name).expect("the agent's tensors are f32");
            kept.put_f32(name, &shape, &values);
        }
        (kept, AgentState { updates, optimizers: BTreeMap::new(), ..self.clone() })
    }
}
