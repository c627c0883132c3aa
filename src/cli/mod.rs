//! The subcommands of the `pushbox` binary, one file each: its clap arguments and the few lines
//! that turn them into the library's options and print the result. Choices are clap `ValueEnum`s
//! here, converted into the library's own types, so the library never depends on clap.

pub mod bench;
pub mod config_hash;
pub mod evaluate;
pub mod extract;
pub mod inspect;
pub mod report;
pub mod simulate;
pub mod stats;
pub mod train;

use std::path::Path;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};

use pushbox::config::{Config, Encoding, Kernels, LearningRateSchedule, LoadedConfig, LossTerm, Variant};
use pushbox::model::device::ComputeDevice;
use pushbox::stages::evaluate::PolicyChoice;

pub fn load_config(path: &Path) -> Result<LoadedConfig> {
    Config::load(path).context("invalid configuration")
}

/// `--device`: cpu, cuda, cuda:N or wgpu.
pub fn parse_device(text: &str) -> Result<ComputeDevice, String> {
    text.parse().map_err(|e: pushbox::error::Error| e.to_string())
}

/// A flag's value that is a positive number or `none`.
pub fn positive_or_none(flag: &str, text: &str, expected: &str) -> Result<Option<f64>> {
    if text == "none" {
        return Ok(None);
    }
    let value = text.parse::<f64>().ok().filter(|v| v.is_finite() && *v > 0.0);
    Ok(Some(value.with_context(|| format!("{flag} {text}: expected {expected} or `none`"))?))
}

/// Where and on which kernels a network runs (`train`, `evaluate`).
#[derive(Args, Debug)]
pub struct NetworkArgs {
    /// Kernels that run the network: fast (pushbox's CPU kernels) or burn (burn's own ops, the
    /// reference) (default: the config's).
    #[arg(long, value_enum)]
    pub kernels: Option<KernelsArg>,
    /// Where the network runs: cpu (the reference, bit for bit), cuda / cuda:N (a binary built
    /// with `--features cuda`) or wgpu (`--features wgpu`).
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    pub device: ComputeDevice,
}

/// `--model`: the networks of Table II.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum VariantArg {
    Shead,
    Tnets,
    Mhead,
}

impl From<VariantArg> for Variant {
    fn from(arg: VariantArg) -> Self {
        match arg {
            VariantArg::Shead => Variant::SHead,
            VariantArg::Tnets => Variant::TNets,
            VariantArg::Mhead => Variant::MHead,
        }
    }
}

/// `--encoding`: how p_box reaches the network.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum EncodingArg {
    Botenc,
    Visenc,
    Combined,
}

impl From<EncodingArg> for Encoding {
    fn from(arg: EncodingArg) -> Self {
        match arg {
            EncodingArg::Botenc => Encoding::BotEnc,
            EncodingArg::Visenc => Encoding::VisEnc,
            EncodingArg::Combined => Encoding::Combined,
        }
    }
}

/// `--losses`: the per-action terms of Eq. 8.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum LossTermArg {
    Q,
    Qm,
    M,
}

impl From<LossTermArg> for LossTerm {
    fn from(arg: LossTermArg) -> Self {
        match arg {
            LossTermArg::Q => LossTerm::Q,
            LossTermArg::Qm => LossTerm::Qm,
            LossTermArg::M => LossTerm::M,
        }
    }
}

/// `--learning-rate-schedule`.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ScheduleArg {
    Constant,
    Cosine,
}

impl From<ScheduleArg> for LearningRateSchedule {
    fn from(arg: ScheduleArg) -> Self {
        match arg {
            ScheduleArg::Constant => LearningRateSchedule::Constant,
            ScheduleArg::Cosine => LearningRateSchedule::Cosine,
        }
    }
}

/// `--kernels`: pushbox's CPU kernels or burn's own ops, the reference.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum KernelsArg {
    Fast,
    Burn,
}

impl From<KernelsArg> for Kernels {
    fn from(arg: KernelsArg) -> Self {
        match arg {
            KernelsArg::Fast => Kernels::Fast,
            KernelsArg::Burn => Kernels::Burn,
        }
    }
}

/// `--policy`: the baselines of `evaluate`.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum BaselineArg {
    Random,
    Edge,
    TowardBox,
    /// The best of candidate pushes tried on snapshots of the world (an oracle that reads the
    /// simulator, not a learned policy).
    GreedyOracle,
}

impl From<BaselineArg> for PolicyChoice {
    fn from(arg: BaselineArg) -> Self {
        match arg {
            BaselineArg::Random => PolicyChoice::Random,
            BaselineArg::Edge => PolicyChoice::Edge,
            BaselineArg::TowardBox => PolicyChoice::TowardBox,
            BaselineArg::GreedyOracle => PolicyChoice::GreedyOracle,
        }
    }
}

/// `bench net --mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BenchModeArg {
    Train,
    Infer,
}
