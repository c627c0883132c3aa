//! `pushbox inspect`: a human summary of a pushbox file or model directory.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

#[derive(Args, Debug)]
pub struct InspectArgs {
    /// The file to describe.
    pub file: PathBuf,
}

pub fn run(args: InspectArgs) -> Result<()> {
    let text = pushbox::tools::inspect::inspect(&args.file)?;
    print!("{text}");
    Ok(())
}
