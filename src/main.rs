//! The `tracker` binary: parse flags, run the command, report errors once.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = tracker::cli::Cli::parse();
    // Unlocked handles: each write takes the lock for itself, so a log line from a worker
    // thread never waits on a lock this thread holds for the whole command.
    match tracker::cli::run(cli, &mut std::io::stdout(), &mut std::io::stderr()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            // Every error type writes its causes into its own message, so the top level says all.
            eprintln!("error: {error}");
            ExitCode::FAILURE
        }
    }
}
