//! `pushbox extract`: episode logs into the experience tables.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use super::load_config;

#[derive(Args, Debug)]
pub struct ExtractArgs {
    /// Directory of episode logs (*.mcap) written by `simulate`, or the parent of shard
    /// directories (`simulate --shard`); logs in its immediate subdirectories are read too.
    /// Repeat it for several collections (the rounds of an iterated collection), whose episode
    /// indices must not repeat.
    #[arg(long, required = true)]
    pub episodes: Vec<PathBuf>,
    /// Run directory: experiences.parquet, episodes.parquet and dataset.json are written here.
    #[arg(long)]
    pub out: PathBuf,
    /// Reward parameters ([rewards]) from this config instead of the logs' attached config.toml;
    /// its [world] must be the logs' own.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Replace existing outputs.
    #[arg(long)]
    pub force: bool,
    /// Skip damaged or mismatched logs with a warning (listed in dataset.json) instead of failing.
    #[arg(long)]
    pub skip_bad: bool,
    /// Extract log directories without a finished simulate run's simulate.json (or with logs it
    /// does not list), recording them in dataset.json, instead of refusing them.
    #[arg(long)]
    pub allow_incomplete: bool,
    /// Worker threads (default: all cores). Outputs do not depend on it.
    #[arg(long)]
    pub jobs: Option<usize>,
}

pub fn run(args: ExtractArgs) -> Result<()> {
    let config = args.config.as_deref().map(load_config).transpose()?;
    let options = pushbox::stages::extract::ExtractOptions {
        episodes_dirs: args.episodes.clone(),
        out: args.out.clone(),
        config,
        force: args.force,
        skip_bad: args.skip_bad,
        allow_incomplete: args.allow_incomplete,
        jobs: args.jobs,
        progress: true,
    };
    let summary = pushbox::stages::extract::run(&options)
        .with_context(|| {
            let dirs: Vec<String> = args.episodes.iter().map(|d| d.display().to_string()).collect();
            format!("extract from {} failed", dirs.join(", "))
        })?;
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
    Ok(())
}
