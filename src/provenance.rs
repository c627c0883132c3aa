//! What every output records about how it was made: pushbox version and git revision.

/// The pushbox version of this binary.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// The git revision the binary was built from, when the build could tell.
pub fn git_revision() -> &'static str {
    option_env!("PUSHBOX_GIT_REVISION").unwrap_or("unknown")
}
