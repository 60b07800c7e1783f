//! Deployment as the README describes it: the systemd unit template is valid for systemd and
//! consistent with the stack's defaults, and `tools/install.sh` installs a stack that the `wmr`
//! user runs from the installed configuration. The install part needs root and creates the system
//! user `wmr` (as the real install does); it skips with a message where it cannot.

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::process::{Command, Stdio};

fn repo() -> &'static Path {
    // tools/wmr-stack -> the repository root.
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .parent()
        .unwrap()
}

fn unit_text() -> String {
    std::fs::read_to_string(repo().join("config/systemd/wmr-stack@.service")).unwrap()
}

fn have(tool: &str) -> bool {
    Command::new("sh")
        .args(["-c", &format!("command -v {tool}")])
        .stdout(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

#[test]
fn the_unit_template_is_valid_and_matches_the_stack() {
    let unit = unit_text();
    let default = wmr_config::RuntimeConfig::default();
    for line in [
        format!("LimitRTPRIO={}", default.controller.priority.unwrap()),
        "LimitMEMLOCK=infinity".to_owned(),
        "Restart=on-failure".to_owned(),
        "User=wmr".to_owned(),
        "UMask=0077".to_owned(),
        "KillSignal=SIGTERM".to_owned(),
        // The IPC directory: systemd's runtime directory, the user's alone.
        "RuntimeDirectory=wmr-rt/%i".to_owned(),
        "RuntimeDirectoryMode=0700".to_owned(),
        "Environment=WMR_IPC_DIR=%t/wmr-rt/%i".to_owned(),
    ] {
        assert!(unit.lines().any(|l| l == line), "the unit lacks `{line}`");
    }
    assert!(unit.contains("wmr-stack run --instance %i --config /etc/wmr-rt/%i.toml --duration 0"));
    assert!(
        unit.contains("ExecStartPre=/usr/local/bin/wmr-stack check --config /etc/wmr-rt/%i.toml")
    );
    if !have("systemd-analyze") {
        eprintln!("SKIPPED the systemd-analyze part: systemd-analyze is not installed");
        return;
    }
    // systemd checks the units (the stack's, and the monitor's and the bridge's beside it) with the binaries of
    // this build in place of /usr/local/bin.
    let dir = tempfile::tempdir().unwrap();
    let bin = Path::new(env!("CARGO_BIN_EXE_wmr-stack")).parent().unwrap();
    let monitor =
        std::fs::read_to_string(repo().join("config/systemd/wmr-monitor@.service")).unwrap();
    assert!(monitor.contains("ExecStart=/usr/local/bin/wmr-monitor --instance %i"));
    assert!(monitor.contains("Environment=WMR_IPC_DIR=%t/wmr-rt/%i"));
    let bridge =
        std::fs::read_to_string(repo().join("config/systemd/wmr-bridge@.service")).unwrap();
    assert!(
        bridge.contains("ExecStart=/usr/local/bin/wmr-bridge --config /etc/wmr-rt/%i-bridge.toml")
    );
    assert!(bridge.contains("Environment=WMR_IPC_DIR=%t/wmr-rt/%i"));
    let mut paths = Vec::new();
    for (name, text) in [
        ("wmr-stack@default.service", &unit),
        ("wmr-monitor@default.service", &monitor),
        ("wmr-bridge@default.service", &bridge),
    ] {
        let path = dir.path().join(name);
        std::fs::write(
            &path,
            text.replace("/usr/local/bin/", &format!("{}/", bin.display())),
        )
        .unwrap();
        paths.push(path);
    }
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .args(&paths)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    // Unknown or misspelt keys are only warnings for systemd: there must be none.
    assert!(stderr.trim().is_empty(), "systemd-analyze verify: {stderr}");
}

#[test]
#[ignore = "needs root; run as root with `cargo test -- --ignored` (.ci/run does)"]
fn install_sh_installs_a_stack_the_wmr_user_runs() {
    // SAFETY: geteuid cannot fail.
    assert!(
        unsafe { libc::geteuid() } == 0 && have("useradd") && have("runuser"),
        "needs root, useradd and runuser (it creates the system user wmr)"
    );
    let root = tempfile::tempdir().unwrap();
    std::fs::set_permissions(root.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    let prefix = root.path().join("usr");
    let units = root.path().join("systemd");
    let config = root.path().join("etc");
    let build = Path::new(env!("CARGO_BIN_EXE_wmr-stack")).parent().unwrap();
    let out = Command::new(repo().join("tools/install.sh"))
        .env("PREFIX", &prefix)
        .env("UNIT_DIR", &units)
        .env("CONFIG_DIR", &config)
        .env("BUILD_DIR", build)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The unit points at the installed binaries; the configuration validates.
    let unit = std::fs::read_to_string(units.join("wmr-stack@.service")).unwrap();
    assert!(
        unit.contains(&format!("ExecStart={}/bin/wmr-stack run", prefix.display())),
        "{unit}"
    );
    assert!(stdout.contains("wmr-stack check"), "{stdout}");
    assert!(stdout.contains("wmr-stack doctor"), "{stdout}");
    // What the unit runs, run by hand as the unit's user (systemd is not PID 1 in CI).
    let run_dir = root.path().join("state");
    std::fs::create_dir(&run_dir).unwrap();
    assert!(
        Command::new("chown")
            .arg("wmr:wmr")
            .arg(&run_dir)
            .status()
            .unwrap()
            .success()
    );
    let instance = format!("d{}", std::process::id());
    let run = Command::new("runuser")
        .args(["-u", "wmr", "--"])
        .arg(prefix.join("bin/wmr-stack"))
        .args([
            "run",
            "--instance",
            &instance,
            "--duration",
            "2",
            "--config",
        ])
        .arg(config.join("default.toml"))
        .arg("--out")
        .arg(run_dir.join(&instance))
        .env("WMR_LOG", "warn")
        .current_dir("/")
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join(&instance).join("summary.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(summary["scenario"], "paper");
    assert!(summary["steps"].as_u64().unwrap() > 1000, "{summary}");
}
