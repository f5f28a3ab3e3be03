//! gRPC definitions of the sdpgd service (generated from `proto/sdpgd.proto` at build time with
//! protox and tonic-prost-build; no system `protoc`).
//!
//! [`v1`] holds the messages, the client (`v1::sdpgd_client::SdpgdClient`) and the server trait
//! (`v1::sdpgd_server::Sdpgd`). [`FILE_DESCRIPTOR_SET`] feeds gRPC reflection.

/// Package `sdpgd.v1`.
#[allow(missing_docs, clippy::all)]
pub mod v1 {
    tonic::include_proto!("sdpgd.v1");
}

/// The encoded file descriptor set of `sdpgd.proto` (for tonic-reflection).
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("sdpgd_descriptor");

/// The proto source, for tests that check the service against the core operations.
pub const PROTO_SOURCE: &str = include_str!("../proto/sdpgd.proto");
