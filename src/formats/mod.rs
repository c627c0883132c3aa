//! File formats shared by the stages: the MCAP episode log and our protobuf messages.

pub mod episode_log;

/// Our own messages, generated at build time from `schemas/pushbox.proto`.
pub mod proto {
    #![allow(clippy::all, missing_docs)]
    include!(concat!(env!("OUT_DIR"), "/pushbox.rs"));
}
