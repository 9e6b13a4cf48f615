use clap::Parser;
use seesay::config::{Cli, Command};

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Openapi => {
            println!("{{}}");
            std::process::ExitCode::SUCCESS
        }
        _ => {
            eprintln!("not yet");
            std::process::ExitCode::FAILURE
        }
    }
}
