//! Candidate drop zones in metres: with a camera, a candidate is a disk of
//! the drop radius on the ground, on a hexagonal lattice of the ground
//! plane, scored by the safe pixels its projection covers in the decision
//! frame. Every candidate carries its place on the ground.

use std::cmp::Ordering;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::bits::BitMask;
use super::camera::{CameraModel, GroundPoint};
use super::candidates::Candidate;
use super::Mask;

/// Boundary points checked to tell that a disk's projection lies wholly inside the frame.
const BOUNDARY_POINTS: usize = 48;
/// Disks whose projection is narrower than this many pixels across are not scored.
const MIN_PROJECTED_RADIUS_PX: f64 = 2.0;
/// The lattice covers at most this much ground ahead and to the sides, metres.
const MAX_RANGE_M: f64 = 1000.0;

/// Where a candidate, zone or pad lies on the ground (docs/geometry.md's ground frame).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct GroundFigures {
    /// Centre in the ground frame: metres to the right of and ahead of the point below the camera.
    pub right_m: f64,
    pub forward_m: f64,
    /// Horizontal distance of the centre from the point below the camera.
    pub distance_m: f64,
    /// Radius of the disk on the ground.
    pub radius_m: f64,
    /// Horizontal distance from the centre to the nearest unsafe ground point the frame
    /// shows; null when the frame shows none.
    pub clearance_m: Option<f64>,
    /// North and east of the point below the camera, with the camera's `yaw_deg`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub north_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub east_m: Option<f64>,
    /// WGS-84 position, with the camera's `yaw_deg` and `position`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lat_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lon_deg: Option<f64>,
    /// Horizontal distance from the pad's centre, when the pad is known.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pad_distance_m: Option<f64>,
}

/// Where the pad lies on the ground (`result.pad.ground`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PadGround {
    pub right_m: f64,
    pub forward_m: f64,
    pub distance_m: f64,
    /// The pad's side on the ground: the mean of its box's width and depth measured there, metres.
    pub size_m: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub north_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub east_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lat_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lon_deg: Option<f64>,
}

impl PadGround {
    /// Half the pad's diagonal on the ground: the drop radius the pad sets.
    pub fn radius_m(&self) -> f64 {
        self.size_m / std::f64::consts::SQRT_2
    }
}

/// The pad box `[x, y, w, h]` on the ground; None when its centre or edges are not on the ground.
pub fn pad_ground(camera: &CameraModel, [x, y, w, h]: [f64; 4]) -> Option<PadGround> {
    let (cx, cy) = (x + w / 2.0, y + h / 2.0);
    let centre = camera.ground_point(cx, cy)?;
    let span = |a: (f64, f64), b: (f64, f64)| -> Option<f64> {
        let (p, q) = (camera.ground_point(a.0, a.1)?, camera.ground_point(b.0, b.1)?);
        Some((p.right_m - q.right_m).hypot(p.forward_m - q.forward_m))
    };
    let width_m = span((x, cy), (x + w, cy))?;
    let depth_m = span((cx, y), (cx, y + h))?;
    let (north_m, east_m) = camera.north_east(centre).unzip();
    let (lat_deg, lon_deg) = camera.geographic(centre).map(|g| (g.lat_deg, g.lon_deg)).unzip();
    Some(PadGround {
        right_m: centre.right_m,
        forward_m: centre.forward_m,
        distance_m: centre.distance_m(),
        size_m: (width_m + depth_m) / 2.0,
        north_m,
        east_m,
        lat_deg,
        lon_deg,
    })
}

/// The ground points of the unsafe pixels that border safe ones, bucketed
/// on a square grid over a region of the ground, so the nearest to any point
/// is found by a few cells.
pub struct Hazards {
    /// The ground point of cell `(0, 0)`'s corner.
    origin: (f64, f64),
    cell_m: f64,
    nx: usize,
    ny: usize,
    /// Cell `(i, j)`'s points are `points[starts[c]..starts[c + 1]]`, `c = j·nx + i`.
    starts: Vec<u32>,
    points: Vec<GroundPoint>,
    /// The smallest and largest cell keys holding points.
    lo: (i64, i64),
    hi: (i64, i64),
}

/// At most this many cells a side.
const GRID_SIDE: usize = 512;

impl Hazards {
    /// The borders of `unsafe_bits` on the ground within `region` (`right_lo,
    /// right_hi, forward_lo, forward_hi`), in cells of `cell_m` (at most
    /// [`GRID_SIDE`] + 1 a side: a caller's cell is coarse enough for the region).
    fn within(
        unsafe_bits: &BitMask,
        camera: &CameraModel,
        cell_m: f64,
        (rl, rh, fl, fh): (f64, f64, f64, f64),
    ) -> Self {
        let nx = (((rh - rl) / cell_m).ceil() as usize + 1).clamp(1, GRID_SIDE + 1);
        let ny = (((fh - fl) / cell_m).ceil() as usize + 1).clamp(1, GRID_SIDE + 1);
        let (mut lo, mut hi) = ((i64::MAX, i64::MAX), (i64::MIN, i64::MIN));
        // The points with their cells, then sorted into the cells by counting.
        let mut found: Vec<(u32, GroundPoint)> = Vec::new();
        let mut starts = vec![0u32; nx * ny + 1];
        unsafe_bits.for_each_border(|x, y| {
            let Some(p) = camera.ground_point(x as f64, y as f64) else {
                return;
            };
            let (i, j) = (
                ((p.right_m - rl) / cell_m).floor(),
                ((p.forward_m - fl) / cell_m).floor(),
            );
            if !(i >= 0.0 && j >= 0.0 && (i as usize) < nx && (j as usize) < ny) {
                return;
            }
            let (i, j) = (i as i64, j as i64);
            lo = (lo.0.min(i), lo.1.min(j));
            hi = (hi.0.max(i), hi.1.max(j));
            let cell = j as usize * nx + i as usize;
            starts[cell + 1] += 1;
            found.push((cell as u32, p));
        });
        for c in 0..nx * ny {
            starts[c + 1] += starts[c];
        }
        let mut next = starts.clone();
        let mut points = vec![
            GroundPoint {
                right_m: 0.0,
                forward_m: 0.0
            };
            found.len()
        ];
        for (cell, p) in found {
            let at = &mut next[cell as usize];
            points[*at as usize] = p;
            *at += 1;
        }
        Self {
            origin: (rl, fl),
            cell_m,
            nx,
            ny,
            starts,
            points,
            lo,
            hi,
        }
    }

    /// The points of cell `(i, j)`; none off the grid.
    fn cell(&self, i: i64, j: i64) -> &[GroundPoint] {
        if i < 0 || j < 0 || i as usize >= self.nx || j as usize >= self.ny {
            return &[];
        }
        let c = j as usize * self.nx + i as usize;
        &self.points[self.starts[c] as usize..self.starts[c + 1] as usize]
    }

    /// The cell `p` lies in (perhaps off the grid).
    fn key(&self, p: GroundPoint) -> (i64, i64) {
        (
            ((p.right_m - self.origin.0) / self.cell_m).floor() as i64,
            ((p.forward_m - self.origin.1) / self.cell_m).floor() as i64,
        )
    }

    /// Horizontal distance from `p` to the nearest hazard border (None when there is
    /// none), searching only the rings of cells around `p` in `rings` (where another
    /// estimate says the nearest point lies; `0..=i64::MAX` searches them all).
    fn clearance_within(&self, p: GroundPoint, rings: std::ops::RangeInclusive<i64>) -> Option<f64> {
        let (first, last) = (*rings.start(), *rings.end());
        if self.points.is_empty() {
            return None;
        }
        let key = self.key(p);
        // The smallest squared distance so far.
        let mut best = f64::INFINITY;
        // Rings of cells around p's: a point in ring k lies at least (k - 1) cells away.
        for ring in first.. {
            let nearest = ((ring - 1).max(0) as f64 * self.cell_m).powi(2);
            if nearest > best {
                break;
            }
            // The ring's cells: its top and bottom rows, then its sides between them.
            let rows = (-ring..=ring).flat_map(|dx| [(dx, -ring), (dx, ring)]);
            let sides = (1 - ring..ring).flat_map(|dy| [(-ring, dy), (ring, dy)]);
            for (dx, dy) in rows.chain(sides) {
                for q in self.cell(key.0 + dx, key.1 + dy) {
                    let (a, b) = (q.right_m - p.right_m, q.forward_m - p.forward_m);
                    best = best.min(a * a + b * b);
                }
            }
            let covered = key.0 - ring <= self.lo.0
                && key.0 + ring >= self.hi.0
                && key.1 - ring <= self.lo.1
                && key.1 + ring >= self.hi.1;
            if covered || ring >= last {
                break;
            }
        }
        best.is_finite().then(|| best.sqrt())
    }
}

/// The distance from every cell of a ground grid to the nearest hazard
/// border point, to order candidates by clearance in constant time a query
/// (exact to the cell size; the candidates reported are measured exactly).
struct ClearanceGrid {
    origin: (f64, f64),
    cell_m: f64,
    nx: usize,
    ny: usize,
    /// Metres from each cell's centre to the nearest cell holding a border point; infinite when none.
    distance: Vec<f64>,
}

impl ClearanceGrid {
    fn new(hazards: &Hazards) -> Self {
        let (nx, ny, cell_m) = (hazards.nx, hazards.ny, hazards.cell_m);
        // Squared distances in cells: 0 at a cell holding a border point, a large finite value elsewhere.
        const FAR: f64 = 1e12;
        let mut squared: Vec<f64> = hazards
            .starts
            .windows(2)
            .map(|w| if w[1] > w[0] { 0.0 } else { FAR })
            .collect();
        let mut line = Vec::new();
        let mut out = Vec::new();
        for j in 0..ny {
            line.clear();
            line.extend_from_slice(&squared[j * nx..(j + 1) * nx]);
            squared_distance_1d(&line, &mut out);
            squared[j * nx..(j + 1) * nx].copy_from_slice(&out);
        }
        for i in 0..nx {
            line.clear();
            line.extend((0..ny).map(|j| squared[j * nx + i]));
            squared_distance_1d(&line, &mut out);
            for (j, d) in out.iter().enumerate() {
                squared[j * nx + i] = *d;
            }
        }
        let distance = squared
            .into_iter()
            .map(|d| {
                if d >= FAR / 2.0 {
                    f64::INFINITY
                } else {
                    d.sqrt() * cell_m
                }
            })
            .collect();
        Self {
            origin: hazards.origin,
            cell_m,
            nx,
            ny,
            distance,
        }
    }

    /// The distance at `p`'s cell (infinite off the grid or without hazards).
    fn at(&self, p: GroundPoint) -> f64 {
        let (i, j) = (
            (p.right_m - self.origin.0) / self.cell_m,
            (p.forward_m - self.origin.1) / self.cell_m,
        );
        if i < 0.0 || j < 0.0 || i as usize >= self.nx || j as usize >= self.ny {
            return f64::INFINITY;
        }
        self.distance[j as usize * self.nx + i as usize]
    }
}

/// The squared distance transform of one line (Felzenszwalb and Huttenlocher):
/// `out[q] = min_p (q - p)² + f[p]`.
fn squared_distance_1d(f: &[f64], out: &mut Vec<f64>) {
    let n = f.len();
    out.clear();
    out.resize(n, 0.0);
    if n == 0 {
        return;
    }
    let mut hull = vec![0usize; n];
    let mut bounds = vec![0f64; n + 1];
    let mut k = 0usize;
    bounds[0] = f64::NEG_INFINITY;
    bounds[1] = f64::INFINITY;
    for q in 1..n {
        let parabola = |p: usize| f[p] + (p * p) as f64;
        let mut s;
        loop {
            let p = hull[k];
            s = (parabola(q) - parabola(p)) / (2.0 * (q - p) as f64);
            if s <= bounds[k] {
                k -= 1;
            } else {
                break;
            }
        }
        k += 1;
        hull[k] = q;
        bounds[k] = s;
        bounds[k + 1] = f64::INFINITY;
    }
    k = 0;
    for (q, o) in out.iter_mut().enumerate() {
        while bounds[k + 1] < q as f64 {
            k += 1;
        }
        let p = hull[k];
        *o = (q as f64 - p as f64).powi(2) + f[p];
    }
}

/// A scored ground disk before it is a [`Candidate`].
struct Disk {
    index: usize,
    centre: GroundPoint,
    pixel: (f64, f64),
    r_px: f64,
    safe_ratio: f64,
    area_px: usize,
}

/// The first `top_k` feasible ground disks of radius `radius_m` over
/// `unsafe_mask`, in the metric heuristic order (safe ratio, then clearance,
/// then nearness to the frame centre, then lattice index), each with its `ground`.
pub fn feasible_ground_candidates(
    unsafe_mask: &Mask,
    camera: &CameraModel,
    radius_m: f64,
    eta: f64,
    top_k: usize,
    pad: Option<&PadGround>,
) -> Vec<Candidate> {
    let (width, height) = (unsafe_mask.width(), unsafe_mask.height());
    let Some(region) = visible_ground(camera, width, height, radius_m) else {
        return Vec::new();
    };
    // Cells of a quarter radius, coarser on a ground too wide for GRID_SIDE of them.
    let extent = (region.1 - region.0).max(region.3 - region.2);
    let cell_m = (radius_m / 4.0).max(extent / GRID_SIDE as f64).max(1e-3);
    let unsafe_bits = BitMask::from_mask(unsafe_mask);
    let hazards = Hazards::within(&unsafe_bits, camera, cell_m, region);
    let grid = ClearanceGrid::new(&hazards);
    let frame_distance = |c: &Candidate| {
        let dx = c.cx - (width as f64 - 1.0) / 2.0;
        let dy = c.cy - (height as f64 - 1.0) / 2.0;
        dx.hypot(dy)
    };
    let order = |a: &Candidate, b: &Candidate| -> Ordering {
        let clearance = |c: &Candidate| c.ground.as_ref().and_then(|g| g.clearance_m).unwrap_or(f64::INFINITY);
        b.safe_ratio
            .total_cmp(&a.safe_ratio)
            .then(clearance(b).total_cmp(&clearance(a)))
            .then(frame_distance(a).total_cmp(&frame_distance(b)))
            .then(a.index.cmp(&b.index))
    };
    let mut kept: Vec<Candidate> = Vec::new();
    for disk in ground_lattice(&unsafe_bits, camera, radius_m, region) {
        if disk.area_px == 0 || disk.safe_ratio.is_nan() || disk.safe_ratio < eta {
            continue;
        }
        let near = grid.at(disk.centre);
        kept.push(candidate(
            &disk,
            camera,
            radius_m,
            near.is_finite().then_some(near),
            pad,
        ));
        if kept.len() >= 2 * top_k.max(1) {
            kept.sort_by(order);
            kept.truncate(top_k);
        }
    }
    kept.sort_by(order);
    kept.truncate(top_k);
    // The candidates answered get their clearance measured exactly, searching just past
    // where the grid found the nearest border.
    for c in &mut kept {
        if let Some(g) = c.ground.as_mut() {
            let centre = GroundPoint {
                right_m: g.right_m,
                forward_m: g.forward_m,
            };
            // The grid's distance is between cell centres, within two cells of the true
            // one; a point d away lies in the ring of cells d/√2 to d cells out.
            let rings = g.clearance_m.map_or(0..=i64::MAX, |d| {
                let (near, far) = ((d / cell_m) / std::f64::consts::SQRT_2, d / cell_m);
                (near.floor() as i64 - 2).max(0)..=far.ceil() as i64 + 3
            });
            g.clearance_m = hazards.clearance_within(centre, rings);
        }
    }
    kept.sort_by(order);
    kept
}

fn candidate(
    disk: &Disk,
    camera: &CameraModel,
    radius_m: f64,
    clearance_m: Option<f64>,
    pad: Option<&PadGround>,
) -> Candidate {
    Candidate {
        index: disk.index,
        cx: disk.pixel.0,
        cy: disk.pixel.1,
        r: disk.r_px,
        safe_ratio: disk.safe_ratio,
        area_px: disk.area_px,
        ground: Some(figures(camera, disk.centre, radius_m, clearance_m, pad)),
    }
}

/// The ground figures of a disk centred at `centre`.
pub fn figures(
    camera: &CameraModel,
    centre: GroundPoint,
    radius_m: f64,
    clearance_m: Option<f64>,
    pad: Option<&PadGround>,
) -> GroundFigures {
    let (north_m, east_m) = camera.north_east(centre).unzip();
    let (lat_deg, lon_deg) = camera.geographic(centre).map(|g| (g.lat_deg, g.lon_deg)).unzip();
    GroundFigures {
        right_m: centre.right_m,
        forward_m: centre.forward_m,
        distance_m: centre.distance_m(),
        radius_m,
        clearance_m,
        north_m,
        east_m,
        lat_deg,
        lon_deg,
        pad_distance_m: pad.map(|p| (p.right_m - centre.right_m).hypot(p.forward_m - centre.forward_m)),
    }
}

/// The ground region the frame shows, as `(right_lo, right_hi, forward_lo, forward_hi)`,
/// cut at the range where a disk of `radius_m` is still [`MIN_PROJECTED_RADIUS_PX`] wide.
fn visible_ground(camera: &CameraModel, width: usize, height: usize, radius_m: f64) -> Option<(f64, f64, f64, f64)> {
    let reach = (camera.focal * radius_m / MIN_PROJECTED_RADIUS_PX).min(MAX_RANGE_M);
    let (mut rl, mut rh, mut fl, mut fh) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    let (w, h) = ((width as f64 - 1.0).max(0.0), (height as f64 - 1.0).max(0.0));
    const STEPS: usize = 64;
    for i in 0..=STEPS {
        let t = i as f64 / STEPS as f64;
        for (u, v) in [(t * w, 0.0), (t * w, h), (0.0, t * h), (w, t * h)] {
            // Along a border that crosses the horizon, the ground runs out at the reach.
            if let Some(p) = camera.ground_point(u, v) {
                let scale = (reach / p.distance_m().max(1e-9)).min(1.0);
                let (r, f) = (p.right_m * scale, p.forward_m * scale);
                rl = rl.min(r);
                rh = rh.max(r);
                fl = fl.min(f);
                fh = fh.max(f);
            }
        }
    }
    (rl <= rh && fl <= fh).then_some((rl.max(-reach), rh.min(reach), fl.max(-reach), fh.min(reach)))
}

/// Every disk of the ground lattice over `region` ([`visible_ground`]) wholly inside the
/// frame, scored against `unsafe_mask`,
/// in enumeration order: rows of constant `forward_m` from near to far, `right_m` ascending,
/// odd rows shifted by one radius.
fn ground_lattice<'a>(
    unsafe_bits: &'a BitMask,
    camera: &'a CameraModel,
    radius_m: f64,
    (rl, rh, fl, fh): (f64, f64, f64, f64),
) -> impl Iterator<Item = Disk> + 'a {
    let row_step = 3f64.sqrt() * radius_m;
    let rows = if radius_m > 0.0 && radius_m.is_finite() {
        ((fh - fl) / row_step).floor().max(-1.0) as i64 + 1
    } else {
        0
    };
    (0..rows)
        .flat_map(move |j| {
            let forward = fl + radius_m + row_step * j as f64;
            let shift = if j % 2 == 1 { radius_m } else { 0.0 };
            let columns = ((rh - rl - shift) / (2.0 * radius_m)).floor().max(-1.0) as i64 + 1;
            (0..columns).map(move |i| GroundPoint {
                right_m: rl + radius_m + shift + 2.0 * radius_m * i as f64,
                forward_m: forward,
            })
        })
        .enumerate()
        .filter_map(move |(index, centre)| score_disk(unsafe_bits, camera, centre, radius_m, index))
}

/// The disk's safe ratio when its projection lies wholly inside the frame, else None.
fn score_disk(
    unsafe_bits: &BitMask,
    camera: &CameraModel,
    centre: GroundPoint,
    radius_m: f64,
    index: usize,
) -> Option<Disk> {
    let (width, height) = (unsafe_bits.width, unsafe_bits.height);
    let (right, bottom) = (width as f64 - 1.0, height as f64 - 1.0);
    let pixel = camera.project(centre)?;
    // A disk whose centre lies farther outside the frame than its radius could reach is out.
    let reach = camera.focal * radius_m / camera.ground_depth(pixel.0, pixel.1)?;
    if pixel.0 < reach * 0.5 || pixel.0 > right - reach * 0.5 || pixel.1 < 0.0 || pixel.1 > bottom {
        return None;
    }
    let (mut x_lo, mut x_hi, mut y_lo, mut y_hi) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for k in 0..BOUNDARY_POINTS {
        let (s, c) = (k as f64 * std::f64::consts::TAU / BOUNDARY_POINTS as f64).sin_cos();
        let edge = GroundPoint {
            right_m: centre.right_m + radius_m * c,
            forward_m: centre.forward_m + radius_m * s,
        };
        let (u, v) = camera.project(edge)?;
        if !(u >= 0.0 && u <= right && v >= 0.0 && v <= bottom) {
            return None;
        }
        x_lo = x_lo.min(u);
        x_hi = x_hi.max(u);
        y_lo = y_lo.min(v);
        y_hi = y_hi.max(v);
    }
    // The projected radius across the image at the centre: what `r` says in pixels.
    let r_px = (x_hi - x_lo) / 2.0;
    if r_px < MIN_PROJECTED_RADIUS_PX {
        return None;
    }
    let r2 = radius_m * radius_m;
    let (mut area, mut unsafe_px) = (0usize, 0usize);
    let (x0, x1) = (
        (x_lo.floor() - 1.0).max(0.0) as usize,
        ((x_hi.ceil() + 1.0).min(right)) as usize,
    );
    for y in (y_lo.floor() - 1.0).max(0.0) as usize..=((y_hi.ceil() + 1.0).min(bottom)) as usize {
        let Some((lo, hi)) = row_span(camera, centre, r2, y as f64, x0 as f64, x1 as f64) else {
            continue;
        };
        let lo = (lo.ceil().max(x0 as f64)) as usize;
        let hi = (hi.floor().min(x1 as f64)) as usize;
        if lo > hi {
            continue;
        }
        area += hi - lo + 1;
        unsafe_px += unsafe_bits.count_in_row(y, lo, hi);
    }
    let safe_ratio = if area == 0 {
        0.0
    } else {
        (area - unsafe_px) as f64 / area as f64
    };
    Some(Disk {
        index,
        centre,
        pixel,
        r_px,
        safe_ratio,
        area_px: area,
    })
}

/// Share of safe pixels of the projection of the ground disk at `centre` (None when it
/// does not lie wholly inside the frame or covers no pixel).
pub fn ground_disk_safe_ratio(
    unsafe_mask: &Mask,
    camera: &CameraModel,
    centre: GroundPoint,
    radius_m: f64,
) -> Option<f64> {
    score_disk(&BitMask::from_mask(unsafe_mask), camera, centre, radius_m, 0)
        .filter(|d| d.area_px > 0)
        .map(|d| d.safe_ratio)
}

/// Where row `y` of the image crosses the disk: the pixels of the row map to
/// a line on the ground, the line meets the circle in two points, and those
/// project back to the row's `[u_lo, u_hi]`. None when the row misses it.
fn row_span(camera: &CameraModel, centre: GroundPoint, r2: f64, y: f64, x0: f64, x1: f64) -> Option<(f64, f64)> {
    let (p, q) = (camera.ground_point(x0, y)?, camera.ground_point(x1.max(x0 + 1.0), y)?);
    let (dx, dy) = (q.right_m - p.right_m, q.forward_m - p.forward_m);
    let (ox, oy) = (p.right_m - centre.right_m, p.forward_m - centre.forward_m);
    let a = dx * dx + dy * dy;
    let b = 2.0 * (ox * dx + oy * dy);
    let c = ox * ox + oy * oy - r2;
    let disc = b * b - 4.0 * a * c;
    if a <= 0.0 || disc < 0.0 {
        return None;
    }
    let root = disc.sqrt();
    let at = |l: f64| GroundPoint {
        right_m: p.right_m + l * dx,
        forward_m: p.forward_m + l * dy,
    };
    let (u1, _) = camera.project(at((-b - root) / (2.0 * a)))?;
    let (u2, _) = camera.project(at((-b + root) / (2.0 * a)))?;
    Some((u1.min(u2), u1.max(u2)))
}

/// The candidate radius in pixels a run reports with a camera: the projected
/// radius of a disk of `radius_m` at the principal point's ground (else the frame's bottom centre).
pub fn radius_px_at_centre(camera: &CameraModel, width: usize, height: usize, radius_m: f64) -> f64 {
    let depth = camera
        .ground_depth(camera.cx, camera.cy)
        .or_else(|| camera.ground_depth((width as f64 - 1.0) / 2.0, height as f64 - 1.0));
    depth.map_or(0.0, |t| camera.focal * radius_m / t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::camera::Camera;

    fn camera(pitch_deg: f64, roll_deg: f64) -> CameraModel {
        Camera {
            altitude_m: 4.0,
            pitch_deg,
            hfov_deg: Some(80.0),
            focal_px: None,
            principal_px: None,
            roll_deg,
            yaw_deg: None,
            position: None,
            attitude_prior_deg: None,
            altitude_prior: None,
        }
        .model(640, 360)
    }

    /// The pixels whose ground point lies within `r` of `c`, one by one.
    fn reference_area(camera: &CameraModel, w: usize, h: usize, c: GroundPoint, r: f64) -> usize {
        let mut n = 0;
        for y in 0..h {
            for x in 0..w {
                if let Some(p) = camera.ground_point(x as f64, y as f64) {
                    if (p.right_m - c.right_m).hypot(p.forward_m - c.forward_m) <= r {
                        n += 1;
                    }
                }
            }
        }
        n
    }

    #[test]
    fn a_disk_covers_the_pixels_whose_ground_points_lie_within_its_radius() {
        for (pitch, roll) in [(90.0, 0.0), (55.0, 0.0), (60.0, 8.0)] {
            let cam = camera(pitch, roll);
            let mask = Mask::empty(640, 360);
            let centre = cam.ground_point(330.0, 200.0).unwrap();
            let disk = score_disk(&BitMask::from_mask(&mask), &cam, centre, 0.4, 0).expect("inside the frame");
            let reference = reference_area(&cam, 640, 360, centre, 0.4);
            assert!(
                (disk.area_px as i64 - reference as i64).abs() <= 2,
                "pitch {pitch} roll {roll}: {} vs {reference}",
                disk.area_px
            );
            assert_eq!(disk.safe_ratio, 1.0);
        }
    }

    #[test]
    fn every_candidate_centre_projects_to_its_pixel_and_lies_wholly_in_the_frame() {
        let cam = camera(60.0, 0.0);
        let found = feasible_ground_candidates(&Mask::empty(640, 360), &cam, 0.4, 0.95, 1000, None);
        assert!(found.len() > 20, "{}", found.len());
        for c in &found {
            let g = c.ground.as_ref().unwrap();
            let p = cam.ground_point(c.cx, c.cy).unwrap();
            assert!((p.right_m - g.right_m).abs() < 1e-6 && (p.forward_m - g.forward_m).abs() < 1e-6);
            assert!(c.cx - c.r >= 0.0 && c.cx + c.r <= 639.0, "{c:?}");
            assert_eq!(g.clearance_m, None, "nothing is unsafe");
        }
    }

    #[test]
    fn far_disks_look_smaller() {
        let cam = camera(50.0, 0.0);
        let found = feasible_ground_candidates(&Mask::empty(640, 360), &cam, 0.4, 0.95, 1000, None);
        let near = found.iter().max_by(|a, b| a.cy.total_cmp(&b.cy)).unwrap();
        let far = found.iter().min_by(|a, b| a.cy.total_cmp(&b.cy)).unwrap();
        assert!(near.r > 1.5 * far.r, "near {} far {}", near.r, far.r);
    }

    #[test]
    fn equally_safe_disks_are_ordered_by_clearance() {
        let cam = camera(90.0, 0.0);
        let mut mask = Mask::empty(640, 360);
        mask.fill_box(0.0, 0.0, 60.0, 359.0);
        let found = feasible_ground_candidates(&mask, &cam, 0.3, 0.95, 1000, None);
        let clearances: Vec<f64> = found
            .iter()
            .filter(|c| c.safe_ratio == 1.0)
            .map(|c| c.ground.as_ref().unwrap().clearance_m.unwrap())
            .collect();
        assert!(clearances.windows(2).all(|w| w[0] >= w[1]), "{clearances:?}");
        // The first is the disk farthest to the right, away from the unsafe strip on the left.
        assert!(found[0].cx > 500.0, "{:?}", found[0]);
    }

    #[test]
    fn hazard_borders_are_the_unsafe_pixels_next_to_safe_ones() {
        let cam = camera(90.0, 0.0);
        let mut mask = Mask::empty(640, 360);
        mask.fill_box(3.0, 5.0, 200.0, 100.0);
        mask.fill_box(100.0, 50.0, 301.0, 359.0);
        mask.fill_box(600.0, 0.0, 640.0, 360.0);
        mask.set(450, 200, true);
        let (w, h) = (640usize, 360usize);
        let mut expected = 0;
        for y in 0..h {
            for x in 0..w {
                let unsafe_at = |x: i64, y: i64| {
                    x < 0 || y < 0 || x >= w as i64 || y >= h as i64 || mask.get(x as usize, y as usize)
                };
                let (xi, yi) = (x as i64, y as i64);
                let border = mask.get(x, y)
                    && (!unsafe_at(xi - 1, yi)
                        || !unsafe_at(xi + 1, yi)
                        || !unsafe_at(xi, yi - 1)
                        || !unsafe_at(xi, yi + 1));
                expected += usize::from(border);
            }
        }
        let region = visible_ground(&cam, w, h, 0.3).expect("the ground is in view");
        let hazards = Hazards::within(&BitMask::from_mask(&mask), &cam, 0.3, region);
        assert_eq!(hazards.points.len(), expected);
        let lone = cam.ground_point(450.0, 200.0).unwrap();
        assert_eq!(hazards.clearance_within(lone, 0..=i64::MAX), Some(0.0));
    }

    #[test]
    fn the_distance_transform_of_a_line_is_the_distance_to_the_nearest_zero() {
        let far = 1e12;
        let mut out = Vec::new();
        squared_distance_1d(&[far, far, 0.0, far, far, far, 0.0, far], &mut out);
        assert_eq!(out, vec![4.0, 1.0, 0.0, 1.0, 4.0, 1.0, 0.0, 1.0]);
    }

    #[test]
    fn a_tiny_drop_radius_over_a_wide_view_stays_quick() {
        // 10 cm disks with the horizon in view: a large lattice, but bounded, and the
        // clearance of each disk a lookup (a search per disk took minutes at 1080p).
        let cam = Camera {
            altitude_m: 4.0,
            pitch_deg: 20.0,
            hfov_deg: Some(90.0),
            focal_px: None,
            principal_px: None,
            roll_deg: 0.0,
            yaw_deg: None,
            position: None,
            attitude_prior_deg: None,
            altitude_prior: None,
        }
        .model(320, 180);
        let mut mask = Mask::empty(320, 180);
        mask.fill_box(0.0, 0.0, 320.0, 60.0);
        mask.set(300, 175, true);
        let found = feasible_ground_candidates(&mask, &cam, 0.1, 0.95, 30, None);
        assert_eq!(found.len(), 30);
        assert!(found.iter().all(|c| c.ground.as_ref().unwrap().clearance_m.is_some()));
    }

    #[test]
    fn the_pad_on_the_ground_has_its_size_in_metres() {
        let cam = camera(90.0, 0.0);
        // Straight down from 4 m with an 80° field over 640 px: f = 381.4 px, so 1 m is 95.3 px.
        let f = 320.0 / 40f64.to_radians().tan();
        let side = f / 4.0;
        let pad = pad_ground(&cam, [319.5 - side / 2.0, 179.5 - side / 2.0, side, side]).unwrap();
        assert!((pad.size_m - 1.0).abs() < 1e-9, "{pad:?}");
        assert!(pad.distance_m < 1e-9);
    }
}
