//! The physical tabletop in rapier3d: floor, table, the open box on one side, the dropped blocks
//! and the kinematic fingertip; scenario start (drop with re-drop), the push primitive, settling
//! and the outcome of each push.

use rand::Rng;
use rapier3d::prelude::*;

use crate::config::{SimulationConfig, WorldConfig};
use crate::error::{Error, Result};
use crate::sim::frame::{push_theta, HeightmapFrame};
use crate::sim::render::{self, RigidPose};
use crate::sim::shapes::BlockShape;
use crate::sim::Action;

/// Where the pusher waits between pushes: far above the scene, out of every contact.
const PARKING: [f32; 3] = [0.0, 0.0, 2.0];
/// Drops of one block that may fail (leave the table) before the scenario is declared impossible.
const MAX_DROP_ATTEMPTS: usize = 200;
/// Simulated time the fingertip takes to lift away after a stroke.
const LIFT_SECONDS: f64 = 0.1;
const LIFT_HEIGHT_M: f64 = 0.1;
/// Seconds a block must stay still before rapier puts it to sleep.
const SLEEP_AFTER_S: f32 = 0.25;
/// Extra clearance in the untouched-push test, well above rapier's contact prediction distance.
pub(crate) const CONTACT_MARGIN_M: f64 = 0.01;

/// The table side a box touches: +x, +y, -x, -y.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TableSide {
    PlusX = 0,
    PlusY = 1,
    MinusX = 2,
    MinusY = 3,
}

impl TableSide {
    pub fn from_index(i: u32) -> Self {
        match i % 4 {
            0 => TableSide::PlusX,
            1 => TableSide::PlusY,
            2 => TableSide::MinusX,
            _ => TableSide::MinusY,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            TableSide::PlusX => "+x",
            TableSide::PlusY => "+y",
            TableSide::MinusX => "-x",
            TableSide::MinusY => "-y",
        }
    }

    /// Outward normal of the side in the table plane.
    fn normal(&self) -> (f64, f64) {
        match self {
            TableSide::PlusX => (1.0, 0.0),
            TableSide::PlusY => (0.0, 1.0),
            TableSide::MinusX => (-1.0, 0.0),
            TableSide::MinusY => (0.0, -1.0),
        }
    }

    /// The world axis the offset runs along (+y for the x sides, +x for the y sides).
    fn along(&self) -> (f64, f64) {
        match self {
            TableSide::PlusX | TableSide::MinusX => (0.0, 1.0),
            TableSide::PlusY | TableSide::MinusY => (1.0, 0.0),
        }
    }
}

/// The box of one scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxPlacement {
    pub side: TableSide,
    /// Coordinate of the box centre along the side's axis, metres.
    pub offset_m: f64,
    pub inner_width_m: f64,
    pub inner_depth_m: f64,
    pub wall_thickness_m: f64,
    pub wall_height_m: f64,
    table_half_m: f64,
}

impl BoxPlacement {
    /// Draws the side, offset (and width when a range is configured) uniformly.
    pub fn draw(world: &WorldConfig, rng: &mut impl Rng) -> Self {
        let side = TableSide::from_index(rng.random_range(0..4));
        let inner_width_m = match world.box_inner_width_range_m {
            Some([lo, hi]) if hi > lo => rng.random_range(lo..=hi),
            Some([lo, _]) => lo,
            None => world.box_inner_width_m,
        };
        let half = world.table_side_m / 2.0;
        let max_offset = (half - inner_width_m / 2.0 - world.box_wall_thickness_m).max(0.0);
        let offset_m = if max_offset > 0.0 {
            rng.random_range(-max_offset..=max_offset)
        } else {
            0.0
        };
        Self::new(world, side, offset_m, inner_width_m)
    }

    pub fn new(world: &WorldConfig, side: TableSide, offset_m: f64, inner_width_m: f64) -> Self {
        Self {
            side,
            offset_m,
            inner_width_m,
            inner_depth_m: world.box_inner_depth_m,
            wall_thickness_m: world.box_wall_thickness_m,
            wall_height_m: world.box_wall_height_m,
            table_half_m: world.table_side_m / 2.0,
        }
    }

    /// The placement whose p_box is `p_box_m` (the inverse of `p_box_m`): what the experience
    /// tables' box_u, box_v, box_side and box_width_m describe.
    pub fn from_p_box(world: &WorldConfig, side: TableSide, p_box_m: (f64, f64), inner_width_m: f64) -> Self {
        let (ax, ay) = side.along();
        Self::new(world, side, p_box_m.0 * ax + p_box_m.1 * ay, inner_width_m)
    }

    /// A world point from (outward distance from the table centre, coordinate along the side).
    fn to_world(&self, outward: f64, along: f64) -> (f64, f64) {
        let (nx, ny) = self.side.normal();
        let (ax, ay) = self.side.along();
        (nx * outward + ax * along, ny * outward + ay * along)
    }

    /// An axis-aligned world rectangle [x0, x1, y0, y1] from ranges in (outward, along).
    fn rect(&self, outward: (f64, f64), along: (f64, f64)) -> [f64; 4] {
        let (xa, ya) = self.to_world(outward.0, along.0);
        let (xb, yb) = self.to_world(outward.1, along.1);
        [xa.min(xb), xa.max(xb), ya.min(yb), ya.max(yb)]
    }

    /// p_box in metres: the midpoint of the box side that touches the table.
    pub fn p_box_m(&self) -> (f64, f64) {
        self.to_world(self.table_half_m, self.offset_m)
    }

    /// The inner volume's footprint [x0, x1, y0, y1].
    pub fn inner_rect(&self) -> [f64; 4] {
        let t = self.wall_thickness_m;
        let o0 = self.table_half_m + t;
        let w = self.inner_width_m / 2.0;
        self.rect((o0, o0 + self.inner_depth_m), (self.offset_m - w, self.offset_m + w))
    }

    /// The outer footprint including the walls [x0, x1, y0, y1]: what HM2 paints.
    pub fn footprint(&self) -> [f64; 4] {
        let t = self.wall_thickness_m;
        let o0 = self.table_half_m;
        let w = self.inner_width_m / 2.0 + t;
        self.rect(
            (o0, o0 + 2.0 * t + self.inner_depth_m),
            (self.offset_m - w, self.offset_m + w),
        )
    }

    /// The four walls as world rectangles.
    pub fn walls(&self) -> [[f64; 4]; 4] {
        let t = self.wall_thickness_m;
        let o0 = self.table_half_m;
        let o_in = o0 + t;
        let o_far = o_in + self.inner_depth_m;
        let w = self.inner_width_m / 2.0;
        let (a0, a1) = (self.offset_m - w, self.offset_m + w);
        [
            self.rect((o0, o_in), (a0 - t, a1 + t)),
            self.rect((o_far, o_far + t), (a0 - t, a1 + t)),
            self.rect((o_in, o_far), (a0 - t, a0)),
            self.rect((o_in, o_far), (a1, a1 + t)),
        ]
    }

    pub fn contains(&self, x: f64, y: f64, z: f64) -> bool {
        let [x0, x1, y0, y1] = self.inner_rect();
        x >= x0 && x <= x1 && y >= y0 && y <= y1 && z < self.wall_height_m
    }
}

/// Where a block is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BlockPlace {
    Table,
    Box,
    Floor,
}

/// One block of the scenario.
#[derive(Debug, Clone)]
pub struct Block {
    /// Slot index: frame `obj_<slot>`.
    pub slot: usize,
    pub shape: usize,
    pub place: BlockPlace,
    handle: Option<RigidBodyHandle>,
    /// Centre of mass when it was last observed (kept after removal).
    pub last_com: [f64; 3],
}

/// Where a push goes: direction, fingertip centre at the start and end of the stroke (metres),
/// and the fingertip's bottom height.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PushPlan {
    pub theta: f64,
    pub start: [f64; 3],
    pub end: [f64; 3],
    pub fingertip_bottom_z: f64,
}

/// What one push did.
#[derive(Debug, Clone)]
pub struct PushReport {
    pub new_in_box: u32,
    pub new_on_floor: u32,
    pub settle_seconds: f64,
    pub settled: bool,
    /// Slots counted (and removed) by this push.
    pub removed: Vec<(usize, BlockPlace)>,
}

/// One sample of every moving frame, for `/tf`.
#[derive(Debug, Clone)]
pub struct PoseSample {
    pub time_ns: u64,
    /// (slot, pose) of every block still in play.
    pub blocks: Vec<(usize, RigidPose)>,
    pub pusher: RigidPose,
}

pub struct World {
    pub world: WorldConfig,
    pub sim: SimulationConfig,
    pub frame: HeightmapFrame,
    pub box_placement: BoxPlacement,
    pub blocks: Vec<Block>,
    shapes: Vec<BlockShape>,
    physics: PhysicsWorld,
    pusher: RigidBodyHandle,
    background: Vec<f32>,
    steps: u64,
    tf_every: u64,
}

fn to_vec(p: [f64; 3]) -> Vector {
    Vector::new(p[0] as f32, p[1] as f32, p[2] as f32)
}

fn pose_of(body: &RigidBody) -> RigidPose {
    let p = body.position();
    let q = p.rotation;
    let t = p.translation;
    RigidPose::from_quaternion(
        [q.x as f64, q.y as f64, q.z as f64, q.w as f64],
        [t.x as f64, t.y as f64, t.z as f64],
    )
}

impl World {
    /// An empty scene (floor, table, box, parked pusher) for one scenario.
    pub fn new(world: &WorldConfig, sim: &SimulationConfig, box_placement: BoxPlacement) -> Self {
        let frame = HeightmapFrame::of_world(world);
        let mut physics = PhysicsWorld::new();
        physics.gravity = Vector::new(0.0, 0.0, -9.81);
        let params = &mut physics.integration_parameters;
        params.dt = 1.0 / sim.physics_rate_hz as f32;
        params.num_solver_iterations = sim.solver_iterations as usize;
        // Tolerances scale with the typical object size: our blocks are about 5 cm.
        params.length_unit = 0.1;
        let friction = world.block_friction as f32;
        physics.insert(
            RigidBodyBuilder::fixed().translation(Vector::new(0.0, 0.0, -0.05)),
            ColliderBuilder::cuboid(2.0, 2.0, 0.05).friction(friction),
        );
        let half = world.table_side_m / 2.0;
        let table_h = world.table_height_m;
        physics.insert(
            RigidBodyBuilder::fixed().translation(Vector::new(0.0, 0.0, (table_h / 2.0) as f32)),
            ColliderBuilder::cuboid(half as f32, half as f32, (table_h / 2.0) as f32).friction(friction),
        );
        let wall_h = box_placement.wall_height_m;
        for [x0, x1, y0, y1] in box_placement.walls() {
            physics.insert(
                RigidBodyBuilder::fixed().translation(to_vec([
                    (x0 + x1) / 2.0,
                    (y0 + y1) / 2.0,
                    wall_h / 2.0,
                ])),
                ColliderBuilder::cuboid(
                    ((x1 - x0) / 2.0) as f32,
                    ((y1 - y0) / 2.0) as f32,
                    (wall_h / 2.0) as f32,
                )
                .friction(friction),
            );
        }
        let [px, py, pz] = world.pusher_size_m;
        let (pusher, _) = physics.insert(
            RigidBodyBuilder::kinematic_position_based().translation(Vector::from_array(PARKING)),
            ColliderBuilder::cuboid((px / 2.0) as f32, (py / 2.0) as f32, (pz / 2.0) as f32)
                .friction(friction),
        );
        let tf_every = (sim.physics_rate_hz / sim.tf_rate_hz).max(1) as u64;
        Self {
            background: render::background(&frame, world),
            world: world.clone(),
            sim: sim.clone(),
            frame,
            box_placement,
            blocks: Vec::new(),
            shapes: crate::sim::shapes::block_set(),
            physics,
            pusher,
            steps: 0,
            tf_every,
        }
    }

    pub fn shapes(&self) -> &[BlockShape] {
        &self.shapes
    }

    /// Simulated time since the scenario started, nanoseconds.
    pub fn time_ns(&self) -> u64 {
        (self.steps as u128 * 1_000_000_000u128 / self.sim.physics_rate_hz as u128) as u64
    }

    /// An exact copy of the world in its current state, to try pushes from (counterfactual
    /// probes, the greedy oracle) without touching this one. Every piece of rapier's state is
    /// copied (bodies, colliders, contact manifolds with their warm-start impulses, islands,
    /// broad phase, CCD); the pipelines hold only scratch buffers and start fresh. A push on the
    /// copy gives the bits the same push gives here (a test checks it).
    pub fn snapshot(&self) -> World {
        let physics = &self.physics;
        World {
            world: self.world.clone(),
            sim: self.sim.clone(),
            frame: self.frame,
            box_placement: self.box_placement,
            blocks: self.blocks.clone(),
            shapes: self.shapes.clone(),
            physics: PhysicsWorld {
                gravity: physics.gravity,
                integration_parameters: physics.integration_parameters,
                physics_pipeline: PhysicsPipeline::new(),
                collision_pipeline: CollisionPipeline::new(),
                islands: physics.islands.clone(),
                broad_phase: physics.broad_phase.clone(),
                narrow_phase: physics.narrow_phase.clone(),
                bodies: physics.bodies.clone(),
                colliders: physics.colliders.clone(),
                impulse_joints: physics.impulse_joints.clone(),
                multibody_joints: physics.multibody_joints.clone(),
                soft_bodies: physics.soft_bodies.clone(),
                ccd_solver: physics.ccd_solver.clone(),
            },
            pusher: self.pusher,
            background: self.background.clone(),
            steps: self.steps,
            tf_every: self.tf_every,
        }
    }

    fn step(&mut self) {
        self.physics.step();
        self.steps += 1;
    }

    fn settle_steps(&self) -> usize {
        (self.sim.settle_max_s * self.sim.physics_rate_hz as f64).round() as usize
    }

    /// The scene has settled when every block in play sleeps or has dropped below the box rim:
    /// such a block is in the box or on the floor for good (the walls keep it from crossing), so
    /// its rolling on the floor need not be waited for.
    pub(crate) fn all_blocks_asleep(&self) -> bool {
        let rim = self.world.box_wall_height_m as f32;
        self.blocks.iter().filter_map(|b| b.handle).all(|h| {
            let body = &self.physics.bodies[h];
            body.is_sleeping() || body.center_of_mass().z < rim
        })
    }

    /// Steps until every block in play sleeps or the settle cap; returns (seconds, settled).
    fn settle(&mut self, mut sample: impl FnMut(&World)) -> (f64, bool) {
        let start = self.steps;
        let mut settled = self.all_blocks_asleep();
        for _ in 0..self.settle_steps() {
            if settled {
                break;
            }
            self.step();
            if self.steps % self.tf_every == 0 {
                sample(self);
            }
            settled = self.all_blocks_asleep();
        }
        let seconds = (self.steps - start) as f64 / self.sim.physics_rate_hz as f64;
        if !settled && tracing::enabled!(tracing::Level::DEBUG) {
            for b in &self.blocks {
                let Some(h) = b.handle else { continue };
                let body = &self.physics.bodies[h];
                if !body.is_sleeping() {
                    tracing::debug!(
                        "settle cap: {} ({}) awake at z {:.3}, |v| {:.4} m/s, |w| {:.3} rad/s",
                        b.slot,
                        crate::sim::shapes::SHAPE_NAMES[b.shape],
                        body.center_of_mass().z,
                        body.linvel().length(),
                        body.angvel().length()
                    );
                }
            }
        }
        (seconds, settled)
    }

    fn com(&self, handle: RigidBodyHandle) -> [f64; 3] {
        let c = self.physics.bodies[handle].center_of_mass();
        [c.x as f64, c.y as f64, c.z as f64]
    }

    fn on_table(&self, com: [f64; 3]) -> bool {
        let half = self.world.table_side_m / 2.0;
        com[2] >= self.world.table_height_m - self.world.floor_drop_m
            && com[0].abs() <= half
            && com[1].abs() <= half
    }

    fn insert_block(&mut self, shape: usize, pose: Pose) -> RigidBodyHandle {
        let w = &self.world;
        let body = RigidBodyBuilder::dynamic()
            .pose(pose)
            .angular_damping(w.block_angular_damping as f32)
            .linear_damping(w.block_linear_damping as f32)
            .ccd_enabled(true)
            .build();
        let collider = self.shapes[shape]
            .collider()
            .density(w.block_density_kg_m3 as f32)
            .friction(w.block_friction as f32)
            .restitution(0.0);
        let (handle, _) = self.physics.insert(body, collider);
        // Half a second of stillness (rapier's default) makes every settle phase that long;
        // a quarter second is still far above the blocks' rocking period.
        self.physics.bodies[handle].activation_mut().time_until_sleep = SLEEP_AFTER_S;
        handle
    }

    /// Drops the scenario's blocks one at a time from above the table, each left to settle; a
    /// block that leaves the table (or is knocked off by a later drop) is dropped again, so the
    /// scenario starts with exactly `shapes.len()` blocks on the table.
    pub fn drop_blocks(&mut self, shapes: &[usize], rng: &mut impl Rng) -> Result<u32> {
        let margin = self.world.table_side_m / 2.0 - self.world.drop_margin_m;
        let drop_z = self.world.table_height_m + self.world.drop_height_m;
        let mut pending: Vec<usize> = (0..shapes.len()).rev().collect();
        for (slot, &shape) in shapes.iter().enumerate() {
            self.blocks.push(Block {
                slot,
                shape,
                place: BlockPlace::Table,
                handle: None,
                last_com: [0.0; 3],
            });
        }
        let mut redrops = 0u32;
        let mut attempts = 0usize;
        while let Some(slot) = pending.pop() {
            attempts += 1;
            if attempts > MAX_DROP_ATTEMPTS * shapes.len() {
                return Err(Error::Invalid(format!(
                    "could not place {} blocks on the table after {attempts} drops; check world.drop_margin_m and the table size",
                    shapes.len()
                )));
            }
            let x = rng.random_range(-margin..=margin);
            let y = rng.random_range(-margin..=margin);
            let rotation = random_rotation(rng);
            let pose = Pose::from_parts(to_vec([x, y, drop_z]), rotation);
            let handle = self.insert_block(self.blocks[slot].shape, pose);
            self.blocks[slot].handle = Some(handle);
            self.settle(|_| {});
            // Any block that left the table (the new one or one it knocked off) goes again.
            let fallen: Vec<usize> = self
                .blocks
                .iter()
                .filter(|b| b.handle.is_some_and(|h| !self.on_table(self.com(h))))
                .map(|b| b.slot)
                .collect();
            for slot in fallen {
                if let Some(h) = self.blocks[slot].handle.take() {
                    self.physics.remove_body_with_colliders(h, true);
                }
                pending.push(slot);
                redrops += 1;
            }
        }
        for i in 0..self.blocks.len() {
            if let Some(h) = self.blocks[i].handle {
                self.blocks[i].last_com = self.com(h);
            }
        }
        Ok(redrops)
    }

    /// HM1: floor, table and the blocks in play, heights in metres, row-major.
    pub fn render_hm1(&self, map: &mut Vec<f32>) {
        map.clear();
        map.extend_from_slice(&self.background);
        for block in &self.blocks {
            let Some(h) = block.handle else { continue };
            let pose = pose_of(&self.physics.bodies[h]);
            for part in &self.shapes[block.shape].parts {
                render::rasterize_part(map, &self.frame, part, &pose);
            }
        }
    }

    /// HM1 by one vertical ray cast per pixel against the block colliders: the slow approach the
    /// rasterizer replaces, kept as the benchmark baseline. (parry 0.31's ray cast against convex
    /// polyhedra reports some false hits beside vertical faces, so it is not the correctness oracle;
    /// the tests use an exact triangle-mesh intersection instead.)
    pub fn render_hm1_raycast(&self, map: &mut Vec<f32>) {
        map.clear();
        map.extend_from_slice(&self.background);
        let n = self.frame.resolution;
        let top = 0.6f32;
        for row in 0..n {
            for col in 0..n {
                let (x, y) = self.frame.pixel_center(row, col);
                let ray = Ray::new(Vector::new(x as f32, y as f32, top), Vector::new(0.0, 0.0, -1.0));
                if let Some((_, toi)) = self.physics.cast_ray(&ray, top, true, QueryFilter::only_dynamic()) {
                    let cell = &mut map[row * n + col];
                    *cell = cell.max(top - toi);
                }
            }
        }
    }

    /// HM2 from HM1: the box footprint painted at the configured height.
    pub fn hm2_from_hm1(&self, hm1: &[f32]) -> Vec<f32> {
        let mut map = hm1.to_vec();
        render::paint_box(
            &mut map,
            &self.frame,
            self.box_placement.footprint(),
            self.world.hm2_box_height_m as f32,
        );
        map
    }

    pub fn blocks_on_table(&self) -> usize {
        self.blocks.iter().filter(|b| b.place == BlockPlace::Table).count()
    }

    /// The current pose of every frame that moves.
    pub fn sample_poses(&self) -> PoseSample {
        PoseSample {
            time_ns: self.time_ns(),
            blocks: self
                .blocks
                .iter()
                .filter_map(|b| b.handle.map(|h| (b.slot, pose_of(&self.physics.bodies[h]))))
                .collect(),
            pusher: pose_of(&self.physics.bodies[self.pusher]),
        }
    }

    /// The fingertip's bottom height for a push from pixel (row, col): the highest heightmap value
    /// within the height window around the pixel centre, plus the clearance.
    pub fn fingertip_bottom(&self, hm1: &[f32], row: usize, col: usize) -> f64 {
        self.frame.window_max_at(hm1, row, col, self.world.push_height_window_m) as f64 + self.world.push_clearance_m
    }

    /// The geometry of a push from HM1: direction, stroke start and end, fingertip height.
    pub fn plan_push(&self, action: Action, hm1: &[f32]) -> PushPlan {
        let theta = push_theta(action.rotation);
        let (dx, dy) = (libm::cos(theta), libm::sin(theta));
        let (x, y) = self.frame.pixel_center(action.row as usize, action.col as usize);
        let bottom = self.fingertip_bottom(hm1, action.row as usize, action.col as usize);
        let z = bottom + self.world.pusher_size_m[2] / 2.0;
        let length = self.world.push_length_m;
        PushPlan {
            theta,
            start: [x, y, z],
            end: [x + dx * length, y + dy * length, z],
            fingertip_bottom_z: bottom,
        }
    }

    /// Performs one planned push: place the fingertip, stroke along theta with kinematic targets
    /// every step, lift away, settle, then count and remove the blocks that left the table.
    /// `sample` receives the poses at the `/tf` rate while anything moves.
    pub fn push(&mut self, plan: &PushPlan, mut sample: impl FnMut(PoseSample)) -> PushReport {
        let PushPlan { theta, start, end, .. } = *plan;
        let [x, y, z] = start;
        let (dx, dy) = (libm::cos(theta), libm::sin(theta));
        let length = self.world.push_length_m;
        let yaw = Rotation::from_rotation_z(theta as f32);
        let rate = self.sim.physics_rate_hz as f64;
        let stroke_steps = ((length / self.world.push_speed_m_s) * rate).round().max(1.0) as usize;
        let lift_steps = (LIFT_SECONDS * rate).round().max(1.0) as usize;
        let target = |i: usize| {
            if i <= stroke_steps {
                let f = i as f64 / stroke_steps as f64;
                [x + dx * length * f, y + dy * length * f, z]
            } else {
                let f = (i - stroke_steps) as f64 / lift_steps as f64;
                [end[0], end[1], z + LIFT_HEIGHT_M * f]
            }
        };
        let skip = self.sim.skip_untouched_pushes;
        self.physics.bodies[self.pusher].set_position(Pose::from_parts(to_vec(start), yaw), true);
        sample(self.sample_poses());
        let mut previous = start;
        let mut stepped = false;
        for i in 1..=stroke_steps + lift_steps {
            let next = target(i);
            if skip && self.all_blocks_asleep() && !self.fingertip_can_touch(previous, next) {
                // Every block sleeps and this step's fingertip sweep is clear of them all: the
                // solver would leave the scene as it is, so only the clock and the fingertip move.
                self.physics.bodies[self.pusher].set_position(Pose::from_parts(to_vec(next), yaw), false);
                self.steps += 1;
            } else {
                self.physics.bodies[self.pusher].set_next_kinematic_translation(to_vec(next));
                self.step();
                stepped = true;
            }
            previous = next;
            if self.steps % self.tf_every == 0 {
                sample(self.sample_poses());
            }
        }
        self.physics.bodies[self.pusher]
            .set_position(Pose::from_translation(Vector::from_array(PARKING)), true);
        let (settle_seconds, settled) = if stepped {
            self.settle(|w| sample(w.sample_poses()))
        } else {
            (0.0, true)
        };
        sample(self.sample_poses());

        let mut report = PushReport {
            new_in_box: 0,
            new_on_floor: 0,
            settle_seconds,
            settled,
            removed: Vec::new(),
        };
        for i in 0..self.blocks.len() {
            let Some(h) = self.blocks[i].handle else { continue };
            let com = self.com(h);
            self.blocks[i].last_com = com;
            let place = if self.box_placement.contains(com[0], com[1], com[2]) {
                BlockPlace::Box
            } else if com[2] < self.world.table_height_m - self.world.floor_drop_m {
                BlockPlace::Floor
            } else {
                BlockPlace::Table
            };
            if place != BlockPlace::Table {
                match place {
                    BlockPlace::Box => report.new_in_box += 1,
                    _ => report.new_on_floor += 1,
                }
                self.physics.remove_body_with_colliders(h, true);
                self.blocks[i].handle = None;
                self.blocks[i].place = place;
                report.removed.push((self.blocks[i].slot, place));
            }
        }
        report
    }

    /// Could the fingertip touch any block during this push (stroke and lift)? Conservative.
    pub fn push_can_touch(&self, plan: &PushPlan) -> bool {
        let lifted = [plan.end[0], plan.end[1], plan.end[2] + LIFT_HEIGHT_M];
        !self.all_blocks_asleep()
            || self.fingertip_can_touch(plan.start, plan.end)
            || self.fingertip_can_touch(plan.end, lifted)
    }

    /// Could the fingertip, moving from centre `a` to centre `b`, touch a block? Conservative:
    /// false only when the axis-aligned box it sweeps (any yaw, plus a contact margin) misses
    /// every block's bounding box.
    fn fingertip_can_touch(&self, a: [f64; 3], b: [f64; 3]) -> bool {
        let [px, py, pz] = self.world.pusher_size_m;
        let reach = (px * px + py * py).sqrt() / 2.0 + CONTACT_MARGIN_M;
        let half_z = pz / 2.0 + CONTACT_MARGIN_M;
        let lo = [a[0].min(b[0]) - reach, a[1].min(b[1]) - reach, a[2].min(b[2]) - half_z];
        let hi = [a[0].max(b[0]) + reach, a[1].max(b[1]) + reach, a[2].max(b[2]) + half_z];
        self.blocks.iter().filter_map(|b| b.handle).any(|h| {
            self.physics.bodies[h].colliders().iter().any(|&c| {
                let aabb = self.physics.colliders[c].compute_aabb();
                let (mins, maxs) = (aabb.mins, aabb.maxs);
                (mins.x as f64) <= hi[0]
                    && (maxs.x as f64) >= lo[0]
                    && (mins.y as f64) <= hi[1]
                    && (maxs.y as f64) >= lo[1]
                    && (mins.z as f64) <= hi[2]
                    && (maxs.z as f64) >= lo[2]
            })
        })
    }

    /// Places a block of `shape` at a given pose directly (tests and tools), returning its slot.
    pub fn place_block(&mut self, shape: usize, translation: [f64; 3], yaw: f64) -> usize {
        let pose = Pose::from_parts(to_vec(translation), Rotation::from_rotation_z(yaw as f32));
        let handle = self.insert_block(shape, pose);
        let slot = self.blocks.len();
        self.blocks.push(Block {
            slot,
            shape,
            place: BlockPlace::Table,
            handle: Some(handle),
            last_com: translation,
        });
        self.settle(|_| {});
        self.blocks[slot].last_com = self.com(handle);
        slot
    }

    /// Is any block still in play that is not resting on the table (for checks)?
    pub fn all_in_play_on_table(&self) -> bool {
        self.blocks
            .iter()
            .filter_map(|b| b.handle)
            .all(|h| self.on_table(self.com(h)))
    }
}

/// A uniformly distributed rotation (Shoemake's method).
fn random_rotation(rng: &mut impl Rng) -> Rotation {
    let u1: f32 = rng.random();
    let u2: f32 = rng.random::<f32>() * std::f32::consts::TAU;
    let u3: f32 = rng.random::<f32>() * std::f32::consts::TAU;
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    Rotation::from_xyzw(a * libm::sinf(u2), a * libm::cosf(u2), b * libm::sinf(u3), b * libm::cosf(u3)).normalize()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn test_world(side: TableSide) -> World {
        let world = WorldConfig::default();
        let sim = SimulationConfig::default();
        World::new(&world, &sim, BoxPlacement::new(&world, side, 0.0, world.box_inner_width_m))
    }

    /// Pushes from the pixel nearest (x, y) along orientation k.
    fn push_from(world: &mut World, x: f64, y: f64, rotation: u32) -> PushReport {
        let (row, col) = world.frame.world_to_pixel(x, y).unwrap();
        let mut hm = Vec::new();
        world.render_hm1(&mut hm);
        let plan = world.plan_push(
            Action {
                rotation,
                row: row as u32,
                col: col as u32,
            },
            &hm,
        );
        world.push(&plan, |_| {})
    }

    #[test]
    fn a_push_on_a_snapshot_gives_the_bits_of_the_same_push_on_the_world() {
        // A scenario mid-episode: five dropped blocks, two pushes into blocks already done
        // (contacts, sleeping islands and warm-start impulses all in play), then the same pushes
        // on the world and on its snapshot.
        let world_cfg = WorldConfig::default();
        let sim = SimulationConfig::default();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut world = World::new(&world_cfg, &sim, BoxPlacement::draw(&world_cfg, &mut rng));
        world.drop_blocks(&[0, 3, 4, 6, 7], &mut rng).unwrap();
        let mut hm = Vec::new();
        // A push that starts 4.5 cm behind block `i`'s centre along orientation k.
        let into_block = |world: &World, hm: &[f32], i: usize, rotation: u32| {
            let com = world.blocks[i].last_com;
            let theta = push_theta(rotation);
            let (row, col) = world.frame.world_to_pixel(com[0] - 0.045 * theta.cos(), com[1] - 0.045 * theta.sin()).unwrap();
            world.plan_push(Action { rotation, row: row as u32, col: col as u32 }, hm)
        };
        for (i, rotation) in [(0, 2), (1, 9)] {
            world.render_hm1(&mut hm);
            let plan = into_block(&world, &hm, i, rotation);
            world.push(&plan, |_| {});
        }
        let mut copy = world.snapshot();
        for (i, rotation) in [(2, 0), (3, 5)] {
            world.render_hm1(&mut hm);
            let before = hm.clone();
            let plan = into_block(&world, &hm, i, rotation);
            let mut samples = (Vec::new(), Vec::new());
            let report = world.push(&plan, |s| samples.0.push(format!("{s:?}")));
            let copy_report = copy.push(&plan, |s| samples.1.push(format!("{s:?}")));
            assert_eq!(format!("{report:?}"), format!("{copy_report:?}"));
            assert_eq!(samples.0, samples.1, "the pose samples differ");
            let (mut a, mut b) = (Vec::new(), Vec::new());
            world.render_hm1(&mut a);
            copy.render_hm1(&mut b);
            assert!(a != before, "push {i} changed nothing, so it tests nothing");
            assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "the heightmaps differ");
            assert_eq!((world.time_ns(), world.blocks_on_table()), (copy.time_ns(), copy.blocks_on_table()));
        }
    }

    #[test]
    fn a_push_moves_a_block_along_the_commanded_direction() {
        for rotation in [0, 4, 10, 13] {
            let mut world = test_world(TableSide::PlusX);
            let slot = world.place_block(4, [0.0, 0.0, 0.226], push_theta(rotation));
            let before = world.blocks[slot].last_com;
            let theta = push_theta(rotation);
            // Start 4.5 cm behind the cube's centre: the fingertip meets it after 1 cm.
            let report = push_from(&mut world, before[0] - 0.045 * theta.cos(), before[1] - 0.045 * theta.sin(), rotation);
            let after = world.blocks[slot].last_com;
            let (dx, dy) = (after[0] - before[0], after[1] - before[1]);
            let moved = (dx * dx + dy * dy).sqrt();
            let along = dx * theta.cos() + dy * theta.sin();
            assert!(moved > 0.06, "k={rotation}: the cube moved only {moved} m");
            assert!(along / moved > 0.97, "k={rotation}: moved ({dx}, {dy}), not along theta");
            assert_eq!(report.new_in_box + report.new_on_floor, 0);
            assert_eq!(world.blocks[slot].place, BlockPlace::Table);
        }
    }

    #[test]
    fn a_block_pushed_over_the_box_side_falls_into_the_box() {
        let mut world = test_world(TableSide::PlusX);
        let slot = world.place_block(4, [0.13, 0.0, 0.226], 0.0);
        let report = push_from(&mut world, 0.09, 0.0, 0);
        assert_eq!((report.new_in_box, report.new_on_floor), (1, 0));
        assert_eq!(world.blocks[slot].place, BlockPlace::Box);
        assert_eq!(world.blocks_on_table(), 0);
        assert_eq!(report.removed, vec![(slot, BlockPlace::Box)]);
    }

    #[test]
    fn a_block_pushed_off_another_side_lands_on_the_floor() {
        let mut world = test_world(TableSide::PlusX);
        let slot = world.place_block(4, [0.0, -0.13, 0.226], 0.0);
        // k = 12: theta = 270 degrees, toward -y.
        let report = push_from(&mut world, 0.0, -0.09, 12);
        assert_eq!((report.new_in_box, report.new_on_floor), (0, 1));
        assert_eq!(world.blocks[slot].place, BlockPlace::Floor);
    }

    #[test]
    fn blocks_left_alone_stay_where_they_are() {
        for shape in 0..crate::sim::shapes::SHAPE_COUNT {
            let mut world = test_world(TableSide::MinusY);
            let slot = world.place_block(shape, [0.0, 0.0, 0.28], 0.4);
            let before = world.blocks[slot].last_com;
            // A push in the far corner of the floor band touches nothing.
            let report = push_from(&mut world, 0.21, 0.21, 8);
            let after = world.blocks[slot].last_com;
            let drift = ((after[0] - before[0]).powi(2) + (after[1] - before[1]).powi(2)).sqrt();
            assert!(drift < 5e-4, "shape {shape} drifted {drift} m while nothing touched it");
            assert!(report.settled, "shape {shape} did not come to rest");
        }
    }

    /// Highest intersection of the vertical line through (x, y) with a triangle mesh
    /// (Moller-Trumbore in f64): an oracle independent of the rasterizer's half-space form.
    fn mesh_top(vertices: &[[f64; 3]], triangles: &[[u32; 3]], x: f64, y: f64) -> Option<f64> {
        let mut top: Option<f64> = None;
        for t in triangles {
            let [a, b, c] = [vertices[t[0] as usize], vertices[t[1] as usize], vertices[t[2] as usize]];
            // Barycentric coordinates of (x, y) in the triangle's projection onto the plane.
            let det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]);
            if det.abs() < 1e-14 {
                continue;
            }
            let u = ((x - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (y - a[1])) / det;
            let v = ((b[0] - a[0]) * (y - a[1]) - (x - a[0]) * (b[1] - a[1])) / det;
            if u < -1e-12 || v < -1e-12 || u + v > 1.0 + 1e-12 {
                continue;
            }
            let z = a[2] + u * (b[2] - a[2]) + v * (c[2] - a[2]);
            top = Some(top.map_or(z, |t: f64| t.max(z)));
        }
        top
    }

    #[test]
    fn rasterized_heightmaps_match_a_triangle_mesh_oracle() {
        let world_cfg = WorldConfig::default();
        let sim = SimulationConfig::default();
        for seed in 0..4u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let placement = BoxPlacement::draw(&world_cfg, &mut rng);
            let mut world = World::new(&world_cfg, &sim, placement);
            let shapes: Vec<usize> = (0..5).map(|_| rng.random_range(0..8)).collect();
            world.drop_blocks(&shapes, &mut rng).unwrap();
            let mut raster = Vec::new();
            world.render_hm1(&mut raster);
            let mut oracle = world.background.clone();
            let n = world.frame.resolution;
            for block in &world.blocks {
                let pose = pose_of(&world.physics.bodies[block.handle.unwrap()]);
                for part in &world.shapes[block.shape].parts {
                    let vertices: Vec<[f64; 3]> = part.vertices.iter().map(|v| pose.apply(*v)).collect();
                    for row in 0..n {
                        for col in 0..n {
                            let (x, y) = world.frame.pixel_center(row, col);
                            if let Some(z) = mesh_top(&vertices, &part.triangles, x, y) {
                                let cell = &mut oracle[row * n + col];
                                *cell = cell.max(z as f32);
                            }
                        }
                    }
                }
            }
            let worst = raster.iter().zip(&oracle).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(worst < 2e-5, "seed {seed}: rasterizer and mesh oracle differ by {worst} m");
            let on_blocks = raster.iter().filter(|&&h| h > 0.201).count();
            assert!(on_blocks > 500, "seed {seed}: only {on_blocks} block pixels");
        }
    }

    #[test]
    fn every_scenario_starts_with_all_blocks_on_the_table() {
        let world_cfg = WorldConfig::default();
        let sim = SimulationConfig::default();
        for seed in 0..6u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let placement = BoxPlacement::draw(&world_cfg, &mut rng);
            let mut world = World::new(&world_cfg, &sim, placement);
            let shapes: Vec<usize> = (0..5).map(|_| rng.random_range(0..8)).collect();
            world.drop_blocks(&shapes, &mut rng).unwrap();
            assert_eq!(world.blocks_on_table(), 5);
            assert!(world.all_in_play_on_table());
        }
    }

    #[test]
    fn skipping_an_untouched_push_changes_nothing_but_the_clock() {
        let mut runs = Vec::new();
        for skip in [false, true] {
            let mut world = test_world(TableSide::PlusY);
            world.sim.skip_untouched_pushes = skip;
            let a = world.place_block(3, [-0.05, 0.0, 0.23], 0.2);
            let b = world.place_block(5, [0.06, 0.02, 0.26], 1.0);
            let mut hm = Vec::new();
            world.render_hm1(&mut hm);
            let far = world.plan_push(Action { rotation: 4, row: 2, col: 2 }, &hm);
            let near = world.plan_push(Action { rotation: 0, row: 112, col: 98 }, &hm);
            assert!(!world.push_can_touch(&far));
            assert!(world.push_can_touch(&near), "a push through a block must be simulated");
            let t0 = world.time_ns();
            let report = world.push(&far, |_| {});
            assert!(world.time_ns() > t0 + 1_000_000_000, "the stroke still takes its time");
            assert_eq!(report.new_in_box + report.new_on_floor, 0);
            runs.push((world.blocks[a].last_com, world.blocks[b].last_com));
        }
        for axis in 0..3 {
            assert!((runs[0].0[axis] - runs[1].0[axis]).abs() < 1e-9);
            assert!((runs[0].1[axis] - runs[1].1[axis]).abs() < 1e-9);
        }
    }

    #[test]
    fn box_geometry_follows_its_side() {
        let w = WorldConfig::default();
        let b = BoxPlacement::new(&w, TableSide::MinusY, 0.05, 0.15);
        let (x, y) = b.p_box_m();
        assert!((x - 0.05).abs() < 1e-12 && (y + 0.168).abs() < 1e-12);
        let [x0, x1, y0, y1] = b.inner_rect();
        assert!((x0 + 0.025).abs() < 1e-12 && (x1 - 0.125).abs() < 1e-12);
        assert!((y1 + 0.173).abs() < 1e-12 && (y0 + 0.323).abs() < 1e-12);
        assert!(b.contains(0.05, -0.25, 0.05));
        assert!(!b.contains(0.05, -0.25, 0.15), "above the rim is not in the box");
        assert!(!b.contains(0.05, -0.1, 0.05));
    }
}
