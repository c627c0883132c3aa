//! The collection contract between `simulate` and its readers: episode log names and the typed
//! run manifest `simulate.json`, written once every episode is finished (schemas/README.md).

use serde::{Deserialize, Serialize};

use crate::sim::episode::EpisodeSummary;

/// Name of the run manifest written beside the logs once every episode is finished.
pub const MANIFEST: &str = "simulate.json";

fn is_zero(value: &u64) -> bool {
    *value == 0
}

/// The file name of episode `index`.
pub fn episode_file_name(index: u32) -> String {
    format!("episode-{index:06}.mcap")
}

/// The manifest of a finished run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    pub pushbox_version: String,
    pub git_revision: String,
    pub config_path: String,
    pub config_file_sha256: String,
    pub config_sha256: String,
    pub seed: u64,
    pub episodes: u32,
    /// "i/n" when this run is one shard of a larger collection.
    pub shard: Option<String>,
    /// Episode indices this run simulated: [first, end).
    pub first_episode: u32,
    pub end_episode: u32,
    pub pushes: u64,
    pub pushes_with_change: u64,
    pub pushes_into_box: u64,
    pub pushes_onto_floor: u64,
    pub settle_cap_hits: u64,
    /// Counterfactual probe pushes logged on `/probe` (absent without probes).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub probes: u64,
    /// The trained model that picked `simulation.model_push_fraction` of the pushes (`simulate
    /// --model`); absent for the exploration mix alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<crate::formats::evaluation::ModelIdentity>,
    pub episode_files: Vec<EpisodeSummary>,
}

impl RunSummary {
    fn percent(&self, part: u64) -> f64 {
        if self.pushes == 0 {
            0.0
        } else {
            100.0 * part as f64 / self.pushes as f64
        }
    }

    /// The closing summary shown to the user.
    pub fn table(&self) -> String {
        format!(
            "episodes                          {}\n\
             pushes                            {}\n\
             - leading to changes              {} ({:.1}%)\n\
             - a block onto the floor          {} ({:.1}%)\n\
             - a block into the box            {} ({:.1}%)\n\
             settle phases that hit the cap    {}\n",
            self.episodes,
            self.pushes,
            self.pushes_with_change,
            self.percent(self.pushes_with_change),
            self.pushes_onto_floor,
            self.percent(self.pushes_onto_floor),
            self.pushes_into_box,
            self.percent(self.pushes_into_box),
            self.settle_cap_hits,
        ) + &if self.probes > 0 {
            format!("counterfactual probes logged       {}\n", self.probes)
        } else {
            String::new()
        }
    }
}
