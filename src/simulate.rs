//! The `simulate` stage: runs collection episodes (drop five blocks, push with the exploration
//! policy until the table is empty or `max_pushes`) in parallel and writes one MCAP log each.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use foxglove::messages::log::Level;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use crate::config::{sha256_hex, Config, LoadedConfig};
use crate::error::{Error, Result};
use crate::formats::episode_log::{block_frame, EpisodeLogWriter};
use crate::formats::proto;
use crate::output;
use crate::progress::{progress_bar, worker_pool};
use crate::provenance;
use crate::rewards::RewardModel;
use crate::seed::episode_seed;
use crate::sim::policy::{ExplorationPolicy, PolicyContext, PushPolicy};
use crate::sim::shapes::{SHAPE_COUNT, SHAPE_NAMES};
use crate::sim::world::{BlockPlace, BoxPlacement, World};
use crate::sim::{Action, PushSource};

/// Name of the run manifest written beside the logs once every episode is finished.
pub const MANIFEST: &str = "simulate.json";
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

/// The file name of episode `index`.
pub fn episode_file_name(index: u32) -> String {
    format!("episode-{index:06}.mcap")
}

fn is_owned_output(name: &str) -> bool {
    name == MANIFEST || (name.starts_with("episode-") && name.ends_with(".mcap"))
}

/// Why an episode stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    /// No block is left on the table (a terminal state).
    TableEmpty,
    /// The push budget ran out (truncated, not terminal).
    MaxPushes,
    /// Evaluation's stop rule: too many pushes in a row changed nothing.
    NoChange,
}

impl EndReason {
    pub fn name(&self) -> &'static str {
        match self {
            EndReason::TableEmpty => "table_empty",
            EndReason::MaxPushes => "max_pushes",
            EndReason::NoChange => "no_change",
        }
    }
}

/// Per-episode figures, also the manifest's rows.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeSummary {
    pub index: u32,
    pub seed: u64,
    pub file: String,
    pub sha256: String,
    pub pushes: u32,
    pub pushes_with_change: u32,
    pub pushes_into_box: u32,
    pub pushes_onto_floor: u32,
    pub n_in_box: u32,
    pub n_on_floor: u32,
    pub n_left_on_table: u32,
    pub end_reason: EndReason,
    /// The box: side index (0 +x, 1 +y, 2 -x, 3 -y), offset along the side, inner width, p_box.
    pub box_side: u8,
    pub box_offset_m: f64,
    pub box_width_m: f64,
    pub box_u: f64,
    pub box_v: f64,
    pub redrops: u32,
    pub settle_cap_hits: u32,
    pub edge_pushes: u32,
}

/// The manifest of a finished run.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub pushbox_version: String,
    pub git_revision: String,
    pub config_path: String,
    pub config_file_sha256: String,
    pub config_sha256: String,
    pub seed: u64,
    pub episodes: u32,
    /// "i/n" when this run is one shard of a larger collection.
    pub shard: Option<String>,
    /// Episode indices this run simulated: [first, end).
    pub first_episode: u32,
    pub end_episode: u32,
    pub pushes: u64,
    pub pushes_with_change: u64,
    pub pushes_into_box: u64,
    pub pushes_onto_floor: u64,
    pub settle_cap_hits: u64,
    pub episode_files: Vec<EpisodeSummary>,
}

impl RunSummary {
    fn percent(&self, part: u64) -> f64 {
        if self.pushes == 0 {
            0.0
        } else {
            100.0 * part as f64 / self.pushes as f64
        }
    }

    /// The closing summary shown to the user.
    pub fn table(&self) -> String {
        format!(
            "episodes                          {}\n\
             pushes                            {}\n\
             - leading to changes              {} ({:.1}%)\n\
             - a block onto the floor          {} ({:.1}%)\n\
             - a block into the box            {} ({:.1}%)\n\
             settle phases that hit the cap    {}\n",
            self.episodes,
            self.pushes,
            self.pushes_with_change,
            self.percent(self.pushes_with_change),
            self.pushes_onto_floor,
            self.percent(self.pushes_onto_floor),
            self.pushes_into_box,
            self.percent(self.pushes_into_box),
            self.settle_cap_hits,
        )
    }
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
        config_sha,
        config_toml,
        index,
        seed: episode_seed(config.simulation.seed, index as u64),
        rules: EpisodeRules {
            max_pushes: config.simulation.max_pushes,
            no_change_limit: None,
            avoid_failed_repeats: false,
        },
        extra_metadata: Vec::new(),
    };
    run_episode(&spec, &mut ExplorationPolicy::new(None), Some(path))
}

/// When an episode stops and what policies may repeat.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeRules {
    /// Push budget (collection: `simulation.max_pushes`; evaluation: the safety cap).
    pub max_pushes: u32,
    /// Stop after this many pushes in a row that change nothing (evaluation's stop rule).
    pub no_change_limit: Option<u32>,
    /// Ask the policy not to repeat a push that changed nothing since the scene last changed.
    pub avoid_failed_repeats: bool,
}

/// One episode to run: its scenario (seed), rules and what its log records.
pub struct EpisodeSpec<'a> {
    pub config: &'a Config,
    pub config_sha: &'a str,
    pub config_toml: &'a str,
    pub index: u32,
    /// Scenario seed: box placement, block shapes and drops come first from it, so every policy
    /// meets the same scenario for the same seed.
    pub seed: u64,
    pub rules: EpisodeRules,
    /// Extra entries of the log's `episode` metadata (e.g. the evaluated policy).
    pub extra_metadata: Vec<(String, String)>,
}

/// Runs one episode with `policy`; writes its MCAP log to `log_path` when given.
pub fn run_episode(spec: &EpisodeSpec, policy: &mut dyn PushPolicy, log_path: Option<&Path>) -> Result<EpisodeSummary> {
    let EpisodeSpec { config, config_sha, config_toml, index, seed, rules, .. } = *spec;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let world_cfg = &config.world;
    let sim_cfg = &config.simulation;
    let box_placement = BoxPlacement::draw(world_cfg, &mut rng);
    let shapes: Vec<usize> = (0..world_cfg.blocks_per_scenario)
        .map(|_| rng.random_range(0..SHAPE_COUNT))
        .collect();
    let mut world = World::new(world_cfg, sim_cfg, box_placement);
    let mut log = match log_path {
        Some(path) => Some(EpisodeLogWriter::create(path, sim_cfg.mcap_chunk_bytes)?),
        None => None,
    };
    // Logging is optional (evaluation records only some scenarios).
    macro_rules! record {
        ($method:ident ( $($arg:expr),* $(,)? )) => {
            if let Some(log) = log.as_mut() {
                log.$method($($arg),*)?;
            }
        };
    }
    let (p_box_x, p_box_y) = box_placement.p_box_m();
    let (box_u, box_v) = world.frame.world_to_uv(p_box_x, p_box_y);
    record!(log(
        0,
        Level::Info,
        format!(
            "scenario start: episode {index}, seed {seed}, box on side {} at offset {:.4} m, inner width {:.4} m, p_box = ({box_u:.2}, {box_v:.2}) px",
            box_placement.side.name(),
            box_placement.offset_m,
            box_placement.inner_width_m
        ),
    ));
    let redrops = world.drop_blocks(&shapes, &mut rng)?;
    let resolution = world.frame.resolution;
    let table_h = world_cfg.table_height_m;
    let t0 = world.time_ns();
    if let Some(log) = log.as_mut() {
        let setup_blocks: Vec<(usize, &crate::sim::shapes::BlockShape)> = world
            .blocks
            .iter()
            .map(|b| (b.slot, &world.shapes()[b.shape]))
            .collect();
        log.scene_setup(t0, world_cfg.table_side_m, table_h, &box_placement, &setup_blocks)?;
        log.transforms(&world.sample_poses(), table_h)?;
    }
    record!(log(
        t0,
        Level::Info,
        format!(
            "blocks settled on the table: {} ({} re-drops)",
            shapes.iter().map(|&s| SHAPE_NAMES[s]).collect::<Vec<_>>().join(", "),
            redrops
        ),
    ));

    let rewards = RewardModel::new(&config.rewards, world_cfg);
    let mut hm = Vec::with_capacity(resolution * resolution);
    world.render_hm1(&mut hm);
    let mut next = Vec::with_capacity(hm.len());
    let mut summary = EpisodeSummary {
        index,
        seed,
        file: log_path
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        sha256: String::new(),
        pushes: 0,
        pushes_with_change: 0,
        pushes_into_box: 0,
        pushes_onto_floor: 0,
        n_in_box: 0,
        n_on_floor: 0,
        n_left_on_table: 0,
        end_reason: EndReason::MaxPushes,
        box_side: box_placement.side as u8,
        box_offset_m: box_placement.offset_m,
        box_width_m: box_placement.inner_width_m,
        box_u,
        box_v,
        redrops,
        settle_cap_hits: 0,
        edge_pushes: 0,
    };
    let mut failed: Vec<Action> = Vec::new();
    let mut no_change_streak = 0u32;
    let mut end_reason = EndReason::MaxPushes;
    for step in 0..rules.max_pushes {
        if world.blocks_on_table() == 0 {
            break;
        }
        if rules.no_change_limit.is_some_and(|limit| no_change_streak >= limit) {
            end_reason = EndReason::NoChange;
            break;
        }
        let t = world.time_ns();
        record!(heightmap(t, resolution, &hm));
        let banned: &[Action] = if rules.avoid_failed_repeats { &failed } else { &[] };
        let context = PolicyContext {
            hm1: &hm,
            world: &world,
            world_config: world_cfg,
            sim_config: sim_cfg,
            banned,
        };
        let choice = policy.choose(&context, &mut rng)?;
        let (action, source) = (choice.action, choice.source);
        let plan = world.plan_push(action, &hm);
        if let Some(log) = log.as_mut() {
            if let Some(map) = &choice.score_map {
                log.score_map(t, resolution, map)?;
            }
            log.scene_push_arrow(t, [plan.start[0], plan.start[1], plan.fingertip_bottom_z], plan.theta, world_cfg.push_length_m, step)?;
            log.push(
                t,
                proto::Push {
                    timestamp: None,
                    step,
                    rotation: action.rotation,
                    row: action.row,
                    col: action.col,
                    theta: plan.theta,
                    start_x: plan.start[0],
                    start_y: plan.start[1],
                    start_z: plan.start[2],
                    end_x: plan.end[0],
                    end_y: plan.end[1],
                    end_z: plan.end[2],
                    fingertip_bottom_z: plan.fingertip_bottom_z,
                    source: match source {
                        PushSource::Random => proto::PushSource::Random,
                        PushSource::Edge => proto::PushSource::Edge,
                        PushSource::Policy => proto::PushSource::Policy,
                    } as i32,
                    q_value: choice.q_value,
                    mask_value: choice.mask_value,
                },
            )?;
        }
        let mut tf_error = None;
        let report = world.push(&plan, |sample| {
            if let (Some(log), None) = (log.as_mut(), tf_error.as_ref()) {
                if let Err(e) = log.transforms(&sample, table_h) {
                    tf_error = Some(e);
                }
            }
        });
        if let Some(e) = tf_error {
            return Err(e);
        }
        let t_end = world.time_ns();
        if let Some(log) = log.as_mut() {
            let removed: Vec<usize> = report.removed.iter().map(|(slot, _)| *slot).collect();
            log.outcome(
                t_end,
                proto::PushOutcome {
                    timestamp: None,
                    step,
                    blocks: world
                        .blocks
                        .iter()
                        .map(|b| proto::BlockState {
                            id: b.slot as u32,
                            shape: b.shape as u32,
                            status: match b.place {
                                BlockPlace::Table => proto::BlockStatus::Table,
                                BlockPlace::Box => proto::BlockStatus::Box,
                                BlockPlace::Floor => proto::BlockStatus::Floor,
                            } as i32,
                            x: b.last_com[0],
                            y: b.last_com[1],
                            z: b.last_com[2],
                        })
                        .collect(),
                    new_in_box: report.new_in_box,
                    new_on_floor: report.new_on_floor,
                    on_table: world.blocks_on_table() as u32,
                    settle_seconds: report.settle_seconds,
                    settled: report.settled,
                },
            )?;
            log.scene_remove_blocks(t_end, &removed)?;
            for (slot, place) in &report.removed {
                let shape = world.blocks[*slot].shape;
                let place = if *place == BlockPlace::Box { "into the box" } else { "onto the floor" };
                log.log(
                    t_end,
                    Level::Info,
                    format!("push {step}: {} ({}) fell {place}", block_frame(*slot), SHAPE_NAMES[shape]),
                )?;
            }
        }
        if !report.settled {
            record!(log(
                t_end,
                Level::Warning,
                format!("push {step}: the scene had not settled after {:.2} s", report.settle_seconds),
            ));
            summary.settle_cap_hits += 1;
        }
        world.render_hm1(&mut next);
        summary.pushes += 1;
        if rewards.change_reward(rewards.change_pixels(&hm, &next)) > 0.0 {
            summary.pushes_with_change += 1;
            no_change_streak = 0;
            failed.clear();
        } else {
            no_change_streak += 1;
            failed.push(action);
        }
        summary.pushes_into_box += (report.new_in_box > 0) as u32;
        summary.pushes_onto_floor += (report.new_on_floor > 0) as u32;
        summary.edge_pushes += (source == PushSource::Edge) as u32;
        summary.n_in_box += report.new_in_box;
        summary.n_on_floor += report.new_on_floor;
        std::mem::swap(&mut hm, &mut next);
    }
    let t_end = world.time_ns();
    summary.n_left_on_table = world.blocks_on_table() as u32;
    summary.end_reason = if summary.n_left_on_table == 0 {
        EndReason::TableEmpty
    } else if end_reason == EndReason::MaxPushes
        && rules.no_change_limit.is_some_and(|limit| no_change_streak >= limit)
    {
        EndReason::NoChange
    } else {
        end_reason
    };
    let Some(mut log) = log else {
        return Ok(summary);
    };
    log.heightmap(t_end, resolution, &hm)?;
    log.log(
        t_end,
        Level::Info,
        format!(
            "episode end ({}): {} pushes, {} in the box, {} on the floor, {} left on the table",
            summary.end_reason.name(),
            summary.pushes,
            summary.n_in_box,
            summary.n_on_floor,
            summary.n_left_on_table
        ),
    )?;
    let mut metadata = episode_metadata(config, config_sha, &world, &summary, (box_u, box_v), (p_box_x, p_box_y));
    metadata.extend(spec.extra_metadata.iter().cloned());
    log.finish(metadata, config_toml, t_end)?;
    let path = log_path.expect("a log has a path");
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    summary.sha256 = sha256_hex(&bytes);
    Ok(summary)
}

fn episode_metadata(
    config: &Config,
    config_sha: &str,
    world: &World,
    summary: &EpisodeSummary,
    box_uv: (f64, f64),
    box_xy: (f64, f64),
) -> BTreeMap<String, String> {
    let b = &world.box_placement;
    let shapes: Vec<String> = world.blocks.iter().map(|b| b.shape.to_string()).collect();
    let names: Vec<&str> = world.blocks.iter().map(|b| SHAPE_NAMES[b.shape]).collect();
    let colors: Vec<String> = world
        .blocks
        .iter()
        .map(|b| {
            let [r, g, bl] = crate::sim::shapes::SHAPE_COLORS[b.shape];
            format!("#{:02x}{:02x}{:02x}", (r * 255.0).round() as u8, (g * 255.0).round() as u8, (bl * 255.0).round() as u8)
        })
        .collect();
    let entries: Vec<(&str, String)> = vec![
        ("format", "pushbox.episode/1".into()),
        ("episode_index", summary.index.to_string()),
        ("seed", summary.seed.to_string()),
        ("run_seed", config.simulation.seed.to_string()),
        ("heightmap_resolution", world.frame.resolution.to_string()),
        ("workspace_side_m", config.world.workspace_side_m.to_string()),
        ("pixel_size_m", world.frame.pixel_m().to_string()),
        ("table_side_m", config.world.table_side_m.to_string()),
        ("table_height_m", config.world.table_height_m.to_string()),
        ("box_side", (b.side as u8).to_string()),
        ("box_side_name", b.side.name().into()),
        ("box_offset_m", b.offset_m.to_string()),
        ("box_inner_width_m", b.inner_width_m.to_string()),
        ("box_inner_depth_m", b.inner_depth_m.to_string()),
        ("box_wall_height_m", b.wall_height_m.to_string()),
        ("box_u", box_uv.0.to_string()),
        ("box_v", box_uv.1.to_string()),
        ("box_x_m", box_xy.0.to_string()),
        ("box_y_m", box_xy.1.to_string()),
        ("hm2_box_height_m", config.world.hm2_box_height_m.to_string()),
        ("block_shapes", shapes.join(",")),
        ("block_shape_names", names.join(",")),
        ("block_colors", colors.join(",")),
        ("pushes", summary.pushes.to_string()),
        ("end_reason", summary.end_reason.name().into()),
        ("n_in_box", summary.n_in_box.to_string()),
        ("n_on_floor", summary.n_on_floor.to_string()),
        ("n_left_on_table", summary.n_left_on_table.to_string()),
        ("redrops", summary.redrops.to_string()),
        ("settle_cap_hits", summary.settle_cap_hits.to_string()),
        ("pushbox_version", provenance::VERSION.into()),
        ("git_revision", provenance::git_revision().into()),
        ("config_sha256", config_sha.into()),
    ];
    entries.into_iter().map(|(k, v)| (k.to_string(), v)).collect()
}
