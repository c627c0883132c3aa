//! The tabletop's eight symmetries (the dihedral group of the square), for data augmentation.
//!
//! The table is a square centred in the heightmap and the box may sit at any side, so rotating a
//! recorded experience by a quarter turn or mirroring it gives another experience with the same
//! rewards. Pixel centres map onto pixel centres, and the 16 push directions (22.5 degrees apart)
//! map onto each other: a quarter turn adds 4 to k, the mirror x -> -x sends k to 8 - k (mod 16).
//! So the transform is exact: no resampling, no label change. This is pushbox's addition to the
//! paper (`train.symmetry_augmentation`).

use crate::sim::ROTATIONS;

/// One of the eight symmetries: mirror x -> -x first (when `mirror`), then `quarter_turns`
/// counter-clockwise quarter turns (x, y) -> (-y, x), in the frame where x runs along columns
/// and y along rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Symmetry {
    pub mirror: bool,
    pub quarter_turns: u8,
}

impl Symmetry {
    pub const IDENTITY: Symmetry = Symmetry {
        mirror: false,
        quarter_turns: 0,
    };

    /// Symmetry `index` in 0..8.
    pub fn from_index(index: u8) -> Self {
        Self {
            mirror: index >= 4,
            quarter_turns: index % 4,
        }
    }

    /// Where pixel (row, col) of an n x n map goes.
    pub fn pixel(&self, row: usize, col: usize, n: usize) -> (usize, usize) {
        let (mut row, mut col) = (row, col);
        if self.mirror {
            col = n - 1 - col;
        }
        for _ in 0..self.quarter_turns {
            (row, col) = (col, n - 1 - row);
        }
        (row, col)
    }

    /// Where continuous pixel coordinates (u along columns, v along rows) go.
    pub fn uv(&self, u: f32, v: f32, n: usize) -> (f32, f32) {
        let last = n as f32 - 1.0;
        let (mut u, mut v) = (u, v);
        if self.mirror {
            u = last - u;
        }
        for _ in 0..self.quarter_turns {
            (u, v) = (last - v, u);
        }
        (u, v)
    }

    /// Where push orientation k goes.
    pub fn rotation(&self, k: u32) -> u32 {
        let n = ROTATIONS;
        let k = if self.mirror { (n + n / 2 - k) % n } else { k };
        (k + self.quarter_turns as u32 * n / 4) % n
    }

    /// Where a table side goes (indices of `TableSide`: +x, +y, -x, -y, a quarter turn apart).
    pub fn side(&self, side: u8) -> u8 {
        let side = if self.mirror { (6 - side % 4) % 4 } else { side % 4 };
        (side + self.quarter_turns) % 4
    }

    /// Where action (k, row, col) goes.
    pub fn action(&self, (k, row, col): (u32, u32, u32), n: usize) -> (u32, u32, u32) {
        let (r, c) = self.pixel(row as usize, col as usize, n);
        (self.rotation(k), r as u32, c as u32)
    }

    /// Transforms one n x n plane (row-major) into `out`.
    pub fn plane_into(&self, plane: &[f32], n: usize, out: &mut [f32]) {
        for row in 0..n {
            for col in 0..n {
                let (r, c) = self.pixel(row, col, n);
                out[r * n + c] = plane[row * n + col];
            }
        }
    }

    /// Transforms a [16, n, n] per-action map: each orientation's plane moves to its image.
    pub fn action_map_into(&self, map: &[f32], n: usize, out: &mut [f32]) {
        let plane = n * n;
        for k in 0..ROTATIONS {
            let to = self.rotation(k) as usize;
            self.plane_into(&map[k as usize * plane..(k as usize + 1) * plane], n, &mut out[to * plane..(to + 1) * plane]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::frame::{push_theta, HeightmapFrame};

    #[test]
    fn every_symmetry_maps_push_geometry_onto_push_geometry() {
        // A push's start and end in world coordinates must map like points under the same
        // isometry: that is what makes the transformed experience physical.
        let n = 16;
        let frame = HeightmapFrame::new(n, 0.448);
        for index in 0..8 {
            let g = Symmetry::from_index(index);
            let point = |x: f64, y: f64| -> (f64, f64) {
                let (x, y) = if g.mirror { (-x, y) } else { (x, y) };
                (0..g.quarter_turns).fold((x, y), |(x, y), _| (-y, x))
            };
            for k in 0..ROTATIONS {
                for (row, col) in [(0, 0), (3, 11), (15, 2)] {
                    let (k2, r2, c2) = g.action((k, row, col), n);
                    let (x, y) = frame.pixel_center(row as usize, col as usize);
                    let (x2, y2) = frame.pixel_center(r2 as usize, c2 as usize);
                    let (ex, ey) = point(x, y);
                    assert!((x2 - ex).abs() < 1e-9 && (y2 - ey).abs() < 1e-9, "g {index}: start");
                    let (t, t2) = (push_theta(k), push_theta(k2));
                    let (dx, dy) = point(t.cos(), t.sin());
                    assert!((t2.cos() - dx).abs() < 1e-9 && (t2.sin() - dy).abs() < 1e-9, "g {index}: direction of k {k}");
                    // Continuous coordinates agree with the pixel map at pixel centres.
                    let (u, v) = g.uv(col as f32, row as f32, n);
                    assert_eq!((u, v), (c2 as f32, r2 as f32));
                }
            }
        }
    }

    #[test]
    fn hm2_of_a_transformed_experience_is_the_transformed_hm2() {
        use crate::config::{TrainConfig, WorldConfig};
        use crate::model::input::{BoxInfo, InputEncoder};
        use crate::model::network::Encoding;
        use crate::sim::world::{BoxPlacement, TableSide};
        let n = 64;
        let world = WorldConfig {
            heightmap_resolution: n as u32,
            ..WorldConfig::default()
        };
        let frame = HeightmapFrame::new(n, world.workspace_side_m);
        let encoder = InputEncoder::new(&world, &TrainConfig::default(), Encoding::VisEnc);
        // An asymmetric scene: a block near one corner.
        let mut hm1 = crate::sim::render::background(&frame, &world);
        for (row, col) in [(12, 20), (12, 21), (13, 20)] {
            hm1[row * n + col] = 0.25;
        }
        for side in 0..4u32 {
            let placement = BoxPlacement::new(&world, TableSide::from_index(side), 0.04, 0.15);
            let (u, v) = frame.world_to_uv(placement.p_box_m().0, placement.p_box_m().1);
            let info = BoxInfo {
                uv: [u as f32, v as f32],
                side: side as u8,
                inner_width_m: 0.15,
            };
            let mut encoded = Vec::new();
            encoder.push_input(&mut encoded, &hm1, &info);
            for index in 0..8 {
                let g = Symmetry::from_index(index);
                let mut expected = vec![0.0; n * n];
                g.plane_into(&encoded, n, &mut expected);
                let mut moved_hm1 = vec![0.0; n * n];
                g.plane_into(&hm1, n, &mut moved_hm1);
                let (u2, v2) = g.uv(info.uv[0], info.uv[1], n);
                let moved_info = BoxInfo {
                    uv: [u2, v2],
                    side: g.side(info.side),
                    inner_width_m: 0.15,
                };
                let mut actual = Vec::new();
                encoder.push_input(&mut actual, &moved_hm1, &moved_info);
                let differ = actual.iter().zip(&expected).filter(|(a, b)| a != b).count();
                assert_eq!(differ, 0, "side {side}, symmetry {index}: {differ} pixels differ");
            }
        }
    }

    #[test]
    fn the_eight_symmetries_are_distinct_and_the_identity_changes_nothing() {
        let n = 5;
        let plane: Vec<f32> = (0..n * n).map(|i| i as f32).collect();
        let mut images = Vec::new();
        for index in 0..8 {
            let mut out = vec![0.0; n * n];
            Symmetry::from_index(index).plane_into(&plane, n, &mut out);
            let mut sorted = out.clone();
            sorted.sort_by(f32::total_cmp);
            assert_eq!(sorted, plane, "a permutation");
            images.push(out);
        }
        assert_eq!(images[0], plane);
        for a in 0..8 {
            for b in a + 1..8 {
                assert_ne!(images[a], images[b], "{a} and {b}");
            }
        }
    }

    #[test]
    fn action_maps_move_with_their_actions() {
        let n = 6;
        let plane = n * n;
        for index in 0..8 {
            let g = Symmetry::from_index(index);
            let map: Vec<f32> = (0..ROTATIONS as usize * plane).map(|i| i as f32).collect();
            let mut out = vec![0.0; map.len()];
            g.action_map_into(&map, n, &mut out);
            for (k, row, col) in [(0u32, 0u32, 0u32), (5, 2, 4), (15, 5, 1)] {
                let (k2, r2, c2) = g.action((k, row, col), n);
                assert_eq!(
                    out[k2 as usize * plane + r2 as usize * n + c2 as usize],
                    map[k as usize * plane + row as usize * n + col as usize]
                );
            }
        }
    }
}
