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

    // A non-finite reward (a table edited by hand) is refused where it enters, naming the file,
    // the column and the row's push index, not left to surface as a diverging loss.
    let edited = dir.path().join("edited.parquet");
    let script = "import sys, pyarrow as pa, pyarrow.parquet as pq\n\
                  t = pq.read_table(sys.argv[1])\n\
                  i = t.schema.get_field_index('reward_push')\n\
                  values = t.column(i).to_pylist()\n\
                  values[3] = float('nan')\n\
                  t = t.set_column(i, 'reward_push', pa.array(values, pa.float32()))\n\
                  pq.write_table(t, sys.argv[2], compression='zstd')\n\
                  print(t.column('index')[3].as_py())\n";
    let output = std::process::Command::new(python()).args(["-c", script]).arg(&table).arg(&edited).output().unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let index = String::from_utf8_lossy(&output.stdout).trim().to_string();
    let err = pushbox::model::data::load_experiences(&edited, 32).unwrap_err().to_string();
    for wanted in ["edited.parquet", "`reward_push` holds NaN", &format!("push index {index}")] {
        assert!(err.contains(wanted), "{err} lacks {wanted}");
    }

    // The same table rewritten with pyarrow's default compression (snappy) loads as it was.
    let snappy = dir.path().join("snappy.parquet");
    let script = "import sys, pyarrow.parquet as pq\n\
                  pq.write_table(pq.read_table(sys.argv[1]), sys.argv[2])\n\
                  assert pq.ParquetFile(sys.argv[2]).metadata.row_group(0).column(0).compression == 'SNAPPY'\n";
    let output = std::process::Command::new(python()).args(["-c", script]).arg(&table).arg(&snappy).output().unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let reread = pushbox::model::data::load_experiences(&snappy, 32).unwrap();
    assert_eq!(reread.heightmap, data.heightmap);
    assert_eq!(reread.reward_push, data.reward_push);
}
