//! The training data loader on a real extracted tiny table.

mod common;

use common::*;

#[test]
fn an_extracted_table_loads_for_training_and_bad_tables_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let episodes = dir.path().join("episodes");
    run_ok(
        pushbox()
            .args(["simulate", "--config"])
            .arg(tiny_config())
            .arg("--out")
            .arg(&episodes)
            .args(["--episodes", "3"]),
    );
    run_ok(pushbox().args(["extract", "--episodes"]).arg(&episodes).arg("--out").arg(dir.path()));
    let table = dir.path().join("experiences.parquet");
    let data = pushbox::model::data::load_experiences(&table, 32).unwrap();
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(episodes.join("simulate.json")).unwrap()).unwrap();
    assert_eq!(data.len() as u64, manifest["pushes"].as_u64().unwrap());
    assert_eq!(data.heightmap.len(), data.len() * 32 * 32);
    assert!(data.heightmap(0).iter().any(|&h| h > 0.2), "the first heightmap shows blocks");
    assert!(data.reward_change.iter().all(|&r| r == 0.0 || r == 1.0));

    // A model of another resolution is refused, naming the file and the column.
    let err = pushbox::model::data::load_experiences(&table, 64).unwrap_err().to_string();
    assert!(err.contains("experiences.parquet") && err.contains("heightmap"), "{err}");
    // A table without the training columns (episodes.parquet) is refused.
    let err = pushbox::model::data::load_experiences(&dir.path().join("episodes.parquet"), 32)
        .unwrap_err()
        .to_string();
    assert!(err.contains("lacks the required columns"), "{err}");
}
