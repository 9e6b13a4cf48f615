//! Metrics, the dataset evaluator and the synthetic scene generator.
//!
//! - [`metrics`]: the paper's safety-map and drop-zone metrics, pure.
//! - [`dataset`]: the labelled layout on disk, checked before any work.
//! - [`synth`]: a seeded generator of labelled yards in that layout.

pub mod dataset;
pub mod metrics;
pub mod synth;

use crate::config::{DemoArgs, EvalArgs, SynthArgs};

/// `seesay eval`.
pub async fn eval_command(args: EvalArgs) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("eval is not built yet")
}

/// `seesay synth`: writes `--scenes` labelled batches into `--out`.
pub fn synth_command(args: SynthArgs) -> anyhow::Result<()> {
    let dirs = synth::write_dataset(&args.out, args.scenes, args.seed, args.size, args.frames)?;
    println!(
        "wrote {} batches of {} frames at {}x{} to {}",
        dirs.len(),
        args.frames,
        args.size.0,
        args.size.1,
        args.out.display()
    );
    Ok(())
}

/// `seesay demo`.
pub async fn demo_command(args: DemoArgs) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("demo is not built yet")
}
