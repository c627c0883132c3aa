//! A trained model as a push policy: the argmax of its variant's score map (Q for SHead, Q * M
//! for TNets and MHead) over all 16 x res x res actions, in inference mode.

use std::time::{Duration, Instant};

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::model::input::{BoxInfo, InputEncoder};
use crate::model::saved::PushModel;
use crate::model::symmetry::Symmetry;
use crate::sim::policy::{Choice, PolicyContext, PushPolicy};
use crate::sim::{Action, PushSource, ROTATIONS};

pub struct LearnedPolicy {
    model: PushModel,
    encoder: InputEncoder,
    device: Device,
    /// The views of each state the maps average (the identity alone by default), each with the
    /// index in its own maps of every action of the state's: `(symmetry, image[i])`.
    views: Vec<(Symmetry, Vec<usize>)>,
    /// Time spent in the network (input encoding and forward pass included).
    pub inference: Duration,
}

impl LearnedPolicy {
    /// `model` must already be on `device` and in inference mode (`valid()`).
    pub fn new(model: PushModel, encoder: InputEncoder, device: Device) -> Self {
        let mut policy = Self {
            model: model.valid(),
            encoder,
            device,
            views: Vec::new(),
            inference: Duration::ZERO,
        };
        policy.set_views(&[Symmetry::IDENTITY]);
        policy
    }

    /// Averages the maps of the state seen through each of `symmetries` (the tabletop's, see
    /// [`Symmetry`]): each view is another scene of the same task, so the average is an ensemble
    /// of the network's estimates of every push, mapped back onto the state's own pushes.
    pub fn with_views(mut self, symmetries: &[Symmetry]) -> Self {
        self.set_views(symmetries);
        self
    }

    fn set_views(&mut self, symmetries: &[Symmetry]) {
        let n = self.encoder.resolution();
        let plane = n * n;
        self.views = symmetries
            .iter()
            .map(|&g| {
                let image = (0..ROTATIONS as usize * plane)
                    .map(|i| {
                        let (k, row, col) = g.action(((i / plane) as u32, ((i % plane) / n) as u32, (i % n) as u32), n);
                        k as usize * plane + row as usize * n + col as usize
                    })
                    .collect();
                (g, image)
            })
            .collect();
    }
}

/// The maps of one state, flattened [16 * res * res].
pub struct ScoreMaps {
    pub score: Vec<f32>,
    pub q: Vec<f32>,
    pub mask: Option<Vec<f32>>,
}

impl LearnedPolicy {
    pub fn maps(&self, hm1: &[f32], info: &BoxInfo) -> Result<ScoreMaps> {
        let n = self.encoder.resolution();
        let views = self.views.len();
        let mut input = Vec::with_capacity(views * n * n);
        let mut p_box = Vec::with_capacity(views * 2);
        let mut moved = vec![0.0; n * n];
        for (g, _) in &self.views {
            let view_info = if *g == Symmetry::IDENTITY {
                self.encoder.push_input(&mut input, hm1, info);
                *info
            } else {
                g.plane_into(hm1, n, &mut moved);
                let (u, v) = g.uv(info.uv[0], info.uv[1], n);
                let moved_info = BoxInfo { uv: [u, v], side: g.side(info.side), inner_width_m: info.inner_width_m };
                self.encoder.push_input(&mut input, &moved, &moved_info);
                moved_info
            };
            p_box.extend_from_slice(&self.encoder.normalized_p_box(&view_info));
        }
        let heightmap = Tensor::<4>::from_data(TensorData::new(input, [views, 1, n, n]), &self.device);
        let p_box = Tensor::<2>::from_data(TensorData::new(p_box, [views, 2]), &self.device);
        let outputs = self.model.forward(heightmap, p_box);
        let values = |t: Tensor<4>| -> Result<Vec<f32>> {
            let all = t
                .into_data()
                .try_to_vec::<f32>()
                .map_err(|e| Error::Invalid(format!("reading the network output: {e:?}")))?;
            Ok(self.average_views(&all))
        };
        Ok(ScoreMaps {
            score: values(outputs.score())?,
            q: values(outputs.q.clone().expect("every variant has a Q head"))?,
            mask: outputs.mask.clone().map(values).transpose()?,
        })
    }

    /// The state's map from the views' maps `[views, 16, n, n]`: for every action, the mean of
    /// its images' values, summed in view order (the identity's map itself for one view).
    fn average_views(&self, all: &[f32]) -> Vec<f32> {
        let size = all.len() / self.views.len();
        if self.views.len() == 1 && self.views[0].0 == Symmetry::IDENTITY {
            return all.to_vec();
        }
        let scale = 1.0 / self.views.len() as f32;
        (0..size)
            .map(|i| {
                let sum = self.views.iter().enumerate().fold(0.0f32, |sum, (v, (_, image))| sum + all[v * size + image[i]]);
                sum * scale
            })
            .collect()
    }
}

impl PushPolicy for LearnedPolicy {
    fn choose(&mut self, context: &PolicyContext, _rng: &mut ChaCha8Rng) -> Result<Choice> {
        let started = Instant::now();
        let maps = self.maps(context.hm1, &BoxInfo::of_world(context.world))?;
        let n = self.encoder.resolution();
        let plane = n * n;
        let mut banned = vec![false; maps.score.len()];
        context.banned.mark(n as u32, &mut banned);
        // The first maximum in (k, row, col) order: ties resolve the same way every run.
        let first_maximum = |skip: &dyn Fn(usize) -> bool| {
            let mut best: Option<(usize, f32)> = None;
            for (i, &s) in maps.score.iter().enumerate() {
                if s.is_nan() || skip(i) {
                    continue;
                }
                if best.is_none_or(|(_, b)| s > b) {
                    best = Some((i, s));
                }
            }
            best
        };
        // Should the bans cover every push, the episode's stop rule ends it, not an error.
        let best = first_maximum(&|i| banned[i]).or_else(|| first_maximum(&|_| false));
        let (index, _) = best.ok_or_else(|| Error::Invalid("the network's score map holds no number".into()))?;
        let k = index / plane;
        let action = Action {
            rotation: k as u32,
            row: ((index % plane) / n) as u32,
            col: (index % n) as u32,
        };
        debug_assert!(k < ROTATIONS as usize);
        let choice = Choice {
            action,
            source: PushSource::Policy,
            q_value: maps.q[index] as f64,
            mask_value: maps.mask.as_ref().map_or(f64::NAN, |m| m[index] as f64),
            score_map: Some(maps.score[k * plane..(k + 1) * plane].to_vec()),
        };
        self.inference += started.elapsed();
        Ok(choice)
    }
}

/// A round of collection driven by a trained model: with probability `model_push_fraction` the
/// model's push, else one from the exploration mix, so that the next round's data holds the
/// states the model itself reaches (with their probes) besides the exploration's.
pub struct ModelExplorationPolicy {
    model: LearnedPolicy,
    exploration: crate::sim::policy::ExplorationPolicy,
    model_push_fraction: f64,
}

impl ModelExplorationPolicy {
    pub fn new(model: LearnedPolicy, model_push_fraction: f64) -> Self {
        Self {
            model,
            exploration: crate::sim::policy::ExplorationPolicy::new(None),
            model_push_fraction,
        }
    }
}

impl PushPolicy for ModelExplorationPolicy {
    fn choose(&mut self, context: &PolicyContext, rng: &mut ChaCha8Rng) -> Result<Choice> {
        // One draw per push whatever the fraction, so that the episode's random stream does not
        // depend on which side won.
        let draw: f64 = rand::Rng::random(rng);
        if draw < self.model_push_fraction {
            self.model.choose(context, rng)
        } else {
            self.exploration.choose(context, rng)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{SimulationConfig, TrainConfig, Variant, WorldConfig};
    use crate::model::network::Encoding;
    use crate::model::saved::network_configs;
    use crate::sim::policy::{BanReach, Banned};
    use crate::sim::world::{BoxPlacement, TableSide, World};
    use rand::SeedableRng;

    /// An untrained MHead VisEnc network at `n` px, its encoder, and a world with one block on the
    /// table and the box at `side`, with its HM1.
    fn untrained_network_and_scene(n: u32, side: TableSide, offset_m: f64, yaw: f64) -> (PushModel, InputEncoder, WorldConfig, SimulationConfig, World, Vec<f32>) {
        let world_config = WorldConfig { heightmap_resolution: n, ..WorldConfig::default() };
        let sim_config = SimulationConfig::default();
        let train = TrainConfig { model: Variant::MHead, front_channels: 4, channels: 8, head_kernel: 3, ..TrainConfig::default() };
        let (net, mask_net) = network_configs(&train, n as usize);
        let model = PushModel::new(&net, mask_net.as_ref(), &Device::flex());
        let encoder = InputEncoder::new(&world_config, &train, Encoding::VisEnc);
        let mut world = World::new(&world_config, &sim_config, BoxPlacement::new(&world_config, side, offset_m, 0.15));
        world.place_block(4, [-0.06, 0.02, world_config.table_height_m + 0.03], yaw);
        let mut hm = Vec::new();
        world.render_hm1(&mut hm);
        (model, encoder, world_config, sim_config, world, hm)
    }

    /// After a ban the policy takes the first maximum of the score map outside the banned
    /// pushes, the failed push's neighbours included.
    #[test]
    fn the_policy_takes_the_best_push_outside_the_reach_of_the_bans() {
        let n = 32u32;
        let (model, encoder, world_config, sim_config, world, hm) = untrained_network_and_scene(n, TableSide::PlusX, 0.0, 0.0);
        let mut policy = LearnedPolicy::new(model, encoder, Device::flex());
        let score = policy.maps(&hm, &BoxInfo::of_world(&world)).unwrap().score;
        let index_of = |a: &Action| ((a.rotation * n + a.row) * n + a.col) as usize;
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let context = |banned| PolicyContext { hm1: &hm, world: &world, world_config: &world_config, sim_config: &sim_config, banned };
        let first = policy.choose(&context(Banned::NONE), &mut rng).unwrap().action;
        let failed = [first];
        for reach in [BanReach::default(), BanReach { pixels: 2, rotations: 1 }, BanReach { pixels: 5, rotations: 3 }] {
            let banned = Banned { actions: &failed, reach };
            let next = policy.choose(&context(banned), &mut rng).unwrap().action;
            assert!(!banned.contains(&next), "{reach:?}: {next:?} is banned");
            // The best of the pushes left, the first of them on a tie.
            let best = (0..ROTATIONS * n * n)
                .map(|i| Action { rotation: i / (n * n), row: i % (n * n) / n, col: i % n })
                .filter(|a| !banned.contains(a))
                .map(|a| score[index_of(&a)])
                .fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(score[index_of(&next)], best, "{reach:?}");
            assert!(score[index_of(&next)] <= score[index_of(&first)]);
        }
    }

    /// Averaged over all eight views, the maps are those of a network that respects the
    /// tabletop's symmetries: the maps of a transformed state are the transformed maps (to float
    /// rounding, as the views are summed in another order). One view is the plain network.
    #[test]
    fn the_views_average_into_maps_that_move_with_the_state() {
        let n = 16usize;
        let (model, encoder, _, _, world, hm) = untrained_network_and_scene(n as u32, TableSide::PlusY, 0.03, 0.4);
        let device = Device::flex();
        let plain = LearnedPolicy::new(model.clone(), encoder.clone(), device.clone());
        let all: Vec<Symmetry> = (0..8).map(Symmetry::from_index).collect();
        let averaged = LearnedPolicy::new(model, encoder, device).with_views(&all);
        let info = BoxInfo::of_world(&world);
        let one = plain.maps(&hm, &info).unwrap();
        let direct = plain.model.forward(
            Tensor::<4>::from_data(TensorData::new({ let mut i = Vec::new(); plain.encoder.push_input(&mut i, &hm, &info); i }, [1, 1, n, n]), &plain.device),
            Tensor::<2>::from_data(TensorData::new(plain.encoder.normalized_p_box(&info).to_vec(), [1, 2]), &plain.device),
        );
        assert_eq!(one.score, direct.score().into_data().try_to_vec::<f32>().unwrap(), "one view is the network itself");
        let base = averaged.maps(&hm, &info).unwrap();
        let scale = base.score.iter().fold(0.0f32, |m, s| m.max(s.abs())).max(1e-6);
        let mut moved = vec![0.0; n * n];
        for g in &all[1..] {
            g.plane_into(&hm, n, &mut moved);
            let (u2, v2) = g.uv(info.uv[0], info.uv[1], n);
            let moved_info = BoxInfo { uv: [u2, v2], side: g.side(info.side), inner_width_m: 0.15 };
            let image = averaged.maps(&moved, &moved_info).unwrap();
            let mut expected = vec![0.0; base.score.len()];
            g.action_map_into(&base.score, n, &mut expected);
            let worst = image.score.iter().zip(&expected).fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(worst <= 1e-5 * scale, "{g:?}: the maps differ by {worst} (scale {scale})");
        }
    }
}
