//! File formats shared by the stages: the MCAP episode log (writer, recorder of the episode loop,
//! reader), Parquet helpers and our
//! protobuf messages.

pub mod collection;
pub mod episode_log;
pub mod episode_recorder;
pub mod evaluation;
pub mod experience;
pub mod metrics;
pub mod episode_read;
pub mod parquet_pages;
pub mod parquet_read;
pub mod parquet_write;

/// Our own messages, generated at build time from `schemas/pushbox.proto`.
pub mod proto {
    #![allow(clippy::all, missing_docs)]
    include!(concat!(env!("OUT_DIR"), "/pushbox.rs"));
}
