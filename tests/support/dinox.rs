//! Replies of the DINO-X v2 API: create a task, poll its status.

use serde_json::{json, Value};

use super::{FakeServer, Reply};

/// Create-task route (DINO-X model).
pub const CREATE_PATH: &str = "/v2/task/dinox/detection";
/// Poll route prefix (`/v2/task_status/{task_uuid}`).
pub const POLL_PATH: &str = "/v2/task_status/";
/// The task id the fake hands out.
pub const TASK_UUID: &str = "3f6b1f2e-0000-4000-8000-000000000001";

/// A server answering create from `create` and polls from `polls`.
pub async fn server(create: Vec<Reply>, polls: Vec<Reply>) -> FakeServer {
    FakeServer::start(vec![(CREATE_PATH, create), (POLL_PATH, polls)]).await
}

/// `{"code": 0, ...}` with the task's uuid.
pub fn task_created() -> Reply {
    Reply::Json(json!({"code": 0, "msg": "ok", "data": {"task_uuid": TASK_UUID}}))
}

/// A non-zero API code (202001 means retry).
pub fn code(code: i64, msg: &str) -> Reply {
    Reply::Json(json!({"code": code, "msg": msg, "data": null}))
}

/// A poll answer with `status` `waiting` or `running`.
pub fn status(status: &str) -> Reply {
    Reply::Json(json!({"code": 0, "msg": "ok", "data": {"task_uuid": TASK_UUID, "status": status}}))
}

/// A finished task with these objects.
pub fn success(objects: Vec<Value>) -> Reply {
    Reply::Json(json!({
        "code": 0, "msg": "ok",
        "data": {"task_uuid": TASK_UUID, "status": "success", "result": {"objects": objects}},
    }))
}

/// A failed task.
pub fn failed(error: &str) -> Reply {
    Reply::Json(json!({
        "code": 0, "msg": "ok",
        "data": {"task_uuid": TASK_UUID, "status": "failed", "error": error},
    }))
}

/// One result object, `mask` a COCO RLE object or `null`.
pub fn object(category: &str, score: f64, bbox: [f64; 4], mask: Value) -> Value {
    json!({"category": category, "score": score, "bbox": bbox, "mask": mask})
}
