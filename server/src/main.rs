//! The `stageact` binary: parse arguments, run, report an error once.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = stageact_server::cli::Cli::parse();
    stageact_server::cli::init_logging(cli.log_format);
    match stageact_server::cli::run(&cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
