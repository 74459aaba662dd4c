//! The AWET actor: registers with a learner, rolls out the newest policy it holds in MuJoCo,
//! runs the half-episode DTW check itself (discarded episodes never leave the actor), and ships
//! kept rollouts over gRPC or iceoryx2 shared memory.
//!
//! - [`transport`]: the one small trait both transports implement, and the wire conversions.
//! - [`grpc`]: the gRPC transport (any host), with reconnects.
//! - [`shm`]: the iceoryx2 transport (same host).
//! - [`run`]: the actor's loop.

pub mod grpc;
pub mod run;
pub mod shm;
pub mod transport;
