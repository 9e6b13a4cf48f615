//! The pictures of a run: the masks, the depth view and the overlays, drawn
//! and encoded as PNG on every core (PNG coding is most of a run's time on
//! photo-like frames).
//!
//! The overlays stored for people (`overlay_initial`, `overlay`,
//! `ranked_overlay`, `no_candidate_overlay`) are drawn here for reading
//! (render.rs: hazards washed red, a legend, the caption, the zones' key and
//! the pad's verdict); `candidates_overlay` is stored as agent 2 saw it.

use std::sync::Arc;

use image::RgbImage;

use crate::pipeline::candidates::Candidate;
use crate::pipeline::options::DepthConvention;
use crate::pipeline::parallel::parallel_map;
use crate::pipeline::ranking::RankedZone;
use crate::pipeline::{depth, render, Mask, Plane};
use crate::runner::stages::elevation::HeightSource;
use crate::runner::Artifact;

/// Everything the render stage turns into PNG files.
pub struct Pictures {
    pub decision: Arc<RgbImage>,
    pub depth: Option<Arc<Plane>>,
    pub depth_convention: DepthConvention,
    /// What heights above the ground are measured from (with a camera and a trusted ground fit).
    pub heights: Option<HeightSource>,
    pub gradient_unsafe: Option<Arc<Mask>>,
    pub detector_unsafe: Option<Arc<Mask>>,
    pub refined_unsafe: Option<Arc<Mask>>,
    pub initial_unsafe: Arc<Mask>,
    pub final_unsafe: Arc<Mask>,
    /// The overlay agent 2 saw; drawn here from `candidates` when agent 2 did not run.
    pub candidates_overlay: Option<Arc<RgbImage>>,
    pub candidates: Vec<Candidate>,
    pub zones: Vec<RankedZone>,
    /// One line naming the method and what it could not see, e.g. "method gradient · not checked: people, vehicles, objects (no detector)".
    pub caption: String,
    /// The pad verdict, drawn on `ranked_overlay` and `no_candidate_overlay`.
    pub pad: crate::pipeline::result::PadVerdict,
}

/// One picture to draw and encode.
enum Picture<'a> {
    Mask(&'a Mask),
    Depth(&'a Plane),
    Heights(&'a HeightSource),
    /// The hazards of a mask other than the final one, for people.
    Hazards(&'a Mask),
    /// The final hazards for people (`overlay`).
    Final,
    Ranked,
    NoCandidate,
    Drawn(&'a RgbImage),
    /// Every feasible circle numbered on the final hazards, as agent 2 would see them.
    Candidates,
}

impl Pictures {
    /// Draws every picture and encodes them, on every core. Blocking: call on a CPU worker.
    pub fn render(self) -> Vec<Artifact> {
        let mut pictures: Vec<(&'static str, Picture<'_>)> = Vec::new();
        let masks = [
            ("safety_map", Some(&self.final_unsafe)),
            ("gradient_mask", self.gradient_unsafe.as_ref()),
            ("detector_mask", self.detector_unsafe.as_ref()),
            ("detector_mask_refined", self.refined_unsafe.as_ref()),
        ];
        for (name, mask) in masks {
            if let Some(mask) = mask {
                pictures.push((name, Picture::Mask(mask)));
            }
        }
        if let Some(d) = &self.depth {
            pictures.push(("depth", Picture::Depth(d)));
        }
        if let Some(source) = &self.heights {
            pictures.push(("height_map", Picture::Heights(source)));
        }
        // Without a refinement the first overlay is the final one: drawn and encoded once.
        let initial_is_final = self.initial_unsafe == self.final_unsafe;
        let initial_at = pictures.len();
        if !initial_is_final {
            pictures.push(("overlay_initial", Picture::Hazards(&self.initial_unsafe)));
        }
        if self.zones.is_empty() {
            pictures.push(("no_candidate_overlay", Picture::NoCandidate));
        } else {
            pictures.push(("ranked_overlay", Picture::Ranked));
        }
        pictures.push(("overlay", Picture::Final));
        pictures.push((
            "candidates_overlay",
            match &self.candidates_overlay {
                Some(seen) => Picture::Drawn(seen),
                None => Picture::Candidates,
            },
        ));
        // The final hazards under `overlay` and the zones' pictures, marked once.
        let wash = render::hazard_wash(&self.decision, &self.final_unsafe);
        let caption = self.caption.as_str();
        let mut artifacts = parallel_map(&pictures, |&(name, ref picture)| Artifact {
            name,
            png: match picture {
                Picture::Mask(mask) => render::encode_png(&render::mask_image(mask)),
                Picture::Depth(d) => render::encode_png(&depth::depth_view(d, self.depth_convention)),
                Picture::Heights(source) => render::encode_png(&render::height_picture(
                    &self.decision,
                    &source.heights(),
                    &source.params,
                    &self.zones,
                    &self.pad,
                    caption,
                )),
                Picture::Hazards(mask) => render::encode_png(&render::hazard_overlay(
                    &render::hazard_wash(&self.decision, mask),
                    caption,
                )),
                Picture::Final => render::encode_png(&render::hazard_overlay(&wash, caption)),
                Picture::Ranked => render::encode_png(&render::ranked_overlay(&wash, &self.zones, &self.pad, caption)),
                Picture::NoCandidate => render::encode_png(&render::no_candidate_overlay(&wash, &self.pad, caption)),
                Picture::Drawn(rgb) => render::encode_png(*rgb),
                Picture::Candidates => render::encode_png(&render::candidates_overlay(
                    &render::safety_overlay(&self.decision, &self.final_unsafe),
                    &self.candidates,
                )),
            },
        });
        if initial_is_final {
            let overlay = artifacts.iter().find(|a| a.name == "overlay").map(|a| a.png.clone());
            let png = overlay.expect("the overlay is always drawn");
            artifacts.insert(
                initial_at,
                Artifact {
                    name: "overlay_initial",
                    png,
                },
            );
        }
        artifacts
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::result::{PadSource, PadVerdict};
    use crate::runner::ARTIFACT_NAMES;

    fn unjudged() -> PadVerdict {
        PadVerdict {
            safe: None,
            source: PadSource::Unknown,
            bbox: None,
            confidence: None,
            ground: None,
        }
    }

    #[test]
    fn every_picture_a_run_makes_has_a_known_name() {
        let mut mask = Mask::empty(40, 30);
        mask.fill_box(0.0, 0.0, 10.0, 10.0);
        let mask = Arc::new(mask);
        let pictures = Pictures {
            decision: Arc::new(RgbImage::new(40, 30)),
            depth: Some(Arc::new(Plane::filled(40, 30, 0.5))),
            depth_convention: Default::default(),
            heights: None,
            gradient_unsafe: Some(mask.clone()),
            detector_unsafe: Some(mask.clone()),
            refined_unsafe: Some(mask.clone()),
            initial_unsafe: mask.clone(),
            final_unsafe: mask.clone(),
            candidates_overlay: None,
            candidates: Vec::new(),
            zones: Vec::new(),
            caption: "method gradient".into(),
            pad: unjudged(),
        };
        for artifact in pictures.render() {
            assert!(ARTIFACT_NAMES.contains(&artifact.name), "{}", artifact.name);
        }
    }

    #[test]
    fn the_first_overlay_is_drawn_again_only_when_the_hazards_changed() {
        let decision = RgbImage::from_pixel(40, 30, image::Rgb([90, 120, 60]));
        let mut hazards = Mask::empty(40, 30);
        hazards.fill_box(0.0, 0.0, 10.0, 10.0);
        let hazards = Arc::new(hazards);
        let pictures = |initial: Mask| Pictures {
            decision: Arc::new(decision.clone()),
            depth: None,
            depth_convention: Default::default(),
            heights: None,
            gradient_unsafe: Some(hazards.clone()),
            detector_unsafe: None,
            refined_unsafe: None,
            initial_unsafe: Arc::new(initial),
            final_unsafe: hazards.clone(),
            candidates_overlay: None,
            candidates: Vec::new(),
            zones: Vec::new(),
            caption: "method gradient".into(),
            pad: unjudged(),
        };
        let png = |artifacts: &[Artifact], name: &str| {
            artifacts
                .iter()
                .find(|a| a.name == name)
                .map(|a| a.png.clone())
                .unwrap()
        };
        let names = |artifacts: &[Artifact]| artifacts.iter().map(|a| a.name).collect::<Vec<_>>();
        let unchanged = pictures((*hazards).clone()).render();
        assert_eq!(png(&unchanged, "overlay_initial"), png(&unchanged, "overlay"));
        let before = Mask::empty(40, 30);
        let changed = pictures(before.clone()).render();
        assert_eq!(
            png(&changed, "overlay_initial"),
            render::encode_png(&render::hazard_overlay(
                &render::hazard_wash(&decision, &before),
                "method gradient"
            ))
        );
        assert_ne!(png(&changed, "overlay_initial"), png(&changed, "overlay"));
        assert_eq!(
            names(&unchanged),
            names(&changed),
            "the same pictures in the same order"
        );
    }

    #[test]
    fn the_overlays_for_people_keep_safe_ground_and_candidates_are_drawn_as_agent_2_sees_them() {
        let decision = RgbImage::from_pixel(320, 180, image::Rgb([90, 120, 60]));
        let mut hazards = Mask::empty(320, 180);
        hazards.fill_box(200.0, 20.0, 300.0, 120.0);
        let hazards = Arc::new(hazards);
        let feasible = vec![Candidate {
            index: 4,
            cx: 100.0,
            cy: 90.0,
            r: 30.0,
            safe_ratio: 1.0,
            area_px: 2821,
            ground: None,
        }];
        let candidates = Arc::new(render::candidates_overlay(
            &render::safety_overlay(&decision, &hazards),
            &feasible,
        ));
        let zone = RankedZone {
            rank: 1,
            index: 0,
            cx: 100.0,
            cy: 90.0,
            r: 30.0,
            safe_ratio: 1.0,
            reason: String::new(),
            source: crate::pipeline::ranking::ZoneSource::Heuristic,
            ground: None,
        };
        let pictures = |zones: Vec<RankedZone>, seen: Option<Arc<RgbImage>>| Pictures {
            decision: Arc::new(decision.clone()),
            depth: None,
            depth_convention: Default::default(),
            heights: None,
            gradient_unsafe: Some(hazards.clone()),
            detector_unsafe: None,
            refined_unsafe: None,
            initial_unsafe: hazards.clone(),
            final_unsafe: hazards.clone(),
            candidates_overlay: seen,
            candidates: feasible.clone(),
            zones,
            caption: "method gradient".into(),
            pad: unjudged(),
        };
        let decode = |artifacts: &[Artifact], name: &str| {
            let a = artifacts.iter().find(|a| a.name == name).unwrap();
            image::load_from_memory(&a.png).unwrap().into_rgb8()
        };
        for (zones, zone_picture) in [(vec![], "no_candidate_overlay"), (vec![zone], "ranked_overlay")] {
            let artifacts = pictures(zones.clone(), Some(candidates.clone())).render();
            for name in ["overlay", zone_picture] {
                let picture = decode(&artifacts, name);
                // Safe ground below the hazard and above the caption, as the camera saw it.
                assert_eq!(*picture.get_pixel(250, 140), image::Rgb([90, 120, 60]), "{name}");
                // The hazard is red, and not the VLM's tint.
                let hazard = picture.get_pixel(250, 100);
                assert!(hazard[0] > 120 && hazard[1] < 120, "{name} {hazard:?}");
                assert_ne!(picture, render::safety_overlay(&decision, &hazards), "{name}");
            }
            assert_eq!(decode(&artifacts, "candidates_overlay"), *candidates);
            // Without agent 2 the same picture is drawn here from the candidates.
            let drawn = pictures(zones, None).render();
            assert_eq!(decode(&drawn, "candidates_overlay"), *candidates);
        }
    }
}
