//! The pictures of a run: the masks, the depth view and the overlays, drawn
//! and encoded as PNG on every core (PNG coding is most of a run's time on
//! photo-like frames).

use std::sync::Arc;

use image::{GrayImage, RgbImage};

use crate::pipeline::options::DepthConvention;
use crate::pipeline::parallel::parallel_map;
use crate::pipeline::ranking::RankedZone;
use crate::pipeline::{depth, render, Mask, Plane};
use crate::runner::Artifact;

/// Everything the render stage turns into PNG files.
pub struct Pictures {
    pub decision: Arc<RgbImage>,
    pub depth: Option<Arc<Plane>>,
    pub depth_convention: DepthConvention,
    pub gradient_unsafe: Option<Arc<Mask>>,
    pub detector_unsafe: Option<Arc<Mask>>,
    pub refined_unsafe: Option<Arc<Mask>>,
    pub initial_unsafe: Arc<Mask>,
    pub final_unsafe: Arc<Mask>,
    pub final_overlay: Arc<RgbImage>,
    pub candidates_overlay: Arc<RgbImage>,
    pub zones: Vec<RankedZone>,
}

/// One picture before encoding.
enum Picture {
    Gray(GrayImage),
    Rgb(RgbImage),
    Drawn(Arc<RgbImage>),
}

impl Pictures {
    /// Draws every picture, then encodes them on every core. Blocking: call on a CPU worker.
    pub fn render(self) -> Vec<Artifact> {
        let mut pictures: Vec<(&'static str, Picture)> = Vec::new();
        let masks = [
            ("safety_map", Some(&self.final_unsafe)),
            ("gradient_mask", self.gradient_unsafe.as_ref()),
            ("detector_mask", self.detector_unsafe.as_ref()),
            ("detector_mask_refined", self.refined_unsafe.as_ref()),
        ];
        for (name, mask) in masks {
            if let Some(mask) = mask {
                pictures.push((name, Picture::Gray(render::mask_image(mask))));
            }
        }
        if let Some(d) = &self.depth {
            pictures.push(("depth", Picture::Gray(depth::depth_view(d, self.depth_convention))));
        }
        // Without a refinement the first overlay is the final one: drawn and encoded once.
        let initial_is_final = self.initial_unsafe == self.final_unsafe;
        let initial_at = pictures.len();
        if !initial_is_final {
            let initial_overlay = render::safety_overlay(&self.decision, &self.initial_unsafe);
            pictures.push(("overlay_initial", Picture::Rgb(initial_overlay)));
        }
        if self.zones.is_empty() {
            pictures.push(("no_candidate_overlay", Picture::Drawn(self.final_overlay.clone())));
        } else {
            pictures.push((
                "ranked_overlay",
                Picture::Rgb(render::ranked_overlay(&self.final_overlay, &self.zones)),
            ));
        }
        pictures.push(("overlay", Picture::Drawn(self.final_overlay)));
        pictures.push(("candidates_overlay", Picture::Drawn(self.candidates_overlay)));
        let mut artifacts = parallel_map(&pictures, |(name, picture)| Artifact {
            name,
            png: match picture {
                Picture::Gray(gray) => render::encode_png(gray),
                Picture::Rgb(rgb) => render::encode_png(rgb),
                Picture::Drawn(rgb) => render::encode_png(rgb.as_ref()),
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
    use crate::runner::ARTIFACT_NAMES;

    #[test]
    fn every_picture_a_run_makes_has_a_known_name() {
        let mut mask = Mask::empty(40, 30);
        mask.fill_box(0.0, 0.0, 10.0, 10.0);
        let mask = Arc::new(mask);
        let pictures = Pictures {
            decision: Arc::new(RgbImage::new(40, 30)),
            depth: Some(Arc::new(Plane::filled(40, 30, 0.5))),
            depth_convention: Default::default(),
            gradient_unsafe: Some(mask.clone()),
            detector_unsafe: Some(mask.clone()),
            refined_unsafe: Some(mask.clone()),
            initial_unsafe: mask.clone(),
            final_unsafe: mask.clone(),
            final_overlay: Arc::new(RgbImage::new(40, 30)),
            candidates_overlay: Arc::new(RgbImage::new(40, 30)),
            zones: Vec::new(),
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
            gradient_unsafe: Some(hazards.clone()),
            detector_unsafe: None,
            refined_unsafe: None,
            initial_unsafe: Arc::new(initial),
            final_unsafe: hazards.clone(),
            final_overlay: Arc::new(render::safety_overlay(&decision, &hazards)),
            candidates_overlay: Arc::new(RgbImage::new(40, 30)),
            zones: Vec::new(),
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
            render::encode_png(&render::safety_overlay(&decision, &before))
        );
        assert_ne!(png(&changed, "overlay_initial"), png(&changed, "overlay"));
        assert_eq!(
            names(&unchanged),
            names(&changed),
            "the same pictures in the same order"
        );
    }
}
