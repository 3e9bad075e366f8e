//! `dataset from-bundles`: recorded demonstrations as a dataset, every
//! frame through the live path. Each column of each frame is recomputed
//! here from the bundle by the functions deployment uses (the camera-aware
//! processing of the depth image, the state layout of the measured and
//! the commanded TCP) and compared with what was written.

use std::path::{Path, PathBuf};

use r2rgen::camera::{CameraAwareProcessor, DepthImage, xyzrgb_rows};
use r2rgen::dataset::from_bundles::{FromBundlesOptions, write_from_bundles};
use r2rgen::dataset::zarr::{Codec, DatasetReader};
use r2rgen::dataset::{Rotation, StateLayout};
use r2rgen::geom::PointCloud;
use r2rgen::robot::builtin_rig;
use r2rgen::sim::SensorModel;
use r2rgen::sim::record::{RecordOptions, record};
use r2rgen::sim::task::TaskSpec;
use r2rgen::source::Bundle;

/// `task` recorded by the expert at the layout of `seed` with `replays`
/// recordings, written to `dir/name`.
fn recorded(dir: &Path, name: &str, task: &str, seed: u64, replays: usize) -> PathBuf {
    recorded_with(dir, name, task, "exterior", seed, replays)
}

fn recorded_with(
    dir: &Path,
    name: &str,
    task: &str,
    camera: &str,
    seed: u64,
    replays: usize,
) -> PathBuf {
    let task = TaskSpec::builtin(task).unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let opts = RecordOptions {
        camera: camera.into(),
        replays,
        seed,
        layout: None,
        sensor: SensorModel::default(),
        template_density: r2rgen::sim::record::TEMPLATE_DENSITY,
    };
    let b = record(&task, rig, &opts, |_| {}).unwrap();
    let path = dir.join(name);
    b.write(&path).unwrap();
    path
}

fn opts(seed: u64) -> FromBundlesOptions {
    FromBundlesOptions {
        rotation: Rotation::RotvecHome,
        seed,
        codec: Codec::default(),
        replace: false,
    }
}

#[test]
fn every_column_of_every_frame_is_the_live_path_of_the_recording() {
    let t = tempfile::tempdir().unwrap();
    let a = recorded(t.path(), "a", "place_bottle", 1, 2);
    let b = recorded(t.path(), "b", "place_bottle", 2, 1);
    let out = t.path().join("d.zarr");
    let mut calls = 0;
    let report = write_from_bundles(&[a.clone(), b.clone()], &out, &opts(7), |_, total| {
        assert_eq!(total, 3);
        calls += 1;
    })
    .unwrap();
    assert!(calls > 3, "progress per frame");
    assert_eq!(report.written, 3);
    assert_eq!(report.demos, vec![[0, 0, 0], [0, 0, 1], [1, 0, 0]]);
    assert_eq!(report.recorded_from, vec![a.clone(), b.clone()]);
    let processing = report.processing.unwrap();
    let reader = DatasetReader::open(&out).unwrap();
    let rig = builtin_rig("ur5e").unwrap();
    let layout = StateLayout::for_rig(&rig, Rotation::RotvecHome);
    let d = layout.dims();
    let mut frames = 0u64;
    for (e, (dir, k)) in [(&a, 0), (&a, 1), (&b, 0)].into_iter().enumerate() {
        let (setup, rec) = Bundle::read_recording(dir, k).unwrap();
        let ep = reader.episode(e).unwrap();
        assert_eq!(ep.frames, rec.frames.len(), "episode {e}");
        frames += ep.frames as u64;
        let profile = rig
            .cameras
            .iter()
            .find(|c| c.name == setup.camera.name)
            .unwrap()
            .profile
            .clone();
        assert_eq!(processing.points, profile.processing().points);
        let n = processing.points;
        let mut proc = CameraAwareProcessor::new(profile.intrinsics, profile.processing()).unwrap();
        let mut cloud = PointCloud::with_capacity(n, true);
        for (t, f) in rec.frames.iter().enumerate() {
            let depth = DepthImage::Millimetres {
                width: profile.intrinsics.width,
                height: profile.intrinsics.height,
                data: f.depth_mm.clone(),
            };
            proc.process_depth(
                &depth,
                Some(&f.colour),
                7 ^ ((e as u64) << 32) ^ t as u64,
                &mut cloud,
            )
            .unwrap();
            let mut rows = Vec::new();
            xyzrgb_rows(&cloud, &mut rows);
            assert_eq!(
                &ep.points[t * n * 6..(t + 1) * n * 6],
                rows.as_slice(),
                "episode {e} frame {t}: the cloud deploy would feed"
            );
            let (mut s, mut act) = (Vec::new(), Vec::new());
            let arm = &f.arms[0];
            layout.push_arm(0, &arm.base_from_ee, arm.gripper_width, &mut s);
            layout.push_arm(
                0,
                &arm.action_base_from_ee,
                arm.action_gripper_width,
                &mut act,
            );
            assert_eq!(
                &ep.state[t * d..(t + 1) * d],
                s.as_slice(),
                "state e{e} t{t}"
            );
            assert_eq!(
                &ep.action[t * d..(t + 1) * d],
                act.as_slice(),
                "action e{e} t{t}"
            );
        }
        // the recordings differ (sensor noise, another layout): not one copied thrice
        if e > 0 {
            assert_ne!(ep.points, reader.episode(0).unwrap().points);
        }
    }
    assert_eq!(report.frames, frames);
    // the same seed writes the same arrays
    let again = t.path().join("again.zarr");
    write_from_bundles(&[a.clone(), b.clone()], &again, &opts(7), |_, _| {}).unwrap();
    let r2 = DatasetReader::open(&again).unwrap();
    for e in 0..3 {
        assert_eq!(reader.episode(e).unwrap(), r2.episode(e).unwrap());
    }
}

#[test]
fn bundles_that_do_not_fit_together_are_refused_and_nothing_is_left() {
    let t = tempfile::tempdir().unwrap();
    let a = recorded(t.path(), "a", "place_bottle", 1, 1);
    let s = recorded(t.path(), "s", "stack_brick", 1, 1);
    let out = t.path().join("d.zarr");
    let e = write_from_bundles(&[a.clone(), s.clone()], &out, &opts(0), |_, _| {}).unwrap_err();
    assert!(e.is_user_error());
    let msg = e.to_string();
    assert!(
        msg.starts_with(&format!("{}: task", s.join("setup.toml").display())),
        "{msg}"
    );
    // another camera (the wrist's, another image size) and another rig
    let w = recorded_with(t.path(), "w", "place_bottle", "wrist", 1, 1);
    let g = recorded_with(t.path(), "g", "grasp_box", "head", 1, 1);
    for (other, field) in [(&w, "camera"), (&g, "robot")] {
        let e =
            write_from_bundles(&[a.clone(), other.clone()], &out, &opts(0), |_, _| {}).unwrap_err();
        let want = format!("{}: {field}", other.join("setup.toml").display());
        assert!(e.to_string().starts_with(&want), "{e}");
    }
    // one bundle twice (here through another spelling of its path) is refused
    let again = t.path().join(".").join("a");
    let e = write_from_bundles(&[a.clone(), again.clone()], &out, &opts(0), |_, _| {}).unwrap_err();
    assert!(
        e.to_string()
            .starts_with(&format!("{}: bundles: given twice", again.display())),
        "{e}"
    );
    // a missing bundle is named
    let e = write_from_bundles(
        &[a.clone(), t.path().join("nope")],
        &out,
        &opts(0),
        |_, _| {},
    )
    .unwrap_err();
    assert!(e.to_string().contains("nope"), "{e}");
    for p in [out.clone(), t.path().join("d.zarr.partial")] {
        assert!(!p.exists(), "{} left behind", p.display());
    }
    // an existing output is refused, not replaced
    write_from_bundles(std::slice::from_ref(&a), &out, &opts(0), |_, _| {}).unwrap();
    let e = write_from_bundles(std::slice::from_ref(&a), &out, &opts(0), |_, _| {}).unwrap_err();
    assert!(e.is_user_error(), "{e}");
}
