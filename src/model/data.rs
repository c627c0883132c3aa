//! Training data from `experiences.parquet`: the columns `train` needs, checked against the
//! expected resolution, and the seeded 85/15 split by episode (rows of one episode are
//! correlated, so an episode is never split).

use std::collections::BTreeSet;
use std::path::Path;

use arrow::array::{Array, AsArray, FixedSizeListArray};
use arrow::datatypes::{Float32Type, UInt16Type, UInt32Type, UInt8Type};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::formats::parquet_read::ProjectedTable;

/// Columns read for training, in this order.
pub const TRAINING_COLUMNS: [&str; 13] = [
    "episode_index",
    "terminated",
    "box_u",
    "box_v",
    "action_rot",
    "action_row",
    "action_col",
    "heightmap",
    "next_heightmap",
    "reward_change",
    "reward_push",
    "box_side",
    "box_width_m",
];

/// The experiences of a table, column-wise.
#[derive(Debug, Clone, Default)]
pub struct Experiences {
    pub resolution: usize,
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
    pub fn len(&self) -> usize {
        self.episode.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episode.is_empty()
    }

    pub fn heightmap(&self, row: usize) -> &[f32] {
        let n = self.resolution * self.resolution;
        &self.heightmap[row * n..(row + 1) * n]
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

/// Reads the training columns of an experience table whose heightmaps must be
/// `resolution` x `resolution`.
pub fn load_experiences(path: &Path, resolution: usize) -> Result<Experiences> {
    let mut reader = ProjectedTable::open(path, &TRAINING_COLUMNS)?;
    let input = |problem: String| Error::Input {
        path: path.to_path_buf(),
        problem,
    };
    let mut out = Experiences {
        resolution,
        ..Default::default()
    };
    while let Some(batch) = reader.next_batch()? {
        let column = |name: &str| reader.column(&batch, name).cloned();
        let wrong = |name: &str| input(format!("column `{name}` has an unexpected type"));
        macro_rules! primitive {
            ($name:expr, $ty:ty) => {
                column($name)?.as_primitive_opt::<$ty>().ok_or_else(|| wrong($name))?.values().to_vec()
            };
        }
        out.episode.extend(primitive!("episode_index", UInt32Type));
        let u: Vec<f32> = primitive!("box_u", Float32Type);
        let v: Vec<f32> = primitive!("box_v", Float32Type);
        out.box_uv.extend(u.into_iter().zip(v).map(|(u, v)| [u, v]));
        out.box_side.extend(primitive!("box_side", UInt8Type));
        out.box_width_m.extend(primitive!("box_width_m", Float32Type));
        let k: Vec<u8> = primitive!("action_rot", UInt8Type);
        let r: Vec<u16> = primitive!("action_row", UInt16Type);
        let c: Vec<u16> = primitive!("action_col", UInt16Type);
        for ((k, r), c) in k.into_iter().zip(r).zip(c) {
            if k as u32 >= crate::sim::ROTATIONS || r as usize >= resolution || c as usize >= resolution {
                return Err(input(format!(
                    "has an action ({k}, {r}, {c}) outside the {resolution} x {resolution} x 16 action space"
                )));
            }
            out.action.push((k as u32, r as u32, c as u32));
        }
        out.reward_change.extend(primitive!("reward_change", Float32Type));
        out.reward_push.extend(primitive!("reward_push", Float32Type));
        let terminated = column("terminated")?;
        let terminated = terminated.as_boolean_opt().ok_or_else(|| wrong("terminated"))?;
        out.terminated.extend((0..terminated.len()).map(|i| terminated.value(i)));
        out.heightmap
            .extend(flat_heightmaps(column("heightmap")?.as_ref(), path, "heightmap", resolution)?);
        out.next_heightmap
            .extend(flat_heightmaps(column("next_heightmap")?.as_ref(), path, "next_heightmap", resolution)?);
    }
    if out.is_empty() {
        return Err(input("holds no experiences".into()));
    }
    Ok(out)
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
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (row, episode) in episodes.iter().enumerate() {
        if validation.contains(episode) {
            val.push(row);
        } else {
            train.push(row);
        }
    }
    Ok((train, val))
}

#[cfg(test)]
mod tests {
    use super::*;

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
