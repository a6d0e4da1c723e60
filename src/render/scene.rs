//! What to draw: meshes with materials, attached to the world, the target, a distractor, the
//! TCP or a digit, plus lighting and cameras. Built once per episode from the scene, the layout
//! and the episode's appearance draw; posed per frame from a [`TickRecord`].

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, Unit, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};

use super::hand::HandRig;
use super::mesh::{Mesh, Vertex};
use crate::demo::Demo;
use crate::scene::camera::Camera;
use crate::scene::{Embodiment, LightKind, Range, Scene, TableSpec, TextureKind};
use crate::synth::arm::{Arm, ArmError, LinkVisual};
use crate::synth::sim::effector::{EffectorGeometry, PartShape};
use crate::synth::sim::{SceneInstance, Shape, TickRecord};
use crate::vocab::seed::{self, Stream};

/// What an object's pose follows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Attachment {
    World,
    Target,
    Distractor(usize),
    /// The tool centre point (palm parts).
    Tcp,
    /// Digit 0 (left) or 1 (right), moving along the closing axis with its opening.
    Digit(usize),
    /// The arm's visual mesh `i` (`arm::ArmModel::visuals` order), posed by the arm's joints.
    ArmLink(usize),
    /// The arm's flange (z along the approach): the coupling to the gripper.
    ArmFlange,
    /// Bone `i` of the drawn human hand ([`super::hand::HandRig::bone_poses`] order).
    HandBone(usize),
}

/// Surface appearance: Blinn-Phong with an optional procedural texture mapped from world x, y.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    /// Linear RGB albedo.
    pub color: [f64; 3],
    pub texture: TextureKind,
    /// Texture repeats per metre.
    pub texture_scale_per_m: f64,
    pub specular: f64,
    pub shininess: f64,
}

impl Material {
    pub fn plain(color: [f64; 3]) -> Material {
        Material {
            color,
            texture: TextureKind::Plain,
            texture_scale_per_m: 1.0,
            specular: 0.15,
            shininess: 32.0,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct RenderObject {
    pub mesh: Mesh,
    pub attachment: Attachment,
    /// Pose relative to the attachment.
    pub local: Isometry3<f64>,
    pub material: Material,
    /// Drawn into the shadow map. The floor only receives shadows: nothing lies below it.
    pub casts_shadow: bool,
}

/// One shadow-casting directional light plus ambient light.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lighting {
    /// Direction the light travels (unit, world frame).
    pub direction: Vector3<f64>,
    pub intensity: f64,
    pub color: [f64; 3],
    pub ambient: f64,
}

/// Everything the renderer needs for one episode.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderScene {
    /// Listed back to front (large background surfaces first); the renderer draws them in
    /// reverse so that early depth rejection skips hidden fragments.
    pub objects: Vec<RenderObject>,
    pub lighting: Lighting,
    /// The episode's (possibly jittered) cameras.
    pub cameras: Vec<Camera>,
    /// Region the shadow map covers: centre and radius.
    pub shadow_center_m: Point3<f64>,
    pub shadow_radius_m: f64,
    /// Depth noise standard deviation at 1 m (0 = off).
    pub depth_noise_at_1m_m: f64,
    /// The depth camera model applied to every rendered view ([`crate::synth::sensor`]).
    pub depth_model: crate::scene::DepthSpec,
    /// Digit geometry, to pose digits from their openings.
    digits: Option<DigitLayout>,
    /// The arm whose links `Attachment::ArmLink` objects follow ([`RenderScene::add_arm`]).
    arm: Option<Arm>,
    /// The drawn human hand that `Attachment::HandBone` objects follow.
    hand: Option<HandRig>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct DigitLayout {
    half_thickness_m: f64,
    center_z_m: [f64; 2],
}

fn pose(position: [f64; 3], rotation_wxyz: [f64; 4]) -> Isometry3<f64> {
    let [w, i, j, k] = rotation_wxyz;
    Isometry3::from_parts(
        Translation3::from(Vector3::from(position)),
        UnitQuaternion::from_quaternion(Quaternion::new(w, i, j, k)),
    )
}

fn shape_mesh(shape: &Shape) -> Mesh {
    match *shape {
        Shape::Box { size_m } => Mesh::cuboid(size_m.map(|v| 0.5 * v)),
        Shape::Cylinder { radius_m, height_m } => Mesh::cylinder(radius_m, 0.5 * height_m),
        Shape::Sphere { radius_m } => Mesh::sphere(radius_m),
    }
}

fn part_mesh(shape: PartShape) -> Mesh {
    match shape {
        PartShape::Cuboid(half) => Mesh::cuboid(half),
        PartShape::Capsule {
            half_height_m,
            radius_m,
        } => Mesh::capsule(radius_m, half_height_m),
    }
}

/// Vertex-clustering cell of the drawn link meshes (see `arm::mesh::Triangles::simplified`).
const LINK_CELL_M: f32 = 0.005;

/// A link's mesh, read once per process (every episode of a job draws the same arm).
fn link_mesh(visual: &LinkVisual) -> Result<Arc<Mesh>, ArmError> {
    static CACHE: OnceLock<Mutex<HashMap<String, Arc<Mesh>>>> = OnceLock::new();
    let key = format!("{} {:?}", visual.mesh.describe(), visual.scale);
    let cache = CACHE.get_or_init(Default::default);
    if let Some(mesh) = cache.lock().expect("mesh cache").get(&key) {
        return Ok(mesh.clone());
    }
    let triangles =
        crate::synth::arm::mesh::read_stl(&visual.mesh, visual.scale)?.simplified(LINK_CELL_M);
    let mesh = Arc::new(Mesh {
        vertices: triangles
            .positions_m
            .iter()
            .zip(&triangles.normals)
            .map(|(&position, &normal)| Vertex { position, normal })
            .collect(),
        indices: (0..triangles.positions_m.len() as u32).collect(),
    });
    cache.lock().expect("mesh cache").insert(key, mesh.clone());
    Ok(mesh)
}

/// The gripper's palm and finger materials.
fn gripper_materials() -> (Material, Material) {
    (
        Material {
            specular: 0.5,
            shininess: 64.0,
            ..Material::plain([0.18, 0.18, 0.2])
        },
        Material {
            specular: 0.6,
            shininess: 64.0,
            ..Material::plain([0.55, 0.56, 0.58])
        },
    )
}

/// Skin tones (linear RGB) the hand stand-in is drawn with.
/// Tag of the hand's appearance stream (skin blend, sleeve colour), derived from the episode
/// seed apart from the `Appearance` stream.
const HAND_APPEARANCE_TAG: u64 = 0x4A4D;

const SKIN_TONES: [[f64; 3]; 5] = [
    [0.80, 0.55, 0.42],
    [0.65, 0.42, 0.30],
    [0.45, 0.28, 0.18],
    [0.90, 0.70, 0.58],
    [0.30, 0.18, 0.12],
];

/// The scene's lights with this episode's draws: the first directional light casts shadows
/// (its direction tilted within the appearance range); ambient lights add up.
fn draw_lighting(scene: &Scene, rng: &mut rand_chacha::ChaCha8Rng) -> Lighting {
    // Lights: the first directional light casts shadows; ambient lights add up.
    let mut lighting = Lighting {
        direction: Vector3::new(0.0, 0.0, -1.0),
        intensity: 0.8,
        color: [1.0; 3],
        ambient: 0.0,
    };
    let mut have_key = false;
    for light in &scene.lights {
        let intensity = light.intensity.sample(rng);
        match light.kind {
            LightKind::Ambient => lighting.ambient += intensity,
            LightKind::Directional if !have_key => {
                let stated = Vector3::from(light.direction.expect("validated")).normalize();
                lighting.direction =
                    tilt(&stated, scene.appearance.light_direction_jitter_rad, rng);
                lighting.intensity = intensity;
                lighting.color = light.color;
                have_key = true;
            }
            LightKind::Directional => {}
        }
    }
    if scene.lights.is_empty() {
        lighting.ambient = 0.3;
    }
    lighting
}

/// The episode's cameras (a family's drawn rig, else the scene's), each fixed camera jittered
/// within the appearance ranges (a camera on the gripper keeps its calibrated mount).
fn jittered_cameras(
    scene: &Scene,
    episode_seed: u64,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Vec<Camera> {
    let p = scene.appearance.camera_position_jitter_m;
    let r = scene.appearance.camera_rotation_jitter_rad;
    scene
        .episode_cameras(episode_seed)
        .iter()
        .map(|camera| {
            // Every camera draws its jitter (a riding one ignores it), so each camera's jitter
            // depends only on its position in the list.
            let shift = Vector3::new(
                Range::symmetric(p).sample(rng),
                Range::symmetric(p).sample(rng),
                Range::symmetric(p).sample(rng),
            );
            let turn = UnitQuaternion::from_euler_angles(
                Range::symmetric(r).sample(rng),
                Range::symmetric(r).sample(rng),
                Range::symmetric(r).sample(rng),
            );
            camera.moved(&shift, &turn)
        })
        .collect()
}

/// The floor (no shadow) and the table with its four legs.
fn floor_and_table(
    table: &TableSpec,
    (floor_gray, floor_texture): (f64, TextureKind),
    (table_color, table_texture): ([f64; 3], TextureKind),
) -> Vec<RenderObject> {
    let mut objects = Vec::new();
    let world = Attachment::World;
    objects.push(RenderObject {
        mesh: Mesh::plane(4.0),
        attachment: world,
        local: Isometry3::identity(),
        material: Material {
            color: [floor_gray; 3],
            texture: floor_texture,
            texture_scale_per_m: 0.5,
            specular: 0.05,
            shininess: 8.0,
        },
        casts_shadow: false,
    });
    let top_z = table.height_m - 0.5 * table.thickness_m;
    objects.push(RenderObject {
        mesh: Mesh::cuboid([
            0.5 * table.size_m[0],
            0.5 * table.size_m[1],
            0.5 * table.thickness_m,
        ]),
        attachment: world,
        local: Isometry3::translation(0.0, 0.0, top_z),
        material: Material {
            color: table_color,
            texture: table_texture,
            texture_scale_per_m: 0.8,
            specular: 0.2,
            shininess: 24.0,
        },
        casts_shadow: true,
    });
    // Four legs, inset from the corners.
    let leg_height = table.height_m - table.thickness_m;
    for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
        objects.push(RenderObject {
            mesh: Mesh::cuboid([0.025, 0.025, 0.5 * leg_height]),
            attachment: world,
            local: Isometry3::translation(
                sx * (0.5 * table.size_m[0] - 0.06),
                sy * (0.5 * table.size_m[1] - 0.06),
                0.5 * leg_height,
            ),
            material: Material::plain(table_color.map(|c| 0.6 * c)),
            casts_shadow: true,
        });
    }
    objects
}

impl RenderScene {
    /// A scene with the given objects, light and cameras and no effector.
    pub fn new(
        objects: Vec<RenderObject>,
        lighting: Lighting,
        cameras: Vec<Camera>,
        shadow_center_m: Point3<f64>,
        shadow_radius_m: f64,
    ) -> RenderScene {
        RenderScene {
            objects,
            lighting,
            cameras,
            shadow_center_m,
            shadow_radius_m,
            depth_noise_at_1m_m: 0.0,
            depth_model: crate::scene::DepthSpec::default(),
            digits: None,
            arm: None,
            hand: None,
        }
    }

    /// The scene of one episode and embodiment, appearance drawn from the episode's
    /// `Appearance` stream (the same for both embodiments of an episode seed).
    pub fn for_episode(
        scene: &Scene,
        layout: &SceneInstance,
        embodiment: Embodiment,
        episode_seed: u64,
    ) -> RenderScene {
        let mut rng = seed::rng(episode_seed, Stream::Appearance);
        let appearance = &scene.appearance;
        let table = &scene.table;
        let table_color = table.color.map(|c| {
            (c + Range::symmetric(appearance.table_color_jitter).sample(&mut rng)).clamp(0.0, 1.0)
        });
        let pick =
            |rng: &mut rand_chacha::ChaCha8Rng, choices: &[TextureKind], fallback: TextureKind| {
                if choices.is_empty() {
                    fallback
                } else {
                    choices[rng.random_range(0..choices.len())]
                }
            };
        let table_texture = pick(&mut rng, &appearance.table_textures, table.texture);
        let floor_texture = pick(&mut rng, &appearance.floor_textures, TextureKind::Tiles);
        let floor_gray = rng.random_range(0.35..=0.6);
        let skin = SKIN_TONES[rng.random_range(0..SKIN_TONES.len())];

        let lighting = draw_lighting(scene, &mut rng);
        let cameras = jittered_cameras(scene, episode_seed, &mut rng);

        let mut objects = floor_and_table(
            table,
            (floor_gray, floor_texture),
            (table_color, table_texture),
        );
        objects.push(RenderObject {
            mesh: shape_mesh(&layout.target.shape),
            attachment: Attachment::Target,
            local: Isometry3::identity(),
            material: Material {
                specular: 0.3,
                ..Material::plain(layout.target.color)
            },
            casts_shadow: true,
        });
        for (i, distractor) in layout.distractors.iter().enumerate() {
            objects.push(RenderObject {
                mesh: shape_mesh(&distractor.shape),
                attachment: Attachment::Distractor(i),
                local: Isometry3::identity(),
                material: Material::plain(distractor.color),
                casts_shadow: true,
            });
        }
        let geometry = EffectorGeometry::for_embodiment(scene, embodiment);
        // The hand's own stream, so the other appearance draws stay as they were: a skin tone
        // blended between two tones of the range, and a sleeve of any colour.
        let mut hand_rng =
            rand_chacha::ChaCha8Rng::seed_from_u64(seed::derive(episode_seed, HAND_APPEARANCE_TAG));
        let (skin, sleeve) = if embodiment == Embodiment::Human {
            let other = SKIN_TONES[hand_rng.random_range(0..SKIN_TONES.len())];
            let t = hand_rng.random_range(0.0..=1.0);
            let skin: [f64; 3] = std::array::from_fn(|i| skin[i] + t * (other[i] - skin[i]));
            let sleeve: [f64; 3] = std::array::from_fn(|_| hand_rng.random_range(0.05..=0.9));
            (skin, sleeve)
        } else {
            (skin, skin)
        };
        let (palm_material, digit_material) = match embodiment {
            Embodiment::Robot => gripper_materials(),
            Embodiment::Human => (
                Material::plain(skin),
                Material::plain(skin.map(|c| 0.95 * c)),
            ),
        };
        for (k, part) in geometry.palm_parts.iter().enumerate() {
            let human = embodiment == Embodiment::Human;
            // The hand's palm is drawn rounded; its second part is the forearm, in a sleeve.
            let (mesh, material) = match part.shape {
                PartShape::Cuboid(half) if human && k == 0 => (
                    Mesh::ellipsoid([1.1 * half[0], 1.05 * half[1], 1.4 * half[2]]),
                    palm_material,
                ),
                _ if human => (part_mesh(part.shape), Material::plain(sleeve)),
                _ => (part_mesh(part.shape), palm_material),
            };
            objects.push(RenderObject {
                mesh,
                attachment: Attachment::Tcp,
                local: Isometry3::from_parts(
                    Translation3::from(Vector3::from(part.position_m)),
                    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), part.tilt_x_rad),
                ),
                material,
                casts_shadow: true,
            });
        }
        let hand = (embodiment == Embodiment::Human).then(|| {
            HandRig::new(
                &scene.hand,
                geometry.palm_bottom_above_tcp_m(),
                layout.target.shape,
                table.height_m,
            )
        });
        match &hand {
            // The drawn hand's digits stand in for the two physical ones.
            Some(rig) => {
                for i in 0..rig.bone_count() {
                    let (radius, half_height) = rig.bone_capsule(i);
                    objects.push(RenderObject {
                        // Small and seen from afar: 12 segments around, 8 rings.
                        mesh: Mesh::capsule_with(radius, half_height, 12, 8),
                        attachment: Attachment::HandBone(i),
                        local: Isometry3::identity(),
                        material: digit_material,
                        casts_shadow: true,
                    });
                }
            }
            None => {
                for (i, shape) in geometry.digit_shapes.iter().enumerate() {
                    objects.push(RenderObject {
                        mesh: part_mesh(*shape),
                        attachment: Attachment::Digit(i),
                        local: Isometry3::identity(),
                        material: digit_material,
                        casts_shadow: true,
                    });
                }
            }
        }
        RenderScene {
            objects,
            lighting,
            cameras,
            shadow_center_m: Point3::new(0.0, 0.0, table.height_m),
            shadow_radius_m: 0.5 * table.size_m[0].hypot(table.size_m[1]) + 0.3,
            depth_noise_at_1m_m: appearance.depth_noise_at_1m_m,
            depth_model: scene.depth.clone(),
            digits: Some(DigitLayout {
                half_thickness_m: geometry.digit_half_thickness_m,
                center_z_m: geometry.digit_center_z_m,
            }),
            arm: None,
            hand,
        }
    }

    /// Adds `arm`'s link meshes (read once per process), the coupling from its flange to the
    /// gripper and the column its base stands on (when the base is above the floor).
    /// [`RenderScene::poses`] then draws it parked; [`RenderScene::frame_poses`] at a
    /// demonstration's recorded postures. The gripper itself comes from the physics in robot
    /// episodes; [`RenderScene::add_parked_gripper`] puts it on a parked arm.
    pub fn add_arm(&mut self, arm: &Arm) -> Result<(), ArmError> {
        let material = Material {
            specular: 0.35,
            shininess: 40.0,
            ..Material::plain([0.78, 0.79, 0.8])
        };
        for (i, visual) in arm.model.visuals.iter().enumerate() {
            self.objects.push(RenderObject {
                mesh: (*link_mesh(visual)?).clone(),
                attachment: Attachment::ArmLink(i),
                local: Isometry3::identity(),
                material,
                casts_shadow: true,
            });
        }
        if arm.mount_length_m > 0.0 {
            // The coupling: a dark cylinder from the flange to the palm.
            self.objects.push(RenderObject {
                mesh: Mesh::cylinder(0.035, 0.5 * arm.mount_length_m),
                attachment: Attachment::ArmFlange,
                local: Isometry3::translation(0.0, 0.0, 0.5 * arm.mount_length_m),
                material: Material {
                    specular: 0.4,
                    shininess: 48.0,
                    ..Material::plain([0.2, 0.2, 0.22])
                },
                casts_shadow: true,
            });
        }
        let base = arm.base.translation.vector;
        if base.z > 0.01 {
            // The mount: a column from the floor to the root link.
            self.objects.push(RenderObject {
                mesh: Mesh::cuboid([0.09, 0.09, 0.5 * base.z]),
                attachment: Attachment::World,
                local: Isometry3::translation(base.x, base.y, 0.5 * base.z - 0.002),
                material: Material::plain([0.12, 0.12, 0.13]),
                casts_shadow: true,
            });
        }
        self.arm = Some(arm.clone());
        Ok(())
    }

    /// Adds the gripper, open, on the flange of the arm added by [`RenderScene::add_arm`]: a
    /// human episode's parked arm still carries it (robot episodes draw the gripper from the
    /// physics instead).
    pub fn add_parked_gripper(&mut self, geometry: &EffectorGeometry) {
        let Some(arm) = &self.arm else {
            return;
        };
        // Flange -> palm frame: down the coupling to the TCP (RH20T's axes), then the palm's.
        let palm = arm.flange_to_tcp
            * Isometry3::from_parts(
                Translation3::identity(),
                crate::scene::camera::tcp_axes_in_palm().inverse(),
            );
        let (palm_material, digit_material) = gripper_materials();
        for part in &geometry.palm_parts {
            self.objects.push(RenderObject {
                mesh: part_mesh(part.shape),
                attachment: Attachment::ArmFlange,
                local: palm
                    * Isometry3::from_parts(
                        Translation3::from(Vector3::from(part.position_m)),
                        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), part.tilt_x_rad),
                    ),
                material: palm_material,
                casts_shadow: true,
            });
        }
        let opening = 0.5 * geometry.max_opening_m;
        for (i, shape) in geometry.digit_shapes.iter().enumerate() {
            let side = if i == 0 { -1.0 } else { 1.0 };
            self.objects.push(RenderObject {
                mesh: part_mesh(*shape),
                attachment: Attachment::ArmFlange,
                local: palm
                    * Isometry3::translation(
                        side * (opening + geometry.digit_half_thickness_m),
                        0.0,
                        geometry.digit_center_z_m[i],
                    ),
                material: digit_material,
                casts_shadow: true,
            });
        }
    }

    /// The drawn human hand (human episodes only).
    pub fn hand(&self) -> Option<&HandRig> {
        self.hand.as_ref()
    }

    /// World pose of every object at recorded frame `frame` of `demo`, the arm (if any) at the
    /// frame's posture.
    pub fn frame_poses(&self, demo: &Demo, frame: usize) -> Vec<Isometry3<f64>> {
        let tick = &demo.trace.ticks[demo.frame_ticks[frame]];
        self.poses_with_arm(Some(tick), demo.arm_q_rad.get(frame).map(Vec::as_slice))
    }

    /// World pose of every object at a recorded tick (`None`: the scene's static pose only,
    /// for scenes without moving parts).
    /// An arm is drawn parked.
    pub fn poses(&self, tick: Option<&TickRecord>) -> Vec<Isometry3<f64>> {
        self.poses_with_arm(tick, None)
    }

    /// As [`RenderScene::poses`], the arm at posture `arm_q_rad` (parked when `None`).
    pub fn poses_with_arm(
        &self,
        tick: Option<&TickRecord>,
        arm_q_rad: Option<&[f64]>,
    ) -> Vec<Isometry3<f64>> {
        let (links, flange) = self
            .arm
            .as_ref()
            .map(|arm| {
                let q = arm_q_rad.unwrap_or(&arm.park_rad);
                let expect = "postures have the arm's joint count";
                (
                    arm.visual_poses(q).expect(expect),
                    arm.flange(q).expect(expect),
                )
            })
            .unwrap_or_default();
        let bones = match (&self.hand, tick) {
            (Some(rig), Some(t)) => rig.bone_poses(
                &t.effector_pose(),
                t.digit_openings_m,
                &pose(t.object_position_m, t.object_rotation_wxyz),
            ),
            _ => Vec::new(),
        };
        self.objects
            .iter()
            .map(|object| {
                let base = match (object.attachment, tick) {
                    (Attachment::ArmLink(i), _) => links[i],
                    (Attachment::HandBone(i), Some(_)) => bones[i],
                    (Attachment::ArmFlange, _) => flange,
                    (Attachment::World, _) | (_, None) => Isometry3::identity(),
                    (Attachment::Target, Some(t)) => {
                        pose(t.object_position_m, t.object_rotation_wxyz)
                    }
                    (Attachment::Distractor(i), Some(t)) => t
                        .distractor_poses
                        .get(i)
                        .map(|(p, q)| pose(*p, *q))
                        .unwrap_or_else(Isometry3::identity),
                    (Attachment::Tcp, Some(t)) => t.effector_pose(),
                    (Attachment::Digit(i), Some(t)) => {
                        let tcp = t.effector_pose();
                        let layout = self.digits.expect("digits exist only in episode scenes");
                        let side = if i == 0 { -1.0 } else { 1.0 };
                        tcp * Isometry3::translation(
                            side * (t.digit_openings_m[i] + layout.half_thickness_m),
                            0.0,
                            layout.center_z_m[i],
                        )
                    }
                };
                base * object.local
            })
            .collect()
    }
}

/// `direction` tilted by a uniformly drawn angle up to `max_rad` about a random perpendicular
/// axis.
fn tilt(direction: &Vector3<f64>, max_rad: f64, rng: &mut impl Rng) -> Vector3<f64> {
    if max_rad <= 0.0 {
        return *direction;
    }
    let helper = if direction.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let a = direction.cross(&helper).normalize();
    let b = direction.cross(&a);
    let phi = rng.random_range(0.0..std::f64::consts::TAU);
    let axis = Unit::new_normalize(a * phi.cos() + b * phi.sin());
    UnitQuaternion::from_axis_angle(&axis, rng.random_range(0.0..=max_rad)) * direction
}
