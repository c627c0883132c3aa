//! Training data from `experiences.parquet`: the columns `train` needs, checked against the
//! expected resolution, and the seeded 85/15 split by episode (rows of one episode are
//! correlated, so an episode is never split).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use arrow::array::{Array, AsArray, FixedSizeListArray};
use arrow::datatypes::{Float32Type, UInt16Type, UInt32Type, UInt64Type, UInt8Type};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::formats::experience::column;
use crate::formats::parquet_read::ProjectedTable;
use crate::model::input::BoxInfo;

/// Columns read for training, in this order.
pub const TRAINING_COLUMNS: [&str; 14] = [
    column::INDEX,
    column::EPISODE_INDEX,
    column::TERMINATED,
    column::BOX_U,
    column::BOX_V,
    column::ACTION_ROT,
    column::ACTION_ROW,
    column::ACTION_COL,
    column::HEIGHTMAP,
    column::NEXT_HEIGHTMAP,
    column::REWARD_CHANGE,
    column::REWARD_PUSH,
    column::BOX_SIDE,
    column::BOX_WIDTH_M,
];

/// The experiences of a table (or of some of its row groups), column-wise.
#[derive(Debug, Clone, Default)]
pub struct Experiences {
    pub resolution: usize,
    /// The table's global row index (`index`), which keys the counterfactual probes.
    pub index: Vec<u64>,
    pub episode: Vec<u32>,
    pub terminated: Vec<bool>,
    pub box_uv: Vec<[f32; 2]>,
    pub box_side: Vec<u8>,
    pub box_width_m: Vec<f32>,
    /// (k, row, col)
    pub action: Vec<(u32, u32, u32)>,
    /// HM1 before and after, row-major, `resolution^2` values per row.
    pub heightmap: Vec<f32>,
    pub next_heightmap: Vec<f32>,
    pub reward_change: Vec<f32>,
    pub reward_push: Vec<f32>,
}

impl Experiences {
    pub fn empty(resolution: usize) -> Self {
        Self {
            resolution,
            ..Default::default()
        }
    }

    pub fn len(&self) -> usize {
        self.episode.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episode.is_empty()
    }

    fn plane(&self) -> usize {
        self.resolution * self.resolution
    }

    pub fn heightmap(&self, row: usize) -> &[f32] {
        let n = self.plane();
        &self.heightmap[row * n..(row + 1) * n]
    }

    pub fn next_heightmap(&self, row: usize) -> &[f32] {
        let n = self.plane();
        &self.next_heightmap[row * n..(row + 1) * n]
    }

    pub fn box_info(&self, row: usize) -> BoxInfo {
        BoxInfo {
            uv: self.box_uv[row],
            side: self.box_side[row],
            inner_width_m: self.box_width_m[row],
        }
    }

    /// Appends row `row` of `other`.
    pub fn push_row(&mut self, other: &Experiences, row: usize) {
        self.index.push(other.index[row]);
        self.episode.push(other.episode[row]);
        self.terminated.push(other.terminated[row]);
        self.box_uv.push(other.box_uv[row]);
        self.box_side.push(other.box_side[row]);
        self.box_width_m.push(other.box_width_m[row]);
        self.action.push(other.action[row]);
        self.heightmap.extend_from_slice(other.heightmap(row));
        self.next_heightmap.extend_from_slice(other.next_heightmap(row));
        self.reward_change.push(other.reward_change[row]);
        self.reward_push.push(other.reward_push[row]);
    }

    /// Removes row `row`, moving the last row into its place (O(1) per column).
    pub fn swap_remove(&mut self, row: usize) {
        let n = self.plane();
        let last = self.len() - 1;
        self.index.swap_remove(row);
        self.episode.swap_remove(row);
        self.terminated.swap_remove(row);
        self.box_uv.swap_remove(row);
        self.box_side.swap_remove(row);
        self.box_width_m.swap_remove(row);
        self.action.swap_remove(row);
        self.reward_change.swap_remove(row);
        self.reward_push.swap_remove(row);
        for maps in [&mut self.heightmap, &mut self.next_heightmap] {
            if row != last {
                maps.copy_within(last * n..(last + 1) * n, row * n);
            }
            maps.truncate(last * n);
        }
    }

    fn append_batch(&mut self, reader: &ProjectedTable, batch: &arrow::array::RecordBatch) -> Result<()> {
        let resolution = self.resolution;
        let path = reader.path().to_path_buf();
        let column = |name: &str| reader.column(batch, name).cloned();
        let wrong = |name: &str| reader.error(format!("column `{name}` has an unexpected type"));
        macro_rules! primitive {
            ($name:expr, $ty:ty) => {
                column($name)?.as_primitive_opt::<$ty>().ok_or_else(|| wrong($name))?.values().to_vec()
            };
        }
        self.index.extend(primitive!(column::INDEX, UInt64Type));
        self.episode.extend(primitive!(column::EPISODE_INDEX, UInt32Type));
        let u: Vec<f32> = primitive!(column::BOX_U, Float32Type);
        let v: Vec<f32> = primitive!(column::BOX_V, Float32Type);
        self.box_uv.extend(u.into_iter().zip(v).map(|(u, v)| [u, v]));
        self.box_side.extend(primitive!(column::BOX_SIDE, UInt8Type));
        self.box_width_m.extend(primitive!(column::BOX_WIDTH_M, Float32Type));
        let k: Vec<u8> = primitive!(column::ACTION_ROT, UInt8Type);
        let r: Vec<u16> = primitive!(column::ACTION_ROW, UInt16Type);
        let c: Vec<u16> = primitive!(column::ACTION_COL, UInt16Type);
        for ((k, r), c) in k.into_iter().zip(r).zip(c) {
            if k as u32 >= crate::sim::ROTATIONS || r as usize >= resolution || c as usize >= resolution {
                return Err(reader.error(format!(
                    "has an action ({k}, {r}, {c}) outside the {resolution} x {resolution} x 16 action space"
                )));
            }
            self.action.push((k as u32, r as u32, c as u32));
        }
        let first_index = self.index.len() - batch.num_rows();
        let finite = |values: Vec<f32>, name: &str, per_row: usize| -> Result<Vec<f32>> {
            match values.iter().position(|v| !v.is_finite()) {
                None => Ok(values),
                Some(at) => Err(Error::Input {
                    path: path.clone(),
                    problem: format!(
                        "column `{name}` holds {} in the row of push index {}; expected finite values",
                        values[at],
                        self.index[first_index + at / per_row]
                    ),
                }),
            }
        };
        let reward_change = finite(primitive!(column::REWARD_CHANGE, Float32Type), column::REWARD_CHANGE, 1)?;
        let reward_push = finite(primitive!(column::REWARD_PUSH, Float32Type), column::REWARD_PUSH, 1)?;
        self.reward_change.extend(reward_change);
        self.reward_push.extend(reward_push);
        let terminated = column(column::TERMINATED)?;
        let terminated = terminated.as_boolean_opt().ok_or_else(|| wrong(column::TERMINATED))?;
        self.terminated.extend((0..terminated.len()).map(|i| terminated.value(i)));
        let plane = resolution * resolution;
        let heightmap = flat_heightmaps(column(column::HEIGHTMAP)?.as_ref(), &path, column::HEIGHTMAP, resolution)?;
        self.heightmap.extend(finite(heightmap, column::HEIGHTMAP, plane)?);
        let next = flat_heightmaps(column(column::NEXT_HEIGHTMAP)?.as_ref(), &path, column::NEXT_HEIGHTMAP, resolution)?;
        self.next_heightmap.extend(finite(next, column::NEXT_HEIGHTMAP, plane)?);
        Ok(())
    }
}

fn flat_heightmaps(column: &dyn Array, path: &Path, name: &str, resolution: usize) -> Result<Vec<f32>> {
    let list: &FixedSizeListArray = column.as_fixed_size_list_opt().ok_or_else(|| Error::Input {
        path: path.to_path_buf(),
        problem: format!("column `{name}` is not a fixed-size list of float32"),
    })?;
    let expected = (resolution * resolution) as i32;
    if list.value_length() != expected {
        return Err(Error::Input {
            path: path.to_path_buf(),
            problem: format!(
                "column `{name}` holds {} values per row, but a {resolution} x {resolution} model needs {expected}",
                list.value_length()
            ),
        });
    }
    let values = list.values().as_primitive_opt::<Float32Type>().ok_or_else(|| Error::Input {
        path: path.to_path_buf(),
        problem: format!("column `{name}` does not hold float32 values"),
    })?;
    let start = list.offset() * expected as usize;
    Ok(values.values()[start..start + list.len() * expected as usize].to_vec())
}

/// An experience table opened for training: its shape checked, its episode column read, its
/// row groups listed so it can be loaded whole or streamed.
#[derive(Debug, Clone)]
pub struct ExperienceTable {
    pub path: PathBuf,
    pub resolution: usize,
    /// Episode index of every row.
    pub episodes: Vec<u32>,
    /// Rows of each row group.
    pub row_group_rows: Vec<usize>,
    /// The `pushbox` key-value metadata (the dataset's provenance), when present.
    pub provenance: Option<serde_json::Value>,
}

impl ExperienceTable {
    /// Opens `path`, refusing a table without the training columns or with heightmaps that are
    /// not `resolution` x `resolution`.
    pub fn open(path: &Path, resolution: usize) -> Result<Self> {
        let input = |problem: String| Error::Input {
            path: path.to_path_buf(),
            problem,
        };
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let builder = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| input(format!("is not a readable Parquet file: {e}")))?;
        let missing: Vec<&str> = TRAINING_COLUMNS
            .iter()
            .copied()
            .filter(|name| builder.schema().field_with_name(name).is_err())
            .collect();
        if !missing.is_empty() {
            return Err(input(format!(
                "lacks the required columns {} (not a pushbox experience table?)",
                missing.join(", ")
            )));
        }
        for name in [column::HEIGHTMAP, column::NEXT_HEIGHTMAP] {
            let field = builder.schema().field_with_name(name).expect("checked above");
            match field.data_type() {
                arrow::datatypes::DataType::FixedSizeList(_, length) if *length as usize == resolution * resolution => {}
                arrow::datatypes::DataType::FixedSizeList(_, length) => {
                    let side = (*length as f64).sqrt();
                    return Err(input(format!(
                        "column `{name}` holds {length} values per row ({side} x {side}), but the configuration's \
                         world.heightmap_resolution is {resolution} ({} values); train with the config the data was \
                         simulated with",
                        resolution * resolution
                    )));
                }
                other => return Err(input(format!("column `{name}` is {other}; expected a fixed-size list of float32"))),
            }
        }
        let metadata = builder.metadata().file_metadata();
        let provenance = crate::formats::parquet_read::pushbox_value(metadata).and_then(|json| serde_json::from_str(&json).ok());
        let row_group_rows = builder.metadata().row_groups().iter().map(|g| g.num_rows() as usize).collect();
        let mut reader = ProjectedTable::open(path, &[column::EPISODE_INDEX])?;
        let mut episodes = Vec::new();
        while let Some(batch) = reader.next_batch()? {
            let column = reader.column(&batch, column::EPISODE_INDEX)?;
            let values = column
                .as_primitive_opt::<UInt32Type>()
                .ok_or_else(|| reader.error("column `episode_index` is not uint32"))?;
            episodes.extend_from_slice(values.values());
        }
        if episodes.is_empty() {
            return Err(input("holds no experiences".into()));
        }
        Ok(Self {
            path: path.to_path_buf(),
            resolution,
            episodes,
            row_group_rows,
            provenance,
        })
    }

    pub fn rows(&self) -> usize {
        self.episodes.len()
    }

    /// Bytes the two heightmap columns take in memory.
    pub fn heightmap_bytes(&self) -> u64 {
        self.rows() as u64 * 2 * (self.resolution * self.resolution * 4) as u64
    }

    /// Loads the given row groups (all when None), in that order.
    pub fn load(&self, row_groups: Option<Vec<usize>>) -> Result<Experiences> {
        let mut reader = ProjectedTable::open_row_groups(&self.path, &TRAINING_COLUMNS, row_groups)?;
        let mut out = Experiences::empty(self.resolution);
        while let Some(batch) = reader.next_batch()? {
            out.append_batch(&reader, &batch)?;
        }
        Ok(out)
    }
}

/// Reads all training columns of an experience table whose heightmaps must be
/// `resolution` x `resolution`.
pub fn load_experiences(path: &Path, resolution: usize) -> Result<Experiences> {
    ExperienceTable::open(path, resolution)?.load(None)
}

/// Splits row indices by episode: a seeded shuffle of the distinct episodes, the first
/// `validation_fraction` of them (rounded, at least one) for validation. Both parts must be
/// non-empty.
pub fn split_by_episode(episodes: &[u32], validation_fraction: f64, seed: u64) -> std::result::Result<(Vec<usize>, Vec<usize>), String> {
    let distinct: BTreeSet<u32> = episodes.iter().copied().collect();
    let mut order: Vec<u32> = distinct.into_iter().collect();
    if order.len() < 2 {
        return Err(format!(
            "{} episode(s) cannot be split into training and validation sets; simulate more episodes",
            order.len()
        ));
    }
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let n_val = ((order.len() as f64 * validation_fraction).round() as usize).clamp(1, order.len() - 1);
    let validation: BTreeSet<u32> = order[..n_val].iter().copied().collect();
    Ok(rows_of(episodes, &validation))
}

/// Like [`split_by_episode`], for a training that starts from a model fitted on some of the
/// episodes (a warm start): those keep the side they had, so the earlier model's validation
/// episodes stay unseen, and only the other episodes are split, by the seed and the fraction.
pub fn split_extending(
    episodes: &[u32],
    validation_fraction: f64,
    seed: u64,
    earlier_validation: &BTreeSet<u32>,
    earlier_train: &BTreeSet<u32>,
) -> std::result::Result<(Vec<usize>, Vec<usize>), String> {
    let distinct: BTreeSet<u32> = episodes.iter().copied().collect();
    let mut new: Vec<u32> = distinct
        .iter()
        .copied()
        .filter(|e| !earlier_validation.contains(e) && !earlier_train.contains(e))
        .collect();
    new.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let n_val = (new.len() as f64 * validation_fraction).round() as usize;
    let validation: BTreeSet<u32> = distinct
        .iter()
        .copied()
        .filter(|e| earlier_validation.contains(e))
        .chain(new[..n_val].iter().copied())
        .collect();
    if validation.is_empty() || validation.len() == distinct.len() {
        return Err(format!(
            "{} episode(s), {} of them for validation: both sets must be non-empty",
            distinct.len(),
            validation.len()
        ));
    }
    Ok(rows_of(episodes, &validation))
}

/// (training rows, validation rows) of a split by episode.
fn rows_of(episodes: &[u32], validation: &BTreeSet<u32>) -> (Vec<usize>, Vec<usize>) {
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (row, episode) in episodes.iter().enumerate() {
        if validation.contains(episode) {
            val.push(row);
        } else {
            train.push(row);
        }
    }
    (train, val)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_extending_split_keeps_the_earlier_sides_and_splits_only_the_new_episodes() {
        let episodes: Vec<u32> = (0..60u32).flat_map(|e| std::iter::repeat_n(e, 2)).collect();
        let (train, val) = split_by_episode(&episodes[..80], 0.25, 3).unwrap();
        let side = |rows: &[usize]| rows.iter().map(|&r| episodes[r]).collect::<BTreeSet<u32>>();
        let (earlier_train, earlier_val) = (side(&train), side(&val));
        let (train2, val2) = split_extending(&episodes, 0.25, 3, &earlier_val, &earlier_train).unwrap();
        let (train2, val2) = (side(&train2), side(&val2));
        assert!(earlier_val.is_subset(&val2) && earlier_train.is_subset(&train2));
        assert!(train2.is_disjoint(&val2) && train2.len() + val2.len() == 60);
        // A quarter of the 20 new episodes, by the seed.
        assert_eq!(val2.len() - earlier_val.len(), 5);
        let (_, other) = split_extending(&episodes, 0.25, 4, &earlier_val, &earlier_train).unwrap();
        assert_ne!(side(&other), val2, "the seed does not pick the new validation episodes");
        // Nothing new and nothing validated before: no validation set.
        assert!(split_extending(&episodes[..80], 0.25, 3, &BTreeSet::new(), &side(&(0..80).collect::<Vec<_>>())).is_err());
    }

    #[test]
    fn the_split_keeps_episodes_whole_and_follows_the_seed() {
        let episodes: Vec<u32> = (0..40u32).flat_map(|e| std::iter::repeat_n(e, 3)).collect();
        let (train, val) = split_by_episode(&episodes, 0.15, 7).unwrap();
        assert_eq!(train.len() + val.len(), episodes.len());
        let val_episodes: BTreeSet<u32> = val.iter().map(|&r| episodes[r]).collect();
        let train_episodes: BTreeSet<u32> = train.iter().map(|&r| episodes[r]).collect();
        assert_eq!(val_episodes.len(), 6, "15% of 40 episodes");
        assert!(val_episodes.is_disjoint(&train_episodes));
        assert_eq!(split_by_episode(&episodes, 0.15, 7).unwrap(), (train.clone(), val.clone()));
        assert_ne!(split_by_episode(&episodes, 0.15, 8).unwrap().1, val);
    }

    #[test]
    fn a_single_episode_cannot_be_split() {
        assert!(split_by_episode(&[3, 3, 3], 0.15, 1).is_err());
        let (train, val) = split_by_episode(&[1, 2], 0.15, 1).unwrap();
        assert_eq!((train.len(), val.len()), (1, 1));
    }
}

/// A counterfactual probe's training label: its action and the rewards it earned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProbeLabel {
    /// (k, row, col)
    pub action: (u32, u32, u32),
    pub reward_push: f32,
    pub reward_change: f32,
}

/// The probes of a dataset (`probes.parquet`), by the experience `index` of the state they probe.
/// Only actions and rewards are read: a probe's input is its state's, already in the experience.
#[derive(Debug, Clone, Default)]
pub struct ProbeLabels {
    pub path: PathBuf,
    pub sha256: String,
    by_index: std::collections::BTreeMap<u64, Vec<ProbeLabel>>,
    /// The most probes of one state.
    pub per_state: usize,
    pub total: usize,
}

impl ProbeLabels {
    /// Reads `path`, refusing actions outside the `resolution` x `resolution` x 16 action space
    /// (that it is a probes table of the experiences is `check_probes_belong`'s check).
    pub fn open(path: &Path, resolution: usize) -> Result<Self> {
        let mut table = ProjectedTable::open(
            path,
            &[column::INDEX, column::ACTION_ROT, column::ACTION_ROW, column::ACTION_COL, column::REWARD_PUSH, column::REWARD_CHANGE],
        )?;
        let mut by_index: std::collections::BTreeMap<u64, Vec<ProbeLabel>> = Default::default();
        let mut total = 0;
        while let Some(batch) = table.next_batch()? {
            let wrong = |name: &str| table.error(format!("column `{name}` has an unexpected type"));
            macro_rules! primitive {
                ($name:expr, $ty:ty) => {
                    table.column(&batch, $name)?.as_primitive_opt::<$ty>().ok_or_else(|| wrong($name))?.values().to_vec()
                };
            }
            let index: Vec<u64> = primitive!(column::INDEX, UInt64Type);
            let k: Vec<u8> = primitive!(column::ACTION_ROT, UInt8Type);
            let r: Vec<u16> = primitive!(column::ACTION_ROW, UInt16Type);
            let c: Vec<u16> = primitive!(column::ACTION_COL, UInt16Type);
            let reward_push: Vec<f32> = primitive!(column::REWARD_PUSH, Float32Type);
            let reward_change: Vec<f32> = primitive!(column::REWARD_CHANGE, Float32Type);
            for i in 0..index.len() {
                if k[i] as u32 >= crate::sim::ROTATIONS || r[i] as usize >= resolution || c[i] as usize >= resolution {
                    return Err(table.error(format!(
                        "has a probe action ({}, {}, {}) outside the {resolution} x {resolution} x 16 action space",
                        k[i], r[i], c[i]
                    )));
                }
                if !(reward_push[i].is_finite() && reward_change[i].is_finite()) {
                    return Err(table.error(format!("row {} holds a reward that is not a number", total + i)));
                }
                by_index.entry(index[i]).or_default().push(ProbeLabel {
                    action: (k[i] as u32, r[i] as u32, c[i] as u32),
                    reward_push: reward_push[i],
                    reward_change: reward_change[i],
                });
            }
            total += index.len();
        }
        Ok(Self {
            path: path.to_path_buf(),
            sha256: crate::provenance::file_sha256(path)?,
            per_state: by_index.values().map(Vec::len).max().unwrap_or(0),
            total,
            by_index,
        })
    }

    /// The probes of the state with experience index `index` (none when it has none).
    pub fn of(&self, index: u64) -> &[ProbeLabel] {
        self.by_index.get(&index).map_or(&[], Vec::as_slice)
    }
}
