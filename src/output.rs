//! Output hygiene shared by the stages: prepare an output directory (refuse to clobber, clear
//! stale temporary files) and write small files atomically (temporary name, then rename).

use std::path::Path;

use crate::error::{Error, Result};

/// Suffix of files still being written.
pub const TEMP_SUFFIX: &str = ".tmp";

/// Makes `dir` ready for a stage's outputs. Leftover temporary files of an interrupted run are
/// removed. Existing files are refused unless `force`, and then only files the stage owns
/// (`owned(name)`) are removed: anything else stops the run, so a mistyped `--out` never deletes
/// foreign data.
pub fn prepare_dir(dir: &Path, force: bool, owned: impl Fn(&str) -> bool) -> Result<()> {
    create_out_dir(dir)?;
    let mut existing = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.ends_with(TEMP_SUFFIX) && owned(name.trim_end_matches(TEMP_SUFFIX)) {
            let path = entry.path();
            let removed = if path.is_dir() {
                std::fs::remove_dir_all(&path)
            } else {
                std::fs::remove_file(&path)
            };
            removed.map_err(|e| Error::io(&path, e))?;
            tracing::info!("removed {} left by an interrupted run", entry.path().display());
        } else {
            existing.push((name, entry.path()));
        }
    }
    if existing.is_empty() {
        return Ok(());
    }
    if !force {
        return Err(Error::Output {
            path: dir.to_path_buf(),
            problem: format!(
                "is not empty ({} entries, e.g. {}); choose another --out or pass --force to replace its outputs",
                existing.len(),
                existing[0].0
            ),
        });
    }
    if let Some((name, _)) = existing.iter().find(|(name, _)| !owned(name)) {
        return Err(Error::Output {
            path: dir.to_path_buf(),
            problem: format!("holds `{name}`, which this stage did not write; refusing to replace it even with --force"),
        });
    }
    for (_, path) in existing {
        let removed = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        removed.map_err(|e| Error::io(&path, e))?;
    }
    Ok(())
}

/// Creates the output directory `dir` (and its parents); an existing file there is refused by
/// name rather than with the bare "File exists" of the system call.
pub fn create_out_dir(dir: &Path) -> Result<()> {
    if dir.exists() && !dir.is_dir() {
        return Err(Error::Output {
            path: dir.to_path_buf(),
            problem: "is a file, not a directory: --out names the directory the stage writes its outputs into".into(),
        });
    }
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))
}

/// The temporary name an output is written under until it is complete: `<path>.tmp`.
pub fn temp_path(path: &Path) -> std::path::PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(TEMP_SUFFIX);
    std::path::PathBuf::from(name)
}

/// Writes `bytes` to `path` through a temporary file renamed into place when complete.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let temp = temp_path(path);
    std::fs::write(&temp, bytes).map_err(|e| Error::io(&temp, e))?;
    std::fs::rename(&temp, path).map_err(|e| Error::io(path, e))
}
