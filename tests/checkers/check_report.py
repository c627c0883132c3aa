"""Independent check of the numbers a pushbox report publishes.

Usage: check_report.py REPORT_DIR EXPERIENCES_PARQUET EVAL_DIR [EVAL_DIR ...]

Reads report.md's Table I, its policy table (Tables II and III) and its paired differences, and
recomputes each figure here from the experience table and each evaluation's scenarios.parquet
with pyarrow and numpy: Table I's counts and shares exactly; each metric's mean and share to the
printed digits; each 95% interval against a percentile bootstrap of 20,000 resamples (the report
draws 2,000 of its own, so an interval agrees to within one step of the metric's resolution,
1 / scenarios, plus a tenth of the standard error and the printed rounding); each paired difference's mean exactly and its interval
the same way. Evaluations are named by their directory. Prints a JSON summary of what was
checked; exits non-zero on the first disagreement.
"""

import json
import os
import re
import sys

import numpy as np
import pyarrow.parquet as pq

METRICS = ["n_obj_b", "n_obj_g", "n_obj_t", "n_act"]
BLOCKS = 5


def fail(problem):
    print(problem, file=sys.stderr)
    sys.exit(1)


def tables(markdown):
    """Every Markdown table as (header cells, rows of cells), with the heading above it."""
    found, heading, lines = [], None, markdown.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("## "):
            heading = line[3:].strip()
        if line.startswith("|") and i + 1 < len(lines) and set(lines[i + 1].replace("|", "").strip()) <= set("- "):
            cells = lambda l: [c.strip() for c in l.strip().strip("|").split("|")]
            header, rows = cells(line), []
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(cells(lines[i]))
                i += 1
            found.append((heading, header, rows))
            continue
        i += 1
    return found


def table_under(all_tables, heading_start):
    for heading, header, rows in all_tables:
        if heading and heading.startswith(heading_start):
            return header, rows
    fail(f"report.md has no table under a heading starting {heading_start!r}")


NUMBER = r"[+-]?\d+(?:\.\d+)?"


def interval_cell(text):
    """'4.31 (86.2%) [4.16, 4.45]' or '+0.20 [-0.10, +0.50]' -> (mean, share or None, lo, hi)."""
    m = re.fullmatch(rf"({NUMBER})(?: \(({NUMBER})%\))? \[({NUMBER}), ({NUMBER})\]", text)
    if not m:
        fail(f"cannot read {text!r} as a mean with an interval")
    mean, share, lo, hi = m.groups()
    return float(mean), (float(share) if share else None), float(lo), float(hi)


def decimals(text):
    return len(text.split(".")[1]) if "." in text else 0


def bootstrap(values, rng, resamples=20000):
    values = np.asarray(values, dtype=np.float64)
    picks = rng.integers(0, len(values), size=(resamples, len(values)))
    means = np.sort(values[picks].mean(axis=1))
    return values.mean(), np.percentile(means, 2.5), np.percentile(means, 97.5)


def check_interval(what, printed, values, rng, digits):
    mean, lo, hi = bootstrap(values, rng)
    rounding = 0.5 * 10 ** -digits + 1e-9
    if abs(printed[0] - mean) > rounding:
        fail(f"{what}: mean {printed[0]}, recomputed {mean:.6f}")
    # Integer values give resample means on a grid of 1 / n; two bootstraps' percentiles also
    # differ by their Monte Carlo error, a tenth of the mean's standard error being ample here.
    step = 1.0 / len(values) + 0.1 * np.std(values) / np.sqrt(len(values))
    for name, got, wanted in (("lower", printed[2], lo), ("upper", printed[3], hi)):
        if abs(got - wanted) > step + rounding:
            fail(f"{what}: {name} bound {got}, a 20,000-resample bootstrap gives {wanted:.4f} (allowed {step + rounding:.4f})")
    if not printed[2] - rounding <= printed[0] <= printed[3] + rounding:
        fail(f"{what}: the interval [{printed[2]}, {printed[3]}] does not hold the mean {printed[0]}")


def main():
    report_dir, experiences_path, eval_dirs = sys.argv[1], sys.argv[2], sys.argv[3:]
    markdown = open(os.path.join(report_dir, "report.md")).read()
    all_tables = tables(markdown)
    rng = np.random.default_rng(1)
    checked = {"table_i_rows": 0, "metrics": 0, "intervals": 0, "paired": 0}

    # Table I from the experience table.
    experiences = pq.read_table(experiences_path, columns=["reward_change", "new_on_floor", "new_in_box"])
    pushes = experiences.num_rows
    counts = {
        "Total number of pushes": pushes,
        "- leading to changes": int(np.count_nonzero(experiences.column("reward_change").to_numpy() > 0)),
        "- at least one object fell to the ground": int(np.count_nonzero(experiences.column("new_on_floor").to_numpy() > 0)),
        "- at least one object fell into the box": int(np.count_nonzero(experiences.column("new_in_box").to_numpy() > 0)),
    }
    _, rows = table_under(all_tables, "Table I")
    for row in rows:
        wanted = counts.get(row[0])
        if wanted is None:
            continue
        m = re.fullmatch(r"(\d+)(?: \((\d+\.\d)%\))?", row[1])
        if not m or int(m.group(1)) != wanted:
            fail(f"Table I {row[0]!r}: the report says {row[1]!r}, the table counts {wanted}")
        if m.group(2) is not None and abs(float(m.group(2)) - 100 * wanted / pushes) > 0.05 + 1e-9:
            fail(f"Table I {row[0]!r}: share {m.group(2)}%, recomputed {100 * wanted / pushes:.3f}%")
        checked["table_i_rows"] += 1
    if checked["table_i_rows"] != len(counts):
        fail(f"Table I lists {checked['table_i_rows']} of the {len(counts)} rows")

    # Tables II and III from each evaluation's scenarios.
    scenarios = {}
    for d in eval_dirs:
        t = pq.read_table(os.path.join(d, "scenarios.parquet")).to_pydict()
        for a, b, c in zip(t["n_obj_b"], t["n_obj_g"], t["n_obj_t"]):
            if a + b + c != BLOCKS:
                fail(f"{d}: a scenario's blocks add up to {a + b + c}, not {BLOCKS}")
        scenarios[os.path.basename(os.path.normpath(d))] = t
    header, rows = table_under(all_tables, "Tables II and III")
    columns = {name: header.index(label) for name, label in
               [("n_obj_b", "N_ObjB (%)"), ("n_obj_g", "N_ObjG (%)"), ("n_obj_t", "N_ObjT (%)"), ("n_act", "N_Act")]}
    listed = {row[0]: row for row in rows}
    for name, t in scenarios.items():
        row = listed.get(name) or fail(f"the policy table has no row for {name}")
        if int(row[header.index("scenarios")]) != len(t["seed"]):
            fail(f"{name}: {row[header.index('scenarios')]} scenarios in the report, {len(t['seed'])} in its table")
        for metric, column in columns.items():
            cell = row[column]
            printed = interval_cell(cell)
            values = np.asarray(t[metric], dtype=np.float64)
            check_interval(f"{name} {metric}", printed, values, rng, decimals(cell.split(" ")[0]))
            if printed[1] is not None and abs(printed[1] - 100 * values.mean() / BLOCKS) > 0.05 + 1e-9:
                fail(f"{name} {metric}: share {printed[1]}%, recomputed {100 * values.mean() / BLOCKS:.3f}%")
            checked["metrics"] += 1
            checked["intervals"] += 1

    # Paired differences on shared scenarios.
    header, rows = table_under(all_tables, "Paired differences")
    # Either one row per pair (delta N_ObjB and delta N_Act), or, beyond a few evaluations, one row
    # per model with a column of delta N_ObjB per baseline.
    cells = []
    if header[0] == "model":
        for row in rows:
            for label, cell in zip(header[1:], row[1:]):
                cells.append((row[0], label.removeprefix("minus "), "n_obj_b", cell))
    else:
        for row in rows:
            a, b = row[0].split(" - ")
            for metric, label in (("n_obj_b", "delta N_ObjB"), ("n_act", "delta N_Act")):
                cells.append((a, b, metric, row[header.index(label)]))
    pairs_seen = set()
    for a, b, metric, cell in cells:
        if a not in scenarios or b not in scenarios or cell == "other scenarios":
            continue
        if scenarios[a]["seed"] != scenarios[b]["seed"]:
            fail(f"{a} - {b} is listed, but the two met other scenarios")
        differences = np.asarray(scenarios[a][metric], dtype=np.float64) - np.asarray(scenarios[b][metric], dtype=np.float64)
        check_interval(f"{a} - {b} {metric}", interval_cell(cell), differences, rng, decimals(cell.split(" ")[0]))
        pairs_seen.add((a, b))
    checked["paired"] = len(pairs_seen)
    if header[0] != "model":
        pairs = len(scenarios) * (len(scenarios) - 1) // 2
        if checked["paired"] != pairs:
            fail(f"{checked['paired']} paired differences checked, {pairs} pairs expected")
    print(json.dumps(checked))


if __name__ == "__main__":
    main()
