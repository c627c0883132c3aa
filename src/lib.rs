//! pushbox: a data-pipeline toolkit that reproduces Ewerton et al.'s target-parameterized
//! multi-head DQN for pushing objects into a box. Each stage reads files and writes files:
//!
//! `stages::simulate` -> episode logs -> `stages::extract` -> experience tables ->
//! `stages::train` -> model directory -> `stages::evaluate` -> evaluation -> `stages::report`.
//!
//! The stages share a core: `sim` (the world and the episode loop), `formats` (every file's
//! contract: MCAP logs, Parquet tables, manifests and summaries), `rewards` (the paper's rewards),
//! `model` (the networks, their losses, data and kernels), `stats` (Table I of a dataset), `config`,
//! `provenance`, `output` (atomic writes) and `progress`. `tools` holds `inspect` and `bench`.
//! The `pushbox` binary is a thin CLI over this library.

pub mod config;
pub mod error;
pub mod formats;
pub mod model;
pub mod output;
pub mod progress;
pub mod provenance;
pub mod rewards;
pub mod seed;
pub mod sim;
pub mod stages;
pub mod stats;
pub mod tools;

pub use error::{Error, Result};
