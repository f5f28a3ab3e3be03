//! # sdpgd-server
//!
//! The networked product around the estimator.
//!
//! ## Layout
//!
//! - [`runs`]: vehicle runs (the recorded streams a user brings), their import from ROS bags, and
//!   the estimation problems built from them.

pub mod runs;
