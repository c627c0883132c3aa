//! The pipeline's stages, in the order data flows through them: `simulate` (MCAP episode logs),
//! `extract` (Parquet experience tables), `train` (a model directory), `evaluate` (held-out
//! scenarios) and `report` (the paper's tables and figures). Each reads files and writes files.

pub mod simulate;
pub mod extract;
pub mod train;
pub mod evaluate;
pub mod report;
