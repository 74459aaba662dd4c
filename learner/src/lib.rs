//! The AWET learner.
//!
//! - [`config`]: the TOML config, overrides and validation.
//! - [`nets`]: the policy and critic networks (burn).
//! - [`adam`]: Adam as one pass over each parameter (burn's arithmetic, fused).
//! - [`awet`]: AWET's equations, one function each, pure.
//! - [`buffer`]: the expert buffer D_E (with Monte-Carlo returns) and the agent ring buffer D_A.
//! - [`agent`]: the TD3-based agent: offline stage and online update.
//! - [`fpu`]: denormal floats flushed to zero while the networks train.
//! - [`malloc`]: the allocator keeps freed memory for the next update.
//! - [`trainer`]: the single-process trainer (the paper's loop) and its run directory.
//! - [`rundir`]: the run directory both learners write.
//! - [`service`]: the distributed learner: gRPC service, ingest, pacing, weight broadcast.
//! - [`shm`]: its iceoryx2 shared-memory transport.

/// The commit this crate was built from (`learner/build.rs`): 12 hex digits, `+dirty` when its
/// sources differed from it, or `unknown` outside a git checkout.
pub const BUILD_COMMIT: &str = env!("AWET_BUILD_COMMIT");

pub mod adam;
pub mod agent;
pub mod awet;
pub mod buffer;
pub mod config;
pub mod fpu;
pub mod malloc;
pub mod nets;
pub mod rundir;
pub mod service;
pub mod shm;
pub mod trainer;
