//! Commands beside the pipeline: `inspect` (a human summary of any pushbox file) and `bench`
//! (speed measurements).

pub mod bench;
pub mod inspect;
