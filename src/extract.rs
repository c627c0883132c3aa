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

/// Properties of both Parquet files. The heightmap columns are written by [`encode_float_rows`],
/// which takes the compression, page size and offset index settings from here.
fn writer_properties(row_group_rows: usize, provenance_json: Option<&str>) -> WriterProperties {
    WriterProperties::builder()
        // Level 1, pyarrow's default: level 3 made the experience table 2% smaller and extract
        // 1.2x slower at 224 px (zstd is most of what is left of its time).
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(1).expect("zstd level 1 exists")))
        // Data page v2 compresses the values straight into the page; v1 first copies levels and
        // values into one buffer and then regrows the output buffer.
        .set_writer_version(WriterVersion::PARQUET_2_0)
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
    let width = e.log.pixels();
    let list = |first_map: usize| -> Result<ArrayRef> {
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        let values = e.log.heightmaps.slice(first_map * width, rows * width);
        Ok(Arc::new(
            FixedSizeListArray::try_new(item, width as i32, Arc::new(Float32Array::new(values, None)), None)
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
        let float_rows: Vec<usize> = (0..fields.len()).filter(|&i| is_float_rows(&fields[i])).collect();
        let schema_descr = self.writer.schema_descr();
        let properties = self.writer.properties();
        let (arrow_chunks, float_chunks) = rayon::join(
            || {
                writers
                    .into_par_iter()
                    .enumerate()
                    .filter(|(i, _)| !float_rows.contains(i))
                    .map(|(i, mut writer)| {
                        for batch in &batches {
                            for leaf in parquet::arrow::arrow_writer::compute_leaves(&fields[i], batch.column(i))? {
                                writer.write(&leaf)?;
                            }
                        }
                        Ok((i, EncodedChunk::Arrow(writer.close()?)))
                    })
                    .collect::<parquet::errors::Result<Vec<_>>>()
            },
            || encode_float_rows(schema_descr, properties, &batches, &float_rows),
        );
        let mut chunks = arrow_chunks?;
        chunks.extend(float_chunks?);
        chunks.sort_by_key(|(i, _)| *i);
        let mut row_group = self.writer.next_row_group()?;
        for (_, chunk) in chunks {
            match chunk {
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

/// Whether a field is a non-null fixed-size list of non-null floats (a heightmap column); those
/// are written by [`encode_float_rows`] rather than the Arrow column writer.
fn is_float_rows(field: &Field) -> bool {
    !field.is_nullable()
        && matches!(field.data_type(), DataType::FixedSizeList(item, _) if item.data_type() == &DataType::Float32 && !item.is_nullable())
}

/// The shape of one row's data page; rows of columns with the same shape can share pages.
#[derive(PartialEq)]
struct RowPageShape {
    width: usize,
    max_def: i16,
    max_rep: i16,
    zstd_level: Option<i32>,
}

/// One data page of consecutive rows, serialized (header and data).
struct RowPage {
    rows: usize,
    values: usize,
    bytes: Vec<u8>,
    compressed_size: usize,
    uncompressed_size: usize,
}

/// The RLE/bit-packed hybrid encoding of one run of `count` equal levels (Parquet's level
/// encoding, without the v1 length prefix). Written here because the parquet crate keeps its
/// level and RLE encoders, like its codecs, behind the unstable `experimental` feature; a run is
/// a ULEB128 header and the value.
fn rle_run(value: i16, count: usize, max_level: i16, out: &mut Vec<u8>) {
    let mut header = (count as u64) << 1;
    loop {
        let byte = (header & 0x7f) as u8;
        header >>= 7;
        if header == 0 {
            out.push(byte);
            break;
        }
        out.push(byte | 0x80);
    }
    let bit_width = 16 - max_level.leading_zeros() as usize;
    out.extend_from_slice(&value.to_le_bytes()[..bit_width.div_ceil(8)]);
}

/// A zstd compressor and its output buffer, kept per thread: a fresh context and a zero-filled
/// buffer per page cost more than compressing the page.
#[derive(Default)]
struct ZstdScratch {
    compressor: Option<(i32, zstd::bulk::Compressor<'static>)>,
    out: Vec<u8>,
}

impl ZstdScratch {
    fn compress(&mut self, level: i32, data: &[u8]) -> std::io::Result<&[u8]> {
        let compressor = match &mut self.compressor {
            Some((current, compressor)) if *current == level => compressor,
            slot => &mut slot.insert((level, zstd::bulk::Compressor::new(level)?)).1,
        };
        self.out.clear();
        self.out.reserve(zstd::zstd_safe::compress_bound(data.len()));
        // Writes into the spare capacity and sets the length: nothing is zero-filled.
        compressor.compress_to_buffer(data, &mut self.out)?;
        Ok(&self.out)
    }
}

thread_local! {
    static ZSTD_SCRATCH: std::cell::RefCell<ZstdScratch> = std::cell::RefCell::default();
}

/// The rows of one column in one batch, located in the allocation they view.
struct Span<'a> {
    /// Index into the encoded columns.
    slot: usize,
    shape: usize,
    /// The allocation's address, or the rows' own when they are not aligned to whole rows of it.
    base: usize,
    /// Index of the first row in that allocation, in rows.
    first_row: usize,
    bytes: &'a [u8],
}

/// Writes the columns of non-null fixed-size float lists (the heightmaps) of one row group as
/// data pages (v2, plain floats) that columns viewing the same memory share.
///
/// An episode's `heightmap` and `next_heightmap` are views of one buffer of maps 0..=n, rows
/// 0..n and 1..=n. Both columns are cut into pages at every column's first and last row in that
/// buffer, and into runs of about a page's size between them, so every page but map 0's and map
/// n's is the same memory in both columns and is compressed once. Parquet cannot say that two
/// chunks share pages, so the bytes are written twice, but compression, most of extract's time,
/// is done once; and every row has the same levels, so they are never computed value by value
/// as the Arrow writer does. Pages are compressed in parallel.
fn encode_float_rows(
    schema: &parquet::schema::types::SchemaDescriptor,
    properties: &parquet::file::properties::WriterPropertiesPtr,
    batches: &[RecordBatch],
    columns: &[usize],
) -> parquet::errors::Result<Vec<(usize, EncodedChunk)>> {
    if cfg!(target_endian = "big") {
        return Err(parquet::errors::ParquetError::NYI("writing heightmaps on a big-endian machine".into()));
    }
    let (shapes, spans) = float_row_spans(schema, properties, batches, columns)?;
    let (pages, pages_of) = cut_pages(&shapes, &spans, columns.len(), properties.data_page_size_limit());
    let threshold = properties.data_page_v2_compression_ratio_threshold();
    let encoded: Vec<RowPage> = pages
        .par_iter()
        .map(|&(shape, values)| encode_row_page(&shapes[shape], values, threshold))
        .collect::<parquet::errors::Result<_>>()?;
    columns
        .iter()
        .zip(&pages_of)
        .map(|(&column, page_list)| {
            Ok((column, float_rows_chunk(schema.column(column), properties, page_list, &encoded)?))
        })
        .collect()
}

/// Each column's rows, one span per batch, and the page shapes they use.
fn float_row_spans<'a>(
    schema: &parquet::schema::types::SchemaDescriptor,
    properties: &parquet::file::properties::WriterPropertiesPtr,
    batches: &'a [RecordBatch],
    columns: &[usize],
) -> parquet::errors::Result<(Vec<RowPageShape>, Vec<Span<'a>>)> {
    use arrow::array::{Array, AsArray};
    use arrow::datatypes::Float32Type;
    use parquet::errors::ParquetError;
    let mut shapes: Vec<RowPageShape> = Vec::new();
    let mut spans = Vec::new();
    for (slot, &column) in columns.iter().enumerate() {
        let descr = schema.column(column);
        let zstd_level = match properties.compression(descr.path()) {
            Compression::UNCOMPRESSED => None,
            Compression::ZSTD(level) => Some(level.compression_level()),
            other => return Err(ParquetError::NYI(format!("heightmap pages compressed with {other}"))),
        };
        for batch in batches {
            let list = batch.column(column).as_fixed_size_list_opt().ok_or_else(|| {
                ParquetError::General(format!("column {column} is not a fixed-size list"))
            })?;
            let width = list.value_length() as usize;
            if descr.max_rep_level() != 1 || width == 0 {
                return Err(ParquetError::NYI(format!(
                    "heightmap column {column} of {width} values with repetition level {}",
                    descr.max_rep_level()
                )));
            }
            let shape = RowPageShape {
                width,
                max_def: descr.max_def_level(),
                max_rep: descr.max_rep_level(),
                zstd_level,
            };
            let shape = shapes.iter().position(|s| *s == shape).unwrap_or_else(|| {
                shapes.push(shape);
                shapes.len() - 1
            });
            if list.is_empty() {
                continue;
            }
            let buffer = list.values().as_primitive::<Float32Type>().values().inner();
            let bytes = &buffer.as_slice()[..list.len() * width * 4];
            let (first, base) = (bytes.as_ptr() as usize, buffer.data_ptr().as_ptr() as usize);
            let row_bytes = width * 4;
            let (base, first_row) = match first.checked_sub(base) {
                Some(offset) if offset % row_bytes == 0 => (base, offset / row_bytes),
                _ => (first, 0),
            };
            spans.push(Span {
                slot,
                shape,
                base,
                first_row,
                bytes,
            });
        }
    }
    Ok((shapes, spans))
}

/// Cuts spans into pages at every span's ends in its allocation and every `page_limit` bytes
/// between them: the same memory gives the same page. Returns the distinct pages (shape, bytes)
/// and each column's pages in row order.
fn cut_pages<'a>(
    shapes: &[RowPageShape],
    spans: &[Span<'a>],
    columns: usize,
    page_limit: usize,
) -> (Vec<(usize, &'a [u8])>, Vec<Vec<usize>>) {
    use std::collections::HashMap;
    let row_bytes_of = |span: &Span| shapes[span.shape].width * 4;
    let mut ends: HashMap<(usize, usize), Vec<usize>> = HashMap::new();
    for span in spans {
        let rows = span.bytes.len() / row_bytes_of(span);
        ends.entry((span.shape, span.base)).or_default().extend([span.first_row, span.first_row + rows]);
    }
    for points in ends.values_mut() {
        points.sort_unstable();
        points.dedup();
    }
    let mut pages: Vec<(usize, &'a [u8])> = Vec::new();
    let mut seen: HashMap<(usize, usize, usize, usize), usize> = HashMap::new();
    let mut pages_of: Vec<Vec<usize>> = vec![Vec::new(); columns];
    for span in spans {
        let row_bytes = row_bytes_of(span);
        let page_rows = (page_limit / row_bytes).max(1);
        let points = &ends[&(span.shape, span.base)];
        let end = span.first_row + span.bytes.len() / row_bytes;
        let mut row = span.first_row;
        while row < end {
            let after = points.partition_point(|&p| p <= row);
            let (segment_start, segment_end) = (points[after - 1], points[after]);
            let page_end = segment_end.min(segment_start + ((row - segment_start) / page_rows + 1) * page_rows);
            let page = *seen.entry((span.shape, span.base, row, page_end)).or_insert_with(|| {
                let offset = (row - span.first_row) * row_bytes;
                pages.push((span.shape, &span.bytes[offset..offset + (page_end - row) * row_bytes]));
                pages.len() - 1
            });
            pages_of[span.slot].push(page);
            row = page_end;
        }
    }
    (pages, pages_of)
}

/// One page of whole rows: the levels, then the values compressed (or plain when compression does
/// not pay, as the column writer does), serialized with its header.
fn encode_row_page(shape: &RowPageShape, values: &[u8], threshold: f64) -> parquet::errors::Result<RowPage> {
    use parquet::column::page::{CompressedPage, Page, PageWriter};
    let rows = values.len() / (shape.width * 4);
    // Each row starts a record (repetition 0) and holds no nulls (all at max_def).
    let mut row_rep = Vec::new();
    rle_run(0, 1, shape.max_rep, &mut row_rep);
    if shape.width > 1 {
        rle_run(shape.max_rep, shape.width - 1, shape.max_rep, &mut row_rep);
    }
    let mut buf = Vec::with_capacity(rows * row_rep.len() + 16 + values.len() / 16);
    for _ in 0..rows {
        buf.extend_from_slice(&row_rep);
    }
    let rep_len = buf.len();
    if shape.max_def > 0 {
        rle_run(shape.max_def, rows * shape.width, shape.max_def, &mut buf);
    }
    let levels_len = buf.len();
    let uncompressed = levels_len + values.len();
    let compressed = match shape.zstd_level {
        Some(level) => ZSTD_SCRATCH.with_borrow_mut(|scratch| -> parquet::errors::Result<bool> {
            let out = scratch
                .compress(level, values)
                .map_err(|e| parquet::errors::ParquetError::External(Box::new(e)))?;
            let pays = (out.len() as f64) < uncompressed as f64 * threshold;
            if pays {
                buf.extend_from_slice(out);
            }
            Ok(pays)
        })?,
        None => false,
    };
    if !compressed {
        buf.extend_from_slice(values);
    }
    let page = Page::DataPageV2 {
        buf: bytes::Bytes::from(buf),
        num_values: (rows * shape.width) as u32,
        encoding: Encoding::PLAIN,
        num_nulls: 0,
        num_rows: rows as u32,
        def_levels_byte_len: (levels_len - rep_len) as u32,
        rep_levels_byte_len: rep_len as u32,
        is_compressed: compressed,
        statistics: None,
    };
    let mut sink = parquet::file::writer::TrackedWrite::new(Vec::new());
    let spec = parquet::file::writer::SerializedPageWriter::new(&mut sink).write_page(CompressedPage::new(page, uncompressed))?;
    Ok(RowPage {
        rows,
        values: rows * shape.width,
        bytes: sink.into_inner()?,
        compressed_size: spec.compressed_size,
        uncompressed_size: spec.uncompressed_size,
    })
}

/// One column chunk from its pages, with the metadata and offset index the column writer gives.
fn float_rows_chunk(
    descr: parquet::schema::types::ColumnDescPtr,
    properties: &parquet::file::properties::WriterPropertiesPtr,
    page_list: &[usize],
    encoded: &[RowPage],
) -> parquet::errors::Result<EncodedChunk> {
    use parquet::basic::PageType;
    use parquet::file::metadata::{ColumnChunkMetaData, OffsetIndexBuilder, PageEncodingStats};
    let mut bytes = Vec::with_capacity(page_list.iter().map(|&p| encoded[p].bytes.len()).sum());
    let mut offsets = OffsetIndexBuilder::new();
    let (mut compressed, mut uncompressed, mut values, mut rows) = (0i64, 0i64, 0i64, 0usize);
    for &p in page_list {
        let page = &encoded[p];
        offsets.append_offset_and_size(bytes.len() as i64, page.compressed_size as i32);
        offsets.append_row_count(page.rows as i64);
        bytes.extend_from_slice(&page.bytes);
        compressed += page.compressed_size as i64;
        uncompressed += page.uncompressed_size as i64;
        values += page.values as i64;
        rows += page.rows;
    }
    let metadata = ColumnChunkMetaData::builder(descr.clone())
        .set_compression(properties.compression(descr.path()))
        .set_encodings(vec![Encoding::PLAIN, Encoding::RLE])
        .set_page_encoding_stats(vec![PageEncodingStats {
            page_type: PageType::DATA_PAGE_V2,
            encoding: Encoding::PLAIN,
            count: page_list.len() as i32,
        }])
        .set_total_compressed_size(compressed)
        .set_total_uncompressed_size(uncompressed)
        .set_num_values(values)
        .set_data_page_offset(0)
        .build()?;
    let close = parquet::column::writer::ColumnCloseResult {
        bytes_written: bytes.len() as u64,
        rows_written: rows as u64,
        metadata,
        bloom_filter: None,
        column_index: None,
        offset_index: (!properties.offset_index_disabled()).then(|| offsets.build()),
    };
    Ok(EncodedChunk::Raw(bytes::Bytes::from(bytes), close))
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
                // Only the attachment: the log is decoded, and checked whole, with the others.
                match EpisodeLog::read_attached_config(path).and_then(|text| parse_attached_config(path, &text)) {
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
    let mut writer = ParallelWriter::new(file, &schema, writer_properties(row_group_rows, None), row_group_rows)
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
        let mut writer = ArrowWriter::try_new(file, episode_schema(), Some(writer_properties(1 << 16, Some(&provenance_json))))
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
    parse_attached_config(&log.path, &log.config_toml)
}

fn parse_attached_config(path: &Path, toml_text: &str) -> Result<Config> {
    toml::from_str(toml_text).map_err(|e| Error::Input {
        path: path.to_path_buf(),
        problem: format!("its attached config.toml does not parse: {}", e.message()),
    })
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

    /// A batch like an episode's: `heightmap` and `next_heightmap` are two views of one buffer of
    /// rows + 1 maps, offset by a map; `other` is its own buffer. `noisy` maps are incompressible.
    fn heightmap_batch(schema: &SchemaRef, rows: usize, width: usize, seed: usize, noisy: bool) -> RecordBatch {
        let mut state = seed as u64 + 1;
        let values: Vec<f32> = (0..(rows + 1) * width)
            .map(|i| {
                if noisy {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    f32::from_bits((state >> 32) as u32)
                } else {
                    ((i * 7 + seed * 13) % 101) as f32 * 0.01
                }
            })
            .collect();
        let maps = Float32Array::from(values);
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        let list = |first: usize, maps: &Float32Array| -> ArrayRef {
            let values = maps.slice(first * width, rows * width);
            Arc::new(FixedSizeListArray::try_new(item.clone(), width as i32, Arc::new(values), None).unwrap())
        };
        let other = Float32Array::from_iter_values((0..rows * width).map(|i| (i % 17) as f32));
        let ids = UInt32Array::from_iter_values((0..rows as u32).map(|r| r + 1000 * seed as u32));
        RecordBatch::try_new(schema.clone(), vec![Arc::new(ids), list(0, &maps), list(1, &maps), list(0, &other)]).unwrap()
    }

    /// The direct heightmap writer must give what was written, read back by the parquet crate's
    /// Arrow reader with the page index: several batches per row group, several row groups,
    /// multi-row pages shared between overlapping columns, incompressible pages stored plain.
    #[test]
    fn fixed_size_heightmap_columns_read_back_as_written() {
        let width = 300;
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        let heightmap = |name: &str| Field::new(name, DataType::FixedSizeList(item.clone(), width as i32), false);
        let schema: SchemaRef = Arc::new(Schema::new(vec![
            Field::new("id", DataType::UInt32, false),
            heightmap("heightmap"),
            heightmap("next_heightmap"),
            heightmap("other"),
        ]));
        assert!(schema.fields()[1..].iter().all(|f| is_float_rows(f)) && !is_float_rows(&schema.fields()[0]));
        let batches: Vec<RecordBatch> =
            [3, 1, 4, 1, 5].iter().enumerate().map(|(i, &rows)| heightmap_batch(&schema, rows, width, i, i == 2)).collect();
        let dir = std::env::temp_dir().join(format!("pushbox-extract-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("direct.parquet");
        let properties = writer_properties(4, None).into_builder().set_data_page_size_limit(2 * width * 4 + 100).build();
        let mut writer = ParallelWriter::new(File::create(&path).unwrap(), &schema, properties, 4).unwrap();
        for batch in &batches {
            writer.write(batch.clone()).unwrap();
        }
        writer.close(KeyValue::new("k".to_string(), "v".to_string())).unwrap();

        let options = parquet::arrow::arrow_reader::ArrowReaderOptions::new()
            .with_page_index_policy(parquet::file::metadata::PageIndexPolicy::Required);
        let reader = ParquetRecordBatchReaderBuilder::try_new_with_options(File::open(&path).unwrap(), options).unwrap();
        let metadata = reader.metadata().clone();
        assert!(metadata.num_row_groups() >= 3, "{} row groups", metadata.num_row_groups());
        // Every page of next_heightmap but each episode's last map is, byte for byte, a page of
        // heightmap: the cut that lets one compression serve both. No page is longer than the
        // page limit allows.
        let page_index = metadata.page_index().expect("a page index");
        let file_bytes = std::fs::read(&path).unwrap();
        let mut shared = 0;
        for (group, row_group) in metadata.row_groups().iter().enumerate() {
            let mut pages: Vec<Vec<&[u8]>> = Vec::new();
            for column in 1..4 {
                let chunk = row_group.column(column);
                assert_eq!(chunk.num_values(), row_group.num_rows() * width as i64);
                let locations = page_index.offset_index(group, column).expect("an offset index").page_locations();
                let mut first_rows: Vec<i64> = locations.iter().map(|l| l.first_row_index).collect();
                first_rows.push(row_group.num_rows());
                assert!(first_rows.windows(2).all(|w| (1..=2).contains(&(w[1] - w[0]))), "{first_rows:?}");
                pages.push(locations.iter().map(|l| &file_bytes[l.offset as usize..][..l.compressed_page_size as usize]).collect());
            }
            shared += pages[1].iter().filter(|page| pages[0].contains(page)).count();
            assert!(!pages[2].iter().any(|page| pages[0].contains(page)));
        }
        let next_pages: usize = (0..metadata.num_row_groups())
            .map(|g| page_index.offset_index(g, 2).unwrap().page_locations().len())
            .sum();
        assert_eq!(shared, next_pages - batches.len());
        let read: Vec<RecordBatch> = reader.build().unwrap().map(|b| b.unwrap()).collect();
        let read = arrow::compute::concat_batches(&read[0].schema(), &read).unwrap();
        let written = arrow::compute::concat_batches(&schema, &batches).unwrap();
        assert_eq!(read.schema(), written.schema());
        assert_eq!(read.num_rows(), 14);
        assert_eq!(read.column(0).as_ref(), written.column(0).as_ref());
        for column in 1..4 {
            let (got, want) = (read.column(column).as_fixed_size_list(), written.column(column).as_fixed_size_list());
            for row in 0..want.len() {
                let bits = |list: &FixedSizeListArray| -> Vec<u32> {
                    list.value(row).as_primitive::<Float32Type>().values().iter().map(|v| v.to_bits()).collect()
                };
                assert_eq!(bits(got), bits(want), "column {column} row {row}");
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
