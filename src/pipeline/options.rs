//! The options of a run (docs/api.md, "Create a run"; openapi/openapi.json), their defaults and validation.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::camera::Camera;
use super::candidates::{MAX_RADIUS_PX, MIN_RADIUS_PX};
use super::motion::MotionParams;
use super::PipelineError;

/// The initial hazard vocabulary of docs/method.md: the VisDrone-10 classes.
pub const VISDRONE_PROMPTS: [&str; 10] = [
    "person",
    "pedestrian",
    "people",
    "bicycle",
    "car",
    "van",
    "truck",
    "awning-tricycle",
    "bus",
    "motor",
];

/// The most labels a run may carry, and the longest label key or value.
pub const MAX_LABELS: usize = 16;
pub const MAX_LABEL_LEN: usize = 128;
/// The longest preference text, in bytes.
pub const MAX_PREFERENCE_LEN: usize = 2000;
/// The most prompts, and the longest prompt, in bytes.
pub const MAX_PROMPTS: usize = 64;
pub const MAX_PROMPT_LEN: usize = 200;

/// Which method (docs/method.md, "Methods") a run uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
pub enum Method {
    /// The full See&Say method: detector, gradient, both VLM agents.
    #[serde(rename = "seesay")]
    Seesay,
    /// Geometric hazards from depth only.
    #[serde(rename = "gradient")]
    Gradient,
    /// Semantic hazards from the detector only (initial prompt list).
    #[serde(rename = "detector")]
    Detector,
    /// Detector OR gradient, no VLM.
    #[serde(rename = "detector+gradient")]
    DetectorGradient,
    /// Geometric hazards from depth with no model: gradient, and elevation with a camera.
    #[serde(rename = "geometry")]
    Geometry,
    /// Detector OR geometry (gradient, and elevation with a camera), no VLM.
    #[serde(rename = "detector+geometry")]
    DetectorGeometry,
    /// The detector prompted with "flat_ground": its mask is the safe area.
    #[serde(rename = "flat-ground")]
    FlatGround,
    /// A VLM alone, asked for boxes of unsafe zones.
    #[serde(rename = "vlm-boxes")]
    VlmBoxes,
}

impl Method {
    pub const ALL: [Method; 8] = [
        Method::Seesay,
        Method::Gradient,
        Method::Detector,
        Method::DetectorGradient,
        Method::Geometry,
        Method::DetectorGeometry,
        Method::FlatGround,
        Method::VlmBoxes,
    ];

    /// The name used in options, results and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Method::Seesay => "seesay",
            Method::Gradient => "gradient",
            Method::Detector => "detector",
            Method::DetectorGradient => "detector+gradient",
            Method::Geometry => "geometry",
            Method::DetectorGeometry => "detector+geometry",
            Method::FlatGround => "flat-ground",
            Method::VlmBoxes => "vlm-boxes",
        }
    }

    /// True for the methods that measure heights above the ground when a camera is given
    /// (the paper's baselines keep its gradient step alone).
    pub fn measures_elevation(self) -> bool {
        matches!(self, Method::Seesay | Method::Geometry | Method::DetectorGeometry)
    }

    /// True for the methods that go beyond the paper and look for motion unless told
    /// not to ([`MotionParams::looks_for_motion`]); the paper's baselines judge each
    /// frame on its own, as the paper does.
    pub fn looks_for_motion_by_default(self) -> bool {
        matches!(self, Method::Seesay | Method::Geometry | Method::DetectorGeometry)
    }

    /// Parses a method name as written in options.
    pub fn parse(name: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.name() == name)
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How to read a depth map's values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum DepthConvention {
    /// Larger values are nearer the camera (Depth-Anything's relative inverse depth).
    #[default]
    LargerIsNearer,
    /// Larger values are farther away: relative depth, affine to the z-depth.
    LargerIsFarther,
    /// 16-bit metric z-depth in millimetres (the RGB-D sensor convention); 0 = no reading.
    Millimetres,
}

impl DepthConvention {
    /// True when larger values are farther from the camera.
    pub fn larger_is_farther(self) -> bool {
        !matches!(self, DepthConvention::LargerIsNearer)
    }
}

/// A way of looking a client can require of a run (option `require`): a run that did not
/// look this way answers no zone, no candidate and no pad verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RequiredCoverage {
    /// Geometric hazards looked for on a depth map, the client's or the model's
    /// (`coverage.geometry.checked`).
    Depth,
    /// Heights above the ground measured: a camera and a trusted ground fit
    /// (`coverage.geometry.elevation`).
    Elevation,
    /// Semantic hazards looked for: a detector, the VLM's boxes or the client's hazard
    /// mask (`coverage.semantic.checked`).
    Semantic,
    /// VLM agent 1 answered (`coverage.vlm`).
    Vlm,
    /// Motion looked for over the batch's last frames (`coverage.motion`).
    Motion,
}

impl RequiredCoverage {
    pub const ALL: [RequiredCoverage; 5] = [
        RequiredCoverage::Depth,
        RequiredCoverage::Elevation,
        RequiredCoverage::Semantic,
        RequiredCoverage::Vlm,
        RequiredCoverage::Motion,
    ];

    /// The name used in options, warnings and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            RequiredCoverage::Depth => "depth",
            RequiredCoverage::Elevation => "elevation",
            RequiredCoverage::Semantic => "semantic",
            RequiredCoverage::Vlm => "vlm",
            RequiredCoverage::Motion => "motion",
        }
    }

    /// Parses a kind as written in options and on the command line.
    pub fn parse(name: &str) -> Option<RequiredCoverage> {
        RequiredCoverage::ALL.into_iter().find(|kind| kind.name() == name)
    }
}

impl std::fmt::Display for RequiredCoverage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The smallest and largest `drop_radius_m`, and the radius with a camera but neither
/// `drop_radius_m` nor a pad.
pub const MIN_DROP_RADIUS_M: f64 = 0.05;
pub const MAX_DROP_RADIUS_M: f64 = 50.0;
pub const DEFAULT_DROP_RADIUS_M: f64 = 0.5;

/// Parameters of the elevation step: which heights above or below the ground are hazards.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ElevationParams {
    /// Look for elevation hazards when a camera is given (false: the paper's gradient step alone).
    pub enabled: bool,
    /// A pixel standing more than this above the ground is a hazard, metres.
    #[schema(minimum = 0.01, maximum = 100.0)]
    pub max_height_m: f64,
    /// A pixel lying more than this below the ground is a hazard, metres.
    #[schema(minimum = 0.01, maximum = 100.0)]
    pub max_depth_m: f64,
}

impl Default for ElevationParams {
    fn default() -> Self {
        Self {
            enabled: true,
            max_height_m: 0.10,
            max_depth_m: 0.15,
        }
    }
}

impl ElevationParams {
    fn validate(&self) -> Result<(), String> {
        for (key, value) in [("max_height_m", self.max_height_m), ("max_depth_m", self.max_depth_m)] {
            if !(value.is_finite() && (0.01..=100.0).contains(&value)) {
                return Err(format!("elevation.{key} must be in [0.01, 100] metres, got {value}"));
            }
        }
        Ok(())
    }
}

/// Parameters of the geometric-hazard step (docs/method.md, step 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct GradientParams {
    /// Gaussian σ in pixels (kernel radius 4σ).
    #[schema(exclusive_minimum = 0.0, maximum = 20.0)]
    pub sigma: f32,
    /// The normalised depth is scaled by this before gradients (255: 8-bit levels).
    #[schema(exclusive_minimum = 0.0, maximum = 65535.0)]
    pub depth_levels: f32,
    /// Gradient magnitude strictly below this is "flat enough".
    #[schema(minimum = 0.0, maximum = 1000000.0)]
    pub tau_g: f32,
    /// Side of the square window of the flat fraction (odd).
    #[schema(schema_with = odd_side_schema)]
    pub window: usize,
    /// A pixel is flat when at least this fraction of its window is sub-threshold.
    #[schema(minimum = 0.0, maximum = 1.0)]
    pub gamma: f32,
    /// Side of the square kernel of the opening and closing (odd).
    #[schema(schema_with = odd_side_schema)]
    pub morph_kernel: usize,
    /// Flat components smaller than this become unsafe; default `round(0.001·W·H)`.
    pub min_flat_area_px: Option<usize>,
}

impl Default for GradientParams {
    fn default() -> Self {
        Self {
            sigma: 1.0,
            depth_levels: 255.0,
            tau_g: 1.0,
            window: 3,
            gamma: 0.4,
            morph_kernel: 5,
            min_flat_area_px: None,
        }
    }
}

impl GradientParams {
    /// The minimum flat component area for a frame of `width × height` pixels.
    pub fn min_flat_area(&self, width: usize, height: usize) -> usize {
        self.min_flat_area_px
            .unwrap_or_else(|| (0.001 * width as f64 * height as f64).round() as usize)
    }

    fn validate(&self) -> Result<(), String> {
        if !(self.sigma.is_finite() && self.sigma > 0.0 && self.sigma <= 20.0) {
            return Err(format!("gradient.sigma must be in (0, 20], got {}", self.sigma));
        }
        if !(self.depth_levels.is_finite() && self.depth_levels > 0.0 && self.depth_levels <= 65535.0) {
            return Err(format!(
                "gradient.depth_levels must be in (0, 65535], got {}",
                self.depth_levels
            ));
        }
        if !(self.tau_g.is_finite() && (0.0..=1e6).contains(&self.tau_g)) {
            return Err(format!("gradient.tau_g must be in [0, 1000000], got {}", self.tau_g));
        }
        if self.window == 0 || self.window.is_multiple_of(2) || self.window > MAX_SIDE {
            return Err(format!(
                "gradient.window must be an odd number from 1 to 101, got {}",
                self.window
            ));
        }
        if !(self.gamma.is_finite() && (0.0..=1.0).contains(&self.gamma)) {
            return Err(format!("gradient.gamma must be in [0, 1], got {}", self.gamma));
        }
        if self.morph_kernel == 0 || self.morph_kernel.is_multiple_of(2) || self.morph_kernel > MAX_SIDE {
            return Err(format!(
                "gradient.morph_kernel must be an odd number from 1 to 101, got {}",
                self.morph_kernel
            ));
        }
        Ok(())
    }
}

/// The options of a run. Unknown keys are an error; every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct RunOptions {
    /// The user's drop-zone preference, free text (e.g. "close to the garage door"),
    /// at most 2000 characters.
    #[schema(max_length = 2000)]
    pub preference: Option<String>,
    /// The method; when absent, the best the configured backends allow.
    pub method: Option<Method>,
    /// Initial hazard vocabulary; default VisDrone-10.
    #[schema(schema_with = prompts_schema)]
    pub prompts: Option<Vec<String>>,
    /// Minimum safe ratio of a feasible candidate.
    #[schema(exclusive_minimum = 0.0, maximum = 1.0)]
    pub eta: f64,
    /// Candidate radius in pixels when no pad is found.
    #[schema(minimum = 1.0, maximum = 10000.0)]
    pub radius_px: f64,
    /// Feasible candidates kept (and shown to the ranking agent).
    #[schema(minimum = 1, maximum = 1000)]
    pub top_k: usize,
    /// Zones returned: at most this many, and no more than the `top_k` candidates kept.
    #[schema(minimum = 1, maximum = 100)]
    pub top_n: usize,
    /// VLM refinement rounds.
    #[schema(minimum = 0, maximum = 5)]
    pub refine_rounds: u32,
    /// Where the pad is, `[x, y, w, h]` in pixels of the decision frame, when the client knows.
    #[schema(schema_with = pad_bbox_schema)]
    pub pad_bbox: Option<[f64; 4]>,
    /// Parameters of the geometric-hazard step.
    pub gradient: GradientParams,
    /// Free labels, e.g. `drone_id`, `mission_id`.
    #[schema(schema_with = labels_schema)]
    pub labels: BTreeMap<String, String>,
    /// How depth values are read: the pictures, the VLM's depth images and the ground fit depend on it.
    pub depth_convention: DepthConvention,
    /// How many times agent 1 is asked (1-5); the majority verdict wins.
    #[schema(minimum = 1, maximum = 5)]
    pub vlm_samples: u32,
    /// The drone's camera and pose; with it, heights above the ground and zones in metres.
    pub camera: Option<Camera>,
    /// The parcel's footprint plus margin, metres: candidates are ground disks of this radius
    /// (needs `camera`); default the pad's, else 0.5.
    #[schema(minimum = 0.05, maximum = 50.0)]
    pub drop_radius_m: Option<f64>,
    /// Which heights above or below the ground are hazards (needs `camera`).
    pub elevation: ElevationParams,
    /// Motion within the batch: moving objects are hazards where they are and where they
    /// are going.
    pub motion: MotionParams,
    /// The ways the run must look (each at most once): when one was not, the run answers
    /// no zone, no candidate and no pad verdict, with a `coverage_below_required` warning.
    #[schema(schema_with = require_schema)]
    pub require: Vec<RequiredCoverage>,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            preference: None,
            method: None,
            prompts: None,
            eta: 0.95,
            radius_px: 100.0,
            top_k: 30,
            top_n: 3,
            refine_rounds: 1,
            pad_bbox: None,
            gradient: GradientParams::default(),
            labels: BTreeMap::new(),
            depth_convention: DepthConvention::default(),
            vlm_samples: 1,
            camera: None,
            drop_radius_m: None,
            elevation: ElevationParams::default(),
            motion: MotionParams::default(),
            require: Vec::new(),
        }
    }
}

impl RunOptions {
    /// Parses and validates the JSON of run options.
    pub fn from_json(text: &str) -> Result<Self, PipelineError> {
        match serde_json::from_str::<serde_json::Value>(text) {
            Ok(value) => Self::from_value(value),
            // Not JSON at all: serde's message says where.
            Err(e) => Err(PipelineError::InvalidOptions(describe_error(None, &e))),
        }
    }

    /// Options from a parsed JSON value (the `options` of a JSON batch), validated.
    pub fn from_value(mut value: serde_json::Value) -> Result<Self, PipelineError> {
        whole_numbers_as_integers(&mut value);
        let options: RunOptions = serde_json::from_value(value.clone())
            .map_err(|e| PipelineError::InvalidOptions(describe_error(Some(&value), &e)))?;
        options.validate()?;
        Ok(options)
    }

    /// These options as a run of `frame_count` frames takes them, its choices filled in:
    /// the method (`default_method` when none was asked for) and whether motion is
    /// looked for (see [`MotionParams::enabled`]).
    pub fn effective(mut self, default_method: Method, frame_count: usize) -> RunOptions {
        let method = *self.method.get_or_insert(default_method);
        let looks_for_motion = self
            .motion
            .looks_for_motion(method.looks_for_motion_by_default(), frame_count);
        self.motion.enabled = Some(looks_for_motion);
        self
    }

    /// The initial prompt list in effect.
    pub fn initial_prompts(&self) -> Vec<String> {
        match &self.prompts {
            Some(list) => list.clone(),
            None => VISDRONE_PROMPTS.iter().map(|s| s.to_string()).collect(),
        }
    }

    /// Checks every range; the message names the option and what is allowed.
    pub fn validate(&self) -> Result<(), PipelineError> {
        self.check().map_err(PipelineError::InvalidOptions)
    }

    fn check(&self) -> Result<(), String> {
        if let Some(p) = &self.preference {
            // Characters, as the API document's maxLength counts them.
            let length = p.chars().count();
            if length > MAX_PREFERENCE_LEN {
                return Err(format!(
                    "preference is {length} characters long; at most {MAX_PREFERENCE_LEN} are allowed"
                ));
            }
        }
        if let Some(prompts) = &self.prompts {
            if prompts.is_empty() || prompts.len() > MAX_PROMPTS {
                return Err(format!(
                    "prompts must hold 1 to {MAX_PROMPTS} entries, got {}",
                    prompts.len()
                ));
            }
            for p in prompts {
                if p.trim().is_empty() || p.chars().count() > MAX_PROMPT_LEN {
                    return Err(format!(
                        "each prompt must be 1 to {MAX_PROMPT_LEN} characters of text, got {p:?}"
                    ));
                }
            }
        }
        if !(self.eta.is_finite() && self.eta > 0.0 && self.eta <= 1.0) {
            return Err(format!("eta must be in (0, 1], got {}", self.eta));
        }
        if !(self.radius_px.is_finite() && (MIN_RADIUS_PX..=MAX_RADIUS_PX).contains(&self.radius_px)) {
            return Err(format!(
                "radius_px must be in [{MIN_RADIUS_PX}, {MAX_RADIUS_PX}], got {}",
                self.radius_px
            ));
        }
        if self.top_k == 0 || self.top_k > 1000 {
            return Err(format!("top_k must be from 1 to 1000, got {}", self.top_k));
        }
        if self.top_n == 0 || self.top_n > 100 {
            return Err(format!("top_n must be from 1 to 100, got {}", self.top_n));
        }
        if self.refine_rounds > 5 {
            return Err(format!("refine_rounds must be from 0 to 5, got {}", self.refine_rounds));
        }
        if let Some([x, y, w, h]) = self.pad_bbox {
            // A pad under a pixel is no pad a camera saw, and its radius would ask for
            // billions of candidate circles.
            if ![x, y, w, h].iter().all(|v| v.is_finite()) || x < 0.0 || y < 0.0 || w < 1.0 || h < 1.0 {
                return Err(format!(
                    "pad_bbox must be [x, y, w, h] in pixels with x, y >= 0 and w, h >= 1, got {:?}",
                    [x, y, w, h]
                ));
            }
        }
        self.gradient.validate()?;
        if self.labels.len() > MAX_LABELS {
            return Err(format!(
                "labels may hold at most {MAX_LABELS} pairs, got {}",
                self.labels.len()
            ));
        }
        for (k, v) in &self.labels {
            if k.is_empty() || k.chars().count() > MAX_LABEL_LEN || v.chars().count() > MAX_LABEL_LEN || k.contains(':')
            {
                return Err(format!(
                    "label keys must be 1 to {MAX_LABEL_LEN} characters without ':', values at most {MAX_LABEL_LEN}; got {k:?}"
                ));
            }
        }
        if !(1..=5).contains(&self.vlm_samples) {
            return Err(format!("vlm_samples must be from 1 to 5, got {}", self.vlm_samples));
        }
        if let Some(camera) = &self.camera {
            camera.check()?;
        }
        if let Some(r) = self.drop_radius_m {
            if !(r.is_finite() && (MIN_DROP_RADIUS_M..=MAX_DROP_RADIUS_M).contains(&r)) {
                return Err(format!(
                    "drop_radius_m must be in [{MIN_DROP_RADIUS_M}, {MAX_DROP_RADIUS_M}] metres, got {r}"
                ));
            }
        }
        self.elevation.validate()?;
        self.motion.check()?;
        // The document says `uniqueItems`: a repeated kind is refused, not merged.
        if let Some((at, kind)) = self
            .require
            .iter()
            .enumerate()
            .find(|(at, kind)| self.require[..*at].contains(kind))
        {
            return Err(format!(
                "require names {kind} twice (entry {at}); each kind at most once"
            ));
        }
        Ok(())
    }

    /// Checks what depends on the frame size: the pad box must lie inside the frame.
    pub fn validate_for_frame(&self, width: usize, height: usize) -> Result<(), PipelineError> {
        if let Some([x, y, w, h]) = self.pad_bbox {
            if x + w > width as f64 || y + h > height as f64 {
                return Err(PipelineError::InvalidOptions(format!(
                    "pad_bbox {:?} reaches outside the {width}x{height} frame",
                    [x, y, w, h]
                )));
            }
        }
        Ok(())
    }
}

/// The first key of `inner` that, set alone on `base`, does not parse as a `T`.
fn nested_key<T: serde::de::DeserializeOwned>(
    name: &str,
    inner: &serde_json::Map<String, serde_json::Value>,
    base: serde_json::Map<String, serde_json::Value>,
) -> Option<String> {
    inner
        .iter()
        .find(|(k, x)| {
            let mut alone = base.clone();
            alone.insert(k.to_string(), (*x).clone());
            serde_json::from_value::<T>(serde_json::Value::Object(alone)).is_err()
        })
        .map(|(k, _)| format!("{name}.{k}"))
}

fn minimal_camera() -> serde_json::Map<String, serde_json::Value> {
    match serde_json::json!({"altitude_m": 1.0, "pitch_deg": 90.0}) {
        serde_json::Value::Object(map) => map,
        _ => unreachable!("an object literal"),
    }
}

/// serde's message names the wrong type but not where it is: find the key whose value alone
/// fails to parse (`gradient.x` for nested ones), so the caller knows which option to fix.
fn describe_error(value: Option<&serde_json::Value>, error: &serde_json::Error) -> String {
    let location = value.and_then(|v| v.as_object()).and_then(|object| {
        object.iter().find_map(|(key, v)| {
            let alone = serde_json::json!({ key: v });
            serde_json::from_value::<RunOptions>(alone).err()?;
            let nested = match (key.as_str(), v.as_object()) {
                ("gradient", Some(inner)) => nested_key::<GradientParams>("gradient", inner, serde_json::Map::new()),
                ("elevation", Some(inner)) => nested_key::<ElevationParams>("elevation", inner, serde_json::Map::new()),
                // A camera needs its pose: a key is to blame when it alone breaks a valid camera.
                ("camera", Some(inner)) => nested_key::<Camera>("camera", inner, minimal_camera()),
                _ => None,
            };
            Some(nested.unwrap_or_else(|| key.clone()))
        })
    });
    match location {
        Some(key) => format!("options are not valid: {key}: {error}"),
        None => format!("options are not valid: {error}"),
    }
}

/// `prompts` in the API document: the bounds `check` enforces (`\S`: not all white space).
fn prompts_schema() -> utoipa::openapi::schema::Array {
    use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, SchemaType, Type};
    let prompt = ObjectBuilder::new()
        .schema_type(Type::String)
        .min_length(Some(1))
        .max_length(Some(MAX_PROMPT_LEN))
        .pattern(Some("\\S"));
    ArrayBuilder::new()
        .schema_type(SchemaType::from_iter([Type::Array, Type::Null]))
        .items(prompt)
        .min_items(Some(1))
        .max_items(Some(MAX_PROMPTS))
        .description(Some(
            "Initial hazard vocabulary; default VisDrone-10. 1 to 64 prompts, each 1 to 200 characters, \
             not all white space.",
        ))
        .build()
}

/// `require` in the API document: the kinds, each at most once, as `check` enforces.
fn require_schema() -> utoipa::openapi::schema::Array {
    use utoipa::openapi::schema::ArrayBuilder;
    use utoipa::openapi::Ref;
    ArrayBuilder::new()
        .items(Ref::from_schema_name("RequiredCoverage"))
        .unique_items(true)
        .default(Some(serde_json::json!([])))
        .description(Some(
            "The ways the run must look, each at most once: `depth`, `elevation`, `semantic`, `vlm`, `motion`. \
             When one was not, the run answers no zone, no candidate and no pad verdict, with a \
             `coverage_below_required` warning naming it.",
        ))
        .build()
}

/// `labels` in the API document: the bounds `check` enforces.
pub(crate) fn labels_schema() -> utoipa::openapi::schema::Object {
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    let text = |min: usize| {
        ObjectBuilder::new()
            .schema_type(Type::String)
            .min_length((min > 0).then_some(min))
            .max_length(Some(MAX_LABEL_LEN))
    };
    ObjectBuilder::new()
        .schema_type(Type::Object)
        .additional_properties(Some(text(0)))
        .property_names(Some(text(1).pattern(Some("^[^:]*$"))))
        .max_properties(Some(MAX_LABELS))
        .default(Some(serde_json::json!({})))
        .description(Some(
            "Free labels, e.g. `drone_id`, `mission_id` (at most 16; keys 1 to 128 characters without `:`, \
             values at most 128).",
        ))
        .build()
}

/// `pad_bbox` in the API document: four numbers, `x, y >= 0` and `w, h >= 1`, as `check`
/// enforces.
fn pad_bbox_schema() -> utoipa::openapi::schema::Array {
    use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, SchemaType, Type};
    let at_least = |min: f64| {
        ObjectBuilder::new()
            .schema_type(Type::Number)
            .minimum(Some(min))
            .build()
    };
    ArrayBuilder::new()
        .schema_type(SchemaType::from_iter([Type::Array, Type::Null]))
        .prefix_items([at_least(0.0), at_least(0.0), at_least(1.0), at_least(1.0)])
        // Not `items: false`, which generators refuse: `maxItems` already stops a fifth.
        .items(ObjectBuilder::new().schema_type(Type::Number))
        .min_items(Some(4))
        .max_items(Some(4))
        .description(Some(
            "Where the pad is, `[x, y, w, h]` in pixels of the decision frame, when the client knows.",
        ))
        .build()
}

/// Writes every whole number of `value` as an integer: JSON Schema counts `3.0` as the
/// integer 3, serde's integer fields refuse it (and its float fields take integers).
pub fn whole_numbers_as_integers(value: &mut serde_json::Value) {
    use serde_json::Value;
    match value {
        Value::Number(n) if n.is_f64() => {
            // Within ±2^53 a float is exactly the integer it reads as.
            let x = n.as_f64().unwrap_or(f64::NAN);
            if x.fract() == 0.0 && x.abs() <= 9_007_199_254_740_992.0 {
                *value = Value::from(x as i64);
            }
        }
        Value::Array(items) => items.iter_mut().for_each(whole_numbers_as_integers),
        Value::Object(map) => map.values_mut().for_each(whole_numbers_as_integers),
        _ => {}
    }
}

/// An odd side from 1 to 101 pixels in the API document: JSON Schema cannot say "odd"
/// (`multipleOf` only says even), so the sides are listed.
fn odd_side_schema() -> utoipa::openapi::schema::Object {
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    ObjectBuilder::new()
        .schema_type(Type::Integer)
        .enum_values(Some((1..=MAX_SIDE).step_by(2)))
        .description(Some("An odd number of pixels from 1 to 101."))
        .build()
}

/// The largest window or kernel side.
const MAX_SIDE: usize = 101;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn whole_numbers_written_as_floats_are_integers() {
        let options = RunOptions::from_json(r#"{"top_n": 3.0, "gradient": {"window": 5.0, "sigma": 2}}"#).unwrap();
        assert_eq!(
            (options.top_n, options.gradient.window, options.gradient.sigma),
            (3, 5, 2.0)
        );
        for fractional in [r#"{"top_n": 3.5}"#, r#"{"top_n": 1e300}"#] {
            assert!(RunOptions::from_json(fractional).is_err(), "{fractional}");
        }
    }

    #[test]
    fn empty_object_gives_the_defaults_of_method_md() {
        let o = RunOptions::from_json("{}").unwrap();
        assert_eq!(o, RunOptions::default());
        assert_eq!(o.initial_prompts().len(), 10);
        assert_eq!(o.gradient.min_flat_area(1280, 720), 922);
    }

    #[test]
    fn the_effective_options_say_the_method_and_whether_motion_is_looked_for() {
        let absent = RunOptions::from_json("{}").unwrap();
        assert_eq!(absent.motion.enabled, None);
        let effective = absent.clone().effective(Method::Geometry, 5);
        assert_eq!(
            (effective.method, effective.motion.enabled),
            (Some(Method::Geometry), Some(true))
        );
        assert_eq!(
            absent.clone().effective(Method::Geometry, 2).motion.enabled,
            Some(false)
        );
        let paper = RunOptions::from_json(r#"{"method": "gradient", "motion": {"enabled": null}}"#).unwrap();
        assert_eq!(paper.effective(Method::Geometry, 5).motion.enabled, Some(false));
        // An explicit choice stands, for the paper's baselines too.
        let asked = RunOptions::from_json(r#"{"method": "gradient", "motion": {"enabled": true}}"#).unwrap();
        assert_eq!(asked.effective(Method::Geometry, 5).motion.enabled, Some(true));
        let off = RunOptions::from_json(r#"{"motion": {"enabled": false}}"#).unwrap();
        assert_eq!(off.effective(Method::Seesay, 5).motion.enabled, Some(false));
    }

    #[test]
    fn unknown_keys_are_refused_with_their_name() {
        let err = RunOptions::from_json(r#"{"etaa": 0.9}"#).unwrap_err().to_string();
        assert!(err.contains("etaa"), "{err}");
        let err = RunOptions::from_json(r#"{"gradient": {"sigmaa": 1}}"#)
            .unwrap_err()
            .to_string();
        assert!(err.contains("sigmaa"), "{err}");
    }

    #[test]
    fn values_of_the_wrong_type_are_refused_with_their_key() {
        for (json, key) in [
            (r#"{"eta": "high"}"#, "eta: "),
            (r#"{"top_k": -1}"#, "top_k: "),
            (r#"{"top_n": 99999999999999999999999}"#, "top_n: "),
            (r#"{"gradient": {"window": "wide"}}"#, "gradient.window: "),
        ] {
            let err = RunOptions::from_json(json).unwrap_err().to_string();
            assert!(err.contains(key), "{json}: {err}");
            let value: serde_json::Value = serde_json::from_str(json).unwrap();
            let err = RunOptions::from_value(value).unwrap_err().to_string();
            assert!(err.contains(key), "{json}: {err}");
        }
    }

    #[test]
    fn methods_parse_by_their_names() {
        let o = RunOptions::from_json(r#"{"method": "detector+gradient"}"#).unwrap();
        assert_eq!(o.method, Some(Method::DetectorGradient));
        assert!(RunOptions::from_json(r#"{"method": "magic"}"#).is_err());
        for m in Method::ALL {
            assert_eq!(Method::parse(m.name()), Some(m));
        }
    }

    #[test]
    fn out_of_range_values_name_the_option() {
        for (json, key) in [
            (r#"{"eta": 1.5}"#, "eta"),
            (r#"{"top_n": 0}"#, "top_n"),
            (r#"{"gradient": {"window": 4}}"#, "gradient.window"),
            (r#"{"vlm_samples": 9}"#, "vlm_samples"),
            (r#"{"pad_bbox": [1, 2, -3, 4]}"#, "pad_bbox"),
            (r#"{"pad_bbox": [0, 0, 0.001, 0.001]}"#, "pad_bbox"),
            (r#"{"radius_px": 0.5}"#, "radius_px"),
            (r#"{"drop_radius_m": 0}"#, "drop_radius_m"),
            (r#"{"elevation": {"max_height_m": -1}}"#, "elevation.max_height_m"),
            (
                r#"{"camera": {"altitude_m": -4, "pitch_deg": 60, "hfov_deg": 80}}"#,
                "camera.altitude_m",
            ),
            (
                r#"{"camera": {"altitude_m": 4, "pitch_deg": 60}}"#,
                "hfov_deg or focal_px",
            ),
            (
                r#"{"camera": {"altitude_m": 4, "pitch_deg": 60, "hfov_deg": "wide"}}"#,
                "camera.hfov_deg",
            ),
            (
                r#"{"camera": {"altitude_m": 4, "pitch_deg": 60, "hfov_deg": 80, "fov": 1}}"#,
                "camera.fov",
            ),
            (r#"{"camera": {"pitch_deg": 60, "hfov_deg": 80}}"#, "altitude_m"),
        ] {
            let err = RunOptions::from_json(json).unwrap_err().to_string();
            assert!(err.contains(key), "{json}: {err}");
        }
    }

    #[test]
    fn required_kinds_parse_by_their_names() {
        let o = RunOptions::from_json(r#"{"require": ["elevation", "semantic"]}"#).unwrap();
        assert_eq!(o.require, [RequiredCoverage::Elevation, RequiredCoverage::Semantic]);
        for kind in RequiredCoverage::ALL {
            assert_eq!(RequiredCoverage::parse(kind.name()), Some(kind));
            let json = serde_json::json!({ "require": [kind.name()] });
            assert_eq!(RunOptions::from_value(json).unwrap().require, [kind]);
        }
    }

    #[test]
    fn an_unknown_required_kind_is_named_with_the_known_ones() {
        let err = RunOptions::from_json(r#"{"require": ["depth", "colour"]}"#)
            .unwrap_err()
            .to_string();
        assert!(err.contains("require: ") && err.contains("colour"), "{err}");
        for kind in RequiredCoverage::ALL {
            assert!(err.contains(kind.name()), "{kind} not listed: {err}");
        }
    }

    #[test]
    fn a_require_that_is_not_a_list_of_kinds_is_refused_by_name() {
        for json in [
            r#"{"require": "depth"}"#,
            r#"{"require": [1]}"#,
            r#"{"require": null}"#,
            r#"{"require": ["depth", "depth"]}"#,
        ] {
            let err = RunOptions::from_json(json).unwrap_err().to_string();
            assert!(err.contains("require"), "{json}: {err}");
        }
    }

    #[test]
    fn a_camera_with_its_pose_and_the_millimetre_convention_parse() {
        let o = RunOptions::from_json(
            r#"{"camera": {"altitude_m": 4, "pitch_deg": 60, "hfov_deg": 80, "yaw_deg": 10,
                "position": {"lat_deg": 48.1, "lon_deg": 11.5}}, "drop_radius_m": 0.4,
                "depth_convention": "millimetres", "elevation": {"max_height_m": 0.2}}"#,
        )
        .unwrap();
        let camera = o.camera.unwrap();
        assert_eq!((camera.altitude_m, camera.yaw_deg), (4.0, Some(10.0)));
        assert_eq!(o.depth_convention, DepthConvention::Millimetres);
        assert_eq!(o.elevation.max_height_m, 0.2);
        assert!(o.elevation.enabled);
    }

    #[test]
    fn pad_box_outside_the_frame_is_refused() {
        let o = RunOptions::from_json(r#"{"pad_bbox": [1200, 10, 100, 50]}"#).unwrap();
        assert!(o.validate_for_frame(1280, 720).is_err());
        assert!(o.validate_for_frame(1300, 720).is_ok());
    }

    proptest::proptest! {
        #[test]
        fn any_text_parses_or_fails_cleanly(text in ".{0,200}") {
            let _ = RunOptions::from_json(&text);
        }

        #[test]
        fn any_numbers_in_known_keys_parse_or_fail_cleanly(
            eta in proptest::num::f64::ANY,
            radius in proptest::num::f64::ANY,
            top_k in proptest::num::i64::ANY,
            sigma in proptest::num::f32::ANY,
            window in proptest::num::i64::ANY,
        ) {
            let json = format!(
                r#"{{"eta": {eta}, "radius_px": {radius}, "top_k": {top_k}, "gradient": {{"sigma": {sigma}, "window": {window}}}}}"#
            );
            if let Ok(options) = RunOptions::from_json(&json) {
                proptest::prop_assert!(options.eta > 0.0 && options.eta <= 1.0);
                proptest::prop_assert!(options.gradient.window % 2 == 1);
            }
        }
    }
}
