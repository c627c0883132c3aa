//! The training metrics contract between `train` and its readers (the report, `inspect`,
//! pyarrow): `metrics.parquet`, one row per epoch, its row type and column names
//! (schemas/README.md, "Model directories").

use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, AsArray, BooleanArray, Float64Array, RecordBatch, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Float64Type, Schema, UInt32Type};
use serde::{Deserialize, Serialize};

use crate::config::LossTerm;
use crate::error::{Error, Result};
use crate::formats::parquet_read::ProjectedTable;

/// Column names of `metrics.parquet`; the loss columns are `{TRAIN|VALIDATION}_loss` (the
/// weighted total) and `{TRAIN|VALIDATION}_loss_{q|qm|m}` (each term, null when not trained).
pub mod column {
    pub const EPOCH: &str = "epoch";
    /// Prefix of the training split's loss columns.
    pub const TRAIN: &str = "train";
    /// Prefix of the validation split's loss columns.
    pub const VALIDATION: &str = "val";
    pub const TRAIN_LOSS: &str = "train_loss";
    pub const VALIDATION_LOSS: &str = "val_loss";
    pub const LEARNING_RATE: &str = "learning_rate";
    pub const TRAIN_SAMPLES: &str = "train_samples";
    pub const SECONDS: &str = "seconds";
    pub const TRAIN_SECONDS: &str = "train_seconds";
    pub const SAMPLES_PER_S: &str = "samples_per_s";
    pub const IMPROVED: &str = "improved";
}

/// Loss terms of one pass; None for terms not trained.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TermLosses {
    /// The weighted sum w1 L_Q + w2 L_Qm + w3 L_M over the trained terms.
    pub total: f64,
    pub q: Option<f64>,
    pub qm: Option<f64>,
    pub m: Option<f64>,
}

impl TermLosses {
    pub fn term(&self, term: LossTerm) -> Option<f64> {
        match term {
            LossTerm::Q => self.q,
            LossTerm::Qm => self.qm,
            LossTerm::M => self.m,
        }
    }

    pub fn term_mut(&mut self, term: LossTerm) -> &mut Option<f64> {
        match term {
            LossTerm::Q => &mut self.q,
            LossTerm::Qm => &mut self.qm,
            LossTerm::M => &mut self.m,
        }
    }
}

/// One row of metrics.parquet.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: u32,
    /// Mean over the epoch's batches of the optimized (kernel) loss terms.
    pub train: TermLosses,
    /// At the performed action only, over the whole validation split.
    pub validation: TermLosses,
    /// The step size of the epoch's last optimizer step.
    pub learning_rate: f64,
    pub train_samples: u64,
    /// Wall time of the epoch, validation included.
    pub seconds: f64,
    /// Wall time of the optimizer steps alone.
    pub train_seconds: f64,
    /// Training throughput: train_samples / train_seconds.
    pub samples_per_s: f64,
    /// This epoch's validation loss is the lowest so far (its weights are the model's).
    pub improved: bool,
}

/// metrics.parquet: one row per epoch; loss columns are null for terms not trained.
pub fn metrics_parquet(metrics: &[EpochMetrics], card_json: &str) -> Result<Vec<u8>> {
    let mut fields = vec![Field::new(column::EPOCH, DataType::UInt32, false)];
    let mut columns: Vec<ArrayRef> = vec![Arc::new(UInt32Array::from_iter_values(metrics.iter().map(|m| m.epoch)))];
    for (split, pick) in [
        (column::TRAIN, (|m: &EpochMetrics| m.train) as fn(&EpochMetrics) -> TermLosses),
        (column::VALIDATION, |m: &EpochMetrics| m.validation),
    ] {
        fields.push(Field::new(format!("{split}_loss"), DataType::Float64, false));
        columns.push(Arc::new(Float64Array::from_iter_values(metrics.iter().map(|m| pick(m).total))));
        for term in LossTerm::ALL {
            fields.push(Field::new(format!("{split}_loss_{}", term.name()), DataType::Float64, true));
            columns.push(Arc::new(Float64Array::from_iter(metrics.iter().map(|m| pick(m).term(term)))));
        }
    }
    fields.push(Field::new(column::LEARNING_RATE, DataType::Float64, false));
    columns.push(Arc::new(Float64Array::from_iter_values(metrics.iter().map(|m| m.learning_rate))));
    fields.push(Field::new(column::TRAIN_SAMPLES, DataType::UInt64, false));
    columns.push(Arc::new(UInt64Array::from_iter_values(metrics.iter().map(|m| m.train_samples))));
    fields.push(Field::new(column::SECONDS, DataType::Float64, false));
    columns.push(Arc::new(Float64Array::from_iter_values(metrics.iter().map(|m| m.seconds))));
    fields.push(Field::new(column::TRAIN_SECONDS, DataType::Float64, false));
    columns.push(Arc::new(Float64Array::from_iter_values(metrics.iter().map(|m| m.train_seconds))));
    fields.push(Field::new(column::SAMPLES_PER_S, DataType::Float64, false));
    columns.push(Arc::new(Float64Array::from_iter_values(metrics.iter().map(|m| m.samples_per_s))));
    fields.push(Field::new(column::IMPROVED, DataType::Boolean, false));
    columns.push(Arc::new(BooleanArray::from_iter(metrics.iter().map(|m| Some(m.improved)))));
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema, columns)
        .map_err(|e| Error::Invalid(format!("cannot build the metrics table: {e}")))?;
    crate::formats::parquet_write::single_batch_parquet(&batch, card_json, "metrics table")
}

/// The learning curve of a `metrics.parquet`: (epoch, training loss, validation loss) per row.
pub fn read_learning_curve(path: &Path) -> Result<Vec<(u32, f64, f64)>> {
    let mut table = ProjectedTable::open(path, &[column::EPOCH, column::TRAIN_LOSS, column::VALIDATION_LOSS])?;
    let mut out = Vec::new();
    while let Some(batch) = table.next_batch()? {
        let epoch = table.column(&batch, column::EPOCH)?.as_primitive_opt::<UInt32Type>().cloned();
        let train = table.column(&batch, column::TRAIN_LOSS)?.as_primitive_opt::<Float64Type>().cloned();
        let val = table.column(&batch, column::VALIDATION_LOSS)?.as_primitive_opt::<Float64Type>().cloned();
        let (Some(epoch), Some(train), Some(val)) = (epoch, train, val) else {
            return Err(table.error("has unexpected column types"));
        };
        for i in 0..epoch.len() {
            out.push((epoch.value(i), train.value(i), val.value(i)));
        }
    }
    Ok(out)
}
