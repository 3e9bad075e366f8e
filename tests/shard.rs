//! Sharded generation (`generate --shard K/N`) and `dataset merge`: the
//! merged parts are the unsharded dataset byte for byte (arrays, episode
//! ends, preview; the report but for its path and timings) for N = 1, 2,
//! 3 and 7, a part may be empty, and a wrong set of parts is refused with
//! the part and the field named, leaving nothing behind.

use std::path::{Path, PathBuf};
use std::process::Command;

use r2rgen::augment::{AugmentOptions, Workspace};
use r2rgen::dataset::merge::{MergeError, merge};
use r2rgen::dataset::zarr::OutputClaim;
use r2rgen::generate::{GenerateOptions, Pipeline, Report, Shard, run};
use r2rgen::parse::{ParseOptions, ParsedSource};
use r2rgen::robot::builtin_rig;
use r2rgen::sim::SensorModel;
use r2rgen::sim::record::{RecordOptions, record};
use r2rgen::sim::task::TaskSpec;

fn source() -> (TaskSpec, ParsedSource) {
    let task = TaskSpec::builtin("place_bottle").unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let opts = RecordOptions {
        camera: "exterior".into(),
        replays: 1,
        seed: 0,
        layout: Some(task.default_layout()),
        sensor: SensorModel::default(),
        template_density: r2rgen::sim::record::TEMPLATE_DENSITY,
    };
    let b = record(&task, rig.clone(), &opts, |_| {}).unwrap();
    let src = ParsedSource::new(&b, rig, &ParseOptions::default()).unwrap();
    (task, src)
}

fn generate(
    task: &TaskSpec,
    src: &ParsedSource,
    layouts: usize,
    seed: u64,
    shard: Option<Shard>,
    out: &Path,
) -> Report {
    let mut opts = GenerateOptions::new(
        AugmentOptions::new(Workspace::of_task(task), layouts, seed),
        "exterior",
    );
    opts.shard = shard;
    let pipe = Pipeline::new(src, opts).unwrap();
    run(&pipe, out, false, None, Some(task.name.clone()), |_, _| {}).unwrap()
}

/// Every file under `dir` but report.json, with its bytes, sorted by path.
fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().is_some_and(|n| n != "report.json") {
                let rel = p.strip_prefix(dir).unwrap().display().to_string();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

/// report.json without the fields a merge cannot reproduce: the path, the
/// timings and the rate computed from them.
fn report_of(dir: &Path) -> serde_json::Value {
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    let m = v.as_object_mut().unwrap();
    for k in ["dataset", "timings", "frames_per_s"] {
        assert!(m.remove(k).is_some(), "report.json lacks {k}");
    }
    v
}

fn merged(parts: &[PathBuf], out: &Path) -> Result<Report, MergeError> {
    merge(parts, OutputClaim::new(out, false).unwrap(), |_, _| {})
}

#[test]
fn shard_ranges_cover_the_candidates_once_in_order() {
    for candidates in [0usize, 1, 2, 9, 10, 27, 1000] {
        for count in [1usize, 2, 3, 7, 12] {
            let mut next = 0;
            for index in 0..count {
                let r = Shard { index, count }.range(candidates);
                assert_eq!(r.start, next, "{candidates} in {count}: part {index}");
                assert!(r.len() <= candidates.div_ceil(count), "balanced");
                next = r.end;
            }
            assert_eq!(next, candidates);
        }
    }
    assert_eq!(Shard::parse("3/7"), Ok(Shard { index: 3, count: 7 }));
    assert_eq!(Shard::parse("0/1"), Ok(Shard { index: 0, count: 1 }));
    for bad in ["7/7", "1/0", "-1/3", "3", "a/3", "1/b", "", "/", "1/3/4"] {
        assert!(Shard::parse(bad).is_err(), "{bad:?} accepted");
    }
}

#[test]
fn merged_parts_are_the_unsharded_dataset_byte_for_byte() {
    let (task, src) = source();
    let tmp = tempfile::tempdir().unwrap();
    let whole = tmp.path().join("whole.zarr");
    let r = generate(&task, &src, 3, 0, None, &whole);
    assert_eq!(r.candidates, 9);
    assert!(r.written >= 3, "{r:?}");
    let (want_files, want_report) = (files(&whole), report_of(&whole));
    assert!(want_files.iter().any(|(p, _)| p == "preview.png"));
    for count in [1usize, 2, 3, 7] {
        let mut parts: Vec<PathBuf> = (0..count)
            .map(|index| {
                let p = tmp.path().join(format!("n{count}_part{index}.zarr"));
                let r = generate(&task, &src, 3, 0, Some(Shard { index, count }), &p);
                assert_eq!(r.shard, Some(Shard { index, count }));
                assert_eq!(
                    r.candidates,
                    Shard { index, count }.range(9).len(),
                    "part {index}/{count}"
                );
                p
            })
            .collect();
        // the parts in any order
        parts.reverse();
        let out = tmp.path().join(format!("merged{count}.zarr"));
        let m = merged(&parts, &out).unwrap();
        assert_eq!(m.written, r.written);
        assert_eq!(m.frames, r.frames);
        assert_eq!(files(&out), want_files, "N = {count}: the files differ");
        assert_eq!(
            report_of(&out),
            want_report,
            "N = {count}: the reports differ"
        );
        assert!(m.timings.contains_key("merge_s"));
    }
    // every part's report says which part it is and of which run
    let p = report_of(&tmp.path().join("n3_part1.zarr"));
    assert_eq!(p["shard"], serde_json::json!({"index": 1, "count": 3}));
    assert_eq!(p["sample_digest"], want_report["sample_digest"]);
    assert_eq!(want_report["shard"], serde_json::Value::Null);
}

fn r2rgen(args: &[&str]) -> (i32, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(args)
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("out") || n.contains(".partial") || n.contains(".lock"))
        .collect()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.path().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn an_empty_part_merges_and_a_wrong_set_of_parts_is_refused_by_name() {
    let (task, src) = source();
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    // 3 candidates in 4 parts: part 0 holds none and is still a dataset
    let whole = d.join("whole.zarr");
    generate(&task, &src, 1, 0, None, &whole);
    let parts: Vec<PathBuf> = (0..4)
        .map(|index| {
            let p = d.join(format!("p{index}.zarr"));
            let r = generate(&task, &src, 1, 0, Some(Shard { index, count: 4 }), &p);
            if index == 0 {
                assert_eq!((r.candidates, r.written, r.frames), (0, 0, 0));
            }
            p
        })
        .collect();
    let m = merged(&parts, &d.join("all.zarr")).unwrap();
    assert_eq!(files(&d.join("all.zarr")), files(&whole));
    assert_eq!(m.candidates, 3);
    let s = |p: &PathBuf| p.to_str().unwrap().to_string();
    let base = |extra: &[String]| {
        let mut v = vec![
            "dataset".to_string(),
            "merge".into(),
            s(&d.join("out.zarr")),
        ];
        v.extend_from_slice(extra);
        v
    };
    let run = |args: Vec<String>| {
        let a: Vec<&str> = args.iter().map(|x| x.as_str()).collect();
        r2rgen(&a)
    };
    // a part missing
    let (code, err) = run(base(&[s(&parts[0]), s(&parts[1]), s(&parts[3])]));
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("missing: K = 2") && err.contains("--shard K/4"),
        "{err}"
    );
    // a part twice
    let (code, err) = run(base(&[
        s(&parts[0]),
        s(&parts[1]),
        s(&parts[1]),
        s(&parts[2]),
    ]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("part 1/4 is given twice"), "{err}");
    // a part of another run (another seed)
    let other = d.join("other.zarr");
    generate(
        &task,
        &src,
        1,
        5,
        Some(Shard { index: 3, count: 4 }),
        &other,
    );
    let (code, err) = run(base(&[s(&parts[0]), s(&parts[1]), s(&parts[2]), s(&other)]));
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("other.zarr/report.json") && err.contains("field sample_digest"),
        "{err}"
    );
    // a whole dataset is not a part
    let (code, err) = run(base(&[s(&whole)]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("field shard: null"), "{err}");
    // a copy of part 1 damaged by `edit`, merged with the other parts
    let damaged = |name: &str, edit: &dyn Fn(&Path)| {
        let copy = d.join(name);
        if !copy.exists() {
            copy_dir(&parts[1], &copy);
        }
        edit(&copy);
        run(base(&[s(&parts[0]), s(&copy), s(&parts[2]), s(&parts[3])]))
    };
    // a part whose chunk went missing in a copy (zarr would read zeros)
    let (code, err) = damaged("broken.zarr", &|p| {
        std::fs::remove_file(p.join("data/state/0.0")).unwrap()
    });
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("broken.zarr/data/state/0.0") && err.contains("missing"),
        "{err}"
    );
    // without digests.json the same loss is still caught by the shapes
    let (code, err) = damaged("broken.zarr", &|p| {
        std::fs::remove_file(p.join("digests.json")).unwrap()
    });
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("broken.zarr/data/state") && err.contains("chunk 0.0"),
        "{err}"
    );
    // a truncated chunk
    let (code, err) = damaged("bad.zarr", &|p| {
        let chunk = p.join("data/point_cloud/0.0.0");
        let bytes = std::fs::read(&chunk).unwrap();
        std::fs::write(&chunk, &bytes[..bytes.len() / 2]).unwrap();
    });
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("bad.zarr/data/point_cloud/0.0.0"), "{err}");
    // one flipped byte in a state chunk: Blosc still decodes it (to a wrong
    // value); the CRC in digests.json does not match
    let (code, err) = damaged("flipped.zarr", &|p| {
        let chunk = p.join("data/state/0.0");
        let mut bytes = std::fs::read(&chunk).unwrap();
        let k = bytes.len() - 5;
        bytes[k] ^= 0x10;
        std::fs::write(&chunk, &bytes).unwrap();
    });
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("flipped.zarr/data/state/0.0") && err.contains("CRC-32"),
        "{err}"
    );
    assert!(!d.join("out.zarr").exists(), "nothing is written");
    // a corrupt report
    let junk = d.join("junk.zarr");
    copy_dir(&parts[2], &junk);
    std::fs::write(
        junk.join("report.json"),
        "{\"format\": \"r2rgen-dataset\", ",
    )
    .unwrap();
    let (code, err) = run(base(&[s(&parts[0]), s(&parts[1]), s(&junk), s(&parts[3])]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("junk.zarr/report.json"), "{err}");
    // a path that is no dataset, and a part given as the output
    let (code, err) = run(base(&[s(&d.join("nowhere.zarr"))]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("nowhere.zarr/report.json"), "{err}");
    let (code, err) = r2rgen(&[
        "dataset",
        "merge",
        &s(&parts[1]),
        &s(&parts[0]),
        &s(&parts[1]),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("already exists"), "{err}");
    let before = files(&parts[1]);
    let (code, err) = r2rgen(&[
        "dataset",
        "merge",
        "--force",
        &s(&parts[1]),
        &s(&parts[0]),
        &s(&parts[1]),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("is (or holds, or lies inside) the output"),
        "{err}"
    );
    assert_eq!(files(&parts[1]), before, "the part was touched");
    assert!(leftovers(d).is_empty(), "{:?}", leftovers(d));
    // the CLI merges the right set, and refuses to write over it without --force
    let all: Vec<String> = parts.iter().map(s).collect();
    let (code, err) = run(base(&all));
    assert_eq!(code, 0, "{err}");
    assert_eq!(files(&d.join("out.zarr")), files(&whole));
    let (code, err) = run(base(&all));
    assert_eq!(code, 2, "{err}");
    // generate's --shard errors
    let (code, err) = r2rgen(&["generate", "--shard", "4/4"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("--shard") && err.contains("K must be below N"),
        "{err}"
    );
    let (code, err) = r2rgen(&["generate", "--shard", "0/2", "--mcap", &s(&d.join("m"))]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("--mcap cannot be combined with --shard"),
        "{err}"
    );
}

/// Decoded rows of every episode of a dataset.
fn rows(dir: &Path) -> Vec<r2rgen::dataset::zarr::EpisodeRows> {
    let r = r2rgen::dataset::zarr::DatasetReader::open(dir).unwrap();
    (0..r.episode_ends.len())
        .map(|e| r.episode(e).unwrap())
        .collect()
}

fn compressor(dir: &Path, array: &str) -> serde_json::Value {
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(array).join(".zarray")).unwrap())
            .unwrap();
    meta["compressor"].clone()
}

#[test]
fn the_codec_changes_the_bytes_on_disk_not_the_rows_and_merges_keep_it() {
    use r2rgen::dataset::zarr::{Codec, DEFAULT_CODEC};
    assert_eq!(
        Codec::parse("lz4:1"),
        Ok(Codec {
            cname: "lz4",
            clevel: 1
        })
    );
    assert_eq!(
        Codec::parse("zstd"),
        Ok(Codec {
            cname: "zstd",
            clevel: 5
        })
    );
    assert_eq!(Codec::parse(&DEFAULT_CODEC.to_string()), Ok(DEFAULT_CODEC));
    for bad in [
        "lz5:1", "zstd:0", "zstd:10", "zstd:", "ZSTD:3", "", "lz4:1:2",
    ] {
        assert!(Codec::parse(bad).is_err(), "{bad:?} accepted");
    }
    let (task, src) = source();
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let gen_with = |codec: Codec, shard: Option<Shard>, out: &Path| {
        let mut opts = GenerateOptions::new(
            AugmentOptions::new(Workspace::of_task(&task), 1, 0),
            "exterior",
        );
        opts.codec = codec;
        opts.shard = shard;
        let pipe = Pipeline::new(&src, opts).unwrap();
        run(&pipe, out, false, None, Some(task.name.clone()), |_, _| {}).unwrap()
    };
    let lz4 = Codec::parse("lz4:1").unwrap();
    let zstd = Codec::parse("zstd:3").unwrap();
    let (a, b) = (d.join("zstd.zarr"), d.join("lz4.zarr"));
    gen_with(zstd, None, &a);
    let report = gen_with(lz4, None, &b);
    assert_eq!(report.codec, "lz4:1");
    for array in [
        "data/point_cloud",
        "data/state",
        "data/action",
        "meta/episode_ends",
    ] {
        let c = compressor(&b, array);
        assert_eq!(
            (&c["id"], &c["cname"], &c["clevel"], &c["shuffle"]),
            (
                &serde_json::json!("blosc"),
                &serde_json::json!("lz4"),
                &serde_json::json!(1),
                &serde_json::json!(1)
            ),
            "{array}: {c}"
        );
        assert_eq!(compressor(&a, array)["cname"], "zstd", "{array}");
    }
    let (ra, rb) = (rows(&a), rows(&b));
    assert!(!ra.is_empty());
    assert_eq!(ra, rb, "the codec changed the rows");
    assert_ne!(
        std::fs::read(a.join("data/point_cloud/0.0.0")).unwrap(),
        std::fs::read(b.join("data/point_cloud/0.0.0")).unwrap()
    );
    // lz4 parts merge into the lz4 dataset
    let parts: Vec<PathBuf> = (0..2)
        .map(|index| {
            let p = d.join(format!("lz4_{index}.zarr"));
            gen_with(lz4, Some(Shard { index, count: 2 }), &p);
            p
        })
        .collect();
    merged(&parts, &d.join("lz4_merged.zarr")).unwrap();
    assert_eq!(files(&d.join("lz4_merged.zarr")), files(&b));
    // a zstd part among lz4 ones is another run
    let z1 = d.join("zstd_1.zarr");
    gen_with(zstd, Some(Shard { index: 1, count: 2 }), &z1);
    let e = merged(&[parts[0].clone(), z1], &d.join("mixed.zarr")).unwrap_err();
    assert!(e.to_string().contains("field codec"), "{e}");
    // CI reads this one with Python zarr 2 and 3 (tools/check_zarr.py)
    if let Ok(keep) = std::env::var("R2RGEN_DATASET_LZ4_OUT") {
        let keep = PathBuf::from(keep);
        let _ = std::fs::remove_dir_all(&keep);
        std::fs::rename(&b, &keep).unwrap();
    }
}
