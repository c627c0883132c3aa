//! The dataset contract between `extract` and its readers (`train`, `stats`, `inspect`, the
//! report): file names, the format tag, every column name and both Arrow schemas of
//! `experiences.parquet` and `episodes.parquet`, and the typed `dataset.json` and provenance
//! (the tables' `pushbox` key-value metadata), written and read by the same structs
//! (documented in schemas/README.md).

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use serde::{Deserialize, Serialize};

pub const EXPERIENCES: &str = "experiences.parquet";
pub const EPISODES: &str = "episodes.parquet";
pub const DATASET: &str = "dataset.json";
/// The counterfactual probes' table, written when the logs hold probes.
pub const PROBES: &str = "probes.parquet";
/// Refuses a `probes` table that is not the probes of the experience table at `table`, from
/// the two footers. A probe is joined to its state by the experience index alone, so probes of
/// another run (left beside a new table by a kill inside an extraction, or copied in) would label
/// the wrong states without a word; extract gives both tables the same provenance (their
/// `pushbox` metadata), which this compares, and tables without it (written by other tools) are
/// taken as they are. A table without the `probe` column is refused too: an experience table
/// under that name holds every other column a probe is read from, and would add each state's own
/// push again as a probe.
pub fn check_probes_belong(table: &std::path::Path, probes: &std::path::Path) -> crate::error::Result<()> {
    use crate::formats::parquet_read::read_footer;
    let refuse = |problem: String| Err(crate::error::Error::Input { path: probes.to_path_buf(), problem });
    let (of_table, of_probes) = (read_footer(table)?, read_footer(probes)?);
    if !of_probes.columns.iter().any(|name| name == column::PROBE) {
        return refuse(format!("lacks the required columns {} (not a pushbox probes table?)", column::PROBE));
    }
    match (of_table.pushbox, of_probes.pushbox) {
        (Some(of_table), Some(of_probes)) if of_table != of_probes => refuse(format!(
            "was written by another extraction than {} (their `pushbox` provenance metadata differ): a probe \
             joins its state by experience index, so these would label the wrong states; extract again, or \
             remove this file",
            table.display()
        )),
        _ => Ok(()),
    }
}

/// Format tag of the three files.
pub const FORMAT: &str = "pushbox.dataset/1";
/// Push sources, in dictionary order (the proto enum's values 1, 2, 3).
pub const SOURCES: [&str; 3] = ["random", "edge", "policy"];
/// Column names of both tables, the one spelling that writer and readers share.
pub mod column {
    // experiences.parquet
    pub const INDEX: &str = "index";
    pub const EPISODE_INDEX: &str = "episode_index";
    pub const STEP: &str = "step";
    pub const IS_FIRST: &str = "is_first";
    pub const IS_LAST: &str = "is_last";
    pub const TERMINATED: &str = "terminated";
    pub const TRUNCATED: &str = "truncated";
    pub const BOX_U: &str = "box_u";
    pub const BOX_V: &str = "box_v";
    pub const BOX_SIDE: &str = "box_side";
    pub const BOX_WIDTH_M: &str = "box_width_m";
    pub const ACTION_ROT: &str = "action_rot";
    pub const ACTION_ROW: &str = "action_row";
    pub const ACTION_COL: &str = "action_col";
    pub const ACTION_SOURCE: &str = "action_source";
    pub const HEIGHTMAP: &str = "heightmap";
    pub const NEXT_HEIGHTMAP: &str = "next_heightmap";
    pub const CHANGE_PIXELS: &str = "change_pixels";
    pub const REWARD_CHANGE: &str = "reward_change";
    pub const MEAN_DIST: &str = "mean_dist";
    pub const NEXT_MEAN_DIST: &str = "next_mean_dist";
    pub const REWARD_DIST: &str = "reward_dist";
    pub const NEW_IN_BOX: &str = "new_in_box";
    pub const NEW_ON_FLOOR: &str = "new_on_floor";
    pub const REWARD_BOX: &str = "reward_box";
    pub const REWARD_PUSH: &str = "reward_push";
    // episodes.parquet (besides EPISODE_INDEX, BOX_SIDE, BOX_WIDTH_M, BOX_U and BOX_V)
    pub const SEED: &str = "seed";
    pub const FIRST_INDEX: &str = "first_index";
    pub const LENGTH: &str = "length";
    pub const BOX_OFFSET_M: &str = "box_offset_m";
    pub const BLOCK_SHAPES: &str = "block_shapes";
    pub const END_REASON: &str = "end_reason";
    pub const N_IN_BOX: &str = "n_in_box";
    pub const N_ON_FLOOR: &str = "n_on_floor";
    pub const N_LEFT_ON_TABLE: &str = "n_left_on_table";
    pub const SOURCE_FILE: &str = "source_file";
    pub const SOURCE_SHA256: &str = "source_sha256";
    // probes.parquet (besides INDEX, EPISODE_INDEX, STEP, the action, NEXT_HEIGHTMAP and the
    // reward columns): which probe of the state it is.
    pub const PROBE: &str = "probe";
}

/// The columns of experiences.parquet (see schemas/README.md).
pub fn experience_schema(resolution: usize) -> SchemaRef {
    let pixels = (resolution * resolution) as i32;
    let heightmap_field = |name: &str, meaning: &str| {
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        let metadata: BTreeMap<String, String> = [
            ("pushbox.shape".to_string(), format!("[{resolution}, {resolution}]")),
            ("pushbox.layout".to_string(), "row-major; row 0 = y min, columns grow with x".to_string()),
            ("pushbox.unit".to_string(), "m (world z)".to_string()),
            ("pushbox.meaning".to_string(), meaning.to_string()),
        ]
        .into_iter()
        .collect();
        Field::new(name, DataType::FixedSizeList(item, pixels), false).with_metadata(metadata)
    };
    let dictionary = DataType::Dictionary(Box::new(DataType::UInt8), Box::new(DataType::Utf8));
    Arc::new(Schema::new(vec![
        Field::new(column::INDEX, DataType::UInt64, false),
        Field::new(column::EPISODE_INDEX, DataType::UInt32, false),
        Field::new(column::STEP, DataType::UInt32, false),
        Field::new(column::IS_FIRST, DataType::Boolean, false),
        Field::new(column::IS_LAST, DataType::Boolean, false),
        Field::new(column::TERMINATED, DataType::Boolean, false),
        Field::new(column::TRUNCATED, DataType::Boolean, false),
        Field::new(column::BOX_U, DataType::Float32, false),
        Field::new(column::BOX_V, DataType::Float32, false),
        Field::new(column::BOX_SIDE, DataType::UInt8, false),
        Field::new(column::BOX_WIDTH_M, DataType::Float32, false),
        Field::new(column::ACTION_ROT, DataType::UInt8, false),
        Field::new(column::ACTION_ROW, DataType::UInt16, false),
        Field::new(column::ACTION_COL, DataType::UInt16, false),
        Field::new(column::ACTION_SOURCE, dictionary, false),
        heightmap_field(column::HEIGHTMAP, "HM1 before the push"),
        heightmap_field(column::NEXT_HEIGHTMAP, "HM1 after the push"),
        Field::new(column::CHANGE_PIXELS, DataType::UInt32, false),
        Field::new(column::REWARD_CHANGE, DataType::Float32, false),
        Field::new(column::MEAN_DIST, DataType::Float32, false),
        Field::new(column::NEXT_MEAN_DIST, DataType::Float32, false),
        Field::new(column::REWARD_DIST, DataType::Float32, false),
        Field::new(column::NEW_IN_BOX, DataType::UInt8, false),
        Field::new(column::NEW_ON_FLOOR, DataType::UInt8, false),
        Field::new(column::REWARD_BOX, DataType::Float32, false),
        Field::new(column::REWARD_PUSH, DataType::Float32, false),
    ]))
}

/// The columns of probes.parquet: one row per counterfactual probe, keyed by `index`, the
/// experience row of the state it probes (whose `heightmap` is the state's HM1), with the same
/// reward columns as the experiences and HM1 after the probe.
pub fn probe_schema(resolution: usize) -> SchemaRef {
    let experiences = experience_schema(resolution);
    let field = |name: &str| experiences.field_with_name(name).expect("an experience column").clone();
    Arc::new(Schema::new(vec![
        field(column::INDEX),
        field(column::EPISODE_INDEX),
        field(column::STEP),
        Field::new(column::PROBE, DataType::UInt32, false),
        field(column::TERMINATED),
        field(column::ACTION_ROT),
        field(column::ACTION_ROW),
        field(column::ACTION_COL),
        field(column::ACTION_SOURCE),
        field(column::NEXT_HEIGHTMAP),
        field(column::CHANGE_PIXELS),
        field(column::REWARD_CHANGE),
        field(column::MEAN_DIST),
        field(column::NEXT_MEAN_DIST),
        field(column::REWARD_DIST),
        field(column::NEW_IN_BOX),
        field(column::NEW_ON_FLOOR),
        field(column::REWARD_BOX),
        field(column::REWARD_PUSH),
    ]))
}

/// The columns of episodes.parquet.
pub fn episode_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new(column::EPISODE_INDEX, DataType::UInt32, false),
        Field::new(column::SEED, DataType::UInt64, false),
        Field::new(column::FIRST_INDEX, DataType::UInt64, false),
        Field::new(column::LENGTH, DataType::UInt32, false),
        Field::new(column::BOX_SIDE, DataType::UInt8, false),
        Field::new(column::BOX_OFFSET_M, DataType::Float32, false),
        Field::new(column::BOX_WIDTH_M, DataType::Float32, false),
        Field::new(column::BOX_U, DataType::Float32, false),
        Field::new(column::BOX_V, DataType::Float32, false),
        Field::new(
            column::BLOCK_SHAPES,
            DataType::List(Arc::new(Field::new("item", DataType::UInt8, false))),
            false,
        ),
        Field::new(column::END_REASON, DataType::Utf8, false),
        Field::new(column::N_IN_BOX, DataType::UInt8, false),
        Field::new(column::N_ON_FLOOR, DataType::UInt8, false),
        Field::new(column::N_LEFT_ON_TABLE, DataType::UInt8, false),
        Field::new(column::SOURCE_FILE, DataType::Utf8, false),
        Field::new(column::SOURCE_SHA256, DataType::Utf8, false),
    ]))
}

/// A file that `--skip-bad` left out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Skipped {
    pub file: String,
    pub reason: String,
}

/// Table I of the paper for a dataset.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct TableI {
    pub pushes: u64,
    pub leading_to_changes: u64,
    pub with_object_on_floor: u64,
    pub with_object_in_box: u64,
}

/// One episode log a dataset was extracted from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputRecord {
    pub file: String,
    pub sha256: String,
    pub episode_index: u32,
    /// The scenario seed: `evaluate` refuses scenarios a model was trained on.
    pub seed: u64,
    /// The sha256 of the weights of the model that drove the episode (`simulate --model`);
    /// absent for the exploration mix alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub driving_model_sha256: Option<String>,
}

/// The reward parameters (Eqs. 1-3) the rewards were computed with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RewardsRecord {
    pub change_threshold_m: f64,
    pub tau_mask_px_224: f64,
    pub tau_mask_px: f64,
    pub object_threshold_m: f64,
    pub distance_unit_m: f64,
    pub box_reward: f64,
}

/// What a dataset was made from and by: the `pushbox` key-value metadata of both tables, and
/// `dataset.json`'s `provenance`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetProvenance {
    pub format: String,
    pub pushbox_version: String,
    pub git_revision: String,
    pub config_source: String,
    pub config_sha256: String,
    pub rewards: RewardsRecord,
    pub inputs: Vec<InputRecord>,
    pub skipped: Vec<Skipped>,
    /// Log directories extracted without a finished `simulate` run's manifest to vouch for them
    /// (`extract --allow-incomplete`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub incomplete: Vec<IncompleteCollection>,
}

/// A directory of logs that its `simulate.json` does not account for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IncompleteCollection {
    pub directory: String,
    /// What is wrong: no manifest, or the logs it lists against those found.
    pub problem: String,
    /// The logs of the directory that were extracted.
    pub logs: usize,
}

/// A column of `experiences.parquet` as `dataset.json` lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ColumnRecord {
    pub name: String,
    pub r#type: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shape: Option<Vec<usize>>,
}

/// The files of a dataset, by name within its directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetFiles {
    pub experiences: String,
    pub episodes: String,
    /// `probes.parquet`, when the logs hold counterfactual probes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub probes: Option<String>,
}

/// `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetInfo {
    pub format: String,
    pub pushbox_version: String,
    pub git_revision: String,
    pub resolution: usize,
    pub pixel_size_m: f64,
    pub workspace_side_m: f64,
    pub table_side_m: f64,
    pub table_height_m: f64,
    pub hm2_box_height_m: f64,
    pub rewards: RewardsRecord,
    pub total_episodes: u64,
    pub total_pushes: u64,
    pub table_i: TableI,
    pub files: DatasetFiles,
    pub columns: Vec<ColumnRecord>,
    /// Table I of the counterfactual probes, when the logs hold probes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub probe_table_i: Option<TableI>,
    pub provenance: DatasetProvenance,
}
