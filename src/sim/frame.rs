//! The heightmap frame: pixel <-> world conversions and the 224-scale pixel unit.
//!
//! The heightmap covers the square [-L/2, L/2]^2 centred on the table. Pixel (row r, col c) has its
//! centre at x = -L/2 + (c + 0.5) s, y = -L/2 + (r + 0.5) s with s = L / res; row 0 is y min.
//! Continuous pixel coordinates (u, v) put the centre of pixel (r, c) at (u, v) = (c, r).

/// Pixel size of the paper's 224 x 224 map over the default 0.448 m workspace: the unit in which
/// the paper states pixel quantities (tau_mask, kernel sigma, reward distances).
pub const PAPER_PIXEL_M: f64 = 0.002;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeightmapFrame {
    pub resolution: usize,
    pub side_m: f64,
}

impl HeightmapFrame {
    pub fn new(resolution: usize, side_m: f64) -> Self {
        Self { resolution, side_m }
    }

    /// The frame of a world's heightmaps.
    pub fn of_world(world: &crate::config::WorldConfig) -> Self {
        Self::new(world.heightmap_resolution as usize, world.workspace_side_m)
    }

    /// Pixel size s in metres.
    pub fn pixel_m(&self) -> f64 {
        self.side_m / self.resolution as f64
    }

    /// World (x, y) of the centre of pixel (row, col).
    pub fn pixel_center(&self, row: usize, col: usize) -> (f64, f64) {
        self.uv_to_world(col as f64, row as f64)
    }

    /// Continuous pixel coordinates (u along columns, v along rows) of a world point.
    pub fn world_to_uv(&self, x: f64, y: f64) -> (f64, f64) {
        let s = self.pixel_m();
        let half = self.side_m / 2.0;
        ((x + half) / s - 0.5, (y + half) / s - 0.5)
    }

    pub fn uv_to_world(&self, u: f64, v: f64) -> (f64, f64) {
        let s = self.pixel_m();
        let half = self.side_m / 2.0;
        (-half + (u + 0.5) * s, -half + (v + 0.5) * s)
    }

    /// The pixel (row, col) containing a world point, or None outside the map.
    pub fn world_to_pixel(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let s = self.pixel_m();
        let half = self.side_m / 2.0;
        let c = ((x + half) / s).floor();
        let r = ((y + half) / s).floor();
        let n = self.resolution as f64;
        (c >= 0.0 && r >= 0.0 && c < n && r < n).then_some((r as usize, c as usize))
    }

    /// Converts a length given in 224-scale pixels to pixels of this map.
    pub fn from_paper_px(&self, paper_px: f64) -> f64 {
        paper_px * PAPER_PIXEL_M / self.pixel_m()
    }

    /// Range of pixel indices (inclusive) whose centres lie within [lo, hi] along one axis.
    pub fn centers_within(&self, lo: f64, hi: f64) -> Option<(usize, usize)> {
        let s = self.pixel_m();
        let half = self.side_m / 2.0;
        let first = ((lo + half) / s - 0.5).ceil().max(0.0);
        let last = ((hi + half) / s - 0.5).floor().min(self.resolution as f64 - 1.0);
        (first <= last).then_some((first as usize, last as usize))
    }

    /// The highest value of `map` over the pixels whose centres lie within `window_m` of pixel
    /// (row, col)'s centre along x and y: where the fingertip's start height is read from.
    pub fn window_max_at(&self, map: &[f32], row: usize, col: usize, window_m: f64) -> f32 {
        let (x, y) = self.pixel_center(row, col);
        let n = self.resolution;
        let (Some((c0, c1)), Some((r0, r1))) =
            (self.centers_within(x - window_m, x + window_m), self.centers_within(y - window_m, y + window_m))
        else {
            return map[row * n + col];
        };
        (r0..=r1)
            .flat_map(|r| map[r * n + c0..=r * n + c1].iter().copied())
            .fold(f32::NEG_INFINITY, f32::max)
    }

    /// `window_max_at` for every pixel, as a [res, res] map (separably: the window is a square).
    pub fn window_maxima(&self, map: &[f32], window_m: f64) -> Vec<f32> {
        let n = self.resolution;
        assert_eq!(map.len(), n * n, "a [res, res] map");
        // Pixel i's centre is at the same offset along x (its column) and y (its row).
        let spans: Vec<(usize, usize)> = (0..n)
            .map(|i| {
                let (centre, _) = self.pixel_center(0, i);
                self.centers_within(centre - window_m, centre + window_m).unwrap_or((i, i))
            })
            .collect();
        let mut along_rows = vec![0.0f32; n * n];
        for r in 0..n {
            for (c, &(c0, c1)) in spans.iter().enumerate() {
                along_rows[r * n + c] = map[r * n + c0..=r * n + c1].iter().copied().fold(f32::NEG_INFINITY, f32::max);
            }
        }
        let mut out = vec![0.0f32; n * n];
        for (r, &(r0, r1)) in spans.iter().enumerate() {
            for c in 0..n {
                out[r * n + c] = (r0..=r1).map(|q| along_rows[q * n + c]).fold(f32::NEG_INFINITY, f32::max);
            }
        }
        out
    }
}

/// Push direction of orientation k: theta = k * 22.5 degrees.
pub fn push_theta(rotation: u32) -> f64 {
    rotation as f64 * std::f64::consts::TAU / crate::sim::ROTATIONS as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_centres_follow_the_convention() {
        let f = HeightmapFrame::new(224, 0.448);
        assert!((f.pixel_m() - 0.002).abs() < 1e-12);
        let (x, y) = f.pixel_center(0, 0);
        assert!((x + 0.223).abs() < 1e-12 && (y + 0.223).abs() < 1e-12);
        let (x, y) = f.pixel_center(223, 0);
        assert!((x + 0.223).abs() < 1e-12 && (y - 0.223).abs() < 1e-12, "row grows with y");
        let (u, v) = f.world_to_uv(0.0, 0.0);
        assert!((u - 111.5).abs() < 1e-9 && (v - 111.5).abs() < 1e-9);
    }

    #[test]
    fn conversions_round_trip_at_every_resolution() {
        for res in [16, 32, 64, 224] {
            let f = HeightmapFrame::new(res, 0.448);
            for (r, c) in [(0, 0), (res - 1, 3), (5, res - 1), (res / 2, res / 3)] {
                let (x, y) = f.pixel_center(r, c);
                assert_eq!(f.world_to_pixel(x, y), Some((r, c)));
                let (u, v) = f.world_to_uv(x, y);
                assert!((u - c as f64).abs() < 1e-9 && (v - r as f64).abs() < 1e-9);
                let (x2, y2) = f.uv_to_world(u, v);
                assert!((x - x2).abs() < 1e-12 && (y - y2).abs() < 1e-12);
            }
            assert_eq!(f.world_to_pixel(0.2241, 0.0), None);
            assert!((f.from_paper_px(224.0) - res as f64).abs() < 1e-9);
        }
    }

    #[test]
    fn centre_ranges_cover_the_table() {
        let f = HeightmapFrame::new(224, 0.448);
        assert_eq!(f.centers_within(-0.168, 0.168), Some((28, 195)));
        let f = HeightmapFrame::new(64, 0.448);
        assert_eq!(f.centers_within(-0.168, 0.168), Some((8, 55)));
        assert_eq!(f.centers_within(0.3, 0.4), None);
    }

    #[test]
    fn theta_of_rotations() {
        assert_eq!(push_theta(0), 0.0);
        assert!((push_theta(4) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn window_maxima_match_the_per_pixel_window() {
        for (resolution, window) in [(64usize, 0.01f64), (224, 0.01), (32, 0.0), (16, 0.2)] {
            let f = HeightmapFrame::new(resolution, 0.448);
            let map: Vec<f32> = (0..resolution * resolution).map(|i| ((i * 7919) % 997) as f32).collect();
            let whole = f.window_maxima(&map, window);
            for row in 0..resolution {
                for col in 0..resolution {
                    assert_eq!(whole[row * resolution + col], f.window_max_at(&map, row, col, window), "res {resolution} ({row}, {col})");
                }
            }
        }
    }
}
