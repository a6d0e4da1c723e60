//! Hyperparameter sweeps of the human branch (the paper's table: LSTM hidden size, learning
//! rate, batch size, LSTM layers; and named variants of any other key, such as the backbone):
//! every combination of the variants and the grid is a run folder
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
//! [[variants]]              # optional: each laid over [base], then crossed with the grid
//! name = "mobilenet_v2"
//! [[variants]]
//! name = "mobilenet_v2 + motion"
//! backbone = { motion_grid = [16, 9] }
//! ```
//!
//! `OUT/sweep.md` opens with the provenance lines (date, commit, machine, command, each data
//! folder's manifest).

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

/// A named overlay of `[base]`: any `train human --config` keys.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Variant {
    pub name: String,
    #[serde(flatten)]
    pub overlay: toml::Table,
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
    /// Laid over `[base]` one at a time; none: `[base]` alone.
    #[serde(default)]
    pub variants: Vec<Variant>,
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
        let mut names = std::collections::BTreeSet::new();
        if let Some(v) = config
            .variants
            .iter()
            .find(|v| !names.insert(v.name.as_str()))
        {
            return Err(TrainError::Config(format!(
                "{}: variants: the name {:?} is used twice",
                path.display(),
                v.name
            )));
        }
        Ok(config)
    }

    /// Every combination, in order (variants slowest, then hidden, lr, batch size; layers
    /// fastest), validated, each with its variant's name.
    pub fn combinations(&self) -> Result<Vec<(Option<String>, HumanConfig)>, TrainError> {
        let bases: Vec<(Option<String>, toml::Table)> = if self.variants.is_empty() {
            vec![(None, self.base.clone())]
        } else {
            self.variants
                .iter()
                .map(|v| {
                    let mut table = self.base.clone();
                    crate::run::config::overlay(&mut table, v.overlay.clone());
                    (Some(v.name.clone()), table)
                })
                .collect()
        };
        let mut out = Vec::new();
        for (name, table) in bases {
            let b = HumanConfig::from_table(table).map_err(|e| match &name {
                None => TrainError::Config(format!("[base]: {e}")),
                Some(n) => TrainError::Config(format!("variant {n:?} (over [base]): {e}")),
            })?;
            for c in self.grid_points(&b)? {
                out.push((name.clone(), c));
            }
        }
        Ok(out)
    }

    /// The grid over one base configuration, in grid order (hidden slowest, layers fastest).
    fn grid_points(&self, b: &HumanConfig) -> Result<Vec<HumanConfig>, TrainError> {
        let or = |v: &Vec<usize>, base: usize| if v.is_empty() { vec![base] } else { v.clone() };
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
    /// The variant's name (absent without `[[variants]]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variant: Option<String>,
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
    /// Date, commit, machine, command and each data folder's manifest.
    #[serde(default)]
    pub provenance: Vec<String>,
}

/// Runs (or continues) the sweep into `out`; `provenance` (date, commit, machine, command)
/// opens its page, followed by the data folders' manifests.
pub fn run_sweep(
    config: &SweepConfig,
    out: &Path,
    provenance: &[String],
    progress: &mut dyn FnMut(Progress),
) -> Result<SweepReport, TrainError> {
    let combos = config.combinations()?;
    std::fs::create_dir_all(out).map_err(|e| super::epochs::run_error(out, e.to_string()))?;
    let mut rows = Vec::new();
    for (i, (variant, c)) in combos.iter().enumerate() {
        let name = format!("run-{:03}", i + 1);
        let run = out.join(&name);
        progress(Progress::Info(format!(
            "sweep {}/{}: {name}: {}hidden {}, lr {:e}, batch {}, layers {}",
            i + 1,
            combos.len(),
            variant.as_ref().map_or(String::new(), |v| format!("{v}, ")),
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
            variant: variant.clone(),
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
    let mut lines = provenance.to_vec();
    lines.extend(super::experiment::data_provenance("sweep", &config.data));
    let report = SweepReport {
        best_run: rows[best].run.clone(),
        best,
        rows,
        provenance: lines,
    };
    crate::run::write_json(out, "sweep.json", &report)?;
    crate::vocab::fsio::write_atomic(&out.join("sweep.md"), markdown(&report).as_bytes())?;
    Ok(report)
}

/// The page as Markdown: the provenance lines, then the table with the best row in bold.
pub fn markdown(report: &SweepReport) -> String {
    let mut s = String::from("# Sweep of the human branch\n\n");
    s.push_str(&super::experiment::provenance_markdown(&report.provenance));
    if !report.provenance.is_empty() {
        s.push('\n');
    }
    let variants = report.rows.iter().any(|r| r.variant.is_some());
    let (head, rule) = if variants {
        ("| variant ", "|---")
    } else {
        ("", "")
    };
    s.push_str(&format!(
        "| run {head}| hidden | lr | batch | layers | epochs (best) | val loss | val frame | val \
         macro | test frame | test macro |\n{rule}|---|---|---|---|---|---|---|---|---|---|---|\n"
    ));
    for (i, r) in report.rows.iter().enumerate() {
        let b = if i == report.best { "**" } else { "" };
        let test = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        let variant = if variants {
            format!("| {} ", r.variant.as_deref().unwrap_or(""))
        } else {
            String::new()
        };
        s.push_str(&format!(
            "| {b}{}{b} {variant}| {} | {:e} | {} | {} | {} ({}) | {:.4} | {:.4} | {b}{:.4}{b} | {} \
             | {} |\n",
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
