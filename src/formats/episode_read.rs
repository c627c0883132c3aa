//! Reads an MCAP episode log back into memory: the heightmaps, pushes, outcomes, the `episode`
//! metadata and the attached config. Damage (truncation, bad CRCs, missing topics, inconsistent
//! counts) is an error that names the file and what is wrong.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use arrow::buffer::{MutableBuffer, ScalarBuffer};
use foxglove::messages as fg;
use prost::Message;

use crate::error::{Error, Result};

/// The most bytes one record may claim, beyond the file's own length: a log's largest message
/// (a heightmap at the largest resolution, 4 MB) with room to spare. A chunk compresses its
/// messages, so one of them can be larger than the whole file.
const RECORD_LENGTH_LIMIT: usize = 64 << 20;

/// The messages of an MCAP file held in memory, in file order, with chunk CRCs checked and every
/// record length bounded. `mcap::MessageStream` trusts the lengths of the records inside a
/// chunk, so one flipped bit there asks the allocator for exabytes and aborts the process; here
/// it is an error.
pub fn messages(bytes: &[u8]) -> impl Iterator<Item = mcap::McapResult<mcap::Message<'static>>> + '_ {
    use mcap::sans_io::{LinearReaderOptions, MessageReadEvent, MessageReader};
    let options = LinearReaderOptions::default()
        .with_record_length_limit(bytes.len().max(RECORD_LENGTH_LIMIT))
        .with_validate_chunk_crcs(true);
    let mut reader = MessageReader::new_with_options(options);
    let mut rest = bytes;
    std::iter::from_fn(move || loop {
        match reader.next_event()? {
            Ok(MessageReadEvent::ReadRequest(need)) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            Ok(MessageReadEvent::Message(message)) => return Some(Ok(message)),
            Err(error) => return Some(Err(error)),
        }
    })
}
use crate::formats::episode_log::{
    CONFIG_ATTACHMENT, EPISODE_FORMAT, EPISODE_METADATA, TOPIC_HEIGHTMAP, TOPIC_OUTCOME, TOPIC_PROBE, TOPIC_PUSH,
};
use crate::formats::proto;

/// One episode as logged.
#[derive(Debug, Clone)]
pub struct EpisodeLog {
    pub path: PathBuf,
    pub sha256: String,
    pub bytes: u64,
    pub resolution: usize,
    /// HM1 before every push and after the last, row-major metres, back to back (`heightmap(i)`
    /// is one map). One buffer, so the experience columns slice it instead of copying.
    pub heightmaps: ScalarBuffer<f32>,
    pub pushes: Vec<proto::Push>,
    pub outcomes: Vec<proto::PushOutcome>,
    /// The counterfactual probes of `/probe`, in log order (empty in a log without probes).
    pub probes: Vec<proto::Probe>,
    pub metadata: BTreeMap<String, String>,
    pub config_toml: String,
}

impl EpisodeLog {
    fn input_error(path: &Path, problem: impl Into<String>) -> Error {
        Error::Input {
            path: path.to_path_buf(),
            problem: problem.into(),
        }
    }

    /// Pixels of one heightmap.
    pub fn pixels(&self) -> usize {
        self.resolution * self.resolution
    }

    /// How many heightmaps the log holds (pushes + 1).
    pub fn heightmap_count(&self) -> usize {
        self.heightmaps.len().checked_div(self.pixels()).unwrap_or(0)
    }

    /// Heightmap `i` (before push `i`; the last one after the last push).
    pub fn heightmap(&self, i: usize) -> &[f32] {
        let pixels = self.pixels();
        &self.heightmaps[i * pixels..(i + 1) * pixels]
    }

    /// A metadata value, parsed.
    pub fn meta<T: std::str::FromStr>(&self, key: &str) -> Result<T> {
        let raw = self
            .metadata
            .get(key)
            .ok_or_else(|| Self::input_error(&self.path, format!("metadata `episode` lacks `{key}`")))?;
        raw.parse().map_err(|_| {
            Self::input_error(&self.path, format!("metadata `episode`.{key} = {raw:?} is not a valid value"))
        })
    }

    /// The block shapes of the scenario (metadata `block_shapes`: comma-separated shape indices).
    pub fn block_shapes(&self) -> Result<Vec<u8>> {
        let raw: String = self.meta("block_shapes")?;
        raw.split(',')
            .filter(|s| !s.is_empty())
            .map(|s| match s.trim().parse::<u8>() {
                Ok(shape) if (shape as usize) < crate::sim::shapes::SHAPE_COUNT => Ok(shape),
                _ => Err(Self::input_error(
                    &self.path,
                    format!(
                        "metadata `episode`.block_shapes = {raw:?} holds {s:?}; expected shape indices 0 to {}",
                        crate::sim::shapes::SHAPE_COUNT - 1
                    ),
                )),
            })
            .collect()
    }

    /// The `config.toml` attached to a log, read without decoding its messages.
    pub fn read_attached_config(path: &Path) -> Result<String> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let summary = Self::summary(path, &bytes)?;
        Self::config_attachment(path, &bytes, &summary)
    }

    fn summary(path: &Path, bytes: &[u8]) -> Result<mcap::Summary> {
        mcap::Summary::read(bytes)
            .map_err(|e| Self::input_error(path, format!("is truncated or damaged (no readable summary: {e})")))?
            .ok_or_else(|| Self::input_error(path, "has no summary section: it was never finished"))
    }

    fn config_attachment(path: &Path, bytes: &[u8], summary: &mcap::Summary) -> Result<String> {
        let mut config_toml = None;
        for index in &summary.attachment_indexes {
            let attachment = mcap::read::attachment(bytes, index).map_err(|source| Error::Mcap {
                path: path.to_path_buf(),
                error: source,
            })?;
            if attachment.name == CONFIG_ATTACHMENT {
                config_toml = Some(String::from_utf8_lossy(&attachment.data).into_owned());
            }
        }
        config_toml.ok_or_else(|| Self::input_error(path, "has no config.toml attachment"))
    }

    /// Reads and validates one log.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let mcap_err = |source| Error::Mcap {
            path: path.to_path_buf(),
            error: source,
        };
        let summary = Self::summary(path, &bytes)?;
        let mut metadata = None;
        for index in &summary.metadata_indexes {
            let record = mcap::read::metadata(&bytes, index).map_err(mcap_err)?;
            if record.name == EPISODE_METADATA {
                metadata = Some(record.metadata);
            }
        }
        let metadata =
            metadata.ok_or_else(|| Self::input_error(path, "has no `episode` metadata record (not a pushbox episode log?)"))?;
        match metadata.get("format").map(String::as_str) {
            Some(EPISODE_FORMAT) => {}
            Some(other) => {
                return Err(Self::input_error(
                    path,
                    format!("has metadata `episode`.format = {other:?}; this pushbox reads {EPISODE_FORMAT:?} logs"),
                ))
            }
            None => return Err(Self::input_error(path, format!("metadata `episode` lacks `format` ({EPISODE_FORMAT:?})"))),
        }
        let config_toml = Self::config_attachment(path, &bytes, &summary)?;
        for topic in [TOPIC_HEIGHTMAP, TOPIC_PUSH, TOPIC_OUTCOME] {
            if !summary.channels.values().any(|c| c.topic == topic) {
                return Err(Self::input_error(path, format!("has no `{topic}` channel")));
            }
        }

        // Sized from the metadata when it is plausible (a damaged value only costs regrowth).
        let expected_values = metadata
            .get("pushes")
            .zip(metadata.get("heightmap_resolution"))
            .and_then(|(n, r)| {
                let r = r.parse::<usize>().ok()?;
                n.parse::<usize>().ok()?.checked_add(1)?.checked_mul(r.checked_mul(r)?)
            })
            .filter(|&values| values <= 1 << 28);
        // The log's floats are little-endian: on a little-endian machine each map is one copy of
        // its bytes (no zero-fill and conversion, which were a tenth of extract's time at 224 px).
        let mut heightmaps = MutableBuffer::with_capacity(expected_values.unwrap_or(0) * 4);
        let mut pushes = Vec::new();
        let mut outcomes = Vec::new();
        let mut probes = Vec::new();
        let mut resolution = None;
        for message in messages(&bytes) {
            let message = message.map_err(|e| Self::input_error(path, format!("is damaged: {e}")))?;
            let decode_error = |e: prost::DecodeError| {
                Self::input_error(path, format!("{}: message {} does not decode: {e}", message.channel.topic, message.sequence))
            };
            match message.channel.topic.as_str() {
                TOPIC_HEIGHTMAP => {
                    let image = fg::RawImage::decode(message.data.as_ref()).map_err(decode_error)?;
                    if image.encoding != "32FC1" || image.width != image.height || image.step != image.width * 4 {
                        return Err(Self::input_error(
                            path,
                            format!(
                                "{TOPIC_HEIGHTMAP}: expected square 32FC1 images with step = 4 x width, found {} {}x{} step {}",
                                image.encoding, image.width, image.height, image.step
                            ),
                        ));
                    }
                    let n = image.width as usize;
                    if *resolution.get_or_insert(n) != n || image.data.len() != n * n * 4 {
                        return Err(Self::input_error(path, format!("{TOPIC_HEIGHTMAP}: images change size or are short")));
                    }
                    if cfg!(target_endian = "little") {
                        heightmaps.extend_from_slice(&image.data);
                    } else {
                        heightmaps.extend(image.data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
                    }
                }
                TOPIC_PUSH => pushes.push(proto::Push::decode(message.data.as_ref()).map_err(decode_error)?),
                TOPIC_OUTCOME => outcomes.push(proto::PushOutcome::decode(message.data.as_ref()).map_err(decode_error)?),
                TOPIC_PROBE => probes.push(proto::Probe::decode(message.data.as_ref()).map_err(decode_error)?),
                _ => {}
            }
        }
        let heightmaps_len = heightmaps.len();
        let log = Self {
            path: path.to_path_buf(),
            sha256: crate::provenance::sha256_hex(&bytes),
            bytes: bytes.len() as u64,
            resolution: resolution.unwrap_or(0),
            heightmaps: ScalarBuffer::new(heightmaps.into(), 0, heightmaps_len / 4),
            pushes,
            outcomes,
            probes,
            metadata,
            config_toml,
        };
        log.check_consistency()?;
        Ok(log)
    }

    fn check_consistency(&self) -> Result<()> {
        let n: usize = self.meta("pushes")?;
        let res: usize = self.meta("heightmap_resolution")?;
        if self.pushes.len() != n || self.outcomes.len() != n || self.heightmap_count() != n + 1 {
            return Err(Self::input_error(
                &self.path,
                format!(
                    "the metadata records {n} pushes but the log holds {} {TOPIC_PUSH}, {} {TOPIC_OUTCOME} and {} {TOPIC_HEIGHTMAP} messages (expected pushes + 1)",
                    self.pushes.len(),
                    self.outcomes.len(),
                    self.heightmap_count()
                ),
            ));
        }
        if self.resolution != res {
            return Err(Self::input_error(
                &self.path,
                format!("heightmaps are {} px but the metadata says {res}", self.resolution),
            ));
        }
        // A non-finite height would pass into the rewards and the training data unnoticed.
        if let Some(at) = self.heightmaps.iter().position(|v| !v.is_finite()) {
            let plane = res * res;
            let (map, pixel) = (at / plane.max(1), at % plane.max(1));
            return Err(Self::input_error(
                &self.path,
                format!(
                    "{TOPIC_HEIGHTMAP} message {map} holds {} at row {}, column {}; expected finite heights",
                    self.heightmaps[at],
                    pixel / res.max(1),
                    pixel % res.max(1)
                ),
            ));
        }
        for (i, (push, outcome)) in self.pushes.iter().zip(&self.outcomes).enumerate() {
            if push.step as usize != i || outcome.step as usize != i {
                return Err(Self::input_error(&self.path, format!("push {i} is out of order")));
            }
            if push.rotation >= crate::sim::ROTATIONS || push.row as usize >= res || push.col as usize >= res {
                return Err(Self::input_error(&self.path, format!("push {i} has an action outside the action space")));
            }
        }
        for probe in &self.probes {
            let step = probe.step as usize;
            let (Some(push), Some(outcome)) = (&probe.push, &probe.outcome) else {
                return Err(Self::input_error(&self.path, format!("{TOPIC_PROBE}: probe {} of state {step} lacks its push or outcome", probe.probe)));
            };
            if step >= n || push.step as usize != step || outcome.step as usize != step {
                return Err(Self::input_error(&self.path, format!("{TOPIC_PROBE}: probe {} of state {step} is out of order", probe.probe)));
            }
            if push.rotation >= crate::sim::ROTATIONS || push.row as usize >= res || push.col as usize >= res {
                return Err(Self::input_error(&self.path, format!("{TOPIC_PROBE}: probe {} of state {step} has an action outside the action space", probe.probe)));
            }
            if probe.resolution as usize != res || probe.heightmap.len() != res * res * 4 {
                return Err(Self::input_error(
                    &self.path,
                    format!("{TOPIC_PROBE}: probe {} of state {step} holds {} heightmap bytes; expected {res} x {res} x 4", probe.probe, probe.heightmap.len()),
                ));
            }
        }
        Ok(())
    }
}

impl EpisodeLog {
    /// HM1 after a probe, as floats.
    pub fn probe_heightmap(probe: &proto::Probe) -> Vec<f32> {
        probe.heightmap.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
    }
}
