//! Issue 11, item 2: the drawn human hand. Five digits of three phalanges on the stand-in's
//! palm curl with the grasp and stop at the object: over whole demonstrations of every
//! accepted shape no phalanx enters the object or the table, the fingers close around the held
//! object, and skin and sleeve vary per episode.
#![cfg(feature = "render")]

use crate::common;

use alignsim::render::{Attachment, RenderScene};
use alignsim::scene::{Embodiment, Scene};
use alignsim::synth::sim::Shape;
use alignsim::vocab::phase::Phase;
use alignsim::{Demo, run_demo, vocab::seed};
use nalgebra::{Isometry3, Point3, Vector3};
use parry3d::query;
use parry3d::shape::{Ball, Capsule, Cuboid, Cylinder};

/// Distance from a capsule (world end points, radius) to the demo's target at `tick`
/// (negative: they overlap).
fn distance_to_target(demo: &Demo, tick: usize, a: Point3<f64>, b: Point3<f64>, r: f64) -> f64 {
    let t = &demo.trace.ticks[tick];
    let [w, i, j, k] = t.object_rotation_wxyz;
    let object = Isometry3::from_parts(
        Vector3::from(t.object_position_m).into(),
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, i, j, k)),
    )
    .cast::<f32>();
    let capsule = Capsule::new(a.cast(), b.cast(), r as f32);
    let identity = Isometry3::identity();
    let d = match demo.layout.target.shape {
        Shape::Box { size_m } => query::distance(
            &identity,
            &capsule,
            &object,
            &Cuboid::new(Vector3::from(size_m.map(|v| 0.5 * v as f32))),
        ),
        Shape::Cylinder { radius_m, height_m } => query::distance(
            &identity,
            &capsule,
            &(object * Isometry3::rotation(Vector3::x() * std::f32::consts::FRAC_PI_2)),
            &Cylinder::new(0.5 * height_m as f32, radius_m as f32),
        ),
        Shape::Sphere { radius_m } => {
            query::distance(&identity, &capsule, &object, &Ball::new(radius_m as f32))
        }
    };
    f64::from(d.expect("supported shapes"))
}

/// Per frame: the smallest distance of any phalanx to the target, of any finger tip (the last
/// phalanx of each of the four fingers) to it, and the lowest point of any phalanx.
fn hand_clearances(scene: &Scene, demo: &Demo) -> Vec<(f64, f64, f64)> {
    let render =
        RenderScene::for_episode(scene, &demo.layout, Embodiment::Human, demo.episode_seed);
    let rig = render.hand().expect("human episodes draw the hand");
    (0..demo.frame_count())
        .map(|frame| {
            let tick = demo.frame_ticks[frame];
            let poses = render.frame_poses(demo, frame);
            let (mut any, mut tip, mut lowest) = (f64::INFINITY, f64::INFINITY, f64::INFINITY);
            for (object, pose) in render.objects.iter().zip(&poses) {
                let Attachment::HandBone(i) = object.attachment else {
                    continue;
                };
                let (radius, half) = rig.bone_capsule(i);
                let a = pose * Point3::new(0.0, 0.0, -half);
                let b = pose * Point3::new(0.0, 0.0, half);
                let d = distance_to_target(demo, tick, a, b, radius);
                any = any.min(d);
                // Bones 0-2 are the thumb; every third bone after them is a finger tip.
                if i >= 3 && i % 3 == 2 {
                    tip = tip.min(d);
                }
                lowest = lowest.min(a.z.min(b.z) - radius);
            }
            (any, tip, lowest)
        })
        .collect()
}

#[test]
fn drawn_digits_never_enter_the_object_or_the_table_and_close_around_it() {
    let scenes = [
        ("box", common::load("pick_place")),
        (
            "cylinder",
            common::round_target("cylinder", [0.02, 0.03], Some([0.04, 0.07])),
        ),
        ("sphere", common::round_target("sphere", [0.02, 0.03], None)),
        ("tall bottle", common::load("everyday")),
    ];
    for (name, scene) in &scenes {
        let table_top = scene.table.height_m;
        let mut held_tips = Vec::new();
        for e in 0..4 {
            let demo = run_demo(scene, seed::episode_seed(6, e), Embodiment::Human);
            let clearances = hand_clearances(scene, &demo);
            for (frame, &(any, tip, lowest)) in clearances.iter().enumerate() {
                // parry's f32 contact tolerance: a phalanx may graze the surface.
                assert!(
                    any > -2e-4,
                    "{name} seed {e} frame {frame}: a phalanx is {any} m into the object"
                );
                assert!(
                    lowest >= table_top - 1e-6,
                    "{name} seed {e} frame {frame}: a phalanx {lowest} m, below the table"
                );
                if matches!(demo.labels[frame], Phase::Lifting | Phase::Transporting) {
                    held_tips.push(tip);
                }
            }
        }
        held_tips.sort_by(f64::total_cmp);
        let median = held_tips[held_tips.len() / 2];
        println!("{name}: held, the nearest finger tip is a median {median:.4} m from the object");
        assert!(
            median < 0.01,
            "{name}: the fingers close around the held object (median tip distance {median} m)"
        );
    }
}

#[test]
fn fingers_curl_when_the_hand_closes() {
    let scene = common::load("pick_place");
    let demo = run_demo(&scene, seed::episode_seed(6, 1), Embodiment::Human);
    let render = RenderScene::for_episode(&scene, &demo.layout, Embodiment::Human, 1);
    let rig = render.hand().unwrap();
    let closure = |phase: Phase| {
        let ticks: Vec<usize> = (0..demo.trace.ticks.len())
            .filter(|&t| demo.trace.ticks[t].intended == phase)
            .collect();
        let sum: f64 = ticks
            .iter()
            .map(|&t| {
                let tick = &demo.trace.ticks[t];
                let [w, i, j, k] = tick.object_rotation_wxyz;
                let object = Isometry3::from_parts(
                    Vector3::from(tick.object_position_m).into(),
                    nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                        w, i, j, k,
                    )),
                );
                let c = rig.closures(&tick.effector_pose(), tick.digit_openings_m, &object);
                c.iter().sum::<f64>() / c.len() as f64
            })
            .sum();
        sum / ticks.len() as f64
    };
    let (reaching, carrying) = (closure(Phase::Reaching), closure(Phase::Transporting));
    println!("mean closure: reaching {reaching:.3}, transporting {carrying:.3}");
    assert!(reaching < 0.05, "open while reaching: {reaching}");
    assert!(carrying > 0.3, "curled while carrying: {carrying}");
}

#[test]
fn skin_and_sleeve_vary_per_episode() {
    let scene = common::load("pick_place");
    let colours: Vec<(Vec<[f64; 3]>, u64)> = (0..6)
        .map(|e| {
            let layout = alignsim::synth::sim::SceneInstance::sample(&scene, e);
            let render = RenderScene::for_episode(&scene, &layout, Embodiment::Human, e);
            let mut found = Vec::new();
            for object in &render.objects {
                if matches!(object.attachment, Attachment::HandBone(0) | Attachment::Tcp) {
                    found.push(object.material.color);
                }
            }
            (found, e)
        })
        .collect();
    // Palm, sleeve, first phalanx per episode.
    for (found, e) in &colours {
        assert_eq!(found.len(), 3, "episode {e}: {found:?}");
        let skin = found[0];
        // Skin: red above green above blue, as every tone of the range.
        assert!(
            skin[0] > skin[1] && skin[1] > skin[2],
            "episode {e}: skin {skin:?}"
        );
    }
    let distinct = |k: usize| {
        let mut v: Vec<String> = colours
            .iter()
            .map(|(f, _)| format!("{:.4?}", f[k]))
            .collect();
        v.sort();
        v.dedup();
        v.len()
    };
    assert!(distinct(0) >= 5, "skin tones differ between episodes");
    assert!(distinct(1) >= 5, "sleeves differ between episodes");
}
