//! Writing a file whole: to a temporary beside it under a name no other writer uses,
//! synced, then renamed onto it. The path holds the old file or the new one, never a
//! part; two writers of the same file at once each leave a whole one (the last rename
//! wins); a file of the user's own named `<path>.partial` is never touched; a path that
//! is a symbolic link has its target replaced, the link kept; and anything but a regular
//! file (a device, a pipe) is refused. A temporary that is left behind (a crash between
//! its creation and its rename) ends in `.partial`, and [`remove_stale`] clears it.

use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// How many symbolic links are followed before a path counts as a loop (Linux's own
/// limit, `MAXSYMLINKS`).
const MAX_LINKS: usize = 40;

/// The file a write to `path` replaces: `path` itself, or where its chain of symbolic
/// links ends (which need not exist yet). Anything there but a regular file is refused:
/// a device or a pipe would be replaced by the file (as root, `/dev/null` itself).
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
            Ok(m) if !m.is_file() => {
                let linked = if at == path {
                    String::new()
                } else {
                    format!(" (where {} leads)", path.display())
                };
                return Err(io::Error::other(format!(
                    "{}{linked} is not a regular file: it is not written over",
                    at.display()
                )));
            }
            _ => return Ok(at),
        }
    }
    Err(io::Error::other(format!(
        "{}: more than {MAX_LINKS} symbolic links",
        path.display()
    )))
}

/// How many names [`create_beside`] tries before it gives up.
const MAX_TRIES: u32 = 1000;

/// A new, empty temporary file beside `target`, named `<target>.<pid>-<n>.partial`, and
/// its path: created afresh (never an existing file opened), so no two writers share one.
pub fn create_beside(target: &Path) -> io::Result<(PathBuf, File)> {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    for _ in 0..MAX_TRIES {
        let mut name = target.as_os_str().to_owned();
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        name.push(format!(".{}-{n}.partial", std::process::id()));
        let tmp = PathBuf::from(name);
        match OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(f) => return Ok((tmp, f)),
            // Another process of the same id (a container's) left one: the next name.
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
            Err(e) => {
                return Err(io::Error::new(
                    e.kind(),
                    format!("cannot create a file beside {}: {e}", target.display()),
                ))
            }
        }
    }
    Err(io::Error::other(format!(
        "no free temporary name beside {} in {MAX_TRIES} tries",
        target.display()
    )))
}

/// Renames the written, synced temporary `tmp` onto `target`, keeping the mode of a file
/// there, and syncs the directory, so that the rename itself outlasts a power cut.
pub fn replace(tmp: &Path, target: &Path) -> io::Result<()> {
    if let Ok(m) = std::fs::metadata(target) {
        std::fs::set_permissions(tmp, m.permissions())?;
    }
    std::fs::rename(tmp, target)?;
    let dir = match target.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    File::open(dir)?.sync_all()
}

/// Removes what writers of `target` that no longer run left beside it (a crash between a
/// temporary's creation and its rename): `<target>.<pid>-<n>.partial` of a pid without a
/// process. Linux only (`/proc`); elsewhere nothing is removed.
pub fn remove_stale(target: &Path) {
    let (Some(dir), Some(name)) = (target.parent(), target.file_name()) else {
        return;
    };
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    if !Path::new("/proc/self").exists() {
        return;
    }
    let prefix = format!("{}.", name.to_string_lossy());
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = file
            .strip_prefix(&prefix)
            .and_then(|r| r.strip_suffix(".partial"))
            .and_then(|r| r.split_once('-'))
            .and_then(|(pid, n)| n.parse::<u64>().is_ok().then_some(pid))
            .and_then(|pid| pid.parse::<u32>().ok())
        else {
            continue;
        };
        if !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_file(e.path());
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
            replace(&tmp, &target).map_err(E::from)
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
    fn a_device_or_a_pipe_is_never_written_over_even_through_a_link() {
        use std::os::unix::fs::FileTypeExt;
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("null.map");
        std::os::unix::fs::symlink("/dev/null", &link).unwrap();
        let e = write_whole(&link, b"x").unwrap_err().to_string();
        assert!(
            e.contains("/dev/null") && e.contains("not a regular file"),
            "{e}"
        );
        assert!(std::fs::metadata("/dev/null")
            .unwrap()
            .file_type()
            .is_char_device());
        let e = check_writable(Path::new("/dev/null"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a regular file"), "{e}");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn a_replaced_file_keeps_its_mode_and_a_dead_writer_s_temporary_is_removed() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("basis.bank");
        std::fs::write(&path, b"old").unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        write_whole(&path, b"new").unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600);
        // A pid far above Linux's largest (4 194 304) runs no process; ours does.
        let dead = dir.path().join("basis.bank.4294967295-0.partial");
        let live = dir
            .path()
            .join(format!("basis.bank.{}-7.partial", std::process::id()));
        let other = dir.path().join("basis.bank.partial");
        for p in [&dead, &live, &other] {
            std::fs::write(p, b"").unwrap();
        }
        remove_stale(&path);
        assert!(!dead.exists() && live.exists() && other.exists());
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
