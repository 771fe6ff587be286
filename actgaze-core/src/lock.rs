//! Exclusive ownership of an output directory by one process: [`DirLock`] is a lock file
//! (`.actgaze.lock`, holding the owner's process id) created atomically (`create_new`) when a
//! job starts and removed when it ends, so that a second `train`, `eval`, `reproduce` or `demos`
//! on the same directory refuses at once instead of interleaving its files with the first's.
//!
//! A lock whose process no longer runs (the job was killed) is stale: it is taken over and
//! the takeover is reported ([`DirLock::stale`]), never ignored in silence. Whether a process
//! runs is read from `/proc/<pid>`; where there is no `/proc`, a lock is treated as held.
//! Also here: [`clear_temporaries`], which removes the temporary files that a killed process's
//! atomic writes ([`crate::run::atomic_write`]) left behind.
//!
//! ```
//! use actgaze_core::lock::DirLock;
//!
//! let dir = std::env::temp_dir().join(format!("actgaze-lock-doc-{}", std::process::id()));
//! let lock = DirLock::acquire(&dir)?;
//! assert!(lock.stale().is_none());
//! // A second job on the same directory refuses, naming the owner.
//! let err = DirLock::acquire(&dir).unwrap_err();
//! assert!(err.to_string().contains(&std::process::id().to_string()));
//! drop(lock);
//! assert!(!dir.exists(), "a directory the lock created is removed again when left empty");
//! # Ok::<(), actgaze_core::CoreError>(())
//! ```

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{CoreError, Result};
use crate::io::IoContext;

/// The lock file's name inside the locked directory.
pub const LOCK_FILE: &str = ".actgaze.lock";

/// An exclusive lock on a directory, held until dropped.
#[derive(Debug)]
pub struct DirLock {
    file: PathBuf,
    created: Option<PathBuf>,
    stale: Option<u32>,
}

impl DirLock {
    /// Takes the lock on `dir`, creating the directory when it does not exist (a directory
    /// created here is removed again on drop if the job left it empty).
    ///
    /// # Errors
    /// [`CoreError::Locked`] when another running process holds the lock (or a lock file
    /// cannot be read as one); [`CoreError::Io`] naming the file that cannot be created.
    pub fn acquire(dir: &Path) -> Result<DirLock> {
        let created = (!dir.exists()).then(|| dir.to_path_buf());
        crate::io::create_dir_all(dir)?;
        let file = dir.join(LOCK_FILE);
        let mut lock = DirLock {
            file,
            created,
            stale: None,
        };
        if lock.try_create()? {
            return Ok(lock);
        }
        match read_owner(&lock.file) {
            Some(pid) if !is_running(pid) => {
                // Moved aside before it is removed, so that of two processes taking over the
                // same stale lock only one removes it, and none removes a fresh one.
                let aside = lock
                    .file
                    .with_extension(format!("stale.{}", std::process::id()));
                if std::fs::rename(&lock.file, &aside).is_ok() {
                    if read_owner(&aside) == Some(pid) {
                        std::fs::remove_file(&aside).io("remove", &aside)?;
                    } else {
                        // Someone else's fresh lock: put it back (no-clobber) and refuse.
                        let _ = std::fs::hard_link(&aside, &lock.file);
                        let _ = std::fs::remove_file(&aside);
                    }
                }
                if lock.try_create()? {
                    lock.stale = Some(pid);
                    return Ok(lock);
                }
                Err(lock.held())
            }
            _ => Err(lock.held()),
        }
    }

    /// The process id of a dead process whose stale lock this one took over, if any: the
    /// caller reports it (that process's job was interrupted).
    pub fn stale(&self) -> Option<u32> {
        self.stale
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.file
    }

    /// Creates the lock file with this process's id; false when it exists.
    fn try_create(&mut self) -> Result<bool> {
        let opened = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&self.file);
        let mut f = match opened {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => return Ok(false),
            Err(e) => return Err(crate::io::IoError::new("create", &self.file, e).into()),
        };
        let written = writeln!(f, "{}", std::process::id()).and_then(|()| f.sync_all());
        if let Err(e) = written {
            drop(f);
            let _ = std::fs::remove_file(&self.file);
            return Err(crate::io::IoError::new("write", &self.file, e).into());
        }
        Ok(true)
    }

    /// The error for a lock that another process holds (or a lock file that is not one).
    fn held(&self) -> CoreError {
        let dir = self
            .file
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        CoreError::Locked {
            dir,
            file: self.file.clone(),
            owner: read_owner(&self.file),
        }
    }
}

impl Drop for DirLock {
    fn drop(&mut self) {
        // Only our own lock file: a lock that was taken over in between is not removed.
        if read_owner(&self.file) == Some(std::process::id()) {
            let _ = std::fs::remove_file(&self.file);
        }
        if let Some(dir) = &self.created {
            // Fails, as it should, unless the job left the directory empty.
            let _ = std::fs::remove_dir(dir);
        }
    }
}

/// The process id recorded in a lock file, or `None` when it cannot be read as one.
fn read_owner(file: &Path) -> Option<u32> {
    std::fs::read_to_string(file).ok()?.trim().parse().ok()
}

/// Whether process `pid` runs (read from `/proc`; without `/proc` every process counts as
/// running, so that a lock is never taken from a live job).
pub fn is_running(pid: u32) -> bool {
    if !Path::new("/proc/self").exists() {
        return true;
    }
    Path::new(&format!("/proc/{pid}")).exists()
}

/// Removes the temporary files of atomic writes (`.NAME.PID.tmp`) in `dir` and in its
/// subdirectories that are not locked themselves, whose process no longer runs: what a
/// process killed or failed mid-write left. Call it while holding `dir`'s [`DirLock`].
/// Returns the files removed.
///
/// # Errors
/// [`CoreError::Io`] naming a directory that cannot be listed or a file that cannot be
/// removed.
pub fn clear_temporaries(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut removed = Vec::new();
    clear_in(dir, true, &mut removed)?;
    Ok(removed)
}

fn clear_in(dir: &Path, descend: bool, removed: &mut Vec<PathBuf>) -> Result<()> {
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(crate::io::IoError::new("list", dir, e).into()),
    };
    for entry in entries {
        let entry = entry.io("list", dir)?;
        let path = entry.path();
        let kind = entry.file_type().io("list", &path)?;
        if kind.is_dir() {
            if descend && !path.join(LOCK_FILE).exists() {
                clear_in(&path, false, removed)?;
            }
        } else if let Some(pid) = temporary_owner(&entry.file_name().to_string_lossy())
            && !is_running(pid)
        {
            std::fs::remove_file(&path).io("remove", &path)?;
            removed.push(path);
        }
    }
    Ok(())
}

/// The writer's process id of an atomic write's temporary file name `.NAME.PID.tmp`.
fn temporary_owner(name: &str) -> Option<u32> {
    let inner = name.strip_prefix('.')?.strip_suffix(".tmp")?;
    let (_, pid) = inner.rsplit_once('.')?;
    pid.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("actgaze-{name}-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        dir
    }

    /// A process id that runs nowhere: above the kernel's maximum (`pid_max` is at most 2^22).
    const DEAD: u32 = 4_000_000_000;

    #[test]
    fn a_second_lock_on_the_directory_refuses_and_the_first_is_released_on_drop() {
        let dir = scratch("lock-twice");
        std::fs::create_dir_all(&dir).expect("dir");
        let lock = DirLock::acquire(&dir).expect("first");
        assert_eq!(read_owner(lock.path()), Some(std::process::id()));
        let err = DirLock::acquire(&dir).expect_err("second");
        let text = err.to_string();
        assert!(
            matches!(err, CoreError::Locked { owner: Some(pid), .. } if pid == std::process::id()),
            "{text}"
        );
        assert!(text.contains(&dir.display().to_string()), "{text}");
        drop(lock);
        assert!(!dir.join(LOCK_FILE).exists());
        assert!(dir.is_dir(), "a directory that existed before stays");
        let again = DirLock::acquire(&dir).expect("free again");
        assert!(again.stale().is_none());
        drop(again);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_stale_lock_of_a_dead_process_is_taken_over_and_reported() {
        let dir = scratch("lock-stale");
        std::fs::create_dir_all(&dir).expect("dir");
        std::fs::write(dir.join(LOCK_FILE), format!("{DEAD}\n")).expect("stale lock");
        let lock = DirLock::acquire(&dir).expect("taken over");
        assert_eq!(lock.stale(), Some(DEAD));
        assert_eq!(read_owner(lock.path()), Some(std::process::id()));
        drop(lock);
        let names: Vec<_> = std::fs::read_dir(&dir).expect("list").collect();
        assert!(names.is_empty(), "nothing left behind: {names:?}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_lock_file_that_names_no_process_is_not_taken_over() {
        let dir = scratch("lock-garbage");
        std::fs::create_dir_all(&dir).expect("dir");
        std::fs::write(dir.join(LOCK_FILE), "not a pid").expect("lock");
        let err = DirLock::acquire(&dir).expect_err("unreadable lock");
        assert!(
            matches!(err, CoreError::Locked { owner: None, .. }),
            "{err}"
        );
        assert!(err.to_string().contains(LOCK_FILE), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn temporaries_of_dead_writers_are_cleared_and_others_kept() {
        let dir = scratch("lock-tmp");
        let sub = dir.join("report-heatmaps");
        std::fs::create_dir_all(&sub).expect("dirs");
        let dead = dir.join(format!(".stage1.safetensors.{DEAD}.tmp"));
        let dead_sub = sub.join(format!(".a.png.{DEAD}.tmp"));
        let live = dir.join(format!(".stage1.json.{}.tmp", std::process::id()));
        let other = dir.join("stage1.safetensors");
        for f in [&dead, &dead_sub, &live, &other] {
            std::fs::write(f, b"x").expect("file");
        }
        let mut removed = clear_temporaries(&dir).expect("clear");
        removed.sort();
        let mut expected = vec![dead.clone(), dead_sub.clone()];
        expected.sort();
        assert_eq!(removed, expected);
        assert!(live.exists() && other.exists());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn temporary_names_parse() {
        assert_eq!(temporary_owner(".stage1.safetensors.2922.tmp"), Some(2922));
        assert_eq!(temporary_owner("stage1.safetensors.2922.tmp"), None);
        assert_eq!(temporary_owner(".x.tmp"), None);
        assert_eq!(temporary_owner(".x.abc.tmp"), None);
    }
}
