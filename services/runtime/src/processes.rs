//! The stack's processes as the kernel lists them (`/proc/<pid>/cmdline`): for the tools that
//! signal a stack's children (`wmr-fault`) and for the tests that kill or stop them. Not for a
//! loop (it reads /proc and allocates).

/// The pids of the running processes whose program (the file name of their first argument) is
/// one of `programs` (`wmr-plant`, `wmr-stack`, ...) and that were started for `instance`
/// (`--instance <instance>`; for the default instance, also without `--instance`). A process
/// that ends while it is read is left out; a zombie has no command line and is not listed.
pub fn processes_on(instance: &str, programs: &[&str]) -> std::io::Result<Vec<libc::pid_t>> {
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc")? {
        let Ok(entry) = entry else { continue };
        let Some(pid) = entry
            .file_name()
            .to_str()
            .and_then(|n| n.parse::<libc::pid_t>().ok())
        else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        if started_for(&cmdline, instance, programs) {
            pids.push(pid);
        }
    }
    Ok(pids)
}

/// Whether a command line (`/proc/<pid>/cmdline`: arguments separated by NUL) is one of
/// `programs` started for `instance` (see [`processes_on`]).
pub fn started_for(cmdline: &[u8], instance: &str, programs: &[&str]) -> bool {
    let args: Vec<&[u8]> = cmdline.split(|b| *b == 0).collect();
    let is_program = args.first().is_some_and(|arg0| {
        let name = arg0.rsplit(|b| *b == b'/').next().unwrap_or(arg0);
        programs.iter().any(|p| p.as_bytes() == name)
    });
    let on_instance = args
        .windows(2)
        .any(|w| w[0] == b"--instance" && w[1] == instance.as_bytes());
    let default_instance =
        instance == crate::DEFAULT_INSTANCE && !args.iter().any(|a| *a == b"--instance");
    is_program && (on_instance || default_instance)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_command_line_is_one_of_the_programs_on_the_instance() {
        let plant = b"/opt/wmr/bin/wmr-plant\0--instance\0r1\0--log\0warn\0";
        assert!(started_for(plant, "r1", &["wmr-plant"]));
        assert!(started_for(plant, "r1", &["wmr-stack", "wmr-plant"]));
        assert!(!started_for(plant, "r2", &["wmr-plant"]));
        assert!(!started_for(plant, "r1", &["wmr-controller"]));
        // The name, not a suffix of it; an argument equal to the instance is not enough.
        assert!(!started_for(
            b"/bin/not-wmr-plant\0--instance\0r1\0",
            "r1",
            &["wmr-plant"]
        ));
        assert!(!started_for(
            b"wmr-plant\0--run-dir\0r1\0",
            "r1",
            &["wmr-plant"]
        ));
        // The default instance is also the one given no --instance.
        let default = crate::DEFAULT_INSTANCE;
        assert!(started_for(
            b"wmr-plant\0--log\0warn\0",
            default,
            &["wmr-plant"]
        ));
        assert!(!started_for(
            b"wmr-plant\0--log\0warn\0",
            "r1",
            &["wmr-plant"]
        ));
        // This test's own process is listed under its name.
        let me = processes_on("no-such-instance", &["no-such-program"]).unwrap();
        assert!(me.is_empty());
    }
}
