//! The `simulate` stage: runs collection episodes (drop five blocks, push with the exploration
//! policy, or a trained model mixed with it, until the table is empty or `max_pushes`) in
//! parallel and writes one MCAP log each.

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
use crate::model::device::ComputeDevice;
use crate::model::input::InputEncoder;
use crate::model::policy::{LearnedPolicy, ModelExplorationPolicy};
use crate::model::saved::{check_model_world, load_model, LoadedModel};
use crate::sim::policy::{ExplorationPolicy, PushPolicy};
use crate::stages::evaluate::model_identity;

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
    /// A trained model that picks `simulation.model_push_fraction` of the pushes (on the CPU):
    /// a later round of collection that visits the states the model reaches.
    pub model: Option<PathBuf>,
    pub force: bool,
    pub progress: bool,
}

/// The driving model of a collection round, loaded once and cloned into each worker.
struct DrivingModel {
    loaded: LoadedModel,
    encoder: InputEncoder,
    device: burn::tensor::Device,
}

impl DrivingModel {
    fn load(dir: &Path, config: &Config, config_path: &Path) -> Result<Self> {
        let device = ComputeDevice::Cpu.burn()?;
        let loaded = load_model(dir, &device)?;
        check_model_world(&loaded, &config.world, config_path, "collect with")?;
        let encoder = InputEncoder::new(&loaded.card.world, &loaded.card.train, loaded.card.network.encoding);
        Ok(Self { loaded, encoder, device })
    }

    fn policy(&self, config: &Config) -> Box<dyn PushPolicy> {
        let learned = LearnedPolicy::new(
            self.loaded.model.clone().with_kernels(self.loaded.card.train.kernels),
            self.encoder.clone(),
            self.device.clone(),
        );
        Box::new(ModelExplorationPolicy::new(learned, config.simulation.model_push_fraction))
    }
}

fn is_owned_output(name: &str) -> bool {
    name == MANIFEST || (name.starts_with("episode-") && name.ends_with(".mcap"))
}

/// Runs the whole stage.
pub fn run(options: &SimulateOptions) -> Result<RunSummary> {
    if options.episodes == 0 {
        return Err(Error::Invalid("--episodes must be at least 1".into()));
    }
    // A model that cannot drive is refused before anything in --out is touched.
    let driving = options.model.as_deref().map(|dir| DrivingModel::load(dir, &options.config.config, &options.config.path)).transpose()?;
    output::prepare_dir(&options.out, options.force, is_owned_output)?;
    let mut config = options.config.config.clone();
    config.simulation.episodes = options.episodes;
    config.simulation.seed = options.seed;
    let config_toml = config.to_toml();
    let config_sha = sha256_hex(config_toml.as_bytes());
    let identity = match &driving {
        Some(d) => Some(model_identity(&d.loaded, &options.out)?),
        None => None,
    };
    let extra_metadata: Vec<(String, String)> = match &identity {
        Some(id) => vec![
            ("policy".into(), "model".into()),
            ("model".into(), id.dir.display().to_string()),
            ("model_weights_sha256".into(), id.weights_sha256.clone()),
        ],
        None => Vec::new(),
    };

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
                let episode = EpisodeRun {
                    config: &config,
                    config_sha: &config_sha,
                    config_toml: &config_toml,
                    extra_metadata: &extra_metadata,
                };
                let summary = match &driving {
                    Some(d) => episode.run(index, &path, d.policy(&config).as_mut(), true),
                    None => episode.run(index, &path, &mut ExplorationPolicy::new(None), false),
                };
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
        model: identity,
        episode_files,
    };
    let manifest = serde_json::to_vec_pretty(&summary).expect("the manifest serializes");
    output::write_atomic(&options.out.join(MANIFEST), &manifest)?;
    Ok(summary)
}

/// What every episode of one run shares.
struct EpisodeRun<'a> {
    config: &'a Config,
    config_sha: &'a str,
    config_toml: &'a str,
    extra_metadata: &'a [(String, String)],
}

impl EpisodeRun<'_> {
    /// Simulates episode `index` with `policy` and writes its log to `path` (via a temporary
    /// file). `avoid_failed_repeats`: a model, unlike the exploration mix, would repeat a push
    /// that changed nothing, logging the same state again and again.
    fn run(&self, index: u32, path: &Path, policy: &mut dyn PushPolicy, avoid_failed_repeats: bool) -> Result<EpisodeSummary> {
        let config = self.config;
        let spec = EpisodeSpec {
            config,
            index,
            seed: episode_seed(config.simulation.seed, index as u64),
            rules: EpisodeRules {
                max_pushes: config.simulation.max_pushes,
                no_change_limit: None,
                avoid_failed_repeats,
                // The model-driven rounds ban the failed push itself; their data were measured so.
                ban_reach: Default::default(),
                probes_per_state: config.simulation.probes_per_state,
                probe_rule: config.simulation.probe_rule,
            },
        };
        let context = RecordingContext {
            config,
            config_sha: self.config_sha,
            config_toml: self.config_toml,
            extra_metadata: self.extra_metadata,
            probes_per_state: config.simulation.probes_per_state,
        };
        let mut recorder = McapRecorder::create(path, context)?;
        run_episode(&spec, policy, &mut recorder)
    }
}

/// Simulates one collection episode with the exploration mix and writes its log to `path` (via
/// a temporary file).
pub fn simulate_episode(
    config: &Config,
    config_sha: &str,
    config_toml: &str,
    index: u32,
    path: &Path,
) -> Result<EpisodeSummary> {
    let run = EpisodeRun { config, config_sha, config_toml, extra_metadata: &[] };
    run.run(index, path, &mut ExplorationPolicy::new(None), false)
}
