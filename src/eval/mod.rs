//! Metrics, the dataset evaluator and the synthetic scene generator.
//!
//! - [`metrics`]: the paper's safety-map and drop-zone metrics, pure.
//! - [`dataset`]: the labelled layout on disk, checked before any work.
//! - [`evaluate`]: every batch through the runner per method, scored.
//! - [`report`]: `metrics.json` and `report.md`; [`plot`]: the curve pictures.
//! - [`pose_error`]: a wrong pose told on purpose, and how well the runs found the true one.
//! - [`sessions`]: sequences of batches decided by a session, against independent runs.
//! - [`synth`]: a seeded generator of labelled yards in that layout, and of sequences.
//! - [`demo`]: one synthetic batch run and explained.

pub mod dataset;
pub mod demo;
pub mod evaluate;
pub mod metrics;
pub mod plot;
pub mod pose_error;
pub mod report;
pub mod sessions;
pub mod synth;

use crate::config::{DemoArgs, EvalArgs, SynthArgs};

/// `seesay eval`: see [`evaluate`] for the conventions.
pub async fn eval_command(args: EvalArgs) -> anyhow::Result<()> {
    evaluate::run(args).await
}

/// `seesay synth`: writes `--scenes` labelled batches into `--out`.
pub fn synth_command(args: SynthArgs) -> anyhow::Result<()> {
    if let Some(batches) = args.sequence {
        if args.depth_distortion.is_some() {
            anyhow::bail!("--depth-distortion writes single batches: leave out --sequence");
        }
        let dirs = synth::sequence::write_sequences(
            &args.out,
            args.scenes,
            args.seed,
            args.size,
            (args.frames, batches),
            args.depth_convention,
            args.frame_format,
        )?;
        println!(
            "wrote {} of {} ({} each) at {}x{} to {}",
            plural(dirs.len(), "sequence", "sequences"),
            plural(batches, "batch", "batches"),
            plural(args.frames, "frame", "frames"),
            args.size.0,
            args.size.1,
            args.out.display()
        );
        return Ok(());
    }
    let dirs = synth::write_dataset(
        &args.out,
        &synth::DatasetSpec {
            scenes: args.scenes,
            seed: args.seed,
            size: args.size,
            frames: args.frames,
            convention: args.depth_convention,
            format: args.frame_format,
            distortion: args.depth_distortion,
        },
    )?;
    println!(
        "wrote {} of {} at {}x{} to {}",
        plural(dirs.len(), "batch", "batches"),
        plural(args.frames, "frame", "frames"),
        args.size.0,
        args.size.1,
        args.out.display()
    );
    Ok(())
}

/// `seesay demo`: one synthetic batch, run and explained.
pub async fn demo_command(args: DemoArgs) -> anyhow::Result<()> {
    demo::run(args).await
}

/// `1 batch`, `2 batches`.
pub fn plural(n: usize, one: &str, many: &str) -> String {
    format!("{n} {}", if n == 1 { one } else { many })
}
