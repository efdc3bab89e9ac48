//! `vla-serve`: serve and query VLA policies with UaOR (the library does the work).

use clap::Parser;

fn main() -> std::process::ExitCode {
    vla_serve::commands::init_process();
    match vla_serve::commands::Cli::parse().run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
