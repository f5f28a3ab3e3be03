//! # sdpgd-client
//!
//! The simulator client of the sdpgd service: it simulates AUV/ROV runs with known ground truth
//! ([`sim`]), sends them to a server over REST or gRPC, and measures what comes back.
//!
//! ## Recorded runs
//!
//! - `sdpgd import FILE -o RUN.json` turns a ROS1 bag or MCAP file into a run
//!   (`sdpgd_server::runs::import`); `--set ranges_noise_free=true` also stores the recorded
//!   beam ranges as `ground_truth.ranges` (simulator recordings without range noise).
//! - **TUM trajectories** (visual SLAM): `--tum TRAJ.txt --tum-frame ned|enu [--tum-clock
//!   bag|run] [--tum-align ALIGN.json]` reads `timestamp tx ty tz qx qy qz qw` lines (`#`
//!   comments) into the run's `positions` stream, the measurement of the `visual_slam` problem
//!   variant. The frame is always given, never guessed (a SLAM map frame is not in the file);
//!   the optional alignment `{"rotation": R, "translation": t}` is applied first; with the
//!   default `bag` clock the import's `start_time` is subtracted from the stamps. Malformed
//!   lines fail with their line number. Details: `sdpgd_server::runs::import::tum`.
//! - `sdpgd validate` runs SDP-GD and the sonar-SLAM baselines on a folder of recordings
//!   ([`validate`]).
#![allow(non_snake_case)]

pub mod accuracy;
pub mod api;
pub mod demo;
pub mod jobs;
pub mod load;
pub mod plot;
pub mod report;
pub mod score;
pub mod seabed_stats;
pub mod sim;
pub mod survey;
pub mod validate;
