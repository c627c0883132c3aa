//! Free-space pushes: the actions that provably change nothing, read off HM1 alone.
//!
//! Only the fingertip moves during a push, so a push whose fingertip never comes near an object
//! cannot move anything: its next state equals its state, so R^c = 0 and R^p = 0 exactly (no
//! change, no distance gain, nothing falls). Training can then label every such action of a
//! recorded state, not just the performed one. This is pushbox's addition to the paper: with the
//! few thousand pushes of a CPU profile the network otherwise extrapolates high Q and M to pushes
//! over bare table that it never saw (the border push of the quick profile's rollouts).
//!
//! The test is conservative. An object pixel is one that rises above the static background
//! (floor and table) by more than `OBJECT_RISE_M`. The fingertip is a capsule around the stroke
//! of radius `reach`: its footprint's half diagonal plus the simulator's contact margin. The
//! stroke is sampled every `STEP_PX`, each sample rounded to its pixel (clamped into the map,
//! which never brings it farther from an in-map object). A push is free when every sample's
//! distance to the nearest object pixel centre exceeds reach + STEP_PX / 2 (the stroke between
//! samples) + sqrt(2) / 2 (the rounding) + sqrt(2) / 2 (an object pixel's own extent).
//!
//! Pushes that start on a block and ride over it (the fingertip starts above the highest point
//! near its start) are not counted as free, although no contact is made: the fingertip still
//! wakes the blocks it passes over, and in the simulator a block that fell asleep leaning on
//! another or on the table edge may then slide (measured: 13 of 40 scenes moved under such a
//! push, by up to 113 pixels).

use image::{GrayImage, Luma};
use imageproc::distance_transform::euclidean_squared_distance_transform;

use crate::config::WorldConfig;
use crate::sim::frame::{push_theta, HeightmapFrame};
use crate::sim::render::background;
use crate::sim::world::CONTACT_MARGIN_M;
use crate::sim::ROTATIONS;

/// A pixel belongs to an object when it is this much above the floor or table under it.
pub const OBJECT_RISE_M: f32 = 0.0005;
/// Spacing of the stroke samples, in pixels.
const STEP_PX: f64 = 0.5;

/// The free-space test for one world (resolution, pusher, push length).
#[derive(Debug, Clone)]
pub struct FreeSpace {
    resolution: usize,
    background: Vec<f32>,
    /// Per orientation, the distinct integer (row, col) offsets of the stroke samples.
    strokes: Vec<Vec<(i32, i32)>>,
    /// Squared clearance in pixels that every sample needs.
    clearance_sq: f64,
}

impl FreeSpace {
    pub fn new(world: &WorldConfig) -> Self {
        let frame = HeightmapFrame::of_world(world);
        let pixel = frame.pixel_m();
        let [px, py, _] = world.pusher_size_m;
        let reach_px = ((px * px + py * py).sqrt() / 2.0 + CONTACT_MARGIN_M) / pixel;
        let clearance = reach_px + STEP_PX / 2.0 + std::f64::consts::SQRT_2;
        let length_px = world.push_length_m / pixel;
        let samples = (length_px / STEP_PX).ceil() as usize;
        let strokes = (0..ROTATIONS)
            .map(|k| {
                let theta = push_theta(k);
                let mut offsets: Vec<(i32, i32)> = (0..=samples)
                    .map(|j| {
                        let t = (j as f64 * STEP_PX).min(length_px);
                        // Columns run along x and rows along y (see `frame`).
                        ((t * libm::sin(theta)).round() as i32, (t * libm::cos(theta)).round() as i32)
                    })
                    .collect();
                offsets.sort_unstable();
                offsets.dedup();
                offsets
            })
            .collect();
        Self {
            resolution: frame.resolution,
            background: background(&frame, world),
            strokes,
            clearance_sq: clearance * clearance,
        }
    }

    /// Per pixel, whether it is farther than the clearance from every object pixel; None when
    /// HM1 holds no object (every push is free).
    fn clear_pixels(&self, hm1: &[f32]) -> Option<Vec<bool>> {
        let n = self.resolution;
        assert_eq!(hm1.len(), n * n, "one HM1 of the free-space test's resolution");
        let mut objects = GrayImage::new(n as u32, n as u32);
        let mut any = false;
        for (i, (&h, &floor)) in hm1.iter().zip(&self.background).enumerate() {
            if h > floor + OBJECT_RISE_M {
                objects.put_pixel((i % n) as u32, (i / n) as u32, Luma([1]));
                any = true;
            }
        }
        any.then(|| {
            euclidean_squared_distance_transform(&objects)
                .pixels()
                .map(|d| d[0] > self.clearance_sq)
                .collect()
        })
    }

    fn stroke_is_clear(&self, clear: &[bool], rotation: usize, row: i32, col: i32) -> bool {
        let n = self.resolution as i32;
        self.strokes[rotation].iter().all(|&(dr, dc)| {
            let (r, c) = ((row + dr).clamp(0, n - 1), (col + dc).clamp(0, n - 1));
            clear[(r * n + c) as usize]
        })
    }

    /// Writes 1.0 for every push (k, row, col) of `hm1` that cannot touch an object and 0.0 for
    /// the others, into `out` laid out as [16, res, res].
    pub fn map_into(&self, hm1: &[f32], out: &mut [f32]) {
        let n = self.resolution;
        assert_eq!(out.len(), ROTATIONS as usize * n * n, "a [16, res, res] output");
        let Some(clear) = self.clear_pixels(hm1) else {
            out.fill(1.0);
            return;
        };
        // `stroke_is_clear` of every push, a row of starts at a time: the row's verdicts are the
        // AND, over the stroke's offsets, of one map row shifted by the offset's column (starts
        // whose sample falls off the map read the clamped edge pixel, as `stroke_is_clear` does).
        // Each offset is then a pass over contiguous bytes instead of a lookup per push and offset.
        let mut free = vec![true; n];
        for (stroke, plane) in self.strokes.iter().zip(out.chunks_exact_mut(n * n)) {
            for (row, verdicts) in plane.chunks_exact_mut(n).enumerate() {
                free.fill(true);
                for &(dr, dc) in stroke {
                    let r = (row as i32 + dr).clamp(0, n as i32 - 1) as usize;
                    and_shifted_row(&mut free, &clear[r * n..(r + 1) * n], dc);
                }
                for (value, &f) in verdicts.iter_mut().zip(&free) {
                    *value = if f { 1.0 } else { 0.0 };
                }
            }
        }
    }

    /// The map of `map_into` as a new vector.
    pub fn map(&self, hm1: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; ROTATIONS as usize * self.resolution * self.resolution];
        self.map_into(hm1, &mut out);
        out
    }

    /// Whether one push of `hm1` is free.
    pub fn is_free(&self, hm1: &[f32], rotation: u32, row: u32, col: u32) -> bool {
        match self.clear_pixels(hm1) {
            None => true,
            Some(clear) => self.stroke_is_clear(&clear, rotation as usize, row as i32, col as i32),
        }
    }
}

/// `free[c] &= row[clamp(c + shift)]` for every start column c (`row` has `free`'s length).
fn and_shifted_row(free: &mut [bool], row: &[bool], shift: i32) {
    let n = free.len() as i32;
    // Starts before `lo` read the row's first pixel, from `hi` on its last, between them row[c + shift].
    let lo = (-shift).clamp(0, n) as usize;
    let hi = (n - shift).clamp(lo as i32, n) as usize;
    let (before, rest) = free.split_at_mut(lo);
    let (inside, after) = rest.split_at_mut(hi - lo);
    if !row[0] {
        before.fill(false);
    }
    if !inside.is_empty() {
        // Here lo + shift is in 0..n: lo is 0 or -shift.
        let start = (lo as i32 + shift) as usize;
        let len = inside.len();
        for (f, &r) in inside.iter_mut().zip(&row[start..start + len]) {
            *f &= r;
        }
    }
    if !row[row.len() - 1] {
        after.fill(false);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn world(resolution: u32) -> WorldConfig {
        WorldConfig {
            heightmap_resolution: resolution,
            ..WorldConfig::default()
        }
    }

    /// HM1 of the bare table with one 4 cm cube centred at world (x, y).
    fn with_cube(world: &WorldConfig, x: f64, y: f64) -> Vec<f32> {
        let frame = HeightmapFrame::of_world(world);
        let mut map = background(&frame, world);
        let n = frame.resolution;
        for row in 0..n {
            for col in 0..n {
                let (px, py) = frame.pixel_center(row, col);
                if (px - x).abs() <= 0.02 && (py - y).abs() <= 0.02 {
                    map[row * n + col] = world.table_height_m as f32 + 0.04;
                }
            }
        }
        map
    }

    /// The row-at-a-time map equals `stroke_is_clear` push by push, objects on the map's edges
    /// and corners included (where the clamped samples matter), at resolutions down to a stroke
    /// longer than the map is wide.
    #[test]
    fn the_map_equals_the_push_by_push_test_everywhere() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for resolution in [4, 8, 16, 33, 48] {
            let w = world(resolution);
            let space = FreeSpace::new(&w);
            let n = resolution as usize;
            let frame = HeightmapFrame::of_world(&w);
            let base = background(&frame, &w);
            let mut blocked_total = 0;
            for scene in 0..12 {
                let mut hm1 = base.clone();
                // Scattered object pixels, and in some scenes one on an edge or corner only.
                let count = if scene % 3 == 0 { 1 } else { rng.random_range(1..6) };
                for _ in 0..count {
                    let (row, col) = match scene % 3 {
                        0 => [(0, 0), (0, n - 1), (n - 1, 0), (n - 1, n - 1)][scene / 3 % 4],
                        1 => (rng.random_range(0..n), [0, n - 1][rng.random_range(0..2)]),
                        _ => (rng.random_range(0..n), rng.random_range(0..n)),
                    };
                    hm1[row * n + col] += 0.04;
                }
                let map = space.map(&hm1);
                let clear = space.clear_pixels(&hm1).expect("an object pixel");
                for (i, &value) in map.iter().enumerate() {
                    let (k, pixel) = (i / (n * n), i % (n * n));
                    let want = space.stroke_is_clear(&clear, k, (pixel / n) as i32, (pixel % n) as i32);
                    assert_eq!(value == 1.0, want, "res {resolution} scene {scene}: push {k} ({}, {})", pixel / n, pixel % n);
                    assert!(value == 0.0 || value == 1.0);
                    blocked_total += (!want) as usize;
                }
            }
            assert!(blocked_total > 0, "res {resolution}: the scenes block some pushes");
        }
    }

    #[test]
    fn the_bare_table_is_free_everywhere() {
        let w = world(32);
        let frame = HeightmapFrame::new(32, w.workspace_side_m);
        let map = FreeSpace::new(&w).map(&background(&frame, &w));
        assert!(map.iter().all(|&v| v == 1.0));
    }

    #[test]
    fn pushes_through_a_block_are_not_free_and_pushes_far_away_are() {
        for resolution in [32, 64, 224] {
            let w = world(resolution);
            let frame = HeightmapFrame::new(resolution as usize, w.workspace_side_m);
            let hm1 = with_cube(&w, 0.0, 0.0);
            let space = FreeSpace::new(&w);
            let pixel = |x: f64, y: f64| frame.world_to_pixel(x, y).unwrap();
            // 5 cm left of the cube pushing toward +x (k = 0) runs into it.
            let (r, c) = pixel(-0.05, 0.0);
            assert!(!space.is_free(&hm1, 0, r as u32, c as u32), "res {resolution}");
            // The same start pushing toward -x (k = 8) moves away from it, but starts within reach.
            let (r, c) = pixel(-0.09, 0.0);
            assert!(space.is_free(&hm1, 8, r as u32, c as u32), "res {resolution}");
            assert!(!space.is_free(&hm1, 0, r as u32, c as u32), "res {resolution}");
            // Pushing toward +y (k = 4) from below the cube hits it; from beside it does not.
            let (r, c) = pixel(0.0, -0.08);
            assert!(!space.is_free(&hm1, 4, r as u32, c as u32), "res {resolution}");
            let (r, c) = pixel(0.1, -0.08);
            assert!(space.is_free(&hm1, 4, r as u32, c as u32), "res {resolution}");
        }
    }

    #[test]
    fn every_push_whose_stroke_passes_near_an_object_is_not_free() {
        // Against a direct geometric check: the distance from the cube's nearest point to the
        // stroke segment, for every action of a 32 px map.
        let w = world(32);
        let n = 32usize;
        let frame = HeightmapFrame::new(n, w.workspace_side_m);
        let hm1 = with_cube(&w, 0.03, -0.04);
        let map = FreeSpace::new(&w).map(&hm1);
        let [px, py, _] = w.pusher_size_m;
        let reach = (px * px + py * py).sqrt() / 2.0;
        let mut free_count = 0;
        for k in 0..ROTATIONS {
            let theta = push_theta(k);
            for row in 0..n {
                for col in 0..n {
                    let (x0, y0) = frame.pixel_center(row, col);
                    // Nearest distance from the stroke to the cube (a 4 cm square), sampled finely.
                    let mut nearest = f64::MAX;
                    for i in 0..=200 {
                        let t = w.push_length_m * i as f64 / 200.0;
                        let (x, y) = (x0 + t * theta.cos(), y0 + t * theta.sin());
                        let dx = ((x - 0.03).abs() - 0.02).max(0.0);
                        let dy = ((y + 0.04).abs() - 0.02).max(0.0);
                        nearest = nearest.min(dx.hypot(dy));
                    }
                    let free = map[k as usize * n * n + row * n + col] == 1.0;
                    if nearest <= reach {
                        assert!(!free, "k {k} ({row}, {col}) passes {nearest} m from the cube");
                    }
                    free_count += free as usize;
                }
            }
        }
        assert!(free_count > ROTATIONS as usize * n * n / 2, "most pushes miss one cube: {free_count}");
    }
}

#[cfg(test)]
mod physics_tests {
    use super::*;
    use crate::config::SimulationConfig;
    use crate::sim::world::{BoxPlacement, World};
    use crate::sim::Action;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn free_pushes_leave_a_simulated_scene_unchanged() {
        let world_config = WorldConfig {
            heightmap_resolution: 64,
            ..WorldConfig::default()
        };
        let sim = SimulationConfig {
            skip_untouched_pushes: false,
            ..SimulationConfig::default()
        };
        let n = 64usize;
        let space = FreeSpace::new(&world_config);
        let (mut tested, mut unsettled) = (0, 0);
        for seed in 0..10u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let placement = BoxPlacement::draw(&world_config, &mut rng);
            let mut world = World::new(&world_config, &sim, placement);
            let shapes: Vec<usize> = (0..5).map(|_| rng.random_range(0..8)).collect();
            world.drop_blocks(&shapes, &mut rng).unwrap();
            let mut before = Vec::new();
            world.render_hm1(&mut before);
            let map = space.map(&before);
            // The hardest free pushes: those beside a push that is not free. (Run once over 40
            // scenes and 2,000 such pushes: none moved anything.)
            let plane = n * n;
            let edge: Vec<usize> = (0..map.len())
                .filter(|&i| {
                    let (k, pixel) = (i / plane, i % plane);
                    let (row, col) = (pixel / n, pixel % n);
                    map[i] == 1.0
                        && [(0i32, 1i32), (1, 0), (0, -1), (-1, 0)].iter().any(|&(dr, dc)| {
                            let (r, c) = (row as i32 + dr, col as i32 + dc);
                            (0..n as i32).contains(&r)
                                && (0..n as i32).contains(&c)
                                && map[k * plane + r as usize * n + c as usize] == 0.0
                        })
                })
                .collect();
            assert!(edge.len() > 100, "seed {seed}: {} boundary pushes", edge.len());
            for _ in 0..40 {
                let i = edge[rng.random_range(0..edge.len())];
                let action = Action {
                    rotation: (i / plane) as u32,
                    row: ((i % plane) / n) as u32,
                    col: (i % n) as u32,
                };
                if !world.all_blocks_asleep() {
                    // A scene still moving after the drop's settle cap changes without any push.
                    unsettled += 1;
                    continue;
                }
                let plan = world.plan_push(action, &before);
                let report = world.push(&plan, |_| {});
                let mut after = Vec::new();
                world.render_hm1(&mut after);
                let moved = before.iter().zip(&after).filter(|(a, b)| (*a - *b).abs() >= 0.001).count();
                assert_eq!(moved, 0, "seed {seed}: free push {action:?} changed {moved} pixels");
                assert_eq!(report.new_in_box + report.new_on_floor, 0);
                tested += 1;
            }
        }
        assert_eq!(tested + unsettled, 400);
        assert!(tested >= 100, "only {tested} pushes in settled scenes");
    }
}
