//! `skein`: the one binary that runs every part of skein.

// candle allocates a fresh buffer for every tensor op; glibc hands large ones out as new
// mmap'd pages, and the page faults cost ~15% of a learner step. mimalloc reuses them.
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    learner::commands::main()
}
