//! The data-collection policy: a configurable mix of uniform random pushes and the Canny edge
//! heuristic of VPG / HOURGLASS_PUSH (push from behind an object edge toward where it rises).

use image::{GrayImage, Luma};
use imageproc::distance_transform::euclidean_squared_distance_transform;
use imageproc::edges::canny;
use rand::Rng;

use crate::config::{SimulationConfig, WorldConfig};
use crate::sim::frame::{push_theta, HeightmapFrame};
use crate::sim::{Action, PushSource, ROTATIONS};

/// Height above the table per 8-bit level of the edge-detection image (0.5 mm, so 12.75 cm of
/// object height fit in the 255 levels).
const EDGE_IMAGE_M_PER_LEVEL: f64 = 0.0005;
/// The rise along theta must exceed this to count (the paper's change threshold is 1 mm).
const MIN_RISE_M: f32 = 0.001;

/// A uniformly random action over all 16 x res x res pushes.
pub fn random_action(resolution: u32, rng: &mut impl Rng) -> Action {
    Action {
        rotation: rng.random_range(0..ROTATIONS),
        row: rng.random_range(0..resolution),
        col: rng.random_range(0..resolution),
    }
}

/// The object-edge image of HM1: heights above the table top, only inside the table (so the
/// table's own border and the floor band do not count as object edges), then Canny.
pub fn edge_map(hm1: &[f32], frame: &HeightmapFrame, world: &WorldConfig, sim: &SimulationConfig) -> GrayImage {
    let n = frame.resolution as u32;
    let half = world.table_side_m / 2.0;
    let table = world.table_height_m;
    let image = GrayImage::from_fn(n, n, |col, row| {
        let (x, y) = frame.pixel_center(row as usize, col as usize);
        if x.abs() > half || y.abs() > half {
            return Luma([0]);
        }
        let above = (hm1[(row * n + col) as usize] as f64 - table).max(0.0);
        Luma([(above / EDGE_IMAGE_M_PER_LEVEL).round().min(255.0) as u8])
    });
    canny(&image, sim.canny_low, sim.canny_high)
}

/// All heuristic proposals for HM1: for every edge pixel P and orientation where the height rises
/// along theta across P, the start Q = P - l (cos, sin), kept when Q lies in the map and at least
/// the clearance away from every edge pixel.
pub fn edge_proposals(hm1: &[f32], frame: &HeightmapFrame, world: &WorldConfig, sim: &SimulationConfig) -> Vec<Action> {
    let edges = edge_map(hm1, frame, world, sim);
    let n = frame.resolution as i64;
    let edge_pixels: Vec<(i64, i64)> = edges
        .enumerate_pixels()
        .filter(|(_, _, p)| p[0] > 0)
        .map(|(c, r, _)| (r as i64, c as i64))
        .collect();
    if edge_pixels.is_empty() {
        return Vec::new();
    }
    let distance_sq = euclidean_squared_distance_transform(&edges);
    let s = frame.pixel_m();
    let rise_px = frame.from_paper_px(sim.edge_rise_px_224).max(1.0);
    let offset_px = sim.edge_push_offset_m / s;
    let clearance_sq = (sim.edge_clearance_m / s).powi(2);
    let height = |r: i64, c: i64| hm1[(r.clamp(0, n - 1) * n + c.clamp(0, n - 1)) as usize];
    let mut proposals = Vec::new();
    for rotation in 0..ROTATIONS {
        let theta = push_theta(rotation);
        let (dc, dr) = (theta.cos(), theta.sin());
        for &(r, c) in &edge_pixels {
            let ahead = height(r + (dr * rise_px).round() as i64, c + (dc * rise_px).round() as i64);
            let behind = height(r - (dr * rise_px).round() as i64, c - (dc * rise_px).round() as i64);
            if ahead - behind <= MIN_RISE_M {
                continue;
            }
            let qr = (r as f64 - dr * offset_px).round() as i64;
            let qc = (c as f64 - dc * offset_px).round() as i64;
            if qr < 0 || qc < 0 || qr >= n || qc >= n {
                continue;
            }
            if distance_sq.get_pixel(qc as u32, qr as u32)[0] < clearance_sq {
                continue;
            }
            proposals.push(Action {
                rotation,
                row: qr as u32,
                col: qc as u32,
            });
        }
    }
    proposals
}

/// One exploration push: random with probability `random_push_fraction`, otherwise a uniform pick
/// among the edge proposals (random when there are none).
pub fn explore(
    hm1: &[f32],
    frame: &HeightmapFrame,
    world: &WorldConfig,
    sim: &SimulationConfig,
    rng: &mut impl Rng,
) -> (Action, PushSource) {
    let resolution = frame.resolution as u32;
    if rng.random_bool(sim.random_push_fraction) {
        return (random_action(resolution, rng), PushSource::Random);
    }
    let proposals = edge_proposals(hm1, frame, world, sim);
    if proposals.is_empty() {
        return (random_action(resolution, rng), PushSource::Random);
    }
    (proposals[rng.random_range(0..proposals.len())], PushSource::Edge)
}
