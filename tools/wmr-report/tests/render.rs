//! `wmr-report` on run directories built here with known content: every figure is written as a
//! valid PNG and SVG of the expected size, and the report says what the files hold.

use std::path::Path;
use std::process::Command;
use std::time::Duration;
use wmr_rundir::records::{EventDetail, EventRecord, RunSummary};

use wmr_report::figures::{FIGURE_SIZE, figure_size};
use wmr_rundir::hlog::{empty_total, write_hlog};
use wmr_shared_types::record::TrajectoryRow;

/// Width and height from a PNG's IHDR chunk, read without the decoder the report uses.
fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(
        &bytes[..8],
        b"\x89PNG\r\n\x1a\n",
        "{} is not a PNG",
        path.display()
    );
    assert_eq!(&bytes[12..16], b"IHDR");
    let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().unwrap());
    assert_eq!(
        &bytes[bytes.len() - 8..bytes.len() - 4],
        b"IEND",
        "{} is cut",
        path.display()
    );
    (be(16), be(20))
}

fn write_rows(dir: &Path, steps: usize, cut_last_line: bool) {
    let mut w = csv::Writer::from_path(dir.join("trajectory.csv")).unwrap();
    // Like a real-time run: the controller skipped tick 1, so rows 0 and 1 are 2 ms apart.
    for k in (0..steps).filter(|k| *k != 1) {
        let t = k as f64 * 1e-3;
        w.serialize(TrajectoryRow {
            t,
            x: t.cos(),
            y: t.sin(),
            x_d: t.cos() * 1.01,
            y_d: t.sin() * 1.01,
            e_x: 0.5 * (-t).exp(),
            e_y: 0.1 * (-t).exp(),
            u_r: 10.0 * t.sin(),
            u_l: -10.0 * t.sin(),
            gamma1: t,
            ..TrajectoryRow::default()
        })
        .unwrap();
    }
    w.flush().unwrap();
    if cut_last_line {
        let path = dir.join("trajectory.csv");
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, &text[..text.len() - 7]).unwrap();
    }
}

fn stack_like_run(dir: &Path) {
    write_rows(dir, 3000, true);
    let event = |source: &str, seq, tick, subject: Option<&str>, detail| EventRecord {
        stamp_ns: seq,
        source: source.to_owned(),
        seq,
        tick,
        subject: subject.map(str::to_owned),
        detail,
    };
    let events = [
        event(
            "plant",
            1,
            0,
            None,
            EventDetail::ProcessStarted { warm: false },
        ),
        event(
            "fault-injector",
            2,
            1000,
            Some("controller"),
            EventDetail::FaultInjected {
                fault_index: Some(0),
                at_s: Some(1.0),
                request: None,
                ticks: None,
                delay_ns: None,
                corruption: None,
            },
        ),
        event(
            "plant",
            3,
            1041,
            None,
            EventDetail::SafeStopEntered {
                since_last_command_ns: 41_000_000,
                plant_stopping: false,
                bus_fault: false,
            },
        ),
        event(
            "supervisor",
            4,
            1100,
            Some("controller"),
            EventDetail::ProcessRestarted {
                restarts_in_window: 1,
                warm: true,
                backoff_s: 0.0,
            },
        ),
    ];
    let lines: String = events
        .iter()
        .map(|e| serde_json::to_string(e).unwrap() + "\n")
        .collect();
    std::fs::write(dir.join("events.jsonl"), lines).unwrap();
    let mut wake = empty_total();
    let mut hop = empty_total();
    for v in 0..1000u64 {
        wake.record(20_000 + v * 10).unwrap();
        hop.record(30_000 + v).unwrap();
    }
    write_hlog(
        &dir.join("histograms.hlog"),
        "test",
        Duration::from_secs(1),
        &[
            ("controller.wakeup_latency", &wake),
            ("plant.wakeup_latency", &wake),
            ("controller.ipc_hop", &hop),
        ],
    )
    .unwrap();
    write_hlog(
        &dir.join(wmr_report::BASELINE_FILE),
        "test",
        Duration::from_secs(1),
        &[("baseline.cyclictest", &wake), ("pingpong.event", &hop)],
    )
    .unwrap();
    let summary = RunSummary {
        mode: "realtime".to_owned(),
        scenario: "paper".to_owned(),
        iae: [0.1, 0.2],
        ..RunSummary::default()
    };
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string(&summary).unwrap(),
    )
    .unwrap();
}

#[test]
fn every_figure_of_a_stack_like_run_is_a_valid_png_and_svg_of_its_size() {
    let dir = tempfile::tempdir().unwrap();
    stack_like_run(dir.path());
    let rendered = wmr_report::render(dir.path(), None).unwrap();
    let figures = dir.path().join("figures");
    for (name, panels) in [
        ("path", 1),
        ("pose_errors", 1),
        ("velocity_errors", 1),
        ("voltages", 1),
        ("sliding_gamma", 2),
        ("latency_percentiles", 1),
        ("ipc_percentiles", 1),
        ("latency_histogram", 1),
        ("wakeup_over_time", 1),
        ("fault_timeline", 1),
    ] {
        let size = figure_size(panels);
        assert_eq!(
            png_size(&figures.join(format!("{name}.png"))),
            size,
            "{name}"
        );
        assert_eq!(
            wmr_report::figures::read_back(&figures.join(format!("{name}.svg"))).unwrap(),
            size,
            "{name}"
        );
        assert!(rendered.figures.contains(&format!("{name}.png")));
    }
    assert_eq!(figure_size(1), FIGURE_SIZE);
    let md = std::fs::read_to_string(&rendered.report).unwrap();
    // The half-written last row was left out, the whole ones kept.
    assert!(md.contains("2998 controller steps"), "{md}");
    assert!(md.contains("benchmark cell"), "{md}");
    assert!(
        md.contains(
            "| 1.000 | fault-injector | FaultInjected | controller | at_s = 1.0, fault_index = 0 |"
        ),
        "{md}"
    );
    assert!(md.contains("| 1.041 | plant | SafeStopEntered |"), "{md}");
    assert!(
        md.contains("`baseline.cyclictest (measured by wmr-bench)` | 1000 |"),
        "{md}"
    );
    assert!(
        md.contains("## Machine") && md.contains("| logical CPUs |"),
        "{md}"
    );
    assert!(md.contains("did not record its machine"), "{md}");
}

#[test]
fn a_simulation_has_the_tracking_figures_only_and_says_why() {
    let dir = tempfile::tempdir().unwrap();
    write_rows(dir.path(), 500, false);
    let out = tempfile::tempdir().unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_wmr-report"))
        .arg(dir.path())
        .arg("--out")
        .arg(out.path())
        .output()
        .unwrap();
    assert!(output.status.success(), "{output:?}");
    let md = std::fs::read_to_string(out.path().join("report.md")).unwrap();
    assert!(md.contains("No latency recorded"), "{md}");
    assert!(md.contains("No fault, safe stop"), "{md}");
    assert!(out.path().join("figures/path.svg").is_file());
    assert!(!out.path().join("figures/latency_percentiles.png").exists());
    // Nothing was written into the run directory itself.
    assert!(!dir.path().join("report.md").exists());
}

/// Issue 30: a run that followed a reference from a file has its whole planned path in the path
/// figure (from the run directory's `scenario.toml` and the file it names), not only the part the
/// run's rows reached; a run of the paper's formula has none.
#[test]
fn the_path_figure_draws_the_whole_planned_path_of_a_reference_from_a_file() {
    let dir = tempfile::tempdir().unwrap();
    write_rows(dir.path(), 500, false);
    std::fs::write(dir.path().join("waypoints.csv"), "x,y\n0,0\n1,0\n2,0.5\n").unwrap();
    std::fs::write(
        dir.path().join("scenario.toml"),
        "name = \"p\"\n[reference]\nkind = \"path\"\nfile = \"waypoints.csv\"\n\
         max_speed_m_s = 0.3\nmax_accel_m_s2 = 0.2\nmax_angular_speed_rad_s = 1.0\n\
         max_curvature_1_m = 4.0\n",
    )
    .unwrap();
    let data = wmr_report::load(dir.path()).unwrap();
    let planned = data.planned_path.as_ref().expect("a planned path");
    let last = planned[planned.len() - 1];
    assert!(
        (last[0] - 2.0).abs() < 1e-9 && (last[1] - 0.5).abs() < 1e-9,
        "{last:?}"
    );
    let out = tempfile::tempdir().unwrap();
    wmr_report::render_data(data, Some(out.path())).unwrap();
    let svg = std::fs::read_to_string(out.path().join("figures/path.svg")).unwrap();
    assert!(svg.contains("planned (the whole reference)"));
    // The paper's formula: nothing planned beyond the rows.
    std::fs::write(dir.path().join("scenario.toml"), "name = \"q\"\n").unwrap();
    assert_eq!(wmr_report::load(dir.path()).unwrap().planned_path, None);
}

#[test]
fn a_directory_without_a_run_is_refused_with_its_name() {
    let dir = tempfile::tempdir().unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_wmr-report"))
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("is not a run directory: it has neither trajectory.csv nor run.mcap"),
        "{stderr}"
    );
    assert!(
        stderr.contains(&dir.path().display().to_string()),
        "{stderr}"
    );
}

#[test]
fn a_report_never_writes_through_a_planted_link_nor_into_a_directory_others_may_write() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    write_rows(dir.path(), 500, false);
    // Links planted where the report and a figure go, to a file of the user's elsewhere.
    let elsewhere = tempfile::tempdir().unwrap();
    let victim = elsewhere.path().join("precious");
    std::fs::write(&victim, "mine\n").unwrap();
    let figures = dir.path().join("figures");
    std::fs::create_dir(&figures).unwrap();
    std::os::unix::fs::symlink(&victim, figures.join("path.png")).unwrap();
    std::os::unix::fs::symlink(&victim, dir.path().join("report.md")).unwrap();
    wmr_report::render(dir.path(), None).unwrap();
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "mine\n");
    for written in [figures.join("path.png"), dir.path().join("report.md")] {
        let meta = std::fs::symlink_metadata(&written).unwrap();
        assert!(meta.file_type().is_file(), "{}", written.display());
    }
    assert_eq!(png_size(&figures.join("path.png")), FIGURE_SIZE);
    // An output directory others may write (or its figures folder) is refused by name, and
    // nothing is written into it.
    let shared = elsewhere.path().join("shared");
    std::fs::create_dir(&shared).unwrap();
    std::fs::set_permissions(&shared, std::fs::Permissions::from_mode(0o777)).unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_wmr-report"))
        .arg(dir.path())
        .arg("--out")
        .arg(&shared)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "{stderr}");
    assert!(
        stderr.contains(&shared.display().to_string()) && stderr.contains("mode 777"),
        "{stderr}"
    );
    assert_eq!(std::fs::read_dir(&shared).unwrap().count(), 0);
    let out = elsewhere.path().join("out");
    std::fs::create_dir_all(out.join("figures")).unwrap();
    std::fs::set_permissions(out.join("figures"), std::fs::Permissions::from_mode(0o777)).unwrap();
    let refused = wmr_report::render(dir.path(), Some(&out))
        .unwrap_err()
        .to_string();
    assert!(
        refused.contains("figures") && refused.contains("mode 777"),
        "{refused}"
    );
}
