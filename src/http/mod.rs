//! The REST and WebSocket API of API.md: a thin layer over the runner and the store.

use crate::config::ServeArgs;

/// `seesay serve`: runs the service until SIGTERM or Ctrl-C.
pub async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let _ = args;
    anyhow::bail!("the service is not built yet")
}

/// The OpenAPI document, as pretty JSON.
pub fn openapi_json() -> String {
    "{}".to_string()
}
