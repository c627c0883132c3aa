//! `pushbox config-hash`: the sha256 of some sections of a configuration.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use super::load_config;

#[derive(Args, Debug)]
pub struct ConfigHashArgs {
    #[arg(long)]
    pub config: PathBuf,
    /// Sections: profile, world, simulation, rewards, train, evaluate.
    #[arg(required = true)]
    pub sections: Vec<String>,
}

pub fn run(args: ConfigHashArgs) -> Result<()> {
    let config = load_config(&args.config)?;
    let sections: Vec<&str> = args.sections.iter().map(String::as_str).collect();
    let sha = config
        .config
        .sections_sha256(&sections)
        .map_err(|problem| anyhow::anyhow!("{}: {problem}", args.config.display()))?;
    println!("{sha}");
    Ok(())
}
