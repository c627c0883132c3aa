//! `pushbox evaluate` on the tiny profile: every baseline, a tiny trained model with recorded
//! rollouts checked by the external MCAP readers, determinism, and bad input.

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::OnceLock;

use common::*;

/// Trains a one-epoch tiny model on the committed tiny dataset into `out`.
fn train_tiny(out: &Path, extra: &[&str]) {
    run_ok(&mut train_tiny_command(out, extra));
}

/// A model trained on the committed tiny dataset (run seed 1), made once for this file.
fn trained_model() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap();
        train_tiny(&dir.path().join("model"), &[]);
        dir
    })
    .path()
}

fn model_dir() -> PathBuf {
    trained_model().join("model")
}

fn evaluate(out: &Path, args: &[&str]) -> Output {
    pushbox()
        .args(["evaluate", "--config"])
        .arg(tiny_config())
        .arg("--out")
        .arg(out)
        .args(args)
        .output()
        .expect("the binary runs")
}

fn evaluate_ok(out: &Path, args: &[&str]) -> Output {
    let output = evaluate(out, args);
    assert!(output.status.success(), "evaluate {args:?} failed:\n{}", String::from_utf8_lossy(&output.stderr));
    output
}

fn parquet_rows(path: &Path) -> serde_json::Value {
    let output = run_ok(
        std::process::Command::new(python())
            .arg(repo_root().join("tests/checkers/dump_parquet.py"))
            .arg(path),
    );
    serde_json::from_slice(&output.stdout).unwrap()
}

fn summary(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap()
}

/// Checks the per-scenario rows against the five-block accounting and the summary's means.
fn check_rows_and_summary(out: &Path, scenarios: usize) -> serde_json::Value {
    let table = parquet_rows(&out.join("scenarios.parquet"));
    let rows = table["rows"].as_array().unwrap();
    assert_eq!(rows.len(), scenarios);
    let summary = summary(out);
    let mut sums = [0.0f64; 4];
    for row in rows {
        let count = |name: &str| row[name].as_u64().unwrap();
        assert_eq!(count("n_obj_b") + count("n_obj_g") + count("n_obj_t"), 5, "{row}");
        assert!(count("n_act") >= 1 && count("n_act") <= 60);
        for (i, name) in ["n_obj_b", "n_obj_g", "n_obj_t", "n_act"].iter().enumerate() {
            sums[i] += count(name) as f64;
        }
        let reason = row["end_reason"].as_str().unwrap();
        assert!(["table_empty", "no_change", "max_pushes"].contains(&reason), "{reason}");
        if count("n_obj_t") == 0 {
            assert_eq!(reason, "table_empty");
        }
    }
    for (i, name) in ["n_obj_b", "n_obj_g", "n_obj_t", "n_act"].iter().enumerate() {
        let metric = &summary["metrics"][name];
        let mean = metric["mean"].as_f64().unwrap();
        assert!((mean - sums[i] / scenarios as f64).abs() < 1e-9, "{name}: {mean} vs rows");
        let [lo, hi] = [metric["ci95"][0].as_f64().unwrap(), metric["ci95"][1].as_f64().unwrap()];
        assert!(lo <= mean + 1e-9 && mean <= hi + 1e-9, "{name}: {lo} <= {mean} <= {hi}");
    }
    let ends: u64 = summary["end_reasons"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(ends, scenarios as u64);
    summary
}

#[test]
fn every_baseline_runs_and_its_summary_agrees_with_its_rows() {
    let dir = tempfile::tempdir().unwrap();
    let mut boxes = Vec::new();
    for policy in ["random", "edge", "toward-box"] {
        let out = dir.path().join(policy);
        let output = evaluate_ok(&out, &["--policy", policy, "--scenarios", "4", "--record", "1"]);
        let stdout = String::from_utf8_lossy(&output.stdout);
        assert!(stdout.contains("N_ObjB") && stdout.contains(policy), "{stdout}");
        let summary = check_rows_and_summary(&out, 4);
        assert_eq!(summary["policy"], policy);
        assert!(summary["model"].is_null());
        assert_eq!(summary["recorded"], serde_json::json!(["rollouts/scenario-000000.mcap"]));
        assert!(out.join("rollouts/scenario-000000.mcap").is_file());
        assert!(!out.join("rollouts/scenario-000001.mcap").exists());
        // Every policy meets the same scenarios: same seeds and boxes.
        let rows = parquet_rows(&out.join("scenarios.parquet"))["rows"].clone();
        let scenario: Vec<_> = rows
            .as_array()
            .unwrap()
            .iter()
            .map(|r| (r["seed"].clone(), r["box_side"].clone(), r["box_offset_m"].clone()))
            .collect();
        boxes.push(scenario);
    }
    assert_eq!(boxes[0], boxes[1]);
    assert_eq!(boxes[1], boxes[2]);
}

#[test]
fn the_same_seed_gives_identical_scenarios_whatever_the_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    evaluate_ok(&a, &["--policy", "edge", "--scenarios", "4", "--jobs", "1"]);
    evaluate_ok(&b, &["--policy", "edge", "--scenarios", "4", "--jobs", "2"]);
    evaluate_ok(&c, &["--policy", "edge", "--scenarios", "4", "--seed", "77"]);
    let table = |dir: &Path| std::fs::read(dir.join("scenarios.parquet")).unwrap();
    assert_eq!(table(&a), table(&b));
    assert_ne!(table(&a), table(&c));
    let rollout = |dir: &Path| std::fs::read(dir.join("rollouts/scenario-000000.mcap")).unwrap();
    assert_eq!(rollout(&a), rollout(&b), "recorded rollouts are byte-identical too");
}

/// The oracle simulates its candidates on snapshots, in a fixed order: the same choices at any
/// --jobs; its summary reports the candidates per state and its rows agree with the summary.
#[test]
fn the_greedy_oracle_is_deterministic_and_reports_its_cost() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    evaluate_ok(&a, &["--policy", "greedy-oracle", "--scenarios", "3", "--jobs", "1"]);
    evaluate_ok(&b, &["--policy", "greedy-oracle", "--scenarios", "3", "--jobs", "2"]);
    let table = |dir: &Path| std::fs::read(dir.join("scenarios.parquet")).unwrap();
    assert_eq!(table(&a), table(&b));
    let rollout = |dir: &Path| std::fs::read(dir.join("rollouts/scenario-000000.mcap")).unwrap();
    assert_eq!(rollout(&a), rollout(&b), "recorded rollouts are byte-identical too");
    let summary = check_rows_and_summary(&a, 3);
    assert_eq!(summary["policy"], "greedy-oracle");
    let per_state = summary["timing"]["candidate_pushes_per_state"].as_f64().expect("candidate_pushes_per_state");
    let cap = 64.0; // evaluate.oracle_candidates's default, which the tiny profile keeps
    assert!(per_state > 1.0 && per_state <= cap, "{per_state} candidates per state");
    // Policies that simulate nothing leave the field out.
    let edge = dir.path().join("edge");
    evaluate_ok(&edge, &["--policy", "edge", "--scenarios", "1"]);
    assert!(check_rows_and_summary(&edge, 1)["timing"].get("candidate_pushes_per_state").is_none());
}

/// Weights from another training run (same architecture, another seed) put beside a model's
/// config.json are refused: the weights' metadata names their run, and it is not the card's.
#[test]
fn weights_of_another_training_run_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let other = dir.path().join("other");
    train_tiny(&other, &["--seed", "7"]);
    let mixed = dir.path().join("mixed");
    std::fs::create_dir_all(&mixed).unwrap();
    for file in ["config.json", "metrics.parquet"] {
        std::fs::copy(model_dir().join(file), mixed.join(file)).unwrap();
    }
    std::fs::copy(other.join("weights.safetensors"), mixed.join("weights.safetensors")).unwrap();
    let out = dir.path().join("eval");
    let output = evaluate(&out, &["--model", mixed.to_str().unwrap()]);
    assert_refused(&output, &["weights.safetensors", "belongs to another model", "run_fingerprint"]);
    assert!(!out.join("summary.json").exists());
    // The other model's own directory still evaluates.
    evaluate_ok(&dir.path().join("eval-other"), &["--model", other.to_str().unwrap(), "--scenarios", "1"]);
}

/// A model named by a file in it, a model directory that does not exist and weights with a NaN
/// are refused with what is wrong, not with advice to resume a training that never ran.
#[test]
fn a_model_path_that_is_a_file_or_missing_and_nan_weights_are_refused_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("eval");
    let card = model_dir().join("config.json");
    let output = evaluate(&out, &["--model", card.to_str().unwrap()]);
    assert_refused(&output, &["config.json", "is a file", "its directory"]);
    assert!(!String::from_utf8_lossy(&output.stderr).contains("--resume"));
    let output = evaluate(&out, &["--model", dir.path().join("nowhere").to_str().unwrap()]);
    assert_refused(&output, &["nowhere", "does not exist"]);
    assert!(!String::from_utf8_lossy(&output.stderr).contains("--resume"));

    // One weight set to NaN (the header and its metadata kept).
    let broken = dir.path().join("broken");
    std::fs::create_dir_all(&broken).unwrap();
    for file in ["config.json", "metrics.parquet"] {
        std::fs::copy(model_dir().join(file), broken.join(file)).unwrap();
    }
    let script = "import sys, math, numpy as np\n\
                  from safetensors.numpy import load_file, save_file\n\
                  from safetensors import safe_open\n\
                  with safe_open(sys.argv[1], 'np') as f: meta = f.metadata()\n\
                  t = load_file(sys.argv[1])\n\
                  name = sorted(t)[0]\n\
                  t[name] = t[name].copy(); t[name].flat[2] = np.nan\n\
                  save_file(t, sys.argv[2], metadata=meta)\n\
                  print(name)\n";
    let output = std::process::Command::new(python())
        .args(["-c", script])
        .arg(model_dir().join("weights.safetensors"))
        .arg(broken.join("weights.safetensors"))
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let name = String::from_utf8_lossy(&output.stdout).trim().to_string();
    let output = evaluate(&out, &["--model", broken.to_str().unwrap()]);
    assert_refused(&output, &["weights.safetensors", "NaN at element 2", &format!("`{name}`"), "finite"]);
    assert!(!out.join("summary.json").exists());
}

#[test]
fn a_trained_model_evaluates_and_its_rollouts_pass_the_external_checks() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("model-eval");
    let model = model_dir();
    evaluate_ok(&out, &["--model", model.to_str().unwrap(), "--record", "2"]);
    let summary = check_rows_and_summary(&out, 3);
    assert_eq!(summary["policy"], "model");
    assert_eq!(summary["model"]["variant"], "mhead");
    assert_eq!(summary["model"]["weights_sha256"].as_str().unwrap().len(), 64);
    let rollouts = [out.join("rollouts/scenario-000000.mcap"), out.join("rollouts/scenario-000001.mcap")];
    let checked = run_ok(
        std::process::Command::new(python())
            .arg(repo_root().join("tests/checkers/check_mcap.py"))
            .args(&rollouts),
    );
    let report: serde_json::Value = serde_json::from_slice(&checked.stdout).unwrap();
    for path in &rollouts {
        let r = &report[path.to_str().unwrap()];
        assert_eq!(r["policy"], "model");
        let pushes = r["pushes"].as_u64().unwrap();
        assert!(pushes >= 1);
        assert_eq!(r["counts"]["/policy/score"].as_u64(), Some(pushes), "one score map per push");
        assert_eq!(r["counts"]["/policy/score/preview"].as_u64(), Some(pushes));
        for key in ["q_values", "mask_values"] {
            let values = r[key].as_array().unwrap();
            assert_eq!(values.len() as u64, pushes);
            assert!(values.iter().all(|v| v.as_f64().is_some_and(f64::is_finite)), "{key}: {values:?}");
        }
        let masks: Vec<f64> = r["mask_values"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert!(masks.iter().all(|m| (0.0..=1.0).contains(m)), "mask values are probabilities: {masks:?}");
    }
    // The rows name their rollouts.
    let rows = parquet_rows(&out.join("scenarios.parquet"));
    assert_eq!(rows["rows"][0]["rollout"], "rollouts/scenario-000000.mcap");
    assert!(rows["rows"][2]["rollout"].is_null());
    assert_eq!(rows["pushbox"]["policy"], "model");
}

#[test]
fn avoiding_failed_repeats_is_an_option_recorded_in_the_summary() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("avoid");
    evaluate_ok(&out, &["--policy", "toward-box", "--scenarios", "3", "--avoid-failed-repeats", "--record", "0"]);
    let summary = check_rows_and_summary(&out, 3);
    assert_eq!(summary["rules"]["avoid_failed_repeats"], true);
    assert!(!out.join("rollouts").exists());
}

#[test]
fn the_reach_of_a_failed_push_and_the_views_are_recorded_and_bad_values_refused_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let base = std::fs::read_to_string(tiny_config()).unwrap();
    let line = "avoid_failed_repeats = false";
    assert!(base.contains(line), "tiny.toml lacks `{line}`");
    let config_with = |name: &str, lines: &str| {
        let path = dir.path().join(name);
        std::fs::write(&path, base.replacen(line, lines, 1)).unwrap();
        path
    };
    let evaluate_with = |config: &Path, out: &Path| {
        pushbox()
            .args(["evaluate", "--policy", "toward-box", "--scenarios", "2", "--record", "0", "--config"])
            .arg(config)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let out = dir.path().join("reach");
    let good = config_with("reach.toml", "avoid_failed_repeats = true\nfailed_push_reach_m = 0.03\nfailed_push_reach_rotations = 1\nsymmetry_views = 2");
    let output = evaluate_with(&good, &out);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let rules = &summary(&out)["rules"];
    assert_eq!((rules["failed_push_reach_m"].as_f64(), rules["failed_push_reach_rotations"].as_u64()), (Some(0.03), Some(1)));
    assert_eq!(rules["symmetry_views"].as_u64(), Some(2));
    // Unset, the summary reads as summaries always did.
    let plain = dir.path().join("plain");
    evaluate_ok(&plain, &["--policy", "toward-box", "--scenarios", "2", "--record", "0"]);
    for key in ["failed_push_reach_m", "failed_push_reach_rotations", "symmetry_views"] {
        assert!(summary(&plain)["rules"].get(key).is_none(), "{key}");
    }
    // A model's maps over two views: the run works and records them.
    let views = dir.path().join("views");
    let output = pushbox()
        .args(["evaluate", "--scenarios", "2", "--record", "1", "--config"])
        .arg(&good)
        .arg("--model")
        .arg(model_dir())
        .arg("--out")
        .arg(&views)
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert_eq!(summary(&views)["rules"]["symmetry_views"].as_u64(), Some(2));

    let bad = dir.path().join("bad");
    for (lines, wanted) in [
        ("avoid_failed_repeats = false\nfailed_push_reach_m = 0.03", ["evaluate.failed_push_reach_m", "avoid_failed_repeats = true"]),
        ("avoid_failed_repeats = false\nfailed_push_reach_rotations = 2", ["evaluate.failed_push_reach_rotations", "avoid_failed_repeats = true"]),
        ("avoid_failed_repeats = true\nfailed_push_reach_m = -0.01", ["evaluate.failed_push_reach_m", "expected a distance from 0 to 0.1 m"]),
        ("avoid_failed_repeats = true\nfailed_push_reach_m = 0.5", ["evaluate.failed_push_reach_m", "is 0.5"]),
        ("avoid_failed_repeats = true\nfailed_push_reach_rotations = 9", ["evaluate.failed_push_reach_rotations", "at most 8"]),
        ("avoid_failed_repeats = true\nfailed_push_reach_rotations = -1", ["failed_push_reach_rotations", "invalid value"]),
        ("avoid_failed_repeats = false\nsymmetry_views = 3", ["evaluate.symmetry_views", "is 3; expected 1, 2, 4 or 8"]),
    ] {
        let config = config_with("bad.toml", lines);
        assert_refused(&evaluate_with(&config, &bad), &wanted);
        assert!(!bad.exists(), "{lines}: an output was left behind");
    }
}

#[test]
fn bad_input_is_refused_with_a_clear_error_and_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("eval");
    let model = model_dir();

    // A model directory missing its weights.
    let broken = dir.path().join("broken-model");
    std::fs::create_dir_all(&broken).unwrap();
    std::fs::copy(model.join("config.json"), broken.join("config.json")).unwrap();
    assert_refused(
        &evaluate(&out, &["--model", broken.to_str().unwrap()]),
        &["broken-model", "weights.safetensors is missing"],
    );
    assert!(!out.exists());
    // A card whose networks do not fit its variant.
    let card = std::fs::read_to_string(model.join("config.json")).unwrap();
    let edited = card.replacen("\"q_head\": true", "\"q_head\": false", 1);
    assert_ne!(card, edited);
    std::fs::write(broken.join("config.json"), edited).unwrap();
    std::fs::copy(model.join("weights.safetensors"), broken.join("weights.safetensors")).unwrap();
    assert_refused(&evaluate(&out, &["--model", broken.to_str().unwrap()]), &["config.json", "do not fit its variant"]);
    assert!(!out.exists());
    std::fs::copy(model.join("config.json"), broken.join("config.json")).unwrap();
    // Weights that do not match the card.
    std::fs::write(broken.join("weights.safetensors"), b"not safetensors").unwrap();
    assert_refused(&evaluate(&out, &["--model", broken.to_str().unwrap()]), &["weights.safetensors"]);
    assert!(!out.exists());

    // A model trained at 32 px evaluated with a 64 px configuration.
    let text = std::fs::read_to_string(tiny_config())
        .unwrap()
        .replace("heightmap_resolution = 32", "heightmap_resolution = 64");
    let config64 = dir.path().join("tiny64.toml");
    std::fs::write(&config64, text).unwrap();
    let output = pushbox()
        .args(["evaluate", "--config"])
        .arg(&config64)
        .arg("--model")
        .arg(&model)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_refused(&output, &["config.json", "trained on 32 x 32", "heightmap_resolution = 64"]);
    assert!(!out.exists());

    // Scenarios the model was trained on (the dataset was simulated with seed 1).
    assert_refused(
        &evaluate(&out, &["--model", model.to_str().unwrap(), "--seed", "1"]),
        &["was trained on 3 of the 3 evaluation scenarios", "--seed"],
    );
    assert!(!out.exists());

    // An unknown policy, and neither a model nor a policy.
    assert_refused(&evaluate(&out, &["--policy", "greedy"]), &["greedy", "--policy", "possible values: random, edge, toward-box, greedy-oracle"]);
    assert_refused(&evaluate(&out, &[]), &["--model"]);
    // A device this binary has no backend for.
    if !cfg!(feature = "wgpu") {
        assert_refused(
            &evaluate(&out, &["--model", model.to_str().unwrap(), "--device", "wgpu"]),
            &["device wgpu", "--features wgpu"],
        );
    }
    assert!(!out.exists());

    // An existing --out.
    evaluate_ok(&out, &["--policy", "random", "--scenarios", "2"]);
    let before = dir_contents(&out);
    assert_refused(&evaluate(&out, &["--policy", "random", "--scenarios", "2"]), &["is not empty", "--force"]);
    assert_eq!(dir_contents(&out), before);
    evaluate_ok(&out, &["--policy", "random", "--scenarios", "2", "--force"]);
}
