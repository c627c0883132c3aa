//! The committed fixtures (`fixtures/tiny/`, made by `scripts/make-fixtures.sh`) still read:
//! yesterday's logs extract to yesterday's tables byte for byte, yesterday's tables and model load,
//! and the model evaluates and reports. A format change that breaks old files fails here; a
//! deliberate one bumps the format tag and regenerates the fixtures (schemas/README.md).

mod common;

use std::path::{Path, PathBuf};

use common::*;
use sha2::{Digest, Sha256};

fn fixtures() -> PathBuf {
    repo_root().join("fixtures/tiny")
}

/// Copies a fixture directory into `dir` (the fixtures are never written to).
fn copy_fixture(name: &str, dir: &Path) -> PathBuf {
    let target = dir.join(name);
    std::fs::create_dir_all(&target).unwrap();
    for (file, bytes) in dir_contents(&fixtures().join(name)) {
        let path = target.join(&file);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, bytes).unwrap();
    }
    target
}

#[test]
fn committed_logs_extract_to_the_committed_tables_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    copy_fixture("episodes", dir.path());
    run_ok(
        pushbox()
            .current_dir(dir.path())
            .env("PUSHBOX_RECORDED_REVISION", "golden")
            .args(["extract", "--episodes", "episodes", "--out", "data"]),
    );
    let want = dir_contents(&fixtures().join("data"));
    let got = dir_contents(&dir.path().join("data"));
    let names = |files: &[(String, Vec<u8>)]| files.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(&got), names(&want));
    for ((name, got), (_, want)) in got.iter().zip(&want) {
        assert!(got == want, "{name} extracted from the committed logs differs from fixtures/tiny/data/{name}");
    }
}

#[test]
fn committed_logs_tables_and_model_are_inspected() {
    let log = fixtures().join("episodes/episode-000000.mcap");
    let text = String::from_utf8(run_ok(pushbox().arg("inspect").arg(&log)).stdout).unwrap();
    assert!(text.contains("/heightmap") && text.contains("/push"), "{text}");
    let table = fixtures().join("data/experiences.parquet");
    let text = String::from_utf8(run_ok(pushbox().arg("inspect").arg(&table)).stdout).unwrap();
    assert!(text.contains("next_heightmap"), "{text}");
    let text = String::from_utf8(run_ok(pushbox().arg("inspect").arg(fixtures().join("model"))).stdout).unwrap();
    assert!(text.contains("mhead"), "{text}");

    // stats of the committed table agrees with its committed dataset.json.
    let stats = run_ok(pushbox().arg("stats").arg(&table).arg("--json"));
    let stats: serde_json::Value = serde_json::from_slice(&stats.stdout).unwrap();
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixtures().join("data/dataset.json")).unwrap()).unwrap();
    assert_eq!(stats["table_i"], info["table_i"]);
}

#[test]
fn the_committed_model_evaluates_and_reports() {
    // The model card names its data as `data/experiences.parquet`, relative to the folder it was
    // trained in, so the stages run from a copy of that folder.
    let dir = tempfile::tempdir().unwrap();
    copy_fixture("model", dir.path());
    copy_fixture("data", dir.path());
    std::fs::copy(fixtures().join("tiny.toml"), dir.path().join("tiny.toml")).unwrap();
    run_ok(pushbox().current_dir(dir.path()).args(["evaluate", "--config", "tiny.toml", "--model", "model", "--out", "eval/model"]));
    let eval = dir.path().join("eval/model");
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(eval.join("summary.json")).unwrap()).unwrap();
    let weights = std::fs::read(fixtures().join("model/weights.safetensors")).unwrap();
    assert_eq!(summary["model"]["weights_sha256"], format!("{:x}", Sha256::digest(&weights)));
    assert_eq!(summary["scenarios"], 3);
    run_ok(pushbox().current_dir(dir.path()).args(["report", "--out", "report", "eval/model"]));
    let markdown = std::fs::read_to_string(dir.path().join("report/report.md")).unwrap();
    assert!(markdown.contains("| model |") && !markdown.contains("Gap"), "{markdown}");
}

#[test]
fn committed_training_data_trains_to_the_same_weights_twice() {
    // The committed table is a dataset like any other: training on it twice gives one model.
    let dir = tempfile::tempdir().unwrap();
    let data = copy_fixture("data", dir.path());
    let train = |out: &str| {
        run_ok(
            pushbox()
                .args(["train", "--config"])
                .arg(tiny_config())
                .arg("--data")
                .arg(data.join("experiences.parquet"))
                .arg("--out")
                .arg(dir.path().join(out))
                .args(["--epochs", "1"]),
        );
        std::fs::read(dir.path().join(out).join("weights.safetensors")).unwrap()
    };
    assert!(train("a") == train("b"), "two trainings on the committed table differ");
}
