//! The `extract` stage: MCAP episode logs become the offline-RL dataset, `experiences.parquet`
//! (one row per push, with the paper's rewards and change labels), `episodes.parquet` (one row per
//! episode) and `dataset.json`. Files are decoded in parallel and written in episode order,
//! streamed in bounded batches, so memory does not grow with the dataset.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BooleanArray, DictionaryArray, FixedSizeListArray, Float32Array, ListArray, RecordBatch, StringArray,
    UInt16Array, UInt32Array, UInt64Array, UInt8Array,
};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, Schema, SchemaRef, UInt8Type};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::properties::EnabledStatistics;
use parquet::schema::types::ColumnPath;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{WriterProperties, WriterVersion};
use rayon::prelude::*;
use serde::Serialize;

use crate::config::{sha256_hex, Config, LoadedConfig};
use crate::error::{Error, Result};
use crate::formats::episode_read::EpisodeLog;
use crate::formats::proto;
use crate::output::temp_path;
use crate::progress::{progress_bar, worker_pool};
use crate::provenance;
use crate::rewards::RewardModel;

pub const EXPERIENCES: &str = "experiences.parquet";
pub const EPISODES: &str = "episodes.parquet";
pub const DATASET: &str = "dataset.json";
/// Format tag of the three files.
pub const FORMAT: &str = "pushbox.dataset/1";
/// Push sources, in dictionary order (the proto enum's values 1, 2, 3).
pub const SOURCES: [&str; 3] = ["random", "edge", "policy"];
/// The fixed-size heightmap columns, nearly all of the data.
const HEIGHTMAP_COLUMNS: [&str; 2] = ["heightmap", "next_heightmap"];
/// Uncompressed bytes of heightmap data aimed at per row group.
const ROW_GROUP_BYTES: usize = 16 << 20;

#[derive(Debug, Clone)]
pub struct ExtractOptions {
    pub episodes_dir: PathBuf,
    pub out: PathBuf,
    /// Reward parameters override; by default they come from the logs' attached config.
    pub config: Option<LoadedConfig>,
    pub force: bool,
    pub skip_bad: bool,
    pub jobs: Option<usize>,
    pub progress: bool,
}

/// One decoded episode with its rewards, ready to append.
struct EpisodeRows {
    log: EpisodeLog,
    box_u: f64,
    box_v: f64,
    box_side: u8,
    box_width_m: f32,
    box_offset_m: f32,
    rewards: Vec<crate::rewards::TransitionRewards>,
}

/// A file that `--skip-bad` left out.
#[derive(Debug, Clone, Serialize)]
pub struct Skipped {
    pub file: String,
    pub reason: String,
}

/// Table I of the paper for a dataset.
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize, PartialEq)]
pub struct TableI {
    pub pushes: u64,
    pub leading_to_changes: u64,
    pub with_object_on_floor: u64,
    pub with_object_in_box: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct ExtractSummary {
    pub episodes: u64,
    pub pushes: u64,
    pub table_i: TableI,
    pub skipped: Vec<Skipped>,
    pub input_bytes: u64,
    pub heightmap_bytes: u64,
}

/// The columns of experiences.parquet (see schemas/README.md).
pub fn experience_schema(resolution: usize) -> SchemaRef {
    let pixels = (resolution * resolution) as i32;
    let heightmap_field = |name: &str, meaning: &str| {
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        let metadata: BTreeMap<String, String> = [
            ("pushbox.shape".to_string(), format!("[{resolution}, {resolution}]")),
            ("pushbox.layout".to_string(), "row-major; row 0 = y min, columns grow with x".to_string()),
            ("pushbox.unit".to_string(), "m (world z)".to_string()),
            ("pushbox.meaning".to_string(), meaning.to_string()),
        ]
        .into_iter()
        .collect();
        Field::new(name, DataType::FixedSizeList(item, pixels), false).with_metadata(metadata)
    };
    let dictionary = DataType::Dictionary(Box::new(DataType::UInt8), Box::new(DataType::Utf8));
    Arc::new(Schema::new(vec![
        Field::new("index", DataType::UInt64, false),
        Field::new("episode_index", DataType::UInt32, false),
        Field::new("step", DataType::UInt32, false),
        Field::new("is_first", DataType::Boolean, false),
        Field::new("is_last", DataType::Boolean, false),
        Field::new("terminated", DataType::Boolean, false),
        Field::new("truncated", DataType::Boolean, false),
        Field::new("box_u", DataType::Float32, false),
        Field::new("box_v", DataType::Float32, false),
        Field::new("box_side", DataType::UInt8, false),
        Field::new("box_width_m", DataType::Float32, false),
        Field::new("action_rot", DataType::UInt8, false),
        Field::new("action_row", DataType::UInt16, false),
        Field::new("action_col", DataType::UInt16, false),
        Field::new("action_source", dictionary, false),
        heightmap_field("heightmap", "HM1 before the push"),
        heightmap_field("next_heightmap", "HM1 after the push"),
        Field::new("change_pixels", DataType::UInt32, false),
        Field::new("reward_change", DataType::Float32, false),
        Field::new("mean_dist", DataType::Float32, false),
        Field::new("next_mean_dist", DataType::Float32, false),
        Field::new("reward_dist", DataType::Float32, false),
        Field::new("new_in_box", DataType::UInt8, false),
        Field::new("new_on_floor", DataType::UInt8, false),
        Field::new("reward_box", DataType::Float32, false),
        Field::new("reward_push", DataType::Float32, false),
    ]))
}

/// The columns of episodes.parquet.
pub fn episode_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("episode_index", DataType::UInt32, false),
        Field::new("seed", DataType::UInt64, false),
        Field::new("first_index", DataType::UInt64, false),
        Field::new("length", DataType::UInt32, false),
        Field::new("box_side", DataType::UInt8, false),
        Field::new("box_offset_m", DataType::Float32, false),
        Field::new("box_width_m", DataType::Float32, false),
        Field::new("box_u", DataType::Float32, false),
        Field::new("box_v", DataType::Float32, false),
        Field::new(
            "block_shapes",
            DataType::List(Arc::new(Field::new("item", DataType::UInt8, false))),
            false,
        ),
        Field::new("end_reason", DataType::Utf8, false),
        Field::new("n_in_box", DataType::UInt8, false),
        Field::new("n_on_floor", DataType::UInt8, false),
        Field::new("n_left_on_table", DataType::UInt8, false),
        Field::new("source_file", DataType::Utf8, false),
        Field::new("source_sha256", DataType::Utf8, false),
    ]))
}

fn parquet_error(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Output {
        path: path.to_path_buf(),
        problem: format!("writing Parquet failed: {e}"),
    }
}

/// `row_values`: values per row of the widest column (one heightmap's pixels).
fn writer_properties(row_group_rows: usize, row_values: usize, provenance_json: Option<&str>) -> WriterProperties {
    let mut builder = WriterProperties::builder();
    // Heightmaps are nearly all of the data. Dictionary encoding them cost a third of extract's
    // time; byte-stream-split cost a tenth for a 15% smaller file; plain floats under zstd are
    // still smaller than pyarrow's defaults. Per-page min/max statistics of heightmap pixels are
    // of no use to readers.
    for column in HEIGHTMAP_COLUMNS {
        let path = ColumnPath::new(vec![column.to_string(), "list".to_string(), "item".to_string()]);
        builder = builder
            .set_column_dictionary_enabled(path.clone(), false)
            .set_column_encoding(path.clone(), Encoding::PLAIN)
            .set_column_statistics_enabled(path, EnabledStatistics::None);
    }
    builder
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).expect("zstd level 3 exists")))
        // Data page v2 compresses the values straight into the page; v1 first copies levels and
        // values into one buffer and then regrows the output buffer (two extra copies of every
        // page, a tenth of extract's time).
        .set_writer_version(WriterVersion::PARQUET_2_0)
        // A write of one heightmap row fits one mini-batch; with the default 1,024 levels, the
        // column writer scans the row's repetition levels value by value for the record's end.
        .set_write_batch_size(row_values.max(1024))
        .set_max_row_group_row_count(Some(row_group_rows))
        .set_created_by(format!("pushbox {}", provenance::VERSION))
        .set_key_value_metadata(
            provenance_json.map(|json| vec![KeyValue::new("pushbox".to_string(), json.to_string())]),
        )
        .build()
}

/// Lists the `*.mcap` files of a directory in name order.
pub fn list_logs(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let mut add_logs = |dir: &Path, subdirs: Option<&mut Vec<PathBuf>>| -> Result<()> {
        let mut subdirs = subdirs;
        for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
            let path = entry.map_err(|e| Error::io(dir, e))?.path();
            if path.extension().is_some_and(|e| e == "mcap") && path.is_file() {
                files.push(path);
            } else if path.is_dir() {
                if let Some(list) = subdirs.as_mut() {
                    list.push(path);
                }
            }
        }
        Ok(())
    };
    // The logs in DIR and in its immediate subdirectories (the shards of `simulate --shard`).
    let mut subdirs = Vec::new();
    add_logs(dir, Some(&mut subdirs))?;
    for sub in &subdirs {
        add_logs(sub, None)?;
    }
    // Episode order: file names carry the global episode index, whichever shard wrote them.
    files.sort_by(|a, b| a.file_name().cmp(&b.file_name()).then_with(|| a.cmp(b)));
    if files.is_empty() {
        return Err(Error::Input {
            path: dir.to_path_buf(),
            problem: "holds no episode logs (*.mcap)".into(),
        });
    }
    Ok(files)
}

/// The parts of a configuration that must agree across the episodes of one dataset.
fn dataset_key(config: &Config) -> String {
    let mut world = config.world.clone();
    world.box_inner_width_range_m = None;
    format!("{:?}|{:?}", world, config.rewards)
}

fn decode(path: &Path, model: &RewardModel) -> Result<EpisodeRows> {
    let log = EpisodeLog::read(path)?;
    let box_u: f64 = log.meta("box_u")?;
    let box_v: f64 = log.meta("box_v")?;
    let distances: Vec<f32> = (0..log.heightmap_count()).map(|i| model.mean_distance(log.heightmap(i), box_u, box_v)).collect();
    let rewards = log
        .outcomes
        .iter()
        .enumerate()
        .map(|(t, outcome)| {
            model.transition_with_distances(
                log.heightmap(t),
                log.heightmap(t + 1),
                distances[t],
                distances[t + 1],
                outcome.new_in_box,
                outcome.new_on_floor,
            )
        })
        .collect();
    Ok(EpisodeRows {
        box_side: log.meta("box_side")?,
        box_width_m: log.meta("box_inner_width_m")?,
        box_offset_m: log.meta("box_offset_m")?,
        box_u,
        box_v,
        rewards,
        log,
    })
}

/// The rows of one episode as a record batch. The heightmap columns are two overlapping slices
/// of the log's heightmap buffer (maps 0..n and 1..n+1), not copies.
fn experience_batch(schema: &SchemaRef, e: &EpisodeRows, first_index: u64) -> Result<RecordBatch> {
    let rows = e.rewards.len();
    let mut index = Vec::with_capacity(rows);
    let mut episode_index = Vec::with_capacity(rows);
    let mut step = Vec::with_capacity(rows);
    let (mut is_first, mut is_last, mut terminated, mut truncated) = (vec![], vec![], vec![], vec![]);
    let (mut box_u, mut box_v, mut box_side, mut box_width) = (vec![], vec![], vec![], vec![]);
    let (mut rot, mut row, mut col, mut source) = (vec![], vec![], vec![], vec![]);
    let (mut change, mut r_change, mut dist, mut next_dist, mut r_dist) = (vec![], vec![], vec![], vec![], vec![]);
    let (mut in_box, mut on_floor, mut r_box, mut r_push) = (vec![], vec![], vec![], vec![]);
    let mut next = first_index;
    let ep: u32 = e.log.meta("episode_index")?;
    for (t, ((push, outcome), r)) in e.log.pushes.iter().zip(&e.log.outcomes).zip(&e.rewards).enumerate() {
        index.push(next);
        next += 1;
        episode_index.push(ep);
        step.push(t as u32);
        is_first.push(t == 0);
        is_last.push(t + 1 == rows);
        let done = outcome.on_table == 0;
        terminated.push(done);
        truncated.push(t + 1 == rows && !done);
        box_u.push(e.box_u as f32);
        box_v.push(e.box_v as f32);
        box_side.push(e.box_side);
        box_width.push(e.box_width_m);
        rot.push(push.rotation as u8);
        row.push(push.row as u16);
        col.push(push.col as u16);
        source.push(match proto::PushSource::try_from(push.source) {
            Ok(proto::PushSource::Edge) => 1u8,
            Ok(proto::PushSource::Policy) => 2,
            _ => 0,
        });
        change.push(r.change_pixels);
        r_change.push(r.reward_change);
        dist.push(r.mean_dist);
        next_dist.push(r.next_mean_dist);
        r_dist.push(r.reward_dist);
        in_box.push(outcome.new_in_box as u8);
        on_floor.push(outcome.new_on_floor as u8);
        r_box.push(r.reward_box);
        r_push.push(r.reward_push);
    }
    let pixels = match schema.field_with_name("heightmap").map(|f| f.data_type().clone()) {
        Ok(DataType::FixedSizeList(_, n)) => n,
        _ => unreachable!("the experience schema has a fixed-size heightmap"),
    };
    let width = pixels as usize;
    let list = |first_map: usize| -> Result<ArrayRef> {
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        let values = e.log.heightmaps.slice(first_map * width, rows * width);
        Ok(Arc::new(
            FixedSizeListArray::try_new(item, pixels, Arc::new(Float32Array::new(values, None)), None)
                .map_err(|e| Error::Invalid(format!("building a heightmap column: {e}")))?,
        ))
    };
    let sources = DictionaryArray::<UInt8Type>::try_new(
        UInt8Array::from(source),
        Arc::new(StringArray::from(SOURCES.to_vec())),
    )
    .map_err(|e| Error::Invalid(format!("building action_source: {e}")))?;
    let columns: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from(index)),
        Arc::new(UInt32Array::from(episode_index)),
        Arc::new(UInt32Array::from(step)),
        Arc::new(BooleanArray::from(is_first)),
        Arc::new(BooleanArray::from(is_last)),
        Arc::new(BooleanArray::from(terminated)),
        Arc::new(BooleanArray::from(truncated)),
        Arc::new(Float32Array::from(box_u)),
        Arc::new(Float32Array::from(box_v)),
        Arc::new(UInt8Array::from(box_side)),
        Arc::new(Float32Array::from(box_width)),
        Arc::new(UInt8Array::from(rot)),
        Arc::new(UInt16Array::from(row)),
        Arc::new(UInt16Array::from(col)),
        Arc::new(sources),
        list(0)?,
        list(1)?,
        Arc::new(UInt32Array::from(change)),
        Arc::new(Float32Array::from(r_change)),
        Arc::new(Float32Array::from(dist)),
        Arc::new(Float32Array::from(next_dist)),
        Arc::new(Float32Array::from(r_dist)),
        Arc::new(UInt8Array::from(in_box)),
        Arc::new(UInt8Array::from(on_floor)),
        Arc::new(Float32Array::from(r_box)),
        Arc::new(Float32Array::from(r_push)),
    ];
    RecordBatch::try_new(schema.clone(), columns).map_err(|e| Error::Invalid(format!("building a record batch: {e}")))
}

/// One row of episodes.parquet.
struct EpisodeRow {
    episode_index: u32,
    seed: u64,
    first_index: u64,
    length: u32,
    box_side: u8,
    box_offset_m: f32,
    box_width_m: f32,
    box_u: f32,
    box_v: f32,
    block_shapes: Vec<u8>,
    end_reason: String,
    n_in_box: u8,
    n_on_floor: u8,
    n_left_on_table: u8,
    source_file: String,
    source_sha256: String,
}

fn episode_batch(rows: &[EpisodeRow]) -> Result<RecordBatch> {
    let shapes: Vec<u8> = rows.iter().flat_map(|r| r.block_shapes.iter().copied()).collect();
    let offsets = OffsetBuffer::from_lengths(rows.iter().map(|r| r.block_shapes.len()));
    let item = Arc::new(Field::new("item", DataType::UInt8, false));
    let block_shapes = ListArray::try_new(item, offsets, Arc::new(UInt8Array::from(shapes)), None)
        .map_err(|e| Error::Invalid(format!("building block_shapes: {e}")))?;
    let columns: Vec<ArrayRef> = vec![
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.episode_index))),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.seed))),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.first_index))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.length))),
        Arc::new(UInt8Array::from_iter_values(rows.iter().map(|r| r.box_side))),
        Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.box_offset_m))),
        Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.box_width_m))),
        Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.box_u))),
        Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.box_v))),
        Arc::new(block_shapes),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.end_reason.as_str()))),
        Arc::new(UInt8Array::from_iter_values(rows.iter().map(|r| r.n_in_box))),
        Arc::new(UInt8Array::from_iter_values(rows.iter().map(|r| r.n_on_floor))),
        Arc::new(UInt8Array::from_iter_values(rows.iter().map(|r| r.n_left_on_table))),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.source_file.as_str()))),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.source_sha256.as_str()))),
    ];
    RecordBatch::try_new(episode_schema(), columns).map_err(|e| Error::Invalid(format!("building episodes: {e}")))
}

/// A Parquet writer that encodes the columns of each row group in parallel (rayon), appending
/// the chunks in column order: the bytes are those of a serial writer, in a fraction of the
/// time (the two heightmap columns are nearly all of the work).
struct ParallelWriter {
    writer: parquet::file::writer::SerializedFileWriter<File>,
    factory: parquet::arrow::arrow_writer::ArrowRowGroupWriterFactory,
    schema: SchemaRef,
    row_group_rows: usize,
    /// Rows not yet making a full row group.
    pending: Vec<RecordBatch>,
    pending_rows: usize,
    row_groups: usize,
}

impl ParallelWriter {
    fn new(file: File, schema: &SchemaRef, properties: WriterProperties, row_group_rows: usize) -> parquet::errors::Result<Self> {
        // ArrowWriter converts the schema and embeds it (ARROW:schema) so readers restore the
        // fixed-size lists and dictionaries; its lower-level parts then write in parallel.
        let (writer, factory) = ArrowWriter::try_new(file, schema.clone(), Some(properties))?.into_serialized_writer()?;
        Ok(Self {
            writer,
            factory,
            schema: schema.clone(),
            row_group_rows,
            pending: Vec::new(),
            pending_rows: 0,
            row_groups: 0,
        })
    }

    /// Queues a batch; whole batches make up row groups of at least `row_group_rows` rows (one
    /// episode's batch is never split), so no rows are copied to assemble a row group.
    fn write(&mut self, batch: RecordBatch) -> parquet::errors::Result<()> {
        self.pending_rows += batch.num_rows();
        self.pending.push(batch);
        if self.pending_rows >= self.row_group_rows {
            self.write_row_group()?;
        }
        Ok(())
    }

    fn write_row_group(&mut self) -> parquet::errors::Result<()> {
        let batches = std::mem::take(&mut self.pending);
        self.pending_rows = 0;
        let writers = self.factory.create_column_writers(self.row_groups)?;
        self.row_groups += 1;
        // Every column of ours is one leaf: column i is encoded by writer i, batch after batch.
        let fields: Vec<_> = self.schema.fields().iter().cloned().collect();
        let schema_descr = self.writer.schema_descr();
        let properties = self.writer.properties();
        let chunks: Vec<parquet::errors::Result<EncodedChunk>> = writers
            .into_par_iter()
            .enumerate()
            .map(|(i, mut writer)| {
                if HEIGHTMAP_COLUMNS.contains(&fields[i].name().as_str()) {
                    return encode_fixed_size_floats(schema_descr.column(i), properties.clone(), &batches, i);
                }
                for batch in &batches {
                    for leaf in parquet::arrow::arrow_writer::compute_leaves(&fields[i], batch.column(i))? {
                        writer.write(&leaf)?;
                    }
                }
                Ok(EncodedChunk::Arrow(writer.close()?))
            })
            .collect();
        let mut row_group = self.writer.next_row_group()?;
        for chunk in chunks {
            match chunk? {
                EncodedChunk::Arrow(chunk) => chunk.append_to_row_group(&mut row_group)?,
                EncodedChunk::Raw(bytes, close) => row_group.append_column(&bytes, close)?,
            }
        }
        row_group.close()?;
        Ok(())
    }

    fn close(mut self, provenance: KeyValue) -> parquet::errors::Result<()> {
        if self.pending_rows > 0 {
            self.write_row_group()?;
        }
        self.writer.append_key_value_metadata(provenance);
        self.writer.close()?;
        Ok(())
    }
}

/// One column chunk of a row group, encoded and waiting to be appended in column order.
enum EncodedChunk {
    Arrow(parquet::arrow::arrow_writer::ArrowColumnChunk),
    Raw(bytes::Bytes, parquet::column::writer::ColumnCloseResult),
}

/// Encodes a column of non-null fixed-size float lists (a heightmap) with Parquet's column
/// writer directly. The Arrow path computes repetition and definition levels and gathers values
/// one by one; for fixed-size lists every row has the same levels, so one row's levels serve all
/// rows and the values go in as contiguous slices. That path was about a third of extract's
/// time. The chunk is the same Parquet data: required list of required floats, same encoding and
/// compression settings.
fn encode_fixed_size_floats(
    descr: parquet::schema::types::ColumnDescPtr,
    properties: parquet::file::properties::WriterPropertiesPtr,
    batches: &[RecordBatch],
    column: usize,
) -> parquet::errors::Result<EncodedChunk> {
    use arrow::array::{Array, AsArray};
    use arrow::datatypes::Float32Type;
    use parquet::data_type::FloatType;
    let (max_def, max_rep) = (descr.max_def_level(), descr.max_rep_level());
    let mut sink = parquet::file::writer::TrackedWrite::new(Vec::new());
    let close = {
        let page_writer = parquet::file::writer::SerializedPageWriter::new(&mut sink);
        let mut writer = parquet::column::writer::get_typed_column_writer::<FloatType>(
            parquet::column::writer::get_column_writer(descr, properties, Box::new(page_writer)),
        );
        let (mut def_levels, mut rep_levels) = (Vec::new(), Vec::new());
        for batch in batches {
            let list = batch.column(column).as_fixed_size_list_opt().ok_or_else(|| {
                parquet::errors::ParquetError::General(format!("column {column} is not a fixed-size list"))
            })?;
            let width = list.value_length() as usize;
            if def_levels.len() != width {
                def_levels = vec![max_def; width];
                rep_levels = vec![max_rep; width];
                if let Some(first) = rep_levels.first_mut() {
                    *first = 0;
                }
            }
            let values = list.values().as_primitive::<Float32Type>().values();
            for row in 0..list.len() {
                let start = list.value_offset_at(row);
                writer.write_batch(&values[start..start + width], Some(&def_levels), Some(&rep_levels))?;
            }
        }
        writer.close()?
    };
    Ok(EncodedChunk::Raw(bytes::Bytes::from(sink.into_inner()?), close))
}

/// Removes temporary outputs if the stage fails before renaming them.
struct TempFiles(Vec<PathBuf>);

impl Drop for TempFiles {
    fn drop(&mut self) {
        for path in &self.0 {
            let _ = std::fs::remove_file(path);
        }
    }
}

/// Runs the whole stage.
pub fn run(options: &ExtractOptions) -> Result<ExtractSummary> {
    let files = list_logs(&options.episodes_dir)?;
    let outputs = [EXPERIENCES, EPISODES, DATASET].map(|name| options.out.join(name));
    std::fs::create_dir_all(&options.out).map_err(|e| Error::io(&options.out, e))?;
    for path in &outputs {
        let stale = temp_path(path);
        if stale.exists() {
            std::fs::remove_file(&stale).map_err(|e| Error::io(&stale, e))?;
        }
        if path.exists() && !options.force {
            return Err(Error::Output {
                path: path.clone(),
                problem: "exists; pass --force to replace it".into(),
            });
        }
    }

    // The reference configuration: --config, or the first readable log's attached config.
    let mut skipped = Vec::new();
    let (config, config_origin) = match &options.config {
        Some(loaded) => (loaded.config.clone(), loaded.path.display().to_string()),
        None => {
            let mut found = None;
            for path in &files {
                match EpisodeLog::read(path).and_then(|log| attached_config(&log)) {
                    Ok(config) => {
                        found = Some((config, format!("{} (attached config.toml)", path.file_name().map(|n| n.to_string_lossy()).unwrap_or_default())));
                        break;
                    }
                    Err(e) if options.skip_bad => {
                        tracing::warn!("skipping {}: {e}", path.display());
                    }
                    Err(e) => return Err(e),
                }
            }
            found.ok_or_else(|| Error::Input {
                path: options.episodes_dir.clone(),
                problem: "holds no readable episode log".into(),
            })?
        }
    };
    let model = RewardModel::new(&config.rewards, &config.world);
    let resolution = config.world.heightmap_resolution as usize;
    let key = dataset_key(&config);
    let schema = experience_schema(resolution);
    let row_bytes = resolution * resolution * 8;
    let row_group_rows = (ROW_GROUP_BYTES / row_bytes).clamp(64, 1 << 16);

    let inputs: Vec<(String, PathBuf)> = files
        .iter()
        .map(|p| (p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(), p.clone()))
        .collect();
    let pool = worker_pool(options.jobs)?;
    let batch_files = 2 * pool.current_num_threads().max(1);
    let progress = progress_bar("extract", "logs", files.len() as u64, options.progress);

    let mut guard = TempFiles(outputs.iter().map(|p| temp_path(p)).collect());
    let experiences_tmp = temp_path(&outputs[0]);
    let file = File::create(&experiences_tmp).map_err(|e| Error::io(&experiences_tmp, e))?;
    // Provenance needs every input's hash, known only at the end; Parquet writes key-value
    // metadata with the footer, so it is appended just before closing.
    let mut writer = ParallelWriter::new(file, &schema, writer_properties(row_group_rows, resolution * resolution, None), row_group_rows)
        .map_err(|e| parquet_error(&experiences_tmp, e))?;
    let mut episode_rows: Vec<EpisodeRow> = Vec::new();
    let mut used_inputs: Vec<(String, String, u32, u64)> = Vec::new();
    let mut table_i = TableI::default();
    let (mut next_index, mut input_bytes, mut last_episode) = (0u64, 0u64, None::<(u32, String)>);

    let chunks: Vec<&[(String, PathBuf)]> = inputs.chunks(batch_files).collect();
    let decode_chunk =
        |chunk: &[(String, PathBuf)]| -> Vec<Result<EpisodeRows>> { chunk.par_iter().map(|(_, path)| decode(path, &model)).collect() };
    let mut decoded_next = pool.install(|| chunks.first().map(|c| decode_chunk(c)).unwrap_or_default());
    for (chunk_index, chunk) in chunks.iter().enumerate() {
        let decoded = std::mem::take(&mut decoded_next);
        let mut good = Vec::with_capacity(decoded.len());
        for ((name, path), result) in chunk.iter().zip(decoded) {
            progress.inc(1);
            let checked = result.and_then(|rows| {
                if rows.log.resolution != resolution {
                    return Err(Error::Input {
                        path: path.clone(),
                        problem: format!(
                            "has {0} x {0} heightmaps but the dataset is {resolution} x {resolution} (logs of two resolutions are mixed)",
                            rows.log.resolution
                        ),
                    });
                }
                let attached = attached_config(&rows.log)?;
                if options.config.is_none() && dataset_key(&attached) != key {
                    return Err(Error::Input {
                        path: path.clone(),
                        problem: format!("was simulated with another world or reward configuration than {config_origin}"),
                    });
                }
                Ok(rows)
            });
            match checked {
                Ok(rows) => good.push((name.clone(), rows)),
                Err(e) if options.skip_bad => {
                    tracing::warn!("skipping {}: {e}", path.display());
                    skipped.push(Skipped {
                        file: name.clone(),
                        reason: e.to_string(),
                    });
                }
                Err(e) => return Err(e),
            }
        }
        for (name, rows) in &good {
            let ep: u32 = rows.log.meta("episode_index")?;
            if let Some((last, last_name)) = &last_episode {
                if ep <= *last {
                    return Err(Error::Input {
                        path: rows.log.path.clone(),
                        problem: format!("has episode index {ep}, not after {last} of {last_name}: duplicate or out-of-order episodes"),
                    });
                }
            }
            last_episode = Some((ep, name.clone()));
            let n = rows.rewards.len() as u64;
            table_i.pushes += n;
            table_i.leading_to_changes += rows.rewards.iter().filter(|r| r.reward_change > 0.0).count() as u64;
            table_i.with_object_on_floor += rows.log.outcomes.iter().filter(|o| o.new_on_floor > 0).count() as u64;
            table_i.with_object_in_box += rows.log.outcomes.iter().filter(|o| o.new_in_box > 0).count() as u64;
            input_bytes += rows.log.bytes;
            episode_rows.push(EpisodeRow {
                episode_index: ep,
                seed: rows.log.meta("seed")?,
                first_index: table_i.pushes - n,
                length: n as u32,
                box_side: rows.box_side,
                box_offset_m: rows.box_offset_m,
                box_width_m: rows.box_width_m,
                box_u: rows.box_u as f32,
                box_v: rows.box_v as f32,
                block_shapes: rows
                    .log
                    .meta::<String>("block_shapes")?
                    .split(',')
                    .filter(|s| !s.is_empty())
                    .map(|s| s.parse::<u8>().unwrap_or(u8::MAX))
                    .collect(),
                end_reason: rows.log.meta("end_reason")?,
                n_in_box: rows.log.meta("n_in_box")?,
                n_on_floor: rows.log.meta("n_on_floor")?,
                n_left_on_table: rows.log.meta("n_left_on_table")?,
                source_file: name.clone(),
                source_sha256: rows.log.sha256.clone(),
            });
            used_inputs.push((name.clone(), rows.log.sha256.clone(), ep, rows.log.meta("seed")?));
        }
        // One record batch per episode, built in parallel; their global indices follow in order.
        let mut firsts = Vec::with_capacity(good.len());
        for (_, rows) in &good {
            firsts.push(next_index);
            next_index += rows.rewards.len() as u64;
        }
        let batches: Vec<Result<RecordBatch>> = pool.install(|| {
            good.par_iter()
                .zip(firsts.par_iter())
                .filter(|((_, rows), _)| !rows.rewards.is_empty())
                .map(|((_, rows), &first)| experience_batch(&schema, rows, first))
                .collect()
        });
        // Writing this chunk's rows overlaps decoding the next chunk's logs: alternating the two
        // phases left a core idle for much of each (the heightmap columns are two tasks).
        let following = chunks.get(chunk_index + 1);
        let (written, next) = pool.install(|| {
            rayon::join(
                || -> Result<()> {
                    for batch in batches {
                        writer.write(batch?).map_err(|e| parquet_error(&experiences_tmp, e))?;
                    }
                    Ok(())
                },
                || following.map(|c| decode_chunk(c)).unwrap_or_default(),
            )
        });
        written?;
        decoded_next = next;
        progress.set_message(format!("{next_index} pushes"));
    }
    progress.finish_and_clear();
    if used_inputs.is_empty() {
        return Err(Error::Input {
            path: options.episodes_dir.clone(),
            problem: "no episode log could be used".into(),
        });
    }

    let config_sha = sha256_hex(config.to_toml().as_bytes());
    let provenance = Provenance {
        format: FORMAT,
        pushbox_version: provenance::VERSION,
        git_revision: provenance::git_revision(),
        config_source: config_origin.clone(),
        config_sha256: config_sha.clone(),
        rewards: RewardsRecord::new(&model),
        inputs: used_inputs
            .iter()
            .map(|(file, sha256, episode_index, seed)| InputRecord {
                file: file.clone(),
                sha256: sha256.clone(),
                episode_index: *episode_index,
                seed: *seed,
            })
            .collect(),
        skipped: skipped.clone(),
    };
    let provenance_json = serde_json::to_string(&provenance).expect("provenance serializes");
    pool.install(|| writer.close(KeyValue::new("pushbox".to_string(), provenance_json.clone())))
        .map_err(|e| parquet_error(&experiences_tmp, e))?;

    let episodes_tmp = temp_path(&outputs[1]);
    {
        let file = File::create(&episodes_tmp).map_err(|e| Error::io(&episodes_tmp, e))?;
        let mut writer = ArrowWriter::try_new(file, episode_schema(), Some(writer_properties(1 << 16, 1, Some(&provenance_json))))
            .map_err(|e| parquet_error(&episodes_tmp, e))?;
        writer
            .write(&episode_batch(&episode_rows)?)
            .map_err(|e| parquet_error(&episodes_tmp, e))?;
        writer.close().map_err(|e| parquet_error(&episodes_tmp, e))?;
    }

    let heightmap_bytes = table_i.pushes * row_bytes as u64;
    let info = DatasetInfo {
        format: FORMAT,
        pushbox_version: provenance::VERSION,
        git_revision: provenance::git_revision(),
        resolution,
        pixel_size_m: model.frame().pixel_m(),
        workspace_side_m: config.world.workspace_side_m,
        table_side_m: config.world.table_side_m,
        table_height_m: config.world.table_height_m,
        hm2_box_height_m: config.world.hm2_box_height_m,
        rewards: RewardsRecord::new(&model),
        total_episodes: episode_rows.len() as u64,
        total_pushes: table_i.pushes,
        table_i: table_i.clone(),
        files: DatasetFiles {
            experiences: EXPERIENCES,
            episodes: EPISODES,
        },
        columns: schema
            .fields()
            .iter()
            .map(|f| ColumnRecord {
                name: f.name().clone(),
                r#type: format!("{}", f.data_type()),
                shape: matches!(f.data_type(), DataType::FixedSizeList(..)).then(|| vec![resolution, resolution]),
            })
            .collect(),
        provenance,
    };
    let dataset_tmp = temp_path(&outputs[2]);
    std::fs::write(&dataset_tmp, serde_json::to_vec_pretty(&info).expect("dataset info serializes"))
        .map_err(|e| Error::io(&dataset_tmp, e))?;
    for path in &outputs {
        std::fs::rename(temp_path(path), path).map_err(|e| Error::io(path, e))?;
    }
    guard.0.clear();
    Ok(ExtractSummary {
        episodes: episode_rows.len() as u64,
        pushes: table_i.pushes,
        table_i,
        skipped,
        input_bytes,
        heightmap_bytes,
    })
}

fn attached_config(log: &EpisodeLog) -> Result<Config> {
    let config: Config = toml::from_str(&log.config_toml).map_err(|e| Error::Input {
        path: log.path.clone(),
        problem: format!("its attached config.toml does not parse: {}", e.message()),
    })?;
    Ok(config)
}

#[derive(Debug, Clone, Serialize)]
struct InputRecord {
    file: String,
    sha256: String,
    episode_index: u32,
    /// The scenario seed: `evaluate` refuses scenarios a model was trained on.
    seed: u64,
}

#[derive(Debug, Clone, Serialize)]
struct RewardsRecord {
    change_threshold_m: f64,
    tau_mask_px_224: f64,
    tau_mask_px: f64,
    object_threshold_m: f64,
    distance_unit_m: f64,
    box_reward: f64,
}

impl RewardsRecord {
    fn new(model: &RewardModel) -> Self {
        let c = &model.config;
        Self {
            change_threshold_m: c.change_threshold_m,
            tau_mask_px_224: c.tau_mask_px_224,
            tau_mask_px: model.tau_mask,
            object_threshold_m: c.object_threshold_m,
            distance_unit_m: c.distance_unit_m,
            box_reward: c.box_reward,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
struct Provenance {
    format: &'static str,
    pushbox_version: &'static str,
    git_revision: &'static str,
    config_source: String,
    config_sha256: String,
    rewards: RewardsRecord,
    inputs: Vec<InputRecord>,
    skipped: Vec<Skipped>,
}

#[derive(Debug, Clone, Serialize)]
struct ColumnRecord {
    name: String,
    r#type: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    shape: Option<Vec<usize>>,
}

#[derive(Debug, Clone, Serialize)]
struct DatasetFiles {
    experiences: &'static str,
    episodes: &'static str,
}

#[derive(Debug, Clone, Serialize)]
struct DatasetInfo {
    format: &'static str,
    pushbox_version: &'static str,
    git_revision: &'static str,
    resolution: usize,
    pixel_size_m: f64,
    workspace_side_m: f64,
    table_side_m: f64,
    table_height_m: f64,
    hm2_box_height_m: f64,
    rewards: RewardsRecord,
    total_episodes: u64,
    total_pushes: u64,
    table_i: TableI,
    files: DatasetFiles,
    columns: Vec<ColumnRecord>,
    provenance: Provenance,
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Array, AsArray};
    use arrow::datatypes::Float32Type;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

    fn heightmap_batch(schema: &SchemaRef, rows: usize, width: usize, seed: usize) -> RecordBatch {
        let values: Vec<f32> = (0..rows * width).map(|i| ((i * 7 + seed * 13) % 101) as f32 * 0.01).collect();
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        let list = FixedSizeListArray::try_new(item, width as i32, Arc::new(Float32Array::from(values)), None).unwrap();
        let ids = UInt32Array::from_iter_values((0..rows as u32).map(|r| r + 1000 * seed as u32));
        RecordBatch::try_new(schema.clone(), vec![Arc::new(ids), Arc::new(list)]).unwrap()
    }

    /// The direct column writer must give what the Arrow writer gives: same values, across
    /// several batches per row group, several row groups and several pages per chunk.
    #[test]
    fn fixed_size_heightmap_columns_read_back_as_written() {
        let width = 300;
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        let schema: SchemaRef = Arc::new(Schema::new(vec![
            Field::new("id", DataType::UInt32, false),
            Field::new("heightmap", DataType::FixedSizeList(item, width as i32), false),
        ]));
        let batches: Vec<RecordBatch> = [3, 1, 4, 1, 5].iter().enumerate().map(|(i, &rows)| heightmap_batch(&schema, rows, width, i)).collect();
        let dir = std::env::temp_dir().join(format!("pushbox-extract-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("direct.parquet");
        let properties = WriterProperties::builder()
            .set_writer_version(WriterVersion::PARQUET_2_0)
            .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).unwrap()))
            .set_data_page_size_limit(2000)
            .build();
        let mut writer = ParallelWriter::new(File::create(&path).unwrap(), &schema, properties, 4).unwrap();
        for batch in &batches {
            writer.write(batch.clone()).unwrap();
        }
        writer.close(KeyValue::new("k".to_string(), "v".to_string())).unwrap();

        let reader = ParquetRecordBatchReaderBuilder::try_new(File::open(&path).unwrap()).unwrap();
        let metadata = reader.metadata().clone();
        assert!(metadata.num_row_groups() >= 3, "{} row groups", metadata.num_row_groups());
        let read: Vec<RecordBatch> = reader.build().unwrap().map(|b| b.unwrap()).collect();
        let read = arrow::compute::concat_batches(&read[0].schema(), &read).unwrap();
        let written = arrow::compute::concat_batches(&schema, &batches).unwrap();
        assert_eq!(read.schema().field(1), written.schema().field(1));
        assert_eq!(read.num_rows(), 14);
        let (got, want) = (read.column(1).as_fixed_size_list(), written.column(1).as_fixed_size_list());
        for row in 0..want.len() {
            assert_eq!(
                got.value(row).as_primitive::<Float32Type>().values(),
                want.value(row).as_primitive::<Float32Type>().values(),
                "row {row}"
            );
        }
        assert_eq!(read.column(0).as_ref(), written.column(0).as_ref());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
