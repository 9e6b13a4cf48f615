//! A smooth distortion of a batch's depth, as a monocular depth model bends the
//! ground: the true z-depth times `1 + amplitude·f(u, v)`, `f` white noise on a
//! 40-pixel grid, upsampled, Gaussian-blurred by `sigma_px` and scaled to
//! `|f| ≤ 1`: a few gentle bumps across the frame, beyond any low-order surface.

use image::{ImageBuffer, Luma};

use super::{SplitMix64, SyntheticBatch};
use crate::pipeline::options::DepthConvention;

/// Pixels between the noise's grid points.
const GRID_PX: usize = 40;
/// Relative depth is written back into this range, as the generator writes it.
const RELATIVE_MAX: f64 = 60_000.0;

/// `--depth-distortion AMPLITUDE[:SIGMA_PX]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthDistortion {
    /// The largest relative change of the z-depth, e.g. 0.1 for ±10%.
    pub amplitude: f64,
    /// The blur's standard deviation in pixels; default 200 at 1280 wide, in proportion.
    pub sigma_px: Option<f64>,
}

impl std::str::FromStr for DepthDistortion {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        let (amplitude, sigma) = match text.split_once(':') {
            Some((a, s)) => (a, Some(s)),
            None => (text, None),
        };
        let amplitude: f64 = amplitude
            .trim()
            .parse()
            .ok()
            .filter(|a: &f64| (0.0..0.9).contains(a))
            .ok_or_else(|| format!("the amplitude must be a number in [0, 0.9), got {amplitude:?}"))?;
        let sigma_px = match sigma {
            Some(s) => Some(
                s.trim()
                    .parse()
                    .ok()
                    .filter(|s: &f64| s.is_finite() && *s > 0.0)
                    .ok_or_else(|| format!("the blur must be pixels > 0, got {s:?}"))?,
            ),
            None => None,
        };
        Ok(Self { amplitude, sigma_px })
    }
}

impl DepthDistortion {
    /// Distorts every depth map of `batch` (one field for the whole batch) from `seed`.
    pub fn apply(&self, batch: &mut SyntheticBatch, seed: u64) {
        let Some(first) = batch.depth.first() else {
            return;
        };
        let (width, height) = (first.width() as usize, first.height() as usize);
        let sigma = self.sigma_px.unwrap_or(200.0 * width as f64 / 1280.0);
        let field = smooth_field(width, height, sigma, seed);
        let convention = batch.scene.depth_convention;
        for depth in &mut batch.depth {
            let changed: Vec<f64> = depth
                .pixels()
                .zip(&field)
                .map(|(p, f)| {
                    let v = f64::from(p.0[0]);
                    let factor = 1.0 + self.amplitude * f;
                    match convention {
                        DepthConvention::LargerIsNearer => v / factor,
                        _ if v == 0.0 => 0.0,
                        _ => v * factor,
                    }
                })
                .collect();
            // Relative depth is min-max normalised again, as a model's output would be.
            let top = match convention {
                DepthConvention::Millimetres => 1.0,
                _ => RELATIVE_MAX / changed.iter().copied().fold(f64::MIN_POSITIVE, f64::max),
            };
            *depth = ImageBuffer::<Luma<u16>, Vec<u16>>::from_fn(width as u32, height as u32, |x, y| {
                let v = changed[y as usize * width + x as usize] * top;
                Luma([v.round().clamp(0.0, 65_535.0) as u16])
            });
        }
    }
}

/// `f`: white noise on the grid, bilinear to every pixel, blurred, scaled to `|f| ≤ 1`.
/// The blur runs on the grid (a Gaussian of `sigma / GRID_PX` grid steps), which is the
/// same up to the interpolation and costs a thousandth.
fn smooth_field(width: usize, height: usize, sigma_px: f64, seed: u64) -> Vec<f64> {
    let (gw, gh) = (width.div_ceil(GRID_PX) + 1, height.div_ceil(GRID_PX) + 1);
    let mut rng = SplitMix64::new(seed ^ 0xD157_0127);
    let noise: Vec<f64> = (0..gw * gh).map(|_| rng.unit() * 2.0 - 1.0).collect();
    let sigma = sigma_px / GRID_PX as f64;
    let radius = (3.0 * sigma).ceil() as i64;
    let kernel: Vec<f64> = (-radius..=radius)
        .map(|d| (-(d * d) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    // Separable, edges mirrored.
    let mirror = |i: i64, n: usize| -> usize {
        let n = n as i64;
        let mut i = i;
        while i < 0 || i >= n {
            i = if i < 0 { -i - 1 } else { 2 * n - i - 1 };
        }
        i as usize
    };
    let blur = |src: &[f64], horizontal: bool| -> Vec<f64> {
        let mut out = vec![0.0; gw * gh];
        for y in 0..gh {
            for x in 0..gw {
                let mut sum = 0.0;
                let mut weight = 0.0;
                for (k, w) in kernel.iter().enumerate() {
                    let d = k as i64 - radius;
                    let (sx, sy) = if horizontal {
                        (mirror(x as i64 + d, gw), y)
                    } else {
                        (x, mirror(y as i64 + d, gh))
                    };
                    sum += w * src[sy * gw + sx];
                    weight += w;
                }
                out[y * gw + x] = sum / weight;
            }
        }
        out
    };
    let grid = blur(&blur(&noise, true), false);
    let mut field = Vec::with_capacity(width * height);
    for y in 0..height {
        let gy = y as f64 / GRID_PX as f64;
        let (y0, ty) = (gy.floor() as usize, gy.fract());
        for x in 0..width {
            let gx = x as f64 / GRID_PX as f64;
            let (x0, tx) = (gx.floor() as usize, gx.fract());
            let at = |i: usize, j: usize| grid[j.min(gh - 1) * gw + i.min(gw - 1)];
            let top = at(x0, y0) * (1.0 - tx) + at(x0 + 1, y0) * tx;
            let bottom = at(x0, y0 + 1) * (1.0 - tx) + at(x0 + 1, y0 + 1) * tx;
            field.push(top * (1.0 - ty) + bottom * ty);
        }
    }
    let peak = field.iter().fold(0.0f64, |m, f| m.max(f.abs())).max(1e-12);
    field.iter_mut().for_each(|f| *f /= peak);
    field
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_field_is_smooth_and_reaches_one() {
        let f = smooth_field(320, 180, 50.0, 7);
        let peak = f.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!((peak - 1.0).abs() < 1e-9);
        let step = f
            .chunks(320)
            .flat_map(|row| row.windows(2).map(|w| (w[1] - w[0]).abs()))
            .fold(0.0, f64::max);
        assert!(step < 0.05, "neighbours differ by {step}");
    }

    #[test]
    fn distortions_parse_with_an_optional_blur() {
        let d: DepthDistortion = "0.2:400".parse().unwrap();
        assert_eq!((d.amplitude, d.sigma_px), (0.2, Some(400.0)));
        assert_eq!("0.1".parse::<DepthDistortion>().unwrap().sigma_px, None);
        assert!("1.5".parse::<DepthDistortion>().is_err());
        assert!("0.1:-3".parse::<DepthDistortion>().is_err());
    }
}
