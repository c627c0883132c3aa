//! Helpers for integration tests that run the real `pushbox` binary in a temporary directory.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn pushbox() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pushbox"))
}

pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn tiny_config() -> PathBuf {
    repo_root().join("pipelines/tiny.toml")
}

/// Runs a command and returns its output, failing the test with both streams when it fails.
pub fn run_ok(command: &mut Command) -> Output {
    let output = command.output().expect("the binary runs");
    assert!(
        output.status.success(),
        "{command:?} failed ({}):\nstdout:\n{}\nstderr:\n{}",
        output.status,
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// The Python of a venv that scripts/setup-test-env.sh makes: `$variable`, else `~/.cache/pushbox/<venv>`.
/// A missing venv is a failure, never a skip.
fn venv_python(variable: &str, venv: &str, what: &str) -> PathBuf {
    let path = std::env::var_os(variable).map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(std::env::var_os("HOME").expect("HOME is set")).join(".cache/pushbox").join(venv).join("bin/python")
    });
    assert!(
        path.exists(),
        "{what} not installed at {}: run `bash scripts/setup-test-env.sh` (or the README's test command)",
        path.display()
    );
    path
}

/// The Python interpreter of the test checkers' venv.
pub fn python() -> PathBuf {
    venv_python("PUSHBOX_TEST_PYTHON", "venv", "the test checkers are")
}

/// The Python of the PyTorch venv (the loader test).
pub fn torch_python() -> PathBuf {
    venv_python("PUSHBOX_TORCH_PYTHON", "torch-venv", "PyTorch for the loader test is")
}

/// Sorted (relative path, bytes) of every file under a directory.
pub fn dir_contents(dir: &Path) -> Vec<(String, Vec<u8>)> {
    fn walk(root: &Path, dir: &Path, files: &mut Vec<(String, Vec<u8>)>) {
        for entry in std::fs::read_dir(dir).expect("the directory exists") {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(root, &path, files);
            } else {
                let name = path.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                files.push((name, std::fs::read(&path).unwrap()));
            }
        }
    }
    let mut files = Vec::new();
    walk(dir, dir, &mut files);
    files.sort();
    files
}

/// Asserts a refused command: a non-zero exit and an error that contains every one of `wanted`.
pub fn assert_refused(output: &Output, wanted: &[&str]) {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "expected a failure, got success:\n{stderr}");
    for text in wanted {
        assert!(stderr.contains(text), "the error lacks `{text}`:\n{stderr}");
    }
}

/// `pushbox simulate --config CONFIG --out OUT` and `extra`, not yet run.
pub fn simulate_command(out: &Path, config: &Path, extra: &[&str]) -> Command {
    let mut command = pushbox();
    command.args(["simulate", "--config"]).arg(config).arg("--out").arg(out).args(extra);
    command
}

/// Simulates `episodes` tiny-profile (or `config`) episodes with `seed` into `out`.
pub fn simulate(out: &Path, config: &Path, episodes: u32, seed: u32) {
    run_ok(&mut simulate_command(out, config, &["--episodes", &episodes.to_string(), "--seed", &seed.to_string()]));
}

/// `pushbox train` of a one-epoch tiny model on the committed tiny dataset into `out`, with
/// `extra` flags, not yet run.
pub fn train_tiny_command(out: &Path, extra: &[&str]) -> Command {
    let mut command = pushbox();
    command
        .args(["train", "--config"])
        .arg(tiny_config())
        .arg("--data")
        .arg(tiny_dataset().join("experiences.parquet"))
        .arg("--out")
        .arg(out)
        .args(["--epochs", "1"])
        .args(extra);
    command
}

/// Simulates tiny episodes into `dir/episodes` and extracts them into `dir`
/// (`experiences.parquet`, `episodes.parquet`, `dataset.json`).
pub fn simulate_and_extract(dir: &Path, episodes: u32, seed: u32) {
    let logs = dir.join("episodes");
    simulate(&logs, &tiny_config(), episodes, seed);
    run_ok(pushbox().args(["extract", "--episodes"]).arg(&logs).arg("--out").arg(dir));
}

/// The committed tiny dataset (`fixtures/tiny/data`: three episodes of the tiny profile, run seed
/// 1), shared by the tests that only need a dataset, so they do not each simulate their own.
/// Tests read it and never write into it.
pub fn tiny_dataset() -> PathBuf {
    repo_root().join("fixtures/tiny/data")
}

/// A copy of the tiny profile in `dir` that makes `probes` counterfactual probes per state.
pub fn tiny_config_with_probes(dir: &Path, probes: u32) -> PathBuf {
    let config = dir.join("tiny-probes.toml");
    let base = std::fs::read_to_string(tiny_config()).unwrap();
    let line = "skip_untouched_pushes = true";
    assert!(base.contains(line), "tiny.toml lacks `{line}`");
    std::fs::write(&config, base.replacen(line, &format!("{line}\nprobes_per_state = {probes}"), 1)).unwrap();
    config
}

/// Waits until `done()` holds while `child` runs, polling every 20 ms. Fails with `what` when
/// the child ends first, and after ten minutes as a guard against a hang (on any machine the
/// tiny profile gets there in seconds; the limit measures nothing).
pub fn wait_while_running(child: &mut std::process::Child, what: &str, mut done: impl FnMut() -> bool) {
    let guard = std::time::Instant::now() + std::time::Duration::from_secs(600);
    while !done() {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the process ended ({status}) before {what}");
        }
        assert!(std::time::Instant::now() < guard, "still waiting after ten minutes for {what}: hung?");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}
