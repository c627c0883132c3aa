//! `pushbox extract` and `pushbox stats` end to end on the tiny profile, checked by pyarrow and
//! DuckDB, plus the bad-input cases.

mod common;

use common::*;
use std::path::{Path, PathBuf};

const OUTPUTS: [&str; 3] = ["experiences.parquet", "episodes.parquet", "dataset.json"];

fn extract(episodes: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    pushbox()
        .args(["extract", "--episodes"])
        .arg(episodes)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

/// Asserts a failed extract: non-zero exit, the message names `names`, and no output (final or
/// temporary) was left in `out`.
fn assert_refused_leaving_nothing(output: &std::process::Output, out: &Path, names: &str) {
    assert_refused(output, &[names]);
    if out.exists() {
        for entry in std::fs::read_dir(out).unwrap() {
            let name = entry.unwrap().file_name().to_string_lossy().into_owned();
            assert!(
                !OUTPUTS.iter().any(|o| name.starts_with(o)),
                "a failed extract left {name}"
            );
        }
    }
}

fn tiny_episodes(dir: &Path, n: u32) -> PathBuf {
    let episodes = dir.join("episodes");
    simulate(&episodes, &tiny_config(), n, 3);
    episodes
}

#[test]
fn extracted_tables_are_read_by_pyarrow_and_duckdb_and_match_the_logs() {
    let dir = tempfile::tempdir().unwrap();
    let episodes = tiny_episodes(dir.path(), 4);
    let output = extract(&episodes, dir.path(), &[]);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let checked = run_ok(
        std::process::Command::new(python())
            .arg(repo_root().join("tests/checkers/check_dataset.py"))
            .arg(dir.path())
            .arg(&episodes),
    );
    let report: serde_json::Value = serde_json::from_slice(&checked.stdout).unwrap();
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(episodes.join("simulate.json")).unwrap()).unwrap();
    assert_eq!(report["rows"], manifest["pushes"], "one row per logged push");
    assert_eq!(report["episodes"], 4);
    // Every reward was recomputed from the logged heightmaps, and the rows include pushes with
    // each kind of reward, so the recomputation is not of zeros only.
    assert_eq!(report["rewards_recomputed"], manifest["pushes"]);
    for kind in ["with_change", "with_distance_reward"] {
        assert!(report[kind].as_u64().unwrap() > 0, "no push {kind} among the checked rows: {report}");
    }

    // stats agrees with dataset.json and with the simulator's own counts.
    let stats = run_ok(pushbox().arg("stats").arg(dir.path().join("experiences.parquet")).arg("--json"));
    let stats: serde_json::Value = serde_json::from_slice(&stats.stdout).unwrap();
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("dataset.json")).unwrap()).unwrap();
    assert_eq!(stats["table_i"], info["table_i"]);
    assert_eq!(stats["table_i"]["pushes"], manifest["pushes"]);
    assert_eq!(stats["table_i"]["leading_to_changes"], manifest["pushes_with_change"]);
    assert_eq!(stats["table_i"]["with_object_on_floor"], manifest["pushes_onto_floor"]);
    assert_eq!(stats["table_i"]["with_object_in_box"], manifest["pushes_into_box"]);
    let text = run_ok(pushbox().arg("stats").arg(dir.path().join("experiences.parquet")));
    assert!(String::from_utf8_lossy(&text.stdout).contains("leading to changes"));
    let inspected = run_ok(pushbox().arg("inspect").arg(dir.path().join("experiences.parquet")));
    let inspected = String::from_utf8_lossy(&inspected.stdout);
    assert!(inspected.contains("next_heightmap") && inspected.contains("tau_mask_px"), "{inspected}");
}

#[test]
fn the_same_inputs_give_byte_identical_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let episodes = tiny_episodes(dir.path(), 3);
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    assert!(extract(&episodes, &a, &["--jobs", "1"]).status.success());
    assert!(extract(&episodes, &b, &["--jobs", "2"]).status.success());
    assert!(dir_contents(&a) == dir_contents(&b), "two extractions of the same logs differ");
    // Existing outputs are refused without --force, replaced with it.
    let again = extract(&episodes, &a, &[]);
    assert_refused(&again, &["--force"]);
    assert!(extract(&episodes, &a, &["--force"]).status.success());
    assert!(dir_contents(&a) == dir_contents(&b));
}

#[test]
fn damaged_or_mismatched_logs_are_refused_with_the_file_named() {
    let dir = tempfile::tempdir().unwrap();
    let episodes = tiny_episodes(dir.path(), 3);
    let pristine = std::fs::read(episodes.join("episode-000001.mcap")).unwrap();
    let case = |name: &str, bytes: &[u8]| {
        let case_dir = dir.path().join(name);
        std::fs::create_dir_all(&case_dir).unwrap();
        for f in ["episode-000000.mcap", "episode-000002.mcap", "simulate.json"] {
            std::fs::copy(episodes.join(f), case_dir.join(f)).unwrap();
        }
        std::fs::write(case_dir.join("episode-000001.mcap"), bytes).unwrap();
        case_dir
    };

    // Truncated.
    let truncated = case("truncated", &pristine[..pristine.len() * 2 / 3]);
    let out = dir.path().join("out-truncated");
    assert_refused_leaving_nothing(&extract(&truncated, &out, &[]), &out, "episode-000001.mcap");

    // A corrupted chunk: flip bytes inside the compressed data.
    let mut corrupt = pristine.clone();
    let middle = corrupt.len() / 2;
    for b in &mut corrupt[middle..middle + 64] {
        *b ^= 0x5a;
    }
    let corrupted = case("corrupted", &corrupt);
    let out = dir.path().join("out-corrupted");
    assert_refused_leaving_nothing(&extract(&corrupted, &out, &[]), &out, "episode-000001.mcap");

    // --skip-bad goes on without it and lists it.
    let out = dir.path().join("out-skip");
    let output = extract(&corrupted, &out, &["--skip-bad"]);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(info["total_episodes"], 2);
    assert_eq!(info["provenance"]["skipped"][0]["file"], "episode-000001.mcap");

    // A log that lacks a required topic.
    let no_push = case("no-push", &log_without_push_topic("pushbox.episode/1"));
    let out = dir.path().join("out-no-push");
    assert_refused_leaving_nothing(&extract(&no_push, &out, &[]), &out, "/push");

    // A log of another format version is refused with both tags named.
    let other_format = case("other-format", &log_without_push_topic("pushbox.episode/0"));
    let out = dir.path().join("out-other-format");
    let output = extract(&other_format, &out, &[]);
    assert_refused_leaving_nothing(&output, &out, "\"pushbox.episode/0\"");
    assert_refused(&output, &["episode-000001.mcap", "\"pushbox.episode/1\""]);

    // Logs of two resolutions mixed.
    let config48 = dir.path().join("tiny48.toml");
    let text = std::fs::read_to_string(tiny_config()).unwrap();
    std::fs::write(&config48, text.replacen("heightmap_resolution = 32", "heightmap_resolution = 48", 1)).unwrap();
    let other = dir.path().join("episodes48");
    simulate(&other, &config48, 2, 3);
    let mixed = case("mixed", &std::fs::read(other.join("episode-000001.mcap")).unwrap());
    let out = dir.path().join("out-mixed");
    assert_refused_leaving_nothing(&extract(&mixed, &out, &[]), &out, "two resolutions");

    // An empty directory.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let out = dir.path().join("out-empty");
    assert_refused_leaving_nothing(&extract(&empty, &out, &[]), &out, "no episode logs");
}

/// `--config` may change the rewards only: a world that contradicts the logs' own (another
/// resolution, another table) is refused naming the field and both values, before anything is
/// decoded; a config that changes a reward parameter is used for the rewards, beside the logs' world.
#[test]
fn a_config_that_contradicts_the_logs_world_is_refused_and_its_rewards_are_used() {
    let dir = tempfile::tempdir().unwrap();
    let episodes = tiny_episodes(dir.path(), 2);
    let text = std::fs::read_to_string(tiny_config()).unwrap();
    let variant = |name: &str, from: &str, to: &str| {
        assert!(text.contains(from), "tiny.toml has no {from:?}");
        let path = dir.path().join(name);
        std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
        path
    };
    for (name, from, to, wanted) in [
        ("r48.toml", "heightmap_resolution = 32", "heightmap_resolution = 48", ["world.heightmap_resolution = 48", "= 32"]),
        ("table.toml", "table_side_m = 0.336", "table_side_m = 0.2", ["world.table_side_m = 0.2", "= 0.336"]),
    ] {
        let config = variant(name, from, to);
        for extra in [vec![], vec!["--skip-bad"]] {
            let out = dir.path().join(format!("out-{name}"));
            let mut args = vec!["--config", config.to_str().unwrap()];
            args.extend(extra.iter().copied());
            let output = extract(&episodes, &out, &args);
            assert_refused_leaving_nothing(&output, &out, name);
            assert_refused(&output, &wanted);
        }
    }
    let plain = dir.path().join("out-plain");
    assert!(extract(&episodes, &plain, &[]).status.success());
    let rewards = variant("rewards.toml", "box_reward = 10.0", "box_reward = 5.0");
    let out = dir.path().join("out-rewards");
    let output = extract(&episodes, &out, &["--config", rewards.to_str().unwrap()]);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let info = |dir: &Path| -> serde_json::Value { serde_json::from_slice(&std::fs::read(dir.join("dataset.json")).unwrap()).unwrap() };
    let (with, without) = (info(&out), info(&plain));
    assert_eq!(with["rewards"]["box_reward"], 5.0);
    for key in ["resolution", "pixel_size_m", "workspace_side_m", "table_side_m", "table_height_m"] {
        assert_eq!(with[key], without[key], "{key}: the logs' world, whatever --config says");
    }
}

/// One flipped bit anywhere in a log, or a cut at any offset, gives `inspect` and `extract` an
/// error that names the file or (with `--skip-bad`) a clean skip, never a crash: no abort, no
/// panic, no allocation of whatever a corrupt length claims.
#[test]
fn flipped_bits_and_cuts_anywhere_in_a_log_are_errors_or_skips_never_crashes() {
    let dir = tempfile::tempdir().unwrap();
    let episodes = tiny_episodes(dir.path(), 2);
    let pristine = std::fs::read(episodes.join("episode-000001.mcap")).unwrap();
    let case_dir = dir.path().join("case");
    std::fs::create_dir_all(&case_dir).unwrap();
    for f in ["episode-000000.mcap", "simulate.json"] {
        std::fs::copy(episodes.join(f), case_dir.join(f)).unwrap();
    }
    let damaged = case_dir.join("episode-000001.mcap");
    let mut cases: Vec<(String, Vec<u8>)> = Vec::new();
    let step = (pristine.len() / 97).max(1);
    for offset in (0..pristine.len()).step_by(step) {
        let mut bytes = pristine.clone();
        bytes[offset] ^= 1 << (offset % 8);
        cases.push((format!("bit {} of byte {offset}", offset % 8), bytes));
    }
    for cut in (1..pristine.len()).step_by((pristine.len() / 23).max(1)) {
        cases.push((format!("cut at {cut}"), pristine[..cut].to_vec()));
    }
    let no_crash = |what: &str, output: &std::process::Output| {
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(matches!(output.status.code(), Some(0 | 1)), "{what}: exit {:?}\n{stderr}", output.status);
        assert!(!stderr.contains("panicked"), "{what}: {stderr}");
        if !output.status.success() {
            assert!(stderr.contains("episode-000001.mcap"), "{what}: the error does not name the file:\n{stderr}");
        }
    };
    for (what, bytes) in &cases {
        std::fs::write(&damaged, bytes).unwrap();
        no_crash(what, &pushbox().arg("inspect").arg(&damaged).output().unwrap());
        let out = dir.path().join("out");
        let output = extract(&case_dir, &out, &["--skip-bad", "--force"]);
        no_crash(what, &output);
        assert!(output.status.success(), "{what}: --skip-bad gave up:\n{}", String::from_utf8_lossy(&output.stderr));
    }
}

/// A non-finite height in a log is refused where it enters, naming the file, the message and the
/// pixel, and `--skip-bad` leaves that log out.
#[test]
fn a_log_with_a_nan_height_is_refused_naming_the_message_and_pixel() {
    let dir = tempfile::tempdir().unwrap();
    let episodes = tiny_episodes(dir.path(), 2);
    let bad = dir.path().join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    for f in ["episode-000000.mcap", "simulate.json"] {
        std::fs::copy(episodes.join(f), bad.join(f)).unwrap();
    }
    let pristine = std::fs::read(episodes.join("episode-000001.mcap")).unwrap();
    std::fs::write(bad.join("episode-000001.mcap"), log_with_height(&pristine, 2, f32::NAN)).unwrap();
    let out = dir.path().join("out");
    let output = extract(&bad, &out, &[]);
    assert_refused_leaving_nothing(&output, &out, "episode-000001.mcap");
    assert_refused(&output, &["/heightmap message 2 holds NaN at row 0, column 5", "finite"]);
    let output = extract(&bad, &out, &["--skip-bad"]);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(info["total_episodes"], 1);
}

/// A finished MCAP file with the episode metadata but no `/push` channel.
/// A hand-made log with only a `/heightmap` channel, whose `episode` metadata has `format`.
fn log_without_push_topic(format: &str) -> Vec<u8> {
    let mut cursor = std::io::Cursor::new(Vec::new());
    {
        let mut writer = mcap::Writer::new(&mut cursor).unwrap();
        let schema = writer.add_schema("foxglove.RawImage", "protobuf", b"").unwrap();
        writer
            .add_channel(schema, "/heightmap", "protobuf", &Default::default())
            .unwrap();
        let metadata = [("format", format), ("pushes", "0"), ("heightmap_resolution", "32"), ("episode_index", "1")]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        writer
            .write_metadata(&mcap::records::Metadata {
                name: "episode".into(),
                metadata,
            })
            .unwrap();
        writer
            .attach(&mcap::Attachment {
                log_time: 0,
                create_time: 0,
                name: "config.toml".into(),
                media_type: "application/toml".into(),
                data: std::borrow::Cow::Borrowed(b""),
            })
            .unwrap();
        writer.finish().unwrap();
    }
    cursor.into_inner()
}

/// Logs that no finished simulate run vouches for (its simulate.json missing, as after an
/// interrupted run, or listing other logs) are refused naming the directory and the way out;
/// with --allow-incomplete they are extracted and dataset.json says so.
#[test]
fn an_interrupted_or_edited_collection_is_refused_unless_allowed_and_then_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let episodes = tiny_episodes(dir.path(), 3);
    let interrupted = dir.path().join("interrupted");
    std::fs::create_dir_all(&interrupted).unwrap();
    for f in ["episode-000000.mcap", "episode-000001.mcap"] {
        std::fs::copy(episodes.join(f), interrupted.join(f)).unwrap();
    }
    let out = dir.path().join("out-interrupted");
    let output = extract(&interrupted, &out, &[]);
    assert_refused_leaving_nothing(&output, &out, "interrupted");
    assert_refused(&output, &["simulate.json", "did not finish", "--allow-incomplete"]);

    // A log deleted from a finished collection.
    let edited = dir.path().join("edited");
    std::fs::create_dir_all(&edited).unwrap();
    for f in ["episode-000000.mcap", "episode-000002.mcap", "simulate.json"] {
        std::fs::copy(episodes.join(f), edited.join(f)).unwrap();
    }
    let out = dir.path().join("out-edited");
    let output = extract(&edited, &out, &[]);
    assert_refused_leaving_nothing(&output, &out, "edited");
    assert_refused(&output, &["1 of its 3 logs missing (episode-000001.mcap)"]);

    // Allowed: extracted, said and recorded.
    let output = extract(&interrupted, &out, &["--allow-incomplete"]);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert!(String::from_utf8_lossy(&output.stderr).contains("did not finish"), "the warning is not shown");
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(info["total_episodes"], 2);
    let recorded = &info["provenance"]["incomplete"][0];
    assert_eq!(recorded["logs"], 2);
    assert!(recorded["problem"].as_str().unwrap().contains("no simulate.json"), "{recorded}");

    // A complete collection records nothing of the kind.
    let out = dir.path().join("out-complete");
    assert!(extract(&episodes, &out, &[]).status.success());
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("dataset.json")).unwrap()).unwrap();
    assert!(info["provenance"].get("incomplete").is_none());
}

#[test]
fn shards_simulated_as_separate_jobs_extract_to_the_same_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole");
    simulate(&whole, &tiny_config(), 5, 2);
    let parent = dir.path().join("sharded");
    for shard in ["0/2", "1/2"] {
        run_ok(
            pushbox()
                .args(["simulate", "--config"])
                .arg(tiny_config())
                .arg("--out")
                .arg(parent.join(format!("shard-{}", &shard[..1])))
                .args(["--episodes", "5", "--seed", "2", "--shard", shard]),
        );
    }
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(parent.join("shard-1/simulate.json")).unwrap()).unwrap();
    assert_eq!((manifest["first_episode"].as_u64(), manifest["end_episode"].as_u64()), (Some(2), Some(5)));
    assert!(parent.join("shard-1/episode-000004.mcap").is_file() && !parent.join("shard-1/episode-000000.mcap").exists());
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    assert!(extract(&whole, &a, &[]).status.success());
    assert!(extract(&parent, &b, &[]).status.success());
    assert_eq!(
        std::fs::read(a.join("experiences.parquet")).unwrap(),
        std::fs::read(b.join("experiences.parquet")).unwrap(),
        "the union of the shards is the unsharded dataset"
    );
    let bad = pushbox().args(["simulate", "--config"]).arg(tiny_config()).arg("--out").arg(dir.path().join("x")).args(["--shard", "2/2"]).output().unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("--shard"));
}

/// A copy of a log with one entry of its `episode` metadata replaced (messages and attachments
/// as they were), written with the official mcap crate.
fn log_with_metadata(bytes: &[u8], key: &str, value: &str) -> Vec<u8> {
    rewritten_log(bytes, Some((key, value)), None)
}

/// A copy of a log whose `/heightmap` message `map` has the height `value` at pixel 5.
fn log_with_height(bytes: &[u8], map: u32, value: f32) -> Vec<u8> {
    rewritten_log(bytes, None, Some((map, value)))
}

fn rewritten_log(bytes: &[u8], metadata: Option<(&str, &str)>, height: Option<(u32, f32)>) -> Vec<u8> {
    use prost::Message as _;
    let summary = mcap::read::Summary::read(bytes).unwrap().expect("a summary section");
    let mut cursor = std::io::Cursor::new(Vec::new());
    {
        let mut writer = mcap::Writer::new(&mut cursor).unwrap();
        let mut maps = 0;
        for message in mcap::MessageStream::new(bytes).unwrap() {
            let mut message = message.unwrap();
            if message.channel.topic == "/heightmap" {
                if let Some((_, value)) = height.filter(|&(map, _)| map == maps) {
                    let mut image = foxglove::messages::RawImage::decode(message.data.as_ref()).unwrap();
                    let mut data = image.data.to_vec();
                    data[20..24].copy_from_slice(&value.to_le_bytes());
                    image.data = data.into();
                    message.data = std::borrow::Cow::Owned(image.encode_to_vec());
                }
                maps += 1;
            }
            writer.write(&message).unwrap();
        }
        for index in &summary.metadata_indexes {
            let mut record = mcap::read::metadata(bytes, index).unwrap();
            if let (Some((key, value)), "episode") = (metadata, record.name.as_str()) {
                record.metadata.insert(key.to_string(), value.to_string());
            }
            writer.write_metadata(&record).unwrap();
        }
        for index in &summary.attachment_indexes {
            writer.attach(&mcap::read::attachment(bytes, index).unwrap()).unwrap();
        }
        writer.finish().unwrap();
    }
    cursor.into_inner()
}

#[test]
fn a_log_with_an_unknown_block_shape_is_refused_or_skipped_with_the_field_named() {
    let dir = tempfile::tempdir().unwrap();
    let episodes = tiny_episodes(dir.path(), 3);
    let pristine = std::fs::read(episodes.join("episode-000001.mcap")).unwrap();
    // The unchanged copy still extracts: the rewrite itself is not what is refused.
    let same = dir.path().join("same");
    std::fs::create_dir_all(&same).unwrap();
    std::fs::write(same.join("episode-000001.mcap"), log_with_metadata(&pristine, "format", "pushbox.episode/1")).unwrap();
    let output = extract(&same, &dir.path().join("out-same"), &["--allow-incomplete"]);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));

    let bad = dir.path().join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    for f in ["episode-000000.mcap", "episode-000002.mcap", "simulate.json"] {
        std::fs::copy(episodes.join(f), bad.join(f)).unwrap();
    }
    std::fs::write(bad.join("episode-000001.mcap"), log_with_metadata(&pristine, "block_shapes", "0,1,9,2,3")).unwrap();
    let out = dir.path().join("out-bad");
    let output = extract(&bad, &out, &[]);
    assert_refused_leaving_nothing(&output, &out, "episode-000001.mcap");
    assert_refused(&output, &["block_shapes", "\"9\"", "0 to 7"]);

    let out = dir.path().join("out-skip");
    let output = extract(&bad, &out, &["--skip-bad"]);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(info["total_episodes"], 2);
    assert_eq!(info["provenance"]["skipped"][0]["file"], "episode-000001.mcap");
}

#[test]
fn probes_extract_to_their_own_table_with_rewards_that_recompute_from_the_logs() {
    let dir = tempfile::tempdir().unwrap();
    let config = tiny_config_with_probes(dir.path(), 4);
    let (plain_logs, probed_logs) = (dir.path().join("plain-episodes"), dir.path().join("probed-episodes"));
    simulate(&plain_logs, &tiny_config(), 3, 4);
    simulate(&probed_logs, &config, 3, 4);
    let (plain, probed) = (dir.path().join("plain"), dir.path().join("probed"));
    assert!(extract(&plain_logs, &plain, &[]).status.success());
    let output = extract(&probed_logs, &probed, &[]);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert!(!plain.join("probes.parquet").exists(), "a dataset without probes has no probe table");

    // The performed pushes are the same experiences with or without probes.
    let rows = |dir: &Path, table: &str| -> serde_json::Value {
        let out = run_ok(std::process::Command::new(python()).arg(repo_root().join("tests/checkers/dump_parquet.py")).arg(dir.join(table)));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    assert_eq!(rows(&plain, "experiences.parquet")["rows"], rows(&probed, "experiences.parquet")["rows"]);

    // Every probe row recomputes from the logs with numpy; DuckDB reads the table.
    let checked = run_ok(
        std::process::Command::new(python())
            .arg(repo_root().join("tests/checkers/check_probes.py"))
            .arg(&probed)
            .arg(&probed_logs),
    );
    let report: serde_json::Value = serde_json::from_slice(&checked.stdout).unwrap();
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(probed.join("dataset.json")).unwrap()).unwrap();
    let pushes = info["table_i"]["pushes"].as_u64().unwrap();
    assert_eq!(report["rows"].as_u64().unwrap(), 4 * pushes);
    assert_eq!(report["duckdb_rows"], report["rows"]);
    assert_eq!(info["files"]["probes"], "probes.parquet");
    assert_eq!(info["probe_table_i"]["pushes"].as_u64().unwrap(), 4 * pushes);
    assert_eq!(info["probe_table_i"]["leading_to_changes"], report["leading_to_changes"]);

    // stats prints the probes' Table I beside the performed pushes'.
    let stats = run_ok(pushbox().arg("stats").arg(probed.join("experiences.parquet")).arg("--json"));
    let stats: serde_json::Value = serde_json::from_slice(&stats.stdout).unwrap();
    assert_eq!(stats["table_i"], info["table_i"]);
    assert_eq!(stats["probes"]["table_i"], info["probe_table_i"]);
    let text = run_ok(pushbox().arg("stats").arg(probed.join("experiences.parquet")));
    assert!(String::from_utf8_lossy(&text.stdout).contains("TABLE I  PROBES"));

    // Re-extracting the logs without probes with --force leaves no stale probe table behind.
    assert!(extract(&plain_logs, &probed, &["--force"]).status.success());
    assert!(!probed.join("probes.parquet").exists());
}
