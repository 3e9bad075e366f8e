//! Benchmarks of the geometry, camera and robot core.
//! Run: `cargo bench --bench core` (single-threaded code; pin with `taskset -c 0`).

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use glam::Vec3;
use nalgebra::Isometry3;
use r2rgen::camera::{DepthImage, DepthUnprojector, builtin_profile};
use r2rgen::geom::{PointCloud, VoxelDownsampler, chamfer, uniform_sample_exact};
use r2rgen::robot::{ArmCloudSampler, builtin_rig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Deployment density of arm clouds: 100,000 points per m² (3.2 mm spacing,
/// the Femto Bolt NFOV pixel footprint at 1.6 m).
const DEPLOY_DENSITY: f64 = 100_000.0;

fn random_q(rng: &mut ChaCha8Rng, chain: &r2rgen::robot::Chain) -> Vec<f64> {
    chain
        .joints
        .iter()
        .map(|j| rng.random_range(j.lower.max(-3.1)..=j.upper.min(3.1)))
        .collect()
}

fn kinematics(c: &mut Criterion) {
    let ur = builtin_rig("ur5e").unwrap();
    let arm = &ur.arms[0];
    let ik = arm.ik_solver().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let cases: Vec<(Isometry3<f64>, Vec<f64>)> = (0..256)
        .map(|_| {
            let q = random_q(&mut rng, &arm.chain);
            let seed: Vec<f64> = q
                .iter()
                .map(|v| v + rng.random_range(-0.05..0.05))
                .collect();
            (arm.chain.fk(&q).unwrap(), seed)
        })
        .collect();
    let mut i = 0;
    c.bench_function("ur5e_ik_analytic_per_pose", |b| {
        b.iter(|| {
            i = (i + 1) % cases.len();
            black_box(ik.solve(&cases[i].0, &cases[i].1).unwrap())
        })
    });
    let qs: Vec<Vec<f64>> = (0..256).map(|_| random_q(&mut rng, &arm.chain)).collect();
    c.bench_function("ur5e_fk_tcp", |b| {
        b.iter(|| {
            i = (i + 1) % qs.len();
            black_box(arm.chain.fk(&qs[i]).unwrap())
        })
    });
    let full: Vec<Vec<f64>> = qs.iter().map(|q| arm.model_q(q, 0.05).unwrap()).collect();
    let mut poses = Vec::new();
    c.bench_function("ur5e_fk_all_links", |b| {
        b.iter(|| {
            i = (i + 1) % full.len();
            arm.model.link_poses_into(&full[i], &mut poses).unwrap();
            black_box(poses.len())
        })
    });

    let piper = builtin_rig("piper").unwrap();
    let parm = &piper.arms[0];
    let pik = parm.ik_solver().unwrap();
    // trajectory-style queries: seeded with a nearby configuration (the previous frame)
    let pcases: Vec<(Isometry3<f64>, Vec<f64>)> = (0..256)
        .map(|_| {
            let q = random_q(&mut rng, &parm.chain);
            let seed: Vec<f64> = q
                .iter()
                .zip(&parm.chain.joints)
                .map(|(v, j)| (v + rng.random_range(-0.05..0.05)).clamp(j.lower, j.upper))
                .collect();
            (parm.chain.fk(&q).unwrap(), seed)
        })
        .collect();
    c.bench_function("piper_ik_dls_per_pose_seeded_nearby", |b| {
        b.iter(|| {
            i = (i + 1) % pcases.len();
            black_box(pik.solve(&pcases[i].0, &pcases[i].1).ok())
        })
    });
    c.bench_function("piper_ik_dls_per_pose_from_home", |b| {
        b.iter(|| {
            i = (i + 1) % pcases.len();
            black_box(pik.solve(&pcases[i].0, &parm.home).ok())
        })
    });
}

fn arm_cloud(c: &mut Criterion) {
    let ur = builtin_rig("ur5e").unwrap();
    let arm = &ur.arms[0];
    let sampler = ArmCloudSampler::new(&arm.model, &[], DEPLOY_DENSITY, 0).unwrap();
    let q = arm.model_q(&arm.home, 0.05).unwrap();
    let mut poses = Vec::new();
    let mut out = PointCloud::with_capacity(sampler.len(), true);
    eprintln!(
        "arm cloud at {DEPLOY_DENSITY} points/m²: {} points",
        sampler.len()
    );
    c.bench_function("ur5e_arm_cloud_per_frame_fk_and_transform", |b| {
        b.iter(|| {
            out.clear();
            arm.model.link_poses_into(&q, &mut poses).unwrap();
            sampler.sample_into(&poses, &Isometry3::identity(), &mut out);
            black_box(out.len())
        })
    });
    c.bench_function("ur5e_arm_cloud_draw_samples", |b| {
        b.iter(|| {
            black_box(
                ArmCloudSampler::new(&arm.model, &[], DEPLOY_DENSITY, 0)
                    .unwrap()
                    .len(),
            )
        })
    });
}

/// A synthetic 640x576 depth frame: a table plane with boxes on it, some holes.
fn depth_frame() -> DepthImage {
    let (w, h) = (640u32, 576u32);
    let mut data = vec![0u16; (w * h) as usize];
    for v in 0..h {
        for u in 0..w {
            let mut d = 700.0 + 1.2 * v as f32;
            if (200..300).contains(&u) && (250..350).contains(&v) {
                d -= 80.0;
            }
            if (u * 7 + v * 13) % 29 == 0 {
                d = 0.0;
            }
            data[(v * w + u) as usize] = d as u16;
        }
    }
    DepthImage::Millimetres {
        width: w,
        height: h,
        data,
    }
}

fn camera_and_sampling(c: &mut Criterion) {
    let p = builtin_profile("femto_bolt_nfov").unwrap();
    let un = DepthUnprojector::new(p.intrinsics, p.depth_range);
    let img = depth_frame();
    let mut cloud = PointCloud::new();
    c.bench_function("depth_640x576_to_cloud", |b| {
        b.iter(|| {
            un.unproject(&img, &mut cloud).unwrap();
            black_box(cloud.len())
        })
    });

    // floor: writing 368,640 Vec3 (4.4 MB) sequentially, what any depth -> cloud must store
    let mut sink: Vec<Vec3> = Vec::with_capacity(640 * 576);
    c.bench_function("floor_write_368640_vec3", |b| {
        b.iter(|| {
            sink.clear();
            sink.extend((0..640 * 576).map(|i| Vec3::splat(black_box(i as f32))));
            black_box(sink.len())
        })
    });

    // 300k points of a depth-camera scene (camera frame, row order), 5 mm voxels
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    un.unproject(&img, &mut cloud).unwrap();
    let mut scene = PointCloud::with_capacity(300_000, true);
    for pt in cloud.xyz.iter().cycle().take(300_000) {
        let jitter = Vec3::new(
            rng.random_range(-1e-3..1e-3),
            rng.random_range(-1e-3..1e-3),
            rng.random_range(-1e-3..1e-3),
        );
        scene.push(*pt + jitter, Some([1, 2, 3]));
    }
    let mut vd = VoxelDownsampler::new();
    let mut voxels = PointCloud::new();
    vd.downsample(&scene, 0.005, &mut voxels).unwrap();
    eprintln!("voxel 5 mm: 300000 -> {} points", voxels.len());
    c.bench_function("voxel_5mm_300k_points", |b| {
        b.iter(|| {
            vd.downsample(&scene, 0.005, &mut voxels).unwrap();
            black_box(voxels.len())
        })
    });

    let mut scratch = Vec::new();
    let mut sampled = PointCloud::new();
    c.bench_function("uniform_sample_to_4096", |b| {
        b.iter(|| {
            uniform_sample_exact(&voxels, 4096, &mut rng, &mut scratch, &mut sampled);
            black_box(sampled.len())
        })
    });

    let a: Vec<Vec3> = (0..4096)
        .map(|_| Vec3::new(rng.random(), rng.random(), rng.random()))
        .collect();
    let bb: Vec<Vec3> = a.iter().map(|p| *p + Vec3::splat(0.003)).collect();
    c.bench_function("chamfer_4096_vs_4096", |b| {
        b.iter(|| black_box(chamfer(&a, &bb, 0.005).unwrap().mean))
    });
}

fn sim_rendering(c: &mut Criterion) {
    use r2rgen::sim::{
        RenderTarget, SensorModel, SimRobot, TableSpec, TriangleSoup, World, tabletop_environment,
    };
    let table = TableSpec::default();
    let robot = SimRobot::docked(builtin_rig("ur5e").unwrap(), &table).unwrap();
    let world_from_cam = robot.world_from_cam(0).unwrap();
    let profile = robot.rig.cameras[0].profile.clone();
    let world = World {
        bodies: tabletop_environment(&table),
        robot,
    };
    let mut soup = TriangleSoup::default();
    let mut target = RenderTarget::new(profile.intrinsics.width, profile.intrinsics.height);
    let cam_from_world = world_from_cam.inverse();
    world
        .render(&cam_from_world, &profile.intrinsics, &mut soup, &mut target)
        .unwrap();
    eprintln!("default UR5e scene: {} triangles", soup.len());
    c.bench_function("sim_render_640x576_default_scene", |b| {
        b.iter(|| {
            world
                .render(&cam_from_world, &profile.intrinsics, &mut soup, &mut target)
                .unwrap();
            black_box(target.depth[1000])
        })
    });
    let sensor = SensorModel {
        range: profile.depth_range,
        ..Default::default()
    };
    let mut seed = 0;
    c.bench_function("sim_sensor_capture_640x576", |b| {
        b.iter(|| {
            seed += 1;
            black_box(sensor.capture(&target, seed))
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(2)).warm_up_time(std::time::Duration::from_millis(500));
    targets = kinematics, arm_cloud, camera_and_sampling, sim_rendering
}
criterion_main!(benches);
