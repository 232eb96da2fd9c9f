//! The `atlasmorph` command line: one file per subcommand.

mod bench;
mod convert;
mod demo;
mod fe_model;
mod inspect;
mod overlap;
mod quality;
pub(crate) mod register;
mod repair;
mod serve;
mod simulate;

use clap::{Parser, Subcommand};

/// Atlas-based subject-specific FE meshes (LPS mm throughout).
#[derive(Debug, Parser)]
#[command(name = "atlasmorph", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Print the geometry and statistics of volumes (NIfTI files, DICOM files, folders, zips, DICOMDIRs).
    Inspect(inspect::InspectArgs),
    /// Print the quality of a mesh (paper Tables 1–2).
    Quality(quality::QualityArgs),
    /// Repair the irregular elements of a mesh (the post-morph repair step on its own).
    Repair(repair::RepairArgs),
    /// Compare two masks on one grid: Dice, overlap, Hausdorff and mean surface distance (mm).
    Overlap(overlap::OverlapArgs),
    /// Convert a mesh between formats (chosen by file extension).
    Convert(convert::ConvertArgs),
    /// Write a simulation-ready FE model folder (CalculiX deck) for a tongue mesh.
    FeModel(fe_model::FeModelArgs),
    /// Run CalculiX on a model folder and write the displacement and strain results.
    Simulate(simulate::SimulateArgs),
    /// Run the whole job on the embedded demo-tongue atlas and a synthetic subject with a known answer.
    Demo(demo::DemoArgs),
    /// Print speed figures of the registration on the synthetic tongue-sized case and the lung pair.
    Bench(bench::BenchArgs),
    /// Register an atlas onto a subject and morph the atlas mesh into the subject's space.
    Register(register::RegisterArgs),
    /// Run the HTTP API with in-process job workers (SQLite + local folder by default).
    Serve(serve::ServiceArgs),
    /// Run job workers only, against a shared job store (e.g. PostgreSQL).
    Worker(serve::ServiceArgs),
    /// Manage API tokens.
    #[command(subcommand)]
    Token(serve::TokenCommand),
    /// Print the OpenAPI document of the HTTP API.
    Openapi,
}

/// A failed command: the one line printed on stderr, and the exit code.
#[derive(Debug)]
pub struct CliError {
    /// Exit code: 2 for bad input or usage, 1 for internal failures.
    pub code: i32,
    /// One line saying what is wrong.
    pub message: String,
}

impl CliError {
    /// Bad input (exit code 2).
    pub fn input(message: impl std::fmt::Display) -> Self {
        Self { code: 2, message: message.to_string() }
    }

    /// Internal failure (exit code 1).
    pub fn internal(message: impl std::fmt::Display) -> Self {
        Self { code: 1, message: message.to_string() }
    }
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Command::Inspect(a) => inspect::run(a),
        Command::Quality(a) => quality::run(a),
        Command::Repair(a) => repair::run(a),
        Command::Overlap(a) => overlap::run(a),
        Command::Convert(a) => convert::run(a),
        Command::FeModel(a) => fe_model::run(a),
        Command::Simulate(a) => simulate::run(a),
        Command::Register(a) => register::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Serve(a) => serve::serve(a),
        Command::Worker(a) => serve::worker(a),
        Command::Token(c) => serve::token(c),
        Command::Openapi => serve::openapi(),
    }
}

/// Size the rayon pool (once per process).
pub(crate) fn init_threads(threads: Option<usize>) -> Result<(), CliError> {
    if let Some(n) = threads {
        if n == 0 {
            return Err(CliError::input("--threads must be at least 1"));
        }
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().map_err(CliError::internal)?;
    }
    Ok(())
}

/// Write a JSON value to stdout, one line.
pub(crate) fn print_json(v: &serde_json::Value) -> Result<(), CliError> {
    let s = serde_json::to_string(v).map_err(CliError::internal)?;
    println!("{s}");
    Ok(())
}
