//! The `evaluate` stage: roll a policy out on held-out scenarios (paper Sec. III-B) and report
//! N_ObjB, N_ObjG, N_ObjT and N_Act per scenario (`scenarios.parquet`), their means with
//! bootstrap 95% confidence intervals (`summary.json`), and MCAP rollouts of the first K.
//! Policies: a trained model, or the baselines random, edge and toward-box.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use arrow::array::{ArrayRef, Float32Array, RecordBatch, StringArray, UInt32Array, UInt64Array, UInt8Array};
use arrow::datatypes::{Field, Schema};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::config::{LoadedConfig};
use crate::provenance::sha256_hex;
use crate::error::{Error, Result};
use crate::model::device::ComputeDevice;
use crate::model::input::InputEncoder;
use crate::model::policy::LearnedPolicy;
use crate::model::saved::{check_model_world, load_model, LoadedModel, CARD_FILE, WEIGHTS_FILE};
use crate::output::{self, write_atomic};
use crate::progress::{progress_bar, worker_pool};
use crate::provenance;
use crate::seed::episode_seed;
use crate::formats::episode_recorder::{McapRecorder, RecordingContext};
use crate::formats::experience::DatasetProvenance;
use crate::sim::frame::HeightmapFrame;
use crate::sim::episode::{run_episode, EndReason, EpisodeRules, EpisodeSpec, EpisodeSummary};
use crate::sim::oracle::GreedyOraclePolicy;
use crate::sim::policy::{Choice, ExplorationPolicy, PolicyContext, PushPolicy, TowardBoxPolicy};

pub use crate::formats::evaluation::{
    EvaluationRules, EvaluationSummary, Metric, Metrics, ModelIdentity, Timing, ROLLOUTS_DIR, SCENARIOS_FILE,
    SUMMARY_FILE, SUMMARY_FORMAT,
};

/// Who pushes.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicyChoice {
    /// A trained model directory.
    Model(PathBuf),
    /// Uniform over all 16 x res x res actions.
    Random,
    /// The exploration heuristic alone (edge proposals; uniform random when there are none).
    Edge,
    /// The scripted push of the block nearest the box straight into it.
    TowardBox,
    /// The best of candidate pushes tried on snapshots of the world, by R^p (reads the simulator).
    GreedyOracle,
}

impl PolicyChoice {
    pub fn name(&self) -> String {
        match self {
            Self::Model(_) => "model".into(),
            Self::Random => "random".into(),
            Self::Edge => "edge".into(),
            Self::TowardBox => "toward-box".into(),
            Self::GreedyOracle => "greedy-oracle".into(),
        }
    }
}

/// What `pushbox evaluate` was asked to do; scenario counts and rules come from the config's
/// `[evaluate]` section, command-line overrides already applied.
#[derive(Debug, Clone)]
pub struct EvaluateOptions {
    pub config: LoadedConfig,
    pub policy: PolicyChoice,
    pub out: PathBuf,
    pub jobs: Option<usize>,
    /// Where a model's network runs (baselines have none); the CPU is the reference.
    pub device: ComputeDevice,
    pub force: bool,
    pub progress: bool,
}


fn is_owned_output(name: &str) -> bool {
    matches!(name, SCENARIOS_FILE | SUMMARY_FILE | ROLLOUTS_DIR)
}

/// Times every choice of the wrapped policy.
struct Timed {
    inner: Box<dyn PushPolicy>,
    elapsed: Duration,
}

impl PushPolicy for Timed {
    fn choose(&mut self, context: &PolicyContext, rng: &mut ChaCha8Rng) -> Result<Choice> {
        let started = Instant::now();
        let choice = self.inner.choose(context, rng);
        self.elapsed += started.elapsed();
        choice
    }

    fn candidates_simulated(&self) -> u64 {
        self.inner.candidates_simulated()
    }
}

/// The scenario seeds a model's training data came from (its dataset's provenance).
fn training_seeds(loaded: &LoadedModel) -> Result<BTreeMap<u64, String>> {
    let card_path = loaded.dir.join(CARD_FILE);
    let provenance = loaded.card.data.provenance.clone().ok_or_else(|| Error::Input {
        path: card_path.clone(),
        problem: "records no dataset provenance (data.provenance), so held-out scenarios cannot be checked".into(),
    })?;
    let provenance: DatasetProvenance = serde_json::from_value(provenance).map_err(|e| Error::Input {
        path: card_path.clone(),
        problem: format!(
            "data.provenance is not a dataset provenance ({e}; a dataset from an older extract?); re-extract and \
             retrain so held-out scenarios can be checked"
        ),
    })?;
    Ok(provenance.inputs.into_iter().map(|input| (input.seed, input.file)).collect())
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let position = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (position.floor() as usize, position.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (position - lo as f64)
}

/// Mean and percentile-bootstrap 95% interval of `values`, resampling with `rng`.
pub fn bootstrap(values: &[f64], resamples: u32, rng: &mut ChaCha8Rng) -> (f64, [f64; 2]) {
    let n = values.len();
    let mean = values.iter().sum::<f64>() / n as f64;
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| (0..n).map(|_| values[rng.random_range(0..n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    (mean, [percentile(&means, 0.025), percentile(&means, 0.975)])
}

/// Runs the stage.
pub fn run(options: &EvaluateOptions) -> Result<EvaluationSummary> {
    let rules_config = &options.config.config.evaluate;
    // Baselines run no network, so any device will do for them.
    let device = match options.policy {
        PolicyChoice::Model(_) => options.device.burn()?,
        _ => burn::tensor::Device::flex(),
    };
    let model = load_evaluated_model(options, &device)?;
    let seeds: Vec<u64> = (0..rules_config.scenarios)
        .map(|i| episode_seed(rules_config.seed, i as u64))
        .collect();
    if let Some(loaded) = &model {
        check_held_out(loaded, &seeds)?;
    }
    output::prepare_dir(&options.out, options.force, is_owned_output)?;
    let rollouts = options.out.join(ROLLOUTS_DIR);
    if rules_config.record > 0 {
        std::fs::create_dir_all(&rollouts).map_err(|e| Error::io(&rollouts, e))?;
    }
    let rules = EpisodeRules {
        max_pushes: rules_config.max_pushes,
        no_change_limit: Some(rules_config.no_change_limit),
        avoid_failed_repeats: rules_config.avoid_failed_repeats,
        ban_reach: rules_config.ban_reach(HeightmapFrame::of_world(&options.config.config.world).pixel_m()),
        // Evaluation measures a policy; probes are collection's.
        probes_per_state: 0,
        probe_rule: Default::default(),
    };
    let started = Instant::now();
    let results = roll_out(options, model.as_ref(), &device, &seeds, rules)?;
    let wall_seconds = started.elapsed().as_secs_f64();
    let summary = summarize(options, model.as_ref(), rules, &results, wall_seconds)?;
    if summary.push_cap_hits > 0 {
        tracing::warn!(
            "{} scenarios hit the safety cap of {} pushes",
            summary.push_cap_hits,
            rules.max_pushes
        );
    }
    write_evaluation(&options.out, &summary, &results)?;
    Ok(summary)
}

/// One rolled-out scenario and where its time went.
struct ScenarioResult {
    episode: EpisodeSummary,
    /// Choosing pushes (network inference for a model).
    policy_time: Duration,
    /// Everything else: simulation, rendering, recording.
    simulation_time: Duration,
    /// Pushes the policy simulated on snapshots to choose (the oracle's).
    candidates_simulated: u64,
}

/// The model of `--model`, checked against the evaluation's world.
fn load_evaluated_model(options: &EvaluateOptions, device: &burn::tensor::Device) -> Result<Option<LoadedModel>> {
    let PolicyChoice::Model(dir) = &options.policy else {
        return Ok(None);
    };
    let config = &options.config.config;
    let loaded = load_model(dir, device)?;
    check_model_world(&loaded, &config.world, &options.config.path, "evaluate with")?;
    Ok(Some(loaded))
}

/// Refuses an evaluation that would meet scenarios the model was trained on.
fn check_held_out(loaded: &LoadedModel, seeds: &[u64]) -> Result<()> {
    let trained = training_seeds(loaded)?;
    let overlap: Vec<(usize, u64)> = seeds
        .iter()
        .enumerate()
        .filter(|(_, s)| trained.contains_key(s))
        .map(|(i, &s)| (i, s))
        .collect();
    if let Some(&(i, seed)) = overlap.first() {
        return Err(Error::Input {
            path: loaded.dir.join(CARD_FILE),
            problem: format!(
                "was trained on {} of the {} evaluation scenarios (e.g. scenario {i}, seed {seed}, is {} of its \
                 training data); choose another evaluation seed (--seed or evaluate.seed)",
                overlap.len(),
                seeds.len(),
                trained[&seed]
            ),
        });
    }
    Ok(())
}

/// Rolls the policy out on every scenario in parallel, recording the first `evaluate.record`.
fn roll_out(
    options: &EvaluateOptions,
    model: Option<&LoadedModel>,
    device: &burn::tensor::Device,
    seeds: &[u64],
    rules: EpisodeRules,
) -> Result<Vec<ScenarioResult>> {
    let config = &options.config.config;
    let rules_config = &config.evaluate;
    let config_toml = config.to_toml();
    let config_sha = sha256_hex(config_toml.as_bytes());
    let encoder = model.map(|m| InputEncoder::new(&m.card.world, &m.card.train, m.card.network.encoding));
    let make_policy = || -> Box<dyn PushPolicy> {
        match (&options.policy, model, &encoder) {
            (PolicyChoice::Model(_), Some(loaded), Some(encoder)) => {
                Box::new(
                    LearnedPolicy::new(loaded.model.clone().with_kernels(rules_config.kernels), encoder.clone(), device.clone())
                        .with_views(&rules_config.symmetry_views()),
                )
            }
            (PolicyChoice::Random, ..) => Box::new(ExplorationPolicy::new(Some(1.0))),
            (PolicyChoice::TowardBox, ..) => Box::new(TowardBoxPolicy::new()),
            (PolicyChoice::GreedyOracle, ..) => {
                Box::new(GreedyOraclePolicy::new(&config.rewards, &config.world, rules_config.oracle_candidates()))
            }
            _ => Box::new(ExplorationPolicy::new(Some(0.0))),
        }
    };
    let mut extra_metadata = vec![("policy".to_string(), options.policy.name())];
    if let Some(loaded) = model {
        extra_metadata.push(("model".to_string(), loaded.dir.display().to_string()));
    }

    let progress = progress_bar("evaluate", "scenarios", seeds.len() as u64, options.progress);
    let in_box = AtomicU64::new(0);
    let finished = AtomicU64::new(0);
    let results: Vec<Result<ScenarioResult>> = worker_pool(options.jobs)?.install(|| {
        seeds
            .par_iter()
            .enumerate()
            .map(|(index, &seed)| {
                let spec = EpisodeSpec { config, index: index as u32, seed, rules };
                let mut recorder = match index < rules_config.record as usize {
                    true => Some(McapRecorder::create(
                        &rollout_path(&options.out, index as u32),
                        RecordingContext {
                            config,
                            config_sha: &config_sha,
                            config_toml: &config_toml,
                            extra_metadata: &extra_metadata,
                            probes_per_state: rules.probes_per_state,
                        },
                    )?),
                    false => None,
                };
                let mut policy = Timed {
                    inner: make_policy(),
                    elapsed: Duration::ZERO,
                };
                let scenario_started = Instant::now();
                let episode = match recorder.as_mut() {
                    Some(recorder) => run_episode(&spec, &mut policy, recorder)?,
                    None => run_episode(&spec, &mut policy, &mut ())?,
                };
                let wall = scenario_started.elapsed();
                let b = in_box.fetch_add(episode.n_in_box as u64, Ordering::Relaxed) + episode.n_in_box as u64;
                let done = finished.fetch_add(1, Ordering::Relaxed) + 1;
                progress.set_message(format!("N_ObjB {:.2}", b as f64 / done as f64));
                progress.inc(1);
                Ok(ScenarioResult {
                    episode,
                    policy_time: policy.elapsed,
                    simulation_time: wall.saturating_sub(policy.elapsed),
                    candidates_simulated: policy.candidates_simulated(),
                })
            })
            .collect()
    });
    progress.finish_and_clear();
    results.into_iter().collect()
}

/// The identity and provenance of an evaluated model, with the sha256 of its card and weights
/// and its directory as seen from `out`, the summary's directory.
pub(crate) fn model_identity(loaded: &LoadedModel, out: &Path) -> Result<ModelIdentity> {
    let card = &loaded.card;
    let file_sha = |name: &str| -> Result<String> {
        let path = loaded.dir.join(name);
        std::fs::read(&path).map(|b| sha256_hex(&b)).map_err(|e| Error::io(&path, e))
    };
    let absolute = |path: &Path| std::fs::canonicalize(path).map_err(|e| Error::io(path, e));
    let dir_from_summary = pathdiff::diff_paths(absolute(&loaded.dir)?, absolute(out)?);
    Ok(ModelIdentity {
        dir: loaded.dir.clone(),
        dir_from_summary,
        variant: card.variant,
        encoding: card.network.encoding,
        kernel_sigma_px_224: card.train.kernel_sigma_px_224,
        losses: card.train.effective_losses(),
        resolution: card.network.resolution,
        best_epoch: card.result.best_epoch,
        config_json_sha256: file_sha(CARD_FILE)?,
        weights_sha256: file_sha(WEIGHTS_FILE)?,
        data_sha256: card.data.sha256.clone(),
        data_path: card.data.path.clone(),
        train_seed: card.train.seed,
    })
}

/// `summary.json` of the rolled-out scenarios: means with bootstrap intervals, end reasons, the
/// policy's identity and the timing.
fn summarize(
    options: &EvaluateOptions,
    model: Option<&LoadedModel>,
    rules: EpisodeRules,
    results: &[ScenarioResult],
    wall_seconds: f64,
) -> Result<EvaluationSummary> {
    let config = &options.config.config;
    let rules_config = &config.evaluate;
    let blocks = config.world.blocks_per_scenario;
    let mut end_reasons = BTreeMap::new();
    for s in results.iter().map(|r| &r.episode) {
        *end_reasons.entry(s.end_reason.name().to_string()).or_insert(0u32) += 1;
        if s.n_in_box + s.n_on_floor + s.n_left_on_table != blocks {
            return Err(Error::Invalid(format!(
                "scenario {} accounts for {} blocks instead of {blocks}",
                s.index,
                s.n_in_box + s.n_on_floor + s.n_left_on_table
            )));
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(crate::seed::splitmix64(rules_config.seed ^ 0xB007));
    let mut metric = |f: fn(&EpisodeSummary) -> u32, share: bool| {
        let values: Vec<f64> = results.iter().map(|r| f(&r.episode) as f64).collect();
        let (mean, ci95) = bootstrap(&values, rules_config.bootstrap_samples, &mut rng);
        let pct = |x: f64| 100.0 * x / blocks as f64;
        Metric {
            mean,
            ci95,
            percent: share.then(|| pct(mean)),
            percent_ci95: share.then(|| [pct(ci95[0]), pct(ci95[1])]),
        }
    };
    let metrics = Metrics {
        n_obj_b: metric(|s| s.n_in_box, true),
        n_obj_g: metric(|s| s.n_on_floor, true),
        n_obj_t: metric(|s| s.n_left_on_table, true),
        n_act: metric(|s| s.pushes, false),
    };
    let pushes: u64 = results.iter().map(|r| r.episode.pushes as u64).sum();
    let policy_seconds: f64 = results.iter().map(|r| r.policy_time.as_secs_f64()).sum();
    let simulation_seconds: f64 = results.iter().map(|r| r.simulation_time.as_secs_f64()).sum();
    let per_push = |seconds: f64| 1000.0 * seconds / pushes.max(1) as f64;
    let candidates: u64 = results.iter().map(|r| r.candidates_simulated).sum();
    let recorded: Vec<String> = results
        .iter()
        .filter(|r| !r.episode.file.is_empty())
        .map(|r| format!("{ROLLOUTS_DIR}/{}", r.episode.file))
        .collect();
    Ok(EvaluationSummary {
        format: SUMMARY_FORMAT.into(),
        pushbox_version: provenance::VERSION.into(),
        git_revision: provenance::git_revision().into(),
        policy: options.policy.name(),
        model: model.map(|m| model_identity(m, &options.out)).transpose()?,
        config_file: options.config.path.clone(),
        config_file_sha256: options.config.file_sha256.clone(),
        seed: rules_config.seed,
        scenarios: rules_config.scenarios,
        blocks_per_scenario: blocks,
        rules: EvaluationRules {
            max_pushes: rules.max_pushes,
            no_change_limit: rules_config.no_change_limit,
            avoid_failed_repeats: rules.avoid_failed_repeats,
            bootstrap_samples: rules_config.bootstrap_samples,
            failed_push_reach_m: rules_config.failed_push_reach_m,
            failed_push_reach_rotations: rules_config.failed_push_reach_rotations,
            symmetry_views: rules_config.symmetry_views,
        },
        metrics,
        push_cap_hits: end_reasons.get(EndReason::MaxPushes.name()).copied().unwrap_or(0),
        end_reasons,
        settle_cap_hits: results.iter().map(|r| r.episode.settle_cap_hits).sum(),
        recorded,
        timing: Timing {
            wall_seconds,
            pushes,
            policy_seconds,
            simulation_seconds,
            pushes_per_s: pushes as f64 / wall_seconds,
            policy_ms_per_push: per_push(policy_seconds),
            candidate_pushes_per_state: (candidates > 0).then(|| candidates as f64 / pushes.max(1) as f64),
            simulation_ms_per_push: per_push(simulation_seconds),
            device: if model.is_some() { options.device.to_string() } else { "none".into() },
        },
    })
}

/// Writes `scenarios.parquet` and, last, `summary.json` (a directory with it is a complete
/// evaluation).
fn write_evaluation(out: &Path, summary: &EvaluationSummary, results: &[ScenarioResult]) -> Result<()> {
    let episodes: Vec<&EpisodeSummary> = results.iter().map(|r| &r.episode).collect();
    let summary_json = serde_json::to_string_pretty(summary).expect("the summary serializes");
    // The table's provenance leaves out the timing, so equal runs give equal bytes.
    let provenance_json = serde_json::json!({
        "format": summary.format,
        "pushbox_version": summary.pushbox_version,
        "git_revision": summary.git_revision,
        "policy": summary.policy,
        "model": summary.model,
        "config_file_sha256": summary.config_file_sha256,
        "seed": summary.seed,
        "scenarios": summary.scenarios,
        "rules": summary.rules,
    })
    .to_string();
    write_atomic(&out.join(SCENARIOS_FILE), &scenarios_parquet(&episodes, &provenance_json)?)?;
    write_atomic(&out.join(SUMMARY_FILE), summary_json.as_bytes())
}

/// scenarios.parquet: one row per scenario.
fn scenarios_parquet(rows: &[&EpisodeSummary], provenance_json: &str) -> Result<Vec<u8>> {
    let u32s = |f: fn(&EpisodeSummary) -> u32| Arc::new(UInt32Array::from_iter_values(rows.iter().map(|s| f(s)))) as ArrayRef;
    let f32s = |f: fn(&EpisodeSummary) -> f64| Arc::new(Float32Array::from_iter_values(rows.iter().map(|s| f(s) as f32))) as ArrayRef;
    let u8s = |f: fn(&EpisodeSummary) -> u32| Arc::new(UInt8Array::from_iter_values(rows.iter().map(|s| f(s) as u8))) as ArrayRef;
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("scenario", u32s(|s| s.index)),
        ("seed", Arc::new(UInt64Array::from_iter_values(rows.iter().map(|s| s.seed)))),
        ("box_side", u8s(|s| s.box_side as u32)),
        ("box_offset_m", f32s(|s| s.box_offset_m)),
        ("box_width_m", f32s(|s| s.box_width_m)),
        ("box_u", f32s(|s| s.box_u)),
        ("box_v", f32s(|s| s.box_v)),
        ("n_obj_b", u8s(|s| s.n_in_box)),
        ("n_obj_g", u8s(|s| s.n_on_floor)),
        ("n_obj_t", u8s(|s| s.n_left_on_table)),
        ("n_act", u32s(|s| s.pushes)),
        ("pushes_with_change", u32s(|s| s.pushes_with_change)),
        ("end_reason", Arc::new(StringArray::from_iter_values(rows.iter().map(|s| s.end_reason.name())))),
        ("settle_cap_hits", u32s(|s| s.settle_cap_hits)),
        (
            "rollout",
            Arc::new(StringArray::from_iter(
                rows.iter().map(|s| (!s.file.is_empty()).then(|| format!("{ROLLOUTS_DIR}/{}", s.file))),
            )),
        ),
    ];
    let fields: Vec<Field> = columns
        .iter()
        .map(|(name, array)| Field::new(*name, array.data_type().clone(), *name == "rollout"))
        .collect();
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema, columns.into_iter().map(|(_, a)| a).collect())
        .map_err(|e| Error::Invalid(format!("cannot build the scenario table: {e}")))?;
    crate::formats::parquet_write::single_batch_parquet(&batch, provenance_json, "scenario table")
}

/// The path of a recorded rollout.
pub fn rollout_path(out: &Path, scenario: u32) -> PathBuf {
    out.join(ROLLOUTS_DIR).join(format!("scenario-{scenario:06}.mcap"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bootstrap_interval_brackets_the_mean_and_collapses_on_constant_data() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (mean, ci) = bootstrap(&[2.0; 50], 500, &mut rng);
        assert_eq!((mean, ci), (2.0, [2.0, 2.0]));
        let values: Vec<f64> = (0..200).map(|i| (i % 6) as f64).collect();
        let (mean, [lo, hi]) = bootstrap(&values, 2000, &mut rng);
        assert!((mean - 2.48).abs() < 1e-12);
        // The standard error is about 1.71 / sqrt(200) = 0.12, so the interval is about +-0.24.
        assert!(lo < mean && mean < hi);
        assert!((hi - lo - 0.47).abs() < 0.1, "[{lo}, {hi}]");
    }
}
