//! Scene specifications: what a TOML scene file may say, parsed with `deny_unknown_fields` and
//! checked by [`Scene::validate`], whose errors name the field, the value and the allowed range.
//!
//! World frame: metres, z up, origin on the floor below the table's centre; the table top is the
//! plane z = `table.height_m`. Horizontal positions on the table (`center_m`) are world x, y.
//! Everything random in a scene is a [`Range`] or [`DurationDist`] sampled per episode from the
//! episode's seed (see `crate::synth::script::EpisodeSetup`).

pub mod camera;
pub mod family;

mod range;
pub(crate) mod validate;

use std::path::Path;

use serde::{Deserialize, Serialize};

pub use range::{DurationDist, Range};
pub use validate::{
    FINGERTIP_CLEARANCE_M, GRASP_CLEARANCE_M, MIN_PAUSE_S, SceneError, ValidationError,
};

/// A complete scene file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    pub name: String,
    /// Frames per second of the recorded (labelled, rendered) stream.
    pub frame_rate_hz: f64,
    /// Physics steps per second; an integer multiple of `frame_rate_hz`, at least 240.
    pub physics_rate_hz: f64,
    pub table: TableSpec,
    pub target: ObjectSpec,
    /// Objects that are not picked; they only have to stay out of the way. Default: none.
    #[serde(default)]
    pub distractors: Vec<ObjectSpec>,
    pub place: RegionSpec,
    pub gripper: GripperSpec,
    pub hand: HandSpec,
    pub motion: MotionSpec,
    pub cameras: Vec<CameraSpec>,
    /// Default: none (renderers then use a fixed overhead light).
    #[serde(default)]
    pub lights: Vec<LightSpec>,
    pub timing: TimingProfiles,
    /// Default: no randomisation beyond the objects' colour ranges.
    #[serde(default)]
    pub appearance: AppearanceSpec,
    /// What the depth camera does to the rendered z. Default: ideal.
    #[serde(default)]
    pub depth: DepthSpec,
    /// The arm carrying the gripper in robot demonstrations. Default: none (the gripper
    /// floats, as it did before arms).
    #[serde(default)]
    pub robot: Option<RobotSpec>,
    /// A scene family: what each episode draws beyond the ranges above (layout, object, extra
    /// distractors, camera rig; see [`family`]). Default: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub family: Option<family::FamilySpec>,
}

/// Robots whose URDF and meshes ship inside alignsim (`robot.model`).
pub const BUILTIN_ROBOTS: &[&str] = &["flexiv_rizon4"];

/// An articulated arm from a URDF with the gripper on its flange (`[robot]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    /// A robot built into alignsim (its URDF and meshes ship inside the binary):
    /// `"flexiv_rizon4"` (RH20T's Flexiv Rizon 4). Give this or `urdf`.
    #[serde(default)]
    pub model: Option<String>,
    /// A URDF file, relative to the scene file ([`Scene::load`] resolves it; [`Scene::parse`]
    /// leaves it relative to the working directory); its meshes relative to the URDF.
    #[serde(default)]
    pub urdf: Option<std::path::PathBuf>,
    /// The link the gripper is mounted on. Default "flange".
    #[serde(default = "default_flange_link")]
    pub flange_link: String,
    /// World position of the URDF's root link (its base on the table).
    pub base_m: [f64; 3],
    /// Rotation of the root link about world z.
    #[serde(default)]
    pub base_yaw_rad: f64,
    /// Length of the coupling between the flange and the gripper's palm (RH20T's grippers sit
    /// on an adapter; the in-hand camera's mount assumes the TCP well below the flange).
    /// Default 0.12.
    #[serde(default = "default_mount_length_m")]
    pub mount_length_m: f64,
    /// One angle per joint: the posture the inverse kinematics prefers (the redundancy is pulled
    /// towards it, and a path's first solve starts there).
    pub rest_rad: Vec<f64>,
    /// Where the arm parks, out of the way, while a human demonstrates. Default: `rest_rad`.
    #[serde(default)]
    pub park_rad: Option<Vec<f64>>,
}

fn default_mount_length_m() -> f64 {
    0.12
}

fn default_flange_link() -> String {
    "flange".into()
}

/// Which depth camera model turns rendered z into the recorded depth.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthModelKind {
    /// The renderer's z (float precision; PNG depth keeps whole millimetres).
    #[default]
    Ideal,
    /// An active-stereo RealSense D400-series camera (RH20T's D415 and D435): disparity noise
    /// (so z noise grows with z squared), sub-pixel disparity quantisation, invalid (0) pixels
    /// where the second imager is occluded (beside depth edges), on steep and on dark
    /// surfaces, and outside the working range. See [`crate::synth::sensor`].
    Realsense,
}

/// The depth camera model (`[depth]`). The stereo parameters apply to `realsense` only.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthSpec {
    pub model: DepthModelKind,
    /// Distance between the two infrared imagers; the second sits at +x of the depth frame.
    /// Default 0.055 m (D415; a D435's is 0.050 m).
    pub baseline_m: f64,
    /// RMS disparity error of the stereo matcher in sensor pixels. Default 0.08.
    pub disparity_noise_px: f64,
    /// Disparity resolution: steps per pixel. Default 32 (D400's sub-pixel resolution).
    pub subpixel_steps: u32,
    /// Image width the matching runs at; the camera's focal length is scaled to it. Default
    /// 1280 (RH20T records 1280 x 720).
    pub sensor_width_px: u32,
    /// Working range; depth outside it is invalid. Defaults 0.2 m and 6 m.
    pub min_range_m: f64,
    pub max_range_m: f64,
    /// Surfaces seen more obliquely than this (angle between the view ray and the normal)
    /// give no depth. Default 80 degrees.
    pub max_incidence_deg: f64,
    /// Linear luminance below which a surface counts as dark. Default 0.03.
    pub dark_luminance: f64,
    /// Fraction of dark pixels without depth. Default 0.5.
    pub dark_invalid_fraction: f64,
}

impl Default for DepthSpec {
    fn default() -> Self {
        DepthSpec {
            model: DepthModelKind::Ideal,
            baseline_m: 0.055,
            disparity_noise_px: 0.08,
            subpixel_steps: 32,
            sensor_width_px: 1280,
            min_range_m: 0.2,
            max_range_m: 6.0,
            max_incidence_deg: 80.0,
            dark_luminance: 0.03,
            dark_invalid_fraction: 0.5,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TableSpec {
    /// Top surface extent along world x and y.
    pub size_m: [f64; 2],
    /// Height of the top surface above the floor.
    pub height_m: f64,
    /// Slab thickness. Default 0.04.
    #[serde(default = "default_table_thickness_m")]
    pub thickness_m: f64,
    pub friction: f64,
    /// Linear RGB in [0, 1].
    pub color: [f64; 3],
    /// Procedural texture. Default plain.
    #[serde(default)]
    pub texture: TextureKind,
}

/// Procedural surface textures (multiplied with the surface colour).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TextureKind {
    #[default]
    Plain,
    Wood,
    Tiles,
    Speckle,
}

impl TextureKind {
    pub const ALL: [TextureKind; 4] = [
        TextureKind::Plain,
        TextureKind::Wood,
        TextureKind::Tiles,
        TextureKind::Speckle,
    ];
}

/// Per-episode appearance randomisation, all drawn from the episode's `Appearance` stream.
/// Every default leaves the appearance as the scene states it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AppearanceSpec {
    /// Uniform jitter added to each channel of the table colour. Default 0.
    pub table_color_jitter: f64,
    /// Table textures to draw from. Default: empty, meaning the table's own `texture`.
    pub table_textures: Vec<TextureKind>,
    /// Floor textures to draw from. Default: tiles.
    pub floor_textures: Vec<TextureKind>,
    /// Largest tilt of each directional light away from its stated direction. Default 0.
    pub light_direction_jitter_rad: f64,
    /// Uniform jitter of each camera centre per axis (half-width). Default 0.
    pub camera_position_jitter_m: f64,
    /// Uniform jitter of each camera's rotation about each of its axes (half-width). Default 0.
    pub camera_rotation_jitter_rad: f64,
    /// Standard deviation of Gaussian depth noise at 1 m, growing with z squared like a stereo
    /// sensor's. Default 0 (off).
    pub depth_noise_at_1m_m: f64,
}

impl Default for AppearanceSpec {
    fn default() -> Self {
        AppearanceSpec {
            table_color_jitter: 0.0,
            table_textures: Vec::new(),
            floor_textures: vec![TextureKind::Tiles],
            light_direction_jitter_rad: 0.0,
            camera_position_jitter_m: 0.0,
            camera_rotation_jitter_rad: 0.0,
            depth_noise_at_1m_m: 0.0,
        }
    }
}

fn default_table_thickness_m() -> f64 {
    0.04
}

/// Primitive shapes an object may have.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ShapeKind {
    Box,
    Cylinder,
    Sphere,
}

/// A pickable (or distractor) object; every physical quantity is a range sampled per episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectSpec {
    pub shape: ShapeKind,
    /// Box only: full extents along the object's x, y, z.
    #[serde(default)]
    pub size_m: Option<[Range; 3]>,
    /// Cylinder and sphere.
    #[serde(default)]
    pub radius_m: Option<Range>,
    /// Cylinder only: full height.
    #[serde(default)]
    pub height_m: Option<Range>,
    pub mass_kg: Range,
    pub friction: Range,
    /// Linear RGB, each channel a range in [0, 1].
    pub color: [Range; 3],
    /// Where the object's centre may start on the table.
    pub spawn: RegionSpec,
    /// Rotation about world z. Default 0.
    #[serde(default = "zero_range")]
    pub yaw_rad: Range,
    /// Rolling resistance coefficient on the table (rolling-resistance torque = this x weight x
    /// radius, against the spin of a rolling sphere). Default 0.005 (a hard ball on a wooden
    /// or laminate table top: 0.001-0.01).
    #[serde(default = "default_rolling_resistance")]
    pub rolling_resistance: f64,
}

fn zero_range() -> Range {
    Range::Fixed(0.0)
}

fn default_rolling_resistance() -> f64 {
    0.005
}

/// An axis-aligned rectangle on the table top.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegionSpec {
    pub center_m: [f64; 2],
    pub half_extent_m: [f64; 2],
}

impl RegionSpec {
    pub fn contains(&self, xy: [f64; 2]) -> bool {
        (0..2).all(|i| (xy[i] - self.center_m[i]).abs() <= self.half_extent_m[i])
    }

    pub(crate) fn overlaps(&self, other: &RegionSpec) -> bool {
        (0..2).all(|i| {
            (self.center_m[i] - other.center_m[i]).abs()
                < self.half_extent_m[i] + other.half_extent_m[i]
        })
    }
}

/// A parallel-jaw gripper: a palm and two box fingers on prismatic joints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperSpec {
    /// Palm box full extents (x = closing direction, y, z).
    pub palm_size_m: [f64; 3],
    /// Finger extent along z (downwards from the palm).
    pub finger_length_m: f64,
    /// Finger extent along y.
    pub finger_width_m: f64,
    /// Finger extent along the closing direction.
    pub finger_thickness_m: f64,
    /// Largest gap between the finger pads.
    pub max_opening_m: f64,
    /// Squeeze force of each finger's motor.
    pub grip_force_n: f64,
    /// Finger pad friction. Default 1.0 (rubber pads).
    #[serde(default = "default_pad_friction")]
    pub finger_friction: f64,
    /// Mass of each finger. Default 0.05.
    #[serde(default = "default_digit_mass_kg")]
    pub finger_mass_kg: f64,
}

/// The human-hand stand-in: palm box, thumb and index capsules, forearm capsule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandSpec {
    pub palm_size_m: [f64; 3],
    pub digit_radius_m: f64,
    pub thumb_length_m: f64,
    pub index_length_m: f64,
    pub forearm_radius_m: f64,
    pub forearm_length_m: f64,
    /// Largest thumb-index gap.
    pub max_opening_m: f64,
    pub grip_force_n: f64,
    /// Default 1.0.
    #[serde(default = "default_pad_friction")]
    pub skin_friction: f64,
    /// Mass of each digit. Default 0.05.
    #[serde(default = "default_digit_mass_kg")]
    pub digit_mass_kg: f64,
}

fn default_pad_friction() -> f64 {
    1.0
}

fn default_digit_mass_kg() -> f64 {
    0.05
}

/// Where the effector starts and how high it carries things.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionSpec {
    /// Tool centre point at rest, world frame.
    pub home_m: [f64; 3],
    /// Uniform jitter of the home position per axis (half-width). Default 0.
    #[serde(default)]
    pub home_jitter_m: f64,
    /// Height of the pre-grasp point above the grasp point.
    pub approach_height_m: f64,
    /// Lift of the object's bottom above the table while carrying.
    pub lift_height_m: f64,
    /// Jitter of the grasp yaw about the object's face normal (half-width). Default 0.
    #[serde(default)]
    pub grasp_yaw_jitter_rad: f64,
    /// Human-like variation of the scripted paths (`[motion.variation]`). Default: on.
    #[serde(default)]
    pub variation: VariationSpec,
}

/// Per-demonstration variation of the scripted motion, drawn from the demonstration's seed
/// (`[motion.variation]`): curved reaches through a via-point, an oblique final approach along
/// the digits' faces, speed profiles skewed away from minimum jerk, a wrist that turns during
/// the reach, hesitations, re-grasps, and, for the hand, diagonal carries and tremor. Phase
/// durations are drawn as without it, so RH20T's timing shares hold either way.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VariationSpec {
    /// Off: straight minimum-jerk legs at a constant yaw (the plain script). Default true.
    pub enabled: bool,
    /// Largest offset of the reach's via-point from the straight line, as a fraction of the
    /// reach's length (sideways or upwards). Default 0.25.
    pub via_offset_fraction: f64,
    /// Largest horizontal offset of the pre-grasp point along the digits' faces (towards the
    /// home side), as a fraction of `approach_height_m`: the descent comes in obliquely
    /// without sweeping a digit through the object. Default 0.5.
    pub approach_tilt_fraction: f64,
    /// Largest skew of a move's speed profile: progress is min_jerk(tau + k tau (1 - tau)) with
    /// |k| up to this (0: symmetric minimum jerk; k > 0 peaks early). Default 0.3.
    pub speed_skew: f64,
    /// Largest yaw between the home pose and the grasp, turned during the reach (and a new one
    /// on the way home). Default 0.4 rad.
    pub wrist_turn_rad: f64,
    /// Probability that a reach hesitates: its two sub-movements barely overlap, so the effector
    /// slows almost to a stop at the via-point. Default 0.2.
    pub hesitation_probability: f64,
    /// Probability of a re-grasp: the digits close on the object off-centre, open, the effector
    /// adjusts, and they close again. Default 0.1.
    pub regrasp_probability: f64,
    /// Largest offset of the first attempt along the digits' faces. Default 0.005 m.
    pub regrasp_offset_m: f64,
    /// Human only: probability that lifting and transporting overlap (a diagonal carry) in a
    /// demonstration without a hold. Default 0.7.
    pub diagonal_carry_probability: f64,
    /// Human only: largest tremor amplitude per axis (one sinusoid each at 8-12 Hz, the
    /// physiological tremor band). Default 5e-5 m.
    pub tremor_m: f64,
}

impl Default for VariationSpec {
    fn default() -> Self {
        VariationSpec {
            enabled: true,
            via_offset_fraction: 0.25,
            approach_tilt_fraction: 0.5,
            speed_skew: 0.3,
            wrist_turn_rad: 0.4,
            hesitation_probability: 0.2,
            regrasp_probability: 0.1,
            regrasp_offset_m: 0.005,
            diagonal_carry_probability: 0.7,
            tremor_m: 5e-5,
        }
    }
}

/// A pinhole camera. Give its pose one way: `eye_m` + `look_at_m` (+ `up`), `world_to_camera`,
/// or `tcp_to_camera` for a camera riding on the gripper.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// Camera name; RH20T serial numbers are used as names.
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    #[serde(default)]
    pub eye_m: Option<[f64; 3]>,
    #[serde(default)]
    pub look_at_m: Option<[f64; 3]>,
    /// World direction that appears upwards in the image. Default [0, 0, 1]; for a camera
    /// looking straight down give a horizontal one.
    #[serde(default)]
    pub up: Option<[f64; 3]>,
    /// Row-major 4x4 rigid transform from world to the camera optical frame (x right, y down,
    /// z forward).
    #[serde(default)]
    pub world_to_camera: Option<[[f64; 4]; 4]>,
    /// Row-major 4x4 rigid transform from the TCP frame to the camera optical frame, for a
    /// camera mounted on the gripper (RH20T's in-hand camera and its configuration's
    /// `tc_mat`). TCP axes as RH20T's: z along the approach, y the closing direction. The
    /// camera moves with the gripper in robot episodes and stays at the calibration pose in
    /// human ones (the arm is parked while a person demonstrates).
    #[serde(default)]
    pub tcp_to_camera: Option<[[f64; 4]; 4]>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LightKind {
    Directional,
    Ambient,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightSpec {
    pub kind: LightKind,
    /// Directional only: direction the light travels, world frame.
    #[serde(default)]
    pub direction: Option<[f64; 3]>,
    pub intensity: Range,
    /// Default white.
    #[serde(default = "white")]
    pub color: [f64; 3],
}

fn white() -> [f64; 3] {
    [1.0, 1.0, 1.0]
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimingProfiles {
    pub robot: TimingProfile,
    pub human: TimingProfile,
}

/// Duration distribution of every phase of one embodiment's demonstrations. `idle_s`, `pause_s`
/// and `retreat_s` are the three places the Nothing phase occurs: before reaching, in the middle
/// of reaching (with `pause_probability`), and after releasing.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimingProfile {
    pub idle_s: DurationDist,
    pub reaching_s: DurationDist,
    pub pause_s: DurationDist,
    pub pause_probability: f64,
    pub grasping_s: DurationDist,
    pub lifting_s: DurationDist,
    pub holding_s: DurationDist,
    pub holding_probability: f64,
    pub transporting_s: DurationDist,
    pub placing_s: DurationDist,
    pub releasing_s: DurationDist,
    pub retreat_s: DurationDist,
}

impl TimingProfile {
    /// (field name, distribution) for every duration, in phase order.
    pub fn durations(&self) -> [(&'static str, &DurationDist); 10] {
        [
            ("idle_s", &self.idle_s),
            ("reaching_s", &self.reaching_s),
            ("pause_s", &self.pause_s),
            ("grasping_s", &self.grasping_s),
            ("lifting_s", &self.lifting_s),
            ("holding_s", &self.holding_s),
            ("transporting_s", &self.transporting_s),
            ("placing_s", &self.placing_s),
            ("releasing_s", &self.releasing_s),
            ("retreat_s", &self.retreat_s),
        ]
    }
}

/// The two embodiments a scene scripts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Embodiment {
    Robot,
    Human,
}

impl crate::vocab::choice::Choice for Embodiment {
    const CHOICES: &'static [crate::vocab::choice::Named<Self>] = &[
        crate::vocab::choice::Named {
            value: Embodiment::Robot,
            name: "robot",
            aliases: &[],
            help: "The scripted gripper (or arm)",
        },
        crate::vocab::choice::Named {
            value: Embodiment::Human,
            name: "human",
            aliases: &[],
            help: "The human-hand stand-in",
        },
    ];
}

impl Embodiment {
    pub const ALL: [Embodiment; 2] = [Embodiment::Robot, Embodiment::Human];

    /// The other embodiment of a pair.
    pub fn other(self) -> Embodiment {
        match self {
            Embodiment::Robot => Embodiment::Human,
            Embodiment::Human => Embodiment::Robot,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Embodiment::Robot => "robot",
            Embodiment::Human => "human",
        }
    }
}

impl std::fmt::Display for Embodiment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Scene {
    /// Reads, parses and validates a scene file.
    pub fn load(path: &Path) -> Result<Scene, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut scene = Scene::parse(&text).map_err(|error| error.in_file(path))?;
        if let Some(urdf) = scene.robot.as_mut().and_then(|r| r.urdf.as_mut())
            && urdf.is_relative()
        {
            *urdf = path.parent().unwrap_or(Path::new("")).join(&*urdf);
        }
        Ok(scene)
    }

    /// Parses and validates scene TOML.
    pub fn parse(text: &str) -> Result<Scene, SceneError> {
        let scene: Scene = toml::from_str(text).map_err(|error| SceneError::Parse {
            path: None,
            message: error.to_string(),
        })?;
        scene.validate()?;
        Ok(scene)
    }

    /// Physics ticks between two recorded frames.
    pub fn ticks_per_frame(&self) -> usize {
        (self.physics_rate_hz / self.frame_rate_hz).round() as usize
    }

    /// Physics time step.
    pub fn dt_s(&self) -> f64 {
        1.0 / self.physics_rate_hz
    }

    pub fn timing(&self, embodiment: Embodiment) -> &TimingProfile {
        match embodiment {
            Embodiment::Robot => &self.timing.robot,
            Embodiment::Human => &self.timing.human,
        }
    }

    /// The largest gap an embodiment's digits open to.
    pub fn max_opening_m(&self, embodiment: Embodiment) -> f64 {
        match embodiment {
            Embodiment::Robot => self.gripper.max_opening_m,
            Embodiment::Human => self.hand.max_opening_m,
        }
    }
}

impl ObjectSpec {
    /// Largest possible width the digits must close across (the narrower horizontal extent of a
    /// box, a diameter otherwise).
    pub fn max_grasp_width_m(&self) -> f64 {
        match self.shape {
            ShapeKind::Box => self
                .size_m
                .map(|size| size[0].max().min(size[1].max()))
                .unwrap_or(0.0),
            ShapeKind::Cylinder | ShapeKind::Sphere => {
                2.0 * self.radius_m.map(|r| r.max()).unwrap_or(0.0)
            }
        }
    }

    /// Largest possible height.
    pub fn max_height_m(&self) -> f64 {
        match self.shape {
            ShapeKind::Box => self.size_m.map(|size| size[2].max()).unwrap_or(0.0),
            ShapeKind::Cylinder => self.height_m.map(|h| h.max()).unwrap_or(0.0),
            ShapeKind::Sphere => 2.0 * self.radius_m.map(|r| r.max()).unwrap_or(0.0),
        }
    }

    /// Largest possible horizontal half-diagonal (radius of the footprint's bounding circle).
    pub fn max_footprint_radius_m(&self) -> f64 {
        match self.shape {
            ShapeKind::Box => self
                .size_m
                .map(|size| 0.5 * size[0].max().hypot(size[1].max()))
                .unwrap_or(0.0),
            ShapeKind::Cylinder | ShapeKind::Sphere => {
                self.radius_m.map(|r| r.max()).unwrap_or(0.0)
            }
        }
    }
}
