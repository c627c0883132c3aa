//! Training's checkpoint: after every epoch the live, best, averaged and target weights, the
//! optimizer and the loop's state go into `checkpoint.tmp/`, which is then swapped in for
//! `checkpoint/` by renames only, so a kill at any moment leaves one complete checkpoint; `--resume`
//! reads it back only when the run's fingerprint (data, [train], [world]) matches.

use std::path::{Path, PathBuf};

use burn::store::{BurnpackStore, ModuleSnapshot};
use serde::{Deserialize, Serialize};

use super::EpochMetrics;
use crate::error::{Error, Result};
use crate::model::saved::{check_complete, PushModel};

const CHECKPOINT_DIR: &str = "checkpoint";
const STATE_FILE: &str = "state.json";
const MODEL_CHECKPOINT: &str = "model.bpk";
const BEST_CHECKPOINT: &str = "best.bpk";
const AVERAGE_CHECKPOINT: &str = "average.bpk";
const TARGET_CHECKPOINT: &str = "target.bpk";
const OPTIMIZER_CHECKPOINT: &str = "optimizer.bpk";

/// What is saved after every epoch to resume from.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct CheckpointState {
    pub(super) fingerprint: String,
    pub(super) epochs_done: u32,
    pub(super) optimizer_steps: u64,
    pub(super) best_epoch: u32,
    pub(super) best_validation_loss: f64,
    pub(super) epochs_without_improvement: u32,
    pub(super) train_seconds: f64,
    pub(super) metrics: Vec<EpochMetrics>,
}

/// The weights a checkpoint holds besides the optimizer.
pub(super) struct CheckpointModels<'a> {
    /// The live weights (an inference copy).
    pub(super) live: &'a PushModel,
    pub(super) best: &'a PushModel,
    pub(super) target: Option<&'a PushModel>,
    pub(super) average: Option<&'a PushModel>,
}

/// Where the previous checkpoint is set aside while the next one is swapped in.
const SET_ASIDE_DIR: &str = "checkpoint.old";

/// Whether a name in a model directory belongs to the checkpoint (a finished, a half-written or
/// a set-aside one).
pub(super) fn is_checkpoint_entry(name: &str) -> bool {
    name == CHECKPOINT_DIR || name == format!("{CHECKPOINT_DIR}.tmp") || name == SET_ASIDE_DIR
}

/// What identifies a run for `--resume`: its data and every setting that shapes the weights.
pub(super) use crate::model::saved::run_fingerprint as fingerprint;

/// The checkpoint to resume from in model directory `out` (the finished one, else a complete
/// `checkpoint.tmp/` a kill left), refused when its run's fingerprint differs.
pub(super) fn find(out: &Path, fingerprint: &str) -> Result<(PathBuf, CheckpointState)> {
    let dir = [out.join(CHECKPOINT_DIR), out.join(format!("{CHECKPOINT_DIR}.tmp"))]
        .into_iter()
        .find(|dir| dir.join(STATE_FILE).is_file())
        .ok_or_else(|| Error::Output {
            path: out.to_path_buf(),
            problem: "holds no checkpoint to resume from (checkpoint/state.json); start without --resume".into(),
        })?;
    let text = std::fs::read_to_string(dir.join(STATE_FILE)).map_err(|e| Error::io(dir.join(STATE_FILE), e))?;
    let state: CheckpointState = serde_json::from_str(&text).map_err(|e| Error::Input {
        path: dir.join(STATE_FILE),
        problem: format!("is not a pushbox checkpoint: {e}"),
    })?;
    if state.fingerprint != fingerprint {
        return Err(Error::Output {
            path: out.to_path_buf(),
            problem: "holds a checkpoint of a run with other data or [train]/[world] settings; resume with the \
                      same --data, config and flags, or start over with --force"
                .into(),
        });
    }
    Ok((dir, state))
}

/// Loads a checkpoint's weights into the models (target and average where the run has them).
pub(super) fn load_models(
    dir: &Path,
    live: &mut PushModel,
    best: &mut PushModel,
    target: Option<&mut PushModel>,
    average: Option<&mut PushModel>,
) -> Result<()> {
    load_burnpack(live, &dir.join(MODEL_CHECKPOINT))?;
    load_burnpack(best, &dir.join(BEST_CHECKPOINT))?;
    if let Some(target) = target {
        load_burnpack(target, &dir.join(TARGET_CHECKPOINT))?;
    }
    if let Some(average) = average {
        load_burnpack(average, &dir.join(AVERAGE_CHECKPOINT))?;
    }
    Ok(())
}

/// The optimizer's file in a checkpoint directory.
pub(super) fn optimizer_path(dir: &Path) -> PathBuf {
    dir.join(OPTIMIZER_CHECKPOINT)
}

/// Writes the checkpoint into `checkpoint.tmp/` and swaps it in, so a kill at any moment leaves
/// one complete checkpoint where [`find`] looks.
///
/// The swap is two renames: `checkpoint/` to `checkpoint.old/`, then `checkpoint.tmp/` (whose
/// state.json, written last, marks it complete) to `checkpoint/`; only then is the old one
/// removed. `checkpoint/` is thus never a directory being deleted: removed in place, a kill
/// could leave it with its state.json but without some weights, and `find` would take it. A kill
/// between the renames leaves the complete `checkpoint.tmp/`, which `find` takes.
pub(super) fn save(out: &Path, models: CheckpointModels, optimizer: &[u8], state: &CheckpointState) -> Result<()> {
    let dir = out.join(CHECKPOINT_DIR);
    let temp = crate::output::temp_path(&dir);
    if temp.exists() {
        std::fs::remove_dir_all(&temp).map_err(|e| Error::io(&temp, e))?;
    }
    std::fs::create_dir_all(&temp).map_err(|e| Error::io(&temp, e))?;
    let write = |name: &str, bytes: &[u8]| std::fs::write(temp.join(name), bytes).map_err(|e| Error::io(temp.join(name), e));
    write(MODEL_CHECKPOINT, &burnpack_bytes(models.live)?)?;
    write(BEST_CHECKPOINT, &burnpack_bytes(models.best)?)?;
    if let Some(target) = models.target {
        write(TARGET_CHECKPOINT, &burnpack_bytes(target)?)?;
    }
    if let Some(average) = models.average {
        write(AVERAGE_CHECKPOINT, &burnpack_bytes(average)?)?;
    }
    write(OPTIMIZER_CHECKPOINT, optimizer)?;
    write(STATE_FILE, &serde_json::to_vec_pretty(state).expect("state serializes"))?;
    let set_aside = out.join(SET_ASIDE_DIR);
    remove_dir(&set_aside)?;
    if dir.exists() {
        std::fs::rename(&dir, &set_aside).map_err(|e| Error::io(&dir, e))?;
    }
    std::fs::rename(&temp, &dir).map_err(|e| Error::io(&dir, e))?;
    remove_dir(&set_aside)
}

/// Removes `dir` and all it holds, when it exists.
fn remove_dir(dir: &Path) -> Result<()> {
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    Ok(())
}

/// Removes the checkpoint once the model directory is complete, with a set-aside one a kill left.
pub(super) fn remove(out: &Path) -> Result<()> {
    remove_dir(&out.join(CHECKPOINT_DIR))?;
    remove_dir(&out.join(SET_ASIDE_DIR))
}


fn burnpack_bytes(model: &PushModel) -> Result<Vec<u8>> {
    let mut store = BurnpackStore::from_bytes(None);
    model
        .save_into(&mut store)
        .map_err(|e| Error::Invalid(format!("cannot serialize a checkpoint: {e}")))?;
    let bytes = store
        .get_bytes()
        .map_err(|e| Error::Invalid(format!("cannot serialize a checkpoint: {e}")))?;
    Ok(bytes.to_vec())
}

/// Reads the whole file first: a file-backed store reads tensor data lazily, and the next
/// checkpoint's swap removes the files a resumed run was loaded from.
fn load_burnpack(model: &mut PushModel, path: &Path) -> Result<()> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let mut store = BurnpackStore::from_bytes(Some(burn::tensor::Bytes::from_bytes_vec(bytes)));
    let result = model.load_from(&mut store).map_err(|e| Error::Input {
        path: path.to_path_buf(),
        problem: format!("is not a readable checkpoint: {e}"),
    })?;
    check_complete(path, &result)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(fingerprint: &str, epochs_done: u32) -> CheckpointState {
        CheckpointState {
            fingerprint: fingerprint.into(),
            epochs_done,
            optimizer_steps: 0,
            best_epoch: 1,
            // Saved checkpoints always hold a finite loss: one is written after an epoch's
            // validation, which fails on a non-finite loss (JSON has no infinity).
            best_validation_loss: 1.5,
            epochs_without_improvement: 0,
            train_seconds: 0.0,
            metrics: Vec::new(),
        }
    }

    fn write_state(dir: &Path, state: &CheckpointState) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join(STATE_FILE), serde_json::to_vec(state).unwrap()).unwrap();
    }

    /// The state's losses come back from state.json with the bits they were written with, so a
    /// resumed run's metrics equal an uninterrupted run's byte for byte (serde_json's default
    /// float parsing is off by an ulp for some values; `float_roundtrip` makes it exact).
    #[test]
    fn the_state_file_round_trips_every_float_bit_for_bit() {
        let mut x = 0x9E37_79B9_7F4A_7C15u64;
        let values: Vec<f64> = (0..20_000)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                // Loss-like magnitudes, every mantissa bit random.
                f64::from_bits((x & 0x000F_FFFF_FFFF_FFFF) | (1019u64 + (x >> 60)) << 52)
            })
            .collect();
        let mut original = state("run", 1);
        original.best_validation_loss = values[0];
        original.train_seconds = values[1];
        let text = serde_json::to_string_pretty(&(&original, &values)).unwrap();
        let (back, back_values): (CheckpointState, Vec<f64>) = serde_json::from_str(&text).unwrap();
        assert_eq!(back.best_validation_loss.to_bits(), original.best_validation_loss.to_bits());
        let differing = values.iter().zip(&back_values).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        assert_eq!(differing, 0, "{differing} of {} values changed through JSON", values.len());
    }

    #[test]
    fn resume_finds_the_checkpoint_of_the_same_run_only() {
        let out = tempfile::tempdir().unwrap();
        let missing = find(out.path(), "abc").unwrap_err().to_string();
        assert!(missing.contains("no checkpoint to resume from"), "{missing}");

        // A kill between writing checkpoint.tmp/ and swapping it in leaves only the temporary one.
        write_state(&out.path().join("checkpoint.tmp"), &state("abc", 2));
        let (dir, found) = find(out.path(), "abc").unwrap();
        assert_eq!((dir.file_name().unwrap().to_str().unwrap(), found.epochs_done), ("checkpoint.tmp", 2));

        // The finished checkpoint wins over a leftover temporary one.
        write_state(&out.path().join(CHECKPOINT_DIR), &state("abc", 3));
        let (dir, found) = find(out.path(), "abc").unwrap();
        assert_eq!((dir.file_name().unwrap().to_str().unwrap(), found.epochs_done), ("checkpoint", 3));

        let other = find(out.path(), "xyz").unwrap_err().to_string();
        assert!(other.contains("other data or [train]/[world] settings"), "{other}");

        std::fs::write(out.path().join(CHECKPOINT_DIR).join(STATE_FILE), b"{").unwrap();
        let broken = find(out.path(), "abc").unwrap_err().to_string();
        assert!(broken.contains("is not a pushbox checkpoint"), "{broken}");

        // A kill while the set-aside checkpoint was being removed: it is never read.
        write_state(&out.path().join(SET_ASIDE_DIR), &state("abc", 1));
        std::fs::write(out.path().join(CHECKPOINT_DIR).join(STATE_FILE), serde_json::to_vec(&state("abc", 4)).unwrap()).unwrap();
        let (dir, found) = find(out.path(), "abc").unwrap();
        assert_eq!((dir.file_name().unwrap().to_str().unwrap(), found.epochs_done), ("checkpoint", 4));

        remove(out.path()).unwrap();
        assert!(!out.path().join(CHECKPOINT_DIR).exists() && !out.path().join(SET_ASIDE_DIR).exists());
        assert!(["checkpoint", "checkpoint.tmp", "checkpoint.old"].iter().all(|name| is_checkpoint_entry(name)));
        assert!(!is_checkpoint_entry("config.json"));
    }

    #[test]
    fn the_fingerprint_follows_data_and_settings() {
        let train = crate::config::TrainConfig::default();
        let world = crate::config::WorldConfig::default();
        let base = fingerprint(&train, &world, "data-a");
        assert_eq!(base, fingerprint(&train, &world, "data-a"));
        assert_ne!(base, fingerprint(&train, &world, "data-b"));
        let other = crate::config::TrainConfig { seed: train.seed + 1, ..train.clone() };
        assert_ne!(base, fingerprint(&other, &world, "data-a"));
    }
}
