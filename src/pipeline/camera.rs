//! The drone's camera over flat ground: pixels to rays, rays to points on
//! the ground, ground points back to pixels, and the ground frame to north,
//! east and latitude/longitude. Pinhole model, `fx = fy`, x right, y down,
//! z along the optical axis; the ground frame has its origin on the ground
//! below the camera, `forward_m` along the optical axis projected on the
//! ground and `right_m` 90° clockwise from it.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::pose::{PoseCorrection, PosePriors};

/// WGS-84 semi-major axis and first eccentricity squared.
const WGS84_A: f64 = 6_378_137.0;
const WGS84_E2: f64 = 6.694_379_990_14e-3;

/// The camera of a batch, as a client states it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    /// Height of the camera above the ground directly below it, metres, in (0, 10000].
    #[schema(exclusive_minimum = 0.0, maximum = 10000.0)]
    pub altitude_m: f64,
    /// Angle of the optical axis below the horizontal: 90 = straight down, in (0, 90].
    #[schema(exclusive_minimum = 0.0, maximum = 90.0)]
    pub pitch_deg: f64,
    /// Horizontal field of view across the full image width, degrees (give this or `focal_px`).
    #[serde(default)]
    #[schema(exclusive_minimum = 0.0, exclusive_maximum = 180.0)]
    pub hfov_deg: Option<f64>,
    /// Focal length in pixels (give this or `hfov_deg`).
    #[serde(default)]
    #[schema(exclusive_minimum = 0.0)]
    pub focal_px: Option<f64>,
    /// `[cx, cy]`, default the image centre `((W-1)/2, (H-1)/2)`.
    #[serde(default)]
    #[schema(min_items = 2, max_items = 2)]
    pub principal_px: Option<[f64; 2]>,
    /// Rotation about the optical axis, degrees in [-45, 45]; positive turns the image's x axis towards its y axis.
    #[serde(default)]
    #[schema(minimum = -45.0, maximum = 45.0)]
    pub roll_deg: f64,
    /// Heading of the optical axis projected on the ground, degrees clockwise from north.
    #[serde(default)]
    pub yaw_deg: Option<f64>,
    /// The ground point below the camera (WGS-84).
    #[serde(default)]
    pub position: Option<GeoPosition>,
    /// How far the stated pitch and roll may be off, degrees in [0, 15] (default 6): the
    /// ground fit corrects them within it (`result.ground_fit.pose_correction`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0.0, maximum = 15.0)]
    pub attitude_prior_deg: Option<f64>,
    /// How far the stated altitude may be off, a fraction in [0, 0.5] (default 0.25):
    /// metric depth corrects it within it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0.0, maximum = 0.5)]
    pub altitude_prior: Option<f64>,
}

/// The default of `camera.attitude_prior_deg`: a real autopilot's gimbal and IMU
/// attitude are off by 2-5°.
pub const DEFAULT_ATTITUDE_PRIOR_DEG: f64 = 6.0;
/// The default of `camera.altitude_prior`: a barometric altitude at 3-5 m is off by 10-25%.
pub const DEFAULT_ALTITUDE_PRIOR: f64 = 0.25;

/// A point on the earth, WGS-84 degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GeoPosition {
    #[schema(exclusive_minimum = -90.0, exclusive_maximum = 90.0)]
    pub lat_deg: f64,
    #[schema(minimum = -180.0, maximum = 180.0)]
    pub lon_deg: f64,
}

/// A point on the ground in the ground frame, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundPoint {
    pub right_m: f64,
    pub forward_m: f64,
}

impl GroundPoint {
    /// Horizontal distance from the point below the camera.
    pub fn distance_m(&self) -> f64 {
        self.right_m.hypot(self.forward_m)
    }
}

impl Camera {
    /// Checks every key; the message names the key and what is allowed.
    pub fn check(&self) -> Result<(), String> {
        let finite = |v: f64| v.is_finite();
        if !(finite(self.altitude_m) && self.altitude_m > 0.0 && self.altitude_m <= 10_000.0) {
            return Err(format!(
                "camera.altitude_m must be in (0, 10000] metres, got {}",
                self.altitude_m
            ));
        }
        if !(finite(self.pitch_deg) && self.pitch_deg > 0.0 && self.pitch_deg <= 90.0) {
            return Err(format!("camera.pitch_deg must be in (0, 90], got {}", self.pitch_deg));
        }
        match (self.hfov_deg, self.focal_px) {
            (Some(_), Some(_)) => return Err("camera: give hfov_deg or focal_px, not both".into()),
            (None, None) => return Err("camera needs hfov_deg or focal_px".into()),
            (Some(hfov), None) if !(finite(hfov) && hfov > 0.0 && hfov < 180.0) => {
                return Err(format!("camera.hfov_deg must be in (0, 180), got {hfov}"))
            }
            (None, Some(focal)) if !(finite(focal) && focal > 0.0) => {
                return Err(format!("camera.focal_px must be > 0, got {focal}"))
            }
            _ => {}
        }
        if let Some([x, y]) = self.principal_px {
            if !(finite(x) && finite(y)) {
                return Err(format!(
                    "camera.principal_px must be two finite numbers, got {:?}",
                    [x, y]
                ));
            }
        }
        if !(finite(self.roll_deg) && self.roll_deg.abs() <= 45.0) {
            return Err(format!("camera.roll_deg must be in [-45, 45], got {}", self.roll_deg));
        }
        if let Some(yaw) = self.yaw_deg {
            if !finite(yaw) {
                return Err(format!("camera.yaw_deg must be a finite number, got {yaw}"));
            }
        }
        if let Some(prior) = self.attitude_prior_deg {
            if !(finite(prior) && (0.0..=15.0).contains(&prior)) {
                return Err(format!(
                    "camera.attitude_prior_deg must be in [0, 15] degrees, got {prior}"
                ));
            }
        }
        if let Some(prior) = self.altitude_prior {
            if !(finite(prior) && (0.0..=0.5).contains(&prior)) {
                return Err(format!("camera.altitude_prior must be in [0, 0.5], got {prior}"));
            }
        }
        if let Some(p) = self.position {
            if !(finite(p.lat_deg) && p.lat_deg.abs() < 90.0 && finite(p.lon_deg) && p.lon_deg.abs() <= 180.0) {
                return Err(format!(
                    "camera.position must have lat_deg in (-90, 90) and lon_deg in [-180, 180], got {p:?}"
                ));
            }
        }
        Ok(())
    }

    /// How far the fit may move the stated pose.
    pub fn priors(&self) -> PosePriors {
        PosePriors {
            attitude_deg: self.attitude_prior_deg.unwrap_or(DEFAULT_ATTITUDE_PRIOR_DEG),
            altitude: self.altitude_prior.unwrap_or(DEFAULT_ALTITUDE_PRIOR),
        }
    }

    /// This camera with the pose found added: a corrected pitch may pass 90° (a nadir
    /// camera tilted back), so it is not checked again.
    pub fn corrected(&self, correction: &PoseCorrection) -> Camera {
        Camera {
            altitude_m: self.altitude_m * correction.altitude_scale,
            pitch_deg: self.pitch_deg + correction.pitch_deg,
            roll_deg: self.roll_deg + correction.roll_deg,
            ..self.clone()
        }
    }

    /// The camera of a `width × height` frame, ready to compute with. Call [`Camera::check`] first.
    pub fn model(&self, width: usize, height: usize) -> CameraModel {
        let focal = match (self.focal_px, self.hfov_deg) {
            (Some(f), _) => f,
            (None, Some(hfov)) => width as f64 / (2.0 * (hfov.to_radians() / 2.0).tan()),
            (None, None) => width as f64,
        };
        let [cx, cy] = self
            .principal_px
            .unwrap_or([(width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0]);
        let (sin_pitch, cos_pitch) = self.pitch_deg.to_radians().sin_cos();
        let (sin_roll, cos_roll) = self.roll_deg.to_radians().sin_cos();
        CameraModel {
            altitude_m: self.altitude_m,
            focal,
            cx,
            cy,
            sin_pitch,
            cos_pitch,
            sin_roll,
            cos_roll,
            yaw: self.yaw_deg.map(f64::to_radians),
            position: self.position,
        }
    }
}

/// A [`Camera`] resolved for one frame size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraModel {
    pub altitude_m: f64,
    /// Focal length in pixels.
    pub focal: f64,
    pub cx: f64,
    pub cy: f64,
    sin_pitch: f64,
    cos_pitch: f64,
    sin_roll: f64,
    cos_roll: f64,
    yaw: Option<f64>,
    position: Option<GeoPosition>,
}

impl CameraModel {
    /// The pixel's ray `(a, b)` in the camera frame, roll taken out.
    fn ray(&self, u: f64, v: f64) -> (f64, f64) {
        let (a, b) = ((u - self.cx) / self.focal, (v - self.cy) / self.focal);
        (
            a * self.cos_roll - b * self.sin_roll,
            a * self.sin_roll + b * self.cos_roll,
        )
    }

    /// The pixel's ray `(a, b)` in the camera frame, as the lens gives it (roll not taken out).
    pub fn ray_unrolled(&self, u: f64, v: f64) -> (f64, f64) {
        ((u - self.cx) / self.focal, (v - self.cy) / self.focal)
    }

    /// The pitch, radians below the horizontal.
    pub fn pitch_rad(&self) -> f64 {
        self.sin_pitch.atan2(self.cos_pitch)
    }

    /// The roll, radians.
    pub fn roll_rad(&self) -> f64 {
        self.sin_roll.atan2(self.cos_roll)
    }

    /// The downward component of the pixel's ray: the ground's z-depth is
    /// `altitude / down`; none at or above the horizon.
    pub fn ray_down(&self, u: f64, v: f64) -> f64 {
        let (_, b) = self.ray(u, v);
        self.sin_pitch + b * self.cos_pitch
    }

    /// The z-depth of the ground at pixel `(u, v)`; None at or above the horizon.
    pub fn ground_depth(&self, u: f64, v: f64) -> Option<f64> {
        let down = self.ray_down(u, v);
        (down > 1e-9).then(|| self.altitude_m / down)
    }

    /// Where the pixel's ray meets the ground; None at or above the horizon.
    pub fn ground_point(&self, u: f64, v: f64) -> Option<GroundPoint> {
        let (a, b) = self.ray(u, v);
        let t = self.ground_depth(u, v)?;
        Some(GroundPoint {
            right_m: t * a,
            forward_m: t * (self.cos_pitch - b * self.sin_pitch),
        })
    }

    /// Height above the ground of the surface seen at `(u, v)` at z-depth `z`.
    pub fn height_above_ground(&self, u: f64, v: f64, z: f64) -> f64 {
        self.altitude_m - z * self.ray_down(u, v)
    }

    /// The pixel where a ground point is seen; None when it is behind the camera.
    pub fn project(&self, point: GroundPoint) -> Option<(f64, f64)> {
        let x = point.right_m;
        let y = self.altitude_m * self.cos_pitch - point.forward_m * self.sin_pitch;
        let z = self.altitude_m * self.sin_pitch + point.forward_m * self.cos_pitch;
        if z <= 1e-9 {
            return None;
        }
        let (a, b) = (x / z, y / z);
        // Put the roll back: the inverse of the rotation in `ray`.
        let (a, b) = (
            a * self.cos_roll + b * self.sin_roll,
            -a * self.sin_roll + b * self.cos_roll,
        );
        Some((self.cx + self.focal * a, self.cy + self.focal * b))
    }

    /// `(north_m, east_m)` of a ground point, when the heading is known.
    pub fn north_east(&self, point: GroundPoint) -> Option<(f64, f64)> {
        let (sin, cos) = self.yaw?.sin_cos();
        Some((
            point.forward_m * cos - point.right_m * sin,
            point.forward_m * sin + point.right_m * cos,
        ))
    }

    /// The heading of the optical axis on the ground, radians clockwise from north.
    pub fn yaw_rad(&self) -> Option<f64> {
        self.yaw
    }

    /// The geographic position of the point below the camera, when given.
    pub fn position(&self) -> Option<GeoPosition> {
        self.position
    }

    /// The ground point at `(north_m, east_m)` from the point below the camera (the
    /// inverse of [`CameraModel::north_east`]), when the heading is known.
    pub fn from_north_east(&self, north_m: f64, east_m: f64) -> Option<GroundPoint> {
        let (sin, cos) = self.yaw?.sin_cos();
        Some(GroundPoint {
            right_m: -north_m * sin + east_m * cos,
            forward_m: north_m * cos + east_m * sin,
        })
    }

    /// Latitude and longitude of a ground point, when heading and position are known:
    /// the local tangent plane at the position, with WGS-84 radii of curvature.
    pub fn geographic(&self, point: GroundPoint) -> Option<GeoPosition> {
        let (north, east) = self.north_east(point)?;
        let origin = self.position?;
        let lat = origin.lat_deg.to_radians();
        let w = 1.0 - WGS84_E2 * lat.sin().powi(2);
        let meridian = WGS84_A * (1.0 - WGS84_E2) / w.powf(1.5);
        let normal = WGS84_A / w.sqrt();
        Some(GeoPosition {
            lat_deg: origin.lat_deg + (north / meridian).to_degrees(),
            lon_deg: origin.lon_deg + (east / (normal * lat.cos())).to_degrees(),
        })
    }
}

impl GeoPosition {
    /// `(north_m, east_m)` of this position from `origin`, on the local tangent plane at
    /// `origin` (the inverse of [`CameraModel::geographic`]).
    pub fn north_east_of(&self, origin: GeoPosition) -> (f64, f64) {
        let lat = origin.lat_deg.to_radians();
        let w = 1.0 - WGS84_E2 * lat.sin().powi(2);
        let meridian = WGS84_A * (1.0 - WGS84_E2) / w.powf(1.5);
        let normal = WGS84_A / w.sqrt();
        (
            (self.lat_deg - origin.lat_deg).to_radians() * meridian,
            (self.lon_deg - origin.lon_deg).to_radians() * normal * lat.cos(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera(altitude_m: f64, pitch_deg: f64) -> Camera {
        Camera {
            altitude_m,
            pitch_deg,
            hfov_deg: Some(90.0),
            focal_px: None,
            principal_px: None,
            roll_deg: 0.0,
            yaw_deg: None,
            position: None,
            attitude_prior_deg: None,
            altitude_prior: None,
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn the_field_of_view_gives_the_focal_length() {
        let model = camera(4.0, 90.0).model(1281, 721);
        assert!(close(model.focal, 1281.0 / 2.0), "{}", model.focal);
        assert_eq!((model.cx, model.cy), (640.0, 360.0));
    }

    #[test]
    fn straight_down_the_centre_sees_the_point_below_at_the_altitude() {
        let model = camera(4.0, 90.0).model(1281, 721);
        let p = model.ground_point(640.0, 360.0).unwrap();
        assert!(close(p.right_m, 0.0) && close(p.forward_m, 0.0), "{p:?}");
        assert!(close(model.ground_depth(640.0, 360.0).unwrap(), 4.0));
        // The image's right border (half a pixel past the last centre) is 45° off the axis: 4 m to the right.
        let edge = model.ground_point(1280.5, 360.0).unwrap();
        assert!(close(edge.right_m, 4.0), "{edge:?}");
    }

    #[test]
    fn an_oblique_centre_ray_meets_the_ground_ahead() {
        let model = camera(3.0, 30.0).model(1281, 721);
        let p = model.ground_point(640.0, 360.0).unwrap();
        assert!(close(p.forward_m, 3.0 / 30f64.to_radians().tan()), "{p:?}");
        assert!(close(model.ground_depth(640.0, 360.0).unwrap(), 3.0 / 0.5));
    }

    #[test]
    fn ground_points_project_back_to_their_pixels_with_roll() {
        let mut cam = camera(5.0, 50.0);
        cam.roll_deg = 7.0;
        cam.principal_px = Some([630.0, 370.0]);
        let model = cam.model(1280, 720);
        for (u, v) in [(10.0, 700.0), (640.0, 360.0), (1270.0, 500.0), (300.0, 200.0)] {
            let p = model.ground_point(u, v).unwrap();
            let (pu, pv) = model.project(p).unwrap();
            assert!(
                (pu - u).abs() < 1e-6 && (pv - v).abs() < 1e-6,
                "({u}, {v}) -> {p:?} -> ({pu}, {pv})"
            );
        }
    }

    #[test]
    fn at_and_above_the_horizon_there_is_no_ground() {
        // 10° down with a 90° field: the top rows look above the horizon.
        let model = camera(3.0, 10.0).model(1280, 720);
        assert!(model.ground_point(640.0, 0.0).is_none());
        assert!(model.ground_point(640.0, 719.0).is_some());
    }

    #[test]
    fn a_box_of_known_height_stands_that_high() {
        let model = camera(4.0, 60.0).model(1280, 720);
        let (u, v) = (700.0, 500.0);
        let ground = model.ground_depth(u, v).unwrap();
        // A surface 0.5 m up along the same ray is nearer by 0.5 / down.
        let top = ground - 0.5 / model.ray_down(u, v);
        assert!(close(model.height_above_ground(u, v, top), 0.5));
        assert!(close(model.height_above_ground(u, v, ground), 0.0));
    }

    #[test]
    fn heading_and_position_give_north_east_and_degrees() {
        let mut cam = camera(4.0, 90.0);
        cam.yaw_deg = Some(90.0);
        cam.position = Some(GeoPosition {
            lat_deg: 48.0,
            lon_deg: 11.0,
        });
        let model = cam.model(1280, 720);
        let ahead = GroundPoint {
            right_m: 0.0,
            forward_m: 10.0,
        };
        let (north, east) = model.north_east(ahead).unwrap();
        assert!(north.abs() < 1e-9 && close(east, 10.0), "{north} {east}");
        let geo = model.geographic(ahead).unwrap();
        assert!(close(geo.lat_deg, 48.0));
        // 10 m east at 48° N is about 0.000134°.
        assert!((geo.lon_deg - 11.0 - 0.000_134_3).abs() < 1e-6, "{geo:?}");
        let (north, east) = geo.north_east_of(model.position().unwrap());
        assert!(north.abs() < 1e-6 && (east - 10.0).abs() < 1e-6, "{north} {east}");
        let back = model.from_north_east(north, east).unwrap();
        assert!(
            back.right_m.abs() < 1e-6 && (back.forward_m - 10.0).abs() < 1e-6,
            "{back:?}"
        );
    }

    #[test]
    fn bad_cameras_are_refused_by_key() {
        let mut cam = camera(0.0, 45.0);
        assert!(cam.check().unwrap_err().contains("altitude_m"));
        cam.altitude_m = 4.0;
        cam.pitch_deg = 95.0;
        assert!(cam.check().unwrap_err().contains("pitch_deg"));
        cam.pitch_deg = 45.0;
        cam.focal_px = Some(800.0);
        assert!(cam.check().unwrap_err().contains("not both"));
        cam.hfov_deg = None;
        assert!(cam.check().is_ok());
        cam.attitude_prior_deg = Some(20.0);
        assert!(cam.check().unwrap_err().contains("attitude_prior_deg"));
        cam.attitude_prior_deg = Some(0.0);
        cam.altitude_prior = Some(0.6);
        assert!(cam.check().unwrap_err().contains("altitude_prior"));
        cam.altitude_prior = Some(0.5);
        assert!(cam.check().is_ok());
    }
}
