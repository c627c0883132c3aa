//! Small Parquet tables (metrics, scenario rows) written whole in memory, with the `pushbox`
//! key-value provenance, ready for an atomic write.

use arrow::array::RecordBatch;

use crate::error::{Error, Result};
use crate::provenance;

/// One record batch as a Parquet file's bytes; `what` names the table in errors.
pub fn single_batch_parquet(batch: &RecordBatch, provenance_json: &str, what: &str) -> Result<Vec<u8>> {
    let properties = parquet::file::properties::WriterProperties::builder()
        .set_created_by(format!("pushbox {}", provenance::VERSION))
        .set_key_value_metadata(Some(vec![parquet::file::metadata::KeyValue::new(
            "pushbox".to_string(),
            provenance_json.to_string(),
        )]))
        .build();
    let mut bytes = Vec::new();
    let mut writer = parquet::arrow::ArrowWriter::try_new(&mut bytes, batch.schema(), Some(properties))
        .map_err(|e| Error::Invalid(format!("cannot write the {what}: {e}")))?;
    writer
        .write(batch)
        .and_then(|_| writer.close().map(|_| ()))
        .map_err(|e| Error::Invalid(format!("cannot write the {what}: {e}")))?;
    Ok(bytes)
}
