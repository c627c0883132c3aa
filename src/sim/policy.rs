//! Who picks the pushes in an episode: the exploration mix of data collection, and the
//! training-free baselines of `evaluate` (uniform random, the edge heuristic alone, and a scripted
//! push of the block nearest the box straight into it).

use image::{GrayImage, Luma};
use imageproc::region_labelling::{connected_components, Connectivity};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::config::{SimulationConfig, WorldConfig};
use crate::error::Result;
use crate::sim::explore::Explorer;
use crate::sim::frame::push_theta;
use crate::sim::world::World;
use crate::sim::{Action, PushSource, ROTATIONS};

/// What a policy sees before a push.
pub struct PolicyContext<'a> {
    pub hm1: &'a [f32],
    pub world: &'a World,
    pub world_config: &'a WorldConfig,
    pub sim_config: &'a SimulationConfig,
    /// Pushes that changed nothing since the scene last changed, when the episode asks policies
    /// not to repeat them (with the pushes near them, by the episode's reach).
    pub banned: Banned<'a>,
}

/// How far the ban of a push that changed nothing reaches: every push whose start pixel lies
/// within `pixels` of its start pixel in row and in column, at an orientation within `rotations`
/// steps of its own (around the circle). Zero and zero bans the push itself only.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BanReach {
    pub pixels: u32,
    pub rotations: u32,
}

/// The pushes a policy must not choose: `actions` and, by `reach`, the pushes near them.
#[derive(Debug, Clone, Copy)]
pub struct Banned<'a> {
    pub actions: &'a [Action],
    pub reach: BanReach,
}

impl<'a> Banned<'a> {
    /// Nothing banned.
    pub const NONE: Banned<'static> = Banned { actions: &[], reach: BanReach { pixels: 0, rotations: 0 } };

    /// Exactly these pushes.
    pub fn exact(actions: &'a [Action]) -> Self {
        Self { actions, reach: BanReach::default() }
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    pub fn contains(&self, action: &Action) -> bool {
        self.actions.iter().any(|b| self.reaches(b, action))
    }

    /// Whether the ban of `failed` covers `action`.
    fn reaches(&self, failed: &Action, action: &Action) -> bool {
        let steps = failed.rotation.abs_diff(action.rotation) % ROTATIONS;
        let steps = steps.min(ROTATIONS - steps);
        steps <= self.reach.rotations
            && failed.row.abs_diff(action.row) <= self.reach.pixels
            && failed.col.abs_diff(action.col) <= self.reach.pixels
    }

    /// Marks every banned push of a res x res grid in `mask`, indexed (k, row, col) row-major
    /// as the policies' score maps are: the same set as [`Banned::contains`], without testing
    /// each of the 16 res^2 pushes against every ban.
    pub fn mark(&self, resolution: u32, mask: &mut [bool]) {
        let n = resolution as usize;
        debug_assert_eq!(mask.len(), ROTATIONS as usize * n * n);
        let reach = self.reach;
        let rotations = reach.rotations.min(ROTATIONS / 2) as i64;
        for failed in self.actions.iter().filter(|a| a.row < resolution && a.col < resolution) {
            let rows = failed.row.saturating_sub(reach.pixels)..=(failed.row + reach.pixels).min(resolution - 1);
            let cols = failed.col.saturating_sub(reach.pixels)..=(failed.col + reach.pixels).min(resolution - 1);
            for dk in -rotations..=rotations {
                let k = (failed.rotation as i64 + dk).rem_euclid(ROTATIONS as i64) as usize;
                for row in rows.clone() {
                    let start = (k * n + row as usize) * n;
                    mask[start + *cols.start() as usize..=start + *cols.end() as usize].fill(true);
                }
            }
        }
    }
}

/// A chosen push, with what a learned policy knew about it.
#[derive(Debug, Clone)]
pub struct Choice {
    pub action: Action,
    pub source: PushSource,
    /// Q and mask at the chosen action (NaN when the policy has none).
    pub q_value: f64,
    pub mask_value: f64,
    /// The score map of the chosen orientation, res x res row-major, when the policy has one.
    pub score_map: Option<Vec<f32>>,
}

impl Choice {
    pub fn plain(action: Action, source: PushSource) -> Self {
        Self {
            action,
            source,
            q_value: f64::NAN,
            mask_value: f64::NAN,
            score_map: None,
        }
    }
}

pub trait PushPolicy: Send {
    fn choose(&mut self, context: &PolicyContext, rng: &mut ChaCha8Rng) -> Result<Choice>;

    /// Pushes simulated on snapshots of the world to make the choices so far (the oracle's
    /// cost; 0 for a policy that only looks at the heightmap).
    fn candidates_simulated(&self) -> u64 {
        0
    }
}

/// The collection mix: random with probability `simulation.random_push_fraction`, else the edge
/// heuristic. With fraction 1 it is the `random` baseline, with 0 the `edge` baseline.
pub struct ExplorationPolicy {
    explorer: Explorer,
    random_push_fraction: Option<f64>,
}

impl ExplorationPolicy {
    /// `random_push_fraction`: None uses the config's.
    pub fn new(random_push_fraction: Option<f64>) -> Self {
        Self {
            explorer: Explorer::new(),
            random_push_fraction,
        }
    }
}

impl PushPolicy for ExplorationPolicy {
    fn choose(&mut self, context: &PolicyContext, rng: &mut ChaCha8Rng) -> Result<Choice> {
        let mut sim = context.sim_config.clone();
        if let Some(fraction) = self.random_push_fraction {
            sim.random_push_fraction = fraction;
        }
        // A banned push is redrawn a bounded number of times: random pushes almost never repeat,
        // and edge proposals are many.
        let mut pick = self.explorer.choose(context.hm1, &context.world.frame, context.world_config, &sim, rng);
        for _ in 0..32 {
            if !context.banned.contains(&pick.0) {
                break;
            }
            pick = self.explorer.choose(context.hm1, &context.world.frame, context.world_config, &sim, rng);
        }
        Ok(Choice::plain(pick.0, pick.1))
    }
}

/// The scripted baseline: take the blocks (connected object regions of HM1) nearest the box
/// first; push each straight at the box's inner centre from just behind its far side, using the
/// orientation closest to that bearing whose start lies on the table with the fingertip's
/// height window clear of the block (so the fingertip meets the block instead of riding over
/// it). Orientations more than 45 degrees off the bearing are not used; when no block allows a
/// push, it falls back to the edge heuristic.
pub struct TowardBoxPolicy {
    fallback: ExplorationPolicy,
}

impl TowardBoxPolicy {
    pub fn new() -> Self {
        Self {
            fallback: ExplorationPolicy::new(Some(0.0)),
        }
    }
}

impl Default for TowardBoxPolicy {
    fn default() -> Self {
        Self::new()
    }
}

/// One block as HM1 shows it.
struct Region {
    /// World (x, y) of its pixel centres.
    points: Vec<(f64, f64)>,
    centroid: (f64, f64),
}

fn object_regions(context: &PolicyContext) -> Vec<Region> {
    let frame = &context.world.frame;
    let n = frame.resolution;
    let w = context.world_config;
    let half = w.table_side_m / 2.0;
    let top = (w.table_height_m + 0.001) as f32;
    let mut mask = GrayImage::new(n as u32, n as u32);
    for row in 0..n {
        for col in 0..n {
            let (x, y) = frame.pixel_center(row, col);
            if x.abs() <= half && y.abs() <= half && context.hm1[row * n + col] > top {
                mask.put_pixel(col as u32, row as u32, Luma([255]));
            }
        }
    }
    let labels = connected_components(&mask, Connectivity::Eight, Luma([0u8]));
    let mut regions: Vec<Vec<(f64, f64)>> = Vec::new();
    for (col, row, label) in labels.enumerate_pixels() {
        let label = label.0[0] as usize;
        if label == 0 {
            continue;
        }
        if regions.len() < label {
            regions.resize(label, Vec::new());
        }
        regions[label - 1].push(frame.pixel_center(row as usize, col as usize));
    }
    regions
        .into_iter()
        .filter(|points| !points.is_empty())
        .map(|points| {
            let count = points.len() as f64;
            let centroid = (
                points.iter().map(|p| p.0).sum::<f64>() / count,
                points.iter().map(|p| p.1).sum::<f64>() / count,
            );
            Region { points, centroid }
        })
        .collect()
}

/// The orientations within 45 degrees of the bearing from a block to a target, closest first.
fn orientations_toward(region: &Region, target: (f64, f64)) -> Vec<u32> {
    let bearing = libm::atan2(target.1 - region.centroid.1, target.0 - region.centroid.0);
    let mut orientations: Vec<(f64, u32)> = (0..ROTATIONS)
        .map(|k| {
            let delta = (push_theta(k) - bearing + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            (delta.abs(), k)
        })
        .filter(|(delta, _)| *delta <= std::f64::consts::FRAC_PI_4 + 1e-9)
        .collect();
    orientations.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    orientations.into_iter().map(|(_, k)| k).collect()
}

impl TowardBoxPolicy {
    /// The push for one block, if one of the admissible orientations works.
    fn push_for(&self, region: &Region, target: (f64, f64), context: &PolicyContext) -> Option<Action> {
        push_from_behind(region, &orientations_toward(region, target), context)
    }
}

/// The first of `orientations` that can push `region` from behind its far side: the start on
/// the table, the fingertip's height window clear of objects, and the push not banned.
fn push_from_behind(region: &Region, orientations: &[u32], context: &PolicyContext) -> Option<Action> {
    let frame = &context.world.frame;
    let w = context.world_config;
    let n = frame.resolution;
    let half_table = w.table_side_m / 2.0;
    let window = w.push_height_window_m;
    let top = (w.table_height_m + 0.001) as f32;
    for &k in orientations {
        let theta = push_theta(k);
        let (dx, dy) = (libm::cos(theta), libm::sin(theta));
        let (cx, cy) = region.centroid;
        let back = region
            .points
            .iter()
            .map(|&(x, y)| (x - cx) * dx + (y - cy) * dy)
            .fold(f64::INFINITY, f64::min);
        // Stand off from the far side by the fingertip's half-diagonal, then step back a
        // pixel at a time until the height window sees no object.
        let mut standoff = libm::hypot(w.pusher_size_m[0], w.pusher_size_m[1]) / 2.0 + 0.002;
        while standoff <= 0.05 {
            let (sx, sy) = (cx + (back - standoff) * dx, cy + (back - standoff) * dy);
            if sx.abs() > half_table - 0.005 || sy.abs() > half_table - 0.005 {
                break;
            }
            let Some((row, col)) = frame.world_to_pixel(sx, sy) else { break };
            let (px, py) = frame.pixel_center(row, col);
            let clear = match (frame.centers_within(px - window, px + window), frame.centers_within(py - window, py + window)) {
                (Some((c0, c1)), Some((r0, r1))) => {
                    (r0..=r1).all(|r| (c0..=c1).all(|c| context.hm1[r * n + c] <= top))
                }
                _ => true,
            };
            let action = Action {
                rotation: k,
                row: row as u32,
                col: col as u32,
            };
            if clear && !context.banned.contains(&action) {
                return Some(action);
            }
            standoff += frame.pixel_m();
        }
    }
    None
}

/// Probe pushes aimed at the box (`simulation.probe_rule = "toward_box"`): a block drawn
/// uniformly, a target drawn uniformly inside the box's opening (2 cm clear of its walls), and an
/// orientation drawn uniformly from those within 45 degrees of the bearing, the push starting
/// behind the block as the scripted baseline's does. Counterfactuals of the pushes that empty the
/// table, and of their near misses (a block beside the box, on the floor, or part-way there),
/// which the exploration mix almost never tries. Falls back to the exploration mix when no block
/// allows such a push.
pub struct BoxAimedSampler {
    fallback: ExplorationPolicy,
}

impl BoxAimedSampler {
    pub fn new() -> Self {
        Self { fallback: ExplorationPolicy::new(None) }
    }
}

impl Default for BoxAimedSampler {
    fn default() -> Self {
        Self::new()
    }
}

/// How far inside the box's inner walls a probe's target lies, at least.
const BOX_TARGET_MARGIN_M: f64 = 0.02;

impl PushPolicy for BoxAimedSampler {
    fn choose(&mut self, context: &PolicyContext, rng: &mut ChaCha8Rng) -> Result<Choice> {
        let mut regions = object_regions(context);
        let [x0, x1, y0, y1] = context.world.box_placement.inner_rect();
        let within = |lo: f64, hi: f64, u: f64| {
            let (lo, hi) = (lo + BOX_TARGET_MARGIN_M, hi - BOX_TARGET_MARGIN_M);
            if hi > lo {
                lo + (hi - lo) * u
            } else {
                (lo + hi) / 2.0
            }
        };
        while !regions.is_empty() {
            let region = regions.swap_remove(rng.random_range(0..regions.len()));
            let target = (within(x0, x1, rng.random::<f64>()), within(y0, y1, rng.random::<f64>()));
            let mut orientations = orientations_toward(&region, target);
            if orientations.is_empty() {
                continue;
            }
            // The drawn orientation first, then the rest closest first.
            let first = orientations.remove(rng.random_range(0..orientations.len()));
            orientations.insert(0, first);
            if let Some(action) = push_from_behind(&region, &orientations, context) {
                return Ok(Choice::plain(action, PushSource::Policy));
            }
        }
        self.fallback.choose(context, rng)
    }
}

impl PushPolicy for TowardBoxPolicy {
    fn choose(&mut self, context: &PolicyContext, rng: &mut ChaCha8Rng) -> Result<Choice> {
        let [x0, x1, y0, y1] = context.world.box_placement.inner_rect();
        let target = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let mut regions = object_regions(context);
        let distance = |r: &Region| libm::hypot(r.centroid.0 - target.0, r.centroid.1 - target.1);
        regions.sort_by(|a, b| distance(a).total_cmp(&distance(b)));
        for region in &regions {
            if let Some(action) = self.push_for(region, target, context) {
                return Ok(Choice::plain(action, PushSource::Policy));
            }
        }
        self.fallback.choose(context, rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::world::{BoxPlacement, TableSide};
    use rand::SeedableRng;

    /// The box on the +x side and one cube left of the table centre, at 64 px: the world and its
    /// HM1.
    fn lone_block_left_of_centre() -> (WorldConfig, SimulationConfig, World, Vec<f32>) {
        let world_config = WorldConfig {
            heightmap_resolution: 64,
            ..WorldConfig::default()
        };
        let sim_config = SimulationConfig::default();
        let placement = BoxPlacement::new(&world_config, TableSide::PlusX, 0.0, 0.15);
        let mut world = World::new(&world_config, &sim_config, placement);
        world.place_block(4, [-0.06, 0.02, world_config.table_height_m + 0.03], 0.0);
        let mut hm = Vec::new();
        world.render_hm1(&mut hm);
        (world_config, sim_config, world, hm)
    }

    #[test]
    fn toward_box_pushes_a_lone_block_at_the_box_from_behind() {
        let (world_config, sim_config, world, hm) = lone_block_left_of_centre();
        let context = PolicyContext {
            hm1: &hm,
            world: &world,
            world_config: &world_config,
            sim_config: &sim_config,
            banned: Banned::NONE,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let choice = TowardBoxPolicy::new().choose(&context, &mut rng).unwrap();
        assert_eq!(choice.source, PushSource::Policy, "a reachable block is pushed, not the fallback");
        // The box centre is at +x: the push heads within 45 degrees of +x (k 0, 1 or 15)...
        assert!([0, 1, 15].contains(&choice.action.rotation), "{:?}", choice.action);
        // ...and starts behind the block, clear of it.
        let (x, _) = world.frame.pixel_center(choice.action.row as usize, choice.action.col as usize);
        assert!(x < -0.06 - 0.02, "the push starts at x = {x}, not behind the block");
        assert!(x > -0.06 - 0.07, "the push starts too far behind the block (x = {x})");
        let plan = world.plan_push(choice.action, &hm);
        assert!(
            plan.fingertip_bottom_z < world_config.table_height_m + 0.02,
            "the fingertip would ride over the block ({})",
            plan.fingertip_bottom_z
        );
        // A banned push is not repeated.
        let banned = [choice.action];
        let context = PolicyContext { banned: Banned::exact(&banned), ..context };
        let again = TowardBoxPolicy::new().choose(&context, &mut rng).unwrap();
        assert_ne!(again.action, choice.action);
    }

    #[test]
    fn box_aimed_probes_push_from_behind_toward_the_box_and_vary() {
        let (world_config, sim_config, world, hm) = lone_block_left_of_centre();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut sampler = BoxAimedSampler::new();
        let mut tried: Vec<Action> = Vec::new();
        let mut rotations = std::collections::BTreeSet::new();
        for _ in 0..12 {
            let context = PolicyContext {
                hm1: &hm,
                world: &world,
                world_config: &world_config,
                sim_config: &sim_config,
                banned: Banned::exact(&tried),
            };
            let choice = sampler.choose(&context, &mut rng).unwrap();
            assert_eq!(choice.source, PushSource::Policy, "a reachable block is pushed, not the fallback");
            assert!(!tried.contains(&choice.action), "a banned push was repeated");
            // Toward the box at +x: within 45 degrees of the bearing to some point of its
            // opening, so rotations 14, 15, 0, 1 or 2; starting behind the block.
            assert!([14, 15, 0, 1, 2].contains(&choice.action.rotation), "{:?}", choice.action);
            let (x, _) = world.frame.pixel_center(choice.action.row as usize, choice.action.col as usize);
            assert!(x < -0.06 - 0.015, "the push starts at x = {x}, not behind the block");
            rotations.insert(choice.action.rotation);
            tried.push(choice.action);
        }
        assert!(rotations.len() >= 3, "the orientations do not vary: {rotations:?}");
    }

    #[test]
    fn a_ban_covers_the_pushes_within_its_reach_and_its_map_says_the_same() {
        let n = 10u32;
        let failed = [Action { rotation: 15, row: 0, col: 7 }, Action { rotation: 3, row: 9, col: 9 }];
        for (pixels, rotations) in [(0, 0), (1, 0), (2, 1), (3, 2), (12, 8)] {
            let banned = Banned { actions: &failed, reach: BanReach { pixels, rotations } };
            let mut mask = vec![false; (ROTATIONS * n * n) as usize];
            banned.mark(n, &mut mask);
            let mut covered = 0;
            for rotation in 0..ROTATIONS {
                for row in 0..n {
                    for col in 0..n {
                        let action = Action { rotation, row, col };
                        let index = ((rotation * n + row) * n + col) as usize;
                        assert_eq!(mask[index], banned.contains(&action), "{action:?} at reach ({pixels}, {rotations})");
                        covered += mask[index] as u32;
                    }
                }
            }
            // The failed pushes themselves always; around the circle (15 and 0 are neighbours),
            // clipped at the grid's edges.
            assert!(failed.iter().all(|a| banned.contains(a)));
            let expected = match (pixels, rotations) {
                (0, 0) => 2,
                (1, 0) => 2 * 3 + 2 * 2,
                (2, 1) => 3 * (3 * 5) + 3 * (3 * 3),
                (3, 2) => 5 * (4 * 6) + 5 * (4 * 4),
                _ => ROTATIONS * n * n,
            };
            assert_eq!(covered, expected, "reach ({pixels}, {rotations})");
        }
        assert!(Banned::NONE.is_empty() && !Banned::NONE.contains(&failed[0]));
        let exact = Banned::exact(&failed);
        assert!(!exact.contains(&Action { rotation: 0, row: 0, col: 7 }), "exact bans reach no neighbour");
    }
}
