//! `pushbox bench net --op-times` on a small network: the profile's rows are the network's
//! operations (as many convolutions and batch norms per step as the hourglass has), each kind's
//! total is the sum of its rows, and the three phases of a training step make up the step; and
//! `--peak`'s figures.

mod common;

use std::collections::BTreeMap;

use common::*;

/// (ms per step, calls per step, share) of every OP row, by name.
fn op_rows(stdout: &str) -> BTreeMap<String, (f64, f64, f64)> {
    stdout
        .lines()
        .filter_map(|line| line.strip_prefix("OP "))
        .map(|line| {
            let mut fields = line.splitn(4, ' ');
            let mut number = |key: &str| -> f64 {
                let field = fields.next().unwrap_or_else(|| panic!("{line}: no {key}"));
                field.strip_prefix(key).and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("{line}: {key}"))
            };
            let (ms, calls, share) = (number("ms_per_step="), number("calls_per_step="), number("share="));
            (fields.next().unwrap_or_else(|| panic!("{line}: no name")).to_string(), (ms, calls, share))
        })
        .collect()
}

fn bench(mode: &str, extra: &[&str]) -> String {
    let output = run_ok(
        pushbox()
            .args(["bench", "net", "--mode", mode, "--resolution", "16", "--front", "4", "--channels", "8", "--head-kernel", "3"])
            .args(["--batch", "2", "--warmup", "1", "--steps", "3", "--jobs", "1"])
            .args(extra),
    );
    String::from_utf8(output.stdout).unwrap()
}

#[test]
fn the_op_profile_lists_the_networks_operations_and_adds_up() {
    let plain = bench("train", &[]);
    assert!(plain.lines().any(|l| l.starts_with("RESULT ")), "{plain}");
    assert!(!plain.contains("\nOP "), "no profile unless asked for: {plain}");

    let stdout = bench("train", &["--op-times"]);
    let rows = op_rows(&stdout);
    // The hourglass: 96 convolutions and 123 batch norms per step, whatever its widths.
    for (kind, calls) in [("conv forward", 96.0), ("conv backward", 96.0), ("batch norm forward", 123.0), ("batch norm backward", 123.0)] {
        let total = rows.get(&format!("{kind} | all")).unwrap_or_else(|| panic!("no {kind} total in {stdout}"));
        assert_eq!(total.1, calls, "{kind} calls per step");
        let (ms, calls): (f64, f64) = rows
            .iter()
            .filter(|(name, _)| name.starts_with(&format!("{kind} | ")) && !name.ends_with("| all"))
            .fold((0.0, 0.0), |(ms, calls), (_, row)| (ms + row.0, calls + row.1));
        assert_eq!(calls, total.1, "{kind}: the rows' calls are the total's");
        // Each printed to the microsecond.
        assert!((ms - total.0).abs() <= 0.001 * (rows.len() as f64 + 1.0), "{kind}: rows {ms} ms, total {} ms", total.0);
    }
    assert!(rows.keys().any(|name| name.starts_with("conv backward | 3x3 4>4 on 2x16x16")), "shapes in the names: {stdout}");
    let phases: Vec<f64> = ["forward", "backward", "optimizer"].iter().map(|phase| rows[&format!("step | {phase}")].2).collect();
    assert!((phases.iter().sum::<f64>() - 1.0).abs() < 0.002, "the phases make up the step: {phases:?}");
    for (name, row) in &rows {
        assert!(row.0 >= 0.0 && row.2 <= 1.0 + 1e-9, "{name}: {row:?}");
    }

    let inference = op_rows(&bench("infer", &["--op-times"]));
    assert_eq!(inference["conv forward | all"].1, 96.0, "inference convolutions");
    assert!(inference.contains_key("batch norm inference | all") && !inference.contains_key("conv backward | all"), "{inference:?}");
}

/// `--peak` adds this machine's FMA peak and memory bandwidth on the run's threads, as positive
/// figures, after the network's own; without it neither is printed.
#[test]
fn the_peaks_are_printed_only_when_asked_for() {
    let plain = bench("infer", &[]);
    assert!(!plain.contains("peak_"), "{plain}");
    let stdout = bench("infer", &["--peak"]);
    let result = stdout.lines().find(|l| l.starts_with("RESULT ")).unwrap_or_else(|| panic!("{stdout}"));
    let field = |key: &str| -> f64 {
        let value = result.split(' ').find_map(|f| f.strip_prefix(key)).unwrap_or_else(|| panic!("no {key} in {result}"));
        value.parse().unwrap_or_else(|_| panic!("{key}{value} in {result}"))
    };
    let bandwidth = field("peak_gb_per_s=");
    assert!(bandwidth.is_finite() && bandwidth > 0.0, "{result}");
    if result.contains("peak_gflop_per_s=") {
        assert!(field("peak_gflop_per_s=") > 0.0 && field("of_peak=") > 0.0, "{result}");
    }
}
