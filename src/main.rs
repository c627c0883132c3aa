//! The `pushbox` command line: the subcommands (one file each under `cli/`) become library
//! options; errors get their context here and end the process with a message and exit code 1.

mod cli;

use anyhow::Result;
use clap::{Parser, Subcommand};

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
    Simulate(cli::simulate::SimulateArgs),
    /// Turn MCAP episode logs into Parquet experience tables with the paper's rewards.
    #[command(after_help = "Example:\n  pushbox extract --episodes runs/quick/episodes --out runs/quick")]
    Extract(cli::extract::ExtractArgs),
    /// Train a SHead / TNets / MHead model offline on an experience table.
    #[command(after_help = "Examples:\n  pushbox train --config pipelines/quick.toml --data runs/quick/experiences.parquet --out runs/quick/models/mhead-visenc\n  pushbox train --config pipelines/quick.toml --data runs/quick/experiences.parquet --out runs/quick/models/shead-botenc \\\n      --model shead --encoding botenc --kernel-sigma none --epochs 10 --seed 3\n  pushbox train ... --out runs/quick/models/mhead-visenc --resume   (after an interruption)")]
    Train(cli::train::TrainArgs),
    /// Roll a trained model or a baseline policy out on held-out scenarios (Table II metrics).
    #[command(after_help = "Examples:\n  pushbox evaluate --config pipelines/quick.toml --model runs/quick/models/mhead-visenc --out runs/quick/eval/mhead-visenc\n  pushbox evaluate --config pipelines/quick.toml --policy toward-box --out runs/quick/eval/toward-box --scenarios 100 --record 3")]
    Evaluate(cli::evaluate::EvaluateArgs),
    /// Build the HTML and Markdown report (Tables I-III, Figs. 4-6) from evaluation directories.
    #[command(after_help = "Example:\n  pushbox report --out runs/quick/report runs/quick/eval/*")]
    Report(cli::report::ReportArgs),
    /// Print the paper's Table I and reward summaries for an experience table.
    #[command(after_help = "Example:\n  pushbox stats runs/quick/experiences.parquet --json")]
    Stats(cli::stats::StatsArgs),
    /// Print the sha256 of some sections of a configuration (what a stage reads; the Makefile's
    /// stamps use it so a stage reruns only when its settings change).
    #[command(after_help = "Example:\n  pushbox config-hash --config pipelines/quick.toml world simulation")]
    ConfigHash(cli::config_hash::ConfigHashArgs),
    /// Print a human summary of a pushbox file (.mcap episode log or .parquet table).
    #[command(after_help = "Examples:\n  pushbox inspect runs/quick/episodes/episode-000000.mcap\n  pushbox inspect runs/quick/experiences.parquet")]
    Inspect(cli::inspect::InspectArgs),
    /// Measure the speed of a stage.
    #[command(subcommand)]
    Bench(cli::bench::BenchCommand),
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

fn run(cli: Cli) -> Result<()> {
    // Before any kernel runs: a forced path the CPU lacks is refused here, not at the first
    // convolution.
    let path = pushbox::model::fast::path::select_from_environment()?;
    tracing::debug!("kernel path: {path}");
    match cli.command {
        Command::Simulate(args) => cli::simulate::run(args),
        Command::Extract(args) => {
            no_transparent_huge_pages();
            cli::extract::run(args)
        }
        Command::Train(args) => cli::train::run(args),
        Command::Evaluate(args) => cli::evaluate::run(args),
        Command::Report(args) => cli::report::run(args),
        Command::Stats(args) => cli::stats::run(args),
        Command::ConfigHash(args) => cli::config_hash::run(args),
        Command::Inspect(args) => cli::inspect::run(args),
        Command::Bench(command) => cli::bench::run(command),
    }
}
