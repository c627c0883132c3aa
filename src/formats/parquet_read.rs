//! Reading pushbox Parquet tables: open a file with only the columns a stage needs, refusing a
//! table that lacks any of them, and fetch columns from its batches with errors that name the
//! file.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow::array::{ArrayRef, RecordBatch};
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};
use parquet::arrow::ProjectionMask;

use crate::error::{Error, Result};

/// What a Parquet file's footer says of it, without reading its data.
pub struct Footer {
    /// The `pushbox` key-value metadata (the provenance JSON that pushbox's writers put in a
    /// table's footer), `None` for a table written without it.
    pub pushbox: Option<String>,
    /// The names of its columns.
    pub columns: Vec<String>,
}

/// Reads the footer of the Parquet file at `path`.
pub fn read_footer(path: &Path) -> Result<Footer> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| Error::Input {
        path: path.to_path_buf(),
        problem: format!("is not a readable Parquet file: {e}"),
    })?;
    Ok(Footer {
        pushbox: pushbox_value(builder.metadata().file_metadata()),
        columns: builder.schema().fields().iter().map(|field| field.name().clone()).collect(),
    })
}

/// The `pushbox` key-value metadata of a file's footer.
pub fn pushbox_value(metadata: &parquet::file::metadata::FileMetaData) -> Option<String> {
    metadata.key_value_metadata()?.iter().find(|kv| kv.key == "pushbox")?.value.clone()
}

/// Batches of the requested columns of one Parquet file.
pub struct ProjectedTable {
    path: PathBuf,
    reader: ParquetRecordBatchReader,
}

impl ProjectedTable {
    /// Opens `path` reading only `columns`; every one must exist.
    pub fn open(path: &Path, columns: &[&str]) -> Result<Self> {
        Self::open_row_groups(path, columns, None)
    }

    /// Like `open`, reading only the given row groups (in that order) when `row_groups` is set.
    pub fn open_row_groups(path: &Path, columns: &[&str], row_groups: Option<Vec<usize>>) -> Result<Self> {
        let input = |problem: String| Error::Input {
            path: path.to_path_buf(),
            problem,
        };
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| input(format!("is not a readable Parquet file: {e}")))?;
        let missing: Vec<&str> = columns
            .iter()
            .copied()
            .filter(|name| builder.schema().field_with_name(name).is_err())
            .collect();
        if !missing.is_empty() {
            return Err(input(format!(
                "lacks the required columns {} (not a pushbox table of the kind expected here?)",
                missing.join(", ")
            )));
        }
        let mask = ProjectionMask::columns(builder.parquet_schema(), columns.iter().copied());
        let mut builder = builder.with_projection(mask);
        if let Some(groups) = row_groups {
            builder = builder.with_row_groups(groups);
        }
        let reader = builder
            .build()
            .map_err(|e| input(format!("cannot be read: {e}")))?;
        Ok(Self {
            path: path.to_path_buf(),
            reader,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// An error about this table.
    pub fn error(&self, problem: impl Into<String>) -> Error {
        Error::Input {
            path: self.path.clone(),
            problem: problem.into(),
        }
    }

    /// A column of a batch read from this table.
    pub fn column<'b>(&self, batch: &'b RecordBatch, name: &str) -> Result<&'b ArrayRef> {
        batch
            .column_by_name(name)
            .ok_or_else(|| self.error(format!("batch lacks the column `{name}`")))
    }

    /// The next batch, or None at the end.
    pub fn next_batch(&mut self) -> Result<Option<RecordBatch>> {
        match self.reader.next() {
            None => Ok(None),
            Some(Ok(batch)) => Ok(Some(batch)),
            Some(Err(e)) => Err(self.error(format!("cannot be read: {e}"))),
        }
    }
}
