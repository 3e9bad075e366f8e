//! URDF loading (with package:// meshes), arm point clouds, rigs.

use std::io::Write;
use std::path::{Path, PathBuf};

use glam::Vec3;
use nalgebra::Isometry3;
use r2rgen::camera::CameraMount;
use r2rgen::geom::PointCloud;
use r2rgen::robot::{
    ArmCloudSampler, Rig, RobotModel, TriMesh, builtin_rig, is_closed_outward, resolve_mesh_path,
};

/// A binary STL of an axis-aligned box `size` centred on the origin.
fn write_box_stl(path: &Path, size: [f32; 3]) {
    let h = [size[0] / 2.0, size[1] / 2.0, size[2] / 2.0];
    let c = |x: f32, y: f32, z: f32| [x * h[0], y * h[1], z * h[2]];
    let quads = [
        [
            c(1., -1., -1.),
            c(1., 1., -1.),
            c(1., 1., 1.),
            c(1., -1., 1.),
        ],
        [
            c(-1., 1., -1.),
            c(-1., -1., -1.),
            c(-1., -1., 1.),
            c(-1., 1., 1.),
        ],
        [
            c(1., 1., -1.),
            c(-1., 1., -1.),
            c(-1., 1., 1.),
            c(1., 1., 1.),
        ],
        [
            c(-1., -1., -1.),
            c(1., -1., -1.),
            c(1., -1., 1.),
            c(-1., -1., 1.),
        ],
        [
            c(-1., -1., 1.),
            c(1., -1., 1.),
            c(1., 1., 1.),
            c(-1., 1., 1.),
        ],
        [
            c(-1., 1., -1.),
            c(1., 1., -1.),
            c(1., -1., -1.),
            c(-1., -1., -1.),
        ],
    ];
    let mut b = vec![0u8; 80];
    b.extend_from_slice(&12u32.to_le_bytes());
    for q in quads {
        for t in [[q[0], q[1], q[2]], [q[0], q[2], q[3]]] {
            b.extend_from_slice(&[0u8; 12]);
            for v in t {
                for x in v {
                    b.extend_from_slice(&x.to_le_bytes());
                }
            }
            b.extend_from_slice(&[0u8; 2]);
        }
    }
    std::fs::write(path, b).unwrap();
}

fn write_tetra_obj(path: &Path) {
    let mut f = std::fs::File::create(path).unwrap();
    writeln!(
        f,
        "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4"
    )
    .unwrap();
}

fn write_triangle_dae(path: &Path) {
    let dae = r##"<?xml version="1.0" encoding="utf-8"?>
<COLLADA xmlns="http://www.collada.org/2005/11/COLLADASchema" version="1.4.1">
  <asset><unit name="meter" meter="1"/><up_axis>Z_UP</up_axis></asset>
  <library_geometries>
    <geometry id="tri" name="tri">
      <mesh>
        <source id="tri-pos">
          <float_array id="tri-pos-array" count="12">0 0 0 0.2 0 0 0 0.2 0 0.2 0.2 0</float_array>
          <technique_common><accessor source="#tri-pos-array" count="4" stride="3">
            <param name="X" type="float"/><param name="Y" type="float"/><param name="Z" type="float"/>
          </accessor></technique_common>
        </source>
        <vertices id="tri-vtx"><input semantic="POSITION" source="#tri-pos"/></vertices>
        <triangles count="2"><input semantic="VERTEX" source="#tri-vtx" offset="0"/><p>0 1 2 1 3 2</p></triangles>
      </mesh>
    </geometry>
  </library_geometries>
  <library_visual_scenes>
    <visual_scene id="Scene" name="Scene">
      <node id="n" name="n"><instance_geometry url="#tri"/></node>
    </visual_scene>
  </library_visual_scenes>
  <scene><instance_visual_scene url="#Scene"/></scene>
</COLLADA>"##;
    std::fs::write(path, dae).unwrap();
}

/// A two-link arm whose links are meshes from a ROS-style package `my_arm`.
fn mesh_robot(dir: &Path) -> (PathBuf, PathBuf) {
    let share = dir.join("share");
    let meshes = share.join("my_arm").join("meshes");
    std::fs::create_dir_all(&meshes).unwrap();
    write_box_stl(&meshes.join("link.stl"), [0.1, 0.2, 0.3]);
    write_tetra_obj(&meshes.join("tip.obj"));
    write_triangle_dae(&meshes.join("plate.dae"));
    let urdf = dir.join("my_arm.urdf");
    std::fs::write(
        &urdf,
        r#"<robot name="my_arm">
  <link name="base"><visual><geometry><mesh filename="package://my_arm/meshes/link.stl"/></geometry></visual></link>
  <link name="tip">
    <visual><geometry><mesh filename="package://my_arm/meshes/tip.obj" scale="2 2 2"/></geometry></visual>
    <visual><origin xyz="0 0 0.5"/><geometry><mesh filename="package://my_arm/meshes/plate.dae"/></geometry></visual>
  </link>
  <joint name="j" type="revolute"><parent link="base"/><child link="tip"/>
    <origin xyz="0 0 1"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>"#,
    )
    .unwrap();
    (urdf, share)
}

#[test]
fn urdf_meshes_resolve_through_package_search_path() {
    let dir = tempfile::tempdir().unwrap();
    let (urdf, share) = mesh_robot(dir.path());
    let model = RobotModel::load(&urdf).unwrap();
    assert_eq!(model.dof(), 1);
    // without a search path the error names the package and how to fix it
    let e = model.visual_meshes(&[]).unwrap_err().to_string();
    assert!(
        e.contains("my_arm.urdf") && e.contains("link base") && e.contains("package-path"),
        "{e}"
    );
    let meshes = model
        .visual_meshes(&[dir.path().join("nowhere"), share.clone()])
        .unwrap();
    let area = |i: usize| meshes[i].iter().map(|(m, _)| m.area()).sum::<f64>();
    // box 0.1 x 0.2 x 0.3: 2 (0.02 + 0.03 + 0.06)
    assert!((area(0) - 0.22).abs() < 1e-6, "stl area {}", area(0));
    // tetra scaled x2 (legs 0.2): 3 right triangles of 0.02 + one equilateral of side 0.2√2, plus the DAE square 0.04
    let tetra = 3.0 * 0.02 + 3f64.sqrt() / 4.0 * (0.2f64 * 2f64.sqrt()).powi(2);
    assert!(
        (area(1) - (tetra + 0.04)).abs() < 1e-6,
        "obj+dae area {}",
        area(1)
    );
    // a directory named like the package also works
    let direct = resolve_mesh_path(
        "package://my_arm/meshes/link.stl",
        dir.path(),
        &[share.join("my_arm")],
    )
    .unwrap();
    assert!(direct.ends_with("link.stl"));
    let e = resolve_mesh_path(
        "package://my_arm/meshes/none.stl",
        dir.path(),
        std::slice::from_ref(&share),
    )
    .unwrap_err();
    assert!(e.contains("none.stl"), "{e}");
    // the arm cloud samples the meshes, moved by FK
    let sampler = ArmCloudSampler::new(&model, &[share], 50_000.0, 1).unwrap();
    assert_eq!(
        sampler.len(),
        (0.22f64 * 50_000.0).round() as usize
            + ((tetra * 50_000.0).round() + (0.04f64 * 50_000.0).round()) as usize
    );
    let poses = model.link_poses(&[0.7]).unwrap();
    let mut cloud = PointCloud::new();
    sampler.sample_into(&poses, &Isometry3::identity(), &mut cloud);
    let plate: Vec<&Vec3> = cloud
        .xyz
        .iter()
        .filter(|p| (p.z - 1.5).abs() < 1e-5)
        .collect();
    assert_eq!(plate.len(), 2000);
    // the plate square [0,0.2]² rotated by 0.7 rad about z
    for p in plate {
        let (c, s) = (0.7f32.cos(), 0.7f32.sin());
        let (x, y) = (c * p.x + s * p.y, -s * p.x + c * p.y);
        assert!(
            (-1e-5..=0.2 + 1e-5).contains(&x) && (-1e-5..=0.2 + 1e-5).contains(&y),
            "({x}, {y})"
        );
    }
}

#[test]
fn bad_urdfs_are_refused_with_the_name_of_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        (
            "two roots",
            r#"<robot name="r"><link name="a"/><link name="b"/></robot>"#,
            "one root",
        ),
        (
            "unknown parent",
            r#"<robot name="r"><link name="a"/><joint name="j" type="fixed"><parent link="x"/><child link="a"/></joint></robot>"#,
            "joint j",
        ),
        (
            "floating",
            r#"<robot name="r"><link name="a"/><link name="b"/><joint name="f" type="floating"><parent link="a"/><child link="b"/></joint></robot>"#,
            "joint f",
        ),
        ("not xml", "this is not a robot", "URDF"),
    ];
    for (what, text, needle) in cases {
        let p = dir.path().join("bad.urdf");
        std::fs::write(&p, text).unwrap();
        let e = RobotModel::load(&p).unwrap_err().to_string();
        assert!(e.contains("bad.urdf") && e.contains(needle), "{what}: {e}");
    }
    let rig = builtin_rig("ur5e").unwrap();
    assert!(
        rig.arms[0]
            .model
            .chain("tcp", "base_link")
            .unwrap_err()
            .to_string()
            .contains("ancestor")
    );
    assert!(
        rig.arms[0]
            .model
            .chain("base_link", "nope")
            .unwrap_err()
            .to_string()
            .contains("nope")
    );
    assert!(rig.arms[0].chain.fk(&[0.0; 5]).is_err());
}

#[test]
fn arm_cloud_is_deterministic_area_weighted_and_follows_the_gripper() {
    let rig = builtin_rig("ur5e").unwrap();
    let arm = &rig.arms[0];
    let density = 40_000.0;
    let a = ArmCloudSampler::new(&arm.model, &[], density, 7).unwrap();
    let b = ArmCloudSampler::new(&arm.model, &[], density, 7).unwrap();
    let c = ArmCloudSampler::new(&arm.model, &[], density, 8).unwrap();
    let q = arm.home.clone();
    let poses = arm
        .model
        .link_poses(&arm.model_q(&q, 0.06).unwrap())
        .unwrap();
    let run = |s: &ArmCloudSampler| {
        let mut out = PointCloud::with_capacity(0, true);
        s.sample_into(&poses, &Isometry3::identity(), &mut out);
        out
    };
    let (ca, cb, cc) = (run(&a), run(&b), run(&c));
    assert_eq!(ca, cb, "same seed, same cloud");
    assert_ne!(ca.xyz, cc.xyz, "another seed, another cloud");
    // count = density × visual area
    let area: f64 = arm
        .model
        .visual_meshes(&[])
        .unwrap()
        .iter()
        .flatten()
        .map(|(m, _)| m.area())
        .sum();
    assert!(
        ((ca.len() as f64) - density * area).abs() <= 20.0,
        "{} points for {area} m²",
        ca.len()
    );
    // every sample lies on the surface of its link's geometry: the upper-arm tube
    // (radius 0.054) has its points at that radius from its axis
    let upper = arm.model.link_index("upper_arm_link").unwrap();
    let ls = a.links().iter().find(|l| l.link == upper).unwrap();
    let on_tube = ls
        .points
        .iter()
        .filter(|p| p.x < -0.07 && p.x > -0.36)
        .map(|p| ((p.y).hypot(p.z - 0.138) - 0.054).abs())
        .fold(0.0f32, f32::max);
    assert!(
        on_tube < 0.054 * (1.0 - (std::f32::consts::PI / 32.0).cos()) + 1e-4,
        "off the tube by {on_tube}"
    );
    // opening the gripper moves the fingers apart by the width change
    let finger = arm.model.link_index("wsg50_finger_left").unwrap();
    let right = arm.model.link_index("wsg50_finger_right").unwrap();
    let gap = |w: f64| {
        let p = arm.model.link_poses(&arm.model_q(&q, w).unwrap()).unwrap();
        (p[finger].translation.vector - p[right].translation.vector).norm()
    };
    assert!((gap(0.08) - 0.08).abs() < 1e-12 && gap(0.0) < 1e-12);
    assert!(
        arm.model_q(&q, 0.2).is_err(),
        "wider than the WSG-50's 110 mm"
    );
    assert!(ArmCloudSampler::new(&arm.model, &[], 0.0, 1).is_err());
}

#[test]
fn rigs_place_arms_and_cameras_on_the_base() {
    let dual = builtin_rig("dual_piper").unwrap();
    assert_eq!(dual.arms.len(), 2);
    let lift = dual.lift_position(None).unwrap();
    assert_eq!(lift, -0.45);
    let left = dual.mobile_base_from_arm_base(dual.arm_index("left").unwrap(), lift);
    let right = dual.mobile_base_from_arm_base(dual.arm_index("right").unwrap(), lift);
    // arm bases 0.612 m apart, at carriage + (0.144, ±0.306, 0.138)
    assert!((left.translation.vector - right.translation.vector).norm() - 0.612 < 1e-12);
    assert!((left.translation.z - (1.1147 + 0.138 + lift)).abs() < 1e-12);
    assert!((left.translation.x - (0.22448 + 0.144)).abs() < 1e-12);
    assert!(dual.lift_position(Some(0.1)).is_err());
    // the head camera looks forward and down from its own mast (not the lift)
    let head = dual.cameras.iter().position(|c| c.name == "head").unwrap();
    let CameraMount::Exterior { base_from_cam } = dual.camera_mount(head, 0, lift) else {
        panic!("head is exterior")
    };
    let mb_from_cam = left * base_from_cam;
    let view = mb_from_cam.rotation * nalgebra::Vector3::z();
    assert!(view.x > 0.5 && view.z < -0.3, "view direction {view:?}");
    assert!((mb_from_cam.translation.z - 1.30).abs() < 1e-9);
    let CameraMount::Exterior {
        base_from_cam: higher,
    } = dual.camera_mount(head, 0, lift + 0.1)
    else {
        panic!("head is exterior")
    };
    let moved = dual.mobile_base_from_arm_base(0, lift + 0.1) * higher;
    assert!(
        (moved.translation.z - 1.30).abs() < 1e-9,
        "the mast does not ride the lift"
    );
    let ur = builtin_rig("ur5e").unwrap();
    assert_eq!(ur.arms[0].chain.tip_link, "tcp");
    let wrist = ur.cameras.iter().position(|c| c.name == "wrist").unwrap();
    assert!(matches!(
        ur.camera_mount(wrist, 0, 0.0),
        CameraMount::Wrist { .. }
    ));
    let piper = builtin_rig("piper").unwrap();
    assert_eq!(piper.arms[0].chain.dof(), 6);
    assert!(
        builtin_rig("kuka")
            .unwrap_err()
            .to_string()
            .contains("dual_piper")
    );
}

#[test]
fn rig_file_errors_name_the_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("robots/ur5e");
    for f in ["ur5e_wsg50.urdf", "mobile_base.urdf"] {
        std::fs::copy(src.join(f), dir.path().join(f)).unwrap();
    }
    let good = std::fs::read_to_string(src.join("rig.toml")).unwrap();
    let path = dir.path().join("rig.toml");
    std::fs::write(&path, &good).unwrap();
    let rig = Rig::load(&path, &[]).unwrap();
    assert_eq!(rig.name, "ur5e");
    // a mount's shrink rectangle replaces its profile's (generation and live frames read it)
    let tight = good.replace(
        "attach = \"wrist:arm\"",
        "attach = \"wrist:arm\"\nshrink = { u0 = 40, v0 = 30, u1 = 400, v1 = 300 }",
    );
    std::fs::write(&path, &tight).unwrap();
    let t = Rig::load(&path, &[]).unwrap();
    let wrist = |r: &Rig| {
        r.cameras
            .iter()
            .find(|c| c.name == "wrist")
            .unwrap()
            .profile
            .processing()
    };
    assert_eq!(
        wrist(&t).shrink,
        Some(r2rgen::camera::PixelRect {
            u0: 40,
            v0: 30,
            u1: 400,
            v1: 300
        })
    );
    assert_ne!(wrist(&rig).shrink, wrist(&t).shrink);
    let (a, b) = (wrist(&rig), wrist(&t));
    assert_eq!(
        (a.near_m, a.far_m, a.voxel_m),
        (b.near_m, b.far_m, b.voxel_m)
    );
    // the same arm with the numerical solver and its parameters loads
    let start = good.find("kind = \"ur_analytic\"").unwrap();
    let end = good[start..].find("\n[").unwrap() + start + 1;
    let dls = format!(
        "{}kind = \"dls\"\nparams = {{ damping = 0.05, restarts = 3 }}\n{}",
        &good[..start],
        &good[end..]
    );
    std::fs::write(&path, &dls).unwrap();
    let d = Rig::load(&path, &[]).unwrap();
    let r2rgen::robot::IkConfig::Dls(p) = d.arms[0].ik else {
        panic!("the arm's solver is {:?}", d.arms[0].ik)
    };
    assert_eq!((p.damping, p.restarts), (0.05, 3));
    assert_eq!(p.max_iters, r2rgen::robot::DlsParams::default().max_iters);
    std::fs::write(&path, &good).unwrap();
    for (bad, needle) in [
        (
            good.replace("tip_link = \"tcp\"", "tip_link = \"tcpx\""),
            "tcpx",
        ),
        (good.replace("a2 = -0.425", "a2 = -0.5"), "DH"),
        (good.replace("default = 0.0", "default = 0.5"), "lift"),
        (
            good.replace("max_width = 0.11", "max_widht = 0.11"),
            "max_widht",
        ),
        (
            good.replace("attach = \"wrist:arm\"", "attach = \"wrist:left\""),
            "left",
        ),
        (
            good.replace(
                "attach = \"wrist:arm\"",
                "attach = \"wrist:arm\"\nshrink = { u0 = 10, v0 = 10, u1 = 900, v1 = 300 }",
            ),
            "shrink",
        ),
        (
            good.replace(
                "home = [0.0, -1.5448675662468625,",
                "home = [9.0, -1.5448675662468625,",
            ),
            "home",
        ),
    ]
    .into_iter()
    .chain(
        // the numerical solver's parameters: a zero damping would never recover
        // from a failed factorisation, a zero tolerance never converge
        [
            ("damping = 0.0", "ik.params.damping"),
            ("tol_m = -1e-7", "ik.params.tol_m"),
            ("tol_rad = nan", "ik.params.tol_rad"),
            ("max_step = 0.0", "ik.params.max_step"),
            ("max_iters = 0", "ik.params.max_iters"),
        ]
        .map(|(param, needle)| {
            let dls = format!("kind = \"dls\"\nparams = {{ {param} }}\n");
            let start = good.find("kind = \"ur_analytic\"").unwrap();
            let end = good[start..].find("\n[").unwrap() + start + 1;
            (format!("{}{dls}{}", &good[..start], &good[end..]), needle)
        }),
    ) {
        std::fs::write(&path, &bad).unwrap();
        let e = Rig::load(&path, &[]).unwrap_err().to_string();
        assert!(
            e.contains("rig.toml") && e.contains(needle),
            "expected '{needle}' in: {e}"
        );
    }
}

#[test]
fn density_falloff_takes_more_of_a_link_the_nearer_the_camera() {
    use r2rgen::robot::DensityFalloff;
    let rig = builtin_rig("ur5e").unwrap();
    let arm = &rig.arms[0];
    let mut s = ArmCloudSampler::new(&arm.model, &[], 160_000.0, 7).unwrap();
    let poses = arm
        .model
        .link_poses(&arm.model_q(&arm.home, 0.06).unwrap())
        .unwrap();
    // the camera d metres along +x of the arm's base, as the frame's origin
    let at = |s: &ArmCloudSampler, d: f64| {
        let mut out = PointCloud::with_capacity(0, true);
        let cam_from_root = Isometry3::translation(-d, 0.0, 0.0);
        s.sample_into(&poses, &cam_from_root, &mut out);
        out
    };
    let all = at(&s, 3.0).len();
    assert_eq!(all, s.len(), "without a falloff every sample is drawn");
    s.set_falloff(Some(DensityFalloff {
        base_per_m2: 40_000.0,
        at_m: 1.0,
    }));
    let (near, mid, far) = (at(&s, 1.0).len(), at(&s, 2.0).len(), at(&s, 4.0).len());
    assert!(
        near <= all && mid < near && far < mid,
        "{near} {mid} {far} of {all}"
    );
    // about (2/4)² = 1/4 at twice the distance, once every link is far
    let ratio = far as f64 / mid as f64;
    assert!((0.2..0.4).contains(&ratio), "4 m / 2 m: {ratio}");
    // a drawn prefix keeps its colours aligned with its points
    let c = at(&s, 2.0);
    assert_eq!(c.rgb.as_ref().unwrap().len(), c.len());
}

#[test]
fn link_samples_are_stored_in_small_clusters_that_hold_them() {
    use r2rgen::robot::CLUSTER_M;
    let rig = builtin_rig("ur5e").unwrap();
    let arm = &rig.arms[0];
    let s = ArmCloudSampler::new(&arm.model, &[], 40_000.0, 3).unwrap();
    let mut total = 0;
    for ls in s.links() {
        // the clusters tile the link's samples in order, without gaps
        let mut next = 0;
        for c in &ls.clusters {
            assert_eq!(c.begin, next, "link {}", ls.link);
            assert!(c.end > c.begin);
            next = c.end;
            assert!(c.radius <= CLUSTER_M * 3f32.sqrt() * 0.5 + 1e-5, "{c:?}");
            for p in &ls.points[c.begin as usize..c.end as usize] {
                assert!(p.distance(c.centre) <= c.radius + 1e-5, "{p} outside {c:?}");
            }
        }
        assert_eq!(next as usize, ls.points.len());
        assert_eq!(ls.rgb.len(), ls.points.len());
        total += ls.points.len();
    }
    assert_eq!(total, s.len());
    assert!(s.links().iter().map(|l| l.clusters.len()).sum::<usize>() > 20);
}

#[test]
fn culling_the_robot_to_the_view_changes_nothing_the_camera_keeps() {
    use r2rgen::camera::{CameraAwareProcessor, CapSteps};
    use r2rgen::robot::{DensityFalloff, RigCloudSampler};
    let rig = builtin_rig("ur5e").unwrap();
    let cam = rig
        .cameras
        .iter()
        .position(|c| c.name == "exterior")
        .unwrap();
    let mobile_base_from_cam = rig.mobile_base_from_cam(cam, 0.0).unwrap();
    let profile = &rig.cameras[cam].profile;
    let mut processor =
        CameraAwareProcessor::new(profile.intrinsics, profile.processing()).unwrap();
    processor.set_keep_dense(true);
    let mut sampler = RigCloudSampler::new(&rig, 160_000.0, 3).unwrap();
    sampler.set_falloff(Some(DensityFalloff {
        base_per_m2: 40_000.0,
        at_m: 1.0,
    }));
    let q = vec![rig.arms[0].home.clone()];
    let draw = |s: &mut RigCloudSampler| {
        let mut out = PointCloud::with_capacity(0, true);
        // the world is the mobile base here (world_from_mobile_base = identity)
        s.sample_into(
            &rig,
            &Isometry3::identity(),
            0.0,
            &q,
            &[0.05],
            true,
            &mobile_base_from_cam.inverse(),
            &mut out,
        )
        .unwrap();
        out
    };
    let full = draw(&mut sampler);
    // with footprints (as generation runs it) points beside the rectangle hide points in it
    processor.set_point_spacing(Some(0.003));
    sampler.set_cull(processor.view_frustum(CapSteps::default()));
    let culled = draw(&mut sampler);
    assert!(
        culled.len() * 10 < full.len() * 9,
        "the mast camera sees most of the rig? {} of {}",
        culled.len(),
        full.len()
    );
    let (mut a, mut b) = (PointCloud::new(), PointCloud::new());
    processor
        .process_points(&full, CapSteps::default(), 1, &mut a)
        .unwrap();
    let dense = processor.last_cropped().clone();
    processor
        .process_points(&culled, CapSteps::default(), 1, &mut b)
        .unwrap();
    assert!(dense.len() > 1_000, "the camera sees the arm");
    assert_eq!(&dense, processor.last_cropped());
    assert_eq!(a, b);
}

/// The triangles of `m` reversed (seen from outside, clockwise).
fn inside_out(m: &TriMesh) -> TriMesh {
    TriMesh {
        vertices: m.vertices.clone(),
        triangles: m.triangles.iter().map(|&[a, b, c]| [a, c, b]).collect(),
    }
}

/// `m` with every triangle on its own three vertices (as an STL stores them).
fn unshared(m: &TriMesh) -> TriMesh {
    let vertices: Vec<Vec3> = m
        .triangles
        .iter()
        .flat_map(|t| t.map(|i| m.vertices[i as usize]))
        .collect();
    let triangles = (0..m.triangles.len() as u32)
        .map(|k| [3 * k, 3 * k + 1, 3 * k + 2])
        .collect();
    TriMesh {
        vertices,
        triangles,
    }
}

#[test]
fn only_closed_outward_surfaces_have_a_back_to_cull() {
    for (name, m) in [
        ("box", TriMesh::cuboid([0.1, 0.2, 0.3])),
        ("cylinder", TriMesh::cylinder(0.05, 0.2, 32)),
        ("sphere", TriMesh::sphere(0.05, 32, 0.0, 0)),
    ] {
        assert!(is_closed_outward(&m), "{name}");
        assert!(
            is_closed_outward(&unshared(&m)),
            "{name}, STL-style vertices"
        );
        assert!(!is_closed_outward(&inside_out(&m)), "{name} inside out");
        let mut open = m.clone();
        open.triangles.pop();
        assert!(!is_closed_outward(&open), "{name} with a hole");
        let mut twice = m.clone();
        twice.triangles.push(m.triangles[0]);
        assert!(!is_closed_outward(&twice), "{name} with a triangle twice");
        let mut flipped = m.clone();
        let [a, b, c] = flipped.triangles[0];
        flipped.triangles[0] = [a, c, b];
        assert!(
            !is_closed_outward(&flipped),
            "{name} with one triangle flipped"
        );
    }
    // a single-sided plate has no inside
    let plate = TriMesh {
        vertices: vec![Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::Y],
        triangles: vec![[0, 1, 2], [0, 2, 3]],
    };
    assert!(!is_closed_outward(&plate));
    assert!(!is_closed_outward(&TriMesh::default()));
    // every visual of the built-in rigs is a solid, so their far sides are culled
    for name in r2rgen::robot::builtin_rig_names() {
        let rig = builtin_rig(name).unwrap();
        let models = rig
            .arms
            .iter()
            .map(|a| &a.model)
            .chain(rig.base_model.as_ref());
        for model in models {
            for (li, parts) in model
                .visual_meshes(&rig.search_path)
                .unwrap()
                .iter()
                .enumerate()
            {
                for (k, (m, _)) in parts.iter().enumerate() {
                    assert!(is_closed_outward(m), "{name}: link {li}, visual {k}");
                }
            }
        }
    }
}

#[test]
fn a_camera_is_given_the_near_side_of_each_solid_and_never_its_far_side() {
    // one link: a box 0.2 × 0.3 × 0.4 m, seen from cameras around it
    let urdf = r#"<robot name="b"><link name="box"><visual><geometry>
        <box size="0.2 0.3 0.4"/></geometry></visual></link></robot>"#;
    let model = RobotModel::from_urdf_str(urdf, Path::new("box.urdf")).unwrap();
    let s = ArmCloudSampler::new(&model, &[], 200_000.0, 5).unwrap();
    let poses = model.link_poses(&[]).unwrap();
    let h = Vec3::new(0.1, 0.15, 0.2);
    // the face a box point lies on (its outward normal), from its coordinates
    let face = |p: Vec3| -> Vec3 {
        let d = (p.abs() - h).abs();
        if d.x <= d.y && d.x <= d.z {
            Vec3::X * p.x.signum()
        } else if d.y <= d.z {
            Vec3::Y * p.y.signum()
        } else {
            Vec3::Z * p.z.signum()
        }
    };
    for (k, eye) in [
        Vec3::new(1.0, 0.0, 0.0),
        Vec3::new(-0.6, 0.8, 0.5),
        Vec3::new(0.3, -0.4, -1.2),
        Vec3::new(0.05, 0.05, 0.9),
    ]
    .into_iter()
    .enumerate()
    {
        // the camera at `eye` (its frame's origin), looking anywhere: the
        // test is the side of each face, not the view
        let root_from_cam = Isometry3::new(
            nalgebra::Vector3::new(eye.x as f64, eye.y as f64, eye.z as f64),
            nalgebra::Vector3::new(0.3, -0.2, 0.1 * k as f64),
        );
        let cam_from_root = root_from_cam.inverse();
        let mut all = PointCloud::with_capacity(0, true);
        s.sample_into_with(&poses, &cam_from_root, None, None, true, &mut all);
        let mut near = PointCloud::with_capacity(0, true);
        s.sample_into_with(&poses, &cam_from_root, None, None, false, &mut near);
        assert_eq!(all.len(), s.len());
        // the same samples in the same order, less those on a face whose
        // outward normal points away from the eye
        let back = |q: &Vec3| {
            let p = root_from_cam
                .transform_point(&nalgebra::Point3::new(q.x as f64, q.y as f64, q.z as f64));
            let p = Vec3::new(p.x as f32, p.y as f32, p.z as f32);
            face(p).dot(p - eye) > 0.0
        };
        let want: Vec<(Vec3, [u8; 3])> = all
            .xyz
            .iter()
            .zip(all.rgb.as_ref().unwrap())
            .filter(|(q, _)| !back(q))
            .map(|(q, c)| (*q, *c))
            .collect();
        let got: Vec<(Vec3, [u8; 3])> = near
            .xyz
            .iter()
            .copied()
            .zip(near.rgb.as_ref().unwrap().iter().copied())
            .collect();
        assert_eq!(got.len(), want.len(), "eye {eye}");
        assert_eq!(got, want, "eye {eye}");
        // at most three faces are seen, at least one; about their area's share
        let seen = got.len() as f64 / all.len() as f64;
        assert!((0.05..0.6).contains(&seen), "eye {eye}: {seen}");
        // with a falloff, from far away: the same rule on the falloff's share
        let falloff = Some(r2rgen::robot::DensityFalloff {
            base_per_m2: 40_000.0,
            at_m: 1.0,
        });
        let far_from_root = Isometry3::translation(0.0, 0.0, -3.0) * cam_from_root;
        let eye_far = root_from_cam.transform_point(&nalgebra::Point3::new(0.0, 0.0, 3.0));
        let eye_far = Vec3::new(eye_far.x as f32, eye_far.y as f32, eye_far.z as f32);
        let (mut thin, mut thin_near) = (
            PointCloud::with_capacity(0, true),
            PointCloud::with_capacity(0, true),
        );
        s.sample_into_with(&poses, &far_from_root, falloff, None, true, &mut thin);
        s.sample_into_with(&poses, &far_from_root, falloff, None, false, &mut thin_near);
        assert!(
            thin.len() < all.len() / 4,
            "{} of {}",
            thin.len(),
            all.len()
        );
        let to_root = |q: &Vec3| {
            let p = far_from_root.inverse_transform_point(&nalgebra::Point3::new(
                q.x as f64, q.y as f64, q.z as f64,
            ));
            Vec3::new(p.x as f32, p.y as f32, p.z as f32)
        };
        let want: Vec<Vec3> = thin
            .xyz
            .iter()
            .filter(|q| {
                let p = to_root(q);
                face(p).dot(p - eye_far) <= 0.0
            })
            .copied()
            .collect();
        assert_eq!(thin_near.xyz, want, "eye {eye_far}, falloff");
    }
    // nearer than the falloff's density reaches (sqrt(40k / 200k) = 0.45 m
    // here) the samples are too few for the near side alone: all are drawn
    let falloff = Some(r2rgen::robot::DensityFalloff {
        base_per_m2: 40_000.0,
        at_m: 1.0,
    });
    let cam_from_root = Isometry3::translation(-0.3, 0.0, 0.0);
    let (mut a, mut b) = (PointCloud::new(), PointCloud::new());
    s.sample_into_with(&poses, &cam_from_root, falloff, None, true, &mut a);
    s.sample_into_with(&poses, &cam_from_root, falloff, None, false, &mut b);
    assert_eq!(a.len(), s.len());
    assert_eq!(a, b);
}

#[test]
fn an_open_visual_keeps_both_sides_beside_a_solid_that_loses_its_far_side() {
    let dir = tempfile::tempdir().unwrap();
    let (urdf, share) = mesh_robot(dir.path());
    let model = RobotModel::load(&urdf).unwrap();
    let sampler = ArmCloudSampler::new(&model, &[share], 50_000.0, 1).unwrap();
    let poses = model.link_poses(&[0.7]).unwrap();
    // link 1 holds the tetrahedron (a solid) and the COLLADA square at
    // z = 1.5, which has no inside: seen from above and from below, all of
    // its 2000 samples stay; the solids lose their far sides
    for eye in [Vec3::new(0.05, 0.05, 3.0), Vec3::new(0.05, 0.05, -2.0)] {
        let cam_from_root = Isometry3::translation(-eye.x as f64, -eye.y as f64, -eye.z as f64);
        let mut near = PointCloud::new();
        sampler.sample_into_with(&poses, &cam_from_root, None, None, false, &mut near);
        let plate = near
            .xyz
            .iter()
            .filter(|q| (q.z + eye.z - 1.5).abs() < 1e-5)
            .count();
        assert_eq!(plate, 2000, "eye {eye}");
        assert!(
            near.len() < sampler.len() - 2000,
            "eye {eye}: {} of {}",
            near.len(),
            sampler.len()
        );
    }
}
