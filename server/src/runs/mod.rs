//! Vehicle runs: the data model ([`model`]), import from recordings, and problems built from runs.

pub mod model;

pub use model::{Frame, GroundTruth, InputKind, Run, RunBatch, RunError, Stream, VehicleModel};
