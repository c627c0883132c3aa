//! Exponential moving average of a model's weights (Polyak averaging), kept beside the trained
//! model: after every optimizer step, average <- decay * average + (1 - decay) * live, for every
//! float tensor of the model, batch-norm running statistics included.
//!
//! Offline Q-learning from a fixed dataset lets the greedy policy swing between epochs whose
//! validation losses hardly differ; the average of the last ~1 / (1 - decay) steps is a smoother
//! network to validate, keep and deploy than any single step's weights.

use std::collections::HashMap;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::{Tensor, TensorData};

use super::saved::PushModel;

/// Collects every float tensor by parameter id (a tensor is a shared handle to its values, which
/// no later update changes in place: an update makes a new tensor).
struct Collect(HashMap<ParamId, LiveTensor>);

/// A live float tensor of any rank.
enum LiveTensor {
    /// Its values, for a tensor off the CPU backend.
    Data(TensorData),
    /// The tensor itself, reshaped to one dimension to be held without its rank.
    Flat(Tensor<1>),
}

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let tensor = param.val();
        let live = if tensor.clone().try_into_primitive::<burn::backend::Flex>().is_ok() {
            let len = tensor.shape().num_elements();
            LiveTensor::Flat(tensor.reshape([len]))
        } else {
            LiveTensor::Data(tensor.into_data())
        };
        self.0.insert(param.id, live);
    }
}

/// Moves every float tensor toward the collected live values.
struct Blend {
    live: HashMap<ParamId, LiveTensor>,
    decay: f32,
    missing: Vec<ParamId>,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(live) = self.live.remove(&param.id) else {
            self.missing.push(param.id);
            return param;
        };
        let decay = self.decay;
        param.map(|average| {
            let live = match live {
                LiveTensor::Flat(flat) => flat.reshape(average.shape()),
                LiveTensor::Data(data) => Tensor::<D>::from_data(data, &average.device()),
            };
            // One pass on the CPU; elsewhere the same arithmetic as three tensor operations.
            crate::model::fast::blend_on_flex(&average, &live, decay)
                .unwrap_or_else(|| average.mul_scalar(decay) + live.mul_scalar(1.0 - decay))
        })
    }
}

/// `average` moved one step toward `live` (the same architecture, e.g. a copy of it taken
/// earlier): each float tensor becomes decay * average + (1 - decay) * live.
pub fn blend(average: PushModel, live: &PushModel, decay: f64) -> PushModel {
    assert!((0.0..1.0).contains(&decay), "averaging decay {decay} outside [0, 1)");
    let mut collect = Collect(HashMap::new());
    live.visit(&mut collect);
    let mut mapper = Blend {
        live: collect.0,
        decay: decay as f32,
        missing: Vec::new(),
    };
    let average = average.map(&mut mapper);
    assert!(
        mapper.missing.is_empty() && mapper.live.is_empty(),
        "the averaged model and the live model must share their parameters"
    );
    average
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrainConfig;
    use crate::model::saved::network_configs;
    use burn::tensor::Device;

    /// Every float tensor's values, by parameter id.
    struct Values(HashMap<ParamId, TensorData>);

    impl ModuleVisitor for Values {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.insert(param.id, param.val().into_data());
        }
    }

    fn floats(model: &PushModel) -> Vec<f32> {
        let mut values = Values(HashMap::new());
        model.visit(&mut values);
        let mut ids: Vec<_> = values.0.keys().copied().collect();
        ids.sort_by_key(|id| id.val());
        ids.iter()
            .flat_map(|id| values.0[id].try_to_vec::<f32>().expect("f32 tensors"))
            .collect()
    }

    /// The blend as burn's three tensor operations per tensor.
    struct ReferenceBlend(HashMap<ParamId, TensorData>, f32);

    impl ModuleMapper for ReferenceBlend {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (live, decay) = (self.0.remove(&param.id).expect("the same parameters"), self.1);
            param.map(|average| {
                let live = Tensor::<D>::from_data(live, &average.device());
                average.mul_scalar(decay) + live.mul_scalar(1.0 - decay)
            })
        }
    }

    #[test]
    fn blending_is_the_weighted_mean_of_every_tensor() {
        let device = Device::flex();
        device.seed(3);
        let train = TrainConfig {
            front_channels: 4,
            channels: 8,
            ..TrainConfig::default()
        };
        let (net, mask) = network_configs(&train, 16);
        let first = PushModel::new(&net, mask.as_ref(), &device);
        // A second model with the same parameter ids and other values (`valid` copies; `clone`
        // would share the running statistics, which mappers change in place).
        let second = first.valid().map(&mut Shift);
        let (a, b) = (floats(&first), floats(&second));
        assert!(a.iter().zip(&b).all(|(x, y)| x != y), "the test models must differ everywhere");
        let average = first.valid();
        // What the trainer keeps as the best epoch.
        let kept = average.valid();
        let blended = floats(&blend(average, &second, 0.75));
        for ((x, y), z) in a.iter().zip(&b).zip(&blended) {
            let want = 0.75 * x + 0.25 * y;
            assert!((z - want).abs() <= 1e-6 * (1.0 + want.abs()), "{z} vs {want}");
        }
        // Bit for bit burn's tensor operations, at decays whose products round.
        for decay in [0.75, 0.99, 0.123] {
            let mut live = Values(HashMap::new());
            second.visit(&mut live);
            let reference = first.valid().map(&mut ReferenceBlend(live.0, decay as f32));
            let bits = |values: Vec<f32>| values.into_iter().map(f32::to_bits).collect::<Vec<_>>();
            assert_eq!(bits(floats(&blend(first.valid(), &second, decay))), bits(floats(&reference)), "decay {decay}");
        }
        // Decay 0 is the live model itself.
        assert_eq!(floats(&blend(first.valid(), &second, 0.0)), b);
        // Blending leaves the live model and earlier copies of the average alone.
        assert_eq!(floats(&kept), a);
        assert_eq!(floats(&second), b);
    }

    /// Adds 1 to every float tensor (running statistics included).
    struct Shift;

    impl ModuleMapper for Shift {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.map(|t| t.add_scalar(1.0))
        }
    }
}
