//! Every directory and file an instance opens is its user's alone, checked before use.
//!
//! Another local user must not be able to make a stack fail to start, or run it on a segment they
//! can write, by creating its files first: the shared-memory names are predictable
//! (`/dev/shm/wmr_<instance>_...`), and so is any directory in `/tmp`. So:
//!
//! - **The IPC directory** (iceoryx2's node and service files, the instance locks) lives where
//!   other users cannot create it ([`ipc_root_dir`]: `$WMR_IPC_DIR`, else
//!   `$XDG_RUNTIME_DIR/wmr-rt`, else `/run/wmr-rt` for root, `/run/user/<uid>/wmr-rt` where it
//!   exists, and only then `/tmp/wmr-rt-<uid>`), is created 0700, and is refused when it (or a
//!   subdirectory) is a symlink, belongs to another user or can be written by others.
//! - **The instance's `/dev/shm` files** are refused when one belongs to another user or can be
//!   written by others ([`check_instance_segments`]), before a node is created and again after
//!   (closing the window between the check and iceoryx2's open). The node counter, which
//!   iceoryx2 creates 0666 on purpose, is made 0600 first when it is ours.
//!
//! The errors name the path, its owner and its mode.

use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// Where shared memory lives on Linux.
pub const SHM_DIR: &str = "/dev/shm";

/// Why a directory or file was refused.
#[derive(Debug, thiserror::Error)]
pub enum OwnershipError {
    /// The IPC directory (or a directory in it) belongs to another user, is a symlink, or others
    /// can write it.
    #[error(
        "{} is not safe to use: {} (the stack uses an IPC directory only when it is its user's \
         alone, not a symlink, writable by nobody else): remove it, or set WMR_IPC_DIR to a \
         directory of yours",
        path.display(), describe(*owner, *mode, *symlink)
    )]
    UnsafeDirectory {
        /// The directory.
        path: PathBuf,
        /// Its owner's uid.
        owner: u32,
        /// Its mode bits.
        mode: u32,
        /// It is a symbolic link.
        symlink: bool,
    },
    /// A shared-memory file of the instance belongs to another user, or others can write it.
    #[error(
        "{} is not safe to use: {}; another user created this instance's shared memory, or made \
         it writable: the stack refuses to run on it (remove it as root, or use another --instance)",
        path.display(), describe(*owner, *mode, false)
    )]
    UnsafeFile {
        /// The file.
        path: PathBuf,
        /// Its owner's uid.
        owner: u32,
        /// Its mode bits.
        mode: u32,
    },
    /// The IPC directory could not be created or read.
    #[error("cannot use the IPC directory {}", path.display())]
    Io {
        /// The directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// "belongs to another user (uid 1001, alice) with mode 777" or "has mode 777".
fn describe(owner: u32, mode: u32, symlink: bool) -> String {
    let kind = if symlink { "a symlink that " } else { "" };
    if owner == effective_uid() {
        format!("{kind}has mode {mode:03o}, writable by other users")
    } else {
        format!(
            "{kind}belongs to another user (uid {owner}{}) with mode {mode:03o}, not to uid {}",
            user_name(owner)
                .map(|n| format!(", {n}"))
                .unwrap_or_default(),
            effective_uid()
        )
    }
}

/// The effective uid of this process.
pub fn effective_uid() -> u32 {
    // SAFETY: geteuid cannot fail.
    unsafe { libc::geteuid() }
}

/// The login name of `uid`, if the password database has one.
pub fn user_name(uid: u32) -> Option<String> {
    let mut buffer = vec![0 as libc::c_char; 4096];
    // SAFETY: a zeroed passwd is a valid out-parameter for getpwuid_r.
    let mut entry: libc::passwd = unsafe { std::mem::zeroed() };
    let mut result = std::ptr::null_mut();
    // SAFETY: every pointer is valid for the call; the buffer outlives the use of `entry`.
    let rc = unsafe {
        libc::getpwuid_r(
            uid,
            &mut entry,
            buffer.as_mut_ptr(),
            buffer.len(),
            &mut result,
        )
    };
    if rc != 0 || result.is_null() || entry.pw_name.is_null() {
        return None;
    }
    // SAFETY: getpwuid_r succeeded: pw_name is a NUL-terminated string inside `buffer`.
    let name = unsafe { std::ffi::CStr::from_ptr(entry.pw_name) };
    Some(name.to_string_lossy().into_owned())
}

/// Directory of iceoryx2's node and service files and of the instance locks, with a trailing
/// `/`: `$WMR_IPC_DIR` if set; else `$XDG_RUNTIME_DIR/wmr-rt` (the user's runtime directory,
/// which only they can create in); else `/run/wmr-rt` for root; else `/run/user/<uid>/wmr-rt`
/// where `/run/user/<uid>` is ours; else `/tmp/wmr-rt-<uid>` (0700, checked before use like all
/// of them). One per user: iceoryx2 makes its files owner-only.
pub fn ipc_root_dir() -> String {
    let with_slash = |dir: String| {
        if dir.ends_with('/') {
            dir
        } else {
            format!("{dir}/")
        }
    };
    if let Ok(dir) = std::env::var("WMR_IPC_DIR")
        && !dir.is_empty()
    {
        return with_slash(dir);
    }
    if let Ok(dir) = std::env::var("XDG_RUNTIME_DIR")
        && dir.starts_with('/')
    {
        return with_slash(format!("{}/wmr-rt", dir.trim_end_matches('/')));
    }
    let uid = effective_uid();
    if uid == 0 {
        return "/run/wmr-rt/".to_owned();
    }
    let run_user = PathBuf::from(format!("/run/user/{uid}"));
    if std::fs::symlink_metadata(&run_user).is_ok_and(|m| m.is_dir() && m.uid() == uid) {
        return format!("{}/wmr-rt/", run_user.display());
    }
    format!("/tmp/wmr-rt-{uid}/")
}

/// Checks that `path` is a directory of ours that nobody else can write (not a symlink).
fn check_directory(path: &Path, meta: &std::fs::Metadata) -> Result<(), OwnershipError> {
    let symlink = meta.file_type().is_symlink();
    if symlink || meta.uid() != effective_uid() || meta.mode() & 0o022 != 0 || !meta.is_dir() {
        return Err(OwnershipError::UnsafeDirectory {
            path: path.to_owned(),
            owner: meta.uid(),
            mode: meta.mode() & 0o7777,
            symlink,
        });
    }
    Ok(())
}

/// The IPC directory ([`ipc_root_dir`]), created 0700 if missing, and checked: it and its
/// `nodes`/`services` subdirectories must be ours, real directories, writable by nobody else.
pub fn prepare_ipc_root() -> Result<PathBuf, OwnershipError> {
    let root = PathBuf::from(ipc_root_dir());
    let io = |path: &Path| {
        let path = path.to_owned();
        move |source| OwnershipError::Io { path, source }
    };
    match std::fs::symlink_metadata(&root) {
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            // Created 0700 (and its missing parents, for an explicit WMR_IPC_DIR). A directory
            // someone else created meanwhile fails the check below.
            match std::fs::DirBuilder::new()
                .recursive(true)
                .mode(0o700)
                .create(&root)
            {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(io(&root)(e)),
            }
        }
        Err(e) => return Err(io(&root)(e)),
    }
    let meta = std::fs::symlink_metadata(&root).map_err(io(&root))?;
    check_directory(&root, &meta)?;
    for sub in ["nodes", "services"] {
        let path = root.join(sub);
        if let Ok(meta) = std::fs::symlink_metadata(&path) {
            check_directory(&path, &meta)?;
        }
    }
    Ok(root)
}

/// Whether `/dev/shm` file `name` is one of the instance whose file prefix is `prefix`
/// (`wmr_<instance>_`): what follows the prefix is iceoryx2's (a 40-digit hex hash and `_`, a
/// decimal id and `.`, or `node.`), not the rest of a longer instance name (`wmr_a_b_...` is
/// instance `a_b`'s, not `a`'s).
pub fn is_file_of_instance(prefix: &str, name: &str) -> bool {
    let Some(rest) = name.strip_prefix(prefix) else {
        return false;
    };
    let hex = rest.bytes().take_while(u8::is_ascii_hexdigit).count();
    let digits = rest.bytes().take_while(u8::is_ascii_digit).count();
    let after = |n: usize| rest.as_bytes().get(n).copied();
    (hex == 40 && matches!(after(40), Some(b'_' | b'.')))
        || (digits > 0 && after(digits) == Some(b'.'))
        || rest.starts_with("node.")
}

/// The shared-memory files of the instance with file prefix `prefix`, with their metadata (not
/// following symlinks).
pub fn instance_segments(prefix: &str) -> Vec<(PathBuf, std::fs::Metadata)> {
    let Ok(entries) = std::fs::read_dir(SHM_DIR) else {
        return Vec::new();
    };
    entries
        .filter_map(Result::ok)
        .filter(|e| is_file_of_instance(prefix, &e.file_name().to_string_lossy()))
        .filter_map(|e| {
            let path = e.path();
            std::fs::symlink_metadata(&path).ok().map(|m| (path, m))
        })
        .collect()
}

/// Checks every `/dev/shm` file of the instance (file prefix `prefix`): ours, not a symlink,
/// writable by nobody else. The node counter (`*.global_mgmt`), which iceoryx2 creates 0666, is
/// first made 0600 when it is ours.
pub fn check_instance_segments(prefix: &str) -> Result<(), OwnershipError> {
    let euid = effective_uid();
    for (path, meta) in instance_segments(prefix) {
        let ours = meta.uid() == euid && meta.file_type().is_file();
        let counter = path
            .file_name()
            .is_some_and(|n| n.to_string_lossy().ends_with(".global_mgmt"));
        if ours && counter && meta.mode() & 0o077 != 0 {
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).map_err(
                |source| OwnershipError::Io {
                    path: path.clone(),
                    source,
                },
            )?;
            continue;
        }
        if !ours || meta.mode() & 0o022 != 0 {
            return Err(OwnershipError::UnsafeFile {
                path,
                owner: meta.uid(),
                mode: meta.mode() & 0o7777,
            });
        }
    }
    Ok(())
}

/// The owner of the instance's shared memory when it is another user's (the instance runs, or
/// ran, under another account), else None.
pub fn foreign_owner_of_segments(prefix: &str) -> Option<u32> {
    let euid = effective_uid();
    instance_segments(prefix)
        .into_iter()
        .map(|(_, meta)| meta.uid())
        .find(|uid| *uid != euid)
}

/// Removes every file of the instance with file prefix `prefix` that is ours: its `/dev/shm`
/// segments, and in the IPC directory `root` its event sockets and node monitors, its service
/// files (`services/`) and its node directories (`nodes/<id>/` holding `<prefix>node.details`).
/// Only for a stack that holds the instance's lock while no node of the instance is alive: what
/// is left then was left by an earlier run (killed, or whose files were partly deleted under
/// it). Returns how many entries it removed.
pub fn remove_instance_files(prefix: &str, root: &Path) -> usize {
    let euid = effective_uid();
    let ours = |path: &Path| {
        std::fs::symlink_metadata(path)
            .is_ok_and(|m| m.uid() == euid && !m.file_type().is_symlink())
    };
    let mut removed = 0;
    let mut remove_matching = |dir: &Path| {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for entry in entries.filter_map(Result::ok) {
            let path = entry.path();
            if is_file_of_instance(prefix, &entry.file_name().to_string_lossy())
                && ours(&path)
                && std::fs::remove_file(&path).is_ok()
            {
                removed += 1;
            }
        }
    };
    remove_matching(Path::new(SHM_DIR));
    remove_matching(root);
    remove_matching(&root.join("services"));
    if let Ok(nodes) = std::fs::read_dir(root.join("nodes")) {
        for node in nodes.filter_map(Result::ok) {
            let dir = node.path();
            if dir.join(format!("{prefix}node.details")).exists()
                && ours(&dir)
                && std::fs::remove_dir_all(&dir).is_ok()
            {
                removed += 1;
            }
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_of_an_instance_are_told_from_those_of_a_longer_name() {
        let hash = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5";
        for name in [
            format!("wmr_a_{hash}_node.0_10_0.global_mgmt"),
            format!("wmr_a_{hash}_158456629587668523926964667445.data"),
            "wmr_a_475369279700442773569285391413.event".to_owned(),
            "wmr_a_node.details".to_owned(),
        ] {
            assert!(is_file_of_instance("wmr_a_", &name), "{name}");
        }
        for name in [
            format!("wmr_a_b_{hash}_node.0_10_0.global_mgmt"),
            "wmr_a_1_475369279700442773569285391413.event".to_owned(),
            "wmr_a_node_x_node.details".to_owned(),
            "wmr_ab_node.details".to_owned(),
            "other".to_owned(),
        ] {
            assert!(!is_file_of_instance("wmr_a_", &name), "{name}");
        }
    }

    #[test]
    fn stale_files_of_an_instance_are_removed_and_nothing_else() {
        let root = tempfile::tempdir().unwrap();
        let hash = "0986337b885c0d036918799ea5baae1305fa2e3c";
        let prefix = format!("wmr_stale{}_", std::process::id());
        std::fs::create_dir_all(root.path().join("services")).unwrap();
        std::fs::create_dir_all(root.path().join("nodes/123")).unwrap();
        std::fs::create_dir_all(root.path().join("nodes/456")).unwrap();
        let mine = [
            root.path().join(format!("services/{prefix}{hash}.service")),
            root.path()
                .join(format!("{prefix}475369279700442773569285391413.event")),
            root.path().join(format!("nodes/123/{prefix}node.details")),
            PathBuf::from(SHM_DIR).join(format!("{prefix}{hash}_1234.data")),
        ];
        let others = [
            root.path()
                .join(format!("services/{prefix}x_{hash}.service")),
            root.path()
                .join(format!("nodes/456/{prefix}x_node.details")),
            root.path()
                .join(format!("{}.lock", prefix.trim_end_matches('_'))),
        ];
        for path in mine.iter().chain(&others) {
            std::fs::write(path, b"x").unwrap();
        }
        assert_eq!(remove_instance_files(&prefix, root.path()), 4);
        assert!(mine.iter().all(|p| !p.exists()), "{mine:?}");
        assert!(!root.path().join("nodes/123").exists());
        assert!(others.iter().all(|p| p.exists()), "{others:?}");
        std::fs::remove_file(&others[1]).unwrap();
    }

    #[test]
    fn an_unsafe_directory_is_named_with_its_owner_and_mode() {
        let dir = tempfile::tempdir().unwrap();
        let open = dir.path().join("open");
        std::fs::create_dir(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
        let meta = std::fs::symlink_metadata(&open).unwrap();
        let message = check_directory(&open, &meta).unwrap_err().to_string();
        assert!(
            message.contains(&open.display().to_string()) && message.contains("mode 777"),
            "{message}"
        );
        let link = dir.path().join("link");
        std::os::unix::fs::symlink(dir.path(), &link).unwrap();
        let meta = std::fs::symlink_metadata(&link).unwrap();
        let message = check_directory(&link, &meta).unwrap_err().to_string();
        assert!(message.contains("a symlink"), "{message}");
        let private = dir.path().join("private");
        std::fs::DirBuilder::new()
            .mode(0o700)
            .create(&private)
            .unwrap();
        let meta = std::fs::symlink_metadata(&private).unwrap();
        check_directory(&private, &meta).unwrap();
    }
}
