//! `skein`: the one binary that runs every part of skein.

use clap::Parser;

// candle allocates a fresh buffer for every tensor op; glibc hands large ones out as new
// mmap'd pages, and the page faults cost ~15% of a learner step. mimalloc reuses them.
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    shared::services::quiet_logs();
    let cli = learner::cli::Cli::parse();
    match learner::cli::run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
