//! Commands beside the pipeline: `inspect` (a human summary of any pushbox file), `stats` (the
//! paper's Table I of an experience table) and `bench` (speed measurements).

pub mod bench;
pub mod inspect;
pub mod stats;
