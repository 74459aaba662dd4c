//! The AWET learner.
//!
//! - [`config`]: the TOML config, overrides and validation.
//! - [`nets`]: the policy and critic networks (burn).
//! - [`dense`]: the same MLPs with a hand-written forward and backward, for the update.
//! - [`adam`]: Adam as one pass over each parameter (burn's arithmetic, fused).
//! - [`awet`]: AWET's equations, one function each, pure.
//! - [`buffer`]: the expert buffer D_E (with Monte-Carlo returns) and the agent ring buffer D_A.
//! - [`agent`]: the agent on its base (TD3, DDPG, SAC): offline pre-training and the online
//!   update, with AWET's losses and the RLfD baselines'.
//! - [`fpu`]: denormal floats flushed to zero while the networks train.
//! - [`malloc`]: the allocator keeps freed memory for the next update.
//! - [`metrics`]: the Prometheus endpoint (`learner --metrics ADDR`).
//! - [`offline`]: what both learners do before the online stage: demonstrations, D_E, S_th,
//!   the offline pre-training, the ET check.
//! - [`per`]: DDPGfD's prioritised replay over D_E ∪ D_A.
//! - [`report`]: `report.json` and the per-episode means of the update metrics.
//! - [`error`]: why a run could not go on.
//! - [`trainer`]: the single-process trainer (the paper's loop).
//! - [`rundir`]: the run directory both learners write.
//! - [`service`]: the distributed learner: state, ingest and pacing, the gRPC and iceoryx2
//!   shared-memory edges, weight broadcast, the evaluator.

/// The commit this crate was built from (`learner/build.rs`): 12 hex digits, `+dirty` when its
/// sources differed from it, or `unknown` outside a git checkout.
pub const BUILD_COMMIT: &str = env!("AWET_BUILD_COMMIT");

pub mod adam;
pub mod agent;
pub mod awet;
pub mod buffer;
pub mod checkpoint;
pub mod config;
pub mod dense;
pub mod error;
pub mod fpu;
pub mod malloc;
pub mod metrics;
pub mod nets;
pub mod offline;
pub mod per;
pub mod report;
pub mod resume;
pub mod rundir;
pub mod service;
pub mod trainer;
