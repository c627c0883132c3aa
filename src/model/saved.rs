//! A model as `train` writes it and `evaluate` reads it: the variant's network(s) as one burn
//! module, `config.json` (the model card: everything needed to rebuild the networks and to
//! reproduce the run) and `weights.safetensors`.
//!
//! Tensor names in `weights.safetensors` are burn module paths under `net.` (the Q network of
//! TNets, the only network of SHead and MHead) and `mask_net.` (TNets' mask network), e.g.
//! `net.front_conv.weight`, `net.encoder.0.blocks.2.spatial_bn.running_var`,
//! `mask_net.mask_head.second.bias`.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::{TrainConfig, Variant, WorldConfig};
use crate::error::{Error, Result};
use crate::model::network::{NetworkConfig, Outputs, PushNetwork};

pub const CARD_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "weights.safetensors";
pub const METRICS_FILE: &str = "metrics.parquet";
pub const CARD_FORMAT: &str = "pushbox-model";
/// 2: the network layout of the reference twin (front widening at its last block, skip branches
/// from each level's output, residual blocks at half their input width).
pub const CARD_FORMAT_VERSION: u32 = 2;

/// The networks of one model variant.
#[derive(Module, Debug)]
pub struct PushModel {
    /// SHead: Q head; MHead: both heads; TNets: the Q network.
    pub net: PushNetwork,
    /// TNets only: the separately trained mask network.
    pub mask_net: Option<PushNetwork>,
}

/// The network configurations of a variant: (net, mask_net).
pub fn network_configs(train: &TrainConfig, resolution: usize) -> (NetworkConfig, Option<NetworkConfig>) {
    let base = NetworkConfig {
        resolution,
        front_channels: train.front_channels,
        channels: train.channels,
        head_kernel: train.head_kernel,
        encoding: train.encoding,
        q_head: true,
        mask_head: false,
    };
    match train.model {
        Variant::SHead => (base, None),
        Variant::MHead => (
            NetworkConfig {
                mask_head: true,
                ..base.clone()
            },
            None,
        ),
        Variant::TNets => (
            base.clone(),
            Some(NetworkConfig {
                q_head: false,
                mask_head: true,
                ..base
            }),
        ),
    }
}

impl PushModel {
    pub fn new(net: &NetworkConfig, mask_net: Option<&NetworkConfig>, device: &Device) -> Self {
        Self {
            net: PushNetwork::new(net, device),
            mask_net: mask_net.map(|c| PushNetwork::new(c, device)),
        }
    }

    /// The same model running on `kernels`.
    pub fn with_kernels(self, kernels: crate::model::fast::Kernels) -> Self {
        Self {
            net: self.net.with_kernels(kernels),
            mask_net: self.mask_net.map(|m| m.with_kernels(kernels)),
        }
    }

    /// Q from `net`, the mask from `mask_net` when there is one, else from `net`.
    pub fn forward(&self, heightmap: Tensor<4>, p_box: Tensor<2>) -> Outputs {
        match &self.mask_net {
            None => self.net.forward(heightmap, p_box),
            Some(mask_net) => {
                let q = self.net.forward(heightmap.clone(), p_box.clone()).q;
                let masks = mask_net.forward(heightmap, p_box);
                Outputs {
                    q,
                    mask: masks.mask,
                    mask_logits: masks.mask_logits,
                }
            }
        }
    }

    /// Weights as safetensors bytes (save a `valid()` model: see libraries.md on BatchNorm).
    /// The header's metadata is one `pushbox` entry: burn keeps metadata in a HashMap, so several
    /// entries would come out in a different order on every run.
    pub fn safetensors_bytes(&self, metadata: &serde_json::Value) -> Result<Vec<u8>> {
        let mut store = SafetensorsStore::from_bytes(None)
            .clear_metadata()
            .metadata("pushbox", metadata.to_string());
        self.save_into(&mut store)
            .map_err(|e| Error::Invalid(format!("cannot serialize the weights: {e}")))?;
        store
            .get_bytes()
            .map_err(|e| Error::Invalid(format!("cannot serialize the weights: {e}")))
    }

    /// Loads weights written by `safetensors_bytes`; every tensor must be present.
    pub fn load_safetensors(&mut self, path: &Path) -> Result<()> {
        let mut store = SafetensorsStore::from_file(path);
        let result = self.load_from(&mut store).map_err(|e| {
            // burn lists every mismatching tensor; the first few say enough.
            let text = e.to_string();
            let short: String = text.chars().take(400).collect();
            Error::Input {
                path: path.to_path_buf(),
                problem: format!(
                    "cannot be read as the weights its config.json describes: {short}{}",
                    if short.len() < text.len() { " ..." } else { "" }
                ),
            }
        })?;
        check_complete(path, &result)
    }
}

/// Refuses a partial load: the file must hold every tensor of the module, with no errors.
pub fn check_complete(path: &Path, result: &burn::store::ApplyResult) -> Result<()> {
    if !result.errors.is_empty() || !result.missing.is_empty() {
        let missing: Vec<&str> = result.missing.iter().map(|(name, _)| name.as_str()).take(3).collect();
        return Err(Error::Input {
            path: path.to_path_buf(),
            problem: format!(
                "does not match the model of its config.json ({} missing tensors, e.g. {}; {} errors{})",
                result.missing.len(),
                missing.join(", "),
                result.errors.len(),
                result.errors.first().map(|e| format!(", first: {e}")).unwrap_or_default()
            ),
        });
    }
    Ok(())
}

/// The training data a model was fitted on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataInfo {
    /// The experience table as train was given it (relative to train's working directory).
    pub path: PathBuf,
    /// The experience table relative to the model directory: what readers resolve, so that the
    /// card names its data wherever it is read from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path_from_model: Option<PathBuf>,
    pub sha256: String,
    pub rows: usize,
    pub train_rows: usize,
    pub validation_rows: usize,
    pub train_episodes: Vec<u32>,
    pub validation_episodes: Vec<u32>,
    /// Loaded whole (`memory`) or streamed by row group (`stream`).
    pub loading: String,
    /// The experience table's own provenance (its `pushbox` Parquet metadata).
    pub provenance: Option<serde_json::Value>,
    /// The counterfactual probes trained on (`train.probe_weight` > 0): file and sha256.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub probes: Option<ProbesInfo>,
}

/// The `probes.parquet` a model trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProbesInfo {
    pub path: PathBuf,
    pub sha256: String,
    pub probes: usize,
    pub per_state: usize,
}

/// The weights a warm-started training began from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InitInfo {
    /// The model directory as train was given it.
    pub dir: PathBuf,
    pub weights_sha256: String,
    /// That model's own training seed and data.
    pub train_seed: u64,
    pub data_sha256: String,
}

/// How training went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainResult {
    pub epochs_run: u32,
    /// The epoch whose weights were kept (lowest validation loss).
    pub best_epoch: u32,
    pub best_validation_loss: f64,
    /// `max_epochs` or `early_stopping`.
    pub stop_reason: String,
    pub optimizer_steps: u64,
    pub train_seconds: f64,
    /// Where the last invocation trained (`cpu`, `cuda:N`); cards older than the field say "".
    #[serde(default)]
    pub device: String,
    /// The compiled copy of the CPU kernels the last invocation ran (`avx512`, `avx2`,
    /// `portable`; all give the same bits); "" on another device and in older cards.
    #[serde(default)]
    pub kernel_path: String,
    /// The sha256 of `weights.safetensors` as train wrote it; "" in older cards.
    #[serde(default)]
    pub weights_sha256: String,
}

/// `config.json`: the model card.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelCard {
    pub format: String,
    pub format_version: u32,
    pub pushbox_version: String,
    pub git_revision: String,
    pub variant: Variant,
    pub network: NetworkConfig,
    pub mask_network: Option<NetworkConfig>,
    /// The resolved training section, command-line overrides applied.
    pub train: TrainConfig,
    /// The kernel sigma in pixels of this resolution (train.kernel_sigma_px_224 converted).
    pub kernel_sigma_px: Option<f64>,
    /// The world the inputs describe (HM2 painting, resolution).
    pub world: WorldConfig,
    pub config_file: PathBuf,
    pub config_file_sha256: String,
    pub data: DataInfo,
    /// The model whose weights training started from (`train --init`); absent for a fresh
    /// initialization.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<InitInfo>,
    pub result: TrainResult,
    /// What the tensor names in weights.safetensors mean.
    pub tensors: String,
}

/// A trained model read back from its directory.
#[derive(Debug)]
pub struct LoadedModel {
    pub dir: PathBuf,
    pub card: ModelCard,
    pub model: PushModel,
}

/// What a run was fitted to, for its fingerprint: the experience table's sha256, then `+PROBES`
/// with the probes' and `+init:WEIGHTS` for a warm start, so that a checkpoint or weights of
/// another start are refused.
pub fn data_identity(data_sha256: &str, probes_sha256: Option<&str>, init_weights_sha256: Option<&str>) -> String {
    let mut identity = data_sha256.to_string();
    if let Some(probes) = probes_sha256 {
        identity.push_str(&format!("+{probes}"));
    }
    if let Some(init) = init_weights_sha256 {
        identity.push_str(&format!("+init:{init}"));
    }
    identity
}

/// The identity of a training run: its train section, world and data (the experience table's
/// sha256, with the probes' as `TABLE+PROBES`). A checkpoint and the weights carry it, so that a
/// resume or a model directory cannot mix runs.
pub fn run_fingerprint(train: &TrainConfig, world: &WorldConfig, data_identity: &str) -> String {
    crate::provenance::sha256_hex(
        serde_json::json!({
            "train": train,
            "world": world,
            "data_sha256": data_identity,
        })
        .to_string()
        .as_bytes(),
    )
}

/// Refuses weights that cannot be `card`'s: weights written for another model (another variant,
/// encoding or resolution, or, same architecture, another training run, by the `pushbox`
/// metadata entry), or weights holding a value that is not a finite number, named by tensor.
fn check_weights(path: &Path, card: &ModelCard) -> Result<()> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let not_safetensors = |e: safetensors::SafeTensorError| Error::Input {
        path: path.to_path_buf(),
        problem: format!("is not a safetensors file: {e}"),
    };
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(not_safetensors)?;
    if let Some(entry) = header.metadata().as_ref().and_then(|m| m.get("pushbox")) {
        let metadata: serde_json::Value = serde_json::from_str(entry).map_err(|e| Error::Input {
            path: path.to_path_buf(),
            problem: format!("has a `pushbox` metadata entry that is not JSON: {e}"),
        })?;
        check_weights_metadata(path, &metadata, card)?;
    }
    let tensors = safetensors::SafeTensors::deserialize(&bytes).map_err(not_safetensors)?;
    for (name, view) in tensors.iter() {
        if view.dtype() != safetensors::Dtype::F32 {
            continue;
        }
        let values = view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
        if let Some((index, value)) = values.enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Error::Input {
                path: path.to_path_buf(),
                problem: format!(
                    "holds {value} at element {index} of tensor `{name}`: weights must be finite numbers (a diverged or \
                     damaged model)"
                ),
            });
        }
    }
    Ok(())
}

impl DataInfo {
    /// Where the experience table of the model in `model_dir` is: relative to the model
    /// directory, or for a card that does not record that, as train was given it.
    pub fn resolved_path(&self, model_dir: &Path) -> PathBuf {
        match &self.path_from_model {
            Some(relative) => model_dir.join(relative),
            None => self.path.clone(),
        }
    }
}

/// The `pushbox` metadata entry of the weights against the card.
fn check_weights_metadata(path: &Path, metadata: &serde_json::Value, card: &ModelCard) -> Result<()> {
    let data_identity = data_identity(
        &card.data.sha256,
        card.data.probes.as_ref().map(|p| p.sha256.as_str()),
        card.init.as_ref().map(|i| i.weights_sha256.as_str()),
    );
    let expected = [
        ("variant", serde_json::json!(card.variant.name())),
        ("encoding", serde_json::json!(card.train.encoding)),
        ("resolution", serde_json::json!(card.network.resolution)),
        ("run_fingerprint", serde_json::json!(run_fingerprint(&card.train, &card.world, &data_identity))),
    ];
    for (key, want) in expected {
        match metadata.get(key) {
            Some(found) if *found != want => {
                return Err(Error::Input {
                    path: path.to_path_buf(),
                    problem: format!(
                        "belongs to another model: its metadata says {key} {found} but {CARD_FILE} describes {want}{}",
                        if key == "run_fingerprint" { " (the training run: train section, world and data)" } else { "" }
                    ),
                });
            }
            _ => {}
        }
    }
    Ok(())
}

/// Refuses a model trained on another heightmap resolution than `world`'s (its networks cannot
/// read those maps) and warns when the rest of the world differs. `config_path` names the config
/// that sets `world`; `use_` says what to do instead ("evaluate with", "collect with").
pub fn check_model_world(loaded: &LoadedModel, world: &WorldConfig, config_path: &Path, use_: &str) -> Result<()> {
    let (trained, resolution) = (loaded.card.world.heightmap_resolution, world.heightmap_resolution);
    if trained != resolution {
        return Err(Error::Input {
            path: loaded.dir.join(CARD_FILE),
            problem: format!(
                "describes a model trained on {trained} x {trained} heightmaps, but {} sets \
                 world.heightmap_resolution = {resolution}; {use_} the config the model was trained with",
                config_path.display()
            ),
        });
    }
    if loaded.card.world != *world {
        tracing::warn!(
            "the [world] of {} differs from the model's training world; the model meets scenes it was not trained on",
            config_path.display()
        );
    }
    Ok(())
}

/// Reads `dir/config.json` and `dir/weights.safetensors` onto `device`.
pub fn load_model(dir: &Path, device: &Device) -> Result<LoadedModel> {
    let card_path = dir.join(CARD_FILE);
    let weights_path = dir.join(WEIGHTS_FILE);
    if dir.is_file() {
        return Err(Error::Input {
            path: dir.to_path_buf(),
            problem: format!(
                "is a file; a model is named by its directory, the one that holds {CARD_FILE} and {WEIGHTS_FILE}{}",
                dir.parent().filter(|p| !p.as_os_str().is_empty()).map_or(String::new(), |p| format!(" ({})", p.display()))
            ),
        });
    }
    if !dir.exists() {
        return Err(Error::Input {
            path: dir.to_path_buf(),
            problem: "does not exist: no model directory at this path".into(),
        });
    }
    for path in [&card_path, &weights_path] {
        if !path.is_file() {
            return Err(Error::Input {
                path: dir.to_path_buf(),
                problem: format!(
                    "is not a trained model directory: {} is missing (was `pushbox train` interrupted? rerun it with --resume)",
                    path.file_name().unwrap_or_default().to_string_lossy()
                ),
            });
        }
    }
    let text = std::fs::read_to_string(&card_path).map_err(|e| Error::io(&card_path, e))?;
    let card: ModelCard = serde_json::from_str(&text).map_err(|e| Error::Input {
        path: card_path.clone(),
        problem: format!("is not a pushbox model card: {e}"),
    })?;
    if card.format != CARD_FORMAT || card.format_version != CARD_FORMAT_VERSION {
        return Err(Error::Input {
            path: card_path,
            problem: format!(
                "has format {} version {}; expected {CARD_FORMAT} version {CARD_FORMAT_VERSION}",
                card.format, card.format_version
            ),
        });
    }
    // The networks must be the ones the variant and training section describe (a hand-edited
    // card could otherwise build a network without the heads the policy reads).
    let expected = network_configs(&card.train, card.network.resolution);
    if card.network != expected.0 || card.mask_network != expected.1 || card.variant != card.train.model {
        return Err(Error::Input {
            path: card_path,
            problem: format!(
                "describes networks that do not fit its variant {} and its train section (expected network {:?} and \
                 mask_network {:?})",
                card.variant.name(),
                expected.0,
                expected.1
            ),
        });
    }
    check_weights(&weights_path, &card)?;
    let mut model = PushModel::new(&card.network, card.mask_network.as_ref(), device);
    model.load_safetensors(&weights_path)?;
    Ok(LoadedModel {
        dir: dir.to_path_buf(),
        card,
        model,
    })
}

/// The documentation stored in the card's `tensors` field.
pub fn tensor_naming(variant: Variant) -> String {
    let nets = match variant {
        Variant::TNets => "`net.` is the Q network, `mask_net.` the mask network",
        _ => "`net.` is the network",
    };
    format!(
        "burn module paths, {nets}: front_conv, front_bn, front.blocks.N, encoder.L.blocks.N, skips.L.blocks.N, \
         bottleneck.blocks.N, decoder.L, target (BotEnc branch: fc, conv), q_head / mask_head (first, first_bn, \
         second); residual blocks hold reduce, reduce_bn, spatial, spatial_bn, expand, expand_bn, shortcut, out_bn; \
         convolutions weight [out, in, k, k] and bias, batch norms gamma, beta, running_mean, running_var (float32)"
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::network::Encoding;

    #[test]
    fn every_variant_and_encoding_gives_its_maps_at_32_and_64_px() {
        let device = Device::flex();
        for resolution in [32, 64] {
            for variant in [Variant::SHead, Variant::TNets, Variant::MHead] {
                for encoding in [Encoding::BotEnc, Encoding::VisEnc, Encoding::Combined] {
                    let train = TrainConfig {
                        model: variant,
                        encoding,
                        front_channels: 4,
                        channels: 8,
                        head_kernel: 3,
                        ..TrainConfig::default()
                    };
                    let (net, mask_net) = network_configs(&train, resolution);
                    let model = PushModel::new(&net, mask_net.as_ref(), &device);
                    let hm = Tensor::<4>::zeros([3, 1, resolution, resolution], &device);
                    let p_box = Tensor::<2>::from_floats([[0.5, 0.9], [0.1, 0.5], [0.9, 0.2]], &device);
                    let out = model.forward(hm, p_box);
                    let want = [3, 16, resolution, resolution];
                    assert_eq!(out.q.as_ref().map(|t| t.dims()), Some(want), "{variant:?} {encoding:?}");
                    let has_mask = variant != Variant::SHead;
                    assert_eq!(out.mask.as_ref().map(|t| t.dims()), has_mask.then_some(want), "{variant:?}");
                    assert_eq!(out.score().dims(), want);
                    assert_eq!(model.mask_net.is_some(), variant == Variant::TNets);
                }
            }
        }
    }
}
