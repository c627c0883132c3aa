//! `pushbox bench`: measured speed of the stages, reported as medians with ratios against a
//! baseline run in the same process (absolute times on a shared machine are noisy).

use std::collections::BTreeMap;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::fast::profile::OpTime;
use crate::sim::explore::Explorer;
use crate::sim::shapes::SHAPE_COUNT;
use crate::sim::world::{BoxPlacement, World};

#[derive(Debug, Clone)]
pub struct SimBenchOptions {
    pub config: Config,
    pub resolutions: Vec<u32>,
    pub episodes: u32,
    pub renders: usize,
    pub seed: u64,
    /// Counterfactual probes per state in the end-to-end runs (`simulation.probes_per_state`).
    pub probes_per_state: u32,
}

#[derive(Debug, Clone, Serialize)]
pub struct SimBenchResult {
    pub resolution: u32,
    /// Median time of one HM1 render by footprint rasterization, milliseconds.
    pub render_ms_median: f64,
    /// Median time of one HM1 render by a vertical ray cast per pixel (the baseline), milliseconds.
    pub raycast_ms_median: f64,
    /// Share of pixels where the two renders agree within 0.1 mm (parry's ray casts report some
    /// false hits beside vertical faces of convex polyhedra).
    pub raycast_agreement: f64,
    /// Median physics time of one push (stroke, lift, settle), milliseconds.
    pub physics_ms_per_push_median: f64,
    /// End-to-end single-thread throughput (median of three runs): simulate + render + log to MCAP.
    pub pushes_per_second_per_core: f64,
    pub pushes_timed: u64,
    pub probes_per_state: u32,
    /// The same runs in labelled pushes (performed pushes and their probes) per second.
    pub labelled_pushes_per_second_per_core: f64,
}

fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(|a, b| a.total_cmp(b));
    let mid = values.len() / 2;
    if values.len() % 2 == 1 {
        values[mid]
    } else {
        (values[mid - 1] + values[mid]) / 2.0
    }
}

/// A scene with the configured number of blocks dropped on the table.
fn scene(config: &Config, seed: u64) -> Result<World> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let placement = BoxPlacement::draw(&config.world, &mut rng);
    let mut world = World::new(&config.world, &config.simulation, placement);
    let shapes: Vec<usize> = (0..config.world.blocks_per_scenario)
        .map(|_| rng.random_range(0..SHAPE_COUNT))
        .collect();
    world.drop_blocks(&shapes, &mut rng)?;
    Ok(world)
}

pub fn bench_sim(options: &SimBenchOptions) -> Result<Vec<SimBenchResult>> {
    let mut results = Vec::new();
    for &resolution in &options.resolutions {
        let mut config = options.config.clone();
        config.world.heightmap_resolution = resolution;
        config
            .validate()
            .map_err(|(field, problem)| Error::Invalid(format!("--resolutions: {field} {problem}")))?;
        tracing::info!("bench sim at {resolution} x {resolution}");

        // Rendering: several scenes, each rendered repeatedly by both methods.
        let scenes = 6;
        let per_scene = options.renders.div_ceil(scenes).max(1);
        let (mut raster, mut raycast) = (Vec::new(), Vec::new());
        let (mut agree, mut compared) = (0usize, 0usize);
        let (mut map, mut reference) = (Vec::new(), Vec::new());
        for s in 0..scenes {
            let world = scene(&config, options.seed.wrapping_add(s as u64))?;
            for _ in 0..per_scene {
                let t = Instant::now();
                world.render_hm1(&mut map);
                raster.push(t.elapsed().as_secs_f64() * 1e3);
            }
            for _ in 0..per_scene.div_ceil(10) {
                let t = Instant::now();
                world.render_hm1_raycast(&mut reference);
                raycast.push(t.elapsed().as_secs_f64() * 1e3);
            }
            agree += map.iter().zip(&reference).filter(|(a, b)| (*a - *b).abs() <= 1e-4).count();
            compared += map.len();
        }

        // Physics per push, on exploration pushes.
        let mut physics = Vec::new();
        for e in 0..options.episodes {
            let mut world = scene(&config, options.seed.wrapping_add(1000 + e as u64))?;
            let mut rng = ChaCha8Rng::seed_from_u64(options.seed.wrapping_add(2000 + e as u64));
            let mut hm = Vec::new();
            let mut explorer = Explorer::new();
            for _ in 0..config.simulation.max_pushes {
                if world.blocks_on_table() == 0 {
                    break;
                }
                world.render_hm1(&mut hm);
                let (action, _) = explorer.choose(&hm, &world.frame, &config.world, &config.simulation, &mut rng);
                let plan = world.plan_push(action, &hm);
                let t = Instant::now();
                world.push(&plan, |_| {});
                physics.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }

        // End to end, one thread, into a scratch directory.
        let dir = std::env::temp_dir().join(format!("pushbox-bench-{}-{resolution}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        let mut run_config = config.clone();
        run_config.simulation.seed = options.seed;
        run_config.simulation.probes_per_state = options.probes_per_state;
        let toml = run_config.to_toml();
        let sha = crate::provenance::sha256_hex(toml.as_bytes());
        // Three timed repetitions of the same episodes; the median run is reported.
        let (mut rates, mut labelled_rates) = (Vec::new(), Vec::new());
        let mut pushes = 0u64;
        for _ in 0..3 {
            pushes = 0;
            let mut probes = 0u64;
            let t = Instant::now();
            for index in 0..options.episodes {
                let path = dir.join(crate::stages::simulate::episode_file_name(index));
                let summary = crate::stages::simulate::simulate_episode(&run_config, &sha, &toml, index, &path)?;
                pushes += summary.pushes as u64;
                probes += summary.probes as u64;
            }
            let seconds = t.elapsed().as_secs_f64();
            rates.push(pushes as f64 / seconds);
            labelled_rates.push((pushes + probes) as f64 / seconds);
        }
        let _ = std::fs::remove_dir_all(&dir);

        results.push(SimBenchResult {
            resolution,
            render_ms_median: median(&mut raster),
            raycast_ms_median: median(&mut raycast),
            raycast_agreement: agree as f64 / compared.max(1) as f64,
            physics_ms_per_push_median: median(&mut physics),
            pushes_per_second_per_core: median(&mut rates),
            pushes_timed: pushes,
            probes_per_state: options.probes_per_state,
            labelled_pushes_per_second_per_core: median(&mut labelled_rates),
        });
    }
    Ok(results)
}

pub fn render_sim_table(results: &[SimBenchResult]) -> String {
    let mut out = String::from(
        "res   render ms (median)  ray-cast ms (median)  speed-up  agree (0.1 mm)  physics ms/push (median)  pushes/s/core (end to end)  probes/state  labelled pushes/s/core\n",
    );
    for r in results {
        out.push_str(&format!(
            "{:<5} {:>18.3}  {:>20.3}  {:>7.1}x  {:>14.4}  {:>24.2}  {:>26.1}  {:>12}  {:>22.1}\n",
            r.resolution,
            r.render_ms_median,
            r.raycast_ms_median,
            r.raycast_ms_median / r.render_ms_median,
            r.raycast_agreement,
            r.physics_ms_per_push_median,
            r.pushes_per_second_per_core,
            r.probes_per_state,
            r.labelled_pushes_per_second_per_core
        ));
    }
    out
}

/// What `bench net` measures: the reference MHead network, as `torch_hourglass.py` builds it.
#[derive(Debug, Clone, Serialize)]
pub struct NetBenchOptions {
    pub train: bool,
    pub resolution: usize,
    pub front_channels: usize,
    pub channels: usize,
    pub head_kernel: usize,
    pub batch: usize,
    pub warmup: usize,
    pub steps: usize,
    pub kernels: crate::model::fast::Kernels,
    pub device: crate::model::device::ComputeDevice,
    /// Time each fast operation and each phase of the timed steps ([`crate::model::fast::profile`]).
    pub op_times: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct NetBenchResult {
    pub options: NetBenchOptions,
    pub threads: usize,
    pub parameters: usize,
    /// Train: median seconds per Adam step; infer: median milliseconds per forward pass.
    pub median: f64,
    pub samples_per_s: f64,
    /// Floating-point operations per sample, counted from the convolutions' shapes (2 per
    /// multiply-add): the forward pass, plus for training the weight gradients and the input
    /// gradients (none for the first layer, whose input is data), as `torch.utils.flop_counter`
    /// counts them.
    pub flop_per_sample: f64,
    /// `flop_per_sample * samples_per_s / 1e9`.
    pub gflop_per_s: f64,
    /// With `op_times`: the timed steps' wall time by operation (`"kind | shape"`) and by phase
    /// (`"step | forward"`, ...), summed over the steps.
    pub op_times: Option<BTreeMap<String, OpTime>>,
}

/// Times training steps (forward, MSE on Q + BCE on M over all maps as the PyTorch script does,
/// backward, Adam) or inference forward passes of the MHead VisEnc network on random input.
pub fn bench_net(options: &NetBenchOptions) -> Result<NetBenchResult> {
    use burn::module::Module;
    use burn::tensor::{Distribution, Tensor};

    use crate::model::fast::{count_multiply_adds, profile, weighted_logistic_loss, weighted_square_error};
    use crate::model::network::{Encoding, NetworkConfig, PushNetwork};

    if options.resolution == 0 || options.resolution % 16 != 0 {
        return Err(Error::Invalid(format!("--resolution {} is not a positive multiple of 16", options.resolution)));
    }
    let config = NetworkConfig {
        resolution: options.resolution,
        front_channels: options.front_channels,
        channels: options.channels,
        head_kernel: options.head_kernel,
        encoding: Encoding::VisEnc,
        q_head: true,
        mask_head: true,
    };
    let (n, b) = (options.resolution, options.batch);
    let mut times = Vec::with_capacity(options.steps);
    let parameters;
    let mut flop_per_step = 0.0;
    if options.train {
        let device = options.device.burn()?.autodiff();
        device.seed(42);
        let mut net = PushNetwork::new(&config, &device).with_kernels(options.kernels);
        parameters = net.num_params();
        let mut optim = crate::model::fast::adam::ModuleAdam::new(&device);
        let x = Tensor::<4>::random([b, 1, n, n], Distribution::Default, &device);
        let p_box = Tensor::<2>::zeros([b, 2], &device);
        let tq = Tensor::<4>::random([b, 16, n, n], Distribution::Default, &device);
        let tm = Tensor::<4>::random([b, 16, n, n], Distribution::Default, &device).greater_elem(0.5).float();
        let per_value = Tensor::<4>::full([b, 16, n, n], 1.0 / (b * 16 * n * n) as f32, &device);
        let first_layer = (b * n * n * options.front_channels * 49) as u64;
        for step in 0..options.warmup + options.steps {
            if options.op_times && step == options.warmup {
                profile::record(true);
            }
            let started = Instant::now();
            let (out, multiply_adds) = profile::timed(|| "step | forward".into(), || count_multiply_adds(|| net.forward(x.clone(), p_box.clone())));
            flop_per_step = 2.0 * (3 * multiply_adds - first_layer) as f64;
            let q = out.q.clone().expect("Q head");
            let logits = out.mask_logits.clone().expect("mask head");
            // The means of the squared error and the cross-entropy, through the training
            // stage's loss kernels (weights 1 / count make their weighted sums means).
            let mse = weighted_square_error(q, tq.clone(), per_value.clone(), options.kernels).sum();
            let bce = weighted_logistic_loss(logits, tm.clone(), per_value.clone(), options.kernels).sum();
            let loss = mse + bce;
            let gradients = profile::timed(|| "step | backward".into(), || loss.backward());
            net = profile::timed(
                || "step | optimizer".into(),
                || optim.step(1e-4, net, gradients),
            );
            let _: f32 = loss.into_scalar();
            if step >= options.warmup {
                times.push(started.elapsed().as_secs_f64());
            }
        }
    } else {
        let device = options.device.burn()?;
        device.seed(42);
        let net = PushNetwork::new(&config, &device).with_kernels(options.kernels).valid();
        parameters = net.num_params();
        let x = Tensor::<4>::random([b, 1, n, n], Distribution::Default, &device);
        let p_box = Tensor::<2>::zeros([b, 2], &device);
        for step in 0..options.warmup + options.steps {
            if options.op_times && step == options.warmup {
                profile::record(true);
            }
            let started = Instant::now();
            let (out, multiply_adds) = profile::timed(|| "step | forward".into(), || count_multiply_adds(|| net.forward(x.clone(), p_box.clone())));
            flop_per_step = 2.0 * multiply_adds as f64;
            let _: f32 = out.q.expect("Q head").sum().into_scalar();
            let _: f32 = out.mask.expect("mask head").sum().into_scalar();
            if step >= options.warmup {
                times.push(started.elapsed().as_secs_f64());
            }
        }
    }
    let op_times = options.op_times.then(profile::recorded);
    profile::record(false);
    let seconds = median(&mut times);
    let flop_per_sample = flop_per_step / b as f64;
    Ok(NetBenchResult {
        options: options.clone(),
        threads: rayon::current_num_threads(),
        parameters,
        median: if options.train { seconds } else { seconds * 1e3 },
        samples_per_s: b as f64 / seconds,
        flop_per_sample,
        gflop_per_s: flop_per_sample * b as f64 / seconds / 1e9,
        op_times,
    })
}

/// One row of [`op_time_rows`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OpTimeRow {
    /// `KIND | SHAPE`, `KIND | all` for a kind's total, or `step | PHASE`.
    pub name: String,
    pub ms_per_step: f64,
    pub calls_per_step: f64,
    /// Of the steps' three phases (forward, backward, optimizer) together.
    pub share: f64,
}

/// A profile's times per step, largest first: the phases, each operation, and each kind's total.
pub fn op_time_rows(times: &BTreeMap<String, OpTime>, steps: usize) -> Vec<OpTimeRow> {
    let kind = |name: &str| name.split(" | ").next().unwrap_or(name).to_string();
    let mut kinds: BTreeMap<String, OpTime> = BTreeMap::new();
    for (name, time) in times.iter().filter(|(name, _)| kind(name) != "step") {
        let total = kinds.entry(format!("{} | all", kind(name))).or_default();
        total.seconds += time.seconds;
        total.calls += time.calls;
    }
    let step_seconds: f64 = times.iter().filter(|(name, _)| kind(name) == "step").map(|(_, t)| t.seconds).sum();
    let steps = steps.max(1) as f64;
    let mut rows: Vec<OpTimeRow> = times
        .iter()
        .chain(&kinds)
        .map(|(name, time)| OpTimeRow {
            name: name.clone(),
            ms_per_step: time.seconds * 1e3 / steps,
            calls_per_step: time.calls as f64 / steps,
            share: if step_seconds > 0.0 { time.seconds / step_seconds } else { 0.0 },
        })
        .collect();
    rows.sort_by(|a, b| b.ms_per_step.total_cmp(&a.ms_per_step).then_with(|| a.name.cmp(&b.name)));
    rows
}

/// Seconds each thread spends in [`fma_peak_gflops`]'s loop.
const PEAK_SECONDS: f64 = 0.3;

/// This machine's f32 multiply-add throughput in GFLOP/s on every thread of the current rayon
/// pool at once: each runs independent chains of fused multiply-adds (enough chains to cover the
/// instruction's latency on two FMA units) at the widest vectors the CPU has, 16 lanes with
/// AVX-512F, else 8 with AVX2 and FMA. `None` on a CPU with neither.
pub fn fma_peak_gflops() -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        use crate::model::fast::path::KernelPath;
        let chains: unsafe fn(usize) -> f64 = if KernelPath::Avx512.runs_here() {
            fma_chains_avx512
        } else if KernelPath::Avx2.runs_here() {
            fma_chains_avx2
        } else {
            return None;
        };
        let started = Instant::now();
        let flops: Vec<f64> = rayon::broadcast(|_| {
            let mut flops = 0.0;
            let begun = Instant::now();
            while begun.elapsed().as_secs_f64() < PEAK_SECONDS {
                // SAFETY: the CPU's support for the chosen instructions was checked above.
                flops += unsafe { chains(1 << 20) };
            }
            flops
        });
        Some(flops.iter().sum::<f64>() / started.elapsed().as_secs_f64() / 1e9)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        None
    }
}

/// f32 values of each of the three arrays of every thread in [`memory_peak_gb_per_s`]: 32 MiB
/// each, so that one thread's arrays alone outgrow a 32 MiB L3.
const STREAM_VALUES: usize = 8 << 20;

/// Passes each thread makes over its arrays in [`memory_peak_gb_per_s`] (the fastest counts).
const STREAM_PASSES: usize = 10;

/// This machine's memory bandwidth in GB/s on every thread of the current rayon pool at once,
/// as STREAM's "add" counts it: each thread adds two arrays of its own into a third
/// (c = a + b), and the bytes read and written (three arrays, not the cache's write-allocate
/// reads of `c`) are divided by the time of the slowest thread's fastest pass. Data that does not
/// stay in cache between the operations of a step moves at this rate, so a second thread speeds
/// up such work by this rate's ratio, not by the FMA peak's.
pub fn memory_peak_gb_per_s() -> f64 {
    let best_pass: Vec<f64> = rayon::broadcast(|_| {
        let (a, b) = (vec![1.0f32; STREAM_VALUES], vec![2.0f32; STREAM_VALUES]);
        let mut c = vec![0.0f32; STREAM_VALUES];
        (0..STREAM_PASSES)
            .map(|_| {
                let started = Instant::now();
                for ((c, a), b) in c.iter_mut().zip(&a).zip(&b) {
                    *c = a + b;
                }
                std::hint::black_box(&mut c);
                started.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min)
    });
    let slowest = best_pass.iter().copied().fold(0.0, f64::max);
    (3 * STREAM_VALUES * std::mem::size_of::<f32>() * best_pass.len()) as f64 / slowest / 1e9
}

/// `rounds` rounds of 16 independent 16-lane FMAs; returns the floating-point operations done.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_chains_avx512(rounds: usize) -> f64 {
    use std::arch::x86_64::*;
    const CHAINS: usize = 16;
    let mut acc = [_mm512_set1_ps(1.0); CHAINS];
    let (a, b) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    for _ in 0..rounds {
        for chain in acc.iter_mut() {
            *chain = _mm512_fmadd_ps(*chain, a, b);
        }
    }
    let mut total = _mm512_setzero_ps();
    for chain in acc {
        total = _mm512_add_ps(total, chain);
    }
    // Keeps the loop from being optimized away.
    std::hint::black_box(_mm512_reduce_add_ps(total));
    (rounds * CHAINS * 16 * 2) as f64
}

/// `rounds` rounds of 12 independent 8-lane FMAs (12 of AVX2's 16 registers, the rest for the
/// two operands); returns the floating-point operations done.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_chains_avx2(rounds: usize) -> f64 {
    use std::arch::x86_64::*;
    const CHAINS: usize = 12;
    let mut acc = [_mm256_set1_ps(1.0); CHAINS];
    let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    for _ in 0..rounds {
        for chain in acc.iter_mut() {
            *chain = _mm256_fmadd_ps(*chain, a, b);
        }
    }
    let mut total = _mm256_setzero_ps();
    for chain in acc {
        total = _mm256_add_ps(total, chain);
    }
    let mut lanes = [0f32; 8];
    _mm256_storeu_ps(lanes.as_mut_ptr(), total);
    // Keeps the loop from being optimized away.
    std::hint::black_box(lanes);
    (rounds * CHAINS * 8 * 2) as f64
}
