//! What a session raises when the drone must know now: the kinds of alert, and
//! what each is based on.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

use crate::pipeline::result::PadSource;

/// The kinds of alert.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AlertKind {
    /// A hazard entered, or is predicted to enter, the chosen zone.
    ZoneCompromised,
    /// The pad's verdict turned unsafe.
    PadUnsafe,
    /// Nothing is safe: the decision has no zone.
    NoZone,
    /// The decision moved to another zone.
    ZoneChanged,
}

impl AlertKind {
    pub fn name(self) -> &'static str {
        match self {
            AlertKind::ZoneCompromised => "zone_compromised",
            AlertKind::PadUnsafe => "pad_unsafe",
            AlertKind::NoZone => "no_zone",
            AlertKind::ZoneChanged => "zone_changed",
        }
    }
}

/// What an alert is based on.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AlertEvidence {
    /// The zone concerned: its plane centre and radius.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zone_at: Option<[f64; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zone_radius: Option<f64>,
    /// Its safe ratio in this batch with the session's evidence.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub safe_ratio: Option<f64>,
    /// The moving objects (this batch's track ids) headed into it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tracks: Vec<usize>,
    /// Who judged the pad.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pad_source: Option<PadSource>,
}

/// Something the drone must know now.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Alert {
    pub kind: AlertKind,
    /// The run (batch) that raised it.
    pub batch: Uuid,
    /// RFC 3339.
    pub at: String,
    pub detail: String,
    pub evidence: AlertEvidence,
}
