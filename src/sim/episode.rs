//! The episode loop that `simulate`, `evaluate` and `bench` all drive: draw a scenario from its
//! seed, drop the blocks, then let a policy push until the table is empty, the push budget is
//! spent or (evaluation) too many pushes in a row changed nothing. What happens is reported to an
//! [`EpisodeObserver`]; the MCAP recorder in `formats::episode_recorder` is one, `()` records
//! nothing. The loop itself knows no file format.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::error::Result;
use crate::rewards::RewardModel;
use crate::sim::policy::{Choice, PolicyContext, PushPolicy};
use crate::sim::shapes::SHAPE_COUNT;
use crate::sim::world::{BoxPlacement, PoseSample, PushPlan, PushReport, World};
use crate::sim::{Action, PushSource};

/// Why an episode stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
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

/// Per-episode figures, also the rows of `simulate`'s manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    pub index: u32,
    pub seed: u64,
    /// The log's file name and sha256, set by the recorder that wrote one (empty otherwise).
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

/// One episode to run: its scenario (seed) and rules.
pub struct EpisodeSpec<'a> {
    pub config: &'a Config,
    pub index: u32,
    /// Scenario seed: box placement, block shapes and drops come first from it, so every policy
    /// meets the same scenario for the same seed.
    pub seed: u64,
    pub rules: EpisodeRules,
}

/// What the loop reports, in the order it happens. Every method defaults to doing nothing; an
/// error stops the episode and is returned by [`run_episode`].
pub trait EpisodeObserver {
    /// The world is built and the box placed; no block is dropped yet.
    fn scenario_start(&mut self, _index: u32, _seed: u64, _world: &World) -> Result<()> {
        Ok(())
    }
    /// The blocks (shape indices `shapes`) have settled on the table after `redrops` re-drops.
    fn blocks_settled(&mut self, _time_ns: u64, _world: &World, _shapes: &[usize], _redrops: u32) -> Result<()> {
        Ok(())
    }
    /// The state before push `step`: HM1, row-major, `resolution` pixels per side.
    fn state(&mut self, _time_ns: u64, _resolution: usize, _hm1: &[f32]) -> Result<()> {
        Ok(())
    }
    /// The policy chose `choice`, to be performed as `plan`.
    fn push_chosen(&mut self, _time_ns: u64, _step: u32, _choice: &Choice, _plan: &PushPlan) -> Result<()> {
        Ok(())
    }
    /// A pose sample of every moving frame while the push runs.
    fn pose_sample(&mut self, _sample: &PoseSample) -> Result<()> {
        Ok(())
    }
    /// Push `step` and the settling after it are done.
    fn push_done(&mut self, _time_ns: u64, _step: u32, _world: &World, _report: &PushReport) -> Result<()> {
        Ok(())
    }
    /// The episode is over: `hm1` is the final state; the observer may fill the summary's
    /// `file` and `sha256`.
    fn episode_end(&mut self, _time_ns: u64, _world: &World, _hm1: &[f32], _summary: &mut EpisodeSummary) -> Result<()> {
        Ok(())
    }
}

/// Records nothing (evaluation's unrecorded scenarios, benchmarks).
impl EpisodeObserver for () {}

/// Runs one episode with `policy`, reporting to `observer`.
pub fn run_episode(spec: &EpisodeSpec, policy: &mut dyn PushPolicy, observer: &mut dyn EpisodeObserver) -> Result<EpisodeSummary> {
    let EpisodeSpec { config, index, seed, rules } = *spec;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let world_cfg = &config.world;
    let sim_cfg = &config.simulation;
    let box_placement = BoxPlacement::draw(world_cfg, &mut rng);
    let shapes: Vec<usize> = (0..world_cfg.blocks_per_scenario)
        .map(|_| rng.random_range(0..SHAPE_COUNT))
        .collect();
    let mut world = World::new(world_cfg, sim_cfg, box_placement);
    let (p_box_x, p_box_y) = box_placement.p_box_m();
    let (box_u, box_v) = world.frame.world_to_uv(p_box_x, p_box_y);
    observer.scenario_start(index, seed, &world)?;
    let redrops = world.drop_blocks(&shapes, &mut rng)?;
    let resolution = world.frame.resolution;
    observer.blocks_settled(world.time_ns(), &world, &shapes, redrops)?;

    let rewards = RewardModel::new(&config.rewards, world_cfg);
    let mut hm = Vec::with_capacity(resolution * resolution);
    world.render_hm1(&mut hm);
    let mut next = Vec::with_capacity(hm.len());
    let mut summary = EpisodeSummary {
        index,
        seed,
        file: String::new(),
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
        observer.state(t, resolution, &hm)?;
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
        observer.push_chosen(t, step, &choice, &plan)?;
        // The physics callback cannot fail; the first observer error is kept and returned.
        let mut sample_error = None;
        let report = world.push(&plan, |sample| {
            if sample_error.is_none() {
                if let Err(e) = observer.pose_sample(&sample) {
                    sample_error = Some(e);
                }
            }
        });
        if let Some(e) = sample_error {
            return Err(e);
        }
        observer.push_done(world.time_ns(), step, &world, &report)?;
        if !report.settled {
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
    observer.episode_end(world.time_ns(), &world, &hm, &mut summary)?;
    Ok(summary)
}
