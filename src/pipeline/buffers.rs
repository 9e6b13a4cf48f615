//! Flat, row-major image buffers the pipeline computes on.

/// A single-channel `f32` image (depth, smoothed depth), row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Plane {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Plane {
    /// A plane of `width × height` pixels, all `value`.
    pub fn filled(width: usize, height: usize, value: f32) -> Self {
        Self {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    /// Wraps row-major data; `data.len()` must be `width * height`.
    pub fn from_vec(width: usize, height: usize, data: Vec<f32>) -> Self {
        assert_eq!(data.len(), width * height, "plane data does not match its size");
        Self { width, height, data }
    }

    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }
}

/// A binary mask, one byte a pixel, row-major: 1 = set, 0 = clear.
///
/// What "set" means is named by the variable holding it (`unsafe_mask`,
/// `flat_mask`); masks are stored as PNG with 255 = set.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    width: usize,
    height: usize,
    data: Vec<u8>,
}

impl Mask {
    /// A mask of `width × height` pixels, all clear.
    pub fn empty(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0; width * height],
        }
    }

    /// A mask of `width × height` pixels, all set.
    pub fn full(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![1; width * height],
        }
    }

    /// Wraps row-major data, any nonzero byte set; `data.len()` must be `width * height`.
    pub fn from_vec(width: usize, height: usize, mut data: Vec<u8>) -> Self {
        assert_eq!(data.len(), width * height, "mask data does not match its size");
        for v in &mut data {
            *v = (*v != 0) as u8;
        }
        Self { width, height, data }
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// The row-major bytes, each 0 or 1.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// For producers in this crate that write rows at a time: each byte must be 0 or 1.
    /// (Readers that count or invert still treat any nonzero byte as set.)
    pub(crate) fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }

    pub fn get(&self, x: usize, y: usize) -> bool {
        self.data[y * self.width + x] != 0
    }

    pub fn set(&mut self, x: usize, y: usize, value: bool) {
        self.data[y * self.width + x] = value as u8;
    }

    /// Number of set pixels.
    pub fn count(&self) -> usize {
        self.data.iter().map(|&v| (v != 0) as usize).sum()
    }

    /// Fraction of set pixels (0 for an empty image).
    pub fn fraction(&self) -> f64 {
        if self.data.is_empty() {
            0.0
        } else {
            self.count() as f64 / self.data.len() as f64
        }
    }

    /// The complement: set where this is clear.
    pub fn inverted(&self) -> Self {
        Self {
            width: self.width,
            height: self.height,
            data: self.data.iter().map(|&v| (v == 0) as u8).collect(),
        }
    }

    /// Pixel-wise OR (the pessimistic fusion of docs/method.md).
    pub fn or(&self, other: &Mask) -> Mask {
        assert_eq!(
            (self.width, self.height),
            (other.width, other.height),
            "mask sizes differ"
        );
        let data = self
            .data
            .iter()
            .zip(&other.data)
            .map(|(&a, &b)| ((a | b) != 0) as u8)
            .collect();
        Mask {
            width: self.width,
            height: self.height,
            data,
        }
    }

    /// Fills the axis-aligned box `[x0, y0, x1, y1)` (pixel coordinates, clipped to the image;
    /// corners in either order; a box with a non-finite corner fills nothing).
    pub fn fill_box(&mut self, x0: f64, y0: f64, x1: f64, y1: f64) {
        if ![x0, y0, x1, y1].iter().all(|v| v.is_finite()) {
            return;
        }
        let clip = |v: f64, max: usize| -> usize { v.round().clamp(0.0, max as f64) as usize };
        let (x0, x1) = (clip(x0.min(x1), self.width), clip(x0.max(x1), self.width));
        let (y0, y1) = (clip(y0.min(y1), self.height), clip(y0.max(y1), self.height));
        for y in y0..y1 {
            self.data[y * self.width + x0..y * self.width + x1].fill(1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_producer_writing_255_still_makes_a_0_1_mask() {
        let mask = Mask::from_vec(2, 2, vec![255, 0, 7, 1]);
        assert_eq!(mask.data(), &[1, 0, 1, 1]);
        assert_eq!(mask.count(), 3);
        assert_eq!(mask.inverted().data(), &[0, 1, 0, 0]);
        assert_eq!(mask.or(&Mask::empty(2, 2)).count(), 3);
    }

    #[test]
    fn fill_box_takes_corners_in_either_order_and_clips() {
        let mut a = Mask::empty(10, 10);
        a.fill_box(8.0, 8.0, 2.0, 2.0);
        let mut b = Mask::empty(10, 10);
        b.fill_box(2.0, 2.0, 8.0, 8.0);
        assert_eq!(a, b);
        assert_eq!(a.count(), 36);
        let mut c = Mask::empty(10, 10);
        c.fill_box(-5.0, -5.0, 50.0, f64::NAN);
        assert_eq!(c.count(), 0);
        c.fill_box(-5.0, -5.0, 50.0, 3.0);
        assert_eq!(c.count(), 30);
    }
}
