//! Bit-packed binary masks: 64 pixels a word, for the morphology and the
//! connected components of the flatness step, which touch every pixel
//! several times and are memory-bound on byte masks.

use super::Mask;

/// A binary mask, one bit a pixel, rows padded to whole 64-bit words.
///
/// Bit `b` of word `i` of a row is pixel `x = 64·i + b`. Padding bits past the
/// row's end are always clear, so shifts and ORs never bring in stray pixels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct BitMask {
    pub width: usize,
    pub height: usize,
    /// Words per row.
    pub stride: usize,
    pub words: Vec<u64>,
}

/// Spreads the 8 bits of a byte into 8 bytes of 0/1 (little-endian: bit i to byte i).
const fn spread_table() -> [u64; 256] {
    let mut table = [0u64; 256];
    let mut b = 0;
    while b < 256 {
        let mut v = 0u64;
        let mut i = 0;
        while i < 8 {
            if b & (1 << i) != 0 {
                v |= 1 << (8 * i);
            }
            i += 1;
        }
        table[b] = v;
        b += 1;
    }
    table
}

static SPREAD: [u64; 256] = spread_table();

/// Gathers 8 bytes of 0/1 (little-endian) into 8 bits: byte i to bit i.
#[inline(always)]
fn gather8(v: u64) -> u64 {
    // Each byte's low bit lands on bit 56 + i; no two products share a bit
    // at or above 56 and nothing carries into that range.
    v.wrapping_mul(0x0102_0408_1020_4080) >> 56
}

impl BitMask {
    pub fn empty(width: usize, height: usize) -> Self {
        let stride = width.div_ceil(64);
        Self {
            width,
            height,
            stride,
            words: vec![0; stride * height],
        }
    }

    /// The mask of the last word of a row: ones where pixels exist.
    #[inline]
    pub fn tail_mask(&self) -> u64 {
        match self.width % 64 {
            0 => u64::MAX,
            r => (1u64 << r) - 1,
        }
    }

    /// Pixel `(x, y)`, which must be inside.
    #[inline]
    pub fn get(&self, x: usize, y: usize) -> bool {
        self.words[y * self.stride + x / 64] >> (x % 64) & 1 == 1
    }

    /// Bytes its words hold.
    pub fn bytes(&self) -> usize {
        self.words.len() * 8
    }

    pub fn row(&self, y: usize) -> &[u64] {
        &self.words[y * self.stride..(y + 1) * self.stride]
    }

    /// Packs one row of 0/1 bytes into `dst` (`stride` words).
    pub fn pack_row(src: &[u8], dst: &mut [u64]) {
        let mut chunks = src.chunks_exact(64);
        let mut i = 0;
        for chunk in &mut chunks {
            let mut word = 0u64;
            for (k, bytes) in chunk.chunks_exact(8).enumerate() {
                let v = u64::from_le_bytes(bytes.try_into().expect("8 bytes"));
                word |= gather8(v & 0x0101_0101_0101_0101) << (8 * k);
            }
            dst[i] = word;
            i += 1;
        }
        let rest = chunks.remainder();
        if !rest.is_empty() {
            let mut word = 0u64;
            for (b, &v) in rest.iter().enumerate() {
                word |= ((v & 1) as u64) << b;
            }
            dst[i] = word;
        }
    }

    /// Unpacks one row into 0/1 bytes, `invert` giving the complement.
    pub fn unpack_row(src: &[u64], dst: &mut [u8], invert: bool) {
        let flip = if invert { u64::MAX } else { 0 };
        let mut chunks = dst.chunks_exact_mut(64);
        let mut i = 0;
        for chunk in &mut chunks {
            let word = src[i] ^ flip;
            for (k, bytes) in chunk.chunks_exact_mut(8).enumerate() {
                bytes.copy_from_slice(&SPREAD[((word >> (8 * k)) & 0xff) as usize].to_le_bytes());
            }
            i += 1;
        }
        let rest = chunks.into_remainder();
        if !rest.is_empty() {
            let word = src[i] ^ flip;
            for (b, v) in rest.iter_mut().enumerate() {
                *v = ((word >> b) & 1) as u8;
            }
        }
    }

    pub fn from_mask(mask: &Mask) -> Self {
        let mut bits = Self::empty(mask.width(), mask.height());
        if bits.stride == 0 {
            return bits;
        }
        for (src, dst) in mask
            .data()
            .chunks_exact(mask.width())
            .zip(bits.words.chunks_exact_mut(bits.stride))
        {
            Self::pack_row(src, dst);
        }
        bits
    }

    /// The byte mask, or its complement when `invert`.
    pub fn to_mask(&self, invert: bool) -> Mask {
        let mut mask = Mask::empty(self.width, self.height);
        if self.stride == 0 {
            return mask;
        }
        for (src, dst) in self
            .words
            .chunks_exact(self.stride)
            .zip(mask.data_mut().chunks_exact_mut(self.width))
        {
            Self::unpack_row(src, dst, invert);
        }
        mask
    }

    /// How many pixels of row `y` from `lo` to `hi` (inclusive, `hi < width`) are set.
    pub fn count_in_row(&self, y: usize, lo: usize, hi: usize) -> usize {
        let row = self.row(y);
        let (first, last) = (lo / 64, hi / 64);
        let low = u64::MAX << (lo % 64);
        let high = u64::MAX >> (63 - hi % 64);
        if first == last {
            return (row[first] & low & high).count_ones() as usize;
        }
        let inner: u32 = row[first + 1..last].iter().map(|w| w.count_ones()).sum();
        ((row[first] & low).count_ones() + inner + (row[last] & high).count_ones()) as usize
    }

    /// Calls `visit(x, y)` for every set pixel with a clear 4-neighbour, row by
    /// row; pixels outside the image count as set (the frame's edge is no border).
    pub fn for_each_border(&self, mut visit: impl FnMut(usize, usize)) {
        let (stride, tail) = (self.stride, self.tail_mask());
        if stride == 0 {
            return;
        }
        let all = vec![u64::MAX; stride];
        for y in 0..self.height {
            let row = self.row(y);
            let above = if y > 0 { self.row(y - 1) } else { &all };
            let below = if y + 1 < self.height { self.row(y + 1) } else { &all };
            // A word with the padding past the row's end set: outside counts as set.
            let word = |r: &[u64], i: usize| if i + 1 == stride { r[i] | !tail } else { r[i] };
            for i in 0..stride {
                let here = row[i];
                if here == 0 {
                    continue;
                }
                let before = if i == 0 { u64::MAX } else { word(row, i - 1) };
                let after = if i + 1 == stride { u64::MAX } else { word(row, i + 1) };
                let padded = word(row, i);
                // Bit b of `left` is pixel b - 1, of `right` pixel b + 1.
                let left = (padded << 1) | (before >> 63);
                let right = (padded >> 1) | (after << 63);
                let inner = left & right & word(above, i) & word(below, i);
                let mut border = here & !inner;
                while border != 0 {
                    visit(64 * i + border.trailing_zeros() as usize, y);
                    border &= border - 1;
                }
            }
        }
    }

    /// The complement, padding kept clear.
    pub fn not(&self) -> Self {
        let mut out = self.clone();
        let tail = self.tail_mask();
        for row in out.words.chunks_exact_mut(self.stride.max(1)) {
            for w in row.iter_mut() {
                *w = !*w;
            }
            if let Some(last) = row.last_mut() {
                *last &= tail;
            }
        }
        out
    }
}

/// `dst[x] |= src[x + d]` for every pixel of a row, with zeros outside the row.
#[inline]
fn or_shifted(dst: &mut [u64], src: &[u64], d: isize) {
    let n = src.len() as isize;
    let q = d.div_euclid(64);
    let s = d.rem_euclid(64) as u32;
    // Pixel 64·i + b takes pixel 64·(i+q) + b + s: the high bits of word
    // i+q shifted down, and (when s > 0) the low bits of word i+q+1 shifted up.
    for (i, out) in dst.iter_mut().enumerate() {
        let j = i as isize + q;
        let lo = if (0..n).contains(&j) { src[j as usize] >> s } else { 0 };
        let hi = if s > 0 && (0..n).contains(&(j + 1)) {
            src[(j + 1) as usize] << (64 - s)
        } else {
            0
        };
        *out |= lo | hi;
    }
}

/// Binary dilation by a `k × k` square anchored at its centre, pixels
/// outside the image counting as clear.
pub(crate) fn dilate(src: &BitMask, k: usize) -> BitMask {
    let h = (k / 2) as isize;
    let (width, height, stride) = (src.width, src.height, src.stride);
    let mut horizontal = BitMask::empty(width, height);
    if stride == 0 || height == 0 {
        return horizontal;
    }
    let tail = src.tail_mask();
    for (s, d) in src
        .words
        .chunks_exact(stride)
        .zip(horizontal.words.chunks_exact_mut(stride))
    {
        d.copy_from_slice(s);
        for shift in 1..=h {
            or_shifted(d, s, shift);
            or_shifted(d, s, -shift);
        }
        // Shifting towards higher x can carry pixels past the row's end.
        d[stride - 1] &= tail;
    }
    let mut out = BitMask::empty(width, height);
    let h = h as usize;
    for y in 0..height {
        let y0 = y.saturating_sub(h);
        let y1 = (y + h).min(height - 1);
        let dst = &mut out.words[y * stride..(y + 1) * stride];
        for yy in y0..=y1 {
            let row = &horizontal.words[yy * stride..(yy + 1) * stride];
            for (o, &v) in dst.iter_mut().zip(row) {
                *o |= v;
            }
        }
    }
    out
}

/// Binary erosion by a `k × k` square; pixels outside the image count as set.
pub(crate) fn erode(src: &BitMask, k: usize) -> BitMask {
    dilate(&src.not(), k).not()
}

/// The 8-connected components of the set pixels whose area is below
/// `min_area`, cleared. Run-based labelling with union-find.
pub(crate) fn remove_small_components(src: &BitMask, min_area: usize) -> BitMask {
    if min_area <= 1 {
        return src.clone();
    }
    let (width, height, stride) = (src.width, src.height, src.stride);
    // Runs of set pixels, row by row: [start, end) and the row's first run.
    let mut run_start: Vec<u32> = Vec::new();
    let mut run_end: Vec<u32> = Vec::new();
    let mut row_first: Vec<u32> = Vec::with_capacity(height + 1);
    for y in 0..height {
        row_first.push(run_start.len() as u32);
        // Rising edges start runs, falling edges end them (exclusive); they
        // alternate along the row, so the k-th start pairs with the k-th end.
        let mut carry = 0u64;
        for (i, &w) in src.row(y).iter().enumerate() {
            let before = (w << 1) | carry;
            carry = w >> 63;
            let base = 64 * i as u32;
            let mut rise = w & !before;
            let mut fall = !w & before;
            while rise != 0 {
                run_start.push(base + rise.trailing_zeros());
                rise &= rise - 1;
            }
            while fall != 0 {
                run_end.push(base + fall.trailing_zeros());
                fall &= fall - 1;
            }
        }
        if run_end.len() < run_start.len() {
            run_end.push(width as u32);
        }
    }
    row_first.push(run_start.len() as u32);

    let runs = run_start.len();
    let mut parent: Vec<u32> = (0..runs as u32).collect();
    fn find(parent: &mut [u32], mut a: u32) -> u32 {
        while parent[a as usize] != a {
            let grand = parent[parent[a as usize] as usize];
            parent[a as usize] = grand;
            a = grand;
        }
        a
    }
    for y in 1..height {
        let (prev0, prev1) = (row_first[y - 1] as usize, row_first[y] as usize);
        let (cur0, cur1) = (row_first[y] as usize, row_first[y + 1] as usize);
        let mut p = prev0;
        for c in cur0..cur1 {
            // 8-connectivity: run [s, e) touches a run [s', e') of the row above
            // when s' <= e and s <= e' (diagonal neighbours included).
            let (s, e) = (run_start[c], run_end[c]);
            while p < prev1 && run_end[p] < s {
                p += 1;
            }
            let mut q = p;
            while q < prev1 && run_start[q] <= e {
                let (a, b) = (find(&mut parent, c as u32), find(&mut parent, q as u32));
                if a != b {
                    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
                    parent[hi as usize] = lo;
                }
                q += 1;
            }
        }
    }
    let mut area = vec![0usize; runs];
    let mut root_of = vec![0u32; runs];
    for r in 0..runs {
        let root = find(&mut parent, r as u32);
        root_of[r] = root;
        area[root as usize] += (run_end[r] - run_start[r]) as usize;
    }
    let mut out = BitMask::empty(width, height);
    for y in 0..height {
        let dst = &mut out.words[y * stride..(y + 1) * stride];
        for r in row_first[y] as usize..row_first[y + 1] as usize {
            if area[root_of[r] as usize] >= min_area {
                set_span(dst, run_start[r] as usize, run_end[r] as usize);
            }
        }
    }
    out
}

/// Sets the bits `[start, end)` of a row.
fn set_span(row: &mut [u64], start: usize, end: usize) {
    let mut x = start;
    while x < end {
        let i = x / 64;
        let b = x % 64;
        let n = (end - x).min(64 - b);
        let bits = if n == 64 { u64::MAX } else { ((1u64 << n) - 1) << b };
        row[i] |= bits;
        x += n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic speckled mask with blobs, `width × height`.
    fn speckled(width: usize, height: usize, seed: u64) -> Mask {
        let mut state = seed | 1;
        let data = (0..width * height)
            .map(|i| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let (x, y) = (i % width, i / width);
                u8::from(state.is_multiple_of(7) || (x / 5 + y / 3) % 3 == 0)
            })
            .collect();
        Mask::from_vec(width, height, data)
    }

    #[test]
    fn counts_in_a_row_match_the_bytes() {
        for width in [1, 63, 64, 65, 130, 200] {
            let mask = speckled(width, 3, width as u64);
            let bits = BitMask::from_mask(&mask);
            for y in 0..3 {
                let row = &mask.data()[y * width..(y + 1) * width];
                for lo in 0..width {
                    for hi in (lo..width).step_by(7).chain([width - 1]) {
                        let bytes = row[lo..=hi].iter().filter(|&&v| v != 0).count();
                        assert_eq!(bits.count_in_row(y, lo, hi), bytes, "width {width} row {y} {lo}..={hi}");
                    }
                }
            }
        }
    }

    #[test]
    fn borders_are_set_pixels_with_a_clear_neighbour_inside_the_frame() {
        for (width, height) in [(1, 1), (1, 5), (63, 4), (64, 3), (65, 6), (130, 9)] {
            let mask = speckled(width, height, (width * height) as u64);
            let at = |x: usize, y: usize| mask.data()[y * width + x] != 0;
            let mut expected = Vec::new();
            for y in 0..height {
                for x in 0..width {
                    let clear_beside = (x > 0 && !at(x - 1, y))
                        || (x + 1 < width && !at(x + 1, y))
                        || (y > 0 && !at(x, y - 1))
                        || (y + 1 < height && !at(x, y + 1));
                    if at(x, y) && clear_beside {
                        expected.push((x, y));
                    }
                }
            }
            let mut found = Vec::new();
            BitMask::from_mask(&mask).for_each_border(|x, y| found.push((x, y)));
            assert_eq!(found, expected, "{width}×{height}");
        }
        let mut none = 0;
        BitMask::from_mask(&Mask::from_vec(3, 2, vec![1; 6])).for_each_border(|_, _| none += 1);
        assert_eq!(none, 0, "a full mask has no border: the frame's edge is none");
    }
}
