//! `pushbox train` on a tiny extracted dataset: complete model directories that PyPI's
//! safetensors and pyarrow read, every variant, determinism, --resume, and bad input.

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;

use common::*;

/// The committed tiny dataset, shared with the other test files.
fn dataset() -> PathBuf {
    tiny_dataset()
}

fn experiences() -> PathBuf {
    dataset().join("experiences.parquet")
}

fn train(out: &Path, extra: &[&str]) -> Output {
    pushbox()
        .args(["train", "--config"])
        .arg(tiny_config())
        .arg("--data")
        .arg(experiences())
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .expect("the binary runs")
}

fn train_ok(out: &Path, extra: &[&str]) -> Output {
    let output = train(out, extra);
    assert!(
        output.status.success(),
        "train {extra:?} failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// What the Python checker (safetensors + pyarrow from PyPI) sees in a model directory.
fn python_view(model: &Path) -> serde_json::Value {
    let output = run_ok(
        std::process::Command::new(python())
            .arg(repo_root().join("tests/checkers/check_model.py"))
            .arg(model),
    );
    serde_json::from_slice(&output.stdout).unwrap()
}

fn card(model: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(model.join("config.json")).unwrap()).unwrap()
}

/// The loss columns of metrics.parquet (timing columns differ between runs by nature).
fn losses(view: &serde_json::Value) -> Vec<serde_json::Value> {
    view["metrics"]
        .as_array()
        .unwrap()
        .iter()
        .map(|row| {
            let mut row = row.clone();
            let row = row.as_object_mut().unwrap();
            row.remove("seconds");
            row.remove("train_seconds");
            row.remove("samples_per_s");
            serde_json::Value::Object(row.clone())
        })
        .collect()
}

#[test]
fn mhead_training_writes_a_model_that_python_reads_and_lowers_the_loss() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("mhead");
    // One batch holds the whole training split, so each epoch is one Adam step on the same
    // objective and the training loss must fall.
    let config = dir.path().join("tiny-patient.toml");
    let text = std::fs::read_to_string(tiny_config()).unwrap().replace("patience = 2", "patience = 10");
    std::fs::write(&config, text).unwrap();
    run_ok(
        pushbox()
            .args(["train", "--config"])
            .arg(&config)
            .arg("--data")
            .arg(experiences())
            .arg("--out")
            .arg(&model)
            .args(["--epochs", "6", "--batch-size", "256"]),
    );
    let mut names: Vec<String> = std::fs::read_dir(&model)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["config.json", "metrics.parquet", "weights.safetensors"], "the checkpoint is gone");

    let view = python_view(&model);
    assert_eq!(view["dtypes"], serde_json::json!(["float32"]));
    assert_eq!(view["all_finite"], true);
    let tensors = view["tensors"].as_object().unwrap();
    assert_eq!(tensors["net.front_conv.weight"], serde_json::json!([4, 1, 7, 7]));
    assert_eq!(tensors["net.q_head.second.weight"], serde_json::json!([16, 16, 3, 3]));
    assert_eq!(tensors["net.mask_head.second.weight"], serde_json::json!([16, 16, 3, 3]));
    assert!(tensors.contains_key("net.bottleneck.blocks.0.out_bn.running_var"));
    assert!(!tensors.keys().any(|k| k.starts_with("net.target.")), "VisEnc has no BotEnc branch");
    let meta: serde_json::Value = serde_json::from_str(view["metadata"]["pushbox"].as_str().unwrap()).unwrap();
    assert_eq!(meta["variant"], "mhead");

    let columns: Vec<&str> = view["metrics_columns"].as_array().unwrap().iter().map(|c| c.as_str().unwrap()).collect();
    for column in [
        "epoch", "train_loss", "train_loss_q", "train_loss_qm", "train_loss_m", "val_loss", "val_loss_q",
        "val_loss_qm", "val_loss_m", "learning_rate", "seconds", "train_seconds", "samples_per_s", "train_samples", "improved",
    ] {
        assert!(columns.contains(&column), "metrics.parquet lacks {column}: {columns:?}");
    }
    let rows = view["metrics"].as_array().unwrap();
    let card = card(&model);
    let epochs_run = card["result"]["epochs_run"].as_u64().unwrap() as usize;
    assert_eq!(rows.len(), epochs_run);
    let train_loss: Vec<f64> = rows.iter().map(|r| r["train_loss"].as_f64().unwrap()).collect();
    assert_eq!(train_loss.len(), 6, "{train_loss:?}");
    assert!(train_loss.last().unwrap() < &train_loss[0], "the training loss did not fall: {train_loss:?}");
    for row in rows {
        let parts = row["val_loss_q"].as_f64().unwrap()
            + row["val_loss_qm"].as_f64().unwrap()
            + 100.0 * row["val_loss_m"].as_f64().unwrap();
        assert!((parts - row["val_loss"].as_f64().unwrap()).abs() < 1e-6 * parts.abs().max(1.0));
    }
    let best = card["result"]["best_epoch"].as_u64().unwrap() as usize;
    let lowest = rows
        .iter()
        .map(|r| r["val_loss"].as_f64().unwrap())
        .fold(f64::INFINITY, f64::min);
    assert_eq!(rows[best - 1]["val_loss"].as_f64().unwrap(), lowest, "the kept epoch has the lowest validation loss");

    // The card says how to rebuild and where the data came from.
    assert_eq!(card["variant"], "mhead");
    assert_eq!(card["network"]["encoding"], "visenc");
    assert_eq!(card["train"]["kernel_sigma_px_224"], 5.0);
    assert_eq!(card["world"]["heightmap_resolution"], 32);
    assert_eq!(card["data"]["provenance"]["format"], "pushbox.dataset/1");
    assert_eq!(card["data"]["provenance"]["inputs"].as_array().unwrap().len(), 3, "the three episode logs");
    assert_eq!(card["data"]["sha256"].as_str().unwrap().len(), 64);
    let train_eps = card["data"]["train_episodes"].as_array().unwrap();
    let val_eps = card["data"]["validation_episodes"].as_array().unwrap();
    assert_eq!(train_eps.len() + val_eps.len(), 3);
    assert!(val_eps.iter().all(|e| !train_eps.contains(e)));

    // The library reads the model back and it gives finite Q_m maps.
    let loaded = pushbox::model::saved::load_model(&model, &burn::tensor::Device::flex()).unwrap();
    let hm = burn::tensor::Tensor::<4>::zeros([1, 1, 32, 32], &burn::tensor::Device::flex());
    let p = burn::tensor::Tensor::<2>::from_floats([[0.9, 0.5]], &burn::tensor::Device::flex());
    let score: Vec<f32> = loaded.model.forward(hm, p).score().into_data().try_to_vec().unwrap();
    assert_eq!(score.len(), 16 * 32 * 32);
    assert!(score.iter().all(|v| v.is_finite()));
}

#[test]
fn every_variant_and_encoding_trains_and_tnets_writes_two_networks() {
    let dir = tempfile::tempdir().unwrap();
    for (model, encoding, extra) in [
        ("shead", "botenc", vec!["--kernel-sigma", "none"]),
        ("tnets", "combined", vec![]),
        ("mhead", "botenc", vec!["--losses", "qm"]),
    ] {
        let out = dir.path().join(format!("{model}-{encoding}"));
        let mut args = vec!["--model", model, "--encoding", encoding, "--epochs", "1"];
        args.extend(extra.iter().copied());
        train_ok(&out, &args);
        let view = python_view(&out);
        let tensors = view["tensors"].as_object().unwrap();
        let has = |prefix: &str| tensors.keys().any(|k| k.starts_with(prefix));
        assert_eq!(has("net.q_head."), true, "{model}");
        assert_eq!(has("net.mask_head."), model == "mhead", "{model}");
        assert_eq!(has("mask_net."), model == "tnets", "{model}");
        assert_eq!(has("mask_net.mask_head."), model == "tnets", "{model}");
        assert_eq!(has("mask_net.q_head."), false, "{model}");
        assert_eq!(has("net.target."), encoding != "visenc", "{model} {encoding}: BotEnc branch");
        let row = &view["metrics"][0];
        let trained = |term: &str| !row[format!("val_loss_{term}")].is_null();
        let expected = match model {
            "shead" => [true, false, false],
            "tnets" => [true, false, true],
            _ => [false, true, false],
        };
        assert_eq!([trained("q"), trained("qm"), trained("m")], expected, "{model}");
    }
}

#[test]
fn one_seed_gives_identical_weights_and_metrics_and_another_seed_does_not() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    let three = dir.path().join("three");
    // `--jobs` differs on purpose: results must not depend on the thread count, nor on whether
    // the batches are built on a thread of their own (one worker) or as jobs of the pool (two
    // or more).
    train_ok(&a, &["--epochs", "2", "--jobs", "1"]);
    train_ok(&b, &["--epochs", "2", "--jobs", "2"]);
    train_ok(&three, &["--epochs", "2", "--jobs", "3"]);
    train_ok(&c, &["--epochs", "2", "--seed", "9"]);
    let weights = |m: &Path| std::fs::read(m.join("weights.safetensors")).unwrap();
    assert_eq!(weights(&a), weights(&b), "same seed, different weights");
    assert_eq!(weights(&a), weights(&three), "same seed, different weights at 3 threads");
    assert_eq!(losses(&python_view(&a)), losses(&python_view(&b)));
    assert_ne!(weights(&a), weights(&c), "another seed gave the same weights");
}

/// pushbox's three additions to the paper's training, the free-space term, the symmetry
/// augmentation and the weight average: recorded in the card, bit for bit reproducible from the
/// seed whatever the thread count, and they change what is learned.
#[test]
fn free_space_term_symmetry_augmentation_and_weight_average_train_reproducibly() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, plain) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("plain"));
    let additions = [
        "--epochs", "2", "--free-space-weight", "0.5", "--symmetry-augmentation", "true", "--ema-decay", "0.9",
        "--kernel-start-height-tolerance", "0.01", "--learning-rate-schedule", "cosine", "--learning-rate", "0.002",
    ];
    train_ok(&a, &[&additions[..], &["--jobs", "1"]].concat());
    train_ok(&b, &[&additions[..], &["--jobs", "2"]].concat());
    train_ok(&plain, &["--epochs", "2"]);
    let train_card = card(&a)["train"].clone();
    assert_eq!(train_card["free_space_weight"], 0.5);
    assert_eq!(train_card["symmetry_augmentation"], true);
    assert_eq!(train_card["ema_decay"], 0.9);
    assert_eq!(train_card["kernel_start_height_tolerance_m"], 0.01);
    assert_eq!(train_card["learning_rate_schedule"], "cosine");
    assert!(card(&plain)["train"].get("kernel_start_height_tolerance_m").is_none(), "unset stays unset");
    assert!(card(&plain)["train"].get("learning_rate_schedule").is_none(), "constant stays out of the card");
    // The cosine step size of each epoch's last step falls from the peak toward zero; the
    // constant one stays at the configured rate.
    let rates = |view: &serde_json::Value| -> Vec<f64> {
        view["metrics"].as_array().unwrap().iter().map(|row| row["learning_rate"].as_f64().unwrap()).collect()
    };
    let view_a = python_view(&a);
    let cosine = rates(&view_a);
    assert_eq!(cosine.len(), 2);
    assert!(0.002 > cosine[0] && cosine[0] > cosine[1] && cosine[1] > 0.0 && cosine[1] < 0.0002, "{cosine:?}");
    let constant = rates(&python_view(&plain));
    assert!(constant.iter().all(|&r| r == 0.001), "{constant:?}");
    assert_eq!(card(&plain)["train"]["free_space_weight"], 0.0);
    assert_eq!(card(&plain)["train"]["ema_decay"], 0.0);
    let weights = |m: &Path| std::fs::read(m.join("weights.safetensors")).unwrap();
    assert_eq!(weights(&a), weights(&b), "same seed and settings, different weights");
    assert_eq!(losses(&view_a), losses(&python_view(&b)));
    assert_ne!(weights(&a), weights(&plain), "the additions changed nothing");
    let inspected = pushbox().arg("inspect").arg(&a).output().expect("the binary runs");
    let text = String::from_utf8_lossy(&inspected.stdout);
    assert!(inspected.status.success(), "{}", String::from_utf8_lossy(&inspected.stderr));
    assert!(text.contains("over starts within 0.01 m of the push's height") && text.contains(" on cpu"), "{text}");
    assert!(text.contains("learning rate 0.002 (cosine to 0)"), "{text}");
}

/// The fast kernels and burn's own ops compute the same training losses, batch statistics and
/// running statistics: with a learning rate too small to move the weights, every loss of every
/// epoch agrees to float tolerance (not bit for bit: sums run in another order), and the card
/// records which kernels ran. (With a real learning rate the runs drift apart: Adam's first steps
/// are about lr * sign(g), so float noise in near-zero gradient components flips whole updates;
/// the unit tests in `model::fast` compare gradients directly.)
#[test]
fn fast_kernels_and_burn_ops_train_to_the_same_losses() {
    let dir = tempfile::tempdir().unwrap();
    let (fast, burn) = (dir.path().join("fast"), dir.path().join("burn"));
    train_ok(&fast, &["--epochs", "2", "--learning-rate", "1e-12"]);
    train_ok(&burn, &["--epochs", "2", "--learning-rate", "1e-12", "--kernels", "burn"]);
    assert_eq!(card(&fast)["train"]["kernels"], "fast");
    assert_eq!(card(&burn)["train"]["kernels"], "burn");
    let (a, b) = (losses(&python_view(&fast)), losses(&python_view(&burn)));
    assert_eq!(a.len(), b.len(), "different epoch counts");
    let mut compared = Vec::new();
    for (row_a, row_b) in a.iter().zip(&b) {
        for (name, value) in row_a.as_object().unwrap() {
            let (Some(x), Some(y)) = (value.as_f64(), row_b[name].as_f64()) else { continue };
            compared.push((name.clone(), x, y, (x - y).abs() / (1.0 + x.abs())));
        }
    }
    assert!(compared.len() >= 8, "only {} numbers compared", compared.len());
    // The fast kernels give the same bits on every CPU, so these tolerances hold everywhere.
    // Validation runs batch norm on the running statistics and agrees to about 1e-6; training
    // normalizes with the statistics of 8-row batches, whose deepest maps are 2 x 2 pixels, and
    // near-constant channels there amplify the float-order noise to about 1e-3 (measured). A
    // direct kernel that drops its bias gives 1.9e-2. (These losses barely see a uniformly scaled
    // convolution: batch norm follows it and the targets dominate an untrained Q head; the unit
    // tests in `model::fast` compare kernels directly.)
    let worst = |prefix: &str| compared.iter().filter(|c| c.0.starts_with(prefix)).map(|c| c.3).fold(0.0, f64::max);
    let (worst_train, worst_validation) = (worst("train_loss"), worst("val_loss"));
    assert!(
        worst_train <= 2e-3 && worst_validation <= 1e-5,
        "fast vs burn (name, fast, burn, relative difference), worst {worst_train:e} (train) / {worst_validation:e} (validation): {compared:#?}"
    );
}

/// With and without the weight average, whose state is part of the checkpoint, and with the
/// cosine schedule.
#[test]
fn resume_after_an_interruption_reaches_the_same_result() {
    resume_reaches_the_same_result(&[]);
    resume_reaches_the_same_result(&["--ema-decay", "0.8"]);
    // The cosine step size is a function of the optimizer step, which the checkpoint restores.
    resume_reaches_the_same_result(&["--learning-rate-schedule", "cosine"]);
}

/// The tiny config with patience above the epoch count, so every epoch runs and later ones
/// depend on the restored optimizer state; written into `dir`.
fn patient_config(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(tiny_config()).unwrap().replace("patience = 2", "patience = 10");
    let config = dir.join("tiny-patient.toml");
    std::fs::write(&config, text).unwrap();
    config
}

/// `train` of three epochs with `config` on the tiny dataset into `out`.
fn patient_train(config: &Path, out: &Path) -> std::process::Command {
    let mut command = pushbox();
    command
        .args(["train", "--config"])
        .arg(config)
        .arg("--data")
        .arg(experiences())
        .arg("--out")
        .arg(out)
        .args(["--epochs", "3"]);
    command
}

fn resume_reaches_the_same_result(settings: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let (whole, paused) = (dir.path().join("whole"), dir.path().join("paused"));
    let config = patient_config(dir.path());
    let run = |out: &Path, extra: &[&str]| run_ok(patient_train(&config, out).args(settings).args(extra));
    run(&whole, &[]);
    let first = run(&paused, &["--stop-after", "1"]);
    assert!(String::from_utf8_lossy(&first.stdout).contains("--resume"));
    assert!(paused.join("checkpoint/state.json").is_file());
    assert!(!paused.join("config.json").exists(), "a paused run is not a finished model");
    // A paused run is not overwritten by accident, and not resumed with other settings.
    let again = train(&paused, &[&["--epochs", "3"], settings].concat());
    assert_refused(&again, &["is not empty", "--force"]);
    let other = train(&paused, &[&["--epochs", "3", "--seed", "4", "--resume"], settings].concat());
    assert_refused(&other, &["other data or [train]/[world] settings"]);
    run(&paused, &["--resume"]);
    assert_eq!(
        std::fs::read(whole.join("weights.safetensors")).unwrap(),
        std::fs::read(paused.join("weights.safetensors")).unwrap()
    );
    let (whole_view, paused_view) = (python_view(&whole), python_view(&paused));
    assert_eq!(losses(&whole_view).len(), 3);
    assert_eq!(losses(&whole_view), losses(&paused_view));
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
    }
}

/// A SIGKILL, not a clean stop: once during an epoch and once as the next checkpoint appears,
/// then every state a kill inside the checkpoint's write and swap can leave on disk (the new one
/// half written beside the old one, complete beside it, complete beside the old one set aside,
/// complete alone, or in place beside the set-aside old one half removed). Each resumed run ends
/// with the bytes of the uninterrupted one.
#[test]
fn resume_after_a_kill_at_any_moment_reaches_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let config = patient_config(dir.path());
    let command = |out: &Path, extra: &[&str]| {
        let mut command = patient_train(&config, out);
        command.args(["--jobs", "1"]).args(extra);
        command
    };
    let whole = dir.path().join("whole");
    run_ok(&mut command(&whole, &[]));
    let weights = std::fs::read(whole.join("weights.safetensors")).unwrap();
    let resumed_to_the_same_bytes = |out: &Path, what: &str| {
        run_ok(&mut command(out, &["--resume"]));
        assert!(std::fs::read(out.join("weights.safetensors")).unwrap() == weights, "{what}: other weights than the uninterrupted run");
        let left = ["checkpoint", "checkpoint.tmp", "checkpoint.old"].into_iter().filter(|name| out.join(name).exists()).collect::<Vec<_>>();
        assert!(left.is_empty(), "{what}: {left:?} left");
    };

    // Real kills: after the first checkpoint (inside epoch 2), and as the second one is written.
    // The second checkpoint exists for milliseconds, and a poller that the other tests keep off
    // the CPU can miss it; a run that ends unseen is tried again, a few times at most.
    const TRIES: usize = 5;
    for (what, moment) in [("killed in epoch 2", "checkpoint/state.json"), ("killed as checkpoint 2 appears", "checkpoint.tmp")] {
        let mut killed_in_time = false;
        for attempt in 0..TRIES {
            let out = dir.path().join(format!("{}-{attempt}", what.replace(' ', "-")));
            let mut child = command(&out, &[]).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
            let first = out.join("checkpoint/state.json");
            wait_while_running(&mut child, "the first checkpoint was written", || first.is_file());
            let target = out.join(moment);
            let mut seen = false;
            if moment == "checkpoint.tmp" {
                // Polled without sleeping, so the kill lands as close to the write as a test can get.
                let guard = std::time::Instant::now() + std::time::Duration::from_secs(600);
                while !target.exists() && child.try_wait().unwrap().is_none() {
                    assert!(std::time::Instant::now() < guard, "{what}: still waiting after ten minutes");
                }
                seen = target.exists();
            }
            child.kill().unwrap();
            child.wait().unwrap();
            let finished = out.join("config.json").exists();
            if finished && !seen {
                continue;
            }
            killed_in_time = true;
            if !finished {
                resumed_to_the_same_bytes(&out, what);
            }
            break;
        }
        assert!(killed_in_time, "{what}: the run finished before the kill in all {TRIES} tries");
    }

    // What a kill inside the second checkpoint's write leaves, made exactly.
    let paused = |epochs: &str| {
        let out = dir.path().join(format!("paused-{epochs}"));
        run_ok(&mut command(&out, &["--stop-after", epochs]));
        out.join("checkpoint")
    };
    let (one, two) = (paused("1"), paused("2"));
    /// Where the kill left the new checkpoint.
    #[derive(PartialEq)]
    enum New {
        /// In checkpoint.tmp/, cut short while the live weights were written.
        HalfWritten,
        /// In checkpoint.tmp/, complete.
        Complete,
        /// Renamed to checkpoint/, while the set-aside old one was being removed.
        InPlace,
    }
    for (what, old, new) in [
        ("the new checkpoint half written beside the old", Some("checkpoint"), New::HalfWritten),
        ("the new checkpoint complete beside the old", Some("checkpoint"), New::Complete),
        ("the new checkpoint complete beside the old set aside", Some("checkpoint.old"), New::Complete),
        ("the new checkpoint complete, the old removed", None, New::Complete),
        ("the new checkpoint in place, the old set aside and half removed", Some("checkpoint.old"), New::InPlace),
    ] {
        let out = dir.path().join(what.replace(' ', "-").replace(',', ""));
        if let Some(old) = old {
            copy_dir(&one, &out.join(old));
        }
        if new == New::InPlace {
            copy_dir(&two, &out.join("checkpoint"));
            for removed in ["model.bpk", "optimizer.bpk"] {
                std::fs::remove_file(out.join("checkpoint.old").join(removed)).unwrap();
            }
        } else {
            let temp = out.join("checkpoint.tmp");
            copy_dir(&two, &temp);
            if new == New::HalfWritten {
                // That file cut short, the later ones missing.
                let model = temp.join("model.bpk");
                let bytes = std::fs::read(&model).unwrap();
                std::fs::write(&model, &bytes[..bytes.len() / 2]).unwrap();
                for later in ["best.bpk", "average.bpk", "target.bpk", "optimizer.bpk", "state.json"] {
                    let _ = std::fs::remove_file(temp.join(later));
                }
            }
        }
        resumed_to_the_same_bytes(&out, what);
    }
}

#[test]
fn gamma_above_zero_and_streaming_by_row_group_train() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(tiny_config())
        .unwrap()
        .replace("gamma = 0.0 ", "gamma = 0.9 ")
        .replace("target_update_steps = 500", "target_update_steps = 2")
        .replace("memory_budget_mib = 4096", "memory_budget_mib = 0");
    assert!(text.contains("gamma = 0.9") && text.contains("memory_budget_mib = 0"));
    let config = dir.path().join("tiny-gamma.toml");
    std::fs::write(&config, text).unwrap();
    let out = dir.path().join("model");
    run_ok(
        pushbox()
            .args(["train", "--config"])
            .arg(&config)
            .arg("--data")
            .arg(experiences())
            .arg("--out")
            .arg(&out),
    );
    let card = card(&out);
    assert_eq!(card["data"]["loading"], "stream");
    assert_eq!(card["train"]["gamma"], 0.9);
    assert_eq!(python_view(&out)["all_finite"], true);
}

#[test]
fn bad_input_is_refused_with_a_clear_error_and_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("model");

    // A table without the training columns.
    let output = pushbox()
        .args(["train", "--config"])
        .arg(tiny_config())
        .arg("--data")
        .arg(dataset().join("episodes.parquet"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_refused(&output, &["episodes.parquet", "lacks the required columns", "heightmap"]);
    assert!(!out.exists(), "a refused run created {}", out.display());

    // Heightmaps of another resolution than the config's.
    let text = std::fs::read_to_string(tiny_config())
        .unwrap()
        .replace("heightmap_resolution = 32", "heightmap_resolution = 64");
    let config64 = dir.path().join("tiny64.toml");
    std::fs::write(&config64, text).unwrap();
    let output = pushbox()
        .args(["train", "--config"])
        .arg(&config64)
        .arg("--data")
        .arg(experiences())
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_refused(&output, &["experiences.parquet", "heightmap", "1024 values per row", "64"]);
    assert!(!out.exists());

    // One episode cannot be split into training and validation sets.
    let single = dir.path().join("single");
    simulate_and_extract(&single, 1, 1);
    let output = pushbox()
        .args(["train", "--config"])
        .arg(tiny_config())
        .arg("--data")
        .arg(single.join("experiences.parquet"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_refused(&output, &["experiences.parquet", "cannot be split", "1 episode"]);
    assert!(!out.exists());

    // Flags that do not fit the variant, and unknown values.
    assert_refused(&train(&out, &["--model", "shead", "--losses", "q,m"]), &["train.losses", "shead"]);
    assert_refused(&train(&out, &["--losses", "q,x"]), &["--losses", "possible values: q, qm, m"]);
    assert_refused(&train(&out, &["--kernel-sigma=-3"]), &["--kernel-sigma"]);
    assert_refused(&train(&out, &["--model", "dqn"]), &["dqn"]);
    assert_refused(&train(&out, &["--free-space-weight=-1"]), &["train.free_space_weight", ">= 0"]);
    assert_refused(&train(&out, &["--ema-decay", "1"]), &["train.ema_decay", "[0, 1)"]);
    assert_refused(&train(&out, &["--kernel-start-height-tolerance", "0"]), &["--kernel-start-height-tolerance", "positive"]);
    assert_refused(&train(&out, &["--device", "gpu"]), &["--device", "expected cpu, cuda, cuda:N"]);
    if !cfg!(feature = "cuda") {
        assert_refused(&train(&out, &["--device", "cuda:1"]), &["cuda:1", "--features cuda"]);
    }
    assert!(!out.exists());

    // A diverging run stops with a clear error and leaves no model.
    assert_refused(&train(&out, &["--learning-rate", "1e30"]), &["loss became", "learning_rate"]);
    assert!(!out.join("config.json").exists() && !out.join("weights.safetensors").exists());

    // An existing --out is refused without --force, and kept as it was.
    let existing = dir.path().join("existing");
    train_ok(&existing, &["--epochs", "1"]);
    let before = dir_contents(&existing);
    assert_refused(&train(&existing, &["--epochs", "1"]), &["is not empty", "--force"]);
    assert_eq!(dir_contents(&existing), before);
    train_ok(&existing, &["--epochs", "1", "--force"]);
    std::fs::write(existing.join("notes.txt"), "mine").unwrap();
    assert_refused(&train(&existing, &["--epochs", "1", "--force"]), &["notes.txt", "did not write"]);
    // --resume without a checkpoint.
    assert_refused(&train(&dir.path().join("fresh"), &["--resume"]), &["no checkpoint"]);
}

#[test]
fn training_on_counterfactual_probes_is_reproducible_recorded_and_refused_without_them() {
    let dir = tempfile::tempdir().unwrap();
    let config = tiny_config_with_probes(dir.path(), 3);
    let logs = dir.path().join("episodes");
    simulate(&logs, &config, 4, 5);
    let data = dir.path().join("data");
    run_ok(pushbox().args(["extract", "--episodes"]).arg(&logs).arg("--out").arg(&data));
    let train_on = |out: &Path, extra: &[&str]| {
        pushbox()
            .args(["train", "--config"])
            .arg(tiny_config())
            .arg("--data")
            .arg(data.join("experiences.parquet"))
            .arg("--out")
            .arg(out)
            .args(extra)
            .output()
            .unwrap()
    };
    let weights = |out: &Path| std::fs::read(out.join("weights.safetensors")).unwrap();
    let (one, two, without) = (dir.path().join("one"), dir.path().join("two"), dir.path().join("without"));
    for (out, extra) in [(&one, vec!["--probe-weight", "0.5", "--jobs", "1"]), (&two, vec!["--probe-weight", "0.5", "--jobs", "2"]), (&without, vec![])] {
        let output = train_on(out, &extra);
        assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    }
    assert!(weights(&one) == weights(&two), "training with probes differs between --jobs 1 and 2");
    assert!(weights(&one) != weights(&without), "the probes changed nothing");
    let card = card(&one);
    assert_eq!(card["train"]["probe_weight"], 0.5);
    assert_eq!(card["data"]["probes"]["per_state"], 3);
    assert!(card["data"]["probes"]["path"].as_str().unwrap().ends_with("probes.parquet"));
    assert!(self::card(&without)["data"].get("probes").is_none() && self::card(&without)["train"].get("probe_weight").is_none());
    let inspected = String::from_utf8(run_ok(pushbox().arg("inspect").arg(&one)).stdout).unwrap();
    assert!(inspected.contains("model"), "{inspected}");

    // A table without probes, and a weight that is no weight, are refused with the field named.
    let out = dir.path().join("refused");
    assert_refused(
        &pushbox()
            .args(["train", "--config"])
            .arg(tiny_config())
            .arg("--data")
            .arg(tiny_dataset().join("experiences.parquet"))
            .arg("--out")
            .arg(&out)
            .args(["--probe-weight", "1"])
            .output()
            .unwrap(),
        &["probes.parquet", "train.probe_weight"],
    );
    assert_refused(&train_on(&out, &["--probe-weight=-1"]), &["train.probe_weight"]);
    assert!(!out.exists());

    // Probes of another extraction beside the table (a kill between extract's renames, or a
    // copy) are refused by train and by stats, naming the probes file, not joined by index.
    let other_logs = dir.path().join("other-episodes");
    simulate(&other_logs, &config, 4, 6);
    let other = dir.path().join("other-data");
    run_ok(pushbox().args(["extract", "--episodes"]).arg(&other_logs).arg("--out").arg(&other));
    let mixed = dir.path().join("mixed");
    std::fs::create_dir_all(&mixed).unwrap();
    std::fs::copy(data.join("experiences.parquet"), mixed.join("experiences.parquet")).unwrap();
    std::fs::copy(other.join("probes.parquet"), mixed.join("probes.parquet")).unwrap();
    let mixed_out = dir.path().join("mixed-model");
    // train and stats on the mixed table both refuse it with `wanted` in the message.
    let both_refuse = |wanted: &[&str]| {
        let train = pushbox()
            .args(["train", "--config"])
            .arg(tiny_config())
            .arg("--data")
            .arg(mixed.join("experiences.parquet"))
            .arg("--out")
            .arg(&mixed_out)
            .args(["--probe-weight", "0.5"])
            .output()
            .unwrap();
        assert_refused(&train, wanted);
        assert!(!mixed_out.exists());
        assert_refused(&pushbox().arg("stats").arg(mixed.join("experiences.parquet")).output().unwrap(), wanted);
    };
    both_refuse(&["probes.parquet", "another extraction"]);
    // The table's own probes pass the same check.
    run_ok(pushbox().arg("stats").arg(data.join("experiences.parquet")));
    // The experience table copied to the probes' name has the same provenance and every column
    // a probe needs but `probe`: refused too, not read as one probe per state.
    std::fs::copy(data.join("experiences.parquet"), mixed.join("probes.parquet")).unwrap();
    both_refuse(&["probes.parquet", "lacks the required columns probe"]);
}
