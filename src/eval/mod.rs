//! Evaluation of predictions (made by [`crate::infer`]): the metrics ([`metrics::Evaluation`]),
//! segment-level figures within episodes ([`segments`]), a joint run's per-pair results
//! ([`joint`]), readable PNG plots ([`plots`]) and the run report ([`report`]).

pub mod joint;
pub mod metrics;
pub mod plots;
pub mod report;
pub mod segments;

pub use metrics::{Evaluation, argmax_phases};
pub use segments::{SegmentMetrics, segment_metrics};

/// Errors of evaluation and reports: the learning side's, and the plots'.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Run(#[from] crate::run::RunError),
    #[error(transparent)]
    Plot(#[from] plots::PlotError),
    #[error(transparent)]
    Write(#[from] crate::vocab::fsio::WriteError),
}
