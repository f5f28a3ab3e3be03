//! `sdpgd import FILE -o RUN.json`: a recorded bag becomes a run the service accepts; a damaged
//! file is refused with a message and a failing exit code, and writes nothing.

use std::path::PathBuf;
use std::process::Command;

fn bag() -> Option<PathBuf> {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    [manifest.join("../../shared/data/thesis-runs"), PathBuf::from("/work/shared/data/thesis-runs")]
        .into_iter()
        .map(|d| d.join("S0.22_D10_R0.5_D0_Test1.bag"))
        .find(|p| p.is_file())
}

#[test]
fn imports_a_thesis_bag_into_a_valid_run() {
    let Some(bag) = bag() else {
        eprintln!("SKIPPED: shared/data/thesis-runs not found beside the checkout");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run.json");
    let status = Command::new(env!("CARGO_BIN_EXE_sdpgd"))
        .args(["import", bag.to_str().unwrap(), "-o", out.to_str().unwrap(), "--set", "name=pass1"])
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let run: sdpgd_server::runs::Run = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    run.validate().unwrap();
    assert_eq!(run.name, "pass1");
    assert!(run.dvl_velocity.as_ref().is_some_and(|s| s.len() > 300));
    assert!(run.ground_truth.as_ref().and_then(|g| g.position.as_ref()).is_some());
}

#[test]
fn a_damaged_file_is_refused_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("broken.bag");
    std::fs::write(&input, b"#ROSBAG V2.0\n\x04\x00\x00\x00garbage").unwrap();
    let out = dir.path().join("run.json");
    let o = Command::new(env!("CARGO_BIN_EXE_sdpgd")).args(["import", input.to_str().unwrap(), "-o", out.to_str().unwrap()]).output().unwrap();
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("broken.bag"), "{stderr}");
    assert!(!out.exists());
    let o = Command::new(env!("CARGO_BIN_EXE_sdpgd")).args(["import", input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--set", "nonsense"]).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("KEY=VALUE"));
}

/// Another vehicle through the CLI: a ROS 2 bag directory written by rosbags
/// (`server/tests/fixtures/make_fixtures.py`) with the worked example's profile; the role table
/// on stderr says what became of each role, and without the profile the import is refused.
#[test]
fn a_profile_file_imports_another_vehicle_and_the_roles_are_printed() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let bag_dir = root.join("server/tests/fixtures/standard_dvl_ros2");
    let profile = root.join("docs/profiles/standard-body-dvl.toml");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run.json");
    let o = Command::new(env!("CARGO_BIN_EXE_sdpgd"))
        .args(["import", bag_dir.to_str().unwrap(), "-o", out.to_str().unwrap(), "--profile", profile.to_str().unwrap()])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("vehicle profile `standard_body_dvl`"), "{stderr}");
    let line = |role: &str| stderr.lines().find(|l| l.trim_start().starts_with(role)).unwrap_or_default().to_string();
    assert!(line("dvl").contains("imported") && line("dvl").contains("/auv/dvl/twist") && line("dvl").contains("30 msgs"), "{stderr}");
    assert!(line("ground_truth").contains("not configured"), "{stderr}");
    let run: sdpgd_server::runs::Run = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let v = run.dvl_velocity.unwrap();
    assert!((v.values[0][1].unwrap() + 0.05).abs() < 1e-12, "FLU sway 0.05 left is FRD −0.05: {:?}", v.values[0]);

    // With the built-in profile the same directory is refused, naming the role and what to do.
    std::fs::remove_file(&out).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_sdpgd")).args(["import", bag_dir.to_str().unwrap(), "-o", out.to_str().unwrap()]).output().unwrap();
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("/desistek_saga/") && stderr.contains("optional="), "{stderr}");
    assert!(!out.exists());
    // A profile with a mistake names the field.
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, std::fs::read_to_string(&profile).unwrap().replace("direction = [0.0, 0.0, -1.0]", "direction = [0.0, 0.0, 1.0]")).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_sdpgd"))
        .args(["import", bag_dir.to_str().unwrap(), "-o", out.to_str().unwrap(), "--profile", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("profile.beams[0]"), "{}", String::from_utf8_lossy(&o.stderr));
}
