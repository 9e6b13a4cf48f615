//! `seesay run`: one batch from files to a folder.

use crate::config::RunArgs;

/// Runs one batch offline and writes `result.json` and the pictures.
pub async fn run_command(args: RunArgs) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("run is not built yet")
}
