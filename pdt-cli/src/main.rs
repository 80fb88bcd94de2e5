//! The `pdt` binary: the command line of [`pdt_cli::run`].

use std::process::ExitCode;

#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    // `pdt experiment` starts its jobs as this same binary.
    let launcher = std::env::current_exe()
        .map(|p| vec![p.display().to_string()])
        .unwrap_or_else(|_| vec!["pdt".into()]);
    ExitCode::from(pdt_cli::run(std::env::args_os(), launcher))
}
