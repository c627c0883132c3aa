//! The paper's Table I for an experience table, plus reward summaries, shared by `pushbox stats`
//! and the report. Reads only the scalar columns it needs, so it is cheap on any dataset size.

use std::fmt::Write as _;
use std::path::Path;

use arrow::array::{Array, AsArray};
use arrow::datatypes::{Float32Type, UInt32Type, UInt8Type};
use serde::Serialize;

use crate::error::{Error, Result};
use crate::formats::experience::{column, TableI};
use crate::formats::parquet_read::ProjectedTable;

/// Summary of one reward column.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RewardSummary {
    pub mean: f64,
    pub min: f64,
    pub max: f64,
    pub nonzero: u64,
    pub nan: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct DatasetStats {
    pub file: String,
    pub episodes: u64,
    pub table_i: TableI,
    pub percent: TableIPercent,
    pub rewards: std::collections::BTreeMap<String, RewardSummary>,
    /// The same for the counterfactual probes (`probes.parquet` beside an experience table).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub probes: Option<Box<DatasetStats>>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TableIPercent {
    pub leading_to_changes: f64,
    pub with_object_on_floor: f64,
    pub with_object_in_box: f64,
}

const REWARD_COLUMNS: [&str; 6] = [
    column::REWARD_CHANGE,
    column::REWARD_DIST,
    column::REWARD_BOX,
    column::REWARD_PUSH,
    column::MEAN_DIST,
    column::NEXT_MEAN_DIST,
];

#[derive(Default)]
struct Accumulator {
    sum: f64,
    count: u64,
    min: f64,
    max: f64,
    nonzero: u64,
    nan: u64,
}

impl Accumulator {
    fn add(&mut self, v: f32) {
        if v.is_nan() {
            self.nan += 1;
            return;
        }
        let v = v as f64;
        if self.count == 0 {
            self.min = v;
            self.max = v;
        }
        self.min = self.min.min(v);
        self.max = self.max.max(v);
        self.sum += v;
        self.count += 1;
        self.nonzero += (v != 0.0) as u64;
    }

    fn summary(&self) -> RewardSummary {
        RewardSummary {
            mean: if self.count == 0 { f64::NAN } else { self.sum / self.count as f64 },
            min: self.min,
            max: self.max,
            nonzero: self.nonzero,
            nan: self.nan,
        }
    }
}

/// Computes the statistics of an experiences.parquet file.
pub fn dataset_stats(path: &Path) -> Result<DatasetStats> {
    let mut stats = table_stats(path)?;
    let probes = path.with_file_name(crate::formats::experience::PROBES);
    if path.file_name().is_some_and(|n| n == crate::formats::experience::EXPERIENCES) && probes.is_file() {
        crate::formats::experience::check_probes_belong(path, &probes)?;
        stats.probes = Some(Box::new(table_stats(&probes)?));
    }
    Ok(stats)
}

/// Table I and the reward summaries of one table (experiences or probes).
fn table_stats(path: &Path) -> Result<DatasetStats> {
    let mut wanted: Vec<&str> = vec![column::EPISODE_INDEX, column::NEW_IN_BOX, column::NEW_ON_FLOOR];
    wanted.extend(REWARD_COLUMNS);
    let mut reader = ProjectedTable::open(path, &wanted)?;
    let input = |problem: String| Error::Input {
        path: path.to_path_buf(),
        problem,
    };
    let mut table = TableI::default();
    let mut accumulators: Vec<Accumulator> = REWARD_COLUMNS.iter().map(|_| Accumulator::default()).collect();
    let mut episodes = std::collections::BTreeSet::new();
    while let Some(batch) = reader.next_batch()? {
        let column = |name: &str| reader.column(&batch, name);
        let type_error = |name: &str| input(format!("column `{name}` has an unexpected type"));
        let change = column(column::REWARD_CHANGE)?
            .as_primitive_opt::<Float32Type>()
            .ok_or_else(|| type_error(column::REWARD_CHANGE))?;
        let in_box = column(column::NEW_IN_BOX)?.as_primitive_opt::<UInt8Type>().ok_or_else(|| type_error(column::NEW_IN_BOX))?;
        let on_floor = column(column::NEW_ON_FLOOR)?
            .as_primitive_opt::<UInt8Type>()
            .ok_or_else(|| type_error(column::NEW_ON_FLOOR))?;
        let episode = column(column::EPISODE_INDEX)?
            .as_primitive_opt::<UInt32Type>()
            .ok_or_else(|| type_error(column::EPISODE_INDEX))?;
        table.pushes += batch.num_rows() as u64;
        table.leading_to_changes += change.values().iter().filter(|&&v| v > 0.0).count() as u64;
        table.with_object_in_box += in_box.values().iter().filter(|&&v| v > 0).count() as u64;
        table.with_object_on_floor += on_floor.values().iter().filter(|&&v| v > 0).count() as u64;
        episodes.extend(episode.values().iter().copied());
        for (acc, name) in accumulators.iter_mut().zip(REWARD_COLUMNS) {
            let values = column(name)?.as_primitive_opt::<Float32Type>().ok_or_else(|| type_error(name))?;
            if values.null_count() > 0 {
                return Err(input(format!("column `{name}` has nulls")));
            }
            values.values().iter().for_each(|&v| acc.add(v));
        }
    }
    let percent = |n: u64| if table.pushes == 0 { 0.0 } else { 100.0 * n as f64 / table.pushes as f64 };
    Ok(DatasetStats {
        file: path.display().to_string(),
        episodes: episodes.len() as u64,
        percent: TableIPercent {
            leading_to_changes: percent(table.leading_to_changes),
            with_object_on_floor: percent(table.with_object_on_floor),
            with_object_in_box: percent(table.with_object_in_box),
        },
        table_i: table,
        rewards: REWARD_COLUMNS
            .iter()
            .zip(&accumulators)
            .map(|(name, acc)| (name.to_string(), acc.summary()))
            .collect(),
        probes: None,
    })
}

impl DatasetStats {
    /// The human table: Table I as the paper prints it, then the reward columns.
    pub fn render(&self) -> String {
        let t = &self.table_i;
        let p = &self.percent;
        let mut out = String::new();
        let _ = writeln!(out, "{} ({} episodes)\n", self.file, self.episodes);
        let _ = writeln!(out, "TABLE I  DATASET");
        let _ = writeln!(out, "Total number of pushes                          {}", t.pushes);
        let _ = writeln!(out, "- leading to changes                            {} ({:.1}%)", t.leading_to_changes, p.leading_to_changes);
        let _ = writeln!(
            out,
            "- where at least one object fell to the ground  {} ({:.1}%)",
            t.with_object_on_floor, p.with_object_on_floor
        );
        let _ = writeln!(
            out,
            "- where at least one object fell into the box   {} ({:.1}%)",
            t.with_object_in_box, p.with_object_in_box
        );
        let _ = writeln!(out, "\n{:<16} {:>10} {:>10} {:>10} {:>9} {:>6}", "column", "mean", "min", "max", "nonzero", "NaN");
        for (name, r) in &self.rewards {
            let _ = writeln!(
                out,
                "{name:<16} {:>10.4} {:>10.4} {:>10.4} {:>9} {:>6}",
                r.mean, r.min, r.max, r.nonzero, r.nan
            );
        }
        if let Some(probes) = &self.probes {
            let _ = writeln!(out, "\nCOUNTERFACTUAL PROBES (probes.parquet), beside the performed pushes above");
            out.push_str(&probes.render().replacen("TABLE I  DATASET", "TABLE I  PROBES", 1));
        }
        out
    }
}
