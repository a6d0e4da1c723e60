//! Issue 2: every shipped scene validates; each kind of impossible scene is rejected with an
//! error that names the field (and the value), never a panic.

use crate::common;

use common::{at, parse, tree};
use toml::Value;

/// Applies `edit` to the default scene and returns the error text, asserting it names `field`.
fn rejected(edit: impl FnOnce(&mut toml::Table), field: &str) -> String {
    let mut table = tree("pick_place");
    edit(&mut table);
    let error = parse(&table).expect_err("the edited scene must be rejected");
    let text = error.to_string();
    assert!(text.contains(field), "error should name `{field}`:\n{text}");
    text
}

#[test]
fn shipped_scenes_validate() {
    for name in [
        "pick_place",
        "pick_place_floating",
        "tiny",
        "clutter",
        "everyday",
    ] {
        let scene = common::load(name);
        assert_eq!(scene.name, name);
        assert!(scene.cameras.len() >= 2);
        assert_eq!(scene.physics_rate_hz, 240.0);
    }
    let default = common::load("pick_place");
    let overhead = &default.cameras[0];
    // reference.md: RH20T camera 104122061850 at 640x360.
    assert_eq!((overhead.width, overhead.height), (640, 360));
    assert_eq!(
        (overhead.fx, overhead.fy, overhead.cx, overhead.cy),
        (454.24841, 453.82758, 320.31549, 175.66505)
    );
    let eye = overhead.eye_m.unwrap();
    let from_centre =
        (eye[0].powi(2) + eye[1].powi(2) + (eye[2] - default.table.height_m).powi(2)).sqrt();
    assert!(
        (from_centre - 1.0).abs() < 0.05,
        "overhead camera about 1 m from the table's centre, not {from_centre} m"
    );
    // The floating scene is the default before the arm: the README's figures measured on it
    // hold for the default's physics, labels and timing only while nothing else differs.
    let (mut now, mut before) = (tree("pick_place"), tree("pick_place_floating"));
    for key in ["name", "cameras", "robot"] {
        now.remove(key);
        before.remove(key);
    }
    assert_eq!(
        now, before,
        "pick_place and pick_place_floating differ beyond cameras and arm"
    );
    // The default's variants see it and move in it as the default does: a model trained on
    // the default meets new objects there, not a new viewpoint or another robot (issue 8's
    // cross-scene figure).
    let default_tree = tree("pick_place");
    for name in ["clutter", "everyday"] {
        let variant = tree(name);
        for key in ["cameras", "robot", "frame_rate_hz"] {
            assert_eq!(
                variant.get(key),
                default_tree.get(key),
                "{name}'s {key} differ from the default's"
            );
        }
    }
    let tiny = common::load("tiny");
    assert!(
        tiny.cameras
            .iter()
            .all(|c| c.width <= 128 && c.height <= 72)
    );
}

#[test]
fn negative_size_names_the_field() {
    let text = rejected(
        |t| *at(t, "target.size_m.0") = Value::from(-0.04),
        "target.size_m[0].min",
    );
    assert!(text.contains("-0.04"), "{text}");
    rejected(
        |t| *at(t, "table.size_m.1") = Value::from(-1.0),
        "table.size_m[1]",
    );
}

#[test]
fn object_wider_than_the_opening_is_rejected() {
    let wide = || Value::Array(vec![Value::from(0.09), Value::from(0.1)]);
    let text = rejected(
        |t| {
            *at(t, "target.size_m.0") = wide();
            *at(t, "target.size_m.1") = wide();
        },
        "target.size_m",
    );
    assert!(text.contains("gripper.max_opening_m"), "{text}");
    // Wide along x only: the grasp takes the narrower side, so a box 0.1 x 0.04 still fits.
    let mut table = tree("pick_place");
    *at(&mut table, "target.size_m.0") = Value::Array(vec![Value::from(0.09), Value::from(0.1)]);
    *at(&mut table, "target.size_m.1") = Value::from(0.04);
    // Its footprint must still fit the spawn and place regions on the table.
    assert!(
        parse(&table).is_ok(),
        "{:?}",
        parse(&table).err().map(|e| e.to_string())
    );
}

#[test]
fn place_region_off_the_table_is_rejected() {
    let text = rejected(
        |t| *at(t, "place.center_m.0") = Value::from(0.7),
        "place.center_m[0]",
    );
    assert!(text.contains("0.7"), "{text}");
}

#[test]
fn camera_inside_the_table_is_rejected() {
    rejected(
        |t| {
            *at(t, "cameras.0.eye_m") =
                Value::Array(vec![Value::from(0.1), Value::from(0.1), Value::from(0.74)]);
        },
        "cameras[0].eye_m",
    );
}

#[test]
fn unknown_and_missing_fields_are_named() {
    let text = rejected(
        |t| {
            at(t, "gripper")
                .as_table_mut()
                .unwrap()
                .insert("finger_colour".into(), Value::from(1.0));
        },
        "finger_colour",
    );
    assert!(text.contains("unknown field"), "{text}");
    let text = rejected(
        |t| {
            at(t, "table").as_table_mut().unwrap().remove("height_m");
        },
        "height_m",
    );
    assert!(text.contains("missing field"), "{text}");
}

#[test]
fn more_impossible_scenes() {
    rejected(
        |t| *at(t, "physics_rate_hz") = Value::from(245.0),
        "physics_rate_hz",
    );
    rejected(
        |t| *at(t, "timing.human.holding_s.min_s") = Value::from(0.1),
        "timing.human.holding_s.min_s",
    );
    rejected(
        |t| *at(t, "timing.robot.grasping_s.median_s") = Value::from(10.0),
        "timing.robot.grasping_s.median_s",
    );
    rejected(
        |t| *at(t, "timing.robot.pause_probability") = Value::from(1.5),
        "timing.robot.pause_probability",
    );
    rejected(
        |t| *at(t, "target.mass_kg") = Value::from(0.0),
        "target.mass_kg",
    );
    rejected(
        |t| *at(t, "motion.home_m.2") = Value::from(0.8),
        "motion.home_m[2]",
    );
    rejected(
        |t| *at(t, "cameras.1.look_at_m") = at(t, "cameras.1.eye_m").clone(),
        "cameras[1].look_at_m",
    );
    // A tall target is grasped below its top, but the open digits must clear it on the way in.
    let text = rejected(
        |t| {
            let target = at(t, "target").as_table_mut().unwrap();
            target.remove("size_m");
            target.insert("shape".into(), Value::from("cylinder"));
            target.insert("radius_m".into(), Value::from(0.03));
            target.insert("height_m".into(), Value::from(0.22));
        },
        "motion.approach_height_m",
    );
    assert!(text.contains("clear"), "{text}");
    // The in-hand camera's mount must be rigid, and a camera has one pose.
    rejected(
        |t| *at(t, "cameras.2.tcp_to_camera.0.0") = Value::from(2.0),
        "cameras[2].tcp_to_camera",
    );
    let text = rejected(
        |t| {
            let pose = at(t, "cameras.0.eye_m").clone();
            at(t, "cameras.2")
                .as_table_mut()
                .unwrap()
                .insert("eye_m".into(), pose);
        },
        "cameras[2]",
    );
    assert!(
        text.contains("tcp_to_camera"),
        "names the ways to give a pose: {text}"
    );
    rejected(|t| *at(t, "place.center_m.0") = Value::from(-0.15), "place");
    rejected(
        |t| {
            at(t, "target")
                .as_table_mut()
                .unwrap()
                .insert("radius_m".into(), Value::from(0.02));
        },
        "target.radius_m",
    );
    rejected(
        |t| *at(t, "target.shape") = Value::from("cylinder"),
        "target.radius_m",
    );
    let text = rejected(|t| *at(t, "target.shape") = Value::from("cone"), "cone");
    assert!(text.contains("box"), "lists the allowed shapes: {text}");
}

#[test]
fn all_problems_are_reported_at_once() {
    let mut table = tree("pick_place");
    *at(&mut table, "table.friction") = Value::from(-0.1);
    *at(&mut table, "gripper.grip_force_n") = Value::from(0.0);
    let error = parse(&table).unwrap_err();
    let fields: Vec<&str> = error
        .validation_errors()
        .iter()
        .map(|e| e.field.as_str())
        .collect();
    assert!(
        fields.contains(&"table.friction") && fields.contains(&"gripper.grip_force_n"),
        "{fields:?}"
    );
}

#[test]
fn world_to_camera_pose_is_accepted_and_checked() {
    let mut table = tree("pick_place");
    let camera = at(&mut table, "cameras.0").as_table_mut().unwrap();
    camera.remove("eye_m");
    camera.remove("look_at_m");
    camera.remove("up");
    // Looking straight down from 1.75 m: camera x = world x, camera y = -world y,
    // camera z = -world z; t = -R * eye.
    let rows = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0, 1.75],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let matrix = Value::Array(
        rows.iter()
            .map(|r| Value::Array(r.iter().map(|&v| Value::from(v)).collect()))
            .collect(),
    );
    camera.insert("world_to_camera".into(), matrix.clone());
    assert!(
        parse(&table).is_ok(),
        "{:?}",
        parse(&table).err().map(|e| e.to_string())
    );
    // A scaled "rotation" is not rigid.
    let mut bad = rows;
    bad[0][0] = 2.0;
    let camera = at(&mut table, "cameras.0").as_table_mut().unwrap();
    camera.insert(
        "world_to_camera".into(),
        Value::Array(
            bad.iter()
                .map(|r| Value::Array(r.iter().map(|&v| Value::from(v)).collect()))
                .collect(),
        ),
    );
    let text = parse(&table).unwrap_err().to_string();
    assert!(text.contains("cameras[0].world_to_camera"), "{text}");
    // Camera inside the table via the matrix: centre at z = 0.74.
    let mut inside = rows;
    inside[2][3] = 0.74;
    let camera = at(&mut table, "cameras.0").as_table_mut().unwrap();
    camera.insert(
        "world_to_camera".into(),
        Value::Array(
            inside
                .iter()
                .map(|r| Value::Array(r.iter().map(|&v| Value::from(v)).collect()))
                .collect(),
        ),
    );
    let text = parse(&table).unwrap_err().to_string();
    assert!(text.contains("outside the table"), "{text}");
}

#[test]
fn unreadable_and_malformed_files_name_the_file() {
    let missing = std::path::Path::new("/nonexistent/scene.toml");
    let text = alignsim::Scene::load(missing).unwrap_err().to_string();
    assert!(text.contains("/nonexistent/scene.toml"), "{text}");
    let dir = std::env::temp_dir().join(format!("alignsim-scene-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "name = \"x\"\nframe_rate_hz = [").unwrap();
    let text = alignsim::Scene::load(&bad).unwrap_err().to_string();
    assert!(text.contains("bad.toml") && text.contains("line"), "{text}");
    std::fs::remove_dir_all(&dir).ok();
}
