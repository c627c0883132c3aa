//! `pushbox bench`: speed of the simulator and of the network, printed as medians.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};

use pushbox::model::device::ComputeDevice;

use super::{load_config, parse_device, BenchModeArg, KernelsArg};

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Heightmap rendering, physics per push and end-to-end simulation throughput.
    #[command(after_help = "Examples:\n  pushbox bench sim --config pipelines/paper.toml --resolutions 224,64\n  pushbox bench sim --config pipelines/quick.toml --resolutions 48 --probes 8")]
    Sim(BenchSimArgs),
    /// Training steps or inference passes of the reference MHead network, the twin of
    /// benchmarks/torch_hourglass.py (same arguments).
    #[command(after_help = "Examples (beside `python torch_hourglass.py train 64 32 64 64 16 2 5 7` with OMP_NUM_THREADS=2):\n  pushbox bench net --mode train --resolution 64 --front 32 --channels 64 --batch 16 --warmup 2 --steps 5 --jobs 2\n  pushbox bench net --mode infer --resolution 224 --front 32 --channels 64 --batch 1 --warmup 2 --steps 10 --jobs 2")]
    Net(BenchNetArgs),
}

#[derive(Args, Debug)]
pub struct BenchNetArgs {
    #[arg(long, value_enum, default_value = "train")]
    pub mode: BenchModeArg,
    #[arg(long, default_value_t = 64)]
    pub resolution: usize,
    /// F
    #[arg(long, default_value_t = 32)]
    pub front: usize,
    /// C
    #[arg(long, default_value_t = 64)]
    pub channels: usize,
    #[arg(long, default_value_t = 7)]
    pub head_kernel: usize,
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// fast (pushbox's CPU kernels) or burn (burn's own ops, the reference).
    #[arg(long, value_enum, default_value = "fast")]
    pub kernels: KernelsArg,
    /// Where the network runs: cpu (the reference, bit for bit), cuda / cuda:N (a binary built
    /// with `--features cuda`) or wgpu (`--features wgpu`).
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    pub device: ComputeDevice,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Also measure this machine's multiply-add peak on the same threads (an FMA loop at the
    /// CPU's widest vectors, AVX-512 or AVX2, 0.3 s) and print the network's fraction of it, and
    /// its memory bandwidth on the same threads (`peak_gb_per_s`: each thread adds two 32 MiB
    /// arrays into a third, counted as STREAM's "add" counts it).
    #[arg(long)]
    pub peak: bool,
    /// Also time each fast operation and each phase of the step (forward, backward, optimizer)
    /// and print them per step, largest first: `OP ms_per_step=.. calls_per_step=.. share=..
    /// KIND | SHAPE`, each kind's total as `KIND | all`. Run with `--jobs 1` and `--jobs 2` to
    /// see what the second thread speeds up.
    #[arg(long)]
    pub op_times: bool,
}

#[derive(Args, Debug)]
pub struct BenchSimArgs {
    /// Configuration whose world is measured (its resolution is replaced by --resolutions).
    #[arg(long)]
    pub config: PathBuf,
    /// Heightmap resolutions to measure.
    #[arg(long, value_delimiter = ',', default_value = "224,64")]
    pub resolutions: Vec<u32>,
    /// Episodes simulated end to end per resolution (single thread).
    #[arg(long, default_value_t = 8)]
    pub episodes: u32,
    /// Renders timed per resolution.
    #[arg(long, default_value_t = 300)]
    pub renders: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Counterfactual probes per state in the end-to-end runs (simulation.probes_per_state).
    #[arg(long, default_value_t = 0)]
    pub probes: u32,
    /// Also write the figures as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run(command: BenchCommand) -> Result<()> {
    match command {
        BenchCommand::Net(args) => net(args),
        BenchCommand::Sim(args) => sim(args),
    }
}

fn net(args: BenchNetArgs) -> Result<()> {
    let options = pushbox::tools::bench::NetBenchOptions {
        train: args.mode == BenchModeArg::Train,
        resolution: args.resolution,
        front_channels: args.front,
        channels: args.channels,
        head_kernel: args.head_kernel,
        batch: args.batch,
        warmup: args.warmup,
        steps: args.steps.max(1),
        kernels: args.kernels.into(),
        device: args.device,
        op_times: args.op_times,
    };
    let pool = pushbox::progress::worker_pool(args.jobs)?;
    let result = pushbox::progress::install_with_awake_workers(&pool, || pushbox::tools::bench::bench_net(&options))?;
    let peak = if args.peak { pool.install(pushbox::tools::bench::fma_peak_gflops) } else { None };
    let bandwidth = args.peak.then(|| pool.install(pushbox::tools::bench::memory_peak_gb_per_s));
    let tag = format!(
        "pushbox-{} device={} kernels={} threads={} mode={} res={} F={} C={} head_k={} batch={} params={}",
        pushbox::provenance::VERSION,
        options.device,
        options.kernels,
        result.threads,
        if options.train { "train" } else { "infer" },
        options.resolution,
        options.front_channels,
        options.channels,
        options.head_kernel,
        options.batch,
        result.parameters
    );
    let flops = match peak {
        Some(peak) => format!(
            "gflop_per_sample={:.4} gflop_per_s={:.1} peak_gflop_per_s={peak:.1} of_peak={:.3}",
            result.flop_per_sample / 1e9,
            result.gflop_per_s,
            result.gflop_per_s / peak
        ),
        None => format!("gflop_per_sample={:.4} gflop_per_s={:.1}", result.flop_per_sample / 1e9, result.gflop_per_s),
    };
    let flops = match bandwidth {
        Some(bandwidth) => format!("{flops} peak_gb_per_s={bandwidth:.1}"),
        None => flops,
    };
    if options.train {
        println!("RESULT {tag} train median_step_s={:.4} samples_per_s={:.3} steps={} {flops}", result.median, result.samples_per_s, options.steps);
    } else {
        println!("RESULT {tag} infer median_ms={:.2} steps={} {flops}", result.median, options.steps);
    }
    if let Some(times) = &result.op_times {
        for row in pushbox::tools::bench::op_time_rows(times, options.steps) {
            println!("OP ms_per_step={:.3} calls_per_step={} share={:.3} {}", row.ms_per_step, row.calls_per_step, row.share, row.name);
        }
    }
    Ok(())
}


fn sim(args: BenchSimArgs) -> Result<()> {
    let config = load_config(&args.config)?;
    let options = pushbox::tools::bench::SimBenchOptions {
        config: config.config,
        resolutions: args.resolutions,
        episodes: args.episodes,
        renders: args.renders,
        seed: args.seed,
        probes_per_state: args.probes,
    };
    let results = pushbox::tools::bench::bench_sim(&options)?;
    print!("{}", pushbox::tools::bench::render_sim_table(&results));
    if let Some(path) = args.json {
        let json = serde_json::to_vec_pretty(&results)?;
        pushbox::output::write_atomic(&path, &json)?;
    }
    Ok(())
}
