//! What a session believes of its camera's pose. A drone's gimbal and IMU are off
//! by about the same from one batch to the next, so the corrections the ground
//! fit finds in one batch seed the next (its stated pose is corrected by them
//! before its run) and are smoothed across batches, each weighed by its standard
//! deviation, with a little room for the error to drift.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::pipeline::camera::Camera;
use crate::pipeline::pose::PoseCorrection;

/// How much the pose's error may drift between two batches: pitch and roll in
/// degrees, the altitude's scale as a fraction.
const DRIFT_DEG: f64 = 0.3;
const DRIFT_ALTITUDE: f64 = 0.01;

/// The session's pose (`Session.pose`): corrections to add to every batch's stated
/// camera, each with its standard deviation; null until a batch found it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SessionPose {
    /// Added to the stated `pitch_deg`.
    pub pitch_deg: Option<f64>,
    pub pitch_sd_deg: Option<f64>,
    /// Added to the stated `roll_deg`.
    pub roll_deg: Option<f64>,
    pub roll_sd_deg: Option<f64>,
    /// The true altitude ÷ the stated one.
    pub altitude_scale: Option<f64>,
    pub altitude_scale_sd: Option<f64>,
    /// The batches whose ground fit found any of them.
    pub batches: u64,
}

impl SessionPose {
    /// `camera` with what the session believes added: the pose a batch's run starts from.
    pub fn seed(&self, camera: &Camera) -> Camera {
        camera.corrected(&self.correction())
    }

    /// What the session believes, as a correction.
    fn correction(&self) -> PoseCorrection {
        PoseCorrection {
            pitch_deg: self.pitch_deg.unwrap_or(0.0),
            roll_deg: self.roll_deg.unwrap_or(0.0),
            altitude_scale: self.altitude_scale.unwrap_or(1.0),
            ..PoseCorrection::none()
        }
    }

    /// Learns from a batch whose run started from [`SessionPose::seed`] and found `found`
    /// on top of it.
    pub fn learn(&mut self, found: &PoseCorrection) {
        // Pitch and roll add to the belief; the altitude's scale multiplies it.
        let pitch = learn_one(
            &mut self.pitch_deg,
            &mut self.pitch_sd_deg,
            found.pitch_deg,
            found.pitch_sd_deg,
            DRIFT_DEG,
            false,
        );
        let roll = learn_one(
            &mut self.roll_deg,
            &mut self.roll_sd_deg,
            found.roll_deg,
            found.roll_sd_deg,
            DRIFT_DEG,
            false,
        );
        let altitude = learn_one(
            &mut self.altitude_scale,
            &mut self.altitude_scale_sd,
            found.altitude_scale,
            found.altitude_scale_sd,
            DRIFT_ALTITUDE,
            true,
        );
        let learned = pitch | roll | altitude;
        if learned {
            self.batches += 1;
        }
    }
}

/// One correction learned: its belief `value ± sd`, `step ± step_sd` found on top of
/// the seed, its drift between batches; `scale`: the two multiply, else they add.
/// False when the batch did not determine it.
fn learn_one(
    value: &mut Option<f64>,
    sd: &mut Option<f64>,
    step: f64,
    step_sd: Option<f64>,
    drift: f64,
    scale: bool,
) -> bool {
    let Some(step_sd) = step_sd.filter(|s| s.is_finite() && *s > 0.0) else {
        return false;
    };
    let seen = if scale {
        value.unwrap_or(1.0) * step
    } else {
        value.unwrap_or(0.0) + step
    };
    let (mean, spread) = match (*value, *sd) {
        (Some(before), Some(before_sd)) => {
            // Inverse-variance weights, the belief widened by the drift since.
            let prior = before_sd.powi(2) + drift.powi(2);
            let observed = step_sd.powi(2);
            (
                (before * observed + seen * prior) / (prior + observed),
                (prior * observed / (prior + observed)).sqrt(),
            )
        }
        _ => (seen, step_sd),
    };
    *value = Some(mean);
    *sd = Some(spread);
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn found(pitch: f64, sd: f64) -> PoseCorrection {
        PoseCorrection {
            pitch_deg: pitch,
            pitch_sd_deg: Some(sd),
            ..PoseCorrection::none()
        }
    }

    #[test]
    fn corrections_found_on_the_seed_add_up_and_narrow() {
        let mut pose = SessionPose::default();
        pose.learn(&found(-3.0, 1.0));
        assert_eq!(
            (pose.pitch_deg, pose.pitch_sd_deg, pose.batches),
            (Some(-3.0), Some(1.0), 1)
        );
        // The next run started 3° down and found another degree.
        pose.learn(&found(-1.0, 1.0));
        let pitch = pose.pitch_deg.unwrap();
        assert!((-4.0..-3.0).contains(&pitch), "{pitch}");
        assert!(pose.pitch_sd_deg.unwrap() < 1.0);
        assert_eq!((pose.roll_deg, pose.altitude_scale), (None, None));
    }

    #[test]
    fn a_correction_without_a_deviation_teaches_nothing() {
        let mut pose = SessionPose::default();
        pose.learn(&PoseCorrection::none());
        assert_eq!(pose, SessionPose::default());
    }

    #[test]
    fn the_seed_is_the_stated_camera_corrected() {
        let pose = SessionPose {
            pitch_deg: Some(-4.0),
            altitude_scale: Some(0.8),
            ..SessionPose::default()
        };
        let camera: Camera =
            serde_json::from_value(serde_json::json!({"altitude_m": 5.0, "pitch_deg": 64.0, "hfov_deg": 70.0}))
                .unwrap();
        let seeded = pose.seed(&camera);
        assert_eq!((seeded.pitch_deg, seeded.altitude_m), (60.0, 4.0));
    }
}
