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
    #[arg(long, value_name = "I/N")]
    pub shard: Option<String>,
    /// Worker threads (default: all cores). Outputs do not depend on it.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Replace the outputs of an earlier run in --out.
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: SimulateArgs) -> Result<()> {
    let config = load_config(&args.config)?;
    let options = pushbox::stages::simulate::SimulateOptions {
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
    let summary = pushbox::stages::simulate::run(&options)
        .with_context(|| format!("simulate into {} failed", args.out.display()))?;
    print!("{}", summary.table());
    println!("logs: {}", args.out.display());
    Ok(())
}
