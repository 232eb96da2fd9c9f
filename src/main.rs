//! The `atlasmorph` binary: parse the command line, run it, turn an error into one line and an exit code.

use clap::Parser;

fn main() {
    let cli = atlasmorph::cli::Cli::parse();
    if let Err(e) = atlasmorph::cli::run(cli) {
        eprintln!("atlasmorph: {}", e.message);
        std::process::exit(e.code);
    }
}
