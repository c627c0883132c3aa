//! What every output records about how it was made: pushbox version, git revision, and the
//! sha256 sums that identify inputs and outputs.

use std::sync::OnceLock;

use sha2::{Digest, Sha256};

/// The pushbox version of this binary.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// Environment variable whose value, when set and not empty, is recorded instead of the build's
/// git revision. Outputs of two builds then compare byte for byte (the golden-output test uses
/// it). Nothing else changes: the revision is provenance only.
pub const RECORDED_REVISION_VAR: &str = "PUSHBOX_RECORDED_REVISION";

/// The git revision the binary was built from, when the build could tell.
pub fn build_revision() -> &'static str {
    option_env!("PUSHBOX_GIT_REVISION").unwrap_or("unknown")
}

/// The revision that outputs record: `PUSHBOX_RECORDED_REVISION` when set, else the build's.
pub fn git_revision() -> &'static str {
    static RECORDED: OnceLock<String> = OnceLock::new();
    RECORDED.get_or_init(|| {
        std::env::var(RECORDED_REVISION_VAR)
            .ok()
            .filter(|value| !value.is_empty())
            .unwrap_or_else(|| build_revision().to_string())
    })
}

/// Lowercase hex sha256 of some bytes.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// Lowercase hex sha256 of a file, read in a stream (tables can be large).
pub fn file_sha256(path: &std::path::Path) -> crate::error::Result<String> {
    let mut file = std::fs::File::open(path).map_err(|e| crate::error::Error::io(path, e))?;
    let mut hasher = Sha256::new();
    std::io::copy(&mut file, &mut hasher).map_err(|e| crate::error::Error::io(path, e))?;
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}
