//! `alignsim bench ...`: commands that print performance figures.

mod learn;
#[cfg(feature = "render")]
mod render;

use std::process::ExitCode;

use clap::{Args, Subcommand};

#[derive(Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    what: BenchCommand,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Colour + depth rendered and read back to host memory, per camera view.
    #[cfg(feature = "render")]
    Render(render::RenderBenchArgs),
    /// The whole generator (physics, rendering, JPEG + PNG encoding, writing) into a temporary
    /// folder that is removed afterwards.
    #[cfg(feature = "render")]
    Generate(render::GenerateBenchArgs),
    /// Back-projection + voxelisation of a 640x360 RGB-D frame on one core (V=21 dense, V=100
    /// sparse).
    Voxelize(learn::VoxelizeBenchArgs),
    /// Training throughput of the paper's Perceiver (forward + backward + Adam step).
    Perceiver(learn::PerceiverBenchArgs),
    /// Training step of the LSTM sequence head (forward + backward + Adam; default batch 16,
    /// 32 steps, 512 -> 64).
    Lstm(learn::LstmBenchArgs),
    /// Frozen backbone forward at 224x224 (the human branch's ResNet-18 or MobileNetV2).
    Backbone(learn::BackboneBenchArgs),
}

impl BenchArgs {
    /// The benchmarks of models (see `keep_freed_memory`).
    pub fn runs_models(&self) -> bool {
        matches!(
            self.what,
            BenchCommand::Perceiver(_) | BenchCommand::Lstm(_) | BenchCommand::Backbone(_)
        )
    }
}

pub fn run(args: &BenchArgs) -> anyhow::Result<ExitCode> {
    match &args.what {
        #[cfg(feature = "render")]
        BenchCommand::Render(args) => render::render(args),
        #[cfg(feature = "render")]
        BenchCommand::Generate(args) => render::generate(args),
        BenchCommand::Voxelize(args) => learn::voxelize(args),
        BenchCommand::Perceiver(args) => learn::perceiver(args),
        BenchCommand::Lstm(args) => learn::lstm(args),
        BenchCommand::Backbone(args) => learn::backbone(args),
    }
}
