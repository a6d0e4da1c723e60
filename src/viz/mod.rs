//! Visualisation outside the run folder's PNG plots: an episode pair (and a joint run's
//! predictions) as a rerun recording ([`recording`], feature `rerun`).

#[cfg(feature = "rerun")]
pub mod recording;
