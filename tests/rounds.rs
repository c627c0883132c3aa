//! Iterated collection on the tiny profile: a round of episodes driven by a trained model
//! (`simulate --model`), both rounds extracted into one dataset (`extract --episodes A
//! --episodes B`), and a retraining that starts from the round-1 weights (`train --init`).

mod common;

use std::path::{Path, PathBuf};

use common::*;

/// The committed tiny model (trained on the committed tiny dataset).
fn tiny_model() -> PathBuf {
    repo_root().join("fixtures/tiny/model")
}

/// A tiny config with two probes per state whose driving model picks `fraction` of the pushes.
fn round_config(dir: &Path, fraction: f64) -> PathBuf {
    let base = tiny_config_with_probes(dir, 2);
    let text = std::fs::read_to_string(&base).unwrap();
    let line = "probes_per_state = 2";
    let path = dir.join(format!("round-{fraction}.toml"));
    std::fs::write(&path, text.replacen(line, &format!("{line}\nmodel_push_fraction = {fraction}"), 1)).unwrap();
    path
}

/// Round 2 of two-episode rounds (episodes 2 and 3) with the tiny model driving.
fn model_round(out: &Path, config: &Path, jobs: &str) -> std::process::Output {
    let model = tiny_model();
    let flags = ["--episodes", "2", "--round", "2", "--jobs", jobs, "--model", model.to_str().unwrap()];
    run_ok(&mut simulate_command(out, config, &flags))
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn parquet_rows(path: &Path) -> Vec<serde_json::Value> {
    let output = run_ok(
        std::process::Command::new(python())
            .arg(repo_root().join("tests/checkers/dump_parquet.py"))
            .arg(path),
    );
    let table: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    table["rows"].as_array().unwrap().clone()
}

fn sha256_of(path: &Path) -> String {
    use sha2::Digest;
    format!("{:x}", sha2::Sha256::digest(std::fs::read(path).unwrap()))
}

fn sources(rows: &[serde_json::Value]) -> Vec<String> {
    rows.iter().map(|r| r["action_source"].as_str().unwrap().to_string()).collect()
}

#[test]
fn a_model_driven_round_is_reproducible_records_its_model_and_mixes_in_exploration() {
    let dir = tempfile::tempdir().unwrap();
    let mixed = round_config(dir.path(), 0.5);
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    model_round(&a, &mixed, "1");
    model_round(&b, &mixed, "2");
    assert_eq!(dir_contents(&a), dir_contents(&b), "a model-driven round depends on the thread count");

    let manifest = json(&a.join("simulate.json"));
    assert_eq!(manifest["model"]["weights_sha256"], sha256_of(&tiny_model().join("weights.safetensors")));
    assert_eq!(manifest["first_episode"], 2);
    assert!(a.join("episode-000002.mcap").is_file() && a.join("episode-000003.mcap").is_file());

    // Both rounds in one dataset: episodes 0 and 1 by exploration, 2 and 3 by the model and
    // exploration, each push labelled with its source.
    let first = dir.path().join("first");
    simulate(&first, &tiny_config_with_probes(dir.path(), 2), 2, 1);
    let data = dir.path().join("data");
    run_ok(pushbox().args(["extract", "--episodes"]).arg(&first).arg("--episodes").arg(&a).arg("--out").arg(&data));
    let inputs = json(&data.join("dataset.json"))["provenance"]["inputs"].as_array().unwrap().clone();
    let driven: Vec<bool> = inputs.iter().map(|i| i.get("driving_model_sha256").is_some()).collect();
    assert_eq!(driven, [false, false, true, true]);
    assert_eq!(inputs[2]["driving_model_sha256"], manifest["model"]["weights_sha256"]);
    let episodes = parquet_rows(&data.join("episodes.parquet"));
    let indices: Vec<u64> = episodes.iter().map(|e| e["episode_index"].as_u64().unwrap()).collect();
    assert_eq!(indices, [0, 1, 2, 3]);
    let rows = parquet_rows(&data.join("experiences.parquet"));
    let round_two: Vec<serde_json::Value> = rows.iter().filter(|r| r["episode_index"].as_u64().unwrap() >= 2).cloned().collect();
    let round_one: Vec<serde_json::Value> = rows.iter().filter(|r| r["episode_index"].as_u64().unwrap() < 2).cloned().collect();
    assert!(sources(&round_one).iter().all(|s| s != "policy"), "the first round has model pushes");
    let two = sources(&round_two);
    assert!(two.iter().any(|s| s == "policy"), "the model never pushed: {two:?}");
    assert!(two.iter().any(|s| s != "policy"), "at fraction 0.5 the exploration never pushed: {two:?}");
    assert!(data.join("probes.parquet").is_file());

    // Fraction 1: every push is the model's.
    let only_model = dir.path().join("only-model");
    model_round(&only_model, &round_config(dir.path(), 1.0), "2");
    let data = dir.path().join("data-only-model");
    run_ok(pushbox().args(["extract", "--episodes"]).arg(&only_model).arg("--out").arg(&data));
    let all = sources(&parquet_rows(&data.join("experiences.parquet")));
    assert!(!all.is_empty() && all.iter().all(|s| s == "policy"), "{all:?}");
}

#[test]
fn rounds_with_the_same_episode_indices_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    simulate(&a, &tiny_config(), 1, 1);
    simulate(&b, &tiny_config(), 1, 2);
    let out = dir.path().join("data");
    let output = pushbox()
        .args(["extract", "--episodes"])
        .arg(&a)
        .arg("--episodes")
        .arg(&b)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_refused(&output, &["episode-000000.mcap", "duplicate"]);
    assert!(!out.join("experiences.parquet").exists());
}

#[test]
fn a_model_that_cannot_drive_is_refused_before_the_output_is_touched() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    simulate(&out, &tiny_config(), 1, 1);
    let before = dir_contents(&out);
    let run = |model: &Path, config: &Path| {
        simulate_command(&out, config, &["--force", "--model", model.to_str().unwrap()]).output().unwrap()
    };
    let missing = dir.path().join("no-such-model");
    assert_refused(&run(&missing, &tiny_config()), &["no-such-model", "does not exist"]);
    // A world of another resolution than the model's.
    let other = dir.path().join("other.toml");
    let text = std::fs::read_to_string(tiny_config()).unwrap();
    let resolution = text.lines().find(|l| l.starts_with("heightmap_resolution")).unwrap();
    std::fs::write(&other, text.replacen(resolution, "heightmap_resolution = 48", 1)).unwrap();
    assert_refused(&run(&tiny_model(), &other), &["config.json", "world.heightmap_resolution = 48"]);
    assert_eq!(dir_contents(&out), before, "a refused run changed --out");
}

fn train(out: &Path, extra: &[&str]) -> std::process::Output {
    train_tiny_command(out, &[&["--force"], extra].concat()).output().unwrap()
}

#[test]
fn a_warm_start_begins_from_the_given_weights_reproducibly_and_is_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let init = tiny_model();
    let init_arg = init.to_str().unwrap();
    let (warm, again, fresh) = (dir.path().join("warm"), dir.path().join("again"), dir.path().join("fresh"));
    // Seed 2 alone would validate on another episode than the init model's.
    for (out, extra) in [
        (&warm, vec!["--init", init_arg, "--seed", "2"]),
        (&again, vec!["--init", init_arg, "--seed", "2", "--jobs", "1"]),
        (&fresh, vec!["--seed", "2"]),
    ] {
        let output = train(out, &extra);
        assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    }
    let weights = |d: &Path| std::fs::read(d.join("weights.safetensors")).unwrap();
    assert_eq!(weights(&warm), weights(&again), "a warm start is not reproducible");
    // The same seed from a fresh initialization: only the starting weights differ.
    assert_ne!(weights(&warm), weights(&fresh), "--init did not change the starting weights");
    let card = json(&warm.join("config.json"));
    assert_eq!(card["init"]["weights_sha256"], sha256_of(&init.join("weights.safetensors")));
    assert!(json(&fresh.join("config.json")).get("init").is_none());
    // The same logs: the earlier model's validation episodes stay unseen.
    let init_card = json(&init.join("config.json"));
    assert_ne!(json(&fresh.join("config.json"))["data"]["validation_episodes"], init_card["data"]["validation_episodes"]);
    assert_eq!(card["data"]["validation_episodes"], init_card["data"]["validation_episodes"]);
    assert_eq!(card["data"]["train_episodes"], init_card["data"]["train_episodes"]);
    // Its weights belong to its card (the warm start is part of the run's fingerprint).
    run_ok(
        pushbox()
            .args(["evaluate", "--config"])
            .arg(tiny_config())
            .arg("--model")
            .arg(&warm)
            .arg("--out")
            .arg(dir.path().join("eval"))
            .args(["--scenarios", "1", "--record", "0"]),
    );

    // Another network than the init's.
    let output = train(&dir.path().join("shead"), &["--init", init_arg, "--model", "shead"]);
    assert_refused(&output, &["config.json", "--init"]);
}

#[test]
fn bad_round_flags_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let refused = |flags: &[&str], wanted: &[&str]| {
        assert_refused(&simulate_command(&out, &tiny_config(), flags).output().unwrap(), wanted);
        assert!(!out.exists(), "a refused run created --out");
    };
    refused(&["--round", "0"], &["--round 0", "count from 1"]);
    refused(&["--round", "2", "--shard", "0/2"], &["--round", "--shard"]);
    refused(&["--round", "3", "--episodes", "2000000000"], &["--round 3", "more than a run can hold"]);
}
