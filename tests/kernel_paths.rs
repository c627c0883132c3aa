//! The kernel paths (AVX-512, AVX2 + FMA, portable): training the tiny profile through each path
//! this CPU runs gives byte-identical weights, and evaluating a model through each gives the
//! same outputs; the model card records the path and the weights' sha256; a path that does not
//! exist is refused before anything is written.

mod common;

use std::path::Path;

use common::*;
use sha2::{Digest, Sha256};

/// The paths this CPU runs, by asking the binary for each (a path it lacks is refused).
fn runnable_paths() -> Vec<&'static str> {
    let paths: Vec<&str> = ["avx512", "avx2", "portable"]
        .into_iter()
        .filter(|path| pushbox().env("PUSHBOX_KERNEL_PATH", path).args(["config-hash", "--config"]).arg(tiny_config()).arg("train").output().unwrap().status.success())
        .collect();
    println!("kernel paths this CPU runs: {paths:?}");
    assert!(paths.contains(&"portable"), "the portable path runs everywhere");
    paths
}

fn card(model: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(model.join("config.json")).unwrap()).unwrap()
}

#[test]
fn every_kernel_path_trains_the_same_weights_and_evaluates_the_same() {
    let dir = tempfile::tempdir().unwrap();
    let mut weights: Vec<(&str, Vec<u8>)> = Vec::new();
    for path in runnable_paths() {
        let model = dir.path().join(format!("model-{path}"));
        run_ok(train_tiny_command(&model, &[]).env("PUSHBOX_KERNEL_PATH", path));
        let bytes = std::fs::read(model.join("weights.safetensors")).unwrap();
        let card = card(&model);
        assert_eq!(card["result"]["kernel_path"], path, "the card does not record the path");
        assert_eq!(card["result"]["weights_sha256"], format!("{:x}", Sha256::digest(&bytes)), "the card's weights sha256");
        weights.push((path, bytes));
    }
    for (path, bytes) in &weights[1..] {
        assert!(bytes == &weights[0].1, "weights trained on {path} differ from {}'s", weights[0].0);
    }

    let reference = dir.path().join(format!("model-{}", weights[0].0));
    let mut evaluations: Vec<(&str, Vec<(String, Vec<u8>)>)> = Vec::new();
    for (path, _) in &weights {
        let out = dir.path().join(format!("eval-{path}"));
        run_ok(
            pushbox()
                .env("PUSHBOX_KERNEL_PATH", path)
                .args(["evaluate", "--config"])
                .arg(tiny_config())
                .arg("--model")
                .arg(&reference)
                .arg("--out")
                .arg(&out),
        );
        // The summary holds wall-clock timing; everything else must match byte for byte.
        let files = dir_contents(&out).into_iter().filter(|(name, _)| name != "summary.json").collect::<Vec<_>>();
        assert!(!files.is_empty(), "evaluate wrote no per-scenario outputs");
        evaluations.push((path, files));
    }
    for (path, files) in &evaluations[1..] {
        assert!(files == &evaluations[0].1, "the evaluation on {path} differs from {}'s", evaluations[0].0);
    }
}

#[test]
fn an_unknown_kernel_path_is_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    let output = train_tiny_command(&model, &[]).env("PUSHBOX_KERNEL_PATH", "avx9").output().unwrap();
    assert_refused(&output, &["PUSHBOX_KERNEL_PATH", "avx9", "avx512, avx2, portable"]);
    assert!(!model.exists(), "a refused run created its output");
}
