//! `pushbox evaluate`: a model or a baseline on held-out scenarios.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use super::{load_config, BaselineArg, NetworkArgs};

#[derive(Args, Debug)]
pub struct EvaluateArgs {
    /// Pipeline configuration (TOML; its [world], [simulation], [rewards] and [evaluate] sections are used).
    #[arg(long)]
    pub config: PathBuf,
    /// A model directory written by `pushbox train`.
    #[arg(long, required_unless_present = "policy", conflicts_with = "policy")]
    pub model: Option<PathBuf>,
    /// A baseline instead of a model: random, edge (the exploration heuristic), toward-box, or
    /// greedy-oracle (the best of evaluate.oracle_candidates pushes tried on snapshots of the world).
    #[arg(long, value_enum)]
    pub policy: Option<BaselineArg>,
    /// Output directory: scenarios.parquet, summary.json, rollouts/.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenarios (default: evaluate.scenarios).
    #[arg(long)]
    pub scenarios: Option<u32>,
    /// Scenario run seed (default: evaluate.seed); the same seed gives every policy the same scenarios.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Record the first K scenarios as MCAP rollouts (default: evaluate.record).
    #[arg(long)]
    pub record: Option<u32>,
    /// Never repeat a push that changed nothing since the scene last changed.
    #[arg(long)]
    pub avoid_failed_repeats: bool,
    #[command(flatten)]
    pub network: NetworkArgs,
    /// Worker threads (default: all cores). Outputs do not depend on it.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Replace an earlier evaluation in --out.
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: EvaluateArgs) -> Result<()> {
    use pushbox::stages::evaluate::PolicyChoice;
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
    if let Some(kernels) = args.network.kernels {
        e.kernels = kernels.into();
    }
    let policy = match (&args.model, &args.policy) {
        (Some(dir), _) => PolicyChoice::Model(dir.clone()),
        (None, Some(baseline)) => (*baseline).into(),
        (None, None) => anyhow::bail!("give --model DIR or --policy random|edge|toward-box"),
    };
    let options = pushbox::stages::evaluate::EvaluateOptions {
        config,
        policy,
        out: args.out.clone(),
        jobs: args.jobs,
        device: args.network.device,
        force: args.force,
        progress: true,
    };
    let summary =
        pushbox::stages::evaluate::run(&options).with_context(|| format!("evaluate into {} failed", args.out.display()))?;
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

