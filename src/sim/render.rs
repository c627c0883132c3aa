//! Heightmap rendering: the static background (floor, table) is computed once, and each block's
//! convex parts are rasterized exactly over their own footprint from their half-space form.
//!
//! For a vertical line through pixel centre (x, y), a convex part n_i . p <= d_i spans
//! z <= (d_i - n_i,xy . (x, y)) / n_i,z for upward faces and z >= ... for downward ones; the line
//! meets the part when the lowest upper bound is above the highest lower bound and every vertical
//! face admits (x, y). The top surface is that lowest upper bound: what a downward ray would hit.

use crate::config::WorldConfig;
use crate::sim::frame::HeightmapFrame;
use crate::sim::shapes::{ConvexPart, Plane};

/// A rigid pose in f64: rotation matrix (row-major) and translation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidPose {
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
    /// The same rotation as a unit quaternion (x, y, z, w).
    pub quaternion: [f64; 4],
}

impl RigidPose {
    pub fn identity() -> Self {
        Self {
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
            quaternion: [0.0, 0.0, 0.0, 1.0],
        }
    }

    /// From a unit quaternion (x, y, z, w) and a translation.
    pub fn from_quaternion(q: [f64; 4], t: [f64; 3]) -> Self {
        let [x, y, z, w] = q;
        let rotation = [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
            [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
            [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
        ];
        Self {
            rotation,
            translation: t,
            quaternion: q,
        }
    }

    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        let t = &self.translation;
        [
            r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + t[0],
            r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + t[1],
            r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + t[2],
        ]
    }

    fn rotate(&self, v: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        [
            r[0][0] * v[0] + r[0][1] * v[1] + r[0][2] * v[2],
            r[1][0] * v[0] + r[1][1] * v[1] + r[1][2] * v[2],
            r[2][0] * v[0] + r[2][1] * v[1] + r[2][2] * v[2],
        ]
    }
}

/// Faces this close to vertical are treated as vertical (constraints on (x, y) alone).
const VERTICAL_EPS: f64 = 1e-9;
/// Tolerance on vertical-face tests, metres: a pixel centre exactly on a vertical face counts.
const INSIDE_EPS: f64 = 1e-12;

/// The background heightmap: floor (z = 0) and the table top at every pixel whose centre lies on it.
pub fn background(frame: &HeightmapFrame, world: &WorldConfig) -> Vec<f32> {
    let n = frame.resolution;
    let mut map = vec![0.0f32; n * n];
    let half = world.table_side_m / 2.0;
    if let Some((first, last)) = frame.centers_within(-half, half) {
        for row in first..=last {
            for col in first..=last {
                map[row * n + col] = world.table_height_m as f32;
            }
        }
    }
    map
}

/// Raises `map` to the top surface of one convex part placed at `pose`, over its footprint.
pub fn rasterize_part(map: &mut [f32], frame: &HeightmapFrame, part: &ConvexPart, pose: &RigidPose) {
    let n = frame.resolution;
    let (mut lo_x, mut hi_x, mut lo_y, mut hi_y) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for v in &part.vertices {
        let w = pose.apply(*v);
        lo_x = lo_x.min(w[0]);
        hi_x = hi_x.max(w[0]);
        lo_y = lo_y.min(w[1]);
        hi_y = hi_y.max(w[1]);
    }
    let (Some((col0, col1)), Some((row0, row1))) =
        (frame.centers_within(lo_x, hi_x), frame.centers_within(lo_y, hi_y))
    else {
        return;
    };
    // Planes in the world frame, split by orientation.
    let mut upper: Vec<Plane> = Vec::with_capacity(part.planes.len());
    let mut lower: Vec<Plane> = Vec::new();
    let mut vertical: Vec<Plane> = Vec::new();
    for plane in &part.planes {
        let normal = pose.rotate(plane.normal);
        let offset = plane.offset
            + normal[0] * pose.translation[0]
            + normal[1] * pose.translation[1]
            + normal[2] * pose.translation[2];
        let world_plane = Plane { normal, offset };
        if normal[2] > VERTICAL_EPS {
            upper.push(world_plane);
        } else if normal[2] < -VERTICAL_EPS {
            lower.push(world_plane);
        } else {
            vertical.push(world_plane);
        }
    }
    for row in row0..=row1 {
        for col in col0..=col1 {
            let (x, y) = frame.pixel_center(row, col);
            if vertical
                .iter()
                .any(|p| p.normal[0] * x + p.normal[1] * y > p.offset + INSIDE_EPS)
            {
                continue;
            }
            let mut top = f64::INFINITY;
            for p in &upper {
                top = top.min((p.offset - p.normal[0] * x - p.normal[1] * y) / p.normal[2]);
            }
            let mut bottom = f64::NEG_INFINITY;
            for p in &lower {
                bottom = bottom.max((p.offset - p.normal[0] * x - p.normal[1] * y) / p.normal[2]);
            }
            if top.is_finite() && top >= bottom {
                let cell = &mut map[row * n + col];
                *cell = cell.max(top as f32);
            }
        }
    }
}

/// HM2: HM1 with every pixel whose centre lies in the box footprint set to the box height.
pub fn paint_box(map: &mut [f32], frame: &HeightmapFrame, footprint: [f64; 4], height: f32) {
    let n = frame.resolution;
    let [x0, x1, y0, y1] = footprint;
    if let (Some((c0, c1)), Some((r0, r1))) = (frame.centers_within(x0, x1), frame.centers_within(y0, y1)) {
        for row in r0..=r1 {
            for col in c0..=c1 {
                map[row * n + col] = height;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::shapes::block_set;

    fn yaw(angle: f64, t: [f64; 3]) -> RigidPose {
        let (s, c) = (angle / 2.0).sin_cos();
        RigidPose::from_quaternion([0.0, 0.0, s, c], t)
    }

    #[test]
    fn a_cube_renders_its_analytic_footprint_and_height() {
        let world = WorldConfig::default();
        let frame = HeightmapFrame::new(224, world.workspace_side_m);
        let cube = &block_set()[4];
        let mut map = background(&frame, &world);
        let pose = yaw(0.0, [0.0101, -0.0203, 0.2 + 0.025]);
        for part in &cube.parts {
            rasterize_part(&mut map, &frame, part, &pose);
        }
        let mut on_block = 0;
        for row in 0..224 {
            for col in 0..224 {
                let (x, y) = frame.pixel_center(row, col);
                let inside = (x - 0.0101).abs() <= 0.025 && (y + 0.0203).abs() <= 0.025;
                let h = map[row * 224 + col];
                if inside {
                    on_block += 1;
                    assert!((h - 0.25).abs() < 1e-6, "pixel ({row}, {col}) = {h}");
                } else {
                    let expected = if x.abs() <= 0.168 && y.abs() <= 0.168 { 0.2 } else { 0.0 };
                    assert!((h - expected).abs() < 1e-7, "pixel ({row}, {col}) = {h}");
                }
            }
        }
        assert_eq!(on_block, 25 * 25, "a 5 cm cube covers 25 x 25 pixels of 2 mm");
    }

    #[test]
    fn a_rotated_prism_has_its_ridge_on_top() {
        let world = WorldConfig::default();
        let frame = HeightmapFrame::new(224, world.workspace_side_m);
        let prism = &block_set()[0];
        let mut map = background(&frame, &world);
        let pose = yaw(std::f64::consts::FRAC_PI_2, [0.0, 0.0, 0.2 + 0.0245]);
        rasterize_part(&mut map, &frame, &prism.parts[0], &pose);
        // Rotated by 90 degrees the triangle's base runs along y: the height falls linearly with |y|.
        for (r, c) in [(111, 111), (105, 112), (120, 100)] {
            let (x, y) = frame.pixel_center(r, c);
            let expected = if x.abs() <= 0.025 && y.abs() <= 0.0465 {
                0.2 + 0.049 * (1.0 - y.abs() / 0.0465)
            } else {
                0.2
            };
            assert!((map[r * 224 + c] as f64 - expected).abs() < 1e-6);
        }
    }

    #[test]
    fn the_box_footprint_is_painted() {
        let world = WorldConfig::default();
        let frame = HeightmapFrame::new(64, world.workspace_side_m);
        let mut map = background(&frame, &world);
        paint_box(&mut map, &frame, [0.168, 0.33, -0.08, 0.08], 0.1);
        let (r, c) = frame.world_to_pixel(0.2, 0.0).unwrap();
        assert_eq!(map[r * 64 + c], 0.1);
        let (r, c) = frame.world_to_pixel(0.2, 0.1).unwrap();
        assert_eq!(map[r * 64 + c], 0.0);
    }
}
