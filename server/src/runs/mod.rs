//! Vehicle runs: the data model ([`model`]), import from recordings ([`import`]), and the
//! estimation problems built from runs ([`problem`]).

pub mod import;
pub mod model;
pub mod problem;

pub use model::{Frame, GeodeticOrigin, GroundTruth, InputKind, Run, RunBatch, RunError, Stream, VehicleModel};
