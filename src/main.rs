use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    inteliplan::init_logging();
    let cli = inteliplan::cli::Cli::parse();
    match inteliplan::cli::run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("inteliplan: {e:#}");
            ExitCode::FAILURE
        }
    }
}
