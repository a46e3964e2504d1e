//! The `sparsedeform-viewer` binary end to end: screenshots, the benchmark and bad input.

use std::path::PathBuf;
use std::process::Command;

use sparsedeform_viewer::fixture;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sdv-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn viewer() -> Command {
    Command::new(env!("CARGO_BIN_EXE_sparsedeform-viewer"))
}

#[test]
fn screenshot_writes_a_png_of_the_asked_size() {
    let dir = temp_dir("shot");
    std::fs::write(dir.join("bar.model"), fixture::model().to_bytes()).unwrap();
    fixture::track(6).save(&dir.join("track.csv")).unwrap();
    let out = viewer()
        .args(["bar.model", "track.csv", "--screenshot", "shot.png", "--frame", "5", "--size", "160x120", "--details", "off"])
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(dir.join("shot.png")).unwrap()));
    let info = decoder.read_info().unwrap().info().clone();
    assert_eq!((info.width, info.height), (160, 120));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bench_frames_prints_json_timings() {
    let dir = temp_dir("bench");
    std::fs::write(dir.join("bar.model"), fixture::model().to_bytes()).unwrap();
    let out = viewer().args(["bar.model", "--bench-frames", "3", "--size", "64x48"]).current_dir(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["frames"], 3);
    assert_eq!(report["vertices"], 4 * fixture::RINGS);
    assert!(report["render_ms_median"].as_f64().unwrap() > 0.0);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn synthesis_on_the_gpu_and_the_cpu_gives_the_same_screenshot_and_bench_fields() {
    let dir = temp_dir("synthesis");
    std::fs::write(dir.join("wrinkled.model"), fixture::detailed_model().to_bytes()).unwrap();
    fixture::detailed_track(4).save(&dir.join("track.csv")).unwrap();
    let mut shots = Vec::new();
    for path in ["gpu", "cpu"] {
        let png = format!("{path}.png");
        let out = viewer().args(["wrinkled.model", "track.csv", "--frame", "3", "--size", "160x120", "--synthesis", path, "--screenshot", &png]).current_dir(&dir).output().unwrap();
        assert!(out.status.success(), "{path}: {}", String::from_utf8_lossy(&out.stderr));
        let mut decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(dir.join(&png)).unwrap())).read_info().unwrap();
        let mut px = vec![0; decoder.output_buffer_size().unwrap()];
        decoder.next_frame(&mut px).unwrap();
        shots.push(px);

        let out = viewer().args(["wrinkled.model", "track.csv", "--bench-frames", "2", "--size", "64x48", "--synthesis", path]).current_dir(&dir).output().unwrap();
        assert!(out.status.success(), "{path}: {}", String::from_utf8_lossy(&out.stderr));
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(report["path"], path);
        let model = fixture::detailed_model();
        let n_fine = model.details().unwrap().n_detailed();
        assert_eq!(report["vertices"], n_fine);
        // the GPU path uploads the rig frame, the CPU path every vertex's position and normal
        let expected = if path == "gpu" { 48 * model.lbs_operator().unwrap().n_bones() + 4 * model.details().unwrap().n_examples() } else { 24 * n_fine };
        assert_eq!(report["upload_bytes_per_frame"], expected);
    }
    let differing = shots[0].chunks(4).zip(shots[1].chunks(4)).filter(|(a, b)| a.iter().zip(b.iter()).any(|(&x, &y)| x.abs_diff(y) > 2)).count();
    assert!(differing <= 20, "{differing} pixels differ between the GPU and the CPU synthesis");
    let out = viewer().args(["wrinkled.model", "--synthesis", "tpu"]).current_dir(&dir).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--synthesis must be auto, gpu or cpu"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_bad_model_file_is_an_error_not_a_crash() {
    let dir = temp_dir("bad");
    std::fs::write(dir.join("junk.model"), b"this is not a model").unwrap();
    let mut truncated = fixture::model().to_bytes();
    truncated.truncate(truncated.len() / 2);
    std::fs::write(dir.join("cut.model"), truncated).unwrap();
    for (name, expect) in [("junk.model", "not a valid sparsedeform model"), ("cut.model", "not a valid sparsedeform model"), ("missing.model", "cannot read the model")] {
        let out = viewer().args([name, "--screenshot", "x.png"]).current_dir(&dir).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{name}: {err}");
        assert!(err.contains(expect) && err.contains(name) && !err.contains("panicked"), "{name}: {err}");
        assert!(!dir.join("x.png").exists());
    }
    // A track that does not fit the model, and bad arguments.
    std::fs::write(dir.join("bar.model"), fixture::model().to_bytes()).unwrap();
    let mut track = fixture::track(2);
    track.positions.iter_mut().for_each(|p| p.truncate(3));
    track.visible.iter_mut().for_each(|v| v.truncate(3));
    track.save(&dir.join("short.npz")).unwrap();
    let out = viewer().args(["bar.model", "short.npz", "--screenshot", "x.png"]).current_dir(&dir).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("the track has 3 points per frame, but the model has 6"));
    let out = viewer().args(["bar.model", "--size", "big"]).current_dir(&dir).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    std::fs::remove_dir_all(&dir).unwrap();
}
