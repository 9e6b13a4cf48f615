//! YOLOX's input: a region of the frame resized keeping its aspect, placed
//! at the top-left of the input, the rest grey (114); BGR, raw 0-255, NCHW.

use image::RgbImage;

/// The grey of the input outside the resized frame.
pub const PAD_VALUE: f32 = 114.0;

/// A rectangle of the frame in whole pixels (a tile, or the whole frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Region {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

impl Region {
    pub fn whole(frame: &RgbImage) -> Self {
        Self {
            x: 0,
            y: 0,
            width: frame.width(),
            height: frame.height(),
        }
    }
}

/// The input tensor of one region and how its pixels map back to the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Letterboxed {
    /// `[1, 3, height, width]`, channels B, G, R.
    pub tensor: Vec<f32>,
    /// Input pixels per frame pixel: `min(input_w / region_w, input_h / region_h)`.
    pub scale: f64,
    pub region: Region,
}

impl Letterboxed {
    /// A point of the input in frame pixels.
    pub fn to_frame(&self, x: f64, y: f64) -> (f64, f64) {
        (
            x / self.scale + self.region.x as f64,
            y / self.scale + self.region.y as f64,
        )
    }
}

/// One axis of the resize: for each output pixel the two source pixels and the weight
/// of the second. Pixel centres are aligned (`(i + 0.5) · s − 0.5`, clamped to the
/// source), as OpenCV's bilinear resize does.
fn taps(output: u32, source: u32) -> Vec<(usize, usize, f64)> {
    let step = source as f64 / output as f64;
    let last = (source - 1) as f64;
    (0..output)
        .map(|i| {
            let s = ((i as f64 + 0.5) * step - 0.5).clamp(0.0, last);
            let s0 = s.floor();
            let i0 = s0 as usize;
            (i0, (i0 + 1).min(source as usize - 1), s - s0)
        })
        .collect()
}

/// `region` of `frame` letterboxed into an input of `input = (width, height)`: scaled by
/// `r = min(input_w / w, input_h / h)` to `⌊w·r⌋ × ⌊h·r⌋` (at least 1) with bilinear
/// weights computed in `f64`, each value then rounded to `f32`.
pub fn letterbox(frame: &RgbImage, region: Region, input: (u32, u32)) -> Letterboxed {
    let (iw, ih) = (input.0 as usize, input.1 as usize);
    let (rw, rh) = (region.width.max(1), region.height.max(1));
    let scale = (input.0 as f64 / rw as f64).min(input.1 as f64 / rh as f64);
    let nw = ((rw as f64 * scale).floor() as u32).clamp(1, input.0);
    let nh = ((rh as f64 * scale).floor() as u32).clamp(1, input.1);
    let xs = taps(nw, rw);
    let ys = taps(nh, rh);
    let plane = iw * ih;
    let mut tensor = vec![PAD_VALUE; 3 * plane];
    let stride = frame.width() as usize * 3;
    let raw = frame.as_raw();
    let (ox, oy) = (region.x as usize, region.y as usize);
    for (row, &(y0, y1, fy)) in ys.iter().enumerate() {
        let line0 = &raw[(oy + y0) * stride..(oy + y0 + 1) * stride];
        let line1 = &raw[(oy + y1) * stride..(oy + y1 + 1) * stride];
        for (col, &(x0, x1, fx)) in xs.iter().enumerate() {
            let (a, b) = ((ox + x0) * 3, (ox + x1) * 3);
            for channel in 0..3 {
                let value = |line: &[u8], at: usize| line[at + channel] as f64;
                let top = value(line0, a) + (value(line0, b) - value(line0, a)) * fx;
                let bottom = value(line1, a) + (value(line1, b) - value(line1, a)) * fx;
                // RGB in, BGR out.
                tensor[(2 - channel) * plane + row * iw + col] = (top + (bottom - top) * fy) as f32;
            }
        }
    }
    Letterboxed { tensor, scale, region }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(tensor: &[f32], input: (usize, usize), channel: usize, x: usize, y: usize) -> f32 {
        tensor[channel * input.0 * input.1 + y * input.0 + x]
    }

    #[test]
    fn a_region_that_fits_is_copied_as_bgr_at_the_top_left_and_the_rest_is_grey() {
        let frame = RgbImage::from_fn(4, 2, |x, y| image::Rgb([x as u8 * 10, y as u8 * 20, 200]));
        let boxed = letterbox(&frame, Region::whole(&frame), (4, 4));
        assert_eq!(boxed.scale, 1.0);
        for (x, y) in [(0, 0), (3, 1), (2, 0)] {
            assert_eq!(at(&boxed.tensor, (4, 4), 2, x, y), x as f32 * 10.0, "R → channel 2");
            assert_eq!(at(&boxed.tensor, (4, 4), 1, x, y), y as f32 * 20.0);
            assert_eq!(at(&boxed.tensor, (4, 4), 0, x, y), 200.0, "B → channel 0");
        }
        assert!((0..3).all(|c| at(&boxed.tensor, (4, 4), c, 1, 3) == PAD_VALUE));
    }

    #[test]
    fn enlarging_interpolates_between_pixel_centres() {
        let frame = RgbImage::from_fn(4, 2, |x, _| image::Rgb([x as u8 * 10, 0, 0]));
        let boxed = letterbox(&frame, Region::whole(&frame), (8, 4));
        assert_eq!(boxed.scale, 2.0);
        // Input pixel 1 sits at source x = 1.5 · 0.5 − 0.5 = 0.25; pixel 0 is clamped to 0.
        assert_eq!(at(&boxed.tensor, (8, 4), 2, 0, 0), 0.0);
        assert_eq!(at(&boxed.tensor, (8, 4), 2, 1, 0), 2.5);
        assert_eq!(at(&boxed.tensor, (8, 4), 2, 7, 3), 30.0);
    }

    #[test]
    fn a_region_of_the_frame_is_read_from_its_offset_and_maps_back() {
        let frame = RgbImage::from_fn(10, 10, |x, y| image::Rgb([x as u8, y as u8, 0]));
        let region = Region {
            x: 6,
            y: 2,
            width: 4,
            height: 4,
        };
        let boxed = letterbox(&frame, region, (4, 4));
        assert_eq!(at(&boxed.tensor, (4, 4), 2, 0, 0), 6.0);
        assert_eq!(at(&boxed.tensor, (4, 4), 1, 3, 3), 5.0);
        assert_eq!(boxed.to_frame(1.0, 2.0), (7.0, 4.0));
    }

    #[test]
    fn a_wide_frame_is_shrunk_keeping_its_aspect() {
        let frame = RgbImage::from_pixel(1920, 1080, image::Rgb([7, 8, 9]));
        let boxed = letterbox(&frame, Region::whole(&frame), (416, 416));
        assert!((boxed.scale - 416.0 / 1920.0).abs() < 1e-12);
        // ⌊1080 · 416/1920⌋ = 234 rows of frame, then grey.
        assert_eq!(at(&boxed.tensor, (416, 416), 0, 415, 233), 9.0);
        assert_eq!(at(&boxed.tensor, (416, 416), 0, 0, 234), PAD_VALUE);
        assert_eq!(boxed.to_frame(208.0, 117.0), (960.0, 540.0));
    }
}
