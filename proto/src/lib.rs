//! gRPC definitions of the sdpgd service (generated from `sdpgd.proto`).
