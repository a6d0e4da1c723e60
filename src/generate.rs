//! The generator: paired, labelled, rendered episodes written in the episode format, in parallel,
//! resumable and deterministic. Episode e's bytes depend only on (run seed, e), never on the
//! worker count, the shard or on which run wrote it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use crate::demo::{Demo, FrameSampling, run_demo_sampled, with_arm};
use crate::formats::episode::manifest::sha256_hex;
use crate::formats::episode::write::FileHashes;
use crate::formats::episode::{
    EpisodeEntry, EpisodeError, EpisodeInfo, ImageFormat, JobSettings, Manifest, PairEntry,
    PartialEpisode, Shard, layout, write_calib,
};
use crate::render::{RenderError, RenderScene, Renderer, View};
use crate::scene::camera::{self, Camera};
use crate::scene::{Embodiment, Scene};
use crate::synth::arm::{Arm, ArmError};
use crate::synth::sim::EffectorGeometry;
use crate::vocab::fsio::{WriteError, write_atomic};
use crate::vocab::phase::Phase;
use crate::vocab::seed;

/// Attempts per episode with `retry_failed` before the last failure is kept.
pub const MAX_ATTEMPTS: u32 = 10;

/// What to generate.
#[derive(Clone, Debug)]
pub struct GenerateOptions {
    pub scene: Scene,
    /// The scene file as given (recorded in the manifest).
    pub scene_file: String,
    /// SHA-256 of the scene file's bytes.
    pub scene_sha256: String,
    pub episodes: u64,
    pub seed: u64,
    pub embodiments: Vec<Embodiment>,
    /// Worker threads, each with its own renderer.
    pub workers: usize,
    pub shard: Option<Shard>,
    pub resume: bool,
    pub image_format: ImageFormat,
    pub sampling: FrameSampling,
    pub retry_failed: bool,
}

/// Progress reports, one per finished episode pair.
#[derive(Clone, Copy, Debug)]
pub struct Progress {
    pub pairs_done: usize,
    pub pairs_total: usize,
    /// Camera images written so far by this run.
    pub frames_written: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    #[error(transparent)]
    Episode(#[from] EpisodeError),
    #[error(transparent)]
    Render(#[from] RenderError),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error(transparent)]
    Arm(#[from] ArmError),
    #[error("{0}")]
    Usage(String),
}

/// The manifest's file name for a shard (or the whole job).
pub fn manifest_name(shard: Option<Shard>) -> String {
    match shard {
        None => layout::MANIFEST_FILE.to_string(),
        Some(s) => format!("manifest.shard-{}-of-{}.json", s.index, s.count),
    }
}

fn job_settings(options: &GenerateOptions) -> JobSettings {
    JobSettings {
        scene_file: options.scene_file.clone(),
        scene_name: options.scene.name.clone(),
        scene_sha256: options.scene_sha256.clone(),
        generator_seed: options.seed,
        episodes: options.episodes,
        embodiments: options.embodiments.clone(),
        image_format: options.image_format.extension().to_string(),
        oversample: Phase::ALL
            .iter()
            .filter(|p| options.sampling.factors[p.index()] != 1.0)
            .map(|p| (p.name().to_string(), options.sampling.factors[p.index()]))
            .collect(),
        retry_failed: options.retry_failed,
    }
}

/// Hashes of every file under `dir`, keyed by path relative to `root`.
fn hash_tree(root: &Path, dir: &Path, hashes: &mut FileHashes) -> Result<(), EpisodeError> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| EpisodeError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            hash_tree(root, &path, hashes)?;
        } else {
            let bytes = std::fs::read(&path).map_err(|e| EpisodeError::io(&path, e))?;
            let relative = path
                .strip_prefix(root)
                .expect("under root")
                .to_string_lossy()
                .replace('\\', "/");
            hashes.insert(relative, sha256_hex(&bytes));
        }
    }
    Ok(())
}

/// Rebuilds a finished pair's manifest entry from its folders (for `--resume`).
fn existing_pair(
    out: &Path,
    index: u64,
    run_seed: u64,
    embodiments: &[Embodiment],
) -> Result<Option<(PairEntry, FileHashes)>, EpisodeError> {
    let calib = out.join(layout::CALIB_DIR).join(layout::calib_name(index));
    let dirs: Vec<PathBuf> = embodiments
        .iter()
        .map(|&e| out.join(layout::episode_dir_name(index, e)))
        .collect();
    if !calib.is_dir() || dirs.iter().any(|d| !d.is_dir()) {
        return Ok(None);
    }
    let mut hashes = FileHashes::new();
    hash_tree(out, &calib, &mut hashes)?;
    let mut episodes = Vec::new();
    let mut seed_and_attempt = None;
    for (dir, &embodiment) in dirs.iter().zip(embodiments) {
        hash_tree(out, dir, &mut hashes)?;
        let path = dir.join(layout::METADATA_FILE);
        let bytes = std::fs::read(&path).map_err(|e| EpisodeError::io(&path, e))?;
        let metadata: serde_json::Value =
            serde_json::from_slice(&bytes).map_err(|e| EpisodeError::Invalid {
                path: path.display().to_string(),
                field: "metadata".into(),
                expected: e.to_string(),
            })?;
        let ours = &metadata["alignsim"];
        let invalid = |field: &str| EpisodeError::Invalid {
            path: path.display().to_string(),
            field: format!("alignsim.{field}"),
            expected: "the value this generator writes".into(),
        };
        seed_and_attempt = Some((
            ours["episode_seed"]
                .as_u64()
                .ok_or_else(|| invalid("episode_seed"))?,
            ours["attempt"].as_u64().ok_or_else(|| invalid("attempt"))? as u32,
        ));
        episodes.push(EpisodeEntry {
            dir: layout::episode_dir_name(index, embodiment),
            embodiment,
            success: ours["success"]
                .as_bool()
                .ok_or_else(|| invalid("success"))?,
            frames: ours["frames"].as_u64().ok_or_else(|| invalid("frames"))? as usize,
            label_agreement: ours["label_agreement"]
                .as_f64()
                .ok_or_else(|| invalid("label_agreement"))?,
            phase_frames: serde_json::from_value(ours["phase_frames"].clone())
                .map_err(|_| invalid("phase_frames"))?,
        });
    }
    let (seed, attempt) = seed_and_attempt.expect("at least one embodiment");
    if seed != seed::retry_seed(run_seed, index, attempt) {
        return Err(EpisodeError::Invalid {
            path: out
                .join(layout::episode_dir_name(index, embodiments[0]))
                .display()
                .to_string(),
            field: "alignsim.episode_seed".into(),
            expected: format!(
                "the seed of episode {index} of run seed {run_seed} (the folder holds another job)"
            ),
        });
    }
    Ok(Some((
        PairEntry {
            index,
            seed,
            attempt,
            calib: layout::calib_name(index),
            episodes,
        },
        hashes,
    )))
}

fn remove_partials(dir: &Path) -> Result<(), EpisodeError> {
    if !dir.is_dir() {
        return Ok(());
    }
    for entry in std::fs::read_dir(dir).map_err(|e| EpisodeError::io(dir, e))? {
        let path = entry.map_err(|e| EpisodeError::io(dir, e))?.path();
        if path
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with(layout::PARTIAL_PREFIX))
        {
            std::fs::remove_dir_all(&path).map_err(|e| EpisodeError::io(&path, e))?;
        }
    }
    Ok(())
}

/// Simulates (retrying failures when asked), renders and writes one pair.
fn write_pair(
    out: &Path,
    index: u64,
    options: &GenerateOptions,
    arm: Option<&Arm>,
    renderer: &mut Renderer,
    frames_written: &AtomicUsize,
) -> Result<(PairEntry, FileHashes), GenerateError> {
    let scene = &options.scene;
    let mut attempt = 0;
    let (episode_seed, demos) = loop {
        let episode_seed = seed::retry_seed(options.seed, index, attempt);
        let demos: Vec<Demo> = options
            .embodiments
            .iter()
            .map(|&e| {
                let demo = run_demo_sampled(scene, episode_seed, e, &options.sampling);
                match arm {
                    Some(arm) => with_arm(demo, arm),
                    None => Ok(demo),
                }
            })
            .collect::<Result<_, _>>()?;
        let all_succeeded = demos.iter().all(|d| d.outcome.success);
        if all_succeeded || !options.retry_failed || attempt + 1 >= MAX_ATTEMPTS {
            break (episode_seed, demos);
        }
        tracing::debug!("episode {index} attempt {attempt} failed; retrying with a fresh seed");
        attempt += 1;
    };
    let mut hashes = FileHashes::new();
    let mut episodes = Vec::new();
    // The pair's calibration: the first demonstration's start TCP (RH20T's axes), which places
    // a camera riding on the gripper.
    // With an arm, its parked TCP (where the in-hand camera waits during human demonstrations).
    let calib_tcp = match arm {
        Some(arm) => arm.tcp(&arm.park_rad)?,
        None => camera::rh20t_tcp(&demos[0].plan.start_tcp()),
    };
    for demo in &demos {
        let mut render_scene =
            RenderScene::for_episode(scene, &demo.layout, demo.embodiment, episode_seed);
        if let Some(arm) = arm {
            render_scene.add_arm(arm)?;
            if demo.embodiment == Embodiment::Human {
                render_scene.add_parked_gripper(&EffectorGeometry::gripper(&scene.gripper));
            }
        }
        if episodes.is_empty() {
            hashes.extend(write_calib(
                out,
                &layout::calib_name(index),
                &render_scene.cameras,
                &calib_tcp,
            )?);
        }
        let cameras = camera::cameras_at_frame(
            &render_scene.cameras,
            demo.embodiment,
            &calib_tcp,
            &calib_tcp,
        );
        let mut partial = PartialEpisode::begin(
            out,
            index,
            demo.embodiment,
            demo,
            &cameras,
            options.image_format,
        )?;
        renderer.load(&render_scene);
        let poses: Vec<_> = (0..demo.frame_ticks.len())
            .map(|frame| render_scene.frame_poses(demo, frame))
            .collect();
        let frame_cameras: Vec<Vec<Camera>> = demo
            .frame_tcps()
            .iter()
            .map(|tcp| camera::cameras_at_frame(&cameras, demo.embodiment, &calib_tcp, tcp))
            .collect();
        let views: Vec<View<'_>> = poses
            .iter()
            .zip(&frame_cameras)
            .enumerate()
            .flat_map(|(frame, (poses, frame_cameras))| {
                frame_cameras
                    .iter()
                    .enumerate()
                    .map(move |(c, camera)| View {
                        camera,
                        poses,
                        shadows: true,
                        reuse_shadow_map: c > 0,
                        noise_seed: episode_seed ^ ((frame as u64) << 8) ^ c as u64,
                    })
            })
            .collect();
        let camera_count = cameras.len();
        renderer.render_each(&render_scene, &views, |i, image| {
            partial.write_frame(i / camera_count, i % camera_count, &image)?;
            frames_written.fetch_add(1, Ordering::Relaxed);
            Ok::<(), GenerateError>(())
        })?;
        let info = EpisodeInfo {
            index,
            attempt,
            demo,
            cameras: &cameras,
            sampling: &options.sampling,
        };
        let (entry, episode_hashes) = partial.finish(&info)?;
        hashes.extend(episode_hashes);
        episodes.push(entry);
    }
    Ok((
        PairEntry {
            index,
            seed: episode_seed,
            attempt,
            calib: layout::calib_name(index),
            episodes,
        },
        hashes,
    ))
}

/// Generates the job into `out` and writes its manifest; returns it.
pub fn generate(
    out: &Path,
    options: &GenerateOptions,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<Manifest, GenerateError> {
    if options.embodiments.is_empty() {
        return Err(GenerateError::Usage("no embodiment to generate".into()));
    }
    if options.image_format == ImageFormat::Mp4 {
        // H.264 codes 4:2:0 pictures: even sizes only (the depth video is twice as tall).
        if let Some(c) = options
            .scene
            .cameras
            .iter()
            .find(|c| c.width % 2 != 0 || c.height % 2 != 0)
        {
            return Err(GenerateError::Usage(format!(
                "--video: camera {} is {}x{}; H.264 needs an even width and height",
                c.name, c.width, c.height
            )));
        }
    }
    options
        .sampling
        .check(options.scene.ticks_per_frame())
        .map_err(|e| GenerateError::Usage(e.to_string()))?;
    std::fs::create_dir_all(out).map_err(|e| EpisodeError::io(out, e))?;
    let indices: Vec<u64> = (0..options.episodes)
        .filter(|e| options.shard.is_none_or(|s| e % s.count == s.index))
        .collect();
    let manifest_path = out.join(manifest_name(options.shard));
    let existing: Vec<u64> = indices
        .iter()
        .copied()
        .filter(|&e| {
            options
                .embodiments
                .iter()
                .any(|&emb| out.join(layout::episode_dir_name(e, emb)).exists())
        })
        .collect();
    if !options.resume && (manifest_path.exists() || !existing.is_empty()) {
        return Err(GenerateError::Usage(format!(
            "{} already holds {} (pass --resume to finish that job, or choose another folder)",
            out.display(),
            if manifest_path.exists() {
                manifest_path
                    .file_name()
                    .unwrap()
                    .to_string_lossy()
                    .to_string()
            } else {
                format!("{} of this job's episodes", existing.len())
            }
        )));
    }
    if options.resume && manifest_path.exists() {
        let previous = Manifest::read(&manifest_path)?;
        if previous.job != job_settings(options) {
            return Err(GenerateError::Usage(format!(
                "{}: --resume with different settings than the job that wrote it",
                manifest_path.display()
            )));
        }
    }
    // The arm is loaded (and its URDF checked) before anything is written.
    let arm = Arm::for_scene(&options.scene)?;
    remove_partials(out)?;
    remove_partials(&out.join(layout::CALIB_DIR))?;

    let mut done: BTreeMap<u64, (PairEntry, FileHashes)> = BTreeMap::new();
    if options.resume {
        for &index in &existing {
            if let Some(pair) = existing_pair(out, index, options.seed, &options.embodiments)? {
                done.insert(index, pair);
            }
        }
    }
    let pending: Vec<u64> = indices
        .iter()
        .copied()
        .filter(|e| !done.contains_key(e))
        .collect();
    let total = indices.len();
    let results = Mutex::new(done);
    let cursor = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let first_error: Mutex<Option<GenerateError>> = Mutex::new(None);
    let frames_written = AtomicUsize::new(0);
    let workers = options.workers.clamp(1, pending.len().max(1));
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| {
                let mut renderer = match Renderer::new() {
                    Ok(r) => r,
                    Err(e) => {
                        failed.store(true, Ordering::SeqCst);
                        first_error.lock().expect("lock").get_or_insert(e.into());
                        return;
                    }
                };
                while !failed.load(Ordering::SeqCst) {
                    let next = cursor.fetch_add(1, Ordering::SeqCst);
                    let Some(&index) = pending.get(next) else {
                        break;
                    };
                    match write_pair(
                        out,
                        index,
                        options,
                        arm.as_ref(),
                        &mut renderer,
                        &frames_written,
                    ) {
                        Ok(pair) => {
                            let mut results = results.lock().expect("lock");
                            results.insert(index, pair);
                            progress(Progress {
                                pairs_done: results.len(),
                                pairs_total: total,
                                frames_written: frames_written.load(Ordering::Relaxed),
                            });
                        }
                        Err(e) => {
                            failed.store(true, Ordering::SeqCst);
                            first_error.lock().expect("lock").get_or_insert(e);
                        }
                    }
                }
            });
        }
    });
    if let Some(error) = first_error.into_inner().expect("lock") {
        return Err(error);
    }
    let results = results.into_inner().expect("lock");
    let mut files = FileHashes::new();
    let mut episodes = Vec::new();
    for (_, (pair, hashes)) in results {
        files.extend(hashes);
        episodes.push(pair);
    }
    let manifest = Manifest {
        format_version: layout::FORMAT_VERSION,
        alignsim_version: env!("CARGO_PKG_VERSION").to_string(),
        job: job_settings(options),
        shard: options.shard,
        episodes,
        files,
    };
    write_atomic(&manifest_path, &manifest.to_json())?;
    Ok(manifest)
}

/// Joins the shard manifests in `out` into `manifest.json` (then removes them). Every shard of
/// the job must be present and agree on the job settings.
pub fn merge(out: &Path) -> Result<Manifest, GenerateError> {
    let mut shards: Vec<Manifest> = Vec::new();
    for entry in std::fs::read_dir(out).map_err(|e| EpisodeError::io(out, e))? {
        let path = entry.map_err(|e| EpisodeError::io(out, e))?.path();
        let name = path
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .to_string();
        if name.starts_with("manifest.shard-") && name.ends_with(".json") {
            shards.push(Manifest::read(&path)?);
        }
    }
    let Some(first) = shards.first() else {
        return Err(GenerateError::Usage(format!(
            "{}: no manifest.shard-*.json to merge",
            out.display()
        )));
    };
    let count = first.shard.map_or(1, |s| s.count);
    let job = first.job.clone();
    let mut seen: Vec<u64> = Vec::new();
    for shard in &shards {
        if shard.job != job {
            return Err(GenerateError::Usage(format!(
                "shard {:?} was generated with different settings",
                shard.shard
            )));
        }
        match shard.shard {
            Some(s) if s.count == count => seen.push(s.index),
            other => {
                return Err(GenerateError::Usage(format!(
                    "shard manifest {other:?} does not belong to a {count}-shard job"
                )));
            }
        }
    }
    seen.sort_unstable();
    let missing: Vec<u64> = (0..count).filter(|i| !seen.contains(i)).collect();
    if !missing.is_empty() {
        return Err(GenerateError::Usage(format!(
            "{}: shards {missing:?} of {count} are missing",
            out.display()
        )));
    }
    let mut episodes: Vec<PairEntry> = shards.iter().flat_map(|s| s.episodes.clone()).collect();
    episodes.sort_by_key(|p| p.index);
    let files = shards.iter().flat_map(|s| s.files.clone()).collect();
    let manifest = Manifest {
        format_version: first.format_version,
        alignsim_version: first.alignsim_version.clone(),
        job,
        shard: None,
        episodes,
        files,
    };
    write_atomic(&out.join(layout::MANIFEST_FILE), &manifest.to_json())?;
    for s in 0..count {
        let path = out.join(manifest_name(Some(Shard { index: s, count })));
        std::fs::remove_file(&path).map_err(|e| EpisodeError::io(&path, e))?;
    }
    Ok(manifest)
}
