//! pushbox: a data-pipeline toolkit that reproduces Ewerton et al.'s target-parameterized
//! multi-head DQN for pushing objects into a box. Each stage reads files and writes files; this
//! library holds the stages and the shared core (world, formats, provenance); the `pushbox`
//! binary is a thin CLI over it.

pub mod bench;
pub mod config;
pub mod extract;
pub mod error;
pub mod evaluate;
pub mod formats;
pub mod inspect;
pub mod model;
pub mod output;
pub mod progress;
pub mod provenance;
pub mod report;
pub mod rewards;
pub mod seed;
pub mod sim;
pub mod simulate;
pub mod stats;
pub mod train;

pub use error::{Error, Result};
