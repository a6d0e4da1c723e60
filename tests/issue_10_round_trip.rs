//! Issue 10: our export, read back by the RH20T reader, gives the same frames, labels, TCP,
//! gripper and calibration as the episode reader, and no problem beyond what alignsim's layout
//! lacks by design.
#![cfg(feature = "render")]

mod common;

use alignsim::episode::manifest::sha256_hex;
use alignsim::episode::{Dataset as Episodes, Decode, ImageFormat};
use alignsim::generate::{self, GenerateOptions};
use alignsim::rh20t::{Dataset, ReadOptions};
use alignsim::{Embodiment, FrameSampling};
use common::temp_dir;

#[test]
fn the_rh20t_reader_reads_our_export_as_the_episode_reader_does() {
    let scene = common::load("tiny");
    let out = temp_dir("rh20t-roundtrip");
    let text = std::fs::read(common::scene_path(&scene.name)).unwrap();
    let options = GenerateOptions {
        scene_file: format!("scenes/{}.toml", scene.name),
        scene_sha256: sha256_hex(&text),
        scene,
        episodes: 2,
        seed: 11,
        embodiments: Embodiment::ALL.to_vec(),
        workers: 2,
        shard: None,
        resume: false,
        image_format: ImageFormat::Jpg,
        sampling: FrameSampling::default(),
        retry_failed: false,
    };
    generate::generate(&out, &options, &|_| {}).unwrap();
    let episodes = Episodes::open(&out).unwrap();
    let dataset = Dataset::open(&out, &ReadOptions::default()).unwrap();
    assert_eq!(dataset.scenes.len(), 4);
    assert_eq!(dataset.pairs().len(), 2);
    assert!(dataset.problems.is_empty(), "{:#?}", dataset.problems);
    for scene in &dataset.scenes {
        let reference = episodes.open_episode(&scene.entry.folder).unwrap();
        let read = &scene.episode;
        assert_eq!(read.labels, reference.labels);
        assert_eq!(read.cameras.len(), reference.cameras.len());
        for (c, (a, b)) in read.cameras.iter().zip(&reference.cameras).enumerate() {
            assert_eq!(a.serial, b.serial);
            assert_eq!(a.intrinsics, b.intrinsics);
            assert_eq!(a.world_to_camera, b.world_to_camera);
            assert!(a.intrinsics.is_some() && a.world_to_camera.is_some());
            assert_eq!(a.color, b.color);
            assert!(a.joins.iter().all(|j| j.depth.is_some() && j.tcp.is_some()));
            for k in 0..a.color.len() {
                let x = read.decode(c, k, Decode::Both).unwrap();
                let y = reference.decode(c, k, Decode::Both).unwrap();
                assert_eq!(x, y, "{} camera {c} frame {k}", scene.entry.folder);
                assert!(x.label.is_some());
                assert_eq!(x.gripper_width_m.is_some(), !scene.entry.name.human);
            }
        }
    }
    // Our export's TCP (per camera) goes back into the table frame through the extrinsics:
    // what the proprioception labeller reads is the simulated TCP and aperture.
    for scene in dataset.scenes.iter().filter(|s| !s.entry.name.human) {
        let samples = alignsim::rh20t::proprio::frame_samples(&scene.episode, 0).unwrap();
        let (trace, frame_ticks) = scene.episode.trace().unwrap();
        assert_eq!(samples.len(), frame_ticks.len());
        for ((_, sample), &tick) in samples.iter().zip(&frame_ticks) {
            let record = &trace.ticks[tick];
            for a in 0..3 {
                let error = (sample.tcp_m[a] - record.effector_position_m[a]).abs();
                assert!(error < 1e-5, "axis {a}: {error} m");
            }
            assert!((sample.gripper_width_m - record.aperture_m).abs() < 1e-9);
        }
    }
    // The wrist wrench: zero before the grasp, the object's weight straight down while it is
    // held still in the air, the same force rotated into each camera's axes.
    for scene in dataset.scenes.iter().filter(|s| !s.entry.name.human) {
        let episode = &scene.episode;
        let mass = episode.metadata["alignsim"]["layout"]["target"]["mass_kg"]
            .as_f64()
            .unwrap();
        let read = |file: &str| {
            alignsim::npy::read(&std::fs::read(episode.dir.join(file)).unwrap()).unwrap()
        };
        let base = read("transformed/force_torque_base.npy");
        let cams = read("transformed/force_torque.npy");
        let serial = &episode.cameras[0].serial;
        let rows = |v: &alignsim::npy::Value, s: &str| -> Vec<(u64, Vec<f64>)> {
            v.get(s)
                .unwrap()
                .as_list()
                .unwrap()
                .iter()
                .map(|r| {
                    let z = r
                        .get("zeroed")
                        .unwrap()
                        .as_array()
                        .unwrap()
                        .data
                        .to_f64()
                        .unwrap();
                    (r.get("timestamp").unwrap().as_i64().unwrap() as u64, z)
                })
                .collect()
        };
        let (base, cam) = (rows(&base, serial), rows(&cams, serial));
        assert_eq!(base.len(), episode.cameras[0].color.len());
        let r = episode.cameras[0].world_to_camera.unwrap().rotation;
        let weight = mass * alignsim::sim::trace::GRAVITY_MPS2;
        let mut carried = Vec::new();
        for ((ts, f), (_, g)) in base.iter().zip(&cam) {
            let rotated = r * nalgebra::Vector3::new(f[0], f[1], f[2]);
            assert!((rotated - nalgebra::Vector3::new(g[0], g[1], g[2])).norm() < 1e-9);
            match episode.label_at(*ts) {
                Some(alignsim::Phase::Reaching | alignsim::Phase::Nothing) => {
                    assert!(f.iter().all(|x| *x == 0.0), "{f:?} before the grasp")
                }
                Some(alignsim::Phase::Holding) => {
                    assert!((f[2] + weight).abs() < 0.05 * weight, "{f:?} vs {weight} N");
                }
                _ => {}
            }
            if f[2] != 0.0 {
                carried.push(f.clone());
            }
        }
        // The object leaves the table and lands at rest: over the carry its acceleration
        // averages out and the mean force is its weight, straight down.
        assert!(carried.len() >= 5, "{} carried frames", carried.len());
        let mean = |k: usize| carried.iter().map(|f| f[k]).sum::<f64>() / carried.len() as f64;
        assert!(
            (mean(2) + weight).abs() < 0.1 * weight,
            "mean {} vs -{weight} N",
            mean(2)
        );
        assert!(mean(0).hypot(mean(1)) < 0.1 * weight);
    }
    std::fs::remove_dir_all(&out).ok();
}
