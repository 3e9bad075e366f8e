//! Objects and annotation from the usual tools (issue 19, part 3):
//! `export foundationpose`, `import object` (FoundationPose poses, a mesh
//! or a cloud as template, SAM-style masks), `inspect --png` (templates
//! re-projected over the measured depth, residuals, flagged frames) and
//! `annotate` (segments proposed from the gripper and the object poses),
//! on sim recordings whose true poses and annotation are known.

use std::path::Path;
use std::process::Command;

use r2rgen::source::{Annotation, Bundle, SegmentKind};

fn r2rgen(dir: &Path, args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn json(s: &str) -> serde_json::Value {
    serde_json::from_str(s).unwrap_or_else(|e| panic!("{e}: {s}"))
}

fn record(dir: &Path, task: &str, out: &str) {
    let (code, _, err) = r2rgen(
        dir,
        &["sim", "record", "--task", task, "--seed", "3", "--out", out],
    );
    assert_eq!(code, 0, "{err}");
}

/// A closed cylinder (radius r, height h, base at z = 0) as OBJ text, in `unit` metres per unit.
fn cylinder_obj(r: f64, h: f64, unit: f64) -> String {
    let n = 48;
    let mut s = String::new();
    for (z, _) in [(0.0, 0), (h, 1)] {
        for k in 0..n {
            let a = std::f64::consts::TAU * k as f64 / n as f64;
            s += &format!(
                "v {} {} {}\n",
                r * a.cos() / unit,
                r * a.sin() / unit,
                z / unit
            );
        }
    }
    s += &format!("v 0 0 0\nv 0 0 {}\n", h / unit);
    let (c0, c1) = (2 * n + 1, 2 * n + 2);
    for k in 0..n {
        let (a, b) = (k + 1, (k + 1) % n + 1);
        s += &format!("f {a} {b} {}\nf {a} {} {}\n", b + n, b + n, a + n);
        s += &format!("f {c0} {b} {a}\nf {c1} {} {}\n", a + n, b + n);
    }
    s
}

/// FoundationPose's output for object `id` of a bundle: `ob_in_cam/NAME.txt` per frame,
/// `%.18e` numbers as numpy's savetxt writes them, named by `name(frame)`.
fn foundationpose_output(
    bundle: &Path,
    id: u32,
    out: &Path,
    name: impl Fn(usize) -> String,
) -> usize {
    std::fs::create_dir_all(out).unwrap();
    let mut n = 0;
    while let Ok(t) = std::fs::read_to_string(bundle.join(format!("poses/{id}/{n:06}.txt"))) {
        let vals: Vec<f64> = t.split_whitespace().map(|v| v.parse().unwrap()).collect();
        let text: String = vals
            .chunks(4)
            .map(|r| {
                r.iter()
                    .map(|v| format!("{v:.18e}"))
                    .collect::<Vec<_>>()
                    .join(" ")
                    + "\n"
            })
            .collect();
        std::fs::write(out.join(format!("{}.txt", name(n))), text).unwrap();
        n += 1;
    }
    n
}

/// A PNG written by the png crate in any colour type.
fn write_png(
    path: &Path,
    w: u32,
    h: u32,
    colour: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) {
    let f = std::fs::File::create(path).unwrap();
    let mut e = png::Encoder::new(std::io::BufWriter::new(f), w, h);
    e.set_color(colour);
    e.set_depth(depth);
    e.write_header().unwrap().write_image_data(data).unwrap();
}

fn copy_all(from: &Path, to: &Path) {
    if from.is_dir() {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            copy_all(&e.path(), &to.join(e.file_name()));
        }
    } else {
        std::fs::copy(from, to).unwrap();
    }
}

fn structure(a: &Annotation) -> Vec<(SegmentKind, Vec<u32>, Vec<u32>)> {
    a.annotations
        .iter()
        .map(|s| (s.kind, s.target.clone(), s.in_hand().collect()))
        .collect()
}

#[test]
fn foundationpose_and_sam_outputs_import_for_any_object_id() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    record(d, "place_bottle", "truth");
    let truth = Bundle::read(&d.join("truth")).unwrap();
    let n = truth.frame_count();
    let k = truth.setup.camera.profile.intrinsics;
    // the bundle as a real recording leaves it: no objects, no annotation
    std::fs::create_dir(d.join("src")).unwrap();
    for f in [
        "setup.toml",
        "recording.mcap",
        "recording_1.mcap",
        "recording_2.mcap",
        "empty_scene",
    ] {
        copy_all(&d.join("truth").join(f), &d.join("src").join(f));
    }
    // the frames FoundationPose and SAM run on
    let (code, stdout, err) = r2rgen(d, &["export", "foundationpose", "src", "--out", "fp"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(json(&stdout)["frames"], n);
    // stderr is a pipe: progress lines, the last one at n/n
    assert!(
        err.contains(&format!("export foundationpose: {n}/{n} frames")),
        "{err}"
    );
    let kt: Vec<f64> = std::fs::read_to_string(d.join("fp/cam_K.txt"))
        .unwrap()
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(kt.len(), 9);
    assert!(
        (kt[0] - k.fx).abs() < 1e-5
            && (kt[2] - k.cx).abs() < 1e-5
            && (kt[4] - k.fy).abs() < 1e-5
            && (kt[5] - k.cy).abs() < 1e-5
    );
    assert!(
        (kt[8] - 1.0).abs() < 1e-12 && kt[1] == 0.0 && kt[3] == 0.0 && kt[6] == 0.0 && kt[7] == 0.0
    );
    for f in [0, n - 1] {
        let dp = r2rgen::source::image::read_png(&d.join(format!("fp/depth/{f:06}.png"))).unwrap();
        let depth: Vec<u16> = dp
            .bytes
            .chunks(2)
            .map(|b| u16::from_be_bytes([b[0], b[1]]))
            .collect();
        assert_eq!(
            depth, truth.recordings[0].frames[f].depth_mm,
            "depth of frame {f} in millimetres"
        );
        let rgb = r2rgen::source::image::read_png(&d.join(format!("fp/rgb/{f:06}.png"))).unwrap();
        assert_eq!(
            rgb.bytes,
            truth.recordings[0].frames[f].colour.as_flattened()
        );
    }
    assert!(!d.join(format!("fp/rgb/{n:06}.png")).exists());
    // an export that exists is refused
    let (code, _, err) = r2rgen(d, &["export", "foundationpose", "src", "--out", "fp"]);
    assert_eq!(code, 2, "{err}");

    // the bottle comes in as object 2 and the coaster as object 1 (ids are the user's):
    // the bottle's poses named by timestamps, its template the sim's cloud, its mask RGBA
    let stamps = |f: usize| format!("{}", 1_700_000_000_000_000_000u64 + f as u64 * 200_000_000);
    assert_eq!(
        foundationpose_output(&d.join("truth"), 1, &d.join("bottle_poses"), stamps),
        n
    );
    let m = &truth.objects[0].mask;
    let rgba: Vec<u8> = m
        .iter()
        .flat_map(|v| {
            if *v > 0 {
                [200, 30, 30, 128]
            } else {
                [0, 0, 0, 0]
            }
        })
        .collect();
    write_png(
        &d.join("bottle_mask.png"),
        k.width,
        k.height,
        png::ColorType::Rgba,
        png::BitDepth::Eight,
        &rgba,
    );
    let (code, stdout, err) = r2rgen(
        d,
        &[
            "import",
            "object",
            "src",
            "--id",
            "2",
            "--poses",
            "bottle_poses",
            "--template",
            "truth/objects/1.ply",
            "--mask",
            "bottle_mask.png",
        ],
    );
    assert_eq!(code, 0, "{err}");
    let rep = json(&stdout);
    assert_eq!(rep["template_from"], "cloud");
    assert_eq!(rep["template_points"], truth.objects[0].template.len());
    assert_eq!(rep["poses"][0], stamps(0));
    // the coaster: a mesh in millimetres, its mask one label of a 16-bit label image
    let coaster = cylinder_obj(0.05, 0.012, 0.001);
    std::fs::write(d.join("coaster.obj"), &coaster).unwrap();
    assert_eq!(
        foundationpose_output(&d.join("truth"), 2, &d.join("coaster_poses"), |f| format!(
            "{f:06}"
        )),
        n
    );
    let labels: Vec<u8> = (0..(k.width * k.height) as usize)
        .flat_map(|i| {
            let v: u16 = if truth.objects[1].mask[i] > 0 {
                7
            } else if truth.objects[0].mask[i] > 0 {
                3
            } else {
                0
            };
            v.to_be_bytes()
        })
        .collect();
    write_png(
        &d.join("labels.png"),
        k.width,
        k.height,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
        &labels,
    );
    let coaster_args = [
        "import",
        "object",
        "src",
        "--id",
        "1",
        "--poses",
        "coaster_poses",
        "--template",
        "coaster.obj",
        "--mask",
        "labels.png",
        "--mask-label",
        "7",
    ];
    // read as metres it is 100 m across: refused, naming the scale that fits
    let (code, _, err) = r2rgen(d, &coaster_args);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("coaster.obj") && err.contains("--scale 0.001"),
        "{err}"
    );
    let mut with_scale = coaster_args.to_vec();
    with_scale.extend(["--scale", "0.001"]);
    let (code, stdout, err) = r2rgen(d, &with_scale);
    assert_eq!(code, 0, "{err}");
    let rep = json(&stdout);
    // area of a closed cylinder r = 5 cm, h = 12 mm (the 48-gon's is 0.3 % less), 160k points per m²
    let area = 2.0 * std::f64::consts::PI * 0.05 * (0.05 + 0.012);
    let pts = rep["template_points"].as_f64().unwrap();
    assert!(
        (pts / (area * 160_000.0) - 1.0).abs() < 0.01,
        "{pts} points for {area} m²"
    );
    assert!((rep["extent_m"].as_f64().unwrap() - 0.1).abs() < 1e-3);
    // a second import of the same id is refused without --replace
    let (code, _, err) = r2rgen(d, &with_scale);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--replace"), "{err}");
    with_scale.push("--replace");
    let (code, _, err) = r2rgen(d, &with_scale);
    assert_eq!(code, 0, "{err}");

    // every pose and mask came in as it went out
    let draft = Bundle::read_draft(&d.join("src")).unwrap();
    assert!(!draft.complete);
    let by_id = |id: u32| draft.bundle.objects.iter().find(|o| o.id == id).unwrap();
    for (ours, theirs) in [(2u32, 0usize), (1, 1)] {
        let (o, t) = (by_id(ours), &truth.objects[theirs]);
        assert_eq!(o.mask, t.mask, "object {ours}'s mask");
        for f in 0..n {
            let e = (o.cam_from_obj[f].to_homogeneous() - t.cam_from_obj[f].to_homogeneous())
                .abs()
                .max();
            assert!(e < 1e-12, "object {ours} frame {f}: {e}");
        }
    }
    // inspect reports the residuals, says what is missing and exits 2
    let (code, stdout, err) = r2rgen(d, &["inspect", "src", "--png", "pics"]);
    assert_eq!(code, 2, "{err}");
    let info = json(&stdout);
    assert_eq!(info["complete"], false);
    assert!(
        info["missing"][0]
            .as_str()
            .unwrap()
            .contains("r2rgen annotate"),
        "{info}"
    );
    for o in info["objects"].as_array().unwrap() {
        let mean = o["residual_mean_mm"].as_f64().unwrap();
        assert!(mean < 6.0, "object {}: {mean} mm", o["id"]);
        assert!(o["mask_iou"].as_f64().unwrap() > 0.7, "{o}");
        assert_eq!(o["flagged_frames"], serde_json::json!([]), "{o}");
    }
    let csv = std::fs::read_to_string(d.join("pics/residuals.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 2 * n);
    for f in [0, n / 3, 2 * n / 3, n - 1] {
        assert!(
            d.join(format!("pics/frame_{f:06}.png")).is_file(),
            "frame {f}"
        );
    }
    // annotate proposes what the expert did (object ids swapped), writes it, and the bundle is whole
    let (code, stdout, err) = r2rgen(d, &["annotate", "src", "--write"]);
    assert_eq!(code, 0, "{err}");
    let swap = |v: &[u32]| -> Vec<u32> { v.iter().map(|i| 3 - i).collect() };
    let want: Vec<_> = structure(&truth.annotation)
        .into_iter()
        .map(|(k, t, h)| (k, swap(&t), swap(&h)))
        .collect();
    let got: Annotation = serde_json::from_value(json(&stdout)["proposal"].clone()).unwrap();
    assert_eq!(structure(&got), want);
    let b = Bundle::read(&d.join("src")).unwrap();
    assert_eq!(b.annotation, got);
    let (code, stdout, err) = r2rgen(d, &["inspect", "src"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(json(&stdout)["complete"], true);
    // a second --write is refused; --force replaces
    let (code, _, err) = r2rgen(d, &["annotate", "src", "--write"]);
    assert_eq!(code, 2, "{err}");
    let (code, stdout, _) = r2rgen(d, &["annotate", "src"]);
    assert_eq!(code, 0);
    assert_eq!(json(&stdout)["agrees"], true);
}

#[test]
fn inspect_flags_the_frames_whose_pose_is_off() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // named after its task, in the directory the commands run in: the task
    // `place_bottle` is the built-in one, not this directory
    record(d, "place_bottle", "place_bottle");
    // object 1 (the bottle, still on the table) shifted 3 cm sideways in frames 10..=12
    for f in 10..=12 {
        let p = d.join(format!("place_bottle/poses/1/{f:06}.txt"));
        let mut v: Vec<f64> = std::fs::read_to_string(&p)
            .unwrap()
            .split_whitespace()
            .map(|x| x.parse().unwrap())
            .collect();
        v[3] += 0.03;
        std::fs::write(
            &p,
            v.iter()
                .map(|x| format!("{x:e}"))
                .collect::<Vec<_>>()
                .join(" "),
        )
        .unwrap();
    }
    let (code, stdout, err) = r2rgen(
        d,
        &[
            "inspect",
            "place_bottle",
            "--png",
            "pics",
            "--flag-mm",
            "10",
        ],
    );
    assert_eq!(code, 0, "{err}");
    let info = json(&stdout);
    assert_eq!(
        info["objects"][0]["flagged_frames"],
        serde_json::json!([10, 11, 12]),
        "{info}"
    );
    assert_eq!(
        info["objects"][1]["flagged_frames"],
        serde_json::json!([]),
        "{info}"
    );
    let worst = &info["objects"][0]["residual_worst"];
    assert!(
        (10..=12).contains(&worst[0].as_u64().unwrap()) && worst[1].as_f64().unwrap() > 10.0,
        "{worst}"
    );
    assert!(err.contains("[10, 11, 12]"), "{err}");
    // the flagged frames are drawn
    for f in [10, 11, 12] {
        assert!(d.join(format!("pics/frame_{f:06}.png")).is_file());
    }
    // the CSV says the same, row by row
    let csv = std::fs::read_to_string(d.join("pics/residuals.csv")).unwrap();
    let flagged: Vec<(u32, usize)> = csv
        .lines()
        .skip(1)
        .filter(|l| l.ends_with(",1"))
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            (c[0].parse().unwrap(), c[1].parse().unwrap())
        })
        .collect();
    assert_eq!(flagged, vec![(1, 10), (1, 11), (1, 12)]);
    // --frames picks the pictures; out of range is a user error
    let (code, _, err) = r2rgen(
        d,
        &[
            "inspect",
            "place_bottle",
            "--png",
            "pics2",
            "--frames",
            "5,7",
        ],
    );
    assert_eq!(code, 0, "{err}");
    let mut names: Vec<String> = std::fs::read_dir(d.join("pics2"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["frame_000005.png", "frame_000007.png", "residuals.csv"]
    );
    let (code, _, err) = r2rgen(d, &["inspect", "place_bottle", "--frames", "100000"]);
    assert_eq!(code, 2, "{err}");
}

#[test]
fn annotate_proposes_the_experts_segments_on_every_task() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let mut report = Vec::new();
    for task in [
        "place_bottle",
        "stack_brick",
        "build_bridge",
        "pot_food",
        "open_jar",
        "hang_cup",
        "grasp_box",
        "store_item",
    ] {
        record(d, task, task);
        let truth = Bundle::read(&d.join(task)).unwrap();
        let p = r2rgen::source::annotate::propose(&truth, &Default::default()).unwrap();
        assert_eq!(
            structure(&p.annotation),
            structure(&truth.annotation),
            "{task}: {:?}",
            p.events
        );
        assert_eq!(p.annotation.masks, truth.annotation.masks);
        assert_eq!(p.annotation.arms, truth.annotation.arms);
        p.annotation.validate(truth.frame_count()).unwrap();
        let off: Vec<usize> = p
            .annotation
            .annotations
            .iter()
            .zip(&truth.annotation.annotations)
            .map(|(a, b)| a.frame.abs_diff(b.frame))
            .collect();
        assert!(
            off.iter().all(|o| *o <= 9),
            "{task}: boundaries off by {off:?} frames"
        );
        report.push(format!("{task}: {off:?}"));
    }
    eprintln!(
        "boundary offsets (frames) against the expert's:\n{}",
        report.join("\n")
    );
}

#[test]
fn bad_object_inputs_are_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    record(d, "place_bottle", "b");
    let b = Bundle::read(&d.join("b")).unwrap();
    let n = b.frame_count();
    let k = b.setup.camera.profile.intrinsics;
    foundationpose_output(&d.join("b"), 1, &d.join("poses"), |f| format!("{f:06}"));
    let mask: Vec<u8> = b.objects[0].mask.iter().map(|v| (*v > 0) as u8).collect();
    write_png(
        &d.join("mask01.png"),
        k.width,
        k.height,
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        &mask,
    );
    let base = [
        "import",
        "object",
        "b",
        "--id",
        "3",
        "--poses",
        "poses",
        "--template",
        "b/objects/1.ply",
        "--mask",
        "mask01.png",
    ];
    let run = |edit: &dyn Fn(&mut Vec<String>)| {
        let mut a: Vec<String> = base.iter().map(|s| s.to_string()).collect();
        edit(&mut a);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        r2rgen(d, &a)
    };
    // one pose file too few
    std::fs::rename(
        d.join(format!("poses/{:06}.txt", n - 1)),
        d.join("last.txt"),
    )
    .unwrap();
    let (code, _, err) = run(&|_| {});
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains(&format!("{} pose files", n - 1)) && err.contains(&format!("{n} frames")),
        "{err}"
    );
    std::fs::rename(
        d.join("last.txt"),
        d.join(format!("poses/{:06}.txt", n - 1)),
    )
    .unwrap();
    // a pose that is not rigid, named with its frame
    let p5 = d.join("poses/000005.txt");
    let good = std::fs::read_to_string(&p5).unwrap();
    std::fs::write(&p5, "2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    let (code, _, err) = run(&|_| {});
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("000005.txt") && err.contains("frame 5"),
        "{err}"
    );
    // in millimetres
    std::fs::write(&p5, "1 0 0 0\n0 1 0 0\n0 0 1 800\n0 0 0 1\n").unwrap();
    let (code, _, err) = run(&|_| {});
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("metres"), "{err}");
    std::fs::write(&p5, good).unwrap();
    // a mask of another size, a label on a colour image, an empty mask
    write_png(
        &d.join("small.png"),
        64,
        64,
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
        &[255; 64 * 64],
    );
    let (code, _, err) = run(&|a| a[10] = "small.png".into());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("64x64"), "{err}");
    // a header that claims 100000 x 100000 pixels is refused by its size, not allocated
    let mut bomb = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend(100_000u32.to_be_bytes());
    ihdr.extend(100_000u32.to_be_bytes());
    ihdr.extend([8, 0, 0, 0, 0]);
    bomb.extend(13u32.to_be_bytes());
    bomb.extend(&ihdr);
    bomb.extend(crc32fast::hash(&ihdr).to_be_bytes());
    let mut idat = b"IDAT".to_vec();
    idat.extend([0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]);
    bomb.extend(((idat.len() - 4) as u32).to_be_bytes());
    bomb.extend(&idat);
    bomb.extend(crc32fast::hash(&idat).to_be_bytes());
    std::fs::write(d.join("bomb.png"), &bomb).unwrap();
    let (code, _, err) = run(&|a| a[10] = "bomb.png".into());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("100000x100000"), "{err}");
    let rgb = vec![255u8; (k.width * k.height * 3) as usize];
    write_png(
        &d.join("rgb.png"),
        k.width,
        k.height,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &rgb,
    );
    let (code, _, err) = run(&|a| {
        a[10] = "rgb.png".into();
        a.extend(["--mask-label".into(), "1".into()]);
    });
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("label"), "{err}");
    let (code, _, err) = run(&|a| a.extend(["--mask-label".into(), "9".into()]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("0 of"), "{err}");
    // a template that is not a mesh or cloud r2rgen reads, and a corrupt PLY
    std::fs::write(d.join("t.xyz"), "0 0 0\n").unwrap();
    let (code, _, err) = run(&|a| a[8] = "t.xyz".into());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("t.xyz"), "{err}");
    std::fs::write(d.join("bad.ply"), "ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nproperty float y\nproperty float z\nend_header\n").unwrap();
    let (code, _, err) = run(&|a| a[8] = "bad.ply".into());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("bad.ply"), "{err}");
    // nothing of object 3 was left behind by the refused runs
    for p in ["objects/3.ply", "masks/3.png", "poses/3"] {
        assert!(!d.join("b").join(p).exists(), "{p}");
    }
    let staged: Vec<_> = std::fs::read_dir(d.join("b"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .starts_with(".import-")
        })
        .collect();
    assert!(staged.is_empty(), "a staging directory was left behind");
    // the 0/1 mask imports, and annotation.json gains the object
    let (code, _, err) = run(&|_| {});
    assert_eq!(code, 0, "{err}");
    let a: Annotation =
        serde_json::from_str(&std::fs::read_to_string(d.join("b/annotation.json")).unwrap())
            .unwrap();
    assert_eq!(a.masks.get(&3).map(String::as_str), Some("masks/3.png"));
    // an object with a template but no poses is named by inspect's reader
    std::fs::remove_file(d.join("b/annotation.json")).unwrap();
    std::fs::remove_dir_all(d.join("b/poses/3")).unwrap();
    let (code, _, err) = r2rgen(d, &["inspect", "b"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("object 3") && err.contains("poses/3/"),
        "{err}"
    );
}
