//! The model directory `train` writes when a run ends: `weights.safetensors`, `metrics.parquet`
//! and, last, `config.json` (a directory with the card is a complete model), then the checkpoint
//! is removed.

use std::path::Path;

use super::{checkpoint, metrics_parquet, EpochMetrics};
use crate::error::Result;
use crate::model::saved::{ModelCard, PushModel, CARD_FILE, METRICS_FILE, WEIGHTS_FILE};
use crate::output::write_atomic;

/// Writes the model directory `out`: the kept weights with `weights_metadata` in their header,
/// the per-epoch metrics and the card (which records the weights' sha256), each atomically.
pub(super) fn write(
    out: &Path,
    card: &ModelCard,
    weights: &PushModel,
    weights_metadata: &serde_json::Value,
    metrics: &[EpochMetrics],
) -> Result<()> {
    let weights_bytes = weights.safetensors_bytes(weights_metadata)?;
    let mut card = card.clone();
    card.result.weights_sha256 = crate::provenance::sha256_hex(&weights_bytes);
    let card_json = serde_json::to_string_pretty(&card).expect("the model card serializes");
    write_atomic(&out.join(WEIGHTS_FILE), &weights_bytes)?;
    write_atomic(&out.join(METRICS_FILE), &metrics_parquet(metrics, &card_json)?)?;
    write_atomic(&out.join(CARD_FILE), card_json.as_bytes())?;
    checkpoint::remove(out)
}
