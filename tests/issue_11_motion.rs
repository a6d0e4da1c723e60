//! Issue 11, item 3: motion like people's. Variation is on by default; it curves reaches
//! through via-points, skews speed profiles, turns the wrist, makes the hand carry diagonally
//! and tremble, and sometimes re-grasps; the labeller follows all of it.

use crate::common;

use alignsim::scene::{Embodiment, Scene};
use alignsim::synth::script::Plan;
use alignsim::synth::sim::{EffectorGeometry, SceneInstance};
use alignsim::vocab::phase::Phase;
use alignsim::vocab::seed::{self, Stream};
use nalgebra::Vector3;

/// The plan of `layout_seed`'s layout with the script stream of `script_seed`.
fn plan(scene: &Scene, layout_seed: u64, script_seed: u64, embodiment: Embodiment) -> Plan {
    let layout = SceneInstance::sample(scene, layout_seed);
    let geometry = EffectorGeometry::for_embodiment(scene, embodiment);
    let stream = match embodiment {
        Embodiment::Robot => Stream::RobotScript,
        Embodiment::Human => Stream::HumanScript,
    };
    Plan::new(
        scene,
        &layout,
        &geometry,
        &mut seed::rng(script_seed, stream),
    )
}

/// The default scene with `[motion.variation]` set to `fields`.
fn with_variation(fields: &[(&str, toml::Value)]) -> Scene {
    let mut tree = common::tree("pick_place");
    let mut variation = toml::Table::new();
    for (name, value) in fields {
        variation.insert(name.to_string(), value.clone());
    }
    common::at(&mut tree, "motion")
        .as_table_mut()
        .unwrap()
        .insert("variation".into(), toml::Value::Table(variation));
    common::parse(&tree).expect("valid scene")
}

/// When the intended grasp starts.
fn grasp_start(plan: &Plan) -> f64 {
    let grasp = plan.segments.iter().find(|g| g.phase == Phase::Grasping);
    grasp.expect("every plan grasps").start_s
}

/// The first reach leg (home to the pre-grasp point): its time span.
fn first_reach(plan: &Plan) -> (f64, f64) {
    let start = plan.timing.idle_s;
    (start, start + 0.75 * plan.timing.reaching_s)
}

/// `n + 1` positions of the plan over `[from, to]`, without tremor.
fn path(plan: &Plan, (from, to): (f64, f64), n: usize) -> Vec<Vector3<f64>> {
    let mut quiet = plan.clone();
    quiet.variation.tremor.clear();
    (0..=n)
        .map(|i| quiet.position_at(from + (to - from) * i as f64 / n as f64))
        .collect()
}

/// Largest distance of a path from the straight segment between its ends.
fn bulge(points: &[Vector3<f64>]) -> f64 {
    let (a, b) = (points[0], *points.last().unwrap());
    let axis = (b - a).normalize();
    points
        .iter()
        .map(|p| {
            let d = p - a;
            (d - axis * d.dot(&axis)).norm()
        })
        .fold(0.0, f64::max)
}

/// Mean distance between two paths after each is moved to start at the origin and its
/// straight-line part (start to end, in time) is taken away: how differently they curve.
fn shape_distance(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> f64 {
    let deviation = |p: &[Vector3<f64>], i: usize| {
        let f = i as f64 / (p.len() - 1) as f64;
        p[i] - (p[0] + (p[p.len() - 1] - p[0]) * f)
    };
    (0..a.len())
        .map(|i| (deviation(a, i) - deviation(b, i)).norm())
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn variation_is_on_by_default_and_two_seeds_give_different_paths() {
    let scene = common::load("pick_place");
    assert!(scene.motion.variation.enabled, "variation is on by default");
    let plain = with_variation(&[("enabled", false.into())]);
    for embodiment in Embodiment::ALL {
        let mut bulges = Vec::new();
        for s in 0..20 {
            let varied = plan(&scene, s, s, embodiment);
            let straight = plan(&plain, s, s, embodiment);
            bulges.push(bulge(&path(&varied, first_reach(&varied), 200)));
            assert!(
                bulge(&path(&straight, first_reach(&straight), 200)) < 1e-9,
                "{embodiment} seed {s}: the plain script reaches in a straight line"
            );
            // Variation moves where the grasp starts by at most the re-grasp offset, never its
            // height; both end where they placed the object.
            let end_of_reach = |p: &Plan| path(p, (grasp_start(p), grasp_start(p)), 1)[0];
            let (a, b) = (end_of_reach(&varied), end_of_reach(&straight));
            assert!(
                (a - b).xy().norm() <= 0.0051 && (a.z - b.z).abs() < 1e-6,
                "{embodiment} seed {s}: grasp at {a:?}, plain {b:?}"
            );
        }
        bulges.sort_by(f64::total_cmp);
        let median = bulges[bulges.len() / 2];
        println!("{embodiment}: reach bulge median {median:.4} m, range {bulges:.3?}");
        assert!(
            median > 0.01,
            "{embodiment}: reaches curve (median bulge {median} m)"
        );

        // One layout, two script seeds: the reaches curve differently.
        let (a, b) = (
            plan(&scene, 7, 7, embodiment),
            plan(&scene, 7, 8, embodiment),
        );
        let (pa, pb) = (
            path(&a, first_reach(&a), 200),
            path(&b, first_reach(&b), 200),
        );
        let distance = shape_distance(&pa, &pb);
        println!("{embodiment}: shape distance between two seeds' reaches {distance:.4} m");
        assert!(
            distance > 0.01,
            "{embodiment}: two seeds' reaches differ by {distance} m"
        );
    }
}

/// Time of the peak speed within a move, as a fraction of its span.
fn peak_fraction(points: &[Vector3<f64>]) -> f64 {
    let speeds: Vec<f64> = points.windows(2).map(|w| (w[1] - w[0]).norm()).collect();
    let peak = (0..speeds.len())
        .max_by(|&i, &j| speeds[i].total_cmp(&speeds[j]))
        .unwrap();
    (peak as f64 + 0.5) / speeds.len() as f64
}

#[test]
fn speed_profiles_are_skewed_away_from_minimum_jerk() {
    let scene = common::load("pick_place");
    let plain = with_variation(&[("enabled", false.into())]);
    // The final descent (pre-grasp to grasp) is one sub-movement.
    let descent = |p: &Plan| (grasp_start(p) - 0.25 * p.timing.reaching_s, grasp_start(p));
    let fractions: Vec<f64> = (0..30)
        .map(|s| {
            let p = plan(&scene, s, s, Embodiment::Robot);
            peak_fraction(&path(&p, descent(&p), 400))
        })
        .collect();
    let low = fractions.iter().copied().fold(1.0, f64::min);
    let high = fractions.iter().copied().fold(0.0, f64::max);
    println!("peak speed at {low:.3}..{high:.3} of the descent");
    assert!(
        low < 0.45 && high > 0.55,
        "peaks at {fractions:.3?}: early and late ones"
    );
    let p = plan(&plain, 0, 0, Embodiment::Robot);
    let symmetric = peak_fraction(&path(&p, descent(&p), 400));
    assert!(
        (symmetric - 0.5).abs() < 0.01,
        "minimum jerk peaks half-way: {symmetric}"
    );
}

#[test]
fn the_wrist_turns_during_the_reach_and_closes_at_the_grasp_yaw() {
    let scene = common::load("pick_place");
    let mut turned = 0;
    for s in 0..20 {
        let p = plan(&scene, s, s, Embodiment::Human);
        let (_, reach_end) = first_reach(&p);
        assert!(
            (p.yaw_at(reach_end) - p.grasp_yaw_rad).abs() < 1e-12,
            "seed {s}: the digits close along the grasp axis"
        );
        let turn = (p.yaw_at(0.0) - p.grasp_yaw_rad).abs();
        assert!(turn <= scene.motion.variation.wrist_turn_rad + 1e-12);
        turned += usize::from(turn > 0.05);
    }
    assert!(turned >= 10, "{turned} of 20 reaches turn the wrist");
}

#[test]
fn hands_carry_diagonally_and_tremble_and_robots_do_neither() {
    let scene = common::load("pick_place");
    let mut diagonal = 0;
    for s in 0..40 {
        let human = plan(&scene, s, s, Embodiment::Human);
        let lift = human
            .segments
            .iter()
            .find(|g| g.phase == Phase::Lifting)
            .unwrap();
        let transport = human
            .segments
            .iter()
            .find(|g| g.phase == Phase::Transporting)
            .unwrap();
        // Up and sideways at once, both above a fifth of their peaks, somewhere in the carry
        // (a lift that ends before the transport starts never is).
        let span = (lift.start_s, transport.start_s + transport.duration_s);
        let points = path(&human, span, 2000);
        let velocities: Vec<Vector3<f64>> = points.windows(2).map(|w| w[1] - w[0]).collect();
        let peak_up = velocities.iter().map(|v| v.z).fold(0.0, f64::max);
        let peak_side = velocities.iter().map(|v| v.xy().norm()).fold(0.0, f64::max);
        let both = velocities
            .iter()
            .any(|v| v.z > 0.2 * peak_up && v.xy().norm() > 0.2 * peak_side);
        assert_eq!(
            both,
            human.variation.diagonal_overlap.is_some(),
            "seed {s}: a diagonal carry and only then"
        );
        diagonal += usize::from(both);

        // Tremor: a releasing hand is never exactly still, a gripper is.
        let at = |p: &Plan, k: usize| {
            let r = p
                .segments
                .iter()
                .find(|g| g.phase == Phase::Releasing)
                .unwrap();
            p.position_at(r.start_s + r.duration_s * k as f64 / 20.0)
        };
        let spread = (1..20)
            .map(|k| (at(&human, k) - at(&human, 0)).norm())
            .fold(0.0, f64::max);
        let limit = 2.0 * 3f64.sqrt() * scene.motion.variation.tremor_m;
        assert!(
            spread > 1e-6 && spread < limit,
            "seed {s}: tremor moves the hand {spread} m"
        );
        let robot = plan(&scene, s, s, Embodiment::Robot);
        assert!(robot.variation.tremor.is_empty() && robot.variation.diagonal_overlap.is_none());
        assert!(
            (2..20).all(|k| at(&robot, k) == at(&robot, 1)),
            "seed {s}: the gripper rests"
        );
    }
    println!("{diagonal} of 40 human carries are diagonal");
    assert!((10..=35).contains(&diagonal), "{diagonal} diagonal carries");
}

#[test]
fn regrasps_reopen_on_the_object_and_stay_labelled_grasping() {
    let scene = with_variation(&[("regrasp_probability", 1.0.into())]);
    for embodiment in Embodiment::ALL {
        for s in 0..6 {
            let demo = alignsim::run_demo(&scene, seed::episode_seed(5, s), embodiment);
            let name = format!("{embodiment} seed {s}");
            assert!(demo.plan.variation.regrasp_offset_m.is_some(), "{name}");
            assert!(demo.outcome.success, "{name}: {:?}", demo.outcome);
            // During the intended grasp the aperture closes, opens again by over 5 mm, and
            // closes; the labeller calls the reopening Grasping.
            let grasp: Vec<usize> = (0..demo.trace.ticks.len())
                .filter(|&t| demo.trace.ticks[t].intended == Phase::Grasping)
                .collect();
            let aperture: Vec<f64> = grasp
                .iter()
                .map(|&t| demo.trace.ticks[t].aperture_m)
                .collect();
            let (first_min, first_min_at) = aperture[..aperture.len() / 2]
                .iter()
                .enumerate()
                .map(|(i, &a)| (a, i))
                .fold((f64::INFINITY, 0), |m, x| if x.0 < m.0 { x } else { m });
            let reopened = aperture[first_min_at..].iter().copied().fold(0.0, f64::max);
            assert!(
                reopened > first_min + 0.005,
                "{name}: reopens from {first_min} to {reopened}"
            );
            let labels = alignsim::label::label_ticks(&demo.trace, &Default::default());
            let grasping = grasp
                .iter()
                .filter(|&&t| labels[t] == Phase::Grasping)
                .count();
            let share = grasping as f64 / grasp.len() as f64;
            assert!(
                share > 0.9,
                "{name}: {share} of the re-grasp labelled Grasping"
            );
            assert!(
                demo.label_agreement() > 0.93,
                "{name}: agreement {}",
                demo.label_agreement()
            );
        }
    }
}

#[test]
fn bad_variation_fields_are_named() {
    let mut tree = common::tree("pick_place");
    let mut variation = toml::Table::new();
    variation.insert("speed_skew".into(), 0.9.into());
    variation.insert("regrasp_offset_m".into(), 0.02.into());
    common::at(&mut tree, "motion")
        .as_table_mut()
        .unwrap()
        .insert("variation".into(), toml::Value::Table(variation));
    let error = common::parse(&tree).unwrap_err().to_string();
    assert!(
        error.contains("motion.variation.speed_skew")
            && error.contains("motion.variation.regrasp_offset_m"),
        "{error}"
    );
}
