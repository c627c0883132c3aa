//! Plumbing shared by the long-running stages: the rayon pool sized by `--jobs` and the
//! indicatif progress bar on stderr.

use crate::error::{Error, Result};

/// A worker pool of `jobs` threads (all cores when None).
pub fn worker_pool(jobs: Option<usize>) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(jobs.unwrap_or(0))
        .build()
        .map_err(|e| Error::Invalid(format!("cannot start {jobs:?} worker threads: {e}")))
}

/// A progress bar over `len` items named `unit` for `stage`; hidden when not `enabled`.
pub fn progress_bar(stage: &str, unit: &str, len: u64, enabled: bool) -> indicatif::ProgressBar {
    let bar = if enabled {
        indicatif::ProgressBar::new(len)
    } else {
        indicatif::ProgressBar::hidden()
    };
    let template = format!("{{spinner}} {stage} [{{bar:30}}] {{pos}}/{{len}} {unit} {{msg}} ({{eta}})");
    bar.set_style(
        indicatif::ProgressStyle::with_template(&template)
            .expect("the template is fixed and valid")
            .progress_chars("=> "),
    );
    bar
}
