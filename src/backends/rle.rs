//! COCO run-length encoding of binary masks, as DINO-X and Roboflow send them.
//!
//! COCO RLE is column-major: pixel (row y, column x) is run position
//! `x * h + y`. The counts alternate runs of 0 and 1, starting with a run of
//! 0 (which may be empty), and sum to `h * w`. Counts travel either as a list
//! of integers or as pycocotools' compressed string.

use serde_json::{json, Value};
use thiserror::Error;

use crate::pipeline::Mask;

/// The largest mask decoded, in pixels: a bound so a hostile `size` cannot
/// make the client allocate gigabytes. Callers pass a tighter one (a few times the
/// frame) to [`decode`].
pub const MAX_MASK_PIXELS: usize = 100_000_000;

/// Why an RLE could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum RleError {
    #[error("RLE is not an object with \"size\" [h, w] and \"counts\"")]
    Shape,
    #[error("RLE size {height}x{width} is larger than {limit} pixels")]
    TooLarge { height: u64, width: u64, limit: usize },
    #[error("RLE has more counts than its {pixels} pixels")]
    TooManyCounts { pixels: usize },
    #[error("RLE counts string has a character {0:?} outside the alphabet")]
    BadCharacter(char),
    #[error("RLE counts string ends inside a value")]
    Truncated,
    #[error("RLE counts string has a value too long to be a count")]
    Overflow,
    #[error("RLE count {index} is negative ({value})")]
    Negative { index: usize, value: i64 },
    #[error("RLE counts sum to {sum}, not h*w = {expected}")]
    WrongSum { sum: u128, expected: usize },
}

/// Decodes `{"size": [h, w], "counts": "..." | [..]}` into a mask of `w × h`, of at
/// most `max_pixels` (and [`MAX_MASK_PIXELS`]). The size is checked before the counts
/// are read, and no more counts are read than the mask has pixels (and one), so what
/// it allocates is bounded by `max_pixels`, whatever the answer holds.
pub fn decode(rle: &Value, max_pixels: usize) -> Result<Mask, RleError> {
    let (height, width, counts) = read(rle, max_pixels)?;
    mask_from_counts(height, width, &counts)
}

/// The box of an RLE's set pixels, in the pixels of its mask.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunsBox {
    /// `[xmin, ymin, xmax, ymax]`, pixel edges.
    pub bbox: [f64; 4],
    /// The mask's `(width, height)`.
    pub mask_size: (usize, usize),
}

/// The box of the set pixels of an RLE, from its runs, without making the mask; None
/// when no pixel is set. Bounded as [`decode`] is.
pub fn bounding_box(rle: &Value, max_pixels: usize) -> Result<Option<RunsBox>, RleError> {
    let (height, width, counts) = read(rle, max_pixels)?;
    check_sum(height, width, &counts)?;
    let h = height as usize;
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    let mut position = 0usize;
    for (index, &run) in counts.iter().enumerate() {
        let run = run as usize;
        if index % 2 == 1 && run > 0 {
            let (first, last) = (position, position + run - 1);
            let (first_x, last_x) = (first / h, last / h);
            x0 = x0.min(first_x);
            x1 = x1.max(last_x + 1);
            // A run that goes on into the next column passes through every row.
            let (top, bottom) = if first_x == last_x {
                (first % h, last % h)
            } else {
                (0, h - 1)
            };
            y0 = y0.min(top);
            y1 = y1.max(bottom + 1);
        }
        position += run;
    }
    Ok((x0 != usize::MAX).then_some(RunsBox {
        bbox: [x0 as f64, y0 as f64, x1 as f64, y1 as f64],
        mask_size: (width as usize, h),
    }))
}

/// The size and counts of an RLE object, the size checked before the counts are read.
fn read(rle: &Value, max_pixels: usize) -> Result<(u64, u64, Vec<i64>), RleError> {
    let object = rle.as_object().ok_or(RleError::Shape)?;
    let size = object.get("size").and_then(Value::as_array).ok_or(RleError::Shape)?;
    if size.len() != 2 {
        return Err(RleError::Shape);
    }
    let height = size[0].as_u64().ok_or(RleError::Shape)?;
    let width = size[1].as_u64().ok_or(RleError::Shape)?;
    let pixels = checked_pixels(height, width, max_pixels)?;
    let most_counts = pixels + 1;
    let counts = match object.get("counts").ok_or(RleError::Shape)? {
        Value::String(text) => decode_counts_string_at_most(text, most_counts)?,
        Value::Array(items) if items.len() > most_counts => return Err(RleError::TooManyCounts { pixels }),
        Value::Array(items) => items
            .iter()
            .map(|item| {
                item.as_i64()
                    .or_else(|| item.as_u64().map(|_| i64::MAX))
                    .ok_or(RleError::Shape)
            })
            .collect::<Result<Vec<i64>, _>>()?,
        _ => return Err(RleError::Shape),
    };
    Ok((height, width, counts))
}

/// `height × width`, unless more than `max_pixels` (or [`MAX_MASK_PIXELS`]).
fn checked_pixels(height: u64, width: u64, max_pixels: usize) -> Result<usize, RleError> {
    let limit = max_pixels.min(MAX_MASK_PIXELS);
    height
        .checked_mul(width)
        .filter(|&n| n <= limit as u64)
        .map(|n| n as usize)
        .ok_or(RleError::TooLarge { height, width, limit })
}

/// Builds the mask from run lengths (column-major, 0-run first).
pub fn mask_from_counts(height: u64, width: u64, counts: &[i64]) -> Result<Mask, RleError> {
    check_sum(height, width, counts)?;
    let (h, w) = (height as usize, width as usize);
    let mut mask = Mask::empty(w, h);
    let mut position = 0usize;
    for (index, &run) in counts.iter().enumerate() {
        let run = run as usize;
        if index % 2 == 1 {
            for p in position..position + run {
                // Column-major position back to the row-major mask.
                let (x, y) = (p / h, p % h);
                mask.data_mut()[y * w + x] = 1;
            }
        }
        position += run;
    }
    Ok(mask)
}

/// Checks that the counts are not negative and cover the `height × width` pixels exactly.
fn check_sum(height: u64, width: u64, counts: &[i64]) -> Result<(), RleError> {
    let pixels = checked_pixels(height, width, MAX_MASK_PIXELS)?;
    let mut sum: u128 = 0;
    for (index, &value) in counts.iter().enumerate() {
        if value < 0 {
            return Err(RleError::Negative { index, value });
        }
        sum += value as u128;
    }
    if sum != pixels as u128 {
        return Err(RleError::WrongSum { sum, expected: pixels });
    }
    Ok(())
}

/// Decodes pycocotools' compressed counts string into run lengths.
pub fn decode_counts_string(text: &str) -> Result<Vec<i64>, RleError> {
    decode_counts_string_at_most(text, usize::MAX)
}

/// [`decode_counts_string`], refusing more than `most` counts.
fn decode_counts_string_at_most(text: &str, most: usize) -> Result<Vec<i64>, RleError> {
    let bytes = text.as_bytes();
    let mut counts: Vec<i64> = Vec::new();
    let mut p = 0;
    while p < bytes.len() {
        let mut value: i64 = 0;
        let mut k = 0u32;
        loop {
            let byte = *bytes.get(p).ok_or(RleError::Truncated)?;
            if !(48..48 + 64).contains(&byte) {
                return Err(RleError::BadCharacter(text[p..].chars().next().unwrap_or('?')));
            }
            let c = (byte - 48) as i64;
            if 5 * k >= 63 {
                return Err(RleError::Overflow);
            }
            value |= (c & 0x1f) << (5 * k);
            p += 1;
            k += 1;
            if c & 0x20 == 0 {
                if c & 0x10 != 0 && 5 * k < 64 {
                    value |= -1i64 << (5 * k);
                }
                break;
            }
        }
        if counts.len() > 2 {
            value = value.checked_add(counts[counts.len() - 2]).ok_or(RleError::Overflow)?;
        }
        if counts.len() == most {
            return Err(RleError::TooManyCounts { pixels: most - 1 });
        }
        counts.push(value);
    }
    Ok(counts)
}

/// Run lengths of a mask, column-major, starting with the 0-run.
pub fn encode_counts(mask: &Mask) -> Vec<u64> {
    let (w, h) = (mask.width(), mask.height());
    let mut counts = Vec::new();
    let mut current = 0u8;
    let mut run = 0u64;
    for x in 0..w {
        for y in 0..h {
            let v = mask.data()[y * w + x];
            if v != current {
                counts.push(run);
                run = 0;
                current = v;
            }
            run += 1;
        }
    }
    counts.push(run);
    counts
}

/// pycocotools' compressed string for run lengths.
pub fn encode_counts_string(counts: &[u64]) -> String {
    let mut out = String::new();
    for i in 0..counts.len() {
        let mut x = counts[i] as i64;
        if i > 2 {
            x -= counts[i - 2] as i64;
        }
        loop {
            let mut c = x & 0x1f;
            x >>= 5;
            let more = if c & 0x10 != 0 { x != -1 } else { x != 0 };
            if more {
                c |= 0x20;
            }
            out.push((c as u8 + 48) as char);
            if !more {
                break;
            }
        }
    }
    out
}

/// The COCO RLE object of a mask, counts as a compressed string.
pub fn encode(mask: &Mask) -> Value {
    json!({
        "size": [mask.height(), mask.width()],
        "counts": encode_counts_string(&encode_counts(mask)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn decode(rle: &Value) -> Result<Mask, RleError> {
        super::decode(rle, MAX_MASK_PIXELS)
    }

    fn mask_from_rows(rows: &[&[u8]]) -> Mask {
        let h = rows.len();
        let w = rows[0].len();
        Mask::from_vec(w, h, rows.concat())
    }

    #[test]
    fn the_3x4_vector_decodes_column_major_with_area_5() {
        let mask = decode(&json!({"size": [3, 4], "counts": "231O3"})).unwrap();
        assert_eq!(mask, mask_from_rows(&[&[0, 1, 1, 0], &[0, 1, 1, 0], &[1, 0, 0, 0]]));
        assert_eq!(mask.count(), 5);
    }

    #[test]
    fn the_3x4_vector_decodes_from_a_list_of_counts() {
        let mask = decode(&json!({"size": [3, 4], "counts": [2, 3, 1, 2, 4]})).unwrap();
        assert_eq!(mask, mask_from_rows(&[&[0, 1, 1, 0], &[0, 1, 1, 0], &[1, 0, 0, 0]]));
    }

    #[test]
    fn the_3x4_mask_encodes_to_the_published_string() {
        let mask = mask_from_rows(&[&[0, 1, 1, 0], &[0, 1, 1, 0], &[1, 0, 0, 0]]);
        assert_eq!(encode_counts(&mask), vec![2, 3, 1, 2, 4]);
        assert_eq!(encode(&mask), json!({"size": [3, 4], "counts": "231O3"}));
    }

    #[test]
    fn an_all_ones_2x2_mask_is_04() {
        assert_eq!(
            decode(&json!({"size": [2, 2], "counts": "04"})).unwrap(),
            Mask::full(2, 2)
        );
        assert_eq!(encode_counts_string(&encode_counts(&Mask::full(2, 2))), "04");
    }

    #[test]
    fn an_all_zeros_2x3_mask_is_6() {
        assert_eq!(
            decode(&json!({"size": [2, 3], "counts": "6"})).unwrap(),
            Mask::empty(3, 2)
        );
        assert_eq!(encode_counts_string(&encode_counts(&Mask::empty(3, 2))), "6");
    }

    #[test]
    fn the_4x5_corners_vector_uses_the_two_back_delta() {
        assert_eq!(decode_counts_string("01b00").unwrap(), vec![0, 1, 18, 1]);
        let mask = decode(&json!({"size": [4, 5], "counts": "01b00"})).unwrap();
        let mut expected = Mask::empty(5, 4);
        expected.set(0, 0, true);
        expected.set(4, 3, true);
        assert_eq!(mask, expected);
        assert_eq!(encode(&expected)["counts"], "01b00");
    }

    #[test]
    fn counts_that_do_not_sum_to_the_area_are_rejected() {
        let err = decode(&json!({"size": [3, 4], "counts": [2, 3, 1]})).unwrap_err();
        assert_eq!(err, RleError::WrongSum { sum: 6, expected: 12 });
    }

    #[test]
    fn negative_counts_are_rejected() {
        let err = decode(&json!({"size": [2, 2], "counts": [5, -1]})).unwrap_err();
        assert_eq!(err, RleError::Negative { index: 1, value: -1 });
        // 'O' is 31: all five bits set, the sign bit among them, so the value is -1.
        let err = decode(&json!({"size": [1, 1], "counts": "O1"})).unwrap_err();
        assert_eq!(err, RleError::Negative { index: 0, value: -1 });
    }

    #[test]
    fn characters_outside_the_alphabet_are_rejected() {
        assert_eq!(decode_counts_string("2 3"), Err(RleError::BadCharacter(' ')));
        assert_eq!(decode_counts_string("é"), Err(RleError::BadCharacter('é')));
    }

    #[test]
    fn a_string_ending_inside_a_value_is_truncated() {
        assert_eq!(decode_counts_string("b"), Err(RleError::Truncated));
    }

    #[test]
    fn a_huge_size_is_refused_before_allocating() {
        let err = decode(&json!({"size": [1_000_000, 1_000_000], "counts": "0"})).unwrap_err();
        assert!(matches!(err, RleError::TooLarge { .. }));
    }

    #[test]
    fn the_callers_limit_is_checked_before_the_counts_are_read() {
        // Counts that are not even valid: the size alone refuses it.
        let err = super::decode(&json!({"size": [100, 100], "counts": "\u{1}"}), 9_999).unwrap_err();
        assert_eq!(
            err,
            RleError::TooLarge {
                height: 100,
                width: 100,
                limit: 9_999
            }
        );
        assert!(super::decode(&json!({"size": [100, 100], "counts": [10_000]}), 10_000).is_ok());
    }

    #[test]
    fn no_more_counts_are_read_than_the_mask_has_pixels() {
        let long_string = "1".repeat(1_000);
        let err = decode(&json!({"size": [2, 2], "counts": long_string})).unwrap_err();
        assert_eq!(err, RleError::TooManyCounts { pixels: 4 });
        let long_list = vec![0; 1_000];
        let err = decode(&json!({"size": [2, 2], "counts": long_list})).unwrap_err();
        assert_eq!(err, RleError::TooManyCounts { pixels: 4 });
        // As many counts as pixels and one (a leading empty 0-run) still decode.
        assert!(decode(&json!({"size": [2, 2], "counts": [0, 1, 1, 1, 1]})).is_ok());
    }

    #[test]
    fn malformed_objects_are_shape_errors() {
        for bad in [
            json!(null),
            json!({"size": [2], "counts": "4"}),
            json!({"size": [2, 2]}),
            json!({"size": [2, 2], "counts": 4}),
            json!({"size": ["2", 2], "counts": "4"}),
            json!({"size": [2, 2], "counts": [1.5, 2.5]}),
        ] {
            assert_eq!(decode(&bad), Err(RleError::Shape), "{bad}");
        }
    }

    proptest! {
        #[test]
        fn masks_round_trip_through_the_string_form(w in 1usize..12, h in 1usize..12, seed in any::<u64>()) {
            let mut state = seed | 1;
            let data = (0..w * h).map(|_| {
                state ^= state << 13; state ^= state >> 7; state ^= state << 17;
                (state >> 60 & 1) as u8
            }).collect();
            let mask = Mask::from_vec(w, h, data);
            prop_assert_eq!(decode(&encode(&mask)).unwrap(), mask);
        }

        #[test]
        fn the_box_from_the_runs_is_the_box_of_the_decoded_mask(w in 1usize..12, h in 1usize..12, seed in any::<u64>()) {
            let mut state = seed | 1;
            let data = (0..w * h).map(|_| {
                state ^= state << 13; state ^= state >> 7; state ^= state << 17;
                u8::from(state >> 62 == 0)
            }).collect();
            let mask = Mask::from_vec(w, h, data);
            let from_runs = bounding_box(&encode(&mask), MAX_MASK_PIXELS).unwrap();
            prop_assert_eq!(from_runs.map(|r| r.bbox), crate::backends::detections::mask_box(&mask));
            if let Some(runs) = from_runs {
                prop_assert_eq!(runs.mask_size, (w, h));
            }
        }

        #[test]
        fn no_counts_string_panics(text in "\\PC{0,24}", h in 0u64..40, w in 0u64..40) {
            if let Ok(counts) = decode_counts_string(&text) {
                let _ = mask_from_counts(h, w, &counts);
            }
        }

        #[test]
        fn no_alphabet_string_panics(bytes in proptest::collection::vec(48u8..112, 0..40), h in 0u64..30, w in 0u64..30) {
            let text = String::from_utf8(bytes).unwrap();
            let _ = decode(&json!({"size": [h, w], "counts": text}));
        }

        #[test]
        fn no_count_list_panics(counts in proptest::collection::vec(any::<i64>(), 0..10), h in any::<u64>(), w in any::<u64>()) {
            let _ = mask_from_counts(h, w, &counts);
        }
    }
}
