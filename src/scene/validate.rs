//! Scene validation: every physically impossible or self-contradictory scene is rejected with
//! errors that name the field, the value and what is allowed. All problems are reported at once.

use std::fmt;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4, Point3, Vector3};

use super::family::{self, FamilySpec};
use super::{
    CameraSpec, DepthSpec, DurationDist, GripperSpec, HandSpec, LightKind, ObjectSpec, Range,
    RegionSpec, Scene, ShapeKind, TimingProfile,
};

/// Shortest pause (holding still, waiting mid-reach) a scene may ask for. The auto-labeller
/// treats stillness shorter than this as the end of one motion and the start of the next, so a
/// shorter scripted pause could not be labelled as one.
pub const MIN_PAUSE_S: f64 = 0.25;

/// Clearance the open digits keep on each side of the object while descending around it.
pub const GRASP_CLEARANCE_M: f64 = 0.005;

/// Height of the fingertips above the table at the grasp.
pub const FINGERTIP_CLEARANCE_M: f64 = 0.008;

/// One thing wrong with a scene.
#[derive(Clone, Debug, PartialEq)]
pub struct ValidationError {
    /// Dotted path of the field, e.g. `timing.robot.holding_s.min_s`.
    pub field: String,
    /// The offending value as written.
    pub value: String,
    /// What would be accepted.
    pub expected: String,
}

impl fmt::Display for ValidationError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} = {}: expected {}",
            self.field, self.value, self.expected
        )
    }
}

/// Why a scene could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("cannot read scene file {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}{message}", path.as_ref().map(|p| format!("scene file {}: ", p.display())).unwrap_or_default())]
    Parse {
        path: Option<PathBuf>,
        message: String,
    },
    #[error("{}invalid scene:\n  {}", path.as_ref().map(|p| format!("scene file {}: ", p.display())).unwrap_or_default(), errors.iter().map(ToString::to_string).collect::<Vec<_>>().join("\n  "))]
    Invalid {
        path: Option<PathBuf>,
        errors: Vec<ValidationError>,
    },
}

impl SceneError {
    pub(super) fn in_file(self, file: &Path) -> SceneError {
        match self {
            SceneError::Parse { message, .. } => SceneError::Parse {
                path: Some(file.to_path_buf()),
                message,
            },
            SceneError::Invalid { errors, .. } => SceneError::Invalid {
                path: Some(file.to_path_buf()),
                errors,
            },
            io => io,
        }
    }

    /// The validation problems, empty for I/O and parse errors.
    pub fn validation_errors(&self) -> &[ValidationError] {
        match self {
            SceneError::Invalid { errors, .. } => errors,
            _ => &[],
        }
    }
}

#[derive(Default)]
struct Checker {
    errors: Vec<ValidationError>,
}

impl Checker {
    fn fail(
        &mut self,
        field: impl Into<String>,
        value: impl fmt::Debug,
        expected: impl Into<String>,
    ) {
        self.errors.push(ValidationError {
            field: field.into(),
            value: format!("{value:?}"),
            expected: expected.into(),
        });
    }

    /// `low < value <= high` (or `low <= value` when `low_inclusive`).
    fn within(&mut self, field: &str, value: f64, low: f64, high: f64, low_inclusive: bool) {
        let above = if low_inclusive {
            value >= low
        } else {
            value > low
        };
        if !(above && value <= high) {
            let bracket = if low_inclusive { '[' } else { '(' };
            self.fail(field, value, format!("a value in {bracket}{low}, {high}]"));
        }
    }

    fn positive(&mut self, field: &str, value: f64, high: f64) {
        self.within(field, value, 0.0, high, false);
    }

    fn range(&mut self, field: &str, range: &Range, low: f64, high: f64, low_inclusive: bool) {
        if range.min() > range.max() {
            self.fail(field, range, "[min, max] with min <= max");
        }
        self.within(
            &format!("{field}.min"),
            range.min(),
            low,
            high,
            low_inclusive,
        );
        self.within(
            &format!("{field}.max"),
            range.max(),
            low,
            high,
            low_inclusive,
        );
    }

    fn color(&mut self, field: &str, color: &[f64; 3]) {
        for (i, &channel) in color.iter().enumerate() {
            self.within(&format!("{field}[{i}]"), channel, 0.0, 1.0, true);
        }
    }

    fn region_on_table(&mut self, field: &str, region: &RegionSpec, margin_m: f64, scene: &Scene) {
        for i in 0..2 {
            let half_extent = region.half_extent_m[i];
            self.within(
                &format!("{field}.half_extent_m[{i}]"),
                half_extent,
                0.0,
                5.0,
                true,
            );
            let reach = region.center_m[i].abs() + half_extent + margin_m;
            let table_half = 0.5 * scene.table.size_m[i];
            if reach > table_half {
                self.fail(
                    format!("{field}.center_m[{i}]"),
                    region.center_m[i],
                    format!(
                        "a region (plus the object's {margin_m:.3} m footprint radius) inside the table, |center| + half_extent <= {:.3} m",
                        table_half - margin_m
                    ),
                );
            }
        }
    }
}

impl Scene {
    /// Checks every field against its allowed range and the scene's own consistency.
    pub fn validate(&self) -> Result<(), SceneError> {
        let mut check = Checker::default();
        if self.name.trim().is_empty() {
            check.fail("name", &self.name, "a non-empty name");
        }
        check.positive("frame_rate_hz", self.frame_rate_hz, 120.0);
        check.within("physics_rate_hz", self.physics_rate_hz, 240.0, 2000.0, true);
        if self.frame_rate_hz > 0.0 {
            let ratio = self.physics_rate_hz / self.frame_rate_hz;
            if (ratio - ratio.round()).abs() > 1e-9 || ratio.round() < 1.0 {
                check.fail(
                    "physics_rate_hz",
                    self.physics_rate_hz,
                    format!(
                        "an integer multiple of frame_rate_hz = {} so frames fall on physics ticks",
                        self.frame_rate_hz
                    ),
                );
            }
        }
        self.check_table(&mut check);
        check_depth(&self.depth, &mut check);
        if let Some(robot) = &self.robot {
            check_robot(robot, &mut check);
        }
        self.check_object("target", &self.target, &mut check);
        for (i, distractor) in self.distractors.iter().enumerate() {
            self.check_object(&format!("distractors[{i}]"), distractor, &mut check);
        }
        self.check_grasp_fits(&mut check);
        check.region_on_table(
            "place",
            &self.place,
            self.target.max_footprint_radius_m(),
            self,
        );
        if self.place.overlaps(&self.target.spawn) {
            check.fail(
                "place",
                self.place,
                format!(
                    "a place region that does not overlap target.spawn {:?}",
                    self.target.spawn
                ),
            );
        }
        check_gripper(&self.gripper, &mut check);
        check_hand(&self.hand, &mut check);
        self.check_motion(&mut check);
        if self.cameras.is_empty() {
            check.fail("cameras", "[]", "at least one [[cameras]] entry");
        }
        for (i, camera) in self.cameras.iter().enumerate() {
            self.check_camera(&format!("cameras[{i}]"), camera, &mut check);
            if self.cameras[..i].iter().any(|c| c.name == camera.name) {
                check.fail(
                    format!("cameras[{i}].name"),
                    &camera.name,
                    "a name no other camera has",
                );
            }
        }
        for (i, light) in self.lights.iter().enumerate() {
            let field = format!("lights[{i}]");
            check.range(
                &format!("{field}.intensity"),
                &light.intensity,
                0.0,
                100.0,
                true,
            );
            check.color(&format!("{field}.color"), &light.color);
            match (light.kind, light.direction) {
                (LightKind::Directional, Some(direction)) => {
                    if Vector3::from(direction).norm() < 1e-9 {
                        check.fail(format!("{field}.direction"), direction, "a non-zero vector");
                    }
                }
                (LightKind::Directional, None) => check.fail(
                    format!("{field}.direction"),
                    "missing",
                    "a direction for a directional light",
                ),
                (LightKind::Ambient, Some(direction)) => check.fail(
                    format!("{field}.direction"),
                    direction,
                    "no direction for an ambient light",
                ),
                (LightKind::Ambient, None) => {}
            }
        }
        let appearance = &self.appearance;
        check.within(
            "appearance.table_color_jitter",
            appearance.table_color_jitter,
            0.0,
            0.5,
            true,
        );
        check.within(
            "appearance.light_direction_jitter_rad",
            appearance.light_direction_jitter_rad,
            0.0,
            1.0,
            true,
        );
        check.within(
            "appearance.camera_position_jitter_m",
            appearance.camera_position_jitter_m,
            0.0,
            0.1,
            true,
        );
        check.within(
            "appearance.camera_rotation_jitter_rad",
            appearance.camera_rotation_jitter_rad,
            0.0,
            0.1,
            true,
        );
        check.within(
            "appearance.depth_noise_at_1m_m",
            appearance.depth_noise_at_1m_m,
            0.0,
            0.05,
            true,
        );
        if appearance.floor_textures.is_empty() {
            check.fail("appearance.floor_textures", "[]", "at least one texture");
        }
        check_timing("timing.robot", &self.timing.robot, &mut check);
        check_timing("timing.human", &self.timing.human, &mut check);
        if let Some(family) = &self.family {
            self.check_family(family, &mut check);
        }
        if check.errors.is_empty() {
            Ok(())
        } else {
            Err(SceneError::Invalid {
                path: None,
                errors: check.errors,
            })
        }
    }

    fn check_table(&self, check: &mut Checker) {
        for i in 0..2 {
            check.positive(&format!("table.size_m[{i}]"), self.table.size_m[i], 10.0);
        }
        check.within("table.height_m", self.table.height_m, 0.1, 2.0, true);
        check.positive("table.thickness_m", self.table.thickness_m, 0.5);
        check.within("table.friction", self.table.friction, 0.0, 2.0, true);
        check.color("table.color", &self.table.color);
    }

    fn check_object(&self, field: &str, object: &ObjectSpec, check: &mut Checker) {
        let (needs_size, needs_radius, needs_height) = match object.shape {
            ShapeKind::Box => (true, false, false),
            ShapeKind::Cylinder => (false, true, true),
            ShapeKind::Sphere => (false, true, false),
        };
        let shape = format!("{:?}", object.shape).to_lowercase();
        let present = [
            ("size_m", object.size_m.is_some(), needs_size),
            ("radius_m", object.radius_m.is_some(), needs_radius),
            ("height_m", object.height_m.is_some(), needs_height),
        ];
        for (name, is_present, needed) in present {
            match (is_present, needed) {
                (false, true) => check.fail(
                    format!("{field}.{name}"),
                    "missing",
                    format!("{name} for shape {shape}"),
                ),
                (true, false) => check.fail(
                    format!("{field}.{name}"),
                    "given",
                    format!("no {name} for shape {shape}"),
                ),
                _ => {}
            }
        }
        if let Some(size) = &object.size_m {
            for (i, extent) in size.iter().enumerate() {
                check.range(&format!("{field}.size_m[{i}]"), extent, 0.005, 0.5, true);
            }
        }
        if let Some(radius) = &object.radius_m {
            check.range(&format!("{field}.radius_m"), radius, 0.0025, 0.25, true);
        }
        check.within(
            &format!("{field}.rolling_resistance"),
            object.rolling_resistance,
            0.0,
            0.1,
            true,
        );
        if let Some(height) = &object.height_m {
            check.range(&format!("{field}.height_m"), height, 0.005, 0.5, true);
        }
        check.range(
            &format!("{field}.mass_kg"),
            &object.mass_kg,
            0.0,
            10.0,
            false,
        );
        check.range(
            &format!("{field}.friction"),
            &object.friction,
            0.0,
            2.0,
            true,
        );
        for (i, channel) in object.color.iter().enumerate() {
            check.range(&format!("{field}.color[{i}]"), channel, 0.0, 1.0, true);
        }
        check.range(
            &format!("{field}.yaw_rad"),
            &object.yaw_rad,
            -std::f64::consts::TAU,
            std::f64::consts::TAU,
            true,
        );
        check.region_on_table(
            &format!("{field}.spawn"),
            &object.spawn,
            object.max_footprint_radius_m(),
            self,
        );
    }

    fn check_grasp_fits(&self, check: &mut Checker) {
        let width = self.target.max_grasp_width_m();
        let field = match self.target.shape {
            ShapeKind::Box => "target.size_m",
            _ => "target.radius_m",
        };
        for (owner, opening) in [
            ("gripper", self.gripper.max_opening_m),
            ("hand", self.hand.max_opening_m),
        ] {
            if width + 2.0 * GRASP_CLEARANCE_M > opening {
                check.fail(
                    field,
                    width,
                    format!(
                        "an object whose grasp width plus {:.0} mm clearance fits {owner}.max_opening_m = {opening} m",
                        2000.0 * GRASP_CLEARANCE_M
                    ),
                );
            }
        }
        // A tall object is grasped below its top (the palm stays clear of it), so height
        // limits only the approach: at the pre-grasp point the open digits must be above the
        // top. Their reach below the palm is the longest digit.
        let height = self.target.max_height_m();
        let approach = self.motion.approach_height_m;
        let reaches = [
            ("gripper.finger_length_m", self.gripper.finger_length_m),
            (
                "the hand's longest digit",
                self.hand.thumb_length_m.max(self.hand.index_length_m),
            ),
        ];
        for (owner, reach) in reaches {
            let needed = height.min(reach + FINGERTIP_CLEARANCE_M - GRASP_CLEARANCE_M);
            if approach < needed {
                check.fail(
                    "motion.approach_height_m",
                    approach,
                    format!(
                        "at least {needed:.3} m, so the open digits ({owner} = {reach} m) clear \
                         the target's top ({height:.3} m tall) before descending"
                    ),
                );
            }
        }
    }

    fn check_motion(&self, check: &mut Checker) {
        let motion = &self.motion;
        check.within(
            "motion.approach_height_m",
            motion.approach_height_m,
            0.01,
            0.5,
            true,
        );
        check.within("motion.home_jitter_m", motion.home_jitter_m, 0.0, 0.2, true);
        check.within(
            "motion.grasp_yaw_jitter_rad",
            motion.grasp_yaw_jitter_rad,
            0.0,
            0.5,
            true,
        );
        let variation = &motion.variation;
        let fields = [
            ("via_offset_fraction", variation.via_offset_fraction, 0.5),
            (
                "approach_tilt_fraction",
                variation.approach_tilt_fraction,
                1.0,
            ),
            // |k| < 1 keeps the skewed progress monotone.
            ("speed_skew", variation.speed_skew, 0.6),
            ("wrist_turn_rad", variation.wrist_turn_rad, 1.0),
            (
                "hesitation_probability",
                variation.hesitation_probability,
                1.0,
            ),
            ("regrasp_probability", variation.regrasp_probability, 1.0),
            (
                "diagonal_carry_probability",
                variation.diagonal_carry_probability,
                1.0,
            ),
            // Tremor stays well below the labeller's 5 mm/s still threshold.
            ("tremor_m", variation.tremor_m, 2e-4),
        ];
        for (name, value, high) in fields {
            check.within(&format!("motion.variation.{name}"), value, 0.0, high, true);
        }
        // The first attempt must keep the object between the digits' faces.
        let narrowest_digit = self
            .gripper
            .finger_width_m
            .min(2.0 * self.hand.digit_radius_m);
        check.within(
            "motion.variation.regrasp_offset_m",
            variation.regrasp_offset_m,
            0.0,
            0.4 * narrowest_digit,
            true,
        );
        let tallest_distractor = self
            .distractors
            .iter()
            .map(ObjectSpec::max_height_m)
            .fold(0.0, f64::max);
        check.within(
            "motion.lift_height_m",
            motion.lift_height_m,
            0.01,
            0.5,
            true,
        );
        if motion.lift_height_m < tallest_distractor + 0.01 {
            check.fail(
                "motion.lift_height_m",
                motion.lift_height_m,
                format!(
                    "at least the tallest distractor's height + 1 cm = {:.3} m",
                    tallest_distractor + 0.01
                ),
            );
        }
        let table_top = self.table.height_m;
        let lowest_home = table_top
            + self.target.max_height_m()
            + motion.approach_height_m
            + motion.home_jitter_m;
        if motion.home_m[2] < lowest_home {
            check.fail(
                "motion.home_m[2]",
                motion.home_m[2],
                format!("a home above the pre-grasp point: >= {lowest_home:.3} m (table + object + approach height + jitter)"),
            );
        }
        for i in 0..2 {
            let limit = 0.5 * self.table.size_m[i] + 0.5;
            if motion.home_m[i].abs() > limit {
                check.fail(
                    format!("motion.home_m[{i}]"),
                    motion.home_m[i],
                    format!("|value| <= {limit:.3} m (within 0.5 m of the table)"),
                );
            }
        }
    }

    fn check_camera(&self, field: &str, camera: &CameraSpec, check: &mut Checker) {
        let name_ok = !camera.name.is_empty()
            && camera
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
        if !name_ok {
            check.fail(
                format!("{field}.name"),
                &camera.name,
                "a non-empty name of letters, digits, '_' or '-'",
            );
        }
        check.within(
            &format!("{field}.width"),
            f64::from(camera.width),
            16.0,
            8192.0,
            true,
        );
        check.within(
            &format!("{field}.height"),
            f64::from(camera.height),
            16.0,
            8192.0,
            true,
        );
        check.positive(&format!("{field}.fx"), camera.fx, 1e5);
        check.positive(&format!("{field}.fy"), camera.fy, 1e5);
        check.within(
            &format!("{field}.cx"),
            camera.cx,
            0.0,
            f64::from(camera.width),
            true,
        );
        check.within(
            &format!("{field}.cy"),
            camera.cy,
            0.0,
            f64::from(camera.height),
            true,
        );
        let center = match (
            &camera.eye_m,
            &camera.look_at_m,
            &camera.world_to_camera,
            &camera.tcp_to_camera,
        ) {
            (Some(eye), Some(look_at), None, None) => {
                let forward = Vector3::from(*look_at) - Vector3::from(*eye);
                let up = Vector3::from(camera.up.unwrap_or([0.0, 0.0, 1.0]));
                if forward.norm() < 1e-6 {
                    check.fail(
                        format!("{field}.look_at_m"),
                        look_at,
                        "a point different from eye_m",
                    );
                } else if up.norm() < 1e-9
                    || forward.normalize().cross(&up.normalize()).norm() < 1e-3
                {
                    check.fail(
                        format!("{field}.up"),
                        up.as_slice(),
                        "an up vector not parallel to the viewing direction",
                    );
                }
                Some(Point3::from(*eye))
            }
            (None, None, Some(matrix), None) => {
                if camera.up.is_some() {
                    check.fail(
                        format!("{field}.up"),
                        "given",
                        "no up vector with world_to_camera",
                    );
                }
                rigid_center(&format!("{field}.world_to_camera"), matrix, check)
            }
            (None, None, None, Some(matrix)) => {
                if camera.up.is_some() {
                    check.fail(
                        format!("{field}.up"),
                        "given",
                        "no up vector with tcp_to_camera",
                    );
                }
                // The centre moves with the gripper: no world check applies.
                rigid_center(&format!("{field}.tcp_to_camera"), matrix, check);
                None
            }
            _ => {
                check.fail(
                    field,
                    "pose",
                    "one of eye_m + look_at_m (+ up), world_to_camera or tcp_to_camera",
                );
                None
            }
        };
        if let Some(center) = center {
            let table = &self.table;
            let inside_table = center.x.abs() <= 0.5 * table.size_m[0]
                && center.y.abs() <= 0.5 * table.size_m[1]
                && center.z <= table.height_m
                && center.z >= table.height_m - table.thickness_m;
            if inside_table {
                check.fail(
                    format!("{field}.eye_m"),
                    center.coords.as_slice(),
                    "a camera centre outside the table slab",
                );
            } else if center.z <= 0.0 {
                check.fail(
                    format!("{field}.eye_m"),
                    center.coords.as_slice(),
                    "a camera centre above the floor (z > 0)",
                );
            }
        }
    }
}

/// The spec's own numbers; the URDF itself (its joints, the flange link, the rest posture's
/// length and limits) is checked when the arm is built (`arm::Arm::for_scene`).
fn check_robot(robot: &super::RobotSpec, check: &mut Checker) {
    match (&robot.model, &robot.urdf) {
        (Some(model), None) if !super::BUILTIN_ROBOTS.contains(&model.as_str()) => {
            check.fail(
                "robot.model",
                model,
                format!("one of {:?}", super::BUILTIN_ROBOTS),
            );
        }
        (Some(_), None) => {}
        (None, Some(urdf)) if urdf.as_os_str().is_empty() => {
            check.fail("robot.urdf", urdf, "a URDF file")
        }
        (None, Some(_)) => {}
        (model, urdf) => check.fail(
            "robot",
            (model, urdf),
            "exactly one of robot.model (a built-in robot) and robot.urdf (a file)",
        ),
    }
    if robot.flange_link.trim().is_empty() {
        check.fail("robot.flange_link", &robot.flange_link, "a link name");
    }
    for (k, v) in robot.base_m.iter().enumerate() {
        check.within(&format!("robot.base_m[{k}]"), *v, -5.0, 5.0, true);
    }
    check.within(
        "robot.base_yaw_rad",
        robot.base_yaw_rad,
        -std::f64::consts::TAU,
        std::f64::consts::TAU,
        true,
    );
    check.within("robot.mount_length_m", robot.mount_length_m, 0.0, 0.5, true);
    if robot.rest_rad.is_empty() {
        check.fail("robot.rest_rad", &robot.rest_rad, "one angle per joint");
    }
    for (k, v) in robot.rest_rad.iter().enumerate() {
        check.within(&format!("robot.rest_rad[{k}]"), *v, -10.0, 10.0, true);
    }
    if let Some(park) = &robot.park_rad {
        if park.len() != robot.rest_rad.len() {
            check.fail(
                "robot.park_rad",
                park,
                format!(
                    "as many angles as robot.rest_rad ({})",
                    robot.rest_rad.len()
                ),
            );
        }
        for (k, v) in park.iter().enumerate() {
            check.within(&format!("robot.park_rad[{k}]"), *v, -10.0, 10.0, true);
        }
    }
}

fn check_depth(depth: &DepthSpec, check: &mut Checker) {
    check.positive("depth.baseline_m", depth.baseline_m, 1.0);
    check.within(
        "depth.disparity_noise_px",
        depth.disparity_noise_px,
        0.0,
        5.0,
        true,
    );
    check.within(
        "depth.subpixel_steps",
        f64::from(depth.subpixel_steps),
        1.0,
        1024.0,
        true,
    );
    check.within(
        "depth.sensor_width_px",
        f64::from(depth.sensor_width_px),
        16.0,
        8192.0,
        true,
    );
    check.within("depth.min_range_m", depth.min_range_m, 0.0, 10.0, true);
    if depth.max_range_m <= depth.min_range_m {
        check.fail(
            "depth.max_range_m",
            depth.max_range_m,
            format!("more than depth.min_range_m = {}", depth.min_range_m),
        );
    }
    check.within(
        "depth.max_incidence_deg",
        depth.max_incidence_deg,
        0.0,
        90.0,
        false,
    );
    check.within("depth.dark_luminance", depth.dark_luminance, 0.0, 1.0, true);
    check.within(
        "depth.dark_invalid_fraction",
        depth.dark_invalid_fraction,
        0.0,
        1.0,
        true,
    );
}

/// The camera centre of a rigid 4x4 transform into the camera frame, or a failure naming
/// `field` when the matrix is not rigid.
fn rigid_center(field: &str, matrix: &[[f64; 4]; 4], check: &mut Checker) -> Option<Point3<f64>> {
    let m = Matrix4::from_fn(|r, c| matrix[r][c]);
    let rotation: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let orthonormal = (rotation * rotation.transpose() - Matrix3::identity())
        .abs()
        .max()
        < 1e-4
        && (rotation.determinant() - 1.0).abs() < 1e-4;
    let last_row_ok = (m.row(3) - nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0))
        .abs()
        .max()
        < 1e-9;
    if !(orthonormal && last_row_ok) {
        check.fail(
            field,
            matrix,
            "a rigid transform: orthonormal rotation with determinant 1, last row [0, 0, 0, 1]",
        );
        return None;
    }
    let translation = m.fixed_view::<3, 1>(0, 3).into_owned();
    Some(Point3::from(-(rotation.transpose() * translation)))
}

fn check_gripper(gripper: &GripperSpec, check: &mut Checker) {
    for i in 0..3 {
        check.positive(
            &format!("gripper.palm_size_m[{i}]"),
            gripper.palm_size_m[i],
            0.5,
        );
    }
    check.positive("gripper.finger_length_m", gripper.finger_length_m, 0.3);
    check.positive("gripper.finger_width_m", gripper.finger_width_m, 0.2);
    check.positive(
        "gripper.finger_thickness_m",
        gripper.finger_thickness_m,
        0.1,
    );
    check.positive("gripper.max_opening_m", gripper.max_opening_m, 0.3);
    check.positive("gripper.grip_force_n", gripper.grip_force_n, 500.0);
    check.within(
        "gripper.finger_friction",
        gripper.finger_friction,
        0.0,
        2.0,
        true,
    );
    check.positive("gripper.finger_mass_kg", gripper.finger_mass_kg, 2.0);
    let span = gripper.max_opening_m + 2.0 * gripper.finger_thickness_m;
    if gripper.palm_size_m[0] < span {
        check.fail(
            "gripper.palm_size_m[0]",
            gripper.palm_size_m[0],
            format!("a palm at least as wide as the open fingers, >= {span:.3} m"),
        );
    }
}

fn check_hand(hand: &HandSpec, check: &mut Checker) {
    for i in 0..3 {
        check.positive(&format!("hand.palm_size_m[{i}]"), hand.palm_size_m[i], 0.5);
    }
    check.positive("hand.digit_radius_m", hand.digit_radius_m, 0.05);
    check.positive("hand.thumb_length_m", hand.thumb_length_m, 0.3);
    check.positive("hand.index_length_m", hand.index_length_m, 0.3);
    check.positive("hand.forearm_radius_m", hand.forearm_radius_m, 0.2);
    check.positive("hand.forearm_length_m", hand.forearm_length_m, 1.0);
    check.positive("hand.max_opening_m", hand.max_opening_m, 0.3);
    check.positive("hand.grip_force_n", hand.grip_force_n, 500.0);
    check.within("hand.skin_friction", hand.skin_friction, 0.0, 2.0, true);
    check.positive("hand.digit_mass_kg", hand.digit_mass_kg, 2.0);
    for (name, length) in [
        ("thumb_length_m", hand.thumb_length_m),
        ("index_length_m", hand.index_length_m),
    ] {
        if length < 2.0 * hand.digit_radius_m {
            check.fail(
                format!("hand.{name}"),
                length,
                format!(
                    "a digit at least its diameter long, >= {:.3} m",
                    2.0 * hand.digit_radius_m
                ),
            );
        }
    }
}

fn check_duration(field: &str, dist: &DurationDist, check: &mut Checker) {
    check.positive(&format!("{field}.min_s"), dist.min_s, 600.0);
    check.positive(&format!("{field}.max_s"), dist.max_s, 600.0);
    check.positive(&format!("{field}.median_s"), dist.median_s, 600.0);
    check.within(
        &format!("{field}.log_sigma"),
        dist.log_sigma,
        0.0,
        3.0,
        true,
    );
    if !(dist.min_s <= dist.median_s && dist.median_s <= dist.max_s) {
        check.fail(
            format!("{field}.median_s"),
            dist.median_s,
            format!(
                "min_s <= median_s <= max_s (min_s = {}, max_s = {})",
                dist.min_s, dist.max_s
            ),
        );
    }
}

fn check_timing(field: &str, profile: &TimingProfile, check: &mut Checker) {
    for (name, dist) in profile.durations() {
        check_duration(&format!("{field}.{name}"), dist, check);
    }
    check.within(
        &format!("{field}.pause_probability"),
        profile.pause_probability,
        0.0,
        1.0,
        true,
    );
    check.within(
        &format!("{field}.holding_probability"),
        profile.holding_probability,
        0.0,
        1.0,
        true,
    );
    let pause = (MIN_PAUSE_S, "the labeller's shortest pause");
    let shortest = [
        ("idle_s", &profile.idle_s, pause),
        ("pause_s", &profile.pause_s, pause),
        ("holding_s", &profile.holding_s, pause),
        (
            "grasping_s",
            &profile.grasping_s,
            (0.1, "time to close the digits"),
        ),
        (
            "releasing_s",
            &profile.releasing_s,
            (0.08, "time to open the digits"),
        ),
        ("lifting_s", &profile.lifting_s, (0.08, "time to lift")),
        ("placing_s", &profile.placing_s, (0.08, "time to lower")),
        (
            "transporting_s",
            &profile.transporting_s,
            (0.1, "time to carry"),
        ),
        ("reaching_s", &profile.reaching_s, (0.2, "time to reach")),
        ("retreat_s", &profile.retreat_s, (0.1, "time to withdraw")),
    ];
    for (name, dist, (minimum, why)) in shortest {
        if dist.min_s < minimum {
            check.fail(
                format!("{field}.{name}.min_s"),
                dist.min_s,
                format!(">= {minimum} s ({why})"),
            );
        }
    }
}

impl Scene {
    /// `[family]`'s own fields, then every concrete scene the family can draw (each object in
    /// each layout, regions widened by the shift, every distractor spec present) through the
    /// scene checks above, their errors renamed to the family field they come from.
    fn check_family(&self, family: &FamilySpec, check: &mut Checker) {
        let layout = &family.layout;
        check.within(
            "family.layout.mirror_probability",
            layout.mirror_probability,
            0.0,
            1.0,
            true,
        );
        for i in 0..2 {
            check.within(
                &format!("family.layout.shift_m[{i}]"),
                layout.shift_m[i],
                0.0,
                0.5,
                true,
            );
        }
        for (i, object) in family.objects.iter().enumerate() {
            if object.name.trim().is_empty() {
                check.fail(format!("family.objects[{i}].name"), &object.name, "a name");
            }
            check.within(
                &format!("family.objects[{i}].weight"),
                object.weight,
                0.0,
                1e6,
                true,
            );
        }
        if !family.objects.is_empty() && family.objects.iter().all(|o| o.weight <= 0.0) {
            check.fail("family.objects", "weights", "at least one positive weight");
        }
        let [low, high] = family.distractors.count;
        if low > high || high > 8 {
            check.fail(
                "family.distractors.count",
                family.distractors.count,
                "[min, max] with min <= max <= 8",
            );
        }
        if high > 0 && family.distractors.objects.is_empty() {
            check.fail(
                "family.distractors.objects",
                "[]",
                "at least one object spec to draw distractors from",
            );
        }
        self.check_rigs(&family.cameras, check);
        self.check_family_variants(family, check);
    }

    fn check_rigs(&self, rigs: &family::RigFamily, check: &mut Checker) {
        check.within(
            "family.cameras.position_range_m",
            rigs.position_range_m,
            0.0,
            0.5,
            true,
        );
        check.within(
            "family.cameras.rotation_range_rad",
            rigs.rotation_range_rad,
            0.0,
            0.35,
            true,
        );
        if !rigs.include_nominal && rigs.rigs.is_empty() {
            check.fail(
                "family.cameras.include_nominal",
                false,
                "true, or at least one [[family.cameras.rigs]] entry",
            );
        }
        // Every fixed camera of every rig, with the field its pose came from.
        let mut centers: Vec<(String, CameraSpec)> = self
            .cameras
            .iter()
            .enumerate()
            .filter(|(_, c)| c.tcp_to_camera.is_none())
            .map(|(i, c)| (format!("cameras[{i}]"), c.clone()))
            .collect();
        for (k, rig) in rigs.rigs.iter().enumerate() {
            let field = format!("family.cameras.rigs[{k}]");
            if rig.name.trim().is_empty() {
                check.fail(format!("{field}.name"), &rig.name, "a name");
            }
            for (m, pose) in rig.poses.iter().enumerate() {
                let field = format!("{field}.poses[{m}]");
                if rig.poses[..m].iter().any(|q| q.camera == pose.camera) {
                    check.fail(
                        format!("{field}.camera"),
                        &pose.camera,
                        "a camera no other pose of this rig names",
                    );
                    continue;
                }
                match self.cameras.iter().find(|c| c.name == pose.camera) {
                    Some(spec) if spec.tcp_to_camera.is_none() => {
                        let posed = pose.applied_to(spec);
                        self.check_camera(&field, &posed, check);
                        centers.push((field, posed));
                    }
                    Some(_) => check.fail(
                        format!("{field}.camera"),
                        &pose.camera,
                        "a fixed camera (one riding on the gripper keeps its mount)",
                    ),
                    None => check.fail(
                        format!("{field}.camera"),
                        &pose.camera,
                        format!(
                            "one of the scene's cameras: {}",
                            self.cameras
                                .iter()
                                .map(|c| c.name.as_str())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    ),
                }
            }
        }
        // The position range moves each centre within a cube, which must stay clear of the
        // table slab and above the floor.
        let p = rigs.position_range_m;
        if p <= 0.0 {
            return;
        }
        let table = &self.table;
        let slab = [
            [-0.5 * table.size_m[0], 0.5 * table.size_m[0]],
            [-0.5 * table.size_m[1], 0.5 * table.size_m[1]],
            [table.height_m - table.thickness_m, table.height_m],
        ];
        for (field, spec) in centers {
            let center = super::camera::Camera::from_spec(&spec).center();
            let meets_slab =
                (0..3).all(|i| center[i] - p <= slab[i][1] && center[i] + p >= slab[i][0]);
            if meets_slab || center.z - p <= 0.0 {
                check.fail(
                    "family.cameras.position_range_m",
                    p,
                    format!(
                        "a range that keeps {field} (centre {:?}) out of the table slab and above the floor",
                        center.coords.as_slice()
                    ),
                );
            }
        }
    }

    /// Every object of the family in every layout, the layout's regions widened by the shift
    /// and every distractor spec present, checked as a scene of its own.
    fn check_family_variants(&self, family: &FamilySpec, check: &mut Checker) {
        let shift = family.layout.shift_m;
        let widened = |region: &RegionSpec| RegionSpec {
            center_m: region.center_m,
            half_extent_m: [0, 1].map(|i| region.half_extent_m[i] + shift[i].max(0.0)),
        };
        let own_distractors = self.distractors.len();
        let objects: Vec<(Option<usize>, ObjectSpec)> = if family.objects.is_empty() {
            vec![(None, self.target.clone())]
        } else {
            family
                .objects
                .iter()
                .enumerate()
                .map(|(i, o)| (Some(i), o.spec(&self.target, self.target.spawn)))
                .collect()
        };
        let base: Vec<(String, String)> = check
            .errors
            .iter()
            .map(|e| (e.field.clone(), e.value.clone()))
            .collect();
        for (j, layout) in family::layouts(self, family).iter().enumerate() {
            for (i, object) in &objects {
                let mut variant = self.clone();
                variant.family = None;
                variant.target = ObjectSpec {
                    spawn: widened(&layout.spawn),
                    ..object.clone()
                };
                variant.place = widened(&layout.place);
                variant
                    .distractors
                    .extend(family.distractors.objects.iter().cloned());
                let Err(error) = variant.validate() else {
                    continue;
                };
                for mut e in error.validation_errors().iter().cloned() {
                    if base.contains(&(e.field.clone(), e.value.clone())) {
                        continue;
                    }
                    let renamed = family_field(
                        &e.field,
                        *i,
                        (!family.layout.layouts.is_empty()).then_some(j),
                        own_distractors,
                    );
                    let object = match i {
                        Some(i) => format!("family.objects[{i}] ({})", family.objects[*i].name),
                        None => "the target".into(),
                    };
                    // Where the layout matters, name it; an object's own problem is reported
                    // once, whatever the layout.
                    let placed = ["target.spawn", "place", "distractors"]
                        .iter()
                        .any(|p| e.field.starts_with(p));
                    e.expected = if placed {
                        format!(
                            "{} (for {object} in layout {j}, regions widened by family.layout.shift_m)",
                            e.expected
                        )
                    } else {
                        format!("{} (for {object})", e.expected)
                    };
                    e.field = renamed;
                    if !check.errors.contains(&e) {
                        check.errors.push(e);
                    }
                }
            }
        }
    }
}

/// The family field a variant scene's error comes from: `target.<shape field>` from the object
/// entry, `target.spawn` and `place` from the layout entry, the family's distractor specs from
/// `family.distractors.objects`; anything else is the scene's own field.
fn family_field(
    field: &str,
    object: Option<usize>,
    layout: Option<usize>,
    own_distractors: usize,
) -> String {
    if let Some(rest) = field.strip_prefix("target.spawn") {
        return match layout {
            Some(j) => format!("family.layout.layouts[{j}].spawn{rest}"),
            None => field.to_string(),
        };
    }
    if let Some(rest) = field.strip_prefix("place")
        && (rest.is_empty() || rest.starts_with('.'))
    {
        return match layout {
            Some(j) => format!("family.layout.layouts[{j}].place{rest}"),
            None => field.to_string(),
        };
    }
    if let (Some(rest), Some(i)) = (field.strip_prefix("target"), object) {
        return format!("family.objects[{i}]{rest}");
    }
    if let Some(rest) = field.strip_prefix("distractors[") {
        let (index, tail) = rest.split_once(']').unwrap_or((rest, ""));
        if let Ok(k) = index.parse::<usize>()
            && k >= own_distractors
        {
            return format!("family.distractors.objects[{}]{tail}", k - own_distractors);
        }
    }
    field.to_string()
}
