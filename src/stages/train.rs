//! The `train` stage: offline training of SHead / TNets / MHead on an experience table (paper
//! Sec. II-D, III-A). Seeded 85/15 split by episode, Adam, the multi-task loss with the Gaussian
//! kernel, early stopping on the plain validation loss with the best weights kept, a checkpoint
//! after every epoch (`--resume` continues bit for bit), and the model directory
//! (`config.json`, `weights.safetensors`, `metrics.parquet`).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{ArrayRef, BooleanArray, Float64Array, RecordBatch, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::store::{BurnpackStore, ModuleSnapshot};
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::{LoadedConfig, LossTerm, TrainConfig};
use crate::error::{Error, Result};
use crate::model::data::{split_by_episode, ExperienceTable, Experiences};
use crate::model::device::ComputeDevice;
use crate::model::fast::Kernels;
use crate::model::free_space::FreeSpace;
use crate::model::input::{BoxInfo, InputEncoder};
use crate::model::symmetry::Symmetry;
use crate::model::loss::{action_weights, weighted_bce_with_logits, weighted_mse};
use crate::model::network::Outputs;
use crate::model::saved::{
    check_complete, network_configs, tensor_naming, DataInfo, ModelCard, PushModel, TrainResult, CARD_FILE,
    CARD_FORMAT, CARD_FORMAT_VERSION, METRICS_FILE, WEIGHTS_FILE,
};
use crate::output::{temp_path, write_atomic};
use crate::provenance;
use crate::seed::splitmix64;
use crate::sim::frame::HeightmapFrame;

const CHECKPOINT_DIR: &str = "checkpoint";
const STATE_FILE: &str = "state.json";
const MODEL_CHECKPOINT: &str = "model.bpk";
const BEST_CHECKPOINT: &str = "best.bpk";
const AVERAGE_CHECKPOINT: &str = "average.bpk";
const TARGET_CHECKPOINT: &str = "target.bpk";
const OPTIMIZER_CHECKPOINT: &str = "optimizer.bpk";
/// Mixed into the epoch seed for the augmentation stream.
const AUGMENT_STREAM: u64 = 0x5379_6D6D_6574_7279;

/// What `pushbox train` was asked to do.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// The configuration, command-line overrides already applied to its `train` section.
    pub config: LoadedConfig,
    pub data: PathBuf,
    pub out: PathBuf,
    pub force: bool,
    pub resume: bool,
    /// Stop (with a checkpoint to resume from) after this many epochs of this invocation.
    pub stop_after: Option<u32>,
    pub jobs: Option<usize>,
    /// Where the network trains; the CPU is the reference that reproduces bit for bit.
    pub device: ComputeDevice,
    pub progress: bool,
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
    fn term(&self, term: LossTerm) -> Option<f64> {
        match term {
            LossTerm::Q => self.q,
            LossTerm::Qm => self.qm,
            LossTerm::M => self.m,
        }
    }

    fn term_mut(&mut self, term: LossTerm) -> &mut Option<f64> {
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

/// What is saved after every epoch to resume from.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct CheckpointState {
    fingerprint: String,
    epochs_done: u32,
    optimizer_steps: u64,
    best_epoch: u32,
    best_validation_loss: f64,
    epochs_without_improvement: u32,
    train_seconds: f64,
    metrics: Vec<EpochMetrics>,
}

/// The outcome of one invocation.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    pub metrics: Vec<EpochMetrics>,
    /// False when `stop_after` paused the run before it ended.
    pub finished: bool,
    pub best_epoch: u32,
    pub best_validation_loss: f64,
    pub stop_reason: String,
    pub train_rows: usize,
    pub validation_rows: usize,
}

fn output_owned(name: &str) -> bool {
    matches!(name, CARD_FILE | WEIGHTS_FILE | METRICS_FILE | CHECKPOINT_DIR) || name == format!("{CHECKPOINT_DIR}.tmp")
}

/// Runs `train` on a pool of `options.jobs` threads.
pub fn run(options: &TrainOptions) -> Result<TrainSummary> {
    crate::progress::worker_pool(options.jobs)?.install(|| Trainer::start(options)?.train())
}

/// One minibatch as tensors' raw data.
struct Batch {
    size: usize,
    input: Vec<f32>,
    next_input: Option<Vec<f32>>,
    p_box: Vec<f32>,
    actions: Vec<(u32, u32, u32)>,
    reward_push: Vec<f32>,
    reward_change: Vec<f32>,
    bootstrap: Vec<f32>,
    /// [batch, 16, res, res]: each experience's free-space pushes, weighted 1 / their count.
    free_weights: Option<Vec<f32>>,
    /// [batch, res, res]: each experience's fingertip start height per pixel, for the kernel's
    /// start-height tolerance.
    start_heights: Option<Vec<f32>>,
}

/// The fingertip start heights of every pixel, as the simulator reads them (train.
/// kernel_start_height_tolerance_m).
#[derive(Debug, Clone, Copy)]
struct StartHeights {
    frame: HeightmapFrame,
    window_m: f64,
    tolerance: f32,
}

impl StartHeights {
    /// Each row's map under its symmetry, [rows, res, res]; rows are independent, so the
    /// parallel fill is exact.
    fn maps(&self, rows: &Experiences, symmetry: &(dyn Fn(usize) -> Symmetry + Sync)) -> Vec<f32> {
        use rayon::prelude::*;
        let plane = rows.resolution * rows.resolution;
        let mut out = vec![0.0f32; rows.len() * plane];
        out.par_chunks_mut(plane).enumerate().for_each(|(row, dst)| {
            let heights = self.frame.window_maxima(rows.heightmap(row), self.window_m);
            // The window is a square centred on the pixel, so it commutes with the symmetries.
            symmetry(row).plane_into(&heights, rows.resolution, dst);
        });
        out
    }
}

impl Batch {
    /// `symmetries`: one per row, applied to everything the row contributes (training's
    /// augmentation); None leaves the rows as recorded.
    fn new(
        rows: &Experiences,
        encoder: &InputEncoder,
        with_next: bool,
        free_space: Option<&FreeSpace>,
        start_heights: Option<&StartHeights>,
        symmetries: Option<&[Symmetry]>,
    ) -> Self {
        let n = rows.len();
        let res = rows.resolution;
        let plane = res * res;
        let symmetry = |row: usize| symmetries.map_or(Symmetry::IDENTITY, |s| s[row]);
        let mut input = Vec::with_capacity(n * plane);
        let mut next_input = with_next.then(|| Vec::with_capacity(n * plane));
        let mut p_box = Vec::with_capacity(2 * n);
        let mut scratch = vec![0.0f32; plane];
        let transform_last = |data: &mut Vec<f32>, g: Symmetry, scratch: &mut Vec<f32>| {
            if g != Symmetry::IDENTITY {
                let start = data.len() - plane;
                g.plane_into(&data[start..], res, scratch);
                data[start..].copy_from_slice(scratch);
            }
        };
        for row in 0..n {
            let g = symmetry(row);
            let info = rows.box_info(row);
            encoder.push_input(&mut input, rows.heightmap(row), &info);
            transform_last(&mut input, g, &mut scratch);
            if let Some(next) = next_input.as_mut() {
                encoder.push_input(next, rows.next_heightmap(row), &info);
                transform_last(next, g, &mut scratch);
            }
            let (u, v) = g.uv(info.uv[0], info.uv[1], res);
            let moved = BoxInfo { uv: [u, v], side: g.side(info.side), ..info };
            p_box.extend(encoder.normalized_p_box(&moved));
        }
        Self {
            size: n,
            input,
            next_input,
            p_box,
            actions: (0..n).map(|row| symmetry(row).action(rows.action[row], res)).collect(),
            reward_push: rows.reward_push.clone(),
            reward_change: rows.reward_change.clone(),
            bootstrap: rows.terminated.iter().map(|&t| if t { 0.0 } else { 1.0 }).collect(),
            free_weights: free_space.map(|space| free_space_weights(space, rows, &symmetry)),
            start_heights: start_heights.map(|heights| heights.maps(rows, &symmetry)),
        }
    }

    fn heightmaps(&self, data: &[f32], resolution: usize, device: &Device) -> Tensor<4> {
        Tensor::from_data(TensorData::new(data.to_vec(), [self.size, 1, resolution, resolution]), device)
    }

    fn p_box(&self, device: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(self.p_box.clone(), [self.size, 2]), device)
    }
}

/// Each row's free-space map, normalized so that an experience's weights sum to one (all zero
/// when no push of its state is free). Rows are independent, so the parallel fill is exact.
fn free_space_weights(space: &FreeSpace, rows: &Experiences, symmetry: &(dyn Fn(usize) -> Symmetry + Sync)) -> Vec<f32> {
    use rayon::prelude::*;
    let per_row = crate::sim::ROTATIONS as usize * rows.resolution * rows.resolution;
    let mut weights = vec![0.0f32; rows.len() * per_row];
    weights.par_chunks_mut(per_row).enumerate().for_each(|(row, out)| {
        let g = symmetry(row);
        if g == Symmetry::IDENTITY {
            space.map_into(rows.heightmap(row), out);
        } else {
            g.action_map_into(&space.map(rows.heightmap(row)), rows.resolution, out);
        }
        let free = out.iter().filter(|&&v| v > 0.0).count();
        if free > 0 {
            let w = 1.0 / free as f32;
            out.iter_mut().for_each(|v| *v *= w);
        }
    });
    weights
}

/// Where batches come from: the whole table in memory, or its row groups streamed through a
/// shuffle buffer.
enum Source {
    Memory(Experiences),
    Stream(ExperienceTable),
}

/// Yields the batches of one pass over one split.
struct Batches<'a> {
    source: &'a Source,
    keep: &'a BTreeSet<u32>,
    batch_size: usize,
    rng: ChaCha8Rng,
    /// Memory: the rows of the split in visiting order.
    order: Vec<usize>,
    position: usize,
    /// Stream: row groups in visiting order, the one being read, and the shuffle buffer.
    groups: Vec<usize>,
    next_group: usize,
    current: Option<(Experiences, usize)>,
    buffer: Experiences,
    capacity: usize,
}

impl<'a> Batches<'a> {
    /// `shuffle`: visit rows in a random order drawn from `rng` (training); else in table order.
    fn new(source: &'a Source, keep: &'a BTreeSet<u32>, rows: &[usize], batch_size: usize, capacity: usize, shuffle: bool, mut rng: ChaCha8Rng) -> Self {
        let mut order = Vec::new();
        let mut groups = Vec::new();
        let resolution;
        match source {
            Source::Memory(all) => {
                resolution = all.resolution;
                order = rows.to_vec();
                if shuffle {
                    rand::seq::SliceRandom::shuffle(order.as_mut_slice(), &mut rng);
                }
            }
            Source::Stream(table) => {
                resolution = table.resolution;
                groups = (0..table.row_group_rows.len()).collect();
                if shuffle {
                    rand::seq::SliceRandom::shuffle(groups.as_mut_slice(), &mut rng);
                }
            }
        }
        Self {
            source,
            keep,
            batch_size,
            rng,
            order,
            position: 0,
            groups,
            next_group: 0,
            current: None,
            buffer: Experiences::empty(resolution),
            capacity: if shuffle { capacity.max(1) } else { 1 },
        }
    }

    fn next_batch(&mut self) -> Result<Option<Experiences>> {
        match self.source {
            Source::Memory(all) => {
                if self.position >= self.order.len() {
                    return Ok(None);
                }
                let end = (self.position + self.batch_size).min(self.order.len());
                let mut batch = Experiences::empty(all.resolution);
                for &row in &self.order[self.position..end] {
                    batch.push_row(all, row);
                }
                self.position = end;
                Ok(Some(batch))
            }
            Source::Stream(table) => {
                let mut batch = Experiences::empty(table.resolution);
                while batch.len() < self.batch_size {
                    self.fill_buffer(table)?;
                    if self.buffer.is_empty() {
                        break;
                    }
                    let pick = self.rng.random_range(0..self.buffer.len());
                    batch.push_row(&self.buffer, pick);
                    self.buffer.swap_remove(pick);
                }
                Ok((!batch.is_empty()).then_some(batch))
            }
        }
    }

    fn fill_buffer(&mut self, table: &ExperienceTable) -> Result<()> {
        while self.buffer.len() < self.capacity {
            if self.current.as_ref().is_none_or(|(group, next)| *next >= group.len()) {
                if self.next_group >= self.groups.len() {
                    return Ok(());
                }
                let group = self.groups[self.next_group];
                self.next_group += 1;
                self.current = Some((table.load(Some(vec![group]))?, 0));
                continue;
            }
            let (group, next) = self.current.as_mut().expect("checked above");
            if self.keep.contains(&group.episode[*next]) {
                self.buffer.push_row(group, *next);
            }
            *next += 1;
        }
        Ok(())
    }
}

struct Trainer<'o> {
    options: &'o TrainOptions,
    train_config: TrainConfig,
    losses: Vec<LossTerm>,
    encoder: InputEncoder,
    resolution: usize,
    sigma_px: Option<f64>,
    /// Set when train.free_space_weight > 0.
    free_space: Option<FreeSpace>,
    /// Set when the kernel is on and train.kernel_start_height_tolerance_m is set.
    start_heights: Option<StartHeights>,
    table: ExperienceTable,
    source: Source,
    train_rows: Vec<usize>,
    validation_rows: Vec<usize>,
    train_episodes: BTreeSet<u32>,
    validation_episodes: BTreeSet<u32>,
    data_sha256: String,
    fingerprint: String,
    device: Device,
    inference_device: Device,
    model: PushModel,
    best: PushModel,
    /// With train.ema_decay > 0: the moving average of the weights, which is validated and kept.
    average: Option<PushModel>,
    target: Option<PushModel>,
    optimizer: ModuleOptimizer,
    state: CheckpointState,
}

fn file_sha256(path: &Path) -> Result<String> {
    use sha2::{Digest, Sha256};
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut hasher = Sha256::new();
    std::io::copy(&mut file, &mut hasher).map_err(|e| Error::io(path, e))?;
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

fn burnpack_bytes(model: &PushModel) -> Result<Vec<u8>> {
    let mut store = BurnpackStore::from_bytes(None);
    model
        .save_into(&mut store)
        .map_err(|e| Error::Invalid(format!("cannot serialize a checkpoint: {e}")))?;
    let bytes = store
        .get_bytes()
        .map_err(|e| Error::Invalid(format!("cannot serialize a checkpoint: {e}")))?;
    Ok(bytes.to_vec())
}

fn load_burnpack(model: &mut PushModel, path: &Path) -> Result<()> {
    let mut store = BurnpackStore::from_file(path);
    let result = model.load_from(&mut store).map_err(|e| Error::Input {
        path: path.to_path_buf(),
        problem: format!("is not a readable checkpoint: {e}"),
    })?;
    check_complete(path, &result)
}

impl<'o> Trainer<'o> {
    fn start(options: &'o TrainOptions) -> Result<Self> {
        // Before anything is read or written: a device this binary cannot use is a usage error.
        let inference_device = options.device.burn()?;
        let config = &options.config.config;
        let train_config = config.train.clone();
        let resolution = config.world.heightmap_resolution as usize;
        let table = ExperienceTable::open(&options.data, resolution)?;
        let (train_rows, validation_rows) =
            split_by_episode(&table.episodes, train_config.validation_fraction, train_config.seed).map_err(|problem| {
                Error::Input {
                    path: options.data.clone(),
                    problem: format!("cannot be split for training: {problem}"),
                }
            })?;
        let episodes_of = |rows: &[usize]| rows.iter().map(|&r| table.episodes[r]).collect::<BTreeSet<u32>>();
        let (train_episodes, validation_episodes) = (episodes_of(&train_rows), episodes_of(&validation_rows));
        let data_sha256 = file_sha256(&options.data)?;
        let fingerprint = crate::provenance::sha256_hex(
            serde_json::json!({
                "train": train_config,
                "world": config.world,
                "data_sha256": data_sha256,
            })
            .to_string()
            .as_bytes(),
        );

        let checkpoint = options.out.join(CHECKPOINT_DIR);
        let resume_from = if options.resume {
            let dir = [checkpoint.clone(), options.out.join(format!("{CHECKPOINT_DIR}.tmp"))]
                .into_iter()
                .find(|dir| dir.join(STATE_FILE).is_file())
                .ok_or_else(|| Error::Output {
                    path: options.out.clone(),
                    problem: "holds no checkpoint to resume from (checkpoint/state.json); start without --resume".into(),
                })?;
            let text = std::fs::read_to_string(dir.join(STATE_FILE)).map_err(|e| Error::io(dir.join(STATE_FILE), e))?;
            let state: CheckpointState = serde_json::from_str(&text).map_err(|e| Error::Input {
                path: dir.join(STATE_FILE),
                problem: format!("is not a pushbox checkpoint: {e}"),
            })?;
            if state.fingerprint != fingerprint {
                return Err(Error::Output {
                    path: options.out.clone(),
                    problem: "holds a checkpoint of a run with other data or [train]/[world] settings; resume with the \
                              same --data, config and flags, or start over with --force"
                        .into(),
                });
            }
            Some((dir, state))
        } else {
            crate::output::prepare_dir(&options.out, options.force, output_owned)?;
            None
        };

        let source = if table.heightmap_bytes() <= train_config.memory_budget_mib << 20 {
            tracing::info!(
                "loading {} rows ({:.0} MiB of heightmaps) into memory",
                table.rows(),
                table.heightmap_bytes() as f64 / (1 << 20) as f64
            );
            Source::Memory(table.load(None)?)
        } else {
            tracing::info!(
                "streaming {} rows ({:.0} MiB of heightmaps, over train.memory_budget_mib) by row group through a \
                 {}-row shuffle buffer",
                table.rows(),
                table.heightmap_bytes() as f64 / (1 << 20) as f64,
                train_config.shuffle_buffer_rows
            );
            Source::Stream(table.clone())
        };

        let device = inference_device.clone().autodiff();
        device.seed(train_config.seed);
        if train_config.kernels == Kernels::Fast && !options.device.runs_fast_kernels() {
            tracing::info!("training on {}: burn's own ops (pushbox's kernels are CPU-only)", options.device);
        }
        let (net_config, mask_config) = network_configs(&train_config, resolution);
        let mut model = PushModel::new(&net_config, mask_config.as_ref(), &device).with_kernels(train_config.kernels);
        let mut best = model.valid();
        let mut target = (train_config.gamma > 0.0).then(|| model.valid());
        let mut average = (train_config.ema_decay > 0.0).then(|| model.valid());
        let mut optimizer = AdamConfig::new().init();
        let state = match resume_from {
            Some((dir, state)) => {
                load_burnpack(&mut model, &dir.join(MODEL_CHECKPOINT))?;
                load_burnpack(&mut best, &dir.join(BEST_CHECKPOINT))?;
                if let Some(target) = target.as_mut() {
                    load_burnpack(target, &dir.join(TARGET_CHECKPOINT))?;
                }
                if let Some(average) = average.as_mut() {
                    load_burnpack(average, &dir.join(AVERAGE_CHECKPOINT))?;
                }
                let path = dir.join(OPTIMIZER_CHECKPOINT);
                optimizer = optimizer.load(&path).map_err(|e| Error::Input {
                    path: path.clone(),
                    problem: format!("is not a readable optimizer checkpoint: {e}"),
                })?;
                tracing::info!("resuming after epoch {} from {}", state.epochs_done, dir.display());
                state
            }
            None => CheckpointState {
                fingerprint: fingerprint.clone(),
                epochs_done: 0,
                optimizer_steps: 0,
                best_epoch: 0,
                best_validation_loss: f64::INFINITY,
                epochs_without_improvement: 0,
                train_seconds: 0.0,
                metrics: Vec::new(),
            },
        };
        let frame = HeightmapFrame::new(resolution, config.world.workspace_side_m);
        let sigma_px = train_config.kernel_sigma_px_224.map(|sigma| frame.from_paper_px(sigma));
        Ok(Self {
            options,
            losses: train_config.effective_losses(),
            encoder: InputEncoder::new(&config.world, &train_config, train_config.encoding),
            resolution,
            sigma_px,
            free_space: (train_config.free_space_weight > 0.0).then(|| FreeSpace::new(&config.world)),
            start_heights: train_config
                .kernel_start_height_tolerance_m
                .filter(|_| sigma_px.is_some())
                .map(|tolerance| StartHeights { frame, window_m: config.world.push_height_window_m, tolerance: tolerance as f32 }),
            train_config,
            table,
            source,
            train_rows,
            validation_rows,
            train_episodes,
            validation_episodes,
            data_sha256,
            fingerprint,
            device,
            inference_device,
            model,
            best,
            average,
            target,
            optimizer,
            state,
        })
    }

    fn epoch_rng(&self, epoch: u32) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(splitmix64(self.train_config.seed ^ splitmix64(epoch as u64)))
    }

    /// The scheduled step size of optimizer step `step` (0-based).
    fn learning_rate_at(&self, step: u64) -> f64 {
        let planned = self.train_config.epochs as u64 * self.batches_per_epoch();
        self.train_config.learning_rate_schedule.rate(self.train_config.learning_rate, step, planned)
    }

    fn batches_per_epoch(&self) -> u64 {
        let full = self.train_rows.len().div_ceil(self.train_config.batch_size) as u64;
        self.train_config.max_batches_per_epoch.map_or(full, |cap| cap.min(full))
    }

    fn train(mut self) -> Result<TrainSummary> {
        let epochs = self.train_config.epochs;
        let mut run_this_time = 0u32;
        let mut stop_reason = "max_epochs".to_string();
        if self.state.epochs_without_improvement >= self.train_config.patience {
            stop_reason = "early_stopping".into();
        }
        tracing::info!(
            "training {} ({:?}, losses {}) on {} rows / {} episodes, validating on {} rows / {} episodes",
            self.train_config.model.name(),
            self.train_config.encoding,
            self.losses.iter().map(|t| t.name()).collect::<Vec<_>>().join(","),
            self.train_rows.len(),
            self.train_episodes.len(),
            self.validation_rows.len(),
            self.validation_episodes.len()
        );
        while self.state.epochs_done < epochs && stop_reason != "early_stopping" {
            if self.options.stop_after.is_some_and(|n| run_this_time >= n) {
                let summary = self.summary(false, "paused".into());
                tracing::info!(
                    "paused after epoch {} (--stop-after); continue with --resume",
                    self.state.epochs_done
                );
                return Ok(summary);
            }
            let epoch = self.state.epochs_done + 1;
            let started = Instant::now();
            let (train, samples) = self.train_epoch(epoch)?;
            let train_seconds = started.elapsed().as_secs_f64();
            let validation = self.validate()?;
            let seconds = started.elapsed().as_secs_f64();
            let last_rate = self.learning_rate_at(self.state.optimizer_steps.saturating_sub(1));
            let improved = validation.total < self.state.best_validation_loss;
            if improved {
                self.best = self.validated_model();
                self.state.best_epoch = epoch;
                self.state.best_validation_loss = validation.total;
                self.state.epochs_without_improvement = 0;
            } else {
                self.state.epochs_without_improvement += 1;
            }
            tracing::info!(
                "epoch {epoch}/{epochs}: train loss {:.5}, validation loss {:.5}{}, {:.1} s training ({:.2} samples/s) + {:.1} s validation",
                train.total,
                validation.total,
                if improved { " (best)" } else { "" },
                train_seconds,
                samples as f64 / train_seconds,
                seconds - train_seconds
            );
            self.state.metrics.push(EpochMetrics {
                epoch,
                train,
                validation,
                learning_rate: last_rate,
                train_samples: samples,
                seconds,
                train_seconds,
                samples_per_s: samples as f64 / train_seconds,
                improved,
            });
            self.state.epochs_done = epoch;
            self.state.train_seconds += seconds;
            if self.state.epochs_without_improvement >= self.train_config.patience {
                stop_reason = "early_stopping".into();
                tracing::info!(
                    "early stopping: no lower validation loss for {} epochs; keeping epoch {}",
                    self.train_config.patience,
                    self.state.best_epoch
                );
            }
            run_this_time += 1;
            self.save_checkpoint()?;
        }
        self.write_outputs(&stop_reason)?;
        Ok(self.summary(true, stop_reason))
    }

    fn summary(&self, finished: bool, stop_reason: String) -> TrainSummary {
        TrainSummary {
            metrics: self.state.metrics.clone(),
            finished,
            best_epoch: self.state.best_epoch,
            best_validation_loss: self.state.best_validation_loss,
            stop_reason,
            train_rows: self.train_rows.len(),
            validation_rows: self.validation_rows.len(),
        }
    }

    /// The regression target y = R^p + gamma (1 - terminated) Q_target(s', argmax_a' score(s', a')),
    /// the double-DQN target of Eq. 4 with the variant's own score map choosing a'.
    fn targets(&self, batch: &Batch) -> Vec<f32> {
        let gamma = self.train_config.gamma as f32;
        let (Some(target), Some(next)) = (self.target.as_ref(), batch.next_input.as_ref()) else {
            return batch.reward_push.clone();
        };
        let device = &self.inference_device;
        let next_hm = batch.heightmaps(next, self.resolution, device);
        let p_box = batch.p_box(device);
        let plane = crate::sim::ROTATIONS as usize * self.resolution * self.resolution;
        let online = self.model.valid();
        let choice: Tensor<2, Int> = online
            .forward(next_hm.clone(), p_box.clone())
            .score()
            .reshape([batch.size, plane])
            .argmax(1);
        let q_target = target.forward(next_hm, p_box).q.expect("every variant's `net` has a Q head");
        let values: Vec<f32> = q_target
            .reshape([batch.size, plane])
            .gather(1, choice)
            .into_data()
            .try_to_vec::<f32>()
            .expect("float data");
        (0..batch.size)
            .map(|i| batch.reward_push[i] + gamma * batch.bootstrap[i] * values[i])
            .collect()
    }

    /// The loss terms on one batch's outputs; `kernel` applies the Gaussian kernel where configured.
    fn loss_terms(&self, outputs: &Outputs, batch: &Batch, y: Vec<f32>, kernel: bool, device: &Device) -> Vec<(LossTerm, Tensor<1>)> {
        let plain = action_weights(&batch.actions, self.resolution, None, None, device);
        let same_start = match (&batch.start_heights, &self.start_heights) {
            (Some(maps), Some(heights)) => Some((maps.as_slice(), heights.tolerance)),
            _ => None,
        };
        let kernel_weights = (kernel && self.sigma_px.is_some())
            .then(|| action_weights(&batch.actions, self.resolution, self.sigma_px, same_start, device));
        let weights_for = |term: LossTerm| match &kernel_weights {
            Some(w) if self.train_config.kernel_terms.contains(&term) => w.clone(),
            _ => plain.clone(),
        };
        let y = Tensor::<1>::from_data(TensorData::new(y, [batch.size]), device);
        let change = Tensor::<1>::from_data(TensorData::new(batch.reward_change.clone(), [batch.size]), device);
        let term_loss = |term: LossTerm, target: Tensor<1>, label: Tensor<1>, weights: Tensor<4>| match term {
            LossTerm::Q => weighted_mse(outputs.q.clone().expect("Q head"), target, weights),
            LossTerm::Qm => weighted_mse(outputs.q_masked().expect("both heads"), target, weights),
            LossTerm::M => weighted_bce_with_logits(outputs.mask_logits.clone().expect("mask head"), label, weights),
        };
        // Free-space pushes have the exact labels y = 0 and R^c = 0.
        let free = batch.free_weights.as_ref().map(|w| {
            let shape = [batch.size, crate::sim::ROTATIONS as usize, self.resolution, self.resolution];
            (Tensor::<4>::from_data(TensorData::new(w.clone(), shape), device), Tensor::<1>::zeros([batch.size], device))
        });
        let free_weight = self.train_config.free_space_weight as f32;
        self.losses
            .iter()
            .map(|&term| {
                let mut value = term_loss(term, y.clone(), change.clone(), weights_for(term));
                if let Some((weights, zeros)) = &free {
                    value = value + term_loss(term, zeros.clone(), zeros.clone(), weights.clone()).mul_scalar(free_weight);
                }
                (term, value)
            })
            .collect()
    }

    fn train_epoch(&mut self, epoch: u32) -> Result<(TermLosses, u64)> {
        let total_batches = self.batches_per_epoch();
        let bar = crate::progress::progress_bar("train", "batches", total_batches, self.options.progress);
        let rng = self.epoch_rng(epoch);
        // Its own stream, so that turning augmentation on leaves the batch order as it was.
        let mut augment_rng = ChaCha8Rng::seed_from_u64(splitmix64(self.epoch_rng(epoch).random::<u64>() ^ AUGMENT_STREAM));
        let with_next = self.target.is_some();
        let mut sums = TermLosses::default();
        let (mut batches_done, mut samples) = (0u64, 0u64);
        let source = std::mem::replace(&mut self.source, Source::Memory(Experiences::default()));
        let train_episodes = self.train_episodes.clone();
        let result = (|| -> Result<()> {
            let mut batches = Batches::new(
                &source,
                &train_episodes,
                &self.train_rows,
                self.train_config.batch_size,
                self.train_config.shuffle_buffer_rows,
                true,
                rng,
            );
            while batches_done < total_batches {
                let Some(rows) = batches.next_batch()? else { break };
                let symmetries: Option<Vec<Symmetry>> = self
                    .train_config
                    .symmetry_augmentation
                    .then(|| (0..rows.len()).map(|_| Symmetry::from_index(augment_rng.random_range(0..8))).collect());
                let batch = Batch::new(
                    &rows,
                    &self.encoder,
                    with_next,
                    self.free_space.as_ref(),
                    self.start_heights.as_ref(),
                    symmetries.as_deref(),
                );
                let y = self.targets(&batch);
                let device = self.device.clone();
                let outputs = self.model.forward(
                    batch.heightmaps(&batch.input, self.resolution, &device),
                    batch.p_box(&device),
                );
                let terms = self.loss_terms(&outputs, &batch, y, true, &device);
                let mut loss: Option<Tensor<1>> = None;
                for (term, value) in &terms {
                    let scalar: f32 = value.clone().into_scalar();
                    *sums.term_mut(*term) = Some(sums.term(*term).unwrap_or(0.0) + scalar as f64);
                    let weighted = value.clone().mul_scalar(self.train_config.loss_weights[term.index()] as f32);
                    loss = Some(match loss {
                        Some(l) => l + weighted,
                        None => weighted,
                    });
                }
                let loss = loss.expect("at least one loss term");
                let value: f32 = loss.clone().into_scalar();
                if !value.is_finite() {
                    return Err(Error::Invalid(format!(
                        "the training loss became {value} in epoch {epoch}, batch {} (terms: {}); lower \
                         train.learning_rate or check the data; the last checkpoint (after epoch {}) is kept",
                        batches_done + 1,
                        terms
                            .iter()
                            .map(|(t, v)| format!("{} {}", t.name(), v.clone().into_scalar::<f32>()))
                            .collect::<Vec<_>>()
                            .join(", "),
                        self.state.epochs_done
                    )));
                }
                sums.total += value as f64;
                let grads = GradientsParams::from_grads(loss.backward(), &self.model);
                let model = std::mem::replace(&mut self.model, self.best.clone());
                let rate = self.learning_rate_at(self.state.optimizer_steps);
                self.model = self.optimizer.step(rate, model, grads);
                if let Some(average) = self.average.take() {
                    self.average = Some(crate::model::averaging::blend(average, &self.model.valid(), self.train_config.ema_decay));
                }
                self.state.optimizer_steps += 1;
                if self.target.is_some() && self.state.optimizer_steps % self.train_config.target_update_steps == 0 {
                    self.target = Some(self.model.valid());
                }
                batches_done += 1;
                samples += batch.size as u64;
                bar.inc(1);
                bar.set_message(format!(
                    "epoch {epoch}/{} loss {:.4}",
                    self.train_config.epochs,
                    sums.total / batches_done as f64
                ));
            }
            Ok(())
        })();
        self.source = source;
        bar.finish_and_clear();
        result?;
        if batches_done == 0 {
            return Err(Error::Input {
                path: self.options.data.clone(),
                problem: "gave no training batch".into(),
            });
        }
        let mean = |v: Option<f64>| v.map(|s| s / batches_done as f64);
        Ok((
            TermLosses {
                total: sums.total / batches_done as f64,
                q: mean(sums.q),
                qm: mean(sums.qm),
                m: mean(sums.m),
            },
            samples,
        ))
    }

    /// Validation loss at the performed action only (paper footnote 1), inference mode.
    /// The weights that are validated and kept: the moving average when there is one. A copy
    /// that shares nothing: `clone` would share the batch-norm running statistics, which
    /// `averaging::blend` updates in place.
    fn validated_model(&self) -> PushModel {
        match &self.average {
            Some(average) => average.valid(),
            None => self.model.valid(),
        }
    }

    fn validate(&mut self) -> Result<TermLosses> {
        let model = self.validated_model();
        let device = self.inference_device.clone();
        let source = std::mem::replace(&mut self.source, Source::Memory(Experiences::default()));
        let validation_episodes = self.validation_episodes.clone();
        let mut sums = TermLosses::default();
        let mut count = 0usize;
        let result = (|| -> Result<()> {
            let mut batches = Batches::new(
                &source,
                &validation_episodes,
                &self.validation_rows,
                self.train_config.batch_size,
                1,
                false,
                ChaCha8Rng::seed_from_u64(0),
            );
            let limit = self.train_config.max_validation_batches.unwrap_or(u64::MAX);
            let mut done = 0u64;
            while done < limit {
                let Some(rows) = batches.next_batch()? else { break };
                done += 1;
                let batch = Batch::new(&rows, &self.encoder, self.target.is_some(), None, None, None);
                let y = self.targets(&batch);
                let outputs = model.forward(batch.heightmaps(&batch.input, self.resolution, &device), batch.p_box(&device));
                for (term, value) in self.loss_terms(&outputs, &batch, y, false, &device) {
                    let scalar: f32 = value.into_scalar();
                    let weighted = scalar as f64 * batch.size as f64;
                    *sums.term_mut(term) = Some(sums.term(term).unwrap_or(0.0) + weighted);
                    sums.total += weighted * self.train_config.loss_weights[term.index()];
                }
                count += batch.size;
            }
            Ok(())
        })();
        self.source = source;
        result?;
        if count == 0 {
            return Err(Error::Input {
                path: self.options.data.clone(),
                problem: "gave an empty validation split".into(),
            });
        }
        let mean = |v: Option<f64>| v.map(|s| s / count as f64);
        let losses = TermLosses {
            total: sums.total / count as f64,
            q: mean(sums.q),
            qm: mean(sums.qm),
            m: mean(sums.m),
        };
        if !losses.total.is_finite() {
            return Err(Error::Invalid(format!(
                "the validation loss became {} after epoch {}; lower train.learning_rate",
                losses.total,
                self.state.epochs_done + 1
            )));
        }
        Ok(losses)
    }

    /// Writes the checkpoint into `checkpoint.tmp/` and swaps it in, so a kill at any moment
    /// leaves one complete checkpoint.
    fn save_checkpoint(&self) -> Result<()> {
        let dir = self.options.out.join(CHECKPOINT_DIR);
        let temp = temp_path(&dir);
        if temp.exists() {
            std::fs::remove_dir_all(&temp).map_err(|e| Error::io(&temp, e))?;
        }
        std::fs::create_dir_all(&temp).map_err(|e| Error::io(&temp, e))?;
        let write = |name: &str, bytes: &[u8]| std::fs::write(temp.join(name), bytes).map_err(|e| Error::io(temp.join(name), e));
        write(MODEL_CHECKPOINT, &burnpack_bytes(&self.model.valid())?)?;
        write(BEST_CHECKPOINT, &burnpack_bytes(&self.best)?)?;
        if let Some(target) = &self.target {
            write(TARGET_CHECKPOINT, &burnpack_bytes(target)?)?;
        }
        if let Some(average) = &self.average {
            write(AVERAGE_CHECKPOINT, &burnpack_bytes(average)?)?;
        }
        let optimizer = self
            .optimizer
            .into_bytes()
            .map_err(|e| Error::Invalid(format!("cannot serialize the optimizer state: {e}")))?;
        write(OPTIMIZER_CHECKPOINT, &optimizer)?;
        write(STATE_FILE, &serde_json::to_vec_pretty(&self.state).expect("state serializes"))?;
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        }
        std::fs::rename(&temp, &dir).map_err(|e| Error::io(&dir, e))
    }

    fn write_outputs(&self, stop_reason: &str) -> Result<()> {
        let out = &self.options.out;
        let config = &self.options.config;
        let (network, mask_network) = network_configs(&self.train_config, self.resolution);
        let card = ModelCard {
            format: CARD_FORMAT.into(),
            format_version: CARD_FORMAT_VERSION,
            pushbox_version: provenance::VERSION.into(),
            git_revision: provenance::git_revision().into(),
            variant: self.train_config.model,
            network,
            mask_network,
            train: self.train_config.clone(),
            kernel_sigma_px: self.sigma_px,
            world: config.config.world.clone(),
            config_file: config.path.clone(),
            config_file_sha256: config.file_sha256.clone(),
            data: DataInfo {
                path: self.options.data.clone(),
                sha256: self.data_sha256.clone(),
                rows: self.table.rows(),
                train_rows: self.train_rows.len(),
                validation_rows: self.validation_rows.len(),
                train_episodes: self.train_episodes.iter().copied().collect(),
                validation_episodes: self.validation_episodes.iter().copied().collect(),
                loading: match self.source {
                    Source::Memory(_) => "memory".into(),
                    Source::Stream(_) => "stream".into(),
                },
                provenance: self.table.provenance.clone(),
            },
            result: TrainResult {
                epochs_run: self.state.epochs_done,
                best_epoch: self.state.best_epoch,
                best_validation_loss: self.state.best_validation_loss,
                stop_reason: stop_reason.into(),
                optimizer_steps: self.state.optimizer_steps,
                train_seconds: self.state.train_seconds,
                device: self.options.device.to_string(),
            },
            tensors: tensor_naming(self.train_config.model),
        };
        let card_json = serde_json::to_string_pretty(&card).expect("the model card serializes");
        let weights = self.best.safetensors_bytes(&serde_json::json!({
            "variant": self.train_config.model.name(),
            "encoding": self.train_config.encoding,
            "resolution": self.resolution,
            "run_fingerprint": self.fingerprint,
            "producer": format!("pushbox {} (burn 0.22)", provenance::VERSION),
        }))?;
        write_atomic(&out.join(WEIGHTS_FILE), &weights)?;
        write_atomic(&out.join(METRICS_FILE), &metrics_parquet(&self.state.metrics, &card_json)?)?;
        // The card goes last: a directory with config.json is a complete model.
        write_atomic(&out.join(CARD_FILE), card_json.as_bytes())?;
        let checkpoint = out.join(CHECKPOINT_DIR);
        if checkpoint.exists() {
            std::fs::remove_dir_all(&checkpoint).map_err(|e| Error::io(&checkpoint, e))?;
        }
        tracing::info!(
            "best epoch {} (validation loss {:.5}); model in {}",
            self.state.best_epoch,
            self.state.best_validation_loss,
            out.display()
        );
        Ok(())
    }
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
