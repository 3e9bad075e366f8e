//! # r2rgen
//!
//! A Rust runtime for robot learning on the robot computer. From ONE human
//! demonstration it synthesizes spatially diverse, sensor-realistic
//! point-cloud demonstrations (the R2RGen method), and it runs the trained
//! iDP3 policy on a mobile UR5e or a dual AgileX PiPER, feeding live frames
//! through the same camera-aware processing.
//!
//! ```text
//!  source bundle ──► parse (SP: world frame, objects, environment)
//!                      │
//!                      ▼
//!                  augment (group-wise backtracking, base moves, planning, IK)
//!                      │            ▲ robot: URDF, FK/IK, arm clouds
//!                      ▼            │ geom: clouds, planes, sampling
//!                  camera (CAP: project, z-buffer, fill, crop, 4096 points)
//!                      │            ▲ same function on live frames at deploy
//!                      ▼
//!                  dataset (iDP3 zarr, MCAP) ──► train ──► policy ──► runtime
//! ```
//!
//! Modules present so far: [`geom`] (SE(3) helpers, point clouds, planes,
//! downsampling, nearest neighbours, Chamfer, PLY), [`camera`] (pinhole
//! model, profiles, depth ↔ cloud, mounts), [`robot`] (URDF, FK, IK, arm
//! clouds, rigs), [`sim`] (the kinematic tabletop world, depth renderer,
//! sensor model, tasks, experts, recorder), [`source`] (source-demonstration
//! bundles), [`parse`] (source pre-processing), [`augment`] (backtracking,
//! sampling, motion planning, observation synthesis), [`dataset`] (iDP3
//! zarr, state layout, preview), [`generate`] (the pipeline), [`eval`]
//! (fidelity against the sim), [`policy`] (iDP3 inference: the model
//! directory, the ONNX Runtime and tract backends, full- and weight-only
//! reduced-precision UNets, the DDIM sampler, the normalizers and the
//! observation history), [`runtime`] (the deploy loop), [`service`] (the
//! docking-point service's site file and protocol) and [`interrupt`]
//! (cooperative Ctrl-C).
//!
//! Frame naming: a transform is `a_from_b: Isometry3<f64>` mapping
//! coordinates in frame `b` to frame `a`, so `a_from_c = a_from_b * b_from_c`.
//! Points are `f32` metres, poses `f64`.

#![warn(missing_docs)]

pub mod augment;
pub mod camera;
pub mod dataset;
pub mod drivers;
pub mod eval;
pub mod fsutil;
pub mod generate;
pub mod geom;
pub mod interrupt;
pub mod parse;
pub mod policy;
pub mod robot;
pub mod runtime;
pub mod service;
pub mod sim;
pub mod source;

pub use fsutil::write_atomic;
