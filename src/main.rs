//! The `atlasmorph` binary: parse the command line, run it, turn an error into one line and an exit code.

use clap::error::ErrorKind;
use clap::Parser;

fn main() {
    let cli = match atlasmorph::cli::Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => usage_error(e),
    };
    if let Err(e) = atlasmorph::cli::run(cli) {
        eprintln!("atlasmorph: {}", one_line(&e.message));
        std::process::exit(e.code);
    }
}

/// `--help` and `--version` print as clap prints them (exit 0); a usage error is one line on stderr
/// (clap's message up to its usage block, without the `error:` prefix) and exit code 2.
fn usage_error(e: clap::Error) -> ! {
    if !e.use_stderr() {
        let _ = e.print();
        std::process::exit(0);
    }
    let text = e.to_string();
    let message = if e.kind() == ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand {
        "a subcommand is required".to_string()
    } else {
        let head: Vec<&str> = text.lines().take_while(|l| !l.trim().is_empty()).collect();
        head.join(" ").trim_start_matches("error:").trim().to_string()
    };
    // The command the usage block names (`atlasmorph register`), for where to look.
    let command: Vec<&str> = text
        .lines()
        .find_map(|l| l.trim().strip_prefix("Usage:"))
        .map(|u| u.split_whitespace().take_while(|w| !w.starts_with(['[', '<', '-'])).collect())
        .unwrap_or_default();
    let command = if command.is_empty() { "atlasmorph".to_string() } else { command.join(" ") };
    eprintln!("atlasmorph: {}; see '{command} --help'", one_line(&message));
    std::process::exit(2);
}

/// A message on one line (inner line breaks become spaces, runs of spaces one).
fn one_line(message: &str) -> String {
    message.split_whitespace().collect::<Vec<_>>().join(" ")
}
