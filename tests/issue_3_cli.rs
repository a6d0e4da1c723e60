//! Issue 3: `alignsim render` writes the contract files; without a Vulkan driver it fails with
//! advice and writes nothing.
#![cfg(feature = "render")]

use crate::common;

use common::{alignsim, temp_dir};

#[test]
fn render_writes_colour_depth_and_camera_files() {
    let out = temp_dir("render");
    let status = alignsim()
        .args([
            "render",
            "--scene",
            "scenes/tiny.toml",
            "--seed",
            "3",
            "--embodiment",
            "human",
            "--out",
        ])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    for camera in ["104122061850", "036422060215"] {
        let color = image::open(out.join(format!("{camera}_color.png"))).unwrap();
        assert_eq!(color.color(), image::ColorType::Rgb8);
        assert_eq!((color.width(), color.height()), (96, 54));
        let depth = image::open(out.join(format!("{camera}_depth.png"))).unwrap();
        assert_eq!(depth.color(), image::ColorType::L16);
        let depth = depth.to_luma16();
        // Overhead camera ~1 m above the table: the centre pixel is table or object, 0.9-1.0 m.
        if camera == "104122061850" {
            let centre = depth.get_pixel(48, 27)[0];
            assert!((900..=1000).contains(&centre), "centre depth {centre} mm");
        }
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join(format!("{camera}.json"))).unwrap())
                .unwrap();
        for key in ["width", "height", "fx", "fy", "cx", "cy", "world_to_camera"] {
            assert!(json.get(key).is_some(), "{camera}.json lacks {key}");
        }
        let rows = json["world_to_camera"].as_array().unwrap();
        assert_eq!(rows.len(), 4);
        assert_eq!(rows[3], serde_json::json!([0.0, 0.0, 0.0, 1.0]));
        assert_eq!(
            json["phase"], "grasping",
            "default frame is the first Grasping frame"
        );
    }
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn missing_vulkan_driver_is_explained_and_nothing_is_written() {
    let out = temp_dir("novulkan");
    let output = alignsim()
        .args(["render", "--scene", "scenes/tiny.toml", "--out"])
        .arg(&out)
        .env("VK_ICD_FILENAMES", "/nonexistent/icd.json")
        .env("VK_DRIVER_FILES", "/nonexistent/icd.json")
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("mesa-vulkan-drivers") && stderr.contains("tools/setup.sh"),
        "{stderr}"
    );
    assert!(!out.exists(), "nothing written without a renderer");
}

#[test]
fn frame_out_of_range_names_the_limit() {
    let out = temp_dir("badframe");
    let output = alignsim()
        .args([
            "render",
            "--scene",
            "scenes/tiny.toml",
            "--frame",
            "100000",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("--frame 100000") && stderr.contains("frames"),
        "{stderr}"
    );
}
