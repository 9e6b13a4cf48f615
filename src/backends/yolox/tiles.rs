//! Tiling for small objects: a frame much larger than the model's input
//! loses them in the shrink, so overlapping square tiles are looked at too,
//! each letterboxed into the input on its own. A box cut by a tile's inner
//! border is only part of its object; with the overlap, the object lies
//! whole in a neighbouring tile (or is large enough for the whole-frame
//! pass), so such boxes are dropped before the passes are merged.

use super::letterbox::Region;

/// The share of a tile its neighbour also covers.
pub const OVERLAP: f64 = 0.25;
/// The most tiles of one frame: a larger frame gets larger tiles, so a detection pass
/// costs at most this many inferences more than the whole-frame one.
pub const MAX_TILES: usize = 24;
/// How near an inner tile border (in frame pixels) a box counts as cut by it.
pub const BORDER_MARGIN: f64 = 2.0;

/// Start offsets of tiles of `side` along an axis of `length`, evenly spread, the first
/// at 0 and the last at the end, neighbours overlapping by at least [`OVERLAP`].
fn starts(length: u32, side: u32) -> Vec<u32> {
    if length <= side {
        return vec![0];
    }
    let advance = side as f64 * (1.0 - OVERLAP);
    let count = ((length - side) as f64 / advance).ceil() as u32 + 1;
    (0..count)
        .map(|i| ((length - side) as f64 * i as f64 / (count - 1) as f64).round() as u32)
        .collect()
}

/// The tiles of a `width × height` frame for tiles of `side` pixels (0: none). A frame
/// that fits one tile gets none: the whole-frame pass sees it at least as sharply.
pub fn tiles(width: u32, height: u32, side: u32) -> Vec<Region> {
    if side == 0 || (width <= side && height <= side) {
        return Vec::new();
    }
    let mut side = side;
    loop {
        let (xs, ys) = (starts(width, side), starts(height, side));
        if xs.len() * ys.len() <= MAX_TILES {
            return ys
                .iter()
                .flat_map(|&y| {
                    xs.iter().map(move |&x| Region {
                        x,
                        y,
                        width: side.min(width),
                        height: side.min(height),
                    })
                })
                .collect();
        }
        side += side / 4;
    }
}

/// Whether `bbox` touches a border of `tile` that is not the frame's border.
pub fn cut_by_inner_border(bbox: &[f64; 4], tile: Region, width: u32, height: u32) -> bool {
    let (left, top) = (tile.x as f64, tile.y as f64);
    let (right, bottom) = ((tile.x + tile.width) as f64, (tile.y + tile.height) as f64);
    (tile.x > 0 && bbox[0] <= left + BORDER_MARGIN)
        || (tile.y > 0 && bbox[1] <= top + BORDER_MARGIN)
        || (tile.x + tile.width < width && bbox[2] >= right - BORDER_MARGIN)
        || (tile.y + tile.height < height && bbox[3] >= bottom - BORDER_MARGIN)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_that_fits_one_tile_or_no_tiling_gets_none() {
        assert!(tiles(416, 416, 416).is_empty());
        assert!(tiles(400, 300, 416).is_empty());
        assert!(tiles(1920, 1080, 0).is_empty());
    }

    #[test]
    fn tiles_cover_the_frame_with_overlap_from_edge_to_edge() {
        let found = tiles(1280, 720, 416);
        // Along x: ⌈(1280 − 416) / 312⌉ + 1 = 4 tiles; along y: ⌈304 / 312⌉ + 1 = 2.
        assert_eq!(found.len(), 8);
        let xs: Vec<u32> = found.iter().filter(|t| t.y == 0).map(|t| t.x).collect();
        assert_eq!(xs, [0, 288, 576, 864]);
        assert_eq!(found.last().unwrap().y, 720 - 416);
        for pair in xs.windows(2) {
            assert!(416 - (pair[1] - pair[0]) >= (416.0 * OVERLAP) as u32);
        }
        assert!(found.iter().all(|t| t.x + t.width <= 1280 && t.y + t.height <= 720));
    }

    #[test]
    fn a_long_strip_is_tiled_along_its_length_only() {
        let found = tiles(2000, 300, 416);
        assert!(found.iter().all(|t| t.y == 0 && t.height == 300 && t.width == 416));
        assert_eq!(found.last().unwrap().x, 2000 - 416);
    }

    #[test]
    fn a_huge_frame_gets_larger_tiles_not_more() {
        let found = tiles(7000, 5000, 416);
        assert!(found.len() <= MAX_TILES, "{}", found.len());
        assert!(found[0].width > 416);
        assert_eq!(found.last().unwrap().x + found.last().unwrap().width, 7000);
    }

    #[test]
    fn only_inner_borders_cut() {
        let tile = Region {
            x: 0,
            y: 304,
            width: 416,
            height: 416,
        };
        // At the frame's left and bottom borders: whole.
        assert!(!cut_by_inner_border(&[0.0, 400.0, 50.0, 720.0], tile, 1280, 720));
        // At the tile's top (inner) and right (inner) borders: cut.
        assert!(cut_by_inner_border(&[10.0, 305.0, 50.0, 400.0], tile, 1280, 720));
        assert!(cut_by_inner_border(&[380.0, 400.0, 415.0, 450.0], tile, 1280, 720));
        assert!(!cut_by_inner_border(&[100.0, 400.0, 200.0, 500.0], tile, 1280, 720));
    }
}
