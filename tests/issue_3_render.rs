//! Issue 3: rendered depth is metric optical-frame z, exact against analytic geometry; the pinhole
//! model matches the scene's intrinsics; golden images; determinism and randomisation.
//! Runs on whatever Vulkan adapter exists (lavapipe on CPU machines; tools/setup.sh installs it).
#![cfg(feature = "render")]

use crate::common;

use std::path::{Path, PathBuf};

use alignsim::render::mesh::Mesh;
use alignsim::render::{
    Attachment, Lighting, Material, RenderObject, RenderScene, Renderer, RgbdImage, View,
};
use alignsim::scene::camera::{Camera, Intrinsics, look_at};
use alignsim::{Embodiment, Phase, run_demo, vocab::seed};
use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

/// The RH20T camera of the default scene (reference.md: 640x360).
fn rh20t_intrinsics() -> Intrinsics {
    Intrinsics::from_spec(&common::load("pick_place").cameras[0])
}

/// The RH20T camera 1 m above the table plane z = 0.75, looking straight down.
fn down_camera() -> Camera {
    Camera {
        name: "down".into(),
        intrinsics: rh20t_intrinsics(),
        world_to_camera: look_at(
            &Point3::new(0.0, 0.0, 1.75),
            &Point3::new(0.0, 0.0, 0.75),
            &Vector3::y(),
        ),
        tcp_to_camera: None,
    }
}

fn object(mesh: Mesh, position: [f64; 3]) -> RenderObject {
    RenderObject {
        mesh,
        attachment: Attachment::World,
        local: Isometry3::translation(position[0], position[1], position[2]),
        material: Material::plain([0.6, 0.5, 0.4]),
        casts_shadow: true,
    }
}

fn light() -> Lighting {
    Lighting {
        direction: Vector3::new(0.2, 0.3, -1.0).normalize(),
        intensity: 0.8,
        color: [1.0; 3],
        ambient: 0.3,
    }
}

fn render_one(objects: Vec<RenderObject>, camera: Camera) -> RgbdImage {
    render_with(objects, camera, alignsim::scene::DepthSpec::default())
}

fn render_with(
    objects: Vec<RenderObject>,
    camera: Camera,
    depth_model: alignsim::scene::DepthSpec,
) -> RgbdImage {
    let mut scene = RenderScene::new(
        objects,
        light(),
        vec![camera],
        Point3::new(0.0, 0.0, 0.75),
        1.0,
    );
    scene.depth_model = depth_model;
    let mut renderer = Renderer::new().expect("a Vulkan adapter (run tools/setup.sh)");
    renderer.load(&scene);
    let poses = scene.poses(None);
    let view = View {
        camera: &scene.cameras[0],
        poses: &poses,
        shadows: true,
        reuse_shadow_map: false,
        noise_seed: 0,
    };
    renderer.render(&scene, &[view]).unwrap().remove(0)
}

#[test]
fn table_plane_depth_matches_ray_plane_intersection() {
    let intrinsics = rh20t_intrinsics();
    let eye = Point3::new(0.25, -0.55, 1.55);
    let camera = Camera {
        name: "oblique".into(),
        intrinsics,
        world_to_camera: look_at(&eye, &Point3::new(0.0, 0.1, 0.75), &Vector3::z()),
        tcp_to_camera: None,
    };
    // A 2 m x 2 m slab whose top face is the plane z = 0.75.
    let image = render_one(
        vec![object(Mesh::cuboid([1.0, 1.0, 0.02]), [0.0, 0.0, 0.73])],
        camera.clone(),
    );
    let camera_to_world = camera.world_to_camera.inverse();
    let mut checked = 0;
    let mut worst: f64 = 0.0;
    let mut points = Vec::new();
    for v in (0..intrinsics.height).step_by(3) {
        for u in (0..intrinsics.width).step_by(3) {
            let z = f64::from(image.depth_at(u, v));
            if z == 0.0 {
                continue;
            }
            // Ray through the pixel centre, in the world: camera point at z = 1 on the ray.
            let on_ray = camera_to_world * intrinsics.back_project(f64::from(u), f64::from(v), 1.0);
            let origin = camera_to_world * Point3::origin();
            let direction = on_ray - origin;
            let t = (0.75 - origin.z) / direction.z; // the ray's camera z equals t
            if t.is_nan() || t <= 0.0 {
                continue;
            }
            let hit = origin + direction * t;
            if hit.x.abs() > 0.99 || hit.y.abs() > 0.99 {
                continue; // slab edges
            }
            worst = worst.max((z - t).abs());
            checked += 1;
            points.push(intrinsics.back_project(f64::from(u), f64::from(v), z));
        }
    }
    assert!(checked >= 100, "only {checked} table pixels");
    assert!(worst < 0.001, "depth off the analytic plane by {worst} m");
    // Plane fit of the back-projected pixels (total least squares).
    let n = points.len() as f64;
    let mean = points
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.coords)
        / n;
    let scatter = points.iter().fold(Matrix3::zeros(), |acc, p| {
        let d = p.coords - mean;
        acc + d * d.transpose()
    });
    let eigen = scatter.symmetric_eigen();
    let smallest = eigen.eigenvalues.iter().cloned().fold(f64::MAX, f64::min);
    let rms = (smallest / n).sqrt();
    assert!(
        rms < 0.001,
        "plane fit RMS {rms} m over {} pixels",
        points.len()
    );
    println!("{checked} pixels, worst {worst:.2e} m, plane RMS {rms:.2e} m");
}

#[test]
fn cube_silhouette_and_top_face_depth_match_the_pinhole_projection() {
    let camera = down_camera();
    let intrinsics = camera.intrinsics;
    let (center, half) = ([0.06, -0.04, 0.80], 0.05);
    let image = render_one(
        vec![object(Mesh::cuboid([half; 3]), center)],
        camera.clone(),
    );
    // Expected silhouette: bounding box of the 8 projected corners.
    let mut expected = [f64::MAX, f64::MIN, f64::MAX, f64::MIN];
    for corner in 0..8 {
        let offset = |bit: usize| {
            if corner & (1 << bit) == 0 {
                -half
            } else {
                half
            }
        };
        let p = Point3::new(
            center[0] + offset(0),
            center[1] + offset(1),
            center[2] + offset(2),
        );
        let [u, v] = camera.project_world(&p).unwrap();
        expected = [
            expected[0].min(u),
            expected[1].max(u),
            expected[2].min(v),
            expected[3].max(v),
        ];
    }
    let mut found = [u32::MAX, 0, u32::MAX, 0];
    for v in 0..intrinsics.height {
        for u in 0..intrinsics.width {
            if image.depth_at(u, v) > 0.0 {
                found = [
                    found[0].min(u),
                    found[1].max(u),
                    found[2].min(v),
                    found[3].max(v),
                ];
            }
        }
    }
    // Pixel i is covered when its centre u = i lies inside: first covered = ceil(u_min).
    for (k, (&e, &f)) in expected.iter().zip(&found).enumerate() {
        assert!(
            (e - f64::from(f)).abs() <= 1.0,
            "extent {k}: projected {e:.2}, rendered {f}"
        );
    }
    // Top face at z = 0.85, camera at 1.75 looking straight down: depth 0.9 m.
    let top = [
        [center[0] - half, center[1] - half],
        [center[0] + half, center[1] + half],
    ]
    .map(|[x, y]| {
        camera
            .project_world(&Point3::new(x, y, center[2] + half))
            .unwrap()
    });
    let (u0, u1) = (
        top[0][0].min(top[1][0]).ceil() as u32 + 1,
        top[0][0].max(top[1][0]).floor() as u32 - 1,
    );
    let (v0, v1) = (
        top[0][1].min(top[1][1]).ceil() as u32 + 1,
        top[0][1].max(top[1][1]).floor() as u32 - 1,
    );
    let mut pixels = 0;
    for v in v0..=v1 {
        for u in u0..=u1 {
            let z = f64::from(image.depth_at(u, v));
            assert!((z - 0.9).abs() < 0.001, "top face depth {z} at ({u}, {v})");
            pixels += 1;
        }
    }
    assert!(pixels > 1000, "{pixels} top-face pixels");
}

#[test]
fn projected_point_lands_on_the_rendered_object() {
    let camera = down_camera();
    let intrinsics = camera.intrinsics;
    let center = Point3::new(0.21, 0.13, 0.80);
    let image = render_one(
        vec![object(Mesh::sphere(0.01), [center.x, center.y, center.z])],
        camera.clone(),
    );
    let [u, v] = camera.project_world(&center).unwrap();
    let (pu, pv) = (u.round() as u32, v.round() as u32);
    let z = f64::from(image.depth_at(pu, pv));
    // The sphere's front surface: 0.95 m away minus (about) its radius.
    assert!(
        (z - (0.95 - 0.01)).abs() < 0.002,
        "depth {z} at the projected pixel ({pu}, {pv})"
    );
    let (mut su, mut sv, mut count) = (0.0, 0.0, 0.0);
    for y in 0..intrinsics.height {
        for x in 0..intrinsics.width {
            if image.depth_at(x, y) > 0.0 {
                su += f64::from(x);
                sv += f64::from(y);
                count += 1.0;
            }
        }
    }
    let (cu, cv) = (su / count, sv / count);
    assert!(
        (cu - u).abs() < 0.5 && (cv - v).abs() < 0.5,
        "silhouette centroid ({cu:.2}, {cv:.2}) vs projection ({u:.2}, {v:.2})"
    );
}

/// Renders the tiny scene's first Grasping frame for one episode seed, all cameras.
fn render_tiny(episode_seed: u64) -> (RenderScene, Vec<RgbdImage>) {
    let scene = common::load("tiny");
    let demo = run_demo(&scene, episode_seed, Embodiment::Robot);
    let frame = demo
        .labels
        .iter()
        .position(|&p| p == Phase::Grasping)
        .unwrap();
    let tick = demo.frame_ticks[frame];
    let render_scene =
        RenderScene::for_episode(&scene, &demo.layout, Embodiment::Robot, episode_seed);
    let poses = render_scene.poses(Some(&demo.trace.ticks[tick]));
    let mut renderer = Renderer::new().unwrap();
    renderer.load(&render_scene);
    let views: Vec<View<'_>> = render_scene
        .cameras
        .iter()
        .map(|camera| View {
            camera,
            poses: &poses,
            shadows: true,
            reuse_shadow_map: false,
            noise_seed: 0,
        })
        .collect();
    let images = renderer.render(&render_scene, &views).unwrap();
    (render_scene, images)
}

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden")
}

/// Compares with a reference PNG; with ALIGNSIM_BLESS=1 rewrites it instead. On failure writes
/// `-actual` and `-difference` images next to the reference.
fn check_golden(name: &str, actual: image::DynamicImage, tolerance: f64) {
    let reference_path = golden_dir().join(format!("{name}.png"));
    let actual_path = golden_dir().join(format!("{name}-actual.png"));
    let difference_path = golden_dir().join(format!("{name}-difference.png"));
    if std::env::var_os("ALIGNSIM_BLESS").is_some() {
        std::fs::create_dir_all(golden_dir()).unwrap();
        actual.save(&reference_path).unwrap();
        return;
    }
    let reference = image::open(&reference_path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (ALIGNSIM_BLESS=1 writes it)",
            reference_path.display()
        )
    });
    let (a, r) = (actual.to_rgb16(), reference.to_rgb16());
    assert_eq!(a.dimensions(), r.dimensions(), "{name}: size");
    let mut difference = image::RgbImage::new(a.width(), a.height());
    let mut total = 0.0;
    for (x, y, pa) in a.enumerate_pixels() {
        let pr = r.get_pixel(x, y);
        let d: Vec<f64> = (0..3)
            .map(|c| (f64::from(pa[c]) - f64::from(pr[c])).abs() / 65535.0)
            .collect();
        total += d.iter().sum::<f64>() / 3.0;
        difference.put_pixel(
            x,
            y,
            image::Rgb([0, 1, 2].map(|c| (d[c] * 255.0 * 8.0).min(255.0) as u8)),
        );
    }
    let mean = total / f64::from(a.width() * a.height());
    if mean > tolerance {
        actual.save(&actual_path).unwrap();
        difference.save(&difference_path).unwrap();
        panic!(
            "{name}: mean difference {mean:.4} > {tolerance}; wrote {} and {}",
            actual_path.display(),
            difference_path.display()
        );
    }
    std::fs::remove_file(&actual_path).ok();
    std::fs::remove_file(&difference_path).ok();
}

#[test]
fn tiny_scene_matches_golden_images() {
    let (scene, images) = render_tiny(seed::episode_seed(0, 0));
    for (camera, image) in scene.cameras.iter().zip(images) {
        let color =
            image::RgbImage::from_raw(image.width, image.height, image.color_rgb.clone()).unwrap();
        // Mean absolute difference as a fraction of full scale: 1 % absorbs rasteriser and
        // driver differences, a wrong pose or colour moves it far more.
        check_golden(&format!("tiny_{}_color", camera.name), color.into(), 0.01);
        let depth = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(
            image.width,
            image.height,
            image.depth_mm(),
        )
        .unwrap();
        check_golden(&format!("tiny_{}_depth", camera.name), depth.into(), 0.002);
    }
}

#[test]
fn same_seed_same_bytes_and_other_seeds_change_appearance() {
    let seeds = [1, 2, 3, 4, 5].map(|i| seed::episode_seed(11, i));
    let (_, first) = render_tiny(seeds[0]);
    let (_, again) = render_tiny(seeds[0]);
    assert_eq!(first, again, "same seed, same adapter: identical bytes");
    // Statistics over seeds: mean colour of the overhead image and the key light direction.
    let mut means = Vec::new();
    let mut directions = Vec::new();
    for &s in &seeds {
        let (scene, images) = render_tiny(s);
        let image = &images[0];
        let n = (image.width * image.height) as f64;
        let mean: Vec<f64> = (0..3)
            .map(|c| {
                image
                    .color_rgb
                    .iter()
                    .skip(c)
                    .step_by(3)
                    .map(|&b| f64::from(b))
                    .sum::<f64>()
                    / n
            })
            .collect();
        means.push(mean);
        directions.push(scene.lighting.direction);
    }
    for c in 0..3 {
        let values: Vec<f64> = means.iter().map(|m| m[c]).collect();
        let average = values.iter().sum::<f64>() / values.len() as f64;
        let spread = (values.iter().map(|v| (v - average).powi(2)).sum::<f64>()
            / values.len() as f64)
            .sqrt();
        assert!(
            spread > 2.0,
            "channel {c}: mean colour barely changes across seeds: {values:?}"
        );
    }
    let angles: Vec<f64> = directions.windows(2).map(|w| w[0].angle(&w[1])).collect();
    assert!(
        angles.iter().all(|&a| a > 0.01),
        "light direction does not change: {angles:?}"
    );
}

#[test]
fn episode_scene_poses_follow_the_trace() {
    let scene = common::load("tiny");
    let demo = run_demo(&scene, 5, Embodiment::Human);
    let render_scene = RenderScene::for_episode(&scene, &demo.layout, Embodiment::Human, 5);
    let tick = &demo.trace.ticks[demo.trace.ticks.len() / 2];
    let poses = render_scene.poses(Some(tick));
    for (object, pose) in render_scene.objects.iter().zip(&poses) {
        if object.attachment == Attachment::Target {
            let p = pose.translation.vector;
            assert!((Vector3::from(tick.object_position_m) - p).norm() < 1e-12);
        }
        if let Attachment::Digit(i) = object.attachment {
            // The digit's inner surface sits at its recorded opening from the TCP.
            let tcp = Vector3::from(tick.effector_position_m);
            let offset = (pose.translation.vector - tcp).norm();
            assert!(offset > tick.digit_openings_m[i], "digit {i} at {offset} m");
        }
    }
}

#[test]
fn depth_noise_is_off_by_default_and_scales_with_depth_squared() {
    let camera = down_camera();
    let table = || vec![object(Mesh::cuboid([1.0, 1.0, 0.02]), [0.0, 0.0, 0.73])];
    let clean = render_one(table(), camera.clone());
    let mut scene = RenderScene::new(
        table(),
        light(),
        vec![camera],
        Point3::new(0.0, 0.0, 0.75),
        1.0,
    );
    scene.depth_noise_at_1m_m = 0.002;
    let mut renderer = Renderer::new().unwrap();
    renderer.load(&scene);
    let poses = scene.poses(None);
    let view = |seed| View {
        camera: &scene.cameras[0],
        poses: &poses,
        shadows: true,
        reuse_shadow_map: false,
        noise_seed: seed,
    };
    let images = renderer
        .render(&scene, &[view(1), view(1), view(2)])
        .unwrap();
    assert_eq!(
        images[0].depth_m, images[1].depth_m,
        "same noise seed, same noise"
    );
    assert_ne!(images[0].depth_m, images[2].depth_m);
    // Table at z = 1.0 m: noise std 0.002 * 1.0^2 m.
    let errors: Vec<f64> = images[0]
        .depth_m
        .iter()
        .zip(&clean.depth_m)
        .filter(|(_, c)| **c > 0.0)
        .map(|(n, c)| f64::from(*n) - f64::from(*c))
        .collect();
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    let std = (errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / errors.len() as f64).sqrt();
    assert!(
        mean.abs() < 1e-4 && (std / 0.002 - 1.0).abs() < 0.05,
        "noise mean {mean}, std {std}"
    );
    assert!(
        clean
            .depth_m
            .iter()
            .all(|&z| z == 0.0 || (z - 1.0).abs() < 1e-4),
        "no noise unless asked"
    );
}

#[test]
fn the_realsense_depth_model_adds_stereo_noise_and_drops_pixels_beside_depth_edges() {
    use alignsim::scene::{DepthModelKind, DepthSpec};
    // The table slab 1 m below the down camera and a 10 cm box on it.
    let objects = || {
        vec![
            object(Mesh::cuboid([1.0, 1.0, 0.02]), [0.0, 0.0, 0.73]),
            object(Mesh::cuboid([0.05, 0.05, 0.05]), [0.0, 0.0, 0.80]),
        ]
    };
    let ideal = render_one(objects(), down_camera());
    let spec = DepthSpec {
        model: DepthModelKind::Realsense,
        ..DepthSpec::default()
    };
    let sensed = render_with(objects(), down_camera(), spec.clone());
    let (w, h) = (ideal.width as usize, ideal.height as usize);
    assert!(
        ideal.depth_m.iter().all(|&z| z > 0.0),
        "the table fills the view"
    );
    // Dropouts: there are some, and each lies beside a depth edge of the ideal image (a jump
    // of over 1 cm between neighbours within 8 px).
    let z = |u: usize, v: usize| ideal.depth_m[v * w + u];
    let edge_near = |u: usize, v: usize| {
        (v.saturating_sub(8)..(v + 9).min(h - 1)).any(|b| {
            (u.saturating_sub(8)..(u + 9).min(w - 1)).any(|a| {
                (z(a, b) - z(a + 1, b)).abs() > 0.01 || (z(a, b) - z(a, b + 1)).abs() > 0.01
            })
        })
    };
    let dropped: Vec<(usize, usize)> = (0..w * h)
        .filter(|&i| sensed.depth_m[i] == 0.0)
        .map(|i| (i % w, i / w))
        .collect();
    assert!(dropped.len() > 50, "{} dropouts", dropped.len());
    for &(u, v) in &dropped {
        assert!(
            edge_near(u, v),
            "dropout at ({u}, {v}) far from any depth edge"
        );
    }
    // Noise on the open table: z^2 sigma_d / (f b), f at the 1280-wide matching resolution.
    let k = rh20t_intrinsics();
    let f_sensor = k.fx * 1280.0 / f64::from(k.width);
    let errors: Vec<f64> = (0..w * h)
        .filter(|&i| ((i % w) as f64 - k.cx).abs() > 120.0 && sensed.depth_m[i] > 0.0)
        .map(|i| f64::from(sensed.depth_m[i]) - f64::from(ideal.depth_m[i]))
        .collect();
    let n = errors.len() as f64;
    let mean = errors.iter().sum::<f64>() / n;
    let sd = (errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n).sqrt();
    let expected = spec.disparity_noise_px / (f_sensor * spec.baseline_m); // z = 1 m
    assert!(
        (sd / expected - 1.0).abs() < 0.15,
        "sd {sd} m, expected {expected} m"
    );
    assert!(mean.abs() < 0.2 * expected, "bias {mean} m");
}
