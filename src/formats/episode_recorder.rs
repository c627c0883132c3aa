//! Records an episode of the shared loop (`sim::episode`) as an MCAP log: turns each event into
//! the topics, messages, log lines and metadata of `schemas/README.md` through
//! [`EpisodeLogWriter`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use foxglove::messages::log::Level;

use crate::config::{Config};
use crate::provenance::sha256_hex;
use crate::error::{Error, Result};
use crate::formats::episode_log::{block_frame, EpisodeLogWriter, EPISODE_FORMAT};
use crate::formats::proto;
use crate::provenance;
use crate::sim::episode::{EpisodeObserver, EpisodeSummary, ProbeOutcome};
use crate::sim::policy::Choice;
use crate::sim::shapes::{BlockShape, SHAPE_COLORS, SHAPE_NAMES};
use crate::sim::world::{BlockPlace, PoseSample, PushPlan, PushReport, World};
use crate::sim::PushSource;

/// What the log's metadata and attachment say about the run besides the episode itself.
pub struct RecordingContext<'a> {
    pub config: &'a Config,
    pub config_sha: &'a str,
    pub config_toml: &'a str,
    /// Extra entries of the log's `episode` metadata (e.g. the evaluated policy).
    pub extra_metadata: &'a [(String, String)],
    /// The episode's counterfactual probes per state (0: no `/probe` channel).
    pub probes_per_state: u32,
}

/// An [`EpisodeObserver`] that writes the episode's MCAP log to `path` (via a temporary file,
/// renamed when the episode ends) and fills the summary's `file` and `sha256`.
pub struct McapRecorder<'a> {
    context: RecordingContext<'a>,
    path: PathBuf,
    log: Option<EpisodeLogWriter>,
    /// Pixels per side of the world's heightmaps, known once the scenario starts.
    resolution: usize,
}

impl<'a> McapRecorder<'a> {
    pub fn create(path: &Path, context: RecordingContext<'a>) -> Result<Self> {
        let log = EpisodeLogWriter::create(path, context.config.simulation.mcap_chunk_bytes, context.probes_per_state > 0)?;
        Ok(Self { context, path: path.to_path_buf(), log: Some(log), resolution: 0 })
    }

    fn log(&mut self) -> Result<&mut EpisodeLogWriter> {
        self.log.as_mut().ok_or_else(|| Error::Invalid("the episode log is already finished".into()))
    }

    fn table_height(&self) -> f64 {
        self.context.config.world.table_height_m
    }
}

impl EpisodeObserver for McapRecorder<'_> {
    fn scenario_start(&mut self, index: u32, seed: u64, world: &World) -> Result<()> {
        let b = world.box_placement;
        let (x, y) = b.p_box_m();
        let (box_u, box_v) = world.frame.world_to_uv(x, y);
        self.resolution = world.frame.resolution;
        self.log()?.log(
            0,
            Level::Info,
            format!(
                "scenario start: episode {index}, seed {seed}, box on side {} at offset {:.4} m, inner width {:.4} m, p_box = ({box_u:.2}, {box_v:.2}) px",
                b.side.name(),
                b.offset_m,
                b.inner_width_m
            ),
        )
    }

    fn blocks_settled(&mut self, time_ns: u64, world: &World, shapes: &[usize], redrops: u32) -> Result<()> {
        let world_cfg = &self.context.config.world;
        let (table_side, table_h) = (world_cfg.table_side_m, world_cfg.table_height_m);
        let setup_blocks: Vec<(usize, &BlockShape)> =
            world.blocks.iter().map(|b| (b.slot, &world.shapes()[b.shape])).collect();
        let log = self.log()?;
        log.scene_setup(time_ns, table_side, table_h, &world.box_placement, &setup_blocks)?;
        log.transforms(&world.sample_poses(), table_h)?;
        log.log(
            time_ns,
            Level::Info,
            format!(
                "blocks settled on the table: {} ({} re-drops)",
                shapes.iter().map(|&s| SHAPE_NAMES[s]).collect::<Vec<_>>().join(", "),
                redrops
            ),
        )
    }

    fn state(&mut self, time_ns: u64, resolution: usize, hm1: &[f32]) -> Result<()> {
        self.log()?.heightmap(time_ns, resolution, hm1)
    }

    fn push_chosen(&mut self, time_ns: u64, step: u32, choice: &Choice, plan: &PushPlan) -> Result<()> {
        let resolution = self.resolution;
        let push_length = self.context.config.world.push_length_m;
        let log = self.log()?;
        if let Some(map) = &choice.score_map {
            log.score_map(time_ns, resolution, map)?;
        }
        log.scene_push_arrow(time_ns, [plan.start[0], plan.start[1], plan.fingertip_bottom_z], plan.theta, push_length, step)?;
        log.push(time_ns, push_message(step, choice, plan))
    }

    fn probe(&mut self, time_ns: u64, step: u32, probe: &ProbeOutcome) -> Result<()> {
        let resolution = self.resolution;
        let heightmap: Vec<u8> = probe.hm1.iter().flat_map(|h| h.to_le_bytes()).collect();
        self.log()?.probe(
            time_ns,
            proto::Probe {
                timestamp: None,
                step,
                probe: probe.index,
                push: Some(push_message(step, probe.choice, probe.plan)),
                outcome: Some(outcome_message(step, probe.world, probe.report)),
                resolution: resolution as u32,
                heightmap,
            },
        )
    }

    fn pose_sample(&mut self, sample: &PoseSample) -> Result<()> {
        let table_h = self.table_height();
        self.log()?.transforms(sample, table_h)
    }

    fn push_done(&mut self, time_ns: u64, step: u32, world: &World, report: &PushReport) -> Result<()> {
        let log = self.log()?;
        let removed: Vec<usize> = report.removed.iter().map(|(slot, _)| *slot).collect();
        log.outcome(time_ns, outcome_message(step, world, report))?;
        log.scene_remove_blocks(time_ns, &removed)?;
        for (slot, place) in &report.removed {
            let shape = world.blocks[*slot].shape;
            let place = if *place == BlockPlace::Box { "into the box" } else { "onto the floor" };
            log.log(
                time_ns,
                Level::Info,
                format!("push {step}: {} ({}) fell {place}", block_frame(*slot), SHAPE_NAMES[shape]),
            )?;
        }
        if !report.settled {
            log.log(
                time_ns,
                Level::Warning,
                format!("push {step}: the scene had not settled after {:.2} s", report.settle_seconds),
            )?;
        }
        Ok(())
    }

    fn episode_end(&mut self, time_ns: u64, world: &World, hm1: &[f32], summary: &mut EpisodeSummary) -> Result<()> {
        let mut log = self
            .log
            .take()
            .ok_or_else(|| Error::Invalid("the episode log is already finished".into()))?;
        log.heightmap(time_ns, world.frame.resolution, hm1)?;
        log.log(
            time_ns,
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
        let mut metadata = episode_metadata(self.context.config, self.context.config_sha, world, summary);
        metadata.extend(self.context.extra_metadata.iter().cloned());
        log.finish(metadata, self.context.config_toml, time_ns)?;
        let bytes = std::fs::read(&self.path).map_err(|e| Error::io(&self.path, e))?;
        summary.file = self
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        summary.sha256 = sha256_hex(&bytes);
        Ok(())
    }
}

/// The `/push` message of a push (also the push of a `/probe`).
fn push_message(step: u32, choice: &Choice, plan: &PushPlan) -> proto::Push {
    let action = choice.action;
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
        source: match choice.source {
            PushSource::Random => proto::PushSource::Random,
            PushSource::Edge => proto::PushSource::Edge,
            PushSource::Policy => proto::PushSource::Policy,
        } as i32,
        q_value: choice.q_value,
        mask_value: choice.mask_value,
    }
}

/// The `/outcome` message of a push (also the outcome of a `/probe`): every block's place and
/// position in `world` after it.
fn outcome_message(step: u32, world: &World, report: &PushReport) -> proto::PushOutcome {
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
    }
}

/// The log's `episode` metadata record (`schemas/README.md`, "Metadata").
fn episode_metadata(config: &Config, config_sha: &str, world: &World, summary: &EpisodeSummary) -> BTreeMap<String, String> {
    let b = &world.box_placement;
    let (box_x, box_y) = b.p_box_m();
    let shapes: Vec<String> = world.blocks.iter().map(|b| b.shape.to_string()).collect();
    let names: Vec<&str> = world.blocks.iter().map(|b| SHAPE_NAMES[b.shape]).collect();
    let colors: Vec<String> = world
        .blocks
        .iter()
        .map(|b| {
            let [r, g, bl] = SHAPE_COLORS[b.shape];
            format!("#{:02x}{:02x}{:02x}", (r * 255.0).round() as u8, (g * 255.0).round() as u8, (bl * 255.0).round() as u8)
        })
        .collect();
    let entries: Vec<(&str, String)> = vec![
        ("format", EPISODE_FORMAT.into()),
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
        ("box_u", summary.box_u.to_string()),
        ("box_v", summary.box_v.to_string()),
        ("box_x_m", box_x.to_string()),
        ("box_y_m", box_y.to_string()),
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
    let mut metadata: BTreeMap<String, String> = entries.into_iter().map(|(k, v)| (k.to_string(), v)).collect();
    if summary.probes > 0 {
        metadata.insert("probes".into(), summary.probes.to_string());
        metadata.insert("probes_per_state".into(), config.simulation.probes_per_state.to_string());
    }
    metadata
}
