//! Metrics, the dataset evaluator and the synthetic scene generator.

use crate::config::{DemoArgs, EvalArgs, SynthArgs};

/// `seesay eval`.
pub async fn eval_command(args: EvalArgs) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("eval is not built yet")
}

/// `seesay synth`.
pub fn synth_command(args: SynthArgs) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("synth is not built yet")
}

/// `seesay demo`.
pub async fn demo_command(args: DemoArgs) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("demo is not built yet")
}
