//! Writing a file whole: to a temporary beside it under a name no other writer uses,
//! synced, then renamed onto it. The path holds the old file or the new one, never a
//! part; two writers of the same file at once each leave a whole one (the last rename
//! wins); a file of the user's own named `<path>.partial` is never touched; and a path
//! that is a symbolic link has its target replaced, the link kept. A temporary that is
//! left behind (a crash between its creation and its rename) ends in `.partial`.

use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// How many symbolic links are followed before a path counts as a loop (Linux's own
/// limit, `MAXSYMLINKS`).
const MAX_LINKS: usize = 40;

/// The file a write to `path` replaces: `path` itself, or where its chain of symbolic
/// links ends (which need not exist yet).
pub fn target(path: &Path) -> io::Result<PathBuf> {
    let mut at = path.to_path_buf();
    for _ in 0..MAX_LINKS {
        match std::fs::symlink_metadata(&at) {
            Ok(m) if m.file_type().is_symlink() => {
                let next = std::fs::read_link(&at)?;
                at = match at.parent() {
                    Some(dir) if next.is_relative() => dir.join(next),
                    _ => next,
                };
            }
            _ => return Ok(at),
        }
    }
    Err(io::Error::other(format!(
        "{}: more than {MAX_LINKS} symbolic links",
        path.display()
    )))
}

/// A new, empty temporary file beside `target`, named `<target>.<pid>-<n>.partial`, and
/// its path: created afresh (never an existing file opened), so no two writers share one.
pub fn create_beside(target: &Path) -> io::Result<(PathBuf, File)> {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    loop {
        let mut name = target.as_os_str().to_owned();
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        name.push(format!(".{}-{n}.partial", std::process::id()));
        let tmp = PathBuf::from(name);
        match OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(f) => return Ok((tmp, f)),
            // Another process of the same id (a container's) left one: the next name.
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
}

/// Writes `path` whole ([`target`] of it) with what `write` puts into the temporary;
/// the temporary is removed where anything fails.
pub fn write_whole_with<E: From<io::Error>>(
    path: &Path,
    write: impl FnOnce(&mut File) -> Result<(), E>,
) -> Result<(), E> {
    let target = target(path)?;
    let (tmp, mut f) = create_beside(&target)?;
    let done = write(&mut f)
        .and_then(|()| f.sync_all().map_err(E::from))
        .and_then(|()| {
            drop(f);
            std::fs::rename(&tmp, &target).map_err(E::from)
        });
    if done.is_err() {
        // Best effort: the error being reported is the one that matters.
        let _ = std::fs::remove_file(&tmp);
    }
    done
}

/// Writes `bytes` to `path` whole.
pub fn write_whole(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_whole_with(path, |f| f.write_all(bytes))
}

/// Whether a file can be written whole at `path`: a temporary made beside its target and
/// removed (before a long build, so that a read-only place fails at once).
pub fn check_writable(path: &Path) -> io::Result<()> {
    let (tmp, f) = create_beside(&target(path)?)?;
    drop(f);
    std::fs::remove_file(tmp)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_link_s_target_is_replaced_and_a_user_s_partial_file_is_left_alone() {
        let dir = tempfile::tempdir().unwrap();
        let real = dir.path().join("real.json");
        let link = dir.path().join("link.json");
        std::os::unix::fs::symlink("real.json", &link).unwrap();
        // The link dangles: the write makes its target.
        write_whole(&link, b"one").unwrap();
        assert_eq!(std::fs::read(&real).unwrap(), b"one");
        assert!(std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());
        let mine = dir.path().join("real.json.partial");
        std::fs::write(&mine, b"the user's").unwrap();
        write_whole(&link, b"two").unwrap();
        assert_eq!(std::fs::read(&real).unwrap(), b"two");
        assert_eq!(std::fs::read(&mine).unwrap(), b"the user's");
        // Nothing else is left beside them.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
    }

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.json");
        std::fs::write(&path, b"old").unwrap();
        let failed = write_whole_with(&path, |f| {
            f.write_all(b"half")?;
            Err(io::Error::other("the encoder failed"))
        });
        assert_eq!(failed.unwrap_err().to_string(), "the encoder failed");
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn writers_of_one_file_at_once_each_leave_it_whole() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.json");
        let bodies: Vec<Vec<u8>> = (0..8u8).map(|k| vec![k; 100_000]).collect();
        std::thread::scope(|s| {
            for b in &bodies {
                let path = &path;
                s.spawn(move || {
                    for _ in 0..20 {
                        check_writable(path).unwrap();
                        write_whole(path, b).unwrap();
                    }
                });
            }
        });
        let got = std::fs::read(&path).unwrap();
        assert!(bodies.contains(&got));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn a_loop_of_links_is_an_error_not_a_hang() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        std::os::unix::fs::symlink(&b, &a).unwrap();
        std::os::unix::fs::symlink(&a, &b).unwrap();
        let e = write_whole(&a, b"x").unwrap_err().to_string();
        assert!(e.contains("symbolic links"), "{e}");
    }
}
