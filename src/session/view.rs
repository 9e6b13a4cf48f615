//! Where a batch's decision frame lies on the session's plane, the one frame
//! every batch of a session is fused in.
//!
//! - With a camera: the ground. Plane points are `[east_m, north_m]` from the
//!   point below the camera at the session's first batch when the batches
//!   carry `yaw_deg` and `position`; `[east_m, north_m]` from the point below
//!   the camera with `yaw_deg` alone (the drone holds its position); and
//!   `[right_m, forward_m]` with neither (it holds its position and heading).
//! - Without one: the decision frame's pixels, shifted by the drift between
//!   batches when it is known (a hover that holds still otherwise).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::pipeline::camera::{CameraModel, GeoPosition, GroundPoint};

/// The units of a session's plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Plane {
    /// Metres on the ground (the batches carry a camera).
    Ground,
    /// Pixels of the decision frame (no camera).
    Pixels,
}

/// How one batch's decision frame maps onto the plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub width: usize,
    pub height: usize,
    mapping: Mapping,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Mapping {
    Camera {
        model: CameraModel,
        /// `[east_m, north_m]` of the point below the camera from the session's origin.
        offset: [f64; 2],
    },
    Pixels {
        /// The frame's drift from the session's first frame, pixels.
        offset: [f64; 2],
    },
}

impl View {
    /// The view of a frame seen with `camera`; `origin` is the position of the session's
    /// first batch (used when both carry a position and a heading).
    pub fn camera(width: usize, height: usize, model: CameraModel, origin: Option<GeoPosition>) -> View {
        let offset = match (model.position(), origin, model.yaw_rad()) {
            (Some(here), Some(origin), Some(_)) => {
                let (north, east) = here.north_east_of(origin);
                [east, north]
            }
            _ => [0.0, 0.0],
        };
        View {
            width,
            height,
            mapping: Mapping::Camera { model, offset },
        }
    }

    /// The view of a frame without a camera, `offset` pixels from the session's first frame.
    pub fn pixels(width: usize, height: usize, offset: [f64; 2]) -> View {
        View {
            width,
            height,
            mapping: Mapping::Pixels { offset },
        }
    }

    pub fn plane(&self) -> Plane {
        match self.mapping {
            Mapping::Camera { .. } => Plane::Ground,
            Mapping::Pixels { .. } => Plane::Pixels,
        }
    }

    /// The camera, when the frame has one.
    pub fn camera_model(&self) -> Option<&CameraModel> {
        match &self.mapping {
            Mapping::Camera { model, .. } => Some(model),
            Mapping::Pixels { .. } => None,
        }
    }

    /// The plane point seen at pixel `(u, v)`; None at or above the horizon.
    pub fn to_plane(&self, u: f64, v: f64) -> Option<[f64; 2]> {
        match &self.mapping {
            Mapping::Camera { model, offset } => {
                let point = model.ground_point(u, v)?;
                Some(match model.north_east(point) {
                    Some((north, east)) => [east + offset[0], north + offset[1]],
                    None => [point.right_m, point.forward_m],
                })
            }
            Mapping::Pixels { offset } => Some([u + offset[0], v + offset[1]]),
        }
    }

    /// The ground point (this frame's ground frame) of a plane point, with a camera.
    pub fn ground_point(&self, [x, y]: [f64; 2]) -> Option<GroundPoint> {
        let Mapping::Camera { model, offset } = &self.mapping else {
            return None;
        };
        match model.yaw_rad() {
            Some(_) => model.from_north_east(y - offset[1], x - offset[0]),
            None => Some(GroundPoint {
                right_m: x,
                forward_m: y,
            }),
        }
    }

    /// The pixel where a plane point is seen (it may lie outside the frame); None when
    /// it is behind the camera.
    pub fn to_pixel(&self, point: [f64; 2]) -> Option<[f64; 2]> {
        match &self.mapping {
            Mapping::Camera { model, .. } => {
                let (u, v) = model.project(self.ground_point(point)?)?;
                Some([u, v])
            }
            Mapping::Pixels { offset } => Some([point[0] - offset[0], point[1] - offset[1]]),
        }
    }

    /// The pixel `(x, y)` a plane point falls on, when it is inside the frame.
    pub fn pixel_inside(&self, point: [f64; 2]) -> Option<(usize, usize)> {
        let [u, v] = self.to_pixel(point)?;
        let (x, y) = (u.round(), v.round());
        (x >= 0.0 && y >= 0.0 && x < self.width as f64 && y < self.height as f64).then_some((x as usize, y as usize))
    }

    /// The radius in pixels of a plane disk of `radius` around `centre` (its projection
    /// across; plane units are pixels without a camera).
    pub fn radius_px(&self, centre: [f64; 2], radius: f64) -> Option<f64> {
        match &self.mapping {
            Mapping::Pixels { .. } => Some(radius),
            Mapping::Camera { .. } => {
                let [u0, v0] = self.to_pixel(centre)?;
                let spread = [[radius, 0.0], [0.0, radius], [-radius, 0.0], [0.0, -radius]]
                    .iter()
                    .filter_map(|[dx, dy]| self.to_pixel([centre[0] + dx, centre[1] + dy]))
                    .map(|[u, v]| ((u - u0).powi(2) + (v - v0).powi(2)).sqrt())
                    .fold(0.0_f64, f64::max);
                Some(spread)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::camera::Camera;

    fn camera(yaw_deg: Option<f64>, position: Option<GeoPosition>) -> CameraModel {
        Camera {
            altitude_m: 20.0,
            pitch_deg: 70.0,
            hfov_deg: Some(70.0),
            focal_px: None,
            principal_px: None,
            roll_deg: 0.0,
            yaw_deg,
            position,
            attitude_prior_deg: None,
            altitude_prior: None,
        }
        .model(640, 360)
    }

    #[test]
    fn a_pixel_goes_to_the_plane_and_back_in_every_mapping() {
        let here = GeoPosition {
            lat_deg: 48.0,
            lon_deg: 11.0,
        };
        let origin = GeoPosition {
            lat_deg: 48.000_01,
            lon_deg: 10.999_98,
        };
        let views = [
            View::camera(640, 360, camera(None, None), None),
            View::camera(640, 360, camera(Some(30.0), None), None),
            View::camera(640, 360, camera(Some(-120.0), Some(here)), Some(origin)),
            View::pixels(640, 360, [12.5, -3.0]),
        ];
        for view in views {
            for (u, v) in [(10.0, 300.0), (320.0, 180.0), (600.0, 120.0)] {
                let point = view.to_plane(u, v).unwrap();
                let [bu, bv] = view.to_pixel(point).unwrap();
                assert!(
                    (bu - u).abs() < 1e-6 && (bv - v).abs() < 1e-6,
                    "{view:?}: {u},{v} -> {bu},{bv}"
                );
            }
        }
    }

    #[test]
    fn two_positions_see_one_ground_point_at_one_plane_point() {
        let origin = GeoPosition {
            lat_deg: 48.0,
            lon_deg: 11.0,
        };
        let first = View::camera(640, 360, camera(Some(45.0), Some(origin)), Some(origin));
        // The drone drifted 1.5 m north and 0.8 m east.
        let moved = GeoPosition {
            lat_deg: 48.0 + (1.5 / 6_366_000.0_f64).to_degrees(),
            lon_deg: 11.0 + (0.8 / (6_389_000.0 * 48.0_f64.to_radians().cos())).to_degrees(),
        };
        let second = View::camera(640, 360, camera(Some(45.0), Some(moved)), Some(origin));
        let point = first.to_plane(300.0, 200.0).unwrap();
        let [u, v] = second.to_pixel(point).unwrap();
        let back = second.to_plane(u, v).unwrap();
        assert!((back[0] - point[0]).abs() < 1e-6 && (back[1] - point[1]).abs() < 1e-6);
        // The same ground point is seen elsewhere in the second frame.
        assert!((u - 300.0).abs() + (v - 200.0).abs() > 5.0, "{u} {v}");
        assert_eq!(first.plane(), Plane::Ground);
        assert!(first.radius_px(point, 0.5).unwrap() > 1.0);
    }
}
