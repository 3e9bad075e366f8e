//! Generation (issue 4): backtracking bookkeeping, the one CAP function on
//! live and generated inputs, dataset determinism and report counts, the
//! in-hand object, and fidelity against the sim's ground truth.

use std::collections::BTreeSet;
use std::path::Path;

use r2rgen::augment::{
    AugmentOptions, PlanarRange, SkillObjects, TransformOrigin, Workspace, backtrack, rest_skill,
};
use r2rgen::camera::{CameraAwareProcessor, CapSteps, DepthImage, builtin_profile};
use r2rgen::generate::{GenerateOptions, Pipeline, run};
use r2rgen::geom::PointCloud;
use r2rgen::parse::{ParseOptions, ParsedSource};
use r2rgen::robot::builtin_rig;
use r2rgen::sim::SensorModel;
use r2rgen::sim::record::{RecordOptions, record};
use r2rgen::sim::task::TaskSpec;
use r2rgen::source::Bundle;

fn skill(target: &[u32], hand: &[u32]) -> SkillObjects {
    SkillObjects {
        target: target.to_vec(),
        hand: hand.to_vec(),
    }
}

#[test]
fn build_bridge_backtracking_matches_the_worked_example_of_design_md() {
    // S1 grasp pier 1, S2 place pier 1, S3 grasp pier 2, S4 place pier 2,
    // S5 grasp deck, S6 place deck on the piers
    let skills = [
        skill(&[1], &[]),
        skill(&[], &[1]),
        skill(&[2], &[]),
        skill(&[], &[2]),
        skill(&[3], &[]),
        skill(&[1, 2], &[3]),
    ];
    let bt = backtrack(&skills).unwrap();
    use TransformOrigin::{Fresh, Inherited};
    assert_eq!(
        bt.origin,
        vec![Fresh, Inherited(5), Fresh, Inherited(5), Fresh, Fresh]
    );
    assert_eq!(bt.transform_of, vec![0, 5, 2, 5, 4, 5]);
    let set = |v: &[u32]| v.iter().copied().collect::<BTreeSet<u32>>();
    // F after S6 = {1,2}; S5 {1,2,3}; S4 {1,3}; S3 {1,2,3}; S2 {2,3}; S1 {1,2,3}
    assert_eq!(bt.fixed_after[5], set(&[1, 2]));
    assert_eq!(bt.fixed_after[4], set(&[1, 2, 3]));
    assert_eq!(bt.fixed_after[3], set(&[1, 3]));
    assert_eq!(bt.fixed_after[2], set(&[1, 2, 3]));
    assert_eq!(bt.fixed_after[1], set(&[2, 3]));
    assert_eq!(bt.fixed_after[0], set(&[1, 2, 3]));
    // resting objects take the transform of their next skill: segments are
    // motion, skill alternating, skill i at segment 2i+1
    let segs: Vec<usize> = (0..6).map(|i| 2 * i + 1).collect();
    let x = |id: u32, seg: usize| bt.transform_of[rest_skill(&skills, &segs, id, seg).unwrap()];
    assert_eq!(x(1, 0), 0, "pier 1 rests at X1 until S1");
    assert_eq!(x(1, 4), 5, "pier 1 rests at X6 after S2");
    assert_eq!(x(2, 0), 2, "pier 2 rests at X3 until S3");
    assert_eq!(x(2, 8), 5, "pier 2 rests at X6 after S4");
    assert_eq!(x(3, 0), 4, "the deck rests at X5");
    assert_eq!(x(3, 12), 5, "the deck ends at X6");
}

#[test]
fn backtracking_refuses_fixed_objects_with_different_transforms() {
    // a skill acting on two objects that were placed by different later skills
    let skills = [skill(&[1, 2], &[]), skill(&[1], &[]), skill(&[2], &[])];
    assert!(backtrack(&skills).is_err());
}

fn place_bottle_source(replays: usize) -> (TaskSpec, Bundle) {
    let task = TaskSpec::builtin("place_bottle").unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let opts = RecordOptions {
        camera: "exterior".into(),
        replays,
        seed: 0,
        layout: Some(task.default_layout()),
        sensor: SensorModel::default(),
        template_density: r2rgen::sim::record::TEMPLATE_DENSITY,
    };
    let b = record(&task, rig, &opts, |_| {}).unwrap();
    (task, b)
}

/// `b` pre-processed with the default options on its task's rig.
fn parsed(task: &TaskSpec, b: &Bundle) -> ParsedSource {
    ParsedSource::new(
        b,
        builtin_rig(&task.robot).unwrap(),
        &ParseOptions::default(),
    )
    .unwrap()
}

fn workspace(task: &TaskSpec) -> Workspace {
    Workspace {
        regions: task
            .objects
            .iter()
            .map(|o| {
                (
                    o.id,
                    PlanarRange {
                        x: o.region.x,
                        y: o.region.y,
                        yaw: o.region.yaw,
                    },
                )
            })
            .collect(),
        base: PlanarRange {
            x: [-0.05, 0.05],
            y: [-0.1, 0.1],
            yaw: [-0.15, 0.15],
        },
        yaw_symmetric: Default::default(),
    }
}

#[test]
fn environment_points_declare_the_spacing_of_their_voxels_and_scan_pixels() {
    let (task, mut b) = place_bottle_source(1);
    // the wrist camera's sweep of the empty scene: 9 views, fused in
    assert_eq!(b.empty_scene.views.len(), 9);
    assert!(b.empty_scene.views.iter().all(|v| v.camera.is_some()));
    let swept = parsed(&task, &b).env.len();
    // a view whose joints do not fit the arm is refused, naming the view
    let mut bad = b.clone();
    bad.empty_scene.views[4].arms[0].joints.truncate(3);
    let e = ParsedSource::new(
        &bad,
        builtin_rig(&task.robot).unwrap(),
        &ParseOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("empty_scene/views/04/view.json") && e.contains("arms"),
        "{e}"
    );
    b.empty_scene.views.clear();
    let src = parsed(&task, &b);
    assert!(
        swept > src.env.len() + 10_000,
        "{swept} vs {}",
        src.env.len()
    );
    let v = ParseOptions::default().env_voxel_m;
    let k = src.profile.intrinsics;
    let f = k.fx.min(k.fy) as f32;
    let cam_from_world = src.world_from_cam[0].inverse();
    assert_eq!(src.env_spacing_m.len(), src.env.len());
    let mut widest = 0.0f32;
    for (p, s) in src.env.xyz.iter().zip(&src.env_spacing_m) {
        // one view (the exterior camera's): its range there over the focal length
        let q = cam_from_world * nalgebra::Point3::new(p.x as f64, p.y as f64, p.z as f64);
        let want = v + (q.z as f32 / f).max(v);
        assert!((s - want).abs() < 2e-5, "{s} vs {want} at range {}", q.z);
        widest = widest.max(*s);
    }
    // the floor beyond 1.5 m is scanned sparser than the voxels
    assert!(widest > 2.0 * v + 5e-4, "{widest}");
}

#[test]
fn a_sim_depth_frame_gives_the_same_points_through_the_live_and_the_generation_path() {
    let (_, b) = place_bottle_source(1);
    let profile = builtin_profile("femto_bolt_nfov").unwrap();
    let k = profile.intrinsics;
    let frame = &b.recordings[0].frames[20];
    let depth = DepthImage::Millimetres {
        width: k.width,
        height: k.height,
        data: frame.depth_mm.clone(),
    };
    for radius in [0u32, 2] {
        let mut cfg = profile.processing();
        cfg.zbuffer_radius_px = radius;
        let mut live = CameraAwareProcessor::new(k, cfg.clone()).unwrap();
        live.set_keep_dense(true);
        let mut out_live = PointCloud::new();
        live.process_depth(&depth, Some(&frame.colour), 7, &mut out_live)
            .unwrap();
        // generation path: the same pixels as world points, moved back into the camera
        let mut world = PointCloud::new();
        r2rgen::camera::DepthUnprojector::new(k, profile.depth_range)
            .unproject(&depth, &mut world)
            .unwrap();
        let n = world.len();
        world.transform_in_place(&frame.world_from_cam);
        let mut cam = PointCloud::new();
        cam.extend_transformed(&world, &frame.world_from_cam.inverse(), [128; 3]);
        let mut gen_p = CameraAwareProcessor::new(k, cfg).unwrap();
        gen_p.set_keep_dense(true);
        let mut out_gen = PointCloud::new();
        gen_p
            .process_points(&cam, CapSteps::default(), 7, &mut out_gen)
            .unwrap();
        assert_eq!(out_live.len(), 4096);
        assert_eq!(out_gen.len(), 4096);
        // the same visible points up to the float round trip of the two transforms
        let (a, g) = (live.last_cropped(), gen_p.last_cropped());
        let diff = (a.len() as f64 - g.len() as f64).abs() / a.len() as f64;
        assert!(
            diff < 0.005,
            "r={radius}: {} vs {} visible points",
            a.len(),
            g.len()
        );
        let c = r2rgen::geom::chamfer(&a.xyz, &g.xyz, 1e-4).unwrap();
        assert!(
            c.within_ab > 0.995 && c.within_ba > 0.995,
            "r={radius}: {c:?}"
        );
        // depth is quantised to 1 mm, so many points sit exactly on 5 mm voxel
        // faces, where a 1e-7 m round trip may pick the neighbouring voxel
        let (va, vg) = (
            live.last_voxel_count() as f64,
            gen_p.last_voxel_count() as f64,
        );
        assert!(
            (va - vg).abs() / va < 0.03,
            "r={radius}: {va} vs {vg} voxels"
        );
        assert!(n > 100_000);
    }
}

#[test]
fn the_live_path_on_the_image_equals_the_cloud_path_bit_for_bit() {
    // process_depth works on the image; process_points on the back-projected
    // pixels (coloured by pixel) must give the very same bytes
    let (_, b) = place_bottle_source(1);
    let profile = builtin_profile("femto_bolt_nfov").unwrap();
    let k = profile.intrinsics;
    for (f, radius, shrink) in [
        (0usize, 2u32, true),
        (20, 2, true),
        (20, 0, true),
        (35, 3, false),
    ] {
        let frame = &b.recordings[0].frames[f];
        let depth = DepthImage::Millimetres {
            width: k.width,
            height: k.height,
            data: frame.depth_mm.clone(),
        };
        let mut cfg = profile.processing();
        cfg.zbuffer_radius_px = radius;
        if !shrink {
            cfg.shrink = None;
        }
        let mut live = CameraAwareProcessor::new(k, cfg.clone()).unwrap();
        live.set_keep_dense(true);
        let mut out_live = PointCloud::new();
        live.process_depth(&depth, Some(&frame.colour), 11, &mut out_live)
            .unwrap();
        let range = r2rgen::camera::DepthRange {
            min_m: f32::MIN_POSITIVE,
            max_m: f32::MAX,
        };
        let mut cloud = PointCloud::new();
        r2rgen::camera::DepthUnprojector::new(k, range)
            .unproject(&depth, &mut cloud)
            .unwrap();
        let w = k.width as usize;
        let valid: Vec<usize> = (0..frame.depth_mm.len())
            .filter(|i| frame.depth_mm[*i] > 0)
            .collect();
        assert_eq!(valid.len(), cloud.len());
        cloud.rgb = Some(valid.iter().map(|i| frame.colour[*i]).collect());
        let mut gen_p = CameraAwareProcessor::new(k, cfg.clone()).unwrap();
        gen_p.set_keep_dense(true);
        let mut out_gen = PointCloud::new();
        gen_p
            .process_points(&cloud, CapSteps::default(), 11, &mut out_gen)
            .unwrap();
        assert!(
            live.last_cropped().len() > 50_000,
            "frame {f}: too few points to mean anything"
        );
        assert_eq!(
            live.last_cropped(),
            gen_p.last_cropped(),
            "frame {f} r={radius}"
        );
        assert_eq!(
            live.last_voxels(),
            gen_p.last_voxels(),
            "frame {f} r={radius}"
        );
        assert_eq!(out_live, out_gen, "frame {f} r={radius} shrink={shrink}");
        // the live path's kept indices are pixels, the cloud path's are cloud indices
        let px: Vec<u32> = gen_p
            .last_kept_indices()
            .iter()
            .map(|j| valid[*j as usize] as u32)
            .collect();
        assert_eq!(live.last_kept_indices(), &px[..]);
        assert!(px.iter().all(|p| (*p as usize) < w * k.height as usize));
        // deployment's processor keeps no dense cloud, and gives the same
        // bytes; so does one whose voxel box is too large for the fused
        // pass's bitset (0.2 mm voxels), on the general voxel grid
        let mut lean = CameraAwareProcessor::new(k, cfg.clone()).unwrap();
        let mut out_lean = PointCloud::new();
        lean.process_depth(&depth, Some(&frame.colour), 11, &mut out_lean)
            .unwrap();
        assert_eq!(out_lean, out_gen, "frame {f}: without the dense cloud");
        assert_eq!(lean.last_voxel_count(), gen_p.last_voxels().len());
        assert!(lean.last_voxels().is_empty());
        assert!(lean.last_kept_indices().is_empty());
        assert!(lean.last_cropped().is_empty());
        let mut fine = cfg.clone();
        fine.voxel_m = 0.0002;
        let mut live = CameraAwareProcessor::new(k, fine.clone()).unwrap();
        live.set_keep_dense(true);
        let mut gen_p = CameraAwareProcessor::new(k, fine).unwrap();
        gen_p.set_keep_dense(true);
        let (mut a, mut g) = (PointCloud::new(), PointCloud::new());
        live.process_depth(&depth, Some(&frame.colour), 11, &mut a)
            .unwrap();
        gen_p
            .process_points(&cloud, CapSteps::default(), 11, &mut g)
            .unwrap();
        assert_eq!(live.last_voxels(), gen_p.last_voxels(), "frame {f}: 0.2 mm");
        assert_eq!(a, g, "frame {f}: 0.2 mm");
    }
}

fn generate_into(b: &Bundle, task: &TaskSpec, seed: u64, out: &Path) -> r2rgen::generate::Report {
    let src = ParsedSource::new(
        b,
        builtin_rig(&task.robot).unwrap(),
        &ParseOptions::default(),
    )
    .unwrap();
    let opts = GenerateOptions::new(AugmentOptions::new(workspace(task), 1, seed), "exterior");
    let pipe = Pipeline::new(&src, opts).unwrap();
    run(&pipe, out, false, None, Some(task.name.clone()), |_, _| {}).unwrap()
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().is_some_and(|n| n != "report.json") {
                out.push((
                    p.strip_prefix(dir).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_gives_identical_bytes_and_counts_add_up() {
    let (task, b) = place_bottle_source(1);
    let tmp = tempfile::tempdir().unwrap();
    let r1 = generate_into(&b, &task, 3, &tmp.path().join("a.zarr"));
    let r2 = generate_into(&b, &task, 3, &tmp.path().join("b.zarr"));
    let r3 = generate_into(&b, &task, 4, &tmp.path().join("c.zarr"));
    assert_eq!(r1.demos, r2.demos);
    assert_eq!(r3.candidates, r1.candidates);
    assert_eq!(r1.candidates, 3);
    assert_eq!(
        r1.written + r1.rejected.values().sum::<usize>(),
        r1.candidates,
        "{r1:?}"
    );
    assert_eq!(r1.demos.len(), r1.written);
    assert!(r1.written >= 1, "{r1:?}");
    let (fa, fb, fc) = (
        files(&tmp.path().join("a.zarr")),
        files(&tmp.path().join("b.zarr")),
        files(&tmp.path().join("c.zarr")),
    );
    assert_eq!(fa, fb, "same seed, different bytes");
    assert_ne!(fa, fc, "different seeds gave the same dataset");
    assert!(!tmp.path().join("a.zarr.partial").exists());
    // the episode ends match the written frames: rejected samples add no frame
    let ends: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(tmp.path().join("a.zarr/meta/episode_ends/.zarray")).unwrap(),
    )
    .unwrap();
    assert_eq!(ends["shape"][0].as_u64(), Some(r1.written as u64));
    let pc: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(tmp.path().join("a.zarr/data/point_cloud/.zarray")).unwrap(),
    )
    .unwrap();
    assert_eq!(pc["shape"][0].as_u64(), Some(r1.frames));
    // the report inside the dataset says how the clouds were made
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(tmp.path().join("a.zarr/report.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(report["fill"], "shrink");
    assert_eq!(report["written"].as_u64(), Some(r1.written as u64));
    // CI keeps a copy for tools/check_zarr.py (Python zarr 2.x and 3.x)
    if let Ok(keep) = std::env::var("R2RGEN_DATASET_OUT") {
        let keep = std::path::PathBuf::from(keep);
        let _ = std::fs::remove_dir_all(&keep);
        std::fs::rename(tmp.path().join("a.zarr"), &keep).unwrap();
    }
}

#[test]
fn generated_place_bottle_demos_replay_in_the_sim_and_match_the_rendered_truth() {
    use r2rgen::eval::{FidelityStats, demo_fidelity};
    let (task, b) = place_bottle_source(1);
    let mut rows = Vec::new();
    for ablate in [None, Some("zbuffer"), Some("completion")] {
        let src = ParsedSource::new(
            &b,
            builtin_rig(&task.robot).unwrap(),
            &ParseOptions {
                completion: ablate != Some("completion"),
                ..ParseOptions::default()
            },
        )
        .unwrap();
        let mut opts =
            GenerateOptions::new(AugmentOptions::new(workspace(&task), 2, 0), "exterior");
        opts.parts.steps.zbuffer = ablate != Some("zbuffer");
        let pipe = Pipeline::new(&src, opts).unwrap();
        let mut obs = pipe.observer().unwrap();
        let sensor = SensorModel {
            range: src.profile.depth_range,
            ..SensorModel::default()
        };
        let (mut ok, mut all) = (0, Vec::new());
        for spec in pipe.specs() {
            let Ok(g) = pipe.synthesize(&spec, &mut obs).unwrap() else {
                continue;
            };
            // the in-hand bottle follows the gripper in every frame of the carry
            let d = &g.demo;
            let (_, first, last) = d.segments[2];
            let ee_from_obj = d.arms[0].world_from_ee[first].inverse() * d.world_from_obj[0][first];
            for t in first..=last {
                let now = d.arms[0].world_from_ee[t].inverse() * d.world_from_obj[0][t];
                let (dt, dr) = r2rgen::geom::pose_error(&now, &ee_from_obj);
                assert!(dt < 1e-9 && dr < 1e-9, "frame {t}: bottle left the gripper");
            }
            let f = demo_fidelity(&task, &src, &pipe, &g, &sensor, 15).unwrap();
            ok += f.success as usize;
            all.push(f);
        }
        let n = all.len();
        assert!(n >= 2, "{ablate:?}: only {n} demos generated");
        let sensor = FidelityStats::mean(all.iter().map(|f| &f.sensor));
        let exact = FidelityStats::mean(all.iter().map(|f| &f.exact));
        rows.push((
            ok as f64 / n as f64,
            sensor.chamfer_mean_mm,
            sensor.object_chamfer_mean_mm,
            exact.object_chamfer_mean_mm,
        ));
    }
    let (full, zb, nc) = (rows[0], rows[1], rows[2]);
    eprintln!("full {full:?} zbuffer ablation {zb:?} no completion {nc:?}");
    assert!(full.0 >= 0.95, "replay success {}", full.0);
    // Bound (each voxel representative against the other side's dense
    // cloud): the truth carries Femto Bolt-class noise, 1.5 mm at 1 m
    // growing with z², about 2.2 mm at the table's 1.2 m, and the generated
    // environment carries the source scan's own; two such surfaces sit
    // ~2.5 mm apart (the measured median). Around the objects (templates,
    // no scan noise) the mean stays under 4 mm; scene-wide the environment
    // the one scan never saw (behind the moved objects and arm) adds a
    // tail, under 6 mm. Against the exact rendered depth the objects' floor
    // is the template's own 2.5 mm spacing: under 2.5 mm. Measured: 4.1 mm
    // scene, 2.2 mm objects, 1.7 mm objects against the exact depth; the
    // ablations 12.4 mm scene (z-buffer; 14.4 mm while each robot link was
    // drawn at the density of its nearest point, so more of it leaked
    // through), 6.7 and 6.8 mm exact objects (z-buffer, completion).
    assert!(full.2 < 4.0, "object-region Chamfer {} mm", full.2);
    assert!(
        full.3 < 2.5,
        "object-region Chamfer, exact truth {} mm",
        full.3
    );
    assert!(full.1 < 6.0, "scene Chamfer {} mm", full.1);
    // without the z-buffer hidden points leak through; without completion
    // the objects show only the first frame's partial view: at least 3x,
    // scene-wide against the sensor's truth, around the objects against the
    // exact depth (the sensor's noise is a floor under every variant there).
    // Two layouts, as `r2rgen eval fidelity` runs it: how much of an object
    // the first frame missed depends on how far its layout turns it from
    // the source's view (one layout of seed 1: only 1.5x)
    assert!(
        zb.1 > 3.0 * full.1,
        "z-buffer ablation {} vs {}",
        zb.1,
        full.1
    );
    assert!(
        zb.3 > 3.0 * full.3,
        "z-buffer ablation (objects, exact) {} vs {}",
        zb.3,
        full.3
    );
    assert!(
        nc.3 > 3.0 * full.3,
        "completion ablation (objects, exact) {} vs {}",
        nc.3,
        full.3
    );
}

#[test]
fn a_generated_demo_as_mcap_holds_its_clouds_and_frame_tree() {
    use foxglove::Decode;
    use foxglove::messages::{FrameTransforms, PointCloud as FoxCloud};
    let (task, b) = place_bottle_source(1);
    let src = parsed(&task, &b);
    let pipe = Pipeline::new(
        &src,
        GenerateOptions::new(AugmentOptions::new(workspace(&task), 1, 0), "exterior"),
    )
    .unwrap();
    let mut obs = pipe.observer().unwrap();
    let spec = pipe.specs()[0].clone();
    let g = pipe.synthesize(&spec, &mut obs).unwrap().unwrap();
    let bytes = r2rgen::dataset::mcap::demo_mcap(
        &g,
        &pipe.camera,
        &["arm".to_string()],
        &[1, 2],
        4096,
        pipe.layout.dims(),
        src.rate_hz,
    )
    .unwrap();
    let (mut clouds, mut tfs) = (0, 0);
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let t = m.sequence as usize;
        match m.channel.topic.as_str() {
            "/points" => {
                let c = FoxCloud::decode(&m.data[..]).unwrap();
                assert_eq!(c.frame_id, "cam");
                assert_eq!(c.point_stride, 16);
                assert_eq!(c.data.len(), 4096 * 16);
                // point 7 of frame t: the dataset row's xyz and colour
                let row = &g.points[(t * 4096 + 7) * 6..(t * 4096 + 8) * 6];
                let p = &c.data[7 * 16..8 * 16];
                let x = f32::from_le_bytes([p[0], p[1], p[2], p[3]]);
                let z = f32::from_le_bytes([p[8], p[9], p[10], p[11]]);
                assert_eq!((x, z), (row[0], row[2]));
                assert_eq!(p[12] as f32, row[3]);
                clouds += 1;
            }
            "/tf" => {
                let f = FrameTransforms::decode(&m.data[..]).unwrap();
                let cam = f
                    .transforms
                    .iter()
                    .find(|x| x.parent_frame_id == "world" && x.child_frame_id == "cam")
                    .unwrap();
                let want = pipe.camera.world_from_cam(&g.demo, t).translation.vector;
                let got = cam.translation.as_ref().unwrap();
                assert!((got.x - want.x).abs() < 1e-12 && (got.z - want.z).abs() < 1e-12);
                assert!(f.transforms.iter().any(|x| x.child_frame_id == "object_2"));
                assert!(f.transforms.iter().any(|x| x.child_frame_id == "ee"));
                tfs += 1;
            }
            _ => {}
        }
    }
    assert_eq!((clouds, tfs), (g.demo.len(), g.demo.len()));
}

#[test]
fn expand_fill_fits_the_tabletop_and_fills_the_generated_frames() {
    use r2rgen::camera::FillMode;
    let (task, b) = place_bottle_source(1);
    let src = parsed(&task, &b);
    let filled = |fill: FillMode| {
        let mut opts =
            GenerateOptions::new(AugmentOptions::new(workspace(&task), 1, 0), "exterior");
        opts.fill = Some(fill);
        let pipe = Pipeline::new(&src, opts).unwrap();
        if let Some(e) = &pipe.expander {
            // the tabletop is the world's z = 0 plane
            assert!(
                e.planes()
                    .iter()
                    .any(|p| p.plane.normal.z.abs() > 0.999 && p.plane.offset.abs() < 0.003),
                "{:?}",
                e.planes()
            );
        }
        let mut obs = pipe.observer().unwrap();
        let g = pipe
            .specs()
            .iter()
            .find_map(|s| pipe.synthesize(s, &mut obs).unwrap().ok())
            .unwrap();
        let mut out = PointCloud::new();
        obs.observe(&src, &g.demo, 0, 1, &mut out).unwrap();
        assert_eq!(out.len(), pipe.processing.points);
        (pipe.expander.is_some(), obs.expand_filled_points())
    };
    assert_eq!(filled(FillMode::Shrink), (false, 0));
    // the moved base sees table and floor the one scan never covered
    let (fitted, n) = filled(FillMode::Expand);
    assert!(fitted && n > 1000, "{n} points filled");
}

/// A planning request for arm 0 alone, nothing in hand or resting.
struct OneArm {
    world_from_base: nalgebra::Isometry3<f64>,
    begin: nalgebra::Isometry3<f64>,
    goal: nalgebra::Isometry3<f64>,
    path: Vec<nalgebra::Isometry3<f64>>,
    seed: Vec<f64>,
    width: f64,
}

impl OneArm {
    fn request<'a>(&self, src: &'a ParsedSource) -> r2rgen::augment::plan::MotionRequest<'a> {
        r2rgen::augment::plan::MotionRequest {
            rig: &src.rig,
            world_from_base: vec![self.world_from_base],
            begin: vec![self.begin],
            goal: vec![self.goal],
            include_begin: true,
            source_path: vec![self.path.clone()],
            seeds: vec![self.seed.clone()],
            widths: vec![self.width],
            in_hand: vec![],
            resting: vec![],
            objects: src,
            max_joint_step: 0.35,
        }
    }
}

#[test]
fn a_wall_too_high_to_lift_over_is_passed_by_the_joint_space_planner() {
    use r2rgen::augment::plan::MotionPlanner;
    let (task, b) = place_bottle_source(1);
    let mut src = parsed(&task, &b);
    let arm = &src.replays[0].arms[0];
    // the first motion segment: from the start toward the bottle
    let seg = src.segments.iter().find(|s| !s.is_skill()).unwrap();
    let (begin, goal) = (arm.world_from_ee[seg.first], arm.world_from_ee[seg.last]);
    let seed = arm.joints[seg.first].clone();
    let path: Vec<_> = arm.world_from_ee[seg.first..=seg.last].to_vec();
    let world_from_base =
        src.world_from_mobile_base * src.rig.mobile_base_from_arm_base(0, src.lift);
    let one = OneArm {
        world_from_base,
        begin,
        goal,
        path,
        seed,
        width: arm.width[seg.first],
    };
    let open = MotionPlanner::new(&src, 0.01).unwrap();
    assert_eq!(
        open.plan(one.request(&src)).unwrap().candidate,
        0,
        "free space: lift-transfer-descend"
    );
    // a 1 m tall, 12 cm wide, 2 cm thin wall across the middle of the way
    let (a, g) = (begin.translation.vector, goal.translation.vector);
    let mid = 0.5 * (a + g);
    let along = nalgebra::Vector3::new(g.x - a.x, g.y - a.y, 0.0).normalize();
    let across = nalgebra::Vector3::new(-along.y, along.x, 0.0);
    let inside = |p: &nalgebra::Vector3<f64>, grow: f64| {
        let d = p - mid;
        d.dot(&along).abs() <= 0.01 + grow && d.dot(&across).abs() <= 0.06 + grow && p.z <= 1.0
    };
    for i in 0..=60 {
        for j in 0..=250 {
            for l in 0..=2 {
                let p = mid
                    + across * (-0.06 + 0.002 * i as f64)
                    + along * (-0.01 + 0.01 * l as f64)
                    + nalgebra::Vector3::new(0.0, 0.0, 0.004 * j as f64 - mid.z);
                src.env.push(
                    glam::Vec3::new(p.x as f32, p.y as f32, p.z as f32),
                    Some([90; 3]),
                );
            }
        }
    }
    let walled = MotionPlanner::new(&src, 0.01).unwrap();
    let m = walled.plan(one.request(&src)).unwrap();
    assert_eq!(m.candidate, 3, "every Cartesian candidate crosses the wall");
    let (dt, dr) = r2rgen::geom::pose_error(&m.world_from_ee[0][0], &begin);
    assert!(dt < 1e-6 && dr < 1e-6, "starts at the begin pose");
    let last = m.world_from_ee.last().unwrap()[0];
    assert!(
        (last.translation.vector - g).norm() < 0.05,
        "ends next to the goal"
    );
    for (t, (x, q)) in m.world_from_ee.iter().zip(&m.q).enumerate() {
        let p = x[0].translation.vector;
        assert!(
            !inside(&p, 0.02),
            "frame {t}: the gripper is in the wall at {p}"
        );
        if t > 0 {
            let step = q[0]
                .iter()
                .zip(&m.q[t - 1][0])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(step <= 0.35, "frame {t}: joint step {step}");
        }
    }
    // the same request plans the same motion
    assert_eq!(walled.plan(one.request(&src)).unwrap(), m);
}
