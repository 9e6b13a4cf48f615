//! `seesay run`: one batch from files to a folder.

use std::path::Path;

use anyhow::Context;
use bytes::Bytes;

use super::{CpuPool, NoEvents, Runner};
use crate::config::RunArgs;
use crate::pipeline::decode::{DecodeLimits, EncodedBatch};
use crate::pipeline::options::RunOptions;

/// Runs one batch offline and writes `result.json` and the pictures.
pub async fn run_command(args: RunArgs) -> anyhow::Result<()> {
    let mut options = load_options(args.options.as_deref())?;
    if let Some(require) = args.require {
        options.require = require;
    }
    let read = |path: &Path| -> anyhow::Result<Bytes> {
        Ok(Bytes::from(
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?,
        ))
    };
    let input = EncodedBatch {
        frames: args.frames.iter().map(|p| read(p)).collect::<anyhow::Result<_>>()?,
        depth: args.depth.iter().map(|p| read(p)).collect::<anyhow::Result<_>>()?,
        hazard_mask: args.hazard_mask.as_deref().map(read).transpose()?,
    };
    let limits = DecodeLimits {
        max_pixels: args.max_frame_pixels,
        max_batch_pixels: args.max_batch_pixels,
    };
    let cpu = CpuPool::per_core();
    let runner = Runner::new(
        crate::backends::build(&args.backends, &cpu)?,
        cpu,
        args.backends.pad_prompt.clone(),
    );

    let output = runner.run_encoded(input, limits, &options, &NoEvents).await?;

    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    for artifact in &output.artifacts {
        let path = args.out.join(format!("{}.png", artifact.name));
        std::fs::write(&path, &artifact.png).with_context(|| format!("cannot write {}", path.display()))?;
    }
    let json = serde_json::to_string_pretty(&output.result)?;
    let path = args.out.join("result.json");
    std::fs::write(&path, json + "\n").with_context(|| format!("cannot write {}", path.display()))?;

    for warning in &output.result.warnings {
        eprintln!("warning: {warning}");
    }
    let unsafe_fraction = match output.result.unsafe_fraction {
        Some(fraction) => format!("unsafe fraction {fraction:.3}"),
        None => "nothing checked".to_string(),
    };
    eprintln!(
        "{} zones, {} feasible candidates, {unsafe_fraction}; wrote {}",
        output.result.zones.len(),
        output.result.candidates.len(),
        args.out.display()
    );
    Ok(())
}

/// `--options`: inline JSON or `@file.json`; absent means the defaults.
pub fn load_options(text: Option<&str>) -> anyhow::Result<RunOptions> {
    let Some(text) = text else {
        return Ok(RunOptions::default());
    };
    let json = match text.strip_prefix('@') {
        Some(path) => std::fs::read_to_string(path).with_context(|| format!("cannot read options file {path}"))?,
        None => text.to_string(),
    };
    Ok(RunOptions::from_json(&json)?)
}
