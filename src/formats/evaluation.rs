//! The evaluation contract between `evaluate` and `report`: file names and the typed
//! `summary.json`, written and read by the same structs, so a renamed or missing field is a
//! compile error or a clear refusal rather than a silent gap (schemas/README.md, "Evaluation").

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::config::{Encoding, LossTerm, Variant};
use crate::error::{Error, Result};

pub const SCENARIOS_FILE: &str = "scenarios.parquet";
pub const SUMMARY_FILE: &str = "summary.json";
pub const ROLLOUTS_DIR: &str = "rollouts";
/// Format tag of `summary.json`; a summary with another tag is refused by its readers.
pub const SUMMARY_FORMAT: &str = "pushbox.evaluation/1";

/// Mean, share of the five blocks, and their bootstrap 95% intervals.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metric {
    pub mean: f64,
    pub ci95: [f64; 2],
    /// mean / blocks per scenario, in percent (not for N_Act).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub percent: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub percent_ci95: Option<[f64; 2]>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub n_obj_b: Metric,
    pub n_obj_g: Metric,
    pub n_obj_t: Metric,
    pub n_act: Metric,
}

impl Metrics {
    /// The metric of a column name of `scenarios.parquet` (`n_obj_b`, ...).
    pub fn get(&self, name: &str) -> Option<&Metric> {
        match name {
            "n_obj_b" => Some(&self.n_obj_b),
            "n_obj_g" => Some(&self.n_obj_g),
            "n_obj_t" => Some(&self.n_obj_t),
            "n_act" => Some(&self.n_act),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    pub wall_seconds: f64,
    pub pushes: u64,
    /// Summed over scenarios (they run in parallel): time choosing pushes (network inference for
    /// a model) and time simulating them.
    pub policy_seconds: f64,
    pub simulation_seconds: f64,
    pub pushes_per_s: f64,
    pub policy_ms_per_push: f64,
    /// Pushes simulated on snapshots of the world per push performed (the greedy oracle's cost;
    /// absent for policies that simulate none). Its seconds are in `policy_seconds`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub candidate_pushes_per_state: Option<f64>,
    pub simulation_ms_per_push: f64,
    /// Where the network ran (`cpu`, `cuda:N`; `none` for a baseline).
    pub device: String,
}

/// The stop rules and the interval settings of an evaluation. Fields in alphabetical order: the
/// JSON keeps the order that earlier summaries were written in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluationRules {
    pub avoid_failed_repeats: bool,
    pub bootstrap_samples: u32,
    /// `evaluate.failed_push_reach_m` and `_rotations` when set (absent: the failed push
    /// itself only, as summaries without them were evaluated).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failed_push_reach_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failed_push_reach_rotations: Option<u32>,
    pub max_pushes: u32,
    pub no_change_limit: u32,
    /// `evaluate.symmetry_views` when set (absent: the state alone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub symmetry_views: Option<u32>,
}

/// Which model an evaluation ran, and its provenance. Fields in alphabetical order, as above.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelIdentity {
    pub best_epoch: u32,
    pub config_json_sha256: String,
    pub data_path: PathBuf,
    pub data_sha256: String,
    /// The model directory as evaluate was given it (relative to evaluate's working directory).
    pub dir: PathBuf,
    /// The model directory relative to this summary's own directory: what readers resolve, so
    /// that the summary names its model wherever it is read from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dir_from_summary: Option<PathBuf>,
    pub encoding: Encoding,
    #[serde(with = "crate::config::kernel_sigma")]
    pub kernel_sigma_px_224: Option<f64>,
    pub losses: Vec<LossTerm>,
    pub resolution: usize,
    pub train_seed: u64,
    pub variant: Variant,
    pub weights_sha256: String,
}

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluationSummary {
    pub format: String,
    pub pushbox_version: String,
    pub git_revision: String,
    /// `model`, or the baseline's name (`random`, `edge`, `toward-box`).
    pub policy: String,
    /// The model's identity and provenance (None for baselines).
    pub model: Option<ModelIdentity>,
    pub config_file: PathBuf,
    pub config_file_sha256: String,
    pub seed: u64,
    pub scenarios: u32,
    pub blocks_per_scenario: u32,
    pub rules: EvaluationRules,
    pub metrics: Metrics,
    pub end_reasons: BTreeMap<String, u32>,
    /// Scenarios stopped by the safety cap (`evaluate.max_pushes`).
    pub push_cap_hits: u32,
    pub settle_cap_hits: u32,
    pub recorded: Vec<String>,
    pub timing: Timing,
}

impl EvaluationSummary {
    /// Reads an evaluation directory's `summary.json`, refusing another format or a field that is
    /// missing or of the wrong type, with the file and the field named.
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(SUMMARY_FILE);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        let input_error = |problem: String| Error::Input { path: path.clone(), problem };
        let value: serde_json::Value =
            serde_json::from_slice(&bytes).map_err(|e| input_error(format!("is not valid JSON: {e}")))?;
        match value.get("format").and_then(|f| f.as_str()) {
            Some(SUMMARY_FORMAT) => {}
            Some(other) => {
                return Err(input_error(format!(
                    "has format \"{other}\"; this pushbox reads \"{SUMMARY_FORMAT}\" (rerun evaluate with this version)"
                )))
            }
            None => return Err(input_error(format!("has no \"format\" field; expected \"{SUMMARY_FORMAT}\""))),
        }
        let summary: Self = serde_json::from_value(value).map_err(|e| input_error(format!("is not an evaluation summary: {e}")))?;
        // Numbers a report would print as results must be ones an evaluation can give.
        let blocks = summary.blocks_per_scenario as f64;
        let m = &summary.metrics;
        for (name, metric, most) in [
            ("n_obj_b", &m.n_obj_b, blocks),
            ("n_obj_g", &m.n_obj_g, blocks),
            ("n_obj_t", &m.n_obj_t, blocks),
            ("n_act", &m.n_act, f64::INFINITY),
        ] {
            let [low, high] = metric.ci95;
            let within = |v: f64| v.is_finite() && (0.0..=most).contains(&v);
            if !(within(metric.mean) && within(low) && within(high) && low <= metric.mean + 1e-9 && metric.mean <= high + 1e-9) {
                return Err(input_error(format!(
                    "metrics.{name} is mean {} with interval [{low}, {high}]: expected finite counts{} with the mean \
                     inside its interval",
                    metric.mean,
                    if most.is_finite() { format!(" between 0 and {most}") } else { " of at least 0".into() }
                )));
            }
        }
        Ok(summary)
    }

    /// Whether a learned model (not a baseline) was evaluated.
    pub fn is_model(&self) -> bool {
        self.policy == "model"
    }

    /// One line in the layout of the paper's Table II.
    pub fn table_row(&self) -> String {
        let m = &self.metrics;
        let cell = |x: &Metric| format!("{:.2} ({:.0}%) [{:.2}, {:.2}]", x.mean, x.percent.unwrap_or(0.0), x.ci95[0], x.ci95[1]);
        format!(
            "{:<12} N_ObjB {}  N_ObjG {}  N_ObjT {}  N_Act {:.1} [{:.1}, {:.1}]",
            self.policy,
            cell(&m.n_obj_b),
            cell(&m.n_obj_g),
            cell(&m.n_obj_t),
            m.n_act.mean,
            m.n_act.ci95[0],
            m.n_act.ci95[1]
        )
    }
}
