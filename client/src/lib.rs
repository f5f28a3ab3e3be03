//! # sdpgd-client
//!
//! The simulator client of the sdpgd service: it simulates AUV/ROV runs with known ground truth
//! ([`sim`]), sends them to a server over REST or gRPC, and measures what comes back.
#![allow(non_snake_case)]

pub mod accuracy;
pub mod api;
pub mod demo;
pub mod jobs;
pub mod load;
pub mod plot;
pub mod report;
pub mod score;
pub mod sim;
