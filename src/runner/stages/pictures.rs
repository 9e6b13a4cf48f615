//! The pictures of a run: the masks, the depth view and the overlays.
//!
//! A run draws at its end only what is asked for (`--eager-artifacts`; every
//! picture for `seesay run` and the evaluator), the masks (tiny, and what
//! the other pictures are drawn from) and what could not be drawn later (the
//! depth view of a model's depth, which is not stored). For the rest it keeps
//! a recipe ([`PictureRecipe`]: the zones, the pad, the candidates, the
//! caption, the ground); a picture is drawn from the recipe, the masks and
//! the decision frame and depth map as posted when it is first fetched.
//!
//! The overlays for people (`overlay_initial`, `overlay`, `ranked_overlay`,
//! `no_candidate_overlay`: hazards washed red, a legend, the caption, the
//! zones' key and the pad's verdict), `motion` (what moved over the batch, where
//! motion was looked for) and `candidates_overlay` (every feasible circle numbered
//! on the paper's green/red overlay, as agent 2 sees it).

use std::collections::BTreeMap;
use std::sync::{Arc, OnceLock};

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::pipeline::camera::Camera;
use crate::pipeline::candidates::Candidate;
use crate::pipeline::decode::{decode_depth, decode_frame, decode_mask, DecodeLimits};
use crate::pipeline::elevation::Ground;
use crate::pipeline::motion::Track;
use crate::pipeline::options::{DepthConvention, ElevationParams};
use crate::pipeline::parallel::parallel_map;
use crate::pipeline::ranking::RankedZone;
use crate::pipeline::result::PadVerdict;
use crate::pipeline::{depth, render, Mask, PipelineError, Plane};
use crate::runner::stages::elevation::HeightSource;
use crate::runner::Artifact;

/// The depth view's source.
pub struct DepthPicture {
    /// The decision frame's depth, normalised.
    pub normalized: Arc<Plane>,
    /// True when it is the client's depth map (drawn again from the posted file);
    /// false for a model's, which is drawn at the run's end.
    pub posted: bool,
}

/// Everything the pictures of a run are drawn from.
pub struct Pictures {
    /// The decision frame, when the run decoded it (else the pictures over it are drawn
    /// when fetched, from the stored frame).
    pub decision: Option<Arc<RgbImage>>,
    pub depth: Option<DepthPicture>,
    pub depth_convention: DepthConvention,
    /// What heights above the ground are measured from (with a camera and a trusted ground fit).
    pub heights: Option<HeightSource>,
    pub gradient_unsafe: Option<Arc<Mask>>,
    pub detector_unsafe: Option<Arc<Mask>>,
    pub refined_unsafe: Option<Arc<Mask>>,
    pub initial_unsafe: Arc<Mask>,
    pub final_unsafe: Arc<Mask>,
    /// The feasible candidates, numbered on `candidates_overlay`.
    pub candidates: Vec<Candidate>,
    pub zones: Vec<RankedZone>,
    /// One line naming the method and what it could not see, e.g. "method gradient · not checked: people, vehicles, objects (no detector)".
    pub caption: String,
    /// The pad verdict, drawn on `ranked_overlay` and `no_candidate_overlay`.
    pub pad: PadVerdict,
    /// What moved over the batch, drawn on `motion`; None: motion was not looked for.
    pub tracks: Option<Vec<Track>>,
}

/// The pictures that are masks, with the mask each shows: always drawn at the
/// run's end, since the others are drawn from them.
const MASK_PICTURES: [&str; 4] = ["safety_map", "gradient_mask", "detector_mask", "detector_mask_refined"];

/// Whether picture `name` is drawn over the decision frame (all but the masks and the depth view).
pub fn drawn_over_the_frame(name: &str) -> bool {
    !MASK_PICTURES.contains(&name) && name != "depth"
}

/// The file holding the initial hazards when they differ from the final ones.
pub const INITIAL_MASK_FILE: &str = "initial_unsafe.png";

/// The file holding a run's [`PictureRecipe`].
pub const RECIPE_FILE: &str = "pictures.json";

/// What a run stores to draw its pictures later: everything but the images.
#[derive(Debug, Serialize, Deserialize)]
pub struct PictureRecipe {
    pub caption: String,
    pub zones: Vec<RankedZone>,
    pub pad: PadVerdict,
    pub candidates: Vec<Candidate>,
    pub depth_convention: DepthConvention,
    /// Whether the depth view is drawn from the posted depth map.
    pub depth_posted: bool,
    pub heights: Option<StoredHeights>,
    /// Whether `overlay_initial` has hazards of its own ([`INITIAL_MASK_FILE`]);
    /// else they are the final ones.
    pub initial_differs: bool,
    /// The tracks `motion` draws (absent from runs stored before it, and without motion).
    #[serde(default)]
    pub tracks: Option<Vec<Track>>,
}

/// The ground the `height_map` picture measures from the posted depth map.
#[derive(Debug, Serialize, Deserialize)]
pub struct StoredHeights {
    pub camera: Camera,
    pub ground: Ground,
    pub params: ElevationParams,
}

/// The images a stored recipe draws from, as stored.
pub struct StoredImages<'a> {
    pub decision_frame: &'a [u8],
    pub decision_depth: Option<&'a [u8]>,
    /// The stored hazards by file (`safety_map.png`, and [`INITIAL_MASK_FILE`] when the run has it).
    pub masks: &'a BTreeMap<String, Vec<u8>>,
}

impl Pictures {
    /// The names of this run's pictures, in the order a run lists them.
    pub fn names(&self) -> Vec<&'static str> {
        let mut names = vec!["safety_map"];
        let optional = [
            ("gradient_mask", self.gradient_unsafe.is_some()),
            ("detector_mask", self.detector_unsafe.is_some()),
            ("detector_mask_refined", self.refined_unsafe.is_some()),
            ("depth", self.depth.is_some()),
            ("height_map", self.heights.is_some()),
            ("overlay_initial", true),
        ];
        names.extend(optional.iter().filter(|(_, has)| *has).map(|(name, _)| *name));
        names.push(if self.zones.is_empty() {
            "no_candidate_overlay"
        } else {
            "ranked_overlay"
        });
        names.push("overlay");
        if self.tracks.is_some() {
            names.push("motion");
        }
        names.push("candidates_overlay");
        names
    }

    /// Whether `name` must be drawn at the run's end: a mask, or drawn from what is not stored.
    fn drawn_at_the_end(&self, name: &str) -> bool {
        let posted = self.depth.as_ref().is_none_or(|d| d.posted);
        MASK_PICTURES.contains(&name) || (!posted && matches!(name, "depth" | "height_map"))
    }

    /// Draws the pictures that are `eager` (and those that must be drawn now), on every core.
    /// Blocking: call on a CPU worker.
    pub fn render(&self, eager: impl Fn(&str) -> bool) -> Vec<Artifact> {
        let names: Vec<&'static str> = self
            .names()
            .into_iter()
            .filter(|name| eager(name) || self.drawn_at_the_end(name))
            .collect();
        // The same picture of the same mask is encoded once (e.g. the gradient hazards
        // are the final ones when nothing else looked).
        let wash = OnceLock::new();
        let mut drawn: Vec<Option<Vec<u8>>> = vec![None; names.len()];
        let firsts: Vec<usize> = (0..names.len())
            .filter(|&i| (0..i).all(|j| !self.same_picture(names[i], names[j])))
            .collect();
        let encoded = parallel_map(&firsts, |&i| self.draw_with(names[i], &wash));
        for (&i, png) in firsts.iter().zip(encoded) {
            drawn[i] = png;
        }
        for i in 0..names.len() {
            if drawn[i].is_none() {
                let first = (0..i).find(|&j| self.same_picture(names[i], names[j]));
                drawn[i] = first.and_then(|j| drawn[j].clone());
            }
        }
        names
            .into_iter()
            .zip(drawn)
            .filter_map(|(name, png)| Some(Artifact { name, png: png? }))
            .collect()
    }

    /// Whether pictures `a` and `b` are the same bytes.
    fn same_picture(&self, a: &str, b: &str) -> bool {
        if a == b {
            return true;
        }
        match (self.mask_of(a), self.mask_of(b)) {
            (Some(x), Some(y)) => x == y,
            _ => {
                let overlays = ["overlay_initial", "overlay"];
                overlays.contains(&a) && overlays.contains(&b) && self.initial_unsafe == self.final_unsafe
            }
        }
    }

    fn mask_of(&self, name: &str) -> Option<&Mask> {
        match name {
            "safety_map" => Some(&self.final_unsafe),
            "gradient_mask" => self.gradient_unsafe.as_deref(),
            "detector_mask" => self.detector_unsafe.as_deref(),
            "detector_mask_refined" => self.refined_unsafe.as_deref(),
            _ => None,
        }
    }

    /// Draws and encodes picture `name` (one of [`Pictures::names`]); None when what
    /// it is drawn from is missing.
    pub fn draw(&self, name: &str) -> Option<Vec<u8>> {
        self.draw_with(name, &OnceLock::new())
    }

    /// [`Pictures::draw`], with the final hazards washed over the frame once for every overlay.
    fn draw_with(&self, name: &str, wash: &OnceLock<RgbImage>) -> Option<Vec<u8>> {
        let caption = self.caption.as_str();
        let frame = || self.decision.as_deref();
        let wash = || frame().map(|frame| wash.get_or_init(|| render::hazard_wash(frame, &self.final_unsafe)));
        Some(match name {
            "depth" => {
                let d = self.depth.as_ref()?;
                render::encode_png(&depth::depth_view(&d.normalized, self.depth_convention))
            }
            "height_map" => {
                let source = self.heights.as_ref()?;
                render::encode_png(&render::height_picture(
                    frame()?,
                    &source.heights(),
                    &source.params,
                    &self.zones,
                    &self.pad,
                    caption,
                ))
            }
            "overlay_initial" if self.initial_unsafe != self.final_unsafe => render::encode_png(
                &render::hazard_overlay(&render::hazard_wash(frame()?, &self.initial_unsafe), caption),
            ),
            "overlay_initial" | "overlay" => render::encode_png(&render::hazard_overlay(wash()?, caption)),
            "ranked_overlay" => render::encode_png(&render::ranked_overlay(wash()?, &self.zones, &self.pad, caption)),
            "motion" => render::encode_png(&render::motion_picture(wash()?, self.tracks.as_ref()?, caption)),
            "no_candidate_overlay" => render::encode_png(&render::no_candidate_overlay(wash()?, &self.pad, caption)),
            "candidates_overlay" => render::encode_png(&render::candidates_overlay(
                &render::safety_overlay(frame()?, &self.final_unsafe),
                &self.candidates,
            )),
            mask if MASK_PICTURES.contains(&mask) => render::encode_png(&render::mask_image(self.mask_of(mask)?)),
            _ => return None,
        })
    }

    /// What is stored to draw the pictures later: the recipe, and the initial
    /// hazards when the overlay of them has its own.
    pub fn recipe_files(&self) -> Vec<(&'static str, Vec<u8>)> {
        let initial_differs = self.initial_unsafe != self.final_unsafe;
        let recipe = PictureRecipe {
            caption: self.caption.clone(),
            zones: self.zones.clone(),
            pad: self.pad.clone(),
            candidates: self.candidates.clone(),
            depth_convention: self.depth_convention,
            depth_posted: self.depth.as_ref().is_some_and(|d| d.posted),
            heights: self.heights.as_ref().map(|h| StoredHeights {
                camera: h.camera.clone(),
                ground: h.ground.clone(),
                params: h.params.clone(),
            }),
            initial_differs,
            tracks: self.tracks.clone(),
        };
        let mut files = vec![(
            RECIPE_FILE,
            serde_json::to_vec(&recipe).expect("a recipe is plain data"),
        )];
        if initial_differs {
            files.push((
                INITIAL_MASK_FILE,
                render::encode_png(&render::mask_image(&self.initial_unsafe)),
            ));
        }
        files
    }
}

/// Why a picture cannot be drawn from what its run stored.
#[derive(Debug, thiserror::Error)]
pub enum PictureError {
    /// The frame or depth map as the client posted it does not decode: a run that did
    /// not look at an image checked only its header when it was accepted.
    #[error("{0}")]
    Posted(PipelineError),
    /// What the run stored itself (its masks) is missing or broken.
    #[error("{0}")]
    Stored(PipelineError),
}

impl PictureRecipe {
    /// What picture `name` of a run is drawn from, out of its recipe and stored
    /// images: only what that picture shows is decoded (the decision frame for the
    /// pictures over it, the depth map for the depth pictures, the initial hazards for
    /// their overlay).
    pub fn load(self, images: StoredImages<'_>, limits: DecodeLimits, name: &str) -> Result<Pictures, PictureError> {
        let depth_picture = matches!(name, "depth" | "height_map");
        let mask = |file: &str| -> Result<Option<Arc<Mask>>, PipelineError> {
            images
                .masks
                .get(file)
                .map(|png| decode_mask(png, file, limits).map(Arc::new))
                .transpose()
        };
        let missing = |what: &str| PipelineError::Undecodable {
            what: what.into(),
            reason: "it is missing".into(),
        };
        let final_unsafe = mask("safety_map.png")
            .and_then(|m| m.ok_or_else(|| missing("the stored safety map")))
            .map_err(PictureError::Stored)?;
        let initial_unsafe = if self.initial_differs && name == "overlay_initial" {
            mask(INITIAL_MASK_FILE)
                .and_then(|m| m.ok_or_else(|| missing("the stored initial hazards")))
                .map_err(PictureError::Stored)?
        } else {
            final_unsafe.clone()
        };
        let decision = drawn_over_the_frame(name)
            .then(|| decode_frame(images.decision_frame, "the posted decision frame", limits).map(Arc::new))
            .transpose()
            .map_err(PictureError::Posted)?;
        let raw = match (self.depth_posted, images.decision_depth) {
            (true, Some(bytes)) if depth_picture => Some(Arc::new(
                decode_depth(bytes, "the posted depth map", limits).map_err(PictureError::Posted)?,
            )),
            _ => None,
        };
        let depth = raw.as_ref().map(|raw| DepthPicture {
            normalized: Arc::new(depth::normalize(raw)),
            posted: true,
        });
        let heights = match (self.heights, &raw) {
            (Some(h), Some(raw)) => Some(HeightSource {
                raw: raw.clone(),
                camera: h.camera,
                ground: h.ground,
                params: h.params,
            }),
            _ => None,
        };
        Ok(Pictures {
            decision,
            depth,
            depth_convention: self.depth_convention,
            heights,
            // Drawn at the run's end, never again.
            gradient_unsafe: None,
            detector_unsafe: None,
            refined_unsafe: None,
            initial_unsafe,
            final_unsafe,
            candidates: self.candidates,
            zones: self.zones,
            caption: self.caption,
            pad: self.pad,
            tracks: self.tracks,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::result::PadSource;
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

    fn png_of(image: &RgbImage) -> Vec<u8> {
        render::encode_png(image)
    }

    /// A 160×90 run: a frame with texture, client depth, hazards from the gradient step
    /// and a detector, one zone; the initial hazards differ from the final ones when `refined`.
    fn pictures(refined: bool) -> (Pictures, Vec<u8>, Vec<u8>) {
        let (w, h) = (160u32, 90u32);
        let frame = RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x * 3) as u8, (y * 5) as u8, ((x + y) * 7) as u8])
        });
        let raw = Plane::from_vec(
            w as usize,
            h as usize,
            (0..w * h).map(|i| 1000.0 + (i % w) as f32 * 3.0).collect(),
        );
        let depth_png = render::encode_png(&image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(
            w,
            h,
            |x, y| image::Luma([raw.data[(y * w + x) as usize] as u16]),
        ));
        let mut gradient = Mask::empty(w as usize, h as usize);
        gradient.fill_box(100.0, 10.0, 150.0, 60.0);
        let mut detector = Mask::empty(w as usize, h as usize);
        detector.fill_box(5.0, 5.0, 30.0, 30.0);
        let initial = Arc::new(gradient.or(&detector));
        let final_unsafe = if refined {
            let mut more = (*initial).clone();
            more.fill_box(40.0, 60.0, 70.0, 85.0);
            Arc::new(more)
        } else {
            initial.clone()
        };
        let zone = RankedZone {
            rank: 1,
            index: 3,
            cx: 60.0,
            cy: 40.0,
            r: 12.0,
            safe_ratio: 1.0,
            reason: String::new(),
            source: crate::pipeline::ranking::ZoneSource::Heuristic,
            ground: None,
        };
        let candidate = Candidate {
            index: 3,
            cx: 60.0,
            cy: 40.0,
            r: 12.0,
            safe_ratio: 1.0,
            area_px: 441,
            ground: None,
        };
        let pictures = Pictures {
            decision: Some(Arc::new(frame.clone())),
            depth: Some(DepthPicture {
                normalized: Arc::new(depth::normalize(&raw)),
                posted: true,
            }),
            depth_convention: DepthConvention::LargerIsFarther,
            heights: None,
            gradient_unsafe: Some(Arc::new(gradient)),
            detector_unsafe: Some(Arc::new(detector)),
            refined_unsafe: None,
            initial_unsafe: initial,
            final_unsafe,
            candidates: vec![candidate],
            zones: vec![zone],
            caption: "method detector+gradient".into(),
            pad: unjudged(),
            tracks: None,
        };
        (pictures, png_of(&frame), depth_png)
    }

    /// The stored files of a run drawn with nothing eager, as the store keeps them.
    fn stored(pictures: &Pictures) -> (PictureRecipe, BTreeMap<String, Vec<u8>>) {
        let mut files: BTreeMap<String, Vec<u8>> = pictures
            .render(|_| false)
            .into_iter()
            .map(|a| (format!("{}.png", a.name), a.png))
            .collect();
        let mut recipe = None;
        for (name, bytes) in pictures.recipe_files() {
            if name == RECIPE_FILE {
                recipe = Some(serde_json::from_slice(&bytes).unwrap());
            } else {
                files.insert(name.to_string(), bytes);
            }
        }
        (recipe.expect("a recipe is stored"), files)
    }

    #[test]
    fn every_picture_a_run_makes_has_a_known_name() {
        let (pictures, _, _) = pictures(true);
        for name in pictures.names() {
            assert!(ARTIFACT_NAMES.contains(&name), "{name}");
        }
        let all: Vec<&str> = pictures.render(|_| true).iter().map(|a| a.name).collect();
        assert_eq!(
            all,
            pictures.names(),
            "every picture drawn when all are eager, in order"
        );
    }

    #[test]
    fn a_run_draws_only_the_masks_and_what_is_eager() {
        let (pictures, _, _) = pictures(false);
        let drawn: Vec<&str> = pictures
            .render(|name| name == "overlay")
            .iter()
            .map(|a| a.name)
            .collect();
        assert_eq!(drawn, vec!["safety_map", "gradient_mask", "detector_mask", "overlay"]);
        // A model's depth is not stored: its picture is drawn at the end.
        let mut modelled = pictures;
        modelled.depth.as_mut().unwrap().posted = false;
        let drawn: Vec<&str> = modelled.render(|_| false).iter().map(|a| a.name).collect();
        assert!(drawn.contains(&"depth"), "{drawn:?}");
    }

    #[test]
    fn pictures_drawn_later_from_what_was_stored_are_the_pictures_of_the_run() {
        for refined in [false, true] {
            let (pictures, frame, depth_png) = pictures(refined);
            let at_the_end: BTreeMap<&str, Vec<u8>> =
                pictures.render(|_| true).into_iter().map(|a| (a.name, a.png)).collect();
            let (recipe, masks) = stored(&pictures);
            assert_eq!(masks.contains_key(INITIAL_MASK_FILE), refined);
            let recipe_json = serde_json::to_vec(&recipe).unwrap();
            for name in pictures.names() {
                if MASK_PICTURES.contains(&name) {
                    assert_eq!(
                        masks[&format!("{name}.png")],
                        at_the_end[name],
                        "{name} is stored at the end"
                    );
                    continue;
                }
                let recipe: PictureRecipe = serde_json::from_slice(&recipe_json).unwrap();
                let images = StoredImages {
                    decision_frame: &frame,
                    decision_depth: Some(&depth_png),
                    masks: &masks,
                };
                let later = recipe.load(images, DecodeLimits::default(), name).unwrap().draw(name);
                assert_eq!(later.as_ref(), Some(&at_the_end[name]), "{name} (refined: {refined})");
            }
            assert_eq!(
                at_the_end["overlay_initial"] == at_the_end["overlay"],
                !refined,
                "the first overlay shows the initial hazards"
            );
        }
    }

    #[test]
    fn the_candidates_are_drawn_as_agent_2_sees_them() {
        let (pictures, _, _) = pictures(false);
        let seen = render::candidates_overlay(
            &render::safety_overlay(pictures.decision.as_ref().unwrap(), &pictures.final_unsafe),
            &pictures.candidates,
        );
        assert_eq!(pictures.draw("candidates_overlay").unwrap(), png_of(&seen));
        assert_eq!(pictures.draw("no_such_picture"), None);
    }
}
