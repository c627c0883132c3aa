//! The paper's rewards (Sec. II-C, Eqs. 1-3) on heightmaps of any resolution: the change count
//! c_t and change reward R^c, the mean object-to-box distance d^M and R^d, R^box and R^p.

use crate::config::{RewardConfig, WorldConfig};
use crate::sim::frame::HeightmapFrame;

/// Reward geometry for one resolution: conversions from the paper's 224-scale pixels.
#[derive(Debug, Clone)]
pub struct RewardModel {
    pub config: RewardConfig,
    frame: HeightmapFrame,
    /// tau_mask at this resolution (450 at 224, scaled by pixel area).
    pub tau_mask: f64,
    /// Index range (inclusive) of pixels whose centres lie on the table top, per axis.
    table_pixels: Option<(usize, usize)>,
    table_height: f32,
}

/// The rewards of one transition.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TransitionRewards {
    pub change_pixels: u32,
    pub reward_change: f32,
    pub mean_dist: f32,
    pub next_mean_dist: f32,
    pub reward_dist: f32,
    pub reward_box: f32,
    pub reward_push: f32,
}

impl RewardModel {
    pub fn new(config: &RewardConfig, world: &WorldConfig) -> Self {
        let frame = HeightmapFrame::of_world(world);
        let scale = config.distance_unit_m / frame.pixel_m();
        let half = world.table_side_m / 2.0;
        Self {
            config: config.clone(),
            tau_mask: config.tau_mask_px_224 * scale * scale,
            table_pixels: frame.centers_within(-half, half),
            table_height: world.table_height_m as f32,
            frame,
        }
    }

    pub fn frame(&self) -> &HeightmapFrame {
        &self.frame
    }

    /// c_t: pixels whose height changed by at least the change threshold.
    pub fn change_pixels(&self, before: &[f32], after: &[f32]) -> u32 {
        let threshold = self.config.change_threshold_m as f32;
        // Summed as u32 flags, which vectorizes (a `filter().count()` did not, and was a tenth of
        // extract's time at 224 px).
        before.iter().zip(after).map(|(a, b)| ((a - b).abs() >= threshold) as u32).sum()
    }

    /// Eq. 1: 1 when c_t >= tau_mask, else 0.
    pub fn change_reward(&self, change_pixels: u32) -> f32 {
        if change_pixels as f64 >= self.tau_mask {
            1.0
        } else {
            0.0
        }
    }

    /// d^M (Eq. 2): the mean distance from object pixels (centre on the table top, higher than
    /// the table by the object threshold) to p_box = (u, v), in 224-scale pixels; NaN when there
    /// is no object pixel.
    pub fn mean_distance(&self, heightmap: &[f32], box_u: f64, box_v: f64) -> f32 {
        let Some((first, last)) = self.table_pixels else {
            return f32::NAN;
        };
        let n = self.frame.resolution;
        let threshold = self.table_height + self.config.object_threshold_m as f32;
        let (mut sum, mut count) = (0.0f64, 0usize);
        // Most of the table is free of objects: blocks of 16 pixels are first tested at once (a
        // comparison that vectorizes), and only those holding an object are summed, pixel by
        // pixel in row order: the same sum as a plain scan.
        const BLOCK: usize = 16;
        for row in first..=last {
            let dv = row as f64 - box_v;
            let cells = &heightmap[row * n + first..=row * n + last];
            for (b, block) in cells.chunks(BLOCK).enumerate() {
                if block.iter().fold(false, |any, &h| any | (h > threshold)) {
                    for (i, &h) in block.iter().enumerate() {
                        if h > threshold {
                            let du = (first + b * BLOCK + i) as f64 - box_u;
                            sum += (du * du + dv * dv).sqrt();
                            count += 1;
                        }
                    }
                }
            }
        }
        if count == 0 {
            return f32::NAN;
        }
        let to_paper_px = self.frame.pixel_m() / self.config.distance_unit_m;
        (sum / count as f64 * to_paper_px) as f32
    }

    /// All rewards of one transition (Eqs. 1-3).
    pub fn transition(
        &self,
        before: &[f32],
        after: &[f32],
        box_u: f64,
        box_v: f64,
        new_in_box: u32,
        new_on_floor: u32,
    ) -> TransitionRewards {
        self.transition_with_distances(
            before,
            after,
            self.mean_distance(before, box_u, box_v),
            self.mean_distance(after, box_u, box_v),
            new_in_box,
            new_on_floor,
        )
    }

    /// The same with d^M of both heightmaps already known (an episode's heightmaps each serve
    /// as "after" of one push and "before" of the next).
    pub fn transition_with_distances(
        &self,
        before: &[f32],
        after: &[f32],
        mean_dist: f32,
        next_mean_dist: f32,
        new_in_box: u32,
        new_on_floor: u32,
    ) -> TransitionRewards {
        let change_pixels = self.change_pixels(before, after);
        let reward_dist = if mean_dist.is_nan() || next_mean_dist.is_nan() {
            0.0
        } else {
            (mean_dist - next_mean_dist).max(0.0)
        };
        let reward_box = (self.config.box_reward * new_in_box as f64) as f32;
        let reward_push = if new_on_floor > 0 { 0.0 } else { reward_dist + reward_box };
        TransitionRewards {
            change_pixels,
            reward_change: self.change_reward(change_pixels),
            mean_dist,
            next_mean_dist,
            reward_dist,
            reward_box,
            reward_push,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(res: u32) -> RewardModel {
        let world = WorldConfig {
            heightmap_resolution: res,
            ..WorldConfig::default()
        };
        RewardModel::new(&RewardConfig::default(), &world)
    }

    fn table_map(m: &RewardModel) -> Vec<f32> {
        crate::sim::render::background(m.frame(), &WorldConfig::default())
    }

    #[test]
    fn change_pixels_count_height_changes_of_a_millimetre() {
        let m = model(64);
        let before = table_map(&m);
        let mut after = before.clone();
        after[100] += 0.0011;
        after[200] += 0.0009; // below the threshold
        after[300] -= 0.05;
        assert_eq!(m.change_pixels(&before, &after), 2);
    }

    #[test]
    fn tau_mask_scales_with_pixel_area() {
        assert!((model(224).tau_mask - 450.0).abs() < 1e-9);
        assert!((model(64).tau_mask - 450.0 * (64.0f64 / 224.0).powi(2)).abs() < 1e-9);
        assert!((model(32).tau_mask - 450.0 / 49.0).abs() < 1e-9);
        let m = model(64);
        let tau = m.tau_mask.ceil() as u32;
        assert_eq!(m.change_reward(tau), 1.0);
        assert_eq!(m.change_reward(tau - 1), 0.0);
    }

    #[test]
    fn mean_distance_of_known_object_pixels() {
        // Two object pixels at 3 and 5 pixels from p_box: mean 4 px at 64 (7 mm) = 14 224-px.
        let m = model(64);
        let mut map = table_map(&m);
        let (u, v) = (20.0, 30.0);
        map[30 * 64 + 23] = 0.25; // distance 3
        map[34 * 64 + 23] = 0.25; // distance 5 (3-4-5)
        let d = m.mean_distance(&map, u, v);
        assert!((d - 4.0 * 3.5).abs() < 1e-4, "{d}");
        // The same geometry at 224 px is in 224 px directly.
        let m224 = model(224);
        let mut map = table_map(&m224);
        map[100 * 224 + 100] = 0.21;
        let d = m224.mean_distance(&map, 103.0, 104.0);
        assert!((d - 5.0).abs() < 1e-5);
    }

    #[test]
    fn object_pixels_off_the_table_do_not_count() {
        let m = model(64);
        let mut map = table_map(&m);
        map[0] = 0.3; // the floor band, not on the table
        assert!(m.mean_distance(&map, 10.0, 10.0).is_nan());
    }

    #[test]
    fn a_block_on_the_floor_zeroes_the_push_reward() {
        let m = model(64);
        let before = {
            let mut map = table_map(&m);
            map[30 * 64 + 40] = 0.25;
            map[30 * 64 + 20] = 0.25;
            map
        };
        let mut after = table_map(&m);
        after[30 * 64 + 20] = 0.25;
        // One block gone (closer objects remain): pixels 30 and 10 px from p_box (mean 20 px at
        // 64, 7 mm each: 70 paper pixels) become one 10 px away (35), so R^d = 35 ...
        let r = m.transition(&before, &after, 10.0, 30.0, 0, 0);
        assert_eq!((r.mean_dist, r.next_mean_dist, r.reward_dist), (70.0, 35.0, 35.0));
        assert_eq!(r.reward_push, r.reward_dist);
        // ... but on the floor R^p = 0, and into the box it earns 10 each.
        assert_eq!(m.transition(&before, &after, 10.0, 30.0, 0, 1).reward_push, 0.0);
        let r = m.transition(&before, &after, 10.0, 30.0, 1, 0);
        assert_eq!(r.reward_box, 10.0);
        assert_eq!(r.reward_push, 45.0);
        assert_eq!(m.transition(&before, &after, 10.0, 30.0, 1, 1).reward_push, 0.0);
    }

    #[test]
    fn an_emptied_table_gives_nan_distance_and_no_distance_reward() {
        let m = model(32);
        let mut before = table_map(&m);
        before[16 * 32 + 16] = 0.25;
        let after = table_map(&m);
        let r = m.transition(&before, &after, 4.0, 16.0, 1, 0);
        assert!(!r.mean_dist.is_nan() && r.next_mean_dist.is_nan());
        assert_eq!(r.reward_dist, 0.0);
        assert_eq!(r.reward_push, 10.0);
        let none = m.transition(&after, &after, 4.0, 16.0, 0, 0);
        assert!(none.mean_dist.is_nan() && none.reward_push == 0.0 && none.change_pixels == 0);
    }

    #[test]
    fn moving_objects_away_from_the_box_earns_nothing() {
        let m = model(64);
        let mut before = table_map(&m);
        before[30 * 64 + 20] = 0.25;
        let mut after = table_map(&m);
        after[30 * 64 + 40] = 0.25;
        let r = m.transition(&before, &after, 10.0, 30.0, 0, 0);
        assert!(r.next_mean_dist > r.mean_dist);
        assert_eq!(r.reward_dist, 0.0);
    }
}
