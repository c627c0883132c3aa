//! `pushbox simulate`: collection episodes into MCAP logs.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use super::load_config;

#[derive(Args, Debug)]
pub struct SimulateArgs {
    /// Pipeline configuration (TOML; its [world] and [simulation] sections are used).
    #[arg(long)]
    pub config: PathBuf,
    /// Directory for the episode logs; must be empty or absent unless --force.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of episodes (default: simulation.episodes of the config).
    #[arg(long)]
    pub episodes: Option<u32>,
    /// Run seed; episode i uses a seed derived from it and i (default: simulation.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Simulate only shard I of N (contiguous slices of the episode indices; logs keep their
    /// global indices), e.g. `--shard 0/4` in one job and `--shard 3/4` in another, each into its
    /// own directory under one parent that `extract --episodes PARENT` reads.
    #[arg(long, value_name = "I/N", conflicts_with = "round")]
    pub shard: Option<String>,
    /// Round R of an iterated collection: episodes x E .. R x E of the run, E being the
    /// episodes per round (--episodes or simulation.episodes), so that each round meets new
    /// scenarios and the rounds extract into one dataset. Usually with --model.
    #[arg(long, value_name = "R")]
    pub round: Option<u32>,
    /// Worker threads (default: all cores). Outputs do not depend on it.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// A trained model directory that picks simulation.model_push_fraction of the pushes (the
    /// rest from the exploration mix): a second round of collection that visits the states the
    /// model reaches. Use other episode indices than the first round's, e.g. `--episodes 800
    /// --shard 1/2` after a first round of 400.
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Replace the outputs of an earlier run in --out.
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: SimulateArgs) -> Result<()> {
    let config = load_config(&args.config)?;
    let per_round = args.episodes.unwrap_or(config.config.simulation.episodes);
    let (episodes, shard) = match args.round {
        None => (
            per_round,
            args.shard
                .as_deref()
                .map(|text| -> Result<(u32, u32)> {
                    let (i, n) = text.split_once('/').context("--shard: expected I/N, e.g. 0/4")?;
                    Ok((i.trim().parse().context("--shard: I is not a number")?, n.trim().parse().context("--shard: N is not a number")?))
                })
                .transpose()?,
        ),
        Some(0) => anyhow::bail!("--round 0: rounds count from 1"),
        Some(round) => {
            let total = per_round
                .checked_mul(round)
                .with_context(|| format!("--round {round}: {round} x {per_round} episodes is more than a run can hold"))?;
            (total, Some((round - 1, round)))
        }
    };
    let options = pushbox::stages::simulate::SimulateOptions {
        episodes,
        seed: args.seed.unwrap_or(config.config.simulation.seed),
        shard,
        config,
        out: args.out.clone(),
        jobs: args.jobs,
        model: args.model.clone(),
        force: args.force,
        progress: true,
    };
    tracing::info!(
        "simulating {}{} episodes (seed {}) into {}",
        options.shard.map_or(String::new(), |(i, n)| format!("shard {i}/{n} of ")),
        options.episodes,
        options.seed,
        options.out.display()
    );
    let summary = pushbox::stages::simulate::run(&options)
        .with_context(|| format!("simulate into {} failed", args.out.display()))?;
    print!("{}", summary.table());
    println!("logs: {}", args.out.display());
    Ok(())
}
