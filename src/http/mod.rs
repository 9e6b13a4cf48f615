//! The REST and WebSocket API of API.md: a thin layer over the runner and the store.
