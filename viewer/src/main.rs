//! `sparsedeform-viewer`: the standalone viewer.
//!
//! A placeholder until the viewer issue lands: it builds against the core crate (so the
//! workspace's layering is exercised) and says plainly that it cannot show anything yet.

use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|a| a == "--version") {
        println!("sparsedeform-viewer {}", env!("CARGO_PKG_VERSION"));
        return ExitCode::SUCCESS;
    }
    // Touch the core so the dependency is real, not only declared.
    let _ = sparsedeform::Error::InvalidInput(String::new());
    eprintln!("sparsedeform-viewer: the viewer is not implemented yet (only --version works)");
    ExitCode::from(2)
}
