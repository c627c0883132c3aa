//! The PyTorch loader (`python/pushbox_torch`): tiny models of every variant and encoding are
//! trained and evaluated with recorded rollouts, and the loader, run by PyTorch from PyPI (and its
//! ONNX export, run by onnxruntime), must reproduce every logged Q and mask value, every logged
//! score map and every chosen push (tests/checkers/check_torch.py).

mod common;

use common::*;

/// Evaluates `model` on three scenarios with `config`, recording all three rollouts into `eval`.
fn evaluate_recorded(config: &std::path::Path, model: &std::path::Path, eval: &std::path::Path) {
    run_ok(
        pushbox()
            .args(["evaluate", "--config"])
            .arg(config)
            .arg("--model")
            .arg(model)
            .arg("--out")
            .arg(eval)
            .args(["--scenarios", "3", "--record", "3"]),
    );
}

#[test]
fn the_pytorch_loader_reproduces_every_variant_and_encoding() {
    let dir = tempfile::tempdir().unwrap();
    let mut pairs = Vec::new();
    for variant in ["shead", "tnets", "mhead"] {
        for encoding in ["botenc", "visenc", "combined"] {
            let name = format!("{variant}-{encoding}");
            let model = dir.path().join("models").join(&name);
            run_ok(&mut train_tiny_command(&model, &["--model", variant, "--encoding", encoding, "--seed", "3"]));
            let eval = dir.path().join("eval").join(&name);
            evaluate_recorded(&tiny_config(), &model, &eval);
            pairs.push((name, model, eval));
        }
    }
    // The policy with the quick profiles' reading of the score map: wider bans, eight views.
    let base = std::fs::read_to_string(tiny_config()).unwrap();
    let line = "avoid_failed_repeats = false";
    assert!(base.contains(line), "tiny.toml lacks `{line}`");
    let views_config = dir.path().join("tiny-views.toml");
    let rules = "avoid_failed_repeats = true\nfailed_push_reach_m = 0.04\nfailed_push_reach_rotations = 1\nsymmetry_views = 8";
    std::fs::write(&views_config, base.replacen(line, rules, 1)).unwrap();
    let (name, model) = (pairs[7].0.clone(), pairs[7].1.clone());
    assert_eq!(name, "mhead-visenc");
    let eval = dir.path().join("eval").join("mhead-visenc-views");
    evaluate_recorded(&views_config, &model, &eval);
    pairs.push((name, model, eval));
    let onnx = dir.path().join("onnx");
    std::fs::create_dir_all(&onnx).unwrap();
    let mut command = std::process::Command::new(torch_python());
    command
        .env("PYTHONPATH", repo_root().join("python"))
        .arg(repo_root().join("tests/checkers/check_torch.py"))
        .arg("--onnx-dir")
        .arg(&onnx);
    for (_, model, eval) in &pairs {
        command.arg(model).arg(eval);
    }
    let output = run_ok(&mut command);
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&output.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), pairs.len());
    assert_eq!(lines.last().unwrap()["views"], 8, "the last pair is checked with its eight views");
    for (line, (name, ..)) in lines.iter().zip(&pairs) {
        // The measured differences, for `cargo test --test torch_loader -- --nocapture`.
        eprintln!("{line}");
        assert!(line["states"].as_u64().unwrap() >= 3, "{name}: too few states checked: {line}");
        let (variant, encoding) = name.split_once('-').unwrap();
        assert_eq!(line["variant"], variant);
        assert_eq!(line["encoding"], encoding);
    }
}

#[test]
fn the_pytorch_loader_refuses_a_card_version_it_does_not_know() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    std::fs::create_dir_all(&model).unwrap();
    let fixture = repo_root().join("fixtures/tiny/model");
    let mut card: serde_json::Value = serde_json::from_slice(&std::fs::read(fixture.join("config.json")).unwrap()).unwrap();
    card["format_version"] = serde_json::json!(99);
    std::fs::write(model.join("config.json"), serde_json::to_vec(&card).unwrap()).unwrap();
    std::fs::copy(fixture.join("weights.safetensors"), model.join("weights.safetensors")).unwrap();
    let output = std::process::Command::new(torch_python())
        .env("PYTHONPATH", repo_root().join("python"))
        .args(["-c", "import sys, pushbox_torch; pushbox_torch.load(sys.argv[1])"])
        .arg(&model)
        .output()
        .unwrap();
    assert_refused(&output, &["config.json", "version 99", "reads pushbox-model versions [2]"]);
}
