//! Real RH20T data (planned in full by issue 10). So far: the upstream per-task, per-camera
//! phase label CSVs ([`labels`]), read as they were published (blank IDs, trailing spaces,
//! unsorted timestamps that jump back, several demonstrations per file) and looked up by
//! timestamp.

pub mod labels;

pub use labels::{LabelFile, LabelLookup, LabelMatch, LabelRow, Problem, Rh20tError};
