//! Hazard evidence fused over a session's batches: the unsafe masks of the
//! recent batches, each with its view, weighed by age.
//!
//! A plane point's evidence is the noisy-or of the batches that saw it unsafe,
//! each weighing `0.5^(age / half_life_s)`: seen unsafe now it is 1; seen once
//! a half-life ago 0.5; seen by several batches it lingers longer than a
//! flicker. It is unsafe while its evidence is at least `threshold`. Kept as
//! masks in their own frames, not resampled to a grid: every look-up reads the
//! pixel the batch saw, so fusing adds no blur at a hazard's edge.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::view::View;
use crate::pipeline::bits::BitMask;
use crate::pipeline::buffers::Mask;

/// How long hazards are remembered (session option `evidence`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct EvidenceParams {
    /// Seconds after which a sighting weighs half.
    #[schema(exclusive_minimum = 0.0, maximum = 600.0)]
    pub half_life_s: f64,
    /// Evidence from which a point is unsafe, in (0, 1].
    #[schema(exclusive_minimum = 0.0, maximum = 1.0)]
    pub threshold: f64,
}

impl Default for EvidenceParams {
    fn default() -> Self {
        Self {
            half_life_s: 2.0,
            threshold: 0.5,
        }
    }
}

impl EvidenceParams {
    pub fn check(&self) -> Result<(), String> {
        if !(self.half_life_s.is_finite() && self.half_life_s > 0.0 && self.half_life_s <= 600.0) {
            return Err(format!(
                "evidence.half_life_s must be in (0, 600] seconds, got {}",
                self.half_life_s
            ));
        }
        if !(self.threshold.is_finite() && self.threshold > 0.0 && self.threshold <= 1.0) {
            return Err(format!("evidence.threshold must be in (0, 1], got {}", self.threshold));
        }
        Ok(())
    }

    /// How much a sighting `age_s` old weighs.
    fn weight(&self, age_s: f64) -> f64 {
        0.5_f64.powf(age_s.max(0.0) / self.half_life_s)
    }
}

/// The most batches remembered; a sighting lighter than [`FORGOTTEN`] is dropped sooner.
pub const MAX_REMEMBERED: usize = 12;
const FORGOTTEN: f64 = 0.02;

/// One batch's sighting: where it looked and what it saw unsafe.
#[derive(Debug, Clone)]
pub struct Sighting {
    pub at_s: f64,
    pub view: View,
    unsafe_bits: BitMask,
}

impl Sighting {
    pub fn new(at_s: f64, view: View, unsafe_mask: &Mask) -> Sighting {
        Sighting {
            at_s,
            view,
            unsafe_bits: BitMask::from_mask(unsafe_mask),
        }
    }

    /// What this sighting saw at a plane point: None when the point was outside its frame.
    fn saw_unsafe(&self, point: [f64; 2]) -> Option<bool> {
        let (x, y) = self.view.pixel_inside(point)?;
        Some(self.unsafe_bits.get(x, y))
    }

    /// Bytes it holds.
    pub fn bytes(&self) -> usize {
        self.unsafe_bits.bytes()
    }
}

/// The sightings of a session's recent batches, newest last.
#[derive(Debug, Clone, Default)]
pub struct Evidence {
    params: EvidenceParams,
    sightings: VecDeque<Sighting>,
}

impl Evidence {
    pub fn new(params: EvidenceParams) -> Evidence {
        Evidence {
            params,
            sightings: VecDeque::new(),
        }
    }

    pub fn params(&self) -> EvidenceParams {
        self.params
    }

    /// Adds a batch's sighting and forgets those too old to count at its time.
    pub fn remember(&mut self, sighting: Sighting) {
        let now = sighting.at_s;
        self.sightings.push_back(sighting);
        while self.sightings.len() > MAX_REMEMBERED
            || self
                .sightings
                .front()
                .is_some_and(|s| self.params.weight(now - s.at_s) < FORGOTTEN)
        {
            self.sightings.pop_front();
        }
    }

    /// Takes back the newest sighting (a batch decided again).
    pub fn forget_newest(&mut self) -> Option<Sighting> {
        self.sightings.pop_back()
    }

    pub fn len(&self) -> usize {
        self.sightings.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sightings.is_empty()
    }

    /// Bytes the sightings hold.
    pub fn bytes(&self) -> usize {
        self.sightings.iter().map(Sighting::bytes).sum()
    }

    /// The evidence of a hazard at a plane point at time `now_s`, in [0, 1].
    pub fn at(&self, point: [f64; 2], now_s: f64) -> f64 {
        let mut clear = 1.0;
        for sighting in &self.sightings {
            if sighting.saw_unsafe(point) == Some(true) {
                clear *= 1.0 - self.params.weight(now_s - sighting.at_s);
            }
        }
        1.0 - clear
    }

    /// True when the point is unsafe at `now_s`.
    pub fn is_unsafe(&self, point: [f64; 2], now_s: f64) -> bool {
        self.at(point, now_s) >= self.params.threshold
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sighting(at_s: f64, offset: [f64; 2], hazard: Option<(usize, usize)>) -> Sighting {
        let mut mask = Mask::empty(40, 30);
        if let Some((x, y)) = hazard {
            mask.set(x, y, true);
        }
        Sighting::new(at_s, View::pixels(40, 30, offset), &mask)
    }

    #[test]
    fn a_hazard_seen_once_fades_with_its_half_life() {
        let mut evidence = Evidence::new(EvidenceParams::default());
        evidence.remember(sighting(0.0, [0.0, 0.0], Some((10, 10))));
        assert_eq!(evidence.at([10.0, 10.0], 0.0), 1.0);
        assert!((evidence.at([10.0, 10.0], 1.0) - 0.5_f64.sqrt()).abs() < 1e-12);
        assert!(evidence.is_unsafe([10.0, 10.0], 2.0), "0.5 is the threshold");
        assert!(!evidence.is_unsafe([10.0, 10.0], 3.0), "0.35 is under it");
        assert_eq!(evidence.at([11.0, 10.0], 0.0), 0.0);
    }

    #[test]
    fn sightings_add_up_and_the_drift_is_followed() {
        let mut evidence = Evidence::new(EvidenceParams::default());
        // The same ground pixel, seen from frames drifting 2 px a batch.
        for batch in 0..3 {
            let drift = 2.0 * batch as f64;
            evidence.remember(sighting(batch as f64, [drift, 0.0], Some((20 - 2 * batch, 10))));
        }
        let one = 0.5_f64.powf(8.0 / 2.0);
        assert!(
            evidence.at([20.0, 10.0], 10.0) > one * 2.0,
            "three sightings outweigh one"
        );
        // A point no frame saw has no evidence; nothing is remembered past the cap.
        assert_eq!(evidence.at([500.0, 10.0], 2.0), 0.0);
        for batch in 0..40 {
            evidence.remember(sighting(3.0 + batch as f64 * 0.1, [0.0, 0.0], None));
        }
        assert_eq!(evidence.len(), MAX_REMEMBERED);
    }

    #[test]
    fn old_sightings_are_forgotten() {
        let mut evidence = Evidence::new(EvidenceParams::default());
        evidence.remember(sighting(0.0, [0.0, 0.0], Some((5, 5))));
        evidence.remember(sighting(60.0, [0.0, 0.0], None));
        assert_eq!(evidence.len(), 1);
        assert!(EvidenceParams {
            half_life_s: 0.0,
            threshold: 0.3
        }
        .check()
        .unwrap_err()
        .contains("evidence.half_life_s"));
    }
}
