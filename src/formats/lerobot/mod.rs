//! LeRobot dataset export, format v3.0 (lerobot 0.6.x): `alignsim export lerobot`.
//!
//! ```text
//! LRDIR/meta/info.json                       codebase_version, fps, features, totals, paths
//!      meta/stats.json                       per feature min/max/mean/std/count/q01..q99
//!      meta/tasks.parquet                    task_index + task (the pandas index)
//!      meta/episodes/chunk-000/file-000.parquet  one row per episode: lengths, index ranges,
//!                                            data and video locations, subtasks, provenance
//!      data/chunk-000/file-NNN.parquet       one row per frame, one row group per episode
//!      videos/observation.images.<serial>/chunk-000/file-NNN.mp4   H.264, episodes in order
//! ```
//! Everything is written under `LRDIR.partial` and renamed when complete.

pub mod cache;
pub mod import;
pub mod stats;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{
    BinaryBuilder, FixedSizeListBuilder, Float32Builder, Int64Builder, ListBuilder, StringBuilder,
    StructBuilder,
};
use arrow_array::{ArrayRef, RecordBatch};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use serde_json::{Value, json};

use crate::formats::episode::{Dataset, Decode, Episode, EpisodeError, Manifest, layout};
use crate::formats::video::{Encoding, Mp4H264Writer, VideoError};
use crate::scene::Embodiment;
use crate::vocab::phase::Phase;
pub use cache::{CachedImport, cached_import, dataset_digest};
pub use import::{ImportOptions, ImportSummary, import};
use stats::{ImageStats, VectorStats};

/// The format version written (`info.json` `codebase_version`).
pub const CODEBASE_VERSION: &str = "v3.0";
/// LeRobot's defaults: files per chunk folder, and the sizes at which a data or video file is
/// closed and the next begun.
pub const CHUNKS_SIZE: usize = 1000;
pub const DATA_FILES_SIZE_IN_MB: u64 = 100;
pub const VIDEO_FILES_SIZE_IN_MB: u64 = 200;
/// The one task of a pick-and-place dataset.
pub const TASK: &str = "Pick up the object and place it in the target region.";
/// Colour quantiser of the exported videos (as `generate --video`).
pub const VIDEO_QP: u8 = 20;
/// `observation.state` and `action`: TCP in the base frame (the table marker's), then the
/// gripper opening.
pub const STATE_NAMES: [&str; 8] = [
    "x_m",
    "y_m",
    "z_m",
    "qw",
    "qx",
    "qy",
    "qz",
    "gripper_width_m",
];

#[derive(Debug, thiserror::Error)]
pub enum LeRobotError {
    #[error(transparent)]
    Episode(#[from] EpisodeError),
    #[error(transparent)]
    Video(#[from] VideoError),
    #[error("{path}: {message}")]
    Write { path: String, message: String },
    #[error("{0}")]
    Invalid(String),
}

fn write_error(path: &Path, e: impl std::fmt::Display) -> LeRobotError {
    LeRobotError::Write {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// What to export.
#[derive(Clone, Debug)]
pub struct ExportOptions {
    /// Episodes of these embodiments (both: robot and human episodes side by side).
    pub embodiments: Vec<Embodiment>,
    /// Camera serials to export (empty: every camera of the first episode).
    pub cameras: Vec<String>,
    /// Also write the phases as LeRobot's language annotations (`language_persistent` subtask
    /// rows, empty `language_events`; feature dtype "language", which lerobot 0.4 does not
    /// know).
    pub language: bool,
}

/// What an export wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ExportSummary {
    pub episodes: usize,
    pub frames: usize,
    pub fps: u32,
    pub cameras: Vec<String>,
    pub bytes: u64,
}

/// One exported camera's features.
fn color_key(serial: &str) -> String {
    format!("observation.images.{serial}")
}

fn depth_key(serial: &str) -> String {
    format!("observation.depth.{serial}")
}

fn chunk_file(template: &str, key: Option<&str>, file: usize) -> String {
    let path = template
        .replace("{chunk_index:03d}", &format!("{:03}", file / CHUNKS_SIZE))
        .replace("{file_index:03d}", &format!("{:03}", file % CHUNKS_SIZE));
    match key {
        Some(k) => path.replace("{video_key}", k),
        None => path,
    }
}

const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
const EPISODES_PATH: &str = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";

/// The frames of one episode as the export needs them.
struct EpisodeFrames {
    state: Vec<[f32; 8]>,
    action: Vec<[f32; 8]>,
    phases: Vec<Phase>,
}

/// Frame rate of an episode's frames, which must be evenly spaced (a LeRobot dataset has one
/// rate; frames inside oversampled phases are not).
fn frame_rate(episode: &Episode, name: &str) -> Result<u32, LeRobotError> {
    let ts: Vec<u64> = episode.labels.iter().map(|(t, _)| *t).collect();
    if ts.len() < 2 {
        return Err(LeRobotError::Invalid(format!(
            "{name}: {} frames; an episode needs at least 2",
            ts.len()
        )));
    }
    let mut gaps: Vec<u64> = ts.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_unstable();
    let median = gaps[gaps.len() / 2] as f64;
    let fps = (1000.0 / median).round() as u32;
    let period_ms = 1000.0 / f64::from(fps);
    for (k, w) in ts.windows(2).enumerate() {
        if ((w[1] - w[0]) as f64 - period_ms).abs() > 1.0 {
            return Err(LeRobotError::Invalid(format!(
                "{name}: frames {k} and {} are {} ms apart, not 1/{fps} s: LeRobot datasets have \
                 one frame rate (was the dataset generated with --oversample?)",
                k + 1,
                w[1] - w[0]
            )));
        }
    }
    Ok(fps)
}

fn episode_frames(episode: &Episode, name: &str) -> Result<EpisodeFrames, LeRobotError> {
    let (trace, frame_ticks) = episode.trace()?;
    let phases: Vec<Phase> = episode
        .labels
        .iter()
        .enumerate()
        .map(|(k, (_, label))| {
            label.ok_or_else(|| LeRobotError::Invalid(format!("{name}: frame {k} has no label")))
        })
        .collect::<Result<_, _>>()?;
    if frame_ticks.len() != phases.len() {
        return Err(LeRobotError::Invalid(format!(
            "{name}: {} frames in sim/trace.npy, {} in labels.csv",
            frame_ticks.len(),
            phases.len()
        )));
    }
    let state: Vec<[f32; 8]> = frame_ticks
        .iter()
        .map(|&t| {
            let r = &trace.ticks[t];
            // RH20T's TCP axes, as transformed/tcp_base.npy holds the same poses.
            let pose = crate::scene::camera::rh20t_tcp(&r.effector_pose());
            let (p, q) = (pose.translation.vector, pose.rotation);
            [p.x, p.y, p.z, q.w, q.i, q.j, q.k, r.aperture_m].map(|v| v as f32)
        })
        .collect();
    // The next frame's TCP (the scripted effector follows its command exactly) and the
    // commanded opening (both digits' target travel, within the gripper's range; the
    // gripper_command of transformed/gripper.npy).
    let max_opening_m = trace.context.max_opening_m;
    let action = frame_ticks
        .iter()
        .enumerate()
        .map(|(k, &t)| {
            let next = state[(k + 1).min(state.len() - 1)];
            let mut a = next;
            a[7] = (2.0 * trace.ticks[t].digit_target_m).clamp(0.0, max_opening_m) as f32;
            a
        })
        .collect();
    Ok(EpisodeFrames {
        state,
        action,
        phases,
    })
}

/// Phase changes of an episode: (name, first frame, last frame) per run.
fn subtasks(phases: &[Phase]) -> Vec<(String, usize, usize)> {
    let mut out: Vec<(String, usize, usize)> = Vec::new();
    for (k, p) in phases.iter().enumerate() {
        match out.last_mut() {
            Some((name, _, end)) if name == p.name() => *end = k,
            _ => out.push((p.name().to_string(), k, k)),
        }
    }
    out
}

fn state_field(name: &str) -> Field {
    Field::new(
        name,
        DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, true)), 8),
        false,
    )
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// One row of LeRobot's language columns (`language_persistent` with `timestamp`, the time
/// from which it holds; `language_events` without).
fn language_row_fields(persistent: bool) -> Fields {
    let mut fields = vec![
        Field::new("role", DataType::Utf8, false),
        Field::new("content", DataType::Utf8, true),
        Field::new("style", DataType::Utf8, true),
    ];
    if persistent {
        fields.push(Field::new("timestamp", DataType::Float32, false));
    }
    fields.extend([
        Field::new("camera", DataType::Utf8, true),
        Field::new(
            "tool_calls",
            DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))),
            true,
        ),
    ]);
    Fields::from(fields)
}

fn language_field(name: &str, persistent: bool) -> Field {
    Field::new(
        name,
        DataType::List(Arc::new(Field::new(
            "item",
            DataType::Struct(language_row_fields(persistent)),
            true,
        ))),
        true,
    )
}

/// The language columns of an episode: every frame carries the episode's subtask rows (one
/// per phase run, from its first frame's time) in `language_persistent`, and no events.
fn language_columns(runs: &[(String, usize, usize)], frames: usize, fps: u32) -> [ArrayRef; 2] {
    type AnyList = ListBuilder<Box<dyn arrow_array::builder::ArrayBuilder>>;
    let item = |persistent| {
        Arc::new(Field::new(
            "item",
            DataType::Struct(language_row_fields(persistent)),
            true,
        ))
    };
    let mut persistent = ListBuilder::new(StructBuilder::from_fields(language_row_fields(true), 0))
        .with_field(item(true));
    for _ in 0..frames {
        let rows = persistent.values();
        for (name, first, _) in runs {
            rows.field_builder::<StringBuilder>(0)
                .expect("role")
                .append_value("assistant");
            rows.field_builder::<StringBuilder>(1)
                .expect("content")
                .append_value(name);
            rows.field_builder::<StringBuilder>(2)
                .expect("style")
                .append_value("subtask");
            rows.field_builder::<Float32Builder>(3)
                .expect("timestamp")
                .append_value(*first as f32 / fps as f32);
            rows.field_builder::<StringBuilder>(4)
                .expect("camera")
                .append_null();
            rows.field_builder::<AnyList>(5)
                .expect("tool_calls")
                .append_null();
            rows.append(true);
        }
        persistent.append(true);
    }
    let mut events = ListBuilder::new(StructBuilder::from_fields(language_row_fields(false), 0))
        .with_field(item(false));
    for _ in 0..frames {
        events.append(true);
    }
    [Arc::new(persistent.finish()), Arc::new(events.finish())]
}

fn data_schema(cameras: &[String], language: bool) -> Arc<Schema> {
    let mut fields = vec![
        state_field("observation.state"),
        state_field("action"),
        Field::new("phase_index", DataType::Int64, false),
    ];
    if language {
        fields.push(language_field("language_persistent", true));
        fields.push(language_field("language_events", false));
    }
    for serial in cameras {
        fields.push(Field::new(
            depth_key(serial),
            DataType::Struct(image_fields()),
            true,
        ));
    }
    fields.extend([
        Field::new("timestamp", DataType::Float32, false),
        Field::new("frame_index", DataType::Int64, false),
        Field::new("episode_index", DataType::Int64, false),
        Field::new("index", DataType::Int64, false),
        Field::new("task_index", DataType::Int64, false),
    ]);
    Arc::new(Schema::new(fields))
}

/// A parquet file being written (under the partial root), rolled over by size.
struct ParquetFiles {
    root: PathBuf,
    template: &'static str,
    schema: Arc<Schema>,
    file: usize,
    writer: Option<ArrowWriter<std::fs::File>>,
}

impl ParquetFiles {
    fn new(root: &Path, template: &'static str, schema: Arc<Schema>) -> ParquetFiles {
        ParquetFiles {
            root: root.to_path_buf(),
            template,
            schema,
            file: 0,
            writer: None,
        }
    }

    /// Writes one batch as one row group; returns the file index it went to.
    fn write(&mut self, batch: &RecordBatch, limit_bytes: u64) -> Result<usize, LeRobotError> {
        if self
            .writer
            .as_ref()
            .is_some_and(|w| w.bytes_written() as u64 >= limit_bytes)
        {
            self.close()?;
            self.file += 1;
        }
        if self.writer.is_none() {
            let path = self.root.join(chunk_file(self.template, None, self.file));
            std::fs::create_dir_all(path.parent().expect("under root"))
                .map_err(|e| write_error(&path, e))?;
            let file = std::fs::File::create(&path).map_err(|e| write_error(&path, e))?;
            let props = parquet::file::properties::WriterProperties::builder()
                .set_compression(parquet::basic::Compression::SNAPPY)
                .build();
            self.writer = Some(
                ArrowWriter::try_new(file, self.schema.clone(), Some(props))
                    .map_err(|e| write_error(&path, e))?,
            );
        }
        let path = self.root.join(chunk_file(self.template, None, self.file));
        let writer = self.writer.as_mut().expect("opened above");
        writer.write(batch).map_err(|e| write_error(&path, e))?;
        writer.flush().map_err(|e| write_error(&path, e))?;
        Ok(self.file)
    }

    fn close(&mut self) -> Result<(), LeRobotError> {
        if let Some(writer) = self.writer.take() {
            let path = self.root.join(chunk_file(self.template, None, self.file));
            writer.close().map_err(|e| write_error(&path, e))?;
        }
        Ok(())
    }
}

/// One camera's exported video files.
struct CameraVideos {
    key: String,
    file: usize,
    writer: Option<Mp4H264Writer>,
    /// Frames in the current file (the next episode's first frame).
    frames_in_file: usize,
}

impl CameraVideos {
    /// A camera's videos, none open yet.
    fn new(serial: &str) -> CameraVideos {
        CameraVideos {
            key: color_key(serial),
            file: 0,
            writer: None,
            frames_in_file: 0,
        }
    }

    fn begin_episode(
        &mut self,
        root: &Path,
        width: u32,
        height: u32,
        fps: u32,
    ) -> Result<(usize, usize), LeRobotError> {
        if self
            .writer
            .as_ref()
            .is_some_and(|w| w.bytes_written() >= VIDEO_FILES_SIZE_IN_MB << 20)
        {
            self.writer.take().expect("checked").finish()?;
            self.file += 1;
            self.frames_in_file = 0;
        }
        match &mut self.writer {
            Some(writer) => writer.force_key_frame(),
            None => {
                let path = root.join(chunk_file(VIDEO_PATH, Some(&self.key), self.file));
                std::fs::create_dir_all(path.parent().expect("under root"))
                    .map_err(|e| write_error(&path, e))?;
                self.writer = Some(Mp4H264Writer::create_with(
                    &path,
                    width,
                    height,
                    fps,
                    Encoding::FixedQp {
                        qp: VIDEO_QP,
                        key_frame_interval: 30,
                    },
                )?);
            }
        }
        Ok((self.file, self.frames_in_file))
    }
}

fn write_json(path: &Path, value: &Value) -> Result<(), LeRobotError> {
    let mut text = serde_json::to_string_pretty(value).expect("JSON serialises");
    text.push('\n');
    std::fs::write(path, text).map_err(|e| write_error(path, e))
}

/// LeRobot's bookkeeping columns, with statistics like every feature's.
const SCALAR_KEYS: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

/// Every exported feature's statistics over some frames (an episode's, or the dataset's).
struct FeatureStats {
    state: VectorStats,
    action: VectorStats,
    phase: VectorStats,
    /// In [`SCALAR_KEYS`] order.
    scalars: Vec<VectorStats>,
    /// Per camera.
    color: Vec<ImageStats>,
    depth: Vec<ImageStats>,
}

impl FeatureStats {
    /// The non-image features of an episode's frames (`e` its episode index, `index` its first
    /// frame's dataset index).
    fn push_frames(&mut self, frames: &EpisodeFrames, e: usize, index: usize, fps: u32) {
        for k in 0..frames.phases.len() {
            self.state.push(&frames.state[k].map(f64::from));
            self.action.push(&frames.action[k].map(f64::from));
            self.phase.push(&[frames.phases[k].index() as f64]);
            let t = k as f32 / fps as f32;
            for (s, v) in self.scalars.iter_mut().zip([
                f64::from(t),
                k as f64,
                e as f64,
                (index + k) as f64,
                0.0,
            ]) {
                s.push(&[v]);
            }
        }
    }

    fn new(cameras: usize) -> FeatureStats {
        FeatureStats {
            state: VectorStats::new(8),
            action: VectorStats::new(8),
            phase: VectorStats::new(1),
            scalars: SCALAR_KEYS.iter().map(|_| VectorStats::new(1)).collect(),
            color: (0..cameras)
                .map(|_| ImageStats::new(3, 256, 1.0 / 255.0))
                .collect(),
            depth: (0..cameras)
                .map(|_| ImageStats::new(1, 65536, 1.0))
                .collect(),
        }
    }

    fn merge(&mut self, other: &FeatureStats) {
        self.state.merge(&other.state);
        self.action.merge(&other.action);
        self.phase.merge(&other.phase);
        for (a, b) in self.scalars.iter_mut().zip(&other.scalars) {
            a.merge(b);
        }
        for (a, b) in self.color.iter_mut().zip(&other.color) {
            a.merge(b);
        }
        for (a, b) in self.depth.iter_mut().zip(&other.depth) {
            a.merge(b);
        }
    }

    /// Feature key -> its statistics (what stats.json holds).
    fn to_json(&self, cameras: &[String]) -> serde_json::Map<String, Value> {
        let mut out = serde_json::Map::new();
        out.insert("observation.state".into(), self.state.to_json());
        out.insert("action".into(), self.action.to_json());
        out.insert("phase_index".into(), self.phase.to_json());
        for (key, s) in SCALAR_KEYS.iter().zip(&self.scalars) {
            out.insert((*key).into(), s.to_json());
        }
        for (c, serial) in cameras.iter().enumerate() {
            out.insert(color_key(serial), self.color[c].to_json());
            out.insert(depth_key(serial), self.depth[c].to_json());
        }
        out
    }
}

/// Exports the episodes of `dir` to a LeRobot v3.0 dataset at `out` (which must not exist).
/// `progress(done, total)` is called after each episode.
pub fn export(
    dir: &Path,
    out: &Path,
    options: &ExportOptions,
    progress: &dyn Fn(usize, usize),
) -> Result<ExportSummary, LeRobotError> {
    if out.exists() {
        return Err(LeRobotError::Invalid(format!(
            "{}: already exists (the export writes a new folder)",
            out.display()
        )));
    }
    let dataset = Dataset::open(dir)?;
    let manifest = dataset.manifest.clone().ok_or_else(|| {
        LeRobotError::Invalid(format!(
            "{}: no {} (not written by alignsim generate, or unfinished)",
            dir.display(),
            layout::MANIFEST_FILE
        ))
    })?;
    let names = chosen_episodes(&dataset, options, dir)?;
    let first = dataset.open_episode(&names[0])?;
    let cameras: Vec<String> = if options.cameras.is_empty() {
        first.cameras.iter().map(|c| c.serial.clone()).collect()
    } else {
        options.cameras.clone()
    };
    let sizes: Vec<(u32, u32)> = cameras
        .iter()
        .map(|s| camera_size(&first, s, &names[0]).map(|(_, w, h)| (w, h)))
        .collect::<Result<_, _>>()?;
    let fps = frame_rate(&first, &names[0])?;

    let partial = out.with_file_name(format!(
        "{}.partial",
        out.file_name()
            .map_or("lerobot".into(), |n| n.to_string_lossy())
    ));
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| write_error(&partial, e))?;
    }
    std::fs::create_dir_all(partial.join("meta")).map_err(|e| write_error(&partial, e))?;
    // Everything below writes into `partial`; a failure removes it, so nothing half-written
    // stays on disk.
    let written = (|| -> Result<usize, LeRobotError> {
        let schema = data_schema(&cameras, options.language);
        let mut data_files = ParquetFiles::new(&partial, DATA_PATH, schema.clone());
        let mut videos: Vec<CameraVideos> = cameras.iter().map(|s| CameraVideos::new(s)).collect();
        let mut totals = FeatureStats::new(cameras.len());
        let mut episode_rows: Vec<Value> = Vec::new();
        let mut index = 0usize;

        for (e, name) in names.iter().enumerate() {
            let episode = dataset.open_episode(name)?;
            // Every frame file that timestamps.npy lists is there (an error names a missing one).
            episode.check_frames()?;
            let episode_fps = frame_rate(&episode, name)?;
            if episode_fps != fps {
                return Err(LeRobotError::Invalid(format!(
                    "{name}: {episode_fps} frames/s, the first episode {fps}"
                )));
            }
            let frames = episode_frames(&episode, name)?;
            let n = frames.phases.len();
            let mut stats = FeatureStats::new(cameras.len());
            let mut depth_columns: Vec<StructBuilder> = cameras
                .iter()
                .map(|_| StructBuilder::from_fields(image_fields(), n))
                .collect();
            let mut video_spans = Vec::new();
            for (c, serial) in cameras.iter().enumerate() {
                let (camera, w, h) = camera_size(&episode, serial, name)?;
                if (w, h) != sizes[c] {
                    return Err(LeRobotError::Invalid(format!(
                        "{name}: camera {serial} is {w}x{h}, the first episode's {}x{}",
                        sizes[c].0, sizes[c].1
                    )));
                }
                let (file, from_frame) = videos[c].begin_episode(&partial, w, h, fps)?;
                video_spans.push((file, from_frame));
                let writer = videos[c].writer.as_mut().expect("opened by begin_episode");
                let camera_stats = (&mut stats.color[c], &mut stats.depth[c]);
                camera_frames(
                    &episode,
                    (camera, serial, w, h, n),
                    writer,
                    camera_stats,
                    &mut depth_columns[c],
                    name,
                )?;
                videos[c].frames_in_file += n;
            }
            let runs = subtasks(&frames.phases);
            let batch = frame_batch(
                &schema,
                &frames,
                &runs,
                depth_columns,
                (e, index, fps, options.language),
                name,
            )?;
            let data_file = data_files.write(&batch, DATA_FILES_SIZE_IN_MB << 20)?;

            stats.push_frames(&frames, e, index, fps);
            let mut row = episode_row(
                &episode,
                &manifest,
                (e, index, n, data_file),
                &runs,
                (&cameras, &video_spans, fps),
                name,
            )?;
            // Per-episode statistics, as LeRobot's `stats/<feature>/<statistic>` columns.
            for (key, entry) in stats.to_json(&cameras) {
                for (statistic, value) in entry.as_object().expect("statistics objects") {
                    row[format!("stats/{key}/{statistic}")] = value.clone();
                }
            }
            totals.merge(&stats);
            episode_rows.push(row);
            index += n;
            progress(e + 1, names.len());
        }
        data_files.close()?;
        for v in &mut videos {
            if let Some(writer) = v.writer.take() {
                writer.finish()?;
            }
        }
        write_episodes(&partial, &episode_rows)?;
        write_tasks(&partial)?;

        write_info(
            &partial,
            (dir, &manifest),
            &names,
            (&cameras, &sizes, fps, options.language),
            &totals,
            index,
        )?;
        Ok(index)
    })();
    let index = match written {
        Ok(index) => index,
        Err(e) => {
            std::fs::remove_dir_all(&partial).ok();
            return Err(e);
        }
    };
    std::fs::rename(&partial, out).map_err(|e| write_error(out, e))?;
    Ok(ExportSummary {
        episodes: names.len(),
        frames: index,
        fps,
        cameras,
        bytes: crate::vocab::fsio::dir_bytes(out),
    })
}

/// The episodes of the chosen embodiments (all without a choice); an error when none is left.
fn chosen_episodes(
    dataset: &Dataset,
    options: &ExportOptions,
    dir: &Path,
) -> Result<Vec<String>, LeRobotError> {
    let names: Vec<String> = dataset
        .episodes
        .iter()
        .filter(|(_, n)| {
            let embodiment = if n.human {
                Embodiment::Human
            } else {
                Embodiment::Robot
            };
            options.embodiments.is_empty() || options.embodiments.contains(&embodiment)
        })
        .map(|(name, _)| name.clone())
        .collect();
    if names.is_empty() {
        return Err(LeRobotError::Invalid(format!(
            "{}: no episodes of the chosen embodiment",
            dir.display()
        )));
    }
    Ok(names)
}

/// An episode's camera `serial`: its index and size, or an error naming the cameras there are.
fn camera_size(
    episode: &Episode,
    serial: &str,
    name: &str,
) -> Result<(usize, u32, u32), LeRobotError> {
    episode
        .camera_index(serial)
        .ok()
        .map(|c| (c, episode.cameras[c].width, episode.cameras[c].height))
        .ok_or_else(|| {
            LeRobotError::Invalid(format!(
                "{name}: no camera {serial} (cameras: {})",
                episode
                    .cameras
                    .iter()
                    .map(|c| c.serial.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })
}

/// One camera's `n` frames of an episode: colour into its video, depth as 16-bit PNGs into the
/// parquet column, both into the episode's statistics.
fn camera_frames(
    episode: &Episode,
    (camera, serial, w, h, n): (usize, &str, u32, u32, usize),
    writer: &mut Mp4H264Writer,
    (color_stats, depth_stats): (&mut ImageStats, &mut ImageStats),
    column: &mut StructBuilder,
    name: &str,
) -> Result<(), LeRobotError> {
    let units = layout::depth_units_per_m(serial);
    for k in 0..n {
        let frame = episode.decode(camera, k, Decode::Both)?;
        writer.push_rgb(&frame.color_rgb)?;
        color_stats.push_u8(&frame.color_rgb);
        let depth: Vec<u16> = frame
            .depth_m
            .iter()
            .map(|&z| (f64::from(z) * units).round().clamp(0.0, 65535.0) as u16)
            .collect();
        depth_stats.push_u16(&depth);
        let png = crate::vocab::rgbd::depth_png(&depth, w, h)
            .map_err(|e| LeRobotError::Invalid(format!("{name}: depth PNG: {e}")))?;
        column
            .field_builder::<BinaryBuilder>(0)
            .expect("bytes field")
            .append_value(&png);
        column
            .field_builder::<StringBuilder>(1)
            .expect("path field")
            .append_null();
        column.append(true);
    }
    Ok(())
}

/// An episode's frame rows as one record batch (state, action, phase, language, depth, then
/// LeRobot's index columns), `e` its episode index and `index` its first frame's.
fn frame_batch(
    schema: &Arc<Schema>,
    frames: &EpisodeFrames,
    runs: &[(String, usize, usize)],
    depth_columns: Vec<StructBuilder>,
    (e, index, fps, language): (usize, usize, u32, bool),
    name: &str,
) -> Result<RecordBatch, LeRobotError> {
    let n = frames.phases.len();
    // The frame rows.
    let state_column = |rows: &[[f32; 8]]| -> ArrayRef {
        let mut b = FixedSizeListBuilder::new(Float32Builder::new(), 8)
            .with_field(Arc::new(Field::new("item", DataType::Float32, true)));
        for row in rows {
            b.values().append_slice(row);
            b.append(true);
        }
        Arc::new(b.finish())
    };
    let int_column = |values: Vec<i64>| -> ArrayRef {
        let mut b = Int64Builder::new();
        b.append_slice(&values);
        Arc::new(b.finish())
    };
    let mut columns: Vec<ArrayRef> = vec![
        state_column(&frames.state),
        state_column(&frames.action),
        int_column(frames.phases.iter().map(|p| p.index() as i64).collect()),
    ];
    if language {
        columns.extend(language_columns(runs, n, fps));
    }
    for mut d in depth_columns {
        columns.push(Arc::new(d.finish()));
    }
    let mut ts = Float32Builder::new();
    for k in 0..n {
        ts.append_value(k as f32 / fps as f32);
    }
    columns.push(Arc::new(ts.finish()));
    columns.push(int_column((0..n as i64).collect()));
    columns.push(int_column(vec![e as i64; n]));
    columns.push(int_column((index as i64..(index + n) as i64).collect()));
    columns.push(int_column(vec![0; n]));
    let batch = RecordBatch::try_new(schema.clone(), columns)
        .map_err(|err| LeRobotError::Invalid(format!("{name}: {err}")))?;
    Ok(batch)
}

/// The episode's row of `meta/episodes`: its spans in the data and video files, its subtasks
/// and what `import lerobot` needs to give it back.
fn episode_row(
    episode: &Episode,
    manifest: &Manifest,
    (e, index, n, data_file): (usize, usize, usize, usize),
    runs: &[(String, usize, usize)],
    (cameras, video_spans, fps): (&[String], &[(usize, usize)], u32),
    name: &str,
) -> Result<Value, LeRobotError> {
    let meta = &episode.metadata["alignsim"];
    let missing = |field: &str| {
        LeRobotError::Invalid(format!(
            "{name}: metadata.json has no alignsim.{field} (not written by alignsim generate?)"
        ))
    };
    let mut row = json!({
        "episode_index": e,
        "tasks": [TASK],
        "length": n,
        "data/chunk_index": data_file / CHUNKS_SIZE,
        "data/file_index": data_file % CHUNKS_SIZE,
        "dataset_from_index": index,
        "dataset_to_index": index + n,
        "meta/episodes/chunk_index": 0,
        "meta/episodes/file_index": 0,
        "subtask_names": runs.iter().map(|r| r.0.clone()).collect::<Vec<_>>(),
        "subtask_start_frames": runs.iter().map(|r| r.1).collect::<Vec<_>>(),
        "subtask_end_frames": runs.iter().map(|r| r.2).collect::<Vec<_>>(),
        "alignsim/episode": name,
        "alignsim/embodiment": if episode.name.human { "human" } else { "robot" },
        "alignsim/scene_sha256": manifest.job.scene_sha256,
        "alignsim/seed": meta["episode_seed"].as_u64().ok_or_else(|| missing("episode_seed"))?,
        "alignsim/success": meta["success"].as_bool().ok_or_else(|| missing("success"))?,
        // What `alignsim import lerobot` needs to give the episode back: its first
        // frame's time (ms) and its metadata.json (cameras, calibration, layout).
        "alignsim/start_ms": episode.labels[0].0,
        "alignsim/metadata": episode.metadata.to_string(),
    });
    for (c, serial) in cameras.iter().enumerate() {
        let key = color_key(serial);
        let (file, from_frame) = video_spans[c];
        row[format!("videos/{key}/chunk_index")] = json!(file / CHUNKS_SIZE);
        row[format!("videos/{key}/file_index")] = json!(file % CHUNKS_SIZE);
        row[format!("videos/{key}/from_timestamp")] = json!(from_frame as f64 / f64::from(fps));
        row[format!("videos/{key}/to_timestamp")] = json!((from_frame + n) as f64 / f64::from(fps));
    }
    Ok(row)
}

/// `info.json`'s `features`: per camera its video and depth images, then state, action,
/// phase, language (with `--language`) and LeRobot's index columns.
fn info_features(
    cameras: &[String],
    sizes: &[(u32, u32)],
    fps: u32,
    language: bool,
) -> serde_json::Map<String, Value> {
    let mut features = serde_json::Map::new();
    for (c, serial) in cameras.iter().enumerate() {
        let (w, h) = sizes[c];
        // RH20T's rule: D400 serials store millimetres, L515 ones quarter-millimetres.
        let depth_unit = if layout::depth_units_per_m(serial) == 1000.0 {
            "mm"
        } else {
            "0.25mm"
        };
        features.insert(
            color_key(serial),
            json!({
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": "h264",
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": false,
                    "video.fps": fps,
                    "video.channels": 3,
                    "has_audio": false,
                    "is_depth_map": false,
                },
            }),
        );
        features.insert(
            depth_key(serial),
            json!({
                "dtype": "image",
                "shape": [h, w, 1],
                "names": ["height", "width", "channels"],
                "info": {
                    "is_depth_map": true,
                    "depth_unit": depth_unit,
                    "encoding": "png16",
                },
            }),
        );
    }
    let vector =
        |names: &[&str]| json!({"dtype": "float32", "shape": [names.len()], "names": names});
    features.insert("observation.state".into(), vector(&STATE_NAMES));
    features.insert("action".into(), vector(&STATE_NAMES));
    features.insert(
        "phase_index".into(),
        json!({
            "dtype": "int64",
            "shape": [1],
            "names": Phase::ALL.iter().map(|p| p.name()).collect::<Vec<_>>(),
        }),
    );
    if language {
        for key in ["language_persistent", "language_events"] {
            features.insert(
                key.into(),
                json!({"dtype": "language", "shape": [1], "names": null}),
            );
        }
    }
    features.insert(
        "timestamp".into(),
        json!({"dtype": "float32", "shape": [1], "names": null}),
    );
    for key in ["frame_index", "episode_index", "index", "task_index"] {
        features.insert(
            key.into(),
            json!({"dtype": "int64", "shape": [1], "names": null}),
        );
    }
    features
}

/// `meta/info.json` (the dataset's features, sizes and source) and `meta/stats.json`.
fn write_info(
    partial: &Path,
    (dir, manifest): (&Path, &Manifest),
    names: &[String],
    (cameras, sizes, fps, language): (&[String], &[(u32, u32)], u32, bool),
    totals: &FeatureStats,
    frames: usize,
) -> Result<(), LeRobotError> {
    // info.json and stats.json.
    let (w0, h0) = sizes[0];
    let features = info_features(cameras, sizes, fps, language);
    // Who acts in the exported episodes.
    let humans = names.iter().filter(|n| n.ends_with("_human")).count();
    let robot_type = match humans {
        0 => "alignsim_parallel_gripper",
        h if h == names.len() => "human_hand",
        _ => "alignsim_parallel_gripper_and_human_hand",
    };
    let info = json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": names.len(),
        "total_frames": frames,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": fps,
        "splits": {"train": format!("0:{}", names.len())},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": features,
        "alignsim": {
            "source": dir.display().to_string(),
            "scene_file": manifest.job.scene_file,
            "scene_sha256": manifest.job.scene_sha256,
            "generator_seed": manifest.job.generator_seed,
            "image_size": [w0, h0],
        },
    });
    write_json(&partial.join("meta/info.json"), &info)?;
    write_json(
        &partial.join("meta/stats.json"),
        &Value::Object(totals.to_json(cameras)),
    )
}

/// `meta/tasks.parquet`: `task_index` and `task`, with pandas metadata naming `task` the
/// index (what `pandas.read_parquet` and LeRobot's `meta.tasks` expect).
fn write_tasks(root: &Path) -> Result<(), LeRobotError> {
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null},
        ],
        "creator": {"library": "alignsim", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0",
    });
    let schema = Arc::new(
        Schema::new(vec![
            Field::new("task_index", DataType::Int64, false),
            Field::new("task", DataType::Utf8, false),
        ])
        .with_metadata([("pandas".to_string(), pandas.to_string())].into()),
    );
    let mut task_index = Int64Builder::new();
    task_index.append_value(0);
    let mut task = StringBuilder::new();
    task.append_value(TASK);
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![Arc::new(task_index.finish()), Arc::new(task.finish())],
    )
    .map_err(|e| LeRobotError::Invalid(e.to_string()))?;
    let mut files = ParquetFiles::new(root, "meta/tasks.parquet", schema);
    files.write(&batch, u64::MAX)?;
    files.close()
}

/// `meta/episodes/chunk-000/file-000.parquet` from the episode rows (JSON objects), through
/// arrow-json: the schema inferred from the rows (integers int64, numbers float64, lists of
/// them and of strings, nested lists for image statistics), episode seeds as uint64 (they use
/// all 64 bits). A column whose values change type between rows is an error.
fn write_episodes(root: &Path, rows: &[Value]) -> Result<(), LeRobotError> {
    let invalid =
        |e: arrow_schema::ArrowError| LeRobotError::Invalid(format!("meta/episodes: {e}"));
    let inferred =
        arrow_json::reader::infer_json_schema_from_iterator(rows.iter().map(|r| Ok(r.clone())))
            .map_err(invalid)?;
    let fields: Vec<Field> = inferred
        .fields()
        .iter()
        .map(|f| match f.name().as_str() {
            "alignsim/seed" => Field::new(f.name(), DataType::UInt64, false),
            _ => f.as_ref().clone(),
        })
        .collect();
    let schema = Arc::new(Schema::new(fields));
    let mut decoder = arrow_json::ReaderBuilder::new(schema.clone())
        .with_batch_size(rows.len().max(1))
        .with_strict_mode(true)
        .build_decoder()
        .map_err(invalid)?;
    decoder.serialize(rows).map_err(invalid)?;
    let batch = decoder
        .flush()
        .map_err(invalid)?
        .ok_or_else(|| LeRobotError::Invalid("meta/episodes: no rows".into()))?;
    let mut files = ParquetFiles::new(root, EPISODES_PATH, schema);
    files.write(&batch, u64::MAX)?;
    files.close()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_back(root: &Path) -> RecordBatch {
        let file = std::fs::File::open(root.join(chunk_file(EPISODES_PATH, None, 0))).unwrap();
        parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
            .unwrap()
            .build()
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
    }

    #[test]
    fn episode_rows_keep_their_types_and_refuse_a_changing_one() {
        let root = std::env::temp_dir().join(format!("alignsim-episodes-{}", std::process::id()));
        std::fs::remove_dir_all(&root).ok();
        let rows = vec![
            json!({"episode_index": 0, "tasks": ["t"], "alignsim/seed": u64::MAX,
                   "stats/x/mean": [0.5, 1.0], "stats/img/min": [[[0.0]], [[0.25]], [[1.0]]],
                   "subtask_start_frames": [0, 3]}),
            json!({"episode_index": 1, "tasks": ["t"], "alignsim/seed": 7u64,
                   "stats/x/mean": [2, 1.5], "stats/img/min": [[[0.5]], [[0.0]], [[0.0]]],
                   "subtask_start_frames": [0]}),
        ];
        write_episodes(&root, &rows).unwrap();
        let batch = read_back(&root);
        let schema = batch.schema();
        let t = |name: &str| schema.field_with_name(name).unwrap().data_type().clone();
        assert_eq!(t("episode_index"), DataType::Int64);
        assert_eq!(t("alignsim/seed"), DataType::UInt64);
        assert!(matches!(t("tasks"), DataType::List(f) if *f.data_type() == DataType::Utf8));
        assert!(
            matches!(t("stats/x/mean"), DataType::List(f) if *f.data_type() == DataType::Float64)
        );
        assert!(
            matches!(t("subtask_start_frames"), DataType::List(f) if *f.data_type() == DataType::Int64)
        );
        let seeds = batch
            .column_by_name("alignsim/seed")
            .unwrap()
            .as_any()
            .downcast_ref::<arrow_array::UInt64Array>()
            .unwrap();
        assert_eq!(seeds.values().to_vec(), vec![u64::MAX, 7]);
        // The image statistics stay shaped (3, 1, 1).
        let img = import::cell(batch.column_by_name("stats/img/min").unwrap(), 0);
        assert_eq!(img, json!([[[0.0]], [[0.25]], [[1.0]]]));

        let mixed = vec![json!({"length": 3}), json!({"length": "three"})];
        let err = write_episodes(&root.join("mixed"), &mixed)
            .unwrap_err()
            .to_string();
        assert!(err.contains("meta/episodes"), "{err}");
        std::fs::remove_dir_all(&root).ok();
    }
}
