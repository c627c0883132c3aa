//! The pipeline configuration (`pipelines/*.toml`): one section per stage, unknown keys rejected,
//! every value validated with an error that names the file and the field.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The whole configuration file. Later stages add their own sections.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Which profile this file describes (tiny, quick, paper, ...); informational.
    #[serde(default = "default_profile")]
    pub profile: String,
    #[serde(default)]
    pub world: WorldConfig,
    #[serde(default)]
    pub simulation: SimulationConfig,
    #[serde(default)]
    pub rewards: RewardConfig,
    #[serde(default)]
    pub train: TrainConfig,
    #[serde(default)]
    pub evaluate: EvaluateConfig,
}

/// Policy rollouts of the `evaluate` stage (paper Sec. III-B).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvaluateConfig {
    /// Scenarios when `--scenarios` is not given (the paper: 300).
    pub scenarios: u32,
    /// Run seed of the scenarios (scenario i has the seed derived from it and i, as in
    /// `simulate`); must differ from every training scenario's.
    pub seed: u64,
    /// Safety cap on pushes per scenario; reported whenever it is hit.
    pub max_pushes: u32,
    /// Stop after this many pushes in a row that change nothing.
    pub no_change_limit: u32,
    /// Do not repeat a push that changed nothing since the scene last changed (off in the paper).
    pub avoid_failed_repeats: bool,
    /// With `avoid_failed_repeats`, also avoid the pushes whose start pixel centre lies within
    /// this many metres (in x and in y) of a failed push's (unset: 0, the push itself only). A
    /// network's score map is smooth, so after a failed push its maximum is usually next door.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub failed_push_reach_m: Option<f64>,
    /// With `avoid_failed_repeats`, the orientations within this many steps of a failed push's
    /// (around the circle of 16) that its ban covers (unset: 0, its own only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub failed_push_reach_rotations: Option<u32>,
    /// A learned policy's maps as the mean over this many views of the state: the first 1, 2, 4
    /// or 8 of the tabletop's symmetries in `model::symmetry`'s order (the quarter turns, then
    /// the mirrored ones), each another scene of the same task, mapped back onto the state's
    /// pushes (unset: 1, the state alone, as the paper). The network runs once per view.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub symmetry_views: Option<u32>,
    /// Scenarios recorded as MCAP rollouts (the first K).
    pub record: u32,
    /// Bootstrap resamples for the 95% confidence intervals.
    pub bootstrap_samples: u32,
    /// Which kernels run the learned policies' networks.
    pub kernels: Kernels,
    /// Most candidate pushes the greedy oracle (`--policy greedy-oracle`) simulates per state
    /// (unset: [`DEFAULT_ORACLE_CANDIDATES`]). Left out of the written configuration when
    /// unset, so configurations and the logs that embed them read as before.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub oracle_candidates: Option<u32>,
}

/// `evaluate.oracle_candidates` when unset.
pub const DEFAULT_ORACLE_CANDIDATES: u32 = 64;

/// Most metres `evaluate.failed_push_reach_m` may be: a third of the quick and paper tables' side.
pub const MAX_FAILED_PUSH_REACH_M: f64 = 0.1;

impl EvaluateConfig {
    /// How far the ban of a failed push reaches on a heightmap of `pixel_m` metres per pixel:
    /// the whole pixels that fit in `failed_push_reach_m`.
    pub fn ban_reach(&self, pixel_m: f64) -> crate::sim::policy::BanReach {
        // The small margin keeps a reach of exactly k pixels from rounding down to k - 1.
        let pixels = (self.failed_push_reach_m.unwrap_or(0.0) / pixel_m + 1e-9).floor();
        crate::sim::policy::BanReach {
            pixels: pixels as u32,
            rotations: self.failed_push_reach_rotations.unwrap_or(0),
        }
    }

    /// The symmetries whose views a learned policy averages.
    pub fn symmetry_views(&self) -> Vec<crate::model::symmetry::Symmetry> {
        (0..self.symmetry_views.unwrap_or(1) as u8).map(crate::model::symmetry::Symmetry::from_index).collect()
    }

    /// The greedy oracle's candidate cap in effect.
    pub fn oracle_candidates(&self) -> u32 {
        self.oracle_candidates.unwrap_or(DEFAULT_ORACLE_CANDIDATES)
    }
}

impl Default for EvaluateConfig {
    fn default() -> Self {
        Self {
            scenarios: 300,
            seed: 1_000_003,
            max_pushes: 60,
            no_change_limit: 5,
            avoid_failed_repeats: false,
            failed_push_reach_m: None,
            failed_push_reach_rotations: None,
            symmetry_views: None,
            record: 5,
            bootstrap_samples: 2000,
            kernels: Kernels::Fast,
            oracle_candidates: None,
        }
    }
}

/// How the target parameters p_box reach the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// HM1 input, p_box through the bottleneck branch.
    BotEnc,
    /// HM2 input (the box painted in), no branch.
    VisEnc,
    /// HM2 input and the bottleneck branch.
    Combined,
}

impl Encoding {
    pub fn uses_branch(&self) -> bool {
        matches!(self, Encoding::BotEnc | Encoding::Combined)
    }

    pub fn uses_hm2(&self) -> bool {
        matches!(self, Encoding::VisEnc | Encoding::Combined)
    }
}

/// Which implementation runs the network's hot operations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kernels {
    /// pushbox's CPU kernels (`model::fast`).
    #[default]
    Fast,
    /// burn's own operations, the reference.
    Burn,
}

impl std::fmt::Display for Kernels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Kernels::Fast => "fast",
            Kernels::Burn => "burn",
        })
    }
}

/// Which networks a model has and what it is trained on (the paper's Table II).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// One network with the Q head, trained on L_Q; the policy maximizes Q.
    SHead,
    /// Two networks, one with the Q head (L_Q), one with the mask head (L_M); policy Q * M.
    TNets,
    /// One network with both heads, w1 L_Q + w2 L_Qm + w3 L_M; the policy maximizes Q_m.
    MHead,
}

impl Variant {
    pub fn name(&self) -> &'static str {
        match self {
            Variant::SHead => "shead",
            Variant::TNets => "tnets",
            Variant::MHead => "mhead",
        }
    }

    /// The loss terms a variant trains on when `train.losses` is not set.
    pub fn default_losses(&self) -> Vec<LossTerm> {
        match self {
            Variant::SHead => vec![LossTerm::Q],
            Variant::TNets => vec![LossTerm::Q, LossTerm::M],
            Variant::MHead => vec![LossTerm::Q, LossTerm::Qm, LossTerm::M],
        }
    }
}

/// One per-action loss term of Eq. 8.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LossTerm {
    /// L_Q = MSE(Q(s, a), y)
    Q,
    /// L_Qm = MSE(Q_m(s, a), y)
    Qm,
    /// L_M = BCE(M(s, a), R^c)
    M,
}

impl LossTerm {
    pub const ALL: [LossTerm; 3] = [LossTerm::Q, LossTerm::Qm, LossTerm::M];

    pub fn name(&self) -> &'static str {
        match self {
            LossTerm::Q => "q",
            LossTerm::Qm => "qm",
            LossTerm::M => "m",
        }
    }

    /// Index into `train.loss_weights` (w1, w2, w3).
    pub fn index(&self) -> usize {
        match self {
            LossTerm::Q => 0,
            LossTerm::Qm => 1,
            LossTerm::M => 2,
        }
    }
}

/// The step size over a run's planned optimizer steps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LearningRateSchedule {
    /// `learning_rate` at every step (the paper).
    #[default]
    Constant,
    /// Half a cosine from `learning_rate` at the first step down to zero after the last planned
    /// one. A short CPU budget ends on small steps instead of stopping mid-stride.
    Cosine,
}

impl LearningRateSchedule {
    pub fn is_constant(&self) -> bool {
        *self == LearningRateSchedule::Constant
    }

    /// The step size of optimizer step `step` (0-based) of `planned` steps.
    pub fn rate(&self, peak: f64, step: u64, planned: u64) -> f64 {
        match self {
            LearningRateSchedule::Constant => peak,
            LearningRateSchedule::Cosine => {
                let progress = (step as f64 / planned.max(1) as f64).min(1.0);
                // libm's cos: the same step sizes on every CPU.
                0.5 * peak * (1.0 + libm::cos(std::f64::consts::PI * progress))
            }
        }
    }
}

/// Offline training of the `train` stage (paper Sec. II-D, III-A).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub model: Variant,
    pub encoding: Encoding,
    /// Channels of the front (F).
    pub front_channels: usize,
    /// Channels of the hourglass (C; 64 in the paper).
    pub channels: usize,
    /// Kernel size of both head convolutions (7 in the reference code; 3 is much cheaper on CPU).
    pub head_kernel: usize,
    /// Gaussian kernel loss sigma in 224-scale pixels (2 mm each), or "none" for the plain
    /// single-action loss.
    #[serde(with = "kernel_sigma")]
    pub kernel_sigma_px_224: Option<f64>,
    /// The terms the kernel applies to; the others use the performed action only.
    pub kernel_terms: Vec<LossTerm>,
    /// pushbox's addition (unset = the paper): the kernel window keeps only the starts whose
    /// fingertip start height (the highest point within `world.push_height_window_m`) is within
    /// this many metres of the performed push's, so a push from the table beside a block lends
    /// no label to pushes that start on the block and ride over it (see `model::loss`). Ignored
    /// with `kernel_sigma_px_224 = "none"`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kernel_start_height_tolerance_m: Option<f64>,
    /// The terms trained on; unset means the variant's own (shead: q; tnets: q, m; mhead: q, qm, m).
    pub losses: Option<Vec<LossTerm>>,
    /// (w1, w2, w3) of Eq. 8 for L_Q, L_Qm, L_M.
    pub loss_weights: [f64; 3],
    /// pushbox's addition (0 = the paper): each trained term also gets, with this weight, its
    /// loss toward the exact label of every free-space push of the state (one whose stroke
    /// provably touches no object: Q = Q_m = 0, M = 0; see `model::free_space`).
    pub free_space_weight: f64,
    /// pushbox's addition (0 = the paper): each training sample's loss also covers the
    /// counterfactual probes of its state (`probes.parquet` beside the table), each probe label
    /// weighing this much against the performed push's, under the same kernel and orientation
    /// rules. Validation stays at the performed push.
    #[serde(skip_serializing_if = "is_zero_f64")]
    pub probe_weight: f64,
    /// pushbox's addition (false = the paper): each training sample is one of the tabletop's
    /// eight exact symmetries of its experience, drawn from the seed (see `model::symmetry`).
    pub symmetry_augmentation: bool,
    /// pushbox's addition (0 = off, the paper): validate, keep and save an exponential moving
    /// average of the weights, updated after every optimizer step with this decay (see
    /// `model::averaging`).
    pub ema_decay: f64,
    /// Discount factor; 0 is the paper's offline setting.
    pub gamma: f64,
    /// With gamma > 0: optimizer steps between copies of the online network into the target network.
    pub target_update_steps: u64,
    pub epochs: u32,
    /// Stop after this many epochs without a lower validation loss.
    pub patience: u32,
    pub batch_size: usize,
    /// Adam's step size (the peak of the schedule).
    pub learning_rate: f64,
    /// How the step size changes over the planned `epochs` x batches-per-epoch optimizer steps
    /// (constant = the paper).
    #[serde(skip_serializing_if = "LearningRateSchedule::is_constant")]
    pub learning_rate_schedule: LearningRateSchedule,
    /// Share of episodes held out for validation.
    pub validation_fraction: f64,
    /// Cap on optimizer steps per epoch (unset: the whole training split).
    pub max_batches_per_epoch: Option<u64>,
    /// Validate on the first this many batches of the validation split, in table order (unset:
    /// the whole split). The same rows every epoch, so epochs stay comparable.
    pub max_validation_batches: Option<u64>,
    /// Seed of the weight initialization, the split and the batch order.
    pub seed: u64,
    /// Heightmap normalization: input = (h - offset) / scale (table top 0, floor -2 with the
    /// defaults).
    pub heightmap_offset_m: f64,
    pub heightmap_scale_m: f64,
    /// Tables whose heightmaps fit in this many MiB are loaded once; larger ones are streamed by
    /// row group through a shuffle buffer.
    pub memory_budget_mib: u64,
    /// Rows held by the shuffle buffer when streaming.
    pub shuffle_buffer_rows: usize,
    /// Which kernels run the network: pushbox's fast CPU kernels or burn's own ops (the
    /// reference). Results agree within float tolerance, not bit for bit, so it is recorded.
    pub kernels: Kernels,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            model: Variant::MHead,
            encoding: Encoding::VisEnc,
            front_channels: 32,
            channels: 64,
            head_kernel: 7,
            kernel_sigma_px_224: Some(5.0),
            kernel_terms: LossTerm::ALL.to_vec(),
            kernel_start_height_tolerance_m: None,
            losses: None,
            loss_weights: [1.0, 1.0, 100.0],
            free_space_weight: 0.0,
            probe_weight: 0.0,
            ema_decay: 0.0,
            symmetry_augmentation: false,
            gamma: 0.0,
            target_update_steps: 500,
            epochs: 30,
            patience: 5,
            batch_size: 8,
            learning_rate: 1e-4,
            learning_rate_schedule: LearningRateSchedule::Constant,
            validation_fraction: 0.15,
            max_batches_per_epoch: None,
            max_validation_batches: None,
            seed: 1,
            heightmap_offset_m: 0.2,
            heightmap_scale_m: 0.1,
            memory_budget_mib: 4096,
            shuffle_buffer_rows: 2048,
            kernels: Kernels::Fast,
        }
    }
}

impl TrainConfig {
    /// What this section trains beyond the paper's method (Sec. II-D), one phrase per setting that
    /// is on, naming its field; the report lists them. A new addition to training is listed here.
    pub fn additions_to_the_paper(&self) -> Vec<String> {
        let mut what = Vec::new();
        if self.free_space_weight > 0.0 {
            what.push(format!("trained with the free-space term, weight {} (train.free_space_weight)", self.free_space_weight));
        }
        if self.probe_weight > 0.0 {
            what.push(format!("trained on the counterfactual probes of each state, weight {} each (train.probe_weight)", self.probe_weight));
        }
        if let (Some(tolerance), Some(_)) = (self.kernel_start_height_tolerance_m, self.kernel_sigma_px_224) {
            what.push(format!(
                "the kernel window kept only starts within {} mm of the performed push's fingertip height (train.kernel_start_height_tolerance_m)",
                tolerance * 1000.0
            ));
        }
        if self.ema_decay > 0.0 {
            what.push(format!("validated and kept an exponential moving average of the weights, decay {} (train.ema_decay)", self.ema_decay));
        }
        if self.symmetry_augmentation {
            what.push("trained on the table's eight symmetries (train.symmetry_augmentation)".to_string());
        }
        if !self.learning_rate_schedule.is_constant() {
            what.push(format!(
                "the step size fell along a cosine from {} to zero over the planned steps (train.learning_rate_schedule)",
                self.learning_rate
            ));
        }
        what
    }

    /// The loss terms this run trains on.
    pub fn effective_losses(&self) -> Vec<LossTerm> {
        let mut terms = self.losses.clone().unwrap_or_else(|| self.model.default_losses());
        terms.sort();
        terms.dedup();
        terms
    }

    /// Checks the section; on failure returns the dotted field and what was expected.
    pub fn validate(&self) -> std::result::Result<(), (String, String)> {
        let field = |name: &str, problem: String| Err((format!("train.{name}"), problem));
        for (name, value) in [
            ("front_channels", self.front_channels),
            ("batch_size", self.batch_size),
            ("epochs", self.epochs as usize),
            ("patience", self.patience as usize),
            ("shuffle_buffer_rows", self.shuffle_buffer_rows),
        ] {
            if value == 0 {
                return field(name, "is 0; expected a positive count".into());
            }
        }
        if self.channels < 2 || self.channels % 2 != 0 {
            return field("channels", format!("is {}; expected an even count >= 2 (residual blocks halve it)", self.channels));
        }
        if self.head_kernel == 0 || self.head_kernel % 2 == 0 {
            return field("head_kernel", format!("is {}; expected an odd kernel size", self.head_kernel));
        }
        if let Some(sigma) = self.kernel_sigma_px_224 {
            if !(sigma.is_finite() && sigma > 0.0) {
                return field("kernel_sigma_px_224", format!("is {sigma}; expected a positive number or \"none\""));
            }
        }
        if let Some(tolerance) = self.kernel_start_height_tolerance_m {
            if !(tolerance.is_finite() && tolerance > 0.0) {
                return field("kernel_start_height_tolerance_m", format!("is {tolerance}; expected a positive height in metres (leave it out for the paper's kernel)"));
            }
        }
        if !(self.probe_weight.is_finite() && self.probe_weight >= 0.0) {
            return field("probe_weight", format!("is {}; expected a number >= 0 (0 = the paper's loss)", self.probe_weight));
        }
        if !(self.free_space_weight.is_finite() && self.free_space_weight >= 0.0) {
            return field("free_space_weight", format!("is {}; expected a number >= 0 (0 = the paper's loss)", self.free_space_weight));
        }
        if !(self.ema_decay >= 0.0 && self.ema_decay < 1.0) {
            return field("ema_decay", format!("is {}; expected a decay in [0, 1) (0 = no averaging)", self.ema_decay));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return field("learning_rate", format!("is {}; expected a positive number", self.learning_rate));
        }
        if !(self.validation_fraction > 0.0 && self.validation_fraction < 1.0) {
            return field("validation_fraction", format!("is {}; expected a share in (0, 1)", self.validation_fraction));
        }
        if !(self.gamma >= 0.0 && self.gamma < 1.0) {
            return field("gamma", format!("is {}; expected a discount in [0, 1)", self.gamma));
        }
        if self.gamma > 0.0 && self.target_update_steps == 0 {
            return field("target_update_steps", "is 0; expected a positive count when gamma > 0".into());
        }
        if self.max_batches_per_epoch == Some(0) {
            return field("max_batches_per_epoch", "is 0; expected a positive count or no value".into());
        }
        if self.max_validation_batches == Some(0) {
            return field("max_validation_batches", "is 0; expected a positive count or no value".into());
        }
        if !(self.heightmap_scale_m.is_finite() && self.heightmap_scale_m > 0.0) {
            return field("heightmap_scale_m", format!("is {}; expected a positive number", self.heightmap_scale_m));
        }
        if !self.heightmap_offset_m.is_finite() {
            return field("heightmap_offset_m", "expected a finite number".into());
        }
        for (i, w) in self.loss_weights.iter().enumerate() {
            if !(w.is_finite() && *w >= 0.0) {
                return field(&format!("loss_weights[{i}]"), format!("is {w}; expected a number >= 0"));
            }
        }
        let losses = self.effective_losses();
        let names = |terms: &[LossTerm]| terms.iter().map(LossTerm::name).collect::<Vec<_>>().join(",");
        let fits = match self.model {
            Variant::SHead => losses == [LossTerm::Q],
            Variant::TNets => losses == [LossTerm::Q, LossTerm::M],
            Variant::MHead => !losses.is_empty(),
        };
        if !fits {
            let expected = match self.model {
                Variant::SHead => "q (SHead has only the Q head)",
                Variant::TNets => "q,m (TNets trains its Q net on L_Q and its mask net on L_M)",
                Variant::MHead => "a non-empty subset of q,qm,m",
            };
            return field("losses", format!("is [{}] for {}; expected {expected}", names(&losses), self.model.name()));
        }
        if let Some(term) = losses.iter().find(|t| self.loss_weights[t.index()] == 0.0) {
            return field(
                &format!("loss_weights[{}]", term.index()),
                format!("is 0 for the trained term {}; drop the term from train.losses instead", term.name()),
            );
        }
        Ok(())
    }
}

/// `kernel_sigma_px_224`: a number, or the string "none".
pub(crate) mod kernel_sigma {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(value: &Option<f64>, serializer: S) -> Result<S::Ok, S::Error> {
        match value {
            Some(sigma) => serializer.serialize_f64(*sigma),
            None => serializer.serialize_str("none"),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Option<f64>, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Number(f64),
            Integer(i64),
            Text(String),
        }
        match Raw::deserialize(deserializer)? {
            Raw::Number(sigma) => Ok(Some(sigma)),
            Raw::Integer(sigma) => Ok(Some(sigma as f64)),
            Raw::Text(text) if text == "none" => Ok(None),
            Raw::Text(text) => Err(serde::de::Error::custom(format!(
                "is \"{text}\"; expected a sigma in 224-scale pixels or \"none\""
            ))),
        }
    }
}

/// The paper's rewards (Eqs. 1-3), computed by `extract`. Pixel quantities are at the paper's
/// 224 x 224 scale (2 mm per pixel) and converted to each resolution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// A pixel changed when its height changed by at least this much (1 mm).
    pub change_threshold_m: f64,
    /// tau_mask: changed pixels at 224 x 224 for R^c = 1; scaled by area at other resolutions.
    pub tau_mask_px_224: f64,
    /// Object pixels rise more than this above the table top.
    pub object_threshold_m: f64,
    /// Size of the paper's pixel, the unit of d^M (metres per 224-scale pixel).
    pub distance_unit_m: f64,
    /// R^box = box_reward x N^box.
    pub box_reward: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            change_threshold_m: 0.001,
            tau_mask_px_224: 450.0,
            object_threshold_m: 0.001,
            distance_unit_m: 0.002,
            box_reward: 10.0,
        }
    }
}

fn default_profile() -> String {
    "custom".to_string()
}

/// Geometry and physical properties of the tabletop (see `schemas/README.md`). Metres, kilograms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    /// Heightmap pixels per side; a positive multiple of 16.
    pub heightmap_resolution: u32,
    /// Side of the square the heightmap covers, centred on the table.
    pub workspace_side_m: f64,
    /// Side of the square table top, centred at the origin.
    pub table_side_m: f64,
    /// World z of the table top.
    pub table_height_m: f64,
    /// Inner width of the box along the table side it touches.
    pub box_inner_width_m: f64,
    /// When set, each scenario draws the box inner width uniformly in [min, max].
    pub box_inner_width_range_m: Option<[f64; 2]>,
    /// Inner depth of the box, outward from the table.
    pub box_inner_depth_m: f64,
    pub box_wall_height_m: f64,
    pub box_wall_thickness_m: f64,
    /// Height painted over the box footprint in HM2 (between floor and table).
    pub hm2_box_height_m: f64,
    /// Blocks dropped at the start of every scenario.
    pub blocks_per_scenario: u32,
    pub block_density_kg_m3: f64,
    pub block_friction: f64,
    /// Angular damping of blocks: stands in for rolling resistance, so curved blocks come to rest.
    pub block_angular_damping: f64,
    pub block_linear_damping: f64,
    /// Drop height above the table top.
    pub drop_height_m: f64,
    /// Drop positions are uniform inside the table shrunk by this margin on each side.
    pub drop_margin_m: f64,
    /// Fingertip size (x, y, z) of the kinematic pusher.
    pub pusher_size_m: [f64; 3],
    pub push_length_m: f64,
    pub push_speed_m_s: f64,
    /// Extra height above the highest surface near the start pixel.
    pub push_clearance_m: f64,
    /// Half-width of the square around the start pixel whose highest value sets the fingertip height.
    pub push_height_window_m: f64,
    /// A block whose centre ends this far below the table top (and not in the box) is on the floor.
    pub floor_drop_m: f64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            heightmap_resolution: 224,
            workspace_side_m: 0.448,
            table_side_m: 0.336,
            table_height_m: 0.2,
            box_inner_width_m: 0.15,
            box_inner_width_range_m: None,
            box_inner_depth_m: 0.15,
            box_wall_height_m: 0.12,
            box_wall_thickness_m: 0.005,
            hm2_box_height_m: 0.1,
            blocks_per_scenario: 5,
            block_density_kg_m3: 800.0,
            block_friction: 0.5,
            block_angular_damping: 2.0,
            block_linear_damping: 0.1,
            drop_height_m: 0.15,
            drop_margin_m: 0.05,
            pusher_size_m: [0.02, 0.02, 0.05],
            push_length_m: 0.10,
            push_speed_m_s: 0.10,
            push_clearance_m: 0.005,
            push_height_window_m: 0.01,
            floor_drop_m: 0.03,
        }
    }
}

/// Physics stepping, exploration and logging of the `simulate` stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimulationConfig {
    /// Episodes to simulate when `--episodes` is not given.
    pub episodes: u32,
    /// Run seed when `--seed` is not given.
    pub seed: u64,
    /// Physics steps per second (dt = 1 / rate).
    pub physics_rate_hz: u32,
    pub solver_iterations: u32,
    /// Longest settle phase after a push (and after each drop), simulated seconds.
    pub settle_max_s: f64,
    /// A collection episode ends after this many pushes unless the table is empty before.
    pub max_pushes: u32,
    /// Share of exploration pushes drawn uniformly at random; the rest use the edge heuristic.
    pub random_push_fraction: f64,
    /// Canny hysteresis thresholds on the object-height image (8-bit, 1 unit = 0.5 mm).
    pub canny_low: f32,
    pub canny_high: f32,
    /// Half-length of the rise test around an edge pixel, in 224-scale pixels (2 mm each).
    pub edge_rise_px_224: f64,
    /// Distance behind the edge pixel where a heuristic push starts.
    pub edge_push_offset_m: f64,
    /// Heuristic starts closer than this to any edge pixel are dropped.
    pub edge_clearance_m: f64,
    /// Sampling rate of `/tf` during pushes.
    pub tf_rate_hz: u32,
    /// MCAP chunk size in bytes (zstd-compressed chunks).
    pub mcap_chunk_bytes: u64,
    /// Skip the solver on push steps that cannot touch any block (every block asleep, the
    /// fingertip's sweep over the step clear of them): the scene would not change, only the clock
    /// and the fingertip advance.
    pub skip_untouched_pushes: bool,
    /// pushbox's addition (0 = the paper's protocol): before each collection push, this many
    /// other pushes are tried on an exact copy of the world and logged on `/probe`, each an exact
    /// counterfactual of the state; the episode itself is the one 0 gives, bit for bit.
    #[serde(skip_serializing_if = "is_zero")]
    pub probes_per_state: u32,
    /// Who picks the probe pushes (with `probes_per_state` > 0).
    #[serde(skip_serializing_if = "ProbeRule::is_default")]
    pub probe_rule: ProbeRule,
    /// With `simulate --model` (a round of collection driven by a trained model): the share of
    /// pushes the model picks, the rest drawn from the exploration mix.
    #[serde(skip_serializing_if = "is_one_f64")]
    pub model_push_fraction: f64,
}

/// The most probes per state: each costs a push's physics, and a log holds every probe's map.
pub const MAX_PROBES_PER_STATE: u32 = 256;

fn is_zero(value: &u32) -> bool {
    *value == 0
}

fn is_one_f64(value: &f64) -> bool {
    *value == 1.0
}

fn is_zero_f64(value: &f64) -> bool {
    *value == 0.0
}

/// How probe pushes are drawn, from a random stream of their own (the episode's draws are
/// untouched).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProbeRule {
    /// The collection mix: uniform random with `random_push_fraction`, else the edge heuristic.
    #[default]
    Exploration,
    /// The edge heuristic alone: pushes that start just behind object edges.
    Edge,
    /// Uniform over all 16 x res x res actions.
    Random,
    /// Uniform over the pushes that aim at objects: the edge proposals and pushes in all 16
    /// directions from behind object pixels on a 2 cm grid (the greedy oracle's candidates).
    Objects,
    /// Pushes aimed at the box: a random block pushed from behind toward a random point of the
    /// box's opening, at a random orientation within 45 degrees of that bearing.
    TowardBox,
    /// The exploration mix and `toward_box` by turns: probes 0, 2, 4, ... from the first,
    /// 1, 3, 5, ... from the second.
    ExplorationAndBox,
}

impl ProbeRule {
    pub fn is_default(&self) -> bool {
        *self == ProbeRule::default()
    }
}

impl Default for SimulationConfig {
    fn default() -> Self {
        Self {
            episodes: 10,
            seed: 1,
            physics_rate_hz: 240,
            solver_iterations: 8,
            settle_max_s: 1.5,
            max_pushes: 30,
            random_push_fraction: 0.5,
            canny_low: 20.0,
            canny_high: 50.0,
            edge_rise_px_224: 3.0,
            edge_push_offset_m: 0.03,
            edge_clearance_m: 0.02,
            tf_rate_hz: 30,
            mcap_chunk_bytes: 1 << 20,
            skip_untouched_pushes: true,
            probes_per_state: 0,
            probe_rule: ProbeRule::default(),
            model_push_fraction: 1.0,
        }
    }
}

/// A configuration as loaded from disk, with what provenance needs.
#[derive(Debug, Clone)]
pub struct LoadedConfig {
    pub path: PathBuf,
    pub config: Config,
    /// sha256 of the file's bytes as read.
    pub file_sha256: String,
}

impl Config {
    /// Reads, parses and validates a TOML configuration file.
    pub fn load(path: &Path) -> Result<LoadedConfig> {
        let bytes = std::fs::read(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            error: source,
        })?;
        let text = String::from_utf8(bytes.clone()).map_err(|_| Error::Config {
            path: path.to_path_buf(),
            field: "(file)".into(),
            problem: "is not valid UTF-8 text".into(),
        })?;
        let config: Config = toml::from_str(&text).map_err(|e| Error::Config {
            path: path.to_path_buf(),
            field: e
                .span()
                .map(|s| describe_span(&text, s))
                .unwrap_or_else(|| "(file)".into()),
            problem: e.message().to_string(),
        })?;
        config.validate().map_err(|(field, problem)| Error::Config {
            path: path.to_path_buf(),
            field,
            problem,
        })?;
        Ok(LoadedConfig {
            path: path.to_path_buf(),
            config,
            file_sha256: crate::provenance::sha256_hex(&bytes),
        })
    }

    /// The resolved configuration as TOML (what each log attaches as `config.toml`).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a Config always serializes to TOML")
    }

    /// sha256 of the resolved configuration's TOML text: equal for equal settings, whatever the
    /// file's comments and layout.
    pub fn resolved_sha256(&self) -> String {
        crate::provenance::sha256_hex(self.to_toml().as_bytes())
    }

    /// sha256 of the resolved TOML of some sections (`world`, `simulation`, ...): what a stage
    /// reads, so a pipeline reruns a stage only when those settings change.
    pub fn sections_sha256(&self, sections: &[&str]) -> std::result::Result<String, String> {
        let value = toml::Value::try_from(self).map_err(|e| e.to_string())?;
        let table = value.as_table().ok_or("the configuration is not a table")?;
        let mut picked = toml::map::Map::new();
        for &name in sections {
            let section = table
                .get(name)
                .ok_or_else(|| format!("unknown section `{name}`; expected one of {}", table.keys().cloned().collect::<Vec<_>>().join(", ")))?;
            picked.insert(name.to_string(), section.clone());
        }
        let text = toml::to_string(&toml::Value::Table(picked)).map_err(|e| e.to_string())?;
        Ok(crate::provenance::sha256_hex(text.as_bytes()))
    }

    /// Checks every section; on failure returns the dotted field name and what was expected.
    pub fn validate(&self) -> std::result::Result<(), (String, String)> {
        self.world.validate()?;
        self.simulation.validate()?;
        self.rewards.validate()?;
        self.train.validate()?;
        self.evaluate.validate()
    }
}

/// The largest heightmap side accepted: beyond it a run's memory (maps of 4 bytes a pixel, dozens
/// per training sample and per rendered push) no longer fits a workstation.
pub const MAX_HEIGHTMAP_RESOLUTION: u32 = 1024;

impl WorldConfig {
    /// Checks `[world]`; the error names the field.
    pub fn validate(&self) -> std::result::Result<(), (String, String)> {
        let w = self;
        if w.heightmap_resolution == 0 || w.heightmap_resolution % 16 != 0 {
            return field(
                "world.heightmap_resolution",
                format!(
                    "is {}; expected a positive multiple of 16 (the hourglass halves it four times)",
                    w.heightmap_resolution
                ),
            );
        }
        if w.heightmap_resolution > MAX_HEIGHTMAP_RESOLUTION {
            return field(
                "world.heightmap_resolution",
                format!(
                    "is {}; expected at most {MAX_HEIGHTMAP_RESOLUTION} (the paper uses 224; one map at {MAX_HEIGHTMAP_RESOLUTION} \
                     is {} MB and training holds dozens per sample)",
                    w.heightmap_resolution,
                    MAX_HEIGHTMAP_RESOLUTION * MAX_HEIGHTMAP_RESOLUTION * 4 / (1 << 20)
                ),
            );
        }
        for (name, value) in [
            ("world.workspace_side_m", w.workspace_side_m),
            ("world.table_side_m", w.table_side_m),
            ("world.table_height_m", w.table_height_m),
            ("world.box_inner_width_m", w.box_inner_width_m),
            ("world.box_inner_depth_m", w.box_inner_depth_m),
            ("world.box_wall_height_m", w.box_wall_height_m),
            ("world.box_wall_thickness_m", w.box_wall_thickness_m),
            ("world.block_density_kg_m3", w.block_density_kg_m3),
            ("world.pusher_size_m[0]", w.pusher_size_m[0]),
            ("world.pusher_size_m[1]", w.pusher_size_m[1]),
            ("world.pusher_size_m[2]", w.pusher_size_m[2]),
            ("world.push_length_m", w.push_length_m),
            ("world.push_speed_m_s", w.push_speed_m_s),
            ("world.floor_drop_m", w.floor_drop_m),
        ] {
            positive(name, value)?;
        }
        for (name, value) in [
            ("world.block_friction", w.block_friction),
            ("world.block_angular_damping", w.block_angular_damping),
            ("world.block_linear_damping", w.block_linear_damping),
            ("world.drop_height_m", w.drop_height_m),
            ("world.drop_margin_m", w.drop_margin_m),
            ("world.push_clearance_m", w.push_clearance_m),
            ("world.push_height_window_m", w.push_height_window_m),
        ] {
            non_negative(name, value)?;
        }
        if w.blocks_per_scenario == 0 {
            return field("world.blocks_per_scenario", "is 0; expected a positive count".into());
        }
        if w.table_side_m >= w.workspace_side_m {
            return field(
                "world.table_side_m",
                format!(
                    "is {}; expected less than world.workspace_side_m ({}) so the floor shows around the table",
                    w.table_side_m, w.workspace_side_m
                ),
            );
        }
        let widths = match w.box_inner_width_range_m {
            Some([lo, hi]) => {
                if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi) {
                    return field(
                        "world.box_inner_width_range_m",
                        format!("is [{lo}, {hi}]; expected 0 < min <= max"),
                    );
                }
                vec![("world.box_inner_width_range_m", hi)]
            }
            None => vec![("world.box_inner_width_m", w.box_inner_width_m)],
        };
        for (name, width) in widths {
            let outer = width + 2.0 * w.box_wall_thickness_m;
            if outer > w.table_side_m {
                return field(
                    name,
                    format!(
                        "gives an outer box width of {outer} m; expected at most the table side ({} m)",
                        w.table_side_m
                    ),
                );
            }
        }
        if w.box_wall_height_m >= w.table_height_m {
            return field(
                "world.box_wall_height_m",
                format!(
                    "is {}; expected below world.table_height_m ({}) so pushed blocks fall in",
                    w.box_wall_height_m, w.table_height_m
                ),
            );
        }
        if !(w.hm2_box_height_m > 0.0 && w.hm2_box_height_m < w.table_height_m) {
            return field(
                "world.hm2_box_height_m",
                format!("is {}; expected between the floor (0) and the table top", w.hm2_box_height_m),
            );
        }
        if 2.0 * w.drop_margin_m >= w.table_side_m {
            return field("world.drop_margin_m", "leaves no room to drop blocks on the table".into());
        }
        Ok(())
    }
}

impl SimulationConfig {
    /// Checks `[simulation]`; the error names the field.
    pub fn validate(&self) -> std::result::Result<(), (String, String)> {
        let s = self;
        for (name, value) in [
            ("simulation.settle_max_s", s.settle_max_s),
            ("simulation.edge_rise_px_224", s.edge_rise_px_224),
            ("simulation.edge_push_offset_m", s.edge_push_offset_m),
        ] {
            positive(name, value)?;
        }
        non_negative("simulation.edge_clearance_m", s.edge_clearance_m)?;
        if s.probes_per_state > MAX_PROBES_PER_STATE {
            return field(
                "simulation.probes_per_state",
                format!("is {}; expected at most {MAX_PROBES_PER_STATE} probes per state", s.probes_per_state),
            );
        }
        for (name, value) in [
            ("simulation.physics_rate_hz", s.physics_rate_hz as u64),
            ("simulation.solver_iterations", s.solver_iterations as u64),
            ("simulation.max_pushes", s.max_pushes as u64),
            ("simulation.episodes", s.episodes as u64),
            ("simulation.tf_rate_hz", s.tf_rate_hz as u64),
            ("simulation.mcap_chunk_bytes", s.mcap_chunk_bytes),
        ] {
            if value == 0 {
                return field(name, "is 0; expected a positive count".into());
            }
        }
        if !(0.0..=1.0).contains(&s.random_push_fraction) {
            return field(
                "simulation.random_push_fraction",
                format!("is {}; expected a share in [0, 1]", s.random_push_fraction),
            );
        }
        if !(0.0..=1.0).contains(&s.model_push_fraction) {
            return field(
                "simulation.model_push_fraction",
                format!("is {}; expected a share in [0, 1]", s.model_push_fraction),
            );
        }
        if !(s.canny_low > 0.0 && s.canny_low <= s.canny_high) {
            return field(
                "simulation.canny_low",
                format!(
                    "is {} (canny_high {}); expected 0 < canny_low <= canny_high",
                    s.canny_low, s.canny_high
                ),
            );
        }
        if s.tf_rate_hz > s.physics_rate_hz {
            return field(
                "simulation.tf_rate_hz",
                format!("is {}; expected at most simulation.physics_rate_hz", s.tf_rate_hz),
            );
        }
        Ok(())
    }
}

impl RewardConfig {
    /// Checks `[rewards]`; the error names the field.
    pub fn validate(&self) -> std::result::Result<(), (String, String)> {
        let r = self;
        for (name, value) in [
            ("rewards.change_threshold_m", r.change_threshold_m),
            ("rewards.tau_mask_px_224", r.tau_mask_px_224),
            ("rewards.distance_unit_m", r.distance_unit_m),
        ] {
            positive(name, value)?;
        }
        non_negative("rewards.object_threshold_m", r.object_threshold_m)?;
        non_negative("rewards.box_reward", r.box_reward)?;
        Ok(())
    }
}

impl EvaluateConfig {
    /// Checks `[evaluate]`; the error names the field.
    pub fn validate(&self) -> std::result::Result<(), (String, String)> {
        let e = self;
        for (name, value) in [
            ("evaluate.scenarios", e.scenarios),
            ("evaluate.max_pushes", e.max_pushes),
            ("evaluate.no_change_limit", e.no_change_limit),
            ("evaluate.bootstrap_samples", e.bootstrap_samples),
            ("evaluate.oracle_candidates", e.oracle_candidates()),
        ] {
            if value == 0 {
                return field(name, "is 0; expected a positive count".into());
            }
        }
        if let Some(views) = e.symmetry_views {
            if ![1, 2, 4, 8].contains(&views) {
                return field("evaluate.symmetry_views", format!("is {views}; expected 1, 2, 4 or 8"));
            }
        }
        let reach_m = e.failed_push_reach_m.unwrap_or(0.0);
        if !(reach_m.is_finite() && (0.0..=MAX_FAILED_PUSH_REACH_M).contains(&reach_m)) {
            return field(
                "evaluate.failed_push_reach_m",
                format!("is {reach_m}; expected a distance from 0 to {MAX_FAILED_PUSH_REACH_M} m"),
            );
        }
        let rotations = e.failed_push_reach_rotations.unwrap_or(0);
        if rotations > crate::sim::ROTATIONS / 2 {
            return field(
                "evaluate.failed_push_reach_rotations",
                format!("is {rotations}; expected at most {} (half the circle of {} orientations)", crate::sim::ROTATIONS / 2, crate::sim::ROTATIONS),
            );
        }
        if (reach_m > 0.0 || rotations > 0) && !e.avoid_failed_repeats {
            let name = if reach_m > 0.0 { "evaluate.failed_push_reach_m" } else { "evaluate.failed_push_reach_rotations" };
            return field(name, "is set, but evaluate.avoid_failed_repeats is false; expected avoid_failed_repeats = true beside it".into());
        }
        Ok(())
    }
}

/// `Err((field, problem))` for a section's validation.
fn field(name: &str, problem: String) -> std::result::Result<(), (String, String)> {
    Err((name.to_string(), problem))
}

/// A finite number above 0.
fn positive(name: &str, value: f64) -> std::result::Result<(), (String, String)> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        field(name, format!("is {value}; expected a positive number"))
    }
}

/// A finite number at or above 0.
fn non_negative(name: &str, value: f64) -> std::result::Result<(), (String, String)> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        field(name, format!("is {value}; expected a number >= 0"))
    }
}

/// Names the field of a TOML parse error: toml's span points at the offending key or value, so
/// the key is read off that line and the table from the nearest header above it.
fn describe_span(text: &str, span: std::ops::Range<usize>) -> String {
    let start = span.start.min(text.len());
    let line_number = text[..start].matches('\n').count() + 1;
    let line_start = text[..start].rfind('\n').map_or(0, |i| i + 1);
    let line = text[line_start..].lines().next().unwrap_or("");
    let key = line.split('=').next().unwrap_or("").trim();
    let table = text[..line_start]
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('[') && l.ends_with(']'))
        .map(|l| l.trim_matches(|c| c == '[' || c == ']').trim());
    match (table, key.is_empty() || key.starts_with('[')) {
        (_, true) => format!("line {line_number} (`{}`)", line.trim()),
        (Some(table), false) => format!("{table}.{key} (line {line_number})"),
        (None, false) => format!("{key} (line {line_number})"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> std::result::Result<Config, String> {
        let config: Config = toml::from_str(text).map_err(|e| e.to_string())?;
        config.validate().map_err(|(f, p)| format!("{f} {p}"))?;
        Ok(config)
    }

    #[test]
    fn the_paper_profile_trains_the_paper_method_and_the_quick_one_lists_its_additions() {
        let profile = |name: &str| {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines").join(name);
            parse(&std::fs::read_to_string(path).unwrap()).unwrap()
        };
        assert_eq!(profile("paper.toml").train.additions_to_the_paper(), Vec::<String>::new());
        let quick = profile("quick.toml").train.additions_to_the_paper();
        let fields: Vec<&str> = quick.iter().map(|w| w.rsplit('(').next().unwrap().trim_end_matches(')')).collect();
        assert_eq!(
            fields,
            ["train.free_space_weight", "train.probe_weight", "train.kernel_start_height_tolerance_m", "train.ema_decay", "train.learning_rate_schedule"],
            "{quick:?}"
        );
    }

    #[test]
    fn every_shipped_profile_loads() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines");
        let mut profiles = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let loaded = Config::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                assert_eq!(Some(loaded.config.profile.as_str()), path.file_stem().and_then(|s| s.to_str()), "{}", path.display());
                profiles += 1;
            }
        }
        assert!(profiles >= 6, "only {profiles} profiles in {}", dir.display());
    }

    #[test]
    fn defaults_are_valid_and_round_trip() {
        let config = parse("").unwrap();
        let again: Config = toml::from_str(&config.to_toml()).unwrap();
        assert_eq!(config, again);
    }

    #[test]
    fn unknown_keys_are_errors() {
        let err = parse("[world]\nheightmap_resolutoin = 64\n").unwrap_err();
        assert!(err.contains("heightmap_resolutoin"), "{err}");
        let err = parse("[simulaton]\n").unwrap_err();
        assert!(err.contains("simulaton"), "{err}");
    }

    #[test]
    fn bad_values_name_their_field() {
        let cases = [
            ("[world]\nheightmap_resolution = 30\n", "world.heightmap_resolution"),
            ("[world]\nheightmap_resolution = 0\n", "world.heightmap_resolution"),
            ("[world]\nblocks_per_scenario = 0\n", "world.blocks_per_scenario"),
            ("[simulation]\nmax_pushes = 0\n", "simulation.max_pushes"),
            ("[world]\npush_length_m = -0.1\n", "world.push_length_m"),
            ("[world]\nbox_inner_width_m = 0.4\n", "world.box_inner_width_m"),
            ("[world]\nbox_inner_width_range_m = [0.1, 0.5]\n", "world.box_inner_width_range_m"),
            ("[simulation]\nrandom_push_fraction = 1.5\n", "simulation.random_push_fraction"),
            ("[simulation]\nmodel_push_fraction = -0.1\n", "simulation.model_push_fraction"),
        ];
        for (text, name) in cases {
            let err = parse(text).unwrap_err();
            assert!(err.starts_with(name), "{text:?} gave {err}");
        }
    }

    #[test]
    fn the_train_section_parses_sigma_none_and_checks_losses_against_the_variant() {
        let config = parse("[train]\nkernel_sigma_px_224 = \"none\"\nmodel = \"tnets\"\n").unwrap();
        assert_eq!(config.train.kernel_sigma_px_224, None);
        assert_eq!(config.train.effective_losses(), [LossTerm::Q, LossTerm::M]);
        let again: Config = toml::from_str(&config.to_toml()).unwrap();
        assert_eq!(again, config, "\"none\" round-trips");
        assert_eq!(parse("[train]\nkernel_sigma_px_224 = 10\n").unwrap().train.kernel_sigma_px_224, Some(10.0));
        let cases = [
            ("[train]\nkernel_sigma_px_224 = \"wide\"\n", "train.kernel_sigma_px_224"),
            ("[train]\nkernel_sigma_px_224 = -1.0\n", "train.kernel_sigma_px_224"),
            ("[train]\nkernel_start_height_tolerance_m = -0.01\n", "train.kernel_start_height_tolerance_m"),
            ("[train]\nmodel = \"shead\"\nlosses = [\"q\", \"m\"]\n", "train.losses"),
            ("[train]\nmodel = \"tnets\"\nlosses = [\"qm\"]\n", "train.losses"),
            ("[train]\nlosses = []\n", "train.losses"),
            ("[train]\nchannels = 7\n", "train.channels"),
            ("[train]\nhead_kernel = 4\n", "train.head_kernel"),
            ("[train]\nvalidation_fraction = 1.0\n", "train.validation_fraction"),
            ("[train]\ngamma = 1.0\n", "train.gamma"),
            ("[train]\nloss_weights = [1.0, 0.0, 100.0]\n", "train.loss_weights[1]"),
        ];
        for (text, name) in cases {
            let err = match toml::from_str::<Config>(text) {
                Err(e) => describe_span(text, e.span().unwrap()) + " " + e.message(),
                Ok(config) => config.validate().map(|_| String::new()).unwrap_or_else(|(f, p)| format!("{f} {p}")),
            };
            assert!(err.starts_with(name), "{text:?} gave {err}");
        }
        let losses = parse("[train]\nlosses = [\"qm\"]\n").unwrap().train.effective_losses();
        assert_eq!(losses, [LossTerm::Qm], "MHead trains on any subset (Table III)");
    }

    #[test]
    fn the_cosine_schedule_falls_from_the_peak_to_zero_and_constant_stays_out_of_the_hash() {
        let cosine = parse("[train]\nlearning_rate_schedule = \"cosine\"\n").unwrap().train;
        assert_eq!(cosine.learning_rate_schedule, LearningRateSchedule::Cosine);
        let rate = |step| cosine.learning_rate_schedule.rate(0.002, step, 100);
        assert_eq!(rate(0), 0.002);
        assert!((rate(50) - 0.001).abs() < 1e-12, "{}", rate(50));
        assert!(rate(99) > 0.0 && rate(99) < 1e-5, "{}", rate(99));
        assert_eq!(rate(100), 0.0);
        assert_eq!(rate(250), 0.0, "past the plan it stays at zero");
        assert!((1..100).all(|s| rate(s) < rate(s - 1)), "falls at every step");
        assert_eq!(LearningRateSchedule::Constant.rate(0.002, 77, 100), 0.002);
        // Configs written before the schedule existed keep their hash (and their trained models).
        let default = parse("").unwrap();
        assert!(!default.to_toml().contains("learning_rate_schedule"), "{}", default.to_toml());
        assert!(Config { train: cosine, ..default }.to_toml().contains("learning_rate_schedule = \"cosine\""));
        let err = parse("[train]\nlearning_rate_schedule = \"step\"\n").unwrap_err();
        assert!(err.contains("learning_rate_schedule") || err.contains("cosine"), "{err}");
    }

    #[test]
    fn type_errors_name_the_dotted_field() {
        let text = "profile = \"x\"\n[world]\nblocks_per_scenario = 5\n\n[simulation]\nmax_pushes = -3\n";
        let err = toml::from_str::<Config>(text).unwrap_err();
        let field = describe_span(text, err.span().unwrap());
        assert_eq!(field, "simulation.max_pushes (line 6)");
    }
}
