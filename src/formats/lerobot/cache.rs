//! `--data lerobot:LRDIR`: a LeRobot v3 dataset read through a content-addressed import. The
//! first use imports it ([`super::import`], PNG colour frames) into
//! `<cache>/lerobot/<digest>`, where the digest is the SHA-256 of every file's relative path,
//! size and bytes; later uses with the same files reuse that folder, and any changed, added or
//! removed file gives a new digest, so a stale import is never read. Two processes importing
//! the same dataset at once each write their own folder; the first rename wins and the other
//! is removed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use sha2::{Digest, Sha256};

use super::{ImportOptions, ImportSummary, LeRobotError, import, import::IMPORT_FILE};
use crate::formats::episode::ImageFormat;

/// Bumped when the import's output changes, so older cached imports are not reused.
const IMPORT_LAYOUT: &str = "alignsim lerobot import 1";

/// Where a dataset's cached import lives, and whether this call made it.
#[derive(Clone, Debug)]
pub struct CachedImport {
    /// The episode folder the import wrote.
    pub folder: PathBuf,
    /// SHA-256 (hex) of the dataset's files: what identifies its contents.
    pub digest: String,
    /// What the import wrote, when this call imported (`None`: reused).
    pub imported: Option<ImportSummary>,
}

/// SHA-256 (hex) of the import layout and of every file under `lrdir` (sorted relative path,
/// size, bytes); computed once per folder per process.
pub fn dataset_digest(lrdir: &Path) -> Result<String, LeRobotError> {
    static KNOWN: Mutex<BTreeMap<PathBuf, String>> = Mutex::new(BTreeMap::new());
    let key = lrdir.canonicalize().unwrap_or_else(|_| lrdir.to_path_buf());
    if let Some(d) = KNOWN.lock().unwrap_or_else(|p| p.into_inner()).get(&key) {
        return Ok(d.clone());
    }
    let mut hasher = Sha256::new();
    hasher.update(IMPORT_LAYOUT.as_bytes());
    for entry in walkdir::WalkDir::new(lrdir)
        .follow_links(true)
        .sort_by_file_name()
    {
        let entry = entry.map_err(|e| LeRobotError::Invalid(format!("--data lerobot:{e}")))?;
        if entry.file_type().is_dir() {
            continue;
        }
        let path = entry.path();
        let error = |e: std::io::Error| LeRobotError::Invalid(format!("{}: {e}", path.display()));
        let mut file = std::fs::File::open(path).map_err(error)?;
        let size = file.metadata().map_err(error)?.len();
        let relative = path.strip_prefix(lrdir).unwrap_or(path);
        let name = relative.to_string_lossy();
        hasher.update((name.len() as u64).to_le_bytes());
        hasher.update(name.as_bytes());
        hasher.update(size.to_le_bytes());
        std::io::copy(&mut file, &mut hasher).map_err(error)?;
    }
    let digest = format!("{:x}", hasher.finalize());
    KNOWN
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .insert(key, digest.clone());
    Ok(digest)
}

/// The cached import of `lrdir` under `cache_root` (see the module docs), importing it first
/// when there is none. `progress(done, total)` is called per episode of a fresh import.
pub fn cached_import(
    lrdir: &Path,
    cache_root: &Path,
    progress: &dyn Fn(usize, usize),
) -> Result<CachedImport, LeRobotError> {
    if !lrdir.join("meta/info.json").is_file() {
        return Err(LeRobotError::Invalid(format!(
            "--data lerobot:{}: no meta/info.json (not a LeRobot dataset)",
            lrdir.display()
        )));
    }
    let digest = dataset_digest(lrdir)?;
    let parent = cache_root.join("lerobot");
    let folder = parent.join(&digest[..32]);
    if folder.join(IMPORT_FILE).is_file() {
        return Ok(CachedImport {
            folder,
            digest,
            imported: None,
        });
    }
    std::fs::create_dir_all(&parent)
        .map_err(|e| LeRobotError::Invalid(format!("{}: {e}", parent.display())))?;
    let own = parent.join(format!("{}.{}", &digest[..32], std::process::id()));
    // A folder of this process's id is left from a killed run of an earlier process.
    let _ = std::fs::remove_dir_all(&own);
    let summary = import(
        lrdir,
        &own,
        &ImportOptions {
            image_format: ImageFormat::Png,
        },
        progress,
    )?;
    if std::fs::rename(&own, &folder).is_err() {
        // Another process finished first; its import has the same contents.
        let _ = std::fs::remove_dir_all(&own);
        if !folder.join(IMPORT_FILE).is_file() {
            return Err(LeRobotError::Invalid(format!(
                "cannot move the import to {}",
                folder.display()
            )));
        }
    }
    Ok(CachedImport {
        folder,
        digest,
        imported: Some(summary),
    })
}
