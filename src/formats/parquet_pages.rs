//! The experience table's Parquet writer: row groups whose columns are encoded in parallel, and
//! a direct page writer for the fixed-size heightmap columns. An episode's `heightmap` and
//! `next_heightmap` hold the same maps shifted by one, so both columns are cut into the same
//! pages of whole maps, each compressed once and written twice, with the levels written
//! directly (every row has the same). The bytes are a valid Parquet file that any reader reads;
//! a unit test reads them back with the parquet crate's Arrow reader.

use std::fs::File;

use arrow::array::RecordBatch;
use arrow::datatypes::{DataType, Field, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{WriterProperties, WriterVersion};
use rayon::prelude::*;

use crate::provenance;

/// Properties of the experience and episode tables (zstd level 1, data page v2, the `pushbox`
/// provenance). The heightmap columns are written by [`encode_float_rows`], which takes the compression, page size and offset index settings from here.
pub fn writer_properties(row_group_rows: usize, provenance_json: Option<&str>) -> WriterProperties {
    WriterProperties::builder()
        // Level 1, pyarrow's default: higher levels barely shrink heightmaps and zstd is most of
        // what is left of extract's time.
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

/// A Parquet writer that encodes the columns of each row group in parallel (rayon), appending
/// the chunks in column order: the bytes are those of a serial writer, in a fraction of the
/// time (the two heightmap columns are nearly all of the work).
pub struct ParallelWriter {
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
    pub fn new(file: File, schema: &SchemaRef, properties: WriterProperties, row_group_rows: usize) -> parquet::errors::Result<Self> {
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
    pub fn write(&mut self, batch: RecordBatch) -> parquet::errors::Result<()> {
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

    pub fn close(mut self, provenance: KeyValue) -> parquet::errors::Result<()> {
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


#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use arrow::array::{ArrayRef, FixedSizeListArray, Float32Array, UInt32Array};
    use arrow::datatypes::Schema;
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
