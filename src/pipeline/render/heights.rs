//! The height map for people: height above the ground in colour over a
//! dimmed frame, with its scale, the zones and the pad.

use image::{Rgb, RgbImage};

use super::people::height_overlay;
use crate::pipeline::options::ElevationParams;
use crate::pipeline::ranking::RankedZone;
use crate::pipeline::result::PadVerdict;
use crate::pipeline::Plane;

/// Where there is no height: at and above the horizon, or no depth reading.
const NO_HEIGHT: Rgb<u8> = Rgb([20, 20, 20]);
const BELOW: Rgb<u8> = Rgb([40, 90, 230]);
const GROUND: Rgb<u8> = Rgb([70, 160, 90]);
/// Heights from the hazard threshold up to [`TOP_M`] run from yellow through orange to red.
const LOW: Rgb<u8> = Rgb([250, 220, 40]);
const HIGH: Rgb<u8> = Rgb([220, 30, 30]);
const TOP_M: f32 = 2.0;
/// Share of the colour over the dimmed frame, out of 256.
const COLOUR_WEIGHT: u32 = 190;

fn mix(a: Rgb<u8>, b: Rgb<u8>, t: f32) -> Rgb<u8> {
    let t = t.clamp(0.0, 1.0);
    Rgb(std::array::from_fn(|i| {
        (a[i] as f32 + (b[i] as f32 - a[i] as f32) * t).round() as u8
    }))
}

fn colour(h: f32, params: &ElevationParams) -> Rgb<u8> {
    let (high, deep) = (params.max_height_m as f32, params.max_depth_m as f32);
    if h.is_nan() {
        NO_HEIGHT
    } else if h < -deep {
        BELOW
    } else if h <= high {
        GROUND
    } else {
        mix(LOW, HIGH, (h - high) / (TOP_M - high).max(1e-3))
    }
}

/// The `height_map` picture: `heights` (metres, NaN where none) over the
/// dimmed `frame`, with the scale as legend, the zones and the pad.
pub fn height_picture(
    frame: &RgbImage,
    heights: &Plane,
    params: &ElevationParams,
    zones: &[RankedZone],
    pad: &PadVerdict,
    caption: &str,
) -> RgbImage {
    let mut coloured = RgbImage::new(frame.width(), frame.height());
    for ((out, seen), &h) in coloured.pixels_mut().zip(frame.pixels()).zip(&heights.data) {
        let c = colour(h, params);
        let grey = (seen[0] as u32 * 77 + seen[1] as u32 * 150 + seen[2] as u32 * 29) >> 8;
        *out = Rgb(std::array::from_fn(|i| {
            ((c[i] as u32 * COLOUR_WEIGHT + grey / 2 * (256 - COLOUR_WEIGHT)) >> 8) as u8
        }));
    }
    let scale = [
        (HIGH, format!("{TOP_M:.0} m and higher")),
        (
            mix(LOW, HIGH, 0.5),
            format!("{:.1} m", (params.max_height_m as f32 + TOP_M) / 2.0),
        ),
        (LOW, format!("over {:.2} m: raised", params.max_height_m)),
        (
            GROUND,
            format!("ground (-{:.2} to {:.2} m)", params.max_depth_m, params.max_height_m),
        ),
        (BELOW, format!("under -{:.2} m: sunken", params.max_depth_m)),
        (NO_HEIGHT, "no height (sky, no reading)".to_string()),
    ];
    height_overlay(&coloured, &scale, zones, pad, caption)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::result::PadSource;

    #[test]
    fn heights_take_the_colours_of_their_band() {
        let params = ElevationParams::default();
        assert_eq!(colour(0.0, &params), GROUND);
        assert_eq!(colour(-0.5, &params), BELOW);
        assert_eq!(colour(f32::NAN, &params), NO_HEIGHT);
        assert_eq!(colour(5.0, &params), HIGH);
        assert_eq!(colour(0.100_001, &params), LOW);
    }

    #[test]
    fn the_picture_has_the_frames_size_and_shows_a_raised_box_apart_from_the_ground() {
        let frame = RgbImage::from_pixel(400, 300, Rgb([120, 120, 120]));
        let mut heights = Plane::filled(400, 300, 0.0);
        for y in 100..200 {
            for x in 150..250 {
                heights.data[y * 400 + x] = 1.0;
            }
        }
        let pad = PadVerdict {
            safe: None,
            source: PadSource::Unknown,
            bbox: None,
            confidence: None,
            ground: None,
        };
        let picture = height_picture(
            &frame,
            &heights,
            &ElevationParams::default(),
            &[],
            &pad,
            "method geometry",
        );
        assert_eq!(picture.dimensions(), (400, 300));
        let (raised, ground) = (picture.get_pixel(200, 150), picture.get_pixel(200, 250));
        assert!(raised[0] > ground[0] && ground[1] > ground[0], "{raised:?} {ground:?}");
    }
}
