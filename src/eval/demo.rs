//! `seesay demo`: one synthetic batch, run with whatever backends are
//! configured, and what came out, in words.

use std::path::PathBuf;

use anyhow::Context;

use super::dataset;
use super::synth;
use crate::config::DemoArgs;
use crate::config::FrameFormat;
use crate::pipeline::decode::DecodeLimits;
use crate::pipeline::options::DepthConvention;
use crate::pipeline::options::RunOptions;
use crate::runner::stages::decode::decode;
use crate::runner::{CpuPool, NoEvents, Runner};

/// The demo's frame size: small enough to run in a second, large enough for r = 100 circles.
pub const DEMO_SIZE: (u32, u32) = (960, 540);

/// Makes the batch, runs it, writes the pictures and prints the verdict and zones.
pub async fn run(args: DemoArgs) -> anyhow::Result<()> {
    // One folder, written over by each demo: the pictures stay to be looked at, and
    // running the demo again leaves nothing new behind.
    let root = args.out.clone();
    for old in ["batch", "pictures"] {
        match std::fs::remove_dir_all(root.join(old)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(e).with_context(|| format!("cannot clear {}", root.join(old).display()))
            }
            _ => {}
        }
    }
    let batch_dir = root.join("batch");
    let seed = args.seed;
    let generated = synth::generate_batch(
        seed,
        0,
        DEMO_SIZE.0 as usize,
        DEMO_SIZE.1 as usize,
        5,
        DepthConvention::LargerIsNearer,
    );
    synth::write_batch(&generated, &batch_dir, FrameFormat::Png)?;
    println!("scene (seed {seed}): {}", generated.scene.description);
    println!("batch written to {}", batch_dir.display());

    let files = dataset::check_batch("batch", &batch_dir)?;
    let cpu = CpuPool::per_core();
    let backends = crate::backends::build(&args.backends, &cpu).context("cannot set up the backends")?;
    let runner = Runner::new(backends, cpu, args.backends.pad_prompt.clone());
    let options = RunOptions {
        pad_bbox: files.scene.pad_bbox,
        camera: files.scene.camera.clone(),
        ..RunOptions::default()
    };
    let reads = runner.reads(&options, files.frames.len(), !files.depth.is_empty());
    let decoded =
        decode(&files.encoded()?, DecodeLimits::default(), &reads).context("the demo batch cannot be decoded")?;
    let output = runner
        .execute(decoded.batch, decoded.decode_ms, &options, &NoEvents)
        .await
        .map_err(|e| anyhow::anyhow!("the demo run failed: {e}"))?;
    let result = &output.result;

    let pictures: PathBuf = root.join("pictures");
    std::fs::create_dir_all(&pictures).with_context(|| format!("cannot create {}", pictures.display()))?;
    let result_path = root.join("result.json");
    std::fs::write(&result_path, serde_json::to_string_pretty(result)? + "\n")
        .with_context(|| format!("cannot write {}", result_path.display()))?;
    let mut written = Vec::new();
    for a in &output.artifacts {
        let path = pictures.join(format!("{}.png", a.name));
        std::fs::write(&path, &a.png).with_context(|| format!("cannot write {}", path.display()))?;
        written.push(path);
    }

    println!("method: {}", result.method);
    let verdict = match result.pad.safe {
        Some(true) => "safe",
        Some(false) => "unsafe",
        None => "cannot be judged",
    };
    let truth = if generated.scene.pad_safe { "safe" } else { "unsafe" };
    let source = serde_json::to_value(result.pad.source)?;
    println!(
        "pad: {verdict} (decided by {}; the scene's truth: {truth})",
        source.as_str().unwrap_or("unknown")
    );
    match result.unsafe_fraction {
        Some(fraction) => println!("unsafe share of the decision frame: {:.1} %", 100.0 * fraction),
        None => println!("nothing was checked: no depth and no detector"),
    }
    if result.zones.is_empty() {
        println!(
            "zones: no candidate is safe enough (eta {}); nowhere to drop",
            options.eta
        );
    } else {
        match result.drop_radius_m {
            Some(r) => println!("zones (disks of {r:.2} m on the ground; metres right and ahead of below the drone):"),
            None => println!("zones (radius {:.0} px):", result.radius_px),
        }
        for z in &result.zones {
            let place = match &z.ground {
                Some(g) => format!(
                    "{:+.2} m right, {:.2} m ahead ({:.2} m away, pixel {:.0}, {:.0})",
                    g.right_m, g.forward_m, g.distance_m, z.cx, z.cy
                ),
                None => format!("circle {} at ({:.0}, {:.0})", z.index, z.cx, z.cy),
            };
            println!(
                "  {}. {place}, safe {:.1} %: {}",
                z.rank,
                100.0 * z.safe_ratio,
                z.reason
            );
        }
    }
    if let Some(fit) = &result.ground_fit {
        match (fit.fitted, fit.inlier_fraction) {
            (true, Some(share)) => println!(
                "ground: fitted to {:.0} % of the pixels below the horizon (rmse {:.3} m)",
                100.0 * share,
                fit.rmse_m.unwrap_or(0.0)
            ),
            _ => println!("ground: not fitted ({})", fit.reason.as_deref().unwrap_or("no reason")),
        }
    }
    for w in &result.warnings {
        println!("warning: {w}");
    }
    println!("result: {}", result_path.display());
    println!("pictures:");
    for p in &written {
        println!("  {}", p.display());
    }
    Ok(())
}
