//! What the network sees: HM1 or HM2 (HM1 with the box footprint painted in, rebuilt from the
//! experience's p_box, box side and width), normalized as (h - offset) / scale, and p_box
//! normalized by the resolution for the BotEnc branch.

use crate::config::{TrainConfig, WorldConfig};
use crate::model::network::Encoding;
use crate::sim::frame::HeightmapFrame;
use crate::sim::render::paint_box;
use crate::sim::world::{BoxPlacement, TableSide};

/// The box of one experience as the tables store it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxInfo {
    /// p_box in pixels of the table's resolution (u along columns, v along rows).
    pub uv: [f32; 2],
    pub side: u8,
    pub inner_width_m: f32,
}

impl BoxInfo {
    /// The box of a simulated world, as a policy sees it.
    pub fn of_world(world: &crate::sim::world::World) -> Self {
        let (x, y) = world.box_placement.p_box_m();
        let (u, v) = world.frame.world_to_uv(x, y);
        Self {
            uv: [u as f32, v as f32],
            side: world.box_placement.side as u8,
            inner_width_m: world.box_placement.inner_width_m as f32,
        }
    }
}

/// Builds network inputs from stored heightmaps.
#[derive(Debug, Clone)]
pub struct InputEncoder {
    pub encoding: Encoding,
    frame: HeightmapFrame,
    world: WorldConfig,
    offset_m: f32,
    scale_m: f32,
}

impl InputEncoder {
    pub fn new(world: &WorldConfig, train: &TrainConfig, encoding: Encoding) -> Self {
        Self {
            encoding,
            frame: HeightmapFrame::of_world(world),
            world: world.clone(),
            offset_m: train.heightmap_offset_m as f32,
            scale_m: train.heightmap_scale_m as f32,
        }
    }

    pub fn resolution(&self) -> usize {
        self.frame.resolution
    }

    /// The box placement an experience describes.
    pub fn placement(&self, info: &BoxInfo) -> BoxPlacement {
        let p_box_m = self.frame.uv_to_world(info.uv[0] as f64, info.uv[1] as f64);
        BoxPlacement::from_p_box(&self.world, TableSide::from_index(info.side as u32), p_box_m, info.inner_width_m as f64)
    }

    /// HM2 in metres: HM1 with the box's outer footprint painted at `world.hm2_box_height_m`.
    pub fn hm2(&self, hm1: &[f32], info: &BoxInfo) -> Vec<f32> {
        let mut map = hm1.to_vec();
        paint_box(&mut map, &self.frame, self.placement(info).footprint(), self.world.hm2_box_height_m as f32);
        map
    }

    /// Appends the normalized network input of one heightmap (HM1 or HM2 per the encoding).
    pub fn push_input(&self, out: &mut Vec<f32>, hm1: &[f32], info: &BoxInfo) {
        let start = out.len();
        out.extend_from_slice(hm1);
        if self.encoding.uses_hm2() {
            let map = &mut out[start..];
            paint_box(map, &self.frame, self.placement(info).footprint(), self.world.hm2_box_height_m as f32);
        }
        let (offset, inverse) = (self.offset_m, 1.0 / self.scale_m);
        for h in &mut out[start..] {
            *h = (*h - offset) * inverse;
        }
    }

    /// p_box normalized to [0, 1] across the map: (u / res, v / res).
    pub fn normalized_p_box(&self, info: &BoxInfo) -> [f32; 2] {
        let n = self.frame.resolution as f32;
        [info.uv[0] / n, info.uv[1] / n]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::world::BoxPlacement;

    #[test]
    fn hm2_differs_from_hm1_only_on_the_box_footprint() {
        let world = WorldConfig {
            heightmap_resolution: 64,
            ..WorldConfig::default()
        };
        let frame = HeightmapFrame::new(64, world.workspace_side_m);
        let encoder = InputEncoder::new(&world, &TrainConfig::default(), Encoding::VisEnc);
        for side in 0..4u32 {
            let placement = BoxPlacement::new(&world, TableSide::from_index(side), 0.04, 0.15);
            let (x, y) = placement.p_box_m();
            let (u, v) = frame.world_to_uv(x, y);
            let info = BoxInfo {
                uv: [u as f32, v as f32],
                side: side as u8,
                inner_width_m: 0.15,
            };
            let back = encoder.placement(&info);
            assert!((back.offset_m - 0.04).abs() < 1e-6, "side {side}: offset {}", back.offset_m);
            let hm1: Vec<f32> = (0..64 * 64).map(|i| 0.2 + (i % 13) as f32 * 1e-3).collect();
            let hm2 = encoder.hm2(&hm1, &info);
            let [x0, x1, y0, y1] = placement.footprint();
            let mut changed = 0;
            for row in 0..64 {
                for col in 0..64 {
                    let (px, py) = frame.pixel_center(row, col);
                    let inside = px >= x0 && px <= x1 && py >= y0 && py <= y1;
                    let i = row * 64 + col;
                    if inside {
                        assert_eq!(hm2[i], world.hm2_box_height_m as f32);
                        changed += 1;
                    } else {
                        assert_eq!(hm2[i], hm1[i], "pixel ({row}, {col}) off the footprint changed");
                    }
                }
            }
            assert!(changed > 100, "side {side}: only {changed} footprint pixels");
        }
    }

    #[test]
    fn inputs_are_normalized_and_only_hm2_encodings_paint_the_box() {
        let world = WorldConfig {
            heightmap_resolution: 32,
            ..WorldConfig::default()
        };
        let train = TrainConfig::default();
        let info = BoxInfo {
            uv: [31.0, 16.0],
            side: 0,
            inner_width_m: 0.15,
        };
        let hm1 = vec![0.2f32; 32 * 32];
        let mut botenc = Vec::new();
        InputEncoder::new(&world, &train, Encoding::BotEnc).push_input(&mut botenc, &hm1, &info);
        assert!(botenc.iter().all(|&x| x == 0.0), "the table top normalizes to 0");
        let mut visenc = Vec::new();
        InputEncoder::new(&world, &train, Encoding::VisEnc).push_input(&mut visenc, &hm1, &info);
        let painted = visenc.iter().filter(|&&x| (x - (-1.0)).abs() < 1e-6).count();
        assert!(painted > 10, "the box (0.1 m) normalizes to -1 in HM2");
    }
}
