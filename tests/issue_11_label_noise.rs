//! Issue 11, item 5: the labeller under realistic signals. Independent Gaussian noise at every
//! physics tick on the effector's and the object's positions and on the aperture; agreement
//! of the labels with script intent, per tick, on the default scene.

use alignsim::label::TickNoise;
use alignsim::scene::{Embodiment, Scene};
use alignsim::vocab::phase::Phase;

const EPISODES: u64 = 8;

fn agreement(scene: &Scene, embodiment: Embodiment, position_mm: f64, aperture_mm: f64) -> f64 {
    let noise = TickNoise {
        position_sd_m: position_mm * 1e-3,
        aperture_sd_m: aperture_mm * 1e-3,
    };
    let (agreement, confusion) =
        alignsim::demo::tick_noise_agreement(scene, embodiment, EPISODES, 0, &noise);
    println!("{embodiment}: position {position_mm} mm, aperture {aperture_mm} mm: {agreement:.4}");
    for (phase, row) in Phase::ALL.iter().zip(&confusion) {
        println!("  {phase:>12}: {row:?}");
    }
    agreement
}

#[test]
fn labels_follow_intent_under_per_tick_position_and_aperture_noise() {
    let scene = Scene::load(std::path::Path::new("scenes/pick_place.toml")).unwrap();
    for embodiment in [Embodiment::Robot, Embodiment::Human] {
        // Noise-free signals (the hand's tremor included, with variation on by default).
        let clean = agreement(&scene, embodiment, 0.0, 0.0);
        assert!(clean >= 0.97, "{embodiment}: noise-free agreement {clean}");
        // Before the labeller measured its noise, 0.2 mm of position noise took the robot's
        // agreement to 0.30 and 0.5 mm of aperture noise to 0.79.
        let light = agreement(&scene, embodiment, 0.2, 0.0);
        assert!(
            light >= 0.93,
            "{embodiment}: 0.2 mm position noise: {light}"
        );
        let aperture = agreement(&scene, embodiment, 0.0, 0.5);
        assert!(
            aperture >= 0.97,
            "{embodiment}: 0.5 mm aperture noise: {aperture}"
        );
        // The level. Before motion boundaries were placed by a rest-then-departure
        // fit, the hand's scored 0.890 here (its reach was found a quarter second early).
        let heavy = agreement(&scene, embodiment, 2.0, 0.5);
        let floor = 0.93;
        assert!(heavy >= floor, "{embodiment}: 2 mm / 0.5 mm noise: {heavy}");
    }
}
