use std::io::IsTerminal as _;
use std::process::ExitCode;

use clap::Parser;
use seesay::config::{Cli, Command, LogFormat};

fn main() -> ExitCode {
    seesay::allocator::tune();
    let cli = Cli::parse();
    init_logging(cli.log_format);
    let outcome = match cli.command {
        Command::Openapi => {
            println!("{}", seesay::http::openapi_json());
            Ok(())
        }
        Command::Synth(args) => seesay::eval::synth_command(args),
        command => runtime().and_then(|rt| {
            rt.block_on(async move {
                match command {
                    Command::Serve(args) => seesay::http::serve(*args).await,
                    Command::Run(args) => seesay::runner::offline::run_command(args).await,
                    Command::Eval(args) => seesay::eval::eval_command(args).await,
                    Command::Demo(args) => seesay::eval::demo_command(args).await,
                    Command::Openapi | Command::Synth(_) => unreachable!("handled above"),
                }
            })
        }),
    };
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().build()?)
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // Colour codes only for a person at a terminal, never into a file or a pipe.
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}
