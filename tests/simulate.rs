//! `pushbox simulate` and `pushbox inspect` end to end on the tiny profile.

mod common;

use common::*;
use std::path::Path;

fn simulate_tiny(out: &Path, extra: &[&str]) -> std::process::Output {
    let mut command = pushbox();
    command
        .args(["simulate", "--config"])
        .arg(tiny_config())
        .arg("--out")
        .arg(out)
        .args(extra);
    run_ok(&mut command)
}

fn mcap_files(dir: &Path) -> Vec<std::path::PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut files: Vec<_> = entries
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    files
}

#[test]
fn tiny_logs_pass_the_official_mcap_and_rerun_readers() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("episodes");
    let output = simulate_tiny(&out, &["--episodes", "3", "--seed", "5"]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("leading to changes"), "closing summary missing:\n{stdout}");
    let files = mcap_files(&out);
    assert_eq!(files.len(), 3);
    assert!(out.join("simulate.json").exists());

    let checked = run_ok(std::process::Command::new(python()).arg(repo_root().join("tests/checkers/check_mcap.py")).args(&files));
    let report: serde_json::Value = serde_json::from_slice(&checked.stdout).unwrap();
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("simulate.json")).unwrap()).unwrap();
    let mut pushes = 0;
    for (file, episode) in files.iter().zip(manifest["episode_files"].as_array().unwrap()) {
        let r = &report[file.to_str().unwrap()];
        assert_eq!(r["resolution"], 32);
        assert_eq!(r["pushes"], episode["pushes"]);
        assert_eq!(r["counts"]["/heightmap"].as_u64().unwrap(), episode["pushes"].as_u64().unwrap() + 1);
        for topic in ["/push", "/outcome"] {
            assert_eq!(r["counts"][topic], episode["pushes"], "one {topic} per push");
        }
        // Pose samples run at a fixed rate through pushes and settling, whose durations the
        // physics decides, so their count is only known to be positive.
        assert!(r["counts"]["/tf"].as_u64().unwrap() > 0);
        pushes += r["pushes"].as_u64().unwrap();
    }
    assert_eq!(manifest["pushes"].as_u64().unwrap(), pushes);

    // inspect agrees with the Python reader on every channel's count.
    let inspected = run_ok(pushbox().arg("inspect").arg(&files[0]));
    let text = String::from_utf8_lossy(&inspected.stdout);
    let first = &report[files[0].to_str().unwrap()]["counts"];
    for (topic, count) in first.as_object().unwrap() {
        let line = text
            .lines()
            .find(|l| l.split_whitespace().next() == Some(topic.as_str()))
            .unwrap_or_else(|| panic!("inspect does not list {topic}:\n{text}"));
        assert!(line.ends_with(&format!(" {count}")), "{line} vs {count}");
    }
    assert!(text.contains("metadata `episode`") && text.contains("box_u") && text.contains("config.toml"));
}

#[test]
fn the_same_seed_gives_byte_identical_files_whatever_the_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    simulate_tiny(&a, &["--episodes", "4", "--seed", "11", "--jobs", "1"]);
    simulate_tiny(&b, &["--episodes", "4", "--seed", "11", "--jobs", "1"]);
    simulate_tiny(&c, &["--episodes", "4", "--seed", "11", "--jobs", "2"]);
    let first = dir_contents(&a);
    assert_eq!(first.len(), 5);
    assert!(first == dir_contents(&b), "two runs with one seed differ");
    assert!(first == dir_contents(&c), "--jobs 1 and --jobs 2 differ");
    let d = dir.path().join("d");
    simulate_tiny(&d, &["--episodes", "4", "--seed", "12"]);
    assert!(first[0].1 != dir_contents(&d)[0].1, "another seed gives the same episode");
}

#[test]
fn bad_configs_are_refused_with_the_field_named() {
    let dir = tempfile::tempdir().unwrap();
    let base = std::fs::read_to_string(tiny_config()).unwrap();
    let cases = [
        ("heightmap_resolution = 32", "heightmap_resolution = 30", "world.heightmap_resolution"),
        // A size that cannot fit is refused up front, not by the kernel's OOM killer.
        ("heightmap_resolution = 32", "heightmap_resolution = 160000", "world.heightmap_resolution"),
        ("heightmap_resolution = 32", "heightmap_resolution = 32\ncolour = 3", "colour"),
        ("blocks_per_scenario = 5", "blocks_per_scenario = 0", "world.blocks_per_scenario"),
        ("episodes = 3", "episodes = 0", "simulation.episodes"),
        ("max_pushes = 8", "max_pushes = -2", "simulation.max_pushes"),
        ("push_length_m = 0.10", "push_length_m = -0.1", "world.push_length_m"),
        ("box_inner_width_m = 0.15", "box_inner_width_m = 0.4", "world.box_inner_width_m"),
        ("skip_untouched_pushes = true", "skip_untouched_pushes = true\nprobes_per_state = 1000", "simulation.probes_per_state"),
        ("skip_untouched_pushes = true", "skip_untouched_pushes = true\nprobes_per_state = -1", "probes_per_state"),
        ("skip_untouched_pushes = true", "skip_untouched_pushes = true\nprobe_rule = \"aimed\"", "probe_rule"),
    ];
    for (i, (from, to, field)) in cases.iter().enumerate() {
        assert!(base.contains(from), "tiny.toml lacks `{from}`");
        let config = dir.path().join(format!("bad-{i}.toml"));
        std::fs::write(&config, base.replacen(from, to, 1)).unwrap();
        let out = dir.path().join(format!("out-{i}"));
        let output = pushbox()
            .args(["simulate", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{to} was accepted");
        assert!(stderr.contains(field), "{to}: the error does not name {field}:\n{stderr}");
        assert!(stderr.contains(&format!("bad-{i}.toml")), "the error does not name the file:\n{stderr}");
        assert!(!out.exists(), "{to}: an output directory was created");
    }
}

/// An --out that is an existing file is refused by name, and the file is left as it was.
#[test]
fn an_out_that_is_a_file_is_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("not-a-dir");
    std::fs::write(&file, b"keep me").unwrap();
    let output = pushbox().args(["simulate", "--config"]).arg(tiny_config()).arg("--out").arg(&file).output().unwrap();
    assert_refused(&output, &["not-a-dir", "is a file, not a directory"]);
    let episodes = dir.path().join("episodes");
    simulate(&episodes, &tiny_config(), 1, 1);
    let output = pushbox().args(["extract", "--episodes"]).arg(&episodes).arg("--out").arg(&file).output().unwrap();
    assert_refused(&output, &["not-a-dir", "is a file, not a directory"]);
    assert_eq!(std::fs::read(&file).unwrap(), b"keep me");
}

#[test]
fn a_non_empty_out_is_refused_unless_forced() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("episodes");
    simulate_tiny(&out, &["--episodes", "1"]);
    let before = dir_contents(&out);
    let output = pushbox()
        .args(["simulate", "--config"])
        .arg(tiny_config())
        .arg("--out")
        .arg(&out)
        .args(["--episodes", "2"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("--force"));
    assert!(before == dir_contents(&out), "a refused run changed the directory");
    simulate_tiny(&out, &["--episodes", "2", "--force"]);
    assert_eq!(mcap_files(&out).len(), 2);

    // --force never deletes files the stage did not write.
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let output = pushbox()
        .args(["simulate", "--config"])
        .arg(tiny_config())
        .arg("--out")
        .arg(&out)
        .args(["--episodes", "1", "--force"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(out.join("notes.txt").exists() && mcap_files(&out).len() == 2);
}

#[test]
fn an_interrupted_run_leaves_nothing_that_looks_finished() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("episodes");
    let mut child = pushbox()
        .args(["simulate", "--config"])
        .arg(tiny_config())
        .arg("--out")
        .arg(&out)
        .args(["--episodes", "400", "--jobs", "1"])
        .stderr(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once it has finished a few episodes but long before the end.
    wait_while_running(&mut child, "three episodes were finished", || mcap_files(&out).len() >= 3);
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!out.join("simulate.json").exists(), "the manifest exists although the run was killed");
    for entry in std::fs::read_dir(&out).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name.ends_with(".tmp") {
            continue;
        }
        assert!(name.ends_with(".mcap"), "unexpected {name}");
        // Every file under a final name is complete.
        run_ok(pushbox().arg("inspect").arg(&path));
    }
    // The next start clears the temporary leftovers.
    simulate_tiny(&out, &["--episodes", "2", "--force"]);
    let names: Vec<String> = dir_contents(&out).into_iter().map(|(n, _)| n).collect();
    assert_eq!(names, ["episode-000000.mcap", "episode-000001.mcap", "simulate.json"]);
}

#[test]
fn inspect_rejects_an_unfinished_log() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("episodes");
    simulate_tiny(&out, &["--episodes", "1"]);
    let file = out.join("episode-000000.mcap");
    let bytes = std::fs::read(&file).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let output = pushbox().arg("inspect").arg(&cut).output().unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("cut.mcap"));
}

/// (topic, log time, bytes) of every message of a log except those on `skip`.
fn messages(path: &Path, skip: &str) -> Vec<(String, u64, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic != skip)
        .map(|m| (m.channel.topic.clone(), m.log_time, m.data.into_owned()))
        .collect()
}

#[test]
fn probes_are_logged_for_the_official_readers_and_leave_the_episodes_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let config = tiny_config_with_probes(dir.path(), 3);
    let (plain, probed) = (dir.path().join("plain"), dir.path().join("probed"));
    simulate(&plain, &tiny_config(), 3, 9);
    simulate(&probed, &config, 3, 9);

    let manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(probed.join("simulate.json")).unwrap()).unwrap();
    let plain_manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(plain.join("simulate.json")).unwrap()).unwrap();
    assert_eq!(manifest["pushes"], plain_manifest["pushes"]);
    assert_eq!(manifest["probes"].as_u64().unwrap(), 3 * manifest["pushes"].as_u64().unwrap());
    assert!(plain_manifest.get("probes").is_none(), "a run without probes records no probe count");

    let files = mcap_files(&probed);
    for file in &files {
        // Every message but the probes is the one the run without probes wrote.
        let twin = plain.join(file.file_name().unwrap());
        assert!(messages(file, "/probe") == messages(&twin, "/probe"), "{} differs from its run without probes", file.display());
        assert!(messages(&twin, "").len() < messages(file, "").len());
    }
    let checked = run_ok(std::process::Command::new(python()).arg(repo_root().join("tests/checkers/check_mcap.py")).args(&files));
    let report: serde_json::Value = serde_json::from_slice(&checked.stdout).unwrap();
    for (file, episode) in files.iter().zip(manifest["episode_files"].as_array().unwrap()) {
        let r = &report[file.to_str().unwrap()];
        assert_eq!(r["probes"].as_u64().unwrap(), 3 * episode["pushes"].as_u64().unwrap());
        assert_eq!(r["rerun_rows"]["/probe"], r["probes"]);
    }
    let inspected = run_ok(pushbox().arg("inspect").arg(&files[0]));
    assert!(String::from_utf8_lossy(&inspected.stdout).contains("pushbox.Probe"));
}
