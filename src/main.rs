//! The `atlasmorph` binary: parse the command line, run it, turn an error into one line and an exit code.

use atlasmorph::cli::Command;
use clap::error::ErrorKind;
use clap::Parser;

fn main() {
    let cli = match atlasmorph::cli::Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => usage_error(e),
    };
    if !matches!(cli.command, Command::Serve(_) | Command::Worker(_)) {
        quiet_on_closed_pipe();
    }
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

/// A command whose output goes to a pipe the reader closed (`atlasmorph inspect F | head`) ends
/// quietly, as Unix tools do, instead of panicking in `println!`: SIGPIPE back to its default action.
/// Not for `serve` and `worker`, whose sockets report a closed peer as an error to handle.
fn quiet_on_closed_pipe() {
    #[cfg(unix)]
    // SAFETY: called once at start-up, before any thread exists; SIG_DFL is a valid disposition.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
