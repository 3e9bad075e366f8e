//! State and action columns are continuous functions of the physical TCP:
//! on every built-in task and in every rotation representation, no column
//! of two consecutive rows changes by more than the TCP moved, turned or
//! opened between them, and each orientation has one value (inside the
//! representation's shell around home). A 2π wrap of a rotation vector or
//! a quaternion sign flip fails here.
//!
//! The rows are the ones the dataset writes (`Pipeline::push_rows`), from
//! augmented demos of a sim-recorded source per task (no observation: the
//! clouds do not enter the rows).

use nalgebra::{Isometry3, UnitQuaternion};
use r2rgen::augment::{AugmentOptions, AugmentedDemo, ROTATION_SHELL_RAD, Rejection, Workspace};
use r2rgen::dataset::{Rotation, StateLayout};
use r2rgen::generate::{GenerateOptions, Pipeline};
use r2rgen::parse::{ParseOptions, ParsedSource};
use r2rgen::robot::{Rig, builtin_rig};
use r2rgen::sim::SensorModel;
use r2rgen::sim::record::{RecordOptions, record};
use r2rgen::sim::task::{TaskSpec, builtin_task_names};

fn source(task: &TaskSpec, rig: Rig, seed: u64) -> ParsedSource {
    let opts = RecordOptions {
        camera: task.cameras[0].clone(),
        replays: 1,
        seed,
        layout: Some(task.default_layout()),
        sensor: SensorModel::default(),
        template_density: r2rgen::sim::record::TEMPLATE_DENSITY,
    };
    let b = record(task, rig.clone(), &opts, |_| {}).unwrap();
    ParsedSource::new(&b, rig, &ParseOptions::default()).unwrap()
}

/// `base_from_ee` of every arm at frame `t` (clamped to the last frame).
fn poses(demo: &AugmentedDemo, t: usize) -> Vec<Isometry3<f64>> {
    let t = t.min(demo.len() - 1);
    demo.arms
        .iter()
        .map(|a| a.world_from_base.inverse() * a.world_from_ee[t])
        .collect()
}

/// Checks consecutive rows `a`, `b` (whose TCPs are `pa`, `pb`, widths
/// `wa`, `wb` per arm) against the physical change; returns the largest
/// column change over the allowed one (≤ 1 passes).
fn step_ratio(
    layout: &StateLayout,
    a: &[f32],
    b: &[f32],
    pa: &[Isometry3<f64>],
    pb: &[Isometry3<f64>],
    widths: &[(f64, f64)],
) -> f64 {
    let r = layout.rotation.dims();
    let d = 4 + r;
    let mut worst = 0.0f64;
    for k in 0..pa.len() {
        let (ca, cb) = (&a[k * d..(k + 1) * d], &b[k * d..(k + 1) * d]);
        let moved = (pb[k].translation.vector - pa[k].translation.vector).abs();
        let turned = pa[k].rotation.angle_to(&pb[k].rotation);
        // rotvec within the shell: the log map's Jacobian is at most 1.43;
        // rot6d columns are unit vectors turned by at most the angle; a
        // quaternion's components move by at most half of it
        let rot_gain = match layout.rotation {
            Rotation::RotvecHome => 1.5,
            Rotation::Rot6d => 1.0,
            Rotation::Quat => 0.5,
        };
        for c in 0..d {
            let change = (cb[c] as f64 - ca[c] as f64).abs();
            let allowed = if c < 3 {
                moved[c]
            } else if c < 3 + r {
                rot_gain * turned
            } else {
                (widths[k].1 - widths[k].0).abs()
            } + 2e-5;
            worst = worst.max(change / allowed);
        }
    }
    worst
}

/// Every column of every frame of every accepted demo of `pipe`; returns
/// (accepted demos, shell rejections).
fn check_rows(name: &str, pipe: &Pipeline<'_>, home: &[UnitQuaternion<f64>]) -> (usize, usize) {
    let layout = pipe.layout().clone();
    let (mut ok, mut shell) = (0, 0);
    for spec in pipe.specs() {
        let demo = match pipe.augment(&spec) {
            Ok(d) => d,
            Err(Rejection::RotationShell) => {
                shell += 1;
                continue;
            }
            Err(_) => continue,
        };
        ok += 1;
        let n = demo.len();
        let dims = layout.dims();
        let (mut state, mut action) = (Vec::new(), Vec::new());
        for t in 0..n {
            pipe.push_rows(&demo, t, &mut state, &mut action);
        }
        let r = layout.rotation.dims();
        for t in 0..n {
            // one value per orientation: inside the shell around home
            for (k, h) in home.iter().enumerate() {
                let c = &state[t * dims + k * (4 + r)..];
                match layout.rotation {
                    Rotation::RotvecHome => {
                        let len = (c[3] as f64).hypot(c[4] as f64).hypot(c[5] as f64);
                        assert!(
                            len <= ROTATION_SHELL_RAD + 1e-5,
                            "{name} demo {:?} frame {t} arm {k}: |rotvec_home| {len:.3} past the shell",
                            spec.layout
                        );
                    }
                    Rotation::Quat => {
                        let q = nalgebra::Quaternion::new(
                            c[6] as f64,
                            c[3] as f64,
                            c[4] as f64,
                            c[5] as f64,
                        );
                        assert!(
                            q.dot(h.quaternion()) >= -1e-6,
                            "{name} frame {t} arm {k}: quaternion outside home's hemisphere"
                        );
                    }
                    Rotation::Rot6d => {}
                }
            }
            if t + 1 == n {
                break;
            }
            let widths = |w: &dyn Fn(&r2rgen::augment::AugmentedArm, usize) -> f64| {
                demo.arms
                    .iter()
                    .map(|a| (w(a, t), w(a, t + 1)))
                    .collect::<Vec<_>>()
            };
            let ws = widths(&|a, i| a.width[i]);
            let wa = widths(&|a, i| a.action_width[i]);
            let (s0, s1) = (
                &state[t * dims..(t + 1) * dims],
                &state[(t + 1) * dims..(t + 2) * dims],
            );
            let q = step_ratio(&layout, s0, s1, &poses(&demo, t), &poses(&demo, t + 1), &ws);
            assert!(
                q <= 1.0,
                "{name} ({:?}) layout {} perturbation {} state frame {t} -> {}: a column moved {q:.1}x what the TCP did\n{s0:?}\n{s1:?}",
                layout.rotation,
                spec.layout,
                spec.perturbation,
                t + 1
            );
            let (a0, a1) = (
                &action[t * dims..(t + 1) * dims],
                &action[(t + 1) * dims..(t + 2) * dims],
            );
            // the action at t is the commanded (next) TCP
            let q = step_ratio(
                &layout,
                a0,
                a1,
                &poses(&demo, t + 1),
                &poses(&demo, t + 2),
                &wa,
            );
            assert!(
                q <= 1.0,
                "{name} ({:?}) layout {} action frame {t} -> {}: a column moved {q:.1}x what the TCP did",
                layout.rotation,
                spec.layout,
                t + 1
            );
        }
    }
    (ok, shell)
}

fn pipeline<'a>(src: &'a ParsedSource, task: &TaskSpec, rotation: Rotation) -> Pipeline<'a> {
    let mut opts = GenerateOptions::new(
        AugmentOptions::new(Workspace::of_task(task), 3, 0),
        &task.cameras[0],
    );
    opts.rotation = rotation;
    Pipeline::new(src, opts).unwrap()
}

fn home_of(rig: &Rig) -> Vec<UnitQuaternion<f64>> {
    rig.arms
        .iter()
        .map(|a| a.home_base_from_ee().rotation)
        .collect()
}

#[test]
fn every_column_moves_no_more_than_the_tcp_on_every_task_and_representation() {
    let mut total = 0;
    for name in builtin_task_names() {
        let task = TaskSpec::builtin(name).unwrap();
        let rig = builtin_rig(&task.robot).unwrap();
        let home = home_of(&rig);
        let src = source(&task, rig, 0);
        for rotation in [Rotation::RotvecHome, Rotation::Rot6d, Rotation::Quat] {
            let (ok, shell) = check_rows(name, &pipeline(&src, &task, rotation), &home);
            eprintln!("{name} {rotation:?}: {ok} demos checked, {shell} rejected at the shell");
            assert!(ok > 0, "{name}: no demo to check");
            total += ok;
        }
    }
    assert!(total > 100, "{total} demos");
}

/// The default job's source (place_bottle) augmented with large yaws: the
/// gripper's half-turn symmetry keeps every grasp well inside the shell;
/// with the symmetry declared off, the same samples reach the rotation
/// vector's wrap and are rejected as `rotation_shell` (before the fix they
/// were written with a 2π jump).
#[test]
fn the_half_turn_symmetry_keeps_large_yaws_away_from_the_wrap() {
    let round = TaskSpec::builtin("place_bottle").unwrap();
    // the paper's draws: the bottle's and coaster's groups turned by their
    // own sampled yaws over ±π (by default they are yaw-symmetric and turn
    // with the base only; checked at the end)
    let mut task = round.clone();
    for o in &mut task.objects {
        o.yaw_symmetric = Some(false);
    }
    let rig = builtin_rig(&task.robot).unwrap();
    assert!(
        rig.arms[0]
            .gripper
            .as_ref()
            .is_some_and(|g| g.half_turn_symmetric),
        "the WSG-50 is declared half-turn symmetric"
    );
    let home = home_of(&rig);
    let src = source(&task, rig.clone(), 0);
    let mut asym_rig = rig;
    if let Some(g) = asym_rig.arms[0].gripper.as_mut() {
        g.half_turn_symmetric = false;
    }
    let asym_src = source(&task, asym_rig, 0);
    let widest = |src: &ParsedSource| {
        let pipe = pipeline(src, &task, Rotation::RotvecHome);
        let (mut widest, mut shell) = (0.0f64, 0);
        for spec in pipe.specs() {
            match pipe.augment(&spec) {
                Ok(d) => {
                    for p in (0..d.len()).map(|t| poses(&d, t)[0]) {
                        widest = widest.max(home[0].angle_to(&p.rotation));
                    }
                }
                Err(Rejection::RotationShell) => shell += 1,
                Err(_) => {}
            }
        }
        (widest, shell)
    };
    let (sym_widest, sym_shell) = widest(&src);
    let (asym_widest, asym_shell) = widest(&asym_src);
    eprintln!(
        "symmetric: widest turn from home {sym_widest:.2} rad, {sym_shell} at the shell; \
         declared asymmetric: {asym_widest:.2} rad, {asym_shell} at the shell"
    );
    assert_eq!(sym_shell, 0);
    assert!(
        sym_widest < 0.6 * std::f64::consts::PI,
        "{sym_widest}: grasps stay well inside"
    );
    assert!(
        asym_shell > 0,
        "without the symmetry some yaws reach the wrap"
    );
    // yaw-symmetric objects: no group turns relative to the base, so no
    // written grasp turns the wrist from its source heading (home)
    let src = source(&round, builtin_rig(&round.robot).unwrap(), 0);
    let pipe = pipeline(&src, &round, Rotation::RotvecHome);
    let mut widest = 0.0f64;
    for spec in pipe.specs() {
        if let Ok(d) = pipe.augment(&spec) {
            for p in (0..d.len()).map(|t| poses(&d, t)[0]) {
                widest = widest.max(home[0].angle_to(&p.rotation));
            }
        }
    }
    eprintln!("yaw-symmetric place_bottle: widest turn from home {widest:.3} rad");
    assert!(
        widest < 0.05,
        "{widest} rad: a round object's yaw turned the wrist"
    );
}
