//! Where training batches come from: the split's rows in memory or streamed by row group through
//! a shuffle buffer ([`Batches`]), turned into the network's inputs and labels ([`Batch`]) with the
//! symmetry augmentation, the free-space weights and the kernel's start heights applied.

use std::collections::BTreeSet;

use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::error::Result;
use crate::model::data::{ExperienceTable, Experiences, ProbeLabel, ProbeLabels};
use crate::model::free_space::FreeSpace;
use crate::model::input::{BoxInfo, InputEncoder};
use crate::model::symmetry::Symmetry;
use crate::sim::frame::HeightmapFrame;

/// One minibatch as tensors' raw data.
pub(super) struct Batch {
    pub(super) size: usize,
    pub(super) input: Vec<f32>,
    pub(super) next_input: Option<Vec<f32>>,
    pub(super) p_box: Vec<f32>,
    pub(super) actions: Vec<(u32, u32, u32)>,
    pub(super) reward_push: Vec<f32>,
    pub(super) reward_change: Vec<f32>,
    pub(super) bootstrap: Vec<f32>,
    /// [batch, 16, res, res]: each experience's free-space pushes, weighted 1 / their count.
    pub(super) free_weights: Option<Vec<f32>>,
    /// [batch, res, res]: each experience's fingertip start height per pixel, for the kernel's
    /// start-height tolerance.
    pub(super) start_heights: Option<Vec<f32>>,
    /// Each row's counterfactual probes, their actions under the row's symmetry.
    pub(super) probes: Vec<Vec<ProbeLabel>>,
}

/// The fingertip start heights of every pixel, as the simulator reads them (train.
/// kernel_start_height_tolerance_m).
#[derive(Debug, Clone, Copy)]
pub(super) struct StartHeights {
    pub(super) frame: HeightmapFrame,
    pub(super) window_m: f64,
    pub(super) tolerance: f32,
}

impl StartHeights {
    /// Each row's map under its symmetry, [rows, res, res]; rows are independent, so the
    /// parallel fill is exact.
    pub(super) fn maps(&self, rows: &Experiences, symmetry: &(dyn Fn(usize) -> Symmetry + Sync)) -> Vec<f32> {
        use rayon::prelude::*;
        let plane = rows.resolution * rows.resolution;
        let mut out = vec![0.0f32; rows.len() * plane];
        out.par_chunks_mut(plane).enumerate().for_each(|(row, dst)| {
            let heights = self.frame.window_maxima(rows.heightmap(row), self.window_m);
            // The window is a square centred on the pixel, so it commutes with the symmetries.
            symmetry(row).plane_into(&heights, rows.resolution, dst);
        });
        out
    }
}

impl Batch {
    /// `symmetries`: one per row, applied to everything the row contributes (training's
    /// augmentation); None leaves the rows as recorded.
    pub(super) fn new(
        rows: &Experiences,
        encoder: &InputEncoder,
        with_next: bool,
        free_space: Option<&FreeSpace>,
        start_heights: Option<&StartHeights>,
        symmetries: Option<&[Symmetry]>,
        probes: Option<&ProbeLabels>,
    ) -> Self {
        let n = rows.len();
        let res = rows.resolution;
        let plane = res * res;
        let symmetry = |row: usize| symmetries.map_or(Symmetry::IDENTITY, |s| s[row]);
        let mut input = Vec::with_capacity(n * plane);
        let mut next_input = with_next.then(|| Vec::with_capacity(n * plane));
        let mut p_box = Vec::with_capacity(2 * n);
        let mut scratch = vec![0.0f32; plane];
        let transform_last = |data: &mut Vec<f32>, g: Symmetry, scratch: &mut Vec<f32>| {
            if g != Symmetry::IDENTITY {
                let start = data.len() - plane;
                g.plane_into(&data[start..], res, scratch);
                data[start..].copy_from_slice(scratch);
            }
        };
        for row in 0..n {
            let g = symmetry(row);
            let info = rows.box_info(row);
            encoder.push_input(&mut input, rows.heightmap(row), &info);
            transform_last(&mut input, g, &mut scratch);
            if let Some(next) = next_input.as_mut() {
                encoder.push_input(next, rows.next_heightmap(row), &info);
                transform_last(next, g, &mut scratch);
            }
            let (u, v) = g.uv(info.uv[0], info.uv[1], res);
            let moved = BoxInfo { uv: [u, v], side: g.side(info.side), ..info };
            p_box.extend(encoder.normalized_p_box(&moved));
        }
        Self {
            size: n,
            input,
            next_input,
            p_box,
            actions: (0..n).map(|row| symmetry(row).action(rows.action[row], res)).collect(),
            reward_push: rows.reward_push.clone(),
            reward_change: rows.reward_change.clone(),
            bootstrap: rows.terminated.iter().map(|&t| if t { 0.0 } else { 1.0 }).collect(),
            free_weights: free_space.map(|space| free_space_weights(space, rows, &symmetry)),
            start_heights: start_heights.map(|heights| heights.maps(rows, &symmetry)),
            probes: (0..n)
                .map(|row| {
                    let labels = probes.map_or(&[][..], |probes| probes.of(rows.index[row]));
                    labels.iter().map(|label| ProbeLabel { action: symmetry(row).action(label.action, res), ..*label }).collect()
                })
                .collect(),
        }
    }

    pub(super) fn heightmaps(&self, data: &[f32], resolution: usize, device: &Device) -> Tensor<4> {
        Tensor::from_data(TensorData::new(data.to_vec(), [self.size, 1, resolution, resolution]), device)
    }

    pub(super) fn p_box(&self, device: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(self.p_box.clone(), [self.size, 2]), device)
    }
}

/// Each row's free-space map, normalized so that an experience's weights sum to one (all zero
/// when no push of its state is free). Rows are independent, so the parallel fill is exact.
pub(super) fn free_space_weights(space: &FreeSpace, rows: &Experiences, symmetry: &(dyn Fn(usize) -> Symmetry + Sync)) -> Vec<f32> {
    use rayon::prelude::*;
    let per_row = crate::sim::ROTATIONS as usize * rows.resolution * rows.resolution;
    let mut weights = vec![0.0f32; rows.len() * per_row];
    weights.par_chunks_mut(per_row).enumerate().for_each(|(row, out)| {
        let g = symmetry(row);
        if g == Symmetry::IDENTITY {
            space.map_into(rows.heightmap(row), out);
        } else {
            g.action_map_into(&space.map(rows.heightmap(row)), rows.resolution, out);
        }
        let free = out.iter().filter(|&&v| v > 0.0).count();
        if free > 0 {
            let w = 1.0 / free as f32;
            out.iter_mut().for_each(|v| *v *= w);
        }
    });
    weights
}

/// Where batches come from: the whole table in memory, or its row groups streamed through a
/// shuffle buffer.
pub(super) enum Source {
    Memory(Experiences),
    Stream(ExperienceTable),
}

/// Yields the batches of one pass over one split.
pub(super) struct Batches<'a> {
    source: &'a Source,
    keep: &'a BTreeSet<u32>,
    batch_size: usize,
    rng: ChaCha8Rng,
    /// Memory: the rows of the split in visiting order.
    order: Vec<usize>,
    position: usize,
    /// Stream: row groups in visiting order, the one being read, and the shuffle buffer.
    groups: Vec<usize>,
    next_group: usize,
    current: Option<(Experiences, usize)>,
    buffer: Experiences,
    capacity: usize,
}

impl<'a> Batches<'a> {
    /// `shuffle`: visit rows in a random order drawn from `rng` (training); else in table order.
    pub(super) fn new(source: &'a Source, keep: &'a BTreeSet<u32>, rows: &[usize], batch_size: usize, capacity: usize, shuffle: bool, mut rng: ChaCha8Rng) -> Self {
        let mut order = Vec::new();
        let mut groups = Vec::new();
        let resolution;
        match source {
            Source::Memory(all) => {
                resolution = all.resolution;
                order = rows.to_vec();
                if shuffle {
                    rand::seq::SliceRandom::shuffle(order.as_mut_slice(), &mut rng);
                }
            }
            Source::Stream(table) => {
                resolution = table.resolution;
                groups = (0..table.row_group_rows.len()).collect();
                if shuffle {
                    rand::seq::SliceRandom::shuffle(groups.as_mut_slice(), &mut rng);
                }
            }
        }
        Self {
            source,
            keep,
            batch_size,
            rng,
            order,
            position: 0,
            groups,
            next_group: 0,
            current: None,
            buffer: Experiences::empty(resolution),
            capacity: if shuffle { capacity.max(1) } else { 1 },
        }
    }

    pub(super) fn next_batch(&mut self) -> Result<Option<Experiences>> {
        match self.source {
            Source::Memory(all) => {
                if self.position >= self.order.len() {
                    return Ok(None);
                }
                let end = (self.position + self.batch_size).min(self.order.len());
                let mut batch = Experiences::empty(all.resolution);
                for &row in &self.order[self.position..end] {
                    batch.push_row(all, row);
                }
                self.position = end;
                Ok(Some(batch))
            }
            Source::Stream(table) => {
                let mut batch = Experiences::empty(table.resolution);
                while batch.len() < self.batch_size {
                    self.fill_buffer(table)?;
                    if self.buffer.is_empty() {
                        break;
                    }
                    let pick = self.rng.random_range(0..self.buffer.len());
                    batch.push_row(&self.buffer, pick);
                    self.buffer.swap_remove(pick);
                }
                Ok((!batch.is_empty()).then_some(batch))
            }
        }
    }

    pub(super) fn fill_buffer(&mut self, table: &ExperienceTable) -> Result<()> {
        while self.buffer.len() < self.capacity {
            if self.current.as_ref().is_none_or(|(group, next)| *next >= group.len()) {
                if self.next_group >= self.groups.len() {
                    return Ok(());
                }
                let group = self.groups[self.next_group];
                self.next_group += 1;
                self.current = Some((table.load(Some(vec![group]))?, 0));
                continue;
            }
            let (group, next) = self.current.as_mut().expect("checked above");
            if self.keep.contains(&group.episode[*next]) {
                self.buffer.push_row(group, *next);
            }
            *next += 1;
        }
        Ok(())
    }
}
