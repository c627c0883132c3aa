//! The `extract` stage: MCAP episode logs become the offline-RL dataset, `experiences.parquet`
//! (one row per push, with the paper's rewards and change labels), `episodes.parquet` (one row per
//! episode) and `dataset.json`. Files are decoded in parallel and written in episode order,
//! streamed in bounded batches, so memory does not grow with the dataset.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BooleanArray, DictionaryArray, FixedSizeListArray, Float32Array, ListArray, RecordBatch, StringArray,
    UInt16Array, UInt32Array, UInt64Array, UInt8Array,
};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, SchemaRef, UInt8Type};
use parquet::arrow::ArrowWriter;
use parquet::file::metadata::KeyValue;
use rayon::prelude::*;
use serde::Serialize;

use crate::config::{Config, LoadedConfig, WorldConfig};
use crate::provenance::sha256_hex;
use crate::error::{Error, Result};
use crate::formats::episode_read::EpisodeLog;
use crate::formats::experience::{
    episode_schema, experience_schema, probe_schema, ColumnRecord, DatasetFiles, DatasetInfo, DatasetProvenance, InputRecord,
    IncompleteCollection, RewardsRecord, Skipped, TableI, DATASET, EPISODES, EXPERIENCES, FORMAT, PROBES, SOURCES,
};
use crate::formats::collection::{RunSummary, MANIFEST};
use crate::formats::parquet_pages::{writer_properties, ParallelWriter};
use crate::formats::proto;
use crate::output::temp_path;
use crate::progress::{progress_bar, worker_pool};
use crate::provenance;
use crate::rewards::RewardModel;

/// Uncompressed bytes of heightmap data aimed at per row group.
const ROW_GROUP_BYTES: usize = 16 << 20;

#[derive(Debug, Clone)]
pub struct ExtractOptions {
    /// Directories of episode logs (each with its shard subdirectories), e.g. the rounds of an
    /// iterated collection; their episode indices must not repeat.
    pub episodes_dirs: Vec<PathBuf>,
    pub out: PathBuf,
    /// Reward parameters override; by default they come from the logs' attached config.
    pub config: Option<LoadedConfig>,
    pub force: bool,
    pub skip_bad: bool,
    /// Extract log directories whose `simulate.json` is missing or lists other logs (an
    /// interrupted or edited collection), recording them in `dataset.json`, instead of failing.
    pub allow_incomplete: bool,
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
    /// The rewards of each counterfactual probe, in `log.probes` order.
    probe_rewards: Vec<crate::rewards::TransitionRewards>,
    /// HM1 after each probe, decoded once, back to back in `log.probes` order.
    probe_maps: Vec<f32>,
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

fn parquet_error(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Output {
        path: path.to_path_buf(),
        problem: format!("writing Parquet failed: {e}"),
    }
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

/// Checks every directory of `files` against the `simulate.json` beside its logs: a directory
/// without one was written by a `simulate` that did not finish, and one whose logs differ from
/// those it lists was edited since. Either is an error, or with `allow_incomplete` a warning and
/// an entry of the returned list.
pub fn check_collections(files: &[PathBuf], allow_incomplete: bool) -> Result<Vec<IncompleteCollection>> {
    use std::collections::{BTreeMap, BTreeSet};
    let mut by_dir: BTreeMap<&Path, BTreeSet<String>> = BTreeMap::new();
    for file in files {
        let name = file.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        by_dir.entry(file.parent().unwrap_or(Path::new("."))).or_default().insert(name);
    }
    let mut incomplete = Vec::new();
    for (dir, found) in by_dir {
        let manifest_path = dir.join(MANIFEST);
        let problem = match std::fs::read(&manifest_path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Some(format!(
                "holds {} episode logs but no {MANIFEST}: the simulate run that wrote them did not finish",
                found.len()
            )),
            Err(e) => return Err(Error::io(&manifest_path, e)),
            Ok(bytes) => {
                let manifest: RunSummary = serde_json::from_slice(&bytes).map_err(|e| Error::Input {
                    path: manifest_path.clone(),
                    problem: format!("is not a simulate manifest: {e}"),
                })?;
                let listed: BTreeSet<String> = manifest.episode_files.iter().map(|e| e.file.clone()).collect();
                let missing: Vec<&String> = listed.difference(&found).collect();
                let extra: Vec<&String> = found.difference(&listed).collect();
                let few = |names: &[&String]| {
                    let shown: Vec<&str> = names.iter().take(3).map(|n| n.as_str()).collect();
                    format!("{}{}", shown.join(", "), if names.len() > 3 { ", ..." } else { "" })
                };
                match (missing.is_empty(), extra.is_empty()) {
                    (true, true) => None,
                    _ => Some(format!(
                        "does not hold the logs its {MANIFEST} lists: {} of its {} logs missing{}, {} logs it does not list{}",
                        missing.len(),
                        listed.len(),
                        if missing.is_empty() { String::new() } else { format!(" ({})", few(&missing)) },
                        extra.len(),
                        if extra.is_empty() { String::new() } else { format!(" ({})", few(&extra)) },
                    )),
                }
            }
        };
        let Some(problem) = problem else { continue };
        if !allow_incomplete {
            return Err(Error::Input {
                path: dir.to_path_buf(),
                problem: format!(
                    "{problem}; run simulate to the end, or pass --allow-incomplete to extract the logs that are \
                     there (dataset.json then records it)"
                ),
            });
        }
        tracing::warn!("{}: {problem}; extracting its {} logs (--allow-incomplete)", dir.display(), found.len());
        incomplete.push(IncompleteCollection { directory: dir.display().to_string(), problem, logs: found.len() });
    }
    Ok(incomplete)
}

/// The parts of a configuration that must agree across the episodes of one dataset: the world
/// (but the box-width range, which only draws scenarios) and the rewards.
fn dataset_key(config: &Config) -> String {
    format!("{}|{:?}", world_key(&config.world), config.rewards)
}

fn world_key(world: &WorldConfig) -> String {
    format!("{:?}", comparable_world(world))
}

/// The world without its box-width range, which only draws scenarios: what a dataset's logs and
/// `--config` must agree on.
fn comparable_world(world: &WorldConfig) -> WorldConfig {
    WorldConfig { box_inner_width_range_m: None, ..world.clone() }
}

/// Refuses `--config` when its world contradicts the logs' own: the logs were simulated in
/// theirs, so the rewards recomputed in another would silently be those of a different scene.
/// Names the first field that differs, with both values.
fn check_same_world(logs: &WorldConfig, logs_origin: &str, given: &WorldConfig, given_path: &Path) -> Result<()> {
    let table = |world: &WorldConfig| toml::Table::try_from(comparable_world(world)).unwrap_or_default();
    let (ours, theirs) = (table(given), table(logs));
    let mut keys: Vec<&String> = ours.keys().chain(theirs.keys()).collect();
    keys.sort();
    keys.dedup();
    for key in keys {
        let (a, b) = (ours.get(key), theirs.get(key));
        if a != b {
            let show = |v: Option<&toml::Value>| v.map_or("unset".to_string(), |v| v.to_string());
            return Err(Error::Input {
                path: given_path.to_path_buf(),
                problem: format!(
                    "sets world.{key} = {} but the logs were simulated with world.{key} = {} ({logs_origin}); \
                     --config may change only [rewards], since the logs' own world is the one they show",
                    show(a),
                    show(b)
                ),
            });
        }
    }
    Ok(())
}

fn decode(path: &Path, model: &RewardModel) -> Result<EpisodeRows> {
    let log = EpisodeLog::read(path)?;
    let resolution = model.frame().resolution;
    if log.resolution != resolution {
        return Err(Error::Input {
            path: path.to_path_buf(),
            problem: format!(
                "has {0} x {0} heightmaps but the dataset is {resolution} x {resolution} (logs of two resolutions are mixed)",
                log.resolution
            ),
        });
    }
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
    // A probe's "before" is the state it probes, its "after" the map the probe left.
    let probe_maps: Vec<f32> = log.probes.iter().flat_map(EpisodeLog::probe_heightmap).collect();
    let probe_rewards = log
        .probes
        .iter()
        .zip(probe_maps.chunks_exact(log.pixels().max(1)))
        .map(|(probe, after)| {
            let outcome = probe.outcome.as_ref().expect("checked by the reader");
            let step = probe.step as usize;
            model.transition_with_distances(
                log.heightmap(step),
                after,
                distances[step],
                model.mean_distance(after, box_u, box_v),
                outcome.new_in_box,
                outcome.new_on_floor,
            )
        })
        .collect();
    Ok(EpisodeRows {
        probe_rewards,
        probe_maps,
        box_side: log.meta("box_side")?,
        box_width_m: log.meta("box_inner_width_m")?,
        box_offset_m: log.meta("box_offset_m")?,
        box_u,
        box_v,
        rewards,
        log,
    })
}

/// Adds an episode's probes to the probes' Table I.
fn add_probe_table_i(table: &mut TableI, rows: &EpisodeRows) {
    table.pushes += rows.probe_rewards.len() as u64;
    table.leading_to_changes += rows.probe_rewards.iter().filter(|r| r.reward_change > 0.0).count() as u64;
    let outcomes = rows.log.probes.iter().filter_map(|p| p.outcome.as_ref());
    for outcome in outcomes {
        table.with_object_on_floor += (outcome.new_on_floor > 0) as u64;
        table.with_object_in_box += (outcome.new_in_box > 0) as u64;
    }
}

/// The `probes.parquet` rows of an episode whose experiences start at global index `first_index`.
fn probe_batch(schema: &SchemaRef, e: &EpisodeRows, episode_index: u32, first_index: u64) -> Result<RecordBatch> {
    let probes = &e.log.probes;
    let push = |p: &proto::Probe| p.push.as_ref().expect("checked by the reader").clone();
    let outcome = |p: &proto::Probe| p.outcome.as_ref().expect("checked by the reader").clone();
    let sources = DictionaryArray::<UInt8Type>::try_new(
        UInt8Array::from_iter_values(probes.iter().map(|p| match proto::PushSource::try_from(push(p).source) {
            Ok(proto::PushSource::Edge) => 1u8,
            Ok(proto::PushSource::Policy) => 2,
            _ => 0,
        })),
        Arc::new(StringArray::from(SOURCES.to_vec())),
    )
    .map_err(|e| Error::Invalid(format!("building action_source: {e}")))?;
    let width = e.log.pixels();
    let maps = e.probe_maps.clone();
    let item = Arc::new(Field::new("item", DataType::Float32, false));
    let next_heightmap = FixedSizeListArray::try_new(item, width as i32, Arc::new(Float32Array::from(maps)), None)
        .map_err(|e| Error::Invalid(format!("building a heightmap column: {e}")))?;
    let r = &e.probe_rewards;
    let columns: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(probes.iter().map(|p| first_index + p.step as u64))),
        Arc::new(UInt32Array::from_iter_values(probes.iter().map(|_| episode_index))),
        Arc::new(UInt32Array::from_iter_values(probes.iter().map(|p| p.step))),
        Arc::new(UInt32Array::from_iter_values(probes.iter().map(|p| p.probe))),
        Arc::new(BooleanArray::from_iter(probes.iter().map(|p| Some(outcome(p).on_table == 0)))),
        Arc::new(UInt8Array::from_iter_values(probes.iter().map(|p| push(p).rotation as u8))),
        Arc::new(UInt16Array::from_iter_values(probes.iter().map(|p| push(p).row as u16))),
        Arc::new(UInt16Array::from_iter_values(probes.iter().map(|p| push(p).col as u16))),
        Arc::new(sources),
        Arc::new(next_heightmap),
        Arc::new(UInt32Array::from_iter_values(r.iter().map(|r| r.change_pixels))),
        Arc::new(Float32Array::from_iter_values(r.iter().map(|r| r.reward_change))),
        Arc::new(Float32Array::from_iter_values(r.iter().map(|r| r.mean_dist))),
        Arc::new(Float32Array::from_iter_values(r.iter().map(|r| r.next_mean_dist))),
        Arc::new(Float32Array::from_iter_values(r.iter().map(|r| r.reward_dist))),
        Arc::new(UInt8Array::from_iter_values(probes.iter().map(|p| outcome(p).new_in_box as u8))),
        Arc::new(UInt8Array::from_iter_values(probes.iter().map(|p| outcome(p).new_on_floor as u8))),
        Arc::new(Float32Array::from_iter_values(r.iter().map(|r| r.reward_box))),
        Arc::new(Float32Array::from_iter_values(r.iter().map(|r| r.reward_push))),
    ];
    RecordBatch::try_new(schema.clone(), columns).map_err(|e| Error::Invalid(format!("building the probe rows: {e}")))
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

/// Removes temporary outputs if the stage fails before renaming them.
struct TempFiles(Vec<PathBuf>);

impl Drop for TempFiles {
    fn drop(&mut self) {
        for path in &self.0 {
            let _ = std::fs::remove_file(path);
        }
    }
}

/// The three output paths, after removing an interrupted run's temporary files; existing
/// outputs are refused without `--force`.
fn prepare_outputs(options: &ExtractOptions) -> Result<[PathBuf; 3]> {
    let outputs = [EXPERIENCES, EPISODES, DATASET].map(|name| options.out.join(name));
    crate::output::create_out_dir(&options.out)?;
    for path in outputs.iter().chain([&options.out.join(PROBES)]) {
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
    Ok(outputs)
}

/// The dataset's configuration: the first readable log's attached one, with `--config`'s
/// rewards when it is given (its world must be the logs' own).
fn reference_config(options: &ExtractOptions, files: &[PathBuf]) -> Result<(Config, String)> {
    let (mut config, origin) = logs_config(options, files)?;
    let Some(loaded) = &options.config else {
        return Ok((config, origin));
    };
    check_same_world(&config.world, &origin, &loaded.config.world, &loaded.path)?;
    config.rewards = loaded.config.rewards.clone();
    Ok((config, format!("{origin} with the rewards of {}", loaded.path.display())))
}

/// The first readable log's attached configuration, and where it came from.
fn logs_config(options: &ExtractOptions, files: &[PathBuf]) -> Result<(Config, String)> {
    for path in files {
        // Only the attachment: the log is decoded, and checked whole, with the others.
        match EpisodeLog::read_attached_config(path).and_then(|text| parse_attached_config(path, &text)) {
            Ok(config) => {
                let name = path.file_name().map(|n| n.to_string_lossy()).unwrap_or_default();
                return Ok((config, format!("{name} (attached config.toml)")));
            }
            Err(e) if options.skip_bad => {
                tracing::warn!("skipping {}: {e}", path.display());
            }
            Err(e) => return Err(e),
        }
    }
    Err(Error::Input {
        path: options.episodes_dirs[0].clone(),
        problem: "holds no readable episode log".into(),
    })
}

/// A decoded log that belongs in the dataset: the dataset's resolution, the reference world
/// and rewards (unless `--config` overrides them), a valid episode description.
fn check_log(rows: EpisodeRows, options: &ExtractOptions, reference: &Config, key: &str, config_origin: &str) -> Result<EpisodeRows> {
    // Its resolution was checked by `decode`, before the rewards read its maps.
    let path = &rows.log.path;
    let attached = attached_config(&rows.log)?;
    // With --config the rewards are its own; the world must still be every log's.
    let mismatch = match options.config {
        None => dataset_key(&attached) != key,
        Some(_) => world_key(&attached.world) != world_key(&reference.world),
    };
    if mismatch {
        return Err(Error::Input {
            path: path.clone(),
            problem: format!("was simulated with another world or reward configuration than {config_origin}"),
        });
    }
    rows.log.block_shapes()?;
    Ok(rows)
}

/// The `episodes.parquet` row of an episode whose pushes start at global index `first_index`.
fn episode_row(name: &str, rows: &EpisodeRows, episode_index: u32, first_index: u64) -> Result<EpisodeRow> {
    Ok(EpisodeRow {
        episode_index,
        seed: rows.log.meta("seed")?,
        first_index,
        length: rows.rewards.len() as u32,
        box_side: rows.box_side,
        box_offset_m: rows.box_offset_m,
        box_width_m: rows.box_width_m,
        box_u: rows.box_u as f32,
        box_v: rows.box_v as f32,
        block_shapes: rows.log.block_shapes()?,
        end_reason: rows.log.meta("end_reason")?,
        n_in_box: rows.log.meta("n_in_box")?,
        n_on_floor: rows.log.meta("n_on_floor")?,
        n_left_on_table: rows.log.meta("n_left_on_table")?,
        source_file: name.to_string(),
        source_sha256: rows.log.sha256.clone(),
    })
}

/// Runs the whole stage.
pub fn run(options: &ExtractOptions) -> Result<ExtractSummary> {
    if options.episodes_dirs.is_empty() {
        return Err(Error::Invalid("no episode directory given".into()));
    }
    let mut files = Vec::new();
    for dir in &options.episodes_dirs {
        files.extend(list_logs(dir)?);
    }
    // Episode order across directories as within one: by the global index in the file name.
    files.sort_by(|a, b| a.file_name().cmp(&b.file_name()).then_with(|| a.cmp(b)));
    let incomplete = check_collections(&files, options.allow_incomplete)?;
    let outputs = prepare_outputs(options)?;
    let mut skipped = Vec::new();
    let (config, config_origin) = reference_config(options, &files)?;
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
    let probe_schema = probe_schema(resolution);
    let probes_path = options.out.join(PROBES);
    let probes_tmp = temp_path(&probes_path);
    guard.0.push(probes_tmp.clone());
    // Opened with the first episode that has probes; a dataset without probes has no such file.
    let mut probe_writer: Option<ArrowWriter<File>> = None;
    let mut probe_table_i = TableI::default();
    let mut episode_rows: Vec<EpisodeRow> = Vec::new();
    let mut used_inputs: Vec<InputRecord> = Vec::new();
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
            let checked = result.and_then(|rows| check_log(rows, options, &config, &key, &config_origin));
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
            episode_rows.push(episode_row(name, rows, ep, table_i.pushes)?);
            let n = rows.rewards.len() as u64;
            table_i.pushes += n;
            table_i.leading_to_changes += rows.rewards.iter().filter(|r| r.reward_change > 0.0).count() as u64;
            table_i.with_object_on_floor += rows.log.outcomes.iter().filter(|o| o.new_on_floor > 0).count() as u64;
            table_i.with_object_in_box += rows.log.outcomes.iter().filter(|o| o.new_in_box > 0).count() as u64;
            input_bytes += rows.log.bytes;
            used_inputs.push(InputRecord {
                file: name.clone(),
                sha256: rows.log.sha256.clone(),
                episode_index: ep,
                seed: rows.log.meta("seed")?,
                driving_model_sha256: rows.log.metadata.get("model_weights_sha256").cloned(),
            });
            if !rows.log.probes.is_empty() {
                let first = table_i.pushes - n;
                add_probe_table_i(&mut probe_table_i, rows);
                if probe_writer.is_none() {
                    let file = File::create(&probes_tmp).map_err(|e| Error::io(&probes_tmp, e))?;
                    let properties = writer_properties(row_group_rows, None);
                    probe_writer = Some(ArrowWriter::try_new(file, probe_schema.clone(), Some(properties)).map_err(|e| parquet_error(&probes_tmp, e))?);
                }
                let batch = probe_batch(&probe_schema, rows, ep, first)?;
                probe_writer.as_mut().expect("opened above").write(&batch).map_err(|e| parquet_error(&probes_tmp, e))?;
            }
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
            path: options.episodes_dirs[0].clone(),
            problem: "no episode log could be used".into(),
        });
    }

    let config_sha = sha256_hex(config.to_toml().as_bytes());
    let provenance = DatasetProvenance {
        format: FORMAT.into(),
        pushbox_version: provenance::VERSION.into(),
        git_revision: provenance::git_revision().into(),
        config_source: config_origin.clone(),
        config_sha256: config_sha.clone(),
        rewards: rewards_record(&model),
        inputs: used_inputs,
        skipped: skipped.clone(),
        incomplete,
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

    let with_probes = match probe_writer {
        Some(mut writer) => {
            writer.append_key_value_metadata(KeyValue::new("pushbox".to_string(), provenance_json.clone()));
            writer.close().map_err(|e| parquet_error(&probes_tmp, e))?;
            true
        }
        None => false,
    };
    let heightmap_bytes = table_i.pushes * row_bytes as u64;
    let mut info = dataset_info(&config, &model, &schema, episode_rows.len() as u64, &table_i, provenance);
    if with_probes {
        info.files.probes = Some(PROBES.into());
        info.probe_table_i = Some(probe_table_i);
    }
    let dataset_tmp = temp_path(&outputs[2]);
    std::fs::write(&dataset_tmp, serde_json::to_vec_pretty(&info).expect("dataset info serializes"))
        .map_err(|e| Error::io(&dataset_tmp, e))?;
    // The probes first: the three tables are make's targets, so until the last of them is
    // renamed, make reruns the extraction, and by then the probes beside them are this run's.
    // (train refuses probes of another extraction in any case: see `check_probes_belong`.)
    if with_probes {
        std::fs::rename(&probes_tmp, &probes_path).map_err(|e| Error::io(&probes_path, e))?;
    } else if probes_path.exists() {
        // An earlier run's probes (replaced with --force) do not belong to this dataset.
        std::fs::remove_file(&probes_path).map_err(|e| Error::io(&probes_path, e))?;
    }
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

/// `dataset.json`: geometry, rewards, Table I, the columns and the provenance.
fn dataset_info(
    config: &Config,
    model: &RewardModel,
    schema: &SchemaRef,
    episodes: u64,
    table_i: &TableI,
    provenance: DatasetProvenance,
) -> DatasetInfo {
    let resolution = config.world.heightmap_resolution as usize;
    DatasetInfo {
        format: FORMAT.into(),
        pushbox_version: provenance::VERSION.into(),
        git_revision: provenance::git_revision().into(),
        resolution,
        pixel_size_m: model.frame().pixel_m(),
        workspace_side_m: config.world.workspace_side_m,
        table_side_m: config.world.table_side_m,
        table_height_m: config.world.table_height_m,
        hm2_box_height_m: config.world.hm2_box_height_m,
        rewards: rewards_record(model),
        total_episodes: episodes,
        total_pushes: table_i.pushes,
        table_i: table_i.clone(),
        files: DatasetFiles {
            experiences: EXPERIENCES.into(),
            episodes: EPISODES.into(),
            probes: None,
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
        probe_table_i: None,
        provenance,
    }
}

/// The reward parameters a dataset was computed with.
fn rewards_record(model: &RewardModel) -> RewardsRecord {
    let c = &model.config;
    RewardsRecord {
        change_threshold_m: c.change_threshold_m,
        tau_mask_px_224: c.tau_mask_px_224,
        tau_mask_px: model.tau_mask,
        object_threshold_m: c.object_threshold_m,
        distance_unit_m: c.distance_unit_m,
        box_reward: c.box_reward,
    }
}
