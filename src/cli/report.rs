//! `pushbox report`: the paper's tables and figures from evaluation directories.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// Report directory: index.html, report.md, figures/.
    #[arg(long)]
    pub out: PathBuf,
    /// Evaluation directories written by `pushbox evaluate`; models, metrics and the dataset are
    /// found through their provenance.
    #[arg(required = true)]
    pub evaluations: Vec<PathBuf>,
    /// Recorded rollouts drawn per evaluation.
    #[arg(long, default_value_t = 3)]
    pub rollouts: usize,
    /// Replace an earlier report in --out.
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: ReportArgs) -> Result<()> {
    let options = pushbox::stages::report::ReportOptions {
        evaluations: args.evaluations.clone(),
        out: args.out.clone(),
        force: args.force,
        rollouts_per_evaluation: args.rollouts,
    };
    let summary = pushbox::stages::report::run(&options)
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
    println!("report: {}", args.out.join(pushbox::stages::report::INDEX_FILE).display());
    Ok(())
}
