//! Drop sessions: one drone's approach over many batches and the one
//! decision it carries. Pure like the pipeline (no I/O, no async): each
//! batch's run result goes in with where its frame lies ([`view`]), the
//! hazards of the recent batches are remembered ([`evidence`]), and the
//! decision moves only for a reason ([`decision`]), the pose its batches
//! found is learned ([`pose`]); [`tracker`] carries them from batch to batch.

pub mod alert;
pub mod decision;
pub mod evidence;
mod judge;
pub mod pose;
pub mod tracker;
pub mod view;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

pub use decision::{amend, decide, Aim, Alert, AlertKind, Decision, Hysteresis, Observation, Step};
pub use evidence::{Evidence, EvidenceParams, Sighting};
pub use pose::SessionPose;
pub use tracker::Tracker;
pub use view::{Plane, View};

/// Where a session is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum SessionStatus {
    /// Takes batches.
    Active,
    /// Closed by the client or after `--session-idle` without a batch; kept for reading.
    Closed,
}

impl SessionStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            SessionStatus::Active => "active",
            SessionStatus::Closed => "closed",
        }
    }

    pub fn parse(name: &str) -> Option<SessionStatus> {
        [SessionStatus::Active, SessionStatus::Closed]
            .into_iter()
            .find(|s| s.as_str() == name)
    }
}

/// A batch's place in its session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct SessionBatch {
    pub session: uuid::Uuid,
    /// From 1, in the order the batches arrived.
    pub number: u64,
}

/// The default seconds between two rounds of the VLM agents in a session.
pub const DEFAULT_VLM_INTERVAL_S: f64 = 15.0;

/// How a session decides, beside the run options its batches share.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SessionSettings {
    /// Seconds between two rounds of the VLM agents (methods that use them); between
    /// rounds the batches run without them, with the last round's refined prompts.
    #[schema(minimum = 0.0, maximum = 3600.0)]
    pub vlm_interval_s: f64,
    pub hysteresis: Hysteresis,
    pub evidence: EvidenceParams,
}

impl Default for SessionSettings {
    fn default() -> Self {
        Self {
            vlm_interval_s: DEFAULT_VLM_INTERVAL_S,
            hysteresis: Hysteresis::default(),
            evidence: EvidenceParams::default(),
        }
    }
}

impl SessionSettings {
    /// Checks every key; the message names it.
    pub fn check(&self) -> Result<(), String> {
        if !(self.vlm_interval_s.is_finite() && (0.0..=3600.0).contains(&self.vlm_interval_s)) {
            return Err(format!(
                "vlm_interval_s must be in [0, 3600] seconds, got {}",
                self.vlm_interval_s
            ));
        }
        self.hysteresis.check()?;
        self.evidence.check()
    }
}

/// What a session's batches start from before the session's options: motion on (a
/// drone posting every second wants walkers seen early; a single run leaves it off).
fn batch_defaults() -> Value {
    serde_json::json!({"motion": {"enabled": true}})
}

/// Merges `over` into `base`: objects key by key, anything else replaced.
fn merge(base: &mut Value, over: &Value) {
    match (base, over) {
        (Value::Object(base), Value::Object(over)) => {
            for (key, value) in over {
                match base.get_mut(key) {
                    Some(slot) => merge(slot, value),
                    None => {
                        base.insert(key.clone(), value.clone());
                    }
                }
            }
        }
        (base, over) => *base = over.clone(),
    }
}

/// The options of a session's batch, as JSON to parse: the batch defaults, the session's
/// options, its labels, then the batch's own options (its pose, say) over them.
pub fn batch_options(session: &Value, labels: &BTreeMap<String, String>, batch: Option<&Value>) -> Value {
    let mut options = batch_defaults();
    merge(&mut options, session);
    if !labels.is_empty() {
        merge(&mut options, &serde_json::json!({ "labels": labels }));
    }
    if let Some(batch) = batch {
        merge(&mut options, batch);
    }
    options
}

/// A session's shared options as a batch reads them, with a stand-in pose when their
/// camera has none (the batches bring it): to check them when the session opens.
pub fn options_to_check(session: &Value, labels: &BTreeMap<String, String>) -> Value {
    let mut options = batch_options(session, labels, None);
    if let Some(camera) = options.get_mut("camera").and_then(Value::as_object_mut) {
        camera.entry("altitude_m").or_insert(serde_json::json!(10.0));
        camera.entry("pitch_deg").or_insert(serde_json::json!(90.0));
    }
    options
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_batch_brings_its_pose_over_the_sessions_camera_and_keeps_its_labels() {
        let session = serde_json::json!({"camera": {"hfov_deg": 70.0}, "method": "geometry", "labels": {"a": "1"}});
        let labels = BTreeMap::from([("drone".to_string(), "d7".to_string())]);
        let batch = serde_json::json!({"camera": {"altitude_m": 12.0, "pitch_deg": 80.0}, "labels": {"b": "2"}});
        let merged = batch_options(&session, &labels, Some(&batch));
        assert_eq!(
            merged,
            serde_json::json!({
                "motion": {"enabled": true},
                "camera": {"hfov_deg": 70.0, "altitude_m": 12.0, "pitch_deg": 80.0},
                "method": "geometry",
                "labels": {"a": "1", "drone": "d7", "b": "2"},
            })
        );
        let checked = options_to_check(&session, &labels);
        assert_eq!(checked["camera"]["altitude_m"], 10.0);
        // A session may turn motion off for its batches.
        let off = batch_options(
            &serde_json::json!({"motion": {"enabled": false}}),
            &BTreeMap::new(),
            None,
        );
        assert_eq!(off["motion"]["enabled"], false);
    }
}
