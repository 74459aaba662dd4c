//! The AWET actor–learner wire protocol, generated from `proto/awet.proto`. Wire types stop at
//! the edge: [`convert`] (gRPC) and [`shm`] (shared memory) turn them into the protocol's own
//! types (`awet_common::protocol`) and back.

#![allow(missing_debug_implementations, clippy::all)]

pub mod v1 {
    tonic::include_proto!("awet.v1");
}

/// The encoded file descriptor set, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("awet_descriptor");

pub mod auth;
pub mod convert;
pub mod shm;
pub mod tls;
