//! The `train` stage: offline training of SHead / TNets / MHead on an experience table (paper
//! Sec. II-D, III-A). Seeded 85/15 split by episode, Adam, the multi-task loss with the Gaussian
//! kernel, early stopping on the plain validation loss with the best weights kept, a checkpoint
//! after every epoch (`--resume` continues bit for bit), and the model directory
//! (`config.json`, `weights.safetensors`, `metrics.parquet`).

mod batches;
mod checkpoint;
mod losses;
mod model_dir;

pub use crate::formats::metrics::{metrics_parquet, EpochMetrics, TermLosses};

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use self::batches::{Batch, Batches, Source, StartHeights};
use self::checkpoint::{CheckpointModels, CheckpointState};
use self::losses::LossAssembly;
use crate::config::{LoadedConfig, TrainConfig};
use crate::error::{Error, Result};
use crate::model::data::{split_by_episode, split_extending, ExperienceTable, Experiences, ProbeLabels};
use crate::model::device::ComputeDevice;
use crate::model::fast::adam::ModuleAdam;
use crate::model::fast::Kernels;
use crate::formats::experience::DatasetProvenance;
use crate::model::free_space::FreeSpace;
use crate::model::input::InputEncoder;
use crate::model::network::NetworkConfig;
use crate::model::symmetry::Symmetry;
use crate::model::saved::{
    data_identity, load_model, network_configs, tensor_naming, DataInfo, InitInfo, ModelCard, ProbesInfo, PushModel, TrainResult, CARD_FILE, CARD_FORMAT,
    CARD_FORMAT_VERSION, METRICS_FILE, WEIGHTS_FILE,
};
use crate::provenance;
use crate::seed::splitmix64;
use crate::sim::frame::HeightmapFrame;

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
    /// Start from this trained model's weights instead of a fresh initialization (a later round
    /// of an iterated collection); its networks must be the ones `train` describes.
    pub init: Option<PathBuf>,
    pub jobs: Option<usize>,
    /// Where the network trains; the CPU is the reference that reproduces bit for bit.
    pub device: ComputeDevice,
    pub progress: bool,
}


/// The outcome of one invocation.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    pub metrics: Vec<EpochMetrics>,
    /// False when `stop_after` paused the run before it ended.
    pub finished: bool,
    pub best_epoch: u32,
    pub best_validation_loss: f64,
    pub stop_reason: StopReason,
    pub train_rows: usize,
    pub validation_rows: usize,
}

/// Why a run stopped; the card records its name (`result.stop_reason`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// All of `train.epochs` ran.
    MaxEpochs,
    /// `train.patience` epochs passed without a lower validation loss.
    EarlyStopping,
    /// `--stop-after` paused the run; `--resume` continues it.
    Paused,
}

impl StopReason {
    pub fn name(&self) -> &'static str {
        match self {
            StopReason::MaxEpochs => "max_epochs",
            StopReason::EarlyStopping => "early_stopping",
            StopReason::Paused => "paused",
        }
    }
}

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

fn output_owned(name: &str) -> bool {
    matches!(name, CARD_FILE | WEIGHTS_FILE | METRICS_FILE) || checkpoint::is_checkpoint_entry(name)
}

/// The probes beside the experience table, when train.probe_weight asks for them.
fn load_probes(options: &TrainOptions, train: &TrainConfig, resolution: usize) -> Result<Option<ProbeLabels>> {
    if train.probe_weight <= 0.0 {
        return Ok(None);
    }
    let path = options.data.with_file_name(crate::formats::experience::PROBES);
    if !path.is_file() {
        return Err(Error::Input {
            path,
            problem: format!(
                "is missing: train.probe_weight = {} trains on the counterfactual probes that extract writes beside \
                 {} for logs simulated with simulation.probes_per_state > 0",
                train.probe_weight,
                options.data.display()
            ),
        });
    }
    crate::formats::experience::check_probes_belong(&options.data, &path)?;
    let probes = ProbeLabels::open(&path, resolution)?;
    tracing::info!("training on {} counterfactual probes (up to {} per state) from {}", probes.total, probes.per_state, path.display());
    Ok(Some(probes))
}

/// Runs `train` on a pool of `options.jobs` threads.
pub fn run(options: &TrainOptions) -> Result<TrainSummary> {
    crate::progress::install_with_awake_workers(&crate::progress::worker_pool(options.jobs)?, || Trainer::start(options)?.train())
}

/// The scheduled step size of optimizer step `step` (0-based) over the run's planned steps.
fn scheduled_rate(train: &TrainConfig, batches_per_epoch: u64, step: u64) -> f64 {
    train.learning_rate_schedule.rate(train.learning_rate, step, train.epochs as u64 * batches_per_epoch)
}

/// A training batch with its label maps, built ahead of the network (see `train_epoch`).
struct Prepared {
    batch: Batch,
    /// None when the labels need the live weights (a double-DQN target).
    labels: Option<losses::BatchLabels>,
}

/// The next prepared batch. As a job of the training's pool (`in_pool`) the waiting worker runs
/// pool jobs (the batch's own, or a kernel's) until it is ready; from a thread of its own it
/// blocks. The outer error: the job or thread is gone.
fn receive_batch(
    receiver: &std::sync::mpsc::Receiver<Result<Option<Prepared>>>,
    in_pool: bool,
) -> Result<Result<Option<Prepared>>> {
    if !in_pool {
        return receiver.recv().map_err(|_| Error::Invalid("the thread that builds training batches stopped".into()));
    }
    receive_from_job(receiver, "the job that builds training batches stopped")
}

/// The moving average from its job on the pool.
fn receive_average(receiver: &std::sync::mpsc::Receiver<PushModel>) -> Result<PushModel> {
    receive_from_job(receiver, "the job that updates the moving average of the weights stopped")
}

/// What a job of the pool sends, running the pool's waiting jobs meanwhile (the sender may be
/// one of them, queued on this thread); `stopped` when the job ended without sending.
fn receive_from_job<T>(receiver: &std::sync::mpsc::Receiver<T>, stopped: &str) -> Result<T> {
    loop {
        match receiver.try_recv() {
            Ok(value) => return Ok(value),
            Err(std::sync::mpsc::TryRecvError::Empty) => {
                if rayon::yield_now() != Some(rayon::Yield::Executed) {
                    std::hint::spin_loop();
                }
            }
            Err(std::sync::mpsc::TryRecvError::Disconnected) => return Err(Error::Invalid(stopped.into())),
        }
    }
}

struct Trainer<'o> {
    options: &'o TrainOptions,
    train_config: TrainConfig,
    loss: LossAssembly,
    encoder: InputEncoder,
    resolution: usize,
    /// Set when train.free_space_weight > 0.
    free_space: Option<FreeSpace>,
    /// Set when the kernel is on and train.kernel_start_height_tolerance_m is set.
    start_heights: Option<StartHeights>,
    table: ExperienceTable,
    /// The counterfactual probes trained on (train.probe_weight > 0).
    probes: Option<ProbeLabels>,
    source: Source,
    train_rows: Vec<usize>,
    validation_rows: Vec<usize>,
    train_episodes: BTreeSet<u32>,
    validation_episodes: BTreeSet<u32>,
    data_sha256: String,
    fingerprint: String,
    device: Device,
    inference_device: Device,
    init: Option<InitInfo>,
    model: PushModel,
    best: PushModel,
    /// With train.ema_decay > 0: the moving average of the weights, which is validated and kept.
    average: Option<PushModel>,
    target: Option<PushModel>,
    optimizer: ModuleAdam,
    state: CheckpointState,
}

/// The model a warm start begins from, checked against the networks to train.
struct InitWeights {
    info: InitInfo,
    weights: PathBuf,
    card: ModelCard,
}

impl InitWeights {
    fn check(dir: &std::path::Path, net: &NetworkConfig, mask: Option<&NetworkConfig>, device: &Device) -> Result<Self> {
        let loaded = load_model(dir, device)?;
        if loaded.card.network != *net || loaded.card.mask_network.as_ref() != mask {
            return Err(Error::Input {
                path: dir.join(CARD_FILE),
                problem: format!(
                    "describes other networks than this training's (--init needs the same variant, encoding, widths, \
                     head kernel and resolution): it has {:?} and mask {:?}, this training builds {net:?} and mask {mask:?}",
                    loaded.card.network, loaded.card.mask_network
                ),
            });
        }
        let weights = dir.join(WEIGHTS_FILE);
        let weights_sha256 = provenance::file_sha256(&weights)?;
        Ok(Self {
            info: InitInfo {
                dir: dir.to_path_buf(),
                weights_sha256,
                train_seed: loaded.card.train.seed,
                data_sha256: loaded.card.data.sha256.clone(),
            },
            weights,
            card: loaded.card,
        })
    }

    /// The earlier model's (validation, training) episodes that are in this table as the same
    /// logs (index and log sha256 alike in both datasets' provenance): the sides a warm start
    /// keeps. Episodes of other logs, or of data without provenance, count as new.
    fn shared_sides(&self, table_provenance: Option<&serde_json::Value>) -> (BTreeSet<u32>, BTreeSet<u32>) {
        let logs = |value: Option<&serde_json::Value>| -> std::collections::BTreeMap<u32, String> {
            value
                .and_then(|v| serde_json::from_value::<DatasetProvenance>(v.clone()).ok())
                .map(|p| p.inputs.into_iter().map(|i| (i.episode_index, i.sha256)).collect())
                .unwrap_or_default()
        };
        let (earlier, here) = (logs(self.card.data.provenance.as_ref()), logs(table_provenance));
        let same = |e: &u32| earlier.get(e).is_some_and(|sha| here.get(e) == Some(sha));
        let keep = |episodes: &[u32]| episodes.iter().copied().filter(same).collect::<BTreeSet<u32>>();
        (keep(&self.card.data.validation_episodes), keep(&self.card.data.train_episodes))
    }
}

impl<'o> Trainer<'o> {
    fn start(options: &'o TrainOptions) -> Result<Self> {
        // Before anything is read or written: a device this binary cannot use is a usage error.
        let inference_device = options.device.burn()?;
        let config = &options.config.config;
        let train_config = config.train.clone();
        let resolution = config.world.heightmap_resolution as usize;
        let table = ExperienceTable::open(&options.data, resolution)?;
        let (net_config, mask_config) = network_configs(&train_config, resolution);
        let init = options
            .init
            .as_deref()
            .map(|dir| InitWeights::check(dir, &net_config, mask_config.as_ref(), &inference_device))
            .transpose()?;
        let split = match &init {
            None => split_by_episode(&table.episodes, train_config.validation_fraction, train_config.seed),
            Some(init) => {
                let (earlier_validation, earlier_train) = init.shared_sides(table.provenance.as_ref());
                split_extending(&table.episodes, train_config.validation_fraction, train_config.seed, &earlier_validation, &earlier_train)
            }
        };
        let (train_rows, validation_rows) = split.map_err(|problem| Error::Input {
            path: options.data.clone(),
            problem: format!("cannot be split for training: {problem}"),
        })?;
        let episodes_of = |rows: &[usize]| rows.iter().map(|&r| table.episodes[r]).collect::<BTreeSet<u32>>();
        let (train_episodes, validation_episodes) = (episodes_of(&train_rows), episodes_of(&validation_rows));
        let probes = load_probes(options, &train_config, resolution)?;
        let data_sha256 = provenance::file_sha256(&options.data)?;
        // A warm start is part of the run: a checkpoint of another start cannot be resumed.
        let data_identity = data_identity(
            &data_sha256,
            probes.as_ref().map(|p| p.sha256.as_str()),
            init.as_ref().map(|i| i.info.weights_sha256.as_str()),
        );
        let fingerprint = checkpoint::fingerprint(&train_config, &config.world, &data_identity);
        let resume_from = if options.resume {
            Some(checkpoint::find(&options.out, &fingerprint)?)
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
        let mut model = PushModel::new(&net_config, mask_config.as_ref(), &device).with_kernels(train_config.kernels);
        if let Some(init) = &init {
            model.load_safetensors(&init.weights)?;
            tracing::info!("starting from the weights of {}", init.info.dir.display());
        }
        let mut best = model.valid();
        let mut target = (train_config.gamma > 0.0).then(|| model.valid());
        let mut average = (train_config.ema_decay > 0.0).then(|| model.valid());
        // burn's Adam in one walk of the model, its update fused (the same bits and records).
        let mut optimizer = ModuleAdam::new(&device);
        let state = match resume_from {
            Some((dir, state)) => {
                checkpoint::load_models(&dir, &mut model, &mut best, target.as_mut(), average.as_mut())?;
                let path = checkpoint::optimizer_path(&dir);
                optimizer = optimizer.load(&path, &model).map_err(|e| Error::Input {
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
        let start_heights = train_config
            .kernel_start_height_tolerance_m
            .filter(|_| sigma_px.is_some())
            .map(|tolerance| StartHeights { frame, window_m: config.world.push_height_window_m, tolerance: tolerance as f32 });
        Ok(Self {
            options,
            loss: LossAssembly::new(&train_config, resolution, sigma_px, start_heights.map(|h| h.tolerance)),
            probes,
            encoder: InputEncoder::new(&config.world, &train_config, train_config.encoding),
            resolution,
            free_space: (train_config.free_space_weight > 0.0).then(|| FreeSpace::new(&config.world)),
            start_heights,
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
            init: init.map(|i| i.info),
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
        scheduled_rate(&self.train_config, self.batches_per_epoch(), step)
    }

    fn batches_per_epoch(&self) -> u64 {
        let full = self.train_rows.len().div_ceil(self.train_config.batch_size) as u64;
        self.train_config.max_batches_per_epoch.map_or(full, |cap| cap.min(full))
    }

    fn train(mut self) -> Result<TrainSummary> {
        let epochs = self.train_config.epochs;
        let mut run_this_time = 0u32;
        let mut stop_reason = StopReason::MaxEpochs;
        if self.state.epochs_without_improvement >= self.train_config.patience {
            stop_reason = StopReason::EarlyStopping;
        }
        tracing::info!(
            "training {} ({:?}, losses {}) on {} rows / {} episodes, validating on {} rows / {} episodes",
            self.train_config.model.name(),
            self.train_config.encoding,
            self.loss.losses.iter().map(|t| t.name()).collect::<Vec<_>>().join(","),
            self.train_rows.len(),
            self.train_episodes.len(),
            self.validation_rows.len(),
            self.validation_episodes.len()
        );
        while self.state.epochs_done < epochs && stop_reason != StopReason::EarlyStopping {
            if self.options.stop_after.is_some_and(|n| run_this_time >= n) {
                let summary = self.summary(false, StopReason::Paused);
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
                stop_reason = StopReason::EarlyStopping;
                tracing::info!(
                    "early stopping: no lower validation loss for {} epochs; keeping epoch {}",
                    self.train_config.patience,
                    self.state.best_epoch
                );
            }
            run_this_time += 1;
            self.save_checkpoint()?;
        }
        self.write_outputs(stop_reason)?;
        Ok(self.summary(true, stop_reason))
    }

    fn summary(&self, finished: bool, stop_reason: StopReason) -> TrainSummary {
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

    fn train_epoch(&mut self, epoch: u32) -> Result<(TermLosses, u64)> {
        let total_batches = self.batches_per_epoch();
        let bar = crate::progress::progress_bar("train", "batches", total_batches, self.options.progress);
        let rng = self.epoch_rng(epoch);
        // Its own stream, so that turning augmentation on leaves the batch order as it was.
        let augment_rng = ChaCha8Rng::seed_from_u64(splitmix64(self.epoch_rng(epoch).random::<u64>() ^ AUGMENT_STREAM));
        let with_next = self.target.is_some();
        let mut sums = TermLosses::default();
        let (mut batches_done, mut samples) = (0u64, 0u64);
        let source = std::mem::replace(&mut self.source, Source::Memory(Experiences::default()));
        let train_episodes = self.train_episodes.clone();
        // Batches and their label maps are built one batch ahead of the network: they depend on
        // the rows alone (and on the live weights only through a double-DQN target, whose labels
        // are then built here, after the batch arrives). The batches come in the same order with
        // the same contents however they are built, so the weights are the same.
        //
        // With two or more workers (kept awake between operations, `install_with_awake_workers`)
        // each batch is a job of the training's own pool, which the worker that is not running
        // the step takes up in the gaps between kernels: a thread of its own would be a third
        // runnable thread on the workers' cores, and the scheduler would take its time from the
        // step as often as from the idle worker. With one worker it runs on a thread of its own
        // (the one worker never waits for work, and the thread can use another core).
        let labels_ahead = self.target.is_none();
        let (encoder, free_space, start_heights, probes) =
            (&self.encoder, self.free_space.as_ref(), self.start_heights.as_ref(), self.probes.as_ref());
        let (train_config, loss_assembly, train_rows) = (&self.train_config, &self.loss, &self.train_rows);
        let prepare = move |batches: &mut Batches, augment_rng: &mut ChaCha8Rng| -> Result<Option<Prepared>> {
            batches.next_batch().map(|rows| {
                rows.map(|rows| {
                    let symmetries: Option<Vec<Symmetry>> = train_config
                        .symmetry_augmentation
                        .then(|| (0..rows.len()).map(|_| Symmetry::from_index(augment_rng.random_range(0..8))).collect());
                    let batch = Batch::new(&rows, encoder, with_next, free_space, start_heights, symmetries.as_deref(), probes);
                    let labels = labels_ahead.then(|| loss_assembly.labels(&batch, &batch.reward_push, true));
                    Prepared { batch, labels }
                })
            })
        };
        let in_pool = rayon::current_num_threads() >= 2;
        let new_batches = || {
            Batches::new(&source, &train_episodes, train_rows, train_config.batch_size, train_config.shuffle_buffer_rows, true, rng.clone())
        };
        // The pool's producer: the batches and the augmentation stream, one job at a time.
        let producer = std::sync::Mutex::new(in_pool.then(|| (new_batches(), augment_rng.clone())));
        let (sender, receiver) = std::sync::mpsc::sync_channel::<Result<Option<Prepared>>>(1);
        // The moving average's update after a step needs that step's weights and the previous
        // average only, so it is a job of the pool too, beside the next step (one at a time, in
        // order: each waits for the one before). The same values wherever it runs. Each job
        // holds the only sender of its channel, so a job that failed disconnects it.
        let mut average_in_flight: Option<std::sync::mpsc::Receiver<PushModel>> = None;
        let ema_decay = self.train_config.ema_decay;
        let result = std::thread::scope(|scope| -> Result<()> {
            rayon::in_place_scope(|jobs| -> Result<()> {
                let request_batch = || {
                    let (producer, sender, prepare) = (&producer, sender.clone(), &prepare);
                    jobs.spawn(move |_| {
                        let mut guard = producer.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
                        let (batches, augment_rng) = guard.as_mut().expect("the pool's producer exists when batches are jobs");
                        // The receiver outlives every job, so the send cannot fail.
                        let _ = sender.send(prepare(batches, augment_rng));
                    });
                };
                if in_pool {
                    request_batch();
                } else {
                    let sender = sender.clone();
                    let (new_batches, prepare) = (&new_batches, &prepare);
                    scope.spawn(move || {
                        // The row-parallel fills of `Batch::new` run on a pool of this thread's own, one
                        // thread wide: outside the trainer's pool they would start rayon's global pool, as
                        // wide as the machine, and `--jobs` would no longer bound the threads.
                        let own_pool = match crate::progress::worker_pool(Some(1)) {
                            Ok(pool) => pool,
                            Err(e) => {
                                let _ = sender.send(Err(e));
                                return;
                            }
                        };
                        let mut batches = new_batches();
                        let mut augment_rng = augment_rng;
                        own_pool.install(|| for _ in 0..total_batches {
                            let prepared = prepare(&mut batches, &mut augment_rng);
                            let last = !matches!(prepared, Ok(Some(_)));
                            // A closed channel: the training stopped; so does this thread.
                            if sender.send(prepared).is_err() || last {
                                break;
                            }
                        });
                    });
                }
                while batches_done < total_batches {
                    let Some(Prepared { batch, labels }) = receive_batch(&receiver, in_pool)?? else { break };
                    if in_pool && batches_done + 1 < total_batches {
                        request_batch();
                    }
                    let device = self.device.clone();
                    let labels = match labels {
                        Some(labels) => labels,
                        None => {
                            let y = self.loss.targets(&self.model, self.target.as_ref(), &batch, &self.inference_device);
                            self.loss.labels(&batch, &y, true)
                        }
                    };
                    let outputs = self.model.forward(
                        batch.heightmaps(&batch.input, self.resolution, &device),
                        batch.p_box(&device),
                    );
                    let terms = self.loss.terms_with(&outputs, labels);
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
                        let kept = match self.state.epochs_done {
                            0 => "no checkpoint was written yet".to_string(),
                            done => format!("the last checkpoint (after epoch {done}) is kept"),
                        };
                        return Err(Error::Invalid(format!(
                            "the training loss became {value} in epoch {epoch}, batch {} (terms: {}); lower \
                             train.learning_rate or check the data; {kept}",
                            batches_done + 1,
                            terms
                                .iter()
                                .map(|(t, v)| format!("{} {}", t.name(), v.clone().into_scalar::<f32>()))
                                .collect::<Vec<_>>()
                                .join(", "),
                        )));
                    }
                    sums.total += value as f64;
                    let grads = loss.backward();
                    let model = std::mem::replace(&mut self.model, self.best.clone());
                    // Not `learning_rate_at`: the batch thread holds fields of `self`.
                    let rate = scheduled_rate(&self.train_config, total_batches, self.state.optimizer_steps);
                    self.model = self.optimizer.step(rate, model, grads);
                    let previous = match average_in_flight.take() {
                        Some(receiver) => Some(receive_average(&receiver)?),
                        None => self.average.take(),
                    };
                    if let Some(average) = previous {
                        // A copy taken now: the next step's forward pass changes the live
                        // model's running statistics in place.
                        let live = self.model.valid();
                        let (sender, receiver) = std::sync::mpsc::sync_channel(1);
                        jobs.spawn(move |_| {
                            // The receiver is dropped only when the training stopped early.
                            let _ = sender.send(crate::model::averaging::blend(average, &live, ema_decay));
                        });
                        average_in_flight = Some(receiver);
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
                if let Some(receiver) = average_in_flight.take() {
                    self.average = Some(receive_average(&receiver)?);
                }
                Ok(())
            })
        });
        drop((producer, receiver));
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
                let batch = Batch::new(&rows, &self.encoder, self.target.is_some(), None, None, None, None);
                let y = self.loss.targets(&self.model, self.target.as_ref(), &batch, &self.inference_device);
                let outputs = model.forward(batch.heightmaps(&batch.input, self.resolution, &device), batch.p_box(&device));
                for (term, value) in self.loss.terms(&outputs, &batch, y, false) {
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

    fn save_checkpoint(&self) -> Result<()> {
        let optimizer = self
            .optimizer
            .to_bytes(&self.model)
            .map_err(|e| Error::Invalid(format!("cannot serialize the optimizer state: {e}")))?;
        let live = self.model.valid();
        let models = CheckpointModels {
            live: &live,
            best: &self.best,
            target: self.target.as_ref(),
            average: self.average.as_ref(),
        };
        checkpoint::save(&self.options.out, models, &optimizer, &self.state)
    }

    /// Writes the model directory and removes the checkpoint.
    fn write_outputs(&self, stop_reason: StopReason) -> Result<()> {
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
            kernel_sigma_px: self.loss.sigma_px,
            world: config.config.world.clone(),
            config_file: config.path.clone(),
            config_file_sha256: config.file_sha256.clone(),
            data: DataInfo {
                path: self.options.data.clone(),
                path_from_model: std::fs::canonicalize(&self.options.data)
                    .ok()
                    .zip(std::fs::canonicalize(&self.options.out).ok())
                    .and_then(|(data, out)| pathdiff::diff_paths(data, out)),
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
                probes: self.probes.as_ref().map(|p| ProbesInfo {
                    path: p.path.clone(),
                    sha256: p.sha256.clone(),
                    probes: p.total,
                    per_state: p.per_state,
                }),
            },
            init: self.init.clone(),
            result: TrainResult {
                epochs_run: self.state.epochs_done,
                best_epoch: self.state.best_epoch,
                best_validation_loss: self.state.best_validation_loss,
                stop_reason: stop_reason.name().into(),
                optimizer_steps: self.state.optimizer_steps,
                train_seconds: self.state.train_seconds,
                device: self.options.device.to_string(),
                kernel_path: if self.options.device.runs_fast_kernels() && self.train_config.kernels == Kernels::Fast {
                    crate::model::fast::path::kernel_path().to_string()
                } else {
                    String::new()
                },
                weights_sha256: String::new(),
            },
            tensors: tensor_naming(self.train_config.model),
        };
        let weights_metadata = serde_json::json!({
            "variant": self.train_config.model.name(),
            "encoding": self.train_config.encoding,
            "resolution": self.resolution,
            "run_fingerprint": self.fingerprint,
            "producer": format!("pushbox {} (burn 0.22)", provenance::VERSION),
        });
        model_dir::write(out, &card, &self.best, &weights_metadata, &self.state.metrics)?;
        tracing::info!(
            "best epoch {} (validation loss {:.5}); model in {}",
            self.state.best_epoch,
            self.state.best_validation_loss,
            out.display()
        );
        Ok(())
    }
}

