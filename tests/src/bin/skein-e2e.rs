//! The `skein` program built inside this crate, so that the tests here spawn exactly the
//! code they were compiled with (cargo gives a package's tests its own binaries only).

fn main() -> std::process::ExitCode {
    learner::commands::main()
}
