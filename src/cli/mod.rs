//! Command-line parsing (clap), logging setup and dispatch. Progress bars and logging live in
//! this layer only.

mod bench;
mod export;
#[cfg(feature = "render")]
mod generate;
mod import;
mod label;
#[cfg(feature = "render")]
mod quickstart;
#[cfg(feature = "render")]
mod render;
mod rh20t;
mod simulate;
mod train;
#[cfg(feature = "rerun")]
mod view;

use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand, ValueEnum};

use alignsim::Embodiment;

#[derive(Parser)]
#[command(
    name = "alignsim",
    version,
    about = "Synthetic pick-and-place demonstrations for human/robot action alignment"
)]
struct Cli {
    /// Log filter (tracing syntax, e.g. `info` or `alignsim=debug`); also read from RUST_LOG.
    #[arg(long, global = true, default_value = "warn")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The main job end to end: generate a paired dataset, train each branch alone (the
    /// independent baseline), fine-tune both jointly, evaluate on held-out pairs beside the
    /// prior baseline and write the report.
    #[cfg(feature = "render")]
    Quickstart(quickstart::QuickstartArgs),
    /// Run scripted demonstrations without rendering and report success and label quality.
    Simulate(simulate::SimulateArgs),
    /// Render colour, depth and camera parameters of one frame of an episode.
    #[cfg(feature = "render")]
    Render(render::RenderArgs),
    /// Phase labels from TCP and gripper width alone (--proprio): validate on a scene's
    /// simulated demos with noise, or label an RH20T tree.
    Label(label::LabelArgs),
    /// Real RH20T data: inspect a released tree, extract its raw videos.
    Rh20t(rh20t::Rh20tArgs),
    /// Print performance figures.
    Bench(bench::BenchArgs),
    /// Train a model on episodes: the robot branch or the human branch.
    Train(train::TrainArgs),
    /// Run a hyperparameter grid of the human branch and tabulate val/test accuracy.
    Sweep(train::SweepArgs),
    /// Evaluate a trained run on its test split (or val, or all of other data); writes plots.
    Eval(train::EvalArgs),
    /// Experiments over joint runs, written as Markdown + JSON tables and PNGs.
    Experiment(train::ExperimentArgs),
    /// Write paired, labelled, rendered episodes in RH20T's layout.
    #[cfg(feature = "render")]
    Generate(generate::GenerateArgs),
    /// Join the shard manifests of a sharded job into manifest.json.
    #[cfg(feature = "render")]
    Merge(generate::MergeArgs),
    /// Summarise an episode folder: episodes, success, frames per phase, problems.
    #[cfg(feature = "render")]
    Inspect(generate::InspectArgs),
    /// Re-hash every file against the manifest; exit 1 naming each mismatch.
    #[cfg(feature = "render")]
    Verify(generate::VerifyArgs),
    /// Write an episode folder in another tool's format (LeRobot v3.0).
    Export(export::ExportArgs),
    /// Read another tool's dataset (LeRobot v3) into an episode folder.
    Import(import::ImportArgs),
    /// Record an episode pair for the rerun viewer (.rrd): cameras, depth, point clouds, TCP,
    /// phases, and a joint run's predictions.
    #[cfg(feature = "rerun")]
    View(view::ViewArgs),
}

impl Command {
    /// Whether the command trains or runs models (large activations, see [`keep_freed_memory`]).
    fn runs_models(&self) -> bool {
        match self {
            Command::Train(_) | Command::Eval(_) | Command::Sweep(_) | Command::Experiment(_) => {
                true
            }
            #[cfg(feature = "render")]
            Command::Quickstart(_) => true,
            Command::Bench(args) => args.runs_models(),
            _ => false,
        }
    }
}

/// Which embodiments to run.
/// A progress bar counting `unit` (episodes, frames), its length set by the first update.
pub fn count_bar(unit: &str) -> indicatif::ProgressBar {
    indicatif::ProgressBar::new(0).with_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{bar:30}} {{pos}}/{{len}} {unit}  {{elapsed_precise}}"
        ))
        .expect("valid template"),
    )
}

/// Imports each `lerobot:LRDIR` value of `data` into the cache before a command reads it, with
/// a progress bar when that is its first use (the library then finds the import and reuses it).
pub fn prepare_lerobot(data: &[std::path::PathBuf]) -> anyhow::Result<()> {
    use alignsim::data::source::DataSource;
    for value in data {
        let Ok(DataSource::Lerobot(lrdir)) = DataSource::parse(value) else {
            continue;
        };
        let cache = alignsim::vocab::fsio::cache_root().ok_or_else(|| {
            anyhow::anyhow!("--data {}: set ALIGNSIM_CACHE or HOME", value.display())
        })?;
        let bar = count_bar("episodes");
        let cached =
            alignsim::formats::lerobot::cached_import(&lrdir, &cache, &bar_progress(&bar))?;
        bar.finish_and_clear();
        if let Some(summary) = cached.imported {
            eprintln!(
                "--data {}: imported {} episodes ({} frames, labels from {}) into {} ({:.1} MB); \
                 later runs with the same files reuse it",
                value.display(),
                summary.episodes,
                summary.frames,
                summary.labels_from,
                cached.folder.display(),
                summary.bytes as f64 / 1e6
            );
        }
    }
    Ok(())
}

/// A `progress(done, total)` callback that drives `bar`.
pub fn bar_progress(bar: &indicatif::ProgressBar) -> impl Fn(usize, usize) + '_ {
    move |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EmbodimentChoice {
    Robot,
    Human,
    Both,
}

impl EmbodimentChoice {
    pub fn embodiments(self) -> Vec<Embodiment> {
        match self {
            EmbodimentChoice::Robot => vec![Embodiment::Robot],
            EmbodimentChoice::Human => vec![Embodiment::Human],
            EmbodimentChoice::Both => Embodiment::ALL.to_vec(),
        }
    }
}

/// The value parser of a library [`Choice`](alignsim::vocab::choice::Choice) enum: its names
/// and other spellings, each with its help line, so a flag takes what a config file takes.
pub fn choice<T>() -> impl clap::builder::TypedValueParser<Value = T>
where
    T: alignsim::vocab::choice::Choice + Send + Sync,
{
    use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
    PossibleValuesParser::new(T::CHOICES.iter().map(|c| {
        PossibleValue::new(c.name)
            .aliases(c.aliases.iter().copied())
            .help(c.help)
    }))
    .map(|name| T::from_name(&name).expect("clap checked the name"))
}

/// The CLI as clap parses it; `--version` also names the episode format version.
fn command() -> clap::Command {
    let version = format!(
        "{} (episode format version {})",
        env!("CARGO_PKG_VERSION"),
        alignsim::formats::episode::FORMAT_VERSION
    );
    Cli::command().version(version)
}

pub fn run() -> anyhow::Result<ExitCode> {
    let cli = Cli::from_arg_matches(&command().get_matches()).unwrap_or_else(|e| e.exit());
    let filter = std::env::var("RUST_LOG").unwrap_or(cli.log);
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_new(&filter)?)
        .with_writer(std::io::stderr)
        .init();
    if cli.command.runs_models() {
        keep_freed_memory();
    }
    match cli.command {
        #[cfg(feature = "render")]
        Command::Quickstart(args) => quickstart::run(&args),
        Command::Simulate(args) => simulate::run(&args),
        Command::Train(args) => train::train(&args),
        Command::Eval(args) => train::eval(&args),
        Command::Sweep(args) => train::sweep(&args),
        Command::Experiment(args) => train::experiment(&args),
        #[cfg(feature = "render")]
        Command::Render(args) => render::run(&args),
        Command::Label(args) => label::run(&args),
        Command::Rh20t(args) => rh20t::run(&args),
        Command::Bench(args) => bench::run(&args),
        Command::Export(args) => export::run(&args),
        Command::Import(args) => import::run(&args),
        #[cfg(feature = "rerun")]
        Command::View(args) => view::run(&args),
        #[cfg(feature = "render")]
        Command::Generate(args) => generate::run(&args),
        #[cfg(feature = "render")]
        Command::Merge(args) => generate::merge(&args),
        #[cfg(feature = "render")]
        Command::Inspect(args) => generate::inspect(&args),
        #[cfg(feature = "render")]
        Command::Verify(args) => generate::verify(&args),
    }
}

/// Activations of a batch are tens to hundreds of MB (ResNet-18's stem output for 16 frames is
/// 51 MB, its im2col buffer 118 MB), allocated and freed once per layer. glibc serves blocks
/// that large with fresh mmap pages (its dynamic threshold stops at 32 MiB) and returns the top
/// of the heap on free, so every layer paid page faults and zeroing by the kernel: ~20 % of a
/// ResNet-18 forward on the 2-core machine. Blocks below 1 GiB now come from the heap, and
/// freed memory stays with the process for the next layer. Called by the commands that run
/// models; the generator is left with glibc's defaults.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only sets allocator parameters (under the allocator's own lock).
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
            libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        }
    }
}

#[cfg(test)]
mod tests {
    /// Every command and every flag has help text, so `--help` explains the whole CLI.
    #[test]
    fn every_command_and_flag_explains_itself() {
        fn walk(command: &clap::Command, path: &str, missing: &mut Vec<String>) {
            if command.get_about().is_none() && command.get_long_about().is_none() {
                missing.push(format!("{path} (the command)"));
            }
            for arg in command.get_arguments() {
                let id = arg.get_id().as_str();
                if arg.is_hide_set() || id == "help" || id == "version" {
                    continue;
                }
                if arg.get_help().is_none() && arg.get_long_help().is_none() {
                    let name = arg
                        .get_long()
                        .map_or_else(|| id.to_uppercase(), |l| format!("--{l}"));
                    missing.push(format!("{path} {name}"));
                }
            }
            for sub in command.get_subcommands() {
                walk(sub, &format!("{path} {}", sub.get_name()), missing);
            }
        }
        let cli = super::command();
        cli.clone().debug_assert();
        assert!(
            cli.render_version().contains(&format!(
                "episode format version {}",
                alignsim::formats::episode::FORMAT_VERSION
            )),
            "{}",
            cli.render_version()
        );
        let mut missing = Vec::new();
        walk(&cli, "alignsim", &mut missing);
        assert!(missing.is_empty(), "no help text: {missing:#?}");
    }
}
