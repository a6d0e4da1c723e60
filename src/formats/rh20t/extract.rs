//! `rh20t extract`: the raw release (`color.mp4`, two-plane `depth.mp4`, `timestamps.npy`) to
//! the extracted layout RH20T's own tools produce (`color/<ts>.jpg`, `depth/<ts>.png` 16-bit),
//! every other file copied. Each scene is written to a partial folder renamed when complete,
//! so an interrupted run leaves no half scene and a rerun skips finished ones.

use std::path::{Path, PathBuf};

use super::labels::{Problem, Rh20tError};
use super::reader::discover;
use crate::formats::episode::layout::{self, PARTIAL_PREFIX};
use crate::formats::episode::{Episode, FrameSource, OpenOptions};
use crate::formats::video;

/// What an extraction did.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct ExtractSummary {
    /// Scenes written now.
    pub scenes: usize,
    /// Scenes already present in the output (left alone).
    pub skipped: usize,
    pub color_frames: usize,
    pub depth_frames: usize,
    pub problems: Vec<Problem>,
}

/// Progress of an extraction: scene index, count, folder.
pub type ExtractProgress<'a> = &'a mut dyn FnMut(usize, usize, &str);

fn io(path: &Path, source: std::io::Error) -> Rh20tError {
    Rh20tError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Copies a tree, leaving out files named in `skip` (at any depth).
fn copy_tree(from: &Path, to: &Path, skip: &[&str]) -> Result<(), Rh20tError> {
    std::fs::create_dir_all(to).map_err(|e| io(to, e))?;
    for entry in std::fs::read_dir(from).map_err(|e| io(from, e))? {
        let entry = entry.map_err(|e| io(from, e))?;
        let path = entry.path();
        let name = entry.file_name();
        if skip.iter().any(|s| name == *s) {
            continue;
        }
        let target = to.join(&name);
        if path.is_dir() {
            copy_tree(&path, &target, skip)?;
        } else {
            std::fs::copy(&path, &target).map_err(|e| io(&path, e))?;
        }
    }
    Ok(())
}

fn video_error(e: video::VideoError) -> Rh20tError {
    match e {
        video::VideoError::Io { path, source } => Rh20tError::Io { path, source },
        video::VideoError::Format { path, message } => Rh20tError::Parse {
            path,
            line: 0,
            message,
        },
    }
}

/// Decodes `video` into `dir/<timestamp>.<ext>`, frame k named by `timestamps[k]` (frames
/// beyond the list are dropped, as the reader does); returns the frames written.
fn write_frames(
    video: &Path,
    rgb: bool,
    timestamps: &[u64],
    dir: &Path,
    ext: &str,
    encode: impl Fn(&video::DecodedFrame) -> Result<Vec<u8>, String>,
) -> Result<usize, Rh20tError> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let decoded = video::decode_each(video, rgb, |k, frame| {
        let Some(ts) = timestamps.get(k) else {
            return Ok(());
        };
        let bytes = encode(&frame).map_err(|message| video::VideoError::Format {
            path: video.display().to_string(),
            message,
        })?;
        let path = dir.join(format!("{ts}.{ext}"));
        std::fs::write(&path, bytes).map_err(|source| video::VideoError::Io {
            path: path.display().to_string(),
            source,
        })
    })
    .map_err(video_error)?;
    Ok(decoded.min(timestamps.len()))
}

/// Extracts every scene under `root` (see [`discover`]) into `out`, mirroring its folders;
/// calibration folders are copied beside the scenes.
pub fn extract(
    root: &Path,
    depth_root: Option<&Path>,
    out: &Path,
    progress: ExtractProgress<'_>,
) -> Result<ExtractSummary, Rh20tError> {
    let entries = discover(root, depth_root)?;
    let mut summary = ExtractSummary::default();
    for (i, entry) in entries.iter().enumerate() {
        progress(i, entries.len(), &entry.folder);
        let rel: PathBuf = match entry.dir.strip_prefix(root) {
            Ok(rel) if !rel.as_os_str().is_empty() => rel.to_path_buf(),
            _ => PathBuf::from(&entry.folder),
        };
        let target = out.join(&rel);
        let parent = target.parent().unwrap_or(out).to_path_buf();
        // The configuration's calib folder, once.
        let calib_from = entry.dir.parent().map(|p| p.join(layout::CALIB_DIR));
        if let Some(calib_from) = calib_from.filter(|c| c.is_dir()) {
            let calib_to = parent.join(layout::CALIB_DIR);
            if !calib_to.exists() {
                let partial = parent.join(format!("{PARTIAL_PREFIX}{}", layout::CALIB_DIR));
                let _ = std::fs::remove_dir_all(&partial);
                copy_tree(&calib_from, &partial, &[])?;
                std::fs::rename(&partial, &calib_to).map_err(|e| io(&calib_to, e))?;
            }
        }
        if target.exists() {
            summary.skipped += 1;
            continue;
        }
        let episode = Episode::open_with(
            &entry.dir,
            &OpenOptions {
                depth_dir: entry.depth_dir.clone().filter(|d| d.is_dir()),
                lenient: true,
            },
        )
        .map_err(|e| Rh20tError::Parse {
            path: entry.dir.display().to_string(),
            line: 0,
            message: e.to_string(),
        })?;
        let partial = parent.join(format!("{PARTIAL_PREFIX}{}", entry.folder));
        let _ = std::fs::remove_dir_all(&partial);
        copy_tree(
            &entry.dir,
            &partial,
            &[layout::COLOR_VIDEO_FILE, layout::DEPTH_VIDEO_FILE],
        )?;
        for stream in &episode.cameras {
            let cam_dir = partial.join(layout::camera_dir(&stream.serial));
            match &stream.source {
                FrameSource::Extracted => {
                    // Depth from a separate tree joins its colour frames here.
                    if let Some(depth_dir) = &entry.depth_dir {
                        let from = depth_dir
                            .join(layout::camera_dir(&stream.serial))
                            .join("depth");
                        if from.is_dir() && !cam_dir.join("depth").exists() {
                            copy_tree(&from, &cam_dir.join("depth"), &[])?;
                            summary.depth_frames += stream.depth.len();
                        }
                    }
                }
                FrameSource::Video { color, depth } => {
                    let stamps = |list: &[(u64, PathBuf)]| -> Vec<u64> {
                        list.iter().map(|(t, _)| *t).collect()
                    };
                    summary.color_frames += write_frames(
                        color,
                        true,
                        &stamps(&stream.color),
                        &cam_dir.join("color"),
                        "jpg",
                        |frame| {
                            crate::vocab::rgbd::color_jpeg(
                                &frame.rgb,
                                frame.width,
                                frame.height,
                                crate::formats::episode::write::JPEG_QUALITY,
                            )
                        },
                    )?;
                    if let Some(depth) = depth {
                        summary.depth_frames += write_frames(
                            depth,
                            false,
                            &stamps(&stream.depth),
                            &cam_dir.join("depth"),
                            "png",
                            |frame| {
                                let half = frame.height / 2;
                                let units =
                                    video::depth_from_planes(&frame.luma, frame.width, half);
                                crate::vocab::rgbd::depth_png(&units, frame.width, half)
                                    .map_err(|e| e.to_string())
                            },
                        )?;
                    }
                }
            }
        }
        summary.problems.extend(episode.problems);
        std::fs::rename(&partial, &target).map_err(|e| io(&target, e))?;
        summary.scenes += 1;
    }
    progress(entries.len(), entries.len(), "");
    Ok(summary)
}
