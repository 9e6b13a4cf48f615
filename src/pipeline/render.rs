//! Pictures of each stage, as the VLM and the user see them.

use image::{GrayImage, RgbImage};

use super::candidates::Candidate;
use super::ranking::RankedZone;
use super::Mask;

/// A mask as an 8-bit picture: 255 where set, 0 elsewhere.
pub fn mask_image(mask: &Mask) -> GrayImage {
    let _ = mask;
    todo!("pipeline helper")
}

/// The frame with safe pixels tinted green and unsafe ones red, translucent.
pub fn safety_overlay(frame: &RgbImage, unsafe_mask: &Mask) -> RgbImage {
    let _ = (frame, unsafe_mask);
    todo!("pipeline helper")
}

/// The overlay with every candidate circle drawn and numbered by its index.
pub fn candidates_overlay(overlay: &RgbImage, candidates: &[Candidate]) -> RgbImage {
    let _ = (overlay, candidates);
    todo!("pipeline helper")
}

/// The overlay with the ranked zones in distinct colours, labelled 1..n.
pub fn ranked_overlay(overlay: &RgbImage, zones: &[RankedZone]) -> RgbImage {
    let _ = (overlay, zones);
    todo!("pipeline helper")
}

/// PNG bytes of an 8-bit gray or RGB picture.
pub fn encode_png<P, C>(picture: &image::ImageBuffer<P, C>) -> Vec<u8>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    let _ = picture;
    todo!("pipeline helper")
}
