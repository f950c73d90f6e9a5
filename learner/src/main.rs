//! `skein`: the one binary that runs every part of skein.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = learner::cli::Cli::parse();
    match learner::cli::run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
