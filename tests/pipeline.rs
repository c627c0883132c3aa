//! The tiny pipeline through `make -f pipelines/Makefile`: every stage's output, a second `make`
//! that does nothing, a killed stage that leaves no target make considers up to date, an
//! interrupted training that make resumes, the ablation grid's one report, and the rounds of the
//! quick profiles.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::SystemTime;

use common::*;

fn make(run: &Path, extra: &[String]) -> Command {
    make_profile("tiny", run, extra)
}

/// `make -f pipelines/Makefile` for `profile` with its outputs under `run`, on the tests' binary.
fn make_profile(profile: &str, run: &Path, extra: &[impl AsRef<std::ffi::OsStr>]) -> Command {
    let mut command = Command::new("make");
    command
        .arg("-C")
        .arg(repo_root())
        .args(["-f", "pipelines/Makefile"])
        .arg(format!("PROFILE={profile}"))
        .arg(format!("RUN={}", run.display()))
        .arg(format!("BIN={}", env!("CARGO_BIN_EXE_pushbox")))
        .args(extra);
    command
}

fn mtimes(dir: &Path) -> Vec<(PathBuf, SystemTime)> {
    fn walk(dir: &Path, out: &mut Vec<(PathBuf, SystemTime)>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(&path, out);
            } else {
                out.push((path.clone(), std::fs::metadata(&path).unwrap().modified().unwrap()));
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, &mut out);
    out.sort();
    out
}

#[test]
fn the_tiny_pipeline_runs_through_make_and_a_second_make_does_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("tiny");
    let output = run_ok(&mut make(&run, &[]));
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains(&format!("report: {}/report/index.html", run.display())), "{stdout}");
    for file in [
        "episodes/simulate.json",
        "episodes/episode-000000.mcap",
        "experiences.parquet",
        "episodes.parquet",
        "dataset.json",
        "models/mhead-visenc/config.json",
        "models/mhead-visenc/weights.safetensors",
        "models/mhead-visenc/metrics.parquet",
        "eval/mhead-visenc/summary.json",
        "eval/mhead-visenc/scenarios.parquet",
        "baselines/random/summary.json",
        "baselines/edge/summary.json",
        "baselines/toward-box/summary.json",
        "baselines/greedy-oracle/summary.json",
        "report/index.html",
        "report/report.md",
    ] {
        assert!(run.join(file).is_file(), "{file} is missing");
    }
    // The outputs are valid: each stage's reader accepts them.
    run_ok(pushbox().arg("stats").arg(run.join("experiences.parquet")));
    run_ok(pushbox().arg("inspect").arg(run.join("models/mhead-visenc")));
    run_ok(pushbox().arg("inspect").arg(run.join("episodes/episode-000000.mcap")));
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("eval/mhead-visenc/summary.json")).unwrap()).unwrap();
    assert_eq!(summary["policy"], "model");
    let baseline: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("baselines/toward-box/summary.json")).unwrap()).unwrap();
    assert_eq!(baseline["seed"], summary["seed"], "baselines meet the model's scenarios");
    let html = std::fs::read_to_string(run.join("report/index.html")).unwrap();
    assert!(html.contains("toward-box") && html.contains("mhead-visenc") && !html.contains("id=\"gaps\""));
    // The oracle is labelled as one in the report's table, not as a policy like the others.
    let markdown = std::fs::read_to_string(run.join("report/report.md")).unwrap();
    assert!(markdown.contains("| greedy-oracle | greedy-oracle (uses the simulator; not learned) |"), "{markdown}");

    // A second make runs no stage and changes no file.
    let before = mtimes(&run);
    let again = run_ok(&mut make(&run, &[]));
    let stdout = String::from_utf8_lossy(&again.stdout);
    for stage in ["simulate", "extract", "train", "evaluate", "report --out"] {
        assert!(!stdout.contains(&format!("pushbox {stage}")), "the second make ran {stage}:\n{stdout}");
    }
    assert_eq!(mtimes(&run), before, "the second make touched files");
    let question = make(&run, &["-q".into(), format!("{}/report/index.html", run.display())]).status().unwrap();
    assert!(question.success(), "make -q says the report is out of date");
}

#[test]
fn a_killed_stage_leaves_no_target_that_make_considers_up_to_date() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("tiny");
    // A long training so the kill lands inside it.
    let text = std::fs::read_to_string(tiny_config())
        .unwrap()
        .replace("epochs = 2", "epochs = 500")
        .replace("patience = 2", "patience = 500");
    let config = dir.path().join("tiny-long.toml");
    std::fs::write(&config, text).unwrap();
    let extra = [format!("CONFIG={}", config.display())];
    let mut child = {
        use std::os::unix::process::CommandExt;
        make(&run, &extra).stdout(Stdio::null()).stderr(Stdio::null()).process_group(0).spawn().unwrap()
    };
    let checkpoint = run.join("models/mhead-visenc/checkpoint/state.json");
    wait_while_running(&mut child, "training wrote a checkpoint", || checkpoint.exists());
    // Kill the whole job (make and the running stage) without any chance to clean up.
    let status = Command::new("sh").arg("-c").arg(format!("kill -s KILL -- -{}", child.id())).status().unwrap();
    assert!(status.success());
    child.wait().unwrap();
    let model = run.join("models/mhead-visenc/config.json");
    assert!(!model.exists(), "a killed training left a model card");
    let question = make(&run, &extra.iter().cloned().chain([model.display().to_string(), "-q".into()]).collect::<Vec<_>>())
        .status()
        .unwrap();
    assert!(!question.success(), "make considers the killed stage's target up to date");
    // The finished stages before it still count as done.
    let data = run.join("experiences.parquet");
    let question = make(&run, &extra.iter().cloned().chain([data.display().to_string(), "-q".into()]).collect::<Vec<_>>())
        .status()
        .unwrap();
    assert!(question.success(), "make wants to redo the finished extract");
}

#[test]
fn make_resumes_an_interrupted_training_to_the_same_weights() {
    let dir = tempfile::tempdir().unwrap();
    let (reference, resumed) = (dir.path().join("reference"), dir.path().join("resumed"));
    let model = |run: &Path| run.join("models/mhead-visenc");
    run_ok(&mut make(&reference, &[model(&reference).join("config.json").display().to_string()]));
    // The same training, paused after its first epoch as an interruption would leave it.
    run_ok(&mut make(&resumed, &[resumed.join("experiences.parquet").display().to_string()]));
    run_ok(
        pushbox()
            .args(["train", "--config"])
            .arg(tiny_config())
            .arg("--data")
            .arg(resumed.join("experiences.parquet"))
            .arg("--out")
            .arg(model(&resumed))
            .args(["--model", "mhead", "--encoding", "visenc", "--stop-after", "1"]),
    );
    assert!(model(&resumed).join("checkpoint/state.json").is_file());
    assert!(!model(&resumed).join("config.json").exists(), "a paused training wrote its card");
    let output = run_ok(&mut make(&resumed, &[model(&resumed).join("config.json").display().to_string()]));
    let log = format!("{}{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
    assert!(log.contains("resuming after epoch 1"), "make started the training over:\n{log}");
    let weights = |run: &Path| std::fs::read(model(run).join("weights.safetensors")).unwrap();
    assert_eq!(weights(&resumed), weights(&reference), "the resumed training ended elsewhere");
}

#[test]
fn the_ablation_target_trains_the_whole_grid_and_builds_one_report_over_it() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("tiny");
    // The grid's own budget (one epoch per model instead of tiny's two) reaches every model.
    let output = run_ok(&mut make(&run, &["ablation".into(), "ABLATION_EPOCHS=1".into()]));
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains(&format!("report: {}/ablation-report/index.html", run.display())), "{stdout}");
    // Table II (variant x encoding, and Combined) and Table III (sigma, loss subsets): 17 models,
    // each trained as its name says (no loss subset: the variant's own losses) and evaluated,
    // plus the three baselines.
    let grid: [(&str, &str, &str, Option<f64>, Option<&[&str]>); 17] = [
        ("shead-botenc", "shead", "botenc", Some(5.0), None),
        ("shead-visenc", "shead", "visenc", Some(5.0), None),
        ("tnets-botenc", "tnets", "botenc", Some(5.0), None),
        ("tnets-visenc", "tnets", "visenc", Some(5.0), None),
        ("mhead-botenc", "mhead", "botenc", Some(5.0), None),
        ("mhead-visenc", "mhead", "visenc", Some(5.0), None),
        ("mhead-combined", "mhead", "combined", Some(5.0), None),
        ("mhead-botenc-sigma-none", "mhead", "botenc", None, None),
        ("mhead-visenc-sigma-none", "mhead", "visenc", None, None),
        ("mhead-botenc-sigma-5", "mhead", "botenc", Some(5.0), None),
        ("mhead-visenc-sigma-5", "mhead", "visenc", Some(5.0), None),
        ("mhead-botenc-sigma-20", "mhead", "botenc", Some(20.0), None),
        ("mhead-visenc-sigma-20", "mhead", "visenc", Some(20.0), None),
        ("mhead-botenc-losses-qm", "mhead", "botenc", Some(5.0), Some(&["qm"])),
        ("mhead-visenc-losses-qm", "mhead", "visenc", Some(5.0), Some(&["qm"])),
        ("mhead-botenc-losses-q-m", "mhead", "botenc", Some(5.0), Some(&["q", "m"])),
        ("mhead-visenc-losses-q-m", "mhead", "visenc", Some(5.0), Some(&["q", "m"])),
    ];
    let report = std::fs::read_to_string(run.join("ablation-report/report.md")).unwrap();
    let paired = report.split("\n## ").find(|s| s.starts_with("Paired differences")).expect("a paired differences section");
    for (name, model, encoding, sigma, losses) in grid {
        let card: serde_json::Value =
            serde_json::from_slice(&std::fs::read(run.join(format!("ablation/models/{name}/config.json"))).unwrap()).unwrap();
        let train = &card["train"];
        assert_eq!(train["epochs"], 1, "{name}: {train}");
        assert_eq!(train["model"], model, "{name}: {train}");
        assert_eq!(train["encoding"], encoding, "{name}: {train}");
        assert_eq!(train["kernel_sigma_px_224"].as_f64(), sigma, "{name}: {train}");
        assert_eq!(train["losses"], serde_json::json!(losses), "{name}: {train}");
        let summary: serde_json::Value =
            serde_json::from_slice(&std::fs::read(run.join(format!("ablation/eval/{name}/summary.json"))).unwrap()).unwrap();
        assert_eq!(summary["policy"], "model", "{name}");
        assert!(report.contains(&format!("| {name} |")), "the report has no row for {name}:\n{report}");
        assert!(paired.contains(&format!("| {name} |")), "no paired differences for {name}:\n{paired}");
    }
    // The paired differences are one row per model against each baseline, not all 190 pairs.
    assert!(paired.contains("| model | minus random | minus edge | minus toward-box |"), "{paired}");
    assert_eq!(paired.lines().filter(|l| l.starts_with("| ")).count(), 2 + 17, "{paired}");
    for baseline in ["random", "edge", "toward-box"] {
        assert!(report.contains(&format!("| {baseline} |")), "the report has no row for {baseline}:\n{report}");
    }
    assert!(!report.contains("## Gaps"), "the report names gaps:\n{report}");
    // The grid sits apart from the main job's model, which it neither trained nor needs.
    assert!(!run.join("models").exists(), "the grid trained into the main job's models/");
    // Up to date with the same budget; another budget (here the profile's own) reruns it.
    let target = format!("{}/ablation-report/index.html", run.display());
    let up_to_date = |budget: &str| {
        make(&run, &["-q".into(), target.clone(), budget.into()]).status().unwrap().success()
    };
    assert!(up_to_date("ABLATION_EPOCHS=1"), "a second make of the same grid would rerun something");
    assert!(!up_to_date("ABLATION_EPOCHS="), "a new budget leaves the grid up to date");
}

/// `make budget` trains the profile's model at each budget and seed, with the epochs and seed
/// its name says, evaluates each, times the collection, and a second make does nothing.
#[test]
fn the_budget_target_trains_each_budget_and_seed_and_times_the_collection() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let grid = ["STUDY_EPOCHS=1 2".to_string(), "STUDY_SEEDS=3".to_string(), "budget".to_string()];
    run_ok(&mut make(&run, &grid));
    for (name, epochs) in [("tiny.e1.s3", 1), ("tiny.e2.s3", 2)] {
        let card: serde_json::Value =
            serde_json::from_slice(&std::fs::read(run.join("study/models").join(name).join("config.json")).unwrap()).unwrap();
        assert_eq!(card["train"]["epochs"], epochs, "{name}");
        assert_eq!(card["train"]["seed"], 3, "{name}");
        assert!(run.join("study/eval").join(name).join("summary.json").is_file(), "{name}");
    }
    for stage in ["simulate", "extract"] {
        let text = std::fs::read_to_string(run.join("timing").join(format!("{stage}.seconds"))).unwrap();
        assert!(text.trim().parse::<f64>().is_ok_and(|s| s >= 0.0), "{stage}: {text:?}");
    }
    let mut again = grid.to_vec();
    again.insert(0, "-q".into());
    assert!(make(&run, &again).status().unwrap().success(), "a second make would run something");
}

/// `ROUNDS=3`: each later round is simulated by the previous round's model on new scenarios,
/// extracted with every earlier round, and trained from the previous weights; the report shows
/// every round's model, and a second make does nothing.
#[test]
fn the_rounds_of_an_iterated_collection_run_through_make() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("tiny");
    let rounds = ["ROUNDS=3".to_string(), "ROUND_TRAIN_FLAGS=--epochs 1".to_string()];
    run_ok(&mut make(&run, &rounds));
    let json = |path: &str| -> serde_json::Value { serde_json::from_slice(&std::fs::read(run.join(path)).unwrap()).unwrap() };
    let episodes = json("episodes/simulate.json")["episodes"].as_u64().unwrap();
    for (round, previous) in [(2, "models/mhead-visenc"), (3, "models/mhead-visenc.round2")] {
        let manifest = json(&format!("round{round}/episodes/simulate.json"));
        assert_eq!(manifest["first_episode"].as_u64().unwrap(), (round - 1) * episodes);
        assert_eq!(manifest["model"]["dir"], run.join(previous).display().to_string());
        let card = json(&format!("models/mhead-visenc.round{round}/config.json"));
        assert_eq!(card["init"]["dir"], run.join(previous).display().to_string());
        assert_eq!(card["result"]["epochs_run"], 1);
        assert_eq!(card["data"]["rows"], json(&format!("round{round}/dataset.json"))["total_pushes"]);
        assert!(run.join(format!("eval/mhead-visenc.round{round}/summary.json")).is_file());
    }
    assert_eq!(json("round3/dataset.json")["total_episodes"].as_u64().unwrap(), 3 * episodes);
    let markdown = std::fs::read_to_string(run.join("report/report.md")).unwrap();
    assert!(markdown.contains("mhead-visenc.round3") && markdown.contains("mhead-visenc.round2"), "{markdown}");
    let share = format!("iterated collection: {} of the {} episodes of its data", 2 * episodes, 3 * episodes);
    assert!(markdown.contains(&share), "the report does not say how round 3 was made:\n{markdown}");

    let before = mtimes(&run);
    run_ok(&mut make(&run, &rounds));
    assert_eq!(mtimes(&run), before, "a second make touched files");

    // One more round on the same run adds round 4 and leaves the earlier rounds as they are.
    let four = ["ROUNDS=4".to_string(), "ROUND_TRAIN_FLAGS=--epochs 1".to_string()];
    run_ok(&mut make(&run, &four));
    let card = json("models/mhead-visenc.round4/config.json");
    assert_eq!(card["init"]["dir"], run.join("models/mhead-visenc.round3").display().to_string());
    assert!(run.join("eval/mhead-visenc.round4/summary.json").is_file(), "ROUNDS=4 did not evaluate round 4");
    let markdown = std::fs::read_to_string(run.join("report/report.md")).unwrap();
    assert!(markdown.contains("mhead-visenc.round4"), "the report does not show round 4:\n{markdown}");
    let after: std::collections::BTreeMap<_, _> = mtimes(&run).into_iter().collect();
    for (path, time) in &before {
        let relative = path.strip_prefix(&run).unwrap();
        if !relative.starts_with("report") && !relative.starts_with("stamps") {
            assert_eq!(after.get(path), Some(time), "ROUNDS=4 touched {}", relative.display());
        }
    }
}

/// The commands `make -n` would run for a profile, with outputs under `run`.
fn dry_run(run: &Path, profile: &str, extra: &[&str]) -> String {
    let output = make_profile(profile, run, extra).arg("-n").output().unwrap();
    assert!(output.status.success(), "make -n failed: {}", String::from_utf8_lossy(&output.stderr));
    String::from_utf8(output.stdout).unwrap()
}

/// The README's main job is the quick profile in two rounds (round 2 driven by round 1's model
/// and retrained from its weights with the rounds' flags), `ROUNDS=1` stops after round 1, and
/// `quick-rounds` adds a third round.
#[test]
fn the_quick_main_job_runs_two_rounds_and_quick_rounds_three() {
    let dir = tempfile::tempdir().unwrap();
    let main = dry_run(&dir.path().join("quick"), "quick", &[]);
    assert!(main.contains("--round 2 --model"), "{main}");
    let retrain = main.lines().find(|l| l.contains(" train ") && l.contains("--out") && l.contains("models/mhead-visenc.round2 ")).unwrap_or_default();
    assert!(retrain.contains("--init") && retrain.contains("--epochs 15 --learning-rate 0.001"), "{main}");
    assert!(main.contains("eval/mhead-visenc.round2"), "the main job does not evaluate round 2:\n{main}");
    assert!(!main.contains("--round 3"), "{main}");
    let one = dry_run(&dir.path().join("one"), "quick", &["ROUNDS=1"]);
    assert!(one.contains("models/mhead-visenc") && !one.contains("--round"), "{one}");
    let three = dry_run(&dir.path().join("three"), "quick-rounds", &[]);
    assert!(three.contains("--round 3 --model") && !three.contains("--round 4"), "{three}");
}
