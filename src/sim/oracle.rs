//! The greedy oracle of `evaluate --policy greedy-oracle`: at each state it tries candidate pushes
//! on exact snapshots of the world, scores each by its push reward R^p (Eq. 3, extract's reward
//! code), and performs the best. It is the ceiling of one-step greedy pushing (the paper's method
//! with gamma = 0 learns R^p and takes its best push) in this world, and it reads the simulator:
//! a bound to read learned policies against, not a learned policy. Its candidate pushes, those
//! that aim at objects, are also a rule for collection's counterfactual probes.

use std::collections::HashSet;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::config::{RewardConfig, WorldConfig};
use crate::error::Result;
use crate::rewards::RewardModel;
use crate::sim::explore::edge_proposals;
use crate::sim::frame::push_theta;
use crate::sim::policy::{Choice, PolicyContext, PushPolicy};
use crate::sim::{Action, PushSource, ROTATIONS};

/// Spacing of the grid of object pixels that candidate pushes aim at.
const GRID_SPACING_M: f64 = 0.02;

/// The greedy oracle policy (see the module documentation).
pub struct GreedyOraclePolicy {
    rewards: RewardModel,
    /// Most candidates simulated per state.
    max_candidates: usize,
    /// Candidate pushes simulated and states decided so far.
    simulated: u64,
    states: u64,
}

/// One candidate's outcome, compared lexicographically: R^p, then R^c (a push that changes the
/// scene before one that does not).
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd)]
struct Score {
    reward_push: f32,
    reward_change: f32,
}

impl GreedyOraclePolicy {
    pub fn new(rewards: &RewardConfig, world: &WorldConfig, max_candidates: u32) -> Self {
        Self {
            rewards: RewardModel::new(rewards, world),
            max_candidates: max_candidates.max(1) as usize,
            simulated: 0,
            states: 0,
        }
    }

    /// The candidate pushes of a state ([`object_pushes`]), thinned evenly to `max_candidates`.
    pub fn candidates(&self, context: &PolicyContext) -> Vec<Action> {
        let all = object_pushes(context, self.rewards.config.object_threshold_m);
        if all.len() <= self.max_candidates {
            return all;
        }
        (0..self.max_candidates).map(|i| all[i * all.len() / self.max_candidates]).collect()
    }

    /// Candidate pushes simulated per state so far.
    pub fn candidates_per_state(&self) -> f64 {
        self.simulated as f64 / self.states.max(1) as f64
    }

    /// The outcome of `action` tried on a snapshot of the state; `before` is the state's own
    /// d^M, the same for every candidate.
    fn score(&mut self, context: &PolicyContext, state: &StateTarget, action: Action, after: &mut Vec<f32>) -> Score {
        let mut copy = context.world.snapshot();
        let plan = copy.plan_push(action, context.hm1);
        let report = copy.push(&plan, |_| {});
        copy.render_hm1(after);
        self.simulated += 1;
        let after_distance = self.rewards.mean_distance(after, state.box_u, state.box_v);
        let rewards = self.rewards.transition_with_distances(
            context.hm1,
            after,
            state.before_distance,
            after_distance,
            report.new_in_box,
            report.new_on_floor,
        );
        Score { reward_push: rewards.reward_push, reward_change: rewards.reward_change }
    }
}

/// The pushes of a state that aim at objects, in a fixed order: every edge-heuristic proposal,
/// then pushes in all 16 directions from behind object pixels (pixels `object_threshold_m` above
/// the table top) on a 2 cm grid, starting where the edge heuristic starts,
/// `simulation.edge_push_offset_m` behind the pixel; without the banned pushes and repeats.
pub fn object_pushes(context: &PolicyContext, object_threshold_m: f64) -> Vec<Action> {
    let frame = &context.world.frame;
    let n = frame.resolution;
    let mut all = edge_proposals(context.hm1, frame, context.world_config, context.sim_config);
    let stride = ((GRID_SPACING_M / frame.pixel_m()).round() as usize).max(1);
    let offset_px = context.sim_config.edge_push_offset_m / frame.pixel_m();
    let half = context.world_config.table_side_m / 2.0;
    let object_above = context.world_config.table_height_m as f32 + object_threshold_m as f32;
    if let Some((first, last)) = frame.centers_within(-half, half) {
        for row in (first..=last).step_by(stride) {
            for col in (first..=last).step_by(stride) {
                if context.hm1[row * n + col] <= object_above {
                    continue;
                }
                for rotation in 0..ROTATIONS {
                    let theta = push_theta(rotation);
                    let start_row = (row as f64 - libm::sin(theta) * offset_px).round();
                    let start_col = (col as f64 - libm::cos(theta) * offset_px).round();
                    if start_row < 0.0 || start_col < 0.0 || start_row >= n as f64 || start_col >= n as f64 {
                        continue;
                    }
                    all.push(Action { rotation, row: start_row as u32, col: start_col as u32 });
                }
            }
        }
    }
    let mut seen = HashSet::with_capacity(all.len());
    all.retain(|a| !context.banned.contains(a) && seen.insert((a.rotation, a.row, a.col)));
    all
}

/// Probe pushes drawn uniformly from a state's [`object_pushes`] (`simulation.probe_rule =
/// "objects"`): counterfactuals of the pushes that can move something, where the labels are
/// informative (pushes over bare table already have the free-space term's exact labels).
pub struct ObjectPushSampler {
    object_threshold_m: f64,
}

impl ObjectPushSampler {
    pub fn new(rewards: &RewardConfig) -> Self {
        Self { object_threshold_m: rewards.object_threshold_m }
    }
}

impl PushPolicy for ObjectPushSampler {
    fn choose(&mut self, context: &PolicyContext, rng: &mut ChaCha8Rng) -> Result<Choice> {
        let pushes = object_pushes(context, self.object_threshold_m);
        let action = if pushes.is_empty() {
            crate::sim::explore::random_action(context.world.frame.resolution as u32, rng)
        } else {
            pushes[rng.random_range(0..pushes.len())]
        };
        Ok(Choice::plain(action, PushSource::Policy))
    }
}

/// What every candidate of one state is scored against: the box's pixel position and the
/// state's d^M.
struct StateTarget {
    box_u: f64,
    box_v: f64,
    before_distance: f32,
}

impl StateTarget {
    fn new(rewards: &RewardModel, context: &PolicyContext) -> Self {
        let (x, y) = context.world.box_placement.p_box_m();
        let (box_u, box_v) = context.world.frame.world_to_uv(x, y);
        Self { box_u, box_v, before_distance: rewards.mean_distance(context.hm1, box_u, box_v) }
    }
}

impl PushPolicy for GreedyOraclePolicy {
    fn choose(&mut self, context: &PolicyContext, rng: &mut ChaCha8Rng) -> Result<Choice> {
        self.states += 1;
        let candidates = self.candidates(context);
        let Some(&first) = candidates.first() else {
            // Nothing on the table to aim at (or every candidate banned): a random push, as the
            // edge heuristic falls back to.
            let action = crate::sim::explore::random_action(context.world.frame.resolution as u32, rng);
            return Ok(Choice::plain(action, PushSource::Random));
        };
        let state = StateTarget::new(&self.rewards, context);
        let mut after = Vec::with_capacity(context.hm1.len());
        let mut best = (first, self.score(context, &state, first, &mut after));
        for &action in &candidates[1..] {
            let score = self.score(context, &state, action, &mut after);
            // Strictly better only: ties keep the earlier candidate.
            if score > best.1 {
                best = (action, score);
            }
        }
        let mut choice = Choice::plain(best.0, PushSource::Policy);
        // The oracle's value of its push: its R^p.
        choice.q_value = best.1.reward_push as f64;
        Ok(choice)
    }

    fn candidates_simulated(&self) -> u64 {
        self.simulated
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimulationConfig;
    use crate::sim::policy::Banned;
    use crate::sim::world::{BoxPlacement, TableSide, World};
    use rand::SeedableRng;

    fn scene(blocks: &[(usize, [f64; 2])]) -> (WorldConfig, SimulationConfig, World) {
        let world_config = WorldConfig { heightmap_resolution: 48, ..WorldConfig::default() };
        let sim_config = SimulationConfig::default();
        let placement = BoxPlacement::new(&world_config, TableSide::PlusX, 0.0, 0.15);
        let mut world = World::new(&world_config, &sim_config, placement);
        for &(shape, [x, y]) in blocks {
            world.place_block(shape, [x, y, world_config.table_height_m + 0.03], 0.0);
        }
        (world_config, sim_config, world)
    }

    /// A cube 4 cm from the box's table edge: the oracle pushes it in, and replaying its push on
    /// a snapshot gives the outcome it scored.
    #[test]
    fn a_block_beside_the_box_goes_in_and_the_chosen_push_replays_to_its_score() {
        let half = WorldConfig::default().table_side_m / 2.0;
        let (world_config, sim_config, world) = scene(&[(4, [half - 0.04, 0.0])]);
        let mut hm = Vec::new();
        world.render_hm1(&mut hm);
        let context = PolicyContext { hm1: &hm, world: &world, world_config: &world_config, sim_config: &sim_config, banned: Banned::NONE };
        let mut oracle = GreedyOraclePolicy::new(&RewardConfig::default(), &world_config, 64);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let choice = oracle.choose(&context, &mut rng).unwrap();
        assert!(oracle.candidates_simulated() > 1, "the oracle compared candidates");
        let box_reward = RewardConfig::default().box_reward;
        assert!(choice.q_value >= box_reward, "best R^p {} does not include the box reward", choice.q_value);

        let mut replay = world.snapshot();
        let plan = replay.plan_push(choice.action, &hm);
        let report = replay.push(&plan, |_| {});
        assert_eq!(report.new_in_box, 1, "the chosen push {:?} does not drop the block into the box", choice.action);
        let mut after = Vec::new();
        replay.render_hm1(&mut after);
        let rewards = RewardModel::new(&RewardConfig::default(), &world_config);
        let (x, y) = world.box_placement.p_box_m();
        let (u, v) = world.frame.world_to_uv(x, y);
        let replayed = rewards.transition(&hm, &after, u, v, report.new_in_box, report.new_on_floor);
        assert_eq!(replayed.reward_push as f64, choice.q_value, "the replayed push scores differently");
    }

    /// Same state, same choice; a banned push is never chosen; candidates stay within the cap.
    #[test]
    fn choices_are_deterministic_and_respect_the_ban_and_the_cap() {
        let (world_config, sim_config, world) = scene(&[(0, [-0.05, 0.03]), (4, [0.04, -0.06])]);
        let mut hm = Vec::new();
        world.render_hm1(&mut hm);
        let context = PolicyContext { hm1: &hm, world: &world, world_config: &world_config, sim_config: &sim_config, banned: Banned::NONE };
        let choose = |context: &PolicyContext| {
            let mut oracle = GreedyOraclePolicy::new(&RewardConfig::default(), &world_config, 24);
            let choice = oracle.choose(context, &mut ChaCha8Rng::seed_from_u64(5)).unwrap();
            (choice.action, oracle.candidates_simulated())
        };
        let (first, simulated) = choose(&context);
        assert_eq!(choose(&context), (first, simulated));
        assert_eq!(simulated, 24, "a scene with two blocks has more than 24 candidates, thinned to the cap");
        let banned = [first];
        let context = PolicyContext { banned: Banned::exact(&banned), ..context };
        assert_ne!(choose(&context).0, first);
    }

    /// The `objects` probe rule draws only pushes that aim at a block, never a banned one, and
    /// from its seed alone.
    #[test]
    fn object_probes_aim_at_objects_and_follow_their_seed() {
        let (world_config, sim_config, world) = scene(&[(0, [-0.05, 0.03]), (4, [0.04, -0.06])]);
        let mut hm = Vec::new();
        world.render_hm1(&mut hm);
        let threshold = RewardConfig::default().object_threshold_m;
        let context = PolicyContext { hm1: &hm, world: &world, world_config: &world_config, sim_config: &sim_config, banned: Banned::NONE };
        let aimed = object_pushes(&context, threshold);
        assert!(aimed.len() > 32, "two blocks give many pushes to aim: {}", aimed.len());
        let draw = |context: &PolicyContext, seed: u64| -> Vec<Action> {
            let mut sampler = ObjectPushSampler::new(&RewardConfig::default());
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (0..16).map(|_| sampler.choose(context, &mut rng).unwrap().action).collect()
        };
        let drawn = draw(&context, 9);
        assert!(drawn.iter().all(|a| aimed.contains(a)));
        assert_eq!(draw(&context, 9), drawn);
        assert_ne!(draw(&context, 10), drawn);
        let banned = drawn.clone();
        let context = PolicyContext { banned: Banned::exact(&banned), ..context };
        assert!(draw(&context, 9).iter().all(|a| !banned.contains(a)));
    }
}
