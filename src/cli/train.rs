//! `pushbox train`: a model directory from an experience table.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use super::{load_config, positive_or_none, EncodingArg, LossTermArg, NetworkArgs, ScheduleArg, VariantArg};

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Pipeline configuration (TOML; its [train] and [world] sections are used).
    #[arg(long)]
    pub config: PathBuf,
    /// An experiences.parquet written by `extract` at the config's resolution.
    #[arg(long)]
    pub data: PathBuf,
    /// Model directory: config.json, weights.safetensors, metrics.parquet.
    #[arg(long)]
    pub out: PathBuf,
    /// Model variant (default: train.model).
    #[arg(long, value_enum)]
    pub model: Option<VariantArg>,
    /// Target encoding (default: train.encoding).
    #[arg(long, value_enum)]
    pub encoding: Option<EncodingArg>,
    /// Gaussian kernel sigma in 224-scale pixels, or `none` (default: train.kernel_sigma_px_224).
    #[arg(long)]
    pub kernel_sigma: Option<String>,
    /// Keep the kernel window on starts whose fingertip start height is within M metres of the
    /// performed push's, or `none` for the paper's window (default:
    /// train.kernel_start_height_tolerance_m).
    #[arg(long, value_name = "M")]
    pub kernel_start_height_tolerance: Option<String>,
    /// Loss terms, comma-separated from q, qm, m (default: the variant's own).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub losses: Option<Vec<LossTermArg>>,
    /// Weight of the free-space term, 0 for the paper's loss (default: train.free_space_weight).
    #[arg(long)]
    pub free_space_weight: Option<f64>,
    /// Weight of each counterfactual probe label against the performed push's, 0 for none; needs
    /// probes.parquet beside --data (default: train.probe_weight).
    #[arg(long)]
    pub probe_weight: Option<f64>,
    /// Train on the tabletop's eight symmetries of each experience (default:
    /// train.symmetry_augmentation).
    #[arg(long, value_parser = clap::builder::BoolishValueParser::new())]
    pub symmetry_augmentation: Option<bool>,
    /// Keep an exponential moving average of the weights with this decay, 0 for none (default:
    /// train.ema_decay).
    #[arg(long)]
    pub ema_decay: Option<f64>,
    /// Maximum epochs (default: train.epochs).
    #[arg(long)]
    pub epochs: Option<u32>,
    /// Seed of initialization, split and batch order (default: train.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    #[arg(long)]
    pub batch_size: Option<usize>,
    #[arg(long)]
    pub learning_rate: Option<f64>,
    /// Step size over the planned steps: constant (the paper) or cosine, from the learning rate
    /// down to zero (default: train.learning_rate_schedule).
    #[arg(long, value_enum)]
    pub learning_rate_schedule: Option<ScheduleArg>,
    #[command(flatten)]
    pub network: NetworkArgs,
    /// Worker threads (default: all cores). With 2 or more, the workers poll for work for the
    /// whole training instead of sleeping between operations: give each of several trainings
    /// run side by side --jobs 1.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Replace an earlier model in --out.
    #[arg(long, conflicts_with = "resume")]
    pub force: bool,
    /// Continue an interrupted run in --out from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Pause after this many epochs of this invocation, keeping the checkpoint for --resume
    /// (for time-limited jobs).
    #[arg(long)]
    pub stop_after: Option<u32>,
    /// Start from the weights of this trained model directory (same networks) instead of a fresh
    /// initialization: the retraining of an iterated collection.
    #[arg(long, value_name = "DIR")]
    pub init: Option<PathBuf>,
}

/// Applies the command-line overrides to the [train] section and validates the result.
fn train_config(args: &TrainArgs) -> Result<pushbox::config::LoadedConfig> {
    let mut loaded = load_config(&args.config)?;
    let train = &mut loaded.config.train;
    if let Some(model) = args.model {
        train.model = model.into();
    }
    if let Some(encoding) = args.encoding {
        train.encoding = encoding.into();
    }
    if let Some(sigma) = &args.kernel_sigma {
        train.kernel_sigma_px_224 = positive_or_none("--kernel-sigma", sigma, "a positive sigma in 224-scale pixels")?;
    }
    if let Some(tolerance) = &args.kernel_start_height_tolerance {
        train.kernel_start_height_tolerance_m =
            positive_or_none("--kernel-start-height-tolerance", tolerance, "a positive height in metres")?;
    }
    if let Some(losses) = &args.losses {
        train.losses = Some(losses.iter().map(|&term| term.into()).collect());
    }
    if let Some(weight) = args.free_space_weight {
        train.free_space_weight = weight;
    }
    if let Some(weight) = args.probe_weight {
        train.probe_weight = weight;
    }
    if let Some(on) = args.symmetry_augmentation {
        train.symmetry_augmentation = on;
    }
    if let Some(decay) = args.ema_decay {
        train.ema_decay = decay;
    }
    if let Some(epochs) = args.epochs {
        train.epochs = epochs;
    }
    if let Some(seed) = args.seed {
        train.seed = seed;
    }
    if let Some(batch_size) = args.batch_size {
        train.batch_size = batch_size;
    }
    if let Some(learning_rate) = args.learning_rate {
        train.learning_rate = learning_rate;
    }
    if let Some(schedule) = args.learning_rate_schedule {
        train.learning_rate_schedule = schedule.into();
    }
    if let Some(kernels) = args.network.kernels {
        train.kernels = kernels.into();
    }
    if let Err((field, problem)) = train.validate() {
        anyhow::bail!("{} with the command-line flags: {field}: {problem}", args.config.display());
    }
    Ok(loaded)
}

pub fn run(args: TrainArgs) -> Result<()> {
    let options = pushbox::stages::train::TrainOptions {
        config: train_config(&args)?,
        data: args.data.clone(),
        out: args.out.clone(),
        force: args.force,
        resume: args.resume,
        stop_after: args.stop_after,
        init: args.init.clone(),
        jobs: args.jobs,
        device: args.network.device,
        progress: true,
    };
    let summary = pushbox::stages::train::run(&options).with_context(|| format!("train into {} failed", args.out.display()))?;
    println!("epoch  train loss  val loss  samples/s");
    for m in &summary.metrics {
        println!(
            "{:>5}  {:>10.5}  {:>8.5}  {:>9.1}{}",
            m.epoch,
            m.train.total,
            m.validation.total,
            m.samples_per_s,
            if m.epoch == summary.best_epoch { "  <- kept" } else { "" }
        );
    }
    if summary.finished {
        println!("stopped: {}; best epoch {}", summary.stop_reason, summary.best_epoch);
        println!("model: {}", args.out.display());
    } else {
        println!("paused after epoch {}; continue with --resume", summary.metrics.len());
    }
    Ok(())
}

