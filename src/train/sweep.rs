//! Hyperparameter sweeps of the human branch (the paper's table: LSTM hidden size, learning
//! rate, batch size, LSTM layers): every combination of the grid is a run folder
//! `OUT/run-NNN` trained from the base configuration and evaluated on its val split, and
//! tabulated in `OUT/sweep.json` and `OUT/sweep.md` with the best configuration (highest val
//! macro accuracy, ties to the lower val loss) named. Only that configuration is evaluated on
//! the test split, once, after the choice: no other row has test figures, so the grid cannot be
//! compared on test. A sweep that is run again skips the
//! finished runs (each run resumes), so an interrupted sweep continues.
//!
//! ```toml
//! data = ["/data/pp200h"]   # dataset roots
//! cache = "/data/cache"     # optional: the shared feature cache
//! [base]                    # a `train human --config` file's tables
//! backbone = { kind = "mobilenet_v2" }
//! [grid]                    # every list may be left out (then the base value is used)
//! hidden = [64, 128, 256]
//! lr = [1e-4, 1e-3]
//! batch_size = [8, 16]
//! layers = [1, 2]
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::TrainError;
use super::epochs::Progress;
use super::human::{HumanRequest, evaluate_human, train_human};
use crate::data::SplitName;
use crate::run::config::HumanConfig;

/// The values to combine; an empty list keeps the base configuration's value.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Grid {
    pub hidden: Vec<usize>,
    pub lr: Vec<f64>,
    pub batch_size: Vec<usize>,
    pub layers: Vec<usize>,
}

/// A sweep file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepConfig {
    pub data: Vec<PathBuf>,
    #[serde(default)]
    pub cache: Option<PathBuf>,
    /// Laid over the human defaults key by key (as `train human --config` files are).
    #[serde(default)]
    pub base: toml::Table,
    #[serde(default)]
    pub grid: Grid,
}

impl SweepConfig {
    pub fn load(path: &Path) -> Result<SweepConfig, TrainError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TrainError::Config(format!("cannot read {}: {e}", path.display())))?;
        let config: SweepConfig = toml::from_str(&text)
            .map_err(|e| TrainError::Config(format!("{}: {e}", path.display())))?;
        if config.data.is_empty() {
            return Err(TrainError::Config(format!(
                "{}: data = []: expected at least one dataset folder",
                path.display()
            )));
        }
        Ok(config)
    }

    /// Every combination, in grid order (hidden slowest, layers fastest), validated.
    pub fn combinations(&self) -> Result<Vec<HumanConfig>, TrainError> {
        let or = |v: &Vec<usize>, base: usize| if v.is_empty() { vec![base] } else { v.clone() };
        let b = &HumanConfig::from_table(self.base.clone())
            .map_err(|e| TrainError::Config(format!("[base]: {e}")))?;
        let lrs = if self.grid.lr.is_empty() {
            vec![b.train.optimizer.lr]
        } else {
            self.grid.lr.clone()
        };
        let mut out = Vec::new();
        for hidden in or(&self.grid.hidden, b.head.hidden) {
            for &lr in &lrs {
                for batch_size in or(&self.grid.batch_size, b.train.batch_size) {
                    for layers in or(&self.grid.layers, b.head.layers) {
                        let mut c = b.clone();
                        c.head.hidden = hidden;
                        c.head.layers = layers;
                        c.train.optimizer.lr = lr;
                        c.train.batch_size = batch_size;
                        c.validate().map_err(|e| {
                            TrainError::Config(format!(
                                "grid point hidden {hidden}, lr {lr}, batch {batch_size}, \
                                 layers {layers}: {e}"
                            ))
                        })?;
                        out.push(c);
                    }
                }
            }
        }
        Ok(out)
    }
}

/// One row of the table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepRow {
    pub run: String,
    pub hidden: usize,
    pub lr: f64,
    pub batch_size: usize,
    pub layers: usize,
    pub epochs: usize,
    pub best_epoch: usize,
    pub val_loss: f64,
    pub val_frame_accuracy: f64,
    pub val_macro_accuracy: f64,
    /// The test split's figures: only on the chosen row (`None`, null, on every other).
    pub test_frame_accuracy: Option<f64>,
    pub test_macro_accuracy: Option<f64>,
}

/// `OUT/sweep.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepReport {
    pub rows: Vec<SweepRow>,
    /// Index into `rows` of the best configuration (by val macro accuracy, then val loss).
    pub best: usize,
    pub best_run: String,
}

/// Runs (or continues) the sweep into `out`.
pub fn run_sweep(
    config: &SweepConfig,
    out: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<SweepReport, TrainError> {
    let combos = config.combinations()?;
    std::fs::create_dir_all(out).map_err(|e| super::epochs::run_error(out, e.to_string()))?;
    let mut rows = Vec::new();
    for (i, c) in combos.iter().enumerate() {
        let name = format!("run-{:03}", i + 1);
        let run = out.join(&name);
        progress(Progress::Info(format!(
            "sweep {}/{}: {name}: hidden {}, lr {:e}, batch {}, layers {}",
            i + 1,
            combos.len(),
            c.head.hidden,
            c.train.optimizer.lr,
            c.train.batch_size,
            c.head.layers
        )));
        let request = HumanRequest {
            data: config.data.clone(),
            out: run.clone(),
            config: c.clone(),
            resume: true,
            cache_dir: config.cache.clone(),
        };
        let state = train_human(&request, progress)?;
        let cache = config.cache.as_deref();
        let val = evaluate_human(&run, &config.data, SplitName::Val, cache)?;
        rows.push(SweepRow {
            run: name,
            hidden: c.head.hidden,
            lr: c.train.optimizer.lr,
            batch_size: c.train.batch_size,
            layers: c.head.layers,
            epochs: state.epochs_done,
            best_epoch: state.best_epoch,
            val_loss: val.loss,
            val_frame_accuracy: val.frame_accuracy,
            val_macro_accuracy: val.macro_accuracy,
            test_frame_accuracy: None,
            test_macro_accuracy: None,
        });
    }
    let best = (0..rows.len())
        .max_by(|&a, &b| {
            let (ra, rb) = (&rows[a], &rows[b]);
            ra.val_macro_accuracy
                .total_cmp(&rb.val_macro_accuracy)
                .then(rb.val_loss.total_cmp(&ra.val_loss))
        })
        .ok_or_else(|| TrainError::Config("the grid is empty".into()))?;
    // The test split, once, for the configuration chosen on validation.
    let test = evaluate_human(
        &out.join(&rows[best].run),
        &config.data,
        SplitName::Test,
        config.cache.as_deref(),
    )?;
    rows[best].test_frame_accuracy = Some(test.frame_accuracy);
    rows[best].test_macro_accuracy = Some(test.macro_accuracy);
    let report = SweepReport {
        best_run: rows[best].run.clone(),
        best,
        rows,
    };
    crate::run::write_json(out, "sweep.json", &report)?;
    crate::vocab::fsio::write_atomic(&out.join("sweep.md"), markdown(&report).as_bytes())?;
    Ok(report)
}

/// The table as Markdown, the best row in bold.
pub fn markdown(report: &SweepReport) -> String {
    let mut s = String::from(
        "| run | hidden | lr | batch | layers | epochs (best) | val loss | val frame | val macro | \
         test frame | test macro |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for (i, r) in report.rows.iter().enumerate() {
        let b = if i == report.best { "**" } else { "" };
        let test = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        s.push_str(&format!(
            "| {b}{}{b} | {} | {:e} | {} | {} | {} ({}) | {:.4} | {:.4} | {b}{:.4}{b} | {} | {} \
             |\n",
            r.run,
            r.hidden,
            r.lr,
            r.batch_size,
            r.layers,
            r.epochs,
            r.best_epoch,
            r.val_loss,
            r.val_frame_accuracy,
            r.val_macro_accuracy,
            test(r.test_frame_accuracy),
            test(r.test_macro_accuracy)
        ));
    }
    s.push_str(&format!(
        "\nBest configuration (val macro accuracy): {}; the test split is scored for it alone, \
         after the choice.\n",
        report.best_run
    ));
    s
}
