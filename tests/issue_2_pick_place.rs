//! Issue 2: scripted pick-and-place on the default scene succeeds, the auto-labeller agrees with
//! the script, label sequences follow the phase grammar, phase shares match RH20T, a slipping
//! object is labelled honestly, and everything is deterministic.

use crate::common;

use std::sync::OnceLock;

use alignsim::demo::with_arm;
use alignsim::synth::arm::Arm;
use alignsim::synth::sim::TraceDigest;
use alignsim::vocab::phase::{self, Phase};
use alignsim::{Demo, Embodiment, Scene, run_demo, vocab::seed};
use rayon::prelude::*;

/// What the tests keep of one demonstration (the full traces of 200 demos would be ~300 MB).
struct Summary {
    seed: u64,
    embodiment: Embodiment,
    success: bool,
    agreement: f64,
    labels: Vec<Phase>,
    /// Per frame: the object is airborne (touches neither table nor distractor).
    airborne: Vec<bool>,
}

fn summarise(demo: &Demo) -> Summary {
    let airborne = demo
        .frame_ticks
        .iter()
        .map(|&t| {
            let tick = &demo.trace.ticks[t];
            !(tick.object_on_table || tick.object_on_distractor)
        })
        .collect();
    Summary {
        seed: demo.episode_seed,
        embodiment: demo.embodiment,
        success: demo.outcome.success,
        agreement: demo.label_agreement(),
        labels: demo.labels.clone(),
        airborne,
    }
}

const SEEDS: u64 = 100;

/// 100 seeds of the default scene per embodiment, simulated once for all tests of this file.
fn default_runs() -> &'static [Summary] {
    static RUNS: OnceLock<Vec<Summary>> = OnceLock::new();
    RUNS.get_or_init(|| {
        let scene = common::load("pick_place");
        let jobs: Vec<(u64, Embodiment)> = (0..SEEDS)
            .flat_map(|e| Embodiment::ALL.map(|emb| (e, emb)))
            .collect();
        jobs.par_iter()
            .map(|&(e, embodiment)| {
                summarise(&run_demo(&scene, seed::episode_seed(2, e), embodiment))
            })
            .collect()
    })
}

fn runs_of(embodiment: Embodiment) -> Vec<&'static Summary> {
    default_runs()
        .iter()
        .filter(|s| s.embodiment == embodiment)
        .collect()
}

#[test]
fn default_scene_succeeds_and_labels_agree_for_both_embodiments() {
    for embodiment in Embodiment::ALL {
        let runs = runs_of(embodiment);
        assert_eq!(runs.len(), SEEDS as usize);
        let successes: Vec<&&Summary> = runs.iter().filter(|s| s.success).collect();
        let success_rate = successes.len() as f64 / runs.len() as f64;
        let failed: Vec<u64> = runs.iter().filter(|s| !s.success).map(|s| s.seed).collect();
        assert!(
            success_rate >= 0.98,
            "{embodiment}: success rate {success_rate}, failed seeds {failed:?}"
        );
        let agreement = successes.iter().map(|s| s.agreement).sum::<f64>() / successes.len() as f64;
        assert!(
            agreement >= 0.97,
            "{embodiment}: label agreement {agreement}"
        );
        println!("{embodiment}: success {success_rate:.2}, agreement {agreement:.4}");
    }
}

#[test]
fn successful_label_sequences_follow_the_phase_grammar() {
    use Phase::*;
    let core = [
        Reaching,
        Grasping,
        Lifting,
        Transporting,
        Placing,
        Releasing,
    ];
    for run in default_runs().iter().filter(|s| s.success) {
        if let Err(error) = phase::check_grammar(&run.labels) {
            panic!(
                "{} seed {}: {error}\n{:?}",
                run.embodiment,
                run.seed,
                phase::segments(&run.labels)
            );
        }
        // Every core phase occurs, first occurrences in pick-and-place order.
        let firsts: Vec<usize> = core
            .iter()
            .map(|p| {
                run.labels.iter().position(|l| l == p).unwrap_or_else(|| {
                    panic!(
                        "{} seed {}: no {p} frame: {:?}",
                        run.embodiment,
                        run.seed,
                        phase::segments(&run.labels)
                    )
                })
            })
            .collect();
        assert!(
            firsts.windows(2).all(|w| w[0] < w[1]),
            "{} seed {}: order {firsts:?}",
            run.embodiment,
            run.seed
        );
        assert_eq!(run.labels.first(), Some(&Nothing));
        assert_eq!(run.labels.last(), Some(&Nothing));
    }
}

#[test]
fn carried_phases_only_happen_off_the_table() {
    for run in default_runs() {
        for (frame, (&label, &airborne)) in run.labels.iter().zip(&run.airborne).enumerate() {
            if matches!(label, Phase::Transporting | Phase::Holding) {
                assert!(
                    airborne,
                    "{} seed {} frame {frame}: {label} while the object is supported",
                    run.embodiment, run.seed
                );
            }
        }
    }
}

#[test]
fn phase_shares_match_rh20t_task_0004() {
    // reference.md section 3, share of frames (%), order: reaching, grasping, lifting, holding,
    // transporting, placing, releasing, nothing.
    let reference = [
        (
            Embodiment::Robot,
            [35.4, 4.8, 3.1, 7.5, 10.3, 3.1, 1.1, 34.7],
        ),
        (
            Embodiment::Human,
            [14.2, 6.9, 3.1, 2.6, 9.3, 7.6, 3.6, 52.9],
        ),
    ];
    for (embodiment, real) in reference {
        let mut counts = [0usize; Phase::COUNT];
        for run in runs_of(embodiment) {
            for (c, n) in counts.iter_mut().zip(phase::histogram(&run.labels)) {
                *c += n;
            }
        }
        let total: usize = counts.iter().sum();
        for phase in Phase::ALL {
            let share = 100.0 * counts[phase.index()] as f64 / total as f64;
            let expected = real[phase.index()];
            assert!(
                (share - expected).abs() <= 3.0,
                "{embodiment} {phase}: {share:.1} % of frames, RH20T has {expected} %"
            );
        }
    }
}

/// The default scene with a nearly frictionless target: 2 * 0.005 * 40 N of friction from the
/// gripper (0.3 N from the hand) cannot carry the lightest box's 0.49 N weight.
fn slippery_scene() -> Scene {
    let mut table = common::tree("pick_place");
    *common::at(&mut table, "target.friction") = toml::Value::from(0.005);
    common::parse(&table).expect("valid scene")
}

#[test]
fn slipping_object_is_never_lifting_or_transporting() {
    let scene = slippery_scene();
    let jobs: Vec<(u64, Embodiment)> = (0..4)
        .flat_map(|e| Embodiment::ALL.map(|emb| (e, emb)))
        .collect();
    let demos: Vec<Demo> = jobs
        .par_iter()
        .map(|&(e, embodiment)| run_demo(&scene, seed::episode_seed(9, e), embodiment))
        .collect();
    for demo in &demos {
        let name = format!("{} seed {}", demo.embodiment, demo.episode_seed);
        assert!(
            !demo.outcome.success,
            "{name}: a dropped object is not a success"
        );
        // While it rests on the table, nothing is labelled as carrying it.
        for (frame, &tick) in demo.frame_ticks.iter().enumerate() {
            let on_table = demo.trace.ticks[tick].object_on_table;
            let label = demo.labels[frame];
            assert!(
                !(on_table
                    && matches!(label, Phase::Lifting | Phase::Transporting | Phase::Holding)),
                "{name} frame {frame}: {label} while the object rests on the table: {:?}",
                phase::segments(&demo.labels)
            );
        }
        let rest_z = demo.trace.context.object_rest_center_z_m;
        let highest = demo
            .trace
            .ticks
            .iter()
            .map(|t| t.object_position_m[2])
            .fold(f64::MIN, f64::max);
        if highest < rest_z + 0.002 {
            let carried = demo
                .labels
                .iter()
                .filter(|l| matches!(l, Phase::Lifting | Phase::Transporting | Phase::Holding))
                .count();
            assert_eq!(carried, 0, "{name}: {:?}", phase::segments(&demo.labels));
        }
        // The attempt itself is labelled: the digits closed on the object.
        assert!(
            demo.labels.contains(&Phase::Grasping),
            "{:?}",
            phase::segments(&demo.labels)
        );
        assert!(
            !demo.labels.contains(&Phase::Releasing),
            "{name}: nothing was lifted, nothing is released: {:?}",
            phase::segments(&demo.labels)
        );
        // The script meant to lift: the labeller disagrees with it exactly there.
        assert!(demo.intended().contains(&Phase::Lifting));
    }
}

#[test]
fn grasp_holds_a_light_box_with_under_a_millimetre_of_slip() {
    // Known from trying it here: friction 0.3 holds a 0.1 kg, 4 cm box with < 1 mm slip.
    let mut table = common::tree("pick_place");
    *common::at(&mut table, "target.friction") = toml::Value::from(0.3);
    *common::at(&mut table, "target.mass_kg") = toml::Value::from(0.1);
    for i in 0..3 {
        *common::at(&mut table, &format!("target.size_m.{i}")) = toml::Value::from(0.04);
    }
    let scene = common::parse(&table).unwrap();
    let demo = run_demo(&scene, seed::episode_seed(4, 0), Embodiment::Robot);
    assert!(demo.outcome.success);
    // Object height relative to the TCP while it is carried (held, off the table).
    let offsets: Vec<f64> = demo
        .trace
        .ticks
        .iter()
        .filter(|t| t.digit_touch[0] && t.digit_touch[1] && !t.object_on_table)
        .map(|t| t.object_position_m[2] - t.effector_position_m[2])
        .collect();
    assert!(offsets.len() > 1000, "carried for {} ticks", offsets.len());
    let spread = offsets.iter().cloned().fold(f64::MIN, f64::max)
        - offsets.iter().cloned().fold(f64::MAX, f64::min);
    assert!(spread < 0.001, "object slipped {spread} m in the grasp");
}

fn digests(scene: &Scene, threads: usize) -> Vec<TraceDigest> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let jobs: Vec<(u64, Embodiment)> = (0..3)
        .flat_map(|e| Embodiment::ALL.map(|emb| (e, emb)))
        .collect();
    pool.install(|| {
        jobs.par_iter()
            .map(|&(e, embodiment)| {
                run_demo(scene, seed::episode_seed(5, e), embodiment)
                    .trace
                    .digest()
            })
            .collect()
    })
}

#[test]
fn same_scene_and_seed_give_identical_traces_across_runs_and_thread_counts() {
    let scene = common::load("clutter");
    let first = digests(&scene, 1);
    let again = digests(&scene, 1);
    let parallel = digests(&scene, 2);
    for (i, ((a, b), c)) in first.iter().zip(&again).zip(&parallel).enumerate() {
        // Per-part comparison first, so a failure names the subsystem that diverged.
        for (part, x, y, z) in [
            ("effector", &a.effector, &b.effector, &c.effector),
            ("digits", &a.digits, &b.digits, &c.digits),
            ("object", &a.object, &b.object, &c.object),
            ("contacts", &a.contacts, &b.contacts, &c.contacts),
        ] {
            assert_eq!(x, y, "demo {i}: {part} digest differs between two runs");
            assert_eq!(
                x, z,
                "demo {i}: {part} digest differs between 1 and 2 threads"
            );
        }
        assert_eq!(a.total, c.total);
    }
    // Different seeds really differ.
    assert_ne!(first[0].total, first[2].total);
    // Robot and human of one seed share the layout but not the trace.
    assert_ne!(first[0].total, first[1].total);
}

#[test]
fn robot_and_human_of_one_seed_share_the_layout() {
    let scene = common::load("clutter");
    let robot = run_demo(&scene, 77, Embodiment::Robot);
    let human = run_demo(&scene, 77, Embodiment::Human);
    assert_eq!(robot.layout, human.layout);
    assert!(
        human.plan.duration_s() < robot.plan.duration_s(),
        "human demos are faster"
    );
}

#[test]
fn tiny_scene_is_short() {
    let scene = common::load("tiny");
    for embodiment in Embodiment::ALL {
        let demo = run_demo(&scene, seed::episode_seed(1, 0), embodiment);
        assert!(demo.outcome.success, "{embodiment}: {:?}", demo.outcome);
        // Under 5 s of simulated time: a few hundred milliseconds of work at tens of thousands
        // of steps per second.
        assert!(
            demo.plan.duration_s() < 5.0,
            "{embodiment}: {} s",
            demo.plan.duration_s()
        );
        assert!(
            demo.frame_count() >= 20,
            "enough frames to label every phase"
        );
    }
}

#[test]
fn clutter_scene_picks_among_distractors() {
    let scene = common::load("clutter");
    let jobs: Vec<(u64, Embodiment)> = (0..6)
        .flat_map(|e| Embodiment::ALL.map(|emb| (e, emb)))
        .collect();
    let demos: Vec<(usize, bool, f64)> = jobs
        .par_iter()
        .map(|&(e, embodiment)| {
            let demo = run_demo(&scene, seed::episode_seed(3, e), embodiment);
            (
                demo.layout.distractors.len(),
                demo.outcome.success,
                demo.label_agreement(),
            )
        })
        .collect();
    assert!(
        demos.iter().all(|d| d.0 >= 2),
        "distractors placed: {demos:?}"
    );
    assert!(demos.iter().filter(|d| d.1).count() >= 11, "{demos:?}");
    assert!(
        demos.iter().filter(|d| d.1).all(|d| d.2 >= 0.95),
        "{demos:?}"
    );
}

#[test]
fn every_accepted_target_shape_is_picked_and_placed_by_both_embodiments() {
    // (name, scene, whether it has an arm: the default scene's variants do).
    let shapes = [
        (
            "cylinder",
            common::round_target("cylinder", [0.02, 0.03], Some([0.04, 0.07])),
            true,
        ),
        (
            "sphere",
            common::round_target("sphere", [0.02, 0.03], None),
            true,
        ),
        // A bottle, grasped below its top (and a can, a cup and a box around it).
        ("tall cylinder", common::load("everyday"), true),
    ];
    for (name, scene, has_arm) in &shapes {
        // Where the scene has an arm, a robot demonstration succeeds only if the arm also
        // reaches every frame's TCP, as `simulate` counts it.
        let arm = Arm::for_scene(scene).unwrap();
        assert_eq!(arm.is_some(), *has_arm, "{name}");
        let jobs: Vec<(u64, Embodiment)> = (0..100)
            .flat_map(|e| Embodiment::ALL.map(|emb| (e, emb)))
            .collect();
        let runs: Vec<(Embodiment, bool, f64)> = jobs
            .par_iter()
            .map(|&(e, embodiment)| {
                let mut demo = run_demo(scene, seed::episode_seed(4, e), embodiment);
                if let Some(arm) = &arm {
                    demo = with_arm(demo, arm).unwrap();
                }
                (embodiment, demo.outcome.success, demo.label_agreement())
            })
            .collect();
        for embodiment in Embodiment::ALL {
            let mine: Vec<_> = runs.iter().filter(|r| r.0 == embodiment).collect();
            let rate = mine.iter().filter(|r| r.1).count() as f64 / mine.len() as f64;
            println!("{name}, {embodiment}: success {rate:.3}");
            // Issue 11: 95 % of every shape over 100 seeds. Before the hand's compliant
            // release, it pushed about one ball in eight out of the place region.
            assert!(rate >= 0.95, "{name}, {embodiment}: success {rate}");
            let ok: Vec<f64> = mine.iter().filter(|r| r.1).map(|r| r.2).collect();
            let agreement = ok.iter().sum::<f64>() / ok.len() as f64;
            assert!(
                agreement >= 0.97,
                "{name}, {embodiment}: mean label agreement {agreement}"
            );
        }
    }
}
