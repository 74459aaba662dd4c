//! The agent's part of a checkpoint: the six networks, the three Adam states (moments and step
//! counts), SAC's log α and its optimizer, the update count, the input scaling and the agent's
//! RNG (target smoothing and SAC's noise). Tensors are named `NET/LAYER/weight|bias` and
//! `NET_opt/LAYER/weight|bias/FIELD`; a restored agent continues bit for bit.

use std::collections::BTreeMap;

use burn::module::ParamId;
use burn::optim::{ModuleOptimizer, OptimizerRecord};
use burn::tensor::{Bytes, DType, Shape};
use burn_pack::{Reader, Scalar, Writer};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{Agent, InputScale};
use crate::adam::ScalarAdam;
use crate::checkpoint::{CheckpointError, Tensors};
use crate::nets::Mlp;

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
        })
    }

    /// Restores what [`Agent::save_state`] saved into this agent, built from the same config.
    pub fn load_state(&mut self, t: &Tensors, s: &AgentState) -> Result<(), CheckpointError> {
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
