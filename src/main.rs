//! The `pushbox` command line: thin argument structs that become library options.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};

use pushbox::config::Config;
use pushbox::model::device::ComputeDevice;

// The stages allocate and free many large buffers (heightmaps, Arrow columns, Parquet pages);
// glibc's allocator returned them to the kernel and paid page faults each time (a third of
// extract's wall time went to the kernel).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in the mimalloc v3 sources that libmimalloc-sys 0.1.49 vendors
/// (`c_src/mimalloc/v3/include/mimalloc.h`); its Rust bindings do not name it.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Training frees and reallocates the same large activation buffers every step; mimalloc's
/// default purge hands them back to the kernel after 10 ms, so each step would pay tens of
/// thousands of page faults and the zeroing of fresh pages (`perf stat` shows them). Never
/// purging keeps them mapped: memory stays at the peak the run reached.
fn keep_freed_memory_mapped() {
    // SAFETY: sets one integer option; mimalloc reads it on every later purge decision.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
}

/// mimalloc asks the kernel for transparent huge pages on the memory it maps, and a huge page is
/// backed and zeroed whole on first touch, however little of it is used: extract's peak RSS
/// about doubles with them, at no gain in time. Only extract opts out: training steps run
/// faster with them (`bench net`).
/// mimalloc's own option is read when it maps its first arena, before `main`, so the process
/// opts out with the kernel instead.
fn no_transparent_huge_pages() {
    #[cfg(target_os = "linux")]
    // SAFETY: PR_SET_THP_DISABLE takes integer arguments only and changes no memory; a kernel
    // without it returns an error, which leaves the default.
    unsafe {
        libc::prctl(libc::PR_SET_THP_DISABLE, 1, 0, 0, 0);
    }
}

#[derive(Parser, Debug)]
#[command(
    name = "pushbox",
    version,
    about = "Learn to push objects into a box: simulate, extract, train, evaluate, report",
    long_about = "pushbox reproduces Ewerton et al.'s target-parameterized multi-head DQN as a pipeline of \
                  file-to-file stages. Logs go to stderr (RUST_LOG=debug for more); data goes to files."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Simulate collection episodes and write one MCAP log per episode.
    #[command(after_help = "Example:\n  pushbox simulate --config pipelines/quick.toml --out runs/quick/episodes --episodes 200 --seed 1")]
    Simulate(SimulateArgs),
    /// Turn MCAP episode logs into Parquet experience tables with the paper's rewards.
    #[command(after_help = "Example:\n  pushbox extract --episodes runs/quick/episodes --out runs/quick")]
    Extract(ExtractArgs),
    /// Train a SHead / TNets / MHead model offline on an experience table.
    #[command(after_help = "Examples:\n  pushbox train --config pipelines/quick.toml --data runs/quick/experiences.parquet --out runs/quick/models/mhead-visenc\n  pushbox train --config pipelines/quick.toml --data runs/quick/experiences.parquet --out runs/quick/models/shead-botenc \\\n      --model shead --encoding botenc --kernel-sigma none --epochs 10 --seed 3\n  pushbox train ... --out runs/quick/models/mhead-visenc --resume   (after an interruption)")]
    Train(TrainArgs),
    /// Roll a trained model or a baseline policy out on held-out scenarios (Table II metrics).
    #[command(after_help = "Examples:\n  pushbox evaluate --config pipelines/quick.toml --model runs/quick/models/mhead-visenc --out runs/quick/eval/mhead-visenc\n  pushbox evaluate --config pipelines/quick.toml --policy toward-box --out runs/quick/eval/toward-box --scenarios 100 --record 3")]
    Evaluate(EvaluateArgs),
    /// Build the HTML and Markdown report (Tables I-III, Figs. 4-6) from evaluation directories.
    #[command(after_help = "Example:\n  pushbox report --out runs/quick/report runs/quick/eval/*")]
    Report(ReportArgs),
    /// Print the paper's Table I and reward summaries for an experience table.
    #[command(after_help = "Example:\n  pushbox stats runs/quick/experiences.parquet --json")]
    Stats(StatsArgs),
    /// Print the sha256 of some sections of a configuration (what a stage reads; the Makefile's
    /// stamps use it so a stage reruns only when its settings change).
    #[command(after_help = "Example:\n  pushbox config-hash --config pipelines/quick.toml world simulation")]
    ConfigHash(ConfigHashArgs),
    /// Print a human summary of a pushbox file (.mcap episode log or .parquet table).
    #[command(after_help = "Examples:\n  pushbox inspect runs/quick/episodes/episode-000000.mcap\n  pushbox inspect runs/quick/experiences.parquet")]
    Inspect(InspectArgs),
    /// Measure the speed of a stage.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Args, Debug)]
struct SimulateArgs {
    /// Pipeline configuration (TOML; its [world] and [simulation] sections are used).
    #[arg(long)]
    config: PathBuf,
    /// Directory for the episode logs; must be empty or absent unless --force.
    #[arg(long)]
    out: PathBuf,
    /// Number of episodes (default: simulation.episodes of the config).
    #[arg(long)]
    episodes: Option<u32>,
    /// Run seed; episode i uses a seed derived from it and i (default: simulation.seed).
    #[arg(long)]
    seed: Option<u64>,
    /// Simulate only shard I of N (contiguous slices of the episode indices; logs keep their
    /// global indices), e.g. `--shard 0/4` in one job and `--shard 3/4` in another, each into its
    /// own directory under one parent that `extract --episodes PARENT` reads.
    #[arg(long, value_name = "I/N")]
    shard: Option<String>,
    /// Worker threads (default: all cores). Outputs do not depend on it.
    #[arg(long)]
    jobs: Option<usize>,
    /// Replace the outputs of an earlier run in --out.
    #[arg(long)]
    force: bool,
}

#[derive(Args, Debug)]
struct ExtractArgs {
    /// Directory of episode logs (*.mcap) written by `simulate`, or the parent of shard
    /// directories (`simulate --shard`); logs in its immediate subdirectories are read too.
    #[arg(long)]
    episodes: PathBuf,
    /// Run directory: experiences.parquet, episodes.parquet and dataset.json are written here.
    #[arg(long)]
    out: PathBuf,
    /// Reward parameters from this config instead of the logs' attached config.toml.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Replace existing outputs.
    #[arg(long)]
    force: bool,
    /// Skip damaged or mismatched logs with a warning (listed in dataset.json) instead of failing.
    #[arg(long)]
    skip_bad: bool,
    /// Worker threads (default: all cores). Outputs do not depend on it.
    #[arg(long)]
    jobs: Option<usize>,
}

#[derive(Args, Debug)]
struct TrainArgs {
    /// Pipeline configuration (TOML; its [train] and [world] sections are used).
    #[arg(long)]
    config: PathBuf,
    /// An experiences.parquet written by `extract` at the config's resolution.
    #[arg(long)]
    data: PathBuf,
    /// Model directory: config.json, weights.safetensors, metrics.parquet.
    #[arg(long)]
    out: PathBuf,
    /// Model variant (default: train.model).
    #[arg(long, value_parser = ["shead", "tnets", "mhead"])]
    model: Option<String>,
    /// Target encoding (default: train.encoding).
    #[arg(long, value_parser = ["botenc", "visenc", "combined"])]
    encoding: Option<String>,
    /// Gaussian kernel sigma in 224-scale pixels, or `none` (default: train.kernel_sigma_px_224).
    #[arg(long)]
    kernel_sigma: Option<String>,
    /// Keep the kernel window on starts whose fingertip start height is within M metres of the
    /// performed push's, or `none` for the paper's window (default:
    /// train.kernel_start_height_tolerance_m).
    #[arg(long, value_name = "M")]
    kernel_start_height_tolerance: Option<String>,
    /// Loss terms, comma-separated from q, qm, m (default: the variant's own).
    #[arg(long, value_delimiter = ',')]
    losses: Option<Vec<String>>,
    /// Weight of the free-space term, 0 for the paper's loss (default: train.free_space_weight).
    #[arg(long)]
    free_space_weight: Option<f64>,
    /// Train on the tabletop's eight symmetries of each experience (default:
    /// train.symmetry_augmentation).
    #[arg(long, value_parser = clap::builder::BoolishValueParser::new())]
    symmetry_augmentation: Option<bool>,
    /// Keep an exponential moving average of the weights with this decay, 0 for none (default:
    /// train.ema_decay).
    #[arg(long)]
    ema_decay: Option<f64>,
    /// Maximum epochs (default: train.epochs).
    #[arg(long)]
    epochs: Option<u32>,
    /// Seed of initialization, split and batch order (default: train.seed).
    #[arg(long)]
    seed: Option<u64>,
    #[arg(long)]
    batch_size: Option<usize>,
    #[arg(long)]
    learning_rate: Option<f64>,
    /// Step size over the planned steps: constant (the paper) or cosine, from the learning rate
    /// down to zero (default: train.learning_rate_schedule).
    #[arg(long, value_parser = ["constant", "cosine"])]
    learning_rate_schedule: Option<String>,
    /// Kernels that run the network: fast (pushbox's CPU kernels) or burn (burn's own ops, the
    /// reference) (default: the config's).
    #[arg(long, value_parser = ["fast", "burn"])]
    kernels: Option<String>,
    /// Where the network runs: cpu (the reference, bit for bit), cuda / cuda:N (a binary built
    /// with `--features cuda`) or wgpu (`--features wgpu`).
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    device: ComputeDevice,
    /// Worker threads (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Replace an earlier model in --out.
    #[arg(long, conflicts_with = "resume")]
    force: bool,
    /// Continue an interrupted run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Pause after this many epochs of this invocation, keeping the checkpoint for --resume
    /// (for time-limited jobs).
    #[arg(long)]
    stop_after: Option<u32>,
}

#[derive(Args, Debug)]
struct EvaluateArgs {
    /// Pipeline configuration (TOML; its [world], [simulation], [rewards] and [evaluate] sections are used).
    #[arg(long)]
    config: PathBuf,
    /// A model directory written by `pushbox train`.
    #[arg(long, required_unless_present = "policy", conflicts_with = "policy")]
    model: Option<PathBuf>,
    /// A baseline instead of a model: random, edge (the exploration heuristic) or toward-box.
    #[arg(long)]
    policy: Option<String>,
    /// Output directory: scenarios.parquet, summary.json, rollouts/.
    #[arg(long)]
    out: PathBuf,
    /// Number of scenarios (default: evaluate.scenarios).
    #[arg(long)]
    scenarios: Option<u32>,
    /// Scenario run seed (default: evaluate.seed); the same seed gives every policy the same scenarios.
    #[arg(long)]
    seed: Option<u64>,
    /// Record the first K scenarios as MCAP rollouts (default: evaluate.record).
    #[arg(long)]
    record: Option<u32>,
    /// Never repeat a push that changed nothing since the scene last changed.
    #[arg(long)]
    avoid_failed_repeats: bool,
    /// Kernels that run the network: fast (pushbox's CPU kernels) or burn (burn's own ops, the
    /// reference) (default: the config's).
    #[arg(long, value_parser = ["fast", "burn"])]
    kernels: Option<String>,
    /// Where the network runs: cpu (the reference, bit for bit), cuda / cuda:N (a binary built
    /// with `--features cuda`) or wgpu (`--features wgpu`).
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    device: ComputeDevice,
    /// Worker threads (default: all cores). Outputs do not depend on it.
    #[arg(long)]
    jobs: Option<usize>,
    /// Replace an earlier evaluation in --out.
    #[arg(long)]
    force: bool,
}

#[derive(Args, Debug)]
struct ReportArgs {
    /// Report directory: index.html, report.md, figures/.
    #[arg(long)]
    out: PathBuf,
    /// Evaluation directories written by `pushbox evaluate`; models, metrics and the dataset are
    /// found through their provenance.
    #[arg(required = true)]
    evaluations: Vec<PathBuf>,
    /// Recorded rollouts drawn per evaluation.
    #[arg(long, default_value_t = 3)]
    rollouts: usize,
    /// Replace an earlier report in --out.
    #[arg(long)]
    force: bool,
}

#[derive(Args, Debug)]
struct ConfigHashArgs {
    #[arg(long)]
    config: PathBuf,
    /// Sections: profile, world, simulation, rewards, train, evaluate.
    #[arg(required = true)]
    sections: Vec<String>,
}

#[derive(Args, Debug)]
struct StatsArgs {
    /// An experiences.parquet written by `extract`.
    file: PathBuf,
    /// Print JSON instead of the table.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct InspectArgs {
    /// The file to describe.
    file: PathBuf,
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// Heightmap rendering, physics per push and end-to-end simulation throughput.
    #[command(after_help = "Example:\n  pushbox bench sim --config pipelines/paper.toml --resolutions 224,64")]
    Sim(BenchSimArgs),
    /// Training steps or inference passes of the reference MHead network, the twin of
    /// benchmarks/torch_hourglass.py (same arguments).
    #[command(after_help = "Examples (beside `python torch_hourglass.py train 64 32 64 64 16 2 5 7` with OMP_NUM_THREADS=2):\n  pushbox bench net --mode train --resolution 64 --front 32 --channels 64 --batch 16 --warmup 2 --steps 5 --jobs 2\n  pushbox bench net --mode infer --resolution 224 --front 32 --channels 64 --batch 1 --warmup 2 --steps 10 --jobs 2")]
    Net(BenchNetArgs),
}

#[derive(Args, Debug)]
struct BenchNetArgs {
    #[arg(long, value_parser = ["train", "infer"], default_value = "train")]
    mode: String,
    #[arg(long, default_value_t = 64)]
    resolution: usize,
    /// F
    #[arg(long, default_value_t = 32)]
    front: usize,
    /// C
    #[arg(long, default_value_t = 64)]
    channels: usize,
    #[arg(long, default_value_t = 7)]
    head_kernel: usize,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// fast (pushbox's CPU kernels) or burn (burn's own ops, the reference).
    #[arg(long, value_parser = ["fast", "burn"], default_value = "fast")]
    kernels: String,
    /// Where the network runs: cpu (the reference, bit for bit), cuda / cuda:N (a binary built
    /// with `--features cuda`) or wgpu (`--features wgpu`).
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    device: ComputeDevice,
    /// Worker threads (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
}

#[derive(Args, Debug)]
struct BenchSimArgs {
    /// Configuration whose world is measured (its resolution is replaced by --resolutions).
    #[arg(long)]
    config: PathBuf,
    /// Heightmap resolutions to measure.
    #[arg(long, value_delimiter = ',', default_value = "224,64")]
    resolutions: Vec<u32>,
    /// Episodes simulated end to end per resolution (single thread).
    #[arg(long, default_value_t = 8)]
    episodes: u32,
    /// Renders timed per resolution.
    #[arg(long, default_value_t = 300)]
    renders: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Also write the figures as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// `--device`: cpu, cuda or cuda:N.
fn parse_device(text: &str) -> Result<ComputeDevice, String> {
    text.parse().map_err(|e: pushbox::error::Error| e.to_string())
}

/// A flag's value that is a positive number or `none`.
fn positive_or_none(flag: &str, text: &str, expected: &str) -> Result<Option<f64>> {
    if text == "none" {
        return Ok(None);
    }
    let value = text.parse::<f64>().ok().filter(|v| v.is_finite() && *v > 0.0);
    Ok(Some(value.with_context(|| format!("{flag} {text}: expected {expected} or `none`"))?))
}

fn main() {
    keep_freed_memory_mapped();
    init_tracing();
    if let Err(error) = run(Cli::parse()) {
        eprintln!("error: {error:#}");
        std::process::exit(1);
    }
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
}

fn load_config(path: &PathBuf) -> Result<pushbox::config::LoadedConfig> {
    Config::load(path).context("invalid configuration")
}

/// Applies the command-line overrides to the [train] section and validates the result.
fn train_config(args: &TrainArgs) -> Result<pushbox::config::LoadedConfig> {
    use pushbox::config::LossTerm;
    let mut loaded = load_config(&args.config)?;
    let train = &mut loaded.config.train;
    // clap's value_parser has already restricted these to the serde names.
    let name = |value: &str| serde_json::Value::String(value.to_string());
    if let Some(model) = &args.model {
        train.model = serde_json::from_value(name(model)).with_context(|| format!("--model {model}"))?;
    }
    if let Some(encoding) = &args.encoding {
        train.encoding = serde_json::from_value(name(encoding)).with_context(|| format!("--encoding {encoding}"))?;
    }
    if let Some(sigma) = &args.kernel_sigma {
        train.kernel_sigma_px_224 = positive_or_none("--kernel-sigma", sigma, "a positive sigma in 224-scale pixels")?;
    }
    if let Some(tolerance) = &args.kernel_start_height_tolerance {
        train.kernel_start_height_tolerance_m =
            positive_or_none("--kernel-start-height-tolerance", tolerance, "a positive height in metres")?;
    }
    if let Some(losses) = &args.losses {
        let terms: Option<Vec<LossTerm>> = losses.iter().map(|t| LossTerm::parse(t)).collect();
        train.losses = Some(terms.with_context(|| {
            format!("--losses {}: expected a comma-separated list of q, qm, m", losses.join(","))
        })?);
    }
    if let Some(weight) = args.free_space_weight {
        train.free_space_weight = weight;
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
    if let Some(schedule) = &args.learning_rate_schedule {
        train.learning_rate_schedule = schedule.parse().map_err(anyhow::Error::msg)?;
    }
    if let Some(kernels) = &args.kernels {
        train.kernels = kernels.parse().map_err(anyhow::Error::msg)?;
    }
    if let Err((field, problem)) = train.validate() {
        anyhow::bail!("{} with the command-line flags: {field}: {problem}", args.config.display());
    }
    Ok(loaded)
}

fn train(args: TrainArgs) -> Result<()> {
    let options = pushbox::train::TrainOptions {
        config: train_config(&args)?,
        data: args.data.clone(),
        out: args.out.clone(),
        force: args.force,
        resume: args.resume,
        stop_after: args.stop_after,
        jobs: args.jobs,
        device: args.device,
        progress: true,
    };
    let summary = pushbox::train::run(&options).with_context(|| format!("train into {} failed", args.out.display()))?;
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

fn evaluate(args: EvaluateArgs) -> Result<()> {
    use pushbox::evaluate::PolicyChoice;
    let mut config = load_config(&args.config)?;
    let e = &mut config.config.evaluate;
    if let Some(n) = args.scenarios {
        anyhow::ensure!(n > 0, "--scenarios must be at least 1");
        e.scenarios = n;
    }
    if let Some(seed) = args.seed {
        e.seed = seed;
    }
    if let Some(k) = args.record {
        e.record = k;
    }
    if args.avoid_failed_repeats {
        e.avoid_failed_repeats = true;
    }
    if let Some(kernels) = &args.kernels {
        e.kernels = kernels.parse().map_err(anyhow::Error::msg)?;
    }
    let policy = match (&args.model, &args.policy) {
        (Some(dir), _) => PolicyChoice::Model(dir.clone()),
        (None, Some(name)) => PolicyChoice::parse(name).with_context(|| {
            format!("--policy {name}: unknown policy; expected random, edge or toward-box (or --model DIR)")
        })?,
        (None, None) => anyhow::bail!("give --model DIR or --policy random|edge|toward-box"),
    };
    let options = pushbox::evaluate::EvaluateOptions {
        config,
        policy,
        out: args.out.clone(),
        jobs: args.jobs,
        device: args.device,
        force: args.force,
        progress: true,
    };
    let summary =
        pushbox::evaluate::run(&options).with_context(|| format!("evaluate into {} failed", args.out.display()))?;
    println!("{} scenarios, seed {}", summary.scenarios, summary.seed);
    println!("{}", summary.table_row());
    let reasons: Vec<String> = summary.end_reasons.iter().map(|(k, v)| format!("{k} {v}")).collect();
    println!("ends: {}", reasons.join(", "));
    if summary.push_cap_hits > 0 {
        println!("safety cap of {} pushes hit in {} scenarios", summary.rules.max_pushes, summary.push_cap_hits);
    }
    let t = &summary.timing;
    println!(
        "{:.1} pushes/s ({:.1} ms policy + {:.1} ms simulation per push, summed over workers)",
        t.pushes_per_s, t.policy_ms_per_push, t.simulation_ms_per_push
    );
    println!("evaluation: {}", args.out.display());
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Simulate(args) => {
            let config = load_config(&args.config)?;
            let options = pushbox::simulate::SimulateOptions {
                episodes: args.episodes.unwrap_or(config.config.simulation.episodes),
                seed: args.seed.unwrap_or(config.config.simulation.seed),
                shard: args
                    .shard
                    .as_deref()
                    .map(|text| -> Result<(u32, u32)> {
                        let (i, n) = text.split_once('/').context("--shard: expected I/N, e.g. 0/4")?;
                        Ok((i.trim().parse().context("--shard: I is not a number")?, n.trim().parse().context("--shard: N is not a number")?))
                    })
                    .transpose()?,
                config,
                out: args.out.clone(),
                jobs: args.jobs,
                force: args.force,
                progress: true,
            };
            tracing::info!(
                "simulating {} episodes (seed {}) into {}",
                options.episodes,
                options.seed,
                options.out.display()
            );
            let summary = pushbox::simulate::run(&options)
                .with_context(|| format!("simulate into {} failed", args.out.display()))?;
            print!("{}", summary.table());
            println!("logs: {}", args.out.display());
        }
        Command::Extract(args) => {
            no_transparent_huge_pages();
            let config = args.config.as_ref().map(load_config).transpose()?;
            let options = pushbox::extract::ExtractOptions {
                episodes_dir: args.episodes.clone(),
                out: args.out.clone(),
                config,
                force: args.force,
                skip_bad: args.skip_bad,
                jobs: args.jobs,
                progress: true,
            };
            let summary = pushbox::extract::run(&options)
                .with_context(|| format!("extract from {} failed", args.episodes.display()))?;
            let t = &summary.table_i;
            let pct = |n: u64| 100.0 * n as f64 / t.pushes.max(1) as f64;
            println!("episodes {}, pushes {}", summary.episodes, t.pushes);
            println!("- leading to changes      {} ({:.1}%)", t.leading_to_changes, pct(t.leading_to_changes));
            println!("- an object onto the floor {} ({:.1}%)", t.with_object_on_floor, pct(t.with_object_on_floor));
            println!("- an object into the box  {} ({:.1}%)", t.with_object_in_box, pct(t.with_object_in_box));
            if !summary.skipped.is_empty() {
                println!("skipped {} damaged logs (listed in dataset.json)", summary.skipped.len());
            }
            println!("dataset: {}", args.out.display());
        }
        Command::Train(args) => train(args)?,
        Command::ConfigHash(args) => {
            let config = load_config(&args.config)?;
            let sections: Vec<&str> = args.sections.iter().map(String::as_str).collect();
            let sha = config
                .config
                .sections_sha256(&sections)
                .map_err(|problem| anyhow::anyhow!("{}: {problem}", args.config.display()))?;
            println!("{sha}");
        }
        Command::Evaluate(args) => evaluate(args)?,
        Command::Report(args) => {
            let options = pushbox::report::ReportOptions {
                evaluations: args.evaluations.clone(),
                out: args.out.clone(),
                force: args.force,
                rollouts_per_evaluation: args.rollouts,
            };
            let summary = pushbox::report::run(&options)
                .with_context(|| format!("report into {} failed", args.out.display()))?;
            for gap in &summary.gaps {
                tracing::warn!("gap: {gap}");
            }
            println!(
                "{} evaluations ({} models), {} figures, {} gaps",
                summary.evaluations,
                summary.models,
                summary.figures.len(),
                summary.gaps.len()
            );
            println!("report: {}", args.out.join(pushbox::report::INDEX_FILE).display());
        }
        Command::Stats(args) => {
            let stats = pushbox::stats::dataset_stats(&args.file)?;
            if args.json {
                println!("{}", serde_json::to_string_pretty(&stats)?);
            } else {
                print!("{}", stats.render());
            }
        }
        Command::Inspect(args) => {
            let text = pushbox::inspect::inspect(&args.file)?;
            print!("{text}");
        }
        Command::Bench(BenchCommand::Net(args)) => {
            let options = pushbox::bench::NetBenchOptions {
                train: args.mode == "train",
                resolution: args.resolution,
                front_channels: args.front,
                channels: args.channels,
                head_kernel: args.head_kernel,
                batch: args.batch,
                warmup: args.warmup,
                steps: args.steps.max(1),
                kernels: args.kernels.parse().map_err(anyhow::Error::msg)?,
                device: args.device,
            };
            let result = pushbox::progress::worker_pool(args.jobs)?.install(|| pushbox::bench::bench_net(&options))?;
            let tag = format!(
                "pushbox-{} device={} kernels={} threads={} mode={} res={} F={} C={} head_k={} batch={} params={}",
                pushbox::provenance::VERSION,
                options.device,
                options.kernels,
                result.threads,
                args.mode,
                options.resolution,
                options.front_channels,
                options.channels,
                options.head_kernel,
                options.batch,
                result.parameters
            );
            if options.train {
                println!("RESULT {tag} train median_step_s={:.4} samples_per_s={:.3} steps={}", result.median, result.samples_per_s, options.steps);
            } else {
                println!("RESULT {tag} infer median_ms={:.2} steps={}", result.median, options.steps);
            }
        }
        Command::Bench(BenchCommand::Sim(args)) => {
            let config = load_config(&args.config)?;
            let options = pushbox::bench::SimBenchOptions {
                config: config.config,
                resolutions: args.resolutions,
                episodes: args.episodes,
                renders: args.renders,
                seed: args.seed,
            };
            let results = pushbox::bench::bench_sim(&options)?;
            print!("{}", pushbox::bench::render_sim_table(&results));
            if let Some(path) = args.json {
                let json = serde_json::to_vec_pretty(&results)?;
                pushbox::output::write_atomic(&path, &json)?;
            }
        }
    }
    Ok(())
}
