//! A batch from its encoded images: its counts and sizes checked, what it costs
//! from the headers, and the images its run reads decoded (`images.rs`: one
//! image, its size checked against the limits before any pixel is allocated).

mod images;

use std::sync::Arc;

use bytes::Bytes;
use image::{ImageDecoder, RgbImage};

use self::images::{checked_decoder, depth_decoder, BYTES_PER_PIXEL_BUDGET};
pub use self::images::{decode_depth, decode_frame, decode_mask};
use super::motion::MOTION_BYTES_PER_PIXEL;
use super::parallel::parallel_map;
use super::{Mask, PipelineError, Plane};

/// The most frames in one batch (docs/api.md).
pub const MAX_FRAMES: usize = 16;

/// Limits on what a decoder may allocate.
#[derive(Debug, Clone, Copy)]
pub struct DecodeLimits {
    /// The most pixels one image may have (40 M by default, `--max-frame-pixels`).
    pub max_pixels: u64,
    /// The most pixels the frames of one batch may have together.
    pub max_batch_pixels: u64,
}

/// The default of `--max-batch-pixels`: five frames at the largest frame size.
pub const DEFAULT_MAX_BATCH_PIXELS: u64 = 200_000_000;

impl Default for DecodeLimits {
    fn default() -> Self {
        Self {
            max_pixels: 40_000_000,
            max_batch_pixels: DEFAULT_MAX_BATCH_PIXELS,
        }
    }
}

/// A batch as it arrives: encoded images, oldest frame first.
#[derive(Debug, Clone, Default)]
pub struct EncodedBatch {
    pub frames: Vec<Bytes>,
    /// Empty, or one depth map per frame.
    pub depth: Vec<Bytes>,
    /// An optional precomputed semantic hazard mask of the decision frame (255 = unsafe).
    pub hazard_mask: Option<Bytes>,
}

/// Which images of a batch a run reads. The others are checked from their
/// headers (format, size) and never decoded: a method that looks at the
/// decision frame alone does not pay for the frames around it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reads {
    /// How many of the last frames are decoded (the decision frame and those before it):
    /// all of them when a VLM sees them, the few that motion compares, 1 when only the
    /// decision frame is looked at, 0 when no stage looks at a frame's pixels (a method
    /// that reads the client's depth alone).
    pub recent_frames: usize,
    /// How many of those motion compares (0: none); each holds its grids while it runs.
    pub motion_frames: usize,
    /// The positions (from 0) of the frames whose depth map is read.
    pub depth_of: Vec<usize>,
}

impl Reads {
    /// Every image of a batch of `count` frames.
    pub fn everything(count: usize) -> Self {
        Self {
            recent_frames: count,
            motion_frames: 0,
            depth_of: (0..count).collect(),
        }
    }
}

/// A decoded, checked batch: all images share one size.
#[derive(Debug, Clone)]
pub struct Batch {
    width: usize,
    height: usize,
    /// RGB frames, oldest first, where the run reads them. Shared: stages and upstream
    /// requests take a frame without copying it.
    pub frames: Vec<Option<Arc<RgbImage>>>,
    /// Raw (not normalised) depth per frame when the client gave it, where the run reads it.
    pub depth: Option<Vec<Option<Plane>>>,
    /// Semantic hazards of the decision frame given by the client (1 = unsafe).
    pub hazard_mask: Option<Mask>,
}

impl Batch {
    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    /// How many frames were posted.
    pub fn frame_count(&self) -> usize {
        self.frames.len()
    }
    /// The decision frame, when the run reads it.
    pub fn decision_frame(&self) -> Option<&Arc<RgbImage>> {
        self.frames.last().and_then(Option::as_ref)
    }
    /// The decoded frames, oldest first: all of them when the run reads every frame.
    pub fn decoded_frames(&self) -> Vec<Arc<RgbImage>> {
        self.frames.iter().flatten().cloned().collect()
    }
    /// The client's depth map of frame `position`, when it was posted and read.
    pub fn depth_of(&self, position: usize) -> Option<&Plane> {
        self.depth.as_ref()?.get(position)?.as_ref()
    }
}

fn size_mismatch(what: String, size: (usize, usize), expected_what: String, expected: (usize, usize)) -> PipelineError {
    PipelineError::SizeMismatch {
        what,
        width: size.0 as u32,
        height: size.1 as u32,
        expected_what,
        expected_width: expected.0 as u32,
        expected_height: expected.1 as u32,
    }
}

/// Bytes a run holds per pixel of its frames besides its decoded images: the method's
/// planes and masks, and the pictures drawn at its end (a bound, not a measure).
pub const WORKING_BYTES_PER_PIXEL: u64 = 32;

/// What a batch will hold in memory, costed from its decision frame's header before
/// anything is decoded (the memory budget admits it against this).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchCost {
    /// While it decodes: the images it reads, each through a decoder's buffer of up to
    /// 8 bytes a pixel, and the run's working set.
    pub decoding: u64,
    /// Once decoded, until its run ends: the images kept (RGB frames 3 bytes a pixel,
    /// depth planes 4, the hazard mask 1) and the working set.
    pub running: u64,
}

/// The [`BatchCost`] of `input` when `reads` are decoded; an error when its counts or
/// its decision frame's header are wrong (as decoding would say).
pub fn batch_cost(input: &EncodedBatch, limits: DecodeLimits, reads: &Reads) -> Result<BatchCost, PipelineError> {
    let (width, height) = checked_frame_size(input, limits)?;
    let count = input.frames.len();
    let pixels = width as u64 * height as u64;
    let frames = reads.recent_frames.min(count) as u64;
    let depth = if input.depth.is_empty() {
        0
    } else {
        reads.depth_of.len() as u64
    };
    let mask = u64::from(input.hazard_mask.is_some());
    let motion = reads.motion_frames.min(count) as u64 * MOTION_BYTES_PER_PIXEL;
    let running = pixels * (3 * frames + 4 * depth + mask + motion + WORKING_BYTES_PER_PIXEL);
    let decoding = running + pixels * BYTES_PER_PIXEL_BUDGET * (frames + depth + mask);
    Ok(BatchCost { decoding, running })
}

/// The counts of `input` and its decision frame's size, checked against the limits (one
/// frame's and the batch's pixels) from the header alone.
fn checked_frame_size(input: &EncodedBatch, limits: DecodeLimits) -> Result<(u32, u32), PipelineError> {
    check_counts(input)?;
    let count = input.frames.len();
    let (_, decoder) = checked_decoder(&input.frames[count - 1], &format!("frame {count}"), limits)?;
    let (width, height) = decoder.dimensions();
    let pixels = width as u64 * height as u64 * count as u64;
    if pixels > limits.max_batch_pixels {
        return Err(PipelineError::BatchTooLarge {
            frames: count,
            width,
            height,
            pixels,
            limit: limits.max_batch_pixels,
        });
    }
    Ok((width, height))
}

/// Checks a batch's image counts, before anything is decoded: 1 to 16 frames,
/// and none or one depth map per frame.
pub fn check_counts(input: &EncodedBatch) -> Result<(), PipelineError> {
    let count = input.frames.len();
    if !(1..=MAX_FRAMES).contains(&count) {
        return Err(PipelineError::Count(format!(
            "a batch holds 1 to {MAX_FRAMES} frames, got {count}"
        )));
    }
    if !input.depth.is_empty() && input.depth.len() != count {
        return Err(PipelineError::Count(format!(
            "got {} depth maps for {count} frames; give none or exactly one per frame",
            input.depth.len()
        )));
    }
    Ok(())
}

/// Decodes and checks a whole batch: 1 to 16 frames of one size, depth maps
/// (none or one per frame) and the hazard mask of that same size. Only the
/// images in `reads` are decoded; the others are checked from their headers.
///
/// Images are named from 1 in errors: "frame 3" is the third frame,
/// "depth 2" the depth map of the second.
pub fn decode_batch(input: &EncodedBatch, limits: DecodeLimits, reads: &Reads) -> Result<Batch, PipelineError> {
    check_counts(input)?;
    // The batch's pixels, from the decision frame's header, before any frame decodes (a
    // header that does not read is said below, in batch order).
    if let Err(error @ PipelineError::BatchTooLarge { .. }) = checked_frame_size(input, limits) {
        return Err(error);
    }
    let count = input.frames.len();
    // Every image decodes on its own core; the checks below then run in
    // batch order, so the first problem reported is the same as in a
    // one-by-one decode.
    let mut jobs: Vec<(ImageKind, String, &[u8])> = Vec::with_capacity(2 * count + 1);
    jobs.extend(input.frames.iter().enumerate().map(|(i, b)| {
        let read = i + reads.recent_frames >= count;
        (ImageKind::Frame { read }, format!("frame {}", i + 1), &b[..])
    }));
    jobs.extend(input.depth.iter().enumerate().map(|(i, b)| {
        let read = reads.depth_of.contains(&i);
        (ImageKind::Depth { read }, format!("depth {}", i + 1), &b[..])
    }));
    if let Some(bytes) = &input.hazard_mask {
        jobs.push((ImageKind::Mask, "hazard mask".to_string(), &bytes[..]));
    }
    let decoded = parallel_map(&jobs, |(kind, what, bytes)| match kind {
        ImageKind::Frame { read: true } => decode_frame(bytes, what, limits).map(Decoded::Frame),
        ImageKind::Frame { read: false } => {
            checked_decoder(bytes, what, limits).map(|(_, d)| Decoded::Header(d.dimensions()))
        }
        ImageKind::Depth { read: true } => decode_depth(bytes, what, limits).map(Decoded::Depth),
        ImageKind::Depth { read: false } => depth_decoder(bytes, what, limits).map(|d| Decoded::Header(d.dimensions())),
        ImageKind::Mask => decode_mask(bytes, what, limits).map(Decoded::Mask),
    });

    let mut size: Option<(usize, usize)> = None;
    let mut frames: Vec<Option<Arc<RgbImage>>> = Vec::with_capacity(count);
    let mut maps: Vec<Option<Plane>> = Vec::with_capacity(input.depth.len());
    let mut hazard_mask = None;
    for ((kind, what, _), image) in jobs.into_iter().zip(decoded) {
        let image = image?;
        let found = match &image {
            Decoded::Frame(frame) => (frame.width() as usize, frame.height() as usize),
            Decoded::Depth(map) => (map.width, map.height),
            Decoded::Mask(mask) => (mask.width(), mask.height()),
            Decoded::Header((w, h)) => (*w as usize, *h as usize),
        };
        let expected = *size.get_or_insert(found);
        if found != expected {
            let expected_what = match kind {
                ImageKind::Frame { .. } => "frame 1".to_string(),
                ImageKind::Depth { .. } => format!("frame {}", maps.len() + 1),
                ImageKind::Mask => format!("the decision frame (frame {count})"),
            };
            return Err(size_mismatch(what, found, expected_what, expected));
        }
        match (kind, image) {
            (_, Decoded::Frame(frame)) => frames.push(Some(Arc::new(frame))),
            (_, Decoded::Depth(map)) => maps.push(Some(map)),
            (_, Decoded::Mask(mask)) => hazard_mask = Some(mask),
            (ImageKind::Frame { .. }, Decoded::Header(_)) => frames.push(None),
            (_, Decoded::Header(_)) => maps.push(None),
        }
    }
    let (width, height) = size.expect("a batch has at least one frame");
    Ok(Batch {
        width,
        height,
        frames,
        depth: (!maps.is_empty()).then_some(maps),
        hazard_mask,
    })
}

#[derive(Clone, Copy)]
enum ImageKind {
    /// `read`: decoded, else checked from its header.
    Frame {
        read: bool,
    },
    Depth {
        read: bool,
    },
    Mask,
}

enum Decoded {
    Frame(RgbImage),
    Depth(Plane),
    Mask(Mask),
    /// Checked from its header only: its size.
    Header((u32, u32)),
}

#[cfg(test)]
mod test_images;

#[cfg(test)]
mod tests {
    use super::test_images::*;
    use super::*;
    use image::ExtendedColorType;

    fn limits() -> DecodeLimits {
        DecodeLimits::default()
    }

    fn batch(frames: Vec<Bytes>, depth: Vec<Bytes>, hazard_mask: Option<Bytes>) -> EncodedBatch {
        EncodedBatch {
            frames,
            depth,
            hazard_mask,
        }
    }

    fn decode_all(input: &EncodedBatch) -> Result<Batch, PipelineError> {
        decode_batch(input, limits(), &Reads::everything(input.frames.len()))
    }

    #[test]
    fn a_batch_over_its_pixel_limit_is_refused_from_a_header_before_decoding() {
        let limits = DecodeLimits {
            max_batch_pixels: 100,
            ..DecodeLimits::default()
        };
        // Two 10×6 frames: 120 pixels. The first does not decode: the limit is found first.
        let input = batch(vec![Bytes::from_static(b"not an image"), rgb_png(10, 6)], vec![], None);
        let expected = PipelineError::BatchTooLarge {
            frames: 2,
            width: 10,
            height: 6,
            pixels: 120,
            limit: 100,
        };
        assert_eq!(
            decode_batch(&input, limits, &Reads::everything(2)).unwrap_err(),
            expected
        );
        assert_eq!(batch_cost(&input, limits, &Reads::everything(2)).unwrap_err(), expected);
        assert!(expected.to_string().contains("--max-batch-pixels"));
        let one = batch(vec![rgb_png(10, 6)], vec![], None);
        assert!(batch_cost(&one, limits, &Reads::everything(1)).is_ok());
    }

    #[test]
    fn the_cost_counts_what_the_method_reads_and_its_working_set() {
        let input = batch(
            vec![rgb_png(10, 10), rgb_png(10, 10)],
            vec![gray_png(10, 10, 1), gray_png(10, 10, 2)],
            None,
        );
        let lean = Reads {
            recent_frames: 1,
            motion_frames: 0,
            depth_of: vec![1],
        };
        let cost = batch_cost(&input, limits(), &lean).unwrap();
        assert_eq!(cost.running, 100 * (3 + 4 + WORKING_BYTES_PER_PIXEL));
        assert_eq!(cost.decoding, cost.running + 100 * BYTES_PER_PIXEL_BUDGET * 2);
        let everything = batch_cost(&input, limits(), &Reads::everything(2)).unwrap();
        assert_eq!(everything.running, 100 * (6 + 8 + WORKING_BYTES_PER_PIXEL));
        // Motion over both frames holds its grids of each beside the frames.
        let moving = Reads {
            recent_frames: 2,
            motion_frames: 2,
            depth_of: vec![1],
        };
        let cost = batch_cost(&input, limits(), &moving).unwrap();
        assert_eq!(
            cost.running,
            100 * (6 + 4 + 2 * MOTION_BYTES_PER_PIXEL + WORKING_BYTES_PER_PIXEL)
        );
    }

    #[test]
    fn a_method_that_reads_the_decision_frame_decodes_only_it_and_its_depth() {
        let input = batch(
            vec![rgb_png(6, 4), rgb_png(6, 4), rgb_png(6, 4)],
            vec![gray_png(6, 4, 1), gray_png(6, 4, 2), gray_png(6, 4, 3)],
            None,
        );
        let reads = Reads {
            recent_frames: 1,
            motion_frames: 0,
            depth_of: vec![2],
        };
        let b = decode_batch(&input, limits(), &reads).unwrap();
        assert_eq!(b.frame_count(), 3);
        assert!(b.frames[0].is_none() && b.frames[1].is_none());
        assert_eq!(b.decision_frame().unwrap().dimensions(), (6, 4));
        assert_eq!(b.decoded_frames().len(), 1);
        assert!(b.depth_of(0).is_none() && b.depth_of(1).is_none());
        assert_eq!(b.depth_of(2).unwrap().data[0], 3.0);
    }

    #[test]
    fn a_method_that_reads_only_the_depth_decodes_no_frame() {
        let input = batch(
            vec![rgb_png(6, 4), rgb_png(6, 4)],
            vec![gray_png(6, 4, 1), gray_png(6, 4, 2)],
            None,
        );
        let depth_only = Reads {
            recent_frames: 0,
            motion_frames: 0,
            depth_of: vec![1],
        };
        let b = decode_batch(&input, limits(), &depth_only).unwrap();
        assert!(b.decision_frame().is_none() && b.decoded_frames().is_empty());
        assert_eq!((b.width(), b.height()), (6, 4), "the size comes from the headers");
        assert_eq!(b.depth_of(1).unwrap().data[0], 2.0);
        let cost = batch_cost(&input, limits(), &depth_only).unwrap();
        assert_eq!(cost.running, 24 * (4 + WORKING_BYTES_PER_PIXEL));
        // The decision frame's header is still checked: a hollow one passes, a broken one is named.
        let hollow = batch(vec![rgb_png(6, 4), Bytes::from(png_header_only(6, 4))], vec![], None);
        assert!(decode_batch(&hollow, limits(), &depth_only).is_ok());
        let broken = batch(vec![rgb_png(6, 4), Bytes::from_static(b"nope")], vec![], None);
        let err = decode_batch(&broken, limits(), &depth_only).unwrap_err();
        assert!(err.to_string().contains("frame 2"), "{err}");
    }

    #[test]
    fn images_not_read_are_still_checked_from_their_headers() {
        let decision_only = Reads {
            recent_frames: 1,
            motion_frames: 0,
            depth_of: vec![1],
        };
        let frames = |first: Bytes| vec![first, rgb_png(6, 4)];
        let err = decode_batch(&batch(frames(rgb_png(5, 4)), vec![], None), limits(), &decision_only).unwrap_err();
        assert!(
            err.to_string().starts_with("frame 2 is 6x4, but frame 1 is 5x4"),
            "{err}"
        );
        let err = decode_batch(
            &batch(frames(Bytes::from_static(b"nope")), vec![], None),
            limits(),
            &decision_only,
        )
        .unwrap_err();
        assert!(err.to_string().contains("frame 1"), "{err}");
        let colour_depth = vec![rgb_png(6, 4), gray_png(6, 4, 0)];
        let err = decode_batch(
            &batch(frames(rgb_png(6, 4)), colour_depth, None),
            limits(),
            &decision_only,
        )
        .unwrap_err();
        assert!(
            matches!(err, PipelineError::NotGrayscale { .. }) && err.to_string().contains("depth 1"),
            "{err}"
        );
        // Pixel data is what a header check does not read: an unread frame with a sound
        // header is stored as posted; read, the same bytes are refused.
        let hollow = Bytes::from(png_header_only(6, 4));
        let input = batch(frames(hollow), vec![], None);
        assert!(decode_batch(&input, limits(), &decision_only).is_ok());
        assert!(decode_all(&input).is_err());
    }

    #[test]
    fn a_valid_batch_decodes_with_its_depth_and_mask() {
        let input = batch(
            vec![rgb_png(6, 4), rgb_png(6, 4)],
            vec![gray_png(6, 4, 1), gray_png(6, 4, 2)],
            Some(gray_png(6, 4, 255)),
        );
        let b = decode_all(&input).unwrap();
        assert_eq!((b.width(), b.height(), b.frames.len()), (6, 4, 2));
        assert_eq!(b.depth_of(1).unwrap().data[0], 2.0);
        assert_eq!(b.hazard_mask.unwrap().count(), 24);
        let b = decode_all(&batch(vec![rgb_png(6, 4)], vec![], None)).unwrap();
        assert!(b.depth.is_none() && b.hazard_mask.is_none());
    }

    #[test]
    fn frame_counts_outside_1_to_16_are_refused() {
        assert!(matches!(
            decode_all(&batch(vec![], vec![], None)),
            Err(PipelineError::Count(_))
        ));
        let many = vec![rgb_png(2, 2); 17];
        let err = decode_all(&batch(many, vec![], None)).unwrap_err();
        assert!(err.to_string().contains("17"), "{err}");
    }

    #[test]
    fn frames_of_different_sizes_are_refused_naming_the_frame() {
        let input = batch(vec![rgb_png(6, 4), rgb_png(6, 4), rgb_png(5, 4)], vec![], None);
        let err = decode_all(&input).unwrap_err();
        assert!(matches!(err, PipelineError::SizeMismatch { .. }));
        assert!(
            err.to_string().starts_with("frame 3 is 5x4, but frame 1 is 6x4"),
            "{err}"
        );
    }

    #[test]
    fn depth_counts_other_than_none_or_one_per_frame_are_refused() {
        let input = batch(vec![rgb_png(6, 4), rgb_png(6, 4)], vec![gray_png(6, 4, 0)], None);
        let err = decode_all(&input).unwrap_err();
        assert!(matches!(err, PipelineError::Count(_)));
        assert!(err.to_string().contains("1 depth maps for 2 frames"), "{err}");
    }

    #[test]
    fn a_depth_map_of_another_size_than_its_frame_is_refused() {
        let input = batch(
            vec![rgb_png(6, 4), rgb_png(6, 4)],
            vec![gray_png(6, 4, 0), gray_png(4, 6, 0)],
            None,
        );
        let err = decode_all(&input).unwrap_err();
        assert!(
            err.to_string().starts_with("depth 2 is 4x6, but frame 2 is 6x4"),
            "{err}"
        );
    }

    #[test]
    fn a_hazard_mask_of_another_size_is_refused() {
        let input = batch(vec![rgb_png(6, 4)], vec![], Some(gray_png(6, 5, 0)));
        let err = decode_all(&input).unwrap_err();
        assert!(err.to_string().starts_with("hazard mask is 6x5"), "{err}");
    }

    #[test]
    fn an_undecodable_depth_map_is_named() {
        let input = batch(vec![rgb_png(6, 4)], vec![Bytes::from_static(b"nope")], None);
        let err = decode_all(&input).unwrap_err();
        assert!(err.to_string().starts_with("depth 1 is not a decodable"), "{err}");
    }

    #[test]
    fn a_bomb_of_each_format_is_refused_from_its_header() {
        // Each claims more pixels than --max-frame-pixels in a few dozen bytes.
        for (format, bytes) in [
            ("png", png_header_only(60_000, 60_000)),
            ("jpeg", jpeg_header_only(60_000, 60_000)),
            ("webp", webp_header_only(16_384, 16_384)),
        ] {
            let err = decode_frame(&bytes, "frame 1", limits()).unwrap_err();
            assert!(matches!(err, PipelineError::TooLarge { .. }), "{format}: {err}");
            let input = batch(vec![Bytes::from(bytes.clone())], vec![], None);
            let err = batch_cost(&input, limits(), &Reads::everything(1)).unwrap_err();
            assert!(matches!(err, PipelineError::TooLarge { .. }), "{format}: {err}");
        }
    }

    #[test]
    fn a_bomb_within_the_pixel_limit_is_costed_from_its_header_at_its_decoded_size() {
        // 6000×6000 of one colour: a few dozen kilobytes that decode to 108 MB.
        let solid = png(6_000, 6_000, ExtendedColorType::L8, &vec![0; 36_000_000]);
        assert!(solid.len() < 200_000, "{} bytes", solid.len());
        let input = batch(vec![solid.clone(); 16], vec![], None);
        let cost = batch_cost(&input, limits(), &Reads::everything(16)).unwrap_err();
        assert!(
            matches!(
                cost,
                PipelineError::BatchTooLarge {
                    pixels: 576_000_000,
                    ..
                }
            ),
            "{cost}"
        );
        let input = batch(vec![solid; 2], vec![], None);
        let cost = batch_cost(&input, limits(), &Reads::everything(2)).unwrap();
        assert!(cost.running >= 2 * 108_000_000, "{cost:?}");
        assert!(cost.decoding > cost.running);
    }

    /// One change to an image's bytes: a byte overwritten, a cut, or bytes put in.
    #[derive(Debug, Clone)]
    enum Mutation {
        Set(usize, u8),
        Truncate(usize),
        Insert(usize, Vec<u8>),
    }

    fn mutation() -> impl proptest::strategy::Strategy<Value = Mutation> {
        use proptest::prelude::*;
        prop_oneof![
            4 => (any::<usize>(), any::<u8>()).prop_map(|(at, byte)| Mutation::Set(at, byte)),
            1 => any::<usize>().prop_map(Mutation::Truncate),
            1 => (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..16)).prop_map(|(at, b)| Mutation::Insert(at, b)),
        ]
    }

    fn mutated(mut bytes: Vec<u8>, mutations: &[Mutation]) -> Vec<u8> {
        for m in mutations {
            let len = bytes.len().max(1);
            match m {
                Mutation::Set(at, byte) if !bytes.is_empty() => bytes[at % len] = *byte,
                Mutation::Set(..) => {}
                Mutation::Truncate(at) => bytes.truncate(at % len),
                Mutation::Insert(at, inserted) => {
                    let at = at % len;
                    bytes.splice(at.min(bytes.len())..at.min(bytes.len()), inserted.iter().copied());
                }
            }
        }
        bytes
    }

    /// Every reader of outside image bytes, on `bytes` as frame 1 and depth 1 of a batch
    /// beside a good frame: none panics, each error names the image, and what decodes
    /// keeps to the limits.
    fn every_reader_copes_with(bytes: &[u8]) -> Result<(), proptest::test_runner::TestCaseError> {
        use proptest::prop_assert;
        let tight = DecodeLimits {
            max_pixels: 4_096,
            max_batch_pixels: 8_192,
        };
        let named = |result: Result<(), PipelineError>, what: &str| match result {
            Ok(()) => Ok(()),
            Err(e) => {
                prop_assert!(e.to_string().contains(what), "{e} does not name {what}");
                Ok(())
            }
        };
        named(
            decode_frame(bytes, "frame 1", tight).map(|f| assert!(f.len() <= 3 * 4_096)),
            "frame 1",
        )?;
        named(
            decode_depth(bytes, "depth 1", tight).map(|d| assert!(d.data.len() <= 4_096)),
            "depth 1",
        )?;
        named(decode_mask(bytes, "hazard mask", tight).map(drop), "hazard mask")?;
        let good = rgb_png(16, 12);
        let frames = batch(vec![Bytes::copy_from_slice(bytes), good.clone()], vec![], None);
        named(batch_cost(&frames, tight, &Reads::everything(2)).map(drop), "frame")?;
        named(decode_batch(&frames, tight, &Reads::everything(2)).map(drop), "frame 1")?;
        let depth = batch(vec![good], vec![Bytes::copy_from_slice(bytes)], None);
        named(decode_batch(&depth, tight, &Reads::everything(1)).map(drop), "depth 1")?;
        Ok(())
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(192))]

        #[test]
        fn mutated_images_of_every_format_are_decoded_or_refused_by_name(
            format in 0usize..5,
            mutations in proptest::collection::vec(mutation(), 1..6),
        ) {
            let base = match format {
                0 => rgb_png(16, 12).to_vec(),
                1 => depth16_png(16, 12),
                2 => jpeg(16, 12),
                3 => webp(16, 12),
                _ => png_header_only(16, 12),
            };
            every_reader_copes_with(&mutated(base, &mutations))?;
        }

        #[test]
        fn bytes_behind_a_real_signature_are_decoded_or_refused_by_name(
            signature in proptest::sample::select(vec![
                b"\x89PNG\r\n\x1a\n".to_vec(),
                vec![0xff, 0xd8, 0xff],
                b"RIFF\0\0\0\0WEBPVP8L".to_vec(),
                b"RIFF\0\0\0\0WEBPVP8 ".to_vec(),
                Vec::new(),
            ]),
            tail in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..200),
        ) {
            every_reader_copes_with(&[signature, tail].concat())?;
        }
    }

    #[test]
    fn the_first_problem_in_batch_order_is_reported() {
        let frames = vec![rgb_png(6, 4), Bytes::from_static(b"junk"), rgb_png(6, 4)];
        let depth = vec![gray_png(5, 4, 1), gray_png(6, 4, 1), gray_png(6, 4, 1)];
        let err = decode_all(&batch(frames, depth, None)).unwrap_err().to_string();
        assert!(err.starts_with("frame 2 "), "{err}");
    }
}
