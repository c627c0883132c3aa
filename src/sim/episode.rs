//! The episode loop that `simulate`, `evaluate` and `bench` all drive: draw a scenario from its
//! seed, drop the blocks, then let a policy push until the table is empty, the push budget is
//! spent or (evaluation) too many pushes in a row changed nothing. What happens is reported to an
//! [`EpisodeObserver`]; the MCAP recorder in `formats::episode_recorder` is one, `()` records
//! nothing. The loop itself knows no file format.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::{Config, ProbeRule};
use crate::error::Result;
use crate::rewards::RewardModel;
use crate::sim::oracle::ObjectPushSampler;
use crate::seed::splitmix64;
use crate::sim::policy::{BanReach, Banned, BoxAimedSampler, Choice, ExplorationPolicy, PolicyContext, PushPolicy};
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
    /// Counterfactual probe pushes made (collection with `simulation.probes_per_state` > 0).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub probes: u32,
}

fn is_zero(value: &u32) -> bool {
    *value == 0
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
    /// How far each such ban reaches (the push itself only by default).
    pub ban_reach: BanReach,
    /// Counterfactual probes before each push (0: none), drawn by `probe_rule`.
    pub probes_per_state: u32,
    pub probe_rule: ProbeRule,
}

/// Mixed into the scenario seed for the probes' own random stream.
const PROBE_STREAM: u64 = 0x7072_6F62_6573_2121;

/// One counterfactual probe of a state: a push tried on an exact copy of the world.
pub struct ProbeOutcome<'a> {
    /// Probe number of the state, 0..probes_per_state.
    pub index: u32,
    pub choice: &'a Choice,
    pub plan: &'a PushPlan,
    pub report: &'a PushReport,
    /// The copy after the probe (its blocks' places and positions).
    pub world: &'a World,
    /// HM1 of the copy after the probe.
    pub hm1: &'a [f32],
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
    /// A counterfactual probe of the state before push `step` (after `push_chosen`, before the
    /// push is performed).
    fn probe(&mut self, _time_ns: u64, _step: u32, _probe: &ProbeOutcome) -> Result<()> {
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
        probes: 0,
    };
    // One prober, or two that take turns (even probe indices the first).
    let mut probers: Vec<Box<dyn PushPolicy>> = match rules.probe_rule {
        ProbeRule::Exploration => vec![Box::new(ExplorationPolicy::new(None))],
        ProbeRule::Edge => vec![Box::new(ExplorationPolicy::new(Some(0.0)))],
        ProbeRule::Random => vec![Box::new(ExplorationPolicy::new(Some(1.0)))],
        ProbeRule::Objects => vec![Box::new(ObjectPushSampler::new(&config.rewards))],
        ProbeRule::TowardBox => vec![Box::new(BoxAimedSampler::new())],
        ProbeRule::ExplorationAndBox => vec![Box::new(ExplorationPolicy::new(None)), Box::new(BoxAimedSampler::new())],
    };
    let mut probe_hm = Vec::with_capacity(hm.len());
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
        let banned = if rules.avoid_failed_repeats { Banned { actions: &failed, reach: rules.ban_reach } } else { Banned::NONE };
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
        if rules.probes_per_state > 0 {
            // Their own stream per state, and never the performed push or an earlier probe again:
            // the episode's draws, hence its trajectory, are those of an episode without probes.
            let mut probe_rng = ChaCha8Rng::seed_from_u64(splitmix64(seed ^ PROBE_STREAM) ^ splitmix64(step as u64));
            let mut tried = vec![action];
            for index in 0..rules.probes_per_state {
                let context = PolicyContext {
                    hm1: &hm,
                    world: &world,
                    world_config: world_cfg,
                    sim_config: sim_cfg,
                    banned: Banned::exact(&tried),
                };
                let turns = probers.len();
                let probe_choice = probers[index as usize % turns].choose(&context, &mut probe_rng)?;
                let mut copy = world.snapshot();
                let probe_plan = copy.plan_push(probe_choice.action, &hm);
                let report = copy.push(&probe_plan, |_| {});
                copy.render_hm1(&mut probe_hm);
                tried.push(probe_choice.action);
                let probe = ProbeOutcome {
                    index,
                    choice: &probe_choice,
                    plan: &probe_plan,
                    report: &report,
                    world: &copy,
                    hm1: &probe_hm,
                };
                observer.probe(t, step, &probe)?;
                summary.probes += 1;
            }
        }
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
    summary.end_reason = final_end_reason(summary.n_left_on_table, end_reason, no_change_streak, rules.no_change_limit);
    observer.episode_end(world.time_ns(), &world, &hm, &mut summary)?;
    Ok(summary)
}

/// Why an episode ended, from what the loop saw: an empty table comes first (the last push may
/// both empty the table and end a no-change streak); a streak that reached the limit on the
/// last allowed push counts as the stop rule, not the push cap.
fn final_end_reason(left_on_table: u32, loop_reason: EndReason, no_change_streak: u32, no_change_limit: Option<u32>) -> EndReason {
    if left_on_table == 0 {
        EndReason::TableEmpty
    } else if loop_reason == EndReason::MaxPushes && no_change_limit.is_some_and(|limit| no_change_streak >= limit) {
        EndReason::NoChange
    } else {
        loop_reason
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Keeps what a test compares: the pushes chosen, the states before each push, the probes.
    #[derive(Default)]
    struct Collect {
        pushes: Vec<Action>,
        states: Vec<Vec<f32>>,
        outcomes: Vec<String>,
        /// (step, probe action, HM1 after, outcome)
        probes: Vec<(u32, Action, Vec<f32>, String)>,
        last: Vec<f32>,
    }

    impl EpisodeObserver for Collect {
        fn state(&mut self, _time_ns: u64, _resolution: usize, hm1: &[f32]) -> Result<()> {
            self.states.push(hm1.to_vec());
            Ok(())
        }
        fn push_chosen(&mut self, _time_ns: u64, _step: u32, choice: &Choice, _plan: &PushPlan) -> Result<()> {
            self.pushes.push(choice.action);
            Ok(())
        }
        fn probe(&mut self, _time_ns: u64, step: u32, probe: &ProbeOutcome) -> Result<()> {
            let outcome = format!("{} {} {}", probe.report.new_in_box, probe.report.new_on_floor, probe.world.blocks_on_table());
            self.probes.push((step, probe.choice.action, probe.hm1.to_vec(), outcome));
            Ok(())
        }
        fn push_done(&mut self, _time_ns: u64, _step: u32, world: &World, report: &PushReport) -> Result<()> {
            self.outcomes.push(format!("{} {} {}", report.new_in_box, report.new_on_floor, world.blocks_on_table()));
            Ok(())
        }
        fn episode_end(&mut self, _time_ns: u64, _world: &World, hm1: &[f32], _summary: &mut EpisodeSummary) -> Result<()> {
            self.last = hm1.to_vec();
            Ok(())
        }
    }

    /// Pushes the given actions in order.
    struct Scripted(Vec<Action>);

    impl PushPolicy for Scripted {
        fn choose(&mut self, _context: &PolicyContext, _rng: &mut ChaCha8Rng) -> Result<Choice> {
            Ok(Choice::plain(self.0.remove(0), PushSource::Policy))
        }
    }

    fn tiny_config() -> Config {
        let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/tiny.toml")).unwrap();
        toml::from_str(&text).unwrap()
    }

    fn rules(max_pushes: u32, probes_per_state: u32, probe_rule: ProbeRule) -> EpisodeRules {
        EpisodeRules {
            max_pushes,
            no_change_limit: None,
            avoid_failed_repeats: false,
            ban_reach: BanReach::default(),
            probes_per_state,
            probe_rule,
        }
    }

    fn bits(map: &[f32]) -> Vec<u32> {
        map.iter().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn probes_leave_the_episode_as_it_was_and_each_equals_that_push_after_a_replay() {
        for rule in [ProbeRule::Exploration, ProbeRule::Objects, ProbeRule::TowardBox, ProbeRule::ExplorationAndBox] {
            probes_of_one_rule_leave_the_episode_and_replay(rule);
        }
    }

    fn probes_of_one_rule_leave_the_episode_and_replay(rule: ProbeRule) {
        let config = tiny_config();
        let spec = |rules| EpisodeSpec { config: &config, index: 0, seed: 11, rules };
        let mut plain = Collect::default();
        run_episode(&spec(rules(8, 0, rule)), &mut ExplorationPolicy::new(None), &mut plain).unwrap();
        let mut probed = Collect::default();
        let summary = run_episode(&spec(rules(8, 3, rule)), &mut ExplorationPolicy::new(None), &mut probed).unwrap();

        // The episode itself is the one without probes, bit for bit.
        assert_eq!(probed.pushes, plain.pushes);
        assert_eq!(probed.outcomes, plain.outcomes);
        assert_eq!(probed.states.iter().map(|m| bits(m)).collect::<Vec<_>>(), plain.states.iter().map(|m| bits(m)).collect::<Vec<_>>());
        assert_eq!(summary.probes as usize, 3 * probed.pushes.len());
        assert_eq!(probed.probes.len(), 3 * probed.pushes.len());
        // Probes differ from the performed push and from each other within a state.
        for step in 0..probed.pushes.len() as u32 {
            let mut actions: Vec<Action> = probed.probes.iter().filter(|p| p.0 == step).map(|p| p.1).collect();
            actions.push(probed.pushes[step as usize]);
            let n = actions.len();
            actions.sort_by_key(|a| (a.rotation, a.row, a.col));
            actions.dedup();
            assert_eq!(actions.len(), n, "{rule:?}: state {step} repeats a push among its probes");
        }

        // Replaying the performed pushes up to a state and then pushing a probe's action gives
        // the probe's outcome and map, bit for bit; a probe that changed the scene is among them.
        let mut changed = 0;
        for (step, action, after, outcome) in &probed.probes {
            let mut script: Vec<Action> = probed.pushes[..*step as usize].to_vec();
            script.push(*action);
            let mut replay = Collect::default();
            run_episode(&spec(rules(step + 1, 0, rule)), &mut Scripted(script), &mut replay).unwrap();
            assert_eq!(replay.outcomes.last(), Some(outcome), "probe of state {step}");
            assert_eq!(bits(&replay.last), bits(after), "probe of state {step}: the maps differ");
            changed += (bits(after) != bits(&probed.states[*step as usize])) as usize;
        }
        assert!(changed > 0, "{rule:?}: no probe changed the scene, so the replay check compares unchanged maps only");
    }

    /// What a scripted push must do to the scene.
    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Wanted {
        Nothing,
        Change,
    }

    /// Pushes, in turn, the first push of a fixed grid that does what the script wants (tried
    /// on an exact copy of the world first) and that the episode does not ban; keeps the ban
    /// list each push was chosen under.
    struct Outcomes {
        script: Vec<Wanted>,
        rewards: RewardModel,
        banned_seen: Vec<Vec<Action>>,
        chosen: Vec<Action>,
    }

    impl Outcomes {
        fn new(config: &Config, script: &[Wanted]) -> Self {
            Self { script: script.to_vec(), rewards: RewardModel::new(&config.rewards, &config.world), banned_seen: Vec::new(), chosen: Vec::new() }
        }
    }

    impl PushPolicy for Outcomes {
        fn choose(&mut self, context: &PolicyContext, _rng: &mut ChaCha8Rng) -> Result<Choice> {
            let wanted = self.script.remove(0);
            self.banned_seen.push(context.banned.actions.to_vec());
            let resolution = context.world.frame.resolution as u32;
            let mut after = Vec::new();
            for rotation in (0..crate::sim::ROTATIONS).step_by(4) {
                for row in (2..resolution).step_by(3) {
                    for col in (2..resolution).step_by(3) {
                        let action = Action { rotation, row, col };
                        if context.banned.contains(&action) {
                            continue;
                        }
                        let mut copy = context.world.snapshot();
                        let plan = copy.plan_push(action, context.hm1);
                        copy.push(&plan, |_| {});
                        copy.render_hm1(&mut after);
                        let changed = self.rewards.change_reward(self.rewards.change_pixels(context.hm1, &after)) > 0.0;
                        if changed == (wanted == Wanted::Change) {
                            self.chosen.push(action);
                            return Ok(Choice::plain(action, PushSource::Policy));
                        }
                    }
                }
            }
            panic!("no push of the grid does {wanted:?}");
        }
    }

    fn stop_rule_episode(script: &[Wanted], max_pushes: u32, avoid_failed_repeats: bool) -> (EpisodeSummary, Outcomes) {
        let config = tiny_config();
        let rules = EpisodeRules { max_pushes, no_change_limit: Some(5), avoid_failed_repeats, ban_reach: BanReach::default(), probes_per_state: 0, probe_rule: ProbeRule::Exploration };
        let mut policy = Outcomes::new(&config, script);
        let summary = run_episode(&EpisodeSpec { config: &config, index: 0, seed: 5, rules }, &mut policy, &mut ()).unwrap();
        (summary, policy)
    }

    use Wanted::{Change, Nothing};

    #[test]
    fn five_pushes_in_a_row_that_change_nothing_end_the_episode() {
        let (summary, _) = stop_rule_episode(&[Nothing; 12], 60, false);
        assert_eq!((summary.pushes, summary.pushes_with_change), (5, 0));
        assert_eq!(summary.end_reason, EndReason::NoChange);
    }

    #[test]
    fn a_push_that_changes_the_scene_restarts_the_count() {
        let script = [Nothing, Nothing, Nothing, Nothing, Change, Nothing, Nothing, Nothing, Nothing, Nothing, Nothing, Nothing];
        let (summary, _) = stop_rule_episode(&script, 60, false);
        assert_eq!((summary.pushes, summary.pushes_with_change), (10, 1), "four, one change, then five more");
        assert_eq!(summary.end_reason, EndReason::NoChange);
    }

    #[test]
    fn the_push_cap_ends_an_episode_before_the_stop_rule() {
        let (summary, _) = stop_rule_episode(&[Nothing; 12], 3, false);
        assert_eq!(summary.pushes, 3);
        assert_eq!(summary.end_reason, EndReason::MaxPushes);
        // A streak that reaches the limit on the last allowed push is the stop rule.
        let (summary, _) = stop_rule_episode(&[Nothing; 12], 5, false);
        assert_eq!((summary.pushes, summary.end_reason), (5, EndReason::NoChange));
    }

    #[test]
    fn the_banned_repeats_are_the_failed_pushes_since_the_last_change() {
        let script = [Nothing, Nothing, Change, Nothing, Nothing, Nothing];
        let (summary, policy) = stop_rule_episode(&script, 6, true);
        assert_eq!(summary.pushes, 6);
        let seen: Vec<usize> = policy.banned_seen.iter().map(|b| b.len()).collect();
        assert_eq!(seen, [0, 1, 2, 0, 1, 2], "the list grows with each failed push and empties after a change");
        // The banned pushes are the failed ones since the change, in order.
        let chosen = &policy.chosen;
        assert_eq!(policy.banned_seen[2], chosen[0..2]);
        assert_eq!(policy.banned_seen[5], chosen[3..5]);
        let (_, without) = stop_rule_episode(&script, 6, false);
        assert!(without.banned_seen.iter().all(|b| b.is_empty()), "no list without avoid_failed_repeats");
    }

    #[test]
    fn an_empty_table_ends_with_table_empty_whatever_else_happened() {
        use EndReason::*;
        for (loop_reason, streak) in [(MaxPushes, 5), (MaxPushes, 0), (NoChange, 5)] {
            assert_eq!(final_end_reason(0, loop_reason, streak, Some(5)), TableEmpty);
        }
        assert_eq!(final_end_reason(2, MaxPushes, 5, Some(5)), NoChange);
        assert_eq!(final_end_reason(2, MaxPushes, 4, Some(5)), MaxPushes);
        assert_eq!(final_end_reason(2, MaxPushes, 9, None), MaxPushes);
        assert_eq!(final_end_reason(2, NoChange, 5, Some(5)), NoChange);
    }
}
