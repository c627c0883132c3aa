//! `pushbox inspect FILE`: a human summary of a pushbox file. For an MCAP log: its channels with
//! schemas and message counts (read back in full, so damage shows), time span, attachments and
//! the `episode` metadata record.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use crate::error::{Error, Result};

/// The summary of one MCAP file, as `inspect` reports it.
#[derive(Debug, Clone)]
pub struct McapReport {
    /// (topic, schema name, message encoding, messages read)
    pub channels: Vec<(String, String, String, u64)>,
    pub messages: u64,
    pub start_ns: u64,
    pub end_ns: u64,
    pub attachments: Vec<(String, String, u64)>,
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub chunks: usize,
}

/// Reads an MCAP file completely and summarizes it.
pub fn read_mcap(path: &Path) -> Result<McapReport> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let mcap_err = |source| Error::Mcap {
        path: path.to_path_buf(),
        error: source,
    };
    let summary = mcap::Summary::read(&bytes).map_err(mcap_err)?.ok_or_else(|| Error::Input {
        path: path.to_path_buf(),
        problem: "has no summary section: it was never finished (interrupted writer?)".into(),
    })?;
    let mut counts: BTreeMap<u16, u64> = BTreeMap::new();
    let (mut start_ns, mut end_ns) = (u64::MAX, 0u64);
    for message in crate::formats::episode_read::messages(&bytes) {
        let message = message.map_err(mcap_err)?;
        *counts.entry(message.channel.id).or_default() += 1;
        start_ns = start_ns.min(message.log_time);
        end_ns = end_ns.max(message.log_time);
    }
    if let Some(stats) = &summary.stats {
        let read: u64 = counts.values().sum();
        if stats.message_count != read {
            return Err(Error::Input {
                path: path.to_path_buf(),
                problem: format!(
                    "statistics record {} messages but {read} could be read",
                    stats.message_count
                ),
            });
        }
    }
    let mut channels: Vec<(String, String, String, u64)> = summary
        .channels
        .values()
        .map(|c| {
            (
                c.topic.clone(),
                c.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
                c.message_encoding.clone(),
                counts.get(&c.id).copied().unwrap_or(0),
            )
        })
        .collect();
    channels.sort();
    let mut metadata = BTreeMap::new();
    for index in &summary.metadata_indexes {
        let record = mcap::read::metadata(&bytes, index).map_err(mcap_err)?;
        metadata.insert(record.name, record.metadata);
    }
    let mut attachments = Vec::new();
    for index in &summary.attachment_indexes {
        let attachment = mcap::read::attachment(&bytes, index).map_err(mcap_err)?;
        attachments.push((attachment.name, attachment.media_type, attachment.data.len() as u64));
    }
    Ok(McapReport {
        messages: counts.values().sum(),
        channels,
        start_ns: if start_ns == u64::MAX { 0 } else { start_ns },
        end_ns,
        attachments,
        metadata,
        chunks: summary.chunk_indexes.len(),
    })
}

impl McapReport {
    pub fn render(&self, path: &Path) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "{}: MCAP, {} messages in {} chunks", path.display(), self.messages, self.chunks);
        let _ = writeln!(
            out,
            "time span: {:.3} s (log time {} .. {} ns)",
            (self.end_ns.saturating_sub(self.start_ns)) as f64 / 1e9,
            self.start_ns,
            self.end_ns
        );
        let _ = writeln!(out, "\n{:<22} {:<28} {:<10} {:>9}", "topic", "schema", "encoding", "messages");
        for (topic, schema, encoding, count) in &self.channels {
            let _ = writeln!(out, "{topic:<22} {schema:<28} {encoding:<10} {count:>9}");
        }
        if !self.attachments.is_empty() {
            let _ = writeln!(out, "\nattachments:");
            for (name, media_type, size) in &self.attachments {
                let _ = writeln!(out, "  {name} ({media_type}, {size} bytes)");
            }
        }
        for (name, entries) in &self.metadata {
            let _ = writeln!(out, "\nmetadata `{name}`:");
            for (key, value) in entries {
                let _ = writeln!(out, "  {key:<22} {value}");
            }
        }
        out
    }
}

/// Inspects any supported file, choosing by extension.
pub fn inspect(path: &Path) -> Result<String> {
    if path.is_dir() {
        return inspect_model(path);
    }
    match path.extension().and_then(|e| e.to_str()) {
        Some("mcap") => Ok(read_mcap(path)?.render(path)),
        Some("parquet") => inspect_parquet(path),
        _ => Err(Error::Input {
            path: path.to_path_buf(),
            problem: "unsupported file type; expected an .mcap episode log, a .parquet table or a model directory".into(),
        }),
    }
}

/// A trained model directory: its card, parameter count and training result. The weights are
/// loaded, so a damaged or mismatched weights file shows.
pub fn inspect_model(dir: &Path) -> Result<String> {
    use burn::module::Module;
    let loaded = crate::model::saved::load_model(dir, &burn::tensor::Device::flex())?;
    let card = &loaded.card;
    let t = &card.train;
    let mut out = String::new();
    let _ = writeln!(out, "{}: pushbox {} model (card format {})", dir.display(), card.variant.name(), card.format_version);
    let _ = writeln!(
        out,
        "network: {:?}, {} x {} px, F {}, C {}, head kernel {}, {} parameters{}",
        card.network.encoding,
        card.network.resolution,
        card.network.resolution,
        card.network.front_channels,
        card.network.channels,
        card.network.head_kernel,
        loaded.model.num_params(),
        if card.mask_network.is_some() { " (two networks)" } else { "" }
    );
    let sigma = match (t.kernel_sigma_px_224, t.kernel_start_height_tolerance_m) {
        (None, _) => "none".to_string(),
        (Some(s), None) => format!("{s} px at 224"),
        (Some(s), Some(m)) => format!("{s} px at 224 over starts within {m} m of the push's height"),
    };
    let losses: Vec<&str> = t.effective_losses().iter().map(|l| l.name()).collect();
    let _ = writeln!(
        out,
        "training: losses {}, kernel sigma {sigma}, gamma {}, batch {}, learning rate {}{}, seed {}",
        losses.join(","),
        t.gamma,
        t.batch_size,
        t.learning_rate,
        if t.learning_rate_schedule.is_constant() { "" } else { " (cosine to 0)" },
        t.seed
    );
    let r = &card.result;
    let _ = writeln!(
        out,
        "result: {} epochs ({}), best epoch {} with validation loss {:.5}, {} steps, {:.1} s{}",
        r.epochs_run,
        r.stop_reason,
        r.best_epoch,
        r.best_validation_loss,
        r.optimizer_steps,
        r.train_seconds,
        if r.device.is_empty() { String::new() } else { format!(" on {}", r.device) }
    );
    let d = &card.data;
    let _ = writeln!(
        out,
        "data: {} ({} rows: {} train / {} validation, {} / {} episodes, loaded by {}), sha256 {}",
        d.path.display(),
        d.rows,
        d.train_rows,
        d.validation_rows,
        d.train_episodes.len(),
        d.validation_episodes.len(),
        d.loading,
        d.sha256
    );
    let _ = writeln!(out, "built by pushbox {} ({})", card.pushbox_version, card.git_revision);
    Ok(out)
}

/// Schema, size, row groups and pushbox provenance of a Parquet file.
pub fn inspect_parquet(path: &Path) -> Result<String> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let reader = SerializedFileReader::new(file).map_err(|e| Error::Input {
        path: path.to_path_buf(),
        problem: format!("is not a readable Parquet file: {e}"),
    })?;
    let meta = reader.metadata();
    let file_meta = meta.file_metadata();
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{}: Parquet, {} rows in {} row groups, created by {}",
        path.display(),
        file_meta.num_rows(),
        meta.num_row_groups(),
        file_meta.created_by().unwrap_or("?")
    );
    let arrow_schema = parquet::arrow::parquet_to_arrow_schema(file_meta.schema_descr(), file_meta.key_value_metadata())
        .map_err(|e| Error::Input {
            path: path.to_path_buf(),
            problem: format!("has no Arrow schema: {e}"),
        })?;
    let _ = writeln!(out, "\n{:<18} type", "column");
    for field in arrow_schema.fields() {
        let _ = writeln!(out, "{:<18} {}", field.name(), field.data_type());
    }
    if meta.num_row_groups() > 0 {
        let rg = meta.row_group(0);
        let _ = writeln!(
            out,
            "\nrow group 0: {} rows, {} bytes uncompressed, {} compressed ({:?})",
            rg.num_rows(),
            rg.total_byte_size(),
            rg.compressed_size(),
            rg.column(0).compression()
        );
    }
    if let Some(kv) = file_meta.key_value_metadata() {
        for entry in kv.iter().filter(|e| e.key == "pushbox") {
            let value = entry.value.clone().unwrap_or_default();
            let pretty = serde_json::from_str::<serde_json::Value>(&value)
                .ok()
                .and_then(|v| {
                    let mut v = v;
                    // The input list can be long; show its size.
                    if let Some(inputs) = v.get_mut("inputs").and_then(|i| i.as_array_mut()) {
                        let n = inputs.len();
                        inputs.truncate(3);
                        if n > 3 {
                            inputs.push(serde_json::Value::String(format!("... {} more", n - 3)));
                        }
                    }
                    serde_json::to_string_pretty(&v).ok()
                })
                .unwrap_or(value);
            let _ = writeln!(out, "\nkey-value metadata `pushbox`:\n{pretty}");
        }
    }
    Ok(out)
}
