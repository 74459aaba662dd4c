//! What the AWET learner and actors share.
//!
//! - [`tasks`]: the four tasks of the paper (Pendulum, Reacher, Pusher, FetchReach) behind one
//!   [`tasks::Env`] trait, Pendulum in plain Rust and the others on MuJoCo 3.17.0 with
//!   Gymnasium's model files, step for step identical to Gymnasium's environments.
//! - [`experts`]: scripted, non-learning experts for every task, used to record demonstrations.
//! - [`demos`]: the demonstration file format (`.npz`, readable with numpy alone): recording,
//!   writing, and loading with full validation.
//! - [`eval`]: the paper's evaluation protocol (§7 of the spec) for any [`policy::Policy`].
//! - [`policy`]: the policy interface the tasks, experts and evaluation share.
//! - [`replay`]: replays an exact state and action list, for comparisons with Gymnasium.
//! - [`dtw`]: dynamic time warping, the similarity threshold and the half-episode check.
//! - [`mlp`]: a trained policy as plain weights: forward pass and file.
//! - [`export`]: a trained policy as ONNX and as safetensors, for use elsewhere.
//! - [`plot`]: learning curves as SVG (`awet report`, each run's `curves.svg`).
//! - [`protocol`]: the actor–learner messages (assignment, rollout, weights, status) both sides
//!   use; the wire formats convert to them at the edge.
//! - [`rollout`]: one training episode with exploration noise and the half-episode ET check.
//! - [`cli`]: command-line parsing with the project's exit codes.
//! - [`shutdown`]: the stop request SIGINT and SIGTERM trigger and every loop watches.
//! - [`npy`]: the minimal `.npy`/`.npz` codec behind [`demos`].

pub mod cli;
pub mod demos;
pub mod dtw;
pub mod eval;
pub mod experts;
pub mod export;
pub mod mlp;
pub mod npy;
pub mod plot;
pub mod policy;
pub mod protocol;
pub mod replay;
pub mod rollout;
pub mod shutdown;
pub mod tasks;
