//! The `report` stage: one self-contained `index.html` (inline SVG and PNG, no script, no
//! network) and `report.md` (figures under `figures/`) with the paper's tables and figures for a
//! set of evaluations: Table I of the dataset, a Table II / III style table of every policy with
//! the published numbers beside ours and paired differences, learning curves (Fig. 5), score maps
//! (Fig. 4), rollout drawings (Fig. 6) and the provenance of everything. Each evaluation finds its
//! model, training metrics and dataset through provenance; whatever cannot be reached is stated
//! on the page as a gap and the rest is still rendered.

pub mod figures;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use arrow::array::AsArray;
use arrow::datatypes::{UInt32Type, UInt64Type, UInt8Type};
use base64::Engine as _;
use plotters::style::RGBColor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::formats::episode_read::EpisodeLog;
use crate::formats::evaluation::{EvaluationSummary, Metric, ModelIdentity, SCENARIOS_FILE};
use crate::formats::parquet_read::ProjectedTable;
use crate::model::input::{BoxInfo, InputEncoder};
use crate::model::policy::LearnedPolicy;
use crate::model::saved::{load_model, LoadedModel, METRICS_FILE};
use crate::output::write_atomic;
use crate::provenance;
use crate::sim::frame::{push_theta, HeightmapFrame};
use figures::{Arrow, Curve, Panel};

pub const INDEX_FILE: &str = "index.html";
pub const MARKDOWN_FILE: &str = "report.md";
pub const FIGURES_DIR: &str = "figures";

#[derive(Debug, Clone)]
pub struct ReportOptions {
    pub evaluations: Vec<PathBuf>,
    pub out: PathBuf,
    pub force: bool,
    /// Recorded rollouts drawn per evaluation (Fig. 6).
    pub rollouts_per_evaluation: usize,
}

/// What the report found.
#[derive(Debug, Clone)]
pub struct ReportSummary {
    pub evaluations: usize,
    pub models: usize,
    pub figures: Vec<String>,
    pub gaps: Vec<String>,
}

/// The published numbers (Tables II and III): (variant, encoding, sigma or None, losses) ->
/// (N_ObjB, N_ObjG, N_ObjT, N_Act).
fn paper_row(variant: &str, encoding: &str, sigma: Option<f64>, losses: &str) -> Option<[f64; 4]> {
    let rows: [(&str, &str, Option<f64>, &str, [f64; 4]); 15] = [
        ("shead", "botenc", Some(5.0), "q", [4.05, 0.62, 0.34, 11.7]),
        ("shead", "visenc", Some(5.0), "q", [4.21, 0.58, 0.21, 10.3]),
        ("tnets", "botenc", Some(5.0), "q,m", [4.30, 0.67, 0.03, 11.1]),
        ("tnets", "visenc", Some(5.0), "q,m", [4.39, 0.53, 0.09, 9.7]),
        ("mhead", "botenc", Some(5.0), "q,qm,m", [4.47, 0.52, 0.01, 10.1]),
        ("mhead", "visenc", Some(5.0), "q,qm,m", [4.50, 0.47, 0.03, 16.8]),
        ("mhead", "combined", Some(5.0), "q,qm,m", [4.47, 0.53, 0.00, 9.8]),
        ("mhead", "botenc", None, "q,qm,m", [4.26, 0.74, 0.00, 9.7]),
        ("mhead", "visenc", None, "q,qm,m", [4.41, 0.59, 0.01, 14.8]),
        ("mhead", "botenc", Some(10.0), "q,qm,m", [4.45, 0.54, 0.01, 10.2]),
        ("mhead", "visenc", Some(10.0), "q,qm,m", [4.63, 0.32, 0.04, 18.8]),
        ("mhead", "botenc", Some(20.0), "q,qm,m", [3.93, 0.50, 0.56, 13.9]),
        ("mhead", "visenc", Some(20.0), "q,qm,m", [4.01, 0.43, 0.56, 21.7]),
        ("mhead", "botenc", Some(5.0), "qm", [4.32, 0.67, 0.01, 9.4]),
        ("mhead", "visenc", Some(5.0), "qm", [4.39, 0.55, 0.06, 17.5]),
    ];
    let extra: [(&str, &str, Option<f64>, &str, [f64; 4]); 2] = [
        ("mhead", "botenc", Some(5.0), "q,m", [4.37, 0.63, 0.00, 9.9]),
        ("mhead", "visenc", Some(5.0), "q,m", [4.45, 0.47, 0.08, 16.5]),
    ];
    rows.iter()
        .chain(extra.iter())
        .find(|(v, e, s, l, _)| *v == variant && *e == encoding && *s == sigma && *l == losses)
        .map(|row| row.4)
}

/// The paper's Table I (D_off).
const PAPER_TABLE_I: [u64; 4] = [82458, 51189, 8232, 969];

struct Scenario {
    seed: u64,
    n: [f64; 4],
}

struct ModelEntry {
    loaded: LoadedModel,
    /// (epoch, train loss, validation loss)
    metrics: Vec<(u32, f64, f64)>,
}

struct Evaluation {
    dir: PathBuf,
    name: String,
    summary: EvaluationSummary,
    scenarios: Vec<Scenario>,
    model: Option<ModelEntry>,
    rollouts: Vec<PathBuf>,
}

fn read_scenarios(path: &Path) -> Result<Vec<Scenario>> {
    let columns = ["seed", "n_obj_b", "n_obj_g", "n_obj_t", "n_act"];
    let mut table = ProjectedTable::open(path, &columns)?;
    let mut out = Vec::new();
    while let Some(batch) = table.next_batch()? {
        let seed = table.column(&batch, "seed")?.as_primitive_opt::<UInt64Type>().cloned();
        let count = |name: &str| -> Result<Vec<f64>> {
            let column = table.column(&batch, name)?;
            if let Some(a) = column.as_primitive_opt::<UInt8Type>() {
                return Ok(a.values().iter().map(|&v| v as f64).collect());
            }
            if let Some(a) = column.as_primitive_opt::<UInt32Type>() {
                return Ok(a.values().iter().map(|&v| v as f64).collect());
            }
            Err(table.error(format!("column `{name}` has an unexpected type")))
        };
        let seed = seed.ok_or_else(|| table.error("column `seed` is not uint64"))?;
        let (b, g, t, a) = (count("n_obj_b")?, count("n_obj_g")?, count("n_obj_t")?, count("n_act")?);
        for i in 0..batch.num_rows() {
            out.push(Scenario {
                seed: seed.value(i),
                n: [b[i], g[i], t[i], a[i]],
            });
        }
    }
    Ok(out)
}

/// The first of the model's files whose sha256 is not the one the evaluation recorded (unreadable
/// counts as changed).
fn changed_model_file(dir: &Path, identity: &crate::formats::evaluation::ModelIdentity) -> Option<&'static str> {
    use crate::model::saved::{CARD_FILE, WEIGHTS_FILE};
    [(CARD_FILE, &identity.config_json_sha256), (WEIGHTS_FILE, &identity.weights_sha256)]
        .into_iter()
        .find(|(file, recorded)| crate::provenance::file_sha256(&dir.join(file)).ok().as_ref() != Some(*recorded))
        .map(|(file, _)| file)
}

/// Where an evaluation's model is: relative to its summary's directory, or for a summary that
/// does not record that, as evaluate was given it.
fn model_dir(summary_dir: &Path, identity: &ModelIdentity) -> PathBuf {
    match &identity.dir_from_summary {
        Some(relative) => summary_dir.join(relative),
        None => identity.dir.clone(),
    }
}

fn load_evaluation(dir: &Path, gaps: &mut Vec<String>) -> Result<Evaluation> {
    let summary = EvaluationSummary::read(dir)?;
    let scenarios = read_scenarios(&dir.join(SCENARIOS_FILE))?;
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or(summary.policy.clone());
    let mut model = None;
    if summary.is_model() {
        match &summary.model {
            None => gaps.push(format!("{}: summary.json names no model directory", dir.display())),
            Some(identity) => match load_model(&model_dir(dir, identity), &burn::tensor::Device::flex()) {
                Err(e) => gaps.push(format!("{name}: its model is not reachable ({e}); score maps and learning curve left out")),
                // Whatever is found there now must be the model that was evaluated, or its card
                // would describe another model's rows.
                Ok(loaded) if let Some(changed) = changed_model_file(&loaded.dir, identity) => gaps.push(format!(
                    "{name}: the model found at {} is not the one evaluated (its {changed} differs from the sha256 \
                     in summary.json); its card, score maps and learning curve left out",
                    loaded.dir.display()
                )),
                Ok(loaded) => {
                    let metrics = match crate::formats::metrics::read_learning_curve(&loaded.dir.join(METRICS_FILE)) {
                        Ok(m) => m,
                        Err(e) => {
                            gaps.push(format!("{name}: the training metrics are not readable ({e})"));
                            Vec::new()
                        }
                    };
                    model = Some(ModelEntry { loaded, metrics });
                }
            },
        }
    }
    let rollouts = summary.recorded.iter().map(|f| dir.join(f)).collect();
    Ok(Evaluation {
        dir: dir.to_path_buf(),
        name,
        summary,
        scenarios,
        model,
        rollouts,
    })
}

fn html_escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// A table rendered twice: HTML and Markdown.
struct Table {
    header: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Table {
    fn html(&self) -> String {
        let mut s = String::from("<table>\n<tr>");
        for h in &self.header {
            let _ = write!(s, "<th>{}</th>", html_escape(h));
        }
        s.push_str("</tr>\n");
        for row in &self.rows {
            s.push_str("<tr>");
            for cell in row {
                let _ = write!(s, "<td>{}</td>", html_escape(cell));
            }
            s.push_str("</tr>\n");
        }
        s.push_str("</table>\n");
        s
    }

    fn markdown(&self) -> String {
        let cell = |c: &str| c.replace('|', "\\|");
        let mut s = format!("| {} |\n", self.header.iter().map(|h| cell(h)).collect::<Vec<_>>().join(" | "));
        let _ = writeln!(s, "|{}|", vec![" --- "; self.header.len()].join("|"));
        for row in &self.rows {
            let _ = writeln!(s, "| {} |", row.iter().map(|c| cell(c)).collect::<Vec<_>>().join(" | "));
        }
        s
    }
}

/// The page being built, in both formats.
struct Page {
    html: String,
    markdown: String,
    figures: Vec<(String, Vec<u8>)>,
}

impl Page {
    fn section(&mut self, id: &str, title: &str) {
        let _ = writeln!(self.html, "<h2 id=\"{id}\">{}</h2>", html_escape(title));
        let _ = writeln!(self.markdown, "\n## {title}\n");
    }

    fn paragraph(&mut self, text: &str) {
        let _ = writeln!(self.html, "<p>{}</p>", html_escape(text));
        let _ = writeln!(self.markdown, "{text}\n");
    }

    fn table(&mut self, table: &Table) {
        self.html.push_str(&table.html());
        self.markdown.push_str(&table.markdown());
        self.markdown.push('\n');
    }

    /// `name`, or with a number before its extension when a figure of that name exists: two
    /// figures never share a file.
    fn unique_figure_name(&self, name: &str) -> String {
        let taken = |n: &str| self.figures.iter().any(|(f, _)| f == n);
        if !taken(name) {
            return name.to_string();
        }
        let (stem, extension) = name.rsplit_once('.').unwrap_or((name, ""));
        (2..).map(|i| format!("{stem}-{i}.{extension}")).find(|n| !taken(n)).expect("some number is free")
    }

    fn svg(&mut self, name: &str, caption: &str, svg: String) {
        let name = &self.unique_figure_name(name);
        // Inline SVG: drop the XML declaration, keep the element.
        let element = svg.find("<svg").map_or(svg.as_str(), |i| &svg[i..]);
        let _ = writeln!(self.html, "<figure>{element}<figcaption>{}</figcaption></figure>", html_escape(caption));
        let _ = writeln!(self.markdown, "![{caption}]({FIGURES_DIR}/{name})\n");
        self.figures.push((name.to_string(), svg.into_bytes()));
    }

    fn png(&mut self, name: &str, caption: &str, png: Vec<u8>) {
        let name = &self.unique_figure_name(name);
        let data = base64::engine::general_purpose::STANDARD.encode(&png);
        let _ = writeln!(
            self.html,
            "<figure><img alt=\"{0}\" src=\"data:image/png;base64,{data}\"><figcaption>{0}</figcaption></figure>",
            html_escape(caption)
        );
        let _ = writeln!(self.markdown, "![{caption}]({FIGURES_DIR}/{name})\n");
        self.figures.push((name.to_string(), png));
    }
}

fn metric_cell(m: &Metric, percent: bool) -> String {
    let (mean, [lo, hi]) = (m.mean, m.ci95);
    match (percent, m.percent) {
        (true, Some(share)) => format!("{mean:.2} ({share:.1}%) [{lo:.2}, {hi:.2}]"),
        (true, None) => format!("{mean:.2} [{lo:.2}, {hi:.2}]"),
        (false, _) => format!("{mean:.1} [{lo:.1}, {hi:.1}]"),
    }
}

/// How a model of an iterated collection was made: its warm start and the share of its episodes
/// a model drove (none for the paper's one round of exploration).
fn iterated_collection(card: &crate::model::saved::ModelCard) -> Option<String> {
    let inputs = card
        .data
        .provenance
        .as_ref()
        .and_then(|p| serde_json::from_value::<crate::formats::experience::DatasetProvenance>(p.clone()).ok())
        .map(|p| p.inputs)
        .unwrap_or_default();
    let driven = inputs.iter().filter(|i| i.driving_model_sha256.is_some()).count();
    match (&card.init, driven) {
        (None, 0) => None,
        (init, _) => Some(format!(
            "iterated collection: {driven} of the {} episodes of its data were collected with an earlier model \
             choosing pushes{}",
            inputs.len(),
            init.as_ref().map_or(String::new(), |i| format!(", and training started from the weights of {}", i.dir.display()))
        )),
    }
}

fn paired_difference(a: &Evaluation, b: &Evaluation, metric: usize, rng: &mut ChaCha8Rng) -> Option<(f64, [f64; 2])> {
    let seeds_a: Vec<u64> = a.scenarios.iter().map(|s| s.seed).collect();
    let seeds_b: Vec<u64> = b.scenarios.iter().map(|s| s.seed).collect();
    if seeds_a != seeds_b || seeds_a.is_empty() {
        return None;
    }
    let differences: Vec<f64> = a.scenarios.iter().zip(&b.scenarios).map(|(x, y)| x.n[metric] - y.n[metric]).collect();
    Some(crate::stages::evaluate::bootstrap(&differences, 2000, rng))
}

/// Up to this many evaluations, the report lists the paired difference of every pair; beyond
/// it (an ablation grid: 17 models and 3 baselines make 190 pairs) each model against each
/// baseline, one row per model.
const ALL_PAIRS_UP_TO: usize = 6;

/// A paired difference of N_ObjB as a table cell: mean and interval, signed.
fn interval_cell((mean, [lo, hi]): (f64, [f64; 2])) -> String {
    format!("{mean:+.2} [{lo:+.2}, {hi:+.2}]")
}

/// The section of paired differences between evaluations that met the same scenarios.
fn paired_differences(page: &mut Page, evaluations: &[Evaluation]) {
    let mut rng = ChaCha8Rng::seed_from_u64(0x5EED);
    page.section("paired", "Paired differences on shared scenarios");
    let baselines: Vec<&Evaluation> = evaluations.iter().filter(|e| !e.summary.is_model()).collect();
    if evaluations.len() > ALL_PAIRS_UP_TO && !baselines.is_empty() {
        let mut rows = Vec::new();
        for a in evaluations.iter().filter(|e| e.summary.is_model()) {
            let cells: Vec<String> = baselines
                .iter()
                .map(|b| paired_difference(a, b, 0, &mut rng).map_or_else(|| "other scenarios".into(), interval_cell))
                .collect();
            rows.push(std::iter::once(a.name.clone()).chain(cells).collect());
        }
        page.paragraph(&format!(
            "Delta N_ObjB of each model minus each baseline: per-scenario differences, mean and paired bootstrap 95% \
             interval; an interval excluding 0 is a difference the scenarios resolve. With more than {ALL_PAIRS_UP_TO} \
             evaluations only these pairs are listed; `pushbox report` over any two gives theirs."
        ));
        page.table(&Table {
            header: std::iter::once("model".to_string()).chain(baselines.iter().map(|b| format!("minus {}", b.name))).collect(),
            rows,
        });
        return;
    }
    let mut pairs = Vec::new();
    for (i, a) in evaluations.iter().enumerate() {
        for b in evaluations.iter().skip(i + 1) {
            if let Some(objects_in_box) = paired_difference(a, b, 0, &mut rng) {
                let act = paired_difference(a, b, 3, &mut rng).expect("same scenarios");
                pairs.push(vec![
                    format!("{} - {}", a.name, b.name),
                    interval_cell(objects_in_box),
                    format!("{:+.1} [{:+.1}, {:+.1}]", act.0, act.1[0], act.1[1]),
                ]);
            }
        }
    }
    if pairs.is_empty() {
        page.paragraph("No two evaluations share their scenarios (same seeds), so no paired difference is shown.");
    } else {
        page.paragraph("Per-scenario differences, mean and paired bootstrap 95% interval; an interval excluding 0 is a difference the scenarios resolve.");
        page.table(&Table {
            header: vec!["pair".into(), "delta N_ObjB".into(), "delta N_Act".into()],
            rows: pairs,
        });
    }
}

/// Score maps of one state (Fig. 4): Q, M and Q_m of the chosen orientation with the push drawn.
fn score_map_figure(entry: &ModelEntry, rollout: &Path) -> Result<(String, Vec<u8>)> {
    let log = EpisodeLog::read(rollout)?;
    let card = &entry.loaded.card;
    let n = log.resolution;
    let encoder = InputEncoder::new(&card.world, &card.train, card.network.encoding);
    let policy = LearnedPolicy::new(entry.loaded.model.clone(), encoder, burn::tensor::Device::flex());
    let info = BoxInfo {
        uv: [log.meta::<f64>("box_u")? as f32, log.meta::<f64>("box_v")? as f32],
        side: log.meta::<u8>("box_side")?,
        inner_width_m: log.meta::<f64>("box_inner_width_m")? as f32,
    };
    let maps = policy.maps(log.heightmap(0), &info)?;
    let plane = n * n;
    let best = maps
        .score
        .iter()
        .enumerate()
        .filter(|(_, v)| !v.is_nan())
        .fold((0usize, f32::NEG_INFINITY), |acc, (i, &v)| if v > acc.1 { (i, v) } else { acc });
    let k = best.0 / plane;
    let (row, col) = ((best.0 % plane) / n, best.0 % n);
    let frame = HeightmapFrame::new(n, card.world.workspace_side_m);
    let length_px = card.world.push_length_m / frame.pixel_m();
    let theta = push_theta(k as u32);
    let arrow = Arrow {
        start: (col as f64, row as f64),
        end: (col as f64 + length_px * libm::cos(theta), row as f64 + length_px * libm::sin(theta)),
    };
    let white = RGBColor(255, 255, 255);
    let slice = |v: &Vec<f32>| v[k * plane..(k + 1) * plane].to_vec();
    let q = slice(&maps.q);
    let mut panels = vec![(String::from("Q"), q, "Q (reward estimate)".to_string())];
    if let Some(mask) = &maps.mask {
        panels.push(("M".into(), slice(mask), "M (change probability)".into()));
        panels.push(("Q_m = Q * M".into(), slice(&maps.score), "Q * M".into()));
    }
    let panels: Vec<Panel> = panels
        .iter()
        .map(|(title, values, bar)| Panel {
            title: format!("{title}, orientation {k} ({:.1} deg)", theta.to_degrees()),
            values,
            resolution: n,
            bar_label: bar.clone(),
            arrows: vec![(arrow, white, None)],
            target: Some((info.uv[0] as f64, info.uv[1] as f64)),
        })
        .collect();
    let caption = format!(
        "{} {:?}: maps of the first state of {} for the chosen orientation; the arrow is the selected push (k {k}, row {row}, col {col})",
        card.variant.name(),
        card.network.encoding,
        rollout.file_name().unwrap_or_default().to_string_lossy()
    );
    let short = format!("{} {:?}: push (k {k}, row {row}, col {col})", card.variant.name(), card.network.encoding);
    Ok((caption, figures::heatmap_row(&short, &panels)?))
}

/// A rollout drawing (Fig. 6): the first heightmap with every push as a numbered arrow, early
/// (black) to late (red).
fn rollout_figure(rollout: &Path, label: &str) -> Result<(String, Vec<u8>)> {
    let log = EpisodeLog::read(rollout)?;
    let n = log.resolution;
    let side: f64 = log.meta("workspace_side_m")?;
    let frame = HeightmapFrame::new(n, side);
    let total = log.pushes.len().max(1);
    let arrows = log
        .pushes
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let (u0, v0) = frame.world_to_uv(p.start_x, p.start_y);
            let (u1, v1) = frame.world_to_uv(p.end_x, p.end_y);
            let t = if total > 1 { i as f64 / (total - 1) as f64 } else { 0.0 };
            let color = RGBColor((255.0 * t) as u8, 0, 0);
            (Arrow { start: (u0, v0), end: (u1, v1) }, color, Some(format!("{}", i + 1)))
        })
        .collect();
    let in_box: u32 = log.meta("n_in_box")?;
    let on_floor: u32 = log.meta("n_on_floor")?;
    let caption = format!(
        "{label}, {}: {} pushes, {in_box} into the box, {on_floor} onto the floor (arrows numbered, black early to red late; the blue circle is p_box)",
        rollout.file_name().unwrap_or_default().to_string_lossy(),
        log.pushes.len()
    );
    let panel = Panel {
        title: "first heightmap (m)".into(),
        values: log.heightmap(0),
        resolution: n,
        bar_label: "height (m)".into(),
        arrows,
        target: Some((log.meta::<f64>("box_u")?, log.meta::<f64>("box_v")?)),
    };
    let short = format!("{label}: {} pushes, {in_box} in box, {on_floor} on floor", log.pushes.len());
    Ok((caption, figures::heatmap_row(&short, &[panel])?))
}

fn is_owned_output(name: &str) -> bool {
    matches!(name, INDEX_FILE | MARKDOWN_FILE | FIGURES_DIR)
}

/// Runs the stage.
pub fn run(options: &ReportOptions) -> Result<ReportSummary> {
    if options.evaluations.is_empty() {
        return Err(Error::Invalid("no evaluation directories given; pass RUN/eval/* (directories written by `pushbox evaluate`)".into()));
    }
    let mut gaps = Vec::new();
    let mut evaluations = Vec::new();
    for dir in &options.evaluations {
        match load_evaluation(dir, &mut gaps) {
            Ok(e) => evaluations.push(e),
            Err(e) => gaps.push(format!("{} is left out: {e}", dir.display())),
        }
    }
    if evaluations.is_empty() {
        return Err(Error::Input {
            path: options.evaluations[0].clone(),
            problem: format!("no readable evaluation among the {} given: {}", options.evaluations.len(), gaps.join("; ")),
        });
    }
    disambiguate_names(&mut evaluations);
    crate::output::prepare_dir(&options.out, options.force, is_owned_output)?;

    let mut page = Page {
        html: String::new(),
        markdown: String::new(),
        figures: Vec::new(),
    };

    table_i_section(&mut page, &evaluations, &mut gaps)?;
    policies_section(&mut page, &evaluations)?;
    learning_curves_section(&mut page, &evaluations)?;
    budget_section(&mut page, &evaluations)?;
    score_maps_section(&mut page, &evaluations, &mut gaps)?;
    rollouts_section(&mut page, &evaluations, &mut gaps, options.rollouts_per_evaluation)?;
    provenance_section(&mut page, &evaluations, &gaps)?;

    write_report(&options.out, &page)?;
    Ok(ReportSummary {
        evaluations: evaluations.len(),
        models: evaluations.iter().filter(|e| e.model.is_some()).count(),
        figures: page.figures.iter().map(|(n, _)| n.clone()).collect(),
        gaps,
    })
}

/// Evaluations are named by their directories. Where two share a name (`s1/eval/mhead-visenc`
/// and `s2/eval/mhead-visenc`), each of them is named by as many of its parent directories as
/// tell them apart, so that no table row, pair or figure file stands for two of them; the same
/// directory given twice gets a number.
fn disambiguate_names(evaluations: &mut [Evaluation]) {
    let parts: Vec<Vec<String>> = evaluations
        .iter()
        .map(|e| {
            let dir = std::fs::canonicalize(&e.dir).unwrap_or_else(|_| e.dir.clone());
            dir.components()
                .filter_map(|c| match c {
                    std::path::Component::Normal(part) => Some(part.to_string_lossy().into_owned()),
                    _ => None,
                })
                .collect()
        })
        .collect();
    let suffix = |i: usize, depth: usize| parts[i][parts[i].len().saturating_sub(depth)..].join("/");
    let names: Vec<String> = evaluations.iter().map(|e| e.name.clone()).collect();
    for (i, name) in names.iter().enumerate() {
        let group: Vec<usize> = (0..names.len()).filter(|&j| &names[j] == name).collect();
        if group.len() < 2 {
            continue;
        }
        let longest = group.iter().map(|&j| parts[j].len()).max().unwrap_or(1);
        let depth = (2..=longest)
            .find(|&d| group.iter().all(|&j| parts[j] == parts[i] || suffix(j, d) != suffix(i, d)))
            .unwrap_or(longest);
        let mut named = suffix(i, depth);
        if named.is_empty() {
            named = name.clone();
        }
        let twin = group.iter().filter(|&&j| j < i && parts[j] == parts[i]).count();
        if twin > 0 {
            named = format!("{named} ({})", twin + 1);
        }
        evaluations[i].name = named;
    }
}

/// A figure's file name part for an evaluation's name (which may hold `/`).
fn figure_stem(name: &str) -> String {
    name.chars().map(|c| if c.is_ascii_alphanumeric() || "._-".contains(c) { c } else { '-' }).collect()
}

/// Writes the figures, then `report.md`, then `index.html` last (a directory with it is a
/// complete report).
fn write_report(out: &Path, page: &Page) -> Result<()> {
    let figures_dir = out.join(FIGURES_DIR);
    std::fs::create_dir_all(&figures_dir).map_err(|e| Error::io(&figures_dir, e))?;
    for (name, bytes) in &page.figures {
        write_atomic(&figures_dir.join(name), bytes)?;
    }
    let title = "pushbox report";
    let markdown = format!("# {title}\n{}", page.markdown);
    write_atomic(&out.join(MARKDOWN_FILE), markdown.as_bytes())?;
    let html = format!(
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{title}</title>\n<style>\n\
         body {{ font-family: sans-serif; margin: 2em; color: #222; max-width: 1400px; }}\n\
         table {{ border-collapse: collapse; margin: 1em 0; }}\n\
         th, td {{ border: 1px solid #bbb; padding: 4px 8px; text-align: left; font-size: 14px; }}\n\
         th {{ background: #eee; }}\n figure {{ margin: 1em 0; }}\n img, svg {{ max-width: 100%; height: auto; }}\n\
         figcaption {{ font-size: 13px; color: #555; }}\n</style>\n</head>\n<body>\n<h1>{title}</h1>\n{}\n</body>\n</html>\n",
        page.html
    );
    write_atomic(&out.join(INDEX_FILE), html.as_bytes())?;
    Ok(())
}

/// Table I: the dataset of the first model that names a reachable one, beside the paper's.
fn table_i_section(page: &mut Page, evaluations: &[Evaluation], gaps: &mut Vec<String>) -> Result<()> {
    page.section("table-i", "Table I: the dataset");
    let dataset = evaluations
        .iter()
        .filter_map(|e| e.model.as_ref())
        .map(|m| (m.loaded.card.data.path.clone(), m.loaded.card.data.resolved_path(&m.loaded.dir), &m.loaded.card.data.sha256))
        .next();
    // The table found must be the one the model was trained on, or Table I would describe
    // another dataset.
    let read = |found: &Path, sha256: &str| -> Result<crate::stats::DatasetStats> {
        if crate::provenance::file_sha256(found)? != sha256 {
            return Err(Error::Input {
                path: found.to_path_buf(),
                problem: "is not the table the model was trained on (its sha256 differs from the model card's)".into(),
            });
        }
        crate::stats::dataset_stats(found)
    };
    match dataset.as_ref().map(|(path, found, sha256)| (path, read(found, sha256))) {
        Some((path, Ok(stats))) => {
            let t = &stats.table_i;
            let pct = |n: u64| format!("{n} ({:.1}%)", 100.0 * n as f64 / t.pushes.max(1) as f64);
            let paper = |n: u64| format!("{n} ({:.1}%)", 100.0 * n as f64 / PAPER_TABLE_I[0] as f64);
            page.paragraph(&format!("{} ({} episodes)", path.display(), stats.episodes));
            page.table(&Table {
                header: vec!["".into(), "this dataset".into(), "paper (D_off)".into()],
                rows: vec![
                    vec!["Total number of pushes".into(), t.pushes.to_string(), PAPER_TABLE_I[0].to_string()],
                    vec!["- leading to changes".into(), pct(t.leading_to_changes), paper(PAPER_TABLE_I[1])],
                    vec!["- at least one object fell to the ground".into(), pct(t.with_object_on_floor), paper(PAPER_TABLE_I[2])],
                    vec!["- at least one object fell into the box".into(), pct(t.with_object_in_box), paper(PAPER_TABLE_I[3])],
                ],
            });
        }
        Some((path, Err(e))) => {
            let gap = format!("the dataset {} is not readable ({e}); Table I left out", path.display());
            page.paragraph(&format!("Gap: {gap}"));
            gaps.push(gap);
        }
        None => {
            let gap = "no evaluated model leads to a dataset; Table I left out".to_string();
            page.paragraph(&format!("Gap: {gap}"));
            gaps.push(gap);
        }
    }
    Ok(())
}

/// Tables II and III: every policy, the settings that differ from the paper, and the paired differences.
fn policies_section(page: &mut Page, evaluations: &[Evaluation]) -> Result<()> {
    page.section("policies", "Tables II and III: policies on held-out scenarios");
    let mut rows = Vec::new();
    for e in evaluations {
        let s = &e.summary;
        let (variant, encoding, sigma, losses) = match &e.model {
            Some(m) => {
                let t = &m.loaded.card.train;
                (
                    m.loaded.card.variant.name().to_string(),
                    serde_json::to_value(t.encoding).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default(),
                    t.kernel_sigma_px_224,
                    t.effective_losses().iter().map(|l| l.name()).collect::<Vec<_>>().join(","),
                )
            }
            None if s.policy == "greedy-oracle" => ("greedy-oracle (uses the simulator; not learned)".into(), "-".into(), None, "-".into()),
            None => (s.policy.clone(), "-".into(), None, "-".into()),
        };
        let paper = e
            .model
            .as_ref()
            .and_then(|_| paper_row(&variant, &encoding, sigma, &losses))
            .map(|p| format!("{:.2} / {:.2} / {:.2} / {:.1}", p[0], p[1], p[2], p[3]))
            .unwrap_or_else(|| "-".into());
        rows.push(vec![
            e.name.clone(),
            variant,
            encoding,
            if e.model.is_some() { sigma.map_or("none".into(), |s| format!("{s}")) } else { "-".into() },
            losses,
            metric_cell(&s.metrics.n_obj_b, true),
            metric_cell(&s.metrics.n_obj_g, true),
            metric_cell(&s.metrics.n_obj_t, true),
            metric_cell(&s.metrics.n_act, false),
            s.scenarios.to_string(),
            paper,
        ]);
    }
    page.paragraph(
        "Means over scenarios with bootstrap 95% intervals in brackets; percentages of the five blocks. The last \
         column is the paper's published N_ObjB / N_ObjG / N_ObjT / N_Act for the same configuration (Tables II, III; \
         224 x 224 px, 300 scenarios, CoppeliaSim), where one exists.",
    );
    page.table(&Table {
        header: ["evaluation", "model", "encoding", "kernel sigma (224 px)", "losses", "N_ObjB (%)", "N_ObjG (%)", "N_ObjT (%)", "N_Act", "scenarios", "paper B / G / T / Act"]
            .iter()
            .map(|s| s.to_string())
            .collect(),
        rows,
    });
    let mut deviations = Vec::new();
    for e in evaluations {
        let mut what = Vec::new();
        if e.summary.rules.avoid_failed_repeats {
            what.push("a push that changed nothing is not repeated until the scene changes (evaluate.avoid_failed_repeats)".to_string());
            let rules = &e.summary.rules;
            let (metres, rotations) = (rules.failed_push_reach_m.unwrap_or(0.0), rules.failed_push_reach_rotations.unwrap_or(0));
            if metres > 0.0 || rotations > 0 {
                what.push(format!(
                    "nor a push starting within {metres} m of it at an orientation up to {rotations} of 16 steps away (evaluate.failed_push_reach_m, _rotations)"
                ));
            }
        }
        if let Some(m) = &e.model {
            if let Some(views) = e.summary.rules.symmetry_views.filter(|&v| v > 1) {
                what.push(format!(
                    "the policy's maps are the mean of {views} symmetric views of each state (evaluate.symmetry_views)"
                ));
            }
            what.extend(m.loaded.card.train.additions_to_the_paper());
            what.extend(iterated_collection(&m.loaded.card));
        }
        if !what.is_empty() {
            deviations.push(format!("{}: {}", e.name, what.join("; ")));
        }
    }
    if !deviations.is_empty() {
        page.paragraph(&format!("Settings that differ from the paper's method: {}.", deviations.join(". ")));
    }
    paired_differences(page, evaluations);
    Ok(())
}

/// The wall-clock seconds `pipelines/Makefile` timed for a stage of the dataset in `data_dir`
/// (`timing/STAGE.seconds`), when it did.
fn stage_seconds(data_dir: &Path, stage: &str) -> Option<f64> {
    let text = std::fs::read_to_string(data_dir.join("timing").join(format!("{stage}.seconds"))).ok()?;
    text.trim().parse::<f64>().ok().filter(|v| v.is_finite() && *v >= 0.0)
}

/// The budget study (`make study`): N_ObjB of each evaluated model against the samples it trained
/// on and against wall-clock time, its data's collection (simulate and extract, as the pipeline
/// timed them) included, one series per training table. Shown for two or more models.
fn budget_section(page: &mut Page, evaluations: &[Evaluation]) -> Result<()> {
    struct Run<'a> {
        evaluation: &'a Evaluation,
        arm: String,
        samples: u64,
        train_seconds: f64,
        collection_seconds: Option<f64>,
    }
    let runs: Vec<Run> = evaluations
        .iter()
        .filter_map(|e| e.model.as_ref().map(|m| (e, m)))
        .map(|(evaluation, m)| {
            let card = &m.loaded.card;
            let table = card.data.resolved_path(&m.loaded.dir);
            let table = std::fs::canonicalize(&table).unwrap_or(table);
            let data_dir = table.parent().map(Path::to_path_buf).unwrap_or_default();
            let name = data_dir.file_name().map_or_else(|| data_dir.display().to_string(), |n| n.to_string_lossy().into_owned());
            let probes = match &card.data.probes {
                Some(p) => format!("{} probes per state, weight {}", p.per_state, card.train.probe_weight),
                None => "no probes".into(),
            };
            Run {
                evaluation,
                arm: format!("{name} ({probes})"),
                samples: card.result.optimizer_steps * card.train.batch_size as u64,
                train_seconds: card.result.train_seconds,
                collection_seconds: stage_seconds(&data_dir, "simulate").zip(stage_seconds(&data_dir, "extract")).map(|(a, b)| a + b),
            }
        })
        .collect();
    if runs.len() < 2 {
        return Ok(());
    }
    page.section("budget", "Budget study: N_ObjB against the training budget");
    let mut arms: Vec<&str> = Vec::new();
    for run in &runs {
        if !arms.contains(&run.arm.as_str()) {
            arms.push(&run.arm);
        }
    }
    let n_obj_b = |run: &Run| (run.evaluation.summary.metrics.n_obj_b.mean, run.evaluation.summary.metrics.n_obj_b.ci95);
    let series = |x: &dyn Fn(&Run) -> Option<f64>| -> Vec<figures::BudgetSeries> {
        arms.iter()
            .map(|arm| figures::BudgetSeries {
                label: arm.to_string(),
                points: runs
                    .iter()
                    .filter(|r| r.arm == *arm)
                    .filter_map(|r| x(r).map(|x| figures::BudgetPoint { x, mean: n_obj_b(r).0, ci95: n_obj_b(r).1, budget: r.samples }))
                    .collect(),
            })
            .filter(|s| !s.points.is_empty())
            .collect()
    };
    let baselines: Vec<(String, f64)> = evaluations
        .iter()
        .filter(|e| e.model.is_none())
        .map(|e| (e.summary.policy.clone(), e.summary.metrics.n_obj_b.mean))
        .collect();
    page.paragraph(
        "Each point is one trained model on the same held-out scenarios, with its 95% interval; the line joins the \
         mean of each budget's seeds (rings, at their mean time), one line per training table. Dashed: the baselines.",
    );
    page.svg(
        "budget-samples.svg",
        "N_ObjB against the labelled pushes trained on (optimizer steps x batch size; probes are extra labels of the same samples)",
        figures::budget_chart("N_ObjB against training samples", "training samples (thousands)", &series(&|r| Some(r.samples as f64 / 1000.0)), &baselines)?,
    );
    if runs.iter().any(|r| r.collection_seconds.is_some()) {
        page.svg(
            "budget-wall-clock.svg",
            "N_ObjB against wall-clock minutes: the data's collection (simulate and extract) plus the training",
            figures::budget_chart(
                "N_ObjB against wall-clock time",
                "minutes (collection + training)",
                &series(&|r| r.collection_seconds.map(|c| (c + r.train_seconds) / 60.0)),
                &baselines,
            )?,
        );
    } else {
        page.paragraph("No training table has its collection timed (timing/*.seconds, written by pipelines/Makefile), so only the samples are plotted.");
    }
    let seconds = |s: Option<f64>| s.map_or("-".into(), |s| format!("{s:.0}"));
    page.table(&Table {
        header: ["evaluation", "training table", "train seed", "samples", "collection s", "training s", "total s", "N_ObjB"]
            .iter()
            .map(|s| s.to_string())
            .collect(),
        rows: runs
            .iter()
            .map(|r| {
                vec![
                    r.evaluation.name.clone(),
                    r.arm.clone(),
                    r.evaluation.model.as_ref().map_or(String::new(), |m| m.loaded.card.train.seed.to_string()),
                    r.samples.to_string(),
                    seconds(r.collection_seconds),
                    format!("{:.0}", r.train_seconds),
                    seconds(r.collection_seconds.map(|c| c + r.train_seconds)),
                    {
                        let m = &r.evaluation.summary.metrics.n_obj_b;
                        format!("{:.2} [{:.2}, {:.2}]", m.mean, m.ci95[0], m.ci95[1])
                    },
                ]
            })
            .collect(),
    });
    Ok(())
}

/// Fig. 5: learning curves of the evaluated models.
fn learning_curves_section(page: &mut Page, evaluations: &[Evaluation]) -> Result<()> {
    page.section("learning-curves", "Learning curves (Fig. 5)");
    let with_metrics: Vec<&Evaluation> = evaluations.iter().filter(|e| e.model.as_ref().is_some_and(|m| !m.metrics.is_empty())).collect();
    if with_metrics.is_empty() {
        page.paragraph("No evaluated model with readable training metrics.");
    } else {
        let curves = |pick: fn(&(u32, f64, f64)) -> f64| -> Vec<Curve> {
            with_metrics
                .iter()
                .map(|e| Curve {
                    label: e.name.clone(),
                    points: e.model.as_ref().expect("filtered").metrics.iter().map(|m| (m.0 as f64, pick(m))).collect(),
                })
                .collect()
        };
        page.svg(
            "validation-loss.svg",
            "Validation loss per epoch (at the performed action only, so it compares across kernels)",
            figures::line_chart("Validation loss", "loss (Eq. 8 terms, plain)", &curves(|m| m.2))?,
        );
        page.svg(
            "train-loss.svg",
            "Training loss per epoch (the optimized loss, kernel included)",
            figures::line_chart("Training loss", "loss (Eq. 8 terms, as trained)", &curves(|m| m.1))?,
        );
    }
    Ok(())
}

/// Fig. 4: score maps of one recorded state per model.
fn score_maps_section(page: &mut Page, evaluations: &[Evaluation], gaps: &mut Vec<String>) -> Result<()> {
    page.section("score-maps", "Score maps (Fig. 4)");
    let mut any_maps = false;
    for e in evaluations {
        let (Some(model), Some(rollout)) = (&e.model, e.rollouts.first()) else { continue };
        match score_map_figure(model, rollout) {
            Ok((caption, png)) => {
                page.png(&format!("score-maps-{}.png", figure_stem(&e.name)), &caption, png);
                any_maps = true;
            }
            Err(err) => {
                let gap = format!("{}: score maps not drawn ({err})", e.name);
                page.paragraph(&format!("Gap: {gap}"));
                gaps.push(gap);
            }
        }
    }
    if !any_maps {
        page.paragraph("No evaluated model with a recorded rollout (evaluate with --record K).");
    }
    Ok(())
}

/// Fig. 6: drawings of the first recorded rollouts of each evaluation.
fn rollouts_section(page: &mut Page, evaluations: &[Evaluation], gaps: &mut Vec<String>, rollouts_per_evaluation: usize) -> Result<()> {
    page.section("rollouts", "Rollouts (Fig. 6)");
    let mut any_rollout = false;
    for e in evaluations {
        for rollout in e.rollouts.iter().take(rollouts_per_evaluation) {
            match rollout_figure(rollout, &e.name) {
                Ok((caption, png)) => {
                    let stem = rollout.file_stem().unwrap_or_default().to_string_lossy().into_owned();
                    page.png(&format!("rollout-{}-{stem}.png", figure_stem(&e.name)), &caption, png);
                    any_rollout = true;
                }
                Err(err) => {
                    let gap = format!("{}: rollout {} not drawn ({err})", e.name, rollout.display());
                    page.paragraph(&format!("Gap: {gap}"));
                    gaps.push(gap);
                }
            }
        }
    }
    if !any_rollout {
        page.paragraph("No recorded rollouts (evaluate with --record K).");
    }
    Ok(())
}

/// Where every evaluation, model and dataset came from, and the gaps.
fn provenance_section(page: &mut Page, evaluations: &[Evaluation], gaps: &[String]) -> Result<()> {
    page.section("provenance", "Provenance");
    let mut rows = Vec::new();
    for e in evaluations {
        let s = &e.summary;
        rows.push(vec![
            e.name.clone(),
            e.dir.display().to_string(),
            format!("pushbox {} ({})", s.pushbox_version, s.git_revision),
            format!("{} (sha256 {})", s.config_file.display(), s.config_file_sha256),
            s.seed.to_string(),
            match &e.model {
                Some(m) => {
                    let c = &m.loaded.card;
                    let path = if c.result.kernel_path.is_empty() { String::new() } else { format!(", kernel path {}", c.result.kernel_path) };
                    format!(
                        "{} (train seed {}, best epoch {}{path}), data {} (sha256 {})",
                        m.loaded.dir.display(),
                        c.train.seed,
                        c.result.best_epoch,
                        c.data.path.display(),
                        c.data.sha256
                    )
                }
                None => "-".into(),
            },
        ]);
    }
    page.table(&Table {
        header: ["evaluation", "directory", "built by", "config", "scenario seed", "model and data"]
            .iter()
            .map(|s| s.to_string())
            .collect(),
        rows,
    });
    page.paragraph(&format!("Report built by pushbox {} ({}).", provenance::VERSION, provenance::git_revision()));
    page.paragraph(&format!("Reproducibility: {}", crate::model::fast::path::REPRODUCIBILITY_SCOPE));
    if !gaps.is_empty() {
        page.section("gaps", "Gaps");
        for gap in gaps {
            page.paragraph(gap);
        }
    }
    Ok(())
}
