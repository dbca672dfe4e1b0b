use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches};

fn main() -> ExitCode {
    inteliplan::init_logging();
    // `--version` also says what the llama.cpp CPU backend was built for, and what this machine
    // would allow besides.
    let long_version: &'static str = Box::leak(
        format!(
            "{}\n{}",
            env!("CARGO_PKG_VERSION"),
            inteliplan::adapters::llm::cpu::report()
        )
        .into_boxed_str(),
    );
    let matches = inteliplan::front::cli::Cli::command()
        .long_version(long_version)
        .get_matches();
    let cli = inteliplan::front::cli::Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    match inteliplan::front::cli::run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("inteliplan: {e:#}");
            ExitCode::FAILURE
        }
    }
}
