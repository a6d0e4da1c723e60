//! Crash-safe file output shared by every layer that writes: a reader never sees a
//! half-written file.

use std::path::Path;

/// A file that could not be written.
#[derive(Debug, thiserror::Error)]
#[error("cannot write {path}: {source}")]
pub struct WriteError {
    pub path: String,
    pub source: std::io::Error,
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    write_via(path, bytes, "")
}

/// [`write_atomic`] for files several writers may produce at once with the same content (cache
/// entries): each writer uses its own temporary name, and the last rename wins.
pub fn write_atomic_shared(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let unique = NEXT.fetch_add(1, Ordering::Relaxed);
    write_via(path, bytes, &format!(".{}-{unique}", std::process::id()))
}

/// Writes through `.NAME{tag}.partial` beside `path`, then renames.
fn write_via(path: &Path, bytes: &[u8], tag: &str) -> Result<(), WriteError> {
    let error = |source| WriteError {
        path: path.display().to_string(),
        source,
    };
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let temporary = path.with_file_name(format!(".{file_name}{tag}.partial"));
    std::fs::write(&temporary, bytes).map_err(error)?;
    std::fs::rename(&temporary, path).map_err(error)
}

/// Bytes of every file under `dir`, recursively (0 for what cannot be read).
pub fn dir_bytes(dir: &Path) -> u64 {
    walkdir::WalkDir::new(dir)
        .into_iter()
        .flatten()
        .filter(|e| e.file_type().is_file())
        .map(|e| e.metadata().map_or(0, |m| m.len()))
        .sum()
}

/// The folder alignsim's shared caches live in: `$ALIGNSIM_CACHE`, else `~/.cache/alignsim`
/// (`None` without either variable).
pub fn cache_root() -> Option<std::path::PathBuf> {
    std::env::var_os("ALIGNSIM_CACHE")
        .map(std::path::PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| Path::new(&h).join(".cache/alignsim")))
}
