//! The `tracker` binary: parse flags, run the command, report errors once.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = tracker::cli::Cli::parse();
    match tracker::cli::run(
        cli,
        &mut std::io::stdout().lock(),
        &mut std::io::stderr().lock(),
    ) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            // Every error type writes its causes into its own message, so the top level says all.
            eprintln!("error: {error}");
            ExitCode::FAILURE
        }
    }
}
