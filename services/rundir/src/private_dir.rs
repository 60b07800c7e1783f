//! Run directories as safe as the IPC directory: a run writes only into a directory that is
//! ours and that nobody else may write to (so nobody can plant a symlink or swap a file in it
//! while we run), and it creates its files without following a symlink and without taking over
//! one that is already there.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

/// Why a run directory or one of its files was refused.
#[derive(Debug, thiserror::Error)]
pub enum PrivateDirError {
    /// The directory (or the path) is not ours, or others may write to it.
    #[error(
        "run directory {} is not safe to use: owned by uid {owner} with mode {mode:o} (expected \
         a directory of uid {expected_owner} that nobody else may write to: chmod go-w, or \
         another --out)",
        path.display()
    )]
    NotPrivate {
        /// The directory.
        path: PathBuf,
        /// Its owner.
        owner: u32,
        /// Its permission bits.
        mode: u32,
        /// Our uid.
        expected_owner: u32,
    },
    /// The path is a symbolic link or not a directory.
    #[error("run directory {} is not a directory (a symbolic link, or a file): refused", path.display())]
    NotADirectory {
        /// The path.
        path: PathBuf,
    },
    /// An OS error on the path.
    #[error("{action} {}", path.display())]
    Io {
        /// What was being done.
        action: &'static str,
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Why a secret file (a users file, a password file) was refused.
#[derive(Debug, thiserror::Error)]
pub enum PrivateFileError {
    /// Others may read or write it, or another user owns it.
    #[error(
        "{field} = {}: owned by uid {owner} with mode {mode:o}: expected a file of uid          {expected_owner} that only its owner may read (chmod 600)",
        path.display()
    )]
    NotPrivate {
        /// The key or option that names it.
        field: String,
        /// The file.
        path: PathBuf,
        /// Its owner.
        owner: u32,
        /// Its permission bits.
        mode: u32,
        /// Our uid.
        expected_owner: u32,
    },
    /// A symbolic link, a directory, a device: not a regular file.
    #[error("{field} = {}: not a regular file (a symbolic link is refused)", path.display())]
    NotAFile {
        /// The key or option that names it.
        field: String,
        /// The path.
        path: PathBuf,
    },
    /// It could not be read.
    #[error("{field} = {}: {source}", path.display())]
    Read {
        /// The key or option that names it.
        field: String,
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Reads the secret file `path` (named by `field` in errors): opened without following a link,
/// and only when it is a regular file owned by this process's uid that neither group nor others
/// may read or write (as `ssh` wants of a private key), checked on the file opened.
pub fn read_private_file(field: &str, path: &Path) -> Result<String, PrivateFileError> {
    use std::io::Read as _;
    let read_error = |source| PrivateFileError::Read {
        field: field.to_owned(),
        path: path.to_owned(),
        source,
    };
    let opened = OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW)
        .open(path);
    let mut file = match opened {
        Ok(file) => file,
        // O_NOFOLLOW on a link: ELOOP.
        Err(e) if e.raw_os_error() == Some(libc::ELOOP) => {
            return Err(PrivateFileError::NotAFile {
                field: field.to_owned(),
                path: path.to_owned(),
            });
        }
        Err(e) => return Err(read_error(e)),
    };
    let meta = file.metadata().map_err(read_error)?;
    if !meta.file_type().is_file() {
        return Err(PrivateFileError::NotAFile {
            field: field.to_owned(),
            path: path.to_owned(),
        });
    }
    let (owner, mode) = (meta.uid(), meta.mode() & 0o7777);
    if owner != effective_uid() || mode & 0o077 != 0 {
        return Err(PrivateFileError::NotPrivate {
            field: field.to_owned(),
            path: path.to_owned(),
            owner,
            mode,
            expected_owner: effective_uid(),
        });
    }
    let mut text = String::new();
    file.read_to_string(&mut text).map_err(read_error)?;
    Ok(text)
}

fn effective_uid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// Checks that `dir` is a directory (not a symbolic link) owned by this process's uid that
/// neither group nor others may write to.
pub fn check_private_dir(dir: &Path) -> Result<(), PrivateDirError> {
    let meta = std::fs::symlink_metadata(dir).map_err(|source| PrivateDirError::Io {
        action: "reading",
        path: dir.to_owned(),
        source,
    })?;
    if !meta.file_type().is_dir() {
        return Err(PrivateDirError::NotADirectory {
            path: dir.to_owned(),
        });
    }
    let (owner, mode) = (meta.uid(), meta.mode() & 0o7777);
    if owner != effective_uid() || mode & 0o022 != 0 {
        return Err(PrivateDirError::NotPrivate {
            path: dir.to_owned(),
            owner,
            mode,
            expected_owner: effective_uid(),
        });
    }
    Ok(())
}

/// Creates `dir` if it is missing (mode 0750; its parents as `create_dir_all` does), then
/// [`check_private_dir`]: a directory another user created first, or made writable to others,
/// is refused by name, and nothing is written into it.
pub fn prepare_private_dir(dir: &Path) -> Result<(), PrivateDirError> {
    if std::fs::symlink_metadata(dir).is_err() {
        if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|source| PrivateDirError::Io {
                action: "creating",
                path: parent.to_owned(),
                source,
            })?;
        }
        let made = std::fs::DirBuilder::new().mode(0o750).create(dir);
        if let Err(source) = made
            && source.kind() != std::io::ErrorKind::AlreadyExists
        {
            return Err(PrivateDirError::Io {
                action: "creating",
                path: dir.to_owned(),
                source,
            });
        }
    }
    check_private_dir(dir)
}

/// Creates `path` as a new file: never through a symbolic link (`O_NOFOLLOW`), never onto a
/// file that is there (`O_EXCL`): a file left by an earlier run is removed first (removing a
/// link removes the link, not what it points to).
pub fn create_new(path: &Path) -> std::io::Result<File> {
    match std::fs::remove_file(path) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(e),
    }
    OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o644)
        .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
        .open(path)
}

/// Replaces `path` with `bytes` as a whole: written to a new temporary file beside it
/// ([`create_new`]), then renamed over it (a rename replaces a link itself, never its target).
pub fn replace_file(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut tmp_name = path.as_os_str().to_owned();
    tmp_name.push(".tmp");
    let tmp = PathBuf::from(tmp_name);
    // No fsync: the ledger is replaced every 200 ms, as `std::fs::write` did before.
    create_new(&tmp)?.write_all(bytes)?;
    std::fs::rename(&tmp, path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn a_secret_file_is_read_only_when_it_is_ours_alone_and_no_link() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("users");
        std::fs::write(&file, "operator:pw\n").unwrap();
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(read_private_file("users", &file).unwrap(), "operator:pw\n");
        for mode in [0o644, 0o640, 0o604, 0o660] {
            std::fs::set_permissions(&file, std::fs::Permissions::from_mode(mode)).unwrap();
            let err = read_private_file("requests.dictionary_file", &file)
                .unwrap_err()
                .to_string();
            assert!(err.contains("requests.dictionary_file"), "{err}");
            assert!(err.contains(&format!("mode {mode:o}")), "{err}");
            assert!(err.contains("chmod 600"), "{err}");
        }
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o400)).unwrap();
        assert!(read_private_file("users", &file).is_ok());
        let link = dir.path().join("link");
        std::os::unix::fs::symlink(&file, &link).unwrap();
        let err = read_private_file("users", &link).unwrap_err().to_string();
        assert!(err.contains("symbolic link"), "{err}");
        let err = read_private_file("users", dir.path())
            .unwrap_err()
            .to_string();
        assert!(err.contains("not a regular file"), "{err}");
        let err = read_private_file("users", &dir.path().join("none"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("none"), "{err}");
    }

    #[test]
    fn only_our_own_private_directory_is_used() {
        let base = tempfile::tempdir().unwrap();
        let dir = base.path().join("a/b/run");
        prepare_private_dir(&dir).unwrap();
        assert_eq!(std::fs::metadata(&dir).unwrap().mode() & 0o777, 0o750);
        // Writable by others: refused by name, with its mode.
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o777)).unwrap();
        let err = prepare_private_dir(&dir).unwrap_err().to_string();
        assert!(
            err.contains(&dir.display().to_string()) && err.contains("mode 777"),
            "{err}"
        );
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
        prepare_private_dir(&dir).unwrap();
        // A symbolic link to a directory is no run directory.
        let link = base.path().join("link");
        std::os::unix::fs::symlink(&dir, &link).unwrap();
        assert!(matches!(
            prepare_private_dir(&link),
            Err(PrivateDirError::NotADirectory { .. })
        ));
    }

    #[test]
    fn files_are_never_written_through_a_planted_link() {
        let base = tempfile::tempdir().unwrap();
        let victim = base.path().join("victim");
        std::fs::write(&victim, "precious").unwrap();
        let planted = base.path().join("summary.json");
        std::os::unix::fs::symlink(&victim, &planted).unwrap();
        replace_file(&planted, b"{}").unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
        assert_eq!(std::fs::read_to_string(&planted).unwrap(), "{}");
        assert!(
            !std::fs::symlink_metadata(&planted)
                .unwrap()
                .file_type()
                .is_symlink()
        );
        std::os::unix::fs::symlink(&victim, &planted).ok();
        let _ = std::fs::remove_file(&planted);
        std::os::unix::fs::symlink(&victim, &planted).unwrap();
        let mut file = create_new(&planted).unwrap();
        file.write_all(b"new").unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
    }
}
