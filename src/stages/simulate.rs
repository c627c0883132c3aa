//! The `simulate` stage: runs collection episodes (drop five blocks, push with the exploration
//! policy until the table is empty or `max_pushes`) in parallel and writes one MCAP log each.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::config::{Config, LoadedConfig};
use crate::provenance::sha256_hex;
use crate::error::{Error, Result};
use crate::formats::episode_recorder::{McapRecorder, RecordingContext};
use crate::output;
use crate::progress::{progress_bar, worker_pool};
use crate::provenance;
use crate::seed::episode_seed;
use crate::sim::episode::{run_episode, EpisodeRules, EpisodeSpec, EpisodeSummary};
use crate::sim::policy::ExplorationPolicy;

pub use crate::formats::collection::{episode_file_name, RunSummary, MANIFEST};
/// What `simulate` is asked to do; the CLI builds it from flags and the config.
#[derive(Debug, Clone)]
pub struct SimulateOptions {
    pub config: LoadedConfig,
    pub out: PathBuf,
    pub episodes: u32,
    pub seed: u64,
    /// (i, n): simulate only the i-th of n contiguous slices of the episode indices, so
    /// collection runs as independent jobs; logs keep their global indices.
    pub shard: Option<(u32, u32)>,
    pub jobs: Option<usize>,
    pub force: bool,
    pub progress: bool,
}

fn is_owned_output(name: &str) -> bool {
    name == MANIFEST || (name.starts_with("episode-") && name.ends_with(".mcap"))
}

/// Runs the whole stage.
pub fn run(options: &SimulateOptions) -> Result<RunSummary> {
    if options.episodes == 0 {
        return Err(Error::Invalid("--episodes must be at least 1".into()));
    }
    output::prepare_dir(&options.out, options.force, is_owned_output)?;
    let mut config = options.config.config.clone();
    config.simulation.episodes = options.episodes;
    config.simulation.seed = options.seed;
    let config_toml = config.to_toml();
    let config_sha = sha256_hex(config_toml.as_bytes());

    let (first, end) = match options.shard {
        None => (0, options.episodes),
        Some((i, n)) => {
            if n == 0 || i >= n {
                return Err(Error::Invalid(format!("--shard {i}/{n}: expected 0 <= i < n")));
            }
            let slice = |k: u32| (k as u64 * options.episodes as u64 / n as u64) as u32;
            (slice(i), slice(i + 1))
        }
    };
    let progress = progress_bar("simulate", "episodes", (end - first) as u64, options.progress);
    let pool = worker_pool(options.jobs)?;
    let pushes_done = std::sync::atomic::AtomicU64::new(0);
    let results: Vec<Result<EpisodeSummary>> = pool.install(|| {
        (first..end)
            .into_par_iter()
            .map(|index| {
                let path = options.out.join(episode_file_name(index));
                let summary = simulate_episode(&config, &config_sha, &config_toml, index, &path);
                if let Ok(s) = &summary {
                    let total = pushes_done.fetch_add(s.pushes as u64, std::sync::atomic::Ordering::Relaxed)
                        + s.pushes as u64;
                    progress.set_message(format!("{total} pushes"));
                }
                progress.inc(1);
                summary
            })
            .collect()
    });
    progress.finish_and_clear();
    let episode_files = results.into_iter().collect::<Result<Vec<_>>>()?;
    let sum = |f: fn(&EpisodeSummary) -> u32| episode_files.iter().map(|e| f(e) as u64).sum::<u64>();
    let summary = RunSummary {
        pushbox_version: provenance::VERSION.into(),
        git_revision: provenance::git_revision().into(),
        config_path: options.config.path.display().to_string(),
        config_file_sha256: options.config.file_sha256.clone(),
        config_sha256: config_sha,
        seed: options.seed,
        episodes: options.episodes,
        shard: options.shard.map(|(i, n)| format!("{i}/{n}")),
        first_episode: first,
        end_episode: end,
        pushes: sum(|e| e.pushes),
        pushes_with_change: sum(|e| e.pushes_with_change),
        pushes_into_box: sum(|e| e.pushes_into_box),
        pushes_onto_floor: sum(|e| e.pushes_onto_floor),
        settle_cap_hits: sum(|e| e.settle_cap_hits),
        probes: sum(|e| e.probes),
        episode_files,
    };
    let manifest = serde_json::to_vec_pretty(&summary).expect("the manifest serializes");
    output::write_atomic(&options.out.join(MANIFEST), &manifest)?;
    Ok(summary)
}

/// Simulates one collection episode and writes its log to `path` (via a temporary file).
pub fn simulate_episode(
    config: &Config,
    config_sha: &str,
    config_toml: &str,
    index: u32,
    path: &Path,
) -> Result<EpisodeSummary> {
    let spec = EpisodeSpec {
        config,
        index,
        seed: episode_seed(config.simulation.seed, index as u64),
        rules: EpisodeRules {
            max_pushes: config.simulation.max_pushes,
            no_change_limit: None,
            avoid_failed_repeats: false,
            probes_per_state: config.simulation.probes_per_state,
            probe_rule: config.simulation.probe_rule,
        },
    };
    let context = RecordingContext {
        config,
        config_sha,
        config_toml,
        extra_metadata: &[],
        probes_per_state: config.simulation.probes_per_state,
    };
    let mut recorder = McapRecorder::create(path, context)?;
    run_episode(&spec, &mut ExplorationPolicy::new(None), &mut recorder)
}
