//! The model directory `train` writes when a run ends: `weights.safetensors`, `metrics.parquet`
//! and, last, `config.json` (a directory with the card is a complete model), then the checkpoint
//! is removed.

use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, BooleanArray, Float64Array, RecordBatch, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema};

use super::{checkpoint, EpochMetrics, TermLosses};
use crate::config::LossTerm;
use crate::error::{Error, Result};
use crate::model::saved::{ModelCard, PushModel, CARD_FILE, METRICS_FILE, WEIGHTS_FILE};
use crate::output::write_atomic;

/// Writes the model directory `out`: the kept weights with `weights_metadata` in their header,
/// the per-epoch metrics and the card, each atomically.
pub(super) fn write(
    out: &Path,
    card: &ModelCard,
    weights: &PushModel,
    weights_metadata: &serde_json::Value,
    metrics: &[EpochMetrics],
) -> Result<()> {
    let card_json = serde_json::to_string_pretty(card).expect("the model card serializes");
    write_atomic(&out.join(WEIGHTS_FILE), &weights.safetensors_bytes(weights_metadata)?)?;
    write_atomic(&out.join(METRICS_FILE), &metrics_parquet(metrics, &card_json)?)?;
    write_atomic(&out.join(CARD_FILE), card_json.as_bytes())?;
    checkpoint::remove(out)
}

/// metrics.parquet: one row per epoch; loss columns are null for terms not trained.
pub fn metrics_parquet(metrics: &[EpochMetrics], card_json: &str) -> Result<Vec<u8>> {
    let mut fields = vec![Field::new("epoch", DataType::UInt32, false)];
    let mut columns: Vec<ArrayRef> = vec![Arc::new(UInt32Array::from_iter_values(metrics.iter().map(|m| m.epoch)))];
    for (split, pick) in [
        ("train", (|m: &EpochMetrics| m.train) as fn(&EpochMetrics) -> TermLosses),
        ("val", |m: &EpochMetrics| m.validation),
    ] {
        fields.push(Field::new(format!("{split}_loss"), DataType::Float64, false));
        columns.push(Arc::new(Float64Array::from_iter_values(metrics.iter().map(|m| pick(m).total))));
        for term in LossTerm::ALL {
            fields.push(Field::new(format!("{split}_loss_{}", term.name()), DataType::Float64, true));
            columns.push(Arc::new(Float64Array::from_iter(metrics.iter().map(|m| pick(m).term(term)))));
        }
    }
    fields.push(Field::new("learning_rate", DataType::Float64, false));
    columns.push(Arc::new(Float64Array::from_iter_values(metrics.iter().map(|m| m.learning_rate))));
    fields.push(Field::new("train_samples", DataType::UInt64, false));
    columns.push(Arc::new(UInt64Array::from_iter_values(metrics.iter().map(|m| m.train_samples))));
    fields.push(Field::new("seconds", DataType::Float64, false));
    columns.push(Arc::new(Float64Array::from_iter_values(metrics.iter().map(|m| m.seconds))));
    fields.push(Field::new("train_seconds", DataType::Float64, false));
    columns.push(Arc::new(Float64Array::from_iter_values(metrics.iter().map(|m| m.train_seconds))));
    fields.push(Field::new("samples_per_s", DataType::Float64, false));
    columns.push(Arc::new(Float64Array::from_iter_values(metrics.iter().map(|m| m.samples_per_s))));
    fields.push(Field::new("improved", DataType::Boolean, false));
    columns.push(Arc::new(BooleanArray::from_iter(metrics.iter().map(|m| Some(m.improved)))));
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema, columns)
        .map_err(|e| Error::Invalid(format!("cannot build the metrics table: {e}")))?;
    crate::formats::parquet_write::single_batch_parquet(&batch, card_json, "metrics table")
}
