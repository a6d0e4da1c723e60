//! LeRobot v3 dataset -> alignsim episode folder: `alignsim import lerobot LRDIR --out DIR`.
//!
//! Reads `meta/info.json`, `meta/episodes/*/*.parquet` and the data parquet files, decodes the
//! H.264 colour videos (or image columns) and writes one episode folder per LeRobot episode in
//! alignsim's (RH20T's) layout, so `inspect`, `train` and `eval` take it as any other folder:
//!
//! - colour: `observation.images.<name>` (video or image features) -> `cam_<name>/color/<ts>`;
//! - depth: `observation.depth.<name>` (16-bit PNG image features) -> `cam_<name>/depth/<ts>.png`;
//! - phase labels, first found of: an int64 `phase_index` column (its `names` map to phases by
//!   name), per-episode `subtask_names` / `subtask_start_frames` / `subtask_end_frames`, or
//!   `language_persistent` subtask rows; every name must be one of the eight phases;
//! - TCP and gripper, when `observation.state` has alignsim's names ([`super::STATE_NAMES`]):
//!   `transformed/tcp_base.npy`, `gripper.npy` (robot episodes), and, with the camera poses an
//!   alignsim export carries, `tcp.npy` and `calib/`.
//!
//! An alignsim export comes back whole: episode names, timestamps, metadata.json (cameras,
//! calibration, seed, success). Everything is written under `DIR.partial` and renamed when
//! complete.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int8Type, Int16Type, Int32Type, Int64Type, UInt8Type, UInt16Type,
    UInt32Type, UInt64Type,
};
use arrow_array::{Array, RecordBatch};
use arrow_schema::DataType;
use nalgebra::{Isometry3, Matrix4, Quaternion, Rotation3, Translation3, UnitQuaternion};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::{Map, Value, json};

use super::{LeRobotError, STATE_NAMES, write_error};
use crate::formats::episode::ImageFormat;
use crate::formats::episode::layout::{self, parse_episode_name};
use crate::formats::npy::{self, Value as Npy};
use crate::formats::video::VideoFrames;
use crate::scene::Embodiment;
use crate::scene::camera::{Camera, Intrinsics};
use crate::vocab::phase::Phase;

/// The file an import writes at the folder's top in place of a generator's `manifest.json`.
pub const IMPORT_FILE: &str = "lerobot_import.json";

/// How to import.
#[derive(Clone, Copy, Debug)]
pub struct ImportOptions {
    /// Colour frame files: PNG (no further loss after the video's) or JPEG (smaller).
    pub image_format: ImageFormat,
}

/// What an import wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ImportSummary {
    pub episodes: usize,
    pub frames: usize,
    pub labelled_frames: usize,
    pub cameras: Vec<String>,
    /// Where the phase labels came from (`phase_index`, `subtask columns`,
    /// `language_persistent` or `none`).
    pub labels_from: String,
    pub bytes: u64,
}

fn invalid(path: &Path, message: impl std::fmt::Display) -> LeRobotError {
    LeRobotError::Invalid(format!("{}: {message}", path.display()))
}

/// One cell of an arrow column as JSON (numbers, strings, booleans, lists, structs; binary and
/// other types as null).
pub(crate) fn cell(array: &dyn Array, row: usize) -> Value {
    if array.is_null(row) {
        return Value::Null;
    }
    macro_rules! number {
        ($t:ty) => {
            json!(array.as_primitive::<$t>().value(row))
        };
    }
    let list = |values: arrow_array::ArrayRef| {
        Value::Array((0..values.len()).map(|i| cell(&values, i)).collect())
    };
    match array.data_type() {
        DataType::Boolean => json!(array.as_boolean().value(row)),
        DataType::Int8 => number!(Int8Type),
        DataType::Int16 => number!(Int16Type),
        DataType::Int32 => number!(Int32Type),
        DataType::Int64 => number!(Int64Type),
        DataType::UInt8 => number!(UInt8Type),
        DataType::UInt16 => number!(UInt16Type),
        DataType::UInt32 => number!(UInt32Type),
        DataType::UInt64 => number!(UInt64Type),
        DataType::Float32 => number!(Float32Type),
        DataType::Float64 => number!(Float64Type),
        DataType::Utf8 => json!(array.as_string::<i32>().value(row)),
        DataType::LargeUtf8 => json!(array.as_string::<i64>().value(row)),
        DataType::Utf8View => json!(array.as_string_view().value(row)),
        DataType::List(_) => list(array.as_list::<i32>().value(row)),
        DataType::LargeList(_) => list(array.as_list::<i64>().value(row)),
        DataType::FixedSizeList(_, _) => list(array.as_fixed_size_list().value(row)),
        DataType::Struct(fields) => {
            let s = array.as_struct();
            Value::Object(
                fields
                    .iter()
                    .zip(s.columns())
                    .map(|(f, c)| (f.name().clone(), cell(c, row)))
                    .collect(),
            )
        }
        _ => Value::Null,
    }
}

/// The `bytes` of an image struct cell (`{bytes, path}`), if any.
fn image_bytes(array: &dyn Array, row: usize) -> Option<Vec<u8>> {
    if array.is_null(row) {
        return None;
    }
    let s = array.as_struct_opt()?;
    let bytes = s.column_by_name("bytes")?;
    if bytes.is_null(row) {
        return None;
    }
    match bytes.data_type() {
        DataType::Binary => Some(bytes.as_binary::<i32>().value(row).to_vec()),
        DataType::LargeBinary => Some(bytes.as_binary::<i64>().value(row).to_vec()),
        DataType::BinaryView => Some(bytes.as_binary_view().value(row).to_vec()),
        _ => None,
    }
}

fn read_batches(path: &Path) -> Result<Vec<RecordBatch>, LeRobotError> {
    let file = std::fs::File::open(path).map_err(|e| invalid(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| invalid(path, format!("not a readable parquet file ({e})")))?;
    reader
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| invalid(path, e))
}

/// Every row of a (small) parquet table as a JSON object.
fn table_rows(path: &Path) -> Result<Vec<Map<String, Value>>, LeRobotError> {
    let mut rows = Vec::new();
    for batch in read_batches(path)? {
        let schema = batch.schema();
        for row in 0..batch.num_rows() {
            rows.push(
                schema
                    .fields()
                    .iter()
                    .zip(batch.columns())
                    .map(|(f, c)| (f.name().clone(), cell(c, row)))
                    .collect(),
            );
        }
    }
    Ok(rows)
}

fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>, LeRobotError> {
    let mut files = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).map_err(|e| invalid(&d, e))? {
            let path = entry.map_err(|e| invalid(&d, e))?.path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|x| x == "parquet") {
                files.push(path);
            }
        }
    }
    files.sort();
    Ok(files)
}

fn fill(template: &str, key: Option<&str>, chunk: u64, file: u64) -> String {
    let path = template
        .replace("{chunk_index:03d}", &format!("{chunk:03}"))
        .replace("{file_index:03d}", &format!("{file:03}"));
    match key {
        Some(k) => path.replace("{video_key}", k),
        None => path,
    }
}

/// A camera as the import names it: the part of `observation.images.<name>` after the prefix,
/// which must make a folder name.
fn camera_name(key: &str, path: &Path) -> Result<String, LeRobotError> {
    let name = &key["observation.images.".len()..];
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        return Err(invalid(
            path,
            format!(
                "feature {key}: the camera name must be letters, digits, '_' or '-' (it names the \
                 folder cam_<name>)"
            ),
        ));
    }
    Ok(name.to_string())
}

/// How a camera's colour frames are stored.
#[derive(Clone, Debug, PartialEq)]
enum ColorStore {
    Video,
    Image,
}

#[derive(Clone, Debug)]
struct CameraFeature {
    name: String,
    key: String,
    store: ColorStore,
    /// `observation.depth.<name>` and its units per metre.
    depth: Option<(String, f64)>,
}

/// Where the labels come from.
#[derive(Clone, Debug)]
enum LabelSource {
    /// `phase_index` values -> phases (by the feature's names).
    Column(Vec<Phase>),
    SubtaskColumns,
    Language,
    None,
}

fn phase_named(name: &str, what: &str) -> Result<Phase, LeRobotError> {
    Phase::parse_label(name).ok().flatten().ok_or_else(|| {
        LeRobotError::Invalid(format!(
            "{what}: `{name}` is not one of alignsim's phases ({})",
            Phase::ALL.map(|p| p.name()).join(", ")
        ))
    })
}

/// One frame row of the data files, as the import needs it.
struct FrameRow {
    frame_index: i64,
    timestamp_s: f64,
    state: Option<Vec<f64>>,
    action: Option<Vec<f64>>,
    phase_index: Option<i64>,
    language: Value,
    /// Per camera: colour bytes (image features) and depth PNG bytes.
    color: Vec<Option<Vec<u8>>>,
    depth: Vec<Option<Vec<u8>>>,
}

fn numbers(value: &Value) -> Option<Vec<f64>> {
    value.as_array()?.iter().map(Value::as_f64).collect()
}

/// The rows of one data file, grouped by episode index.
fn read_data_file(
    path: &Path,
    cameras: &[CameraFeature],
) -> Result<BTreeMap<i64, Vec<FrameRow>>, LeRobotError> {
    let mut out: BTreeMap<i64, Vec<FrameRow>> = BTreeMap::new();
    for batch in read_batches(path)? {
        let column = |name: &str| batch.column_by_name(name);
        let required =
            |name: &str| column(name).ok_or_else(|| invalid(path, format!("no `{name}` column")));
        let episode = required("episode_index")?;
        let frame = required("frame_index")?;
        let timestamp = required("timestamp")?;
        let (state, action) = (column("observation.state"), column("action"));
        let (phase, language) = (column("phase_index"), column("language_persistent"));
        let color: Vec<_> = cameras
            .iter()
            .map(|c| {
                (c.store == ColorStore::Image)
                    .then(|| column(&c.key))
                    .flatten()
            })
            .collect();
        let depth: Vec<_> = cameras
            .iter()
            .map(|c| c.depth.as_ref().and_then(|(key, _)| column(key)))
            .collect();
        for row in 0..batch.num_rows() {
            let int = |a: &arrow_array::ArrayRef, what: &str| {
                cell(a, row)
                    .as_i64()
                    .ok_or_else(|| invalid(path, format!("row {row}: `{what}` is not an integer")))
            };
            let e = int(episode, "episode_index")?;
            let frame_row = FrameRow {
                frame_index: int(frame, "frame_index")?,
                timestamp_s: cell(timestamp, row).as_f64().ok_or_else(|| {
                    invalid(path, format!("row {row}: `timestamp` is not a number"))
                })?,
                state: state.and_then(|a| numbers(&cell(a, row))),
                action: action.and_then(|a| numbers(&cell(a, row))),
                phase_index: phase.and_then(|a| cell(a, row).as_i64()),
                language: language.map_or(Value::Null, |a| cell(a, row)),
                color: color
                    .iter()
                    .map(|a| a.and_then(|a| image_bytes(a, row)))
                    .collect(),
                depth: depth
                    .iter()
                    .map(|a| a.and_then(|a| image_bytes(a, row)))
                    .collect(),
            };
            out.entry(e).or_default().push(frame_row);
        }
    }
    for rows in out.values_mut() {
        rows.sort_by_key(|r| r.frame_index);
    }
    Ok(out)
}

/// A pose from RH20T's 7-vector (x, y, z, qw, qx, qy, qz).
fn pose_from(v: &[f64]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(v[3], v[4], v[5], v[6])),
    )
}

fn isometry_rows(value: &Value) -> Option<Isometry3<f64>> {
    let rows = value.as_array()?;
    let mut m = Matrix4::zeros();
    for (r, row) in rows.iter().enumerate().take(4) {
        for (c, v) in numbers(row)?.iter().enumerate().take(4) {
            m[(r, c)] = *v;
        }
    }
    let rotation = Rotation3::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
    Some(Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&rotation),
    ))
}

/// The cameras an alignsim episode's metadata.json records (intrinsics at the stored size,
/// world-to-camera at calibration, the mount of a camera riding on the gripper).
fn metadata_cameras(metadata: &Value) -> Vec<Camera> {
    let Some(list) = metadata["alignsim"]["cameras"].as_array() else {
        return Vec::new();
    };
    list.iter()
        .filter_map(|c| {
            Some(Camera {
                name: c["serial"].as_str()?.to_string(),
                intrinsics: Intrinsics {
                    width: c["width"].as_u64()? as u32,
                    height: c["height"].as_u64()? as u32,
                    fx: c["fx"].as_f64()?,
                    fy: c["fy"].as_f64()?,
                    cx: c["cx"].as_f64()?,
                    cy: c["cy"].as_f64()?,
                },
                world_to_camera: isometry_rows(&c["world_to_camera"])?,
                tcp_to_camera: match &c["tcp_to_camera"] {
                    Value::Null => None,
                    rows => Some(isometry_rows(rows)?),
                },
            })
        })
        .collect()
}

/// Phase per frame of one episode, from the chosen source; `None` where nothing says.
fn episode_labels(
    source: &LabelSource,
    rows: &[FrameRow],
    episode_row: &Map<String, Value>,
    name: &str,
) -> Result<Vec<Option<Phase>>, LeRobotError> {
    let n = rows.len();
    match source {
        LabelSource::None => Ok(vec![None; n]),
        LabelSource::Column(phases) => rows
            .iter()
            .map(|r| match r.phase_index {
                Some(i) => phases.get(i as usize).copied().map(Some).ok_or_else(|| {
                    LeRobotError::Invalid(format!(
                        "{name}: frame {}: phase_index {i} has no name in info.json",
                        r.frame_index
                    ))
                }),
                None => Ok(None),
            })
            .collect(),
        LabelSource::SubtaskColumns => {
            let mut labels = vec![None; n];
            let names = episode_row["subtask_names"].as_array();
            let starts = numbers(&episode_row["subtask_start_frames"]);
            let ends = numbers(&episode_row["subtask_end_frames"]);
            let (Some(names), Some(starts), Some(ends)) = (names, starts, ends) else {
                return Ok(labels);
            };
            for ((label, start), end) in names.iter().zip(starts).zip(ends) {
                let phase = phase_named(label.as_str().unwrap_or(""), &format!("{name}: subtask"))?;
                for slot in labels
                    .iter_mut()
                    .take((end as usize + 1).min(n))
                    .skip(start as usize)
                {
                    *slot = Some(phase);
                }
            }
            Ok(labels)
        }
        LabelSource::Language => rows
            .iter()
            .map(|r| {
                // The latest subtask row whose time has come (persistent rows hold from their
                // timestamp on).
                let mut current: Option<(f64, &str)> = None;
                for row in r.language.as_array().into_iter().flatten() {
                    if row["style"] != "subtask" {
                        continue;
                    }
                    let (Some(t), Some(content)) =
                        (row["timestamp"].as_f64(), row["content"].as_str())
                    else {
                        continue;
                    };
                    if t <= r.timestamp_s + 1e-4 && current.is_none_or(|(c, _)| t >= c) {
                        current = Some((t, content));
                    }
                }
                current
                    .map(|(_, content)| {
                        phase_named(content, &format!("{name}: language_persistent"))
                    })
                    .transpose()
            })
            .collect(),
    }
}

/// Imports a LeRobot v3 dataset at `lrdir` into a new episode folder `out`.
/// `progress(done, total)` is called after each episode.
pub fn import(
    lrdir: &Path,
    out: &Path,
    options: &ImportOptions,
    progress: &dyn Fn(usize, usize),
) -> Result<ImportSummary, LeRobotError> {
    if out.exists() {
        return Err(invalid(
            out,
            "already exists (the import writes a new folder)",
        ));
    }
    let info = read_info(lrdir)?;
    let (episodes_dir, episode_rows) = read_episode_rows(lrdir)?;
    let label_source = label_source(&info, &episode_rows[0])?;
    let partial = out.with_file_name(format!(
        "{}.partial",
        out.file_name()
            .map_or("import".into(), |n| n.to_string_lossy())
    ));
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| write_error(&partial, e))?;
    }
    std::fs::create_dir_all(&partial).map_err(|e| write_error(&partial, e))?;
    let import = Import {
        lrdir,
        options,
        info: &info,
        label_source: &label_source,
        episodes_dir,
        partial: &partial,
    };
    let written = (|| -> Result<(usize, usize), LeRobotError> {
        let mut open = Open {
            data_file: None,
            videos: info.cameras.iter().map(|_| None).collect(),
            names: BTreeSet::new(),
            calibs: BTreeSet::new(),
        };
        let (mut frames, mut labelled) = (0, 0);
        for (e, episode_row) in episode_rows.iter().enumerate() {
            let (n, l) = import.episode(&mut open, episode_row)?;
            frames += n;
            labelled += l;
            progress(e + 1, episode_rows.len());
        }
        write_import_record(&import, episode_rows.len(), frames, labelled)?;
        Ok((frames, labelled))
    })();
    let (frames, labelled_frames) = match written {
        Ok(counts) => counts,
        Err(e) => {
            std::fs::remove_dir_all(&partial).ok();
            return Err(e);
        }
    };
    std::fs::rename(&partial, out).map_err(|e| write_error(out, e))?;
    Ok(ImportSummary {
        episodes: episode_rows.len(),
        frames,
        labelled_frames,
        cameras: info.cameras.into_iter().map(|c| c.name).collect(),
        labels_from: label_source.name().to_string(),
        bytes: crate::vocab::fsio::dir_bytes(out),
    })
}

/// What `meta/info.json` says that the import needs.
struct DatasetInfo {
    /// The file itself, for errors.
    path: PathBuf,
    version: String,
    fps: f64,
    features: Map<String, Value>,
    data_path: String,
    video_path: Option<String>,
    /// Colour features, each with its depth feature if there is one.
    cameras: Vec<CameraFeature>,
    /// `observation.state` has alignsim's names (TCP pose, then the gripper opening).
    tcp_known: bool,
}

/// Reads and checks `meta/info.json`.
fn read_info(lrdir: &Path) -> Result<DatasetInfo, LeRobotError> {
    let info_path = lrdir.join("meta/info.json");
    let info: Value = std::fs::read(&info_path)
        .map_err(|e| invalid(&info_path, format!("{e} (not a LeRobot dataset?)")))
        .and_then(|b| serde_json::from_slice(&b).map_err(|e| invalid(&info_path, e)))?;
    let version = info["codebase_version"].as_str().unwrap_or("");
    if !version.starts_with("v3.") {
        return Err(invalid(
            &info_path,
            format!(
                "codebase_version `{version}`: only v3.x datasets are read (lerobot converts \
                 v2.1 with `lerobot.datasets.v30.convert_dataset_v21_to_v30`)"
            ),
        ));
    }
    let fps = info["fps"]
        .as_f64()
        .filter(|f| *f > 0.0)
        .ok_or_else(|| invalid(&info_path, "fps: expected a positive number"))?;
    let features = info["features"]
        .as_object()
        .ok_or_else(|| invalid(&info_path, "features: expected an object"))?;
    let data_path = info["data_path"]
        .as_str()
        .ok_or_else(|| invalid(&info_path, "data_path: expected a path template"))?;
    let video_path = info["video_path"].as_str();

    // Cameras: colour features, each with its depth feature if there is one.
    let mut cameras = Vec::new();
    for (key, feature) in features {
        if !key.starts_with("observation.images.") {
            continue;
        }
        let store = match feature["dtype"].as_str() {
            Some("video") => ColorStore::Video,
            Some("image") => ColorStore::Image,
            _ => continue,
        };
        let name = camera_name(key, &info_path)?;
        let depth_key = format!("observation.depth.{name}");
        let depth = match features.get(&depth_key) {
            Some(f) if f["dtype"] == "image" => {
                let units = match f["info"]["depth_unit"].as_str() {
                    Some("mm") | None => 1000.0,
                    Some("0.25mm") => 4000.0,
                    Some("m") => 1.0,
                    Some(other) => {
                        return Err(invalid(
                            &info_path,
                            format!("{depth_key}: depth_unit `{other}` (expected mm, 0.25mm or m)"),
                        ));
                    }
                };
                Some((depth_key, units))
            }
            _ => None,
        };
        if store == ColorStore::Video && video_path.is_none() {
            return Err(invalid(
                &info_path,
                format!("{key} is a video but video_path is null"),
            ));
        }
        cameras.push(CameraFeature {
            name,
            key: key.clone(),
            store,
            depth,
        });
    }
    if cameras.is_empty() {
        return Err(invalid(
            &info_path,
            "no observation.images.* feature (video or image): nothing to import",
        ));
    }
    let state_names: Option<Vec<&str>> = features
        .get("observation.state")
        .and_then(|f| f["names"].as_array())
        .map(|n| n.iter().filter_map(Value::as_str).collect());
    let tcp_known = state_names.as_deref() == Some(&STATE_NAMES[..]);
    Ok(DatasetInfo {
        version: version.to_string(),
        fps,
        features: features.clone(),
        data_path: data_path.to_string(),
        video_path: video_path.map(str::to_string),
        cameras,
        tcp_known,
        path: info_path,
    })
}

/// The episode rows of `meta/episodes`, sorted by `episode_index` (each checked to have one).
fn read_episode_rows(lrdir: &Path) -> Result<(PathBuf, Vec<Map<String, Value>>), LeRobotError> {
    let episodes_dir = lrdir.join("meta/episodes");
    let mut episode_rows = Vec::new();
    for file in parquet_files(&episodes_dir)? {
        episode_rows.extend(table_rows(&file)?);
    }
    if episode_rows.is_empty() {
        return Err(invalid(&episodes_dir, "no episode rows"));
    }
    if let Some(bad) = episode_rows.iter().position(|r| episode_index(r).is_none()) {
        return Err(invalid(
            &episodes_dir,
            format!("episode row {bad}: no integer episode_index"),
        ));
    }
    episode_rows.sort_by_key(|r| episode_index(r).expect("checked"));
    Ok((episodes_dir, episode_rows))
}

fn episode_index(row: &Map<String, Value>) -> Option<i64> {
    row.get("episode_index").and_then(Value::as_i64)
}

/// An episode row's integer `key`, or an error naming the episode and the key.
fn row_u64(
    row: &Map<String, Value>,
    key: &str,
    dir: &Path,
    index: i64,
) -> Result<u64, LeRobotError> {
    row.get(key).and_then(Value::as_u64).ok_or_else(|| {
        invalid(
            dir,
            format!("episode {index}: `{key}` is missing or not an integer"),
        )
    })
}

/// Where the labels come from: `phase_index`, the subtask columns, language rows, or nowhere.
fn label_source(
    info: &DatasetInfo,
    first_row: &Map<String, Value>,
) -> Result<LabelSource, LeRobotError> {
    Ok(if let Some(f) = info.features.get("phase_index") {
        let names = f["names"].as_array().ok_or_else(|| {
            invalid(
                &info.path,
                "phase_index: expected `names` (one phase name per value)",
            )
        })?;
        LabelSource::Column(
            names
                .iter()
                .map(|n| phase_named(n.as_str().unwrap_or(""), "info.json phase_index names"))
                .collect::<Result<_, _>>()?,
        )
    } else if first_row.contains_key("subtask_names") {
        LabelSource::SubtaskColumns
    } else if info.features.contains_key("language_persistent") {
        LabelSource::Language
    } else {
        LabelSource::None
    })
}

impl LabelSource {
    /// How `lerobot_import.json` and the summary name it.
    fn name(&self) -> &'static str {
        match self {
            LabelSource::Column(_) => "phase_index",
            LabelSource::SubtaskColumns => "subtask columns",
            LabelSource::Language => "language_persistent",
            LabelSource::None => "none",
        }
    }
}

/// What every episode's import reads.
struct Import<'a> {
    lrdir: &'a Path,
    options: &'a ImportOptions,
    info: &'a DatasetInfo,
    label_source: &'a LabelSource,
    episodes_dir: PathBuf,
    partial: &'a Path,
}

/// What carries from one episode to the next: the data file and each camera's video open now
/// (episodes come in file order), the episode names and calibrations written.
struct Open {
    data_file: Option<(PathBuf, BTreeMap<i64, Vec<FrameRow>>)>,
    videos: Vec<Option<(PathBuf, VideoFrames)>>,
    names: BTreeSet<String>,
    calibs: BTreeSet<u64>,
}

/// One episode's frame rows and where they go.
struct ImportedEpisode<'r> {
    index: i64,
    row: &'r Map<String, Value>,
    rows: Vec<FrameRow>,
    /// The data file the rows came from, for errors.
    path: PathBuf,
    ts: Vec<u64>,
    dir: PathBuf,
}

impl ImportedEpisode<'_> {
    fn write(&self, relative: &str, bytes: &[u8]) -> Result<(), LeRobotError> {
        let path = self.dir.join(relative);
        std::fs::create_dir_all(path.parent().expect("in the episode"))
            .map_err(|e| write_error(&path, e))?;
        std::fs::write(&path, bytes).map_err(|e| write_error(&path, e))
    }
}

impl Import<'_> {
    /// One episode into the partial folder; returns its frames and labelled frames.
    fn episode(
        &self,
        open: &mut Open,
        episode_row: &Map<String, Value>,
    ) -> Result<(usize, usize), LeRobotError> {
        let info = self.info;
        let index = episode_index(episode_row).expect("checked");
        let get_u64 = |key: &str| row_u64(episode_row, key, &self.episodes_dir, index);
        // This episode's frame rows.
        let path = self.lrdir.join(fill(
            &info.data_path,
            None,
            get_u64("data/chunk_index")?,
            get_u64("data/file_index")?,
        ));
        if open.data_file.as_ref().is_none_or(|(p, _)| *p != path) {
            open.data_file = Some((path.clone(), read_data_file(&path, &info.cameras)?));
        }
        let rows = open
            .data_file
            .as_mut()
            .expect("loaded")
            .1
            .remove(&index)
            .unwrap_or_default();
        let human = episode_row
            .get("alignsim/embodiment")
            .and_then(Value::as_str)
            == Some("human");
        let name = episode_row
            .get("alignsim/episode")
            .and_then(Value::as_str)
            .filter(|n| parse_episode_name(n).is_some_and(|p| p.human == human))
            .map(str::to_string)
            .unwrap_or_else(|| {
                format!(
                    "task_0000_user_0000_scene_{:04}_cfg_0000{}",
                    index + 1,
                    if human { "_human" } else { "" }
                )
            });
        if !open.names.insert(name.clone()) {
            return Err(invalid(
                &self.episodes_dir,
                format!("episode {index}: a second episode named {name}"),
            ));
        }
        let n = rows.len();
        if let Some(length) = episode_row.get("length").and_then(Value::as_u64)
            && length as usize != n
        {
            return Err(invalid(
                &path,
                format!("episode {index}: {n} frame rows, meta/episodes says length {length}"),
            ));
        }
        if n == 0 {
            return Err(invalid(&path, format!("episode {index}: no frame rows")));
        }
        if let Some(k) = (0..n).find(|&k| rows[k].frame_index != k as i64) {
            return Err(invalid(
                &path,
                format!(
                    "episode {index}: frame_index {} where {k} was expected (frames missing or repeated)",
                    rows[k].frame_index
                ),
            ));
        }
        let metadata: Value = match episode_row.get("alignsim/metadata").and_then(Value::as_str) {
            Some(text) => serde_json::from_str(text).map_err(|err| {
                invalid(
                    &self.episodes_dir,
                    format!("episode {index}: alignsim/metadata: {err}"),
                )
            })?,
            None => Value::Null,
        };
        let start_ms = episode_row
            .get("alignsim/start_ms")
            .and_then(Value::as_u64)
            .unwrap_or_else(|| {
                let embodiment = if human {
                    Embodiment::Human
                } else {
                    Embodiment::Robot
                };
                layout::episode_start_ms(index as u64, embodiment)
            });
        let ts: Vec<u64> = rows
            .iter()
            .map(|r| start_ms + (r.timestamp_s * 1000.0).round().max(0.0) as u64)
            .collect();
        if let Some(k) = ts.windows(2).position(|w| w[1] <= w[0]) {
            return Err(invalid(
                &path,
                format!(
                    "episode {index}: frame {} is not later than frame {k} (timestamps {} and {} s)",
                    k + 1,
                    rows[k + 1].timestamp_s,
                    rows[k].timestamp_s
                ),
            ));
        }
        let labels = episode_labels(self.label_source, &rows, episode_row, &name)?;
        let dir = self.partial.join(&name);
        let episode = ImportedEpisode {
            index,
            row: episode_row,
            rows,
            path,
            ts,
            dir,
        };
        let write = |relative: &str, bytes: &[u8]| episode.write(relative, bytes);
        let ts = &episode.ts;

        // Frames, camera by camera.
        let serials: Vec<String> = info.cameras.iter().map(|c| c.name.clone()).collect();
        for (c, camera) in info.cameras.iter().enumerate() {
            self.camera_frames(open, &episode, c, camera)?;
        }

        // labels.csv, as the generator writes it.
        if labels.iter().any(Option::is_some) {
            let mut csv = String::from("Timestamp,ID\n");
            for (t, label) in ts.iter().zip(&labels) {
                csv.push_str(&format!("{t},{}\n", label.map_or("", |p| p.name())));
            }
            write(layout::LABELS_FILE, csv.as_bytes())?;
        }
        let labelled = labels.iter().filter(|l| l.is_some()).count();

        // TCP and gripper from the state, when it is alignsim's.
        let alignsim_cameras = metadata_cameras(&metadata);
        self.state_files(&episode, &serials, &alignsim_cameras, human)?;

        // Calibration from an alignsim export's camera records.
        let calib = metadata["calib"].as_u64();
        if let Some(calib) = calib.filter(|_| !alignsim_cameras.is_empty())
            && open.calibs.insert(calib)
        {
            write_calib(self.partial, calib, &alignsim_cameras)?;
        }
        let metadata = self.imported_metadata(metadata, &episode, human);
        let mut text = serde_json::to_string_pretty(&metadata).expect("JSON serialises");
        text.push('\n');
        write(layout::METADATA_FILE, text.as_bytes())?;
        Ok((n, labelled))
    }

    /// The episode's `metadata.json`: the export's (minus its video record, kept as
    /// `source_video`) or a minimal one, with `lerobot_import` saying where it came from.
    fn imported_metadata(
        &self,
        mut metadata: Value,
        episode: &ImportedEpisode<'_>,
        human: bool,
    ) -> Value {
        let (ts, n) = (&episode.ts, episode.ts.len());
        if !metadata.is_object() {
            metadata = json!({
                "start_time": ts[0],
                "end_time": ts[n - 1],
                "alignsim": {
                    "embodiment": if human { "human" } else { "robot" },
                    "frames": n,
                },
            });
        }
        metadata["lerobot_import"] = json!({
            "source": self.lrdir.display().to_string(),
            "episode_index": episode.index,
            "labels_from": self.label_source.name(),
        });
        // The frames are files now; what the source episode's videos lost stays on record.
        if let Some(video) = metadata["alignsim"]
            .as_object_mut()
            .and_then(|a| a.remove("video"))
        {
            metadata["lerobot_import"]["source_video"] = video;
        }
        metadata
    }

    /// One camera's frames of an episode (colour as files, depth PNGs) and its timestamps.
    fn camera_frames(
        &self,
        open: &mut Open,
        episode: &ImportedEpisode<'_>,
        c: usize,
        camera: &CameraFeature,
    ) -> Result<(), LeRobotError> {
        let info = self.info;
        let (index, episode_row, rows, path, ts) = (
            episode.index,
            episode.row,
            &episode.rows,
            &episode.path,
            &episode.ts,
        );
        let dir = &episode.dir;
        let get_u64 = |key: &str| row_u64(episode_row, key, &self.episodes_dir, index);
        let write = |relative: &str, bytes: &[u8]| episode.write(relative, bytes);
        let cam = layout::camera_dir(&camera.name);
        let video = match camera.store {
            ColorStore::Video => {
                let key = &camera.key;
                let chunk = get_u64(&format!("videos/{key}/chunk_index"))?;
                let file = get_u64(&format!("videos/{key}/file_index"))?;
                let from = episode_row
                    .get(&format!("videos/{key}/from_timestamp"))
                    .and_then(Value::as_f64)
                    .ok_or_else(|| {
                        invalid(
                            &self.episodes_dir,
                            format!("episode {index}: no videos/{key}/from_timestamp"),
                        )
                    })?;
                let path = self.lrdir.join(fill(
                    info.video_path.as_deref().expect("checked"),
                    Some(key),
                    chunk,
                    file,
                ));
                if open.videos[c]
                    .as_ref()
                    .is_none_or(|(open, _)| *open != path)
                {
                    let frames = VideoFrames::open(&path).map_err(|err| {
                        invalid(
                            &path,
                            format!(
                                "{err} (codec in info.json: {}; only H.264 is read)",
                                info.features[key]["info"]["video.codec"]
                                    .as_str()
                                    .unwrap_or("not given")
                            ),
                        )
                    })?;
                    open.videos[c] = Some((path, frames));
                }
                Some(from)
            }
            ColorStore::Image => None,
        };
        let units_out = layout::depth_units_per_m(&camera.name);
        for (k, row) in rows.iter().enumerate() {
            let (rgb, width, height) = match &video {
                Some(from) => {
                    let at = ((from + row.timestamp_s) * info.fps).round() as usize;
                    let (path, frames) = open.videos[c].as_mut().expect("opened above");
                    if at >= frames.len() {
                        return Err(invalid(
                            path,
                            format!(
                                "episode {index} frame {k}: video frame {at} of {} (from_timestamp {from} + timestamp {})",
                                frames.len(),
                                row.timestamp_s
                            ),
                        ));
                    }
                    let frame = frames.frame(at, true)?;
                    (frame.rgb, frame.width, frame.height)
                }
                None => {
                    let bytes = row.color[c].as_ref().ok_or_else(|| {
                        invalid(
                            path,
                            format!("episode {index} frame {k}: no {} image", camera.key),
                        )
                    })?;
                    let image = image::load_from_memory(bytes)
                        .map_err(|err| {
                            invalid(
                                path,
                                format!("episode {index} frame {k}: {}: {err}", camera.key),
                            )
                        })?
                        .to_rgb8();
                    let (w, h) = image.dimensions();
                    (image.into_raw(), w, h)
                }
            };
            let t = ts[k];
            let color_name = format!("{cam}/color/{t}.{}", self.options.image_format.extension());
            let encoded = match self.options.image_format {
                ImageFormat::Jpg => crate::vocab::rgbd::color_jpeg(
                    &rgb,
                    width,
                    height,
                    crate::formats::episode::write::JPEG_QUALITY,
                )
                .map_err(|err| invalid(&dir.join(&color_name), err))?,
                _ => crate::vocab::rgbd::color_png(&rgb, width, height)
                    .map_err(|err| invalid(&dir.join(&color_name), err))?,
            };
            write(&color_name, &encoded)?;
            if let Some((depth_key, units_in)) = &camera.depth {
                let bytes = row.depth[c].as_ref().ok_or_else(|| {
                    invalid(
                        path,
                        format!("episode {index} frame {k}: no {depth_key} image"),
                    )
                })?;
                let png =
                    depth_png(bytes, *units_in, units_out, (width, height)).map_err(|err| {
                        invalid(
                            path,
                            format!("episode {index} frame {k}: {depth_key}: {err}"),
                        )
                    })?;
                write(&format!("{cam}/depth/{t}.png"), &png)?;
            }
        }
        let list = || Npy::List(ts.iter().map(|&t| Npy::Int(t as i64)).collect());
        let mut entries = vec![("color", list())];
        if camera.depth.is_some() {
            entries.push(("depth", list()));
        }
        write(
            &format!("{cam}/{}", layout::TIMESTAMPS_FILE),
            &npy::write_object(&Npy::dict(entries)),
        )?;
        Ok(())
    }

    /// `transformed/tcp_base.npy`, `tcp.npy` (with an alignsim export's cameras) and, for a robot
    /// episode, `gripper.npy`, from `observation.state` when it has alignsim's names.
    fn state_files(
        &self,
        episode: &ImportedEpisode<'_>,
        serials: &[String],
        alignsim_cameras: &[Camera],
        human: bool,
    ) -> Result<(), LeRobotError> {
        let (index, rows, path, ts) = (episode.index, &episode.rows, &episode.path, &episode.ts);
        let write = |relative: &str, bytes: &[u8]| episode.write(relative, bytes);
        if self.info.tcp_known {
            let state: Vec<Vec<f64>> = rows
                .iter()
                .enumerate()
                .map(|(k, r)| {
                    r.state.clone().filter(|s| s.len() == 8).ok_or_else(|| {
                        invalid(
                            path,
                            format!(
                                "episode {index} frame {k}: observation.state is not 8 numbers"
                            ),
                        )
                    })
                })
                .collect::<Result<_, _>>()?;
            let poses: Vec<Isometry3<f64>> = state.iter().map(|s| pose_from(s)).collect();
            use crate::formats::episode::write::{gripper_samples, per_serial, tcp_samples};
            write(
                layout::TCP_BASE_FILE,
                &npy::write_object(&per_serial(serials, &tcp_samples(ts, &poses))),
            )?;
            if !alignsim_cameras.is_empty() {
                // Per camera: the TCP in its frame (a camera riding on the gripper sees it
                // at its mount), as the generator writes transformed/tcp.npy.
                let tcp = Npy::Dict(
                    alignsim_cameras
                        .iter()
                        .filter(|c| serials.contains(&c.name))
                        .map(|c| {
                            let in_camera: Vec<Isometry3<f64>> = poses
                                .iter()
                                .map(|p| c.at_tcp(p).world_to_camera * p)
                                .collect();
                            (Npy::str(&c.name), tcp_samples(ts, &in_camera))
                        })
                        .collect(),
                );
                write(layout::TCP_FILE, &npy::write_object(&tcp))?;
            }
            if !human {
                let width_mm: Vec<f64> = state.iter().map(|s| s[7] * 1000.0).collect();
                let command_mm: Vec<f64> = rows
                    .iter()
                    .zip(&width_mm)
                    .map(|(r, w)| {
                        r.action
                            .as_ref()
                            .filter(|a| a.len() == 8)
                            .map_or(*w, |a| a[7] * 1000.0)
                    })
                    .collect();
                write(
                    layout::GRIPPER_FILE,
                    &npy::write_object(&per_serial(
                        serials,
                        &gripper_samples(ts, &width_mm, &command_mm),
                    )),
                )?;
            }
        }
        Ok(())
    }
}

/// `lerobot_import.json` at the top of the partial folder: what was imported from where.
fn write_import_record(
    import: &Import<'_>,
    episodes: usize,
    frames: usize,
    labelled: usize,
) -> Result<(), LeRobotError> {
    let (lrdir, info, label_source) = (import.lrdir, import.info, import.label_source);
    let record = json!({
        "source": lrdir.display().to_string(),
        "codebase_version": info.version,
        "fps": info.fps,
        "episodes": episodes,
        "frames": frames,
        "labelled_frames": labelled,
        "labels_from": label_source.name(),
        "cameras": info.cameras.iter().map(|c| &c.name).collect::<Vec<_>>(),
        "tcp": info.tcp_known,
        "alignsim_version": env!("CARGO_PKG_VERSION"),
    });
    let mut text = serde_json::to_string_pretty(&record).expect("JSON serialises");
    text.push('\n');
    let path = import.partial.join(IMPORT_FILE);
    std::fs::write(&path, text).map_err(|e| write_error(&path, e))
}

/// A depth image as alignsim stores it: the 16-bit PNG as it is when the units agree, else
/// rescaled. Checks the size against the colour frame's.
fn depth_png(
    bytes: &[u8],
    units_in: f64,
    units_out: f64,
    size: (u32, u32),
) -> Result<Vec<u8>, String> {
    let image = image::load_from_memory(bytes).map_err(|e| e.to_string())?;
    let image::DynamicImage::ImageLuma16(depth) = image else {
        return Err(format!("{:?}: expected a 16-bit grey PNG", image.color()));
    };
    if depth.dimensions() != size {
        return Err(format!(
            "{}x{}, the colour frame {}x{}",
            depth.width(),
            depth.height(),
            size.0,
            size.1
        ));
    }
    if units_in == units_out {
        return Ok(bytes.to_vec());
    }
    let scale = units_out / units_in;
    let units: Vec<u16> = depth
        .as_raw()
        .iter()
        .map(|&v| (f64::from(v) * scale).round().clamp(0.0, 65535.0) as u16)
        .collect();
    crate::vocab::rgbd::depth_png(&units, size.0, size.1).map_err(|e| e.to_string())
}

/// `calib/<calib>/` from the cameras of an alignsim episode (their world-to-camera at
/// calibration; the calibration TCP recovered from a camera riding on the gripper, else the
/// identity).
fn write_calib(root: &Path, calib: u64, cameras: &[Camera]) -> Result<(), LeRobotError> {
    let home = cameras
        .iter()
        .find_map(|c| {
            c.tcp_to_camera
                .map(|mount| c.world_to_camera.inverse() * mount)
        })
        .unwrap_or_else(Isometry3::identity);
    let fixed: Vec<Camera> = cameras
        .iter()
        .map(|c| Camera {
            tcp_to_camera: None,
            ..c.clone()
        })
        .collect();
    crate::formats::episode::write::write_calib(root, &calib.to_string(), &fixed, &home)?;
    Ok(())
}
